"""Paper Table 1, reproduced from the results.

Comment rule (applied to the nominal runs, run 0), first match wins:

1. ``"exceeds 0.02 N m"`` when the peak torque ``max_torque_Nm`` exceeds the
   torque limit (the value of ``requirements.torque_limit_Nm``);
2. otherwise ``"does not settle"`` when it never settles: its settling time is
   NaN or infinite (the principal angle is not below the threshold at the
   end of the run, or the run failed);
3. otherwise ``"low torque but slow"`` when the settling time is more than 3x
   that of the fastest case whose peak torque is within the limit and which
   settles (among the cases run with the same controller: one row per
   (case, controller));
4. otherwise ``"normal"``.

:func:`table1` appends ``" (run 0 failed)"`` to the comment of a case whose
nominal run failed: its metrics then cover only the samples before the failure. A case
whose run 0 has no row in ``runs.parquet`` keeps its row, with no nominal values and the
comment ``"run 0 missing"``.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from sdre_cli.report.names import distinct
from sdre_cli.report.page import Files, Section, Table, Text
from sdre_cli.report.text import fmt_value, percent
from sdre_cli.study.config import DEFAULT_CONTROLLER, Requirements

SLOW_FACTOR = 3.0

MISSING_NOMINAL = "run 0 missing"
"""The comment of a (case, controller) whose run 0 has no row in ``runs.parquet``: no nominal values."""

RULE = (
    "Comment rule, on the nominal run of each case, first match wins: 'exceeds {limit:g} N m' when its peak "
    "torque max|tau_i| exceeds {limit:g} N m; otherwise 'does not settle' when it never settles (no settling "
    "time within the run, or the run failed); otherwise 'low torque but slow' when its settling time is more than "
    f"{SLOW_FACTOR:g}x that of the fastest case within the torque limit that settles (among the cases run with "
    "the same controller); otherwise 'normal'. "
    "'(run 0 failed)' marks a case whose nominal run failed (metrics up to the failure); "
    f"'{MISSING_NOMINAL}' a case whose nominal run has no row in runs.parquet (no nominal values)."
)


def comments(nominal: pd.DataFrame, limit_Nm: float) -> dict[str, str]:
    """Table 1 comment per case from the nominal runs, by the rule of the module docstring.

    Parameters
    ----------
    nominal : pandas.DataFrame
        One row per case: ``case``, ``max_torque_Nm`` (N m) and ``settling_time_s``
        (s; NaN or inf when the run never settles).
    limit_Nm : float
        The torque limit (N m).

    Returns
    -------
    dict[str, str]
        Case name -> comment.
    """
    exceeds = (nominal["max_torque_Nm"] > limit_Nm).to_numpy()
    settle = nominal["settling_time_s"].to_numpy(dtype=float)
    settles = np.isfinite(settle)
    within = settle[~exceeds & settles]
    fastest = float(within.min()) if len(within) else math.inf
    out = {}
    for case, ex, ok, st in zip(nominal["case"], exceeds, settles, settle):
        if ex:
            out[case] = f"exceeds {limit_Nm:g} N m"
        elif not ok:
            out[case] = "does not settle"
        elif st > SLOW_FACTOR * fastest:
            out[case] = "low torque but slow"
        else:
            out[case] = "normal"
    return out


def table1(runs: pd.DataFrame, summary: pd.DataFrame, config: dict, limit_Nm: float) -> pd.DataFrame:
    """One row per (case, controller): weights, nominal metrics, per-level Monte Carlo p50/p95 and
    fractions, comment.

    The comment rule compares the cases run with the same controller (the fastest case
    within the limit is that controller's). Rows in order of appearance in ``runs``.
    """
    weights = {c["name"]: c for c in config["cases"]}
    if "controller" not in runs.columns:  # a table written before controllers were crossed with cases
        runs = runs.assign(controller=DEFAULT_CONTROLLER)
    cols = ["case", "controller", "status", "max_torque_Nm", "settling_time_s", "effort_Nms"]
    ran = runs[runs["run"] == 0].drop_duplicates(["case", "controller"])[cols]
    notes: dict[tuple[str, str], str] = {}
    for controller, g in ran.groupby("controller", sort=False):
        notes.update({(case, controller): text for case, text in comments(g, limit_Nm).items()})
    # A pair whose run 0 has no row (deleted from runs.parquet) keeps its row, without nominal values.
    have = set(zip(ran["case"], ran["controller"]))
    lost = [p for p in distinct(runs, ["case", "controller"]) if p not in have]
    for pair in lost:
        notes[pair] = MISSING_NOMINAL
    blank = pd.DataFrame([{"case": c, "controller": x, "status": MISSING_NOMINAL} for c, x in lost], columns=cols)
    nominal = pd.concat([ran, blank.astype({m: float for m in cols[3:]})]) if lost else ran
    rows = []
    for r in nominal.itertuples():
        w = weights.get(r.case, {})
        row = {
            "case": r.case,
            "controller": r.controller,
            "q1": w.get("q1", np.nan),
            "q2": w.get("q2", np.nan),
            "r": w.get("r", np.nan),
            "nominal peak torque [N m]": r.max_torque_Nm,
            # An ok run with no settling time never settles (shown "never"); a failed one has none (n/a).
            "nominal settling time [s]": math.inf
            if r.status == "ok" and math.isnan(r.settling_time_s)
            else r.settling_time_s,
            "nominal effort [N m s]": r.effort_Nms,
        }
        mine = summary[(summary["case"] == r.case) & (summary["controller"] == r.controller)]
        for s in mine.itertuples():
            lv = s.level
            row[f"{lv} peak torque p50/p95 [N m]"] = (s.max_torque_Nm_p50, s.max_torque_Nm_p95)
            row[f"{lv} settling p50/p95 [s]"] = (s.settling_time_s_p50, s.settling_time_s_p95)
            row[f"{lv} effort p50/p95 [N m s]"] = (s.effort_Nms_p50, s.effort_Nms_p95)
            row[f"{lv} meeting requirements"] = s.frac_meets_requirements
        failed = r.status not in ("ok", MISSING_NOMINAL)
        row["comment"] = notes[(r.case, r.controller)] + (" (run 0 failed)" if failed else "")
        rows.append(row)
    return pd.DataFrame(rows)


def flatten(t1: pd.DataFrame) -> pd.DataFrame:
    """Table 1 with its (p50, p95) pairs as text cells and its fractions in percent (``table1.csv``)."""
    out = t1.copy()
    for col in out.columns:
        if out[col].map(lambda v: isinstance(v, tuple)).any():
            out[col] = out[col].map(lambda v: " / ".join(fmt_value(x) for x in v) if isinstance(v, tuple) else v)
        elif col.endswith("meeting requirements"):
            out[col] = out[col].map(lambda v: f"{100 * v:.0f} %")
    return out


def per_level(summary: pd.DataFrame) -> pd.DataFrame:
    """Table 1's Monte Carlo columns, one row per scenario instead of four columns per level (so that
    the table fits the page however many levels the study has)."""
    pair = lambda s, m: f"{fmt_value(getattr(s, m + '_p50'))} / {fmt_value(getattr(s, m + '_p95'))}"  # noqa: E731
    rows = [
        {
            "case": s.case,
            "controller": s.controller,
            "level": s.level,
            "peak torque p50/p95 [N m]": pair(s, "max_torque_Nm"),
            "settling p50/p95 [s]": pair(s, "settling_time_s"),
            "effort p50/p95 [N m s]": pair(s, "effort_Nms"),
            "meeting requirements (run 0 included)": percent(s.frac_meets_requirements),
        }
        for s in summary.itertuples()
    ]
    return pd.DataFrame(rows)


def nominal_columns(flat: pd.DataFrame) -> pd.DataFrame:
    """The columns of a flattened Table 1 that are not per level: weights, nominal metrics, comment
    (and a sweep's largest passing level)."""
    per = ("peak torque p50/p95", "settling p50/p95", "effort p50/p95", "meeting requirements")
    return flat[[c for c in flat.columns if not any(p in c for p in per) or c.startswith("largest")]]


def requirements_text(req: Requirements) -> str:
    """The requirements in one sentence."""
    final = (
        ""
        if req.final_angle_max_deg is None
        else f"; final pointing: principal angle at the last sample <= {req.final_angle_max_deg:g} deg"
    )
    return (
        f"Requirements: peak torque max|tau_i| <= {req.torque_limit_Nm:g} N m; settling (principal angle "
        f"below {req.settle_threshold_deg:g} deg to the end) within {req.settling_time_max_s:g} s{final}."
    )


def section(flat: pd.DataFrame, summary: pd.DataFrame, req: Requirements) -> Section:
    """Table 1 as the paper has it (weights, nominal metrics, comment), then its Monte Carlo columns
    one row per scenario."""
    blocks = [
        Table(nominal_columns(flat), keys=2),
        Text(RULE.format(limit=req.torque_limit_Nm)),
        Text(requirements_text(req)),
        Table(per_level(summary), keys=3),
        Text("Monte Carlo columns of Table 1: p50 / p95 over the ok runs of each scenario."),
        Files(["table1.csv"]),
    ]
    return Section("table1", "Table 1, reproduced from the results", blocks)
