"""The ``sdre`` command line: a thin layer over study, storage and report.

Bad input (a :class:`~sdre_cli.errors.SdreError`) prints one line,
``error: <what>``, and exits with status 2; Ctrl-C exits with status 130.
"""

from __future__ import annotations

import atexit
import dataclasses
import functools
import os
import sys
import time
from pathlib import Path
from typing import Optional

import typer
import typer.core

from sdre_cli.cli_workers import (
    backend_option,
    check_resources_for,
    choose_backend,
    jobs_option,
    kernel_ready,
    load_kernel,
    say_cache_warning,
    scheduler_option,
    start_workers,
    workers_wanted,
)
from sdre_cli.console import (
    EXIT_OUTPUT_GONE,
    EXIT_VERDICT_FAILS,
    FLAG,
    MARGINS_LINEARISATION,
    STUDY_DIR_DEFAULT,
    Command,
    OneLineGroup,
    OutputGone,
    Progress,
    ReportProgress,
    arrow_allocator_for_rlimit_as,
    compile_kernel,
    differences_text,
    guard_std_streams,
    preflight_text,
    say,
    summary_text,
    tables_text,
    worstcase_text,
)
from sdre_cli.errors import SdreError, UsageError
from sdre_cli.report.text import fmt_value, text_table
from sdre_cli.storage.atomic import discard_detached

app = typer.Typer(
    cls=OneLineGroup,
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    help="Batch studies of SDRE attitude control with Modified Rodrigues Parameters (Doruk).",
)


def _print_version(value: bool) -> None:
    if value:
        from sdre_cli import __version__

        print(f"sdre {__version__}")
        raise typer.Exit(0)


@app.callback()
def _root(
    version: bool = typer.Option(
        False,
        "--version",
        metavar=FLAG,
        is_eager=True,
        callback=_print_version,
        help="Print the version (sdre X.Y.Z) and exit.",
    ),
) -> None:
    """Batch studies of SDRE attitude control with Modified Rodrigues Parameters (Doruk)."""


_say = say


def _guarded(fn):
    """Turn domain errors into one line and exit 2, Ctrl-C into exit 130."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            _check_working_directory()
            from sdre_cli.study.resources import check_address_space_floor

            check_address_space_floor()  # before a config is read: see its docstring
            return fn(*args, **kwargs)
        except SdreError as exc:
            _say(f"error: {exc}")
            raise typer.Exit(2) from None
        except OSError as exc:  # a path the system refuses (too long, no permission, ...): the user's input
            where = f"{exc.filename}: " if exc.filename is not None else ""
            _say(f"error: {where}{exc.strerror or exc}")
            raise typer.Exit(2) from None
        except KeyboardInterrupt:
            _say("interrupted: nothing was written under a final name")
            raise typer.Exit(130) from None

    return wrapper


def _check_working_directory() -> None:
    """Every relative path is resolved against it: a deleted one is named, not an ENOENT of some file."""
    try:
        os.getcwd()
    except OSError:
        raise UsageError("the working directory no longer exists (deleted?); cd to a directory that does") from None


def _study_dir(cfg, out: Optional[Path]) -> Path:
    return out if out is not None else Path("results") / cfg.name


@app.command("build-table", cls=Command)
@_guarded
def build_table(
    config: Path = typer.Argument(..., metavar="CONFIG", help="Study config (YAML)."),
    out: Optional[Path] = typer.Option(
        None, "--out", metavar="DIR", show_default=STUDY_DIR_DEFAULT, help="Study directory."
    ),
    rebuild: bool = typer.Option(
        False, "--rebuild", metavar=FLAG, help="Solve every table afresh, even when a stored one matches."
    ),
) -> None:
    """Solve and validate the SDRE gain table of every case (and table controller); write
    DIR/tables/<case>--<controller>.parquet.

    Stored tables that match the config (same inertia, weights and grid) are reused.
    """
    from sdre_cli.pipeline import build_tables
    from sdre_cli.study.config import load_config

    t0 = time.perf_counter()
    cfg = load_config(config)
    out_dir = _study_dir(cfg, out)
    check_resources_for(cfg, out_dir, 1, "table")
    say_cache_warning()
    tables = build_tables(cfg, out_dir, rebuild=rebuild, say=_say)
    tables_dir = out_dir / "tables"
    text, n = tables_text(cfg, tables)
    print(text)
    _say(f"committed {n} tables to {tables_dir} in {time.perf_counter() - t0:.2f} s")


@app.command("simulate", cls=Command)
@_guarded
def simulate(
    config: Path = typer.Argument(..., metavar="CONFIG", help="Study config (YAML)."),
    tables: Optional[Path] = typer.Option(
        None,
        "--tables",
        metavar="DIR",
        show_default=STUDY_DIR_DEFAULT,
        help="Study directory whose stored gain tables to reuse (a table not there is solved, not stored).",
    ),
) -> None:
    """Run the nominal closed loop of every case x controller and print its metrics (writes nothing)."""
    from sdre_cli.core.metrics import METRIC_UNITS
    from sdre_cli.study.config import load_config
    from sdre_cli.study.kernel import kernel_variants, load_in_background

    cfg = load_config(config)
    check_resources_for(cfg, None, 1, "simulate")
    if tables is not None and not tables.is_dir():
        problem = "not a directory" if tables.exists() or tables.is_symlink() else "no such directory"
        raise UsageError(f"--tables: {tables}: {problem} (name a study directory written by sdre)")
    load_in_background(kernel_variants(cfg))  # while the pipeline imports and the tables solve
    from sdre_cli.pipeline_nominal import simulate_nominal

    load_kernel(cfg)
    results = simulate_nominal(cfg, _study_dir(cfg, tables), say=_say)
    rows = [
        [case, controller, res.status] + [f"{res.metrics[m]:.6g}" for m in METRIC_UNITS]
        for (case, controller), res in results.items()
    ]
    print(text_table(["case", "controller", "status"] + [f"{m} [{u}]" for m, u in METRIC_UNITS.items()], rows))


@app.command("montecarlo", cls=Command)
@_guarded
def montecarlo(
    config: Path = typer.Argument(..., metavar="CONFIG", help="Study config (YAML) with a montecarlo section."),
    out: Optional[Path] = typer.Option(
        None, "--out", metavar="DIR", show_default=STUDY_DIR_DEFAULT, help="Study directory."
    ),
    jobs: Optional[int] = jobs_option(),
    runs: Optional[int] = typer.Option(
        None,
        "--runs",
        metavar="N",
        show_default="the config's montecarlo.runs",
        help="Perturbed runs per scenario, besides the nominal run 0.",
    ),
    overwrite: bool = typer.Option(
        False, "--overwrite", metavar=FLAG, help="Replace an existing result (or a killed study)."
    ),
    resume: bool = typer.Option(
        False, "--resume", metavar=FLAG, help="Continue a killed study here from its finished batches."
    ),
    trajectories: Optional[str] = typer.Option(
        None,
        "--trajectories",
        metavar="all|none|N",
        show_default="the config's montecarlo.trajectories, else all",
        help="Keep the trajectories of all runs, none, or runs 0..N-1 of each scenario.",
    ),
    backend: Optional[str] = backend_option("study"),
    scheduler: Optional[str] = scheduler_option(),
    scheduler_wait: float = typer.Option(
        60.0,
        "--scheduler-wait",
        metavar="S",
        help="Seconds to wait while the Dask cluster has no worker (at start or later).",
    ),
    dry_run: bool = typer.Option(
        False,
        "--dry-run",
        metavar=FLAG,
        help="Check everything and print the plan (runs, disk, memory, expected time); write nothing, start no worker.",
    ),
) -> None:
    """Run every case x controller x level: the nominal run 0 plus N perturbed-inertia runs; write Parquet."""
    from sdre_cli.study.config import load_config, validate_runs, with_overrides
    from sdre_cli.study.kernel import kernel_variants, load_in_background

    t0 = time.perf_counter()
    chosen, n_jobs, warning = workers_wanted(jobs, backend, scheduler)
    if resume and overwrite:
        raise UsageError("--resume and --overwrite: choose one (continue the killed study, or discard it)")
    if runs is not None:
        validate_runs(runs)
    stored = load_config(config)
    # The study applies the overrides itself, so that its provenance records them (sdre rerun needs them).
    cfg = with_overrides(stored, runs=runs, trajectories=trajectories)
    out_dir = _study_dir(cfg, out)
    estimate = check_resources_for(cfg, out_dir, n_jobs, "montecarlo")
    backend, in_process = choose_backend(cfg, chosen, scheduler, n_jobs, estimate)
    if not dry_run and backend in ("threads", "serial"):  # runs in this process
        load_in_background(kernel_variants(cfg))  # while the pipeline imports and the tables load
    from sdre_cli.pipeline import check_study_target, run_study

    # A refusal of the directory comes before any worker starts (whose shutdown could add noise).
    if resume and not out_dir.exists():  # check_study_target looks only at what exists
        raise UsageError(f"{out_dir}: --resume: no killed study to resume here (no such directory)")
    check_study_target(cfg, out_dir, overwrite, resume)
    plan_jobs = None if scheduler is not None else 1 if backend == "serial" else n_jobs
    plan = preflight_text(estimate, plan_jobs, [s.kind for _, s in cfg.scenario_pairs()])
    if in_process is not None:
        plan = f"{plan}\n{in_process}"
    if dry_run:  # every check is done, and no worker starts
        _say(plan)
        return
    # The workers boot while the tables load; a scheduler that cannot be reached is refused here,
    # still as the only line printed.
    executor = start_workers(cfg, n_jobs, backend, scheduler, scheduler_wait_s=scheduler_wait)
    _say(plan)
    if scheduler is not None and jobs is not None:
        _say("note: --jobs is ignored with --scheduler (the cluster's workers do the work)")
    kernel_ready(cfg, scheduler, warning)

    with Progress() as progress:
        runs_df = run_study(
            stored,
            out_dir,
            runs=runs,
            trajectories=trajectories,
            overwrite=overwrite,
            resume=resume,
            say=_say,
            progress=progress.advance,
            on_start=progress.start,
            executor=executor,
        )
    from sdre_cli.study.summary import scenario_summary
    from sdre_cli.study.verdict import verdict_table

    summary = scenario_summary(runs_df, cfg.requirements)
    print(summary_text(summary, verdict_table(runs_df, cfg.requirements, cfg.torque_limit_Nm is not None)))
    workers = f"{executor.jobs} job(s)" if scheduler is None else f"the cluster at {scheduler}"
    workers += " (threads)" if backend == "threads" and executor.jobs > 1 else ""
    _say(f"wrote {len(runs_df)} runs to {out_dir} in {time.perf_counter() - t0:.2f} s with {workers}")


@app.command("worstcase", cls=Command)
@_guarded
def worstcase(
    config: Path = typer.Argument(..., metavar="CONFIG", help="Study config (YAML) with a montecarlo section."),
    metric: str = typer.Option(
        ...,
        "--metric",
        metavar="METRIC",
        help="What to maximise: settling_time_s, final_angle_deg, cost_J, rms_torque_Nm or requirement_margin.",
    ),
    case: Optional[str] = typer.Option(None, "--case", metavar="C", show_default="every case", help="Case name."),
    controller: Optional[str] = typer.Option(
        None, "--controller", metavar="X", show_default="every controller", help="Controller name."
    ),
    level: Optional[str] = typer.Option(
        None, "--level", metavar="L", show_default="every level", help="Uncertainty level name."
    ),
    budget: int = typer.Option(
        2000, "--budget", metavar="N", help="Most closed-loop runs of one search (differential evolution and polish)."
    ),
    jobs: Optional[int] = jobs_option(),
    backend: Optional[str] = backend_option("search"),
    scheduler: Optional[str] = scheduler_option(),
    out: Optional[Path] = typer.Option(
        None, "--out", metavar="DIR", show_default="results/<study name>/worstcase", help="Worst-case directory."
    ),
    study: Optional[Path] = typer.Option(
        None,
        "--study",
        metavar="DIR",
        show_default="none",
        help="A study of the config whose Monte Carlo maximum of each level is shown beside the worst case.",
    ),
) -> None:
    """Search each level's uncertainty set for the spacecraft that maximises METRIC; write DIR/worstcase.parquet."""
    from sdre_cli.study.config import load_config
    from sdre_cli.study.kernel import kernel_variants, linear_variants, load_in_background
    from sdre_cli.study.worstcase import MIN_BUDGET, check_metric

    t0 = time.perf_counter()
    chosen, n_jobs, warning = workers_wanted(jobs, backend, scheduler)
    check_metric(metric)
    if isinstance(budget, bool) or budget < MIN_BUDGET:
        raise UsageError(f"--budget: must be at least {MIN_BUDGET}, got {budget}")
    cfg = load_config(config)
    from sdre_cli.pipeline import open_study
    from sdre_cli.pipeline_worstcase import (
        check_worstcase_target,
        margins_executor,
        run_worstcase,
        stored_levels,
        worstcase_scenarios,
    )

    scenarios = worstcase_scenarios(cfg, case, controller, level)
    out_dir = out if out is not None else Path("results") / cfg.name / "worstcase"
    runs, study_levels = None, {}
    if study is not None:
        opened = open_study(study)
        runs, study_levels = opened.runs, stored_levels(opened.meta)
    check_worstcase_target(out_dir)
    estimate = check_resources_for(cfg, None, n_jobs, "simulate")
    searched = dataclasses.replace(estimate, n_runs=budget * len(scenarios), kept_runs=0)  # metrics-only runs
    backend, in_process = choose_backend(cfg, chosen, scheduler, n_jobs, searched)
    margins = margins_executor(cfg, backend, n_jobs)  # it forks: before this process starts any thread
    if backend in ("threads", "serial"):  # the runs use this process's kernel: it loads while the tables do
        load_in_background(kernel_variants(cfg))
    # The workers load what the runs need. On threads, nothing loads beside the runs (an import would
    # take the GIL from them): pandas and python-control wait until the search is done.
    executor = start_workers(cfg, n_jobs, backend, scheduler)
    _say(f"{len(scenarios)} search(es) of {metric}, at most {budget:,} runs each")
    if in_process is not None:
        _say(in_process)
    kernel_ready(cfg, scheduler, warning)
    compile_kernel(_say, linear_variants(cfg), MARGINS_LINEARISATION)  # the worst cases' margins, here
    with Progress() as progress:
        progress.start(len(scenarios) * budget, 0)
        found = run_worstcase(
            cfg,
            out_dir,
            metric,
            scenarios,
            budget,
            executor,
            reuse_from=study,
            say=_say,
            progress=progress.advance,
            margins=margins,
        )
    levels = {lv.name: lv for lv in cfg.montecarlo.levels}
    print(worstcase_text(found, runs, cfg.requirements, {k: v == levels.get(k) for k, v in study_levels.items()}))
    used = int(found["runs_used"].sum())
    _say(f"wrote {len(found)} worst case(s) to {out_dir} ({used:,} runs) in {time.perf_counter() - t0:.2f} s")


@app.command("rerun", cls=Command)
@_guarded
def rerun(
    study_dir: Path = typer.Argument(
        ..., metavar="DIR", help="Study directory (`sdre montecarlo`) or worst-case directory (`sdre worstcase`)."
    ),
    case: str = typer.Option(..., "--case", metavar="C", help="Case name."),
    level: str = typer.Option(..., "--level", metavar="L", help="Uncertainty level name."),
    run: Optional[int] = typer.Option(None, "--run", metavar="K", help="Run number of a study (0: nominal)."),
    metric: Optional[str] = typer.Option(
        None, "--metric", metavar="M", help="The searched metric of a worst case (a worst-case DIR)."
    ),
    controller: Optional[str] = typer.Option(
        None, "--controller", metavar="X", show_default="the study's only one", help="Controller name."
    ),
    out: Optional[Path] = typer.Option(
        None,
        "--out",
        metavar="FILE",
        show_default="print the metrics only",
        help="Write the run's trajectory here (Parquet).",
    ),
) -> None:
    """Rebuild one run of a study, or one worst case, from its stored provenance (config, master seed or
    the worst case's point of the set, gain tables); print its metrics."""
    from sdre_cli.core.metrics import METRIC_UNITS
    from sdre_cli.pipeline import rerun_run

    if (run is None) == (metric is None):
        raise UsageError("--run or --metric: name one (--run K of a study, --metric M of a worst-case directory)")
    row, path = rerun_run(study_dir, case, level, run, controller, out, say=_say, metric=metric)
    rows = [[m, fmt_value(row[m], ".6g"), u] for m, u in METRIC_UNITS.items()]
    which = f"run {row['run']}" if metric is None else f"worst case of {metric}"
    where = f"{row['case']}/{row['controller']}/{row['level']} {which}"
    print(f"{where}: {row['status']} {row['reason'] or ''}".rstrip())
    print(text_table(["metric", "value", "unit"], rows))
    if path is not None:
        _say(f"wrote the trajectory to {path}")


@app.command("report", cls=Command)
@_guarded
def report(
    study_dir: Path = typer.Argument(..., metavar="DIR", help="Study directory written by `sdre montecarlo`."),
    out: Optional[Path] = typer.Option(
        None, "--out", metavar="OUTDIR", show_default="DIR/report", help="Report directory."
    ),
    fail_on_verdict: bool = typer.Option(
        False,
        "--fail-on-verdict",
        metavar=FLAG,
        help="Exit with status 1 when any scenario fails a requirement (the report is written all the same).",
    ),
    worstcase: Optional[Path] = typer.Option(
        None,
        "--worstcase",
        metavar="WCDIR",
        show_default="DIR/worstcase when it holds worst cases",
        help="Worst-case directory (`sdre worstcase`) of the study's config: its worst inside the set is shown.",
    ),
    all_levels: bool = typer.Option(
        False,
        "--all-levels",
        metavar=FLAG,
        help="Draw the Monte Carlo figures of every level (default: of a (case, controller) with more than 3 "
        "levels, its deciding ones only).",
    ),
) -> None:
    """Render the paper's figures, Table 1, summaries and index.html from a study's Parquet results."""
    from sdre_cli.report.workers import early_executor

    t0 = time.perf_counter()
    executor = early_executor(study_dir)  # first: the workers boot while the report's own imports run
    from sdre_cli.pipeline import margin_variants
    from sdre_cli.report import verdict
    from sdre_cli.report.build import build_report
    from sdre_cli.report.jobs import Workers
    from sdre_cli.study.verdict import failure_line

    def prepare() -> None:
        # The margins' linearisation, compiled with a live status on a cold cache (else a worker did,
        # silently, 24 s after the figures' progress had said "ETA 1.6 s"), once the study is accepted
        # (a refusal is its one line); the workers then load it.
        compile_kernel(_say, margin_variants(study_dir), MARGINS_LINEARISATION)

    with Workers(executor) as workers, ReportProgress() as progress:
        path = build_report(
            study_dir,
            out,
            _say,
            progress,
            worstcase_dir=worstcase,
            all_levels=all_levels,
            workers=workers,
            prepare=prepare,
        )
    _say(f"wrote report to {path / 'index.html'} in {time.perf_counter() - t0:.1f} s")
    if fail_on_verdict:
        table, _ = verdict.read_csv(path / verdict.FILE)
        line = failure_line(table, table["controller"].nunique() > 1)
        if line is not None:
            _say(line)
            raise typer.Exit(EXIT_VERDICT_FAILS)


@app.command("regress", cls=Command)
@_guarded
def regress(
    golden: Optional[Path] = typer.Option(
        None,
        "--golden",
        metavar="DIR",
        show_default="results/golden here, else in the sdre source repository",
        help="Stored golden study directory.",
    ),
    config: Optional[Path] = typer.Option(
        None,
        "--config",
        metavar="FILE",
        show_default="configs/regression.yaml of the repository holding --golden",
        help="The golden study's config.",
    ),
    update: bool = typer.Option(
        False, "--update", metavar=FLAG, help="Regenerate the golden files (review the diff after)."
    ),
    max_rows: int = typer.Option(40, "--max-rows", metavar="N", help="Most differences to print."),
) -> None:
    """Rerun the golden study and compare every gain, metric and sample with the stored files.

    Exits 0 when everything is within tolerance, 1 when anything differs or the
    golden files are stale, 2 on bad input.
    """
    from sdre_cli import regression
    from sdre_cli.study.config import load_config

    golden, config = regression.locate(golden, config)
    t0 = time.perf_counter()
    cfg = load_config(config)
    if update:
        outcome = regression.update(cfg, golden, say=_say)
        if outcome is None:
            print(f"golden files written to {golden} (there were none before)")
        elif outcome.stale:
            print(f"golden files regenerated in {golden}; the old ones were stale:")
            for line in outcome.stale:
                print(f"  {line}")
        else:
            print(
                f"golden files regenerated in {golden}: {len(outcome.differences)} of {outcome.compared} "
                "values changed beyond tolerance"
            )
            if outcome.differences:
                print(differences_text(outcome.differences, max_rows))
        _say(f"done in {time.perf_counter() - t0:.1f} s; review with `git diff --stat {golden}`")
        return
    outcome = regression.check(cfg, golden)
    if outcome.stale:
        print("golden files are stale (regenerate with `sdre regress --update`):")
        for line in outcome.stale:
            print(f"  {line}")
        raise typer.Exit(1)
    if outcome.differences:
        print(f"{len(outcome.differences)} of {outcome.compared} values out of tolerance:")
        print(differences_text(outcome.differences, max_rows))
        raise typer.Exit(1)
    print(f"regression ok: {outcome.compared} values within tolerance ({time.perf_counter() - t0:.1f} s)")


@app.command("schema", cls=Command)
@_guarded
def schema() -> None:
    """Print the JSON Schema (draft 2020-12) of a study config, for editors (schema/sdre-config.schema.json)."""
    from sdre_cli.study.config_schema import schema_text

    sys.stdout.write(schema_text())


def main() -> None:  # pragma: no cover - console-script entry point
    guard_std_streams()
    arrow_allocator_for_rlimit_as()
    discard_detached()  # a replaced result's old files are deleted after the command has ended
    try:
        app()
        code = 0
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    # Interpreter teardown of numba's JIT engines costs ~0.5 s. Everything is
    # written and renamed by now: run the exit handlers (joblib's clean-up among
    # them), flush, and skip the teardown.
    atexit._run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OutputGone, OSError):  # the reader went away after the last write
            code = code or EXIT_OUTPUT_GONE
    os._exit(code)


if __name__ == "__main__":  # pragma: no cover
    main()
