"""Directories that sdre writes: marker, ownership, lock and staged commit.

sdre never deletes what it did not write. Every directory it writes (a study,
a report, a golden set) carries a marker file :data:`MARKER` (``.sdre.json``)
with its kind and provenance. A directory counts as the tool's own when it has
the marker or, for results written before markers existed, when its
``runs.parquet`` (or a report's ``index.html`` beside ``summary.parquet``)
carries the ``sdre`` provenance key. A target that is not the tool's own and
not empty is refused, and left untouched.

Replacing a result replaces only the entries the tool itself writes (for a
study ``runs.parquet``, ``trajectories/``, ``tables/``, and ``report/`` when it
is the tool's own); anything else in the directory stays.

One writer at a time: a writer holds an exclusive ``fcntl.flock`` on
``DIR/.sdre.lock`` with its PID inside, and a reader (``sdre report``) a shared
one. A second writer is refused with a one-line error naming the holder.

A new result is built in a staging directory inside the target and moved in by
:func:`commit_entries`, its ``last`` entry (``runs.parquet``, ``index.html``)
last, with SIGINT and SIGTERM held back for the few renames: the target holds
either the old result, the new one, or (after a power cut mid-commit) no whole
result, never a mix that looks whole.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import os
import signal
import threading
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from sdre_cli.errors import StorageError
from sdre_cli.storage.atomic import atomic_path, remove
from sdre_cli.storage.parquet import META_KEY, provenance

MARKER = ".sdre.json"
LOCK = ".sdre.lock"
KINDS = ("study", "report", "golden")
"""Kinds of directory the tool writes."""

_IGNORED_WHEN_EMPTY = {LOCK}


# ---------------------------------------------------------------- markers


def write_marker(path: Path, kind: str, **fields: Any) -> None:
    """Write ``path/.sdre.json``: the kind of directory, provenance and ``fields``."""
    if kind not in KINDS:
        raise ValueError(f"unknown directory kind {kind!r}")
    with atomic_path(Path(path) / MARKER) as tmp:
        tmp.write_text(json.dumps(provenance(kind=kind, **fields), indent=1, sort_keys=True) + "\n")


def read_marker(path: Path) -> dict[str, Any] | None:
    """The marker of ``path``, or None when it has none (or an unreadable one)."""
    try:
        data = json.loads((Path(path) / MARKER).read_text())
    except (OSError, ValueError, UnicodeDecodeError):
        return None
    return data if isinstance(data, dict) and data.get("kind") in KINDS else None


def has_sdre_meta(file: Path) -> bool:
    """True when ``file`` is a Parquet file whose schema carries the sdre provenance key."""
    try:
        return META_KEY in (pq.read_schema(file).metadata or {})
    except (pa.ArrowException, OSError, ValueError):
        return False


def owner_kind(path: Path) -> str | None:
    """The kind of sdre directory ``path`` is, or None when sdre did not write it.

    Results written before markers existed are recognised by their files'
    provenance: ``runs.parquet`` makes a study, ``index.html`` beside
    ``summary.parquet`` a report.
    """
    path = Path(path)
    if not path.is_dir():
        return None
    marker = read_marker(path)
    if marker is not None:
        return marker["kind"]
    if has_sdre_meta(path / "runs.parquet"):
        return "study"
    if (path / "index.html").is_file() and has_sdre_meta(path / "summary.parquet"):
        return "report"
    return None


def is_empty(path: Path) -> bool:
    """True when ``path`` holds nothing but (possibly) our lock file and staging directories."""
    return all(p.name in _IGNORED_WHEN_EMPTY or _is_staging(p.name) for p in Path(path).iterdir())


def _is_staging(name: str) -> bool:
    return name.startswith(".staging-") and name.removeprefix(".staging-").isdigit()


def check_target(path: Path, kinds: tuple[str, ...], what: str) -> str | None:
    """Refuse ``path`` as an output directory unless it is missing, empty, or sdre's own of one of ``kinds``.

    Returns the directory's kind (None when it is missing or empty).

    Raises
    ------
    StorageError
        One line naming the directory, when it is not the tool's own.
    """
    path = Path(path)
    if not path.exists():
        return None
    if not path.is_dir():
        raise StorageError(f"{path}: cannot write the {what} here: it is a file, not a directory")
    kind = owner_kind(path)
    if kind is None:
        if is_empty(path):
            return None
        raise StorageError(
            f"{path}: not a directory sdre wrote (no {MARKER}) and not empty; refusing to write the {what} "
            "into it: choose another --out"
        )
    if kind not in kinds:
        raise StorageError(f"{path}: is an sdre {kind} directory, not a {what} directory; choose another --out")
    return kind


# ---------------------------------------------------------------- creating


def make_dirs(path: Path) -> list[Path]:
    """Create ``path`` and its missing parents; returns the directories created, outermost first.

    Raises
    ------
    StorageError
        Naming the directory when it cannot be created.
    """
    path = Path(path)
    missing = []
    p = path
    while not p.exists() and p != p.parent:
        missing.append(p)
        p = p.parent
    missing.reverse()
    created: list[Path] = []
    try:
        for d in missing:
            d.mkdir()
            created.append(d)
    except FileExistsError:
        if not path.is_dir():
            _undo(created)
            raise StorageError(f"{path}: cannot create output directory: a file is in the way") from None
    except NotADirectoryError:
        _undo(created)
        raise StorageError(f"{path}: cannot create output directory: a file is in the way") from None
    except OSError as exc:
        _undo(created)
        raise StorageError(f"{path}: cannot create output directory: {exc.strerror}") from None
    return created


def _undo(created: list[Path]) -> None:
    """Remove directories this process created (the outermost with everything in it), then empty parents."""
    if not created:
        return
    remove(created[-1])
    for d in reversed(created[:-1]):
        with contextlib.suppress(OSError):
            d.rmdir()


# ---------------------------------------------------------------- locking


class DirectoryLock:
    """An ``fcntl.flock`` on ``DIR/.sdre.lock``: exclusive for a writer (its PID inside), shared for a reader.

    Never waits: a held lock is refused at once with a one-line
    :class:`StorageError`. A reader of a directory it cannot write (read-only
    results) proceeds without a lock.
    """

    def __init__(self, path: Path, exclusive: bool, what: str):
        self.path = Path(path)
        self.exclusive = exclusive
        self.what = what
        self.fd: int | None = None

    def __enter__(self) -> DirectoryLock:
        lock = self.path / LOCK
        try:
            self.fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            if self.exclusive:
                raise StorageError(f"{self.path}: cannot write here: {exc.strerror}") from None
            try:  # a read-only study: lock if a lock file is there, else go on without
                self.fd = os.open(lock, os.O_RDONLY)
            except OSError:
                return self
        try:
            fcntl.flock(self.fd, (fcntl.LOCK_EX if self.exclusive else fcntl.LOCK_SH) | fcntl.LOCK_NB)
        except OSError as exc:
            holder = self._holder()
            os.close(self.fd)
            self.fd = None
            if exc.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise StorageError(f"{self.path}: cannot lock {LOCK}: {exc.strerror}") from None
            who = f"sdre process {holder}" if holder else "another sdre process (a report reading it)"
            raise StorageError(f"{self.path}: in use by {who}; wait for it to finish, {self.what}") from None
        if self.exclusive:
            os.ftruncate(self.fd, 0)
            os.pwrite(self.fd, f"{os.getpid()}\n".encode(), 0)
        return self

    def _holder(self) -> str:
        try:
            text = os.pread(self.fd, 32, 0).decode().strip()
        except (OSError, UnicodeDecodeError):
            return ""
        return text if text.isdigit() else ""

    def __exit__(self, *exc) -> None:
        if self.fd is None:
            return
        with contextlib.suppress(OSError):
            if self.exclusive:
                os.ftruncate(self.fd, 0)
        os.close(self.fd)
        self.fd = None


@contextlib.contextmanager
def claimed(path: Path, kinds: tuple[str, ...], what: str) -> Iterator[Path]:
    """Claim ``path`` for writing a ``what``: check it is ours (or new), create it, lock it exclusively.

    On an error or Ctrl-C inside the block, the directories this call created
    are removed again, so an error leaves no empty directories behind.

    Raises
    ------
    StorageError
        When the directory is not the tool's own, cannot be created, or is in use.
    """
    path = Path(path)
    check_target(path, kinds, what)
    created = make_dirs(path)
    try:
        with DirectoryLock(path, exclusive=True, what=f"or choose another --out for the {what}"):
            check_target(path, kinds, what)  # again, now that no other writer can change it
            yield path
    except BaseException:
        _undo(created)
        raise


# ---------------------------------------------------------------- staging and commit


def staging_dir(parent: Path, prefix: str = ".staging") -> Path:
    """A fresh staging directory ``parent/<prefix>-<pid>`` (any old one of this PID is removed)."""
    staging = Path(parent) / f"{prefix}-{os.getpid()}"
    remove(staging)
    try:
        staging.mkdir()
    except OSError as exc:
        raise StorageError(f"{staging}: cannot create staging directory: {exc.strerror}") from None
    return staging


def remove_dead_staging(parent: Path, prefix: str = ".staging") -> list[Path]:
    """Delete ``parent/<prefix>-<pid>`` directories whose process is gone (killed outright); returns them."""
    gone = []
    for p in Path(parent).glob(f"{prefix}-*"):
        pid = p.name.rsplit("-", 1)[1]
        if not pid.isdigit():
            continue
        try:
            os.kill(int(pid), 0)
        except ProcessLookupError:
            remove(p)
            gone.append(p)
        except (PermissionError, OverflowError):  # pragma: no cover - alive, another user's
            pass
    return gone


@contextlib.contextmanager
def signals_held() -> Iterator[None]:
    """Hold SIGINT and SIGTERM back for the block (main thread only), deliver them after."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    held = {signal.SIGINT, signal.SIGTERM}
    old = signal.pthread_sigmask(signal.SIG_BLOCK, held)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def commit_entries(
    target: Path,
    staging: Path,
    entries: Iterable[str],
    last: str | None = None,
    drop: Iterable[str] = (),
    marker: dict[str, Any] | None = None,
) -> None:
    """Move the staged ``entries`` (files or directories) into ``target``, replacing old ones.

    The old ``last`` is removed first, so that the target never looks whole
    while it is half replaced; the marker (``{"kind": ..., **fields}``) is
    written just before the new ``last`` moves in. ``drop`` names old entries
    to delete that have no replacement (they must be the tool's own).
    Replaced directories are first moved into the staging directory, so that
    the caller's removal of ``staging`` deletes them.
    """
    target, staging = Path(target), Path(staging)
    entries = [e for e in entries if e != last]
    with signals_held():
        if last is not None:
            remove(target / last)
        for name in drop:
            remove(target / name)
        for name in entries:
            src, dst = staging / name, target / name
            if dst.is_dir() and not dst.is_symlink():
                os.replace(dst, staging / f".old-{name}")
            os.replace(src, dst)
        if marker is not None:
            write_marker(target, **marker)
        if last is not None:
            os.replace(staging / last, target / last)


@contextlib.contextmanager
def storage_errors(what: Path | str) -> Iterator[None]:
    """An ``OSError`` inside the block (ENOSPC, EROFS, ...) becomes a one-line :class:`StorageError`.

    The message names the file the error names, else ``what``.
    """
    try:
        yield
    except OSError as exc:
        where = getattr(exc, "filename", None) or what
        text = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise StorageError(f"{where}: cannot write: {exc.strerror or text}") from None
