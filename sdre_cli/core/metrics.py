"""Per-run metrics of a closed-loop run.

Definitions (all evaluated on the output samples unless noted):

- ``max_torque_Nm``: ``max_k max_i |tau_i(t_k)|`` (N m);
- ``max_torque_norm_Nm``: ``max_k ||tau(t_k)||`` (N m);
- ``settling_time_s``: the earliest sample time ``t_k`` such that the principal
  angle ``4 atan(|sigma|)`` is below the threshold at every sample from ``t_k``
  to the end; 0 if it always is, NaN if the last sample is not below it (s);
- ``final_angle_deg``: principal angle at the last sample (deg);
- ``effort_Ns``: ``integral ||tau|| dt`` over the run, integrated with the state (N m s);
- ``cost_J``: ``integral x'Qx + u'Ru dt`` of paper eq. 18 with the case's ``Q`` and
  ``R`` and the virtual input ``u = -K(x) x``, integrated with the state.
"""

from __future__ import annotations

import math

import numpy as np

METRIC_UNITS = {
    "max_torque_Nm": "N m",
    "max_torque_norm_Nm": "N m",
    "settling_time_s": "s",
    "final_angle_deg": "deg",
    "effort_Ns": "N m s",
    "cost_J": "-",
}
"""Every metric of a run and its unit."""


def settling_time(t: np.ndarray, angle_deg: np.ndarray, threshold_deg: float) -> float:
    """Earliest sample time after which ``angle_deg`` stays below ``threshold_deg`` (s).

    0 when every sample is below the threshold; NaN when the last one is not.
    """
    above = np.nonzero(~(angle_deg < threshold_deg))[0]
    if above.size == 0:
        return 0.0
    last = int(above[-1])
    if last == len(t) - 1:
        return math.nan
    return float(t[last + 1])


def run_metrics(
    t: np.ndarray, sigma: np.ndarray, tau: np.ndarray, effort_Ns: float, cost_J: float, threshold_deg: float
) -> dict[str, float]:
    """All metrics of :data:`METRIC_UNITS` for one run's samples (see module docstring)."""
    angle_deg = np.degrees(4.0 * np.arctan(np.linalg.norm(sigma, axis=1)))
    return {
        "max_torque_Nm": float(np.max(np.abs(tau))),
        "max_torque_norm_Nm": float(np.max(np.linalg.norm(tau, axis=1))),
        "settling_time_s": settling_time(t, angle_deg, threshold_deg),
        "final_angle_deg": float(angle_deg[-1]),
        "effort_Ns": float(effort_Ns),
        "cost_J": float(cost_J),
    }
