"""Figures of a study: the paper's Figs. 1-10, metric distributions, the robustness sweep, and, for a
study with several controllers, the nominal runs of every controller overlaid and the table
refinement (cost and peak torque against the breakpoints per axis).

Every function returns a matplotlib ``Figure`` (Agg backend, no display needed)
with a title, axis labels with units and a legend wherever more than one line
is drawn. Lines with more points than a figure has pixels are decimated for
drawing only; percentile bands are computed from every sample.

Failed runs have NaN samples after their failure time: they are drawn up to it,
and ``note`` (e.g. the failure's reason, or the runs whose trajectories are
missing) is shown in red above the plot. With no finite sample at all a figure
is replaced by :func:`placeholder`, which says why.
"""

from __future__ import annotations

import warnings

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from sdre_cli.core.attitude import principal_angle  # noqa: E402

MAX_POINTS = 1000
"""Most points drawn per line; more than the figure's width in pixels (880 px)."""

NOMINAL_COLOR = "#d62728"
NOTE_COLOR = "#a00000"
COMPONENT_COLORS = ("#1f77b4", "#2ca02c", "#9467bd")
LINE_STYLES = ("-", "--", ":")  # components often coincide: keep each visible
plt.rcParams.update({"figure.dpi": 110, "axes.grid": True, "grid.alpha": 0.3, "font.size": 10})


def _stride(n: int) -> int:
    return max(1, int(np.ceil(n / MAX_POINTS)))


def placeholder(title: str, message: str, figsize: tuple[float, float] = (8, 4.5)) -> Figure:
    """A figure that says, in place of a plot, why there is nothing to draw."""
    fig, ax = plt.subplots(figsize=figsize, constrained_layout=True)
    ax.set_axis_off()
    ax.text(0.5, 0.5, message, ha="center", va="center", wrap=True, fontsize=12, color=NOTE_COLOR)
    fig.suptitle(title)
    return fig


def _has_data(run: pd.DataFrame, columns: list[str]) -> bool:
    return len(run) > 0 and bool(np.isfinite(run[columns].to_numpy()).any())


def _last_finite_time(t: np.ndarray, values: np.ndarray) -> float | None:
    """Time of the last sample with every value finite, or None when the samples are finite to the end."""
    good = np.isfinite(values).all(axis=1)
    if good.all() or not good.any():
        return None
    return float(t[np.nonzero(good)[0][-1]])


def _note(ax, note: str | None) -> None:
    if note:
        ax.set_title(note, color=NOTE_COLOR, fontsize=9, loc="left")


def _mark_failure(ax, t_fail: float | None) -> None:
    if t_fail is not None:
        ax.axvline(t_fail, color=NOTE_COLOR, ls=":", lw=1.2, label=f"last finite sample t = {t_fail:g} s")


SIGMA_COLUMNS = ["sigma_1", "sigma_2", "sigma_3"]
TAU_COLUMNS = ["tau_1", "tau_2", "tau_3"]


def nominal_attitude(
    run: pd.DataFrame, case: str, threshold_deg: float, fig_no: int | None = None, note: str | None = None
) -> Figure:
    """Attitude error of the nominal run: MRP components and principal angle (paper Figs. 1, 3, 5, 7).

    ``note`` (e.g. why the run failed) is shown above the plot; without any
    finite sample the figure is a :func:`placeholder`.
    """
    title = _title(f"Attitude error, {case}, nominal inertia", fig_no)
    if not _has_data(run, SIGMA_COLUMNS):
        return placeholder(title, note or "no trajectory samples for the nominal run", figsize=(8, 6))
    t = run["t"].to_numpy()
    k = _stride(len(t))
    sigma = run[SIGMA_COLUMNS].to_numpy()
    t_fail = _last_finite_time(t, sigma)
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 6), sharex=True, constrained_layout=True)
    for i in range(3):
        a1.plot(t[::k], sigma[::k, i], color=COMPONENT_COLORS[i], ls=LINE_STYLES[i], label=f"$\\sigma_{i + 1}$")
    _mark_failure(a1, t_fail)
    a1.set_ylabel("MRP $\\sigma$ [-]")
    a1.legend(loc="upper right")
    _note(a1, note)
    a2.plot(t[::k], np.degrees(principal_angle(sigma))[::k], color="k", label="principal angle $4\\,\\arctan|\\sigma|$")
    a2.axhline(threshold_deg, color="grey", ls="--", label=f"settling threshold {threshold_deg:g} deg")
    _mark_failure(a2, t_fail)
    a2.set_yscale("log")
    a2.set_xlim(t[0], t[-1])  # the whole run, also after a failure
    a2.set_ylabel("principal angle [deg]")
    a2.set_xlabel("time [s]")
    a2.legend(loc="upper right")
    fig.suptitle(title)
    return fig


def nominal_torque(
    run: pd.DataFrame, case: str, limit_Nm: float, fig_no: int | None = None, note: str | None = None
) -> Figure:
    """Torque components of the nominal run with the advisory limit (paper Figs. 2, 4, 6, 8).

    ``note`` (e.g. why the run failed) is shown above the plot; without any
    finite sample the figure is a :func:`placeholder`.
    """
    if not _has_data(run, TAU_COLUMNS):
        title = _title(f"Torque, {case}, nominal inertia", fig_no)
        return placeholder(title, note or "no trajectory samples for the nominal run")
    t = run["t"].to_numpy()
    k = _stride(len(t))
    tau = run[TAU_COLUMNS].to_numpy()
    t_fail = _last_finite_time(t, tau)
    fig, ax = plt.subplots(figsize=(8, 4.5), constrained_layout=True)
    for i in range(3):
        ax.plot(
            t[::k],
            run[f"tau_{i + 1}"].to_numpy()[::k],
            color=COMPONENT_COLORS[i],
            ls=LINE_STYLES[i],
            label=f"$\\tau_{i + 1}$",
        )
    peak = _peak(tau)
    _limit_lines(ax, limit_Nm, peak)
    _mark_failure(ax, t_fail)
    ax.set_xlim(t[0], t[-1])  # the whole run, also after a failure
    ax.set_xlabel("time [s]")
    ax.set_ylabel("torque [N m]")
    ax.legend(loc="upper right")
    _note(ax, note)
    fig.suptitle(_title(f"Torque, {case}, nominal inertia (peak |tau_i| = {peak:.3g} N m)", fig_no))
    return fig


def _peak(values: np.ndarray) -> float:
    """Largest finite ``|value|`` (0 when there is none)."""
    finite = np.abs(values[np.isfinite(values)])
    return float(finite.max()) if finite.size else 0.0


def _off_scale_note(ax, text: str) -> None:
    """A small grey note in the lower right corner of ``ax`` (a limit that is off the axis' scale)."""
    ax.text(0.99, 0.04, text, transform=ax.transAxes, ha="right", va="bottom", fontsize=8, color="0.3")


def _limit_lines(ax, limit_Nm: float, peak_Nm: float) -> None:
    """Draw the +/- torque limit; when the torques are far below it, scale to them and say so."""
    ax.axhline(limit_Nm, color="k", ls="--", lw=1, label=f"advisory limit $\\pm${limit_Nm:g} N m")
    ax.axhline(-limit_Nm, color="k", ls="--", lw=1)
    if 0 < peak_Nm < limit_Nm / 3:  # keep small torques readable: the limit is far off scale
        ax.set_ylim(-1.2 * peak_Nm, 1.2 * peak_Nm)
        _off_scale_note(ax, f"limit $\\pm${limit_Nm:g} N m is off scale")
    else:
        top = 1.15 * max(peak_Nm, limit_Nm)
        ax.set_ylim(-top, top)


def _overlay(ax, t: np.ndarray, values: np.ndarray, nominal: np.ndarray | None, ylabel: str) -> None:
    """All runs (rows of ``values``) in grey, the 5-95 % band, and the nominal run (when given).

    NaN samples (after a run's failure) are left out of lines, band and axis limits.
    """
    k = _stride(len(t))
    ts = t[::k]
    segs = np.stack([np.broadcast_to(ts, (len(values), len(ts))), values[:, ::k]], axis=-1)
    ax.add_collection(
        LineCollection(segs, colors="0.55", linewidths=0.5, alpha=0.35, label="Monte Carlo runs"), autolim=False
    )
    if np.isfinite(values).all():
        lo, hi = np.percentile(values, [5, 95], axis=0)
    else:  # nan-aware only when needed: 10x slower
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN time steps: no band there
            lo, hi = np.nanpercentile(values, [5, 95], axis=0)
    ax.fill_between(ts, lo[::k], hi[::k], color="#1f77b4", alpha=0.25, label="5-95 % band")
    if nominal is not None:
        ax.plot(ts, nominal[::k], color=NOMINAL_COLOR, lw=1.4, label="nominal (run 0)")
    finite = values[:, ::k][np.isfinite(values[:, ::k])]
    if finite.size:  # data limits from the finite samples of every run, not only the band
        ax.update_datalim(np.column_stack([[ts[0], ts[-1]], [finite.min(), finite.max()]]))
    ax.set_ylabel(ylabel)
    ax.autoscale_view()


def _pivot(traj: pd.DataFrame, column: str, runs: np.ndarray, n_t: int) -> np.ndarray:
    return traj[column].to_numpy().reshape(len(runs), n_t)


def _runs_and_times(traj: pd.DataFrame) -> tuple[np.ndarray, np.ndarray, int | None]:
    """Run numbers, the time grid, and the row of run 0 (None when its trajectory is absent)."""
    runs = traj["run"].unique()
    t = traj.loc[traj["run"] == runs[0], "t"].to_numpy()
    i0 = int(np.nonzero(runs == 0)[0][0]) if 0 in runs else None
    return runs, t, i0


def _montecarlo_figure(traj, columns, what, case, level, fig_no, note, nrows, figsize):
    """The frame of a Monte Carlo figure: ``(fig, axes, runs, t, i0)``, or ``(placeholder, None, ...)``
    when the scenario has no finite sample of ``columns``."""
    if not _has_data(traj, columns):
        title = _title(f"{what}, {case}, {level} inertia uncertainty", fig_no)
        frame = placeholder(title, note or f"no trajectory samples for {case}/{level}", figsize=figsize)
        return frame, None, None, None, None
    runs, t, i0 = _runs_and_times(traj)
    fig, axes = plt.subplots(nrows, 1, figsize=figsize, sharex=True, constrained_layout=True)
    fig.suptitle(_title(f"{what}, {case}, {level} inertia uncertainty, {len(runs)} runs", fig_no))
    return fig, axes, runs, t, i0


def montecarlo_attitude(
    traj: pd.DataFrame, case: str, level: str, fig_no: int | None = None, note: str | None = None
) -> Figure:
    """All Monte Carlo runs of a scenario: MRP components and principal angle (paper Fig. 9).

    ``note`` (e.g. failed or missing runs) is shown above the plot; without any
    finite sample the figure is a :func:`placeholder`.
    """
    fig, axes, runs, t, i0 = _montecarlo_figure(
        traj, SIGMA_COLUMNS, "Attitude error", case, level, fig_no, note, 4, (8, 9)
    )
    if axes is None:
        return fig
    sig = np.stack([_pivot(traj, f"sigma_{i + 1}", runs, len(t)) for i in range(3)], axis=-1)
    for i in range(3):
        _overlay(axes[i], t, sig[:, :, i], None if i0 is None else sig[i0, :, i], f"$\\sigma_{i + 1}$ [-]")
    ang = np.degrees(principal_angle(sig))
    _overlay(axes[3], t, ang, None if i0 is None else ang[i0], "principal angle [deg]")
    axes[3].set_yscale("log")
    axes[3].set_xlabel("time [s]")
    axes[0].legend(loc="upper right", fontsize=8)
    _note(axes[0], note)
    return fig


def montecarlo_torque(
    traj: pd.DataFrame, case: str, level: str, limit_Nm: float, fig_no: int | None = None, note: str | None = None
) -> Figure:
    """All Monte Carlo runs of a scenario: torque components with the limit (paper Fig. 10).

    ``note`` (e.g. failed or missing runs) is shown above the plot; without any
    finite sample the figure is a :func:`placeholder`.
    """
    fig, axes, runs, t, i0 = _montecarlo_figure(traj, TAU_COLUMNS, "Torque", case, level, fig_no, note, 3, (8, 8))
    if axes is None:
        return fig
    for i in range(3):
        tau = _pivot(traj, f"tau_{i + 1}", runs, len(t))
        _overlay(axes[i], t, tau, None if i0 is None else tau[i0], f"$\\tau_{i + 1}$ [N m]")
        _limit_lines(axes[i], limit_Nm, _peak(tau))
    axes[-1].set_xlabel("time [s]")
    axes[0].legend(loc="upper right", fontsize=8)
    _note(axes[0], note)
    return fig


def distributions(runs: pd.DataFrame, limit_Nm: float, settle_max_s: float) -> Figure:
    """Box plots of settling time, peak torque and effort per scenario, side by side.

    Over the ok runs of each scenario; every scenario gets a box, labelled with
    its count of failed runs when it has any (no box when none is ok).
    """
    groups = []
    labels = []
    several = runs["controller"].nunique() > 1 if "controller" in runs.columns else False
    keys = ["case", "controller", "level"] if several else ["case", "level"]
    for key, g in runs.groupby(keys, sort=False, observed=True):
        ok = g[g["status"] == "ok"]
        groups.append((key, ok))
        n_failed = len(g) - len(ok)
        labels.append("\n".join(map(str, key)) + (f"\n{n_failed} of {len(g)} failed" if n_failed else ""))
    width = max(14, 0.55 * 3 * len(groups))
    fig, axes = plt.subplots(1, 3, figsize=(min(width, 30), 5.5 if several else 5), constrained_layout=True)
    spec = [
        ("settling_time_s", "settling time [s]", settle_max_s, "settling requirement (s)"),
        ("max_torque_Nm", "peak torque max|tau_i| [N m]", limit_Nm, "advisory limit (N m)"),
        ("effort_Nms", "effort integral ||tau|| dt [N m s]", None, None),
    ]
    for ax, (col, label, line, line_label) in zip(axes, spec):
        data = [_finite(g[col]) for _, g in groups]
        ax.boxplot(data, tick_labels=labels, showfliers=True, flierprops={"markersize": 3})
        if any((d > 0).any() for d in data):
            ax.set_yscale("log")
        else:  # nothing a log axis can show (e.g. every run failed)
            ax.text(0.5, 0.7, "no ok run with a value", transform=ax.transAxes, ha="center", color=NOTE_COLOR)
        ax.set_ylabel(label)
        ax.set_xlabel("scenario (case, controller, level)" if several else "scenario (case, level)")
        if several:
            ax.tick_params(axis="x", labelsize=7)
        ax.set_title(label.split(" [")[0])
        if line is not None:
            ax.axhline(line, color=NOMINAL_COLOR, ls="--", lw=1, label=f"{line_label} {line:g}")
            ax.legend(loc="best", fontsize=8)
    fig.suptitle("Distributions of per-run metrics over the Monte Carlo runs")
    return fig


def sweep(table: pd.DataFrame, pass_fraction: float) -> Figure:
    """Fraction of runs meeting the requirements against the sweep level's percent, per case (and
    controller, when the study has several).

    ``table`` is :func:`sdre_cli.study.summary.sweep_table`; error bars are its 95 % Wilson
    intervals, and the dashed line is ``pass_fraction`` (a level passes when the lower bound
    reaches it). Cases are offset slightly along x so their bars do not hide each other.
    """
    if table.empty:
        return placeholder("Robustness sweep", "no sweep level has runs")
    fig, ax = plt.subplots(figsize=(9, 4.8), constrained_layout=True)
    ctrl = table["controller"] if "controller" in table.columns else pd.Series(["-"] * len(table), index=table.index)
    cases = list(dict.fromkeys(zip(table["case"], ctrl)))
    several = len(set(ctrl)) > 1
    pct = np.sort(table["percent"].unique())
    step = float(np.min(np.diff(pct))) if len(pct) > 1 else 1.0
    markers = ("o", "s", "^", "D", "v", "P", "X", "*")
    for i, (case, controller) in enumerate(cases):
        g = table[(table["case"] == case) & (ctrl == controller)]
        label = f"{case}, {controller}" if several else case
        x = g["percent"].to_numpy(dtype=float) + (i - (len(cases) - 1) / 2) * 0.08 * step
        y = g["fraction"].to_numpy(dtype=float)
        err = np.vstack([y - g["wilson_low"].to_numpy(dtype=float), g["wilson_high"].to_numpy(dtype=float) - y])
        err = np.clip(err, 0.0, None)  # rounding may put a bound 1 ulp on the wrong side
        ax.errorbar(x, y, yerr=err, marker=markers[i % len(markers)], ms=4, capsize=3, lw=1, label=label)
    ax.axhline(
        pass_fraction, color=NOMINAL_COLOR, ls="--", lw=1, label=f"pass: Wilson lower bound >= {pass_fraction:g}"
    )
    ax.set_xlabel("inertia uncertainty of the level [%]")
    ax.set_ylabel("fraction of runs meeting the requirements [-]")
    ax.set_ylim(-0.02, 1.02)
    ax.legend(loc="center left", bbox_to_anchor=(1.01, 0.5), fontsize=8)
    ax.set_title("Robustness sweep: fraction meeting the requirements, 95 % Wilson intervals")
    return fig


CONTROLLER_COLORS = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#e377c2", "#17becf")
CONTROLLER_STYLES = ("-", "--", "-.", ":")


def controller_overlay(
    runs: dict[str, pd.DataFrame],
    case: str,
    threshold_deg: float,
    limit_Nm: float,
    notes: dict[str, str] | None = None,
) -> Figure:
    """The nominal runs (run 0) of every controller of a case, overlaid: principal angle and peak torque.

    Top: principal angle ``4 arctan|sigma|`` [deg] (log scale) with the settling threshold;
    middle: ``max_i |tau_i|`` [N m] (the peak-torque metric's integrand) with the advisory
    limit; bottom: the same over the first 1.5x the slowest controller's settling time, where
    the torques differ. One line per controller on each axis, labelled with its name; a
    controller whose nominal trajectory is absent is named in the note above the plot.

    Parameters
    ----------
    runs : dict
        Controller name -> its run-0 trajectory (``t``, ``sigma_*``, ``tau_*``), in legend order.
    notes : dict, optional
        Controller name -> a note (e.g. run 0 failed, trajectory missing).
    """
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
        above = np.nonzero(~(ang < threshold_deg))[0]  # NaN (after a failure) counts as not settled
        settle = max(settle, float(t[min(above[-1] + 1, len(t) - 1)]) if len(above) else 0.0)
        peak = max(peak, _peak(tau))
        t_end = max(t_end, float(t[-1]))
    a1.axhline(threshold_deg, color="grey", ls="--", lw=1, label=f"settling threshold {threshold_deg:g} deg")
    a1.set_yscale("log")
    a1.set_ylabel("principal angle $4\\,\\arctan|\\sigma|$ [deg]")
    a1.set_xlim(0, t_end)
    a1.set_xlabel("time [s]")
    a1.legend(loc="upper right", fontsize=8)
    _note(a1, note)
    t_zoom = min(t_end, max(1.5 * settle, t_end / 50))
    for ax, end in ((a2, t_end), (a3, t_zoom)):
        ax.axhline(limit_Nm, color="k", ls="--", lw=1, label=f"advisory limit {limit_Nm:g} N m")
        ax.set_ylim(0, 1.1 * max(peak, limit_Nm) if peak > limit_Nm / 3 else 1.2 * peak or 1.0)
        if 0 < peak < limit_Nm / 3:
            _off_scale_note(ax, f"limit {limit_Nm:g} N m is off scale")
        ax.set_ylabel("$\\max_i|\\tau_i|$ [N m]")
        ax.set_xlabel("time [s]")
        ax.set_xlim(0, end)
        ax.legend(loc="upper right", fontsize=8)
    a2.set_title("peak torque component over the whole run", fontsize=9)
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


def _finite(values: pd.Series) -> np.ndarray:
    """The finite values (a run that never settles has no settling time to box)."""
    v = values.to_numpy(dtype=float)
    return v[np.isfinite(v)]


def _title(text: str, fig_no: int | None) -> str:
    return f"{text}  (cf. paper Fig. {fig_no})" if fig_no else text


def save(fig: Figure, path_png, svg: bool = False) -> list:
    """Save ``fig`` as PNG (and SVG when asked); close it; return the paths written."""
    paths = [path_png]
    fig.savefig(path_png)
    if svg:
        svg_path = path_png.with_suffix(".svg")
        fig.savefig(svg_path)
        paths.append(svg_path)
    plt.close(fig)
    return paths
