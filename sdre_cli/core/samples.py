"""Output samples of the closed-loop kernel: the dense output of an accepted step, and the torque
and the running metrics at each output sample (docs/model.md §M13).

:func:`sample_torques` is the kernel's one compiled copy of the law's evaluation at the output
samples (:mod:`sdre_cli.core.engine` says why one); :func:`emit_samples` fills a step's samples
from the Dormand-Prince 5(4) dense output of the step and hands them to it.
"""

from __future__ import annotations

import math
from collections import namedtuple

import numpy as np
from numba import njit

from sdre_cli.core.attitude import shadow_set
from sdre_cli.core.controllers import applied_torque, command_bound
from sdre_cli.core.jit import inner_jit, kernel_jit
from sdre_cli.core.metrics import (
    add_bounded_sample,
    add_quiet_sample,
    add_sample,
    settled_inside,
    torque_metrics_unchanged,
)

# The coefficients of the 4th-order dense-output polynomial in theta of the Dormand-Prince 5(4)
# step, as in scipy.integrate.RK45 (7 stages x 4 powers).
DENSE_OUTPUT_COEFFS = np.array(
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

N_CONTROLLED = 6
"""Leading components of ``y`` under error control and dense output: sigma, omega_e."""

Samples = namedtuple("Samples", ["t", "sigma", "omega_e", "tau", "tau_command", "keep_torque"])
Samples.__doc__ = """Output times ``t`` (n,) in s, starting at the initial time, and the arrays
(n, 3) the kernel fills: ``sigma`` (|sigma| <= 1), ``omega_e`` (rad/s), ``tau`` (N m,
the torque the plant felt, after the actuator clip) and ``tau_command`` (N m, the
law's command before the clip, docs/model.md §M10); rows after a failure are NaN.
Every sample stores the torque the plant feels over the interval that the sample opens: at a hold
boundary (§M11) the torque held from that instant on; the sample at the last time ``T`` stores the
one held over the interval it closes.
``keep_torque`` False (a metrics-only run, docs/model.md §M13): the torques are evaluated
only at the samples where they may change a metric, and the arrays are scratch that the
kernel does not clear: they hold this run's samples up to its last emitted one, the torques
only where evaluated, and anything beyond (the metrics do not read them)."""


def make_samples(t: np.ndarray, keep_torque: bool = True) -> Samples:
    """:class:`Samples` at the output times ``t`` (s), with fresh arrays to fill; ``keep_torque``
    False for a metrics-only run (:class:`Samples`)."""
    t = np.ascontiguousarray(t, dtype=float)
    n = len(t)
    return Samples(t, np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 3)), bool(keep_torque))


@njit(cache=True, inline="always")
def _dense(y: np.ndarray, dense_coeffs: np.ndarray, i: int, theta: float) -> float:
    # Component i of the 4th-order dense output at the fraction theta of the step.
    c = dense_coeffs
    return y[i] + theta * (c[i, 0] + theta * (c[i, 1] + theta * (c[i, 2] + theta * c[i, 3])))


ROWS_INTERPOLATED = 0
""":func:`sample_torques`: the rows hold the interpolated state, ``sigma`` in either MRP set."""
ROWS_QUIET = 1
""":func:`sample_torques`: interpolated rows of a step proved quiet (:func:`_quiet_step`)."""
ROWS_STORED = 2
""":func:`sample_torques`: the rows hold the stored state (``sigma`` as given, kept as it is)."""


@inner_jit
def sample_torques(
    j: int, j_end: int, rows: int, law, law_state, law_work, samples, metrics, t_deferred: float, tol: float
) -> None:
    """The applied and command torques of output samples ``j .. j_end - 1`` into ``samples``, in
    order, and the samples into the running ``metrics`` (:mod:`sdre_cli.core.metrics`), from the
    states in their rows of ``samples.sigma`` and ``samples.omega_e`` (rad/s): the kernel's one
    compiled copy of the sample path, for the samples of a step, the initial one and a hold boundary's.

    ``rows`` says what the rows hold (:data:`ROWS_INTERPOLATED`, :data:`ROWS_QUIET`,
    :data:`ROWS_STORED`); an interpolated ``sigma`` is replaced by its set with ``|sigma| <= 1``,
    the stored sample, and the law gets it as interpolated (it takes that set itself, as the
    right-hand side does). A quiet step's samples are counted (:func:`add_quiet_sample`) without
    their torque, and a sample within ``tol`` (s) of ``t_deferred`` (s; ``-inf``: none) gets no
    torque: the caller adds it once the law has recomputed the held command there. In a
    metrics-only run (``samples.keep_torque`` False) a sample whose torque provably changes no
    metric (:func:`~sdre_cli.core.controllers.command_bound`,
    :func:`~sdre_cli.core.metrics.torque_metrics_unchanged`) is counted without evaluating it: its
    ``tau`` is not written.
    """
    sigma_out, omega_out, t_out = samples.sigma, samples.omega_e, samples.t
    for k in range(j, j_end):
        sigma = (sigma_out[k, 0], sigma_out[k, 1], sigma_out[k, 2])
        omega_e = (omega_out[k, 0], omega_out[k, 1], omega_out[k, 2])
        sigma_s = shadow_set(sigma)
        if rows != ROWS_STORED:
            for i in range(3):
                sigma_out[k, i] = sigma_s[i]
        if rows == ROWS_QUIET:
            add_quiet_sample(metrics, k)
            continue
        if not abs(t_out[k] - t_deferred) > tol:
            continue
        # The sample's torque is written out here, not in an inlined function (as the derivative
        # in closed_loop_stages, and for the same reason: the inliner's cost).
        if not samples.keep_torque:
            bound = command_bound(law, sigma_s, omega_e)
            if torque_metrics_unchanged(metrics, bound, law.torque_limit):
                add_bounded_sample(metrics, k, sigma_s, omega_e)
                continue
        tau, cmd, _ = applied_torque(law, law_state, t_out[k], sigma, omega_e, law_work)
        for i in range(3):
            samples.tau[k, i] = tau[i]
            samples.tau_command[k, i] = cmd[i]
        add_sample(metrics, k, sigma_s, omega_e, tau, cmd, law.torque_limit)


@kernel_jit
def sample_torque_at(k: int, sigma, omega_e, law, law_state, law_work, samples, metrics) -> None:
    """:func:`sample_torque` at the state ``(sigma, omega_e)`` as one compiled function, for callers
    outside the kernel (:mod:`sdre_cli.core.linear`); the state goes into row ``k`` of ``samples``."""
    for i in range(3):
        samples.sigma[k, i] = sigma[i]
        samples.omega_e[k, i] = omega_e[i]
    sample_torques(k, k + 1, np.int64(ROWS_STORED), law, law_state, law_work, samples, metrics, -math.inf, 0.0)


@inner_jit
def emit_samples(
    t: float, h: float, j: int, law, law_state, law_work, samples, metrics, work, t_deferred: float
) -> int:
    """Fill the output samples ``j, j+1, ...`` that fall in ``(t, t + h]`` from the dense output.

    Called after the step from ``(t, work.y)`` of size ``h`` (s) was accepted, with
    ``work.stage_derivs`` of that step; every sample sees the law state of the step, the one the
    plant felt (:func:`sample_torques`). A sample at ``t_deferred`` (s, within ``1e-9 h``; a hold
    boundary, else ``-inf``) gets its state only: the caller adds its torque once the law has
    recomputed the held command there. Returns the index of the next sample still to come.
    """
    t_out = samples.t
    n_out = t_out.shape[0]
    t_new = t + h
    j_end = j
    while j_end < n_out and t_out[j_end] <= t_new + 1e-9 * h:
        j_end += 1
    if j_end == j:
        return j
    y, stage_derivs, dense_coeffs = work.y, work.stage_derivs, work.dense_coeffs
    for i in range(N_CONTROLLED):
        for c in range(4):
            acc = 0.0
            for m in range(7):
                acc += stage_derivs[m, i] * DENSE_OUTPUT_COEFFS[m, c]
            dense_coeffs[i, c] = h * acc
    sigma_out, omega_out = samples.sigma, samples.omega_e
    for k in range(j, j_end):
        theta = (t_out[k] - t) / h
        for i in range(3):
            sigma_out[k, i] = _dense(y, dense_coeffs, i, theta)
            omega_out[k, i] = _dense(y, dense_coeffs, 3 + i, theta)
    quiet = not samples.keep_torque and _quiet_step(law, metrics, y, dense_coeffs)
    rows = np.int64(ROWS_QUIET if quiet else ROWS_INTERPOLATED)
    sample_torques(j, j_end, rows, law, law_state, law_work, samples, metrics, t_deferred, 1e-9 * h)
    return j_end


@njit(cache=True, inline="always")
def _quiet_step(law, metrics, y: np.ndarray, dense_coeffs: np.ndarray) -> bool:
    """Whether no output sample of the step can change a metric but by being counted: with
    ``|x_i(theta)| <= |y_i| + sum_c |dense_coeffs[i, c]|`` over the step (``0 < theta <= 1``, with
    a margin for the ``1e-9 h`` tolerance of the last sample), the command's bound changes no torque
    metric and every state is inside the grid and settled (docs/model.md §M13)."""
    x = (
        _dense_bound(y, dense_coeffs, 0),
        _dense_bound(y, dense_coeffs, 1),
        _dense_bound(y, dense_coeffs, 2),
        _dense_bound(y, dense_coeffs, 3),
        _dense_bound(y, dense_coeffs, 4),
        _dense_bound(y, dense_coeffs, 5),
    )
    if not settled_inside(metrics, x):
        return False
    return torque_metrics_unchanged(
        metrics, command_bound(law, (x[0], x[1], x[2]), (x[3], x[4], x[5])), law.torque_limit
    )


@njit(cache=True, inline="always")
def _dense_bound(y: np.ndarray, dense_coeffs: np.ndarray, i: int) -> float:
    # |component i of the dense output| over the step, 0 < theta <= 1 + 1e-9.
    c = dense_coeffs
    return (abs(y[i]) + abs(c[i, 0]) + abs(c[i, 1]) + abs(c[i, 2]) + abs(c[i, 3])) * (1.0 + 1e-8)
