"""The streaming envelope of the Monte Carlo figures against a recomputation from the whole table."""

import numpy as np
import pytest
from test_montecarlo import small_config

from sdre_cli.core.attitude import principal_angle
from sdre_cli.pipeline import run_study
from sdre_cli.report.envelopes import BINS, CHANNELS, drawn_columns, scenario_envelope
from sdre_cli.storage.results import read_trajectories
from sdre_cli.study.config import parse_config

RUNS = 24  # perturbed runs: 25 trajectories with run 0


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    d = small_config(runs=RUNS, step=10.0, horizon=1000.0)
    d["montecarlo"]["levels"] = d["montecarlo"]["levels"][:1]
    d["cases"] = d["cases"][:1]
    cfg = parse_config(d, "small.yaml")
    out = tmp_path_factory.mktemp("study") / "small"
    run_study(cfg, out, jobs=1, say=lambda m: None)
    return out, cfg.montecarlo.levels[0].name


def _reference(study_dir, level, zoom_s):
    """Every channel as a (runs, drawn columns) array, from the whole scenario read by pandas."""
    traj = read_trajectories(study_dir, "case1", level)
    runs = traj["run"].unique()
    t = traj.loc[traj["run"] == runs[0], "t"].to_numpy()
    idx = drawn_columns(t, zoom_s)
    out = {c: traj[c].to_numpy().reshape(len(runs), len(t))[:, idx] for c in CHANNELS if c != "angle_deg"}
    sigma = np.stack([out[f"sigma_{i}"] for i in (1, 2, 3)], axis=-1)
    out["angle_deg"] = np.degrees(principal_angle(sigma))
    return runs, t[idx], out


def test_exact_band_is_numpys_percentile(study):
    study_dir, level = study
    runs, t, ref = _reference(study_dir, level, zoom_s=150.0)
    # Small record batches: runs are split across batches, as in a large study.
    env = scenario_envelope(study_dir, "case1", level, "sdre-table", zoom_s=150.0, batch_rows=97)
    assert env.n_runs == RUNS + 1 == len(runs) and env.exact
    np.testing.assert_array_equal(env.t, t)
    assert np.diff(t[t <= 150.0]).max() == 10.0  # the transient at every sample; the rest is thinned
    for c in CHANNELS:
        lo, hi = np.percentile(ref[c], [5, 95], axis=0)
        np.testing.assert_array_equal(env.low[c], lo)
        np.testing.assert_array_equal(env.high[c], hi)
        np.testing.assert_array_equal(env.run0[c], ref[c][list(runs).index(0)])
        # Lines are every run's values (in order of appearance, which is the run order here).
        np.testing.assert_array_equal(np.sort(env.lines[c], axis=0), np.sort(ref[c], axis=0))


def test_histogram_band_within_a_bin_and_counts_every_sample(study):
    study_dir, level = study
    _, _, ref = _reference(study_dir, level, zoom_s=None)
    env = scenario_envelope(study_dir, "case1", level, "sdre-table", exact_runs=8, lines=4, batch_rows=61)
    assert env.n_runs == RUNS + 1 and not env.exact and env.lines is None
    for c in CHANNELS:
        # Every finite sample of every run is in exactly one bin: no sample is clipped.
        np.testing.assert_array_equal(env.counts[c].sum(axis=1), np.isfinite(ref[c]).sum(axis=0))
        assert env.counts[c].shape == (len(env.t), BINS)
        edges = np.log10(env.edges[c]) if c == "angle_deg" else env.edges[c]
        width = (edges[:, -1] - edges[:, 0]) / BINS
        v = np.sort(np.log10(ref[c]) if c == "angle_deg" else ref[c], axis=0)
        assert (v[0] >= edges[:, 0]).all() and (v[-1] <= edges[:, -1]).all()
        n = len(v)
        for q, got in ((0.05, env.low[c]), (0.95, env.high[c])):
            got = np.log10(got) if c == "angle_deg" else got
            # numpy's linear rank q (n - 1) lies between two order statistics: within a bin of them.
            below, above = v[int(np.floor(q * (n - 1)))], v[int(np.ceil(q * (n - 1)))]
            slack = width * (1 + 1e-9) + 1e-12 * np.abs(above)
            assert ((got >= below - slack) & (got <= above + slack)).all(), c
