"""Monte Carlo results on disk.

Layout under the study directory ``DIR``:

- ``runs.parquet``: one row per scenario x run (:data:`~sdre_cli.study.montecarlo.RUN_COLUMNS`);
- ``trajectories/case=<case>/level=<level>/part-<batch>.parquet``: a hive-partitioned
  dataset of :data:`TRAJECTORY_COLUMNS` (``case`` and ``level`` come from the path);
- ``tables/<case>.parquet``: the gain tables used.

A study is written into a staging directory ``DIR/.staging-<pid>`` and moved
into place only when complete, ``trajectories/`` first and ``runs.parquet``
last: ``runs.parquet`` present means the study is whole. A crash or Ctrl-C
leaves no partial result under the final names.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

import pandas as pd
import pyarrow as pa
import pyarrow.dataset as ds

from sdre_cli.errors import StorageError
from sdre_cli.storage.atomic import ensure_dir, remove
from sdre_cli.storage.parquet import provenance, read_meta, read_parquet, require_columns, write_parquet
from sdre_cli.storage.tables import content_hash, obtain_tables
from sdre_cli.storage.trajectories import TRAJECTORY_COLUMNS, ParquetTrajectorySink
from sdre_cli.study.config import StudyConfig, with_runs
from sdre_cli.study.montecarlo import RUN_COLUMNS, execute, plan_tasks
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


def has_result(out_dir: Path) -> bool:
    """True when ``out_dir`` holds (part of) a Monte Carlo result."""
    return (Path(out_dir) / RUNS_FILE).exists() or (Path(out_dir) / TRAJ_DIR).exists()


def run_study(
    cfg: StudyConfig,
    out_dir: Path,
    jobs: int,
    runs: int | None = None,
    overwrite: bool = False,
    say: Callable[[str], None] = print,
    progress: Callable[[int], None] | None = None,
    on_start: Callable[[int], None] | None = None,
    workers=None,
) -> pd.DataFrame:
    """Run a whole Monte Carlo study into ``out_dir``; returns the runs table.

    ``workers`` is the handle of :func:`sdre_cli.study.montecarlo.start_workers`.

    Raises
    ------
    StorageError
        When ``out_dir`` already holds a result and ``overwrite`` is false, or
        cannot be written.
    """
    if cfg.montecarlo is None:
        raise StorageError(f"{cfg.source}: montecarlo: section is required for a Monte Carlo study")
    if runs is not None:
        cfg = with_runs(cfg, runs)
    out_dir = Path(out_dir)
    if has_result(out_dir) and not overwrite:
        raise StorageError(f"{out_dir}: already holds a study result; pass --overwrite to replace it")
    ensure_dir(out_dir)
    ensure_dir(out_dir / "tables")
    tables = obtain_tables(cfg, out_dir, say)
    table_hashes = {name: content_hash(t) for name, t in tables.items()}
    controllers = {c.name: GainTableController(tables[c.name], cfg.inertia, c) for c in cfg.cases}
    tasks = plan_tasks(cfg, controllers, cfg.montecarlo.runs, cfg.montecarlo.batch_size)
    if on_start is not None:
        on_start(sum(t.n_runs for t in tasks))

    _remove_dead_staging(out_dir)
    staging = out_dir / f".staging-{os.getpid()}"
    remove(staging)
    try:
        staging.mkdir()
        sink = ParquetTrajectorySink(staging / TRAJ_DIR, study_provenance(cfg, table_hashes, "trajectories"))
        rows = execute(tasks, sink, jobs, progress, workers)
        runs_df = pd.DataFrame(rows, columns=list(RUN_COLUMNS))
        write_parquet(
            staging / RUNS_FILE,
            pa.Table.from_pandas(runs_df, preserve_index=False),
            study_provenance(cfg, table_hashes, "runs"),
        )
        # Commit: drop the old result (runs.parquet first, so it never looks whole),
        # then move the new one in, runs.parquet last.
        remove(out_dir / RUNS_FILE)
        remove(out_dir / TRAJ_DIR)
        remove(out_dir / "report")  # rendered from the old result: never mix two studies
        os.replace(staging / TRAJ_DIR, out_dir / TRAJ_DIR)
        os.replace(staging / RUNS_FILE, out_dir / RUNS_FILE)
    finally:
        remove(staging)
    return runs_df


def _remove_dead_staging(out_dir: Path) -> None:
    """Delete staging directories left by a study that was killed outright (its process is gone)."""
    for p in out_dir.glob(".staging-*"):
        try:
            os.kill(int(p.name.rsplit("-", 1)[1]), 0)
        except (ValueError, ProcessLookupError):
            remove(p)
        except PermissionError:  # pragma: no cover - alive, another user's
            pass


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
