"""The ``sdre`` command line: a thin layer over study, storage and report.

Bad input (a :class:`~sdre_cli.errors.SdreError`) prints one line,
``error: <what>``, and exits with status 2; Ctrl-C exits with status 130.
"""

from __future__ import annotations

import atexit
import errno
import functools
import os
import sys
import time
from pathlib import Path
from typing import Optional

import typer
import typer.core

from sdre_cli.errors import SdreError, UsageError
from sdre_cli.report.text import fmt_value, text_table

try:  # typer >= 0.22 parses with its own copy of click
    from typer._click import exceptions as _click_errors
except ImportError:  # pragma: no cover - typer on click
    from click import exceptions as _click_errors

_NO_ARGS_IS_HELP = getattr(_click_errors, "NoArgsIsHelpError", ())  # click >= 8.2


def _usage_line(exc) -> str:
    """A click usage error (unknown option, bad or missing value) as one line naming the option."""
    ctx = getattr(exc, "ctx", None)
    see = f" (see '{ctx.command_path} --help')" if ctx is not None else ""
    param = getattr(exc, "param", None)
    where = None
    if param is not None:
        opts = [o for o in getattr(param, "opts", []) if o.startswith("-")]
        where = "/".join(opts) if opts else (param.metavar or (param.name or "argument").upper())
    message = " ".join(str(exc.message).split())
    if isinstance(exc, _click_errors.MissingParameter) and where is not None:
        return f"{where}: missing{see}"
    if isinstance(exc, _click_errors.NoSuchOption):
        maybe = getattr(exc, "possibilities", None)
        hint = f"; did you mean {', '.join(sorted(maybe))}?" if maybe else ""
        return f"{exc.option_name}: no such option{hint}{see}"
    if isinstance(exc, _click_errors.BadParameter) and where is not None:
        return f"{where}: {message}{see}"
    return f"{message}{see}"


EXIT_OUTPUT_GONE = 141
"""Exit status when stdout or stderr is closed or its reader has gone (``| head``): 128 + SIGPIPE,
the status of a coreutils command killed by the signal, so a shell pipeline reads it the same way."""


class _OutputGone(Exception):
    """stdout or stderr cannot be written (closed, or a pipe whose reader exited).

    Not an :class:`OSError`, so that no handler of the user's paths mistakes it for one.
    """


class _Stream:
    """A text stream whose broken pipe raises :class:`_OutputGone` (``None``: a closed stream)."""

    def __init__(self, stream) -> None:
        self._stream = stream

    def write(self, text: str) -> int:
        if self._stream is None:
            raise _OutputGone
        return self._call("write", text)

    def flush(self) -> None:
        if self._stream is not None:
            self._call("flush")

    def _call(self, method: str, *args):
        try:
            return getattr(self._stream, method)(*args)
        except (BrokenPipeError, ValueError) as exc:  # ValueError: the stream was closed
            raise _OutputGone from exc
        except OSError as exc:
            if exc.errno == errno.EBADF:  # a descriptor that is not open for writing
                raise _OutputGone from exc
            raise

    def isatty(self) -> bool:
        return self._stream is not None and self._stream.isatty()

    def __getattr__(self, name: str):
        if self._stream is None:
            raise AttributeError(name)
        return getattr(self._stream, name)


def _guard_std_streams() -> None:
    """Make a closed stdout or a broken pipe end the command quietly with :data:`EXIT_OUTPUT_GONE`.

    A closed descriptor 0, 1 or 2 gets ``/dev/null``, so that no file sdre opens takes
    its number (a worker or a C library writing to "stdout" would write into it).
    Then a write to a closed stdout, or to either stream once its reader has gone,
    raises :class:`_OutputGone`. A closed stderr drops the diagnostics and lets the
    command run.
    """
    import fcntl

    closed = {}
    for fd in (0, 1, 2):
        try:
            # A read-only descriptor 1 or 2 counts as closed: a launcher (a shell script
            # run with the descriptor closed) can leave its own file there.
            closed[fd] = fd > 0 and fcntl.fcntl(fd, fcntl.F_GETFL) & os.O_ACCMODE == os.O_RDONLY
        except OSError:
            closed[fd] = True
        if closed[fd]:
            new = os.open(os.devnull, os.O_RDWR)
            if new != fd:
                os.dup2(new, fd)
                os.close(new)
    sys.stdout = _Stream(None if closed[1] or sys.stdout is None else sys.stdout)
    sys.stderr = _Stream(open(os.devnull, "w") if closed[2] or sys.stderr is None else sys.stderr)


class _OneLineGroup(typer.core.TyperGroup):
    """The command group, whose parse errors are one ``error:`` line and exit status 2 (not a Rich box),
    and whose lost stdout or stderr ends it with :data:`EXIT_OUTPUT_GONE`."""

    def get_help_option(self, ctx):
        return _flag_help_option(super().get_help_option(ctx))

    def main(self, args=None, prog_name=None, complete_var=None, standalone_mode=True, **extra):
        try:
            code = self._main(args, prog_name, complete_var, **extra)
        except _OutputGone:
            code = EXIT_OUTPUT_GONE
        if not standalone_mode:
            return code
        sys.exit(code)

    def _main(self, args, prog_name, complete_var, **extra) -> int:
        try:
            code = super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        except _NO_ARGS_IS_HELP:
            return 2  # the help is printed already
        except _click_errors.UsageError as exc:
            _say(f"error: {_usage_line(exc)}")
            return 2
        except _click_errors.ClickException as exc:
            _say(f"error: {' '.join(exc.format_message().split())}")
            return exc.exit_code
        except typer.Abort:
            return 1
        return code if isinstance(code, int) else 0


class _Command(typer.core.TyperCommand):
    """A command whose help reads as the README's command table: ``CONFIG``, not ``{CONFIG}``,
    and no ``<bool>`` after ``--help``."""

    def collect_usage_pieces(self, ctx) -> list[str]:
        # typer >= 0.22 writes a required argument as {CONFIG}.
        return [p[1:-1] if p.startswith("{") and p.endswith("}") else p for p in super().collect_usage_pieces(ctx)]

    def get_help_option(self, ctx):
        return _flag_help_option(super().get_help_option(ctx))


def _flag_help_option(option):
    if option is not None:
        option.metavar = _FLAG
    return option


_FLAG = ""
"""The metavar of a flag: nothing (typer >= 0.22 would show ``<bool>``)."""

_STUDY_DIR_DEFAULT = "results/<study name>"
"""How ``--help`` shows a default computed from the config (typer puts it in ``[default: ...]``)."""


app = typer.Typer(
    cls=_OneLineGroup,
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
        metavar=_FLAG,
        is_eager=True,
        callback=_print_version,
        help="Print the version (sdre X.Y.Z) and exit.",
    ),
) -> None:
    """Batch studies of SDRE attitude control with Modified Rodrigues Parameters (Doruk)."""


def _say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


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


def _check_resources(cfg, out_dir: Optional[Path], jobs: int, what: str, runs: Optional[int] = None) -> None:
    """Refuse, before anything is written, work that the memory or the disk cannot hold."""
    from sdre_cli.study.resources import check_resources

    check_resources(cfg, out_dir, jobs=jobs, runs=runs, what=what)


def _say_cache_warning() -> None:
    from sdre_cli.core import cache_warning

    if cache_warning() is not None:  # a command says it once: it calls this once, after validation
        _say(f"warning: {cache_warning()}")


def _say_if_compiling() -> None:
    from sdre_cli.core import kernel_is_cached

    _say_cache_warning()
    if not kernel_is_cached():
        _say("compiling the simulation kernel, once per machine, about 20 s")


@app.command("build-table", cls=_Command)
@_guarded
def build_table(
    config: Path = typer.Argument(..., metavar="CONFIG", help="Study config (YAML)."),
    out: Optional[Path] = typer.Option(
        None, "--out", metavar="DIR", show_default=_STUDY_DIR_DEFAULT, help="Study directory."
    ),
    rebuild: bool = typer.Option(
        False, "--rebuild", metavar=_FLAG, help="Solve every table afresh, even when a stored one matches."
    ),
) -> None:
    """Solve and validate the SDRE gain table of every case (and table controller); write
    DIR/tables/<case>--<controller>.parquet.

    Stored tables that match the config (same inertia, weights and grid) are reused.
    """
    from sdre_cli.pipeline import build_tables
    from sdre_cli.storage.tables import content_hash
    from sdre_cli.study.config import load_config

    t0 = time.perf_counter()
    cfg = load_config(config)
    out_dir = _study_dir(cfg, out)
    _check_resources(cfg, out_dir, 1, "table")
    _say_cache_warning()
    tables = build_tables(cfg, out_dir, rebuild=rebuild, say=_say)
    tables_dir = out_dir / "tables"
    rows = []
    for case, spec in cfg.scenario_pairs():
        if (case.name, spec.name) not in tables:
            continue
        table = tables[(case.name, spec.name)]
        digest = content_hash(table)
        rows.append(
            [
                case.name,
                spec.name,
                f"{case.q1:g}",
                f"{case.q2:g}",
                f"{case.r:g}",
                str(len(table.gains)),
                f"{table.p_min_eig.min():.3e}",
                f"{table.care_residual.max():.1e}",
                f"{table.closed_loop_max_real.max():.3e}",
                digest,
            ]
        )
    print(
        text_table(
            [
                "case",
                "controller",
                "q1",
                "q2",
                "r",
                "points",
                "min eig P",
                "max CARE resid",
                "max Re(A-BK) [1/s]",
                "content hash",
            ],
            rows,
        )
    )
    _say(f"committed {len(rows)} tables to {tables_dir} in {time.perf_counter() - t0:.2f} s")


@app.command("simulate", cls=_Command)
@_guarded
def simulate(
    config: Path = typer.Argument(..., metavar="CONFIG", help="Study config (YAML)."),
    tables: Optional[Path] = typer.Option(
        None,
        "--tables",
        metavar="DIR",
        show_default=_STUDY_DIR_DEFAULT,
        help="Study directory whose stored gain tables to reuse (a table not there is solved, not stored).",
    ),
) -> None:
    """Run the nominal closed loop of every case x controller and print its metrics (writes nothing)."""
    from sdre_cli.core.metrics import METRIC_UNITS
    from sdre_cli.pipeline import simulate_nominal
    from sdre_cli.study.config import load_config

    cfg = load_config(config)
    _check_resources(cfg, None, 1, "simulate")
    if tables is not None and not tables.is_dir():
        problem = "not a directory" if tables.exists() or tables.is_symlink() else "no such directory"
        raise UsageError(f"--tables: {tables}: {problem} (name a study directory written by sdre)")
    _say_if_compiling()
    results = simulate_nominal(cfg, _study_dir(cfg, tables), say=_say)
    rows = [
        [case, controller, res.status] + [f"{res.metrics[m]:.6g}" for m in METRIC_UNITS]
        for (case, controller), res in results.items()
    ]
    print(text_table(["case", "controller", "status"] + [f"{m} [{u}]" for m, u in METRIC_UNITS.items()], rows))


@app.command("montecarlo", cls=_Command)
@_guarded
def montecarlo(
    config: Path = typer.Argument(..., metavar="CONFIG", help="Study config (YAML) with a montecarlo section."),
    out: Optional[Path] = typer.Option(
        None, "--out", metavar="DIR", show_default=_STUDY_DIR_DEFAULT, help="Study directory."
    ),
    jobs: Optional[int] = typer.Option(
        None,
        "--jobs",
        metavar="N",
        show_default="all usable cores",
        help="Worker processes (with --backend dask: the local cluster's workers).",
    ),
    runs: Optional[int] = typer.Option(
        None,
        "--runs",
        metavar="N",
        show_default="the config's montecarlo.runs",
        help="Perturbed runs per scenario, besides the nominal run 0.",
    ),
    overwrite: bool = typer.Option(
        False, "--overwrite", metavar=_FLAG, help="Replace an existing result (or a killed study)."
    ),
    resume: bool = typer.Option(
        False, "--resume", metavar=_FLAG, help="Continue a killed study here from its finished batches."
    ),
    trajectories: Optional[str] = typer.Option(
        None,
        "--trajectories",
        metavar="all|none|N",
        show_default="the config's montecarlo.trajectories, else all",
        help="Keep the trajectories of all runs, none, or runs 0..N-1 of each scenario.",
    ),
    backend: str = typer.Option(
        "loky", "--backend", metavar="serial|loky|dask", help="Where the runs go: this process, local processes, Dask."
    ),
    scheduler: Optional[str] = typer.Option(
        None,
        "--scheduler",
        metavar="ADDR",
        show_default="a local cluster",
        help="Dask scheduler address, e.g. tcp://host:8786.",
    ),
    scheduler_wait: float = typer.Option(
        60.0,
        "--scheduler-wait",
        metavar="S",
        help="Seconds to wait while the Dask cluster has no worker (at start or later).",
    ),
) -> None:
    """Run every case x controller x level: the nominal run 0 plus N perturbed-inertia runs; write Parquet."""
    from sdre_cli.study.config import load_config, validate_runs, with_overrides
    from sdre_cli.study.executors import check_backend, make_executor
    from sdre_cli.study.montecarlo import warm_up
    from sdre_cli.study.resources import capped_jobs

    t0 = time.perf_counter()
    check_backend(backend)
    if resume and overwrite:
        raise UsageError("--resume and --overwrite: choose one (continue the killed study, or discard it)")
    n_jobs, warning = capped_jobs(jobs) if scheduler is None else (1, None)
    if runs is not None:
        validate_runs(runs)
    stored = load_config(config)
    # The study applies the overrides itself, so that its provenance records them (sdre rerun needs them).
    cfg = with_overrides(stored, runs=runs, trajectories=trajectories)
    out_dir = _study_dir(cfg, out)
    _check_resources(cfg, out_dir, n_jobs, "montecarlo")
    from sdre_cli.pipeline import check_study_target, run_study

    # A refusal of the directory comes before any worker starts (whose shutdown could add noise).
    if resume and not out_dir.exists():  # check_study_target looks only at what exists
        raise UsageError(f"{out_dir}: --resume: no killed study to resume here (no such directory)")
    check_study_target(cfg, out_dir, overwrite, resume)
    # Every check is done: a refusal above is the only line printed.
    if scheduler is not None and jobs is not None:
        _say("note: --jobs is ignored with --scheduler (the cluster's workers do the work)")
    if warning:
        _say(f"warning: {warning}")
    # The workers boot while the tables load; a scheduler that cannot be reached is refused
    # before the compile notice.
    executor = make_executor(n_jobs, warm_up, backend=backend, scheduler=scheduler, scheduler_wait_s=scheduler_wait)
    _say_if_compiling()
    from sdre_cli.study.summary import scenario_summary

    with _Progress() as progress:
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
    summary = scenario_summary(runs_df, cfg.requirements)
    print(_summary_text(summary, cfg.requirements))
    workers = f"{executor.jobs} job(s)" if scheduler is None else f"the cluster at {scheduler}"
    _say(f"wrote {len(runs_df)} runs to {out_dir} in {time.perf_counter() - t0:.2f} s with {workers}")


@app.command("rerun", cls=_Command)
@_guarded
def rerun(
    study_dir: Path = typer.Argument(..., metavar="DIR", help="Study directory written by `sdre montecarlo`."),
    case: str = typer.Option(..., "--case", metavar="C", help="Case name."),
    level: str = typer.Option(..., "--level", metavar="L", help="Uncertainty level name."),
    run: int = typer.Option(..., "--run", metavar="K", help="Run number (0: nominal)."),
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
    """Rebuild one run of a study from its stored provenance (config, master seed, gain tables); print its metrics."""
    from sdre_cli.core.metrics import METRIC_UNITS
    from sdre_cli.pipeline import rerun_run

    row, path = rerun_run(study_dir, case, level, run, controller, out, say=_say)
    rows = [[m, fmt_value(row[m], ".6g"), u] for m, u in METRIC_UNITS.items()]
    where = f"{row['case']}/{row['controller']}/{row['level']} run {row['run']}"
    print(f"{where}: {row['status']} {row['reason']}".rstrip())
    print(text_table(["metric", "value", "unit"], rows))
    if path is not None:
        _say(f"wrote the trajectory to {path}")


@app.command("report", cls=_Command)
@_guarded
def report(
    study_dir: Path = typer.Argument(..., metavar="DIR", help="Study directory written by `sdre montecarlo`."),
    out: Optional[Path] = typer.Option(
        None, "--out", metavar="OUTDIR", show_default="DIR/report", help="Report directory."
    ),
) -> None:
    """Render the paper's figures, Table 1, summaries and index.html from a study's Parquet results."""
    from sdre_cli.report.build import build_report

    t0 = time.perf_counter()
    path = build_report(study_dir, out, say=_say)
    _say(f"wrote report to {path / 'index.html'} in {time.perf_counter() - t0:.1f} s")


@app.command("regress", cls=_Command)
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
        False, "--update", metavar=_FLAG, help="Regenerate the golden files (review the diff after)."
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
                print(_differences_text(outcome.differences, max_rows))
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
        print(_differences_text(outcome.differences, max_rows))
        raise typer.Exit(1)
    print(f"regression ok: {outcome.compared} values within tolerance ({time.perf_counter() - t0:.1f} s)")


def _differences_text(diffs, max_rows: int) -> str:
    header = ["scenario", "run", "column", "time [s]", "stored", "new", "difference", "tolerance"]
    rows = [[d.where, d.run, d.column, d.time, d.stored, d.new, d.difference, d.tolerance] for d in diffs[:max_rows]]
    text = text_table(header, rows)
    if len(diffs) > max_rows:
        text += f"\n... and {len(diffs) - max_rows} more"
    return text


class _Progress:
    """Progress of a study: a rich bar with ETA on a terminal, plain lines otherwise."""

    def __init__(self) -> None:
        self.total = 0
        self.done = 0
        self.bar = None
        self.t0 = time.perf_counter()
        self.last = 0.0
        self.done0 = 0

    def __enter__(self) -> _Progress:
        return self

    def start(self, total: int, done: int = 0) -> None:
        self.total = total
        self.done = done
        self.t0 = time.perf_counter()
        self.done0 = done
        if sys.stderr.isatty():
            from rich.console import Console
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeElapsedColumn, TimeRemainingColumn

            self.bar = Progress(
                "runs",
                BarColumn(),
                MofNCompleteColumn(),
                TimeElapsedColumn(),
                "ETA",
                TimeRemainingColumn(),
                console=Console(stderr=True),
                transient=True,
            )
            self.bar.start()
            self.task = self.bar.add_task("runs", total=total, completed=done)
        else:
            _say(f"running {total - done:,} runs" + (f" ({done:,} done before)" if done else ""))

    def advance(self, n: int) -> None:
        self.done += n
        if self.bar is not None:
            self.bar.update(self.task, completed=self.done)
            return
        now = time.perf_counter()
        if now - self.last >= 5.0 or self.done == self.total:
            self.last = now
            elapsed = now - self.t0
            new = self.done - self.done0
            eta = elapsed / new * (self.total - self.done) if new else float("nan")
            _say(
                f"{self.done}/{self.total} runs ({100 * self.done / max(self.total, 1):.0f} %), "
                f"{elapsed:.1f} s elapsed, ETA {eta:.1f} s"
            )

    def __exit__(self, *exc) -> None:
        if self.bar is not None:
            self.bar.stop()


def _summary_text(summary, req) -> str:
    rows = []
    for r in summary.itertuples():
        rows.append(
            [r.case, r.controller, r.level, f"{r.ok}/{r.failed}"]
            + [fmt_value(getattr(r, f"max_torque_Nm_{k}"), ".3e") for k in ("p50", "p95", "max")]
            + [fmt_value(getattr(r, f"settling_time_s_{k}"), ".0f") for k in ("p50", "p95", "max")]
            + [f"{100 * r.frac_within_torque_limit:.0f} %"]
        )
    header = [
        "case",
        "controller",
        "level",
        "ok/failed",
        "torque p50 [N m]",
        "p95 [N m]",
        "max [N m]",
        "settle p50 [s]",
        "p95 [s]",
        "max [s]",
        f"<= {req.torque_limit_Nm:g} N m",
    ]
    return text_table(header, rows)


def _arrow_allocator_for_rlimit_as() -> None:
    """Under a finite ``RLIMIT_AS`` (``ulimit -v``, as batch schedulers set it), have pyarrow use the
    system allocator: its default, mimalloc, reserves a 1 GiB arena up front, which alone made a
    2 GB limit fail the paper study (see :data:`sdre_cli.study.resources.MAIN_VM_BYTES`). Before
    pyarrow is imported, and inherited by the workers; a user's own choice stays."""
    import resource

    if resource.getrlimit(resource.RLIMIT_AS)[0] != resource.RLIM_INFINITY:
        os.environ.setdefault("ARROW_DEFAULT_MEMORY_POOL", "system")


def main() -> None:  # pragma: no cover - console-script entry point
    _guard_std_streams()
    _arrow_allocator_for_rlimit_as()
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
        except (_OutputGone, OSError):  # the reader went away after the last write
            code = code or EXIT_OUTPUT_GONE
    os._exit(code)


if __name__ == "__main__":  # pragma: no cover
    main()
