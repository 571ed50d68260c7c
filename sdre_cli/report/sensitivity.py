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
report's workers, in the background while the report goes on (:func:`start`); fewer are computed in
the report's own process while its workers draw the figures (the sweep's 44 scenarios of 200 runs:
about 2.5 s of CPU, and 0.5 s a tornado figure).
"""

from __future__ import annotations

import math
from collections.abc import Callable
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
    """The sensitivity of a study, started (:func:`start`): its figure count known at once, its rows
    (:meth:`result`) when the workers are done, or, for a small study, computed by the first call of
    :meth:`result` (in the report's own process, while its workers draw the figures)."""

    figure_count: int
    note: str = ""
    future: Future | None = None
    compute: Callable[[], list] | None = None

    def result(self) -> tuple[pd.DataFrame | None, str]:
        """The rows of :func:`table`, or None and the one-line note why there are none."""
        if self.future is None and self.compute is not None:
            self.future = Future()
            self.future.set_result(self.compute())
        if self.future is None:
            return None, self.note
        parts = self.future.result()
        return pd.DataFrame([r for part in parts for r in part], columns=list(COLUMNS)), ""


def start(runs: pd.DataFrame, config: dict, workers: Workers | None = None) -> Pending:
    """Start the sensitivity of the study: one task per scenario, on all cores (in the background on
    ``workers`` when given) when the samples hold :data:`PARALLEL_FROM` runs or more, else deferred to
    :meth:`Pending.result`, in this process; each task gets only its scenario's sample, and the rows
    are the same either way."""
    perturbed = runs["run"].to_numpy() >= 1
    if not perturbed.any():
        return Pending(0, NO_PERTURBED)
    drawn = [c for c in DISPERSION_COLUMNS if c in runs.columns]
    if not drawn or np.isnan(runs[drawn].to_numpy(dtype=float)[perturbed]).all():
        return Pending(0, NO_PARAMETERS)
    seed = int((config.get("montecarlo") or {}).get("seed", 0))
    args = [(sample, seed) for sample in scenario_samples(runs)]
    cases = {a[0].case for a in args if a[0].has_rows}
    if sum(a[0].runs for a in args) < PARALLEL_FROM:
        return Pending(len(cases), compute=lambda: [sample_rows(*a) for a in args])
    if workers is not None:
        return Pending(len(cases), future=workers.submit(sample_rows, args))
    future: Future = Future()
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


# The tornado figure's fixed layout (inches): its shape is known before anything is drawn (a panel per
# metric, a bar per parameter and controller), so the axes are placed by hand and no layout solver runs
# (tight_layout draws the whole figure once more to measure it: half of the figure's cost).
_TITLE_IN = 0.5  # the figure's title
_PANEL_TOP_IN = 0.3  # a panel's title
_PANEL_BOTTOM_IN = 0.62  # a panel's tick labels and axis label
_LEGEND_IN = 0.35  # the legend under the panels, when no panel is spare
_CHAR_IN = 0.078  # a tick label's character at the figure's 10 pt
_XTICKS = (-1.0, -0.5, 0.0, 0.5, 1.0)


def tornado(rows: pd.DataFrame, case: str, level: str, several: bool):
    """The tornado figure of one case at one level: a panel per metric (module docstring)."""
    varies = rows.groupby("metric", sort=False)["spearman"].apply(lambda s: s.notna().any())
    metrics = [m for m in dict.fromkeys(rows["metric"]) if varies[m]]
    title = f"Sensitivity, {case}, level {level}"
    if not metrics:
        return placeholder(title, "no metric varies over the runs")
    ctrls = list(dict.fromkeys(rows["controller"]))
    ncols = min(3, len(metrics))
    nrows = math.ceil(len(metrics) / ncols)
    params = list(dict.fromkeys(rows["parameter"]))
    width, height = 4.2 * ncols, 0.9 + (0.32 * len(params) * max(1, len(ctrls)) + 0.9) * nrows
    fig = plt.figure(figsize=(width, height))
    fig.suptitle(title, y=1.0 - 0.12 / height, va="top")
    spare = nrows * ncols - len(metrics)
    bottom = 0.08 + (0.0 if spare else _LEGEND_IN)
    label_in = 0.15 + _CHAR_IN * max(len(_short(p)) for p in params)
    cell_w, cell_h = width / ncols, (height - _TITLE_IN - bottom) / nrows
    ax_w, ax_h = cell_w - label_in - 0.2, cell_h - _PANEL_TOP_IN - _PANEL_BOTTOM_IN

    def place(k: int) -> list[float]:
        r, c = divmod(k, ncols)
        low = bottom + (nrows - 1 - r) * cell_h + _PANEL_BOTTOM_IN
        return [(c * cell_w + label_in) / width, low / height, ax_w / width, ax_h / height]

    height_bar = 0.8 / len(ctrls)
    sp = rows[["metric", "controller", "parameter", "spearman", "first_order", "first_order_low", "first_order_high"]]
    by = {key: g for key, g in sp.groupby(["metric", "controller"], sort=False)}
    first_axes = None
    for k, metric in enumerate(metrics):
        ax = fig.add_axes(place(k))
        first_axes = first_axes or ax
        lead = by.get((metric, ctrls[0]))
        lead = lead if lead is not None else sp.iloc[:0]
        size = lead["spearman"].abs().fillna(0.0).to_numpy()
        order = list(lead["parameter"].to_numpy()[np.argsort(size, kind="stable")])
        order += [p for p in dict.fromkeys(sp.loc[sp["metric"] == metric, "parameter"]) if p not in order]
        y = {p: i for i, p in enumerate(order)}
        for j, ctrl in enumerate(ctrls):
            g = by.get((metric, ctrl))
            if g is None:
                continue
            pos = np.array([y[p] for p in g["parameter"]]) + (j - (len(ctrls) - 1) / 2) * height_bar
            color = BAR_COLORS[j % len(BAR_COLORS)]
            label = ctrl if several else "Spearman rho"
            s1, lo, hi = (g[c].to_numpy(dtype=float) for c in ("first_order", "first_order_low", "first_order_high"))
            ax.barh(
                pos,
                np.nan_to_num(g["spearman"].to_numpy(dtype=float)),
                height=height_bar * 0.9,
                color=color,
                alpha=0.6,
                label=label,
            )
            err = np.clip(np.nan_to_num(np.vstack([s1 - lo, hi - s1])), 0.0, None)
            ax.errorbar(
                s1,
                pos,
                xerr=err,
                fmt="o",
                color="k",
                ms=3.5,
                capsize=2,
                label="first-order index, 95 %" if j == 0 else None,
            )
        ax.axvline(0.0, color="#555", lw=0.8)
        ax.set_yticks(range(len(order)), [_short(p) for p in order])
        ax.set_xticks(_XTICKS)
        ax.set_xlim(-1.05, 1.05)
        ax.set_title(METRIC_TEXT.get(metric, metric))
        ax.set_xlabel("Spearman rho (bar), first-order index (dot)")
    handles, labels = first_axes.get_legend_handles_labels()
    if spare:  # the legend in an empty panel, where it hides no bar
        box = place(len(metrics))
        fig.legend(handles, labels, loc="center", bbox_to_anchor=(box[0] + box[2] / 2, box[1] + box[3] / 2))
    else:
        fig.legend(handles, labels, loc="lower center", ncol=len(labels), fontsize=8, bbox_to_anchor=(0.5, 0.02))
    return fig


def strongest(rows: pd.DataFrame, several: bool) -> pd.DataFrame:
    """The page's table of one case: a row per controller and level, per metric the parameter of the
    largest first-order index and that index (``factor_1 0.82``)."""
    keys = ["controller", "level", "metric"]
    valid = rows[rows["first_order"].notna()]
    # The first of the largest in each group, as idxmax: one groupby for the case, not one per level.
    best = valid.loc[valid.groupby(keys, sort=False, observed=True)["first_order"].idxmax()]
    text = {
        (c, lv, m): f"{_short(p)} {v:.2f}"
        for c, lv, m, p, v in best[[*keys, "parameter", "first_order"]].itertuples(index=False, name=None)
    }
    out: dict[tuple[str, str], dict] = {}
    for c, lv, m in rows[keys].drop_duplicates().itertuples(index=False, name=None):
        row = out.setdefault((c, lv), ({"controller": c} if several else {}) | {"level": lv})
        row[METRIC_TEXT.get(m, m)] = text.get((c, lv, m), "n/a")
    return pd.DataFrame(list(out.values()))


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
