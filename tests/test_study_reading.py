"""Reading a study is as hardened as reading a config (issue 19, point 2): reproductions 6, 14, 24
and the second half of 18, each as the issue gives it, on the issue's small study ``S``."""

import shutil
import subprocess
import sys

import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc
import pytest
from damaged_study import (
    CASE,
    CTRL,
    LEVEL,
    PART,
    RUNS,
    SAMPLES,
    TABLE,
    copy_study,
    edit_runs,
    read_with_meta,
    set_field,
    small_cfg,
    template,
    tree,
    write_with_meta,
)

from sdre_cli.errors import StorageError
from sdre_cli.pipeline import open_study, rerun_run
from sdre_cli.report.build import build_report, check_study
from sdre_cli.report.table1 import MISSING_NOMINAL
from sdre_cli.storage.ownership import MARKER, read_marker
from sdre_cli.storage.tables import read_table, write_table


@pytest.fixture(scope="module")
def S(tmp_path_factory):
    return template(tmp_path_factory)


@pytest.fixture
def study(S, tmp_path):
    return copy_study(S, tmp_path / "S")


def _trajectories(study):
    return open_study(study).trajectories(CASE, LEVEL)


def _refused(study, expected: str, tmp_path, api=open_study) -> None:
    """``sdre report`` (its checks, then the whole command) and the Python API (``api``) refuse ``study``
    with exactly ``expected`` and write nothing."""
    before = tree(study)
    for read in (check_study, api, lambda s: build_report(s, tmp_path / "rep", say=lambda m: None)):
        with pytest.raises(StorageError) as err:
            read(study)
        assert str(err.value) == expected
    assert tree(study) == before and not (tmp_path / "rep").exists()


# ---------------------------------------------------------------- reproduction 6: stray Parquet files


def test_only_part_files_at_the_partition_depth_are_data(study, tmp_path):
    part = study / PART
    # Files that are not Parquet are a user's, anywhere below trajectories/: ignored.
    (study / "trajectories" / "README.user").write_text("my notes")
    (part.parent / "notes.txt").write_text("more notes")
    traj = open_study(study).trajectories(CASE, LEVEL)
    assert len(traj) == (RUNS + 1) * SAMPLES and sorted(set(traj["run"])) == list(range(RUNS + 1))
    assert [f for f in open_study(study).dataset.files] == [str(part)]
    # A part file copied into trajectories/backup/ was read as data (the issue: 82 samples, not 51): named now.
    for stray in (
        study / "trajectories" / "backup" / f"case={CASE}" / f"level={LEVEL}" / "part-00000.parquet",
        study / "trajectories" / f"case={CASE}" / "part-00000.parquet",
        part.parent / "extra" / "part-00000.parquet",
        part.parent / "copy.parquet",
    ):
        stray.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(part, stray)
        expected = (
            f"{stray}: a Parquet file outside the trajectory layout "
            f"trajectories/case=C/controller=X/level=L/part-*.parquet; move it out of {study / 'trajectories'}"
        )
        _refused(study, expected, tmp_path, api=_trajectories)
        stray.unlink()


def test_stray_parquet_in_an_old_layout_study_is_named(tmp_path):
    from test_campaign import OLD

    old = copy_study(OLD, tmp_path / "v3")
    stray = old / "trajectories" / "case=case1" / "controller=sdre-table" / "level=20pct" / "part-00000.parquet"
    stray.parent.mkdir(parents=True)
    shutil.copyfile(old / "trajectories" / "case=case1" / "level=20pct" / "part-00000.parquet", stray)
    with pytest.raises(StorageError, match=r"^.*/controller=sdre-table/level=20pct/part-00000.parquet: a Parquet"):
        open_study(old).trajectories("case1", "20pct")
    stray.unlink()
    assert len(open_study(old).trajectories("case1", "20pct", runs=[0])) == 151  # 3000 s / 20 s + 1


# ---------------------------------------------------------------- reproduction 14: nine tracebacks


def _retype(name, typ):
    def fn(t, m):
        return t.set_column(t.column_names.index(name), name, pc.cast(t[name], typ)), m

    return fn


def _null_run(t, m):
    return t.set_column(t.column_names.index("run"), "run", pa.array([None, 1, 2, 3], pa.int64())), m


def _meta(field, value):
    return lambda t, m: (t, set_field(m, field, value))


M = "sdre metadata: "
FOURTEEN = [
    ("zero rows", lambda t, m: (t.slice(0, 0), m), "holds no runs"),
    (
        "a string metric column",
        _retype("max_torque_Nm", pa.string()),
        "column 'max_torque_Nm': must be numbers, got string",
    ),
    ("a null run", _null_run, "column 'run': 1 null value"),
    (
        "trajectories a string",
        _meta("trajectories", "all"),
        M + "trajectories: must be a mapping, got 'all'",
    ),
    ("trajectories a list", _meta("trajectories", [4]), M + "trajectories: must be a mapping, got [4]"),
    ("config null", _meta("config", None), M + "config: must be a mapping, got None"),
    (
        "an unknown requirements key",
        _meta("config.requirements.torque_max", 1.0),
        M + "config.requirements: unknown key 'torque_max' (known: torque_limit_Nm, settle_threshold_deg, "
        "settling_time_max_s, final_angle_max_deg)",
    ),
    (
        "cases a string",
        _meta("config.cases", "case1"),
        M + "config.cases: must be a non-empty list, got 'case1'",
    ),
    ("table_hashes a list", _meta("table_hashes", ["x"]), M + "table_hashes: must be a mapping, got ['x']"),
]


@pytest.mark.parametrize("what, damage, problem", FOURTEEN, ids=[f[0] for f in FOURTEEN])
def test_edited_runs_file_is_one_line_naming_the_field(study, tmp_path, what, damage, problem):
    edit_runs(study, damage)
    _refused(study, f"{study / 'runs.parquet'}: {problem}", tmp_path)


GARBLED = [b"{", b"\xff", b"[1, 2]", b"[" * 10**5 + b"]" * 10**5]


@pytest.mark.parametrize("raw", GARBLED, ids=["cut", "bytes", "list", "deep"])
def test_garbled_provenance_json_is_one_line(study, tmp_path, raw):
    table, _ = read_with_meta(study / "runs.parquet")
    write_with_meta(study / "runs.parquet", table, raw)
    _refused(study, f"{study / 'runs.parquet'}: corrupt sdre metadata", tmp_path)


def test_the_cli_says_it_in_one_line_with_status_2(study):
    edit_runs(study, _meta("trajectories", "all"))
    r = subprocess.run([sys.executable, "-m", "sdre_cli.cli", "report", str(study)], capture_output=True, text=True)
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr == f"error: {study / 'runs.parquet'}: sdre metadata: trajectories: must be a mapping, got 'all'\n"


def test_more_fields_are_checked(S, study):
    runs_file = study / "runs.parquet"
    for field, value, problem in [
        ("trajectories.runs", -1, "trajectories.runs: must be 'all' or an integer >= 0, got -1"),
        ("trajectories.step_s", 0, "trajectories.step_s: must be > 0, got 0"),
        ("config.montecarlo.runs", True, "config.montecarlo.runs: must be an integer >= 0, got True"),
        ("config.cases.0.name", "../x", "config.cases[0].name: must be 1 to 100 ASCII letters"),
        ("overrides", {"runs": 2, "jobs": 3}, "overrides: unknown key 'jobs' (known: runs, trajectories)"),
        ("seed", "20100601", "seed: must be an integer >= 0, got '20100601'"),
        ("config_hash", None, "config_hash: must be a non-empty string, got None"),
        ("document", [1], "document: must be a mapping, got [1]"),
        ("config.simulation.horizon_s", float("nan"), "config.simulation.horizon_s: must be a finite number, got nan"),
    ]:
        edit_runs(study, _meta(field, value))
        with pytest.raises(StorageError) as err:
            open_study(study)
        assert str(err.value).startswith(f"{runs_file}: sdre metadata: {problem}"), str(err.value)
        shutil.copyfile(S / "runs.parquet", runs_file)


# ---------------------------------------------------------------- reproduction 24: rows and tables


def test_deleted_row_is_named_and_counted_missing(study, tmp_path):
    edit_runs(study, lambda t, m: (t.filter(pc.not_equal(t["run"], 2)), m))
    said = []
    out = build_report(study, tmp_path / "rep", say=said.append)
    line = f"{CASE}/{LEVEL}: runs 2 missing from runs.parquet (counted as missing, not in the statistics)"
    assert line in said
    summary = pd.read_csv(out / "summary.csv")
    # The config says 1 + 3 runs: the summary does not say 3.
    assert summary[["runs", "ok", "failed", "missing"]].to_dict("records") == [
        {"runs": RUNS + 1, "ok": RUNS, "failed": 0, "missing": 1}
    ]
    page = (out / "index.html").read_text()
    assert "Missing runs:" in page and line in page
    assert line in (out / "summary.md").read_text()


def test_deleted_run_zero_keeps_its_table1_row(study, tmp_path):
    edit_runs(study, lambda t, m: (t.filter(pc.not_equal(t["run"], 0)), m))
    said = []
    out = build_report(study, tmp_path / "rep", say=said.append)
    assert f"{CASE}/{LEVEL}: runs 0 missing from runs.parquet (counted as missing, not in the statistics)" in said
    t1 = pd.read_csv(out / "table1.csv")
    assert list(t1["case"]) == [CASE] and list(t1["comment"]) == [MISSING_NOMINAL]
    assert t1["nominal peak torque [N m]"].isna().all()
    summary = pd.read_csv(out / "summary.csv")
    assert (summary["runs"] == RUNS + 1).all() and (summary["missing"] == 1).all()


def test_duplicated_row_is_one_line(study, tmp_path):
    edit_runs(study, lambda t, m: (pa.concat_tables([t, t.slice(1, 1)]), m))
    expected = (
        f"{study / 'runs.parquet'}: run 1 of {CASE}/{CTRL}/{LEVEL} appears 2 times (one row per scenario and run)"
    )
    _refused(study, expected, tmp_path)


def test_rows_outside_the_config_are_one_line(study, tmp_path):
    def renamed(t, m):
        return t.set_column(2, "level", pa.array(["10pct", "10pct", "20pct", "10pct"], pa.large_string())), m

    edit_runs(study, renamed)
    _refused(
        study,
        f"{study / 'runs.parquet'}: row 2: scenario case1/sdre-table/20pct is not one of the stored config's",
        tmp_path,
    )


def test_gain_table_not_the_study_s_is_refused_as_rerun_refuses_it(study, tmp_path):
    path = study / TABLE
    table, _ = read_table(path)
    cfg = small_cfg()
    write_table(path, table.__class__(**{**vars(table), "gains": table.gains * 1.01}), cfg, cfg.cases[0])
    new_hash = read_with_meta(path)[1]["content_hash"]
    old_hash = read_with_meta(study / "runs.parquet")[1]["table_hashes"][f"{CASE}--{CTRL}"]
    expected = (
        f"{path}: from another study run (content hash {new_hash}, runs.parquet has {old_hash} for {CASE}--{CTRL}): "
        "not the table the study ran with"
    )
    before = tree(study)
    for read in (check_study, lambda s: rerun_run(s, CASE, LEVEL, 1)):
        with pytest.raises(StorageError) as err:
            read(study)
        assert str(err.value) == expected
    assert tree(study) == before


def test_gain_table_edited_in_place_is_refused(study, tmp_path):
    path = study / TABLE
    table, meta = read_with_meta(path)
    k = table.column_names.index("k_11")
    write_with_meta(path, table.set_column(k, "k_11", pc.multiply(table["k_11"], 2.0)), meta)
    expected = f"{path}: content does not match its recorded hash (modified or corrupt)"
    _refused(study, expected, tmp_path, api=lambda s: rerun_run(s, CASE, LEVEL, 1))


# ---------------------------------------------------------------- reproduction 18, second half


def test_study_without_its_tables_is_refused_by_report_and_rerun(study, tmp_path):
    shutil.rmtree(study / "tables")  # what a kill in build-table's commit leaves
    expected = (
        f"{study / TABLE}: missing; rerun `sdre build-table` or `sdre montecarlo` with the study's config to restore it"
    )
    before = tree(study)
    for read in (check_study, lambda s: build_report(s, tmp_path / "rep", say=lambda m: None)):
        with pytest.raises(StorageError) as err:
            read(study)
        assert str(err.value) == expected
    with pytest.raises(StorageError) as err:
        rerun_run(study, CASE, LEVEL, 1)
    assert str(err.value) == expected
    assert tree(study) == before and not (tmp_path / "rep").exists()


def test_marker_nested_past_json_s_limit_is_no_marker(study):
    # json raises RecursionError, not ValueError, for nesting this deep: the marker reads as unreadable
    # (no marker), and the study still opens by its runs file, exactly as without the marker.
    (study / MARKER).write_bytes(b"[" * 10**5 + b"]" * 10**5)
    assert read_marker(study) is None
    assert len(open_study(study).runs) == len(pd.read_parquet(study / "runs.parquet"))


def test_report_of_a_damaged_study_on_a_cold_cache_refuses_before_compiling(study, monkeypatch):
    """The margins' linearisation compiles (with its status lines) only once the study is accepted:
    a study without its tables gets its one-line refusal, exit 2, and no compile even when this
    machine's cache lacks the linearisation (the CLI's compile stands in for a cold cache)."""
    from typer.testing import CliRunner

    import sdre_cli.cli as cli

    compiled = []

    def cold_compile(say, variants=None, name="the simulation kernel"):
        compiled.append(variants)
        say(f"compiling {name} (once per machine; about 23 s)")

    monkeypatch.setattr(cli, "compile_kernel", cold_compile)
    shutil.rmtree(study / "tables")
    result = CliRunner().invoke(cli.app, ["report", str(study), "--out", str(study.parent / "rep")])
    assert result.exit_code == 2
    assert result.stderr.strip().splitlines() == [
        f"error: {study / TABLE}: missing; rerun `sdre build-table` or `sdre montecarlo` with the study's config "
        "to restore it"
    ]
    assert compiled == []


def test_report_prepares_once_the_study_is_accepted_and_before_staging(study, tmp_path):
    """``build_report``'s ``prepare`` runs after the checks and before the staging directory exists:
    a failure there (a Ctrl-C during the compile) leaves nothing behind, not even the new report
    directory it had claimed."""

    class Stop(Exception):
        pass

    calls = []

    def prepare():
        calls.append(sorted(p.name for p in (tmp_path / "rep").iterdir()) if (tmp_path / "rep").exists() else None)
        raise Stop

    with pytest.raises(Stop):
        build_report(study, tmp_path / "rep", say=lambda m: None, prepare=prepare)
    assert len(calls) == 1 and not any(".staging" in name for name in calls[0] or [])
    assert not (tmp_path / "rep").exists()
