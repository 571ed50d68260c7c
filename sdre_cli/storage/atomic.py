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
