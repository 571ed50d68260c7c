"""What drives a scenario's metrics: rank correlations and first-order variance indices of the
Monte Carlo sample against the runs' dispersion parameters (the ``disp_`` columns, #22 point 2).

For each scenario (case, controller, level), metric of :data:`METRICS` and ``disp_`` parameter the
level draws (a column that is not all NaN in the scenario):

- **The sample.** The ok perturbed runs (``run >= 1``, ``status == "ok"``); above
  :data:`MAX_RUNS` of them, the first :data:`MAX_RUNS` by run number (the runs are independent
  draws, so this is a plain random sample of the scenario and it is deterministic). Then, per
  metric, the runs whose metric is not finite are dropped (NaN, or inf for a run that never
  settles): both figures below are computed on the same pairs.
- **Spearman's rank correlation** ``rho`` (that of :func:`scipy.stats.spearmanr`, bit for bit: the
  Pearson correlation of the average ranks, :func:`spearman`), in [-1, 1]: the sign says whether the
  metric grows with the parameter.
- **A first-order variance index** ``S1 = Var(E[Y | X]) / Var(Y)``, the share of the metric's
  variance that the parameter alone explains (given-data estimate, no extra runs). The estimator
  (:func:`first_order`) is the correlation ratio over ``B = floor(sqrt(n))`` equal-count bins of the
  parameter, bias-corrected as Kelley's epsilon squared,
  ``(SS_between - (B - 1) SS_within / (n - B)) / SS_total``: with no dependence at all,
  ``SS_between`` has expectation ``(B - 1) sigma^2`` and ``SS_within / (n - B)`` estimates
  ``sigma^2``, so the estimate is then about 0 rather than the plain ratio's ``(B - 1)/(n - 1)``
  (0.07 at n = 200). It may come out slightly negative. The bins lose the variance of
  ``E[Y | X]`` within a bin, a relative ``1 / B^2`` for a linear dependence.
- **Its 95 % interval**: the 2.5 and 97.5 percentiles of :data:`RESAMPLES` bootstrap resamples
  of the pairs, drawn from ``numpy.random.SeedSequence(seed, spawn_key=(k,))`` with the study's
  master seed and ``k`` a CRC-32 of the scenario and metric, so the same study gives the same
  intervals. A resample repeats pairs, which puts some of the noise back into the bin means, so the
  resampled estimates sit a little above the estimate for a parameter without effect (measured
  coverage of the 95 % interval, 100 samples of 200 pairs of ``Y = 2 X1 + X2``: 97 % for ``S1 =
  0.8``, 94 % for 0.2, 81 % for an independent ``X3``'s 0, whose interval starts at its estimate).

Cost (CPU, one core of a shared machine): about 0.08 s per metric and parameter at 20,000 runs (the
bootstrap's 200 resamples: drawing their indices, sorting their 16-bit ranks), so about 2.6 s for a
scenario of 5 varying metrics and 6 parameters (4.6 s when each resample sorted its pairs; the same
numbers). At 200 runs the overheads count: each parameter is sorted and ranked once per scenario
(:func:`sample_rows`), and Spearman is computed from those ranks rather than by
:func:`scipy.stats.spearmanr`, which costs 4 ms a call (its p-value and checks) and a 1 s import: the
sweep's 44 scenarios of 200 runs (1,584 rows) take 2.3 s against 6.4 s (11.7 s with the import).
:func:`scenario_samples` hands each scenario's sample alone to a worker (the report runs the
scenarios of a large study on all cores).

SALib (not a dependency) has given-data estimators too, but its ``delta`` and ``rbd_fast`` need a
design of their own (RBD-FAST a periodic sampling) or estimate another index; the binning estimator
needs nothing but the stored sample.
"""

from __future__ import annotations

import functools
import math
import zlib
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd

from sdre_cli.study.dispersion import DISPERSION_COLUMNS

METRICS = ("settling_time_s", "final_angle_deg", "cost_J", "rms_torque_Nm", "effort_Nms", "max_torque_Nm")
"""The metrics analysed (``runs.parquet`` names)."""

MAX_RUNS = 20_000
"""At most so many ok perturbed runs of a scenario are analysed: the first by run number."""

RESAMPLES = 200
"""Bootstrap resamples of a first-order index's interval."""

CONFIDENCE = 0.95
"""Level of the bootstrap interval."""

COLUMNS = (
    "case",
    "controller",
    "level",
    "metric",
    "parameter",
    "spearman",
    "first_order",
    "first_order_low",
    "first_order_high",
)
"""The columns of :func:`sensitivity_table` (and of the report's ``sensitivity.csv``)."""

_CHUNK = 2_000_000  # resampled pairs held at once (16 MB a float array): memory stays bounded


def bins(n: int) -> int:
    """The number of equal-count bins of a sample of ``n`` pairs: ``floor(sqrt(n))``, at least 2."""
    return max(2, math.isqrt(n))


@functools.lru_cache(maxsize=64)
def _bin_layout(n: int) -> tuple[int, np.ndarray, np.ndarray]:
    """``(B, starts, counts)`` of :func:`bins` equal-count bins of ``n`` sorted pairs: bin ``k`` holds the
    sorted positions ``starts[k] .. starts[k] + counts[k] - 1`` (read only)."""
    b = bins(n)
    starts = (np.arange(b) * n) // b
    counts = np.diff(np.append(starts, n))
    starts.flags.writeable = counts.flags.writeable = False
    return b, starts, counts


def _epsilon_squared_sorted(ys: np.ndarray) -> np.ndarray:
    """Kelley's epsilon squared of each row of ``ys`` (shape ``(m, n)``, each row sorted by its
    parameter: only the order counts) over :func:`bins` equal-count bins; shape ``(m,)``, NaN where a
    row is constant."""
    n = ys.shape[1]
    b, starts, counts = _bin_layout(n)
    mean = ys.mean(axis=1, keepdims=True)
    dev = ys - mean
    total = np.einsum("ij,ij->i", dev, dev)
    bin_means = np.add.reduceat(dev, starts, axis=1) / counts
    between = (bin_means**2 * counts).sum(axis=1)
    within = total - between
    with np.errstate(invalid="ignore", divide="ignore"):
        out = (between - (b - 1) * within / (n - b)) / total
    # A constant y: its deviations from its rounded mean are noise, not variance.
    out[(total <= 0.0) | (ys.max(axis=1) == ys.min(axis=1))] = np.nan
    return out


def first_order(x: np.ndarray, y: np.ndarray) -> float:
    """The first-order index of ``y`` on ``x`` (module docstring): bias-corrected correlation ratio.

    Parameters
    ----------
    x, y : ndarray, shape (n,)
        The parameter and the metric of ``n`` runs, finite; ``n >= 3``.

    Returns
    -------
    float
        The estimate of ``Var(E[y | x]) / Var(y)`` (-); NaN when ``y`` is constant.
    """
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    return _first_order_ordered(np.argsort(x, kind="stable"), y)


def _first_order_ordered(order: np.ndarray, y: np.ndarray) -> float:
    """:func:`first_order` given ``order``, the parameter's stable argsort."""
    return float(_epsilon_squared_sorted(y[order][None, :])[0])


def bootstrap_interval(
    x: np.ndarray, y: np.ndarray, rng: np.random.Generator, resamples: int = RESAMPLES
) -> tuple[float, float]:
    """The :data:`CONFIDENCE` percentile interval of :func:`first_order` over ``resamples``
    bootstrap resamples of the pairs ``(x, y)`` drawn with ``rng``."""
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    return _bootstrap_ordered(np.argsort(x, kind="stable"), y, rng, resamples)


def _bootstrap_ordered(
    order: np.ndarray, y: np.ndarray, rng: np.random.Generator, resamples: int = RESAMPLES
) -> tuple[float, float]:
    """:func:`bootstrap_interval` given ``order``, the parameter's stable argsort."""
    n = order.size
    # A resample's pairs sorted by x (ties of x kept in their order in the sample) are, since a pair's
    # rank in x names it, the pairs in the order of their sorted ranks: sorting the drawn ranks, not
    # the pairs, gives the very array the pairs' stable sort gave, and 16-bit ranks take numpy's
    # radix sort (half the cost of the index sort and gather it replaces).
    rank = np.empty(n, dtype=np.int16 if n < 2**15 else np.int64)
    rank[order] = np.arange(n)
    y_by_rank = y[order]
    per = max(1, _CHUNK // max(n, 1))
    est = []
    for start in range(0, resamples, per):
        idx = rng.integers(0, n, size=(min(per, resamples - start), n))
        ys = y_by_rank[np.sort(rank[idx], axis=1, kind="stable")]
        est.append(_epsilon_squared_sorted(ys))
    values = est[0] if len(est) == 1 else np.concatenate(est)
    nan = np.isnan(values)
    if nan.all():
        return math.nan, math.nan
    tail = 100.0 * (1.0 - CONFIDENCE) / 2.0
    # Without NaN, nanpercentile is percentile (the same numbers) at a third of its overhead.
    lo, hi = (np.nanpercentile if nan.any() else np.percentile)(values, [tail, 100.0 - tail])
    return float(lo), float(hi)


def average_ranks(x: np.ndarray, order: np.ndarray | None = None) -> np.ndarray:
    """The 1-based ranks of ``x`` (finite, shape ``(n,)``), ties given the mean of their positions: the
    ranks of ``scipy.stats.rankdata(x, method="average")``, exactly (each is a half-integer).
    ``order``: the stable argsort of ``x``, when known."""
    x = np.asarray(x, dtype=float)
    n = x.size
    order = np.argsort(x, kind="stable") if order is None else order
    ranks = np.empty(n)
    if n == 0:
        return ranks
    xs = x[order]
    first = np.flatnonzero(np.concatenate(([True], xs[1:] != xs[:-1])))  # each run of equal values
    end = np.append(first[1:], n)
    ranks[order] = np.repeat((first + 1 + end) / 2.0, end - first)  # positions first+1 .. end, 1-based
    return ranks


def rank_correlation(rx: np.ndarray, ry: np.ndarray) -> float:
    """The Pearson correlation of two rank vectors: Spearman's rho of the pairs they rank.

    The very arithmetic of :func:`scipy.stats.spearmanr` on those ranks (``numpy.corrcoef`` of the two
    rows), so the two agree bit for bit; NaN when either is constant.
    """
    if rx.size < 2 or rx.min() == rx.max() or ry.min() == ry.max():
        return math.nan
    return float(np.corrcoef(np.vstack((rx, ry)))[1, 0])


def spearman(x: np.ndarray, y: np.ndarray) -> float:
    """Spearman's rank correlation of the pairs (that of :func:`scipy.stats.spearmanr`): the Pearson
    correlation of their :func:`average_ranks`; NaN when either is constant.

    scipy's own function costs about 4 ms a call (its p-value, its checks), 20 times the correlation
    of 200 pairs, and importing ``scipy.stats`` about 1 s: the report computes thousands.
    """
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    if x.size < 2 or np.ptp(x) == 0.0 or np.ptp(y) == 0.0:
        return math.nan
    return rank_correlation(average_ranks(x), average_ranks(y))


def stream_key(case: str, controller: str, level: str, metric: str) -> int:
    """The bootstrap stream's spawn key of one scenario and metric (CRC-32 of their names)."""
    return zlib.crc32("\x1f".join((case, controller, level, metric)).encode())


@dataclass(frozen=True)
class Sample:
    """One scenario's sample, as the analysis reads it: its ok perturbed runs (the first :data:`MAX_RUNS`
    by run number; :func:`scenario_samples`), its metric columns and the ``disp_`` columns its level
    draws (each a float array of the sample's runs, by run number)."""

    case: str
    controller: str
    level: str
    metrics: dict[str, np.ndarray]
    parameters: dict[str, np.ndarray]

    @property
    def runs(self) -> int:
        """The runs of the sample."""
        return next(iter(self.metrics.values()), np.zeros(0)).size

    @property
    def has_rows(self) -> bool:
        """Whether :func:`sample_rows` gives rows: the level draws a parameter and a metric is there."""
        return bool(self.metrics) and bool(self.parameters)


def _sample_of(key: tuple[str, str, str], block: np.ndarray, metrics: list[str], params: list[str]) -> Sample:
    """The :class:`Sample` of the rows ``block`` (runs x ``metrics + params``, floats)."""
    cols = np.ascontiguousarray(block.T)
    k = len(metrics)
    drawn = ~np.isnan(cols[k:]).all(axis=1)
    return Sample(
        *key,
        metrics=dict(zip(metrics, cols[:k])),
        parameters={p: cols[k + j] for j, p in enumerate(params) if drawn[j]},
    )


def _columns(runs: pd.DataFrame, metrics: Sequence[str]) -> tuple[list[str], list[str]]:
    return [m for m in metrics if m in runs.columns], [c for c in DISPERSION_COLUMNS if c in runs.columns]


def sample_rows(s: Sample, seed: int) -> list[dict]:
    """The rows (:data:`COLUMNS`) of one scenario's :class:`Sample`.

    Each parameter is sorted (and ranked) once per set of runs its pairs use, not once per metric:
    one set, all of the sample, unless a metric or a parameter is not finite in some runs.
    """
    rows = []
    by_x: dict[tuple[str, bytes], tuple[np.ndarray, np.ndarray]] = {}  # the order and ranks of x
    for metric, y_all in s.metrics.items():
        keep = np.isfinite(y_all)
        y = y_all[keep]
        rng = np.random.default_rng(
            np.random.SeedSequence(seed, spawn_key=(stream_key(s.case, s.controller, s.level, metric),))
        )
        by_y: dict[bytes, np.ndarray] = {}  # the ranks of y on the runs of a parameter's pairs
        for p, x_all in s.parameters.items():
            x_keep = x_all[keep]
            ok = np.isfinite(x_keep)
            whole = bool(ok.all())
            x, yy = (x_keep, y) if whole else (x_keep[ok], y[ok])
            if x.size >= 3:
                used = b"" if whole and keep.all() else np.flatnonzero(keep)[ok].tobytes()
                if (p, used) not in by_x:
                    order = np.argsort(x, kind="stable")
                    by_x[(p, used)] = order, average_ranks(x, order)
                order, rx = by_x[(p, used)]
                if used not in by_y:
                    by_y[used] = average_ranks(yy)
                rho, s1 = rank_correlation(rx, by_y[used]), _first_order_ordered(order, yy)
                lo, hi = _bootstrap_ordered(order, yy, rng) if math.isfinite(s1) else (math.nan, math.nan)
            else:
                rho = s1 = lo = hi = math.nan
            rows.append(
                {
                    "case": s.case,
                    "controller": s.controller,
                    "level": s.level,
                    "metric": metric,
                    "parameter": p,
                    "spearman": rho,
                    "first_order": s1,
                    "first_order_low": lo,
                    "first_order_high": hi,
                }
            )
    return rows


SCENARIO = ["case", "controller", "level"]


def scenario_samples(runs: pd.DataFrame, metrics: Sequence[str] = METRICS) -> list[Sample]:
    """Per scenario of ``runs``, in order of appearance, its :class:`Sample` (the ok runs >= 1, the first
    :data:`MAX_RUNS` by run number):
    taken by position from one array of the columns the analysis reads, so that no scenario's whole
    rows are copied and a worker is sent only the sample's arrays."""
    ms, ps = _columns(runs, metrics)
    run = runs["run"].to_numpy()
    usable = (run >= 1) & (runs["status"] == "ok").to_numpy()
    group = runs.groupby(SCENARIO, sort=False, observed=True).ngroup().to_numpy()  # in order of appearance
    keys = runs[SCENARIO].drop_duplicates().itertuples(index=False, name=None)
    by_group = np.split(np.argsort(group, kind="stable"), np.cumsum(np.bincount(group))[:-1])
    picked = []
    for pos in by_group:
        pos = pos[usable[pos]]
        picked.append(pos[np.argsort(run[pos], kind="stable")][:MAX_RUNS])  # by run number, the first
    # Only the sampled rows, a column at a time: the whole study's block would be 120 MB at 10^6 runs.
    everywhere = np.concatenate(picked) if picked else np.zeros(0, dtype=np.int64)
    block = np.empty((everywhere.size, len(ms) + len(ps)))
    for j, c in enumerate(ms + ps):
        block[:, j] = runs[c].to_numpy(dtype=float)[everywhere]
    ends = np.cumsum([p.size for p in picked])
    return [
        _sample_of(tuple(map(str, key)), block[end - pos.size : end], ms, ps)
        for key, pos, end in zip(keys, picked, ends)
    ]


def sensitivity_table(runs: pd.DataFrame, seed: int, metrics: Sequence[str] = METRICS) -> pd.DataFrame:
    """Every scenario's sensitivity rows (:data:`COLUMNS`), scenarios in the order of ``runs``.

    Parameters
    ----------
    runs : DataFrame
        ``runs.parquet`` rows: ``case, controller, level, run, status``, the metrics and the ``disp_``
        columns (a missing or all-NaN ``disp_`` column is a parameter the scenario does not draw).
    seed : int
        The study's master seed (the bootstrap streams).
    metrics : sequence of str
        The metric columns analysed.
    """
    rows: list[dict] = []
    for s in scenario_samples(runs, metrics):
        rows += sample_rows(s, seed)
    return pd.DataFrame(rows, columns=list(COLUMNS))
