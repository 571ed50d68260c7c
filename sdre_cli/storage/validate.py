"""What a study's files claim, checked on read as strictly as a config is.

A study directory may have been edited, copied together from several places or
damaged. Every reader of ``runs.parquet`` (``sdre report``, ``sdre rerun``,
:func:`~sdre_cli.pipeline.open_study`) goes through :func:`check_runs_table` and
:func:`check_runs_meta` first, so that a wrong value gives one line naming the file and
the field (``<file>: sdre metadata: trajectories: must be a mapping, got 'all'``,
``<file>: column 'run': 1 null value``) and never a traceback deeper in.

The columns are checked against :data:`~sdre_cli.storage.schema.RUN_SCHEMA` (names and
Arrow types; the units are in :data:`~sdre_cli.storage.schema.RUN_COLUMNS`): text columns
hold non-null strings (``reason`` may be null), integer columns hold non-null integers
>= 0 (run numbers and counts), float columns hold numbers (null and NaN allowed: a failed
run has no metrics). The provenance is checked field by field, the stored config
(``config``, the normalized config) in the parts the readers use. The rows must be one per
scenario and run, each scenario and run one of the stored config's.
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any, NoReturn

import numpy as np
import pyarrow as pa

if TYPE_CHECKING:
    import pandas as pd

from sdre_cli.errors import StorageError
from sdre_cli.storage.schema import DEFAULT_CONTROLLER, RUN_SCHEMA
from sdre_cli.study.config import Requirements, config_levels, name_problem, parse_trajectories, short_repr

NULLABLE_RUN_COLUMNS = ("reason",)
"""Run columns that may hold nulls besides the float ones: an ok run has no failure reason."""

SCENARIO_COLUMNS = ("case", "controller", "level")
"""The columns naming a run's scenario; with ``run`` they identify a row of ``runs.parquet``."""

Scenario = tuple[str, str, str]
"""``(case, controller, level)``."""

_Fail = Callable[[str, str], NoReturn]

_PLAIN_KEY = re.compile(r"[A-Za-z0-9_.-]{1,40}")


# ------------------------------------------------------------------------------------------ columns


def check_runs_table(table: pa.Table, path: Path) -> pa.Table:
    """``table`` (the columns of ``runs.parquet``) checked column by column and cast to
    :data:`~sdre_cli.storage.schema.RUN_SCHEMA` (integer metrics become floats, any string
    type large strings); columns not in the schema are kept as they are.

    Raises
    ------
    StorageError
        ``<path>: column '<name>': <problem>`` for the first column of the wrong type, with
        nulls where none may be, or with a negative run number or count; ``<path>: holds no runs``
        for an empty table.
    """
    missing = [f.name for f in RUN_SCHEMA if f.name not in table.column_names]
    if missing:
        raise StorageError(f"{path}: wrong schema: missing column {missing[0]!r}")
    if table.num_rows == 0:
        raise StorageError(f"{path}: holds no runs")
    if len(set(table.column_names)) != len(table.column_names):
        dup = next(c for c in table.column_names if table.column_names.count(c) > 1)
        raise StorageError(f"{path}: column {dup!r}: appears more than once")
    columns = {}
    for f in RUN_SCHEMA:
        columns[f.name] = _check_column(table.column(f.name), f, path)
    out = table
    for name, col in columns.items():
        out = out.set_column(out.column_names.index(name), name, col)
    return out


def _check_column(col: pa.ChunkedArray, field: pa.Field, path: Path) -> pa.ChunkedArray:
    import pyarrow.compute as pc  # here: a command that reads no runs table (simulate) skips its import

    name, t = field.name, col.type

    def fail(problem: str) -> NoReturn:
        raise StorageError(f"{path}: column {name!r}: {problem}")

    if pa.types.is_dictionary(t):
        col = col.cast(t.value_type)
        t = col.type
    target = field.type
    if pa.types.is_string(target) or pa.types.is_large_string(target):
        if not (pa.types.is_string(t) or pa.types.is_large_string(t) or pa.types.is_null(t)):
            fail(f"must be text, got {t}")
        if name not in NULLABLE_RUN_COLUMNS:
            _no_nulls(col, fail)
    elif pa.types.is_integer(target):
        if not pa.types.is_integer(t):
            fail(f"must be integers, got {t}")
        _no_nulls(col, fail)
        low = pc.min(col).as_py()
        if low < 0:
            row = pc.index(col, low).as_py()
            fail(f"must be >= 0, got {low} (row {row})")
        if pa.types.is_uint64(t) and pc.max(col).as_py() > 2**63 - 1:
            fail(f"must be below 2**63, got {pc.max(col).as_py()}")
    elif pa.types.is_floating(target):
        if not (pa.types.is_floating(t) or pa.types.is_integer(t) or pa.types.is_null(t)):
            fail(f"must be numbers, got {t}")
    try:
        return col.cast(target)
    except pa.ArrowException:  # an integer metric beyond float64's exact range, say
        fail(f"cannot be read as {target} (values out of range)")


def _no_nulls(col: pa.ChunkedArray, fail: Callable[[str], NoReturn]) -> None:
    if col.null_count:
        fail(f"{col.null_count} null value{'s' if col.null_count > 1 else ''}")


# ------------------------------------------------------------------------------------------ provenance


def _failer(path: Path) -> _Fail:
    def fail(field: str, problem: str) -> NoReturn:
        raise StorageError(f"{path}: sdre metadata: {field}: {problem}")

    return fail


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _is_count(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and v >= 0


def _mapping(v: Any, field: str, fail: _Fail) -> dict:
    if not isinstance(v, dict):
        fail(field, f"must be a mapping, got {short_repr(v)}")
    return v


def _list(v: Any, field: str, fail: _Fail, nonempty: bool = True) -> list:
    if not isinstance(v, list) or (nonempty and not v):
        fail(field, f"must be a {'non-empty ' if nonempty else ''}list, got {short_repr(v)}")
    return v


def _text(v: Any, field: str, fail: _Fail) -> str:
    if not isinstance(v, str) or not v:
        fail(field, f"must be a non-empty string, got {short_repr(v)}")
    return v


def _name(v: Any, field: str, fail: _Fail) -> str:
    """A study, case, controller or level name: a safe file name, as the config requires."""
    problem = name_problem(v) if isinstance(v, str) else f"must be a name, got {short_repr(v)}"
    if problem is not None:
        fail(field, problem)
    return v


def _key(key: str) -> str:
    """A mapping key as a component of a field path: as it is when plain, else quoted and cut."""
    return key if _PLAIN_KEY.fullmatch(key) else short_repr(key, 40)


def _number(v: Any, field: str, fail: _Fail, positive: bool = False, nonnegative: bool = False) -> float:
    if not _is_number(v):
        fail(field, f"must be a finite number, got {short_repr(v)}")
    if positive and not v > 0:
        fail(field, f"must be > 0, got {short_repr(v)}")
    if nonnegative and not v >= 0:
        fail(field, f"must be >= 0, got {short_repr(v)}")
    return float(v)


def _count(v: Any, field: str, fail: _Fail, low: int = 0) -> int:
    if not _is_count(v) or v < low:
        fail(field, f"must be an integer >= {low}, got {short_repr(v)}")
    return v


def _numbers(v: Any, field: str, fail: _Fail, n: int | None = None) -> None:
    _list(v, field, fail)
    if n is not None and len(v) != n:
        fail(field, f"must be a list of {n} numbers, got {short_repr(v)}")
    for i, x in enumerate(v):
        _number(x, f"{field}[{i}]", fail)


def _optional(d: dict, key: str) -> bool:
    """Whether ``d`` sets ``key`` (an absent key and a null are both unset)."""
    return d.get(key) is not None


def _trajectories_runs(v: Any, field: str, fail: _Fail) -> None:
    if v != "all" and not _is_count(v):
        fail(field, f"must be 'all' or an integer >= 0, got {short_repr(v)}")


def _hashes(v: Any, field: str, fail: _Fail) -> dict[str, str]:
    for k, h in _mapping(v, field, fail).items():
        _name(k, f"{field} key", fail)  # a table's file name: tables/<key>.parquet
        if not isinstance(h, str) or not h:
            fail(f"{field}.{_key(k)}", f"must be a hash string, got {short_repr(h)}")
    return v


def check_file_hashes(meta: dict, path: Path) -> tuple[str, dict[str, str]]:
    """The ``config_hash`` and ``table_hashes`` of a study file's provenance, checked.

    Raises
    ------
    StorageError
        ``<path>: sdre metadata: <field>: <problem>``.
    """
    fail = _failer(path)
    return _text(meta.get("config_hash"), "config_hash", fail), _hashes(meta.get("table_hashes"), "table_hashes", fail)


def check_runs_meta(meta: dict, path: Path) -> None:
    """Check every field of the provenance of ``runs.parquet`` that sdre reads.

    Raises
    ------
    StorageError
        ``<path>: sdre metadata: <field>: <problem>`` for the first field of the wrong type or
        out of range, e.g. ``trajectories: must be a mapping, got 'all'``.
    """
    fail = _failer(path)
    if "schema_version" in meta and not _is_count(meta["schema_version"]):
        fail("schema_version", f"must be an integer, got {short_repr(meta['schema_version'])}")
    for key in ("study", "package_version", "created_utc"):
        if _optional(meta, key) and not isinstance(meta[key], str):
            fail(key, f"must be a string, got {short_repr(meta[key])}")
    check_file_hashes(meta, path)
    if _optional(meta, "seed"):
        _count(meta["seed"], "seed", fail)
    if "trajectories" in meta:
        kept = _mapping(meta["trajectories"], "trajectories", fail)
        _trajectories_runs(kept.get("runs", "all"), "trajectories.runs", fail)
        if _optional(kept, "step_s"):
            _number(kept["step_s"], "trajectories.step_s", fail, positive=True)
    _check_config(meta.get("config"), fail)
    if _optional(meta, "document"):
        _mapping(meta["document"], "document", fail)
    if _optional(meta, "overrides"):
        overrides = _mapping(meta["overrides"], "overrides", fail)
        for key in overrides:
            if key not in ("runs", "trajectories"):
                fail("overrides", f"unknown key {short_repr(key, 40)} (known: runs, trajectories)")
        if _optional(overrides, "runs"):
            _count(overrides["runs"], "overrides.runs", fail)
        if _optional(overrides, "trajectories"):  # as the CLI passed it: "all", "none", "2" or 2
            parse_trajectories(overrides["trajectories"], "overrides.trajectories", fail)


_REQUIREMENT_FIELDS = tuple(f.name for f in dataclasses.fields(Requirements))


def _check_config(config: Any, fail: _Fail) -> None:
    """The stored (normalized) config: the parts the report, rerun and the checks read."""
    config = _mapping(config, "config", fail)
    if _optional(config, "name"):
        _name(config["name"], "config.name", fail)
    names = []
    for i, case in enumerate(_list(config.get("cases"), "config.cases", fail)):
        at = f"config.cases[{i}]"
        case = _mapping(case, at, fail)
        names.append(_name(case.get("name"), f"{at}.name", fail))
        for w in ("q1", "q2", "r"):
            if w in case:
                _number(case[w], f"{at}.{w}", fail, positive=True)
        if _optional(case, "controller"):
            _name(case["controller"], f"{at}.controller", fail)
    _unique(names, "config.cases", fail)
    if _optional(config, "controllers"):
        ctrl_names = []
        for i, c in enumerate(_list(config["controllers"], "config.controllers", fail)):
            at = f"config.controllers[{i}]"
            c = _mapping(c, at, fail)
            ctrl_names.append(_name(c.get("name"), f"{at}.name", fail))
            if _optional(c, "kind"):
                _text(c["kind"], f"{at}.kind", fail)
            if _optional(c, "breakpoints"):
                _breakpoints(c["breakpoints"], f"{at}.breakpoints", fail)
        _unique(ctrl_names, "config.controllers", fail)
    if _optional(config, "breakpoints"):
        _breakpoints(config["breakpoints"], "config.breakpoints", fail)
    req = _mapping(config.get("requirements", {}), "config.requirements", fail)
    for key, value in req.items():
        if key not in _REQUIREMENT_FIELDS:
            known = ", ".join(_REQUIREMENT_FIELDS)
            fail("config.requirements", f"unknown key {short_repr(key, 40)} (known: {known})")
        if value is not None or key != "final_angle_max_deg":
            _number(value, f"config.requirements.{key}", fail, positive=True)
    sim = _mapping(config.get("simulation"), "config.simulation", fail)
    for key in ("horizon_s", "output_step_s"):
        _number(sim.get(key), f"config.simulation.{key}", fail, positive=True)
    for key, value in sim.items():
        if value is not None:
            _number(value, f"config.simulation.{_key(key)}", fail, positive=True)
    _check_montecarlo(config.get("montecarlo"), fail)
    if _optional(config, "inertia_kg_m2"):
        for i, row in enumerate(_list(config["inertia_kg_m2"], "config.inertia_kg_m2", fail)):
            _numbers(row, f"config.inertia_kg_m2[{i}]", fail, 3)
    for key in ("sigma0", "omega0_rad_s"):
        if _optional(config, key):
            _numbers(config[key], f"config.{key}", fail, 3)
    if _optional(config, "altitude_km"):
        _number(config["altitude_km"], "config.altitude_km", fail, positive=True)
    if _optional(config, "actuator"):
        act = _mapping(config["actuator"], "config.actuator", fail)
        limit = act.get("torque_limit_Nm")
        at = "config.actuator.torque_limit_Nm"
        if isinstance(limit, list):
            _numbers(limit, at, fail, 3)
            for i, v in enumerate(limit):
                _number(v, f"{at}[{i}]", fail, positive=True)
        elif limit is not None:
            _number(limit, at, fail, positive=True)
    if _optional(config, "environment"):
        env = _mapping(config["environment"], "config.environment", fail)
        gg = env.get("gravity_gradient", False)
        if not isinstance(gg, bool):
            fail("config.environment.gravity_gradient", f"must be true or false, got {short_repr(gg)}")


def _check_montecarlo(mc: Any, fail: _Fail) -> None:
    mc = _mapping(mc, "config.montecarlo", fail)
    _count(mc.get("runs"), "config.montecarlo.runs", fail)
    _count(mc.get("seed"), "config.montecarlo.seed", fail)
    if "batch_size" in mc:
        _count(mc["batch_size"], "config.montecarlo.batch_size", fail, low=1)
    if _optional(mc, "trajectories"):
        _count(mc["trajectories"], "config.montecarlo.trajectories", fail)
    if _optional(mc, "trajectory_step_s"):
        _number(mc["trajectory_step_s"], "config.montecarlo.trajectory_step_s", fail, positive=True)
    optional_numbers = ("axis_angle_deg", "initial_angle_deg", "initial_rate_deg_s")
    if mc.get("sweep"):
        sweep = _mapping(mc["sweep"], "config.montecarlo.sweep", fail)
        at = "config.montecarlo.sweep"
        for i, p in enumerate(_list(sweep.get("percent"), f"{at}.percent", fail)):
            _number(p, f"{at}.percent[{i}]", fail, nonnegative=True)
        for key in ("axis_angle_deg_per_percent", "initial_angle_deg", "initial_rate_deg_s"):
            if _optional(sweep, key):
                _number(sweep[key], f"{at}.{key}", fail, nonnegative=True)
        if _optional(sweep, "mode"):
            _text(sweep["mode"], f"{at}.mode", fail)
        _unique([f"{float(p):g}pct" for p in sweep["percent"]], f"{at}.percent", fail)
        return
    names = []
    for i, lv in enumerate(_list(mc.get("levels"), "config.montecarlo.levels", fail)):
        at = f"config.montecarlo.levels[{i}]"
        lv = _mapping(lv, at, fail)
        names.append(_name(lv.get("name"), f"{at}.name", fail))
        _number(lv.get("percent"), f"{at}.percent", fail, nonnegative=True)
        if _optional(lv, "mode"):
            _text(lv["mode"], f"{at}.mode", fail)
        for key in optional_numbers:
            if _optional(lv, key):
                _number(lv[key], f"{at}.{key}", fail, nonnegative=True)
    _unique(names, "config.montecarlo.levels", fail)


def _breakpoints(v: Any, field: str, fail: _Fail) -> None:
    for axis, values in _mapping(v, field, fail).items():
        _numbers(values, f"{field}.{_key(axis)}", fail)


def _unique(names: list[str], field: str, fail: _Fail) -> None:
    seen = set()
    for i, n in enumerate(names):
        if n in seen:
            fail(f"{field}[{i}]", f"duplicate name {short_repr(n)}")
        seen.add(n)


# ------------------------------------------------------------------------------------------ rows


def config_controllers(config: dict, case: dict) -> list[str]:
    """The controllers a case of the stored config runs with: the top-level ``controllers`` list,
    else the case's own ``controller``, else ``sdre-table``."""
    top = config.get("controllers")
    if top:
        return [str(c["name"]) if isinstance(c, dict) else str(c) for c in top]
    return [str(case.get("controller") or DEFAULT_CONTROLLER)]


def expected_scenarios(config: dict) -> list[Scenario]:
    """Every (case, controller, level) of a stored config (checked by :func:`check_runs_meta`), in order."""
    return [
        (c["name"], ctrl, lv["name"])
        for c in config.get("cases", [])
        for ctrl in config_controllers(config, c)
        for lv in config_levels(config)
    ]


def _codes(col: pa.ChunkedArray) -> tuple[np.ndarray, list]:
    """A column as codes into its distinct values (in order of first appearance), and those values."""
    import pyarrow.compute as pc

    values = pc.unique(col)
    return pc.index_in(col, value_set=values).to_numpy(zero_copy_only=False), values.to_pylist()


def _pair_codes(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Codes of the distinct pairs ``(a[i], b[i])`` of two code arrays (each below ``len(a)``, so no
    product overflows)."""
    return np.unique(a.astype(np.int64) * (int(b.max()) + 1) + b, return_inverse=True)[1].reshape(-1)


def check_runs_rows(table: pa.Table, meta: dict, path: Path) -> None:
    """Each row of ``runs.parquet`` (``table``, checked by :func:`check_runs_table`) is one run of one of
    the stored config's scenarios, once.

    On the Arrow columns, in whole-column operations: a 10^6-run study is checked in about 0.5 s
    (a loop over its rows took 8.5 s).

    Raises
    ------
    StorageError
        ``<path>: run K of C/X/L appears N times``, or naming the first row whose scenario is not
        one of the config's or whose run number is past ``montecarlo.runs``.
    """
    config = meta["config"]
    expected = set(expected_scenarios(config))
    last = int(config["montecarlo"]["runs"])
    coded = [_codes(table.column(c)) for c in SCENARIO_COLUMNS]
    scenario = coded[0][0]
    for codes, _ in coded[1:]:
        scenario = _pair_codes(scenario, codes)
    # One row per distinct scenario: its names, and whether the config has it.
    first = np.unique(scenario, return_index=True)[1]
    names = [tuple(values[codes[i]] for codes, values in coded) for i in first]
    foreign = np.array([s not in expected for s in names])
    run = table.column("run").to_numpy()
    bad = foreign[scenario] | (run > last)
    if bad.any():
        i = int(np.argmax(bad))
        if foreign[scenario[i]]:
            raise StorageError(
                f"{path}: row {i}: scenario {'/'.join(_key(str(s)) for s in names[scenario[i]])} is not one of the "
                "stored config's"
            )
        raise StorageError(f"{path}: row {i}: run {int(run[i])} is past the stored config's runs (0..{last})")
    _, where, count = np.unique(scenario * (last + 1) + run, return_inverse=True, return_counts=True)
    times = count[where.reshape(-1)]
    if (times > 1).any():  # the names are the config's by now: safe to print as they are
        i = int(np.argmax(times > 1))
        case, ctrl, level = names[scenario[i]]
        raise StorageError(
            f"{path}: run {int(run[i])} of {case}/{ctrl}/{level} appears {int(times[i])} times "
            "(one row per scenario and run)"
        )


def missing_runs(runs: pd.DataFrame, meta: dict) -> dict[Scenario, list[int]]:
    """Per scenario present in ``runs``, the run numbers ``0 .. montecarlo.runs`` of the stored
    config that have no row (a row deleted, or a study cut short by hand)."""
    last = int(meta["config"]["montecarlo"]["runs"])
    out = {}
    for scenario, g in runs.groupby(list(SCENARIO_COLUMNS), sort=False, observed=True):
        lacking = sorted(set(range(last + 1)) - {int(r) for r in g["run"]})
        if lacking:
            out[tuple(scenario)] = lacking
    return out
