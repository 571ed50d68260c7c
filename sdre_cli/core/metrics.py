"""Per-run metrics of a closed-loop run.

Definitions (all evaluated on the output samples unless noted):

- ``max_torque_Nm``: ``max_k max_i |tau_i(t_k)|`` (N m);
- ``max_torque_norm_Nm``: ``max_k ||tau(t_k)||`` (N m);
- ``settling_time_s``: the earliest sample time ``t_k`` such that the principal
  angle ``4 atan(|sigma|)`` is below the threshold at every sample from ``t_k``
  to the end; 0 if it always is, NaN if the last sample is not below it (s);
- ``final_angle_deg``: principal angle at the last sample (deg);
- ``effort_Nms``: ``integral ||tau|| dt`` over the run, integrated with the state (N m s);
- ``rms_torque_Nm``: ``sqrt(integral ||tau||^2 dt / T)`` over the run's time ``T = t_end - t_0``,
  the integral taken with the state as the effort's (N m); NaN only in rows read from files
  older than schema version 5 (unknown);
- ``cost_J``: ``integral x'Qx + u'Ru dt`` of paper eq. 18 with the case's ``Q`` and
  ``R`` and the virtual input ``u = -K(x) x``, integrated with the state (dimensionless:
  the weights are numbers, not energies, despite the ``J``);
- ``max_command_torque_Nm``: ``max_k max_i |tau_cmd_i(t_k)|`` of the law's command
  before the actuator clip (N m, docs/model.md §M10); equals ``max_torque_Nm``
  without a limit;
- ``saturated_fraction``: fraction of the samples at which some axis is at its
  limit, ``|tau_i| >= limit_i (1 - 1e-12)`` (1); 0 without a limit;
- ``off_grid_fraction``: fraction of the samples whose state ``[sigma_s, omega_e]``
  lies outside the gain table's box (some coordinate beyond its first or last
  breakpoint; there the gain is clamped, docs/model.md §M6) (1); 0 for a law
  without a table (the LQR's gain is the same at every state). NaN only in rows
  read from files older than schema version 3 (unknown).

``max_torque_Nm``, ``max_torque_norm_Nm``, ``effort_Nms`` and ``rms_torque_Nm`` are of the applied
torque, after the clip and, for a sampled law, the held one (§M11). A sample's torque
(applied and command) is the one the plant feels over the interval the sample opens,
or, at the last sample, closes: for a sampled law every torque metric counts only
commands the plant felt, never one recomputed at the horizon's end.

The kernel accumulates them sample by sample (:class:`SampleMetrics`, :func:`add_sample`),
over the good samples (finite MRP and torque); :func:`run_metrics` reads them out. A
metrics-only run skips the torque of the samples it proves change no metric
(:func:`torque_metrics_unchanged`, docs/model.md §M13).
"""

from __future__ import annotations

import functools
import math
from collections import namedtuple

import numpy as np
from numba import njit

METRIC_UNITS = {
    "max_torque_Nm": "N m",
    "max_torque_norm_Nm": "N m",
    "settling_time_s": "s",
    "final_angle_deg": "deg",
    "effort_Nms": "N m s",
    "rms_torque_Nm": "N m",
    "cost_J": "1",
    "max_command_torque_Nm": "N m",
    "saturated_fraction": "1",
    "off_grid_fraction": "1",
}
"""Every metric of a run and its unit (UDUNITS spelling; ``"1"``: dimensionless)."""


SATURATION_RTOL = 1e-12
"""An axis is at its limit when ``|tau_i| >= limit_i (1 - SATURATION_RTOL)``."""

BOUND_MARGIN = 1e-9
"""Relative margin on a torque bound (:func:`torque_metrics_unchanged`): far above the
rounding of the torque it bounds (about 1e-11 relative, docs/model.md §M13)."""

SETTLE_BAND = 1e-9
"""Relative band about the settling threshold's ``|sigma|^2`` inside which a sample's
angle is computed with ``atan`` (:func:`add_sample`); outside it the square decides."""

# Accumulators of SampleMetrics.acc (indices).
ACC_PEAK_ABS = 0  # max_k max_i |tau_i| over the good samples (N m)
ACC_PEAK_NORM = 1  # max_k ||tau|| (N m)
ACC_PEAK_COMMAND = 2  # max_k max_i |tau_cmd_i| (N m)
ACC_SATURATED = 3  # good samples with an axis at its limit
ACC_OFF_GRID = 4  # good samples outside the grid's box
ACC_GOOD = 5  # good samples: finite sigma and torque
ACC_LAST_GOOD = 6  # index of the last good sample, -1: none
ACC_UNSETTLED = 7  # index of the last good sample whose angle is not below the threshold, -1: none
ACC_SETTLED_FROM = 8  # index of the first good sample after it, -1: none yet
ACC_EVALUATED = 9  # samples whose torque was evaluated (a diagnostic)
ACC_SIZE = 10

SampleMetrics = namedtuple("SampleMetrics", ["settle_sigma2", "grid_lo", "grid_hi", "acc"])
SampleMetrics.__doc__ = """The kernel's running sample metrics of one run (:func:`sample_metrics`).

Attributes
----------
settle_sigma2 : ndarray, shape (2,)
    The settling threshold as ``[tan(threshold / 4)^2, threshold (deg)]``: a sample with
    ``|sigma|^2`` clearly below the first is settled, clearly above it is not
    (:data:`SETTLE_BAND`); in between its angle decides.
grid_lo, grid_hi : ndarray, shape (6,)
    The gain grid's box (first and last breakpoint of each axis; omega in rad/s),
    ``-inf, inf`` for a law without a table.
acc : ndarray, shape (ACC_SIZE,)
    The accumulators (``ACC_*``), started by :func:`start_sample_metrics`.
"""


def sample_metrics(threshold_deg: float, grid: tuple[np.ndarray, np.ndarray] | None = None) -> SampleMetrics:
    """A fresh :class:`SampleMetrics` for a settling threshold (deg) and the law's grid.

    ``grid`` is the concatenated breakpoints and axis offsets
    (:func:`sdre_cli.core.gain_table.flatten_breakpoints`) of a gain table law; None: no table.
    """
    if grid is None:
        lo, hi = _NO_BOX
    else:
        breakpoints, offsets = grid
        lo, hi = breakpoints[offsets[:-1]], breakpoints[offsets[1:] - 1]
    return SampleMetrics(_settle_sigma2(float(threshold_deg)), lo, hi, np.zeros(ACC_SIZE))


_NO_BOX = (np.full(6, -np.inf), np.full(6, np.inf))


@functools.lru_cache(maxsize=8)
def _settle_sigma2(threshold_deg: float) -> np.ndarray:
    if threshold_deg <= 0.0:
        s2 = -1.0  # nothing is below
    elif threshold_deg >= 360.0:
        s2 = math.inf  # everything is (|sigma| <= 1: at most 180 deg)
    else:
        s2 = math.tan(math.radians(threshold_deg) / 4.0) ** 2
    return np.array([s2, threshold_deg])


@njit(cache=True, inline="always")
def start_sample_metrics(m) -> None:
    """Reset the accumulators of ``m`` before a run's first sample."""
    acc = m.acc
    for i in range(ACC_SIZE):
        acc[i] = 0.0
    acc[ACC_LAST_GOOD] = -1.0
    acc[ACC_UNSETTLED] = -1.0
    acc[ACC_SETTLED_FROM] = -1.0


@njit(cache=True, inline="always")
def angle_deg(sigma) -> float:
    """Principal angle ``4 atan(|sigma|)`` (deg) of a 3-vector."""
    return math.degrees(4.0 * math.atan(math.sqrt(sigma[0] ** 2 + sigma[1] ** 2 + sigma[2] ** 2)))


@njit(cache=True, inline="always")
def _add_state(m, k: int, sigma, omega_e) -> None:
    # The metrics of a good sample's state: count, off-grid, settling.
    acc, lo, hi = m.acc, m.grid_lo, m.grid_hi
    acc[ACC_GOOD] += 1.0
    acc[ACC_LAST_GOOD] = k
    off = False
    for i in range(3):
        if sigma[i] < lo[i] or sigma[i] > hi[i] or omega_e[i] < lo[3 + i] or omega_e[i] > hi[3 + i]:
            off = True
    if off:
        acc[ACC_OFF_GRID] += 1.0
    s2 = sigma[0] ** 2 + sigma[1] ** 2 + sigma[2] ** 2
    thr2 = m.settle_sigma2[0]
    if s2 < thr2 * (1.0 - SETTLE_BAND):
        below = True
    elif s2 > thr2 * (1.0 + SETTLE_BAND):
        below = False
    else:
        below = angle_deg(sigma) < m.settle_sigma2[1]
    if not below:
        acc[ACC_UNSETTLED] = k
        acc[ACC_SETTLED_FROM] = -1.0
    elif acc[ACC_UNSETTLED] >= 0.0 and acc[ACC_SETTLED_FROM] < 0.0:
        acc[ACC_SETTLED_FROM] = k


@njit(cache=True, inline="always")
def add_sample(m, k: int, sigma, omega_e, tau, command, limit) -> None:
    """Add output sample ``k`` to the running metrics: ``sigma`` (``|sigma| <= 1``), ``omega_e``
    (rad/s), the applied torque ``tau`` and the ``command`` before the clip (N m), the
    actuator ``limit`` (3, N m). A sample with a non-finite MRP or torque is not good and
    counts for nothing."""
    for i in range(3):
        if not (math.isfinite(sigma[i]) and math.isfinite(tau[i])):
            return
    acc = m.acc
    acc[ACC_EVALUATED] += 1.0
    acc[ACC_PEAK_ABS] = max(acc[ACC_PEAK_ABS], abs(tau[0]), abs(tau[1]), abs(tau[2]))
    acc[ACC_PEAK_NORM] = max(acc[ACC_PEAK_NORM], math.sqrt(tau[0] ** 2 + tau[1] ** 2 + tau[2] ** 2))
    saturated = False
    for i in range(3):
        acc[ACC_PEAK_COMMAND] = max(acc[ACC_PEAK_COMMAND], abs(command[i]))
        if abs(tau[i]) >= limit[i] * (1.0 - SATURATION_RTOL):
            saturated = True
    if saturated:
        acc[ACC_SATURATED] += 1.0
    _add_state(m, k, sigma, omega_e)


@njit(cache=True, inline="always")
def torque_metrics_unchanged(m, bound, limit) -> bool:
    """Whether no torque with ``|command_i| <= bound_i`` (N m) can change a torque metric.

    True when, with :data:`BOUND_MARGIN`, every bound is below the axis's saturation level and
    below the peak so far, and their norm below the peak norm: the applied torque
    (``|tau_i| <= |command_i|``) then moves no peak and saturates no axis. False before the
    first sample, for a non-finite bound, and for no bound (``inf``).
    """
    acc = m.acc
    b0 = bound[0] * (1.0 + BOUND_MARGIN)
    b1 = bound[1] * (1.0 + BOUND_MARGIN)
    b2 = bound[2] * (1.0 + BOUND_MARGIN)
    peak = acc[ACC_PEAK_ABS]
    if not (b0 < peak and b1 < peak and b2 < peak):
        return False
    norm = acc[ACC_PEAK_NORM]
    if not b0 * b0 + b1 * b1 + b2 * b2 < norm * norm:  # squares: the margin dwarfs their rounding
        return False
    s = 1.0 - SATURATION_RTOL
    return b0 < limit[0] * s and b1 < limit[1] * s and b2 < limit[2] * s


@njit(cache=True, inline="always")
def add_bounded_sample(m, k: int, sigma, omega_e) -> None:
    """Add output sample ``k`` whose torque was not evaluated because
    :func:`torque_metrics_unchanged` proved it changes no torque metric: a good sample,
    counted with its state (its bound was finite, so its MRP and torque are)."""
    _add_state(m, k, sigma, omega_e)


@njit(cache=True, inline="always")
def settled_inside(m, x_bound) -> bool:
    """Whether every state with ``|x_i| <= x_bound_i`` (6; ``[sigma, omega_e]``, either MRP set) is
    inside the grid's box and below the settling threshold (with :data:`SETTLE_BAND`)."""
    lo, hi = m.grid_lo, m.grid_hi
    for i in range(6):
        if not (lo[i] <= -x_bound[i] and x_bound[i] <= hi[i]):
            return False
    s2 = x_bound[0] ** 2 + x_bound[1] ** 2 + x_bound[2] ** 2
    return s2 < m.settle_sigma2[0] * (1.0 - SETTLE_BAND)


@njit(cache=True, inline="always")
def add_quiet_sample(m, k: int) -> None:
    """Add output sample ``k`` of a step proved quiet: its torque changes no metric
    (:func:`torque_metrics_unchanged`) and its state is inside the grid and settled
    (:func:`settled_inside`). What :func:`add_bounded_sample` would do, without looking at it."""
    acc = m.acc
    acc[ACC_GOOD] += 1.0
    acc[ACC_LAST_GOOD] = k
    if acc[ACC_UNSETTLED] >= 0.0 and acc[ACC_SETTLED_FROM] < 0.0:
        acc[ACC_SETTLED_FROM] = k


def run_metrics(
    m: SampleMetrics,
    t: np.ndarray,
    sigma: np.ndarray,
    effort_Nms: float,
    cost_J: float,
    torque_square: float,
    t_end: float,
) -> dict:
    """All metrics of :data:`METRIC_UNITS` of a run, from its kernel's :class:`SampleMetrics`.

    ``t`` (s) and ``sigma`` (``|sigma| <= 1``) are the run's output samples; ``effort_Nms``,
    ``cost_J`` and ``torque_square`` (``integral ||tau||^2 dt``, N^2 m^2 s) the quadratures
    integrated with the state to ``t_end`` (s). Every metric is NaN when no sample is good.
    ``settling_time_s`` is that of the good samples; the caller sets it NaN for a failed run.
    """
    acc = m.acc
    n_good = acc[ACC_GOOD]
    if n_good == 0:
        return {k: math.nan for k in METRIC_UNITS}
    if acc[ACC_UNSETTLED] < 0:
        settle = 0.0
    elif acc[ACC_SETTLED_FROM] < 0:
        settle = math.nan
    else:
        settle = float(t[int(acc[ACC_SETTLED_FROM])])
    s = sigma[int(acc[ACC_LAST_GOOD])].tolist()
    duration = float(t_end) - float(t[0])
    return {
        "max_torque_Nm": float(acc[ACC_PEAK_ABS]),
        "max_torque_norm_Nm": float(acc[ACC_PEAK_NORM]),
        "settling_time_s": settle,
        # principal_angle's formula on floats, in a tenth of numpy's time (libm's atan may differ
        # from numpy's in the last bit)
        "final_angle_deg": math.degrees(4.0 * math.atan(math.sqrt(s[0] ** 2 + s[1] ** 2 + s[2] ** 2))),
        "effort_Nms": float(effort_Nms),
        "rms_torque_Nm": math.sqrt(torque_square / duration) if duration > 0.0 else math.nan,
        "cost_J": float(cost_J),
        "max_command_torque_Nm": float(acc[ACC_PEAK_COMMAND]),
        "saturated_fraction": float(acc[ACC_SATURATED] / n_good),
        "off_grid_fraction": float(acc[ACC_OFF_GRID] / n_good),
    }
