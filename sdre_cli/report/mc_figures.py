"""The Monte Carlo figures of one scenario (paper Figs. 9 and 10), drawn from an
:class:`~sdre_cli.report.envelopes.Envelope` (one streaming pass over its trajectories).

Each row is one quantity; the left column is the whole run, the right one (when the scenario
settles early) the transient, :data:`~sdre_cli.report.figstyle.ZOOM_SETTLING_TIMES` settling
times long. Up to :data:`~sdre_cli.report.envelopes.LINE_RUNS` runs are thin transparent lines;
above that, a density image of the runs. The 5-95 % band is drawn above them, the nominal run
(run 0) above the band.
"""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.collections import LineCollection
from matplotlib.colors import ListedColormap, LogNorm
from matplotlib.figure import Figure

from sdre_cli.report import figstyle as S
from sdre_cli.report.envelopes import Envelope

BAND_COLOR = "#1f77b4"
SHOWN_MERGE = 4
"""Histogram bins merged into one cell of the density image (128 / 4 = 32 cells per column)."""
DENSITY_CMAP = ListedColormap(plt.get_cmap("Greys")(np.linspace(0.25, 1.0, 256)))
"""Greys without the white end: a cell with one run still shows."""
PANEL_POINTS = 600
"""Most time columns drawn per panel: about its width in pixels (two panels side by side)."""


def _panel(ax, env: Envelope, channel: str, end: float | None, ylabel: str, colorbar: bool = True) -> None:
    """Runs (lines or density), band and nominal run of one channel, over ``t <= end`` (all when None)."""
    t = env.t
    sel = np.ones(len(t), bool) if end is None else t <= end
    idx = np.nonzero(sel)[0]
    keep = idx[:: max(1, int(np.ceil(len(idx) / PANEL_POINTS)))]
    sel = np.zeros(len(t), bool)
    sel[keep] = True
    sel[idx[-1]] = True
    ts = t[sel]
    if env.lines is not None:
        v = env.lines[channel][:, sel]
        segs = np.stack([np.broadcast_to(ts, v.shape), v], axis=-1)
        ax.add_collection(
            LineCollection(segs, colors="0.45", linewidths=0.4, alpha=0.25, label="Monte Carlo runs", zorder=1),
            autolim=False,
        )
        finite = v[np.isfinite(v)]
    else:
        edges, counts = env.edges[channel][sel][:, ::SHOWN_MERGE], env.counts[channel][sel]
        counts = counts.reshape(len(counts), -1, SHOWN_MERGE).sum(axis=2)  # coarser bins: fuller cells
        tx = np.concatenate([ts, [ts[-1] + (ts[-1] - ts[-2] if len(ts) > 1 else 1.0)]])
        x = np.broadcast_to(tx[:, None], (len(tx), edges.shape[1]))
        y = np.vstack([edges, edges[-1:]])
        c = np.where(counts > 0, counts, np.nan)
        top = max(2.0, float(np.nanpercentile(c, 99)))
        image = ax.pcolormesh(x, y, c, cmap=DENSITY_CMAP, norm=LogNorm(vmin=1, vmax=top), zorder=1)
        if colorbar:
            plt.colorbar(image, ax=ax, pad=0.01, label="runs per cell")
        finite = np.concatenate([env.low[channel][sel], env.high[channel][sel]])
        finite = finite[np.isfinite(finite)]
    lo, hi = env.low[channel][sel], env.high[channel][sel]
    band = "5-95 % band" + ("" if env.exact else " (from the density, within a bin)")
    alpha = 0.35 if env.lines is not None else 0.2  # lighter over a density image, which it would hide
    ax.fill_between(ts, lo, hi, color=BAND_COLOR, alpha=alpha, lw=0, label=band, zorder=3)
    ax.plot(ts, lo, color=BAND_COLOR, lw=0.8, zorder=3)
    ax.plot(ts, hi, color=BAND_COLOR, lw=0.8, zorder=3)
    if env.run0 is not None:
        ax.plot(ts, env.run0[channel][sel], color=S.NOMINAL_COLOR, lw=1.3, label="nominal (run 0)", zorder=4)
    if finite.size:  # data limits from the finite samples of every run, not only the band
        ax.update_datalim(np.column_stack([[ts[0], ts[-1]], [finite.min(), finite.max()]]))
    ax.set_xlim(ts[0], ts[-1])
    ax.set_ylabel(ylabel)
    ax.autoscale_view(scalex=False)


def _frame(env: Envelope, columns, what, case, level, fig_no, note, nrows, zoom_s, height):
    """``(fig, axes[nrows, ncols], ends)`` of a Monte Carlo figure, or ``(placeholder, None, None)``."""
    t_title = S.title(f"{what}, {case}, {level} inertia uncertainty", fig_no)
    if not env.has_data(columns):
        return S.placeholder(t_title, note or f"no trajectory samples for {case}/{level}", (8, height)), None, None
    end = S.zoom_end(zoom_s / S.ZOOM_SETTLING_TIMES if zoom_s else None, float(env.t[-1]))
    ends = [None] if end is None else [None, end]
    width = 8 if end is None else 13
    # A fixed layout: the constrained one's solver takes half of the save time of these many panels.
    fig, axes = plt.subplots(nrows, len(ends), figsize=(width, height), squeeze=False)
    top = 1.0 - (1.0 if note else 0.7) / height
    fig.subplots_adjust(
        left=1.05 / width, right=1.0 - 0.2 / width, top=top, bottom=0.5 / height, hspace=0.22, wspace=0.2
    )
    for j in range(len(ends)):
        for i in range(1, nrows):
            axes[i, j].sharex(axes[0, j])
            axes[i - 1, j].tick_params(axis="x", labelbottom=False)  # the bottom row's labels read for all
    how = "lines" if env.lines is not None else "density image"
    fig.suptitle(S.title(f"{what}, {case}, {level} inertia uncertainty, {env.n_runs} runs ({how})", fig_no))
    for j, e in enumerate(ends):
        axes[0, j].set_title("whole run" if e is None else S.zoom_title(e), fontsize=9)
        axes[-1, j].set_xlabel("time [s]")
    if note:  # under the figure's title: the panels' titles name the columns
        note = S.wrap(note, width - 1.25, 9)
        fig.text(1.05 / width, top + 0.5 / height, note, color=S.NOTE_COLOR, fontsize=9, va="center")
    return fig, axes, ends


def montecarlo_attitude(
    env: Envelope,
    case: str,
    level: str,
    limits: S.Limits,
    settle_s: float | None = None,
    fig_no: int | None = None,
    note: str | None = None,
) -> Figure:
    """All Monte Carlo runs of a scenario: MRP components and principal angle (paper Fig. 9).

    ``settle_s`` (s) is the scenario's median settling time: marked on the principal-angle panel and
    the length unit of the zoom. The principal-angle panel marks every attitude requirement.
    """
    zoom = None if settle_s is None else S.ZOOM_SETTLING_TIMES * settle_s
    fig, axes, ends = _frame(env, ["sigma_1"], "Attitude error", case, level, fig_no, note, 4, zoom, 9.5)
    if axes is None:
        return fig
    for j, end in enumerate(ends):
        for i in range(3):
            _panel(axes[i, j], env, f"sigma_{i + 1}", end, S.component("σ", i + 1) + " [-]", j == len(ends) - 1)
        a = axes[3, j]
        _panel(a, env, "angle_deg", end, "principal angle [deg]", j == len(ends) - 1)
        a.set_yscale("log")
        S.angle_lines(a, limits, settle_s, "median settling time")
        a.set_xlim(env.t[0], env.t[-1] if end is None else end)
    axes[0, 0].legend(loc="upper right", fontsize=8)
    axes[3, 0].legend(loc="upper right", fontsize=7)
    return fig


def montecarlo_torque(
    env: Envelope,
    case: str,
    level: str,
    limits: S.Limits,
    settle_s: float | None = None,
    fig_no: int | None = None,
    note: str | None = None,
) -> Figure:
    """All Monte Carlo runs of a scenario: torque components with the torque limit (paper Fig. 10);
    the nominal run's peak is marked."""
    zoom = None if settle_s is None else S.ZOOM_SETTLING_TIMES * settle_s
    fig, axes, ends = _frame(env, ["tau_1"], "Torque", case, level, fig_no, note, 3, zoom, 8.5)
    if axes is None:
        return fig
    for j, end in enumerate(ends):
        for i in range(3):
            c = f"tau_{i + 1}"
            _panel(axes[i, j], env, c, end, S.component("τ", i + 1) + " [N m]", j == len(ends) - 1)
            top = max(S.peak(env.low[c]), S.peak(env.high[c]))
            if env.lines is not None:
                top = max(top, S.peak(env.lines[c]))
            S.torque_scale(axes[i, j], limits, top)
            if env.run0 is not None:
                S.mark_peak(axes[i, j], env.t, env.run0[c])
            axes[i, j].set_xlim(env.t[0], env.t[-1] if end is None else end)
    axes[0, 0].legend(loc="lower right", fontsize=8)
    return fig
