"""The figures' shared helpers that keep a draw cheap: fixed ticks, plain-text labels, text wrapped once."""

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.font_manager import FontProperties
from matplotlib.textpath import text_to_path
from matplotlib.ticker import FixedLocator

from sdre_cli.report.figstyle import component, freeze_ticks, plain_power, wrap


def test_plain_power_turns_log_labels_into_unicode_and_leaves_others():
    assert plain_power("$\\mathdefault{10^{-3}}$") == "10⁻³"
    assert plain_power("$\\mathdefault{10^{12}}$") == "10¹²"
    assert plain_power("$\\mathdefault{2\\times10^{-1}}$") == "2×10⁻¹"
    for other in ("", "0.25", "$\\sigma$", "1e-3"):
        assert plain_power(other) == other
    assert component("σ", 2) == "σ₂" and component("τ", "i") == "τᵢ"


def test_freeze_ticks_keeps_the_ticks_on_the_view_with_their_labels():
    fig, (lin, log) = plt.subplots(1, 2)
    lin.plot([0.0, 7.3], [-0.2, 0.9])
    lin.set_xlim(0.0, 7.3)
    log.plot([1.0, 2.0], [3e-7, 40.0])
    log.set_yscale("log")
    fig.canvas.draw()  # matplotlib's own ticks, the independent reference
    drawn = {
        id(a): [(t.get_loc(), t.label1.get_text()) for t in a.get_major_ticks() if t.label1.get_visible()]
        for a in (lin.xaxis, log.yaxis)
    }
    view = {id(a): sorted(a.get_view_interval()) for a in (lin.xaxis, log.yaxis)}
    freeze_ticks(fig)
    for a in (lin.xaxis, log.yaxis):
        assert isinstance(a.get_major_locator(), FixedLocator)
        locs = a.get_majorticklocs()
        lo, hi = view[id(a)]
        assert np.all((locs >= lo * (1 - 1e-9) - 1e-12) & (locs <= hi * (1 + 1e-9)))
        labels = a.major.formatter.format_ticks(locs)
        ref = [(x, plain_power(s)) for x, s in drawn[id(a)] if lo <= x <= hi]
        got = list(zip(locs, labels))
        assert len(got) == len(ref) and all(np.isclose(x, y) and s == r for (x, s), (y, r) in zip(got, ref))
    assert all("$" not in s for s in log.yaxis.major.formatter.format_ticks(log.yaxis.get_majorticklocs()))
    assert "10⁻⁶" in log.yaxis.major.formatter.format_ticks(log.yaxis.get_majorticklocs())
    plt.close(fig)


def test_wrap_breaks_at_spaces_within_the_width():
    text = "the principal angle decays in a damped oscillation, and settles when it falls below the threshold " * 3
    out = wrap(text.strip(), 3.0, 9)
    lines = out.split("\n")
    assert len(lines) > 1 and " ".join(lines).split() == text.split()
    for line in lines:
        width_pt = text_to_path.get_text_width_height_descent(line, FontProperties(size=9), False)[0]
        assert width_pt <= 3.0 * 72
    assert wrap("short", 3.0, 9) == "short"
