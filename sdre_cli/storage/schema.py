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
Readers accept :data:`READABLE_VERSIONS` and refuse any other by name; in the runs
of a version 1 or 2 file they fill the missing metrics (:data:`FILLED_BEFORE_V3`):
``max_command_torque_Nm = max_torque_Nm`` (there was no actuator clip),
``saturated_fraction = 0.0`` (no limit) and ``off_grid_fraction = NaN`` (unknown).
"""

from __future__ import annotations

from typing import Any

import pyarrow as pa

from sdre_cli.core.gain_table import AXES, GAIN_COLUMNS
from sdre_cli.core.metrics import METRIC_UNITS
from sdre_cli.errors import StorageError
from sdre_cli.study.dispersion import INERTIA_ENTRIES

SCHEMA_VERSION = 4
"""Schema version of the files this sdre writes."""

READABLE_VERSIONS = (1, 2, 3, 4)
"""Schema versions this sdre reads."""

DEFAULT_CONTROLLER = "sdre-table"
"""The controller of a run whose file has no ``controller`` column (schema version 1)."""

FILLED_BEFORE_V3 = ("max_command_torque_Nm", "saturated_fraction", "off_grid_fraction")
"""Run columns added in schema version 3, filled when reading an older file (see the module docstring)."""

RUN_COLUMNS: dict[str, str] = {
    "case": "-",
    "controller": "-",
    "level": "-",
    "run": "-",
    "status": "-",
    "reason": "-",
    "redraws": "-",
    **{name: "kg m^2" for name, _ in INERTIA_ENTRIES},
    **METRIC_UNITS,
    "n_steps": "-",
    "n_rejected": "-",
}
"""Columns of ``runs.parquet``, in order, and their units: one row per scenario x run.

``Ixx ... Iyz`` are the run's true inertia (paper eq. 11 layout); the metrics
are those of :mod:`sdre_cli.core.metrics`.
"""

_RUN_TEXT = ("case", "controller", "level", "status", "reason")
_RUN_INTEGERS = ("run", "redraws", "n_steps", "n_rejected")
RUN_SCHEMA = pa.schema(
    [
        (c, pa.large_string() if c in _RUN_TEXT else pa.int64() if c in _RUN_INTEGERS else pa.float64())
        for c in RUN_COLUMNS
    ]
)
"""Arrow types of :data:`RUN_COLUMNS` (the types pandas gives ``runs.parquet``): rows build a
table in a seventh of the time a DataFrame takes."""

TRAJECTORY_COLUMNS: dict[str, str] = {
    "run": "-",
    "t": "s",
    "sigma_1": "-",
    "sigma_2": "-",
    "sigma_3": "-",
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

CHECK_COLUMNS: dict[str, str] = {"p_min_eig": "-", "care_residual": "-", "closed_loop_max_real": "1/s"}
"""Validation figures of each gain-table point (see :class:`~sdre_cli.core.riccati.CareCheck`)."""

TABLE_COLUMNS: dict[str, str] = {
    **{a: ("rad/s" if a.startswith("omega") else "-") for a in AXES},
    **{g: "-" for g in GAIN_COLUMNS},
    **CHECK_COLUMNS,
}
"""Columns of a gain table: the breakpoint's six coordinates, the 18 gains ``k_ij`` (paper eq. 24;
units follow from ``u = -K x`` in N m), the validation figures."""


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
