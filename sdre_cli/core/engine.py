"""Compiled closed-loop integrator: one Dormand-Prince 5(4) kernel that a control law
and the plant's disturbances plug into.

The state integrated is ``y = [sigma (3), omega_e (3, rad/s), J, E, E2]`` where ``J``
accumulates the quadratic cost of paper eq. 18, ``E`` the effort
``integral ||tau|| dt`` (N m s) and ``E2`` the torque's square ``integral ||tau||^2 dt``
(N^2 m^2 s, for ``rms_torque_Nm``). The method is Dormand-Prince 5(4) with error
control on ``sigma`` and ``omega_e`` (the two quadratures ride along without
steering the step) and its 4th-order dense output for the output samples.

Shadow-set switching happens inside the integration: after every accepted step
with ``|sigma| > 1`` the state jumps to the shadow set, and the controller always
sees ``|sigma| <= 1``.

The kernel takes a few parameter packs (module-level ``namedtuple``s):
:class:`Plant` (truth inertia, orbit rate, disturbance model),
:class:`~sdre_cli.core.controllers.ControlLaw` with its state array,
:class:`StepControl` (tolerances and limits) and :class:`Samples` (output times
and arrays). The control law and the disturbance are *model codes with parameter
packs*: an integer ``kind`` selects the model inside the compiled code, and every
pack has the same numba type for every model. Jitted functions passed as
first-class arguments would look more general, but numba specialises a function
on the dispatcher type of every function argument: each controller would compile
the whole kernel again and cache it separately, and a call through a first-class
function cannot be inlined. With codes and packs there is one cached compile
for all the laws of a variant (two: :class:`~sdre_cli.core.controllers.PlainLaw`
packs, and every other law), no specialisation per controller, and the law is
inlined into the right-hand side and the output samples.

The integrator is split into named pieces: :func:`initial_step` (Hairer's
selection), :func:`dp5_step` (stages, solution, error norm), :func:`emit_samples`
(dense output) and the loop :func:`integrate`, all compiled with
:data:`~sdre_cli.core.jit.kernel_jit` (no reference counting: they allocate
nothing; :func:`simulate_kernel` allocates the buffers). The law is evaluated in two
places only, each compiled once: :func:`closed_loop_stages` holds the right-hand side,
for the six stages of a step and for the single derivatives (the initial step's, and
after an advance that changed the law), and :func:`sample_torques` the torque of the
output samples, for a step's samples, the initial one and a hold boundary's. Each loops
inside over its stages or samples, so a run calls them about once a step: called once per
evaluation they received every array of the law's packs as separate arguments (about
250 words, the CARE workspace included) at each of a run's 700 evaluations and 3,001
samples, which cost a fifth of a table run. The law's code is written out in those two
loops, not in an inlined function of its own: numba's inliner copies an inlined
function's IR at a cost of its blocks times its variables, and the outermost function
of an inlined tree is the largest (the former layout, with two inlined copies of each
path, cost the first, uncached compile about 20 s a copy).
:func:`closed_loop_rhs` and :func:`sample_torque_at` wrap them for callers outside the
kernel (:mod:`sdre_cli.core.linear`).

The control law's state advances (:func:`~sdre_cli.core.controllers.advance`)
only where the solution is committed: at the initial state, then after every
accepted step at each output sample it produced (in time order) and at its end,
never on a rejected step or an intermediate stage. When an advance reports that
the law changed, the derivative at the step's end (FSAL) is evaluated again.

A law that cannot compute its gain (an online SDRE solve that did not converge,
docs/model.md §M12) marks its state failed; the loop then stops with
``STATUS_LAW_FAILED`` (:func:`~sdre_cli.core.controllers.law_failed`).

A sampled law (``law.hold_period > 0``, docs/model.md §M11) holds its command
between the boundaries ``t0 + k hold_period``: no step crosses one (a step that
would is cut to end on it), and after the step that lands on it the law
recomputes the held command (``advance`` with ``at_boundary``), the FSAL
derivative is evaluated again, and an output sample at the boundary stores the
new held torque. A boundary at the horizon's end opens no interval: the step
still ends on it, but the law recomputes nothing there, and the sample at ``T``
stores the torque held over the last interval, the one it closes (the plant
never feels a command computed at ``T``). A continuous law never takes these
branches.

The equations come from :mod:`sdre_cli.core.dynamics`, the laws from
:mod:`sdre_cli.core.controllers` and the disturbances from
:mod:`sdre_cli.core.disturbances`; this module only integrates.
"""

from __future__ import annotations

import math
from collections import namedtuple

import numpy as np
from numba import njit

from sdre_cli.core.attitude import shadow_set
from sdre_cli.core.controllers import (
    KERNEL_VARIANTS,
    ControlLaw,
    advance,
    applied_torque,
    constant_gain_law,
    initial_law_state,
    interp_cache,
    law_failed,
    law_workspace,
)
from sdre_cli.core.disturbances import DISTURBANCE_KINDS, NO_DISTURBANCE, disturbance_torque
from sdre_cli.core.dynamics import error_dynamics
from sdre_cli.core.jit import inner_jit, kernel_jit
from sdre_cli.core.metrics import sample_metrics, start_sample_metrics
from sdre_cli.core.samples import N_CONTROLLED, ROWS_STORED, emit_samples, make_samples, sample_torques
from sdre_cli.core.samples import Samples as Samples  # re-exported: the kernel's packs live here
from sdre_cli.core.samples import sample_torque_at as sample_torque_at  # re-exported for core.linear

STATUS_OK = 0
STATUS_NONFINITE = 1
STATUS_STEP_UNDERFLOW = 2
STATUS_MAX_STEPS = 3
STATUS_DIVERGED = 4
STATUS_LAW_FAILED = 5

STATUS_REASONS = {
    STATUS_OK: "",
    STATUS_NONFINITE: "non-finite state or error estimate",
    STATUS_STEP_UNDERFLOW: "step size underflow",
    STATUS_MAX_STEPS: "maximum number of integration steps reached",
    STATUS_DIVERGED: "diverged: |omega_e| exceeded the limit",
    STATUS_LAW_FAILED: "the control law failed",
}
"""Human-readable reason of each kernel status code."""

# Dormand-Prince 5(4) tableau, as in scipy.integrate.RK45: the nodes c_s and the
# Runge-Kutta matrix a_sm of the 7 stages, whose last row is the 5th-order
# solution weights b_m (the 7th stage is the derivative at the new point: FSAL);
# and the weights of the error estimate (5th minus embedded 4th order). The dense output's
# coefficients are in sdre_cli.core.samples.
SOLUTION_WEIGHTS = np.array([35 / 384, 0.0, 500 / 1113, 125 / 192, -2187 / 6784, 11 / 84])
STAGE_NODES = np.array([0.0, 1 / 5, 3 / 10, 4 / 5, 8 / 9, 1.0, 1.0])
STAGE_COEFFS = np.array(
    [
        [0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        [1 / 5, 0.0, 0.0, 0.0, 0.0, 0.0],
        [3 / 40, 9 / 40, 0.0, 0.0, 0.0, 0.0],
        [44 / 45, -56 / 15, 32 / 9, 0.0, 0.0, 0.0],
        [19372 / 6561, -25360 / 2187, 64448 / 6561, -212 / 729, 0.0, 0.0],
        [9017 / 3168, -355 / 33, 46732 / 5247, 49 / 176, -5103 / 18656, 0.0],
        SOLUTION_WEIGHTS,
    ]
)
ERROR_WEIGHTS = np.array([-71 / 57600, 0.0, 71 / 16695, -71 / 1920, 17253 / 339200, -22 / 525, 1 / 40])

N_STATE = 9
"""Length of ``y``: sigma, omega_e, J, E, E2."""

MIN_STEP_S = 1e-10
"""Smallest step (s) before a run fails with a step-size underflow."""

Plant = namedtuple("Plant", ["I_t", "I_t_inv", "n", "disturbance_kind", "disturbance_params"])
Plant.__doc__ = """Parameter pack of the truth plant.

Attributes
----------
I_t, I_t_inv : ndarray, shape (3, 3)
    True inertia (kg m^2) and its inverse.
n : float
    Orbit mean motion (rad/s).
disturbance_kind : int
    Disturbance code (:data:`sdre_cli.core.disturbances.DISTURBANCE_KINDS`).
disturbance_params : ndarray, shape (k,)
    The disturbance model's parameters (empty for ``NO_DISTURBANCE``).
"""

StepControl = namedtuple("StepControl", ["rtol", "atol_sigma", "atol_omega", "max_steps", "omega_limit"])
StepControl.__doc__ = """Integrator settings: relative tolerance, absolute tolerances of sigma (-) and
omega_e (rad/s), the most steps (accepted + rejected), and the ``|omega_e|`` (rad/s)
above which a run has diverged."""

IntegratorWork = namedtuple(
    "IntegratorWork", ["y", "f", "y_stage", "y_new", "stage_derivs", "err", "dense_coeffs", "f_probe", "atol"]
)


@njit(cache=True)
def _inverse(M: np.ndarray) -> np.ndarray:
    # The inverse the kernel always used (numba's LAPACK call, not numpy's), so
    # a run's numbers do not depend on where the pack was built.
    return np.linalg.inv(M)


def make_plant(
    I_t: np.ndarray, n: float, disturbance_kind: int = NO_DISTURBANCE, disturbance_params: np.ndarray | None = None
) -> Plant:
    """The truth plant's pack: true inertia ``I_t`` (kg m^2), mean motion ``n`` (rad/s), disturbance model."""
    if disturbance_kind not in DISTURBANCE_KINDS:
        raise ValueError(f"make_plant: unknown disturbance code {disturbance_kind}")
    I_t = np.ascontiguousarray(I_t, dtype=float)
    params = np.zeros(0) if disturbance_params is None else np.ascontiguousarray(disturbance_params, dtype=float)
    return Plant(I_t, _inverse(I_t), float(n), int(disturbance_kind), params)


def set_plant_inertia(plant: Plant, I_t: np.ndarray) -> None:
    """Write the true inertia ``I_t`` (kg m^2) and its inverse into ``plant`` (a :func:`make_plant`
    pack) in place, as :func:`make_plant` computes them: for a runner that passes one pack run after run."""
    plant.I_t[:] = I_t
    plant.I_t_inv[:] = _inverse(plant.I_t)


def make_step_control(
    rtol: float, atol_sigma: float, atol_omega: float, max_steps: int, omega_limit: float
) -> StepControl:
    """:class:`StepControl` with the numba types the compiled kernel expects."""
    return StepControl(float(rtol), float(atol_sigma), float(atol_omega), int(max_steps), float(omega_limit))


@inner_jit
def closed_loop_stages(
    t: float, h: float, n_stages: int, y: np.ndarray, dy: np.ndarray, plant, law, law_state, law_work, work
) -> None:
    """The closed loop's right-hand side, every evaluation of it the kernel makes (one compiled copy).

    The derivative of ``y = [sigma, omega_e, J, E, E2]`` at time ``t`` (s) is the truth plant
    (docs/model.md §M2) under the law's applied torque and the plant's disturbance; ``J``
    integrates the law's cost rate (paper eq. 18), ``E`` the norm of the applied torque and
    ``E2`` its square.

    ``n_stages`` 0: the derivative at ``(t, y)`` into ``dy``; ``h`` and ``work`` unused.
    ``n_stages`` 6: stages 1 to 6 of the Dormand-Prince step of size ``h`` (s) from ``(t, y)``
    into ``work.stage_derivs`` (whose row 0 holds the derivative at ``(t, y)``), through
    ``work.y_stage`` and ``work.y_new`` (the 5th-order solution); ``dy`` unused.
    """
    stage_derivs = work.stage_derivs
    for s in range(0 if n_stages == 0 else 1, n_stages + 1):
        if s == 0:
            t_s, y_s, dy_s = t, y, dy
        else:
            y_s = work.y_new if s == 6 else work.y_stage
            for i in range(N_STATE):
                acc = 0.0
                for m in range(s):
                    acc += STAGE_COEFFS[s, m] * stage_derivs[m, i]
                y_s[i] = y[i] + h * acc
            t_s, dy_s = t + STAGE_NODES[s] * h, stage_derivs[s]
        # The derivative is written out here, not in an inlined function: numba's inliner copies an
        # inlined function's IR at a cost of its blocks times its variables, the outermost the most.
        sigma = (y_s[0], y_s[1], y_s[2])
        omega_e = (y_s[3], y_s[4], y_s[5])
        tau, _, cost_rate = applied_torque(law, law_state, t_s, sigma, omega_e, law_work)
        tau_dist = disturbance_torque(plant, t_s, sigma, omega_e)
        sigma_dot, omegadot_e = error_dynamics(sigma, omega_e, tau, tau_dist, plant.I_t, plant.I_t_inv, plant.n)
        for i in range(3):
            dy_s[i] = sigma_dot[i]
            dy_s[3 + i] = omegadot_e[i]
        dy_s[6] = cost_rate
        tau2 = tau[0] ** 2 + tau[1] ** 2 + tau[2] ** 2
        dy_s[7] = math.sqrt(tau2)
        dy_s[8] = tau2


@kernel_jit
def closed_loop_rhs(t: float, y: np.ndarray, plant, law, law_state, law_work, dy: np.ndarray) -> None:
    """The closed loop's derivative at ``(t, y)`` into ``dy`` (:func:`closed_loop_stages` with no
    stage), for callers outside the kernel (:mod:`sdre_cli.core.linear`)."""
    closed_loop_stages(t, 0.0, 0, y, dy, plant, law, law_state, law_work, _no_stages(dy))


@njit(cache=True, inline="always")
def error_norm(err: np.ndarray, y: np.ndarray, y_new: np.ndarray, rtol: float, atol: np.ndarray) -> float:
    """RMS of the error estimate over sigma and omega_e, each scaled by ``atol + rtol max(|y|, |y_new|)``."""
    acc = 0.0
    for i in range(N_CONTROLLED):
        scale = atol[i] + rtol * max(abs(y[i]), abs(y_new[i]))
        acc += (err[i] / scale) ** 2
    return math.sqrt(acc / 6.0)


@njit(cache=True)
def integrator_work(steps) -> IntegratorWork:
    """Buffers of one run; ``atol`` holds the absolute tolerance of each controlled component."""
    atol = np.empty(N_CONTROLLED)
    atol[0:3] = steps.atol_sigma
    atol[3:6] = steps.atol_omega
    return IntegratorWork(
        np.zeros(N_STATE),
        np.empty(N_STATE),
        np.empty(N_STATE),
        np.empty(N_STATE),
        np.zeros((7, N_STATE)),
        np.empty(N_STATE),
        np.empty((N_CONTROLLED, 4)),
        np.empty(N_STATE),
        atol,
    )


@njit(cache=True, inline="always")
def _no_stages(dy: np.ndarray) -> IntegratorWork:
    # An IntegratorWork of the kernel's numba type on ``dy`` alone, allocating nothing: for
    # closed_loop_stages without stages, which reads none of it.
    row = dy.reshape((1, dy.shape[0]))
    return IntegratorWork(dy, dy, dy, dy, row, dy, row, dy, dy)


@inner_jit
def initial_step(t: float, t_final: float, plant, law, law_state, law_work, rtol: float, work) -> float:
    """First step size (s), as in Hairer, Norsett & Wanner (scipy's ``select_initial_step``).

    Evaluates ``work.f``, the derivative at ``(t, work.y)``, and one probe of the
    right-hand side at ``t + h0`` (not a committed point: no law advance).
    """
    y, f, y_stage, f_probe, atol = work.y, work.f, work.y_stage, work.f_probe, work.atol
    no_stage = np.int64(0)  # not the literal 0: closed_loop_stages would compile once more for Literal[int](0)
    closed_loop_stages(t, 0.0, no_stage, y, f, plant, law, law_state, law_work, work)
    d0 = 0.0
    d1 = 0.0
    for i in range(N_CONTROLLED):
        scale = atol[i] + rtol * abs(y[i])
        d0 += (y[i] / scale) ** 2
        d1 += (f[i] / scale) ** 2
    d0 = math.sqrt(d0 / 6.0)
    d1 = math.sqrt(d1 / 6.0)
    h0 = 1e-6 if (d0 < 1e-5 or d1 < 1e-5) else 0.01 * d0 / d1
    for i in range(N_STATE):
        y_stage[i] = y[i] + h0 * f[i]
    closed_loop_stages(t + h0, 0.0, no_stage, y_stage, f_probe, plant, law, law_state, law_work, work)
    d2 = 0.0
    for i in range(N_CONTROLLED):
        scale = atol[i] + rtol * abs(y[i])
        d2 += ((f_probe[i] - f[i]) / scale) ** 2
    d2 = math.sqrt(d2 / 6.0) / h0
    if d1 <= 1e-15 and d2 <= 1e-15:
        h1 = max(1e-6, h0 * 1e-3)
    else:
        h1 = (0.01 / max(d1, d2)) ** 0.2
    return min(100.0 * h0, h1, t_final - t)


@inner_jit
def dp5_step(t: float, h: float, plant, law, law_state, law_work, rtol: float, work) -> float:
    """One Dormand-Prince 5(4) step of size ``h`` (s) from ``(t, work.y)``; returns the error norm.

    Fills ``work.stage_derivs`` (the 7 stage derivatives; the first is
    ``work.f``, the last the derivative at the new point: FSAL), ``work.y_new``
    (the 5th-order solution) and ``work.err``. The law's state is not advanced:
    the step may yet be rejected.
    """
    y, y_new, err, stage_derivs = work.y, work.y_new, work.err, work.stage_derivs
    for i in range(N_STATE):
        stage_derivs[0, i] = work.f[i]
    closed_loop_stages(t, h, np.int64(6), y, work.f, plant, law, law_state, law_work, work)
    for i in range(N_STATE):
        acc = 0.0
        for m in range(7):
            acc += ERROR_WEIGHTS[m] * stage_derivs[m, i]
        err[i] = h * acc
    return error_norm(err, y, y_new, rtol, work.atol)


@inner_jit
def integrate(x0, plant, law, law_state, steps, samples, metrics, law_work, work) -> tuple:
    """The integration loop of :func:`simulate_kernel`, on buffers it allocated."""
    t_out = samples.t
    n_out = t_out.shape[0]
    rtol = steps.rtol
    y, f, y_new, stage_derivs = work.y, work.f, work.y_new, work.stage_derivs
    sigma0 = shadow_set(x0[0:3])
    for i in range(3):
        y[i] = sigma0[i]
        y[3 + i] = x0[3 + i]
    t = t_out[0]
    t_final = t_out[n_out - 1]

    # The initial state is committed (sample 0) before the law is first evaluated;
    # for a sampled law it is the first hold boundary (docs/model.md §M11).
    hold = law.hold_period > 0.0
    advance(law, law_state, t, y[0:3], y[3:6], law_work, hold)
    h = initial_step(t, t_final, plant, law, law_state, law_work, rtol, work)
    for i in range(3):
        samples.sigma[0, i] = y[i]
        samples.omega_e[0, i] = y[3 + i]
    start_sample_metrics(metrics)
    # np.int64, not the literals: sample_torques would compile once more for each Literal[int].
    stored = np.int64(ROWS_STORED)
    sample_torques(np.int64(0), np.int64(1), stored, law, law_state, law_work, samples, metrics, -math.inf, 0.0)
    j = np.int64(1)  # not the literal 1: emit_samples would compile once more for Literal[int](1)
    t0 = t
    k_hold = 1  # index of the next hold boundary t0 + k_hold * hold_period

    status = STATUS_OK
    n_steps = 0
    n_rejected = 0
    while j < n_out:
        if law_failed(law, law_state):
            # The law could not compute a gain (an online SDRE solve that did not converge).
            status = STATUS_LAW_FAILED
            break
        if n_steps + n_rejected >= steps.max_steps:
            status = STATUS_MAX_STEPS
            break
        if h < MIN_STEP_S:
            status = STATUS_STEP_UNDERFLOW
            break
        h = min(h, t_final - t)
        # A sampled law: no step crosses a hold boundary (the torque jumps there).
        at_boundary = False
        landed = False  # the step ends on a hold boundary (at_boundary: and the law recomputes there)
        h_free = h
        t_hold = t_final
        if hold:
            t_hold = t0 + k_hold * law.hold_period
            # The same tolerance as the output samples': a step ending that close to the boundary ends on it,
            # so a sample there is never emitted with the torque held before it.
            if t + h >= t_hold - 1e-9 * h:
                h = t_hold - t
                # A boundary at the horizon's end (within the same tolerance) opens no interval: the
                # command recomputed there would act on nothing, so it is not computed, and the
                # sample at T keeps the torque held over the last interval, the one it closes.
                at_boundary = t_hold < t_final - 1e-9 * h
                landed = True
        err_norm = dp5_step(t, h, plant, law, law_state, law_work, rtol, work)
        if not math.isfinite(err_norm):
            n_rejected += 1
            h *= 0.2
            if h < MIN_STEP_S:
                status = STATUS_NONFINITE
                break
            continue
        if err_norm > 1.0:
            n_rejected += 1
            h *= max(0.2, 0.9 * err_norm**-0.2)
            continue

        # Accepted.
        j_first = j
        j = emit_samples(
            t, h, j, law, law_state, law_work, samples, metrics, work, t_hold if at_boundary else -math.inf
        )
        t = t_hold if landed else t + h
        for i in range(N_STATE):
            y[i] = y_new[i]
            f[i] = stage_derivs[6, i]
        n_steps += 1
        stale = False  # f no longer the derivative at (t, y)
        if y[0] ** 2 + y[1] ** 2 + y[2] ** 2 > 1.0:
            sigma_s = shadow_set(y[0:3])
            for i in range(3):
                y[i] = sigma_s[i]
            stale = True
        for k in range(j_first, j):
            stale |= advance(law, law_state, t_out[k], samples.sigma[k], samples.omega_e[k], law_work, False)
        stale |= advance(law, law_state, t, y[0:3], y[3:6], law_work, at_boundary)
        if stale:
            closed_loop_stages(t, 0.0, np.int64(0), y, f, plant, law, law_state, law_work, work)
        if landed:
            k_hold += 1
        if at_boundary:
            # A sample at the boundary stores the torque held from that instant on (the interval it opens).
            if j > j_first and abs(t_out[j - 1] - t) <= 1e-9 * h:
                sample_torques(j - 1, j, stored, law, law_state, law_work, samples, metrics, -math.inf, 0.0)
        if math.sqrt(y[3] ** 2 + y[4] ** 2 + y[5] ** 2) > steps.omega_limit:
            status = STATUS_DIVERGED
            break
        if err_norm == 0.0:
            h *= 10.0
        else:
            h *= min(10.0, 0.9 * err_norm**-0.2)
        if landed:
            # The step was cut short at the boundary: do not let that shrink the next one.
            h = max(h, h_free)
    if status == STATUS_OK and law_failed(law, law_state):
        status = STATUS_LAW_FAILED  # at the last sample
    return status, t, y[6], y[7], y[8], n_steps, n_rejected


# nogil: the kernel touches no Python object, so threads of one process (--backend threads, a small
# study) run their kernels in parallel; the arguments are unboxed and the result boxed under the GIL.
@njit(cache=True, nogil=True)
def simulate_kernel(x0: np.ndarray, plant, law, law_state: np.ndarray, steps, samples, metrics, interp) -> tuple:
    """Integrate one closed-loop run and sample it at ``samples.t`` (s).

    Parameters
    ----------
    x0 : ndarray, shape (6,)
        Initial ``[sigma, omega_e]`` (-, rad/s); ``|sigma| > 1`` is switched to the shadow set.
    plant : Plant
        Truth plant (:func:`make_plant`).
    law : ControlLaw
        Control law (:mod:`sdre_cli.core.controllers`).
    law_state : ndarray
        The law's state (:func:`sdre_cli.core.controllers.initial_law_state`), advanced in place.
    steps : StepControl
        Tolerances and limits (:func:`make_step_control`).
    samples : Samples
        Output times and the arrays to fill (:func:`make_samples`).
    metrics : SampleMetrics
        The running sample metrics to fill (:func:`sdre_cli.core.metrics.sample_metrics`).
    interp : InterpWork
        The gain interpolation's workspace (:func:`sdre_cli.core.controllers.interp_cache`).

    Returns
    -------
    status : int
        One of the ``STATUS_*`` codes.
    t_end : float
        Time reached (s).
    cost_J : float
        Cost of paper eq. 18 accumulated to ``t_end``.
    effort_Nms : float
        ``integral ||tau|| dt`` to ``t_end`` (N m s).
    torque_square : float
        ``integral ||tau||^2 dt`` to ``t_end`` (N^2 m^2 s).
    n_steps, n_rejected : int
        Accepted and rejected steps.
    """
    if samples.keep_torque:
        # A metrics-only run's arrays are scratch, read only up to its last sample (and reused
        # between runs): filling them would cost it 3 %.
        samples.sigma[:, :] = np.nan
        samples.omega_e[:, :] = np.nan
        samples.tau[:, :] = np.nan
        samples.tau_command[:, :] = np.nan
    return integrate(
        x0, plant, law, law_state, steps, samples, metrics, law_workspace(law, interp), integrator_work(steps)
    )


def warm_kernel(variant: str = "plain") -> None:
    """Load (or compile) a variant of the kernel (:data:`~sdre_cli.core.controllers.KERNEL_VARIANTS`)
    with a tiny run on dummy packs: for worker start-up."""
    law = constant_gain_law(np.eye(3), 0.001, 1.0, 1.0, 1.0, np.zeros((3, 6)))
    if variant not in KERNEL_VARIANTS:
        raise ValueError(f"warm_kernel: no kernel variant {variant!r}; known: {', '.join(KERNEL_VARIANTS)}")
    if variant == "full":
        law = ControlLaw(*law)  # any law that is not a PlainLaw has that variant's numba type
    samples = make_samples(np.array([0.0, 1.0]))
    simulate_kernel(
        np.zeros(6),
        make_plant(np.eye(3), 0.001),
        law,
        initial_law_state(law),
        make_step_control(1e-6, 1e-9, 1e-11, 100, 10.0),
        samples,
        sample_metrics(1.0),
        interp_cache(law),
    )
