"""What a study will cost, and a refusal before any work starts when the machine cannot pay.

:func:`estimate_study` turns a config into figures (runs, samples, bytes);
:func:`check_resources` compares them with the free disk space of the output
directory and the memory available, and raises one line naming the field to
change, e.g. ``paper.yaml: simulation: 3.0e+10 samples per run need about
2.2 TiB of memory for samples, 22.1 GiB available``. All arithmetic is on
Python integers: ``--runs 2**70`` is estimated, and refused, in microseconds,
without building any task list or array.

Every figure is an estimate from the constants below; each constant says
where it comes from.
"""

from __future__ import annotations

import math
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

from sdre_cli.core.gain_table import BUILD_CHUNK_POINTS
from sdre_cli.errors import ConfigError, SdreError
from sdre_cli.study.config import StudyConfig, short_repr
from sdre_cli.study.executors import usable_cores
from sdre_cli.study.tables import table_threads

TRAJECTORY_COLUMNS = 11
"""Columns of a trajectory part file: run, t, sigma_1..3, omega_1..3, tau_1..3 (storage layer)."""

TRAJECTORY_BYTES_PER_SAMPLE = TRAJECTORY_COLUMNS * 8
"""Uncompressed bytes of one trajectory row (every column counted as 8 bytes): 88."""

RUN_ROW_DISK_BYTES = 352
"""Uncompressed bytes of one row of ``runs.parquet``: 43 columns (schema version 5), 38 of them
numbers of 8 bytes (measured: 348 bytes of Arrow columns per row)."""

TABLE_FILE_BYTES_PER_POINT = 27 * 8
"""Uncompressed bytes of one row of a gain-table file: 6 coordinates, 18 gains, 3 checks (float64)."""

SAMPLE_BYTES = 10 * 8
"""Memory of one sample of one run: t, sigma (3), omega (3), tau (3) as float64 = 80 bytes."""

ARROW_COPY_FACTOR = 3
"""A worker holds one task's results (1x), their concatenated Arrow columns (1x) and the
Parquet encoder's buffers (up to 1x) at once."""

RUN_COPY_FACTOR = 2
"""One run's samples (1x) plus the temporaries of its metrics (up to 1x), for ``simulate``."""

TABLE_BUILD_BYTES_PER_POINT = 40_000
"""Peak memory of building one gain table, per grid point (bytes). Measured: peak RSS minus the
RSS before :func:`~sdre_cli.core.gain_table.build_gain_table`, 37.8 / 37.9 / 37.9 kB per point for
4^6, 5^6 and 6^6 grids (numpy 2.4, LAPACK). The batched solver holds per point the 12x12
Hamiltonian, its complex eigenvectors (12x12) and eigenvalues, the 6x6 stable subspace, and for each
Newton-Kleinman step the 36x36 Kronecker matrix of the Lyapunov equation (10.4 kB), its einsum
temporary and LAPACK's copy of it: about 35 kB. The build solves at most
:data:`~sdre_cli.core.gain_table.BUILD_CHUNK_POINTS` points at once, so this is paid per point of a
chunk, and :data:`TABLE_BUILT_BYTES_PER_POINT` per point of the whole grid."""

TABLE_BUILT_BYTES_PER_POINT = 1_000
"""Memory of a table under construction, per grid point, besides the chunk being solved: the grid
coordinates (48 B), gains (144 B), checks (24 B), and the table file's Arrow columns while it is
written (27 x 8 B, up to twice)."""

TABLE_HELD_BYTES_PER_POINT = 320
"""Memory of a built gain table, per grid point: the 3x6 gains (144 B), the interpolation kernel's
contiguous copy of them (144 B) and three validation figures (24 B)."""

RUN_ROW_MEMORY_BYTES = 3_000
"""Memory of one run's row in the main process: a dict of 43 entries with its float objects
(measured 2.25 kB with tracemalloc, schema version 5) and its share of the final DataFrame."""

WORKER_BASE_BYTES = 150 * 2**20
"""Memory of one worker process before any task: Python, numpy, numba, pyarrow and the compiled
kernel (measured 127 MiB of RSS after the imports)."""

MAIN_VM_BYTES = 800 * 2**20
"""Virtual size of the ``sdre`` process before its data (RLIMIT_AS counts virtual memory, not RSS):
Python, numpy, scipy, numba with LLVM's code and pyarrow, mapped and reserved. Measured: VmPeak of a
warm ``sdre simulate configs/paper.yaml`` 805,544 kB (787 MiB, of which its samples and tables are
under 35 MiB), with pyarrow's system allocator (the CLI picks it under a finite RLIMIT_AS: pyarrow's
default mimalloc reserves a 1 GiB arena up front, VmPeak 1,854,112 kB, and then a 2 GB
``ulimit -v`` fails the paper study)."""

EXECUTOR_VM_BYTES = 100 * 2**20
"""What the main process of ``montecarlo`` adds while it drives the workers (loky's threads, their
stacks and glibc malloc arenas, the results in flight). Measured: VmPeak 1,159,712 kB (1.11 GiB)
for the paper study with 2 loky workers and no limit, most of it 64 MiB arenas that glibc only
reserves when it can: under ``ulimit -v 1000000`` (977 MiB) the study completes, under 900000 it
fails. 800 + 100 MiB puts the refusal between the two."""

WORKER_VM_BYTES = 600 * 2**20
"""Virtual size of one loky worker before its task's data. Measured: VmPeak 654,536 kB and
639,884 kB of the two workers of the paper study (numba's kernel loaded from its cache, one task of
100 runs x 3001 samples: 69 MiB of samples by :data:`ARROW_COPY_FACTOR`), so about 570 MiB before
the data; rounded up."""

WHAT = ("table", "simulate", "montecarlo")
"""What :func:`check_resources` checks for: ``build-table``, ``simulate`` or ``montecarlo``."""


class ResourceError(SdreError):
    """A study would not fit the machine: not enough disk space or memory."""


@dataclass(frozen=True)
class StudyEstimate:
    """Estimated cost of a study (every byte figure uncompressed).

    Attributes
    ----------
    n_runs : int
        Runs of the Monte Carlo study: cases x levels x (runs + 1); 0 without a montecarlo section.
    samples_per_run : int
        Output samples of one run (:attr:`~sdre_cli.study.config.Simulation.n_samples`).
    grid_points : int
        Points of one gain table (product of the breakpoint counts).
    output_bytes : int
        What the study writes: the kept trajectories (``kept_runs x kept_samples_per_run x``
        :data:`TRAJECTORY_BYTES_PER_SAMPLE`) plus the runs table (``n_runs x`` :data:`RUN_ROW_DISK_BYTES`), bytes.
    table_output_bytes : int
        The gain-table files of every case, bytes.
    run_memory_bytes : int
        One run's samples and their metrics' temporaries (``simulate``), bytes.
    peak_memory_bytes : int
        What the processes of a Monte Carlo study hold at once, bytes: per worker, one task's runs of
        samples times :data:`ARROW_COPY_FACTOR`, the gain tables and the process itself, times ``jobs``;
        plus the gain tables and every run's row in the main process.
    table_memory_bytes : int
        Peak memory of building the gain tables that are built at once (one, or one per core for small
        grids: :func:`~sdre_cli.study.tables.table_threads`), each ``grid_points x``
        :data:`TABLE_BUILD_BYTES_PER_POINT` (at most a chunk's) plus the table itself, bytes.
    jobs : int
        Worker processes the estimate assumes.
    batch_runs : int
        Runs of one task (``min(batch_size, runs + 1)``).
    tables_held_bytes : int
        The built gain tables of every case, as one process holds them, bytes.
    kept_runs : int
        Runs whose trajectories the study writes (``montecarlo.trajectories``: all, none or runs
        ``0 .. N-1`` of each scenario).
    kept_samples_per_run : int
        Samples of one kept trajectory (every ``trajectory_step_s / output_step_s``-th output sample).
    worker_sample_bytes : int
        The samples one worker holds at once: the kept runs of one task times :data:`ARROW_COPY_FACTOR`,
        or one run's and its metrics' temporaries (:data:`RUN_COPY_FACTOR`) when it keeps fewer, bytes.
    """

    n_runs: int
    samples_per_run: int
    grid_points: int
    output_bytes: int
    table_output_bytes: int
    run_memory_bytes: int
    peak_memory_bytes: int
    table_memory_bytes: int
    jobs: int
    batch_runs: int
    tables_held_bytes: int
    kept_runs: int = 0
    kept_samples_per_run: int = 0
    worker_sample_bytes: int = 0


def table_grid_points(cfg: StudyConfig) -> list[int]:
    """Points of every gain table a study builds: one per (case, table controller)."""
    return [math.prod(len(b) for b in cfg.grid(spec)) for _, spec in cfg.scenario_pairs() if spec.uses_table]


def _largest_grid_field(cfg: StudyConfig) -> str:
    """The config path of the largest gain-table grid: ``breakpoints`` or ``controllers[i].breakpoints``."""
    best, field = -1, "breakpoints"
    for i, spec in enumerate(cfg.controllers or ()):
        if spec.uses_table and spec.breakpoints is not None:
            n = math.prod(len(b) for b in spec.breakpoints)
            if n > best:
                best, field = n, f"controllers[{i}].breakpoints"
    own = math.prod(len(b) for b in cfg.breakpoints)
    uses_own = any(spec.uses_table and spec.breakpoints is None for _, spec in cfg.scenario_pairs())
    return "breakpoints" if uses_own and own >= best else field


def estimate_study(cfg: StudyConfig, runs: int | None = None, jobs: int = 1) -> StudyEstimate:
    """Estimate what a study costs, without allocating anything in proportion to it.

    Parameters
    ----------
    cfg : StudyConfig
        The study.
    runs : int, optional
        Perturbed runs per scenario (CLI ``--runs``); default ``cfg.montecarlo.runs`` (0 without a
        montecarlo section).
    jobs : int
        Worker processes (>= 1).

    Raises
    ------
    ConfigError
        When ``runs`` is not a non-negative integer (naming ``--runs``).
    """
    if runs is not None and (isinstance(runs, bool) or not isinstance(runs, int) or runs < 0):
        raise ConfigError(f"--runs: must be a non-negative integer, got {short_repr(runs)}")
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise ResourceError(f"--jobs: must be an integer >= 1, got {short_repr(jobs)}")
    mc = cfg.montecarlo
    per_scenario = runs if runs is not None else (mc.runs if mc is not None else 0)
    n_levels = len(mc.levels) if mc is not None else 0
    batch = min(mc.batch_size, per_scenario + 1) if mc is not None else 1
    samples = cfg.simulation.n_samples
    n_scenarios = len(cfg.scenario_pairs()) * n_levels
    n_runs = n_scenarios * (per_scenario + 1) if mc is not None else 0
    table_points = table_grid_points(cfg)
    points = max(table_points, default=0)
    tables_held = sum(table_points) * TABLE_HELD_BYTES_PER_POINT
    # Runs 0 .. N-1 of each scenario keep their trajectories (None: all), every stride-th sample
    # (as study.montecarlo.make_context and trajectory_columns pick them).
    kept_per_scenario = per_scenario + 1
    stride = 1
    if mc is not None:
        if mc.trajectories is not None:
            kept_per_scenario = min(mc.trajectories, per_scenario + 1)
        if mc.trajectory_step_s is not None:
            stride = max(int(round(mc.trajectory_step_s / cfg.simulation.output_step_s)), 1)
    kept_runs = n_scenarios * kept_per_scenario if mc is not None else 0
    kept_samples = -(-samples // stride)
    run_samples = samples * SAMPLE_BYTES
    worker_samples = max(min(batch, kept_per_scenario) * ARROW_COPY_FACTOR, RUN_COPY_FACTOR) * run_samples
    worker = worker_samples + tables_held + WORKER_BASE_BYTES
    return StudyEstimate(
        n_runs=n_runs,
        samples_per_run=samples,
        grid_points=points,
        output_bytes=kept_runs * kept_samples * TRAJECTORY_BYTES_PER_SAMPLE + n_runs * RUN_ROW_DISK_BYTES,
        table_output_bytes=sum(table_points) * TABLE_FILE_BYTES_PER_POINT,
        run_memory_bytes=samples * SAMPLE_BYTES * RUN_COPY_FACTOR,
        peak_memory_bytes=jobs * worker + tables_held + n_runs * RUN_ROW_MEMORY_BYTES,
        table_memory_bytes=table_threads(points, len(table_points), table_cores())
        * (min(points, BUILD_CHUNK_POINTS) * TABLE_BUILD_BYTES_PER_POINT + points * TABLE_BUILT_BYTES_PER_POINT),
        jobs=jobs,
        batch_runs=batch,
        tables_held_bytes=tables_held,
        kept_runs=kept_runs,
        kept_samples_per_run=kept_samples,
        worker_sample_bytes=worker_samples,
    )


def check_resources(
    cfg: StudyConfig,
    out_dir: Path | None,
    jobs: int = 1,
    runs: int | None = None,
    what: str = "montecarlo",
) -> StudyEstimate:
    """Refuse, before any work starts, a study the machine cannot hold.

    Checks, in this order, for ``what``:

    - ``"table"`` (``build-table``): one gain table can be built in the available memory; the
      table files fit the free disk space of ``out_dir``;
    - ``"simulate"``: one gain table can be built, and one run's samples fit in memory;
    - ``"montecarlo"``: one gain table can be built; the results
      (:attr:`StudyEstimate.output_bytes` plus the table files) fit the free disk space; the
      study's peak memory (:attr:`StudyEstimate.peak_memory_bytes`) fits.

    The disk check uses the nearest existing ancestor of ``out_dir`` and is skipped when
    ``out_dir`` is None (nothing is written); the memory checks use ``MemAvailable`` of
    ``/proc/meminfo`` and are skipped when it cannot be read.

    Parameters
    ----------
    cfg : StudyConfig
        The study.
    out_dir : Path or None
        The study directory that will be written.
    jobs : int
        Worker processes.
    runs : int, optional
        Perturbed runs per scenario (CLI ``--runs``), default from the config.
    what : {"table", "simulate", "montecarlo"}
        The command.

    Returns
    -------
    StudyEstimate

    Raises
    ------
    ResourceError
        One line: ``<file>: <field>: <what> needs about <size> of <disk|memory>, <size> <free|available>``.
    ConfigError
        When ``runs`` is not a non-negative integer.
    """
    if what not in WHAT:
        raise ValueError(f"what must be one of {WHAT}, got {what!r}")
    est = estimate_study(cfg, runs=runs, jobs=jobs)
    src = cfg.source or "<config>"
    runs_field = "--runs" if runs is not None else "montecarlo.runs"
    run_bytes = est.samples_per_run * TRAJECTORY_BYTES_PER_SAMPLE
    available = available_memory()
    if available is not None and est.table_memory_bytes > available:
        raise ResourceError(
            f"{src}: {_largest_grid_field(cfg)}: a gain table of {_count(est.grid_points)} points needs about "
            f"{format_bytes(est.table_memory_bytes)} of memory to build, {format_bytes(available)} available"
        )
    _check_address_space(cfg, est, what, src, runs_field)
    if out_dir is not None and what in ("table", "montecarlo"):
        free, where = _free_disk(Path(out_dir))
        if free == 0 and _disk_size(where) == 0:  # /proc, /sys: not the config's fault, nor a full disk
            raise ResourceError(
                f"{out_dir}: cannot write results there: {short_repr(str(where), 60)} is a virtual filesystem "
                "that holds no files (0 B in all); choose another --out"
            )
        if what == "table":
            need, field, label = est.table_output_bytes, "breakpoints", f"{len(table_grid_points(cfg))} gain table(s)"
        else:
            need = est.output_bytes + est.table_output_bytes
            kept_bytes = est.kept_runs * est.kept_samples_per_run * TRAJECTORY_BYTES_PER_SAMPLE
            if est.kept_runs == est.n_runs and est.kept_samples_per_run == est.samples_per_run:
                field = "simulation" if free is not None and run_bytes > free else runs_field
                label = f"the results ({_count(est.n_runs)} runs x {_count(est.samples_per_run)} samples)"
            else:
                one_kept = est.kept_samples_per_run * TRAJECTORY_BYTES_PER_SAMPLE
                if est.kept_runs and free is not None and one_kept > free:
                    field = "simulation"
                elif kept_bytes > need // 2:
                    field = "montecarlo.trajectories"
                else:
                    field = runs_field
                label = (
                    f"the results ({_count(est.n_runs)} rows, {_count(est.kept_runs)} kept trajectories x "
                    f"{_count(est.kept_samples_per_run)} samples)"
                )
        if free is not None and need > free:
            raise ResourceError(
                f"{src}: {field}: {label} need about {format_bytes(need)} of disk, "
                f"{format_bytes(free)} free in {short_repr(str(where), 60)}"
            )
    if available is None:
        return est
    if what == "simulate" and est.run_memory_bytes > available:
        raise ResourceError(
            f"{src}: simulation: {_count(est.samples_per_run)} samples per run need about "
            f"{format_bytes(est.run_memory_bytes)} of memory for samples, {format_bytes(available)} available"
        )
    if what == "montecarlo" and est.peak_memory_bytes > available:
        per_run = est.samples_per_run * SAMPLE_BYTES * ARROW_COPY_FACTOR
        parts = {
            "rows": est.n_runs * RUN_ROW_MEMORY_BYTES,
            "samples": est.jobs * est.worker_sample_bytes,
            "tables": (est.jobs + 1) * est.tables_held_bytes,
            "workers": est.jobs * WORKER_BASE_BYTES,
        }
        biggest = max(parts, key=parts.__getitem__)
        samples_text = (
            f"samples ({_count(est.samples_per_run)} per run, {est.batch_runs:,} runs per task, {est.jobs} job(s))"
        )
        field, what_for = {
            "rows": (runs_field, f"the rows of {_count(est.n_runs)} runs"),
            "samples": ("simulation" if est.jobs * per_run > available else "montecarlo.batch_size", samples_text),
            "tables": (
                "breakpoints",
                f"{len(table_grid_points(cfg))} gain table(s) of up to {_count(est.grid_points)} points per process",
            ),
            "workers": ("--jobs", f"{est.jobs} worker processes"),
        }[biggest]
        raise ResourceError(
            f"{src}: {field}: needs about {format_bytes(est.peak_memory_bytes)} of memory for {what_for}, "
            f"{format_bytes(available)} available"
        )
    return est


def table_cores() -> int:
    """Cores the gain tables of a command build on at once (:func:`~sdre_cli.study.tables.table_threads`):
    every usable one, but one under an address-space limit (``ulimit -v``), against which each more
    thread's stack and malloc arena count (as for a study's threads: :mod:`sdre_cli.study.thread_pool`)."""
    return 1 if address_space_limit() is not None else usable_cores()


def address_space_limit() -> int | None:
    """The soft ``RLIMIT_AS`` of this process (``ulimit -v``), bytes, or None when unlimited or unknown.

    Worker processes inherit it, so it bounds each of them too.
    """
    try:
        import resource
    except ImportError:  # pragma: no cover - not POSIX
        return None
    soft, _ = resource.getrlimit(resource.RLIMIT_AS)
    return None if soft == resource.RLIM_INFINITY or soft < 0 else int(soft)


def check_address_space_floor() -> None:
    """Refuse at once an ``RLIMIT_AS`` below what any sdre process needs before its data
    (:data:`MAIN_VM_BYTES`): under such a limit numba's first compile or cache load, which
    reading a config already asks for, can spin for ever instead of failing (seen at 500 MB).

    Raises
    ------
    ResourceError
        ``ulimit -v: sdre needs about 800 MiB of virtual memory ..., more than ... of <limit>``.
    """
    limit = address_space_limit()
    if limit is not None and limit < MAIN_VM_BYTES:
        raise ResourceError(
            f"ulimit -v: sdre needs about {format_bytes(MAIN_VM_BYTES)} of virtual memory before any data "
            f"(Python, numba/LLVM and pyarrow), more than the address-space limit (RLIMIT_AS) of "
            f"{format_bytes(limit)}"
        )


def _check_address_space(cfg: StudyConfig, est: StudyEstimate, what: str, src: str, runs_field: str) -> None:
    """Refuse when one process's estimated virtual size exceeds ``RLIMIT_AS``: the main process
    (building the tables, then a run for ``simulate``, or the rows and, with ``--backend serial``,
    a task for ``montecarlo``) and, for ``montecarlo``, each worker."""
    limit = address_space_limit()
    if limit is None:
        return
    table = (
        est.table_memory_bytes,
        _largest_grid_field(cfg),
        f"building a gain table of {_count(est.grid_points)} points",
    )
    one_run = est.samples_per_run * SAMPLE_BYTES
    samples_field = "simulation" if one_run * ARROW_COPY_FACTOR > limit // 2 else "montecarlo.batch_size"
    if what == "montecarlo":
        rows = est.n_runs * RUN_ROW_MEMORY_BYTES
        held = rows + est.tables_held_bytes + est.worker_sample_bytes
        main = max(
            table,
            (held, runs_field if rows > est.worker_sample_bytes else samples_field, "the study's rows and a task"),
        )
        processes = [
            ("the sdre process", MAIN_VM_BYTES + EXECUTOR_VM_BYTES, main),
            (
                "each worker process",
                WORKER_VM_BYTES,
                (est.worker_sample_bytes + est.tables_held_bytes, samples_field, "one task's samples"),
            ),
        ]
    else:
        data = table
        if what == "simulate":
            data = max(table, (est.run_memory_bytes + est.tables_held_bytes, "simulation", "one run's samples"))
        processes = [("the sdre process", MAIN_VM_BYTES, data)]
    for who, base, (data_bytes, field, what_for) in processes:
        if base + data_bytes <= limit:
            continue
        if base > limit or base >= data_bytes:
            raise ResourceError(
                f"ulimit -v: {who} needs about {format_bytes(base + data_bytes)} of virtual memory "
                f"({format_bytes(base)} for Python, numba/LLVM and pyarrow), more than the address-space "
                f"limit (RLIMIT_AS) of {format_bytes(limit)}"
            )
        raise ResourceError(
            f"{src}: {field}: {who} needs about {format_bytes(base + data_bytes)} of virtual memory "
            f"({format_bytes(data_bytes)} for {what_for}), more than the address-space limit "
            f"(RLIMIT_AS, ulimit -v) of {format_bytes(limit)}"
        )


def _count(n: int) -> str:
    """A count for a message: ``1,234`` or ``1.23e+15``, short whatever its size."""
    if n < 10**15:
        return f"{n:,}"
    if n.bit_length() < 1000:
        return f"{n:.3g}"
    return short_repr(n)


def capped_jobs(requested: int | None) -> tuple[int, str | None]:
    """Worker processes to use: ``requested`` (default: all usable cores), capped at the usable cores.

    Usable cores are those of this process's CPU affinity (``os.sched_getaffinity``), or
    ``os.cpu_count()`` where affinity is not available.

    Returns
    -------
    jobs : int
        The number of workers.
    warning : str or None
        A one-line warning when ``requested`` was capped, else None.

    Raises
    ------
    ResourceError
        When ``requested`` is not an integer >= 1.
    """
    cores = usable_cores()
    if requested is None:
        return cores, None
    if isinstance(requested, bool) or not isinstance(requested, int) or requested < 1:
        raise ResourceError(f"--jobs: must be >= 1, got {short_repr(requested)}")
    if requested > cores:
        return cores, f"--jobs {requested:,} exceeds the {cores} usable cores; using {cores}"
    return requested, None


def available_memory() -> int | None:
    """``MemAvailable`` of ``/proc/meminfo`` (bytes), or None when it cannot be read."""
    try:
        with open("/proc/meminfo", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    value, unit = line.split()[1:3]
                    return int(value) * (1024 if unit.lower() == "kb" else 1)
    except (OSError, ValueError, IndexError):
        return None
    return None


def _free_disk(out_dir: Path) -> tuple[int | None, Path]:
    """Free bytes of the filesystem that holds ``out_dir`` (its nearest existing ancestor), or None."""
    p = Path(os.path.abspath(out_dir))
    while not p.exists() and p.parent != p:
        p = p.parent
    try:
        return shutil.disk_usage(p).free, p
    except OSError:
        return None, p


def _disk_size(path: Path) -> int | None:
    """Total bytes of the filesystem that holds ``path``, or None."""
    try:
        return shutil.disk_usage(path).total
    except OSError:
        return None


_UNITS = ("B", "KiB", "MiB", "GiB", "TiB", "PiB", "EiB")


def format_bytes(n: int) -> str:
    """``n`` bytes in binary units with three significant digits, e.g. ``22.1 GiB``."""
    n = max(int(n), 0)
    if n.bit_length() >= 1000:
        return f"about 10^{int(n.bit_length() * math.log10(2))} B"
    i = 0
    while i < len(_UNITS) - 1 and n >= 1024 ** (i + 1):
        i += 1
    if i == 0:
        return f"{n} B"
    return f"{n / 1024**i:.3g} {_UNITS[i]}"
