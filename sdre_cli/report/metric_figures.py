"""Figures of the per-run metrics (``runs.parquet``): their distributions per scenario, the
settling-time histograms, and the robustness sweep against its pass rule."""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from matplotlib.figure import Figure
from matplotlib.ticker import NullFormatter

from sdre_cli.report import figstyle as S
from sdre_cli.report.names import distinct
from sdre_cli.study.config import Requirements
from sdre_cli.study.summary import requirement_flags

EFFORT_COLUMNS = ("effort_Nms", "effort_Ns")
"""The effort metric's column, by its schema-5 name first (schema 4 called it ``effort_Ns``)."""

RMS_COLUMN = "rms_torque_Nm"
"""RMS of the applied torque's norm over the run (schema 5); drawn when the study has it."""

DRAWN = ("settling_time_s", "max_torque_Nm", RMS_COLUMN, *EFFORT_COLUMNS)
"""The metrics :func:`distributions` draws (those the study has)."""

FLAT = 1e-9
"""Relative spread below which a metric counts as the same in every run of a scenario."""

REQUIREMENT_NAMES = {
    "within_torque_limit": "peak torque",
    "settled_in_time": "settling",
    "final_pointing_ok": "final pointing",
}


def _finite(values: pd.Series) -> np.ndarray:
    """The finite values (a run that never settles has no settling time to box)."""
    v = values.to_numpy(dtype=float)
    return v[np.isfinite(v)]


def effort_column(runs: pd.DataFrame) -> str | None:
    """The effort column of ``runs`` under either of its names, or None."""
    return next((c for c in EFFORT_COLUMNS if c in runs.columns), None)


def _groups(runs: pd.DataFrame) -> tuple[list, list, bool]:
    several = runs["controller"].nunique() > 1 if "controller" in runs.columns else False
    keys = ["case", "controller", "level"] if several else ["case", "level"]
    groups, labels = [], []
    for key, g in runs.groupby(keys, sort=False, observed=True):
        ok = g[g["status"] == "ok"]
        groups.append((key, ok))
        n_failed = len(g) - len(ok)
        labels.append("\n".join(map(str, key)) + (f"\n{n_failed} of {len(g)} failed" if n_failed else ""))
    return groups, labels, several


def _peak_is_flat(data: list[np.ndarray]) -> bool:
    spread = [np.ptp(d) <= FLAT * np.abs(d).max() for d in data if d.size > 1]
    return bool(spread) and all(spread)


def distribution_columns(runs: pd.DataFrame) -> list[str]:
    """The columns of ``runs`` that :func:`distributions` reads."""
    return [c for c in ("case", "controller", "level", "status", *DRAWN) if c in runs.columns]


def distributions(runs: pd.DataFrame, limits: S.Limits) -> Figure:
    """Box plots per scenario of settling time, peak torque, the torque's RMS (when the study has
    ``rms_torque_Nm``) and effort, side by side, with the requirement lines.

    Over the ok runs of each scenario; every scenario gets a box, labelled with its count of failed
    runs when it has any (no box when none is ok). When the peak torque is the same in every run of
    every scenario, the panel says why.
    """
    # Only the columns drawn: each scenario's rows are copied below, not all 44 columns of them.
    runs = runs[distribution_columns(runs)]
    groups, labels, several = _groups(runs)
    spec = [
        ("settling_time_s", "settling time [s]", limits.settle_max_s, "settling limit {:g} s"),
        ("max_torque_Nm", "peak torque max|tau_i| [N m]", limits.torque_Nm, "torque limit {:g} N m"),
    ]
    if RMS_COLUMN in runs.columns:
        spec.append((RMS_COLUMN, "RMS torque ||tau|| over the run [N m]", None, None))
    effort = effort_column(runs)
    if effort is not None:
        spec.append((effort, "effort integral ||tau|| dt [N m s]", None, None))
    width = min(max(4.7 * len(spec), 0.55 * len(spec) * len(groups)), 30)
    box_h = 5.8 if several else 5.3
    n_pairs = len(distinct(runs, ["case", "controller"] if "controller" in runs.columns else "case"))
    hist_h = 3.4 * int(np.ceil(n_pairs / min(4, n_pairs))) + 1.0
    fig = plt.figure(figsize=(width, box_h + hist_h), layout="constrained")
    top, bottom = fig.subfigures(2, 1, height_ratios=[box_h, hist_h])
    axes = top.subplots(1, len(spec))
    for ax, (col, label, line, line_label) in zip(np.atleast_1d(axes), spec):
        data = [_finite(g[col]) for _, g in groups]
        boxes = ax.boxplot(data, tick_labels=labels, showfliers=True, flierprops={"markersize": 3})
        _distinct_fliers(boxes["fliers"])
        if any((d > 0).any() for d in data):
            ax.set_yscale("log")
        else:  # nothing a log axis can show (e.g. every run failed)
            ax.text(0.5, 0.7, "no ok run with a value", transform=ax.transAxes, ha="center", color=S.NOTE_COLOR)
        ax.set_ylabel(label)
        ax.set_xlabel("scenario (case, controller, level)" if several else "scenario (case, level)")
        if len(groups) > 16:  # a sweep: one tick label per level would overlap
            ax.tick_params(axis="x", labelsize=6, labelrotation=90)
        elif several:
            ax.tick_params(axis="x", labelsize=7)
        ax.set_title(label.split(" [")[0], loc="left")
        if line is not None:
            ax.axhline(line, color=S.NOMINAL_COLOR, ls="--", lw=1, label=line_label.format(line))
            # Above the panel, beside its title: on no box whatever the study, and without the search of
            # loc="best" over every box's vertices (a fifth of this figure's save, twice per draw).
            ax.legend(loc="lower right", bbox_to_anchor=(1.0, 1.0), borderaxespad=0.1, fontsize=8, frameon=False)
        if col == "max_torque_Nm" and _peak_is_flat(data):
            ax.text(
                0.02,
                0.02,
                _flat_peak_text(data, limits, RMS_COLUMN in runs.columns),
                transform=ax.transAxes,
                fontsize=7.5,
                va="bottom",
                ha="left",
                bbox={"boxstyle": "round", "fc": "#fff8e0", "ec": "0.6"},
            )
    top.suptitle("Distributions of per-run metrics over the Monte Carlo runs")
    settling_histograms(runs, limits, bottom)
    return fig


def _distinct_fliers(lines: list) -> None:
    """One marker per distinct flier value of each box: runs share values (a settling time is a whole
    number of output steps), and a 10^6-run study's 78,000 fliers are about 250 points, drawn and
    saved (the SVG) in a fraction of the time; the limits, which the box plot set, stay."""
    for line in lines:
        x, y = np.asarray(line.get_xdata()), np.asarray(line.get_ydata())
        if y.size:
            keep = np.unique(y, return_index=True)[1]
            line.set_data(x[keep], y[keep])


def _flat_peak_text(data: list[np.ndarray], limits: S.Limits, rms: bool) -> str:
    clip = limits.clip_Nm
    at_clip = [clip is not None and d.size and np.allclose(d, clip, rtol=1e-9) for d in data]
    if all(at_clip):
        why = f"every run saturates at the\nactuator clip {clip:g} N m"
    else:
        why = (
            "the peak is the command at t = 0:\nthe initial state is the same in every run\n"
            "and the controller uses the nominal inertia,\nso the inertia sample cannot change it"
        )
        if any(at_clip):
            why += f"\n(or, where it is {clip:g} N m, the actuator clip)"
    after = "\nthe RMS torque (next panel) does move" if rms else ""
    return f"no spread (flat boxes): {why}{after}"


MAX_LEVELS = 6
"""Most levels drawn per histogram panel (evenly chosen; the sweep has 11)."""

CLUSTER_GAP = 1.15
"""A ratio between neighbouring sorted settling times above which they split into two clusters."""


def clusters(times: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """The settling times split at their largest gap (ratio > :data:`CLUSTER_GAP`) when each side holds
    at least 2 % of them (and 2 runs): ``(early, late)``, else None."""
    v = np.sort(times[np.isfinite(times) & (times > 0)])
    if len(v) < 4:
        return None
    ratio = v[1:] / v[:-1]
    j = int(np.argmax(ratio))
    lo, hi = v[: j + 1], v[j + 1 :]
    if ratio[j] <= CLUSTER_GAP or min(len(lo), len(hi)) < max(2, 0.02 * len(v)):
        return None
    return lo, hi


CLUSTER_TEXT = (
    "Two clusters: the principal angle decays in a damped oscillation, and the settling time is when it falls "
    "below the threshold for good. In the early cluster its first dip under the threshold is final; in the late "
    "one the angle dips under it, rebounds above it, and settles only when that rebound falls back below it."
)


def settling_histograms(runs: pd.DataFrame, limits: S.Limits, fig=None) -> Figure:
    """Histograms of the ok runs' settling times, one panel per (case, controller), one step line per
    level (at most :data:`MAX_LEVELS`), with the settling limit; two clusters (:func:`clusters`) are
    marked and explained. Drawn into ``fig`` (e.g. a subfigure) when given.
    """
    several = runs["controller"].nunique() > 1 if "controller" in runs.columns else False
    ctrl = runs["controller"] if "controller" in runs.columns else pd.Series("-", index=runs.index)
    pairs = distinct(pd.DataFrame({"case": runs["case"], "controller": ctrl}), ["case", "controller"])
    ncols = min(4, len(pairs))
    nrows = int(np.ceil(len(pairs) / ncols))
    if fig is None:
        fig = plt.figure(figsize=(4.2 * ncols, 3.4 * nrows + 1.0), layout="constrained")
    axes = fig.subplots(nrows, ncols, squeeze=False)
    any_clusters = False
    for ax, (case, controller) in zip(axes.flat, pairs):
        g = runs[(runs["case"] == case) & (ctrl == controller) & (runs["status"] == "ok")]
        levels = distinct(g, "level")
        if len(levels) > MAX_LEVELS:
            levels = [levels[i] for i in np.unique(np.linspace(0, len(levels) - 1, MAX_LEVELS).round().astype(int))]
        values = _finite(g["settling_time_s"])
        if not values.size or values.min() <= 0:
            ax.text(0.5, 0.5, "no ok run that settles", transform=ax.transAxes, ha="center", color=S.NOTE_COLOR)
        else:
            lo, hi = values.min(), max(values.max(), limits.settle_max_s)
            bins = np.geomspace(lo / 1.05, hi * 1.05, 50)
            for k, lv in enumerate(levels):
                v = _finite(g.loc[g["level"] == lv, "settling_time_s"])
                ax.hist(v, bins=bins, histtype="step", lw=1.3, ls=S.LINE_STYLES[k % 3], label=str(lv))
                split = clusters(v)
                if split is not None:
                    any_clusters = True
                    e, late = split
                    ax.axvspan(e.min(), e.max(), color="#ff7f0e", alpha=0.12, lw=0)
                    ax.annotate(
                        f"{lv}: {len(e)} early ({np.median(e):.3g} s)\nvs {len(late)} late ({np.median(late):.3g} s)",
                        (np.median(e), 0.95 - 0.14 * k),
                        xycoords=("data", "axes fraction"),
                        fontsize=7,
                        va="top",
                        color="#b35900",
                    )
            ax.set_xscale("log")
            ticks = np.unique([float(f"{x:.2g}") for x in np.geomspace(bins[0], bins[-1], 5)])
            ax.set_xticks(ticks, [f"{x:g}" for x in ticks])
            ax.xaxis.set_minor_formatter(NullFormatter())
        ax.axvline(
            limits.settle_max_s, color=S.NOMINAL_COLOR, ls="--", lw=1, label=f"settling limit {limits.settle_max_s:g} s"
        )
        ax.set_title(f"{case}, {controller}" if several else case, fontsize=10)
        ax.set_xlabel("settling time [s]")
        ax.set_ylabel("runs [-]")
    _histogram_legends(fig, list(axes.flat)[: len(pairs)])
    for ax in list(axes.flat)[len(pairs) :]:
        ax.set_axis_off()
    text = f"Settling times of the ok runs (threshold {limits.threshold_deg:g} deg)."
    if any_clusters:
        text += "\n" + CLUSTER_TEXT.replace("the threshold", f"{limits.threshold_deg:g} deg")
    fig.suptitle(S.wrap(text, fig.figure.get_figwidth() - 0.5, 9), fontsize=9)
    return fig


def _histogram_legends(fig, axes: list) -> None:
    """One legend beside the histograms when every panel draws the same levels and limit (a study's usual
    case), so that no panel's legend can cover its tallest bars; else one in each panel."""
    entries = [ax.get_legend_handles_labels() for ax in axes]
    if entries and all(labels == entries[0][1] for _, labels in entries):
        fig.legend(*entries[0], loc="outside right lower", fontsize=7)  # under the title, beside the panels
        return
    for ax in axes:
        ax.legend(loc="upper right", fontsize=7)


def failing_requirement(runs: pd.DataFrame, req: Requirements) -> dict[tuple[str, str, str], str]:
    """Per scenario ``(case, controller, level)``: the requirement its perturbed runs fail most, as
    ``"final pointing: 9 of 200 fail"`` (only scenarios with a failing run)."""
    runs = runs if "controller" in runs.columns else runs.assign(controller="-")
    flags = requirement_flags(runs, req).drop(columns="meets_requirements")
    df = pd.concat([runs[["case", "controller", "level", "run"]], flags], axis=1)
    out = {}
    for key, g in df.groupby(["case", "controller", "level"], sort=False):
        perturbed = g[g["run"] >= 1]
        g = perturbed if len(perturbed) else g
        fails = {REQUIREMENT_NAMES.get(c, c): int((~g[c]).sum()) for c in flags.columns}
        worst = max(fails, key=fails.get)
        if fails[worst]:
            out[key] = f"{worst}: {fails[worst]} of {len(g)} fail"
    return out


def sweep(
    table: pd.DataFrame, pass_fraction: float, failing: dict | None = None, worst: pd.DataFrame | None = None
) -> Figure:
    """Fraction of runs meeting the requirements against the sweep level's percent, per case (and
    controller, when the study has several), drawn against the rule the verdict uses.

    ``table`` is :func:`sdre_cli.study.summary.sweep_table`. The error bars are its 95 % Wilson
    intervals; a level passes when the bar's lower end (the Wilson lower bound) reaches the dashed
    ``pass_fraction``: a filled marker passes, an open one with a red x fails. ``failing``
    (:func:`failing_requirement`) names, at each case's first failing level, the requirement that
    fails most. Cases are offset slightly along x so their bars do not hide each other.

    ``worst`` (columns ``case, controller, level, requirement_margin``, from ``sdre worstcase``;
    :func:`sdre_cli.report.worstcase.sweep_marks`) adds, on a right axis, the worst case's largest
    requirement violation over its limit at each level that has one (stars; above the dotted 0 a
    spacecraft inside the set fails; one that never settles is drawn at the top, marked "inf").
    """
    if table.empty:
        return S.placeholder("Robustness sweep", "no sweep level has runs")
    fig, ax = plt.subplots(figsize=(10, 5.4), constrained_layout=True)
    ctrl = table["controller"] if "controller" in table.columns else pd.Series(["-"] * len(table), index=table.index)
    cases = list(dict.fromkeys(zip(table["case"], ctrl)))
    several = len(set(ctrl)) > 1
    pct = np.sort(table["percent"].unique())
    step = float(np.min(np.diff(pct))) if len(pct) > 1 else 1.0
    markers = ("o", "s", "^", "D", "v", "P", "X", "*")
    marks = []  # (x, worst requirement margin, color) of every level with a worst case
    for i, (case, controller) in enumerate(cases):
        g = table[(table["case"] == case) & (ctrl == controller)]
        label = f"{case}, {controller}" if several else case
        x = g["percent"].to_numpy(dtype=float) + (i - (len(cases) - 1) / 2) * 0.08 * step
        y = g["fraction"].to_numpy(dtype=float)
        low = g["wilson_low"].to_numpy(dtype=float)
        err = np.clip(np.vstack([y - low, g["wilson_high"].to_numpy(dtype=float) - y]), 0.0, None)
        bars = ax.errorbar(x, y, yerr=err, ls="-", lw=1, capsize=3, marker="none", label=label)
        color = bars[0].get_color()
        passes = g["passes"].to_numpy(dtype=bool)
        m = markers[i % len(markers)]
        ax.plot(x[passes], y[passes], m, color=color, ms=6)
        ax.plot(x[~passes], y[~passes], m, mfc="white", mec=color, ms=6)
        ax.plot(x[~passes], low[~passes], "x", color=S.NOMINAL_COLOR, ms=6, mew=1.5)
        if worst is not None:
            w = worst[(worst["case"] == case) & (worst["controller"] == controller)]
            at = dict(zip(g["level"], x))
            marks += [(at[lv], float(v), color) for lv, v in zip(w["level"], w["requirement_margin"]) if lv in at]
        if failing and (~passes).any():
            j = int(np.nonzero(~passes)[0][0])
            why = failing.get((case, controller if "controller" in table.columns else "-", g["level"].iloc[j]))
            if why:
                ax.annotate(
                    f"{case}: {why}",
                    (x[j], low[j]),
                    xytext=(6, -14 - 9 * i),
                    textcoords="offset points",
                    fontsize=7.5,
                    color=color,
                    arrowprops={"arrowstyle": "-", "color": color, "lw": 0.6},
                )
    ax.axhline(
        pass_fraction, color=S.NOMINAL_COLOR, ls="--", lw=1, label=f"pass: Wilson lower bound >= {pass_fraction:g}"
    )
    ax.plot([], [], "ko", ms=6, label="level passes (filled)")
    ax.plot([], [], "o", mfc="white", mec="k", ms=6, label="level fails (open)")
    ax.plot([], [], "x", color=S.NOMINAL_COLOR, ms=6, mew=1.5, label="its Wilson lower bound")
    if marks:
        _worst_marks(ax, marks)
    ax.set_xlabel("inertia uncertainty of the level [%]")
    ax.set_ylabel("fraction of perturbed runs meeting every requirement [-]")
    ax.set_ylim(-0.02, 1.02)
    # Beyond the right axis's ticks and label when the worst cases have one.
    ax.legend(loc="center left", bbox_to_anchor=(1.1 if marks else 1.01, 0.5), fontsize=8)
    ax.set_title(
        "Robustness sweep: a level passes when the lower end of its 95 % Wilson interval reaches the line", fontsize=10
    )
    return fig


def _worst_marks(ax, marks: list[tuple[float, float, str]]) -> None:
    """The worst cases' requirement margins (:func:`sweep`'s ``worst``) on a right axis of ``ax``."""
    right = ax.twinx()
    finite = [v for _, v, _ in marks if np.isfinite(v)]
    lo = min(finite + [-0.1])
    hi = max(finite + [0.1])
    top = hi + 0.15 * (hi - lo)
    for x, v, color in marks:
        y = v if np.isfinite(v) else top
        right.plot(x, y, "*", color=color, mec="k", mew=0.5, ms=11)
        if not np.isfinite(v):
            right.annotate("inf", (x, y), xytext=(0, 6), textcoords="offset points", ha="center", fontsize=7)
    right.axhline(0.0, color="k", ls=":", lw=1)
    right.set_ylim(lo - 0.1 * (hi - lo), top + 0.1 * (hi - lo))
    right.set_ylabel("worst case: largest violation / limit [-] (> 0: fails)")
    ax.plot([], [], "*", color="0.5", mec="k", mew=0.5, ms=11, label="worst inside the set (right axis)")
