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
takes about 2.6 s of CPU, the sweep's 44 scenarios of 200 runs about 0.6 s in all, and a tornado figure
0.2-0.4 s. The work is planned as tasks (:meth:`Pending.tasks`): per case, the rows of its widest level
with its figure, and the other scenarios' rows in batches; a report whose figures run on its workers
gives them these tasks too (from :data:`PARALLEL_FROM` sampled runs the sensitivity alone starts them),
otherwise they run in the report's own process.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from sdre_cli.report import verdict as V
from sdre_cli.report.figstyle import placeholder, save
from sdre_cli.report.names import Names
from sdre_cli.report.page import Figure, Files, Section, Table, Text, anchor
from sdre_cli.study.dispersion import DISPERSION_COLUMNS
from sdre_cli.study.sensitivity import (
    COLUMNS,
    MAX_RUNS,
    RESAMPLES,
    Sample,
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
"""Sampled runs (over every scenario) from which the sensitivity alone warrants the report's workers: about 5 s
of CPU at 6 metrics and 6 parameters (:mod:`sdre_cli.study.sensitivity`), twice a worker pool's start."""


@dataclass
class Pending:
    """The sensitivity of a study, planned (:func:`start`): its figure count known at once, its work as
    tasks (:meth:`tasks`) for the report's workers or this process, their results made the rows by
    :meth:`collect`; or, without any, the one-line note why."""

    figure_count: int
    note: str = ""
    samples: list[Sample] = field(default_factory=list)
    seed: int = 0
    runs: int = 0
    """The sampled runs, over every scenario."""

    def tasks(self, out: Path, config: dict, several: bool) -> list[tuple]:
        """The tasks ``(kind, fn, *args)`` of :func:`sdre_cli.report.jobs.run_tasks`: per case with rows, one that
        computes the scenarios of its widest level (:func:`widest_level`) and draws its tornado figure into
        ``out`` (:func:`case_figure`); the other scenarios with rows in batches of at most
        :data:`~sdre_cli.study.sensitivity.MAX_RUNS` sampled runs (but one larger scenario)
        (:func:`scenario_rows`)."""
        with_rows = [k for k, s in enumerate(self.samples) if s.has_rows]
        cases: dict[str, list[int]] = {}
        for k in with_rows:
            cases.setdefault(self.samples[k].case, []).append(k)
        tasks, drawn = [], set()
        for case, ks in cases.items():
            level = widest_level(config, list(dict.fromkeys(self.samples[k].level for k in ks)))
            mine = [k for k in ks if self.samples[k].level == level]
            drawn.update(mine)
            picked = {k: self.samples[k] for k in mine}
            tasks.append(("sensitivity", case_figure, out, picked, self.seed, case, level, several))
        batch: dict[int, Sample] = {}  # the other scenarios, in batches of about MAX_RUNS sampled runs
        for k in (k for k in with_rows if k not in drawn):
            if batch and sum(s.runs for s in batch.values()) + self.samples[k].runs > MAX_RUNS:
                tasks.append(("sensitivity-rows", scenario_rows, batch, self.seed))
                batch = {}
            batch[k] = self.samples[k]
        if batch:
            tasks.append(("sensitivity-rows", scenario_rows, batch, self.seed))
        return tasks

    def collect(self, results: list[dict]) -> tuple[pd.DataFrame | None, str, list[tuple[str, str, str]]]:
        """The rows of :func:`table` (or None and the note), and the figures ``(case, level, file)``, from the
        results of :meth:`tasks` (in any order)."""
        if not self.samples:
            return None, self.note, []
        parts: dict[int, list[dict]] = {}
        figs = []
        for r in results:
            parts.update(r["parts"])
            if r["files"]:
                figs.append((r["case"], r["level"], r["files"][0]))
        return _frame(parts), "", figs

    def result(self) -> tuple[pd.DataFrame | None, str]:
        """The rows of :func:`table` computed here (no figure), or None and the one-line note why there are none."""
        part = scenario_rows({k: s for k, s in enumerate(self.samples) if s.has_rows}, self.seed)
        rows, note, _ = self.collect([part])
        return rows, note


def _frame(parts: dict[int, list[dict]]) -> pd.DataFrame:
    """The rows of ``parts`` (per scenario index) as one table of :data:`COLUMNS`, scenarios in index order."""
    return pd.DataFrame([r for k in sorted(parts) for r in parts[k]], columns=list(COLUMNS))


def scenario_rows(samples: dict[int, Sample], seed: int) -> dict:
    """A task of :meth:`Pending.tasks`: the rows of ``samples`` (by their index;
    :func:`~sdre_cli.study.sensitivity.sample_rows`)."""
    return {"parts": {k: sample_rows(s, seed) for k, s in samples.items()}, "files": ()}


def case_figure(out: Path, samples: dict[int, Sample], seed: int, case: str, level: str, several: bool) -> dict:
    """A task of :meth:`Pending.tasks`: the rows of ``samples`` (by their index; the scenarios of ``case`` at
    ``level``) and ``fig_sensitivity_<case>.png`` drawn from them into ``out``."""
    parts = {k: sample_rows(s, seed) for k, s in samples.items()}
    name = f"fig_sensitivity_{case}.png"
    save(tornado(_frame(parts), case, level, several), out / name)
    return {"parts": parts, "files": (name,), "case": case, "level": level}


def start(runs: pd.DataFrame, config: dict) -> Pending:
    """Plan the sensitivity of the study: one :class:`~sdre_cli.study.sensitivity.Sample` per scenario, each
    task (:meth:`Pending.tasks`) given only its scenarios' samples; the rows are the same wherever they run."""
    perturbed = runs["run"].to_numpy() >= 1
    if not perturbed.any():
        return Pending(0, NO_PERTURBED)
    drawn = [c for c in DISPERSION_COLUMNS if c in runs.columns]
    # A column at a time: the block of every drawn column would be 150 MB at 10^6 runs.
    if all(np.isnan(runs[c].to_numpy(dtype=float)[perturbed]).all() for c in drawn):
        return Pending(0, NO_PARAMETERS)
    seed = int((config.get("montecarlo") or {}).get("seed", 0))
    samples = scenario_samples(runs)
    cases = {s.case for s in samples if s.has_rows}
    return Pending(len(cases), samples=samples, seed=seed, runs=sum(s.runs for s in samples))


def table(runs: pd.DataFrame, config: dict) -> tuple[pd.DataFrame | None, str]:
    """The sensitivity rows of the study (:func:`start`), or None and the one-line note why there are none."""
    return start(runs, config).result()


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


def write_csv(out: Path, rows: pd.DataFrame | None, meta: dict) -> None:
    """``sensitivity.csv`` in the report's staging directory ``out`` (nothing without rows)."""
    if rows is not None:
        V.write_csv(out / FILE, rows, meta, kind="sensitivity")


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
