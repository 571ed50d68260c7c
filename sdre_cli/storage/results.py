"""Monte Carlo results on disk.

Layout under the study directory ``DIR``:

- ``runs.parquet``: one row per scenario x run (:data:`~sdre_cli.storage.schema.RUN_COLUMNS`);
- ``trajectories/case=<case>/controller=<controller>/level=<level>/part-<batch>.parquet``: a
  hive-partitioned dataset of :data:`~sdre_cli.storage.schema.TRAJECTORY_COLUMNS` (``case``,
  ``controller`` and ``level`` come from the path), for the runs the study keeps
  (``montecarlo.trajectories``, recorded in the provenance as ``trajectories``);
- ``tables/<case>--<controller>.parquet``: the gain tables used.

Studies of schema version 3 and older have no ``controller=`` level in the
trajectory paths and ``tables/<case>.parquet``: readers take them as the
``sdre-table`` controller's.

A study is written into a staging directory (:mod:`sdre_cli.storage.staging`)
and moved into place only when complete, ``tables/`` and ``trajectories/``
first and ``runs.parquet`` last: ``runs.parquet`` present means the study is
whole. A crash or Ctrl-C leaves no partial result under the final names. See
:mod:`sdre_cli.storage.directory` for the marker, the lock and the commit.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import pyarrow as pa

from sdre_cli.errors import StorageError
from sdre_cli.storage.consistency import controller_layout, trajectory_files
from sdre_cli.storage.parquet import provenance, read_meta, read_parquet
from sdre_cli.storage.schema import (
    DEFAULT_CONTROLLER,
    FILLED_BEFORE_V3,
    FILLED_BEFORE_V5,
    FILLED_BEFORE_V6,
    RENAMED_BEFORE_V5,
    RUN_COLUMNS,
    TRAJECTORY_COLUMNS,
    check_version,
)
from sdre_cli.storage.validate import check_runs_meta, check_runs_rows, check_runs_table
from sdre_cli.study.config import StudyConfig

if TYPE_CHECKING:  # annotations only: pandas and pyarrow.dataset load where they are used
    import pandas as pd
    import pyarrow.dataset as ds

RUNS_FILE = "runs.parquet"
TRAJ_DIR = "trajectories"


def study_provenance(cfg: StudyConfig, table_hashes: dict[str, str], kind: str, **fields) -> dict:
    """Provenance of a study's files: config hash, tables' hashes, seed, the kept trajectories
    (``{"runs": N or "all", "step_s": s}``), version, time, and ``fields``."""
    mc = cfg.montecarlo
    return provenance(
        kind=kind,
        study=cfg.name,
        config_hash=cfg.config_hash,
        table_hashes=table_hashes,
        seed=mc.seed if mc else None,
        config=cfg.normalized,
        trajectories=kept_trajectories(cfg),
        **fields,
    )


def kept_trajectories(cfg: StudyConfig) -> dict:
    """Which trajectories a study keeps: runs ``0 .. runs - 1`` of each scenario (``"all"``) and
    the sample step (s)."""
    mc = cfg.montecarlo
    kept = mc.trajectories if mc is not None else None
    step = mc.trajectory_step_s if mc is not None and mc.trajectory_step_s is not None else None
    return {"runs": "all" if kept is None else kept, "step_s": step or cfg.simulation.output_step_s}


def kept_runs(meta: dict) -> int | None:
    """Runs ``0 .. N - 1`` of each scenario have trajectories, by a study's provenance; None: all."""
    runs = (meta.get("trajectories") or {}).get("runs", "all")
    return None if runs == "all" else int(runs)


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


def _is_text(t: pa.DataType) -> bool:
    return pa.types.is_string(t) or pa.types.is_large_string(t)


def _upgrade(table: pa.Table, version: int) -> tuple[pa.Table, list[str]]:
    """The runs of a file of schema ``version`` as version 6 has them (see
    :mod:`sdre_cli.storage.schema`), and the columns filled in because the file had none."""
    n = table.num_rows
    filled = []
    if version < 5:
        names = table.column_names
        renamed = [RENAMED_BEFORE_V5.get(c, c) if RENAMED_BEFORE_V5.get(c) not in names else c for c in names]
        table = table.rename_columns(renamed)
        if "reason" in table.column_names and _is_text(table.column("reason").type):
            # An ok run's reason was "" before version 5: a null, as now.
            import pyarrow.compute as pc  # here: only an old file needs it (0.04 to 0.08 s to import)

            reason = table.column("reason")
            table = table.set_column(
                table.column_names.index("reason"), "reason", pc.if_else(pc.equal(reason, ""), None, reason)
            )
        for name in FILLED_BEFORE_V5:  # unknown
            if name not in table.column_names:
                table = table.append_column(name, pa.array([float("nan")] * n, pa.float64()))
                filled.append(name)
    if version == 1 and "controller" not in table.column_names:
        table = table.add_column(1, "controller", pa.array([DEFAULT_CONTROLLER] * n, pa.string()))
    if version < 3 and "max_torque_Nm" in table.column_names:
        fill = {
            "max_command_torque_Nm": table.column("max_torque_Nm"),  # no clip before version 3
            "saturated_fraction": pa.array([0.0] * n, pa.float64()),  # no limit
            "off_grid_fraction": pa.array([float("nan")] * n, pa.float64()),  # unknown
        }
        for name in FILLED_BEFORE_V3:
            if name not in table.column_names:
                table = table.append_column(name, fill[name])
                filled.append(name)
    if version < 6:
        for name in FILLED_BEFORE_V6:  # unknown
            if name not in table.column_names:
                table = table.append_column(name, pa.nulls(n, pa.float64()))
                filled.append(name)
    return table, filled


def read_runs(study_dir: Path) -> tuple[pd.DataFrame, dict]:
    """The runs table of a study and its provenance.

    Rows of a file older than schema version 3 get the version-3 metrics filled
    (:data:`~sdre_cli.storage.schema.FILLED_BEFORE_V3`; see :mod:`sdre_cli.storage.schema`);
    the provenance then lists them under ``"filled_columns"``. The columns of a file of version 4
    or older are renamed to their version-5 names (:data:`~sdre_cli.storage.schema.RENAMED_BEFORE_V5`),
    and their ``reason`` of an ok run, ``""``, reads as null, as version 5 stores it; the columns
    version 5 added read as NaN (:data:`~sdre_cli.storage.schema.FILLED_BEFORE_V5`, unknown) and
    are listed under ``"filled_columns"`` too, and so are those version 6 added, read as null
    (:data:`~sdre_cli.storage.schema.FILLED_BEFORE_V6`).

    Every column and every provenance field is checked (:mod:`sdre_cli.storage.validate`): a
    damaged or edited file gives one line naming the file and the field.

    Raises
    ------
    StorageError
        When the directory is not a (whole) study result, or a column, a provenance field or a
        row of ``runs.parquet`` is not what sdre writes.
    """
    path = _runs_path(study_dir)
    table, meta = read_parquet(path)
    version = _runs_version(meta, path)
    table, filled = _upgrade(table, version)
    table = check_runs_table(table, path)
    check_runs_meta(meta, path)
    if filled:
        # In the order of RUN_COLUMNS, as a version-6 file has them.
        extra = [c for c in table.column_names if c not in RUN_COLUMNS]
        table = table.select(list(RUN_COLUMNS) + extra)
        meta = {**meta, "filled_columns": filled}
    check_runs_rows(table, meta, path)
    # A frame of one block per column, each column's Arrow memory freed as it is converted: the
    # runs are held about once, not twice (a 10^6-run study's 0.37 GB).
    return table.to_pandas(split_blocks=True, self_destruct=True), meta


def _runs_path(study_dir: Path) -> Path:
    """``runs.parquet`` of ``study_dir``, which must be a directory holding a whole study result."""
    study_dir = Path(study_dir)
    if not study_dir.is_dir():
        raise StorageError(f"{study_dir}: not a directory")
    path = study_dir / RUNS_FILE
    if not path.exists():
        if result_state(study_dir) == "incomplete":
            raise StorageError(f"{study_dir}: {INCOMPLETE}; rerun `sdre montecarlo` with --overwrite")
        raise StorageError(f"{study_dir}: not a study result (no {RUNS_FILE})")
    return path


def _runs_version(meta: dict, path: Path) -> int:
    if meta.get("kind") != "runs":
        raise StorageError(f"{path}: not a runs table")
    return check_version(meta, path)


def check_runs_file(study_dir: Path) -> None:
    """Refuse ``study_dir`` unless it holds a whole study result whose ``runs.parquet`` opens as a runs
    table of a known schema version, reading only the file's footer (no row): what a reader checks
    before it takes the study's lock (:func:`read_runs` checks the rest). Its refusals are
    :func:`read_runs`'s, word for word.

    Raises
    ------
    StorageError
        As :func:`read_runs` for a missing, unreadable or foreign file or an unknown version.
    """
    path = _runs_path(study_dir)
    _runs_version(read_parquet(path, columns=[])[1], path)


def trajectory_dataset(study_dir: Path) -> ds.Dataset:
    """The hive-partitioned trajectory dataset of a study (``case``, ``controller`` and ``level`` as
    string columns; a study of schema version 3 or older has no ``controller`` column).

    Built from the explicit list of part files at the partition depth
    (:func:`~sdre_cli.storage.consistency.trajectory_files`), never from every Parquet file below
    ``trajectories/``.

    Raises
    ------
    StorageError
        When ``trajectories/`` is absent, a Parquet file lies outside the layout, or the files do
        not parse or lack a column.
    """
    import pyarrow.dataset as ds  # only readers of trajectories need it

    root = Path(study_dir) / TRAJ_DIR
    if not root.is_dir():
        raise StorageError(f"{study_dir}: not a study result (no {TRAJ_DIR}/)")
    controllers = controller_layout(study_dir)
    files = [str(p) for p, _ in trajectory_files(study_dir, controllers)]
    keys = ["case", "controller", "level"] if controllers else ["case", "level"]
    part = ds.partitioning(pa.schema([(k, pa.string()) for k in keys]), flavor="hive")
    # No part file (a study that keeps no trajectory): an empty dataset of the columns it would have.
    empty = pa.schema([(c, pa.int32() if c == "run" else pa.float64()) for c in TRAJECTORY_COLUMNS])
    empty = None if files else pa.unify_schemas([empty, pa.schema([(k, pa.string()) for k in keys])])
    try:
        dataset = ds.dataset(files, format="parquet", partitioning=part, partition_base_dir=str(root), schema=empty)
        schema = dataset.schema
    except (pa.ArrowException, OSError) as exc:
        raise StorageError(f"{root}: not a readable Parquet dataset ({str(exc).splitlines()[0]})") from None
    missing = [c for c in TRAJECTORY_COLUMNS if c not in schema.names]
    if missing:
        raise StorageError(f"{root}: wrong schema: missing column {missing[0]!r}")
    return dataset


def scenario_filter(dataset: ds.Dataset, case: str, level: str, controller: str = DEFAULT_CONTROLLER):
    """The ``pyarrow.dataset`` filter expression of one scenario's rows of :func:`trajectory_dataset`."""
    import pyarrow.dataset as ds

    flt = (ds.field("case") == case) & (ds.field("level") == level)
    if "controller" in dataset.schema.names:
        return flt & (ds.field("controller") == controller)
    if controller != DEFAULT_CONTROLLER:
        return flt & (ds.field("case") != case)  # a version-3 study ran sdre-table only: nothing
    return flt


def read_trajectories(
    study_dir: Path, case: str, level: str, runs: list[int] | None = None, controller: str = DEFAULT_CONTROLLER
) -> pd.DataFrame:
    """One scenario's trajectories (optionally only some runs), sorted by run and t.

    Raises
    ------
    StorageError
        When a file of the dataset does not parse.
    """
    import pyarrow.dataset as ds

    dataset = trajectory_dataset(study_dir)
    flt = scenario_filter(dataset, case, level, controller)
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
