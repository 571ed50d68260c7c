"""The report's "worst inside the set": a study's worst-case directory joins its verdict and sweep figure;
one of another config is refused (named) or left out with a note (default place); without one the
report has no trace of it."""

from __future__ import annotations

import shutil

import pyarrow.parquet as pq
import pytest
from test_montecarlo import small_config
from typer.testing import CliRunner

from sdre_cli.cli import app
from sdre_cli.pipeline import run_study
from sdre_cli.pipeline_worstcase import run_worstcase, worstcase_scenarios
from sdre_cli.report import verdict as V
from sdre_cli.report import worstcase as W
from sdre_cli.report.build import build_report
from sdre_cli.report.page import cell
from sdre_cli.storage.results import read_runs
from sdre_cli.storage.worstcase import read_worstcase
from sdre_cli.study.config import parse_config
from sdre_cli.study.executors import SerialExecutor

BUDGET = 40


def _doc(final_deg: float = 2.0) -> dict:
    d = small_config(runs=4, step=5.0, horizon=150.0)
    d["name"] = "wcr"
    d["cases"] = [c for c in d["cases"] if c["name"] == "case2"]
    del d["montecarlo"]["levels"]
    d["montecarlo"]["sweep"] = {"mode": "principal", "percent": [10, 20], "axis_angle_deg_per_percent": 0.5}
    d["requirements"] = {"torque_limit_Nm": 0.1, "settling_time_max_s": 120.0, "final_angle_max_deg": final_deg}
    return d


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    """A two-level sweep study, its report without worst cases, then its worst cases (both levels) in
    the default place and its report with them."""
    root = tmp_path_factory.mktemp("wcr")
    cfg = parse_config(_doc(), "wcr.yaml")
    study = root / "wcr"
    run_study(cfg, study, jobs=1)
    plain = build_report(study, root / "plain", say=lambda m: None)
    run_worstcase(cfg, study / "worstcase", "final_angle_deg", worstcase_scenarios(cfg), BUDGET, SerialExecutor())
    said = []
    worst = build_report(study, root / "worst", say=said.append)
    return study, plain, worst, said


def _verdict_html(rep) -> str:
    html = (rep / "index.html").read_text()
    start = html.index('<section id="verdict">')
    return html[start : html.index("<h2", html.index("<h2", start) + 1)]


def test_the_verdict_shows_each_worst_case_beside_the_monte_carlo_max(study):
    study_dir, _, rep, _ = study
    runs, meta = read_runs(study_dir)
    worst, _ = read_worstcase(study_dir / "worstcase")
    table, prov = V.read_csv(rep / W.FILE)
    assert prov["kind"] == "worstcase" and prov["config_hash"] == meta["config_hash"]
    assert len(table) == len(worst) == 2  # one per level
    html = _verdict_html(rep)
    assert W.TITLE in html
    for r in worst.itertuples():
        t = table[table["level"] == r.level].iloc[0]
        assert (t["case"], t["controller"], t["metric"]) == (r.case, r.controller, "final_angle_deg")
        assert t["worst_value"] == r.value == r.final_angle_deg
        assert bool(t["meets_requirements"]) == bool(r.meets_requirements)
        assert t["disk_margin"] == r.disk_margin and 0 < r.disk_margin < 2
        assert t["runs_used"] == r.runs_used == BUDGET
        # The Monte Carlo maximum, recomputed: the largest final angle of the level's ok runs (all ok here).
        g = runs[(runs["level"] == r.level) & (runs["case"] == "case2")]
        assert (g["status"] == "ok").all()
        assert t["monte_carlo_max"] == g["final_angle_deg"].max() and t["monte_carlo_runs"] == len(g) == 5
        assert r.value >= g.loc[g["run"] >= 1, "final_angle_deg"].max() * (1 - 1e-9)  # 40 runs beat 4 here
        assert f"<td>{cell(r.value)}</td>" in html and f"<td>{cell(float(t['monte_carlo_max']))}</td>" in html


def test_the_sweep_figure_marks_the_worst_cases(study):
    _, plain, rep, _ = study
    assert (rep / "fig_sweep.png").read_bytes() != (plain / "fig_sweep.png").read_bytes()
    svg = (rep / "fig_sweep.svg").read_text()
    assert "worst inside the set" in svg and "worst inside the set" not in (plain / "fig_sweep.svg").read_text()


def test_a_report_without_worst_cases_has_no_trace_of_them(study):
    _, plain, rep, said = study
    assert not (plain / W.FILE).exists()
    assert W.TITLE not in (plain / "index.html").read_text() and W.TITLE not in (plain / "summary.md").read_text()
    assert sorted(p.name for p in plain.iterdir()) == sorted(p.name for p in rep.iterdir() if p.name != W.FILE)
    assert not [m for m in said if "worst" in m]


@pytest.fixture(scope="module")
def other(study, tmp_path_factory):
    """Worst cases of another config (another final-pointing limit) of the same study name."""
    cfg = parse_config(_doc(final_deg=3.0), "other.yaml")
    out = tmp_path_factory.mktemp("other") / "worstcase"
    level = cfg.montecarlo.levels[0].name
    run_worstcase(cfg, out, "final_angle_deg", worstcase_scenarios(cfg, level=level), 10, SerialExecutor())
    return out


def test_worst_cases_of_another_config_are_refused_in_one_line(study, other, tmp_path):
    study_dir = study[0]
    args = ["report", str(study_dir), "--out", str(tmp_path / "r"), "--worstcase", str(other)]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 2
    lines = result.stderr.strip().splitlines()
    assert lines == [lines[0]] and lines[0].startswith(f"error: {other}: worst cases of another config")
    assert not (tmp_path / "r").exists()


def test_worst_cases_of_another_config_at_the_default_place_are_a_note(study, other, tmp_path):
    copy = tmp_path / "wcr"
    shutil.copytree(study[0], copy, ignore=shutil.ignore_patterns("worstcase"))
    shutil.copytree(other, copy / "worstcase")
    said = []
    rep = build_report(copy, tmp_path / "r", say=said.append)
    assert [m for m in said if "worst cases of another config" in m]
    assert not (rep / W.FILE).exists()
    html = _verdict_html(rep)
    assert "worst cases of another config" in html and "disk gain margin [dB]" not in html


def test_named_worst_cases_of_the_study_join_the_report(study, tmp_path):
    """``--worstcase`` names the same directory elsewhere: the same table."""
    moved = tmp_path / "elsewhere"
    shutil.copytree(study[0] / "worstcase", moved)
    result = CliRunner().invoke(app, ["report", str(study[0]), "--out", str(tmp_path / "r"), "--worstcase", str(moved)])
    assert result.exit_code == 0, result.output
    a = pq.read_table(study[0] / "worstcase" / "worstcase.parquet").to_pandas()
    table, _ = V.read_csv(tmp_path / "r" / W.FILE)
    assert list(table["worst_value"]) == list(a["value"])


def test_a_study_run_with_other_runs_keeps_its_worst_cases(study, tmp_path):
    """``--runs`` changes the study's config hash but not its sets: its worst cases are still its own."""
    from sdre_cli.study.config import with_overrides

    cfg = with_overrides(parse_config(_doc(), "wcr.yaml"), runs=2)
    run_study(cfg, tmp_path / "few", jobs=1)
    runs, meta = read_runs(tmp_path / "few")
    assert meta["config_hash"] != read_worstcase(study[0] / "worstcase")[1]["config_hash"]
    worst = W.load(tmp_path / "few", meta, runs, cfg.requirements, study[0] / "worstcase")
    assert worst.note == "" and list(worst.table["monte_carlo_runs"]) == [3, 3]
