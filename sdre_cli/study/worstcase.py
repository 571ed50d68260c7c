"""The worst spacecraft inside a level's uncertainty set (``sdre worstcase``).

A Monte Carlo study samples a level's set; this module searches it for the point that maximises
one metric (:data:`METRICS`) of one scenario (case, controller, level).

**The set** is exactly the one :mod:`sdre_cli.study.dispersion` samples from, in its ``disp_``
parameters (:func:`~sdre_cli.study.dispersion.parameter_names`), with ``p = percent / 100``:

- ``principal``: the three moment factors in ``[-p, p]`` and the axis rotation vector in the
  ball ``|disp_rot| <= axis_angle_deg``;
- ``elementwise``: the six entry factors in ``[-p, p]``;
- with ``initial_angle_deg = b``: the initial rotation vector in the ball ``|disp_ic_rot| <= b``;
  with ``initial_rate_deg_s = r``: the three rate offsets in ``[-r, r]`` (rad/s).

The optimiser works on a box. A ball of radius ``a`` is the image of the cube ``u in [-1, 1]^3``
under the radial stretch ``u -> a max_i |u_i| u / |u|`` (0 at 0), continuous and onto the
ball, so every point the search tries lies in the set. A parameter of zero width (a 0 % level) is
held at 0 and not searched.

**Only physical inertias count** (:func:`~sdre_cli.core.inertia.is_physical`): a point whose
inertia is not physical is not run; it scores :data:`PENALTY`, worse than any run, and still
takes one point of the budget (so ``runs_used`` may fall short of ``--budget``, never exceed it).

**The value** of a run for a metric (:func:`metric_values`): the metric itself, with a failed run
(status not ``ok``) and a NaN (a run that never settles has no ``settling_time_s``) counting as
``+inf``; ``requirement_margin`` is the largest violation of the requirements (the checks of
:func:`~sdre_cli.study.summary.requirement_flags`), each normalised by its limit,
``max((v - limit) / limit)``: above 0 the run fails, and a run that never settles or fails is
``+inf``. The optimiser sees the value capped at :data:`CAP` (it needs finite numbers); the
result reports it uncapped.

**The search** (:func:`search`): ``scipy.optimize.differential_evolution`` with
``vectorized=True`` (so ``updating='deferred'``): each generation is one batch through the
executor, in chunks whose results do not depend on the chunking, so the result is the same for
every ``--jobs`` and backend. Its generator is seeded from the master seed and the scenario and
metric names (:func:`search_rng`), so a result does not depend on which other searches run or in
what order. The population (``S``, at most ``15 N`` for ``N`` searched parameters, at least 5)
starts on a Latin hypercube; the search takes ``G`` generations with ``S (G + 1)`` at most
:data:`DE_SHARE` of the budget, and the rest goes to a local polish from the best point: a
bounded compass search that evaluates the ``2 N`` neighbours ``x +- h e_i`` (clipped to the box)
as one batch, moves to the best one when it improves, else halves ``h`` (from 1/8 of each range
down to :data:`POLISH_MIN_STEP`). ``budget`` counts the points evaluated, DE and polish together,
and is never exceeded: the last batch is cut to what is left.
"""

from __future__ import annotations

import functools
import math
import zlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Union

import numpy as np

from sdre_cli.core.inertia import is_physical
from sdre_cli.errors import ConfigError
from sdre_cli.study.config import Level, Requirements, short_repr
from sdre_cli.study.dispersion import (
    AXIS_ROTATION,
    INITIAL_RATE,
    INITIAL_ROTATION,
    inertia_from_parameters,
    parameter_names,
)
from sdre_cli.study.executors import Executor, ordered_session
from sdre_cli.study.montecarlo import StudyContext, run_point

if TYPE_CHECKING:  # pandas and scipy.optimize (0.6 s of CPU) load when a search runs, not when the
    # CLI checks its arguments: by then the workers are starting
    import pandas as pd

METRICS = {
    "settling_time_s": "s",
    "final_angle_deg": "deg",
    "cost_J": "1",
    "rms_torque_Nm": "N m",
    "requirement_margin": "1",
}
"""The metrics a search maximises and their units."""

CAP = 1e12
"""The value the optimiser sees in place of ``+inf`` (a run that fails or never settles)."""

PENALTY = 2 * CAP
"""The objective (minimised: minus the value) of a point whose inertia is not physical."""

DE_SHARE = 0.75
"""The share of the budget the differential evolution may take; the polish has the rest."""

MIN_BUDGET = 10
"""The smallest ``--budget`` of a search with parameters to search."""

POLISH_MIN_STEP = 1e-6
"""The compass search stops when its step is below this fraction of each parameter's range."""

_SEARCH_KEY = zlib.crc32(b"worstcase")  # keeps the search streams apart from the runs' (seed, level, run)


def check_metric(metric: str) -> str:
    """``metric``, or a one-line :class:`ConfigError` listing the valid ones."""
    if metric not in METRICS:
        raise ConfigError(f"--metric: {short_repr(metric)} is not one of {', '.join(METRICS)}")
    return metric


Columns = Union["pd.DataFrame", Mapping[str, Sequence]]
"""Runs as columns: a frame of ``runs.parquet`` rows, or a mapping of column name to values (a
search's, which needs no pandas while its runs compute)."""


def requirement_margin(runs: Columns, req: Requirements) -> np.ndarray:
    """The largest requirement violation of each run, normalised by its limit (1; ``+inf`` for a
    run that failed or never settles; above 0: the run misses a requirement)."""
    checks = [(runs["max_torque_Nm"], req.torque_limit_Nm), (runs["settling_time_s"], req.settling_time_max_s)]
    if req.final_angle_max_deg is not None:
        checks.append((runs["final_angle_deg"], req.final_angle_max_deg))
    margins = np.column_stack([(np.asarray(v, dtype=float) - limit) / limit for v, limit in checks])
    worst = np.max(np.nan_to_num(margins, nan=np.inf), axis=1)
    return np.where(np.asarray(runs["status"]) == "ok", worst, np.inf)


def metric_values(runs: Columns, metric: str, req: Requirements) -> np.ndarray:
    """The value of each run of ``runs`` (rows of ``runs.parquet``) for ``metric`` (module
    docstring): failed runs and NaN count as ``+inf``."""
    if metric == "requirement_margin":
        return requirement_margin(runs, req)
    values = np.nan_to_num(np.asarray(runs[metric], dtype=float), nan=np.inf)
    return np.where(np.asarray(runs["status"]) == "ok", values, np.inf)


def monte_carlo_max(
    runs: pd.DataFrame, case: str, controller: str, level: str, metric: str, req: Requirements
) -> tuple[float, int]:
    """The largest value for ``metric`` (:func:`metric_values`) over a study's runs of one scenario,
    run 0 included, and their count; ``(nan, 0)`` when the study has none of that scenario."""
    g = runs[(runs["case"] == case) & (runs["controller"] == controller) & (runs["level"] == level)]
    return (float(metric_values(g, metric, req).max()) if len(g) else math.nan), len(g)


def search_rng(seed: int, case: str, controller: str, level: str, metric: str) -> np.random.Generator:
    """The generator of one search, keyed by (master seed, case, controller, level, metric)."""
    key = [_SEARCH_KEY] + [zlib.crc32(name.encode("utf-8")) for name in (case, controller, level, metric)]
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=tuple(key)))


@dataclass(frozen=True)
class SearchSpace:
    """A level's uncertainty set as a box for the optimiser (module docstring).

    Attributes
    ----------
    level : Level
    names : tuple of str
        The ``disp_`` parameters the level draws.
    lower, upper : ndarray
        The box of the searched coordinates (only parameters of non-zero width).
    """

    level: Level
    names: tuple[str, ...]
    lower: np.ndarray
    upper: np.ndarray
    searched: tuple[int, ...]
    balls: tuple[tuple[tuple[int, int, int], float], ...] = field(default=())

    @classmethod
    def of(cls, level: Level) -> SearchSpace:
        """The box of ``level``'s set: a factor in ``[-p, p]``, a rate in ``[-r, r]`` (rad/s), each
        coordinate of a ball's cube in ``[-1, 1]``."""
        names = parameter_names(level)
        p = level.percent / 100.0
        radius = {
            AXIS_ROTATION: math.radians(level.axis_angle_deg or 0.0),
            INITIAL_ROTATION: math.radians(level.initial_angle_deg or 0.0),
        }
        half = {}
        balls = []
        for group, r in radius.items():
            if group[0] in names:
                half.update(dict.fromkeys(group, 1.0 if r > 0 else 0.0))
                if r > 0:
                    balls.append((tuple(names.index(c) for c in group), r))
        rate = math.radians(level.initial_rate_deg_s or 0.0)
        for name in names:
            if name not in half:
                half[name] = rate if name in INITIAL_RATE else p
        widths = np.array([half[n] for n in names])
        searched = tuple(i for i, w in enumerate(widths) if w > 0)
        return cls(level, names, -widths[list(searched)], widths[list(searched)], searched, tuple(balls))

    @property
    def dim(self) -> int:
        """Searched coordinates."""
        return len(self.searched)

    def parameters(self, x: Sequence[float]) -> dict[str, float]:
        """The ``disp_`` parameters (every one the level draws) of the box point ``x``."""
        full = np.zeros(len(self.names))
        full[list(self.searched)] = np.asarray(x, dtype=float)
        for idx, r in self.balls:
            u = full[list(idx)]
            norm = math.sqrt(float(u @ u))
            full[list(idx)] = r * float(np.max(np.abs(u))) * u / norm if norm > 0 else 0.0
        return dict(zip(self.names, full.tolist()))


@dataclass(frozen=True)
class PointBatch:
    """Points of one scenario's set to run: small, so it travels cheaply (one task)."""

    case: str
    controller: str
    level: str
    points: tuple[tuple[float, ...], ...]
    names: tuple[str, ...]


def run_points(batch: PointBatch, context: StudyContext) -> list[dict]:
    """In a worker: the metrics-only row of every point of ``batch`` (:func:`run_point`)."""
    return [
        run_point(context, batch.case, batch.controller, batch.level, dict(zip(batch.names, p)))[0]
        for p in batch.points
    ]


@dataclass
class WorstCase:
    """The result of one search.

    Attributes
    ----------
    metric : str
    value : float
        The worst value found (``+inf`` when a run fails or never settles).
    row : dict
        That run's row: metrics, status, inertia, every ``disp_`` column, ``meets_requirements``.
    runs_used : int
        Closed-loop runs the search made (at most the budget).
    points : int
        Points it evaluated (runs and non-physical points).
    """

    metric: str
    value: float
    row: dict
    runs_used: int
    points: int


class _Budget(Exception):
    """The budget is spent (ends the polish)."""


def search(
    context: StudyContext,
    case: str,
    controller: str,
    level: str,
    metric: str,
    requirements: Requirements,
    budget: int,
    executor: Executor,
    progress: Callable[[int], None] | None = None,
) -> WorstCase:
    """Search ``level``'s set for the spacecraft that maximises ``metric`` (module docstring).

    Parameters
    ----------
    context : StudyContext
        Holds the (case, controller)'s controller, the level and the master seed.
    budget : int
        Points to evaluate at most (closed-loop runs plus non-physical points), >= :data:`MIN_BUDGET`.
    executor : Executor
        Runs each batch of points; the result does not depend on it.
    progress : callable, optional
        ``progress(n)`` after each batch of ``n`` points.
    """
    check_metric(metric)
    lv = context.levels[level]
    space = SearchSpace.of(lv)
    nominal = context.nominal_inertia
    seen: list[tuple[float, dict]] = []  # (value, row) of every run, in evaluation order
    spent = {"points": 0, "runs": 0}
    chunks = max(1, executor.jobs)

    def evaluate(xs: np.ndarray) -> np.ndarray:
        """Objective (minus the capped value) of the points ``xs`` (rows), as one batch."""
        xs = xs[: budget - spent["points"]]
        params = [space.parameters(x) for x in xs]
        physical = [is_physical(inertia_from_parameters(nominal, lv, p)) for p in params]
        todo = [tuple(p[n] for n in space.names) for p, ok in zip(params, physical) if ok]
        rows: list[dict] = []
        if todo:
            size = -(-len(todo) // chunks)
            batches = [
                PointBatch(case, controller, level, tuple(todo[i : i + size]), space.names)
                for i in range(0, len(todo), size)
            ]
            rows = [r for batch_rows in run_batches(batches) for r in batch_rows]
        spent["points"] += len(xs)
        spent["runs"] += len(rows)
        values = np.array([])
        if rows:
            read = ("status", "max_torque_Nm", "settling_time_s", "final_angle_deg", metric)
            columns = {c: [r[c] for r in rows] for c in dict.fromkeys(read) if c in rows[0]}
            values = metric_values(columns, metric, requirements)
        out = np.full(len(xs), PENALTY)
        it = iter(zip(values, rows))
        for k, ok in enumerate(physical):
            if ok:
                value, row = next(it)
                seen.append((float(value), row))
                out[k] = -min(float(value), CAP)
        if progress is not None:
            progress(len(xs))
        return out

    if space.dim and budget < MIN_BUDGET:
        raise ConfigError(f"--budget: must be at least {MIN_BUDGET}, got {budget}")
    # The context goes to the workers once for the whole search; each batch carries only its points.
    with ordered_session(executor, functools.partial(run_points, context=context)) as run_batches:
        if space.dim == 0:  # a 0 % level: its set is the nominal spacecraft
            evaluate(np.zeros((1, 0)))
        else:
            _differential_evolution(space, evaluate, budget, search_rng(context.seed, case, controller, level, metric))
            _polish(space, evaluate, seen, budget, spent)
    if not seen:
        raise ConfigError(f"montecarlo.levels: level {level!r}: no point of its set tried has a physical inertia")
    import pandas as pd  # once the runs are done: its import would take the GIL from runs on threads

    from sdre_cli.study.summary import requirement_flags

    value, row = max(seen, key=lambda vr: vr[0])  # the first of equal values: evaluation order decides
    row = dict(row)
    row["requirement_margin"] = float(requirement_margin(pd.DataFrame([row]), requirements)[0])
    row["meets_requirements"] = bool(requirement_flags(pd.DataFrame([row]), requirements)["meets_requirements"][0])
    return WorstCase(metric, value, row, spent["runs"], spent["points"])


def latin_hypercube(rng: np.random.Generator, n: int, d: int) -> np.ndarray:
    """``n`` points of a scrambled Latin hypercube in ``[0, 1)^d`` drawn from ``rng``: the
    algorithm of ``scipy.stats.qmc.LatinHypercube(d, rng=rng).random(n)`` (strength 1, no
    optimisation), the same values and the same use of ``rng`` (one child spawned from its seed
    sequence; ``tests/test_worstcase.py`` checks both against scipy's), without importing
    ``scipy.stats`` (0.5 s of CPU) for it."""
    own = rng.spawn(1)[0]  # as scipy does: a child of rng's seed sequence draws the points
    samples = own.uniform(size=(n, d))
    perms = np.tile(np.arange(1, n + 1), (d, 1))
    for i in range(d):
        own.shuffle(perms[i, :])
    return (perms.T - samples) / n


def _differential_evolution(
    space: SearchSpace, evaluate: Callable[[np.ndarray], np.ndarray], budget: int, rng: np.random.Generator
) -> None:
    from scipy.optimize import differential_evolution

    n = space.dim
    size = int(max(5, min(15 * n, budget * DE_SHARE // 4)))
    generations = int(budget * DE_SHARE // size) - 1
    if generations < 1:
        size, generations = 5, max(0, int(budget * DE_SHARE // 5) - 1)
    unit = latin_hypercube(rng, size, n)
    init = space.lower + unit * (space.upper - space.lower)
    if generations == 0:
        evaluate(init)
        return
    differential_evolution(
        lambda x: evaluate(np.asarray(x, dtype=float).T),  # scipy passes the points as columns
        list(zip(space.lower, space.upper)),
        maxiter=generations,
        init=init,
        tol=0.0,
        atol=0.0,
        polish=False,
        vectorized=True,
        updating="deferred",
        rng=rng,
    )


def _polish(
    space: SearchSpace,
    evaluate: Callable[[np.ndarray], np.ndarray],
    seen: list[tuple[float, dict]],
    budget: int,
    spent: dict[str, int],
) -> None:
    """Compass search from the best point found so far (module docstring)."""
    if not seen:
        return
    best_value, best_row = max(seen, key=lambda vr: vr[0])
    x = _box_point(space, best_row)
    width = space.upper - space.lower
    step = width / 8.0
    while spent["points"] < budget and np.all(step >= POLISH_MIN_STEP * width):
        trial = []
        for i in range(space.dim):
            for sign in (1.0, -1.0):
                y = x.copy()
                y[i] = np.clip(x[i] + sign * step[i], space.lower[i], space.upper[i])
                if y[i] != x[i]:
                    trial.append(y)
        if not trial:
            break
        before = len(seen)
        evaluate(np.array(trial))
        new = seen[before:]
        k = max(range(len(new)), key=lambda j: new[j][0], default=None)
        if k is not None and new[k][0] > best_value:
            best_value = new[k][0]
            x = _box_point(space, new[k][1])
        else:
            step = step / 2.0


def _box_point(space: SearchSpace, row: dict) -> np.ndarray:
    """The box coordinates of a run's parameters (inverse of :meth:`SearchSpace.parameters`)."""
    full = np.array([row[n] for n in space.names], dtype=float)
    for idx, r in space.balls:
        v = full[list(idx)]
        norm = math.sqrt(float(v @ v))
        peak = float(np.max(np.abs(v)))
        full[list(idx)] = v * norm / (r * peak) if peak > 0 else 0.0
    return full[list(space.searched)]
