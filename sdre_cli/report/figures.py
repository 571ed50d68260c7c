"""Figures of a study: the paper's Figs. 1-8 (the nominal runs), and, for a study with several
controllers, the nominal runs of every controller overlaid and the table refinement (cost and
peak torque against the breakpoints per axis). The Monte Carlo figures (Figs. 9, 10) are in
:mod:`~sdre_cli.report.mc_figures`, the metric distributions and the sweep in
:mod:`~sdre_cli.report.metric_figures`; they are re-exported here.

Every function returns a matplotlib ``Figure`` (see :mod:`~sdre_cli.report.figstyle`). Lines with
more points than a figure has pixels are decimated for drawing only. The time histories have a
second column zoomed to the transient (a few settling times) when the run settles early.

Failed runs have NaN samples after their failure time: they are drawn up to it,
and ``note`` (e.g. the failure's reason, or the runs whose trajectories are
missing) is shown in red above the plot. With no finite sample at all a figure
is replaced by :func:`placeholder`, which says why.
"""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from matplotlib.figure import Figure

from sdre_cli.core.attitude import principal_angle
from sdre_cli.report.figstyle import (
    COMPONENT_COLORS,
    LINE_STYLES,
    MARKERS,
    NOTE_COLOR,
    ZOOM_SETTLING_TIMES,
    Limits,
    angle_lines,
    component,
    mark_failure,
    mark_peak,
    placeholder,
    save,
    torque_scale,
    wrap,
    zoom_end,
    zoom_title,
)
from sdre_cli.report.figstyle import note as _note
from sdre_cli.report.figstyle import peak as _peak
from sdre_cli.report.figstyle import stride as _stride
from sdre_cli.report.figstyle import title as _title
from sdre_cli.report.mc_figures import montecarlo_attitude, montecarlo_torque
from sdre_cli.report.metric_figures import distributions, failing_requirement, settling_histograms, sweep

__all__ = [
    "Limits",
    "controller_overlay",
    "ZOOM_SETTLING_TIMES",
    "distributions",
    "failing_requirement",
    "montecarlo_attitude",
    "montecarlo_torque",
    "nominal_attitude",
    "nominal_torque",
    "placeholder",
    "refinement",
    "save",
    "settling_histograms",
    "settling_s",
    "sweep",
]

SIGMA_COLUMNS = ["sigma_1", "sigma_2", "sigma_3"]
TAU_COLUMNS = ["tau_1", "tau_2", "tau_3"]
COINCIDE = 0.02
"""Two components whose largest difference is below this fraction of the largest |component| are
named as coinciding in the legend (their lines lie on each other)."""


def settling_s(runs: pd.DataFrame, case: str, controller: str, level: str, run: int | None = None) -> float | None:
    """A scenario's settling time (s) from ``runs.parquet``: of one run, or the median over its ok runs;
    None when it has none (no run settles)."""
    g = runs[(runs["case"] == case) & (runs["level"] == level) & (runs["status"] == "ok")]
    if "controller" in runs.columns:
        g = g[g["controller"] == controller]
    if run is not None:
        g = g[g["run"] == run]
    v = g["settling_time_s"].to_numpy(dtype=float)
    v = v[np.isfinite(v)]
    return float(np.median(v)) if v.size else None


def _has_data(run: pd.DataFrame, columns: list[str]) -> bool:
    return len(run) > 0 and bool(np.isfinite(run[columns].to_numpy()).any())


def _last_finite_time(t: np.ndarray, values: np.ndarray) -> float | None:
    """Time of the last sample with every value finite, or None when the samples are finite to the end."""
    good = np.isfinite(values).all(axis=1)
    if good.all() or not good.any():
        return None
    return float(t[np.nonzero(good)[0][-1]])


def _columns(t: np.ndarray, settle_s: float | None, width: float, height: float, nrows: int, note: str | None):
    """``(fig, axes[nrows, ncols], ends)``: the whole run, and the transient when it is short; ``note``
    in red under the figure's title."""
    end = zoom_end(settle_s, float(t[-1]))
    ends = [None] if end is None else [None, end]
    w = width * (1.6 if end else 1)
    # A fixed layout: the constrained one's solver takes about half of the save time.
    fig, axes = plt.subplots(nrows, len(ends), figsize=(w, height), squeeze=False)
    top = 1.0 - (1.05 if note else 0.75) / height
    fig.subplots_adjust(left=1.05 / w, right=1.0 - 0.2 / w, top=top, bottom=0.5 / height, hspace=0.2, wspace=0.2)
    if note:
        note = wrap(note, w - 1.25, 9)
        fig.text(1.05 / w, top + 0.5 / height, note, color=NOTE_COLOR, fontsize=9, va="center")
    for j, e in enumerate(ends):
        axes[0, j].set_title("whole run" if e is None else zoom_title(e), fontsize=9)
        axes[-1, j].set_xlabel("time [s]")
        for i in range(1, nrows):
            axes[i, j].sharex(axes[0, j])
            axes[i - 1, j].tick_params(axis="x", labelbottom=False)  # the bottom row's labels read for all
    return fig, axes, ends


def _window(t: np.ndarray, end: float | None) -> np.ndarray:
    """Sample indices drawn over ``t <= end`` (all when None), decimated to the figure's pixels."""
    n = len(t) if end is None else int(np.searchsorted(t, end, side="right"))
    return np.arange(0, n, _stride(n))


def _coinciding(values: np.ndarray, symbol: str) -> str | None:
    """Legend text naming the components of ``values`` (columns) whose lines lie on each other."""
    scale = _peak(values)
    pairs = []
    for i in range(values.shape[1]):
        for j in range(i + 1, values.shape[1]):
            d = _peak(values[:, i] - values[:, j])
            if scale > 0 and d < COINCIDE * scale:
                pairs.append(f"{component(symbol, i + 1)} and {component(symbol, j + 1)} coincide (|diff| <= {d:.2g})")
    return "; ".join(pairs) or None


def _components(ax, t, values, idx, symbol, note_text=None):
    """The three components, each with its own colour, line style and markers (offset so that
    coinciding lines still show each marker)."""
    n = len(idx)
    for i in range(values.shape[1]):
        ax.plot(
            t[idx],
            values[idx, i],
            color=COMPONENT_COLORS[i],
            ls=LINE_STYLES[i],
            marker=MARKERS[i],
            ms=4,
            mfc="none",
            markevery=(i * max(1, n // 36), max(1, n // 12)),
            label=component(symbol, i + 1),
        )
    if note_text:
        ax.plot([], [], " ", label=note_text)


def nominal_attitude(
    run: pd.DataFrame,
    case: str,
    limits: Limits,
    settle_s: float | None = None,
    fig_no: int | None = None,
    note: str | None = None,
) -> Figure:
    """Attitude error of the nominal run: MRP components and principal angle (paper Figs. 1, 3, 5, 7).

    ``settle_s`` is the run's settling time (s, ``runs.parquet``): marked on the angle, and the unit of
    the zoomed transient column. Every attitude requirement of ``limits`` is marked. ``note`` (e.g. why
    the run failed) is shown above the plot; without any finite sample the figure is a
    :func:`placeholder`.
    """
    title = _title(f"Attitude error, {case}, nominal inertia", fig_no)
    if not _has_data(run, SIGMA_COLUMNS):
        return placeholder(title, note or "no trajectory samples for the nominal run", figsize=(8, 6))
    t = run["t"].to_numpy()
    sigma = run[SIGMA_COLUMNS].to_numpy()
    angle = np.degrees(principal_angle(sigma))
    t_fail = _last_finite_time(t, sigma)
    fig, axes, ends = _columns(t, settle_s, 8, 6.5, 2, note)
    same = _coinciding(sigma, "σ")
    for j, end in enumerate(ends):
        idx = _window(t, end)
        a1, a2 = axes[0, j], axes[1, j]
        _components(a1, t, sigma, idx, "σ", same if j == 0 else None)
        mark_failure(a1, t_fail)
        a1.set_ylabel("MRP σ [-]")
        a2.plot(t[idx], angle[idx], color="k", label="principal angle 4 arctan|σ|")
        angle_lines(a2, limits, settle_s)
        mark_failure(a2, t_fail)
        a2.set_yscale("log")
        a2.set_xlim(t[0], t[-1] if end is None else end)  # the whole run, also after a failure
        a2.set_ylabel("principal angle [deg]")
    axes[0, 0].legend(loc="upper right", fontsize=8)
    axes[1, 0].legend(loc="upper right", fontsize=7)
    fig.suptitle(title)
    return fig


def nominal_torque(
    run: pd.DataFrame,
    case: str,
    limits: Limits,
    settle_s: float | None = None,
    fig_no: int | None = None,
    note: str | None = None,
) -> Figure:
    """Torque components of the nominal run with the torque limit (paper Figs. 2, 4, 6, 8); the peak
    is marked, and the transient has a zoomed column when the run settles early (``settle_s``, s).

    ``note`` (e.g. why the run failed) is shown above the plot; without any
    finite sample the figure is a :func:`placeholder`.
    """
    if not _has_data(run, TAU_COLUMNS):
        title = _title(f"Torque, {case}, nominal inertia", fig_no)
        return placeholder(title, note or "no trajectory samples for the nominal run")
    t = run["t"].to_numpy()
    tau = run[TAU_COLUMNS].to_numpy()
    t_fail = _last_finite_time(t, tau)
    fig, axes, ends = _columns(t, settle_s, 8, 4.8, 1, note)
    top = _peak(tau)
    j_peak = int(np.argmax(np.where(np.isfinite(tau), np.abs(tau), -1).max(axis=1)))
    i_peak = int(np.argmax(np.abs(np.nan_to_num(tau[j_peak]))))
    for j, end in enumerate(ends):
        ax = axes[0, j]
        idx = _window(t, end)
        idx = np.union1d(idx, [j_peak]) if j_peak <= idx[-1] else idx  # the peak sample is always drawn
        _components(ax, t, tau, idx, "τ", _coinciding(tau, "τ") if j == 0 else None)
        torque_scale(ax, limits, top)
        mark_peak(ax, t, tau[:, i_peak])
        mark_failure(ax, t_fail)
        ax.set_xlim(t[0], t[-1] if end is None else end)  # the whole run, also after a failure
        ax.set_ylabel("torque [N m]")
    axes[0, 0].legend(loc="upper right", fontsize=8)
    fig.suptitle(_title(f"Torque, {case}, nominal inertia (peak |tau_i| = {top:.3g} N m)", fig_no))
    return fig


CONTROLLER_COLORS = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#e377c2", "#17becf")
CONTROLLER_STYLES = ("-", "--", "-.", ":")


def controller_overlay(
    runs: dict[str, pd.DataFrame],
    case: str,
    threshold_deg: float,
    limit_Nm: float,
    notes: dict[str, str] | None = None,
    limits: Limits | None = None,
) -> Figure:
    """The nominal runs (run 0) of every controller of a case, overlaid: principal angle and peak torque.

    Top: principal angle ``4 arctan|sigma|`` [deg] (log scale) with the settling threshold and
    limit; middle: ``max_i |tau_i|(t)`` [N m] (the time history whose largest value is the
    peak-torque metric) with the torque limit (and the actuator clip); bottom: the same over the
    first 1.5x the slowest controller's settling time, where
    the torques differ. One line per controller on each axis, labelled with its name; a
    controller whose nominal trajectory is absent is named in the note above the plot.

    Parameters
    ----------
    runs : dict
        Controller name -> its run-0 trajectory (``t``, ``sigma_*``, ``tau_*``), in legend order.
    notes : dict, optional
        Controller name -> a note (e.g. run 0 failed, trajectory missing).
    limits : Limits, optional
        Every limit to mark; by default the threshold (deg) and torque limit (N m) given.
    """
    if limits is None:
        limits = Limits(limit_Nm, threshold_deg, float("inf"))
    title = f"Nominal runs of every controller, {case}"
    drawn = {c: r for c, r in runs.items() if _has_data(r, SIGMA_COLUMNS)}
    notes = dict(notes or {})
    for c in runs:
        if c not in drawn:
            notes.setdefault(c, "no trajectory samples for run 0")
    note = "; ".join(f"{c}: {n}" for c, n in notes.items()) or None
    if not drawn:
        return placeholder(title, note or "no trajectory samples", figsize=(9, 7))
    fig, (a1, a2, a3) = plt.subplots(3, 1, figsize=(9, 10), constrained_layout=True)
    t_end = 0.0
    peak = 0.0
    settle = 0.0  # the slowest controller's settling time: the zoomed torque panel ends past it
    for i, (c, r) in enumerate(drawn.items()):
        t = r["t"].to_numpy()
        k = _stride(len(t))
        style = {"color": CONTROLLER_COLORS[i % len(CONTROLLER_COLORS)], "ls": CONTROLLER_STYLES[i % 4], "lw": 1.3}
        ang = np.degrees(principal_angle(r[SIGMA_COLUMNS].to_numpy()))
        a1.plot(t[::k], ang[::k], label=c, **style)
        tau = np.abs(r[TAU_COLUMNS].to_numpy()).max(axis=1)
        a2.plot(t[::k], tau[::k], label=c, **style)
        a3.plot(t, tau, label=c, **style)  # every sample: the zoomed panel shows few of them
        above = np.nonzero(~(ang < limits.threshold_deg))[0]  # NaN (after a failure) counts as not settled
        settle = max(settle, float(t[min(above[-1] + 1, len(t) - 1)]) if len(above) else 0.0)
        peak = max(peak, _peak(tau))
        t_end = max(t_end, float(t[-1]))
    angle_lines(a1, limits)
    a1.set_yscale("log")
    a1.set_ylabel("principal angle 4 arctan|σ| [deg]")
    a1.set_xlim(0, t_end)
    a1.set_xlabel("time [s]")
    a1.legend(loc="upper right", fontsize=8)
    _note(a1, note)
    t_zoom = min(t_end, max(1.5 * settle, t_end / 50))
    for ax, end in ((a2, t_end), (a3, t_zoom)):
        torque_scale(ax, limits, peak, symmetric=False)
        ax.set_ylabel("maxᵢ|τᵢ| [N m]")
        ax.set_xlabel("time [s]")
        ax.set_xlim(0, end)
        ax.legend(loc="upper right", fontsize=8)
    a2.set_title("largest torque component maxᵢ|τᵢ(t)| over the whole run", fontsize=9)
    a3.set_title(f"the same, first {t_zoom:.4g} s (1.5x the slowest settling time)", fontsize=9)
    fig.suptitle(title)
    return fig


def refinement(rows: pd.DataFrame, exact: pd.DataFrame | None, case: str, exact_name: str | None) -> Figure:
    """Cost ``J`` and peak torque of the gain tables against their breakpoints per axis, for one case.

    ``rows`` is :func:`sdre_cli.report.compare.refinement` for the case (nominal and p50
    statistics); ``exact`` the comparison rows of the exact SDRE (drawn as horizontal
    lines), or None.
    """
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.5), constrained_layout=True)
    spec = [("cost J [-]", "cost J (paper eq. 18) [-]"), ("peak torque [N m]", "peak torque max|tau_i| [N m]")]
    for ax, (col, label) in zip(axes, spec):
        for j, ((stat, level), g) in enumerate(rows.groupby(["statistic", "level"], sort=False)):
            where = "" if stat.startswith("nominal") else f", {level}"
            color = CONTROLLER_COLORS[j % len(CONTROLLER_COLORS)]
            ax.plot(
                g["breakpoints per axis"],
                g[col],
                marker="os"[j % 2],
                ms=8 - 3 * (j % 2),
                ls=CONTROLLER_STYLES[j % 4],
                color=color,
                label=f"tables, {stat}{where}",
            )
            if exact is not None:
                e = exact[(exact["statistic"] == stat) & (exact["level"] == level)]
                if len(e):
                    ax.axhline(float(e[col].iloc[0]), color=color, ls="--", lw=1, label=f"{exact_name}, {stat}{where}")
        ax.set_xticks(sorted(set(rows["breakpoints per axis"])))
        ax.set_xlabel("breakpoints per axis of the gain table [-]")
        ax.set_ylabel(label)
        ax.set_title(label.split(" [")[0])
        ax.legend(loc="best", fontsize=8)
    missing = "" if exact is not None and len(exact) else " (no exact SDRE, sdre-online, in this study)"
    fig.suptitle(f"Table refinement, {case}: cost and peak torque against the grid{missing}")
    return fig
