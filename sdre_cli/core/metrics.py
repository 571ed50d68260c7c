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
  ``R`` and the virtual input ``u = -K(x) x``, integrated with the state;
- ``max_command_torque_Nm``: ``max_k max_i |tau_cmd_i(t_k)|`` of the law's command
  before the actuator clip (N m, docs/model.md §M10); equals ``max_torque_Nm``
  without a limit;
- ``saturated_fraction``: fraction of the samples at which some axis is at its
  limit, ``|tau_i| >= limit_i (1 - 1e-12)`` (-); 0 without a limit;
- ``off_grid_fraction``: fraction of the samples whose state ``[sigma_s, omega_e]``
  lies outside the gain table's box (some coordinate beyond its first or last
  breakpoint; there the gain is clamped, docs/model.md §M6) (-); 0 for a law
  without a table (the LQR's gain is the same at every state). NaN only in rows
  read from files older than schema version 3 (unknown).

``max_torque_Nm``, ``max_torque_norm_Nm`` and ``effort_Ns`` are of the applied
torque, after the clip and, for a sampled law, the held one (§M11).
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
    "max_command_torque_Nm": "N m",
    "saturated_fraction": "-",
    "off_grid_fraction": "-",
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


SATURATION_RTOL = 1e-12
"""An axis is at its limit when ``|tau_i| >= limit_i (1 - SATURATION_RTOL)``."""

_NO_LIMIT = np.full(3, np.inf)
_NO_GRID = (np.array([-np.inf, np.inf] * 6), np.arange(0, 14, 2, dtype=np.int64))


@njit(cache=True)
def _sample_metrics(t, angle_deg, threshold_deg, sigma, omega_e, tau, tau_command, limit, breakpoints, offsets):
    # One pass over the samples: the torque peaks, the saturated and the off-grid fractions.
    n = len(t)
    lo = np.empty(6)
    hi = np.empty(6)
    for a in range(6):
        lo[a] = breakpoints[offsets[a]]
        hi[a] = breakpoints[offsets[a + 1] - 1]
    max_abs = 0.0
    max_norm = 0.0
    max_cmd = 0.0
    n_sat = 0
    n_off = 0
    for k in range(n):
        max_abs = max(max_abs, abs(tau[k, 0]), abs(tau[k, 1]), abs(tau[k, 2]))
        max_norm = max(max_norm, math.sqrt(tau[k, 0] ** 2 + tau[k, 1] ** 2 + tau[k, 2] ** 2))
        sat = False
        off = False
        for i in range(3):
            max_cmd = max(max_cmd, abs(tau_command[k, i]))
            if abs(tau[k, i]) >= limit[i] * (1.0 - SATURATION_RTOL):
                sat = True
            if sigma[k, i] < lo[i] or sigma[k, i] > hi[i]:
                off = True
            if omega_e[k, i] < lo[3 + i] or omega_e[k, i] > hi[3 + i]:
                off = True
        n_sat += sat
        n_off += off
    settle = settling_time(t, angle_deg, threshold_deg)
    return max_abs, max_norm, settle, angle_deg[n - 1], max_cmd, n_sat / n, n_off / n


def run_metrics(
    t: np.ndarray,
    sigma: np.ndarray,
    tau: np.ndarray,
    effort_Ns: float,
    cost_J: float,
    threshold_deg: float,
    tau_command: np.ndarray | None = None,
    torque_limit: np.ndarray | None = None,
    omega_e: np.ndarray | None = None,
    grid: tuple[np.ndarray, np.ndarray] | None = None,
) -> dict[str, float]:
    """All metrics of :data:`METRIC_UNITS` for one run's (finite) samples (see module docstring).

    Parameters
    ----------
    t : ndarray, shape (N,)
        Sample times (s).
    sigma, tau : ndarray, shape (N, 3)
        MRP (``|sigma| <= 1``) and applied torque (N m).
    effort_Ns, cost_J : float
        The quadratures integrated with the state (N m s, -).
    threshold_deg : float
        Settling threshold (deg).
    tau_command : ndarray, shape (N, 3), optional
        Command torque before the clip (N m); None: the applied torque (no clip).
    torque_limit : ndarray, shape (3,), optional
        Actuator limit (N m); None: no limit.
    omega_e : ndarray, shape (N, 3), optional
        ``omega_e`` (rad/s), for ``off_grid_fraction`` (needed with ``grid``).
        ``sigma``, ``tau``, ``tau_command`` and ``omega_e`` are C-contiguous float arrays.
    grid : (ndarray, ndarray), optional
        The gain grid's concatenated breakpoints and axis offsets
        (:func:`sdre_cli.core.gain_table.flatten_breakpoints`; omega in rad/s); None: no table.
    """
    angle_deg = np.degrees(principal_angle(sigma))
    max_abs, max_norm, settle, final, max_cmd, saturated, off_grid = _sample_metrics(
        t,
        angle_deg,
        threshold_deg,
        sigma,
        sigma if omega_e is None else omega_e,
        tau,
        tau if tau_command is None else tau_command,
        _NO_LIMIT if torque_limit is None else np.asarray(torque_limit, dtype=float),
        *(_NO_GRID if grid is None else grid),
    )
    return {
        "max_torque_Nm": float(max_abs),
        "max_torque_norm_Nm": float(max_norm),
        "settling_time_s": float(settle),
        "final_angle_deg": float(final),
        "effort_Ns": float(effort_Ns),
        "cost_J": float(cost_J),
        "max_command_torque_Nm": float(max_cmd),
        "saturated_fraction": float(saturated),
        "off_grid_fraction": float(off_grid),
    }
