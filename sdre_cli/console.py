"""The terminal side of the ``sdre`` command line: one-line errors, lost streams, progress, tables.

:mod:`sdre_cli.cli` declares the commands; this module is how they talk to a terminal (or a
pipe, or nothing): a usage error as one ``error:`` line, a closed stdout or a reader gone away
as exit status 141, the study's progress bar or plain lines, the live status of a compile,
and the text tables of results.
"""

from __future__ import annotations

import errno
import os
import sys
import threading
import time
from collections.abc import Callable

import typer
import typer.core

from sdre_cli.console_values import fast_values
from sdre_cli.report.text import fmt_value, percent, text_table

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


EXIT_VERDICT_FAILS = 1
"""Exit status of ``sdre report --fail-on-verdict`` when some scenario fails a requirement."""

EXIT_OUTPUT_GONE = 141
"""Exit status when stdout or stderr is closed or its reader has gone (``| head``): 128 + SIGPIPE,
the status of a coreutils command killed by the signal, so a shell pipeline reads it the same way."""


class OutputGone(Exception):
    """stdout or stderr cannot be written (closed, or a pipe whose reader exited).

    Not an :class:`OSError`, so that no handler of the user's paths mistakes it for one.
    """


class _Stream:
    """A text stream whose broken pipe raises :class:`OutputGone` (``None``: a closed stream)."""

    def __init__(self, stream) -> None:
        self._stream = stream

    def write(self, text: str) -> int:
        if self._stream is None:
            raise OutputGone
        return self._call("write", text)

    def flush(self) -> None:
        if self._stream is not None:
            self._call("flush")

    def _call(self, method: str, *args):
        try:
            return getattr(self._stream, method)(*args)
        except (BrokenPipeError, ValueError) as exc:  # ValueError: the stream was closed
            raise OutputGone from exc
        except OSError as exc:
            if exc.errno == errno.EBADF:  # a descriptor that is not open for writing
                raise OutputGone from exc
            raise

    def isatty(self) -> bool:
        return self._stream is not None and self._stream.isatty()

    def __getattr__(self, name: str):
        if self._stream is None:
            raise AttributeError(name)
        return getattr(self._stream, name)


def guard_std_streams() -> None:
    """Make a closed stdout or a broken pipe end the command quietly with :data:`EXIT_OUTPUT_GONE`.

    A closed descriptor 0, 1 or 2 gets ``/dev/null``, so that no file sdre opens takes
    its number (a worker or a C library writing to "stdout" would write into it).
    Then a write to a closed stdout, or to either stream once its reader has gone,
    raises :class:`OutputGone`. A closed stderr drops the diagnostics and lets the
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


class OneLineGroup(typer.core.TyperGroup):
    """The command group, whose parse errors are one ``error:`` line and exit status 2 (not a Rich box),
    and whose lost stdout or stderr ends it with :data:`EXIT_OUTPUT_GONE`."""

    def get_help_option(self, ctx):
        return _flag_help_option(super().get_help_option(ctx))

    def main(self, args=None, prog_name=None, complete_var=None, standalone_mode=True, **extra):
        try:
            code = self._main(args, prog_name, complete_var, **extra)
        except OutputGone:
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
            say(f"error: {_usage_line(exc)}")
            return 2
        except _click_errors.ClickException as exc:
            say(f"error: {' '.join(exc.format_message().split())}")
            return exc.exit_code
        except typer.Abort:
            return 1
        return code if isinstance(code, int) else 0


class Command(typer.core.TyperCommand):
    """A command whose help reads as the README's command table: ``CONFIG``, not ``{CONFIG}``,
    and no ``<bool>`` after ``--help``; and whose plain values are converted without pydantic
    (:mod:`sdre_cli.console_values`)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        fast_values(self.params)

    def collect_usage_pieces(self, ctx) -> list[str]:
        # typer >= 0.22 writes a required argument as {CONFIG}.
        return [p[1:-1] if p.startswith("{") and p.endswith("}") else p for p in super().collect_usage_pieces(ctx)]

    def get_help_option(self, ctx):
        return _flag_help_option(super().get_help_option(ctx))


def _flag_help_option(option):
    if option is not None:
        option.metavar = FLAG
        fast_values([option])
    return option


FLAG = ""
"""The metavar of a flag: nothing (typer >= 0.22 would show ``<bool>``)."""

STUDY_DIR_DEFAULT = "results/<study name>"
"""How ``--help`` shows a default computed from the config (typer puts it in ``[default: ...]``)."""


def say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


MARGINS_LINEARISATION = "the loop's linearisation for the margins"
"""What :func:`compile_kernel`'s status calls the linearisation variants (``sdre report``, ``sdre worstcase``)."""


def compile_kernel(
    say: Callable[[str], None], variants: tuple[str, ...] | None = None, name: str = "the simulation kernel"
) -> None:
    """Load the simulation kernel, compiling it first when this machine's cache lacks it, with a live
    status (the seconds elapsed against the measured estimate) instead of a progress bar stuck at 0.

    One process compiles (:func:`~sdre_cli.study.kernel.ensure_kernel`): the workers started after
    this load what it compiled. ``variants``: the kernel variants the command's runs need
    (:func:`~sdre_cli.study.kernel.kernel_variants`); None: the default one; empty: nothing to do.
    ``name``: what the status calls them.
    """
    from sdre_cli.study.kernel import DEFAULT_VARIANTS, compile_estimate_s, ensure_kernel, kernel_is_cached

    variants = DEFAULT_VARIANTS if variants is None else variants
    if not variants or kernel_is_cached(variants):
        return
    estimate = compile_estimate_s([v for v in variants if not kernel_is_cached((v,))])
    what = f"compiling {name} (once per machine; about {estimate:.0f} s)"
    t0 = time.perf_counter()
    done = threading.Event()
    if sys.stderr.isatty():
        from rich.console import Console

        status = Console(stderr=True).status(what)
        status.start()

        def tick() -> None:
            while not done.wait(1.0):
                status.update(f"{what}: {time.perf_counter() - t0:.0f} s")

    else:
        say(what)
        status = None

        def tick() -> None:
            while not done.wait(15.0):
                say(f"still compiling: {time.perf_counter() - t0:.0f} s of about {estimate:.0f} s")

    ticker = threading.Thread(target=tick, name="sdre-compile-status", daemon=True)
    ticker.start()
    try:
        ensure_kernel(variants)
    finally:
        done.set()
        ticker.join()
        if status is not None:
            status.stop()
    say(f"compiled {name} in {time.perf_counter() - t0:.0f} s (cached: the next runs load it)")


def differences_text(diffs, max_rows: int) -> str:
    header = ["scenario", "run", "column", "time [s]", "stored", "new", "difference", "tolerance"]
    rows = [[d.where, d.run, d.column, d.time, d.stored, d.new, d.difference, d.tolerance] for d in diffs[:max_rows]]
    text = text_table(header, rows)
    if len(diffs) > max_rows:
        text += f"\n... and {len(diffs) - max_rows} more"
    return text


PLAIN_EVERY_S = 5.0
"""Seconds between two plain progress lines (off a terminal)."""

ETA_MIN_UPDATES = 3
"""Updates after the first one before an ETA is printed (and :data:`ETA_MIN_S` seconds of them)."""

ETA_MIN_S = 2.0
"""Seconds after the first update before an ETA is printed (and :data:`ETA_MIN_UPDATES` updates)."""


class Rate:
    """The ETA of work measured from its first finished piece on.

    The first piece carries the start-up (workers booting, a kernel loading, the context
    shipped), so the rate is counted from the moment it finished, and an ETA is given only
    once :data:`ETA_MIN_UPDATES` more updates and :data:`ETA_MIN_S` seconds have followed it:
    a study whose first batch came after a 300 s compile had printed "ETA 13111.8 s" for
    what then took 4 s.
    """

    def __init__(self) -> None:
        self.t_first: float | None = None
        self.done_first = 0
        self.updates = 0

    def update(self, done: int, now: float) -> None:
        """Record that ``done`` pieces are finished at ``now`` (``time.perf_counter()``, s)."""
        if self.t_first is None:
            self.t_first, self.done_first = now, done
        else:
            self.updates += 1

    def eta_s(self, done: int, total: int, now: float) -> float | None:
        """Seconds left for ``total - done`` pieces at the rate since the first one; None while unknown."""
        if done >= total:
            return 0.0
        if self.t_first is None or self.updates == 0 or done <= self.done_first:
            return None
        span = now - self.t_first
        if self.updates < ETA_MIN_UPDATES or span < ETA_MIN_S:
            return None
        return (total - done) * span / (done - self.done_first)


def eta_text(eta_s: float | None) -> str:
    """``ETA 12.3 s``, or ``ETA estimating`` while :class:`Rate` has too little to go on."""
    return "ETA estimating" if eta_s is None else f"ETA {eta_s:.1f} s"


def _rich_progress(*after_count: str):
    """A transient rich bar on stderr: the task's description, the bar, ``done/total``, ``after_count``, times."""
    from rich.console import Console
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    return Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        *after_count,
        TimeElapsedColumn(),
        "ETA",
        TimeRemainingColumn(),
        console=Console(stderr=True),
        transient=True,
    )


class Progress:
    """Progress of a study: a rich bar with ETA on a terminal, plain lines otherwise."""

    def __init__(self) -> None:
        self.total = 0
        self.done = 0
        self.bar = None
        self.t0 = time.perf_counter()
        self.last = 0.0
        self.rate = Rate()

    def __enter__(self) -> Progress:
        return self

    def start(self, total: int, done: int = 0) -> None:
        self.total = total
        self.done = done
        self.t0 = time.perf_counter()
        if sys.stderr.isatty():
            self.bar = _rich_progress()
            self.bar.start()
            self.task = self.bar.add_task("runs", total=total, completed=done)
        else:
            say(f"running {total - done:,} runs" + (f" ({done:,} done before)" if done else ""))

    def advance(self, n: int) -> None:
        self.done += n
        if self.bar is not None:
            self.bar.update(self.task, completed=self.done)
            return
        now = time.perf_counter()
        self.rate.update(self.done, now)
        if now - self.last >= PLAIN_EVERY_S or self.done == self.total:
            self.last = now
            say(
                f"{self.done}/{self.total} runs ({100 * self.done / max(self.total, 1):.0f} %), "
                f"{now - self.t0:.1f} s elapsed, {eta_text(self.rate.eta_s(self.done, self.total, now))}"
            )

    def __exit__(self, *exc) -> None:
        if self.bar is not None:
            self.bar.stop()


class ReportProgress:
    """Progress of ``sdre report``: its stages and a figure count.

    Called as ``progress(stage, figures done, figures planned)`` by
    :func:`~sdre_cli.report.build.build_report`. On a terminal, a rich bar whose label is the stage;
    otherwise a plain line ``report: <stage>: 12/40 figures, 8.1 s elapsed, ETA ...`` at each new stage
    and every :data:`PLAIN_EVERY_S` seconds, and on leaving ``report: 40/40 figures, 77.4 s``.
    """

    def __init__(self) -> None:
        self.t0 = time.perf_counter()
        self.stage = None
        self.done = 0
        self.total = 0
        self.last = 0.0
        self.rate = Rate()
        self.bar = None  # started at the first stage: a compile's status may come before it (one live display)

    def __enter__(self) -> ReportProgress:
        return self

    def __call__(self, stage: str, done: int, total: int) -> None:
        now = time.perf_counter()
        if done > self.done:
            self.rate.update(done, now)
        new_stage, self.stage, self.done, self.total = stage != self.stage, stage, done, total
        if self.bar is None and sys.stderr.isatty():
            self.bar = _rich_progress("figures")
            self.bar.start()
            self.task = self.bar.add_task("report", total=None)
        if self.bar is not None:
            self.bar.update(self.task, description=stage, completed=done, total=total or None)
            return
        if not new_stage and now - self.last < PLAIN_EVERY_S:
            return
        self.last = now
        count = f": {done}/{total} figures" if total else ""
        eta = f", {eta_text(self.rate.eta_s(done, total, now))}" if 0 < done < total else ""
        say(f"report: {stage}{count}, {now - self.t0:.1f} s elapsed{eta}")

    def __exit__(self, exc_type, *exc) -> None:
        if self.bar is not None:
            self.bar.stop()
        if exc_type is None:
            say(f"report: {self.done}/{self.total} figures, {time.perf_counter() - self.t0:.1f} s")


PLAN_SAMPLES = 3001
"""Samples of the runs :data:`RUN_S_PER_SAMPLE` was measured on: the paper's 3000 s at 1 s."""

RUN_S_PER_SAMPLE = {k: ms * 1e-3 / PLAN_SAMPLES for k, ms in (("sdre-table", 1.2), ("lqr", 1.3), ("sdre-online", 26.0))}
"""Seconds per output sample of one run on one job, per controller kind: the run and its metrics row,
no trajectory. Measured on the 2-core development machine, shared (load about 5), with a warm kernel:
``sdre montecarlo configs/paper.yaml --trajectories none --jobs 1`` (808 runs, 0.8 to 1.1 s of
runs: 1.2 ms per run), and ``configs/controllers.yaml`` reduced to one controller, ``--runs 50``
(204 runs, the rate after the first batch: 26 ms per ``sdre-online`` run, 1.3 ms per ``lqr`` run).
A run's cost scales with its samples (``horizon_s / output_step_s``); see :func:`preflight_text`."""

KEPT_S_PER_SAMPLE = 2.2e-3 / PLAN_SAMPLES
"""Seconds per sample of a kept trajectory, written, on one job: ``configs/paper.yaml --trajectories
all --jobs 1`` took 2.3 to 2.8 s of runs, 2.2 ms per run more than with ``none`` (same machine)."""


def _slowest_kind(kinds: list[str]) -> tuple[str, float]:
    unknown = max(RUN_S_PER_SAMPLE.values())  # a kind not measured: the slowest known
    slowest = max(kinds or ["sdre-table"], key=lambda k: RUN_S_PER_SAMPLE.get(k, unknown))
    return slowest, RUN_S_PER_SAMPLE.get(slowest, unknown)


def one_job_s(est, kinds: list[str]) -> float:
    """The estimated seconds of a study's runs on one job (``est`` as :func:`preflight_text`'s), from
    :data:`RUN_S_PER_SAMPLE` (of the slowest controller kind in ``kinds``) and :data:`KEPT_S_PER_SAMPLE`."""
    _, per_sample = _slowest_kind(kinds)
    kept_samples = est.kept_runs * est.kept_samples_per_run
    return est.n_runs * est.samples_per_run * per_sample + kept_samples * KEPT_S_PER_SAMPLE


def preflight_text(est, jobs: int | None, kinds: list[str]) -> str:
    """The line before a study: its runs, the estimated disk and memory (``est``, the
    :class:`~sdre_cli.study.resources.StudyEstimate` the resource checks computed) and the expected
    wall time of its runs on ``jobs`` workers (None: a cluster's, unknown here), from
    :data:`RUN_S_PER_SAMPLE` (of the slowest controller kind in ``kinds``) and :data:`KEPT_S_PER_SAMPLE`.
    Start-up and a first compile come on top."""
    from sdre_cli.study.executors import usable_cores
    from sdre_cli.study.resources import format_bytes

    slowest, per_sample = _slowest_kind(kinds)
    one_job = one_job_s(est, kinds)
    run_ms, kept_ms = 1e3 * PLAN_SAMPLES * per_sample, 1e3 * PLAN_SAMPLES * KEPT_S_PER_SAMPLE
    basis = (
        f"basis: {run_ms:.2g} ms per {slowest} run and {kept_ms:.2g} ms per kept trajectory of {PLAN_SAMPLES} "
        "samples on one job, measured on a shared 2-core machine and scaled by samples; start-up and a first "
        "compile come on top"
    )
    if jobs is None:
        when = f"about {_duration(one_job)} of runs in worker time on the cluster"
    else:
        when = f"about {_duration(one_job / min(jobs, usable_cores()))} of runs with {jobs} job(s)"
    disk = format_bytes(est.output_bytes + est.table_output_bytes)
    return (
        f"plan: {est.n_runs:,} runs, about {disk} of disk and {format_bytes(est.peak_memory_bytes)} of memory, "
        f"{when} ({basis})"
    )


def _duration(seconds: float) -> str:
    """``0.8 s``, ``42 s``, ``12 min``, ``3.5 h``."""
    if seconds < 10:
        return f"{seconds:.1f} s"
    if seconds < 600:
        return f"{seconds:.0f} s"
    if seconds < 3 * 3600:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


TABLE_HEADERS = ["case", "controller", "q1", "q2", "r", "points", "min eig P", "max CARE resid"]
TABLE_HEADERS += ["max Re(A-BK) [1/s]", "content hash"]


def tables_text(cfg, tables: dict) -> tuple[str, int]:
    """The table ``sdre build-table`` prints, a row per gain table of ``tables`` (``(case, controller) ->
    GainTable``) in the config's order: weights, breakpoints, the checks' worst values, its content
    hash; and the row count."""
    from sdre_cli.storage.tables import content_hash

    rows = [
        [case.name, spec.name, f"{case.q1:g}", f"{case.q2:g}", f"{case.r:g}", str(len(t.gains))]
        + [f"{t.p_min_eig.min():.3e}", f"{t.care_residual.max():.1e}", f"{t.closed_loop_max_real.max():.3e}"]
        + [content_hash(t)]
        for case, spec in cfg.scenario_pairs()
        if (t := tables.get((case.name, spec.name))) is not None
    ]
    return text_table(TABLE_HEADERS, rows), len(rows)


def summary_text(summary, verdict) -> str:
    """The console summary of ``sdre montecarlo``: per scenario its percentiles (``summary``, of
    :func:`~sdre_cli.study.summary.scenario_summary`) and its verdict (``verdict``, of
    :func:`~sdre_cli.study.verdict.verdict_table`, the one the report opens with): per requirement
    the percent of perturbed runs that pass, then PASS or FAIL and the deciding requirement."""
    from sdre_cli.study.verdict import ALL, scenario_verdicts

    names = list(dict.fromkeys(verdict.loc[verdict["requirement"] != ALL, "requirement"]))
    headers = {
        r.requirement: f"{r.requirement} <= {r.limit:g} {r.unit}"
        for r in verdict.drop_duplicates("requirement").itertuples()
        if r.requirement != ALL
    }
    cell = {(r.case, r.controller, r.level, r.requirement): r for r in verdict.itertuples()}
    overall = {(r.case, r.controller, r.level): r for r in scenario_verdicts(verdict).itertuples()}
    rows = []
    for r in summary.itertuples():
        key = (r.case, r.controller, r.level)
        v = overall.get(key)
        rows.append(
            [r.case, r.controller, r.level, f"{r.ok}/{r.failed}"]
            + [fmt_value(getattr(r, f"max_torque_Nm_{k}"), ".3e") for k in ("p50", "max")]
            + [fmt_value(getattr(r, f"settling_time_s_{k}"), ".0f") for k in ("p50", "max")]
            + [_pass_cell(cell.get((*key, n))) for n in names]
            + [_verdict_cell(v)]
        )
    header = ["case", "controller", "level", "ok/failed", "torque p50 [N m]", "max [N m]", "settle p50 [s]"]
    header += ["max [s]"] + [headers[n] for n in names] + ["verdict"]
    return text_table(header, rows)


def _verdict_cell(v) -> str:
    """``PASS``, ``FAIL (settling)``, or ``FAIL (too few runs)`` when every run passes but not enough ran."""
    if v is None or v.verdict == "PASS":
        return "" if v is None else v.verdict
    return f"FAIL ({'too few runs' if v.passing == v.runs else v.deciding})"


def _pass_cell(r) -> str:
    """``"100 %"`` or ``"96 % FAIL"``: the percent of perturbed runs passing one requirement."""
    if r is None:
        return ""
    return percent(r.fraction) if r.verdict == "PASS" else f"{percent(r.fraction)} FAIL"


def arrow_allocator_for_rlimit_as() -> None:
    """Under a finite ``RLIMIT_AS`` (``ulimit -v``, as batch schedulers set it), have pyarrow use the
    system allocator: its default, mimalloc, reserves a 1 GiB arena up front, which alone made a
    2 GB limit fail the paper study (see :data:`sdre_cli.study.resources.MAIN_VM_BYTES`). Before
    pyarrow is imported, and inherited by the workers; a user's own choice stays."""
    import resource

    if resource.getrlimit(resource.RLIMIT_AS)[0] != resource.RLIM_INFINITY:
        os.environ.setdefault("ARROW_DEFAULT_MEMORY_POOL", "system")


def worstcase_text(found, runs, requirements, same_set: dict[str, bool]) -> str:
    """The console table of worst cases, beside the study's Monte Carlo maximum when ``runs`` is given
    (only where ``same_set`` does not say the study's level of that name is another set)."""
    from sdre_cli.study.worstcase import monte_carlo_max

    head = ["case", "controller", "level", "metric", "worst inside the set", "runs used", "meets requirements"]
    head.append("disk margin")
    if runs is not None:
        head.insert(5, "Monte Carlo max (runs)")
    rows = []
    for r in found.itertuples(index=False):
        line = [r.case, r.controller, r.level, r.metric, fmt_value(r.value, ".6g"), f"{r.runs_used:,}"]
        line.append("yes" if r.meets_requirements else "no")
        line.append(fmt_value(r.disk_margin, ".3g"))
        if runs is not None:
            value, n = monte_carlo_max(runs, r.case, r.controller, r.level, r.metric, requirements)
            mc = f"{fmt_value(value, '.6g')} ({n:,})"
            if not same_set.get(r.level, True):
                mc = "another set of that name"
            line.insert(5, mc if n else "not in the study")
        rows.append(line)
    return text_table(head, rows)
