"""The verdict of a study: does each scenario meet each requirement?

Per scenario (case, controller, level) and per requirement of
:func:`~sdre_cli.study.summary.requirements` (then all of them together), over the perturbed
runs (``run >= 1``; over all runs when a scenario has only run 0): how many runs pass, the
fraction, its 95 % Wilson interval (:func:`~sdre_cli.study.summary.wilson_interval`) and the
verdict, ``PASS`` when the interval's lower bound is at least
:data:`~sdre_cli.study.summary.PASS_FRACTION` (the rule of the robustness sweep), else ``FAIL``.
A failed run passes nothing. The nominal run (run 0) is judged apart and does not count.

The *deciding* requirement of a scenario is the one with the lowest pass fraction (the first listed
on a tie); none when every counted run passes every requirement. With an actuator limit, the
fraction of perturbed runs that reached it on some axis at some sample (``saturated_fraction > 0``)
is given as information: it is not a requirement.

:func:`verdict_table` computes it once; the report (its first section and ``verdict.csv``), the
console summary of ``sdre montecarlo`` and ``sdre report --fail-on-verdict`` all read that table.
"""

from __future__ import annotations

import math

import pandas as pd

from sdre_cli.study.config import DEFAULT_CONTROLLER, Requirements
from sdre_cli.study.summary import PASS_FRACTION, requirement_flags, requirements, wilson_interval

ALL = "all requirements"
"""The ``requirement`` of the row that judges every requirement at once (a run must meet all)."""

PASS, FAIL = "PASS", "FAIL"

MIN_PASSING_RUNS = next(n for n in range(1, 10_000) if wilson_interval(n, n)[0] >= PASS_FRACTION)
"""Fewest counted runs with which a scenario can pass at all (73: every run passing)."""

NONE = "none (every run passes)"
"""The deciding requirement of a scenario whose counted runs all pass every requirement."""

VERDICT_COLUMNS = (
    "case",
    "controller",
    "level",
    "requirement",
    "limit",
    "unit",
    "runs",
    "passing",
    "fraction",
    "wilson_low",
    "wilson_high",
    "verdict",
    "run0_passes",
    "deciding",
    "saturated_runs_fraction",
)
"""The columns of :func:`verdict_table` (and of ``verdict.csv``)."""

RULE = (
    "Verdict per scenario and requirement, over the perturbed runs (run >= 1; the nominal run 0 is shown "
    "apart and does not count): the fraction of runs that pass (a failed run passes nothing) and its 95 % "
    f"Wilson score interval (z = 1.96); PASS when the interval's LOWER bound is at least {PASS_FRACTION:g} "
    "(with 100 runs: no failure allowed; with 200: at most three), else FAIL. 'all requirements' counts the "
    "runs that meet every requirement. The deciding requirement is the one with the lowest pass fraction."
)


def scenario_label(case: str, controller: str, level: str, several: bool) -> str:
    """``case/level``, or ``case/controller/level`` when the study has several controllers."""
    return f"{case}/{controller}/{level}" if several else f"{case}/{level}"


def verdict_table(runs: pd.DataFrame, req: Requirements, actuator_limit: bool = False) -> pd.DataFrame:
    """The verdict of every scenario of ``runs`` (see the module docstring).

    Parameters
    ----------
    runs : pandas.DataFrame
        The study's runs (``runs.parquet``).
    req : Requirements
        The config's requirements.
    actuator_limit : bool
        Whether the study clips the torque (``actuator.torque_limit_Nm``): then the saturated
        fraction is filled in, else it is NaN.

    Returns
    -------
    pandas.DataFrame
        Columns :data:`VERDICT_COLUMNS`, one row per scenario and requirement, then its
        :data:`ALL` row; scenarios in order of appearance. ``limit`` in ``unit`` (NaN for
        :data:`ALL`); ``runs`` the perturbed runs counted, ``passing`` those that pass,
        ``fraction = passing / runs``, ``wilson_low``/``wilson_high`` its interval, ``verdict``
        ``PASS`` or ``FAIL``, ``run0_passes`` whether run 0 passes (NaN without a run 0),
        ``deciding`` true on the deciding requirement's row, ``saturated_runs_fraction`` the
        fraction of the perturbed runs that reached the actuator limit (NaN without one).
    """
    if "controller" not in runs.columns:  # a table written before controllers were crossed with cases
        runs = runs.assign(controller=DEFAULT_CONTROLLER)
    reqs = requirements(req)
    flags = requirement_flags(runs, req)
    df = pd.concat([runs[["case", "controller", "level", "run"]], flags], axis=1)
    if actuator_limit and "saturated_fraction" in runs.columns:
        df["saturated"] = runs["saturated_fraction"].to_numpy(dtype=float) > 0
    rows = []
    for (case, ctrl, level), g in df.groupby(["case", "controller", "level"], sort=False, observed=True):
        perturbed = g[g["run"] >= 1]
        counted = perturbed if len(perturbed) else g
        run0 = g[g["run"] == 0]
        saturated = float(counted["saturated"].mean()) if "saturated" in counted else math.nan
        mine = []
        for name, flag, limit, unit in [(r.name, r.flag, r.limit, r.unit) for r in reqs] + [
            (ALL, "meets_requirements", math.nan, "")
        ]:
            n, k = len(counted), int(counted[flag].sum())
            lo, hi = wilson_interval(k, n)
            mine.append(
                {
                    "case": case,
                    "controller": ctrl,
                    "level": level,
                    "requirement": name,
                    "limit": limit,
                    "unit": unit,
                    "runs": n,
                    "passing": k,
                    "fraction": k / n if n else math.nan,
                    "wilson_low": lo,
                    "wilson_high": hi,
                    "verdict": PASS if n and lo >= PASS_FRACTION else FAIL,
                    "run0_passes": bool(run0[flag].iloc[0]) if len(run0) else math.nan,
                    "deciding": False,
                    "saturated_runs_fraction": saturated,
                }
            )
        single = mine[:-1]
        lowest = min(range(len(single)), key=lambda i: single[i]["fraction"])  # first listed on a tie
        if single[lowest]["fraction"] < 1:  # every run passing everything: nothing decides
            single[lowest]["deciding"] = True
        rows += mine
    return pd.DataFrame(rows, columns=list(VERDICT_COLUMNS))


def scenario_verdicts(table: pd.DataFrame) -> pd.DataFrame:
    """The :data:`ALL` rows of a :func:`verdict_table` with the deciding requirement's name (``deciding``)."""
    deciding = table[table["deciding"]].set_index(["case", "controller", "level"])["requirement"]
    rows = table[table["requirement"] == ALL].copy()
    rows["deciding"] = [deciding.get(k, NONE) for k in zip(rows["case"], rows["controller"], rows["level"])]
    return rows.reset_index(drop=True)


def failure_line(table: pd.DataFrame, several: bool) -> str | None:
    """One line naming the scenarios that fail and, for each, the requirements that fail (or that only
    all of them together do); None when every scenario passes."""
    failing = scenario_verdicts(table)
    failing = failing[failing["verdict"] == FAIL]
    if failing.empty:
        return None
    parts = []
    for r in failing.itertuples():
        own = table[
            (table["case"] == r.case)
            & (table["controller"] == r.controller)
            & (table["level"] == r.level)
            & (table["requirement"] != ALL)
            & (table["verdict"] == FAIL)
        ]
        what = ", ".join(f"{q.requirement} {q.passing}/{q.runs}" for q in own.itertuples())
        what = what or f"{ALL} together {r.passing}/{r.runs}"
        if r.passing == r.runs:
            what += f": too few runs to pass, at least {MIN_PASSING_RUNS} are needed"
        parts.append(f"{scenario_label(r.case, r.controller, r.level, several)} ({what})")
    n = len(scenario_verdicts(table))
    return (
        f"verdict: FAIL in {len(failing)} of {n} scenario(s), runs passing / perturbed runs "
        f"(PASS needs a Wilson lower bound >= {PASS_FRACTION:g}): " + "; ".join(parts)
    )
