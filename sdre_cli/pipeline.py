"""The pipeline: a study from config to committed Parquet, and the Python API.

This layer sits above storage and below the report. It reads as the study
does: config -> gain tables (reused when stored ones match) -> controllers ->
tasks -> executor -> writer -> committed result. Nothing here prints or
exits; progress and messages go to the callables passed in.

For a notebook (the README has this example; a test runs it)::

    from sdre_cli.pipeline import load_config, open_study, run_study

    cfg = load_config("configs/paper.yaml")
    runs = run_study(cfg, "results/paper", jobs=2, overwrite=True)  # pandas DataFrame, one row per run
    study = open_study("results/paper")
    traj = study.trajectories("case2", "10pct", runs=[0])  # pandas DataFrame of samples
"""

from __future__ import annotations

import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pandas as pd
import pyarrow as pa
import pyarrow.dataset as ds

from sdre_cli.core.gain_table import GainTable
from sdre_cli.errors import StorageError
from sdre_cli.storage.atomic import remove
from sdre_cli.storage.directory import (
    MARKER,
    claimed,
    commit_entries,
    owner_kind,
    read_marker,
    remove_dead_staging,
    remove_if_empty,
    report_files,
    staging_dir,
    storage_errors,
)
from sdre_cli.storage.parquet import write_parquet
from sdre_cli.storage.results import (
    INCOMPLETE,
    RUNS_FILE,
    TRAJ_DIR,
    read_runs,
    read_trajectories,
    result_state,
    study_provenance,
    trajectory_dataset,
)
from sdre_cli.storage.schema import RUN_COLUMNS
from sdre_cli.storage.tables import content_hash, load_matching_table, table_path, write_table
from sdre_cli.storage.trajectories import ParquetTrajectorySink
from sdre_cli.study.config import StudyConfig, load_config, with_runs
from sdre_cli.study.executors import Executor, make_executor
from sdre_cli.study.montecarlo import count_runs, execute, warm_up
from sdre_cli.study.simulate import Controller, RunResult, Scenario, make_controller
from sdre_cli.study.tables import build_case_table


def _quiet(message: str) -> None:
    """The default ``say``: the API never prints."""


__all__ = ["load_config", "run_study", "open_study", "build_tables", "simulate_nominal", "case_tables", "StudyResult"]


def case_tables(
    cfg: StudyConfig, reuse_from: Path | None, say: Callable[[str], None] = _quiet
) -> tuple[dict[str, GainTable], dict[str, bool]]:
    """Every case's table, read from ``reuse_from/tables`` when a stored one matches ``cfg`` (same
    inertia, weights, grid and solver), else solved; and which of them were reused. Writes nothing.

    This is the one place where tables are reused: ``build-table``, ``simulate`` and ``montecarlo``
    all come here.

    Raises
    ------
    RiccatiError
        When a case's table cannot be solved.
    """
    tables, reused = {}, {}
    for case in cfg.cases:
        table = load_matching_table(reuse_from, cfg, case) if reuse_from is not None else None
        reused[case.name] = table is not None
        if table is None:
            table = build_case_table(cfg, case)
            say(f"{case.name}: gain table built ({len(table.gains)} breakpoints)")
        else:
            say(f"{case.name}: gain table reused from {table_path(reuse_from, case.name)} (it matches the config)")
        tables[case.name] = table
    return tables, reused


def obtain_tables(
    cfg: StudyConfig, reuse_from: Path | None, into: Path, say: Callable[[str], None] = _quiet
) -> dict[str, GainTable]:
    """:func:`case_tables`, written under ``into/tables`` once every one is solved.

    Raises
    ------
    RiccatiError
        When a case's table cannot be solved (nothing is written).
    """
    tables, reused = case_tables(cfg, reuse_from, say)
    (Path(into) / "tables").mkdir(exist_ok=True)
    for case in cfg.cases:
        dst = table_path(into, case.name)
        if reused[case.name]:
            shutil.copyfile(table_path(reuse_from, case.name), dst)  # keeps its provenance
        else:
            write_table(dst, tables[case.name], cfg, case)
    return tables


def case_controllers(cfg: StudyConfig, tables: dict[str, GainTable]) -> dict[str, Controller]:
    """Every case's controller (``cases[i].controller``, default ``sdre-table``), keyed by case name."""
    return {c.name: make_controller(c.controller_name, tables[c.name], cfg.inertia, c) for c in cfg.cases}


def simulate_nominal(
    cfg: StudyConfig, study_dir: Path | None = None, say: Callable[[str], None] = _quiet
) -> dict[str, RunResult]:
    """The nominal closed-loop run of every case (``sdre simulate``); writes nothing.

    Gain tables are read from ``study_dir`` when stored ones match, else solved.
    """
    tables, _ = case_tables(cfg, study_dir, say)
    scenario = Scenario.from_config(cfg)
    return {
        name: controller.simulate(scenario, cfg.inertia) for name, controller in case_controllers(cfg, tables).items()
    }


def run_study(
    cfg: StudyConfig,
    out_dir: Path,
    jobs: int = 1,
    runs: int | None = None,
    overwrite: bool = False,
    say: Callable[[str], None] = _quiet,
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
                controllers = case_controllers(cfg, tables)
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
                # A report of the old result must go (never mix two studies), but only its own files.
                report = out_dir / "report"
                old_report = []
                if owner_kind(report) == "report":
                    old_report = [f"report/{f}" for f in report_files(report)] + [f"report/{MARKER}"]
                commit_entries(
                    out_dir,
                    staging,
                    ["tables", TRAJ_DIR, RUNS_FILE],
                    last=RUNS_FILE,
                    drop=old_report,
                    marker={"kind": kind, "study": cfg.name, "config_hash": cfg.config_hash},
                )
                remove_if_empty(report)
            finally:
                remove(staging)
    finally:
        if executor is not None:
            executor.close()
    return runs_df


def build_tables(
    cfg: StudyConfig, out_dir: Path, rebuild: bool = False, say: Callable[[str], None] = _quiet
) -> dict[str, GainTable]:
    """Every case's gain table, committed together to ``out_dir/tables`` (``sdre build-table``).

    Stored tables that match the config are reused (their validation figures
    are stored with them) unless ``rebuild``.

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
            tables = obtain_tables(cfg, None if rebuild else out_dir, staging, say)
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


@dataclass(frozen=True)
class StudyResult:
    """A study result on disk, opened for reading (see :func:`open_study`).

    Attributes
    ----------
    path : Path
        The study directory.
    runs : pandas.DataFrame
        One row per run (:data:`~sdre_cli.storage.schema.RUN_COLUMNS`).
    meta : dict
        Provenance of ``runs.parquet``: config hash, gain-table hashes, master seed, config.
    """

    path: Path
    runs: pd.DataFrame
    meta: dict

    @property
    def dataset(self) -> ds.Dataset:
        """The hive-partitioned trajectory dataset (pyarrow), for queries over every scenario."""
        return trajectory_dataset(self.path)

    def trajectories(self, case: str, level: str, runs: list[int] | None = None) -> pd.DataFrame:
        """One scenario's samples (optionally only some runs), sorted by run and t (s)."""
        return read_trajectories(self.path, case, level, runs)


def open_study(path: str | Path) -> StudyResult:
    """Open a study result written by :func:`run_study` (or ``sdre montecarlo``).

    Raises
    ------
    StorageError
        When ``path`` is not a whole study result.
    """
    runs, meta = read_runs(Path(path))
    return StudyResult(Path(path), runs, meta)
