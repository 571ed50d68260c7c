"""Per-scenario statistics of a Monte Carlo study.

Percentiles are over the runs of a scenario whose status is ``ok``
(numpy's default linear interpolation); a run that never settles counts as an
infinite settling time. A run *meets the requirements* when it
is ok, its ``max_torque_Nm`` is at most ``torque_limit_Nm`` and its
``settling_time_s`` is at most ``settling_time_max_s`` (never for NaN).
The nominal value of a metric is run 0's; a failed run 0 has NaN metrics in
the summary (it has no settling time, not an infinite one).
Failed runs are listed with their reasons by :func:`failed_runs`.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from sdre_cli.study.config import Requirements

STAT_METRICS = ("max_torque_Nm", "settling_time_s", "effort_Ns")
FAILED_COLUMNS = ("case", "level", "run", "reason")


def requirement_flags(runs: pd.DataFrame, req: Requirements) -> pd.DataFrame:
    """Boolean columns ``within_torque_limit``, ``settled_in_time`` and ``meets_requirements``."""
    ok = runs["status"] == "ok"
    torque = ok & (runs["max_torque_Nm"] <= req.torque_limit_Nm)
    settled = ok & (runs["settling_time_s"] <= req.settling_time_max_s)
    return pd.DataFrame(
        {"within_torque_limit": torque, "settled_in_time": settled, "meets_requirements": torque & settled},
        index=runs.index,
    )


def scenario_summary(runs: pd.DataFrame, req: Requirements) -> pd.DataFrame:
    """One row per (case, level), in order of appearance.

    Columns: ``runs``, ``ok``, ``failed``, nominal values (run 0) of
    :data:`STAT_METRICS`, their p50/p95/max over ok runs, and the fractions of
    runs within the torque limit, settled in time, and meeting both.
    """
    flags = requirement_flags(runs, req)
    df = pd.concat([runs, flags], axis=1)
    out = []
    for (case, level), g in df.groupby(["case", "level"], sort=False, observed=True):
        ok = g[g["status"] == "ok"]
        row = {"case": case, "level": level, "runs": len(g), "ok": len(ok), "failed": len(g) - len(ok)}
        nominal = g[g["run"] == 0]
        nominal_ok = len(nominal) > 0 and nominal["status"].iloc[0] == "ok"
        for m in STAT_METRICS:
            # An ok run that never settles counts as an infinite settling time.
            never = np.inf if m == "settling_time_s" else np.nan
            vals = np.nan_to_num(ok[m].to_numpy(dtype=float), nan=never)
            row[f"{m}_nominal"] = float(np.nan_to_num(nominal[m].iloc[0], nan=never)) if nominal_ok else np.nan
            for name, q in (("p50", 50), ("p95", 95)):
                row[f"{m}_{name}"] = _percentile(vals, q)
            row[f"{m}_max"] = float(np.max(vals)) if len(vals) else np.nan
        row["frac_within_torque_limit"] = float(g["within_torque_limit"].mean())
        row["frac_settled_in_time"] = float(g["settled_in_time"].mean())
        row["frac_meets_requirements"] = float(g["meets_requirements"].mean())
        out.append(row)
    return pd.DataFrame(out)


def failed_runs(runs: pd.DataFrame) -> pd.DataFrame:
    """The runs whose status is not ``ok``: columns :data:`FAILED_COLUMNS`, in the order of ``runs``."""
    bad = runs[runs["status"] != "ok"]
    out = bad[list(FAILED_COLUMNS)].reset_index(drop=True)
    out["run"] = out["run"].astype(int)
    out["reason"] = [r if isinstance(r, str) and r else f"status {s}" for r, s in zip(bad["reason"], bad["status"])]
    return out


def _percentile(vals: np.ndarray, q: float) -> float:
    if not len(vals):
        return float("nan")
    with np.errstate(invalid="ignore"):
        p = float(np.percentile(vals, q))
    return float("inf") if np.isnan(p) else p
