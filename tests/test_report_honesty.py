"""The report shows failures honestly (failed runs, missing trajectories, cases that never settle);
a study directory mixing files of two study runs is refused, naming the file."""

import dataclasses
import html
import json
import math
import shutil

import pandas as pd
import pyarrow.parquet as pq
import pytest
from test_montecarlo import small_config

from sdre_cli.errors import StorageError
from sdre_cli.pipeline import run_study
from sdre_cli.report.build import build_report
from sdre_cli.report.table1 import RULE, comments
from sdre_cli.storage.results import read_runs
from sdre_cli.storage.tables import read_table, write_table
from sdre_cli.study.config import parse_config

CTRL = "controller=sdre-table"
"""The trajectory partition of the one controller of these studies (schema version 4 layout)."""
TABLE1 = "case1--sdre-table.parquet"


def _config(runs, horizon, **simulation):
    d = small_config(runs=runs, step=10.0, horizon=horizon)
    d["montecarlo"]["levels"] = d["montecarlo"]["levels"][:1]
    d["simulation"].update(simulation)
    return parse_config(d, "small.yaml")


@pytest.fixture(scope="module")
def good(tmp_path_factory):
    """8 runs per scenario in two part files (runs 0-3, 4-7); 1000 s is too short for case4 to settle."""
    out = tmp_path_factory.mktemp("good") / "small"
    run_study(_config(7, 1000.0), out, jobs=1, say=lambda m: None)
    return out


@pytest.fixture(scope="module")
def failing(tmp_path_factory):
    """Too few integration steps: the slowest-integrating cases fail, run 0 included."""
    out = tmp_path_factory.mktemp("failing") / "small"
    run_study(_config(3, 2000.0, max_steps=104), out, jobs=1, say=lambda m: None)
    return out


def _report(study, tmp_path):
    said = []
    out = build_report(study, tmp_path / "rep", say=said.append)
    return out, said, (out / "index.html").read_text(), (out / "summary.md").read_text()


@pytest.fixture(scope="module")
def good_report(good, tmp_path_factory):
    """The report of ``good``, rendered once for the tests that only read it."""
    return _report(good, tmp_path_factory.mktemp("good_report"))


def test_failed_run_zero_renders_and_failed_runs_are_listed(failing, tmp_path):
    runs, _ = read_runs(failing)
    bad = runs[runs["status"] == "failed"]
    assert (bad["run"] == 0).any(), "the fixture must have a failed run 0"
    assert (runs["status"] == "ok").any()
    out, said, page, md = _report(failing, tmp_path)
    assert "## Failed runs" in md and "| case | controller | level | run | reason |" in md
    assert "<h2>Failed runs</h2>" in page and "no failed runs" not in md
    for r in bad.itertuples():
        assert r.reason.startswith("maximum number of integration steps reached at t=")
        assert f"| {r.case} | {r.controller} | {r.level} | {r.run} | {r.reason} |" in md
        cells = "".join(f"<td>{html.escape(str(v))}</td>" for v in (r.case, r.controller, r.level, r.run, r.reason))
        assert f"<tr>{cells}</tr>" in page
    assert any(f"{len(bad)} failed run(s)" in s for s in said)
    failed_csv = pd.read_csv(out / "failed_runs.csv")
    assert list(failed_csv.columns) == ["case", "controller", "level", "run", "reason"] and len(failed_csv) == len(bad)
    assert set(failed_csv["controller"]) == {"sdre-table"}
    # The figures of a failed nominal run exist, and the failure is stated in Table 1.
    case0 = bad.loc[bad["run"] == 0, "case"].iloc[0]
    assert (out / f"fig_attitude_{case0}.png").stat().st_size > 20_000
    assert (out / f"fig_mc_torque_{case0}_10pct.png").stat().st_size > 20_000
    t1 = pd.read_csv(out / "table1.csv").set_index("case")
    assert t1.loc[case0, "comment"].endswith("(run 0 failed)")


def test_no_failed_runs_is_said(good_report):
    _, said, page, md = good_report
    assert "## Failed runs\n\nno failed runs" in md
    assert "<h2>Failed runs</h2>\n<p>no failed runs</p>" in page
    assert "Trajectories of every run are present." in md and "Trajectories of every run are present." in page


def test_missing_part_files_are_named_as_missing_runs(good, tmp_path):
    study = tmp_path / "holes"
    shutil.copytree(good, study)
    traj = study / "trajectories"
    (traj / "case=case2" / CTRL / "level=10pct" / "part-00001.parquet").unlink()  # runs 4-7
    (traj / "case=case3" / CTRL / "level=10pct" / "part-00000.parquet").unlink()  # runs 0-3: no nominal trajectory
    shutil.rmtree(traj / "case=case4")  # the whole scenario
    out, said, page, md = _report(study, tmp_path)
    lines = [
        "case2/10pct: trajectories missing for runs 4-7",
        "case3/10pct: trajectories missing for runs 0-3",
        "case4/10pct: trajectories missing for runs 0-7",
    ]
    for line in lines:
        assert line in said
        assert f"- {line}" in md
        assert f"<li>{line}</li>" in page
    assert not any("case1/" in s for s in said)
    # Every figure is there (a placeholder says what is missing); the scenarios stay in the statistics.
    for name in ("fig_attitude_case3.png", "fig_torque_case3.png", "fig_mc_attitude_case4_10pct.png"):
        assert (out / name).stat().st_size > 10_000, name
    summary = pq.read_table(out / "summary.parquet").to_pandas()
    assert list(summary["case"]) == ["case1", "case2", "case3", "case4"] and set(summary["runs"]) == {8}


def test_case_that_never_settles_is_commented_so(good, good_report):
    runs, _ = read_runs(good)
    nominal = runs[runs["run"] == 0].set_index("case")
    assert math.isnan(nominal.loc["case4", "settling_time_s"]) and (nominal["status"] == "ok").all()
    out, _, _, md = good_report
    t1 = pd.read_csv(out / "table1.csv").set_index("case")
    assert t1.loc["case4", "comment"] == "does not settle"
    assert t1.loc["case1", "comment"] == "exceeds 0.02 N m"
    assert "| case4 |" in md and "| does not settle |" in md


def test_comment_precedence():
    nominal = pd.DataFrame(
        {
            "case": ["a", "b", "c", "d", "e", "f", "g", "h"],
            "max_torque_Nm": [0.03, 0.01, 0.001, 0.001, 0.001, 0.05, 0.001, 0.021],
            "settling_time_s": [math.nan, 100.0, 301.0, math.nan, math.inf, 1000.0, 300.0, 1.0],
        }
    )
    # exceeds > does not settle > slow > normal, against the fastest case within the limit that settles (b).
    assert comments(nominal, 0.02) == {
        "a": "exceeds 0.02 N m",  # over the limit and never settles: exceeds wins
        "b": "normal",  # the fastest within the limit that settles (h is faster but over the limit)
        "c": "low torque but slow",  # 301 s > 3 x 100 s
        "d": "does not settle",  # NaN
        "e": "does not settle",  # inf: never, not slow
        "f": "exceeds 0.02 N m",  # over the limit and slow: exceeds wins
        "g": "normal",  # 300 s is not more than 3 x 100 s
        "h": "exceeds 0.02 N m",  # the fastest, but over the limit: not the reference
    }
    # A case that never settles is not the reference: the rest is judged against the settling ones.
    only = pd.DataFrame({"case": ["x", "y"], "max_torque_Nm": [0.001, 0.001], "settling_time_s": [math.nan, 500.0]})
    assert comments(only, 0.02) == {"x": "does not settle", "y": "normal"}
    positions = [RULE.index(s) for s in ("'exceeds", "'does not settle'", "'low torque but slow'", "'normal'")]
    assert positions == sorted(positions)
    import sdre_cli.report.table1 as t1mod

    doc = t1mod.__doc__
    assert doc.index('"exceeds') < doc.index('"does not settle"') < doc.index('"low torque but slow"')


def test_consistent_study_passes_and_indexes_runs(good, failing, tmp_path):
    from sdre_cli.storage.consistency import check_consistent, run_ranges

    index = check_consistent(good)
    assert index.parts == 8
    assert {k: sorted(v) for k, v in index.runs.items()} == {
        (c, "sdre-table", "10pct"): list(range(8)) for c in ("case1", "case2", "case3", "case4")
    }
    # A gain table reused from another study (same content, other config hash) is consistent.
    study = tmp_path / "reused_table"
    shutil.copytree(good, study)
    shutil.copyfile(failing / "tables" / TABLE1, study / "tables" / TABLE1)
    meta = json.loads(pq.read_schema(study / "tables" / TABLE1).metadata[b"sdre"])
    assert meta["config_hash"] != json.loads(pq.read_schema(good / "runs.parquet").metadata[b"sdre"])["config_hash"]
    check_consistent(study)
    assert run_ranges({7, 0, 1, 2, 5, 8}) == "0-2, 5, 7-8"


def _mixed(good, tmp_path, name):
    study = tmp_path / name
    shutil.copytree(good, study)
    return study


def test_mixed_studies_are_refused_naming_the_file(good, failing, tmp_path):
    from sdre_cli.storage.consistency import check_consistent

    cfg_hash = {
        s: json.loads(pq.read_schema(s / "runs.parquet").metadata[b"sdre"])["config_hash"] for s in (good, failing)
    }
    # A part file of another study run.
    part_study = _mixed(good, tmp_path, "part")
    part = part_study / "trajectories" / "case=case2" / CTRL / "level=10pct" / "part-00000.parquet"
    shutil.copyfile(failing / "trajectories" / "case=case2" / CTRL / "level=10pct" / "part-00000.parquet", part)
    # runs.parquet of another study run: the first part file disagrees.
    runs_study = _mixed(good, tmp_path, "runs")
    shutil.copyfile(failing / "runs.parquet", runs_study / "runs.parquet")
    first = sorted((runs_study / "trajectories").rglob("*.parquet"))[0]
    # A gain table with other content (another study's weights, say).
    table_study = _mixed(good, tmp_path, "table")
    path = table_study / "tables" / "case3--sdre-table.parquet"
    table, _ = read_table(path)
    cfg = _config(7, 1000.0)
    write_table(path, dataclasses.replace(table, gains=table.gains * 1.01), cfg, cfg.cases[2])
    cases = [
        (part_study, part, f"config hash {cfg_hash[failing]}, runs.parquet has {cfg_hash[good]}"),
        (runs_study, first, f"config hash {cfg_hash[good]}, runs.parquet has {cfg_hash[failing]}"),
        (table_study, path, "for case3"),
    ]
    for study, bad_file, detail in cases:
        with pytest.raises(StorageError) as err:
            check_consistent(study)
        msg = str(err.value)
        assert msg.startswith(f"{bad_file}: from another study run (") and detail in msg, msg
        assert "\n" not in msg
        with pytest.raises(StorageError, match="from another study run"):
            build_report(study, say=lambda m: None)
        assert not (study / "report").exists()
