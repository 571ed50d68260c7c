"""The metric figures on synthetic runs tables: which panels are drawn, the settling clusters, and the
failing requirement the sweep figure names."""

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from sdre_cli.report.figstyle import Limits
from sdre_cli.report.metric_figures import clusters, distributions, failing_requirement
from sdre_cli.study.config import Requirements

LIMITS = Limits(torque_Nm=0.02, threshold_deg=1.0, settle_max_s=1000.0, final_angle_max_deg=0.25)


def _runs(n=41, effort="effort_Nms", rms=True, seed=3):
    rng = np.random.default_rng(seed)
    df = pd.DataFrame(
        {
            "case": "case1",
            "controller": "sdre-table",
            "level": "10pct",
            "run": np.arange(n),
            "status": "ok",
            "reason": "",
            "settling_time_s": np.where(np.arange(n) % 5 == 0, 66.0, 91.0) + rng.uniform(0, 2, n),
            "max_torque_Nm": np.full(n, 0.0638),  # the t = 0 command: the same in every run
            "final_angle_deg": rng.uniform(0.0, 0.5, n),
            effort: rng.uniform(0.9, 1.1, n),
        }
    )
    if rms:
        df["rms_torque_Nm"] = rng.uniform(1e-3, 2e-3, n)
    return df


def _titles(fig):
    """Every panel's title, wherever it is placed (the box plots' are on the left)."""
    return [t for ax in fig.axes for t in (ax.get_title(loc=loc) for loc in ("left", "center", "right")) if t]


def test_rms_torque_panel_only_when_the_column_exists_and_effort_under_either_name():
    with_rms = distributions(_runs(), LIMITS)
    titles = _titles(with_rms)
    assert {"RMS torque ||tau|| over the run", "effort integral ||tau|| dt", "peak torque max|tau_i|"} <= set(titles)
    texts = [t.get_text() for ax in with_rms.axes for t in ax.texts]
    assert any(t.startswith("no spread") and "nominal inertia" in t and "RMS torque" in t for t in texts)
    old = distributions(_runs(effort="effort_Ns", rms=False), LIMITS)
    assert "RMS torque ||tau|| over the run" not in _titles(old)
    assert "effort integral ||tau|| dt" in _titles(old)
    legends = [t.get_text() for ax in old.axes if ax.get_legend() for t in ax.get_legend().get_texts()]
    assert "settling limit 1000 s" in legends and "torque limit 0.02 N m" in legends
    plt.close("all")


def test_clusters_split_at_the_gap():
    early, late = np.full(8, 66.0) + np.arange(8) * 0.1, np.full(92, 91.0) + np.arange(92) * 0.01
    split = clusters(np.concatenate([late, early]))
    assert split is not None
    np.testing.assert_array_equal(split[0], np.sort(early))
    np.testing.assert_array_equal(split[1], np.sort(late))
    assert clusters(np.linspace(80.0, 100.0, 100)) is None  # no gap wider than 15 %
    assert clusters(np.concatenate([[10.0], late])) is None  # one outlier is not a cluster


def test_failing_requirement_counts_the_perturbed_runs():
    runs = _runs()
    req = Requirements(
        torque_limit_Nm=0.1, settle_threshold_deg=1.0, settling_time_max_s=80.0, final_angle_max_deg=0.25
    )
    perturbed = runs[runs["run"] >= 1]
    slow = int((perturbed["settling_time_s"] > 80.0).sum())
    off = int((perturbed["final_angle_deg"] > 0.25).sum())
    got = failing_requirement(runs, req)[("case1", "sdre-table", "10pct")]
    name, count = ("settling", slow) if slow >= off else ("final pointing", off)
    assert got == f"{name}: {count} of {len(perturbed)} fail"


def test_one_histogram_legend_beside_the_panels_covers_no_bar():
    """Every (case, controller) draws the same levels: one legend beside the histograms, clear of every
    panel (no bar under it), and none inside a panel; the box plots' limits stay labelled above theirs."""
    two = pd.concat([_runs(), _runs(seed=4).assign(case="case2", settling_time_s=lambda d: d["settling_time_s"] * 5)])
    fig = distributions(two, LIMITS)
    fig.canvas.draw()
    legends = [lg for lg in fig.legends + [sf_lg for sf in fig.subfigs for sf_lg in sf.legends]]
    assert len(legends) == 1
    labels = [t.get_text() for t in legends[0].get_texts()]
    assert labels == ["10pct", "settling limit 1000 s"]
    box = legends[0].get_window_extent()
    hist_axes = [ax for ax in fig.axes if ax.get_xlabel() == "settling time [s]"]
    assert len(hist_axes) == 2 and all(ax.get_legend() is None for ax in hist_axes)
    assert all(not box.overlaps(ax.get_window_extent()) for ax in hist_axes)
    for ax in fig.axes:
        lg = ax.get_legend()
        if lg is not None:  # above its panel, clear of the plotting area
            assert lg.get_window_extent().y0 >= ax.get_window_extent().y1 - 1
    plt.close(fig)
