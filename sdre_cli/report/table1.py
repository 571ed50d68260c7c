"""Paper Table 1, reproduced from the results.

Comment rule (applied to the nominal runs, run 0):

1. ``"exceeds 0.02 N m"`` when the peak torque ``max_torque_Nm`` exceeds the
   torque limit (the value of ``requirements.torque_limit_Nm``);
2. otherwise ``"low torque but slow"`` when the settling time is more than 3x
   that of the fastest case whose peak torque is within the limit (a case that
   never settles is slow);
3. otherwise ``"normal"``.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

SLOW_FACTOR = 3.0

RULE = (
    "Comment rule, on the nominal run of each case: 'exceeds {limit:g} N m' when its peak torque "
    "max|tau_i| exceeds {limit:g} N m; otherwise 'low torque but slow' when its settling time is more than "
    f"{SLOW_FACTOR:g}x that of the fastest case within the torque limit; otherwise 'normal'."
)


def comments(nominal: pd.DataFrame, limit_Nm: float) -> dict[str, str]:
    """Table 1 comment per case from the nominal runs (columns case, max_torque_Nm, settling_time_s)."""
    exceeds = nominal["max_torque_Nm"] > limit_Nm
    settle = nominal["settling_time_s"].fillna(math.inf)
    within = settle[~exceeds]
    fastest = float(within.min()) if len(within) else math.inf
    out = {}
    for case, ex, st in zip(nominal["case"], exceeds, settle):
        if ex:
            out[case] = f"exceeds {limit_Nm:g} N m"
        elif st > SLOW_FACTOR * fastest:
            out[case] = "low torque but slow"
        else:
            out[case] = "normal"
    return out


def table1(runs: pd.DataFrame, summary: pd.DataFrame, config: dict, limit_Nm: float) -> pd.DataFrame:
    """One row per case: weights, nominal metrics, per-level Monte Carlo p50/p95 and fractions, comment."""
    weights = {c["name"]: c for c in config["cases"]}
    nominal = runs[runs["run"] == 0].drop_duplicates("case")[["case", "max_torque_Nm", "settling_time_s", "effort_Ns"]]
    notes = comments(nominal, limit_Nm)
    rows = []
    for r in nominal.itertuples():
        w = weights.get(r.case, {})
        row = {
            "case": r.case,
            "q1": w.get("q1", np.nan),
            "q2": w.get("q2", np.nan),
            "r": w.get("r", np.nan),
            "nominal peak torque [N m]": r.max_torque_Nm,
            "nominal settling time [s]": r.settling_time_s,
            "nominal effort [N m s]": r.effort_Ns,
        }
        for s in summary[summary["case"] == r.case].itertuples():
            lv = s.level
            row[f"{lv} peak torque p50/p95 [N m]"] = (s.max_torque_Nm_p50, s.max_torque_Nm_p95)
            row[f"{lv} settling p50/p95 [s]"] = (s.settling_time_s_p50, s.settling_time_s_p95)
            row[f"{lv} effort p50/p95 [N m s]"] = (s.effort_Ns_p50, s.effort_Ns_p95)
            row[f"{lv} meeting requirements"] = s.frac_meets_requirements
        row["comment"] = notes[r.case]
        rows.append(row)
    return pd.DataFrame(rows)
