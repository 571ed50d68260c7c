"""A study being written: its staging directory, finished batches made durable, resumable.

A study is built in ``DIR/.study-staging/`` and moved into place only when it
is complete (:func:`sdre_cli.storage.directory.commit_entries`). Until then
nothing under the final names looks whole. Inside the staging directory:

- ``study.json``: the config hash and the master seed of the study being built;
- ``tables/``: the gain tables;
- ``trajectories/case=<c>/controller=<x>/level=<l>/part-<batch>.parquet``: the
  kept trajectories of each finished batch;
- ``batches/case=<c>/controller=<x>/level=<l>/rows-<batch>.parquet``: the rows
  of each finished batch. A batch is finished when its rows file is there: it
  is written after the batch's trajectory part, and both are fsynced with their
  directories (:func:`~sdre_cli.storage.atomic.atomic_path`), so a batch that
  survives a SIGKILL or a power cut is whole.

``sdre montecarlo --resume`` reopens the staging directory of a killed study
with the same config hash and recomputes only the batches without a rows file.
A plain run refuses a directory holding one; ``--overwrite`` discards it.
"""

from __future__ import annotations

import json
import queue
import threading
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pyarrow as pa
import pyarrow.parquet as pq

if TYPE_CHECKING:
    import pandas as pd

from sdre_cli.errors import StorageError
from sdre_cli.storage.atomic import atomic_path, commit_file, make_durable_dirs, remove, remove_temporaries
from sdre_cli.storage.ownership import STUDY_STAGING
from sdre_cli.storage.parquet import read_table_file, stage_parquet
from sdre_cli.storage.schema import RUN_COLUMNS, RUN_SCHEMA, trajectory_table
from sdre_cli.study.montecarlo import Task, TaskResult

STAGING_INFO = "study.json"
BATCH_DIR = "batches"
TRAJ_DIR = "trajectories"

KILLED = "a killed study is here: --resume to continue it, --overwrite to discard it"
"""What a plain run says of a directory holding a killed study's staging directory."""


def scenario_dir(root: Path, case: str, controller: str, level: str) -> Path:
    """The hive partition directory of one scenario under ``root``."""
    return Path(root) / f"case={case}" / f"controller={controller}" / f"level={level}"


def killed_staging(out_dir: Path) -> list[Path]:
    """Staging directories of studies that were cut short (the caller holds the directory's lock,
    so whoever wrote them is gone): ours, and the ``.staging-<pid>`` of older sdre versions."""
    out_dir = Path(out_dir)
    found = [out_dir / STUDY_STAGING] if (out_dir / STUDY_STAGING).is_dir() else []
    found += [p for p in out_dir.glob(".staging-*") if p.is_dir() and p.name.removeprefix(".staging-").isdigit()]
    return found


@dataclass(frozen=True)
class StagedBatch:
    """A finished task whose trajectory part is written under its temporary name
    (:meth:`StudyStaging.stage_batch`): the task, the (temporary, final) pair for :func:`commit_files`,
    and the task's rows, which the :class:`BatchWriter`'s thread stages after it."""

    task: Task
    staged: list[tuple[Path, Path]]
    rows: list[dict]


class StudyStaging:
    """The staging directory of one study (see the module docstring).

    Use :meth:`open`; then :meth:`done_batches`, :meth:`stage` (then :func:`commit_files`) for every finished
    task, and :meth:`rows` once all are written.
    """

    def __init__(self, path: Path):
        self.path = Path(path)
        self.trajectory_meta: dict = {}
        """Provenance of the trajectory parts (set once the study's tables are known)."""

    @classmethod
    def open(
        cls,
        out_dir: Path,
        info: dict[str, Any],
        resume: bool = False,
        overwrite: bool = False,
    ) -> StudyStaging:
        """The staging directory of the study ``info`` (``config_hash``, ``seed``) under ``out_dir``.

        A new one, unless ``resume``: then the killed study's, which must have the same config hash.
        ``overwrite`` discards a killed study's staging directory.

        Raises
        ------
        StorageError
            When a killed study is there and neither ``resume`` nor ``overwrite``; when ``resume``
            finds no killed study, or one of another config.
        """
        out_dir = Path(out_dir)
        killed = cls.check(out_dir, info["config_hash"], resume, overwrite)
        path = out_dir / STUDY_STAGING
        if resume:
            remove_temporaries(path)  # files a killed writer had not renamed yet
            return cls(path)
        for p in killed:
            remove(p)
        make_durable_dirs(path)
        with atomic_path(path / STAGING_INFO, durable=True) as tmp:
            tmp.write_text(json.dumps(info, sort_keys=True) + "\n")
        return cls(path)

    @staticmethod
    def check(out_dir: Path, config_hash: str, resume: bool = False, overwrite: bool = False) -> list[Path]:
        """Raise what :meth:`open` would raise for ``out_dir``, writing nothing; returns the killed
        studies' staging directories there (which ``overwrite`` discards)."""
        killed = killed_staging(out_dir)
        if resume:
            old = _read_info(out_dir / STUDY_STAGING)
            if old is None:
                what = "an unreadable one from an older sdre" if killed else "none"
                raise StorageError(f"{out_dir}: --resume: no killed study to resume here ({what})")
            if old.get("config_hash") != config_hash:
                raise StorageError(
                    f"{out_dir}: --resume: the killed study here ran another config (hash {old.get('config_hash')}, "
                    f"this one {config_hash}); rerun with --overwrite to discard it"
                )
        elif killed and not overwrite:
            raise StorageError(f"{out_dir}: {KILLED}")
        return killed

    def done_batches(self) -> set[tuple[str, str, str, int]]:
        """Keys (case, controller, level, batch) of the batches already finished (their rows file
        is there and readable)."""
        done = set()
        for f in (self.path / BATCH_DIR).glob("case=*/controller=*/level=*/rows-*.parquet"):
            try:
                pq.read_metadata(f)
            except (pa.ArrowException, OSError):
                continue  # not whole: the batch runs again and replaces it
            level_dir, ctrl_dir, case_dir = f.parent, f.parent.parent, f.parent.parent.parent
            done.add(
                (
                    case_dir.name.removeprefix("case="),
                    ctrl_dir.name.removeprefix("controller="),
                    level_dir.name.removeprefix("level="),
                    int(f.stem.removeprefix("rows-")),
                )
            )
        return done

    def done_runs(self, done: Iterable[tuple[str, str, str, int]]) -> int:
        """Runs in the finished batches ``done``."""
        total = 0
        for case, controller, level, batch in done:
            f = scenario_dir(self.path / BATCH_DIR, case, controller, level) / f"rows-{batch:05d}.parquet"
            total += pq.read_metadata(f).num_rows
        return total

    def stage(self, result: TaskResult) -> list[tuple[Path, Path]]:
        """Write one finished task's files under temporary names; returns the (temporary, final)
        pairs for :func:`commit_files`, in order: its trajectory part, then its rows (which mark the
        batch done)."""
        staged = self.stage_trajectories(result)
        try:
            staged.append(self.stage_rows(result.task, result.rows))
        except BaseException:
            for tmp, _ in staged:
                remove(tmp)
            raise
        return staged

    def stage_trajectories(self, result: TaskResult) -> list[tuple[Path, Path]]:
        """The task's trajectory part written under its temporary name: its (temporary, final) pair,
        or none when the task kept no trajectory."""
        if result.trajectories is None:
            return []
        task = result.task
        part_dir = scenario_dir(self.path / TRAJ_DIR, task.case, task.controller, task.level)
        make_durable_dirs(part_dir)
        final = part_dir / f"part-{task.batch:05d}.parquet"
        return [(stage_parquet(final, trajectory_table(result.trajectories), self.trajectory_meta), final)]

    def stage_rows(self, task: Task, rows: list[dict]) -> tuple[Path, Path]:
        """The task's rows written under their temporary name: the (temporary, final) pair."""
        rows_dir = scenario_dir(self.path / BATCH_DIR, task.case, task.controller, task.level)
        make_durable_dirs(rows_dir)
        final = rows_dir / f"rows-{task.batch:05d}.parquet"
        return stage_parquet(final, pa.Table.from_pylist(rows, schema=RUN_SCHEMA)), final

    def stage_batch(self, result: TaskResult) -> StagedBatch | TaskResult:
        """:meth:`stage_trajectories` as the last step of a task that kept trajectories, where the
        task ran: a worker on this machine writes its own batch's trajectory part (the workers in
        parallel) and hands back only its file name and the rows, not the arrays (a kept trajectory
        is 240 kB a run); the :class:`BatchWriter` stages the rows and commits. The rows are not
        written here: pyarrow's first conversion of a list imports pandas, which a study on threads
        loads on a thread of its own while the runs compute, and a run thread would wait for it. A
        task that kept none returns its result as it is: its rows are small, and a worker that
        writes no file never imports pyarrow (0.3 s of CPU)."""
        if result.trajectories is None:
            return result
        return StagedBatch(result.task, self.stage_trajectories(result), result.rows)

    def rows(self, order: dict[str, dict[str, int]]) -> pd.DataFrame:
        """Every finished batch's rows, sorted by case, controller, level (each in ``order[column]``,
        the config's order) and run."""
        files = sorted((self.path / BATCH_DIR).glob("case=*/controller=*/level=*/rows-*.parquet"))
        if not files:
            import pandas as pd  # loaded when the rows are, not by every command

            return pd.DataFrame({c: [] for c in RUN_COLUMNS})
        # Each file read as one (read_table_file): through pyarrow.dataset, 16 batches' rows took twice as long.
        frame = pa.concat_tables([read_table_file(f) for f in files], promote_options="permissive").to_pandas()
        keys = [frame[c].map(order[c]) for c in ("case", "controller", "level")]
        frame = frame.assign(_k0=keys[0], _k1=keys[1], _k2=keys[2])
        frame = frame.sort_values(["_k0", "_k1", "_k2", "run"], kind="stable").drop(columns=["_k0", "_k1", "_k2"])
        return frame.reset_index(drop=True)


def commit_files(staged: list[tuple[Path, Path]]) -> None:
    """Rename staged files (:meth:`StudyStaging.stage`) to their final names durably, in order."""
    for tmp, final in staged:
        commit_file(tmp, final, durable=True)


class BatchWriter:
    """Stores finished batches: ``stage`` writes a batch's files on the caller's thread, a thread of
    its own fsyncs and renames them (:func:`commit_files`), so that the fsyncs overlap the next runs.

    The Parquet writing of a batch that comes back whole stays on the caller's thread: on the
    writer's it held the GIL in pieces that the runs, which hold it too, waited for in whole switch
    intervals (a fifth of a metrics-only run's time). ``put`` stages a result and hands its files
    over (waiting while ``depth`` are queued, so memory stays bounded). ``put_staged`` hands over a
    batch whose trajectory part a worker wrote: only its rows, a few kB, are written on the writer's
    thread (a run thread would wait for pyarrow's import of pandas, :meth:`StudyStaging.stage_batch`).
    Leaving the ``with`` block commits whatever is queued, then re-raises the first error, if any.
    """

    def __init__(
        self,
        stage: Callable[[TaskResult], list[tuple[Path, Path]]],
        stage_rows: Callable[[Task, list[dict]], tuple[Path, Path]],
        depth: int = 4,
    ):
        self._stage = stage
        self._stage_rows = stage_rows
        self._queue: queue.Queue = queue.Queue(maxsize=depth)
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="sdre-batch-writer", daemon=True)

    def __enter__(self) -> BatchWriter:
        self._thread.start()
        return self

    def _run(self) -> None:
        while (item := self._queue.get()) is not None:
            staged = item.staged if isinstance(item, StagedBatch) else item
            try:
                if self._error is not None:
                    raise self._error
                if isinstance(item, StagedBatch):
                    staged = [*staged, self._stage_rows(item.task, item.rows)]
                commit_files(staged)
            except BaseException as exc:  # handed to the caller's thread
                self._error = self._error or exc
                for tmp, _ in staged:  # what was not renamed yet
                    remove(tmp)

    def put(self, result: TaskResult) -> None:
        """Stage one finished task and queue its files; raises the error of an earlier write, if any."""
        if self._error is not None:
            raise self._error
        self._queue.put(self._stage(result))

    def put_staged(self, batch: StagedBatch) -> None:
        """Queue a task staged elsewhere (:meth:`StudyStaging.stage_batch`): this writer's thread stages
        its rows and commits; raises the error of an earlier write, if any."""
        if self._error is not None:
            raise self._error
        self._queue.put(batch)

    def __exit__(self, *exc: object) -> None:
        self._queue.put(None)
        self._thread.join()
        if self._error is not None and exc[0] is None:
            raise self._error


def _read_info(path: Path) -> dict | None:
    try:
        data = json.loads((path / STAGING_INFO).read_text())
    except (OSError, ValueError, UnicodeDecodeError, RecursionError):  # RecursionError: nested past json's limit
        return None
    return data if isinstance(data, dict) else None
