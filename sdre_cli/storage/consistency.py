"""Is a study directory one study? Provenance checks and an index of the trajectories present.

Every file of a study records, in its Parquet footer (key ``sdre``), the config
hash and the gain-table content hashes of the run that wrote it. A study
directory is *consistent* when every trajectory part file has the config hash
and the gain-table hashes of ``runs.parquet``, and every ``tables/<key>.parquet``
that ``runs.parquet`` records is there and its content hashes to the recorded value
(``<case>--<controller>``; ``<case>`` in a study of schema version 3 or older), as
``sdre rerun`` requires. (A table's own ``config_hash`` may legitimately differ: a
table is reused by a later study with the same table key; its content hash is its
identity.)

Only the part files at the partition depth are data (:func:`trajectory_files`); a
Parquet file anywhere else below ``trajectories/`` is refused by name. Of the part
files only footers are read, never the data, so the check takes milliseconds per
file even for thousands of them. The same pass finds which runs each part file
holds (from the ``run`` column's min/max statistics), so missing part files can
be named as missing runs. The gain tables, a few MB at most, are read whole.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from sdre_cli.core.gain_table import GainTable
from sdre_cli.errors import StorageError
from sdre_cli.storage.parquet import read_meta
from sdre_cli.storage.schema import DEFAULT_CONTROLLER, TRAJECTORY_COLUMNS, version_before_controllers
from sdre_cli.storage.tables import content_hash, read_table
from sdre_cli.storage.validate import check_file_hashes

RUNS_FILE = "runs.parquet"
TRAJ_DIR = "trajectories"
TABLES_DIR = "tables"


@dataclass
class TrajectoryIndex:
    """Which runs have trajectories on disk, per scenario.

    Attributes
    ----------
    runs : dict[tuple[str, str, str], set[int]]
        ``(case, controller, level)`` -> run numbers found in that scenario's part files.
    parts : int
        Number of part files read.
    """

    runs: dict[tuple[str, str, str], set[int]] = field(default_factory=dict)
    parts: int = 0

    def present(self, case: str, level: str, controller: str = DEFAULT_CONTROLLER) -> set[int]:
        """Runs of ``(case, controller, level)`` whose trajectories are on disk (empty when none)."""
        return self.runs.get((case, controller, level), set())


def _footer(path: Path) -> pq.FileMetaData:
    try:
        return pq.read_metadata(path)
    except (pa.ArrowException, OSError) as exc:
        raise StorageError(f"{path}: not a readable Parquet file ({str(exc).splitlines()[0]})") from None


def _meta(md: pq.FileMetaData, path: Path) -> dict:
    return read_meta(md.schema.to_arrow_schema(), path)


PART_FILES = "part-*.parquet"
"""Names of the trajectory part files in a partition directory."""

LAYOUT = "trajectories/case=C/controller=X/level=L/part-*.parquet"
LAYOUT_BEFORE_V4 = "trajectories/case=C/level=L/part-*.parquet"


def controller_layout(study_dir: Path) -> bool:
    """Whether the study's trajectories are partitioned ``case=/controller=/level=`` (schema version 4
    on) rather than ``case=/level=``: by the schema version of ``runs.parquet``, or, without one (a
    commit cut short), by the directories present."""
    runs_path = Path(study_dir) / RUNS_FILE
    if runs_path.is_file():
        return not version_before_controllers(_meta(_footer(runs_path), runs_path))
    for case_dir in sorted((Path(study_dir) / TRAJ_DIR).glob("case=*")):
        for sub in sorted(case_dir.iterdir()) if case_dir.is_dir() else []:
            return sub.name.startswith("controller=")
    return True


def _partition(path: Path, root: Path, controllers: bool) -> tuple[str, str, str] | None:
    """``(case, controller, level)`` from ``root/case=C/controller=X/level=L/part-*.parquet`` (or, in a
    study of schema version 3 or older, ``root/case=C/level=L/part-*.parquet``, controller
    ``sdre-table``); None for any other path."""
    parts = path.relative_to(root).parts
    if not controllers and len(parts) == 3:
        parts = (parts[0], f"controller={DEFAULT_CONTROLLER}", *parts[1:])
    elif not controllers or len(parts) != 4:
        return None
    keys = ("case=", "controller=", "level=")
    if not all(p.startswith(k) and len(p) > len(k) for p, k in zip(parts, keys)) or not path.match(PART_FILES):
        return None
    return tuple(p[len(k) :] for p, k in zip(parts, keys))


def trajectory_files(study_dir: Path, controllers: bool | None = None) -> list[tuple[Path, tuple[str, str, str]]]:
    """The trajectory part files of a study and the scenario of each, sorted by path.

    Only ``*.parquet`` files at the exact partition depth count (:data:`LAYOUT`, or for a study
    of schema version 3 or older :data:`LAYOUT_BEFORE_V4`; ``controllers`` says which, None: ask
    :func:`controller_layout`). Other files (a user's notes) are ignored, as are hidden ones (a
    writer's temporary files).

    Raises
    ------
    StorageError
        Naming a ``*.parquet`` file anywhere else below ``trajectories/`` (a copy of another
        study's part file in ``trajectories/backup/`` would otherwise be read as data).
    """
    root = Path(study_dir) / TRAJ_DIR
    if not root.is_dir():
        return []
    if controllers is None:
        controllers = controller_layout(study_dir)
    out = []
    for path in sorted(root.rglob("*.parquet")):
        if path.name.startswith(".") or not path.is_file():
            continue
        scenario = _partition(path, root, controllers)
        if scenario is None:
            layout = LAYOUT if controllers else LAYOUT_BEFORE_V4
            raise StorageError(f"{path}: a Parquet file outside the trajectory layout {layout}; move it out of {root}")
        out.append((path, scenario))
    return out


def _check_part_schema(md: pq.FileMetaData, path: Path) -> None:
    """A part file has every trajectory column, ``run`` integer without nulls, the rest numbers."""
    schema = md.schema.to_arrow_schema()
    for name in TRAJECTORY_COLUMNS:
        if name not in schema.names:
            raise StorageError(f"{path}: wrong schema: missing column {name!r}")
        t = schema.field(name).type
        want, ok = ("integers", pa.types.is_integer(t)) if name == "run" else ("numbers", pa.types.is_floating(t))
        if not ok:
            raise StorageError(f"{path}: column {name!r}: must be {want}, got {t}")
    col = schema.names.index("run")
    nulls = 0
    for g in range(md.num_row_groups):
        stats = md.row_group(g).column(col).statistics
        nulls += stats.null_count if stats is not None and stats.has_null_count else 0
    if nulls:
        raise StorageError(f"{path}: column 'run': {nulls} null value{'s' if nulls > 1 else ''}")


def _part_runs(md: pq.FileMetaData, path: Path) -> set[int]:
    """Run numbers in a part file, from the ``run`` column's statistics (the column itself as a fallback).

    A part file holds a contiguous batch of runs, each with the same number of samples.
    """
    names = md.schema.names
    if "run" not in names:
        raise StorageError(f"{path}: wrong schema: missing column 'run'")
    if md.num_rows == 0:
        return set()
    col = names.index("run")
    lo, hi = None, None
    for g in range(md.num_row_groups):
        stats = md.row_group(g).column(col).statistics
        if stats is None or not stats.has_min_max:
            lo = None
            break
        lo = stats.min if lo is None else min(lo, stats.min)
        hi = stats.max if hi is None else max(hi, stats.max)
    if lo is not None and hi >= lo and md.num_rows % (int(hi) - int(lo) + 1) == 0:
        return set(range(int(lo), int(hi) + 1))
    try:  # no usable statistics: read the one small column
        runs = pq.read_table(path, columns=["run"]).column("run").to_pylist()
    except (pa.ArrowException, OSError) as exc:
        raise StorageError(f"{path}: not a readable Parquet file ({str(exc).splitlines()[0]})") from None
    return {int(r) for r in runs if r is not None}


def check_consistent(study_dir: Path) -> TrajectoryIndex:
    """Check that every file of ``study_dir`` comes from the study run of its ``runs.parquet``.

    Compares the config hash and gain-table hashes of ``runs.parquet`` with those of every
    trajectory part file (:func:`trajectory_files`: a Parquet file outside the layout is an
    error), and reads every gain table that ``runs.parquet`` records, checking its content
    hash (:func:`check_study_tables`). Reads only the footers of the part files.

    Parameters
    ----------
    study_dir : Path
        A study directory written by ``sdre montecarlo``.

    Returns
    -------
    TrajectoryIndex
        The runs whose trajectories are present, per scenario.

    Raises
    ------
    StorageError
        Naming the first file that does not parse, is missing (a gain table), is out of place
        or comes from another study run, e.g. ``<file>: from another study run (config hash X,
        runs.parquet has Y)``.
    """
    study_dir = Path(study_dir)
    runs_path = study_dir / RUNS_FILE
    if not runs_path.is_file():
        raise StorageError(f"{study_dir}: not a study result (no {RUNS_FILE})")
    runs_meta = _meta(_footer(runs_path), runs_path)
    config_hash, table_hashes = check_file_hashes(runs_meta, runs_path)

    index = TrajectoryIndex()
    for path, scenario in trajectory_files(study_dir, not version_before_controllers(runs_meta)):
        md = _footer(path)
        ch, th = check_file_hashes(_meta(md, path), path)
        if ch != config_hash:
            raise StorageError(f"{path}: from another study run (config hash {ch}, {RUNS_FILE} has {config_hash})")
        if th != table_hashes:
            case = next(c for c in sorted(set(th) | set(table_hashes)) if th.get(c) != table_hashes.get(c))
            raise StorageError(
                f"{path}: from another study run (gain-table hash of {case} {th.get(case)}, "
                f"{RUNS_FILE} has {table_hashes.get(case)})"
            )
        _check_part_schema(md, path)
        index.runs.setdefault(scenario, set()).update(_part_runs(md, path))
        index.parts += 1
    check_study_tables(study_dir, table_hashes)
    return index


def study_table(study_dir: Path, key: str, expected: str | None) -> GainTable:
    """The gain table ``tables/<key>.parquet`` of a study, read and checked: its content against its
    own recorded hash and against ``expected``, the hash ``runs.parquet`` records for ``key``.

    Raises
    ------
    StorageError
        ``<file>: missing; rerun ...`` (a ``build-table`` killed in its commit leaves a study
        without its tables), or naming a table that does not parse or is not the study's.
    """
    path = Path(study_dir) / TABLES_DIR / f"{key}.parquet"
    if not path.is_file():
        raise StorageError(
            f"{path}: missing; rerun `sdre build-table` or `sdre montecarlo` with the study's config to restore it"
        )
    table, _ = read_table(path)
    got = content_hash(table)
    if got != expected:
        raise StorageError(
            f"{path}: from another study run (content hash {got}, {RUNS_FILE} has {expected} for {key}): "
            "not the table the study ran with"
        )
    return table


def check_study_tables(study_dir: Path, table_hashes: dict[str, str]) -> None:
    """Every gain table that ``runs.parquet`` records (``table_hashes``: key -> content hash) is
    there and has that content (:func:`study_table`), as ``sdre rerun`` requires."""
    for key, expected in table_hashes.items():
        study_table(study_dir, key, expected)


def run_ranges(runs: set[int] | list[int]) -> str:
    """Run numbers as compact ranges, e.g. ``{0, 1, 2, 5, 7, 8}`` -> ``"0-2, 5, 7-8"``."""
    out: list[str] = []
    ordered = sorted(set(runs))
    i = 0
    while i < len(ordered):
        j = i
        while j + 1 < len(ordered) and ordered[j + 1] == ordered[j] + 1:
            j += 1
        out.append(str(ordered[i]) if i == j else f"{ordered[i]}-{ordered[j]}")
        i = j + 1
    return ", ".join(out)
