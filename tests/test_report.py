"""sdre report on a small study: files, figure sizes, links, Table 1 rule, partial and bad input."""

import re
import shutil
import struct
import subprocess
import sys

import pyarrow.parquet as pq
import pytest
from test_montecarlo import small_config

from sdre_cli.pipeline import run_study
from sdre_cli.report.build import build_report
from sdre_cli.report.table1 import comments
from sdre_cli.storage.parquet import write_parquet
from sdre_cli.study.config import parse_config


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    d = small_config(runs=3, step=10.0, horizon=2000.0)
    d["montecarlo"]["levels"] = d["montecarlo"]["levels"][:1]
    cfg = parse_config(d, "small.yaml")
    out = tmp_path_factory.mktemp("study") / "small"
    run_study(cfg, out, jobs=1, say=lambda m: None)
    return out


@pytest.fixture(scope="module")
def report(study, tmp_path_factory):
    """The report of ``study``, rendered once for the tests that only read it."""
    return build_report(study, tmp_path_factory.mktemp("report") / "rep", say=lambda m: None)


def _png_size(path):
    head = path.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n"
    return struct.unpack(">II", head[16:24])


def test_report_files_and_content(report):
    out = report
    pngs = sorted(out.glob("*.png"))
    names = {p.name for p in pngs}
    for case in ("case1", "case2", "case3", "case4"):
        assert {
            f"fig_attitude_{case}.png",
            f"fig_torque_{case}.png",
            f"fig_mc_attitude_{case}_10pct.png",
            f"fig_mc_torque_{case}_10pct.png",
        } <= names
        assert (out / f"fig_attitude_{case}.svg").stat().st_size > 10_000
    assert "fig_distributions.png" in names
    for p in pngs:
        w, h = _png_size(p)
        assert w >= 800 and h >= 400, p.name
        assert p.stat().st_size > 20_000, p.name
    page = (out / "index.html").read_text()
    refs = re.findall(r'(?:src|href)="([^"]+)"', page)
    assert len([r for r in refs if r.endswith(".png")]) == len(pngs)
    ids = set(re.findall(r'id="([^"]+)"', page))
    for r in refs:
        assert not r.startswith(("http:", "https:", "//")), r
        assert r[1:] in ids if r.startswith("#") else (out / r).is_file(), r
    for key in ("config hash", "master seed", "package version", "results created"):
        assert key in page
    md = (out / "summary.md").read_text()
    assert "exceeds 0.02 N m" in md and "low torque but slow" in md
    summary = pq.read_table(out / "summary.parquet").to_pandas()
    assert len(summary) == 4 and set(summary["runs"]) == {4}
    assert (out / "summary.csv").read_text().startswith("case,controller,level,runs")
    assert set(summary["controller"]) == {"sdre-table"}
    assert not (out / "comparison.csv").exists() and "Controller comparison" not in page


def test_table1_comments_follow_the_rule(report):
    out = report
    t1 = (out / "table1.csv").read_text().splitlines()
    got = {line.split(",")[0]: line.rsplit(",", 1)[1] for line in t1[1:]}
    assert got == {"case1": "exceeds 0.02 N m", "case2": "normal", "case3": "normal", "case4": "low torque but slow"}
    import pandas as pd

    nominal = pd.DataFrame(
        {
            "case": ["a", "b", "c", "d"],
            "max_torque_Nm": [0.03, 0.01, 0.001, 0.001],
            "settling_time_s": [10.0, 100.0, 301.0, float("nan")],
        }
    )
    # fastest within the limit is b (100 s): c at 301 s > 3x is slow; d never settles.
    assert comments(nominal, 0.02) == {
        "a": "exceeds 0.02 N m",
        "b": "normal",
        "c": "low torque but slow",
        "d": "does not settle",
    }


def test_partial_results_report_missing_scenarios(study, tmp_path):
    part = tmp_path / "partial"
    shutil.copytree(study, part)
    table = pq.read_table(part / "runs.parquet")
    meta = __import__("json").loads(table.schema.metadata[b"sdre"])
    df = table.to_pandas()
    write_parquet(
        part / "runs.parquet",
        __import__("pyarrow").Table.from_pandas(df[df["case"] != "case4"], preserve_index=False),
        meta,
    )
    said = []
    out = build_report(part, say=said.append)
    assert any("case4/10pct" in s for s in said)
    assert "Missing scenarios: case4/10pct" in (out / "index.html").read_text()
    assert not (out / "fig_mc_attitude_case4_10pct.png").exists()


def _report_cli(path, *extra):
    return subprocess.run(
        [sys.executable, "-m", "sdre_cli.cli", "report", str(path), *extra], capture_output=True, text=True
    )


def test_bad_study_dirs_exit_2_and_write_nothing(study, tmp_path):
    missing = tmp_path / "nothing"
    no_runs = tmp_path / "no_runs"
    shutil.copytree(study, no_runs)
    (no_runs / "runs.parquet").unlink()
    wrong = tmp_path / "wrong"
    shutil.copytree(study, wrong)
    t = pq.read_table(wrong / "runs.parquet")
    pq.write_table(t.drop(["max_torque_Nm"]), wrong / "runs.parquet")
    corrupt = tmp_path / "corrupt"
    shutil.copytree(study, corrupt)
    part = sorted((corrupt / "trajectories").rglob("*.parquet"))[-1]
    part.write_bytes(part.read_bytes()[:200])
    cases = [
        (missing, "not a directory"),
        (no_runs, "holds an incomplete study result (trajectories/ without runs.parquet"),
        (wrong, "missing column 'max_torque_Nm'"),
        (corrupt, "Parquet"),
    ]
    for path, msg in cases:
        r = _report_cli(path)
        assert r.returncode == 2, (path, r.stderr)
        assert msg in r.stderr, r.stderr
        assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
        if path.exists():
            assert not (path / "report").exists()
            assert not any(p.name.startswith(".report") for p in path.iterdir())
