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

import sys
from collections.abc import Callable, Collection
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import pyarrow as pa

from sdre_cli import __version__
from sdre_cli.core.gain_table import GainTable
from sdre_cli.errors import ConfigError, StorageError
from sdre_cli.pipeline_nominal import TableKey, simulate_nominal, study_controllers, study_tables
from sdre_cli.storage.atomic import remove
from sdre_cli.storage.consistency import study_table
from sdre_cli.storage.directory import (
    CUT_COMMIT,
    MARKER,
    check_creatable,
    check_target,
    claimed,
    claimed_file,
    commit_entries,
    commit_pending,
    owned_entries,
    owner_kind,
    read_marker,
    remove_if_empty,
    staging_dir,
    storage_errors,
)
from sdre_cli.storage.parquet import provenance, read_file_meta, write_parquet, write_parquet_to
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
from sdre_cli.storage.schema import (
    DEFAULT_CONTROLLER,
    RUN_COLUMNS,
    RUN_SCHEMA,
    TRAJECTORY_COLUMNS,
    version_before_controllers,
    with_units,
)
from sdre_cli.storage.staging import BatchWriter, StagedBatch, StudyStaging
from sdre_cli.storage.tables import (
    content_hash,
    copy_table,
    find_table,
    table_path,
    write_table,
)
from sdre_cli.storage.validate import missing_runs
from sdre_cli.storage.worstcase import WORSTCASE_FILE, WORSTCASE_KIND, read_worstcase
from sdre_cli.study.config import StudyConfig, load_config, parse_config, short_repr, with_overrides
from sdre_cli.study.executors import Executor, make_executor
from sdre_cli.study.kernel import linear_variants
from sdre_cli.study.montecarlo import (
    TaskResult,
    count_runs,
    execute,
    make_context,
    run_one,
    run_point,
    trajectory_columns,
    warm_up,
)
from sdre_cli.study.simulate import make_controller
from sdre_cli.study.thread_pool import import_in_background

if TYPE_CHECKING:  # annotations only: pandas and pyarrow.dataset load when a DataFrame is made
    import pandas as pd
    import pyarrow.dataset as ds


def _quiet(message: str) -> None:
    """The default ``say``: the API never prints."""


__all__ = ["load_config", "run_study", "open_study", "build_tables", "simulate_nominal", "study_tables", "StudyResult"]

TABLE_STAGING = ".tables-staging"
"""Prefix of ``build-table``'s staging directory (``<prefix>-<pid>``); a dead one holds only tables,
which are solved again, so it is removed."""


def obtain_tables(
    cfg: StudyConfig,
    reuse_from: Path | None,
    into: Path,
    say: Callable[[str], None] = _quiet,
    solve: Collection[TableKey] | None = None,
) -> dict[TableKey, GainTable]:
    """:func:`study_tables` (``solve``: the pairs whose tables may be solved; None: every one),
    written under ``into/tables`` once every one is solved.

    Raises
    ------
    RiccatiError
        When a table cannot be solved (nothing is written).
    """
    tables, reused = study_tables(cfg, reuse_from, say, solve)
    (Path(into) / "tables").mkdir(exist_ok=True)
    for case, spec in cfg.scenario_pairs():
        key = (case.name, spec.name)
        if key not in tables:
            continue
        dst = table_path(into, case.name, spec.name)
        if reused[key]:
            src = find_table(reuse_from, case.name, spec.name)
            if src.resolve() != dst.resolve():
                copy_table(src, dst)  # keeps its provenance
        else:
            write_table(dst, tables[key], cfg, case, spec)
    return tables


def check_study_target(cfg: StudyConfig, out_dir: Path, overwrite: bool = False, resume: bool = False) -> None:
    """Raise the one-line error :func:`run_study` would give for an existing ``out_dir`` (not the
    tool's, in use, a result there without ``overwrite``, a killed study without ``resume`` or
    ``overwrite``, nothing to resume), changing nothing there but its lock file. The CLI asks before
    it starts any worker; :func:`run_study` asks again under its own claim."""
    out_dir = Path(out_dir)
    check_target(out_dir, ("study",), "study result")
    check_creatable(out_dir)
    if out_dir.exists():  # else there is nothing to refuse, and nothing may be created yet
        with claimed(out_dir, ("study",), "study result", recover=False), storage_errors(out_dir):
            if not commit_pending(out_dir):  # else run_study finishes that commit first, then decides
                _check_contents(cfg, out_dir, overwrite, resume)


def _check_contents(cfg: StudyConfig, out_dir: Path, overwrite: bool, resume: bool) -> None:
    state = result_state(out_dir)
    if resume and state == "whole":
        raise StorageError(f"{out_dir}: --resume: holds a complete study result, nothing to resume")
    if state == "whole" and not overwrite:
        raise StorageError(f"{out_dir}: already holds a study result; pass --overwrite to replace it")
    if state == "incomplete" and not overwrite:
        raise StorageError(f"{out_dir}: {INCOMPLETE}; pass --overwrite to replace it")
    StudyStaging.check(out_dir, cfg.config_hash, resume, overwrite)


def run_study(
    cfg: StudyConfig,
    out_dir: Path,
    jobs: int = 1,
    runs: int | None = None,
    overwrite: bool = False,
    say: Callable[[str], None] = _quiet,
    progress: Callable[[int], None] | None = None,
    on_start: Callable[[int, int], None] | None = None,
    executor: Executor | None = None,
    kind: str = "study",
    trajectories: int | str | None = None,
    resume: bool = False,
) -> pd.DataFrame:
    """Run a whole Monte Carlo study into ``out_dir``; returns the runs table.

    The pipeline: tables (reused when stored ones match) -> controllers -> tasks
    -> executor -> each finished batch stored durably in the staging directory
    (:mod:`sdre_cli.storage.staging`) -> runs table -> commit
    (:func:`~sdre_cli.storage.directory.commit_entries`).

    Parameters
    ----------
    runs, trajectories
        The CLI's ``--runs`` and ``--trajectories`` (None: the config's); see
        :func:`~sdre_cli.study.config.with_overrides`.
    executor
        Runs the tasks (default: one made for ``jobs``); closed when the study ends.
    kind
        The directory's marker kind (``study``, or ``golden`` for the regression set).
    resume
        Continue the killed study in ``out_dir`` (same config hash) from its finished batches.
    progress, on_start
        ``on_start(total runs, runs already done)`` once the work is planned; ``progress(n)``
        after every finished batch of ``n`` runs.

    Raises
    ------
    StorageError
        When ``out_dir`` is not the tool's own, already holds a result and
        ``overwrite`` is false, holds a killed study and neither ``resume`` nor
        ``overwrite`` is set, is in use by another sdre process, or cannot be written.
    """
    try:
        if cfg.montecarlo is None:
            raise StorageError(f"{cfg.source}: montecarlo: section is required for a Monte Carlo study")
        overrides = {"runs": runs, "trajectories": trajectories}
        if runs is not None or trajectories is not None:
            cfg = with_overrides(cfg, **overrides)
        out_dir = Path(out_dir)
        executor = executor if executor is not None else make_executor(jobs, warm_up)
        with claimed(out_dir, (kind,), "study result") as claim, storage_errors(out_dir):
            if claim.recovered and resume and result_state(out_dir) == "whole":
                done, meta = read_runs(out_dir)
                if meta.get("config_hash") == cfg.config_hash:
                    say("resuming: the killed study had finished; its commit is now complete (nothing recomputed)")
                    return done
            _check_contents(cfg, out_dir, overwrite, resume)
            staging = StudyStaging.open(
                out_dir,
                {"config_hash": cfg.config_hash, "seed": cfg.montecarlo.seed, "study": cfg.name},
                resume=resume,
                overwrite=overwrite,
            )
            keep_staging = False
            # pandas loads on a thread of its own while the tables load and the runs compute. pyarrow
            # imports it at its first conversion (a table's columns, a batch's rows); on this thread, a
            # Ctrl-C during the import of its C extensions came back as an ImportError, which pyarrow
            # takes for "no pandas": the Ctrl-C was lost, and the study failed at its end. Waiting for
            # another thread's import, this thread gets a KeyboardInterrupt as anywhere.
            if "pandas" not in sys.modules:
                import_in_background("pandas")
            try:
                tables = obtain_tables(cfg, staging.path if resume else out_dir, staging.path, say)
                table_hashes = {f"{c}--{x}": content_hash(t) for (c, x), t in tables.items()}
                staging.trajectory_meta = study_provenance(cfg, table_hashes, "trajectories")
                context = make_context(cfg, study_controllers(cfg, tables))
                done = staging.done_batches() if resume else set()
                if done:
                    say(f"resuming: {len(done):,} finished batches kept")
                if on_start is not None:
                    on_start(count_runs(cfg), staging.done_runs(done))

                # A worker on this machine writes its own batch's files when it kept trajectories (in
                # parallel, and no arrays come back through the pipe); this process commits them.
                local = getattr(executor, "shares_files", False)
                try:
                    # Leaving the block ends the workers, then commits what the writer holds.
                    with BatchWriter(staging.stage, staging.stage_rows) as writer, executor:

                        def store(result: TaskResult | StagedBatch) -> None:
                            if isinstance(result, StagedBatch):
                                writer.put_staged(result)
                            else:
                                writer.put(result)
                            if progress is not None:
                                progress(result.task.n_runs)

                        execute(cfg, context, executor, store, done, then=staging.stage_batch if local else None)
                except BaseException:
                    keep_staging = bool(staging.done_batches())
                    if keep_staging:
                        say(f"the finished batches are kept in {staging.path}: --resume continues the study")
                    raise
                order = {
                    "case": {c.name: i for i, c in enumerate(cfg.cases)},
                    "controller": {n: i for i, n in enumerate(dict.fromkeys(s.name for _, s in cfg.scenario_pairs()))},
                    "level": {lv.name: i for i, lv in enumerate(cfg.montecarlo.levels)},
                }
                runs_df = staging.rows(order)
                write_parquet(
                    staging.path / RUNS_FILE,
                    # The schema keeps ``reason`` text when every run is ok (all null).
                    with_units(pa.Table.from_pandas(runs_df, schema=RUN_SCHEMA, preserve_index=False), RUN_COLUMNS),
                    study_provenance(cfg, table_hashes, "runs", document=cfg.document, overrides=overrides),
                    durable=True,
                )
                _commit_study(cfg, out_dir, staging.path, kind)
            finally:
                if not keep_staging:
                    remove(staging.path)
    finally:
        if executor is not None:
            executor.close()
    return runs_df


def _staged_files(staging: Path, entry: str) -> list[str]:
    """The files staged under ``staging/entry``, as paths relative to ``staging``."""
    root = Path(staging) / entry
    return sorted(p.relative_to(staging).as_posix() for p in root.rglob("*.parquet") if p.is_file())


def _commit_study(cfg: StudyConfig, out_dir: Path, staging: Path, kind: str) -> None:
    """Commit a staged study: its tables, trajectory parts and runs table replace exactly the files
    the old result listed; an old report of sdre's loses its own files (never mix two studies)."""
    report = out_dir / "report"
    old_report = []
    if owner_kind(report) == "report":
        old_report = [f"report/{f}" for f in owned_entries(report)] + [f"report/{MARKER}"]
    commit_entries(
        out_dir,
        staging,
        _staged_files(staging, "tables") + _staged_files(staging, TRAJ_DIR) + [RUNS_FILE],
        last=RUNS_FILE,
        replace=owned_entries(out_dir) + old_report,
        marker={"kind": kind, "study": cfg.name, "config_hash": cfg.config_hash},
        make=["tables", TRAJ_DIR],
    )
    if old_report:
        remove_if_empty(report)


def build_tables(
    cfg: StudyConfig, out_dir: Path, rebuild: bool = False, say: Callable[[str], None] = _quiet
) -> dict[TableKey, GainTable]:
    """Every gain table of the study, committed together to ``out_dir/tables`` (``sdre build-table``).

    Stored tables that match the config are reused (their validation figures
    are stored with them) unless ``rebuild``.

    Raises
    ------
    StorageError
        When ``out_dir`` is not the tool's own, is in use, or holds a study
        result whose tables differ from the new ones (replacing them would mix
        two studies).
    RiccatiError
        When a table cannot be solved; nothing is written.
    """
    out_dir = Path(out_dir)
    with claimed(out_dir, ("study",), "gain tables"), storage_errors(out_dir):
        staging = staging_dir(out_dir, prefix=TABLE_STAGING)
        try:
            tables = obtain_tables(cfg, None if rebuild else out_dir, staging, say)
            if result_state(out_dir) is not None:
                stored = _stored_table_hashes(out_dir)
                new = {f"{c}--{x}": content_hash(t) for (c, x), t in tables.items()}
                if stored != new:
                    raise StorageError(
                        f"{out_dir}: holds a study result built from other gain tables; writing these would mix two "
                        "studies: choose another --out, or rerun `sdre montecarlo --overwrite`"
                    )
            marker = read_marker(out_dir) or {"kind": "study", "study": cfg.name, "config_hash": cfg.config_hash}
            fields = {
                k: v for k, v in marker.items() if k not in ("package_version", "created_utc", "entries", "files")
            }
            old = owned_entries(out_dir)
            commit_entries(
                out_dir,
                staging,
                _staged_files(staging, "tables"),
                replace=[e for e in old if e.startswith("tables/")],
                keep=[e for e in old if not e.startswith("tables/")],
                marker=fields,
                make=["tables"],
            )
        finally:
            remove(staging)
    return tables


def _stored_table_hashes(out_dir: Path) -> dict | None:
    try:
        _, meta = read_runs(out_dir)
    except StorageError:
        return None
    hashes = meta.get("table_hashes")
    if isinstance(hashes, dict) and version_before_controllers(meta):
        hashes = {f"{name}--{DEFAULT_CONTROLLER}": h for name, h in hashes.items()}  # keyed by case alone
    return hashes


def _stored_config(study_dir: Path) -> tuple[StudyConfig, dict, Path, pd.DataFrame | None]:
    """The config a result ran with, rebuilt from its provenance and checked against its hash; its
    provenance, the file it came from, and, for a worst-case directory, its rows (else None)."""
    if commit_pending(study_dir):
        raise StorageError(f"{study_dir}: {CUT_COMMIT}")
    worst = None
    if owner_kind(study_dir) == WORSTCASE_KIND:
        worst, meta = read_worstcase(study_dir)
        source = study_dir / WORSTCASE_FILE
    else:
        _, meta = read_runs(study_dir)
        source = study_dir / RUNS_FILE
    return stored_config(meta, source), meta, source, worst


def margin_variants(study_dir: Path) -> tuple[str, ...]:
    """The compiled linearisation variants that the margins of ``study_dir``'s report need
    (:func:`~sdre_cli.study.kernel.linear_variants` of its stored config, read from the footer of its
    ``runs.parquet``); none when that cannot be read (the report says why)."""
    source = Path(study_dir) / RUNS_FILE
    try:
        return linear_variants(stored_config(read_file_meta(source), source))
    except (StorageError, ConfigError):
        return ()


def stored_config(meta: dict, source: Path) -> StudyConfig:
    """The config a result ran with, rebuilt from its provenance ``meta`` (read from ``source``) and
    checked against its hash.

    Raises
    ------
    StorageError
        When ``meta`` holds no config document (an older sdre), its overrides are not ``runs`` and
        ``trajectories``, or the rebuilt config hashes otherwise than the result.
    """
    if not isinstance(meta.get("document"), dict):
        raise StorageError(f"{source}: holds no stored config (written by an older sdre); rerun the study to get one")
    cfg = parse_config(meta["document"], f"{source} (stored config)")
    overrides = meta.get("overrides") or {}
    if not isinstance(overrides, dict) or set(overrides) - {"runs", "trajectories"}:
        raise StorageError(f"{source}: sdre metadata: overrides: must map runs and trajectories, got {overrides!r}")
    cfg = with_overrides(cfg, **overrides)
    if cfg.config_hash != meta.get("config_hash"):
        written = meta.get("package_version")
        why = f" (written by sdre {written}, this is {__version__})" if written != __version__ else ""
        raise StorageError(
            f"{source}: the stored config hashes to {cfg.config_hash}, the study to {meta.get('config_hash')}{why}"
        )
    return cfg


def rerun_run(
    study_dir: Path,
    case: str,
    level: str,
    run: int | None,
    controller: str | None = None,
    out: Path | None = None,
    say: Callable[[str], None] = _quiet,
    metric: str | None = None,
) -> tuple[dict, Path | None]:
    """Rebuild one run of a study, or one worst case of a ``sdre worstcase`` directory, from its
    stored provenance (``sdre rerun``).

    The config (with the ``--runs``/``--trajectories`` overrides it ran with) and the master
    seed come from ``runs.parquet`` (``worstcase.parquet``), the gain tables from ``tables/``; both
    are checked against their recorded hashes. A study's run is named by ``run``, a worst case by
    ``metric`` (its point of the set is the row's ``disp_`` columns). Returns the run's row
    (metrics) and, when ``out`` is given, writes its trajectory there: the same columns and values,
    bit for bit, as the study stores (or would store) for it, or as the search ran.

    Raises
    ------
    StorageError
        When the directory lacks what a rerun needs, or its files do not match their hashes.
    ConfigError
        When the case, level, controller, run or metric is not one of the directory's.
    """
    study_dir = Path(study_dir)
    cfg, meta, source, worst = _stored_config(study_dir)
    if worst is None and metric is not None:
        raise ConfigError(f"--metric: {study_dir} is a study, not a worst-case directory; name a run with --run")
    if worst is not None and metric is None:
        raise ConfigError(f"--run: {study_dir} holds worst cases, not a study's runs; name one with --metric")
    if worst is None and run is None:
        raise ConfigError("--run: name the run to rebuild (0: nominal)")
    cases = [c.name for c in cfg.cases]
    if case not in cases:
        raise ConfigError(f"--case: {short_repr(case)} is not one of the study's ({', '.join(cases)})")
    case_obj = cfg.case(case)
    specs = {s.name: s for s in cfg.case_controllers(case_obj)}
    if controller is None:
        if len(specs) != 1:
            raise ConfigError(f"--controller: the study ran {', '.join(specs)}; name one")
        controller = next(iter(specs))
    if controller not in specs:
        raise ConfigError(f"--controller: {short_repr(controller)} is not one of the study's ({', '.join(specs)})")
    levels = [lv.name for lv in cfg.montecarlo.levels]
    if level not in levels:
        raise ConfigError(f"--level: {short_repr(level)} is not one of the study's ({', '.join(levels)})")
    if worst is None and (isinstance(run, bool) or not isinstance(run, int) or not 0 <= run <= cfg.montecarlo.runs):
        raise ConfigError(f"--run: must be within 0..{cfg.montecarlo.runs}, got {short_repr(run)}")
    spec = specs[controller]
    table = None
    if spec.uses_table:
        key = f"{case}--{controller}" if not version_before_controllers(meta) else case
        table = study_table(study_dir, key, meta["table_hashes"].get(key))
    context = make_context(cfg, {(case, controller): make_controller(spec.kind, table, cfg.inertia, case_obj)})
    which: dict = {"run": run}
    if worst is None:
        row, res = run_one(context, case, controller, level, run, keep=out is not None)
    else:
        hit = worst[(worst["case"] == case) & (worst["controller"] == controller) & (worst["level"] == level)]
        found = hit[hit["metric"] == metric]
        if found.empty:
            have = ", ".join(hit["metric"]) or "none"
            raise ConfigError(f"--metric: {source} has no worst case of {short_repr(metric)} for it (it has: {have})")
        stored = found.iloc[0].to_dict()
        row, res = run_point(context, case, controller, level, stored, keep=out is not None)
        row["metric"] = which["metric"] = metric
        which = {"metric": metric}
    if out is not None:
        out = Path(out)
        cols = trajectory_columns([(row["run"], res)], context.trajectory_stride)
        meta = provenance(
            kind="rerun", study=cfg.name, config_hash=cfg.config_hash, case=case, controller=controller, level=level
        )
        meta.update(which)
        with storage_errors(out), claimed_file(out, "rerun", "--out") as tmp:
            write_parquet_to(tmp, with_units(pa.table(cols), TRAJECTORY_COLUMNS), meta)
    return row, out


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

    def trajectories(
        self, case: str, level: str, runs: list[int] | None = None, controller: str = DEFAULT_CONTROLLER
    ) -> pd.DataFrame:
        """One scenario's samples (optionally only some runs), sorted by run and t (s).

        Only the part files at the partition depth are read; a Parquet file elsewhere below
        ``trajectories/`` is refused, naming it (:func:`~sdre_cli.storage.consistency.trajectory_files`).
        """
        return read_trajectories(self.path, case, level, runs, controller)

    @property
    def missing_runs(self) -> dict[tuple[str, str, str], list[int]]:
        """Per scenario ``(case, controller, level)`` with rows, the runs of the stored config that have
        none (the report names them as missing); empty for a whole study."""
        return missing_runs(self.runs, self.meta)


def open_study(path: str | Path) -> StudyResult:
    """Open a study result written by :func:`run_study` (or ``sdre montecarlo``).

    ``runs.parquet`` is checked as :func:`~sdre_cli.storage.results.read_runs` checks it: every
    column and provenance field, one row per scenario and run.

    Raises
    ------
    StorageError
        When ``path`` is not a whole study result, or its runs table is damaged (one line naming
        the file and the field, column or row).
    """
    runs, meta = read_runs(Path(path))
    return StudyResult(Path(path), runs, meta)
