"""Gain tables as Parquet: ``DIR/tables/<case>--<controller>.parquet``.

(Studies written before controllers could be crossed with cases, schema version
3 and older, have ``DIR/tables/<case>.parquet``, the ``sdre-table`` controller's;
readers still find it there.)

One row per breakpoint: the six coordinates ``sigma_1 sigma_2 sigma_3 omega_1
omega_2 omega_3`` (omega in rad/s), the 18 gains ``k_11 ... k_36`` (row i,
column j of ``K``), ``p_min_eig``, ``care_residual`` and ``closed_loop_max_real``
(1/s). The metadata records the weights, inertia, grid, the table key (hash of
what the table depends on), a content hash and the package version.
"""

from __future__ import annotations

import hashlib
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa

from sdre_cli.core.gain_table import AXES, GAIN_COLUMNS, GainTable
from sdre_cli.errors import StorageError
from sdre_cli.storage.parquet import provenance, read_parquet, require_columns, write_parquet
from sdre_cli.storage.schema import DEFAULT_CONTROLLER, TABLE_COLUMNS, UNIT_KEY, with_units
from sdre_cli.study.config import Case, ControllerSpec, StudyConfig


def content_hash(table: GainTable) -> str:
    """16 hex digits of the SHA-256 of the breakpoints and gains (float64 bytes)."""
    h = hashlib.sha256()
    for b in table.breakpoints:
        h.update(np.ascontiguousarray(b, dtype="<f8").tobytes())
    h.update(np.ascontiguousarray(table.gains, dtype="<f8").tobytes())
    return h.hexdigest()[:16]


def table_path(out_dir: Path, case_name: str, controller: str = DEFAULT_CONTROLLER) -> Path:
    """Where the table of (case, controller) lives under a study directory."""
    return Path(out_dir) / "tables" / f"{case_name}--{controller}.parquet"


def find_table(out_dir: Path, case_name: str, controller: str = DEFAULT_CONTROLLER) -> Path:
    """The stored table of (case, controller): :func:`table_path`, or for a study of schema
    version 3 or older, ``tables/<case>.parquet`` (its only table controller was ``sdre-table``)."""
    path = table_path(out_dir, case_name, controller)
    legacy = Path(out_dir) / "tables" / f"{case_name}.parquet"
    if not path.is_file() and controller == DEFAULT_CONTROLLER and legacy.is_file():
        return legacy
    return path


def write_table(path: Path, table: GainTable, cfg: StudyConfig, case: Case, spec: ControllerSpec | None = None) -> str:
    """Write a case's gain table atomically; returns its content hash."""
    pts = table.points()
    cols = {a: pts[:, i] for i, a in enumerate(AXES)}
    flat = table.gains.reshape(len(pts), 18)
    cols.update({g: flat[:, i] for i, g in enumerate(GAIN_COLUMNS)})
    cols.update(
        p_min_eig=table.p_min_eig, care_residual=table.care_residual, closed_loop_max_real=table.closed_loop_max_real
    )
    digest = content_hash(table)
    meta = provenance(
        kind="gain_table",
        case=case.name,
        controller=spec.name if spec is not None else DEFAULT_CONTROLLER,
        weights={"q1": case.q1, "q2": case.q2, "r": case.r},
        inertia_kg_m2=cfg.inertia.tolist(),
        breakpoints={a: b.tolist() for a, b in zip(AXES, table.breakpoints)},
        table_key=cfg.table_key(case, spec),
        content_hash=digest,
        config_hash=cfg.config_hash,
    )
    write_parquet(path, with_units(pa.table(cols), TABLE_COLUMNS), meta)
    return digest


def read_table(path: Path) -> tuple[GainTable, dict]:
    """Read a gain table and its metadata, checking its content hash.

    Raises
    ------
    StorageError
        When the file is missing, corrupt, of the wrong schema, or its content
        does not match its recorded hash.
    """
    arrow, meta = read_parquet(path)
    require_columns(arrow, list(TABLE_COLUMNS), path)
    if meta.get("kind") != "gain_table":
        raise StorageError(f"{path}: not a gain table")
    try:
        breakpoints = tuple(np.array(meta["breakpoints"][a], dtype=float) for a in AXES)
    except (KeyError, TypeError):
        raise StorageError(f"{path}: gain-table metadata lacks the breakpoints") from None
    except ValueError:  # not numbers, or rows of different lengths
        raise StorageError(f"{path}: gain-table metadata: breakpoints must be lists of numbers") from None
    if any(b.ndim != 1 for b in breakpoints):
        raise StorageError(f"{path}: gain-table metadata: breakpoints must be lists of numbers")
    n = int(np.prod([len(b) for b in breakpoints]))
    if arrow.num_rows != n:
        raise StorageError(f"{path}: has {arrow.num_rows} rows, its grid has {n} points")
    col = {c: _numbers(arrow.column(c)) for c in TABLE_COLUMNS}
    table = GainTable(
        breakpoints=breakpoints,
        gains=np.stack([col[g] for g in GAIN_COLUMNS], axis=1).reshape(n, 3, 6),
        p_min_eig=col["p_min_eig"],
        care_residual=col["care_residual"],
        closed_loop_max_real=col["closed_loop_max_real"],
    )
    if content_hash(table) != meta.get("content_hash"):
        raise StorageError(f"{path}: content does not match its recorded hash (modified or corrupt)")
    return table, meta


def _numbers(col: pa.ChunkedArray) -> np.ndarray:
    """A column as a numpy array: a float64 column of one chunk without nulls (every table column
    sdre writes) viewed as it is, else ``to_numpy``. The same values as ``to_numpy`` (which views it
    too), without its first call's import of pandas (0.3 s, before a study's first run could start;
    the runs import it later, on their threads)."""
    if col.num_chunks == 1 and col.null_count == 0 and col.type == pa.float64():
        a = col.chunk(0)
        return np.frombuffer(a.buffers()[1], dtype=np.float64, count=len(a), offset=a.offset * 8)
    return col.to_numpy()


def copy_table(src: Path, dst: Path) -> None:
    """Copy the table file ``src`` (read by :func:`read_table`) to ``dst``, keeping its
    provenance. A file written before the files carried units (schema version 4 and older) gets
    them; its data, and so its content hash, stay as they are."""
    arrow, meta = read_parquet(src)
    if all(UNIT_KEY in (f.metadata or {}) for f in arrow.schema if TABLE_COLUMNS.get(f.name)):
        shutil.copyfile(src, dst)
    else:
        write_parquet(dst, with_units(arrow, TABLE_COLUMNS), meta)


def load_matching_table(
    out_dir: Path, cfg: StudyConfig, case: Case, spec: ControllerSpec | None = None
) -> GainTable | None:
    """The stored table of (``case``, ``spec``) if it exists and was built from the same inputs, else None."""
    path = find_table(out_dir, case.name, spec.name if spec is not None else DEFAULT_CONTROLLER)
    if not path.is_file():
        return None
    try:
        table, meta = read_table(path)
    except StorageError:
        return None
    return table if meta.get("table_key") == cfg.table_key(case, spec) else None
