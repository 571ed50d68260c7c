"""Atomic file output: write under a temporary name, then rename.

A crash or Ctrl-C never leaves a half-written file under a final name.
"""

from __future__ import annotations

import contextlib
import os
import shutil
from collections.abc import Iterator
from pathlib import Path


def temp_name(final: Path) -> Path:
    """Hidden temporary sibling of ``final``, unique to this process."""
    return final.with_name(f".{final.name}.tmp-{os.getpid()}")


@contextlib.contextmanager
def atomic_path(final: Path, durable: bool = False) -> Iterator[Path]:
    """Yield a temporary path; on success rename it to ``final``, otherwise delete it.

    ``durable``: fsync the file before the rename and its directory after, so the file
    survives a power cut once this returns.
    """
    final = Path(final)
    tmp = temp_name(final)
    remove(tmp)  # a dead writer's, of a recycled PID
    try:
        # Created exclusively and never through a link: the writer then opens our own empty file.
        os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o644))
        yield tmp
        commit_file(tmp, final, durable)
    finally:
        remove(tmp)


def commit_file(tmp: Path, final: Path, durable: bool = False) -> None:
    """Rename the whole file ``tmp`` to ``final``; ``durable``: fsync the file before and its
    directory after (the second half of :func:`atomic_path`, for a file written elsewhere)."""
    if durable:
        fsync_path(tmp)
    os.replace(tmp, final)
    if durable:
        fsync_path(Path(final).parent)


def remove_temporaries(root: Path) -> None:
    """Delete every temporary file (:func:`temp_name`) under ``root``: those a killed writer left."""
    for path in Path(root).rglob(".*.tmp-*"):
        remove(path)


def fsync_path(path: Path) -> None:
    """``fsync`` a file or a directory (its entries)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def make_durable_dirs(path: Path) -> None:
    """``mkdir -p path``, with each new directory's entry fsynced in its parent."""
    path = Path(path)
    if path.is_dir():
        return
    make_durable_dirs(path.parent)
    with contextlib.suppress(FileExistsError):
        path.mkdir()
    fsync_path(path.parent)


def remove(path: Path) -> None:
    """Delete a file or directory tree if it exists (a link itself, never what it points to).

    Only for sdre's own temporary files and staging directories; what a result holds is
    replaced through :mod:`sdre_cli.storage.directory`, which deletes only listed files."""
    path = Path(path)
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        with contextlib.suppress(FileNotFoundError, NotADirectoryError):
            path.unlink()


DISCARD_NAME = ".old-staging-{pid}"
"""What :func:`discard` renames a directory to before a detached ``rm`` deletes it: a staging name of
this process (:data:`~sdre_cli.storage.ownership.STAGING_NAME`), so that a kill before the ``rm`` is
done leaves it to the next command that claims the directory (which deletes the staging directories
of processes that are gone), and no reader takes it for data."""

_detached = {"enabled": False}


def discard_detached(enabled: bool = True) -> None:
    """Let :func:`discard` hand its deletions to a detached ``rm`` (the ``sdre`` command does: it
    exits as soon as its result is committed; the API and the tests delete before they return)."""
    _detached["enabled"] = enabled


def discard(path: Path) -> None:
    """Delete sdre's own directory tree ``path`` whose contents are no longer anyone's (a committed
    study's staging directory, holding the old result's files), as :func:`remove` does; or, after
    :func:`discard_detached`, rename it to :data:`DISCARD_NAME` beside itself and leave its deletion
    (0.2 to 0.5 s for a study's trajectories) to an ``rm -rf`` that outlives the command. Never under
    a final name while half deleted: the rename is atomic, and the name is a staging one."""
    path = Path(path)
    if not _detached["enabled"] or not path.is_dir() or path.is_symlink():
        remove(path)
        return
    wait_discards()
    trash = path.parent / DISCARD_NAME.format(pid=os.getpid())
    remove(trash)  # a dead process's of a recycled PID, or this one's (never still being deleted: see below)
    try:
        os.rename(path, trash)
    except OSError:
        remove(path)
        return
    import subprocess

    try:
        rm = subprocess.Popen(
            ["rm", "-rf", "--", os.fspath(trash)],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,  # a Ctrl-C at the terminal after the command has ended does not stop it
        )
    except OSError:  # no rm here
        remove(trash)
        return
    # One at a time: a second discard of this process waits for the first (so the reused name above is free).
    _detached["running"] = rm


def wait_discards() -> None:
    """Wait for the detached ``rm`` of this process's last :func:`discard`, if any (before a second one)."""
    rm = _detached.pop("running", None)
    if rm is not None:
        rm.wait()
