"""Starting the report's workers before the report's own imports (:func:`early_executor`): this module
imports neither the figures nor pandas. :class:`sdre_cli.report.jobs.Workers` takes the executor over."""

from __future__ import annotations

import importlib
import os
from pathlib import Path

from sdre_cli.storage.results import RUNS_FILE, TRAJ_DIR
from sdre_cli.study.executors import Executor, LokyExecutor, usable_cores

PARALLEL_FROM = 4
"""Tasks from which a map of the report runs on all cores (fewer run in its own process)."""


def pool(cores: int, helps: bool = True) -> Executor:
    """The report's worker pool on ``cores`` cores (2 or more): one worker fewer than the cores when the
    report's own process takes tasks too (``helps``, :class:`sdre_cli.report.jobs.Running`). On the 2-core
    machine a second worker cost its boot (1.2-1.5 s of CPU, importing the report) and a third process on two
    cores. Else (a large study, whose runs table fills the report's process) one per core."""
    return LokyExecutor(cores - 1 if helps else cores, warm_up=_warm)


def _warm() -> None:
    """A worker's first task: importing what the report's tasks use (:mod:`sdre_cli.report.jobs`: the figures,
    matplotlib, pandas, pyarrow; 1.2-1.5 s of CPU), named rather than imported here, since that module imports
    this one."""
    importlib.import_module("sdre_cli.report.jobs")


def _pairs_on_disk(study_dir: Path) -> int:
    """The (case, controller) directories of the study's trajectories (``case=*/controller=*``; a study of
    schema version 3 or older has no controller level: its cases), without reading a file."""
    try:
        cases = [d for d in os.scandir(Path(study_dir) / TRAJ_DIR) if d.is_dir() and d.name.startswith("case=")]
        ctrls = [[c for c in os.scandir(d.path) if c.is_dir() and c.name.startswith("controller=")] for d in cases]
    except OSError:
        return 0
    return sum(max(1, len(c)) for c in ctrls)


def early_executor(study_dir: Path) -> Executor | None:
    """The report's workers, started now, when the report of ``study_dir`` will use them: it has a
    ``runs.parquet`` and its trajectories hold at least two (case, controller)s, each a nominal-run and
    a Monte Carlo figure job at least (:func:`~sdre_cli.report.jobs.plan`), :data:`PARALLEL_FROM` jobs;
    else None (the render starts them when its jobs need them). Read from the directory names only, so
    that the workers' boot overlaps the report's own imports (about a second of CPU)."""
    enough = (Path(study_dir) / RUNS_FILE).is_file() and 2 * _pairs_on_disk(study_dir) >= PARALLEL_FROM
    return pool(usable_cores()) if enough and usable_cores() > 1 else None
