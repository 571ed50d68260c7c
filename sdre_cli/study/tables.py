"""Gain tables of a study's cases."""

from __future__ import annotations

import contextlib
import math
import warnings
from collections.abc import Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor

from sdre_cli.core.gain_table import BUILD_CHUNK_POINTS, GainTable, build_gain_table
from sdre_cli.errors import RiccatiError
from sdre_cli.study.config import Case, ControllerSpec, StudyConfig


@contextlib.contextmanager
def _numerics_quiet() -> Iterator[None]:
    # Ill-conditioned points warn from inside numpy or scipy; the validation of every point
    # decides the outcome, and a warning line would only stand before the one-line error.
    # scipy's LinAlgWarning is a RuntimeWarning (and scipy.linalg is imported only by the
    # fallback solver of a point the batched one missed). The filters are the process's: set
    # once around every thread's build (catch_warnings is not safe to nest across threads).
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        yield


def _build(cfg: StudyConfig, case: Case, spec: ControllerSpec | None) -> GainTable:
    try:
        return build_gain_table(cfg.inertia, case.q1, case.q2, case.r, cfg.grid(spec))
    except RiccatiError as exc:
        label = case.name if spec is None or spec.breakpoints is None else f"{case.name}/{spec.name}"
        raise RiccatiError(f"case {label}: {exc}") from None


def build_case_table(cfg: StudyConfig, case: Case, spec: ControllerSpec | None = None) -> GainTable:
    """Solve and validate the SDRE for ``case`` at every breakpoint of ``spec``'s grid (default: the study's).

    Raises
    ------
    RiccatiError
        Naming the case and the first breakpoint that fails validation.
    """
    with _numerics_quiet():
        return _build(cfg, case, spec)


def table_threads(points: int, tables: int, cores: int) -> int:
    """Threads of this process that build ``tables`` gain tables of at most ``points`` breakpoints at once.

    The batched solve is numpy's LAPACK, which releases the GIL (four tables of the paper's 3^6 grid:
    0.21 s of it, against 0.02 s of Python), so tables build side by side, at most one per core. So many
    only that the points being solved at once stay within one chunk of
    :data:`~sdre_cli.core.gain_table.BUILD_CHUNK_POINTS`: the peak memory of the builds is then that of
    as many tables as :func:`~sdre_cli.study.resources.estimate_study` counts; a larger grid builds
    alone, chunk by chunk."""
    return max(1, min(cores, tables, BUILD_CHUNK_POINTS // max(points, 1)))


def build_case_tables(
    cfg: StudyConfig, pairs: Sequence[tuple[Case, ControllerSpec]], cores: int
) -> Iterator[GainTable]:
    """:func:`build_case_table` of every ``(case, spec)`` of ``pairs``, yielded in their order, built
    :func:`table_threads` at a time on threads of this process (the same bits as one by one: each
    table is its own computation). On threads, every table is built before the first is yielded.

    Raises
    ------
    RiccatiError
        As :func:`build_case_table`, for the first table in order that fails (those before it are
        yielded first, as one by one; none after it is).
    """
    points = max((math.prod(len(b) for b in cfg.grid(spec)) for _, spec in pairs), default=0)
    threads = table_threads(points, len(pairs), cores)
    if threads == 1:
        for case, spec in pairs:
            yield build_case_table(cfg, case, spec)
        return
    with _numerics_quiet(), ThreadPoolExecutor(max_workers=threads, thread_name_prefix="sdre-table") as pool:
        futures = [pool.submit(_build, cfg, case, spec) for case, spec in pairs]
    for f in futures:  # all done: leaving the pool waited for them
        yield f.result()
