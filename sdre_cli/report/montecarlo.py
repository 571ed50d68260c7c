"""The Monte Carlo sections: paper Figs. 9-10 per scenario, the distributions of the per-run
metrics, the statistics per scenario and the runs that left the gain table's grid."""

from __future__ import annotations

import pandas as pd

from sdre_cli.report.names import Names
from sdre_cli.report.page import Figure, Files, Section, Table, Text, anchor
from sdre_cli.report.text import percent
from sdre_cli.storage.consistency import run_ranges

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


def figures_section(figs: list[tuple[str, str, str, str, str, str]], names: Names) -> Section:
    """Paper Figs. 9-10: a subsection per scenario (``figs``: ``(case, controller, title, level,
    attitude file, torque file)``)."""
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
    return Section("montecarlo", "Monte Carlo runs (paper Figs. 9-10, every case)", [], subs)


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
