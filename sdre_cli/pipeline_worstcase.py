"""The pipeline of ``sdre worstcase``: config -> tables -> controllers -> one search per scenario
-> ``worstcase.parquet`` committed with its tables (:mod:`sdre_cli.study.worstcase`,
:mod:`sdre_cli.storage.worstcase`). Nothing here prints or exits. ``sdre rerun DIR --metric M``
is :func:`sdre_cli.pipeline.rerun_run`, the one rerun path."""

from __future__ import annotations

import functools
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

from sdre_cli.errors import ConfigError, SdreError
from sdre_cli.pipeline import _quiet, _staged_files, obtain_tables, study_controllers
from sdre_cli.storage.atomic import remove
from sdre_cli.storage.directory import (
    check_creatable,
    check_target,
    claimed,
    commit_entries,
    owned_entries,
    staging_dir,
    storage_errors,
)
from sdre_cli.storage.results import study_provenance
from sdre_cli.storage.tables import content_hash
from sdre_cli.storage.worstcase import WORSTCASE_FILE, WORSTCASE_KIND, read_worstcase
from sdre_cli.study.config import Level, StudyConfig, parse_config, short_repr
from sdre_cli.study.executors import Executor, SerialExecutor, map_ordered, usable_cores
from sdre_cli.study.montecarlo import make_context

if TYPE_CHECKING:
    import pandas as pd


Scenario3 = tuple[str, str, str]
"""(case, controller, level)."""


def worstcase_scenarios(
    cfg: StudyConfig, case: str | None = None, controller: str | None = None, level: str | None = None
) -> list[Scenario3]:
    """The (case, controller, level) triples of ``cfg`` that ``sdre worstcase`` searches: every one,
    or those of the named case, controller and level.

    Raises
    ------
    ConfigError
        One line when the config has no ``montecarlo`` levels, or a name is not one of the config's.
    """
    if cfg.montecarlo is None:
        raise ConfigError(f"{cfg.source}: montecarlo: section is required (its levels are the sets searched)")
    cases = [c.name for c in cfg.cases]
    if case is not None and case not in cases:
        raise ConfigError(f"--case: {short_repr(case)} is not one of the config's ({', '.join(cases)})")
    names = list(dict.fromkeys(s.name for _, s in cfg.scenario_pairs()))
    if controller is not None and controller not in names:
        raise ConfigError(f"--controller: {short_repr(controller)} is not one of the config's ({', '.join(names)})")
    levels = [lv.name for lv in cfg.montecarlo.levels]
    if level is not None and level not in levels:
        raise ConfigError(f"--level: {short_repr(level)} is not one of the config's ({', '.join(levels)})")
    out = [
        (c.name, s.name, lv)
        for c, s in cfg.scenario_pairs()
        if case in (None, c.name) and controller in (None, s.name)
        for lv in levels
        if level in (None, lv)
    ]
    if not out:  # both named, and that case does not run that controller
        raise ConfigError(f"--controller: case {case} does not run {short_repr(controller)}")
    return out


def stored_levels(meta: dict) -> dict[str, Level]:
    """The levels of the config a study stored in its provenance (``meta``), by name; empty when it
    stored none that this sdre parses (an older study): then nothing says they differ."""
    try:
        cfg = parse_config(meta["document"], "the study's stored config")
    except (KeyError, TypeError, SdreError):
        return {}
    return {lv.name: lv for lv in cfg.montecarlo.levels} if cfg.montecarlo is not None else {}


def check_worstcase_target(out_dir: Path) -> None:
    """Refuse, before any worker starts, an ``--out`` that ``sdre worstcase`` may not write
    (not new, not empty and not a worst-case directory of sdre's, or not creatable)."""
    check_target(Path(out_dir), (WORSTCASE_KIND,), "worst-case result")
    check_creatable(Path(out_dir))


def _previous(cfg: StudyConfig, out_dir: Path, say: Callable[[str], None]) -> tuple[pd.DataFrame | None, dict]:
    """The worst cases stored in ``out_dir`` and their provenance, when they are of ``cfg`` (they may
    be kept beside the new ones); else ``(None, {})``, saying so when some are replaced."""
    if (out_dir / WORSTCASE_FILE).is_file():
        old, meta = read_worstcase(out_dir)
        if meta.get("config_hash") == cfg.config_hash:
            return old, meta
        say(f"{out_dir}: its worst cases are of another config: replaced")
    return None, {}


def run_worstcase(
    cfg: StudyConfig,
    out_dir: Path,
    metric: str,
    scenarios: list[Scenario3],
    budget: int,
    executor: Executor,
    reuse_from: Path | None = None,
    say: Callable[[str], None] = _quiet,
    progress: Callable[[int], None] | None = None,
    margins: Executor | None = None,
) -> pd.DataFrame:
    """Search every scenario's set for its worst case of ``metric`` and commit ``out_dir/worstcase.parquet``
    with the gain tables (:mod:`sdre_cli.study.worstcase`, :mod:`sdre_cli.storage.worstcase`).

    The study context goes to the workers once per search (every generation's batch carries only
    its points). Each worst case gets its loop's figures, disk margins included
    (:func:`sdre_cli.study.margins.loop_margins` on its inertia, about 0.2 s each), on ``margins``
    (:func:`margins_executor`) or else in this process.
    Rows of a previous result in ``out_dir`` of the same config and tables for other
    (case, controller, level, metric) are kept; a result of another config is replaced. Returns the
    new rows. ``executor`` and ``margins`` are closed when the searches end.

    Raises
    ------
    StorageError
        When ``out_dir`` is not new or sdre's own worst-case directory, is in use, or cannot be written.
    """
    from sdre_cli.storage.worstcase import KEY, WORSTCASE_COLUMNS, write_worstcase
    from sdre_cli.study.margins import import_in_background, loop_columns, row_inertia
    from sdre_cli.study.worstcase import check_metric, search

    check_metric(metric)
    out_dir = Path(out_dir)
    try:
        with claimed(out_dir, (WORSTCASE_KIND,), "worst-case result"), storage_errors(out_dir):
            staging = staging_dir(out_dir)
            try:
                old, meta = _previous(cfg, out_dir, say)
                # Only the tables of the pairs searched, and of the worst cases kept, are needed.
                searched = {(c, x) for c, x, _ in scenarios}
                pairs = searched | (set(zip(old["case"], old["controller"])) if old is not None else set())
                tables = obtain_tables(cfg, reuse_from if reuse_from is not None else out_dir, staging, say, pairs)
                table_hashes = {f"{c}--{x}": content_hash(t) for (c, x), t in tables.items()}
                context = make_context(cfg, study_controllers(cfg, tables, searched))
                rows = []
                importing: list = []

                def advance(n: int) -> None:
                    # After the first batch (the search's own imports are done), python-control
                    # loads for the margins here while the workers search; not while runs on this
                    # process's threads take every core (margins_executor: it takes their GIL).
                    busy = executor.in_process and executor.jobs >= usable_cores()
                    if not importing and margins is None and not busy:
                        importing.append(import_in_background())
                    if progress is not None:
                        progress(n)

                with executor:
                    for case, controller, level in scenarios:
                        found = search(
                            context, case, controller, level, metric, cfg.requirements, budget, executor, advance
                        )
                        rows.append({**found.row, "metric": metric, "value": found.value, "runs_used": found.runs_used})
                import pandas as pd

                say(f"disk margins of {len(rows)} worst case(s)")
                ctrl = context.controllers
                loops = [(ctrl[(r["case"], r["controller"])], context.scenario, row_inertia(r)) for r in rows]
                for row, columns in zip(rows, map_ordered(margins or SerialExecutor(), loop_columns, loops)):
                    row.update(columns)
                new = pd.DataFrame(rows, columns=list(WORSTCASE_COLUMNS))
                table = new
                stored = meta.get("table_hashes") or {}
                if old is not None and any(stored.get(k, h) != h for k, h in table_hashes.items()):
                    say(f"{out_dir}: its worst cases are of other gain tables: replaced")
                elif old is not None:
                    keys = set(new[list(KEY)].itertuples(index=False, name=None))
                    kept = old[[k not in keys for k in old[list(KEY)].itertuples(index=False, name=None)]]
                    table = pd.concat([kept, new], ignore_index=True) if len(kept) else new
                    if len(kept):
                        say(f"kept {len(kept)} worst case(s) of other searches stored in {out_dir}")
                meta = study_provenance(
                    cfg, table_hashes, WORSTCASE_KIND, document=cfg.document, overrides={}, budget=budget
                )
                write_worstcase(staging / WORSTCASE_FILE, table, meta)
                commit_entries(
                    out_dir,
                    staging,
                    _staged_files(staging, "tables") + [WORSTCASE_FILE],
                    last=WORSTCASE_FILE,
                    replace=owned_entries(out_dir),
                    marker={"kind": WORSTCASE_KIND, "study": cfg.name, "config_hash": cfg.config_hash},
                    make=["tables"],
                )
            finally:
                remove(staging)
    finally:
        executor.close()
        if margins is not None:
            margins.close()
    return new


def margins_executor(cfg: StudyConfig, backend: str, jobs: int) -> Executor | None:
    """Where ``sdre worstcase`` computes its worst cases' margins: a worker forked from this process
    (:class:`~sdre_cli.study.fork_pool.ForkedExecutor`) when the search's runs take every core on
    this process's threads (``backend`` threads and ``jobs`` at least the cores, two or more), warmed
    with python-control and ``cfg``'s linearisation; else
    None, this process. Call it before this process starts any thread (it forks).

    python-control's import (about 0.8 s of CPU) is most of the margins' cost. Beside worker
    processes it loads on a thread of this process while they search. Beside runs on this process's
    threads it cannot: it takes the GIL from them (a generation of 90 runs took 5x as long), and
    after them it adds its whole time. Forked first, it loads on the core that this process leaves
    idle while it solves the tables and imports scipy's optimiser."""
    from sdre_cli.study.fork_pool import ForkedExecutor, can_fork

    cores = usable_cores()
    if backend != "threads" or jobs < cores or cores < 2 or not can_fork():
        return None
    from sdre_cli.study.kernel import linear_variants
    from sdre_cli.study.margins import warm_margins

    return ForkedExecutor(functools.partial(warm_margins, linear_variants(cfg)))
