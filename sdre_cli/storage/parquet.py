"""Parquet helpers: zstd, provenance metadata, clear errors on bad files."""

from __future__ import annotations

import datetime as _dt
import json
import os
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from sdre_cli import __version__
from sdre_cli.errors import StorageError
from sdre_cli.storage.atomic import atomic_path, remove, temp_name
from sdre_cli.storage.schema import SCHEMA_VERSION, check_version

META_KEY = b"sdre"
COMPRESSION = "zstd"


def provenance(**fields: Any) -> dict[str, Any]:
    """Provenance record: the given fields plus schema version, package version and creation time (UTC)."""
    return {
        "schema_version": SCHEMA_VERSION,
        "package_version": __version__,
        "created_utc": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        **fields,
    }


def with_meta(table: pa.Table, meta: dict[str, Any]) -> pa.Table:
    """``table`` with ``meta`` stored as JSON in its schema metadata."""
    return table.replace_schema_metadata({**(table.schema.metadata or {}), META_KEY: json.dumps(meta).encode()})


def write_parquet(path: Path, table: pa.Table, meta: dict[str, Any] | None = None, durable: bool = False) -> None:
    """Write ``table`` to ``path`` atomically with zstd compression (``durable``: fsynced, see
    :func:`~sdre_cli.storage.atomic.atomic_path`)."""
    with atomic_path(Path(path), durable=durable) as tmp:
        _write(tmp, table, meta)


def write_parquet_to(tmp: Path, table: pa.Table, meta: dict[str, Any] | None = None) -> None:
    """Write ``table`` into the temporary file ``tmp`` that a claim of the door handed out
    (:func:`~sdre_cli.storage.directory.claimed_file`), which renames it when whole."""
    _write(Path(tmp), table, meta)


def stage_parquet(path: Path, table: pa.Table, meta: dict[str, Any] | None = None) -> Path:
    """Write ``table`` as :func:`write_parquet` does, but under the temporary name of ``path``, and
    return that name: :func:`~sdre_cli.storage.atomic.commit_file` renames it, maybe on another
    thread. Nothing is left behind when the write fails."""
    tmp = temp_name(Path(path))
    try:
        _write(tmp, table, meta)
    except BaseException:
        remove(tmp)
        raise
    return tmp


def _write(path: Path, table: pa.Table, meta: dict[str, Any] | None) -> None:
    if meta is not None:
        table = with_meta(table, meta)
    # Byte-stream split makes float columns compress (zstd alone barely does) and
    # writes about 3x faster; dictionaries only pay off for strings.
    floats = [f.name for f in table.schema if pa.types.is_floating(f.type)]
    strings = [f.name for f in table.schema if pa.types.is_string(f.type) or pa.types.is_large_string(f.type)]
    # A file of our own opened by hand: pyarrow would read a path string such as ``file:/x`` as a URI.
    with pa.OSFile(os.fspath(path), mode="wb") as sink:
        pq.write_table(
            table, sink, compression=COMPRESSION, use_dictionary=strings or False, use_byte_stream_split=floats or False
        )


def read_meta(schema: pa.Schema, path: Path) -> dict[str, Any]:
    """The sdre provenance record of a file's schema."""
    raw = (schema.metadata or {}).get(META_KEY)
    if raw is None:
        raise StorageError(f"{path}: not an sdre file (no sdre metadata)")
    try:
        meta = json.loads(raw)
    except (ValueError, RecursionError):  # not JSON (or not UTF-8), or nested past Python's recursion limit
        raise StorageError(f"{path}: corrupt sdre metadata") from None
    if not isinstance(meta, dict):
        raise StorageError(f"{path}: corrupt sdre metadata")
    check_version(meta, path)
    return meta


def read_file_meta(path: Path) -> dict[str, Any]:
    """The provenance record of the Parquet file ``path``, read from its footer (none of its data).

    Raises
    ------
    StorageError
        When the file is missing, does not parse, or lacks sdre metadata.
    """
    path = Path(path)
    if not path.is_file():
        raise StorageError(f"{path}: file not found")
    try:
        with pa.OSFile(os.fspath(path)) as source:
            schema = pq.read_schema(source)
    except (pa.ArrowException, OSError) as exc:
        raise StorageError(f"{path}: not a readable Parquet file ({str(exc).splitlines()[0]})") from None
    return read_meta(schema, path)


def read_parquet(path: Path, columns: list[str] | None = None) -> tuple[pa.Table, dict[str, Any]]:
    """Read a Parquet file and its provenance record.

    Raises
    ------
    StorageError
        When the file is missing, does not parse, or lacks sdre metadata.
    """
    table = read_table_file(path, columns)
    return table, read_meta(table.schema, path)


def read_table_file(path: Path, columns: list[str] | None = None) -> pa.Table:
    """Read one Parquet file of sdre's (``columns``: those only), without its provenance.

    Raises
    ------
    StorageError
        When the file is missing, does not parse, or lacks one of ``columns``.
    """
    path = Path(path)
    if not path.is_file():
        raise StorageError(f"{path}: file not found")
    try:
        # One file, read as one (pq.read_table would go through pyarrow.dataset, whose import brings
        # in pandas: 0.3 s before a study's first run, for its stored gain tables). A file of our own
        # opened by hand, as it is written. No pre-buffering (it suits remote stores): on a local file
        # it only holds the compressed column chunks beside the decoded table, 90 MB more at the peak
        # of a 10^6-run runs.parquet.
        with pa.OSFile(os.fspath(path)) as source:
            file = pq.ParquetFile(source, pre_buffer=False)
            missing = [c for c in columns or () if c not in file.schema_arrow.names]
            table = None if missing else file.read(columns=columns)
    except (pa.ArrowException, OSError) as exc:
        raise StorageError(f"{path}: not a readable Parquet file ({str(exc).splitlines()[0]})") from None
    if missing:  # ParquetFile.read would leave it out silently
        raise StorageError(f"{path}: wrong schema: missing column {missing[0]!r}")
    return table


def require_columns(table: pa.Table, columns: list[str] | tuple[str, ...], path: Path) -> None:
    """Raise :class:`StorageError` naming the first missing column."""
    missing = [c for c in columns if c not in table.column_names]
    if missing:
        raise StorageError(f"{path}: wrong schema: missing column {missing[0]!r}")
