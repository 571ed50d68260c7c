"""The nominal runs of a study (``sdre simulate``) and the gain tables every command starts from.

Part of the pipeline layer (:mod:`sdre_cli.pipeline` re-exports all of it), in a module of its own so
that ``simulate`` imports neither pyarrow nor the storage layer unless stored tables are there to
read: a warm ``simulate`` takes about 1 s, of which they were 0.1 s.
"""

from __future__ import annotations

from collections.abc import Callable, Collection
from pathlib import Path

from sdre_cli.core.gain_table import GainTable
from sdre_cli.study.config import StudyConfig
from sdre_cli.study.resources import table_cores
from sdre_cli.study.simulate import Controller, RunResult, Scenario, make_controller
from sdre_cli.study.tables import build_case_tables

__all__ = ["TableKey", "study_tables", "study_controllers", "simulate_nominal"]


def _quiet(message: str) -> None:
    """The default ``say``: the API never prints."""


TableKey = tuple[str, str]
"""(case name, controller name): a scenario's controller, and its gain table's key."""


def study_tables(
    cfg: StudyConfig,
    reuse_from: Path | None,
    say: Callable[[str], None] = _quiet,
    solve: Collection[TableKey] | None = None,
) -> tuple[dict[TableKey, GainTable], dict[TableKey, bool]]:
    """The gain table of every (case, table controller) of the study, read from ``reuse_from/tables``
    when a stored one matches ``cfg`` (same inertia, weights, grid and solver), else solved; and
    which of them were reused. Writes nothing.

    ``solve``: the (case, controller) pairs whose table is solved when none is stored (a worst-case
    search of one case needs only its own); the others are only reused, and left out when no stored
    one matches. None: every pair.

    This is the one place where tables are reused: ``build-table``, ``simulate`` and ``montecarlo``
    all come here.

    Raises
    ------
    RiccatiError
        When a table cannot be solved.
    """
    pairs = [(case, spec) for case, spec in cfg.scenario_pairs() if spec.uses_table]
    stored = dict.fromkeys(((case.name, spec.name) for case, spec in pairs), None)
    if reuse_from is not None and (Path(reuse_from) / "tables").is_dir():  # where every stored table is
        # Imported here: a command that finds no stored table (simulate in a new directory) needs no
        # pyarrow, nor the storage layer (0.1 s).
        from sdre_cli.storage.tables import find_table, load_matching_table

        stored = {(case.name, spec.name): load_matching_table(reuse_from, cfg, case, spec) for case, spec in pairs}
    # The tables to solve, side by side on threads where they are small (build_case_tables).
    if solve is not None:
        pairs = [(c, s) for c, s in pairs if (c.name, s.name) in solve or stored[(c.name, s.name)] is not None]
    built = build_case_tables(cfg, [(c, s) for c, s in pairs if stored[(c.name, s.name)] is None], table_cores())
    tables, reused = {}, {}
    for case, spec in pairs:
        key = (case.name, spec.name)
        table = stored[key]
        reused[key] = table is not None
        label = f"{case.name}/{spec.name}"
        if table is None:
            table = next(built)
            say(f"{label}: gain table built ({len(table.gains):,} breakpoints)")
        else:
            where = find_table(reuse_from, case.name, spec.name)
            say(f"{label}: gain table reused from {where} (it matches the config)")
        tables[key] = table
    return tables, reused


def study_controllers(
    cfg: StudyConfig, tables: dict[TableKey, GainTable], only: Collection[TableKey] | None = None
) -> dict[TableKey, Controller]:
    """The controller of every (case, controller) of the study (or of those in ``only``), keyed like the tables."""
    return {
        (case.name, spec.name): make_controller(spec.kind, tables.get((case.name, spec.name)), cfg.inertia, case)
        for case, spec in cfg.scenario_pairs()
        if only is None or (case.name, spec.name) in only
    }


def simulate_nominal(
    cfg: StudyConfig, study_dir: Path | None = None, say: Callable[[str], None] = _quiet
) -> dict[TableKey, RunResult]:
    """The nominal closed-loop run of every (case, controller) (``sdre simulate``); writes nothing.

    Gain tables are read from ``study_dir`` when stored ones match, else solved.
    """
    tables, _ = study_tables(cfg, study_dir, say)
    scenario = Scenario.from_config(cfg)
    return {key: c.simulate(scenario, cfg.inertia) for key, c in study_controllers(cfg, tables).items()}
