"""What the commands that run the closed loop share before their runs: the resource checks, the
workers' options, the backend chosen, the workers started and the kernel loaded (or compiled with a
live status). Part of the command line (:mod:`sdre_cli.cli`), which prints through :func:`say`."""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Optional

import typer

from sdre_cli.console import compile_kernel, one_job_s, say


def check_resources_for(cfg, out_dir: Optional[Path], jobs: int, what: str, runs: Optional[int] = None):
    """Refuse, before anything is written, work that the memory or the disk cannot hold; else its estimate."""
    from sdre_cli.study.resources import check_resources

    return check_resources(cfg, out_dir, jobs=jobs, runs=runs, what=what)


def say_cache_warning() -> None:
    from sdre_cli.core import cache_warning

    if cache_warning() is not None:  # a command says it once: it calls this once, after validation
        say(f"warning: {cache_warning()}")


def load_kernel(cfg) -> None:
    """The cache warning, then the kernel variants ``cfg``'s runs need loaded, or compiled with a live
    status on a cold cache (one process compiles: the workers wait for it and load what it wrote)."""
    from sdre_cli.study.kernel import kernel_variants

    say_cache_warning()
    compile_kernel(say, kernel_variants(cfg))


# The options of the commands that fan runs out to workers (montecarlo, worstcase), made by one
# factory each so that they read alike in every command's help.
def jobs_option():
    return typer.Option(
        None,
        "--jobs",
        metavar="N",
        show_default="all usable cores",
        help="Workers: processes (threads with --backend threads; with --backend dask, the local cluster's).",
    )


def backend_option(work: str):
    return typer.Option(
        None,
        "--backend",
        metavar="serial|threads|loky|dask",
        show_default=f"loky, or threads for a {work} of a few seconds",
        help="Where the runs go: this process, its threads, local processes, Dask.",
    )


def scheduler_option():
    return typer.Option(
        None,
        "--scheduler",
        metavar="ADDR",
        show_default="a local cluster",
        help="Dask scheduler address, e.g. tcp://host:8786.",
    )


def workers_wanted(jobs: Optional[int], backend: Optional[str], scheduler: Optional[str]):
    """``(backend asked for or None, jobs, a warning or None)``: ``--backend`` checked (loky when not
    given), ``--jobs`` capped to the usable cores (1 with a scheduler: its workers do the work)."""
    from sdre_cli.study.executors import check_backend
    from sdre_cli.study.resources import capped_jobs

    check_backend(backend or "loky")
    n_jobs, warning = capped_jobs(jobs) if scheduler is None else (1, None)
    return backend, n_jobs, warning


def choose_backend(cfg, chosen: Optional[str], scheduler: Optional[str], n_jobs: int, estimate):
    """``(backend, a note or None)`` for the work of ``estimate``
    (:func:`~sdre_cli.study.thread_pool.backend_for`: threads for a few seconds of runs)."""
    from sdre_cli.study.resources import address_space_limit
    from sdre_cli.study.thread_pool import backend_for

    kinds = [s.kind for _, s in cfg.scenario_pairs()]
    return backend_for(chosen, scheduler, n_jobs, cfg, one_job_s(estimate, kinds), address_space_limit())


def start_workers(cfg, n_jobs: int, backend: str, scheduler: Optional[str], **options):
    """The executor of ``cfg``'s runs: its workers boot now and load the kernel variants the runs need."""
    from sdre_cli.study.executors import make_executor
    from sdre_cli.study.kernel import kernel_variants
    from sdre_cli.study.montecarlo import warm_up

    warm = functools.partial(warm_up, kernel_variants(cfg))
    return make_executor(n_jobs, warm, backend=backend, scheduler=scheduler, **options)


def kernel_ready(cfg, scheduler: Optional[str], warning: Optional[str]) -> None:
    """The jobs' warning, then the kernel loaded or compiled here: local workers share this machine's
    cache, so they wait for this compile and then load what it wrote; a cluster's compile their own."""
    if warning:
        say(f"warning: {warning}")
    if scheduler is None:
        load_kernel(cfg)
    else:
        say_cache_warning()
