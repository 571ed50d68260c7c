"""Envelopes of one scenario's trajectories in one streaming pass, for the Monte Carlo figures.

The trajectory dataset is read in record batches (``pyarrow.dataset``), never as one table.
Every sample lands in a per-time-column histogram as it arrives; the first :data:`EXACT_RUNS`
runs are also kept as values, so that up to that many runs the 5-95 % band is numpy's own
percentile of every run and up to :data:`LINE_RUNS` runs each run can be drawn as a line.
Beyond :data:`EXACT_RUNS` the band comes from the histograms (within one bin of the samples next to
the exact value) and the figure shows the histograms as a density image. A histogram's range starts
at the buffered runs' and doubles whenever a sample falls outside it, merging bins in pairs, so that
no sample is clipped. Memory is bounded by the two constants
and the drawn time columns (about 60 MB at most), whatever the number of kept trajectories.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa

from sdre_cli.core.attitude import principal_angle
from sdre_cli.errors import StorageError
from sdre_cli.storage.results import scenario_filter, trajectory_dataset

EXACT_RUNS = 500
"""Runs kept as values (exact band); above it the band and the image come from the histograms."""

LINE_RUNS = 300
"""Most runs drawn as individual thin lines; above it a density image."""

MAX_COLUMNS = 1000
"""Most time columns of the whole run (and, apart, of the zoomed transient) a figure draws."""

BINS = 128
"""Histogram bins per time column (even: a doubling of the range merges them in pairs)."""

CHANNELS = ("sigma_1", "sigma_2", "sigma_3", "angle_deg", "tau_1", "tau_2", "tau_3")
"""What is enveloped: the MRP components, the principal angle ``4 atan|sigma|`` (deg, binned on a log
scale) and the torque components (N m)."""

_LOG = {"angle_deg"}
_TINY = 1e-300  # floor of a log-binned value (an angle of exactly 0)


@dataclass
class Envelope:
    """One scenario's drawn time columns, 5-95 % band per channel, and lines or density.

    Attributes
    ----------
    t : ndarray, shape (m,)
        The drawn sample times (s): every ``k``-th sample of the run plus, for a zoom, the samples
        of the transient at a finer stride.
    n_runs : int
        Runs seen (kept trajectories of the scenario).
    low, high : dict of str to ndarray, shape (m,)
        5th and 95th percentile per channel (NaN where no run has a finite sample).
    exact : bool
        True when the band is numpy's percentile of every run (``n_runs <= EXACT_RUNS``).
    lines : dict of str to ndarray, shape (n_runs, m), or None
        Every run's values when ``n_runs <= LINE_RUNS``, else None.
    run0 : dict of str to ndarray, shape (m,), or None
        The nominal run's values, when its trajectory is among the runs.
    edges, counts : dict
        Per channel, the histogram bin edges (``(m, BINS + 1)``, deg for the angle) and counts
        (``(m, BINS)``), for the density image; empty while ``n_runs <= EXACT_RUNS``.
    """

    t: np.ndarray
    n_runs: int = 0
    low: dict = field(default_factory=dict)
    high: dict = field(default_factory=dict)
    exact: bool = True
    lines: dict | None = None
    run0: dict | None = None
    edges: dict = field(default_factory=dict)
    counts: dict = field(default_factory=dict)

    def has_data(self, channels: tuple[str, ...]) -> bool:
        """Whether any run has a finite sample of any of ``channels``."""
        return self.n_runs > 0 and any(np.isfinite(self.low[c]).any() for c in channels)


def drawn_columns(t: np.ndarray, zoom_s: float | None) -> np.ndarray:
    """Indices of the samples a figure draws: at most :data:`MAX_COLUMNS` over the run, and as many
    again over ``[t0, zoom_s]`` (the transient), in increasing order."""
    n = len(t)
    idx = np.arange(0, n, max(1, int(np.ceil(n / MAX_COLUMNS))))
    if zoom_s is not None:
        nz = int(np.searchsorted(t, zoom_s, side="right"))
        idx = np.union1d(idx, np.arange(0, nz, max(1, int(np.ceil(nz / MAX_COLUMNS)))))
    if idx[-1] != n - 1:  # the last sample (final pointing) is always drawn
        idx = np.append(idx, n - 1)
    return idx


class _Accumulator:
    """The streaming state: value buffer of the first runs, then per-column histograms."""

    def __init__(self, t: np.ndarray, exact_runs: int):
        self.t, self.m, self.exact_runs = t, len(t), exact_runs
        self.slot_of = np.full(0, -1, dtype=np.int64)  # run number -> slot, in order of appearance
        self.n = 0
        self.buf = {c: np.full((exact_runs, self.m), np.nan) for c in CHANNELS}
        self.lo: dict[str, np.ndarray] = {}  # per channel and column, the histogram's range (scaled)
        self.hi: dict[str, np.ndarray] = {}
        self.counts: dict[str, np.ndarray] = {}

    def add(self, run: np.ndarray, col: np.ndarray, values: dict[str, np.ndarray]) -> None:
        """Add rows (``run`` numbers, drawn-column indices, channel values) of any runs, in any order."""
        if run.max() >= len(self.slot_of):
            self.slot_of = np.concatenate([self.slot_of, np.full(run.max() + 1 - len(self.slot_of), -1)])
        new = np.unique(run[self.slot_of[run] < 0])
        self.slot_of[new] = self.n + np.arange(len(new))
        self.n += len(new)
        slot = self.slot_of[run]
        if self.n > self.exact_runs and not self.counts:
            self._start_histograms()
        if not self.counts:
            for c in CHANNELS:
                self.buf[c][slot, col] = values[c]
            return
        mine = slot < self.exact_runs  # the buffer is complete for its runs: their late rows too
        for c in CHANNELS:
            self.buf[c][slot[mine], col[mine]] = values[c][mine]
            self._histogram(c, col, values[c])

    def _start_histograms(self) -> None:
        """Start each column's histogram on the buffered runs' range, and histogram the buffer."""
        for c in CHANNELS:
            v = self._scale(c, self.buf[c])
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns: any range
                lo, hi = np.nanmin(v, axis=0), np.nanmax(v, axis=0)
            lo, hi = np.where(np.isfinite(lo), lo, 0.0), np.where(np.isfinite(hi), hi, 0.0)
            pad = np.maximum(0.01 * (hi - lo), 1e-12 * (1.0 + np.abs(hi)))  # a positive width, also when lo = hi
            self.lo[c], self.hi[c] = lo - pad, hi + pad
            self.counts[c] = np.zeros((self.m, BINS), dtype=np.int64)
            rows, cols = np.nonzero(np.isfinite(self.buf[c]))
            self._histogram(c, cols, self.buf[c][rows, cols])

    def _scale(self, c: str, v: np.ndarray) -> np.ndarray:
        return np.log10(np.maximum(v, _TINY)) if c in _LOG else v

    def _histogram(self, c: str, col: np.ndarray, v: np.ndarray) -> None:
        ok = np.isfinite(v)
        col, x = col[ok], self._scale(c, v[ok])
        if not len(x):
            return
        self._widen(c, col, x)
        lo, hi = self.lo[c][col], self.hi[c][col]
        b = np.clip(np.floor((x - lo) / (hi - lo) * BINS).astype(np.int64), 0, BINS - 1)
        flat = np.bincount(col * BINS + b, minlength=self.counts[c].size)
        self.counts[c] += flat.reshape(self.counts[c].shape)

    def _widen(self, c: str, col: np.ndarray, x: np.ndarray) -> None:
        """Double the range of every column that a sample falls outside, until it holds them all: the
        counts of each pair of bins merge into one, so the histogram stays exact at the coarser bins."""
        xmin = np.full(self.m, np.inf)
        xmax = np.full(self.m, -np.inf)
        np.minimum.at(xmin, col, x)
        np.maximum.at(xmax, col, x)
        lo, hi, counts = self.lo[c], self.hi[c], self.counts[c]
        while True:
            down = xmin < lo
            up = (xmax > hi) & ~down
            if not (down.any() or up.any()):
                return
            merged = counts[:, 0::2] + counts[:, 1::2]
            half = BINS // 2
            for rows, keep in ((down, slice(half, None)), (up, slice(0, half))):
                counts[rows] = 0
                counts[rows, keep] = merged[rows]
            width = hi - lo
            lo[down] -= width[down]
            hi[up] += width[up]

    def result(self, lines: int) -> Envelope:
        n = self.n
        env = Envelope(t=self.t, n_runs=n, exact=n <= self.exact_runs)
        s0 = self.slot_of[0] if len(self.slot_of) else -1
        if 0 <= s0 < self.exact_runs:
            env.run0 = {c: self.buf[c][s0] for c in CHANNELS}
        if n <= lines:
            env.lines = {c: self.buf[c][:n] for c in CHANNELS}
        for c in CHANNELS:
            if env.exact:
                env.low[c], env.high[c] = _percentiles(self.buf[c][:n])
            else:
                edges = np.linspace(self.lo[c], self.hi[c], BINS + 1, axis=1)
                env.low[c], env.high[c] = (self._quantile(c, edges, q) for q in (0.05, 0.95))
                env.edges[c] = 10.0**edges if c in _LOG else edges
                env.counts[c] = self.counts[c]
        return env

    def _quantile(self, c: str, e: np.ndarray, q: float) -> np.ndarray:
        """Per column, the ``q`` quantile read off the histogram: the sample of numpy's linear rank
        ``q (n - 1)`` (rounded), placed linearly inside its bin; within a bin of the exact value's
        neighbouring samples."""
        counts = self.counts[c]
        n = counts.sum(axis=1)
        cum = np.cumsum(counts, axis=1)
        rank = q * (n - 1) + 0.5  # the sample of that rank is the one whose bin's cumulation passes it
        b = np.minimum((cum < rank[:, None]).sum(axis=1), BINS - 1)
        before = np.where(b > 0, np.take_along_axis(cum, np.maximum(b - 1, 0)[:, None], 1)[:, 0], 0)
        inside = np.take_along_axis(counts, b[:, None], 1)[:, 0]
        frac = np.clip((rank - before) / np.maximum(inside, 1), 0.0, 1.0)
        left = np.take_along_axis(e, b[:, None], 1)[:, 0]
        right = np.take_along_axis(e, b[:, None] + 1, 1)[:, 0]
        x = np.where(n > 0, left + frac * (right - left), np.nan)
        return 10.0**x if c in _LOG else x


def _percentiles(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """5th and 95th percentile per column, numpy's, NaN-aware only when needed (10x slower)."""
    if np.isfinite(values).all():
        lo, hi = np.percentile(values, [5, 95], axis=0)
    else:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN time steps: no band there
            lo, hi = np.nanpercentile(values, [5, 95], axis=0)
    return lo, hi


_READ = ["run", "t", "sigma_1", "sigma_2", "sigma_3", "tau_1", "tau_2", "tau_3"]


def scenario_envelope(
    study_dir: Path,
    case: str,
    level: str,
    controller: str,
    zoom_s: float | None = None,
    exact_runs: int = EXACT_RUNS,
    lines: int = LINE_RUNS,
    batch_rows: int = 1 << 16,
) -> Envelope:
    """The :class:`Envelope` of one scenario's kept trajectories, in one pass over their record batches.

    Parameters
    ----------
    study_dir : Path
        The study.
    case, level, controller : str
        The scenario.
    zoom_s : float, optional
        End of the transient (s) to draw at a finer stride (:func:`drawn_columns`).
    exact_runs, lines : int
        :data:`EXACT_RUNS` and :data:`LINE_RUNS` (smaller in tests).
    batch_rows : int
        Rows per record batch read.

    Raises
    ------
    StorageError
        When a file of the dataset does not parse.
    """
    dataset = trajectory_dataset(study_dir)
    flt = scenario_filter(dataset, case, level, controller)
    acc = None
    try:
        for batch in dataset.to_batches(filter=flt, columns=_READ, batch_size=batch_rows):
            if batch.num_rows == 0:
                continue
            cols = {name: batch.column(name).to_numpy(zero_copy_only=False) for name in _READ}
            if acc is None:
                grid, idx = _grid(dataset, flt, int(cols["run"][0]), zoom_s)
                where = np.full(len(grid), -1, dtype=np.int64)
                where[idx] = np.arange(len(idx))
                acc = _Accumulator(grid[idx], exact_runs)
            k = np.searchsorted(grid, cols["t"])
            k = np.minimum(k, len(grid) - 1)
            col = np.where(grid[k] == cols["t"], where[k], -1)
            keep = col >= 0
            sigma = np.column_stack([cols[f"sigma_{i}"][keep] for i in (1, 2, 3)])
            values = {f"sigma_{i + 1}": sigma[:, i] for i in range(3)}
            values["angle_deg"] = np.degrees(principal_angle(sigma))
            values.update({f"tau_{i}": cols[f"tau_{i}"][keep] for i in (1, 2, 3)})
            acc.add(cols["run"][keep], col[keep], values)
    except (pa.ArrowException, OSError) as exc:
        raise StorageError(f"{study_dir}: corrupt trajectory file ({str(exc).splitlines()[0]})") from None
    if acc is None:
        return Envelope(t=np.zeros(0))
    return acc.result(lines)


def _grid(dataset, flt, run: int, zoom_s: float | None) -> tuple[np.ndarray, np.ndarray]:
    """The sample times of one run (every run of a scenario has the same) and the drawn columns."""
    import pyarrow.dataset as ds

    t = dataset.to_table(filter=flt & (ds.field("run") == run), columns=["t"]).column("t").to_numpy()
    t = np.sort(t)
    return t, drawn_columns(t, zoom_s)
