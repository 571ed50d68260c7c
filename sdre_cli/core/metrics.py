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
from numba import njit

from sdre_cli.core.attitude import principal_angle

METRIC_UNITS = {
    "max_torque_Nm": "N m",
    "max_torque_norm_Nm": "N m",
    "settling_time_s": "s",
    "final_angle_deg": "deg",
    "effort_Ns": "N m s",
    "cost_J": "-",
}
"""Every metric of a run and its unit."""


@njit(cache=True)
def settling_time(t: np.ndarray, angle_deg: np.ndarray, threshold_deg: float) -> float:
    """Earliest sample time after which ``angle_deg`` stays below ``threshold_deg`` (s).

    0 when every sample is below the threshold; NaN when the last one is not.
    """
    n = len(t)
    for k in range(n - 1, -1, -1):
        if not angle_deg[k] < threshold_deg:
            return math.nan if k == n - 1 else t[k + 1]
    return 0.0


@njit(cache=True)
def _sample_metrics(t, angle_deg, tau, threshold_deg):
    n = len(t)
    max_abs = 0.0
    max_norm = 0.0
    for k in range(n):
        max_abs = max(max_abs, abs(tau[k, 0]), abs(tau[k, 1]), abs(tau[k, 2]))
        max_norm = max(max_norm, math.sqrt(tau[k, 0] ** 2 + tau[k, 1] ** 2 + tau[k, 2] ** 2))
    return max_abs, max_norm, settling_time(t, angle_deg, threshold_deg), angle_deg[n - 1]


def run_metrics(
    t: np.ndarray, sigma: np.ndarray, tau: np.ndarray, effort_Ns: float, cost_J: float, threshold_deg: float
) -> dict[str, float]:
    """All metrics of :data:`METRIC_UNITS` for one run's (finite) samples (see module docstring)."""
    angle_deg = np.degrees(principal_angle(sigma))
    max_abs, max_norm, settle, final = _sample_metrics(t, angle_deg, tau, threshold_deg)
    return {
        "max_torque_Nm": float(max_abs),
        "max_torque_norm_Nm": float(max_norm),
        "settling_time_s": float(settle),
        "final_angle_deg": float(final),
        "effort_Ns": float(effort_Ns),
        "cost_J": float(cost_J),
    }
