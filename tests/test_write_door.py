"""The one door for every write (issue: trust): regression tests of each reproduction it fixed.

Each test uses a small study ``S`` (one case, horizon 50 s, 3 runs, one level), as the
reproductions did, and names the reproduction it guards.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml
from test_path_matrix import _invoke, _snapshot, _study_doc

from sdre_cli.core.metrics import METRIC_UNITS
from sdre_cli.errors import StorageError
from sdre_cli.pipeline import build_tables, open_study, rerun_run, run_study
from sdre_cli.report.build import build_report
from sdre_cli.storage.directory import JOURNAL, LOCK, MARKER, owned_entries, read_marker
from sdre_cli.storage.staging import STUDY_STAGING
from sdre_cli.study.config import parse_config

QUIET = {"say": lambda m: None}
PART = "trajectories/case=case1/controller=sdre-table/level=10pct/part-00000.parquet"


def _doc(**montecarlo):
    d = _study_doc()
    d["montecarlo"].update(runs=3, **montecarlo)
    return d


@pytest.fixture(scope="module")
def study_template(tmp_path_factory):
    out = tmp_path_factory.mktemp("door") / "S"
    run_study(parse_config(_doc(), "base.yaml"), out, jobs=1, **QUIET)
    return out


@pytest.fixture
def S(study_template, tmp_path):
    out = tmp_path / "S"
    shutil.copytree(study_template, out)
    return out


def _sdre(*args, cwd=None):
    """The command, run in this process (the matrix's runner: milliseconds instead of a second of
    start-up), as a ``CompletedProcess`` with its exit status and output."""
    result = _invoke([str(a) for a in args], Path(cwd) if cwd is not None else Path.cwd())
    return subprocess.CompletedProcess(args, result.exit_code, result.stdout, result.stderr)


def _refused(r, text):
    assert r.returncode == 2, r.stdout + r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and text in lines[0], r.stderr


# ---------------------------------------------------------------- 1. rerun --out


@pytest.mark.parametrize(
    "target, text",
    [
        ("thesis.tex", "not a file sdre wrote for --out"),
        ("S/runs.parquet", "is inside the data of the sdre study"),
        (f"S/{PART}", "is inside the data of the sdre study"),
        ("S/tables/case1--sdre-table.parquet", "is inside the data of the sdre study"),
        ("S/.sdre.json", "is inside the data of the sdre study"),
        ("S/.sdre.lock", "is inside the data of the sdre study"),
        ("/dev/null", "is not a regular file"),
    ],
)
def test_rerun_out_never_replaces_what_it_did_not_write(S, target, text):
    """Reproduction 1: rerun --out turned thesis.tex, the study's files and /dev/null into Parquet."""
    (S.parent / "thesis.tex").write_text("five years of work")
    before = _snapshot(S.parent)
    r = _sdre("rerun", "S", "--case", "case1", "--level", "10pct", "--run", "1", "--out", target, cwd=S.parent)
    _refused(r, text)
    assert _snapshot(S.parent) == before
    assert Path("/dev/null").is_char_device()


def test_rerun_out_replaces_its_own_file_and_keeps_a_runs_trajectory(S, tmp_path):
    """Reproduction 11: rerun --out of a run whose trajectory was not kept raised a TypeError. A
    rerun file may be replaced by the next rerun (it is sdre's, for the same purpose)."""
    doc = _doc(trajectories="none")
    lean = tmp_path / "lean"
    run_study(parse_config(doc, "lean.yaml"), lean, jobs=1, **QUIET)
    out = tmp_path / "run.parquet"
    row, _ = rerun_run(lean, "case1", "10pct", 2, out=out)
    first = pd.read_parquet(out)
    rerun_run(lean, "case1", "10pct", 1, out=out)  # replaces its own earlier file
    second = pd.read_parquet(out)
    assert set(first["run"]) == {2} and set(second["run"]) == {1}
    # The trajectory is the one a full study stores for that run, bit for bit.
    full = open_study(S).trajectories("case1", "10pct", runs=[2])
    pd.testing.assert_frame_equal(first.reset_index(drop=True), full[first.columns].reset_index(drop=True))
    assert row["max_torque_Nm"] == open_study(S).runs.query("run == 2")["max_torque_Nm"].item()


# ---------------------------------------------------------------- 2. --overwrite deletes only its own files


def test_overwrite_and_build_table_keep_user_files_inside_tables_and_trajectories(S):
    """Reproduction 2: --overwrite (and build-table) deleted S/tables/notes.txt, S/trajectories/README.user
    and a user's empty report/."""
    (S / "tables" / "notes.txt").write_text("why q1 = 0.1")
    (S / "trajectories" / "README.user").write_text("mine")
    (S / "report").mkdir()
    run_study(parse_config(_doc(), "base.yaml"), S, jobs=1, overwrite=True, **QUIET)
    build_tables(parse_config(_doc(), "base.yaml"), S, rebuild=True, **QUIET)
    assert (S / "tables" / "notes.txt").read_text() == "why q1 = 0.1"
    assert (S / "trajectories" / "README.user").read_text() == "mine"
    assert (S / "report").is_dir()
    assert "tables/notes.txt" not in owned_entries(S) and (S / PART).is_file()
    assert open_study(S).runs["run"].tolist() == [0, 1, 2, 3]


def test_a_user_folder_with_a_copied_runs_parquet_keeps_its_other_files(S, tmp_path):
    """Reproduction 2: a folder with a copied runs.parquet counted as sdre's own; build-table then
    deleted U/tables/table2.tex. Older results are sdre's for the known entry names only."""
    user = tmp_path / "U"
    (user / "tables").mkdir(parents=True)
    (user / "tables" / "table2.tex").write_text("\\begin{table}")
    (user / ".study-staging").mkdir()  # empty: proves nothing
    shutil.copyfile(S / "runs.parquet", user / "runs.parquet")
    build_tables(parse_config(_doc(), "base.yaml"), user, **QUIET)
    assert (user / "tables" / "table2.tex").read_text() == "\\begin{table}"
    assert (user / "tables" / "case1--sdre-table.parquet").is_file()
    assert set(read_marker(user)["entries"]) == {"runs.parquet", "tables/case1--sdre-table.parquet"}


def test_an_old_marker_without_a_list_replaces_known_names_only(S):
    """Older studies (a marker without ``entries``) are sdre's for the known entry names only."""
    marker = read_marker(S)
    del marker["entries"]
    (S / MARKER).write_text(json.dumps(marker))
    (S / "tables" / "mine.parquet").write_bytes((S / "runs.parquet").read_bytes())  # sdre meta, not a table
    (S / "trajectories" / "case=case1" / "controller=sdre-table" / "keep.parquet").write_bytes(b"not data")
    assert owned_entries(S) == sorted(["runs.parquet", "tables/case1--sdre-table.parquet", PART])
    run_study(parse_config(_doc(), "base.yaml"), S, jobs=1, overwrite=True, **QUIET)
    assert (S / "tables" / "mine.parquet").is_file()
    assert (S / "trajectories" / "case=case1" / "controller=sdre-table" / "keep.parquet").read_bytes() == b"not data"


# ---------------------------------------------------------------- 3-5. golden, nesting, links


def test_regress_update_refuses_an_ordinary_study(S, tmp_path):
    """Reproduction 3: regress --update replaced an ordinary study with the regression study."""
    cfg = tmp_path / "regression.yaml"
    cfg.write_text(yaml.safe_dump(_doc()))
    before = _snapshot(S)
    r = _sdre("regress", "--update", "--golden", S, "--config", cfg)
    _refused(r, "is an sdre study directory, not a golden set directory")
    assert _snapshot(S) == before


@pytest.mark.parametrize("inner", ["tables/inner", "trajectories/x", ".study-staging", "trajectories"])
def test_no_study_inside_another_studys_data(S, inner):
    """Reproduction 4: --out S/tables/inner, S/trajectories/x and S/.study-staging were accepted."""
    before = _snapshot(S)
    with pytest.raises(StorageError, match=f"is inside the data of the sdre study {S}"):
        run_study(parse_config(_doc(), "base.yaml"), S / inner, jobs=1, **QUIET)
    with pytest.raises(StorageError, match="inside the data|choose another --out"):
        build_report(S, S / inner, **QUIET)
    assert _snapshot(S) == before


def test_a_lock_or_marker_that_is_a_link_is_never_followed(S, tmp_path):
    """Reproduction 5: a .sdre.lock symlink was followed and montecarlo --overwrite truncated its target."""
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    (S / LOCK).unlink()
    (S / LOCK).symlink_to(victim)
    r = _sdre("montecarlo", _cfg_file(tmp_path), "--out", S, "--overwrite", "--jobs", "1", "--backend", "serial")
    _refused(r, "is not sdre's lock file")
    assert victim.read_text() == "precious"
    (S / LOCK).unlink()
    (S / MARKER).unlink()
    (S / MARKER).symlink_to(victim)  # a marker through a link proves nothing, and is never written through
    run_study(parse_config(_doc(), "base.yaml"), S, jobs=1, overwrite=True, **QUIET)
    assert victim.read_text() == "precious" and not (S / MARKER).is_symlink()
    assert read_marker(S)["kind"] == "study"


def test_a_symlinked_out_is_refused_but_a_link_higher_up_is_allowed(tmp_path):
    real = tmp_path / "scratch"
    real.mkdir()
    (tmp_path / "results").symlink_to(real)
    run_study(parse_config(_doc(), "base.yaml"), tmp_path / "results" / "s", jobs=1, **QUIET)
    assert (real / "s" / "runs.parquet").is_file()
    (tmp_path / "s-link").symlink_to(real / "s")
    with pytest.raises(StorageError, match="is a symbolic link"):
        run_study(parse_config(_doc(), "base.yaml"), tmp_path / "s-link", jobs=1, overwrite=True, **QUIET)


@pytest.mark.parametrize("out", ["file:/x", "mock:/x", "s3://bucket/x"])
def test_uris_are_refused(tmp_path, out):
    """Reproduction 23: --out file:/x and mock:/x were read by pyarrow as URIs."""
    r = _sdre("build-table", _cfg_file(tmp_path), "--out", out, cwd=tmp_path)
    _refused(r, "looks like a URI")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["base.yaml"]


def test_a_deleted_working_directory_is_named(tmp_path):
    """Reproduction 23: a deleted working directory gave "error: No such file or directory"."""
    cfg = _cfg_file(tmp_path)
    gone = tmp_path / "gone"
    gone.mkdir()
    code = (
        "import os, sys; os.chdir(sys.argv[1]); os.rmdir(sys.argv[1]); "
        "sys.argv = ['sdre', 'build-table', sys.argv[2], '--out', 'out']; from sdre_cli.cli import main; main()"
    )
    r = subprocess.run([sys.executable, "-c", code, str(gone), str(cfg)], capture_output=True, text=True, timeout=120)
    _refused(r, "the working directory no longer exists")


@pytest.mark.parametrize("command", ["build-table", "montecarlo"])
def test_an_out_on_a_virtual_filesystem_names_the_path_not_a_config_field(tmp_path, command):
    """Reproduction 23: --out /proc/self/x blamed the config's field ``simulation`` (0 B free)."""
    r = _sdre(command, _cfg_file(tmp_path), "--out", "/proc/self/x")
    _refused(r, "/proc/self/x: cannot write results there: '/proc/self' is a virtual filesystem")


def _cfg_file(tmp_path: Path, **montecarlo) -> Path:
    p = tmp_path / "base.yaml"
    p.write_text(yaml.safe_dump(_doc(**montecarlo)))
    return p


def test_rerun_names_the_option_of_an_unknown_case(S):
    r = _sdre("rerun", S, "--case", "case9", "--level", "10pct", "--run", "1")
    _refused(r, "--case: 'case9' is not one of the study's (case1)")


# ---------------------------------------------------------------- 17. rerun after CLI overrides


def test_rerun_of_a_study_made_with_runs_and_trajectories_overrides(tmp_path):
    """Reproduction 17: rerun refused every study made with a CLI --runs or --trajectories."""
    cfg = _cfg_file(tmp_path)
    out = tmp_path / "S"
    r = _sdre("montecarlo", cfg, "--out", out, "--runs", "2", "--trajectories", "1", "--jobs", "1", "--backend=serial")
    assert r.returncode == 0, r.stderr
    meta = open_study(out).meta
    assert meta["overrides"] == {"runs": 2, "trajectories": "1"}
    row, _ = rerun_run(out, "case1", "10pct", 2)
    stored = open_study(out).runs.query("run == 2").iloc[0]
    for metric in METRIC_UNITS:  # bit for bit (a run that has not settled in 50 s has NaN in both)
        assert np.array_equal(row[metric], stored[metric], equal_nan=True), metric


# ---------------------------------------------------------------- 18. a kill at any moment of a commit


def _kill_in_commit(tmp_path: Path, argv: list[str], after_renames: int) -> subprocess.CompletedProcess:
    """Run sdre with ``os.replace`` SIGKILLing the process after ``after_renames`` renames of the commit
    (those made once the commit journal exists)."""
    code = f"""
import os, signal, sys
from pathlib import Path
real = os.replace
count = [0]
def replace(src, dst, *a, **k):
    if Path(dst).parent.joinpath({JOURNAL!r}).exists() or Path(dst).name != {JOURNAL!r} and any(
            p.joinpath({JOURNAL!r}).exists() for p in Path(dst).parents):
        count[0] += 1
        if count[0] > {after_renames}:
            os.kill(os.getpid(), signal.SIGKILL)
    return real(src, dst, *a, **k)
os.replace = replace
sys.argv = ["sdre", *{argv!r}]
from sdre_cli.cli import main
main()
"""
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path, timeout=300)


@pytest.mark.parametrize("overwrite, after", [(False, 1), (True, 0), (True, 6)])
def test_a_kill_during_the_study_commit_is_finished_by_resume(study_template, tmp_path, overwrite, after):
    """Reproduction 18: a SIGKILL during the final commit left every batch in staging, yet --resume was
    refused, and a temporary marker was left behind. Now --resume finishes the commit, recomputing
    nothing, and the result equals an uninterrupted one."""
    cfg = _cfg_file(tmp_path, seed=7)
    whole = tmp_path / "whole"
    run_study(parse_config(_doc(seed=7), "base.yaml"), whole, jobs=1, **QUIET)
    S = tmp_path / "S"
    argv = ["montecarlo", str(cfg), "--out", "S", "--jobs", "1", "--backend", "serial"]
    if overwrite:  # an old result, of another seed, is being replaced
        shutil.copytree(study_template, S)
        argv.append("--overwrite")
    r = _kill_in_commit(tmp_path, argv, after)
    assert r.returncode == -signal.SIGKILL, r.stderr
    assert (S / JOURNAL).is_file()
    _refused(_sdre("report", S), "a commit into it was cut short by a kill")
    r = _sdre("montecarlo", cfg, "--out", S, "--resume", "--jobs", "1", "--backend", "serial")
    assert r.returncode == 0, r.stderr
    assert "nothing recomputed" in r.stderr
    pd.testing.assert_frame_equal(open_study(S).runs, open_study(whole).runs)
    assert not (S / JOURNAL).exists() and not (S / STUDY_STAGING).exists()
    assert not [p.name for p in S.iterdir() if ".tmp-" in p.name]
    assert set(read_marker(S)["entries"]) == set(read_marker(whole)["entries"])


def test_a_kill_during_build_tables_commit_is_refused_by_report_and_restored(S, tmp_path):
    """Reproduction 18: a SIGKILL during build-table --rebuild's commit left a whole-looking study with
    no tables/, which report rendered without a word."""
    cfg = _cfg_file(tmp_path)
    r = _kill_in_commit(tmp_path, ["build-table", str(cfg), "--out", str(S), "--rebuild"], 1)
    assert r.returncode == -signal.SIGKILL, r.stderr
    assert not (S / "tables" / "case1--sdre-table.parquet").exists()
    _refused(_sdre("report", S), "a commit into it was cut short by a kill")
    _refused(_sdre("rerun", S, "--case", "case1", "--level", "10pct", "--run", "1"), "cut short by a kill")
    assert _sdre("build-table", cfg, "--out", S).returncode == 0
    assert (S / "tables" / "case1--sdre-table.parquet").is_file() and not (S / JOURNAL).exists()
    assert build_report(S, **QUIET).is_dir()


def test_a_dead_writers_temporary_files_are_removed_by_the_next_command(S):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = S / f".{MARKER}.tmp-{dead.pid}"
    stale.write_text("{half")
    time.sleep(0.01)
    build_tables(parse_config(_doc(), "base.yaml"), S, **QUIET)
    assert not stale.exists() and os.path.isfile(S / MARKER)


def test_a_writer_between_its_lock_and_its_marker_is_reported_in_use(tmp_path):
    # The race a second `montecarlo --out` once lost: the first writer holds the lock and has begun
    # staging, but its marker is not written yet. The answer must name the holder, not call the
    # directory foreign.
    from sdre_cli.storage.directory import check_target

    out = tmp_path / "out"
    (out / STUDY_STAGING).mkdir(parents=True)
    (out / STUDY_STAGING / "part.tmp").write_bytes(b"x")
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import fcntl, os, sys, time\n"
            f"fd = os.open({str(out / LOCK)!r}, os.O_RDWR | os.O_CREAT)\n"
            "fcntl.flock(fd, fcntl.LOCK_EX)\n"
            "os.write(fd, f'{os.getpid()}\\n'.encode())\n"
            "print('held', flush=True)\n"
            "time.sleep(60)\n",
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(StorageError, match=f"in use by sdre process {holder.pid}"):
            check_target(out, ("study",), "study")
    finally:
        holder.kill()
        holder.wait()
    # Once the holder is gone the same directory is what it is: not sdre's, and not empty.
    with pytest.raises(StorageError, match="not a directory sdre wrote"):
        check_target(out, ("study",), "study")
