"""A committed study's old files are deleted by a detached rm in the ``sdre`` command (storage.atomic.discard):
never half deleted under a name a reader takes for data, and a kill before the rm is done leaves nothing the
next command trips over."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

from sdre_cli.storage import atomic
from sdre_cli.storage.atomic import DISCARD_NAME, discard, discard_detached, wait_discards
from sdre_cli.storage.directory import claimed
from sdre_cli.storage.ownership import STAGING_NAME, is_empty
from sdre_cli.storage.staging import killed_staging

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def detached():
    discard_detached(True)
    yield
    wait_discards()
    discard_detached(False)


def _tree(path: Path) -> None:
    (path / "a" / "b").mkdir(parents=True)
    for i in range(20):
        (path / "a" / "b" / f"f{i}").write_bytes(os.urandom(4096))


def test_the_trash_name_is_a_staging_name_of_this_process():
    name = DISCARD_NAME.format(pid=os.getpid())
    assert STAGING_NAME.match(name) and name.endswith(f"-{os.getpid()}")


def test_discard_renames_at_once_and_rm_deletes(tmp_path, detached):
    staging = tmp_path / ".study-staging"
    _tree(staging)
    discard(staging)
    assert not staging.exists()  # gone from its name at once
    left = [p.name for p in tmp_path.iterdir()]
    assert left in ([], [DISCARD_NAME.format(pid=os.getpid())])  # the rm may not be done yet
    assert not killed_staging(tmp_path) and is_empty(tmp_path)  # no killed study, nor data, meanwhile
    wait_discards()
    assert list(tmp_path.iterdir()) == []


def test_a_second_discard_waits_for_the_first(tmp_path, detached):
    for name in ("one", "two"):
        _tree(tmp_path / name / ".study-staging")
        discard(tmp_path / name / ".study-staging")
    wait_discards()
    assert [list((tmp_path / n).iterdir()) for n in ("one", "two")] == [[], []]


def test_without_detached_discard_deletes_before_it_returns(tmp_path):
    assert not atomic._detached["enabled"]
    _tree(tmp_path / "s")
    discard(tmp_path / "s")
    assert list(tmp_path.iterdir()) == []


def test_the_trash_of_a_killed_command_goes_with_the_next_claim(tmp_path):
    # A dead process's trash, as a kill before its rm was done leaves it.
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    trash = tmp_path / "out" / DISCARD_NAME.format(pid=int(dead.stdout))
    _tree(trash)
    assert not killed_staging(tmp_path / "out")
    with claimed(tmp_path / "out", ("study",), "study result"):
        assert not trash.exists()


def test_the_command_replaces_a_study_and_leaves_only_it(tmp_path):
    cfg = ROOT / "configs" / "paper.yaml"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    cmd = [sys.executable, "-c", "from sdre_cli.cli import main; main()", "montecarlo", str(cfg), "--runs", "2"]
    cmd += ["--trajectories", "2", "--out", str(tmp_path / "s"), "--jobs", "1"]
    for extra in ([], ["--overwrite"]):
        run = subprocess.run(cmd + extra, env=env, capture_output=True, text=True, timeout=600)
        assert run.returncode == 0, run.stderr
    # The old study's files may still be under the trash name for a moment (its rm outlives the command).
    names = {p.name for p in (tmp_path / "s").iterdir() if not p.name.startswith(".old-staging-")}
    assert names == {
        ".sdre.json",
        ".sdre.lock",
        "runs.parquet",
        "tables",
        "trajectories",
    }
