"""The sensitivity section: which dispersion parameter drives each metric (#22 point 2).

The numbers are those of :func:`sdre_cli.study.sensitivity.sensitivity_table` (its docstring says
how they are estimated), one row per scenario, metric and ``disp_`` parameter, written to
``sensitivity.csv`` under the provenance line of ``verdict.csv`` (``# sdre: <provenance JSON>``;
read it with ``pandas.read_csv(path, skiprows=1)``).

Figures are bounded at one per case, whatever the number of levels: ``fig_sensitivity_<case>.png``,
a tornado panel per metric for the case's widest level (the largest ``percent``, the last such in
the config), every controller of the case side by side. The bars are Spearman's rank correlation
(signed), the parameters sorted by its magnitude; the dots the first-order index with its 95 %
bootstrap interval. The page also has, per case and level, each metric's strongest parameter.

A study without ``disp_`` values (schema version 4 or older, where they read as NaN) or without
perturbed runs gets a one-line note instead.

Cost: a scenario of 20,000 sampled runs (the most, :data:`~sdre_cli.study.sensitivity.MAX_RUNS`)
takes about 2.6 s of CPU; from :data:`PARALLEL_FROM` sampled runs in all, the scenarios run on the
report's workers, in the background while the report goes on (:func:`start`).
"""

from __future__ import annotations

import math
from concurrent.futures import Future
from dataclasses import dataclass
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from sdre_cli.report import verdict as V
from sdre_cli.report.figstyle import placeholder, save
from sdre_cli.report.jobs import Workers, parallel_map
from sdre_cli.report.names import Names
from sdre_cli.report.page import Figure, Files, Section, Table, Text, anchor
from sdre_cli.study.dispersion import DISPERSION_COLUMNS
from sdre_cli.study.sensitivity import (
    COLUMNS,
    MAX_RUNS,
    RESAMPLES,
    sample_rows,
    scenario_samples,
)

FILE = "sensitivity.csv"
METRIC_TEXT = {
    "settling_time_s": "settling time (s)",
    "final_angle_deg": "final angle (deg)",
    "cost_J": "cost J",
    "rms_torque_Nm": "RMS torque (N m)",
    "effort_Nms": "effort (N m s)",
    "max_torque_Nm": "peak torque (N m)",
}
BAR_COLORS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#9467bd", "#8c564b", "#e377c2")


NO_PERTURBED = "This study has no perturbed runs (run >= 1): no sensitivity."
NO_PARAMETERS = (
    "This study's runs.parquet holds no dispersion parameters (disp_ columns; schema version 4 or "
    "older): rerun the study with this sdre for the sensitivity."
)


PARALLEL_FROM = 50_000
"""Sampled runs (over every scenario) from which the scenarios' analyses run on all cores: about 5 s of
CPU at 6 metrics and 6 parameters (:mod:`sdre_cli.study.sensitivity`), twice a worker pool's start."""


@dataclass
class Pending:
    """The sensitivity of a study, computing (:func:`start`): its figure count known at once, its rows
    (:meth:`result`) when the workers are done."""

    figure_count: int
    note: str = ""
    future: Future | None = None

    def result(self) -> tuple[pd.DataFrame | None, str]:
        """The rows of :func:`table`, or None and the one-line note why there are none."""
        if self.future is None:
            return None, self.note
        parts = self.future.result()
        return pd.DataFrame([r for part in parts for r in part], columns=list(COLUMNS)), ""


def start(runs: pd.DataFrame, config: dict, workers: Workers | None = None) -> Pending:
    """Start the sensitivity of the study: one task per scenario, on all cores (in the background on
    ``workers`` when given) when the samples hold :data:`PARALLEL_FROM` runs or more, else here and now;
    each task gets only its scenario's sample, and the rows are the same either way."""
    perturbed = runs["run"].to_numpy() >= 1
    if not perturbed.any():
        return Pending(0, NO_PERTURBED)
    if not any(c in runs.columns and runs.loc[perturbed, c].notna().any() for c in DISPERSION_COLUMNS):
        return Pending(0, NO_PARAMETERS)
    seed = int((config.get("montecarlo") or {}).get("seed", 0))
    args = [(sample, seed) for sample in scenario_samples(runs)]
    cases = {a[0].case for a in args if a[0].has_rows}
    if sum(a[0].runs for a in args) < PARALLEL_FROM:
        future: Future = Future()
        future.set_result([sample_rows(*a) for a in args])
    elif workers is not None:
        future = workers.submit(sample_rows, args)
    else:
        future = Future()
        future.set_result(parallel_map(sample_rows, args))
    return Pending(len(cases), future=future)


def table(runs: pd.DataFrame, config: dict, workers: Workers | None = None) -> tuple[pd.DataFrame | None, str]:
    """The sensitivity rows of the study (:func:`start`), or None and the one-line note why there are none."""
    return start(runs, config, workers).result()


def widest_level(config: dict, levels: list[str]) -> str:
    """Of ``levels``, the one of the config with the largest ``percent`` (the last such)."""
    declared = (config.get("montecarlo") or {}).get("levels", [])
    percent = {lv.get("name"): float(lv.get("percent", 0.0)) for lv in declared}
    best = levels[-1]
    for lv in levels:
        if percent.get(lv, -math.inf) >= percent.get(best, -math.inf):
            best = lv
    return best


def _short(parameter: str) -> str:
    return parameter.removeprefix("disp_")


def tornado(rows: pd.DataFrame, case: str, level: str, several: bool):
    """The tornado figure of one case at one level: a panel per metric (module docstring)."""
    metrics = [m for m in dict.fromkeys(rows["metric"]) if rows.loc[rows["metric"] == m, "spearman"].notna().any()]
    title = f"Sensitivity, {case}, level {level}"
    if not metrics:
        return placeholder(title, "no metric varies over the runs")
    ctrls = list(dict.fromkeys(rows["controller"]))
    ncols = min(3, len(metrics))
    nrows = math.ceil(len(metrics) / ncols)
    n_params = rows["parameter"].nunique()
    fig, axes = plt.subplots(
        nrows, ncols, figsize=(4.2 * ncols, 0.9 + (0.32 * n_params * max(1, len(ctrls)) + 0.9) * nrows), squeeze=False
    )
    fig.suptitle(title)
    height = 0.8 / len(ctrls)
    for ax, metric in zip(axes.flat, metrics):
        mine = rows[rows["metric"] == metric]
        order = (
            mine[mine["controller"] == ctrls[0]]
            .assign(size=lambda d: d["spearman"].abs().fillna(0.0))
            .sort_values("size", kind="stable")["parameter"]
            .tolist()
        )
        order += [p for p in dict.fromkeys(mine["parameter"]) if p not in order]
        y = {p: k for k, p in enumerate(order)}
        for j, ctrl in enumerate(ctrls):
            g = mine[mine["controller"] == ctrl]
            pos = np.array([y[p] for p in g["parameter"]]) + (j - (len(ctrls) - 1) / 2) * height
            color = BAR_COLORS[j % len(BAR_COLORS)]
            label = ctrl if several else "Spearman rho"
            ax.barh(pos, g["spearman"].fillna(0.0), height=height * 0.9, color=color, alpha=0.6, label=label)
            err = np.vstack([g["first_order"] - g["first_order_low"], g["first_order_high"] - g["first_order"]])
            ax.errorbar(
                g["first_order"],
                pos,
                xerr=np.clip(np.nan_to_num(err), 0.0, None),
                fmt="o",
                color="k",
                ms=3.5,
                capsize=2,
                label="first-order index, 95 %" if j == 0 else None,
            )
        ax.axvline(0.0, color="#555", lw=0.8)
        ax.set_yticks(range(len(order)), [_short(p) for p in order])
        ax.set_xlim(-1.05, 1.05)
        ax.set_title(METRIC_TEXT.get(metric, metric))
        ax.set_xlabel("Spearman rho (bar), first-order index (dot)")
    handles, labels = axes.flat[0].get_legend_handles_labels()
    spare = list(axes.flat)[len(metrics) :]
    for ax in spare:
        ax.axis("off")
    if spare:  # the legend in an empty panel, where it hides no bar
        spare[0].legend(handles, labels, loc="center")
        fig.tight_layout()
    else:
        fig.legend(handles, labels, loc="lower center", ncol=len(labels), fontsize=8)
        fig.tight_layout(rect=(0.0, 0.05, 1.0, 1.0))
    return fig


def strongest(rows: pd.DataFrame, several: bool) -> pd.DataFrame:
    """The page's table of one case: a row per controller and level, per metric the parameter of the
    largest first-order index and that index (``factor_1 0.82``)."""
    out = []
    for (ctrl, level), g in rows.groupby(["controller", "level"], sort=False, observed=True):
        row = {"controller": ctrl} if several else {}
        row["level"] = level
        for metric, m in g.groupby("metric", sort=False, observed=True):
            m = m[m["first_order"].notna()]
            if m.empty:
                row[METRIC_TEXT.get(metric, metric)] = "n/a"
                continue
            r = m.loc[m["first_order"].idxmax()]
            row[METRIC_TEXT.get(metric, metric)] = f"{_short(r['parameter'])} {r['first_order']:.2f}"
        out.append(row)
    return pd.DataFrame(out)


def render(out: Path, rows: pd.DataFrame | None, meta: dict, config: dict, names: Names) -> list[tuple[str, str, str]]:
    """Write ``sensitivity.csv`` and one tornado figure per case into ``out``; return the figures
    ``(case, level, file)`` (none without ``disp_`` values)."""
    if rows is None:
        return []
    V.write_csv(out / FILE, rows, meta, kind="sensitivity")
    figs = []
    for case in dict.fromkeys(rows["case"]):
        mine = rows[rows["case"] == case]
        level = widest_level(config, list(dict.fromkeys(mine["level"])))
        name = f"fig_sensitivity_{case}.png"
        save(tornado(mine[mine["level"] == level], case, level, names.several), out / name)
        figs.append((case, level, name))
    return figs


HOW = (
    "For each scenario, metric and dispersion parameter (the disp_ columns of runs.parquet): Spearman's "
    "rank correlation rho (scipy.stats.spearmanr; its sign says whether the metric grows with the parameter) "
    "and a first-order variance index, the share of the metric's variance the parameter alone explains, "
    "estimated from the Monte Carlo sample itself: the correlation ratio over floor(sqrt(n)) equal-count bins "
    "of the parameter, bias-corrected (Kelley's epsilon squared), with a 95 % percentile interval from "
    f"{RESAMPLES} bootstrap resamples seeded from the study's master seed. Over the ok perturbed runs "
    f"(the first {MAX_RUNS:,} by run number when there are more), without those whose metric is not finite. "
    "Parameters: factor_k, the principal moments' factors (ascending nominal moments); rot_k, the rotation "
    "vector of the principal axes (rad); factor_Ixx ..., the entries' factors (elementwise levels); ic_rot_k, "
    "ic_rate_k, the initial attitude's turn (rad) and rate offsets (rad/s)."
)


STRONGEST = (
    "Per level, each metric's parameter of the largest first-order index, and that index; n/a: the metric "
    "does not vary over the runs (as the peak torque where it is the command at t = 0) or there are fewer "
    "than 3 runs."
)


def section(rows: pd.DataFrame | None, figs: list[tuple[str, str, str]], names: Names, note: str = "") -> Section:
    """The sensitivity section: how, the file, a tornado figure and a table per case; or the ``note``."""
    if rows is None:
        return Section("sensitivity", "Sensitivity", [Text(note)])
    blocks = [Text(HOW), Files([FILE])]
    fig_of = {case: (level, f) for case, level, f in figs}
    subs = []
    for case in dict.fromkeys(rows["case"]):
        level, f = fig_of[case]
        caption = (
            f"Sensitivity of {case}'s metrics at its widest level, {level} (one figure per case; "
            "every level is in sensitivity.csv)."
        )
        t = strongest(rows[rows["case"] == case], names.several)
        parts = [Figure(f, caption), Text(STRONGEST), Table(t, keys=2 if names.several else 1)]
        subs.append(Section(anchor("sensitivity", case), f"Sensitivity: {case}", parts))
    return Section("sensitivity", "Sensitivity", blocks, subs)
