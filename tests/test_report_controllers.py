"""The report of a study with several controllers (issue 11, point 4): every (case, controller) in
Table 1 and the summary, the comparison recomputed from runs.parquet, one overlay line per
controller, the refinement figure, a keep-policy study with no missing-trajectory complaint, and
an old-layout (schema v3) study whose report keeps its file names."""

import math
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
from test_montecarlo import small_config

from sdre_cli.pipeline import run_study
from sdre_cli.report import compare as C
from sdre_cli.report import figures as F
from sdre_cli.report.build import build_report
from sdre_cli.storage.results import read_runs, read_trajectories
from sdre_cli.study.config import parse_config

ROOT = Path(__file__).resolve().parents[1]
OLD_STUDY = ROOT / "tests" / "data" / "study-v3"
"""A study written with schema version 3 (the golden set before controllers were crossed with cases)."""
CONTROLLERS = ["sdre-table", "lqr", "table4"]
CASES = ["case1", "case2"]
TABLE4 = {"sigma": [-1, -0.3, 0.3, 1], "omega_deg_s": [-5, -1.5, 1.5, 5]}


@pytest.fixture(scope="module")
def multi(tmp_path_factory):
    """Two cases x three controllers (the paper's table, LQR, a 4-point table) x one level, 4 runs each;
    only runs 0-1 of each scenario keep their trajectories."""
    d = small_config(runs=3, step=10.0, horizon=2000.0)
    d["montecarlo"]["levels"] = d["montecarlo"]["levels"][:1]
    d["cases"] = d["cases"][:2]
    d["controllers"] = ["sdre-table", "lqr", {"name": "table4", "kind": "sdre-table", "breakpoints": TABLE4}]
    out = tmp_path_factory.mktemp("multi") / "multi"
    run_study(parse_config(d, "multi.yaml"), out, jobs=1, say=lambda m: None, trajectories=2)
    said = []
    rep = build_report(out, out.parent / "rep", say=said.append)
    return out, rep, said


def _reldiff(x, ref):
    return 100.0 * (x - ref) / ref


def test_every_case_and_controller_in_table1_and_summary(multi):
    _, rep, _ = multi
    t1 = pd.read_csv(rep / "table1.csv")
    assert list(zip(t1["case"], t1["controller"])) == [(c, k) for c in CASES for k in CONTROLLERS]
    assert t1["comment"].notna().all()
    for name in ("summary.csv", "summary.parquet"):
        s = pd.read_csv(rep / name) if name.endswith("csv") else pq.read_table(rep / name).to_pandas()
        assert list(s.columns[:3]) == ["case", "controller", "level"]
        assert list(zip(s["case"], s["controller"])) == [(c, k) for c in CASES for k in CONTROLLERS]
        assert set(s["runs"]) == {4}
    md = (rep / "summary.md").read_text()
    page = (rep / "index.html").read_text()
    for c in CASES:
        for k in CONTROLLERS:
            assert f"| {c} | {k} | 10pct |" in md  # the statistics table
            assert f"fig_attitude_{c}_{k}.png" in page and (rep / f"fig_torque_{c}_{k}.png").is_file()
            assert (rep / f"fig_mc_attitude_{c}_{k}_10pct.png").is_file()
            assert f"<td>{c}</td><td>{k}</td>" in page  # Table 1 and the statistics in index.html
    # Sections that group by controller keep it: off-grid counts, failed runs.
    assert "| case | controller | level | runs | runs that left the grid |" in md
    assert list(pd.read_csv(rep / "failed_runs.csv").columns) == ["case", "controller", "level", "run", "reason"]


def test_comparison_recomputed_from_runs(multi):
    study, rep, _ = multi
    runs, _ = read_runs(study)
    comp = pd.read_csv(rep / "comparison.csv")
    assert set(comp["reference"]) == {"sdre-table"}  # no sdre-online: the first listed controller
    metrics = {"cost_J": "cost J", "max_torque_Nm": "peak torque", "settling_time_s": "settling time"}
    metrics["effort_Nms"] = "effort"
    assert len(comp) == len(CASES) * len(CONTROLLERS) * 3
    for case in CASES:
        for m, label in metrics.items():
            col, dcol = [c for c in comp.columns if c.startswith(label + " [")][0], f"{label} vs reference [%]"
            for stat in ("nominal (run 0)", "p50", "p95"):
                vals = {}
                for k in CONTROLLERS:
                    g = runs[(runs["case"] == case) & (runs["controller"] == k) & (runs["status"] == "ok")]
                    if stat.startswith("nominal"):
                        vals[k] = float(g.loc[g["run"] == 0, m].iloc[0])
                    else:
                        x = g.loc[g["run"] >= 1, m].to_numpy(dtype=float)
                        vals[k] = float(np.median(x)) if stat == "p50" else float(np.quantile(x, 0.95))
                for k in CONTROLLERS:
                    row = comp[(comp["case"] == case) & (comp["controller"] == k) & (comp["statistic"] == stat)]
                    assert len(row) == 1
                    assert row[col].iloc[0] == pytest.approx(vals[k], rel=1e-12)
                    expected = _reldiff(vals[k], vals["sdre-table"])
                    assert row[dcol].iloc[0] == pytest.approx(expected, rel=1e-9, abs=1e-12)
    # The units are in the headers.
    for h in ("cost J [-]", "peak torque [N m]", "settling time [s]", "effort [N m s]"):
        assert h in comp.columns
    # The table is in summary.md and index.html, with the paragraph quoting the nominal numbers.
    md, page = (rep / "summary.md").read_text(), (rep / "index.html").read_text()
    assert "## Controller comparison" in md and "<h2>Controller comparison</h2>" in page
    g = runs[(runs["case"] == "case2") & (runs["run"] == 0)].set_index("controller")
    d = _reldiff(g.loc["lqr", "cost_J"], g.loc["sdre-table", "cost_J"])
    phrase = f"LQR (lqr) costs {abs(d):.3g} % {'more' if d > 0 else 'less'} J than the gain table (sdre-table)"
    assert f"case2, nominal run: {phrase}" in md and phrase in page
    assert f"J = {g.loc['lqr', 'cost_J']:.4g} against {g.loc['sdre-table', 'cost_J']:.4g}" in md


def test_reference_is_the_exact_sdre_else_the_first_listed(multi):
    study, _, _ = multi
    runs, _ = read_runs(study)
    kinds = {"sdre-table": "sdre-table", "lqr": "lqr", "table4": "sdre-table"}
    first = C.comparison_table(runs, ["lqr", "sdre-table", "table4"], kinds)
    assert set(first["reference"]) == {"lqr"}
    exact = C.comparison_table(runs, CONTROLLERS, {**kinds, "table4": "sdre-online"})  # as if table4 were exact
    assert set(exact["reference"]) == {"table4"}
    row = exact[(exact["case"] == "case1") & (exact["controller"] == "lqr") & (exact["statistic"] == "p95")]
    g = runs[(runs["case"] == "case1") & (runs["run"] >= 1)]
    p95 = {k: np.quantile(g.loc[g["controller"] == k, "max_torque_Nm"], 0.95) for k in ("lqr", "table4")}
    assert row["peak torque vs reference [%]"].iloc[0] == pytest.approx(_reldiff(p95["lqr"], p95["table4"]))
    # Never-settling runs are infinite settling times; two infinities have no ratio.
    assert C.relative_diff(math.inf, math.inf) != C.relative_diff(math.inf, math.inf)
    assert C.relative_diff(50.0, math.inf) == -100.0 and C.relative_diff(110.0, 100.0) == pytest.approx(10.0)


def test_overlay_has_one_line_per_controller(multi):
    study, rep, _ = multi
    for case in CASES:
        assert (rep / f"fig_compare_{case}.png").stat().st_size > 20_000
        assert f'src="fig_compare_{case}.png"' in (rep / "index.html").read_text()
    traj = {k: read_trajectories(study, "case2", "10pct", runs=[0], controller=k) for k in CONTROLLERS}
    fig = F.controller_overlay(traj, "case2", 1.0, 0.02)
    angle_ax, torque_ax, zoom_ax = fig.axes
    assert zoom_ax.get_xlim()[1] < torque_ax.get_xlim()[1] == 2000.0
    for ax in (angle_ax, torque_ax, zoom_ax):
        labelled = [ln for ln in ax.get_lines() if ln.get_label() in CONTROLLERS]
        assert [ln.get_label() for ln in labelled] == CONTROLLERS
    assert "[deg]" in angle_ax.get_ylabel() and "[N m]" in torque_ax.get_ylabel()
    assert torque_ax.get_xlabel() == "time [s]"
    # The drawn data are the stored trajectories: principal angle 4 arctan|sigma| and max_i |tau_i|.
    for ln_a, ln_t, k in zip(angle_ax.get_lines(), torque_ax.get_lines(), CONTROLLERS):
        sigma = traj[k][["sigma_1", "sigma_2", "sigma_3"]].to_numpy()
        np.testing.assert_allclose(ln_a.get_ydata(), np.degrees(4 * np.arctan(np.linalg.norm(sigma, axis=1))))
        tau = traj[k][["tau_1", "tau_2", "tau_3"]].to_numpy()
        np.testing.assert_allclose(ln_t.get_ydata(), np.abs(tau).max(axis=1), rtol=0, atol=0)
    F.plt.close(fig)


def test_refinement_against_breakpoints(multi):
    study, rep, _ = multi
    runs, meta = read_runs(study)
    assert C.grid_sizes(meta["config"]) == {"sdre-table": (3,) * 6, "table4": (4,) * 6}
    comp = pd.read_csv(rep / "comparison.csv")
    ref = C.refinement(comp, meta["config"])
    nominal = ref[(ref["case"] == "case2") & (ref["statistic"] == "nominal (run 0)")]
    assert list(nominal["breakpoints per axis"]) == [3, 4]
    r0 = runs[(runs["case"] == "case2") & (runs["run"] == 0)].set_index("controller")
    assert list(nominal["cost J [-]"]) == pytest.approx([r0.loc["sdre-table", "cost_J"], r0.loc["table4", "cost_J"]])
    for case in CASES:
        assert (rep / f"fig_refinement_{case}.png").stat().st_size > 20_000
    # Without a second table grid there is no refinement.
    assert C.refinement(comp, {"controllers": [{"name": "sdre-table"}, {"name": "lqr"}]}) is None


def test_kept_runs_are_not_missing(multi, tmp_path):
    study, rep, said = multi
    assert not any("trajectories missing" in s for s in said)
    md, page = (rep / "summary.md").read_text(), (rep / "index.html").read_text()
    assert "Trajectories of every kept run are present." in md and "montecarlo.trajectories = 2" in page
    assert "trajectories missing" not in md
    # A kept run's part file gone is reported, as the kept runs only (not runs 2-3, never kept).
    holes = tmp_path / "holes"
    shutil.copytree(study, holes)
    part = holes / "trajectories" / "case=case2" / "controller=lqr" / "level=10pct"
    for p in part.glob("*.parquet"):
        p.unlink()
    said = []
    build_report(holes, tmp_path / "rep", say=said.append)
    assert [s for s in said if "missing" in s] == ["case2/lqr/10pct: trajectories missing for runs 0-1"]


def test_old_layout_study_renders_with_stable_names(tmp_path):
    """A schema v3 study: no controller partition, one controller (sdre-table)."""
    golden = tmp_path / "golden"
    shutil.copytree(OLD_STUDY, golden)  # the report locks its study: leave the repository's copy alone
    runs, meta = read_runs(golden)
    assert meta["schema_version"] == 3 and not any((golden / "trajectories").glob("case=*/controller=*"))
    said = []
    out = build_report(golden, tmp_path / "rep", say=said.append)
    names = {p.name for p in out.glob("*.png")}
    cases = list(dict.fromkeys(runs["case"]))
    levels = list(dict.fromkeys(runs["level"]))
    expected = {f"fig_{k}_{c}.png" for c in cases for k in ("attitude", "torque")}
    expected |= {f"fig_mc_{k}_{c}_{lv}.png" for c in cases for lv in levels for k in ("attitude", "torque")}
    assert names == expected | {"fig_distributions.png"}
    assert not (out / "comparison.csv").exists()
    summary = pd.read_csv(out / "summary.csv")
    assert set(summary["controller"]) == {"sdre-table"} and list(summary["case"]) == cases
    assert not any("trajectories missing" in s for s in said)
    # The statistics are those of runs.parquet (p50 of the peak torque over the ok runs).
    ok = runs[(runs["case"] == cases[0]) & (runs["status"] == "ok")]
    assert summary["max_torque_Nm_p50"].iloc[0] == pytest.approx(np.median(ok["max_torque_Nm"]), rel=1e-12)


def test_study_keeping_no_trajectory_renders(tmp_path):
    """montecarlo.trajectories = 0: nothing is missing, the figures say why they are empty,
    the statistics still cover every run."""
    d = small_config(runs=1, step=20.0, horizon=200.0)
    d["montecarlo"]["levels"] = d["montecarlo"]["levels"][:1]
    d["cases"] = d["cases"][:1]
    study = tmp_path / "none"
    runs = run_study(parse_config(d, "none.yaml"), study, jobs=1, say=lambda m: None, trajectories=0)
    said = []
    out = build_report(study, tmp_path / "rep", say=said.append)
    assert not any("missing" in s for s in said)
    md = (out / "summary.md").read_text()
    assert "keeps trajectories for no run of each scenario (montecarlo.trajectories = 0)" in md
    assert (out / "fig_attitude_case1.png").is_file() and (out / "fig_mc_torque_case1_10pct.png").is_file()
    summary = pd.read_csv(out / "summary.csv")
    assert summary["max_torque_Nm_nominal"].iloc[0] == pytest.approx(float(runs.loc[0, "max_torque_Nm"]), rel=1e-12)
