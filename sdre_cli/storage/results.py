"""Monte Carlo results on disk.

Layout under the study directory ``DIR``:

- ``runs.parquet``: one row per scenario x run (:data:`~sdre_cli.study.montecarlo.RUN_COLUMNS`);
- ``trajectories/case=<case>/level=<level>/part-<batch>.parquet``: a hive-partitioned
  dataset of :data:`TRAJECTORY_COLUMNS` (``case`` and ``level`` come from the path);
- ``tables/<case>.parquet``: the gain tables used.

A study is written into a staging directory ``DIR/.staging-<pid>`` and moved
into place only when complete, ``tables/`` and ``trajectories/`` first and
``runs.parquet`` last: ``runs.parquet`` present means the study is whole. A
crash or Ctrl-C leaves no partial result under the final names. See
:mod:`sdre_cli.storage.directory` for the marker, the lock and the commit.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pandas as pd
import pyarrow as pa
import pyarrow.dataset as ds

from sdre_cli.core.gain_table import GainTable
from sdre_cli.errors import StorageError
from sdre_cli.storage.atomic import remove
from sdre_cli.storage.directory import (
    claimed,
    commit_entries,
    owner_kind,
    read_marker,
    remove_dead_staging,
    staging_dir,
    storage_errors,
)
from sdre_cli.storage.parquet import provenance, read_meta, read_parquet, require_columns, write_parquet
from sdre_cli.storage.tables import content_hash, obtain_tables
from sdre_cli.storage.trajectories import TRAJECTORY_COLUMNS, ParquetTrajectorySink
from sdre_cli.study.config import StudyConfig, with_runs
from sdre_cli.study.executors import Executor, make_executor
from sdre_cli.study.montecarlo import RUN_COLUMNS, count_runs, execute, warm_up
from sdre_cli.study.simulate import GainTableController

RUNS_FILE = "runs.parquet"
TRAJ_DIR = "trajectories"


def study_provenance(cfg: StudyConfig, table_hashes: dict[str, str], kind: str) -> dict:
    """Provenance of a study's files: config hash, tables' hashes, seed, version, time."""
    return provenance(
        kind=kind,
        study=cfg.name,
        config_hash=cfg.config_hash,
        table_hashes=table_hashes,
        seed=cfg.montecarlo.seed if cfg.montecarlo else None,
        config=cfg.normalized,
    )


INCOMPLETE = "holds an incomplete study result (trajectories/ without runs.parquet: a commit was cut short)"
"""How every command describes a study directory whose commit did not finish."""


def result_state(out_dir: Path) -> str | None:
    """``"whole"`` when ``out_dir`` holds a study result, ``"incomplete"`` when only part of one, else None."""
    out_dir = Path(out_dir)
    if (out_dir / RUNS_FILE).exists():
        return "whole"
    if (out_dir / TRAJ_DIR).exists():
        return "incomplete"
    return None


def run_study(
    cfg: StudyConfig,
    out_dir: Path,
    jobs: int = 1,
    runs: int | None = None,
    overwrite: bool = False,
    say: Callable[[str], None] = print,
    progress: Callable[[int], None] | None = None,
    on_start: Callable[[int], None] | None = None,
    executor: Executor | None = None,
    kind: str = "study",
) -> pd.DataFrame:
    """Run a whole Monte Carlo study into ``out_dir``; returns the runs table.

    The tables, runs and trajectories are built in ``out_dir/.staging-<pid>``
    and committed together (:func:`~sdre_cli.storage.directory.commit_entries`).
    ``executor`` runs the tasks (default: one made for ``jobs``; it is closed
    when the study ends). ``kind`` is the directory's marker kind (``study``,
    or ``golden`` for the regression set).

    Raises
    ------
    StorageError
        When ``out_dir`` is not the tool's own, already holds a result and
        ``overwrite`` is false, is in use by another sdre process, or cannot be
        written.
    """
    try:
        if cfg.montecarlo is None:
            raise StorageError(f"{cfg.source}: montecarlo: section is required for a Monte Carlo study")
        if runs is not None:
            cfg = with_runs(cfg, runs)
        out_dir = Path(out_dir)
        executor = executor if executor is not None else make_executor(jobs, warm_up)
        with claimed(out_dir, ("study", "golden"), "study result"), storage_errors(out_dir):
            state = result_state(out_dir)
            if state == "whole" and not overwrite:
                raise StorageError(f"{out_dir}: already holds a study result; pass --overwrite to replace it")
            if state == "incomplete" and not overwrite:
                raise StorageError(f"{out_dir}: {INCOMPLETE}; pass --overwrite to replace it")
            remove_dead_staging(out_dir)
            staging = staging_dir(out_dir)
            try:
                tables = obtain_tables(cfg, out_dir, staging, say)
                table_hashes = {name: content_hash(t) for name, t in tables.items()}
                controllers = {c.name: GainTableController(tables[c.name], cfg.inertia, c) for c in cfg.cases}
                if on_start is not None:
                    on_start(count_runs(cfg))
                sink = ParquetTrajectorySink(staging / TRAJ_DIR, study_provenance(cfg, table_hashes, "trajectories"))
                with executor:  # leaving it ends the workers: none may still write into the staging directory
                    rows = execute(cfg, controllers, sink, executor, progress)
                runs_df = pd.DataFrame(rows, columns=list(RUN_COLUMNS))
                write_parquet(
                    staging / RUNS_FILE,
                    pa.Table.from_pandas(runs_df, preserve_index=False),
                    study_provenance(cfg, table_hashes, "runs"),
                )
                (staging / TRAJ_DIR).mkdir(exist_ok=True)
                report = out_dir / "report"  # rendered from the old result: never mix two studies
                commit_entries(
                    out_dir,
                    staging,
                    ["tables", TRAJ_DIR, RUNS_FILE],
                    last=RUNS_FILE,
                    drop=["report"] if owner_kind(report) == "report" else [],
                    marker={"kind": kind, "study": cfg.name, "config_hash": cfg.config_hash},
                )
            finally:
                remove(staging)
    finally:
        if executor is not None:
            executor.close()
    return runs_df


def build_tables(cfg: StudyConfig, out_dir: Path, say: Callable[[str], None] = print) -> dict[str, GainTable]:
    """Solve every case's gain table and commit them together to ``out_dir/tables`` (``sdre build-table``).

    Raises
    ------
    StorageError
        When ``out_dir`` is not the tool's own, is in use, or holds a study
        result whose tables differ from the new ones (replacing them would mix
        two studies).
    RiccatiError
        When a case cannot be solved; nothing is written.
    """
    out_dir = Path(out_dir)
    with claimed(out_dir, ("study",), "gain tables"), storage_errors(out_dir):
        remove_dead_staging(out_dir)
        staging = staging_dir(out_dir)
        try:
            tables = obtain_tables(cfg, staging, staging, say)  # always solve afresh
            if result_state(out_dir) is not None:
                stored = _stored_table_hashes(out_dir)
                new = {name: content_hash(t) for name, t in tables.items()}
                if stored != new:
                    raise StorageError(
                        f"{out_dir}: holds a study result built from other gain tables; writing these would mix two "
                        "studies: choose another --out, or rerun `sdre montecarlo --overwrite`"
                    )
            marker = read_marker(out_dir) or {"kind": "study", "study": cfg.name, "config_hash": cfg.config_hash}
            fields = {k: v for k, v in marker.items() if k not in ("package_version", "created_utc")}
            commit_entries(out_dir, staging, ["tables"], marker=fields)
        finally:
            remove(staging)
    return tables


def _stored_table_hashes(out_dir: Path) -> dict | None:
    try:
        _, meta = read_runs(out_dir)
    except StorageError:
        return None
    return meta.get("table_hashes")


def read_runs(study_dir: Path) -> tuple[pd.DataFrame, dict]:
    """The runs table of a study and its provenance.

    Raises
    ------
    StorageError
        When the directory is not a (whole) study result.
    """
    study_dir = Path(study_dir)
    if not study_dir.is_dir():
        raise StorageError(f"{study_dir}: not a directory")
    path = study_dir / RUNS_FILE
    if not path.exists():
        if result_state(study_dir) == "incomplete":
            raise StorageError(f"{study_dir}: {INCOMPLETE}; rerun `sdre montecarlo` with --overwrite")
        raise StorageError(f"{study_dir}: not a study result (no {RUNS_FILE})")
    table, meta = read_parquet(path)
    require_columns(table, RUN_COLUMNS, path)
    if meta.get("kind") != "runs":
        raise StorageError(f"{path}: not a runs table")
    return table.to_pandas(), meta


def trajectory_dataset(study_dir: Path) -> ds.Dataset:
    """The hive-partitioned trajectory dataset of a study (``case`` and ``level`` as string columns)."""
    root = Path(study_dir) / TRAJ_DIR
    if not root.is_dir():
        raise StorageError(f"{study_dir}: not a study result (no {TRAJ_DIR}/)")
    part = ds.partitioning(pa.schema([("case", pa.string()), ("level", pa.string())]), flavor="hive")
    try:
        dataset = ds.dataset(root, format="parquet", partitioning=part)
        schema = dataset.schema
    except (pa.ArrowException, OSError) as exc:
        raise StorageError(f"{root}: not a readable Parquet dataset ({str(exc).splitlines()[0]})") from None
    missing = [c for c in TRAJECTORY_COLUMNS if c not in schema.names]
    if missing:
        raise StorageError(f"{root}: wrong schema: missing column {missing[0]!r}")
    return dataset


def read_trajectories(study_dir: Path, case: str, level: str, runs: list[int] | None = None) -> pd.DataFrame:
    """One scenario's trajectories (optionally only some runs), sorted by run and t.

    Raises
    ------
    StorageError
        When a file of the dataset does not parse.
    """
    dataset = trajectory_dataset(study_dir)
    flt = (ds.field("case") == case) & (ds.field("level") == level)
    if runs is not None:
        flt = flt & ds.field("run").isin(runs)
    try:
        table = dataset.to_table(filter=flt, columns=list(TRAJECTORY_COLUMNS))
    except (pa.ArrowException, OSError) as exc:
        raise StorageError(f"{study_dir}: corrupt trajectory file ({str(exc).splitlines()[0]})") from None
    return table.to_pandas().sort_values(["run", "t"], kind="stable").reset_index(drop=True)


def dataset_meta(study_dir: Path) -> dict:
    """Provenance of the first trajectory part file."""
    dataset = trajectory_dataset(study_dir)
    files = sorted(dataset.files)
    if not files:
        raise StorageError(f"{study_dir}: trajectory dataset is empty")
    import pyarrow.parquet as pq

    try:
        schema = pq.read_schema(files[0])
    except (pa.ArrowException, OSError) as exc:
        raise StorageError(f"{files[0]}: not a readable Parquet file ({str(exc).splitlines()[0]})") from None
    return read_meta(schema, Path(files[0]))
