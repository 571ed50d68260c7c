"""The one door for every write: what sdre may create, replace or delete, and how it commits.

Every path that a command creates, replaces or deletes goes through this
module, which alone decides. The rules:

- **A target is new, or sdre's own for the same purpose**, proven by its marker
  file :data:`MARKER` (``.sdre.json``): a study for a study, a report for a
  report, a golden set for ``sdre regress --update``; for a single file
  (``sdre rerun --out``) its Parquet provenance of the same kind. A directory
  that is empty (but for sdre's lock or staging) counts as new.
- **Every marker lists the entries its command wrote** (``entries``: file
  paths relative to the directory). Replacing a result deletes exactly those
  files and never one it did not write, inside ``tables/`` and
  ``trajectories/`` too: a user's file left there stays (and readers ignore it).
- **Older results** (schema 1-4, a marker without a list, or only a
  ``runs.parquet`` with the ``sdre`` key) count as sdre's own for the known
  entry names only (:func:`owned_entries`).
- **Never inside another result's data**: no target below a study's
  ``runs.parquet``, ``tables/``, ``trajectories/``, staging, marker or lock
  (:func:`check_not_inside_data`).
- **No link is followed** for the file or directory sdre creates or replaces,
  nor for the lock or a marker; a link higher up the path stays allowed.
  Paths are plain local paths: a URI (``file:/x``, ``s3://b``) is refused.

A new result is built in a staging directory inside the target and moved in
by :func:`commit_entries`. Its journal (:data:`JOURNAL`) is written, fsynced,
before the first rename, so a kill at any moment of a commit is finished by the
next writer that claims the directory (:func:`claimed`): the renames are
replayed forward, never half kept. An error (not a kill) rolls the commit back:
the old result stays as it was. SIGINT and SIGTERM wait for the few renames.
One writer at a time: :class:`~sdre_cli.storage.lock.DirectoryLock`.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sdre_cli.errors import StorageError
from sdre_cli.storage.atomic import atomic_path, discard, fsync_path, remove, temp_name
from sdre_cli.storage.lock import LOCK, DirectoryLock, pid_alive, signals_held
from sdre_cli.storage.ownership import (
    JOURNAL,
    KINDS,
    MARKER,
    STAGING_NAME,
    STUDY_STAGING,
    is_empty,
    owned_entries,
    owner_kind,
    read_json_nofollow,
    read_marker,
    safe_relative,
    sdre_meta,
)
from sdre_cli.storage.parquet import provenance

__all__ = [
    "MARKER",
    "LOCK",
    "JOURNAL",
    "STUDY_STAGING",
    "DirectoryLock",
    "signals_held",
    "claimed",
    "claimed_file",
    "commit_entries",
    "check_target",
    "check_creatable",
    "owner_kind",
    "owned_entries",
    "read_marker",
    "write_marker",
]

DATA_ENTRIES = ("runs.parquet", "worstcase.parquet", "tables", "trajectories", STUDY_STAGING, MARKER, LOCK, JOURNAL)
"""What of a study (or golden) directory is its data: no other result may be written inside it."""

CUT_COMMIT = (
    "a commit into it was cut short by a kill; the next `sdre montecarlo CONFIG --resume` "
    "(or `sdre build-table CONFIG`) on it finishes it"
)
"""What a reader says of a directory whose commit a kill cut short (its journal is there)."""

_TEMP = re.compile(r"^\..+\.tmp-(\d+)$")
_URI = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*:")


# ---------------------------------------------------------------- paths


def check_local(path: Path, what: str) -> None:
    """Refuse a path that is not a plain local one (a URI such as ``file:/x`` or ``s3://b/x``).

    Raises
    ------
    StorageError
        Naming the path.
    """
    text = os.fspath(path)
    if not text:
        raise StorageError(f"{what}: empty path")
    if _URI.match(text) and not Path(text.split(":", 1)[0]).exists():
        raise StorageError(f"{text}: looks like a URI; sdre writes only plain local paths (give /path or ./path)")
    try:
        Path.cwd()
    except OSError:
        if not os.path.isabs(text):
            raise StorageError(f"{text}: the working directory no longer exists; give an absolute path") from None


def check_not_inside_data(path: Path, what: str) -> None:
    """Refuse ``path`` when it lies inside the data of an sdre result (a study's ``tables/``,
    ``trajectories/``, ``runs.parquet``, staging, marker or lock; a report's files)."""
    path = Path(os.path.abspath(path))
    for parent in path.parents:
        kind = owner_kind(parent)
        if kind is None:
            continue
        first = path.relative_to(parent).parts[0]
        data = first in DATA_ENTRIES or bool(STAGING_NAME.match(first)) or first.startswith(".staging")
        if kind == "report":
            data = data or first in {e.split("/", 1)[0] for e in owned_entries(parent)}
        if data:
            raise StorageError(
                f"{path}: is inside the data of the sdre {kind} {parent} ({first}); sdre never writes into "
                f"another result: choose another {what}"
            )


# ---------------------------------------------------------------- markers


def write_marker(path: Path, kind: str, entries: Iterable[str] = (), **fields: Any) -> None:
    """Write ``path/.sdre.json``: the kind of directory, provenance, the ``entries`` it wrote and ``fields``."""
    if kind not in KINDS:
        raise ValueError(f"unknown directory kind {kind!r}")
    record = provenance(kind=kind, entries=sorted(set(entries)), **fields)
    with atomic_path(Path(path) / MARKER) as tmp:
        tmp.write_text(json.dumps(record, indent=1, sort_keys=True) + "\n")


def check_target(path: Path, kinds: tuple[str, ...], what: str) -> str | None:
    """Refuse ``path`` as an output directory unless it is missing, empty, or sdre's own of one of ``kinds``.

    Returns the directory's kind (None when it is missing or empty).

    Raises
    ------
    StorageError
        One line naming the directory, when it is not a place sdre may write the ``what``.
    """
    path = Path(path)
    check_local(path, "--out")
    if path.is_symlink():
        raise StorageError(f"{path}: is a symbolic link; sdre writes no {what} through a link: give the real path")
    check_not_inside_data(path, "--out")
    if not path.exists():
        return None
    if not path.is_dir():
        raise StorageError(f"{path}: cannot write the {what} here: it is a file, not a directory")
    kind = owner_kind(path)
    if kind is None:
        if is_empty(path):
            return None
        if (path / LOCK).is_file() and not (path / LOCK).is_symlink():
            # A writer that has taken its lock but not yet written its marker: say who holds it,
            # not that the directory is foreign (the shared probe raises when the lock is held).
            with DirectoryLock(path, exclusive=False, what=f"or choose another --out for the {what}"):
                pass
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
    while not p.exists() and not p.is_symlink() and p != p.parent:
        missing.append(p)
        p = p.parent
    missing.reverse()
    created: list[Path] = []
    try:
        for d in missing:
            d.mkdir()
            created.append(d)
    except (FileExistsError, NotADirectoryError):
        _undo(created, our_lock=False)
        if not path.is_dir():
            raise StorageError(f"{path}: cannot create output directory: a file is in the way") from None
    except OSError as exc:
        _undo(created, our_lock=False)
        raise StorageError(f"{path}: cannot create output directory: {exc.strerror}") from None
    return created


def check_creatable(path: Path) -> None:
    """Refuse, in one line, a new directory that cannot be created (a read-only or immutable
    parent, a file in the way), before a command prints any progress. Permission bits do not tell
    for root, so a hidden probe directory is made in the nearest existing parent and removed
    again: ``path`` itself never appears (another process may be watching for it)."""
    path = Path(path)
    if path.exists() or path.is_symlink():
        return
    parent = path.parent
    while not parent.exists() and not parent.is_symlink() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise StorageError(f"{path}: cannot create output directory: a file is in the way")
    probe = parent / f".sdre-probe-{os.getpid()}"
    try:
        probe.mkdir()
    except OSError as exc:
        raise StorageError(f"{path}: cannot create output directory: {exc.strerror}") from None
    probe.rmdir()


def _undo(created: list[Path], our_lock: bool = True) -> None:
    """Remove the directories this process created, innermost first (with our lock file in them,
    when ``our_lock``: only while we hold it). Only ever ``rmdir``: a directory that holds anything
    else (another process's work, its lock) stays."""
    for d in reversed(created):
        if our_lock:
            with contextlib.suppress(OSError):
                (d / LOCK).unlink()
        with contextlib.suppress(OSError):
            d.rmdir()


def remove_if_empty(path: Path) -> None:
    """``rmdir`` a directory of ours once nothing but our lock file is left in it."""
    if Path(path).is_dir() and not Path(path).is_symlink() and is_empty(path):
        _undo([Path(path)])


def remove_dead_temporaries(path: Path) -> list[Path]:
    """Delete the temporary files (``.<name>.tmp-<pid>``) that a killed writer left directly in ``path``."""
    gone = []
    for p in Path(path).glob(".*.tmp-*"):
        m = _TEMP.match(p.name)
        if m and not pid_alive(int(m.group(1))) and (p.is_file() or p.is_symlink()):
            remove(p)
            gone.append(p)
    return gone


@dataclass
class Claim:
    """A directory claimed for writing (:func:`claimed`).

    Attributes
    ----------
    path : Path
    recovered : bool
        Whether a commit that a kill had cut short was finished on claiming.
    """

    path: Path
    recovered: bool = False


@contextlib.contextmanager
def claimed(path: Path, kinds: tuple[str, ...], what: str, recover: bool = True) -> Iterator[Claim]:
    """Claim ``path`` for writing a ``what``: check it is ours (or new), create it, lock it exclusively.

    With ``recover``, a commit that a kill cut short is finished first (its journal replayed)
    and the temporary files of dead writers are removed. On an error or Ctrl-C inside the block,
    the directories this call created are removed again, so an error leaves no empty
    directories behind.

    Raises
    ------
    StorageError
        When the directory is not the tool's own, cannot be created, or is in use.
    """
    path = Path(path)
    check_target(path, kinds, what)
    created = make_dirs(path)
    lock = DirectoryLock(path, exclusive=True, what=f"or choose another --out for the {what}")
    try:
        lock.__enter__()
    except BaseException:
        _undo(created, our_lock=False)  # rmdir only: the holder's lock file keeps the directory
        raise
    failed: tuple = (None, None, None)
    try:
        check_target(path, kinds, what)  # again, now that no other writer can change it
        claim = Claim(path)
        if recover:
            claim.recovered = finish_cut_commit(path)
            remove_dead_temporaries(path)
            remove_dead_staging(path)
        yield claim
    except BaseException as exc:
        failed = (type(exc), exc, exc.__traceback__)
        _undo(created)  # still holding the lock, so no other writer is inside
        raise
    finally:
        lock.__exit__(*failed)


@contextlib.contextmanager
def claimed_file(path: Path, kind: str, what: str) -> Iterator[Path]:
    """Claim the single file ``path`` for writing (``sdre rerun --out``); yields a temporary path
    that is renamed to ``path`` when the block succeeds.

    ``path`` must be new, or a regular file (not a link) whose sdre provenance has this ``kind``,
    and must not lie inside the data of an sdre result. Missing parent directories are created
    (and removed again on failure).

    Raises
    ------
    StorageError
        One line naming the file, when sdre may not write it.
    """
    path = Path(path)
    check_local(path, what)
    check_not_inside_data(path, what)
    if path.is_symlink():
        raise StorageError(f"{path}: is a symbolic link; sdre replaces no file through a link: choose another {what}")
    if path.exists():
        if path.is_dir():
            raise StorageError(f"{path}: is a directory; {what} names the Parquet file to write")
        if not path.is_file():
            raise StorageError(f"{path}: is not a regular file (a device, FIFO or socket); choose another {what}")
        meta = sdre_meta(path)
        if meta is None or meta.get("kind") != kind:
            raise StorageError(
                f"{path}: not a file sdre wrote for {what} ({kind}); refusing to replace it: choose another {what}"
            )
    created = make_dirs(path.parent)
    try:
        with atomic_path(path) as tmp:
            yield tmp
    except BaseException:
        _undo(created, our_lock=False)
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


def remove_dead_staging(parent: Path, prefix: str | None = None) -> list[Path]:
    """Delete the staging directories (``<prefix>-<pid>``; any sdre staging name when None) of
    processes that are gone (killed outright) directly in ``parent``; returns them. A staging
    directory that a pending commit journal names is kept: the commit is finished, not dropped."""
    pending = _read_journal(Path(parent))
    keep = pending.get("staging") if isinstance(pending, dict) else None
    gone = []
    pattern = f"{prefix}-*" if prefix is not None else ".*staging-*"
    for p in Path(parent).glob(pattern):
        if p.name == keep or not STAGING_NAME.match(p.name) or p.is_symlink() or not p.is_dir():
            continue
        if not pid_alive(int(p.name.rsplit("-", 1)[1])):
            remove(p)
            gone.append(p)
    return gone


def _read_journal(target: Path) -> Any:
    if not (target / JOURNAL).exists() and not (target / JOURNAL).is_symlink():
        return None
    return read_json_nofollow(target / JOURNAL) or {"corrupt": True}


def commit_pending(target: Path) -> bool:
    """Whether a commit into ``target`` was cut short by a kill (its journal is there)."""
    return _read_journal(Path(target)) is not None


def _journal_plan(target: Path, journal: Any) -> tuple[Path, list[str], str | None, list[str], dict | None]:
    ok = isinstance(journal, dict) and isinstance(journal.get("staging"), str)
    ok = ok and bool(STAGING_NAME.match(journal["staging"]) or journal["staging"] == STUDY_STAGING)
    entries, replace = (journal.get("entries"), journal.get("replace")) if ok else (None, None)
    last, marker = (journal.get("last"), journal.get("marker")) if ok else (None, None)
    ok = ok and isinstance(entries, list) and isinstance(replace, list) and all(map(safe_relative, entries + replace))
    ok = ok and (last is None or (safe_relative(last) and last in entries))
    ok = ok and (marker is None or (isinstance(marker, dict) and marker.get("kind") in KINDS))
    if not ok:
        raise StorageError(
            f"{target / JOURNAL}: the journal of a commit a kill cut short is unreadable; "
            "remove it by hand, then rerun with --overwrite"
        )
    return target / journal["staging"], entries, last, replace, marker


def finish_cut_commit(target: Path) -> bool:
    """Replay the commit a kill cut short in ``target`` (its journal), forward; True if there was one.

    Idempotent: a staged entry still in the staging directory has not moved yet (whatever is
    under its final name is old, and goes); one no longer there has.
    """
    target = Path(target)
    journal = _read_journal(target)
    if journal is None:
        return False
    staging, entries, last, replace, marker = _journal_plan(target, journal)
    with signals_held():
        new = set(entries)
        for rel in replace:
            if rel not in new or (staging / rel).exists():
                _unlink(target / rel)
        _move_in(target, staging, entries, last, marker)
        _prune_dirs(target, replace)
        remove(staging)
        _unlink(target / JOURNAL)
    return True


def _move_in(
    target: Path, staging: Path, entries: list[str], last: str | None, marker: dict | None, placed: list | None = None
) -> None:
    """The forward half of a commit, shared by :func:`commit_entries` and its replay after a kill
    (:func:`finish_cut_commit`): the staged ``entries`` in order (``last`` is the last of them), the
    marker written just before ``last`` (after all of them, without one). An entry no longer in
    ``staging`` has moved already; ``placed`` collects those moved here, for a rollback."""
    for rel in entries:
        if rel == last and marker is not None:
            write_marker(target, **marker)
        src = staging / rel
        if src.exists():
            (target / rel).parent.mkdir(parents=True, exist_ok=True)
            os.replace(src, target / rel)
            if placed is not None:
                placed.append(rel)
    if last is None and marker is not None:
        write_marker(target, **marker)


def _unlink(path: Path) -> None:
    with contextlib.suppress(FileNotFoundError, NotADirectoryError):
        if path.is_dir() and not path.is_symlink():
            return  # entries are files: a directory in the way is not ours to delete
        path.unlink()


def _prune_dirs(target: Path, removed: Iterable[str]) -> None:
    """``rmdir`` the now empty directories that held removed entries (innermost first)."""
    dirs = {p for rel in removed for p in Path(rel).parents if p != Path(".")}
    for d in sorted(dirs, key=lambda p: len(p.parts), reverse=True):
        with contextlib.suppress(OSError):
            (target / d).rmdir()


def commit_entries(
    target: Path,
    staging: Path,
    entries: Iterable[str],
    last: str | None = None,
    replace: Iterable[str] = (),
    marker: dict[str, Any] | None = None,
    keep: Iterable[str] = (),
    make: Iterable[str] = (),
) -> None:
    """Move the staged files ``entries`` (paths relative to ``staging``) into ``target``.

    ``replace`` lists the old files (relative to ``target``, the tool's own: see
    :func:`owned_entries`) that go; the old ``last`` goes first and the new ``last``
    (``runs.parquet``, ``index.html``) moves in last, so the target never looks whole
    while it is half replaced. The marker (``{"kind": ..., **fields}``) is written
    just before, listing the new entries and those of ``keep`` (old entries that stay).
    ``make`` names directories to create (``trajectories/`` of a study that keeps none).
    The journal makes a kill recoverable (:func:`finish_cut_commit`); an error moves
    the old files back, so a failed commit leaves the old result as it was. The
    staging directory is removed at the end.
    """
    target, staging = Path(target), Path(staging)
    entries = [e for e in entries if e != last] + ([last] if last is not None else [])
    replace = list(dict.fromkeys(([last] if last is not None else []) + list(replace)))
    for rel in entries:
        if not (staging / rel).is_file():
            raise StorageError(f"{staging / rel}: staged entry missing; nothing was replaced")
    if marker is not None:
        marker = {**marker, "entries": sorted(set(entries) | set(keep))}
    plan = {"staging": staging.name, "entries": entries, "last": last, "replace": replace, "marker": marker}
    backups: list[tuple[Path, Path]] = []
    placed: list[str] = []
    made: list[Path] = []
    with signals_held():
        with atomic_path(target / JOURNAL, durable=True) as tmp:
            tmp.write_text(json.dumps(plan, sort_keys=True) + "\n")
        try:
            for i, rel in enumerate(replace + ([MARKER] if marker is not None else [])):
                old = target / rel
                if old.is_file() or old.is_symlink():  # entries are files: a directory in the way is not ours
                    backup = staging / f".old-{i}"
                    os.replace(old, backup)
                    backups.append((old, backup))
            for rel in [*make, *{str(Path(e).parent) for e in entries if Path(e).parent != Path(".")}]:
                made += make_dirs(target / rel)
            _move_in(target, staging, entries, last, marker, placed)
        except BaseException:
            for rel in reversed(placed):
                with contextlib.suppress(OSError):
                    os.replace(target / rel, staging / rel)
            if marker is not None and not any(old == target / MARKER for old, _ in backups):
                _unlink(target / MARKER)
            for old, backup in reversed(backups):
                with contextlib.suppress(OSError):
                    os.replace(backup, old)
            _undo(made, our_lock=False)
            _unlink(target / JOURNAL)
            raise
        new = set(entries)
        _prune_dirs(target, [r for r in replace if r not in new])
        discard(staging)  # the old files: maybe deleted after the command has ended (atomic.discard)
        _unlink(target / JOURNAL)
        with contextlib.suppress(OSError):
            fsync_path(target)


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


__all__ += ["temp_name", "remove_if_empty", "remove_dead_staging", "staging_dir", "storage_errors", "Claim"]
