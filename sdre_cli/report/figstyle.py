"""What every figure of the report shares: the limits it marks, styles, the transient's zoom,
titles, notes, placeholders and saving.

Every figure is a matplotlib ``Figure`` (Agg backend, no display needed) with a title, axis labels
with units, and a legend wherever more than one line is drawn. Requirement lines are labelled
"<requirement> <value> <unit>", e.g. "settling limit 1000 s", "torque limit 0.02 N m".

A figure's cost is matplotlib's work per tick, text and draw, not its data, so the figures keep it
down: :func:`save` fixes the ticks once (:func:`freeze_ticks`) and the SVG reuses the PNG's layout;
symbols are plain Unicode (``σ₁``, ``10⁻³``: :func:`component`, :func:`plain_power`), never mathtext;
long text is broken once by :func:`wrap`, never with ``wrap=True``; stacked panels that share their
time axis label it on the bottom row only.
"""

from __future__ import annotations

import math
import re
import textwrap
from dataclasses import dataclass

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.font_manager import FontProperties  # noqa: E402
from matplotlib.textpath import text_to_path  # noqa: E402
from matplotlib.ticker import FixedFormatter, FixedLocator  # noqa: E402

from sdre_cli.study.config import Requirements  # noqa: E402

MAX_POINTS = 1000
"""Most points drawn per line; more than the figure's width in pixels (880 px)."""

NOMINAL_COLOR = "#d62728"
NOTE_COLOR = "#a00000"
LIMIT_COLOR = "k"
COMPONENT_COLORS = ("#1f77b4", "#2ca02c", "#9467bd")
LINE_STYLES = ("-", "--", ":")
MARKERS = ("o", "s", "^")  # components often coincide: style, marker and colour each tell them apart
ZOOM_SETTLING_TIMES = 3.0
"""The zoomed panel spans this many settling times from t = 0."""
ZOOM_MAX_FRACTION = 0.6
"""No zoomed panel when it would span more than this fraction of the run (it would show little more)."""

plt.rcParams.update(
    {
        "figure.dpi": 110,
        "axes.grid": True,
        "grid.alpha": 0.3,
        "font.size": 10,
        # Titles at the top of their axes, not moved above top tick labels (no figure has any): the
        # automatic placement measures every tick label again at every draw (an eighth of a figure's).
        "axes.titley": 1.0,
    }
)


@dataclass(frozen=True)
class Limits:
    """The requirements a figure marks, and the actuator's hard clip.

    Attributes
    ----------
    torque_Nm : float
        Peak-torque requirement, ``max_i |tau_i| <=`` it (N m).
    threshold_deg : float
        Settling threshold of the principal angle (deg).
    settle_max_s : float
        Settling-time requirement (s).
    final_angle_max_deg : float or None
        Final-pointing requirement at the end of the run (deg); None: none.
    clip_Nm : float or None
        The actuator's hard limit (largest axis, N m): the applied torque is clipped there; None: none.
    """

    torque_Nm: float
    threshold_deg: float
    settle_max_s: float
    final_angle_max_deg: float | None = None
    clip_Nm: float | None = None

    @classmethod
    def of(cls, req: Requirements, config: dict | None = None) -> Limits:
        """The limits of a study's requirements and (normalized) config document."""
        clip = ((config or {}).get("actuator") or {}).get("torque_limit_Nm")
        clip = None if clip is None else float(np.max(clip))
        return cls(
            req.torque_limit_Nm, req.settle_threshold_deg, req.settling_time_max_s, req.final_angle_max_deg, clip
        )


def torque_lines(ax, limits: Limits, symmetric: bool = True) -> None:
    """The torque requirement (and the actuator clip when it differs) as horizontal lines."""
    clip = limits.clip_Nm
    same = clip is not None and math.isclose(clip, limits.torque_Nm, rel_tol=1e-12)
    label = f"torque limit {limits.torque_Nm:g} N m" + (" (= actuator clip)" if same else "")
    for sign in (1, -1) if symmetric else (1,):
        ax.axhline(sign * limits.torque_Nm, color=LIMIT_COLOR, ls="--", lw=1, label=label if sign > 0 else None)
    if clip is not None and not same:
        for sign in (1, -1) if symmetric else (1,):
            ax.axhline(
                sign * clip, color="#8c564b", ls="-.", lw=1, label=f"actuator clip {clip:g} N m" if sign > 0 else None
            )


def angle_lines(ax, limits: Limits, settle_s: float | None = None, settle_label: str = "settling time") -> None:
    """On a principal-angle axis: the settling threshold, the settling limit, the settling time
    (when given) and the final-pointing limit (when set)."""
    ax.axhline(
        limits.threshold_deg, color="grey", ls="--", lw=1, label=f"settling threshold {limits.threshold_deg:g} deg"
    )
    if np.isfinite(limits.settle_max_s):
        ax.axvline(
            limits.settle_max_s, color=LIMIT_COLOR, ls="--", lw=1, label=f"settling limit {limits.settle_max_s:g} s"
        )
    if settle_s is not None and np.isfinite(settle_s):
        ax.axvline(settle_s, color="#ff7f0e", ls="-", lw=1.2, label=f"{settle_label} {settle_s:.4g} s")
    if limits.final_angle_max_deg is not None:
        ax.axhline(
            limits.final_angle_max_deg,
            color="#8c564b",
            ls=":",
            lw=1.4,
            label=f"final pointing limit {limits.final_angle_max_deg:g} deg (at the end)",
        )


def zoom_end(settle_s: float | None, t_end: float) -> float | None:
    """End of the zoomed transient panel (s): :data:`ZOOM_SETTLING_TIMES` settling times, or None when
    there is no settling time or the zoom would span most of the run anyway."""
    if settle_s is None or not np.isfinite(settle_s) or settle_s <= 0:
        return None
    end = ZOOM_SETTLING_TIMES * settle_s
    return end if end <= ZOOM_MAX_FRACTION * t_end else None


def zoom_title(end: float) -> str:
    return f"first {end:.4g} s ({ZOOM_SETTLING_TIMES:g} settling times)"


def stride(n: int) -> int:
    return max(1, int(np.ceil(n / MAX_POINTS)))


def peak(values: np.ndarray) -> float:
    """Largest finite ``|value|`` (0 when there is none)."""
    finite = np.abs(values[np.isfinite(values)])
    return float(finite.max()) if finite.size else 0.0


def off_scale_note(ax, text: str) -> None:
    """A small grey note in the lower right corner of ``ax`` (a limit that is off the axis' scale)."""
    ax.text(0.99, 0.04, text, transform=ax.transAxes, ha="right", va="bottom", fontsize=8, color="0.3")


def torque_scale(ax, limits: Limits, peak_Nm: float, symmetric: bool = True) -> None:
    """Draw the torque limits; when the torques are far below them, scale to the torques and say so."""
    torque_lines(ax, limits, symmetric)
    bottom = -1 if symmetric else 0
    if 0 < peak_Nm < limits.torque_Nm / 3:  # keep small torques readable: the limit is far off scale
        ax.set_ylim(1.2 * bottom * peak_Nm, 1.2 * peak_Nm)
        off_scale_note(ax, f"torque limit {limits.torque_Nm:g} N m is off scale")
    else:
        top = 1.15 * max(peak_Nm, limits.torque_Nm)
        ax.set_ylim(bottom * top, top)


def mark_peak(ax, t: np.ndarray, values: np.ndarray) -> None:
    """A marker and a label at the largest ``|value|`` of one line."""
    v = np.where(np.isfinite(values), np.abs(values), -1.0)
    if not len(v) or v.max() < 0:
        return
    j = int(np.argmax(v))
    ax.plot([t[j]], [values[j]], "o", ms=6, mfc="none", mec=NOMINAL_COLOR, mew=1.5, zorder=6)
    ax.annotate(
        f"peak {abs(values[j]):.3g} N m at t = {t[j]:.4g} s",
        (t[j], values[j]),
        xytext=(12, -4 if values[j] > 0 else 4),
        textcoords="offset points",
        fontsize=8,
        color=NOMINAL_COLOR,
        va="top" if values[j] > 0 else "bottom",
    )


def wrap(text: str, width_in: float, fontsize: float) -> str:
    """``text`` broken at spaces into lines at most about ``width_in`` (inches) wide at ``fontsize`` (pt).

    Matplotlib's own ``wrap=True`` measures every candidate line again at every draw (a sixth of the
    distributions figure's cost, more in the SVG); this measures each paragraph once, and breaks it at
    its average glyph width, with a margin for lines of wider glyphs.
    """
    lines = []
    for paragraph in text.split("\n"):
        width_pt = text_to_path.get_text_width_height_descent(paragraph, FontProperties(size=fontsize), False)[0]
        if width_pt <= 0:
            lines.append(paragraph)
            continue
        chars = max(12, int(0.92 * len(paragraph) * width_in * 72 / width_pt))
        lines.append(textwrap.fill(paragraph, chars, break_long_words=False, break_on_hyphens=False))
    return "\n".join(lines)


def placeholder(title: str, message: str, figsize: tuple[float, float] = (8, 4.5)) -> Figure:
    """A figure that says, in place of a plot, why there is nothing to draw."""
    fig, ax = plt.subplots(figsize=figsize, constrained_layout=True)
    ax.set_axis_off()
    message = wrap(message, figsize[0] - 0.6, 12)
    ax.text(0.5, 0.5, message, ha="center", va="center", fontsize=12, color=NOTE_COLOR)
    fig.suptitle(title)
    return fig


def note(ax, text: str | None) -> None:
    if text:
        ax.set_title(text, color=NOTE_COLOR, fontsize=9, loc="left")


def mark_failure(ax, t_fail: float | None) -> None:
    if t_fail is not None:
        ax.axvline(t_fail, color=NOTE_COLOR, ls=":", lw=1.2, label=f"last finite sample t = {t_fail:g} s")


def title(text: str, fig_no: int | None) -> str:
    return f"{text}  (cf. paper Fig. {fig_no})" if fig_no else text


_SUBSCRIPT = str.maketrans("0123456789i", "₀₁₂₃₄₅₆₇₈₉ᵢ")


def component(symbol: str, i: int | str) -> str:
    """``symbol`` with the subscript ``i`` in plain Unicode, e.g. ``σ₁`` (no mathtext to parse)."""
    return symbol + str(i).translate(_SUBSCRIPT)


_SUPERSCRIPT = str.maketrans("0123456789-\u2212+", "⁰¹²³⁴⁵⁶⁷⁸⁹⁻⁻⁺")
_POWER = re.compile(r"\$\\mathdefault\{(?:([0-9.]+)\\times)?([0-9.]+)\^\{([-\u22120-9]+)\}\}\$")


def plain_power(label: str) -> str:
    """A log axis' tick label as plain text: ``$\\mathdefault{2\\times10^{-3}}$`` -> ``2×10⁻³``; any other
    label unchanged. Mathtext costs a parse per label and renderer (a tenth of a figure's draw)."""
    m = _POWER.fullmatch(label)
    if m is None:
        return label
    mantissa, base, exponent = m.groups()
    return (f"{mantissa}×" if mantissa else "") + base + exponent.translate(_SUPERSCRIPT)


def _in_view(axis, locs: np.ndarray) -> np.ndarray:
    """Which of ``locs`` lie on ``axis``' view interval (with a margin: one just outside is not drawn
    anyway). A locator also returns ticks beyond it, and matplotlib makes a tick object for each."""
    transform = axis.get_transform()
    lo, hi = np.sort(transform.transform(np.asarray(axis.get_view_interval(), float)))
    with np.errstate(invalid="ignore", divide="ignore"):
        at = transform.transform(np.asarray(locs, float))
    margin = 1e-6 * (hi - lo)
    return np.isfinite(at) & (at >= lo - margin) & (at <= hi + margin)


LOG_MINOR_MANTISSAS = (1.0, 2.0, 5.0)
"""The unlabelled minor ticks a log axis of more than :data:`LOG_MINOR_FROM_DECADES` decades keeps (1-2-5
steps; a 1 is a decade the major ticks skip, on an axis of many decades): matplotlib's eight per decade
are a quarter of all the tick objects of a report's figures, each made and drawn at every save (about
1 ms), for gridding a reader does not use at that span."""

LOG_MINOR_FROM_DECADES = 2.0


def _drawn_minor(axis, locs: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """Which minor ``locs`` of ``axis`` are kept: all, but on a log axis spanning more than
    :data:`LOG_MINOR_FROM_DECADES` decades whose minor ticks carry no label, the 1s, 2s and 5s of each
    decade (:data:`LOG_MINOR_MANTISSAS`)."""
    locs = np.asarray(locs, float)
    keep = np.ones(locs.shape, bool)
    if axis.get_scale() != "log" or not locs.size or any(str(s) for s in labels):
        return keep
    lo, hi = sorted(np.asarray(axis.get_view_interval(), float))
    if not (lo > 0 and np.log10(hi / lo) > LOG_MINOR_FROM_DECADES):
        return keep
    with np.errstate(invalid="ignore", divide="ignore"):
        mantissa = locs / 10.0 ** np.floor(np.log10(locs) + 1e-9)
    return np.isclose(mantissa[:, None], LOG_MINOR_MANTISSAS, rtol=1e-6).any(axis=1)


def freeze_ticks(fig: Figure) -> None:
    """Fix every axis' ticks on its view, and their labels, as its locators and formatters give them now.

    Each draw (the PNG's, the SVG's, every pass of a constrained layout) would otherwise run every
    locator and formatter again, several times per axis, and make a tick object for every location a
    locator returns, also off the axis. A log axis' labels become plain text (:func:`plain_power`).
    Called once the figure is complete (its limits set); a colorbar keeps its own ticks.
    """
    done = set()  # shared axes share their tickers: each is fixed once
    for ax in fig.axes:
        if not ax.axison or hasattr(ax, "_colorbar"):
            continue
        for axis in (ax.xaxis, ax.yaxis):
            if id(axis.major) in done:
                continue
            done.update((id(axis.major), id(axis.minor)))
            major, minor = axis.get_majorticklocs(), axis.get_minorticklocs()
            labels = np.array([plain_power(s) for s in axis.major.formatter.format_ticks(major)], dtype=object)
            offset = plain_power(axis.major.formatter.get_offset())
            minor_labels = np.array([plain_power(s) for s in axis.minor.formatter.format_ticks(minor)], dtype=object)
            on, minor_on = _in_view(axis, major), _in_view(axis, minor) & _drawn_minor(axis, minor, minor_labels)
            formatter = FixedFormatter(list(labels[on]))
            formatter.set_offset_string(offset)
            axis.set_major_locator(FixedLocator(np.asarray(major)[on]))
            axis.set_major_formatter(formatter)
            axis.set_minor_locator(FixedLocator(np.asarray(minor)[minor_on]))
            axis.set_minor_formatter(FixedFormatter(list(minor_labels[minor_on])))
    for ax in fig.axes:
        for axis in (ax.xaxis, ax.yaxis):
            # An empty label has nothing to place: its automatic placement would still measure the tick
            # labels of the axis and of every axis sharing it, at each draw (4 rows sharing x: 16 times).
            if not axis.label.get_text():
                axis.set_label_coords(0.5, 0.5)


def _freeze_axis_labels(fig: Figure) -> None:
    """Keep every axis label where the last draw put it (in axes coordinates, the same at any dpi).

    Otherwise each draw measures the tick labels of the axis and of all its shared siblings again to
    place the label beside them (a tenth of the SVG's time); the ticks are fixed (:func:`freeze_ticks`).
    """
    for ax in fig.axes:
        if not ax.axison or hasattr(ax, "_colorbar"):
            continue
        for axis in (ax.xaxis, ax.yaxis):
            label = axis.label
            at = label.get_transform().transform(label.get_position())
            axis.set_label_coords(*ax.transAxes.inverted().transform(at))


PNG_COMPRESSION = 3
"""zlib level of the PNGs: measured on the paper's figures, 0.04-0.08 s to encode against the default
level 6's 0.08-0.11 s, for files 5-11 % larger."""


def save(fig: Figure, path_png, svg: bool = False) -> list:
    """Save ``fig`` as PNG (and SVG when asked); close it; return the paths written."""
    paths = [path_png]
    freeze_ticks(fig)
    fig.savefig(path_png, pil_kwargs={"compress_level": PNG_COMPRESSION})
    if svg:
        # The SVG keeps the layout the PNG's draw computed: a constrained layout's solver, run again,
        # costs as much as drawing the figure (0.6 s of the distributions figure's 1.4 s).
        fig.set_layout_engine("none")
        _freeze_axis_labels(fig)
        svg_path = path_png.with_suffix(".svg")
        # Text as SVG text (selectable, searchable), not as glyph outlines: a third of the SVG's time
        # and size. A viewer without DejaVu Sans shows it in another sans-serif font.
        with matplotlib.rc_context({"svg.fonttype": "none"}):
            fig.savefig(svg_path)
        paths.append(svg_path)
    plt.close(fig)
    return paths
