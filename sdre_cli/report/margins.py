"""The margins section: the disk margins of each scenario's nominal run, and ``margins.csv``
(#22 point 3).

The margins are :mod:`sdre_cli.study.margins`'s: the loop linearised at its equilibrium and broken
at the plant input, the balanced multiloop disk margin ``alpha`` and the gain (dB) and phase (deg)
variations it covers, on that module's frequency grid refined by a bounded search. Run 0 of every
level flies the nominal spacecraft from the nominal initial state
(:func:`sdre_cli.study.dispersion.sample_run_parameters`: the set's centre), so its loop is the same
in every level of a (case, controller): it is computed once per (case, controller), its row repeated
for each level in ``margins.csv`` (``case, controller, level, run`` and
:data:`~sdre_cli.study.margins.MARGIN_COLUMNS`, under the provenance line of ``verdict.csv``).

The controllers come from the study's stored config and gain tables (the pipeline's
:func:`~sdre_cli.pipeline.study_tables`, which reuses the tables the report has checked). A disk
margin costs about 0.15 s of CPU (1.2-3.5 s on the 2,000 points of the time
:data:`PARALLEL_FROM` was measured), and python-control's import about 1 s. A report whose figures
run on its workers gives them the margins as tasks too (:func:`tasks`, :func:`loop_margins`: one for
fewer than :data:`PARALLEL_FROM` loops, else about one per core), so that they overlap the figures
and python-control is imported by one process only; otherwise :func:`nominal_table` computes them
in this process (from :data:`PARALLEL_FROM` (case, controller)s on, on all cores through the report's
:func:`~sdre_cli.report.jobs.parallel_map`). The margins of a loop are kept in the process by the
exact bytes of its linearised matrices, so that a notebook (or the test suite) rendering several
reports of the same loop computes it once.
"""

from __future__ import annotations

import hashlib
import math
from pathlib import Path

import numpy as np
import pandas as pd

from sdre_cli.errors import ConfigError, StorageError
from sdre_cli.pipeline import stored_config, study_controllers, study_tables
from sdre_cli.report import verdict as V
from sdre_cli.report.jobs import Workers, parallel_map
from sdre_cli.report.names import Names
from sdre_cli.report.page import Files, Section, Table, Text
from sdre_cli.storage.results import RUNS_FILE
from sdre_cli.study.margins import MARGIN_COLUMNS, disk_margins_of, linearise_run, margins_row
from sdre_cli.study.simulate import Scenario

FILE = "margins.csv"
COLUMNS = ("case", "controller", "level", "run", *MARGIN_COLUMNS)
"""The columns of ``margins.csv``."""

PARALLEL_FROM = 8
"""Loops from which the margins run on all cores: a worker's start (importing sdre and python-control)
costs about what two loops do. Measured on the paper study's 4 loops, on a shared 2-core machine
(load 5): 10.0 s in this process (6.6 s of CPU), 20.8 s on two loky workers."""

_MEMO: dict[bytes, tuple[float, float, float] | str] = {}
_MEMO_SIZE = 256


def _key(lin) -> bytes:
    """The exact bytes of a linearised loop's matrices and hold: what its disk margins depend on."""
    h = hashlib.sha256(repr(lin.period_s).encode())
    for a in (lin.A, lin.B, lin.K, lin.Ad, lin.Bd):
        h.update(b"-" if a is None else np.ascontiguousarray(a, dtype=float).tobytes())
    return h.digest()


def _disk(lin) -> tuple[float, float, float] | str:
    """The disk margins of ``lin``, or why there are none (a loop without a grid)."""
    try:
        return disk_margins_of(lin)[:3]
    except (ValueError, ArithmeticError) as e:
        return str(e)


def _loops(study_dir: Path, meta: dict, pairs: list) -> tuple[dict, dict, dict] | str:
    """The linearised nominal loop of each (case, controller) of ``pairs`` and its memo key, and why a pair
    has none (``(lins, keys, why)``); or why no pair has any (a study without a stored config)."""
    try:
        cfg = stored_config(meta, Path(study_dir) / RUNS_FILE)
        controllers = study_controllers(cfg, study_tables(cfg, Path(study_dir))[0])
    except (StorageError, ConfigError) as e:
        return f"No margins: {e}."
    scenario = Scenario.from_config(cfg)
    lins, keys, why = {}, {}, {}
    for p in pairs:
        try:
            lins[p] = linearise_run(controllers[p], scenario, cfg.inertia)
            keys[p] = _key(lins[p])
        except (ValueError, ArithmeticError) as e:  # no equilibrium, a law without a linearisation
            why[p] = str(e)
    return lins, keys, why


def _remember(key: bytes, disk: tuple[float, float, float] | str) -> None:
    if len(_MEMO) >= _MEMO_SIZE:
        _MEMO.pop(next(iter(_MEMO)))
    _MEMO[key] = disk


def loop_margins(study_dir: Path, meta: dict, pairs: list) -> dict | str:
    """The disk margins of the nominal loop of each (case, controller) of ``pairs``, in this process: per
    pair, the ``(alpha, gain dB, phase deg)`` of :func:`_disk` or why it has none; or why no pair has any
    (a study without a stored config). A task of the report's workers (:func:`tasks`)."""
    loops = _loops(study_dir, meta, pairs)
    if isinstance(loops, str):
        return loops
    return _margins_of(pairs, *loops)


def _margins_of(pairs: list, lins: dict, keys: dict, why: dict) -> dict:
    """Per pair of ``pairs``, its loop's margins (computed here unless remembered) or why it has none."""
    for p, key in keys.items():
        if key not in _MEMO:
            _remember(key, _disk(lins[p]))
    return {p: _MEMO[keys[p]] if p in keys else why[p] for p in pairs}


def _pairs(present: list) -> list:
    return list(dict.fromkeys((case, ctrl) for case, ctrl, _ in present))


def tasks(study_dir: Path, meta: dict, present: list, cores: int) -> list[tuple]:
    """The margins of the ``present`` scenarios as tasks ``(loop_margins, study_dir, meta, pairs)`` for the
    report's workers: one for fewer than :data:`PARALLEL_FROM` loops (each task reads the gain tables and
    imports python-control), else about one per core. :func:`table` makes their results the rows."""
    pairs = _pairs(present)
    n = 1 if len(pairs) < PARALLEL_FROM else max(1, min(cores, len(pairs)))
    size = math.ceil(len(pairs) / n) if pairs else 1
    return [(loop_margins, study_dir, meta, pairs[k : k + size]) for k in range(0, len(pairs), size)] or [
        (loop_margins, study_dir, meta, [])
    ]


def table(present: list, results: list[dict | str]) -> tuple[pd.DataFrame | None, str]:
    """The rows and note of :func:`nominal_table` from the results of its :func:`tasks`, in their order."""
    disks: dict = {}
    for r in results:
        if isinstance(r, str):
            return None, r
        disks.update(r)
    rows, why = [], {}
    for case, ctrl, level in present:
        disk = disks[(case, ctrl)]
        if isinstance(disk, str):
            why[(case, ctrl)] = disk
            disk = (math.nan,) * 3
        rows.append(margins_row(case, ctrl, level, 0, disk))
    note = "; ".join(f"{case}/{ctrl}: no margins ({reason})" for (case, ctrl), reason in why.items())
    return pd.DataFrame(rows, columns=list(COLUMNS)), note


def nominal_table(
    study_dir: Path, meta: dict, present: list, workers: Workers | None = None
) -> tuple[pd.DataFrame | None, str]:
    """The rows of ``margins.csv`` for the ``present`` scenarios ``(case, controller, level)``, and a
    note: why there are none (a study without a stored config; then the rows are None), why a
    (case, controller) has none (its row NaN), or ``""``. ``workers``: the report's worker pool
    (:class:`~sdre_cli.report.jobs.Workers`), for :data:`PARALLEL_FROM` loops or more; fewer are
    computed in this process."""
    pairs = _pairs(present)
    loops = _loops(study_dir, meta, pairs)
    if isinstance(loops, str):
        return None, loops
    lins, keys, why = loops
    todo = list(dict.fromkeys(k for k in keys.values() if k not in _MEMO))
    if len(todo) >= PARALLEL_FROM:  # on all cores first; fewer are computed by _margins_of, here
        first = {keys[p]: lins[p] for p in reversed(list(keys))}
        for key, disk in zip(todo, parallel_map(_disk, [(first[k],) for k in todo], workers=workers)):
            _remember(key, disk)
    return table(present, [_margins_of(pairs, lins, keys, why)])


def write_csv(out: Path, rows: pd.DataFrame | None, meta: dict) -> None:
    """``margins.csv`` in the report's staging directory ``out`` (nothing without rows)."""
    if rows is not None:
        V.write_csv(out / FILE, rows, meta, kind="margins")


TEXT = (
    "Disk margins of the nominal run's closed loop, linearised at its equilibrium and broken at the plant "
    "input: the balanced multiloop disk margin alpha (python-control's disk_margins, skew 0, each torque axis "
    "an independent disk) and the gain and phase variations, simultaneous on every axis, that it covers. Run 0 "
    "of every level is the same nominal spacecraft, so each (case, controller) is computed once; margins.csv "
    "repeats its row for each level."
)


def section(rows: pd.DataFrame | None, note: str, names: Names) -> Section:
    """The margins section: what, the file, one row per (case, controller); or the note."""
    if rows is None:
        return Section("margins", "Stability margins", [Text(note)])
    shown = rows.drop_duplicates(["case", "controller"])
    table = pd.DataFrame(
        {"case": shown["case"]}
        | ({"controller": shown["controller"]} if names.several else {})
        | {
            "disk margin alpha": shown["disk_margin"],
            "gain margin (dB)": shown["disk_gain_margin_dB"],
            "phase margin (deg)": shown["disk_phase_margin_deg"],
        }
    )
    blocks = [Text(TEXT), Files([FILE]), Table(table, keys=1 + names.several)]
    return Section("margins", "Stability margins", blocks + ([Text(note, warn=True)] if note else []))
