"""The schema of sdre's Parquet files: every column's name and unit, in one place.

Files carry ``schema_version`` in their ``sdre`` provenance. Version 1 (files
written before the key existed) has no ``controller`` column in
``runs.parquet``; readers treat every such run as ``sdre-table``. Version 2
adds that column. Version 3 adds the metrics ``max_command_torque_Nm``,
``saturated_fraction`` and ``off_grid_fraction`` (:mod:`sdre_cli.core.metrics`).
Version 4 crosses cases with controllers: trajectories are partitioned
``case=/controller=/level=`` (before: ``case=/level=``, all ``sdre-table``), gain
tables are ``tables/<case>--<controller>.parquet`` (before: ``tables/<case>.parquet``),
and the provenance records which trajectories were kept (``trajectories``).
Version 5 puts every column's unit in the files (below), renames ``effort_Ns`` to
``effort_Nms`` (:data:`RENAMED_BEFORE_V5`; it was in N m s all along), stores ``reason`` as null
for an ok run (was ``""``), and adds the metric ``rms_torque_Nm`` and the ``disp_`` columns, each
run's point of its level's uncertainty set (:data:`~sdre_cli.study.dispersion.DISPERSION_COLUMNS`).
Version 6 adds each run's linear figures (docs/model.md §M14, :data:`LINEAR_COLUMNS`): the closed
loop's slowest time constant and least damping ratio at its equilibrium (``cl_``, every run with
``analysis.poles: all``, null otherwise), and
its disk margins at the plant input (``disk_``, every run with ``analysis.margins: all``, null
otherwise). Readers accept :data:`READABLE_VERSIONS` and refuse any other by name; in the runs
of a version 1 or 2 file they fill the missing metrics (:data:`FILLED_BEFORE_V3`):
``max_command_torque_Nm = max_torque_Nm`` (there was no actuator clip),
``saturated_fraction = 0.0`` (no limit) and ``off_grid_fraction = NaN`` (unknown). In the runs
of a version 1 to 4 file they rename ``effort_Ns``, read an ok run's ``reason`` ``""`` as null, and
fill ``rms_torque_Nm`` and the ``disp_`` columns with NaN (unknown, :data:`FILLED_BEFORE_V5`); the
filled columns are listed under ``filled_columns`` of the provenance the reader returns. In the
runs of a version 1 to 5 file the columns of version 6 read as null (unknown,
:data:`FILLED_BEFORE_V6`), listed there too.

Units. Every column's unit is declared here (:data:`RUN_COLUMNS`, :data:`TRAJECTORY_COLUMNS`,
:data:`TABLE_COLUMNS`) and nowhere else, and every file sdre writes carries it in its Arrow
field metadata under the key ``unit`` (:func:`with_units`). The spelling is UDUNITS':
``"N m"``, ``"kg m^2"``, ``"rad/s"``, and ``"1"`` for a dimensionless number (counts, fractions,
MRP components, ``cost_J``). A column that holds no number (``case``, ``controller``, ``level``,
``status``, ``reason``) has no unit: its value here is None and its field no ``unit`` key.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import pyarrow as pa

from sdre_cli.core.gain_table import AXES, GAIN_COLUMNS
from sdre_cli.core.metrics import METRIC_UNITS
from sdre_cli.errors import StorageError
from sdre_cli.study.dispersion import DISPERSION_COLUMNS, INERTIA_ENTRIES

SCHEMA_VERSION = 6
"""Schema version of the files this sdre writes."""

READABLE_VERSIONS = (1, 2, 3, 4, 5, 6)
"""Schema versions this sdre reads."""

DEFAULT_CONTROLLER = "sdre-table"
"""The controller of a run whose file has no ``controller`` column (schema version 1)."""

FILLED_BEFORE_V3 = ("max_command_torque_Nm", "saturated_fraction", "off_grid_fraction")
"""Run columns added in schema version 3, filled when reading an older file (see the module docstring)."""

FILLED_BEFORE_V5 = ("rms_torque_Nm", *DISPERSION_COLUMNS)
"""Run columns added in schema version 5, read as NaN (unknown) from an older file."""

RENAMED_BEFORE_V5 = {"effort_Ns": "effort_Nms"}
"""Run columns of a file of schema version 4 or older that readers rename (old name -> new name):
``effort_Ns`` was in N m s all along."""

DIMENSIONLESS = "1"
"""The unit of a dimensionless number (the SI and UDUNITS convention)."""

UNIT_KEY = b"unit"
"""The Arrow field metadata key of a column's unit."""

LINEAR_COLUMNS: dict[str, str] = {
    "cl_slowest_time_constant_s": "s",
    "cl_min_damping": DIMENSIONLESS,
    "disk_margin": DIMENSIONLESS,
    "disk_gain_margin_dB": "dB",
    "disk_phase_margin_deg": "deg",
}
"""The linear figures of a run's closed loop (docs/model.md §M14) and their units: the slowest time
constant ``max -1/Re s`` and the least damping ratio ``min -Re s/|s|`` of its poles
(:data:`sdre_cli.core.linear_jit.LINEAR_COLUMNS`, ``inf`` and negative for an unstable loop), and the
balanced multiloop disk margin at the plant input, ``alpha`` with its gain (dB) and phase (deg)
variations (:data:`sdre_cli.study.margins.MARGIN_COLUMNS`; ``analysis.margins: all``, else null)."""

FILLED_BEFORE_V6 = tuple(LINEAR_COLUMNS)
"""Run columns added in schema version 6, read as null (unknown) from an older file."""

RUN_COLUMNS: dict[str, str | None] = {
    "case": None,
    "controller": None,
    "level": None,
    "run": DIMENSIONLESS,
    "status": None,
    "reason": None,
    "redraws": DIMENSIONLESS,
    **{name: "kg m^2" for name, _ in INERTIA_ENTRIES},
    **METRIC_UNITS,
    "n_steps": DIMENSIONLESS,
    "n_rejected": DIMENSIONLESS,
    **DISPERSION_COLUMNS,
    **LINEAR_COLUMNS,
}
"""Columns of ``runs.parquet``, in order, and their units (None: not a number): one row per
scenario x run.

``Ixx ... Iyz`` are the run's true inertia (paper eq. 11 layout); the metrics
are those of :mod:`sdre_cli.core.metrics`; the ``disp_`` columns the run's point of its level's
uncertainty set (:mod:`sdre_cli.study.dispersion`, NaN where the level has no such parameter);
the linear figures :data:`LINEAR_COLUMNS`.
"""

_RUN_TEXT = ("case", "controller", "level", "status", "reason")
_RUN_INTEGERS = ("run", "redraws", "n_steps", "n_rejected")


def unit_metadata(unit: str | None) -> dict[bytes, bytes] | None:
    """The Arrow field metadata of a column of ``unit`` (None: a column that is not a number)."""
    return None if unit is None else {UNIT_KEY: unit.encode()}


RUN_SCHEMA = pa.schema(
    [
        pa.field(
            c,
            pa.large_string() if c in _RUN_TEXT else pa.int64() if c in _RUN_INTEGERS else pa.float64(),
            metadata=unit_metadata(u),
        )
        for c, u in RUN_COLUMNS.items()
    ]
)
"""Arrow types of :data:`RUN_COLUMNS` (the types pandas gives ``runs.parquet``): rows build a
table in a seventh of the time a DataFrame takes."""

TRAJECTORY_COLUMNS: dict[str, str] = {
    "run": DIMENSIONLESS,
    "t": "s",
    "sigma_1": DIMENSIONLESS,
    "sigma_2": DIMENSIONLESS,
    "sigma_3": DIMENSIONLESS,
    "omega_1": "rad/s",
    "omega_2": "rad/s",
    "omega_3": "rad/s",
    "tau_1": "N m",
    "tau_2": "N m",
    "tau_3": "N m",
}
"""Columns of a trajectory part file: MRP sigma relative to the orbit frame, ``omega_e`` and the
applied torque (the torque the plant felt). ``case``, ``controller`` and ``level`` come from the
partition path."""

CHECK_COLUMNS: dict[str, str] = {
    "p_min_eig": DIMENSIONLESS,
    "care_residual": DIMENSIONLESS,
    "closed_loop_max_real": "1/s",
}
"""Validation figures of each gain-table point (see :class:`~sdre_cli.core.riccati.CareCheck`):
``p_min_eig`` is an eigenvalue of the Riccati solution ``P``, whose entries mix units, so it is
read as a number; ``care_residual`` is relative to ``||Q||``."""

TABLE_COLUMNS: dict[str, str] = {
    **{a: ("rad/s" if a.startswith("omega") else DIMENSIONLESS) for a in AXES},
    # u = -K x in N m: the gains on sigma (j = 1..3) are N m, those on omega_e (rad/s) N m s.
    **{g: ("N m" if int(g[-1]) <= 3 else "N m s") for g in GAIN_COLUMNS},
    **CHECK_COLUMNS,
}
"""Columns of a gain table: the breakpoint's six coordinates, the 18 gains ``k_ij`` (paper eq. 24;
row ``i`` of the torque, column ``j`` of the state ``[sigma, omega_e]``), the validation figures."""


def with_units(table: pa.Table, units: dict[str, str | None]) -> pa.Table:
    """``table`` with each column's unit of ``units`` in its Arrow field metadata (key
    :data:`UNIT_KEY`); a column with no unit (None) or not in ``units`` gets none, and any other
    field metadata is kept. The data is not copied."""
    fields = []
    for f in table.schema:
        meta = dict(f.metadata or {})
        meta.pop(UNIT_KEY, None)
        unit = units.get(f.name)
        if unit is not None:
            meta[UNIT_KEY] = unit.encode()
        fields.append(f.with_metadata(meta) if meta else f.remove_metadata())
    return pa.Table.from_arrays(table.columns, schema=pa.schema(fields, metadata=table.schema.metadata))


def trajectory_table(columns: Mapping[str, np.ndarray]) -> pa.Table:
    """The kept trajectories ``columns`` (:data:`TRAJECTORY_COLUMNS`, 1-D numeric arrays) as a table with
    their units, the arrays shared, not copied.

    Built from the arrays' buffers, past pyarrow's conversion, which imports pandas at its first call:
    a run thread that stages its batch while pandas loads on another thread (a study on threads)
    waited for that import, 130 to 220 ms once a study, with a core idle.
    """
    arrays = []
    for values in columns.values():
        values = np.ascontiguousarray(values)
        arrays.append(
            pa.Array.from_buffers(pa.from_numpy_dtype(values.dtype), len(values), [None, pa.py_buffer(values)])
        )
    return with_units(pa.Table.from_arrays(arrays, names=list(columns)), TRAJECTORY_COLUMNS)


def check_version(meta: dict[str, Any], path: object) -> int:
    """The schema version of a file's provenance (1 when absent).

    Raises
    ------
    StorageError
        When the version is not one this sdre reads.
    """
    version = meta.get("schema_version", 1)
    if version not in READABLE_VERSIONS:
        readable = ", ".join(str(v) for v in READABLE_VERSIONS)
        raise StorageError(f"{path}: schema version {version!r} is not one this sdre reads ({readable})")
    return int(version)


def version_before_controllers(meta: dict[str, Any]) -> bool:
    """Whether a study file predates the crossing of cases with controllers (schema version < 4):
    its tables are keyed by case alone and its trajectories have no ``controller=`` partition."""
    return int(meta.get("schema_version", 1)) < 4
