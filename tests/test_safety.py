"""Never delete what the tool did not write; one writer per directory; faults leave nothing behind."""

import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest
import yaml
from conftest import interrupt_on_write
from test_montecarlo import small_config

from sdre_cli import pipeline
from sdre_cli.errors import RiccatiError, StorageError
from sdre_cli.pipeline import build_tables, run_study
from sdre_cli.report.build import build_report
from sdre_cli.storage import tables
from sdre_cli.storage.directory import LOCK, MARKER, DirectoryLock, owner_kind, read_marker
from sdre_cli.storage.results import INCOMPLETE, read_runs
from sdre_cli.storage.staging import STUDY_STAGING
from sdre_cli.study.config import parse_config

QUIET = {"say": lambda m: None}


def _small(**kw):
    """Two cases, one level: enough for every path here, and its report renders quickly."""
    d = small_config(**kw)
    d["cases"] = d["cases"][:2]
    d["montecarlo"]["levels"] = d["montecarlo"]["levels"][:1]
    return d


def _cfg(**kw):
    return parse_config(_small(**kw), "small.yaml")


@pytest.fixture(scope="module")
def study_template(tmp_path_factory):
    out = tmp_path_factory.mktemp("tpl") / "s"
    run_study(_cfg(runs=2), out, jobs=1, **QUIET)
    return out


@pytest.fixture
def study(study_template, tmp_path):
    out = tmp_path / "s"
    shutil.copytree(study_template, out)
    return out


@pytest.fixture(scope="module")
def reported_template(study_template, tmp_path_factory):
    """The template study with its report (``s/report``), rendered once: a report is the slowest step here."""
    out = tmp_path_factory.mktemp("rep") / "s"
    shutil.copytree(study_template, out)
    build_report(out, **QUIET)
    return out


@pytest.fixture
def reported(reported_template, tmp_path):
    """A copy of the study and the report sdre wrote into it, for a test to change."""
    out = tmp_path / "s"
    shutil.copytree(reported_template, out)
    return out


@pytest.fixture
def render_here(monkeypatch):
    """Render reports in this process, not on a pool of worker processes: what these tests check (the
    report's staging, its marker, its commit, the study's lock) is done by this process either way,
    and the template's report (``reported_template``) is still drawn on the pool. Each pool costs two
    interpreters importing the report stack, about 5 s of CPU per render."""
    import sdre_cli.report.jobs as jobs

    monkeypatch.setattr(jobs, "usable_cores", lambda: 1)


def _tree(path: Path) -> dict:
    """Every file under ``path`` with its bytes."""
    return {str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}


def _cli(*args, cwd=None, **kw):
    return subprocess.run(
        [sys.executable, "-m", "sdre_cli.cli", *map(str, args)], capture_output=True, text=True, cwd=cwd, **kw
    )


def _one_error_line(r, text):
    assert r.returncode == 2, r.stdout + r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and text in lines[0], r.stderr
    assert "Traceback" not in r.stderr


# ---------------------------------------------------------------- 1. markers and ownership


def test_every_written_directory_carries_its_marker(study, reported_template, tmp_path):
    assert read_marker(study)["kind"] == "study"
    assert read_marker(study)["config_hash"] == read_runs(study)[1]["config_hash"]
    # The marker lists exactly the files the study wrote.
    assert set(read_marker(study)["entries"]) == set(_tree(study)) - {MARKER, LOCK}
    rep = study / "report"
    shutil.copytree(reported_template / "report", rep)  # as build_report(study) writes it
    marker = read_marker(rep)
    assert marker["kind"] == "report" and "index.html" in marker["entries"]
    assert set(marker["entries"]) == {p.name for p in rep.iterdir()} - {MARKER, LOCK}
    # Results written before markers existed are still the tool's own, by their provenance.
    (study / MARKER).unlink()
    (rep / MARKER).unlink()
    assert owner_kind(study) == "study" and owner_kind(rep) == "report"
    (tmp_path / "plain").mkdir()
    (tmp_path / "plain" / "index.html").write_text("<html>")
    assert owner_kind(tmp_path / "plain") is None


@pytest.mark.parametrize("where", ["study", "parent", "trajectories"])
def test_report_out_that_holds_the_study_is_refused(study, where):
    out = {"study": study, "parent": study.parent, "trajectories": study / "trajectories" / "x"}[where]
    before = _tree(study.parent)
    with pytest.raises(StorageError, match="choose another --out"):
        build_report(study, out, **QUIET)
    assert _tree(study.parent) == before


def test_report_out_with_user_files_is_refused_and_untouched(study, tmp_path):
    docs = tmp_path / "docs"
    docs.mkdir()
    (docs / "thesis.tex").write_text("five years of work")
    r = _cli("report", study, "--out", docs)
    _one_error_line(r, f"{docs}: not a directory sdre wrote")
    assert sorted(p.name for p in docs.iterdir()) == ["thesis.tex"]
    # ".." of the study directory (its parent) is refused the same way.
    r = _cli("report", study, "--out", study / "..")
    _one_error_line(r, "holds it; choose another --out")
    assert (study / "runs.parquet").is_file()


@pytest.mark.usefixtures("render_here")
def test_rerender_replaces_only_the_reports_own_files(reported):
    study, rep = reported, reported / "report"
    (rep / "my_notes.txt").write_text("keep me")
    stale = rep / "fig_attitude_oldcase.png"  # a figure of an earlier report (listed in its marker)
    stale.write_bytes(b"old")
    marker = json.loads((rep / MARKER).read_text())
    marker["entries"].append(stale.name)
    (rep / MARKER).write_text(json.dumps(marker))
    build_report(study, **QUIET)
    assert (rep / "my_notes.txt").read_text() == "keep me"
    assert not stale.exists()
    assert (rep / "index.html").is_file()


@pytest.mark.usefixtures("render_here")
def test_report_into_an_empty_directory_and_a_new_one(study, tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    assert (build_report(study, empty, **QUIET) / "index.html").is_file()
    new = tmp_path / "a" / "b"
    assert (build_report(study, new, **QUIET) / "index.html").is_file()


def test_montecarlo_leaves_a_report_directory_it_did_not_write(tmp_path):
    out = tmp_path / "s"
    (out / "report").mkdir(parents=True)
    (out / "report" / "draft.tex").write_text("mine")
    with pytest.raises(StorageError, match="not a directory sdre wrote"):
        run_study(_cfg(runs=0), out, jobs=1, **QUIET)
    assert _tree(out) == {"report/draft.tex": b"mine"}


def test_montecarlo_refuses_a_directory_with_user_files(tmp_path):
    (tmp_path / "thesis.tex").write_text("mine")
    r = _cli("montecarlo", yaml_config(tmp_path, runs=0), "--out", tmp_path, "--jobs", "1")
    _one_error_line(r, "not a directory sdre wrote")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.yaml", "thesis.tex"]


def yaml_config(tmp_path, **kw):
    p = tmp_path / "c.yaml"
    p.write_text(yaml.safe_dump(_small(**kw)))
    return p


# ---------------------------------------------------------------- 3. consistent or absent


def test_interrupted_overwrite_keeps_the_old_result_whole(study, monkeypatch):
    before = _tree(study)
    interrupt_on_write(monkeypatch, 2)
    changed = _small(runs=2)
    changed["cases"][0]["q1"] = 0.5  # another table for case1
    with pytest.raises(KeyboardInterrupt):
        run_study(parse_config(changed, "changed.yaml"), study, jobs=1, overwrite=True, **QUIET)
    after = _tree(study)
    after.pop(LOCK, None)
    before.pop(LOCK, None)
    # The finished batch of the interrupted study is kept apart, for --resume ...
    kept = {k for k in after if k.startswith(f"{STUDY_STAGING}/")}
    assert any("/batches/" in f"/{k}" for k in kept)
    # ... and runs, trajectories and tables are all still the old study's.
    assert {k: v for k, v in after.items() if k not in kept} == before


def test_half_committed_directory_is_described_alike(study, tmp_path):
    (study / "runs.parquet").unlink()  # as a power cut between the commit's renames would leave it
    with pytest.raises(StorageError) as mc:
        run_study(_cfg(runs=2), study, jobs=1, **QUIET)
    with pytest.raises(StorageError) as rep:
        build_report(study, **QUIET)
    assert INCOMPLETE in str(mc.value) and INCOMPLETE in str(rep.value)
    run_study(_cfg(runs=2), study, jobs=1, overwrite=True, **QUIET)  # --overwrite replaces it
    assert read_runs(study)[0]["run"].max() == 2


def test_failed_riccati_solve_writes_no_table(tmp_path, monkeypatch):
    from sdre_cli.study import tables as solving

    real = solving._build  # every table a command solves, one by one or side by side (build_case_tables)

    def fail_case2(cfg, case, spec=None):
        if case.name == "case2":
            raise RiccatiError("case case2: breakpoint 7: no stabilising solution")
        return real(cfg, case, spec)

    monkeypatch.setattr(solving, "_build", fail_case2)
    out = tmp_path / "s"
    with pytest.raises(RiccatiError):
        build_tables(_cfg(), out, **QUIET)
    assert not out.exists()
    out.mkdir()
    with pytest.raises(RiccatiError):
        run_study(_cfg(runs=0), out, jobs=1, **QUIET)
    assert sorted(p.name for p in out.iterdir()) == []  # not even the lock file it made


def test_build_table_refuses_to_mix_tables_into_a_result(study):
    changed = _small()
    changed["cases"][1]["r"] = 10.0
    before = _tree(study / "tables")
    with pytest.raises(StorageError, match="built from other gain tables"):
        build_tables(parse_config(changed, "changed.yaml"), study, **QUIET)
    assert _tree(study / "tables") == before
    build_tables(_cfg(), study, **QUIET)  # the same tables: fine
    assert read_runs(study)[1]["table_hashes"] == {
        f"{c}--sdre-table": json.loads(pq.read_schema(study / "tables" / f"{c}--sdre-table.parquet").metadata[b"sdre"])[
            "content_hash"
        ]
        for c in ("case1", "case2")
    }


# ---------------------------------------------------------------- 4. one writer per directory


@pytest.mark.usefixtures("render_here")
def test_second_writer_is_refused_naming_the_holder(study):
    with DirectoryLock(study, exclusive=True, what="x"):
        with pytest.raises(StorageError, match=f"in use by sdre process {os.getpid()}"):
            run_study(_cfg(runs=2), study, jobs=1, overwrite=True, **QUIET)
        with pytest.raises(StorageError, match="in use by sdre process"):
            build_report(study, **QUIET)  # a reader waits for no writer
    with DirectoryLock(study, exclusive=False, what="x"):  # a report is reading the study
        with pytest.raises(StorageError, match="in use by another sdre process"):
            run_study(_cfg(runs=2), study, jobs=1, overwrite=True, **QUIET)
        build_report(study, **QUIET)  # readers share
    assert read_runs(study)[0]["run"].max() == 2


def test_concurrent_montecarlo_runs_one_wins_one_is_refused(tmp_path):
    cfg = yaml_config(tmp_path, runs=100, step=1.0, horizon=3000.0)
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "sdre_cli.cli", "montecarlo", str(cfg), "--out", str(out), "--jobs", "1"]
    first = subprocess.Popen(cmd, stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    t0 = time.time()
    while not (out / LOCK).exists() or not (out / LOCK).read_text().strip():
        assert time.time() - t0 < 60, "the first study never took its lock"
        time.sleep(0.005)
    # Hold the first study still, with its lock, while the second comes (however fast the machine).
    os.kill(first.pid, signal.SIGSTOP)
    try:
        second = subprocess.run(cmd, capture_output=True, text=True)
    finally:
        os.kill(first.pid, signal.SIGCONT)
    _one_error_line(second, f"in use by sdre process {first.pid}")
    assert "wrote" not in second.stderr
    _, err = first.communicate(timeout=300)
    assert first.returncode == 0, err
    runs, meta = read_runs(out)
    assert len(runs) == 2 * 101


# ---------------------------------------------------------------- 5. no orphaned workers


def _children(pid: int) -> list[int]:
    kids = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            kids.append(int(stat.parent.name))
    return kids


def test_workers_exit_soon_after_their_parent_is_killed(tmp_path):
    cfg = yaml_config(tmp_path, runs=2000, step=1.0, horizon=3000.0)
    out = tmp_path / "out"
    proc = subprocess.Popen(
        [sys.executable, "-m", "sdre_cli.cli", "montecarlo", str(cfg), "--out", str(out), "--jobs", "2"],
        stderr=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
    )
    t0 = time.time()
    while not any((out / STUDY_STAGING).glob("batches/*/*/*/*.parquet")):
        assert time.time() - t0 < 120, "the study never started"
        time.sleep(0.1)
    workers = [k for k in _children(proc.pid) if "python" in Path(f"/proc/{k}/cmdline").read_bytes().decode()]
    assert len(workers) >= 2, workers
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    t_kill = time.time()
    alive = workers
    while alive and time.time() - t_kill < 10:
        time.sleep(0.2)
        alive = [w for w in workers if Path(f"/proc/{w}").exists() and "Z" not in _state(w)]
    assert not alive, f"workers {alive} still alive 10 s after their parent was killed"


def _state(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return "Z"


def test_jobs_beyond_the_cores_are_capped_with_one_warning(tmp_path):
    r = _cli("montecarlo", yaml_config(tmp_path, runs=0), "--out", tmp_path / "o", "--jobs", "64")
    assert r.returncode == 0, r.stderr
    warnings = [ln for ln in r.stderr.splitlines() if ln.startswith("warning:")]
    assert len(warnings) == 1 and "--jobs 64" in warnings[0]
    cores = len(os.sched_getaffinity(0))
    assert f"with {cores} job(s)" in r.stderr


# ---------------------------------------------------------------- 7. full disks and read-only targets


def _raise(code):
    def fail(*a, **k):
        raise OSError(code, os.strerror(code))

    return fail


@pytest.mark.parametrize("where", ["stage", "commit"])
def test_full_disk_in_montecarlo_leaves_nothing(tmp_path, monkeypatch, where):
    """A full disk while a batch's files are written (its trajectory part where the batch ran, its rows
    on the study's thread or the writer's) or fsynced and renamed (the writer's thread)."""
    from sdre_cli.storage import staging

    if where == "stage":
        monkeypatch.setattr(staging, "stage_parquet", _raise(errno.ENOSPC))
    else:
        monkeypatch.setattr(staging, "commit_files", _raise(errno.ENOSPC))
    out = tmp_path / "s"
    with pytest.raises(StorageError, match="No space left on device") as exc:
        run_study(_cfg(runs=2), out, jobs=1, **QUIET)
    assert "\n" not in str(exc.value)
    assert not out.exists()


def test_full_disk_in_build_table_leaves_nothing(tmp_path, monkeypatch):
    monkeypatch.setattr(tables, "write_parquet", _raise(errno.ENOSPC))
    out = tmp_path / "s"
    with pytest.raises(StorageError, match="No space left on device"):
        build_tables(_cfg(), out, **QUIET)
    assert not out.exists()


@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EROFS])
def test_full_or_read_only_disk_in_report_leaves_nothing(study, tmp_path, monkeypatch, code):
    import sdre_cli.report.jobs as jobs

    monkeypatch.setattr(jobs, "usable_cores", lambda: 1)  # render in this process, where the patch holds
    monkeypatch.setattr(jobs.F, "save", _raise(code))  # the first figure written fails
    before = _tree(study)
    with pytest.raises(StorageError, match=os.strerror(code)):
        build_report(study, **QUIET)
    assert _tree(study) == before and not (study / "report").exists()
    with pytest.raises(StorageError, match=os.strerror(code)):
        build_report(study, tmp_path / "elsewhere", **QUIET)
    assert not (tmp_path / "elsewhere").exists()


def test_regress_update_onto_read_only_golden_is_one_line(study, monkeypatch):
    from sdre_cli import regression

    marker = json.loads((study / MARKER).read_text())
    (study / MARKER).write_text(json.dumps({**marker, "kind": "golden"}))  # a golden set, as --update wrote it
    before = _tree(study)
    monkeypatch.setattr(pipeline, "write_parquet", _raise(errno.EROFS))
    with pytest.raises(StorageError, match="Read-only file system"):
        regression.update(_cfg(runs=2), study, **QUIET)
    assert _tree(study) == before


# ---------------------------------------------------------------- 8. staging of killed processes


@pytest.mark.usefixtures("render_here")
def test_killed_reports_staging_is_cleaned_by_the_next_report(study):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    for stale in (study / f".report.staging-{dead.pid}", study / "report" / f".staging-{dead.pid}"):
        stale.mkdir(parents=True)
        (stale / "fig_x.png").write_bytes(b"half")
    build_report(study, **QUIET)
    assert not any(p.name.startswith(".report.staging") for p in study.iterdir())
    assert not any(p.name.startswith(".staging") for p in (study / "report").iterdir())


# ---------------------------------------------------------------- the commit itself


def test_ctrl_c_during_the_commit_waits_for_it(study, monkeypatch, sigint_delivered):
    """A SIGINT that arrives mid-commit is delivered after it: the new result is whole."""
    from sdre_cli.storage import directory

    real = directory.write_marker

    def interrupted(*a, **k):
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.2)  # the signal is pending here; the commit goes on
        return real(*a, **k)

    monkeypatch.setattr(directory, "write_marker", interrupted)
    cfg = _cfg(runs=1)
    with pytest.raises(KeyboardInterrupt):
        run_study(cfg, study, jobs=1, overwrite=True, **QUIET)
    runs, meta = read_runs(study)
    assert meta["config_hash"] == cfg.config_hash and runs["run"].max() == 1


def test_failed_commit_puts_the_old_result_back(reported, monkeypatch):
    from sdre_cli.storage import directory

    study = reported  # with its report
    before = _tree(study)
    monkeypatch.setattr(directory, "write_marker", _raise(errno.ENOSPC))
    changed = _small(runs=1)
    changed["cases"][0]["q1"] = 0.5
    with pytest.raises(StorageError, match="No space left on device"):
        run_study(parse_config(changed, "changed.yaml"), study, jobs=1, overwrite=True, **QUIET)
    after = _tree(study)
    for t in (before, after):
        t.pop(LOCK, None)
        t.pop(f"report/{LOCK}", None)
    assert after == before  # runs, trajectories, tables and the report, byte for byte


def test_overwrite_keeps_the_users_files_inside_sdres_report(reported):
    study, rep = reported, reported / "report"
    (rep / "notes.md").write_text("mine")
    run_study(_cfg(runs=1), study, jobs=1, overwrite=True, **QUIET)
    assert {p.name for p in rep.iterdir()} - {LOCK} == {"notes.md"}  # the old report's own files are gone


def test_a_refused_writer_leaves_the_holders_directory_alone(tmp_path):
    out = tmp_path / "new"
    out.mkdir()
    with DirectoryLock(out, exclusive=True, what="x"):
        (out / ".staging-1").mkdir()  # the holder's work in progress
        with pytest.raises(StorageError, match="in use"):
            run_study(_cfg(runs=0), out, jobs=1, **QUIET)
        assert (out / LOCK).exists() and (out / ".staging-1").is_dir()


def test_report_on_a_non_study_directory_writes_nothing(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(StorageError, match="not a study result"):
        build_report(tmp_path / "empty", **QUIET)
    assert list((tmp_path / "empty").iterdir()) == []


def test_a_path_the_system_refuses_is_one_line(tmp_path):
    r = _cli("build-table", yaml_config(tmp_path), "--out", tmp_path / ("a" * 300))
    _one_error_line(r, "File name too long")
