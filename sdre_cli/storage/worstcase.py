"""``worstcase.parquet``: the worst cases a search found (``sdre worstcase``), one row per
(case, controller, level, metric).

The directory (marker kind ``worstcase``) holds this file and the gain tables ``tables/`` the
searches ran with, so ``sdre rerun DIR --metric M ...`` rebuilds a worst case from it alone. The
provenance is a study's (:func:`~sdre_cli.storage.results.study_provenance`: config hash, stored
config, gain-table hashes, master seed) with ``kind: worstcase``.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import pyarrow as pa

from sdre_cli.core.metrics import METRIC_UNITS
from sdre_cli.errors import StorageError
from sdre_cli.storage.parquet import read_parquet, require_columns, write_parquet
from sdre_cli.storage.schema import DIMENSIONLESS, LINEAR_COLUMNS, with_units
from sdre_cli.study.dispersion import DISPERSION_COLUMNS, INERTIA_ENTRIES

if TYPE_CHECKING:  # pandas costs 0.2 s to import; a study that never searches does not pay it
    import pandas as pd

WORSTCASE_FILE = "worstcase.parquet"
WORSTCASE_KIND = "worstcase"

WORSTCASE_COLUMNS: dict[str, str | None] = {
    "case": None,
    "controller": None,
    "level": None,
    "metric": None,
    "value": None,
    "status": None,
    "reason": None,
    **METRIC_UNITS,
    "requirement_margin": DIMENSIONLESS,
    "meets_requirements": None,
    **{name: "kg m^2" for name, _ in INERTIA_ENTRIES},
    **DISPERSION_COLUMNS,
    "runs_used": DIMENSIONLESS,
    "n_steps": DIMENSIONLESS,
    "n_rejected": DIMENSIONLESS,
    **LINEAR_COLUMNS,
}
"""Columns of ``worstcase.parquet``, in order, and their units (None: not a number, or, for
``value``, the unit of the row's ``metric``). ``value`` is the searched metric's worst value,
``+inf`` when that run failed or never settles (its ``settling_time_s`` is then NaN, as in
``runs.parquet``); the metrics, inertia and ``disp_`` columns are those of ``runs.parquet``;
``requirement_margin`` is the run's largest requirement violation over its limit (above 0: it
fails); ``runs_used`` the closed-loop runs of the search. The :data:`LINEAR_COLUMNS` are the
worst case's loop figures (:func:`sdre_cli.study.margins.loop_margins` on its inertia): the
closed-loop poles' slowest time constant and least damping ratio, and the balanced multiloop disk
margin at the plant input with its gain and phase margins."""


_TEXT = ("case", "controller", "level", "metric", "status", "reason")
_INT = ("runs_used", "n_steps", "n_rejected")

WORSTCASE_SCHEMA = pa.schema(
    [
        pa.field(
            name,
            pa.string()
            if name in _TEXT
            else pa.bool_()
            if name == "meets_requirements"
            else pa.int64()
            if name in _INT
            else pa.float64(),
        )
        for name in WORSTCASE_COLUMNS
    ]
)

KEY = ("case", "controller", "level", "metric")
"""What names a row."""


def write_worstcase(path: Path, rows: pd.DataFrame, meta: dict) -> None:
    """Write the worst-case rows (columns :data:`WORSTCASE_COLUMNS`) to ``path``, durably."""
    table = pa.Table.from_pandas(rows[list(WORSTCASE_COLUMNS)], schema=WORSTCASE_SCHEMA, preserve_index=False)
    write_parquet(path, with_units(table, WORSTCASE_COLUMNS), meta, durable=True)


def read_worstcase(directory: Path) -> tuple[pd.DataFrame, dict]:
    """The rows of ``directory/worstcase.parquet`` and its provenance.

    Raises
    ------
    StorageError
        When the file is missing, not a worst-case table, or lacks a column.
    """
    path = Path(directory) / WORSTCASE_FILE
    table, meta = read_parquet(path)
    if meta.get("kind") != WORSTCASE_KIND:
        raise StorageError(f"{path}: not a worst-case table (kind {meta.get('kind')!r})")
    require_columns(table, [c for c in WORSTCASE_COLUMNS if c not in LINEAR_COLUMNS], path)
    rows = table.to_pandas()
    for name in LINEAR_COLUMNS:
        if name not in rows.columns:  # an older worst-case file: its margins were not computed
            rows[name] = float("nan")
    return rows[list(WORSTCASE_COLUMNS)], meta
