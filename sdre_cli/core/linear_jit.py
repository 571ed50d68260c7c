"""The closed loop's linearisation at its equilibrium in compiled code (docs/model.md §M14).

:mod:`sdre_cli.core.linear` describes the method; this module is its only implementation:
:func:`linearise_loop`, which the runner calls once per run for the ``cl_`` columns of
``runs.parquet`` (:data:`LINEAR_COLUMNS`) and :func:`sdre_cli.core.linear.linearise` for the
margins. Every derivative is taken of functions the kernel already runs:

- the plant: :func:`sdre_cli.core.dynamics.error_dynamics` with the plant's
  :func:`sdre_cli.core.disturbances.disturbance_torque` (both inlined, a few lines);
- the law (torque, command, gain): the kernel's compiled sample path,
  :func:`sdre_cli.core.engine.sample_torque_at` (called, not inlined: no second copy of the law is
  compiled);
- the feedforward: :func:`sdre_cli.core.dynamics.feedforward_torque` (the torque law's terms but
  the gain's, inlined);
- a gain table's cell slopes: :func:`sdre_cli.core.gain_table.interp_gains`.

The equilibrium is found by the chord method (Newton's steps with one Jacobian, the closed loop's
``d omegadot_e / d sigma`` at the origin by central differences, :func:`_chord_jacobian`): ``x*`` is
a few 1e-4 from the origin at most, so that Jacobian is within about 1e-4 relative of the one at
``x*`` and each step gains about four digits (2 to 4 steps, one evaluation of the closed loop each).
The loop is then linearised once, at ``x*``; a nominal run without disturbance, whose origin is
exact (a zero residual there), takes no step. The functions allocate (numba's reference counting
on): they run once per run, beside a kernel call of ten times their cost.

Compile time: numba optimises and emits the module of every compiled function with the code of all
its callees linked in, so every function compiled on its own whose call tree reaches the kernel's law
compiles the law's code again (about 3.5 s of CPU each; a first version built of small functions
added 64 s to the cold compile). The helpers that reach the law (:func:`_law_at` and its callers) are
therefore ``inline="always"``, each called from one site (loops instead of repeated calls: every
inlined copy is compiled), and :func:`linearise_loop` is the one compiled function that links the law;
the helpers that do not (the plant, the table's slopes, the hold, the pole figures) are compiled on
their own, once each. README, Speed, has the cold compile this adds.
"""

from __future__ import annotations

import cmath
import math

import numpy as np
from numba import njit
from numba.extending import overload

from sdre_cli.core.controllers import (
    ADVANCE_PROBE,
    GAIN_TABLE,
    ONLINE_SDRE,
    ONLINE_STATE_SIZE,
    PROBE_STATE_SIZE,
    ControlLaw,
    law_workspace,
    plain_law_type,
)
from sdre_cli.core.disturbances import disturbance_torque
from sdre_cli.core.dynamics import error_dynamics, feedforward_torque, orbit_rate_body
from sdre_cli.core.engine import Samples, sample_torque_at
from sdre_cli.core.gain_table import interp_gains
from sdre_cli.core.metrics import ACC_SIZE, SampleMetrics

FD_STEP = 1e-3
"""First step of the central differences (``sigma`` dimensionless, ``omega_e`` in rad/s), halved once
for Richardson's extrapolation. ``F`` and the feedforward vary on the scale 1 of ``sigma`` and are
quadratic in ``omega_e``, so the truncation error is about ``h^4 = 1e-12`` relative, and rounding
``1e-16 |F| / h``."""

ONLINE_FD_STEP = 1e-4
"""First step of the central differences of the ``sdre-online`` gain ``K(x)`` (CARE solved to
1e-13 relative residual: a noise of 1e-9 relative in the slope, which ``|x*|`` then multiplies)."""

NODE_TOL = 1e-9
"""A state coordinate within this fraction of its axis's span from a breakpoint counts as on it
(:func:`_table_gain_slopes`): the kink is then closer than any perturbation the linearisation
stands for, and the symmetric slope is the one a central difference sees."""

CHORD_STEP = 1e-6
"""Step of the central differences of the chord method's Jacobian (``sigma``, dimensionless)."""

NEWTON_MAX_ITER = 12
"""Most chord steps of the equilibrium solve (it takes 2 to 4)."""

NEWTON_TOL = 1e-15
"""The equilibrium's solve stops when a step moves ``sigma`` by less than this (4e-15 rad)."""

LIN_OK = 0
LIN_NO_CONVERGENCE = 1
LIN_NONFINITE = 2
LIN_SINGULAR = 3

LIN_STATUS_REASONS = {
    LIN_OK: "",
    LIN_NO_CONVERGENCE: f"no convergence in {NEWTON_MAX_ITER} chord steps",
    LIN_NONFINITE: "a non-finite right-hand side",
    LIN_SINGULAR: "a singular Jacobian",
}
"""Why :func:`linearise_loop` found no equilibrium, by status code."""

LINEAR_COLUMNS = ("cl_slowest_time_constant_s", "cl_min_damping")
"""The figures of :func:`linearise_loop` under their ``runs.parquet`` names."""

# What _evaluate evaluates: a loop variable at its one call site (a literal int argument would compile
# a specialisation per value, and 0 as sample_torque_at's sample index would compile the law again).
_PLANT, _FEEDFORWARD, _GAIN = 0, 1, 2

# Pade approximant of degree 13 of exp (Higham 2005, Table 2.3 and eq. 2.3), with its scaling bound.
_PADE13 = (
    64764752532480000.0,
    32382376266240000.0,
    7771770303897600.0,
    1187353796428800.0,
    129060195264000.0,
    10559470521600.0,
    670442572800.0,
    33522128640.0,
    1323241920.0,
    40840800.0,
    960960.0,
    16380.0,
    182.0,
    1.0,
)
_THETA13 = 5.371920351148152


@njit(cache=True)
def continuous_law(law):
    """``law`` without its hold (``hold_period`` 0): the sampled law computes its command with the
    continuous one (docs/model.md §M11), and the hold is the discretisation's business."""
    return ControlLaw(
        law.kind,
        law.I_c,
        law.n,
        law.weights_q1_q2_r,
        law.breakpoints,
        law.axis_offsets,
        law.grid_gains,
        law.K,
        law.torque_limit,
        0.0,
        law.gain_bound,
        law.feedforward_scale,
    )


@njit(cache=True)
def _scratch(law, interp):
    """The buffers the law's compiled functions need: state, workspace, one output sample, metrics."""
    size = ONLINE_STATE_SIZE if law.kind == ONLINE_SDRE else PROBE_STATE_SIZE if law.kind == ADVANCE_PROBE else 0
    keep = law.hold_period == 0.0  # True (a continuous law), typed as the runtime bool the kernel's packs hold
    samples = Samples(np.zeros(1), np.empty((1, 3)), np.empty((1, 3)), np.empty((1, 3)), np.empty((1, 3)), keep)
    metrics = SampleMetrics(np.zeros(2), np.full(6, -np.inf), np.full(6, np.inf), np.zeros(ACC_SIZE))
    return np.zeros(size), law_workspace(law, interp), samples, metrics


@njit(cache=True, inline="always")
def _law_at(law, ev, x, tau, command, gains):
    """Applied torque, command (N m) and gain (18, row-major) of the law at ``x`` (``|sigma| <= 1``):
    the kernel's compiled sample path (a continuous law's keeps its torque: ``samples.keep_torque``)."""
    state, work, samples, metrics = ev
    if law.kind == ONLINE_SDRE:
        state[:] = 0.0  # a cold solve: the same gain whatever was evaluated before
    sample_torque_at(np.int64(0), (x[0], x[1], x[2]), (x[3], x[4], x[5]), law, state, work, samples, metrics)
    tau[:] = samples.tau[0]
    command[:] = samples.tau_command[0]
    gains[:] = work.gains


@njit(cache=True)
def _plant_at(plant, x, tau, out):
    """``[sigma_dot, omegadot_e]`` of the truth plant at ``x`` under the torque ``tau`` (N m), into ``out``:
    the kernel's right-hand side (:func:`sdre_cli.core.engine.rhs_inline`) without the law."""
    sigma = (x[0], x[1], x[2])
    omega = (x[3], x[4], x[5])
    tau_dist = disturbance_torque(plant, 0.0, sigma, omega)
    sd, wd = error_dynamics(sigma, omega, (tau[0], tau[1], tau[2]), tau_dist, plant.I_t, plant.I_t_inv, plant.n)
    for i in range(3):
        out[i] = sd[i]
        out[3 + i] = wd[i]


@njit(cache=True, inline="always")
def _closed_loop_at(plant, law, ev, x, tau, out):
    """``[sigma_dot, omegadot_e]`` of the closed loop at ``x`` into ``out`` and the torque into ``tau``:
    the kernel's right-hand side, the law's torque on the plant."""
    _law_at(law, ev, x, tau, np.empty(3), np.empty(18))
    _plant_at(plant, x, tau, out)


@njit(cache=True, inline="always")
def _chord_jacobian(plant, law, ev):
    """``d omegadot_e / d sigma`` (3x3) of the closed loop at the origin, by central differences of
    step :data:`CHORD_STEP`: the chord method's fixed Jacobian (any close one converges; at the
    origin the table's kink does not show, ``K(x) x`` having the slope ``K(0)`` on every side)."""
    jac = np.empty((3, 3))
    p = np.zeros(6)
    f = np.empty((2, 6))
    tau = np.empty(3)
    for k in range(3):
        for m in range(2):
            p[:] = 0.0
            p[k] = CHORD_STEP if m == 0 else -CHORD_STEP
            _closed_loop_at(plant, law, ev, p, tau, f[m])
        for i in range(3):
            jac[i, k] = (f[0, 3 + i] - f[1, 3 + i]) / (2.0 * CHORD_STEP)
    return jac


@njit(cache=True, inline="always")
def _evaluate(what, plant, law, ev, x, out):
    """The plant at zero torque (6), the feedforward (3, N m) or the law's gain (18) at ``x``, into ``out``."""
    if what == _PLANT:
        _plant_at(plant, x, np.zeros(3), out)
    elif what == _FEEDFORWARD:
        sigma = (x[0], x[1], x[2])
        ff = feedforward_torque((x[3], x[4], x[5]), orbit_rate_body(sigma, law.n), law.I_c)
        for i in range(3):
            out[i] = ff[i]
    else:
        _law_at(law, ev, x, np.empty(3), np.empty(3), out)


_OFFSETS = (1.0, -1.0, 0.5, -0.5)  # the central differences' points, in steps h


@njit(cache=True, inline="always")
def _jacobian(what, plant, law, ev, x, h, n_out):
    """``d f / dx`` (n_out, 6) of :func:`_evaluate`'s ``what`` by central differences of steps ``h`` and
    ``h/2``, extrapolated (Richardson)."""
    J = np.empty((n_out, 6))
    p = np.empty(6)
    f = np.empty((4, n_out))
    for k in range(6):
        for m in range(4):
            p[:] = x
            p[k] = x[k] + _OFFSETS[m] * h
            _evaluate(what, plant, law, ev, p, f[m])
        for i in range(n_out):
            d1 = (f[0, i] - f[1, i]) / (2.0 * h)
            d2 = (f[2, i] - f[3, i]) / h
            J[i, k] = (4.0 * d2 - d1) / 3.0
    return J


@njit(cache=True)
def _table_gain_slopes(law, ev, x):
    """``dK/dx_k`` (6, 18) of a gain table at ``x``: exact cell slopes, their mean on a breakpoint,
    0 outside the box (docs/model.md §M14)."""
    bp, offsets = law.breakpoints, law.axis_offsets
    slopes = np.zeros((6, 18))
    faces = np.empty((2, 18))
    p = np.empty(6)
    for k in range(6):
        b = bp[offsets[k] : offsets[k + 1]]
        xk = x[k]
        span = NODE_TOL * (b[-1] - b[0])
        if xk < b[0] - span or xk > b[-1] + span:
            continue  # clamped: K does not move with x_k there
        j = -1
        for i in range(b.size):
            if abs(b[i] - xk) <= span:
                j = i
                break
        # The cells whose slope counts: the one holding x_k, or the two beside its breakpoint (a
        # missing one, at the box's edge, counts as slope 0).
        if j < 0:
            first = np.searchsorted(b, xk) - 1  # b[first] < xk < b[first + 1]
            cells, weight = (first, -1), 1.0
        else:
            cells, weight = (j - 1, j), 0.5
        for c in cells:
            if c < 0 or c >= b.size - 1:
                continue
            for side in range(2):
                p[:] = x
                p[k] = b[c + side]
                interp_gains(p, bp, offsets, law.grid_gains, faces[side], ev[1].interp)
            for g in range(18):
                slopes[k, g] += weight * (faces[1, g] - faces[0, g]) / (b[c + 1] - b[c])
    return slopes


@njit(cache=True, inline="always")
def _linear_parts(plant, law, ev, x):
    """``(A, B, K, tau)`` of the loop at the state ``x`` (docs/model.md §M14)."""
    B = np.zeros((6, 3))
    B[3:, :] = plant.I_t_inv
    tau = np.empty(3)
    command = np.empty(3)
    gains = np.empty(18)
    _law_at(law, ev, x, tau, command, gains)
    A = np.empty((6, 6))
    ff = np.empty((3, 6))
    slopes = np.zeros((6, 18))  # a constant gain's (and its test probe's)
    if law.kind == GAIN_TABLE:
        slopes = _table_gain_slopes(law, ev, x)
    # One differencing site for the three (each inlined copy costs the first compile).
    for what in range(3):
        if what == _GAIN and law.kind != ONLINE_SDRE:
            continue
        n_out = 6 if what == _PLANT else 3 if what == _FEEDFORWARD else 18
        h = ONLINE_FD_STEP if what == _GAIN else FD_STEP
        J = _jacobian(what, plant, law, ev, x, h, n_out)
        if what == _PLANT:
            A[:, :] = J
        elif what == _FEEDFORWARD:
            ff[:, :] = J
        else:
            slopes[:, :] = J.T
    K = np.empty((3, 6))
    for i in range(3):
        for k in range(6):
            acc = 0.0
            for j in range(6):
                acc += slopes[k, 6 * i + j] * x[j]
            K[i, k] = gains[6 * i + k] + acc - ff[i, k]
        if abs(command[i]) > law.torque_limit[i]:
            K[i, :] = 0.0  # saturated: the applied torque does not move with the state
    return A, B, K, tau


@njit(cache=True)
def _solve3(M, r):
    """``M^-1 r`` for a 3x3 ``M`` (Gaussian elimination, partial pivoting); NaN when ``M`` is singular."""
    a = M.copy()
    v = r.copy()
    for c in range(3):
        p = c
        for i in range(c + 1, 3):
            if abs(a[i, c]) > abs(a[p, c]):
                p = i
        if not a[p, c] != 0.0:
            return np.full(3, np.nan)
        if p != c:
            for j in range(3):
                a[c, j], a[p, j] = a[p, j], a[c, j]
            v[c], v[p] = v[p], v[c]
        for i in range(c + 1, 3):
            f = a[i, c] / a[c, c]
            for j in range(c, 3):
                a[i, j] -= f * a[c, j]
            v[i] -= f * v[c]
    out = np.empty(3)
    for i in range(2, -1, -1):
        acc = v[i]
        for j in range(i + 1, 3):
            acc -= a[i, j] * out[j]
        out[i] = acc / a[i, i]
    return out


@njit(cache=True)
def linearise_loop(plant, law, interp):
    """The closed loop of ``law`` on ``plant`` linearised at its equilibrium (module docstring), its
    poles and their figures: what the runner stores per run and :mod:`sdre_cli.core.linear` returns.

    The one compiled entry: every helper is inlined into it, so that the kernel's law, which it
    calls (:func:`sdre_cli.core.engine.sample_torque_at`), is linked and optimised once (numba
    optimises each compiled function's module with the code of every callee linked in).

    Parameters
    ----------
    plant : Plant
        The truth plant's pack.
    law : ControlLaw
        The run's law with its actuator; with a hold (``hold_period > 0``) the loop is sampled, and
        the linearisation is of its continuous law (:func:`continuous_law`).
    interp : InterpWork
        The law's interpolation workspace (:func:`sdre_cli.core.controllers.interp_cache`).

    Returns
    -------
    status : int
        ``LIN_OK`` or why the equilibrium was not found (:data:`LIN_STATUS_REASONS`); the poles and
        figures are then NaN.
    x_eq : ndarray, shape (6,)
        ``[sigma*, omega_e*]`` (-, rad/s).
    tau_eq : ndarray, shape (3,)
        Applied torque there (N m).
    A, B, K : ndarray, shapes (6, 6), (6, 3), (3, 6)
        ``dF/dx``, ``dF/dtau`` and ``-dc/dx`` at ``x*``.
    Ad, Bd : ndarray, shapes (6, 6), (6, 3)
        The plant sampled with the hold (:func:`zero_order_hold`); ``A, B`` when continuous.
    poles : ndarray, shape (6,), complex
        Of ``A - B K`` (1/s), or of ``Ad - Bd K`` (``z``) when sampled.
    slowest_time_constant_s, min_damping : float
        :func:`pole_figures` of the poles as ``s`` (:func:`continuous_poles`).
    steps : int
        Chord steps taken.
    """
    period = law.hold_period
    law = _continuous(law)
    ev = _scratch(law, interp)
    x = np.zeros(6)
    f = np.empty(6)
    tau = np.empty(3)
    status = LIN_OK
    steps = 0
    _closed_loop_at(plant, law, ev, x, tau, f)  # the origin's residual
    if not np.all(np.isfinite(f)):
        status = LIN_NONFINITE
    elif np.any(f[3:] != 0.0):  # x* is not the origin (it is in a nominal run without disturbance)
        jac = _chord_jacobian(plant, law, ev)
        while True:
            delta = _solve3(jac, -f[3:])
            if not np.all(np.isfinite(delta)):
                status = LIN_SINGULAR
                break
            if np.max(np.abs(delta)) <= NEWTON_TOL:
                break
            if steps == NEWTON_MAX_ITER:
                status = LIN_NO_CONVERGENCE
                break
            x[:3] += delta
            steps += 1
            _closed_loop_at(plant, law, ev, x, tau, f)
            if not np.all(np.isfinite(f)):
                status = LIN_NONFINITE
                break
    A, B, K, tau = _linear_parts(plant, law, ev, x)
    Ad, Bd = _sampled_plant(law, A, B, period)
    M = Ad - Bd @ K
    if status != LIN_OK or not np.all(np.isfinite(M)):
        return status, x, tau, A, B, K, Ad, Bd, np.full(6, np.nan + 0j), np.nan, np.nan, steps
    poles = np.linalg.eigvals(M.astype(np.complex128))
    slowest, damping = pole_figures(continuous_poles(poles, period))
    return status, x, tau, A, B, K, Ad, Bd, poles, slowest, damping, steps


# What a PlainLaw (never sampled, never online) leaves out, picked by the pack's numba type as in
# sdre_cli.core.controllers: a PlainLaw's linearisation compiles neither the hold's discretisation
# nor, through a ControlLaw copy of the pack, the online CARE and the hold of the "full" law path
# (about half of its cold compile).
def _continuous(law):
    """:func:`continuous_law`; a :class:`~sdre_cli.core.controllers.PlainLaw` itself."""
    return continuous_law(law)


def _same_law(law):
    return law


def _sampled_plant(law, A, B, period_s):
    """``(A, B)`` sampled with the hold (:func:`zero_order_hold`) when ``period_s > 0``, else ``(A, B)``."""
    if period_s > 0.0:
        return zero_order_hold(A, B, period_s)
    return A, B


def _continuous_plant(law, A, B, period_s):
    return A, B


@overload(_continuous, inline="always")
def _continuous_typed(law):
    return _same_law if plain_law_type(law) else _continuous


@overload(_sampled_plant, inline="always")
def _sampled_plant_typed(law, A, B, period_s):
    return _continuous_plant if plain_law_type(law) else _sampled_plant


@njit(cache=True)
def zero_order_hold(A, B, period_s):
    """The plant ``(A, B)`` sampled with a zero-order hold of ``period_s`` (s): ``(Ad, Bd)``.

    ``expm([[A, B], [0, 0]] T) = [[Ad, Bd], [0, I]]`` (Van Loan), the exponential by scaling and
    squaring of the degree-13 Pade approximant (Higham 2005, the method of ``scipy.linalg.expm``
    without its lower degrees for small norms: backward error at the unit roundoff either way).
    """
    n, m = B.shape
    N = n + m
    M = np.zeros((N, N))
    M[:n, :n] = A * period_s
    M[:n, n:] = B * period_s
    norm1 = 0.0
    for j in range(N):
        norm1 = max(norm1, np.sum(np.abs(M[:, j])))
    s = 0
    if norm1 > _THETA13:
        s = int(math.ceil(math.log2(norm1 / _THETA13)))
    M = M / 2.0**s
    b = _PADE13
    eye = np.eye(N)
    M2 = M @ M
    M4 = M2 @ M2
    M6 = M4 @ M2
    U = M @ (M6 @ (b[13] * M6 + b[11] * M4 + b[9] * M2) + b[7] * M6 + b[5] * M4 + b[3] * M2 + b[1] * eye)
    V = M6 @ (b[12] * M6 + b[10] * M4 + b[8] * M2) + b[6] * M6 + b[4] * M4 + b[2] * M2 + b[0] * eye
    E = np.ascontiguousarray(np.linalg.solve(V - U, V + U))
    for _ in range(s):
        E = E @ E
    return E[:n, :n].copy(), E[:n, n:].copy()


@njit(cache=True)
def continuous_poles(p, period_s):
    """Poles as ``s`` (1/s): ``p`` itself when ``period_s`` is 0 (continuous), else a sampled loop's
    ``z`` mapped by ``s = ln(z) / T`` (principal branch; ``z = 0`` gives ``s = -inf``)."""
    if period_s == 0.0:
        return p.copy()
    s = np.empty(p.size, np.complex128)
    for i in range(p.size):
        s[i] = cmath.log(p[i]) / period_s
    return s


@njit(cache=True)
def pole_figures(s):
    """Slowest time constant (s) and least damping ratio of closed-loop poles ``s`` (1/s, complex).

    The time constant of a pole is ``-1 / Re s``; ``inf`` when some pole has ``Re s >= 0`` (the
    loop is not asymptotically stable). The damping ratio is ``-Re s / |s|`` (1 for a real stable
    pole, negative for an unstable one; a pole at ``s = -inf``, a sampled loop's ``z = 0``, has 1).
    """
    slowest = 0.0
    zeta = np.inf
    for i in range(s.size):
        re = s[i].real
        if re >= 0.0:
            slowest = np.inf
        elif slowest < np.inf:
            slowest = max(slowest, -1.0 / re)
        mag = abs(s[i])
        z = 1.0 if math.isinf(mag) else -re / mag if mag > 0.0 else 0.0
        zeta = min(zeta, z)
    return slowest, zeta


def warm_linearisation(variant: str = "plain") -> None:
    """Load (or compile) :func:`linearise_loop` for the laws of a kernel ``variant``
    (:data:`~sdre_cli.core.controllers.KERNEL_VARIANTS`) on dummy packs: for worker start-up,
    beside :func:`sdre_cli.core.engine.warm_kernel` (a cold compile costs about as much again)."""
    from sdre_cli.core.controllers import KERNEL_VARIANTS, ControlLaw, constant_gain_law, interp_cache
    from sdre_cli.core.engine import make_plant

    if variant not in KERNEL_VARIANTS:
        raise ValueError(f"warm_linearisation: no kernel variant {variant!r}; known: {', '.join(KERNEL_VARIANTS)}")
    law = constant_gain_law(np.eye(3), 0.001, 1.0, 1.0, 1.0, np.ones((3, 6)))
    if variant == "full":
        law = ControlLaw(*law)  # as in warm_kernel: any law that is not a PlainLaw has that numba type
    linearise_loop(make_plant(np.eye(3), 0.001), law, interp_cache(law))
