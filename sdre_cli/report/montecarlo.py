"""The Monte Carlo sections: paper Figs. 9-10 per scenario, the distributions of the per-run
metrics, the statistics per scenario and the runs that left the gain table's grid.

A (case, controller) with more than :data:`FEW_LEVELS` levels (a robustness sweep) gets Figs. 9-10
only for its deciding levels (:func:`deciding_levels`): the levels between them look much alike and
the sweep's figure and table summarise them; the section names the levels left out and how to draw
them (``sdre report --all-levels``).
"""

from __future__ import annotations

from dataclasses import dataclass

import pandas as pd

from sdre_cli.report.names import Names
from sdre_cli.report.page import Figure, Files, Items, Section, Table, Text, anchor
from sdre_cli.report.text import percent
from sdre_cli.storage.consistency import run_ranges
from sdre_cli.study.summary import largest_passing_level

STATISTICS_TEXT = (
    "Percentiles over the runs with status ok; a run that never settles counts as an infinite settling time. "
    "The fractions are over every run of the scenario, run 0 included (the verdict counts the perturbed runs only)."
)


def scenario_note(
    runs: pd.DataFrame, gaps: dict, case: str, controller: str, level: str, kept: int | None = None
) -> str | None:
    """Failed, missing and not-kept runs of one scenario, for its Monte Carlo figures."""
    g = runs[(runs["case"] == case) & (runs["controller"] == controller) & (runs["level"] == level)]
    bad = g.loc[g["status"] != "ok", "run"]
    notes = []
    if kept is not None and kept < len(g):
        shown = run_ranges(set(range(kept))) if kept else "none"
        notes.append(
            f"trajectories kept for runs {shown} of {len(g)} (montecarlo.trajectories = {kept}): only those are drawn"
        )
    if len(bad):
        notes.append(f"{len(bad)} of {len(g)} runs failed (drawn up to the failure): runs {run_ranges(set(bad))}")
    if (case, controller, level) in gaps:
        notes.append(f"trajectories missing for runs {run_ranges(gaps[(case, controller, level)])}")
    return "; ".join(notes) or None


FEW_LEVELS = 3
"""Most levels of a (case, controller) whose Monte Carlo figures are all drawn (paper.yaml has 2, a
sweep 11): more, and only its deciding levels are (:func:`deciding_levels`)."""


@dataclass(frozen=True)
class Deciding:
    """The levels of a (case, controller) with more than :data:`FEW_LEVELS` levels whose Monte Carlo
    figures are drawn: the widest (largest ``percent``) that passes, the narrowest that fails (None when
    there is none) and the widest of all; ``skipped``, the others, in sweep order."""

    passing: str | None
    failing: str | None
    widest: str
    skipped: tuple[str, ...]


def deciding_levels(table: pd.DataFrame) -> dict[tuple[str, str], Deciding]:
    """The deciding levels of each (case, controller) of ``table`` that has more than :data:`FEW_LEVELS`.

    Parameters
    ----------
    table : pandas.DataFrame
        A :func:`~sdre_cli.study.summary.sweep_table` of the study's levels: its ``passes`` is the rule
        of the sweep and of the verdict's 'all requirements' row (Wilson lower bound >= 0.95).

    Returns
    -------
    dict
        ``(case, controller) -> Deciding``; a pair with at most :data:`FEW_LEVELS` levels is absent
        (every level of it is drawn).
    """
    passing = largest_passing_level(table)
    out = {}
    for pair, g in table.groupby(["case", "controller"], sort=False):
        if len(g) <= FEW_LEVELS:
            continue
        failing = g[~g["passes"]]
        narrowest = None if failing.empty else str(failing.loc[failing["percent"].idxmin(), "level"])
        widest = str(g.loc[g["percent"].idxmax(), "level"])
        shown = {passing[pair], narrowest, widest}
        skipped = tuple(str(lv) for lv in g["level"] if lv not in shown)
        out[pair] = Deciding(passing[pair], narrowest, widest, skipped)
    return out


def skipped_lines(deciding: dict[tuple[str, str], Deciding], names: Names, sweep: bool = True) -> list[str]:
    """One sentence per (case, controller) with levels left out: which, why, and how to draw them
    (``sweep``: whether the page has the sweep's section, which summarises them)."""
    lines = []
    for pair, d in deciding.items():
        if not d.skipped:
            continue
        roles: dict[str, list[str]] = {}
        if d.passing is not None:
            roles[d.passing] = ["the widest that passes"]
        if d.failing is not None:
            roles.setdefault(d.failing, []).append("the narrowest that fails")
        roles.setdefault(d.widest, []).append("the widest of all")
        if d.passing is None or d.failing is None:
            roles[next(iter(roles))][-1] += ": no level passes" if d.passing is None else ": every level passes"
        drawn = [f"{lv} ({', '.join(r)})" for lv, r in roles.items()]
        drawn_text = drawn[0] if len(drawn) == 1 else ", ".join(drawn[:-1]) + " and " + drawn[-1]
        where = "the sweep's figure and table and the verdict" if sweep else "the verdict and the statistics"
        lines.append(
            f"{names.label(*pair)}: {len(d.skipped)} of its {len(d.skipped) + len(roles)} levels have no Monte "
            f"Carlo figures ({', '.join(d.skipped)}): with more than {FEW_LEVELS} levels only the deciding ones "
            f"get them, here {drawn_text}; {where} give every level, and `sdre report STUDY --all-levels` "
            "draws every level's figures."
        )
    return lines


def off_grid_table(runs: pd.DataFrame) -> pd.DataFrame | None:
    """Per scenario, how many runs left the gain table's grid (None when the runs do not say)."""
    if "off_grid_fraction" not in runs.columns:
        return None
    g = runs.assign(off=runs["off_grid_fraction"].to_numpy(dtype=float) > 0)
    table = (
        g.groupby(["case", "controller", "level"], sort=False, observed=True)
        .agg(runs=("run", "size"), left_grid=("off", "sum"))
        .reset_index()
        .rename(columns={"left_grid": "runs that left the grid"})
    )
    table["runs that left the grid"] = table["runs that left the grid"].astype(int)
    return table


def summary_display(summary: pd.DataFrame) -> pd.DataFrame:
    """The statistics per scenario with readable headers (each whole: the table may be split) and percent
    fractions."""
    cols = {
        "case": "case",
        "controller": "controller",
        "level": "level",
        "ok": "ok",
        "failed": "failed",
        "missing": "missing",
        "max_torque_Nm_p50": "peak torque p50 [N m]",
        "max_torque_Nm_p95": "peak torque p95 [N m]",
        "max_torque_Nm_max": "peak torque max [N m]",
        "settling_time_s_p50": "settling p50 [s]",
        "settling_time_s_p95": "settling p95 [s]",
        "settling_time_s_max": "settling max [s]",
        "effort_Nms_p50": "effort p50 [N m s]",
        "effort_Nms_p95": "effort p95 [N m s]",
    }
    if "missing" not in summary.columns:
        del cols["missing"]
    # One fraction per requirement (frac_<flag>), then all of them.
    fracs = [c for c in summary.columns if c.startswith("frac_") and c != "frac_meets_requirements"]
    cols |= {c: c.removeprefix("frac_").replace("_", " ") for c in fracs}
    cols["frac_meets_requirements"] = "meets all" if len(fracs) != 2 else "meets both"
    d = summary[list(cols)].rename(columns=cols).copy()
    for c in [*fracs, "frac_meets_requirements"]:
        d[cols[c]] = d[cols[c]].map(percent)
    return d


def figures_section(
    figs: list[tuple[str, str, str, str, str, str]],
    names: Names,
    deciding: dict[tuple[str, str], Deciding] | None = None,
    sweep: bool = True,
) -> Section:
    """Paper Figs. 9-10: a subsection per scenario (``figs``: ``(case, controller, title, level,
    attitude file, torque file)``), after a sentence per (case, controller) naming its levels left
    without figures (``deciding``: :func:`deciding_levels`; ``sweep``: the page has the sweep's section)."""
    subs = [
        Section(
            anchor("mc", names.tag(case, ctrl), level),
            f"{title}, {level}",
            [
                Figure(a, f"Fig. 9 for {title}, {level}: attitude error, all kept runs"),
                Figure(b, f"Fig. 10 for {title}, {level}: torque, all kept runs"),
            ],
        )
        for case, ctrl, title, level, a, b in figs
    ]
    skipped = skipped_lines(deciding or {}, names, sweep)
    return Section(
        "montecarlo", "Monte Carlo runs (paper Figs. 9-10, every case)", [Items(skipped)] if skipped else [], subs
    )


def statistics_sections(summary: pd.DataFrame, off_grid: pd.DataFrame | None) -> list[Section]:
    """The distributions figure, the statistics per scenario and the off-grid runs."""
    out = [
        Section(
            "distributions",
            "Distributions of per-run metrics",
            [Figure("fig_distributions.png", "Settling time, peak torque and effort per scenario")],
        ),
        Section(
            "statistics",
            "Monte Carlo statistics per scenario",
            [
                Table(summary_display(summary), keys=3),
                Text(STATISTICS_TEXT),
                Files(["summary.md", "summary.csv", "summary.parquet", "table1.csv", "failed_runs.csv"]),
            ],
        ),
    ]
    if off_grid is not None:
        out.append(Section("off-grid", "Runs that left the gain table's grid", [Table(off_grid, keys=3)]))
    return out
