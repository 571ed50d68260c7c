"""Error-coordinate attitude dynamics relative to a circular orbit frame.

These are the corrected equations of ``docs/model.md`` (§M1-§M4);
the paper's eqs. 12, 15 and 25 are wrong as printed. With ``x = [sigma, omega_e]``:

- orbit rate in body axes: ``w = R(sigma) omega_io^o`` with ``omega_io^o = [0, -n, 0]``;
- DCM rate: ``Rdot = -S(omega_e) R`` (correction 1), so ``d/dt w = -S(omega_e) w``;
- truth plant with the true inertia ``I_t`` (correction 2):
  ``I_t omegadot_ib = -S(omega_ib) I_t omega_ib + tau + tau_dist``, ``omega_ib = omega_e + w``,
  ``omegadot_e = omegadot_ib + S(omega_e) w``, with ``tau_dist`` an external disturbance
  (:mod:`sdre_cli.core.disturbances`; zero in the paper);
- SDC form (paper eqs. 21-22): ``xdot = A(x) x + B u`` with
  ``A = [[0, G(sigma)], [0, -I^-1 S(omega_e) I]]``, ``B = [0; I^-1]``, exact when the
  virtual input is (correction 3)
  ``u = tau - S(omega_e) I w - S(w) I omega_e - S(w) I w + I S(omega_e) w``;
- applied torque for ``u = -K(x) x`` (correction 4, replaces eq. 25):
  ``tau = -K(x) x + S(omega_e) I w + S(w) I omega_e + S(w) I w - I S(omega_e) w``.

The controller always uses its own (nominal) inertia ``I``; the plant uses ``I_t``.
Units: rad/s, kg m^2, N m.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from sdre_cli.core.attitude import cross, mrp_kinematics, mrp_rotate
from sdre_cli.core.jit import fma


@njit(cache=True, inline="always")
def mat_vec(M: np.ndarray, v):
    """``M v`` for a 3x3 array and a 3-vector, as a tuple (no allocation)."""
    return (
        M[0, 0] * v[0] + M[0, 1] * v[1] + M[0, 2] * v[2],
        M[1, 0] * v[0] + M[1, 1] * v[1] + M[1, 2] * v[2],
        M[2, 0] * v[0] + M[2, 1] * v[1] + M[2, 2] * v[2],
    )


@njit(cache=True, inline="always")
def orbit_rate_body(sigma, n: float):
    """Orbit-frame rate in body axes, ``w = R(sigma) [0, -n, 0]`` (rad/s), as a tuple."""
    return mrp_rotate(sigma, (0.0, -n, 0.0))


@njit(cache=True, inline="always")
def fill_sdc(sigma, omega_e, I: np.ndarray, I_inv: np.ndarray, A: np.ndarray, B: np.ndarray) -> None:
    """The SDC pair of paper eq. 22 into ``A`` (6x6) and ``B`` (6x3), in place (no allocation).

    ``A = [[0, G(sigma)], [0, -I^-1 S(omega_e) I]]`` and ``B = [0; I^-1]`` (docs/model.md §M3),
    with the controller's inertia ``I`` (kg m^2) and its inverse. The one place the SDC
    form is built: the gain table's solves (:func:`sdc_A`, :func:`sdc_B`) and the
    online SDRE law (:mod:`sdre_cli.core.care`) both call it.
    """
    for i in range(6):
        for j in range(6):
            A[i, j] = 0.0
        for j in range(3):
            B[i, j] = 0.0
    for j in range(3):
        # Column j of G(sigma): the kinematics applied to the unit vector e_j.
        col = mrp_kinematics(sigma, (1.0 if j == 0 else 0.0, 1.0 if j == 1 else 0.0, 1.0 if j == 2 else 0.0))
        for i in range(3):
            A[i, 3 + j] = col[i]
    # M = -((I^-1 S(omega_e)) I), each product summed over k = 0, 1, 2 with fused multiply-adds:
    # bit for bit the 3x3 matrix products the gain table's A(x) was built with before (BLAS).
    w0, w1, w2 = omega_e[0], omega_e[1], omega_e[2]
    S = ((0.0, -w2, w1), (w2, 0.0, -w0), (-w1, w0, 0.0))
    for i in range(3):
        t0 = 0.0
        t1 = 0.0
        t2 = 0.0
        for k in range(3):
            t0 = fma(I_inv[i, k], S[k][0], t0)
            t1 = fma(I_inv[i, k], S[k][1], t1)
            t2 = fma(I_inv[i, k], S[k][2], t2)
        for j in range(3):
            acc = fma(t0, I[0, j], 0.0)
            acc = fma(t1, I[1, j], acc)
            acc = fma(t2, I[2, j], acc)
            A[3 + i, 3 + j] = -acc
        for j in range(3):
            B[3 + i, j] = I_inv[i, j]


@njit(cache=True)
def sdc_A(sigma: np.ndarray, omega_e: np.ndarray, I: np.ndarray, I_inv: np.ndarray) -> np.ndarray:
    """State-dependent coefficient matrix ``A(x)`` of paper eq. 22 (6x6), from :func:`fill_sdc`."""
    A = np.empty((6, 6))
    fill_sdc(sigma, omega_e, I, I_inv, A, np.empty((6, 3)))
    return A


@njit(cache=True)
def sdc_B(I_inv: np.ndarray) -> np.ndarray:
    """Input matrix ``B = [0; I^-1]`` of paper eq. 22 (6x3), from :func:`fill_sdc`."""
    B = np.empty((6, 3))
    fill_sdc(np.zeros(3), np.zeros(3), np.eye(3), I_inv, np.empty((6, 6)), B)  # B needs only I^-1
    return B


@njit(cache=True, inline="always")
def feedforward_torque(omega_e, w, I: np.ndarray):
    """Torque that turns the virtual input into the applied one, ``tau = u + this`` (N m).

    ``S(omega_e) I w + S(w) I omega_e + S(w) I w - I S(omega_e) w`` (docs/model.md §M4), with the
    controller's inertia ``I``. Returns a tuple.
    """
    Iw = mat_vec(I, w)
    a = cross(omega_e, Iw)
    b = cross(w, mat_vec(I, omega_e))
    c = cross(w, Iw)
    d = mat_vec(I, cross(omega_e, w))
    return (a[0] + b[0] + c[0] - d[0], a[1] + b[1] + c[1] - d[1], a[2] + b[2] + c[2] - d[2])


@njit(cache=True, no_cpython_wrapper=True, no_cfunc_wrapper=True)
def gyroscopic_jacobian(I: np.ndarray, u, out: np.ndarray) -> None:
    """``d(u x I u) / du = S(u) I - S(I u)`` (3x3) into ``out``: the gyroscopic term's Jacobian, of the
    plant (``I_t``, ``u = omega_ib``) and of the feedforward's ``S(w) I w`` (``I``, ``u = w``)."""
    Iu = mat_vec(I, u)
    Su = ((0.0, -u[2], u[1]), (u[2], 0.0, -u[0]), (-u[1], u[0], 0.0))
    SIu = ((0.0, -Iu[2], Iu[1]), (Iu[2], 0.0, -Iu[0]), (-Iu[1], Iu[0], 0.0))
    for i in range(3):
        for j in range(3):
            out[i, j] = Su[i][0] * I[0, j] + Su[i][1] * I[1, j] + Su[i][2] * I[2, j] - SIu[i][j]


@njit(cache=True)
def torque_law(K: np.ndarray, sigma: np.ndarray, omega_e: np.ndarray, I: np.ndarray, n: float) -> np.ndarray:
    """Torque ``tau`` (N m) of the control law for the gain ``K`` (3x6) at ``x = [sigma, omega_e]``.

    ``tau = -K x + S(omega_e) I w + S(w) I omega_e + S(w) I w - I S(omega_e) w``
    (docs/model.md §M4), with the controller's inertia ``I``. A plain-array
    form for tests and analysis; the kernel's law is
    :func:`sdre_cli.core.controllers.applied_torque`.
    """
    ff = feedforward_torque(omega_e, orbit_rate_body(sigma, n), I)
    tau = np.empty(3)
    for i in range(3):
        acc = ff[i]
        for j in range(3):
            acc -= K[i, j] * sigma[j] + K[i, 3 + j] * omega_e[j]
        tau[i] = acc
    return tau


@njit(cache=True, inline="always")
def error_dynamics(sigma, omega_e, tau, tau_dist, I_t: np.ndarray, I_t_inv: np.ndarray, n: float):
    """Truth-plant derivatives ``(sigma_dot, omegadot_e)`` in error coordinates, as tuples.

    Parameters
    ----------
    sigma : 3-vector
        MRP of body relative to orbit frame.
    omega_e : 3-vector
        ``omega_ob^b`` (rad/s).
    tau : 3-vector
        Applied control torque (N m).
    tau_dist : 3-vector
        External disturbance torque (N m), added to ``tau`` in the truth plant only.
    I_t, I_t_inv : ndarray, shape (3, 3)
        True inertia (kg m^2) and its inverse.
    n : float
        Orbit mean motion (rad/s).

    Returns
    -------
    sigma_dot : tuple
        Paper eq. 9, ``G(sigma) omega_e`` (1/s).
    omegadot_e : tuple
        Model-notes correction 2:
        ``I_t^-1 (tau + tau_dist - omega_ib x I_t omega_ib) + omega_e x w`` (rad/s^2).
    """
    w = orbit_rate_body(sigma, n)
    omega_ib = (omega_e[0] + w[0], omega_e[1] + w[1], omega_e[2] + w[2])
    gyro = cross(omega_ib, mat_vec(I_t, omega_ib))
    # tau + tau_dist first: with a zero disturbance this is exactly tau, so the
    # numbers of a disturbance-free run stay bit for bit those without the input.
    total = (tau[0] + tau_dist[0], tau[1] + tau_dist[1], tau[2] + tau_dist[2])
    wdot_ib = mat_vec(I_t_inv, (total[0] - gyro[0], total[1] - gyro[1], total[2] - gyro[2]))
    t = cross(omega_e, w)
    return mrp_kinematics(sigma, omega_e), (wdot_ib[0] + t[0], wdot_ib[1] + t[1], wdot_ib[2] + t[2])
