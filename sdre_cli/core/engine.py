"""Compiled closed-loop integrator: gain-table SDRE controller on the truth plant.

The state integrated is ``y = [sigma (3), omega_e (3, rad/s), J, E]`` where ``J``
accumulates the quadratic cost of paper eq. 18 and ``E`` the effort
``integral ||tau|| dt`` (N m s). The method is Dormand-Prince 5(4) with error
control on ``sigma`` and ``omega_e`` (the two quadratures ride along without
steering the step) and its 4th-order dense output for the output samples.

Shadow-set switching happens inside the integration: after every accepted step
with ``|sigma| > 1`` the state jumps to the shadow set, and the controller always
sees ``|sigma| <= 1``.

The equations come from :mod:`sdre_cli.core.dynamics` and the gain lookup from
:func:`sdre_cli.core.gain_table.interp_gains`; this module only integrates.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from sdre_cli.core.attitude import shadow_set
from sdre_cli.core.dynamics import error_dynamics, feedforward_torque, orbit_rate_body
from sdre_cli.core.gain_table import interp_gains, interp_workspace

STATUS_OK = 0
STATUS_NONFINITE = 1
STATUS_STEP_UNDERFLOW = 2
STATUS_MAX_STEPS = 3
STATUS_DIVERGED = 4

STATUS_REASONS = {
    STATUS_OK: "",
    STATUS_NONFINITE: "non-finite state or error estimate",
    STATUS_STEP_UNDERFLOW: "step size underflow",
    STATUS_MAX_STEPS: "maximum number of integration steps reached",
    STATUS_DIVERGED: "diverged: |omega_e| exceeded the limit",
}
"""Human-readable reason of each kernel status code."""

# Dormand-Prince 5(4) tableau, as in scipy.integrate.RK45.
_C = np.array([0.0, 1 / 5, 3 / 10, 4 / 5, 8 / 9, 1.0])
_A = np.array(
    [
        [0.0, 0.0, 0.0, 0.0, 0.0],
        [1 / 5, 0.0, 0.0, 0.0, 0.0],
        [3 / 40, 9 / 40, 0.0, 0.0, 0.0],
        [44 / 45, -56 / 15, 32 / 9, 0.0, 0.0],
        [19372 / 6561, -25360 / 2187, 64448 / 6561, -212 / 729, 0.0],
        [9017 / 3168, -355 / 33, 46732 / 5247, 49 / 176, -5103 / 18656],
    ]
)
_B = np.array([35 / 384, 0.0, 500 / 1113, 125 / 192, -2187 / 6784, 11 / 84])
_E = np.array([-71 / 57600, 0.0, 71 / 16695, -71 / 1920, 17253 / 339200, -22 / 525, 1 / 40])
_P = np.array(
    [
        [1.0, -8048581381 / 2820520608, 8663915743 / 2820520608, -12715105075 / 11282082432],
        [0.0, 0.0, 0.0, 0.0],
        [0.0, 131558114200 / 32700410799, -68118460800 / 10900136933, 87487479700 / 32700410799],
        [0.0, -1754552775 / 470086768, 14199869525 / 1410260304, -10690763975 / 1880347072],
        [0.0, 127303824393 / 49829197408, -318862633887 / 49829197408, 701980252875 / 199316789632],
        [0.0, -282668133 / 205662961, 2019193451 / 616988883, -1453857185 / 822651844],
        [0.0, 40617522 / 29380423, -110615467 / 29380423, 69997945 / 29380423],
    ]
)

NY = 8  # sigma, omega_e, J, E


@njit(cache=True, inline="always")
def controller_torque(
    sigma,
    omega_e,
    I_c: np.ndarray,
    n: float,
    bp: np.ndarray,
    off: np.ndarray,
    values: np.ndarray,
    x: np.ndarray,
    k: np.ndarray,
    wts: np.ndarray,
    block: np.ndarray,
    key: np.ndarray,
):
    """Gain-table SDRE controller at the state ``(sigma, omega_e)``: ``(tau, u)`` in N m.

    ``x`` (6) receives ``[sigma_s, omega_e]`` with ``sigma_s`` the set with
    ``|sigma_s| <= 1`` that the controller sees, and ``k`` (18) the interpolated
    gains (row-major ``K``). ``u = -K(x) x`` is the virtual input (paper eq. 21)
    and ``tau`` the applied torque (model-notes correction 4), with the
    controller's inertia ``I_c``. Both are returned as tuples.
    """
    sigma_s = shadow_set(sigma)
    for i in range(3):
        x[i] = sigma_s[i]
        x[3 + i] = omega_e[i]
    interp_gains(x, bp, off, values, k, wts, block, key)
    u0 = 0.0
    u1 = 0.0
    u2 = 0.0
    for j in range(6):
        u0 -= k[j] * x[j]
        u1 -= k[6 + j] * x[j]
        u2 -= k[12 + j] * x[j]
    ff = feedforward_torque(omega_e, orbit_rate_body(sigma_s, n), I_c)
    return (u0 + ff[0], u1 + ff[1], u2 + ff[2]), (u0, u1, u2)


@njit(cache=True, inline="always")
def closed_loop_rhs(
    y: np.ndarray,
    I_c: np.ndarray,
    I_t: np.ndarray,
    I_t_inv: np.ndarray,
    n: float,
    bp: np.ndarray,
    off: np.ndarray,
    values: np.ndarray,
    qrw: np.ndarray,
    dy: np.ndarray,
    x: np.ndarray,
    k: np.ndarray,
    wts: np.ndarray,
    block: np.ndarray,
    key: np.ndarray,
) -> None:
    """Derivative of ``y = [sigma, omega_e, J, E]`` of the closed loop, into ``dy``.

    ``qrw = [q1, q2, r]`` are the weights of paper eq. 26 used for the cost
    ``J = integral x'Qx + u'Ru dt`` (paper eq. 18); ``x`` and ``k`` are work
    buffers (see :func:`controller_torque`).
    """
    sigma = (y[0], y[1], y[2])
    omega_e = (y[3], y[4], y[5])
    tau, u = controller_torque(sigma, omega_e, I_c, n, bp, off, values, x, k, wts, block, key)
    sigma_dot, omegadot_e = error_dynamics(sigma, omega_e, tau, I_t, I_t_inv, n)
    for i in range(3):
        dy[i] = sigma_dot[i]
        dy[3 + i] = omegadot_e[i]
    dy[6] = qrw[0] * (x[0] ** 2 + x[1] ** 2 + x[2] ** 2) + qrw[1] * (x[3] ** 2 + x[4] ** 2 + x[5] ** 2)
    dy[6] += qrw[2] * (u[0] ** 2 + u[1] ** 2 + u[2] ** 2)
    dy[7] = math.sqrt(tau[0] ** 2 + tau[1] ** 2 + tau[2] ** 2)


@njit(cache=True, inline="always")
def _error_norm(err: np.ndarray, y: np.ndarray, y_new: np.ndarray, rtol: float, atol: np.ndarray) -> float:
    acc = 0.0
    for i in range(6):
        sc = atol[i] + rtol * max(abs(y[i]), abs(y_new[i]))
        acc += (err[i] / sc) ** 2
    return math.sqrt(acc / 6.0)


@njit(cache=True)
def simulate_kernel(
    sigma0: np.ndarray,
    omega_e0: np.ndarray,
    I_c: np.ndarray,
    I_t: np.ndarray,
    n: float,
    bp: np.ndarray,
    off: np.ndarray,
    values: np.ndarray,
    qrw: np.ndarray,
    t_out: np.ndarray,
    rtol: float,
    atol_sigma: float,
    atol_omega: float,
    max_steps: int,
    omega_limit: float,
    sigma_out: np.ndarray,
    omega_out: np.ndarray,
    tau_out: np.ndarray,
) -> tuple[int, float, float, float, int, int]:
    """Integrate one closed-loop run and sample it at ``t_out`` (s).

    Fills ``sigma_out``, ``omega_out`` (rad/s) and ``tau_out`` (N m), each of
    shape (len(t_out), 3); rows after a failure are NaN.

    Returns
    -------
    status : int
        One of the ``STATUS_*`` codes.
    t_end : float
        Time reached (s).
    cost_J : float
        Cost of paper eq. 18 accumulated to ``t_end``.
    effort_Ns : float
        ``integral ||tau|| dt`` to ``t_end`` (N m s).
    n_steps, n_rejected : int
        Accepted and rejected steps.
    """
    n_out = t_out.shape[0]
    sigma_out[:, :] = np.nan
    omega_out[:, :] = np.nan
    tau_out[:, :] = np.nan
    I_t_inv = np.linalg.inv(I_t)
    atol = np.empty(6)
    atol[0:3] = atol_sigma
    atol[3:6] = atol_omega

    xw = np.empty(6)
    kw = np.empty(18)
    ww, bw, cw = interp_workspace(values.shape[1])
    y = np.zeros(NY)
    y[0:3] = shadow_set(sigma0)
    y[3:6] = omega_e0
    Kst = np.zeros((7, NY))
    y_stage = np.empty(NY)
    y_new = np.empty(NY)
    f = np.empty(NY)
    closed_loop_rhs(y, I_c, I_t, I_t_inv, n, bp, off, values, qrw, f, xw, kw, ww, bw, cw)

    t = t_out[0]
    t_final = t_out[n_out - 1]

    # Initial step as in Hairer, Norsett & Wanner (scipy's select_initial_step).
    d0 = 0.0
    d1 = 0.0
    for i in range(6):
        sc = atol[i] + rtol * abs(y[i])
        d0 += (y[i] / sc) ** 2
        d1 += (f[i] / sc) ** 2
    d0 = math.sqrt(d0 / 6.0)
    d1 = math.sqrt(d1 / 6.0)
    h0 = 1e-6 if (d0 < 1e-5 or d1 < 1e-5) else 0.01 * d0 / d1
    for i in range(NY):
        y_stage[i] = y[i] + h0 * f[i]
    f1 = np.empty(NY)
    closed_loop_rhs(y_stage, I_c, I_t, I_t_inv, n, bp, off, values, qrw, f1, xw, kw, ww, bw, cw)
    d2 = 0.0
    for i in range(6):
        sc = atol[i] + rtol * abs(y[i])
        d2 += ((f1[i] - f[i]) / sc) ** 2
    d2 = math.sqrt(d2 / 6.0) / h0
    if d1 <= 1e-15 and d2 <= 1e-15:
        h1 = max(1e-6, h0 * 1e-3)
    else:
        h1 = (0.01 / max(d1, d2)) ** 0.2
    h = min(100.0 * h0, h1, t_final - t)

    j = 0
    # Sample 0 is the initial state.
    tau, u = controller_torque(y[0:3], y[3:6], I_c, n, bp, off, values, xw, kw, ww, bw, cw)
    sigma_out[0, :] = y[0:3]
    omega_out[0, :] = y[3:6]
    for i in range(3):
        tau_out[0, i] = tau[i]
    j = 1

    status = STATUS_OK
    n_steps = 0
    n_rejected = 0
    h_min = 1e-10
    err = np.empty(NY)
    Qd = np.empty((6, 4))
    while j < n_out:
        if n_steps + n_rejected >= max_steps:
            status = STATUS_MAX_STEPS
            break
        if h < h_min:
            status = STATUS_STEP_UNDERFLOW
            break
        h = min(h, t_final - t)
        Kst[0, :] = f
        for s in range(1, 6):
            for i in range(NY):
                acc = 0.0
                for m in range(s):
                    acc += _A[s, m] * Kst[m, i]
                y_stage[i] = y[i] + h * acc
            closed_loop_rhs(y_stage, I_c, I_t, I_t_inv, n, bp, off, values, qrw, Kst[s], xw, kw, ww, bw, cw)
        for i in range(NY):
            acc = 0.0
            for m in range(6):
                acc += _B[m] * Kst[m, i]
            y_new[i] = y[i] + h * acc
        closed_loop_rhs(y_new, I_c, I_t, I_t_inv, n, bp, off, values, qrw, Kst[6], xw, kw, ww, bw, cw)
        for i in range(NY):
            acc = 0.0
            for m in range(7):
                acc += _E[m] * Kst[m, i]
            err[i] = h * acc
        err_norm = _error_norm(err, y, y_new, rtol, atol)

        if not math.isfinite(err_norm):
            n_rejected += 1
            h *= 0.2
            if h < h_min:
                status = STATUS_NONFINITE
                break
            continue
        if err_norm > 1.0:
            n_rejected += 1
            h *= max(0.2, 0.9 * err_norm**-0.2)
            continue

        # Accepted: emit every output sample in (t, t + h] from the dense output.
        t_new = t + h
        if j < n_out and t_out[j] <= t_new + 1e-9 * h:
            for i in range(6):
                for c in range(4):
                    acc = 0.0
                    for m in range(7):
                        acc += Kst[m, i] * _P[m, c]
                    Qd[i, c] = h * acc
        while j < n_out and t_out[j] <= t_new + 1e-9 * h:
            theta = (t_out[j] - t) / h
            for i in range(6):
                y_stage[i] = y[i] + theta * (Qd[i, 0] + theta * (Qd[i, 1] + theta * (Qd[i, 2] + theta * Qd[i, 3])))
            tau, u = controller_torque(y_stage[0:3], y_stage[3:6], I_c, n, bp, off, values, xw, kw, ww, bw, cw)
            for i in range(3):
                sigma_out[j, i] = xw[i]
                omega_out[j, i] = xw[3 + i]
                tau_out[j, i] = tau[i]
            j += 1
        t = t_new
        y[:] = y_new
        f[:] = Kst[6]
        n_steps += 1
        s2 = y[0] ** 2 + y[1] ** 2 + y[2] ** 2
        if s2 > 1.0:
            y[0:3] = shadow_set(y[0:3])
            closed_loop_rhs(y, I_c, I_t, I_t_inv, n, bp, off, values, qrw, f, xw, kw, ww, bw, cw)
        if math.sqrt(y[3] ** 2 + y[4] ** 2 + y[5] ** 2) > omega_limit:
            status = STATUS_DIVERGED
            break
        if err_norm == 0.0:
            h *= 10.0
        else:
            h *= min(10.0, 0.9 * err_norm**-0.2)
    return status, t, y[6], y[7], n_steps, n_rejected
