"""Who wrote a directory, and which of its files: the read-only half of the door.

:mod:`sdre_cli.storage.directory` decides every write from these answers; nothing here
creates, replaces or deletes anything. Markers and journals are read with
``O_NOFOLLOW``: a link in their place proves nothing.
"""

from __future__ import annotations

import json
import os
import re
import stat
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from sdre_cli.storage.lock import LOCK
from sdre_cli.storage.parquet import META_KEY

MARKER = ".sdre.json"
JOURNAL = ".sdre-commit.json"
"""The journal of a commit under way (:func:`sdre_cli.storage.directory.commit_entries`)."""
STUDY_STAGING = ".study-staging"
"""The staging directory of a study being written (:mod:`sdre_cli.storage.staging`)."""
KINDS = ("study", "report", "golden", "worstcase")
"""Kinds of directory the tool writes (``worstcase``: the worst cases of ``sdre worstcase``)."""

STAGING_NAME = re.compile(r"^\.(?:[A-Za-z0-9_.-]+[.-])?staging-\d+$")
"""Staging directories of a process (``.staging-<pid>``, ``.tables-staging-<pid>``, ``.report.staging-<pid>``)."""
_PART = re.compile(r"^part-\d+\.parquet$")


def read_json_nofollow(file: Path) -> Any:
    try:
        fd = os.open(file, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK)
    except OSError:
        return None
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            return None
        with os.fdopen(fd, "rb", closefd=False) as fh:
            data = fh.read(16 * 1024 * 1024)
        return json.loads(data.decode("utf-8"))
    except (OSError, ValueError, UnicodeDecodeError, RecursionError):  # RecursionError: nested past json's limit
        return None
    finally:
        os.close(fd)


def read_marker(path: Path) -> dict[str, Any] | None:
    """The marker of ``path``, or None when it has none, an unreadable one, or a link in its place."""
    data = read_json_nofollow(Path(path) / MARKER)
    return data if isinstance(data, dict) and data.get("kind") in KINDS else None


def sdre_meta(file: Path) -> dict[str, Any] | None:
    """The sdre provenance of a regular Parquet file (not a link), or None."""
    file = Path(file)
    if file.is_symlink() or not file.is_file():
        return None
    try:
        with pa.OSFile(os.fspath(file)) as source:
            raw = (pq.read_schema(source).metadata or {}).get(META_KEY)
        meta = json.loads(raw) if raw is not None else None
    except (pa.ArrowException, OSError, ValueError, UnicodeDecodeError, RecursionError):
        return None
    return meta if isinstance(meta, dict) else None


def has_sdre_meta(file: Path) -> bool:
    """True when ``file`` is a Parquet file whose schema carries the sdre provenance key."""
    return sdre_meta(file) is not None


def _valid_study_staging(path: Path) -> bool:
    info = read_json_nofollow(path / STUDY_STAGING / "study.json")
    return isinstance(info, dict) and isinstance(info.get("config_hash"), str)


def owner_kind(path: Path) -> str | None:
    """The kind of sdre directory ``path`` is, or None when sdre did not write it.

    Results written before markers existed are recognised by their files'
    provenance: ``runs.parquet`` makes a study, ``index.html`` beside
    ``summary.parquet`` a report; a killed study's staging directory (with its
    ``study.json``) a study.
    """
    path = Path(path)
    if path.is_symlink() or not path.is_dir():
        return None
    marker = read_marker(path)
    if marker is not None:
        return marker["kind"]
    journal = read_json_nofollow(path / JOURNAL)  # a commit cut short may have moved the marker aside
    if isinstance(journal, dict) and isinstance(journal.get("marker"), dict):
        if journal["marker"].get("kind") in KINDS:
            return journal["marker"]["kind"]
    if has_sdre_meta(path / "runs.parquet"):
        return "study"
    if _valid_study_staging(path):
        return "study"
    if (path / "index.html").is_file() and has_sdre_meta(path / "summary.parquet"):
        return "report"
    return None


REPORT_FILES = ("index.html", "summary.md", "summary.csv", "summary.parquet", "table1.csv", "fig_*.png", "fig_*.svg")
"""What a report written before markers existed holds of the tool's own (file patterns)."""


def safe_relative(entry: object) -> bool:
    if not isinstance(entry, str) or not entry or entry.startswith("/") or "\\" in entry or "\0" in entry:
        return False
    parts = entry.split("/")
    return all(p not in ("", ".", "..") for p in parts) and parts[0] not in (MARKER, LOCK, JOURNAL)


def owned_entries(path: Path) -> list[str]:
    """The files (paths relative to ``path``) that sdre wrote in its directory ``path``.

    Those its marker lists; for a result written before markers listed them, the
    known entry names only: for a study ``runs.parquet``, the gain tables
    ``tables/*.parquet`` and the part files at the partition depth; for a report
    the files of :data:`REPORT_FILES`. Never the marker, the lock or a link.
    """
    path = Path(path)
    kind = owner_kind(path)
    if kind is None:
        return []
    marker = read_marker(path)
    listed = None
    if marker is not None:
        listed = marker.get("entries", marker.get("files") if kind == "report" else None)
    if isinstance(listed, list):
        return sorted({e for e in listed if safe_relative(e)})
    if kind == "report":
        found = {p.name for pattern in REPORT_FILES for p in path.glob(pattern)}
    else:
        tables = path.glob("tables/*.parquet")
        found = {"runs.parquet"} | {
            f"tables/{p.name}" for p in tables if (sdre_meta(p) or {}).get("kind") == "gain_table"
        }
        for depth in ("case=*/controller=*/level=*", "case=*/level=*"):
            found |= {
                p.relative_to(path).as_posix() for p in path.glob(f"trajectories/{depth}/*") if _PART.match(p.name)
            }
    return sorted(e for e in found if (path / e).is_file() and not (path / e).is_symlink())


def is_empty(path: Path) -> bool:
    """True when ``path`` holds nothing but (possibly) our lock file, staging directories and an
    empty ``.study-staging/`` (a study that has just taken its lock)."""
    for p in Path(path).iterdir():
        if p.name == LOCK or STAGING_NAME.match(p.name):
            continue
        if p.name == STUDY_STAGING and p.is_dir() and not p.is_symlink() and not any(p.iterdir()):
            continue
        return False
    return True
