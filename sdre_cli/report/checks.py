"""What the report reads and checks before it writes anything: the study (:func:`check_study`) and
the place of the report (:func:`check_out_dir`)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from sdre_cli.errors import StorageError
from sdre_cli.report.names import distinct
from sdre_cli.storage.consistency import TrajectoryIndex, check_consistent
from sdre_cli.storage.results import RUNS_FILE, TRAJ_DIR, dataset_meta, kept_runs, read_runs
from sdre_cli.storage.validate import expected_scenarios, missing_runs


@dataclass(frozen=True)
class CheckedStudy:
    """A study read and checked for its report (:func:`check_study`).

    Attributes
    ----------
    runs, meta
        ``runs.parquet`` and its provenance (:func:`~sdre_cli.storage.results.read_runs`).
    index
        The runs whose trajectories are on disk.
    config
        The stored (normalized) config.
    present, missing
        The scenarios ``(case, controller, level)`` with rows, in order, and those of the config without any.
    lacking
        Per present scenario, the run numbers of the config that have no row.
    """

    runs: pd.DataFrame
    meta: dict
    index: TrajectoryIndex
    config: dict
    present: list
    missing: list
    lacking: dict


def check_study(study_dir: Path) -> CheckedStudy:
    """Everything the report reads and checks before it writes anything: ``runs.parquet`` (every
    column and provenance field, one row per run), every trajectory part file's provenance and
    place, every gain table's content hash, and which scenarios and runs are missing. Writes nothing.

    Raises
    ------
    StorageError
        In one line naming the file and the field, the column or the row.
    """
    runs, meta = read_runs(study_dir)
    index = check_consistent(study_dir)  # files of one study run, tables included, before anything is written
    if kept_runs(meta) != 0:  # a study that keeps no trajectory (montecarlo.trajectories: none) has none
        dataset_meta(study_dir)  # the trajectories must exist and parse before anything is written
    config = meta["config"]
    present = distinct(runs, ["case", "controller", "level"])
    missing = [s for s in expected_scenarios(config) if s not in present]
    return CheckedStudy(runs, meta, index, config, present, missing, missing_runs(runs, meta))


def check_out_dir(study_dir: Path, out_dir: Path) -> None:
    """Refuse a report directory that is the study itself, a parent of it, or inside its data entries."""
    study, out = study_dir.resolve(), out_dir.resolve()
    if out == study or out in study.parents:
        raise StorageError(f"{out_dir}: is the study directory {study_dir} or holds it; choose another --out")
    for entry in (RUNS_FILE, TRAJ_DIR, "tables"):
        data = study / entry
        if out == data or data in out.parents:
            raise StorageError(f"{out_dir}: is inside the study's {entry}; choose another --out")
