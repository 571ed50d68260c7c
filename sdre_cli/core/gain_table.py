"""SDRE gain tables over a 6-D rectangular grid, and their interpolation.

The SDRE (paper eqs. 19-22, docs/model.md §M5) is solved at every
breakpoint ``x = [sigma_1, sigma_2, sigma_3, omega_1, omega_2, omega_3]`` of a
rectangular grid (omega in rad/s). In flight the 18 gains ``k_ij`` (paper
eq. 24) are interpolated multilinearly.

Outside the grid the interpolation clamps each coordinate to the grid's edge:
the gain is the one at the nearest point of the grid's box. Clamping keeps the
gain a solved, validated SDRE gain instead of extrapolating into gains that no
Riccati solution backs.
"""

from __future__ import annotations

import itertools
from collections import namedtuple
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numba import njit

from sdre_cli.core.dynamics import sdc_A, sdc_B
from sdre_cli.core.jit import fma, inner_jit, kernel_jit
from sdre_cli.errors import RiccatiError

AXES = ("sigma_1", "sigma_2", "sigma_3", "omega_1", "omega_2", "omega_3")
"""Grid coordinates, in order; omega in rad/s."""

GAIN_COLUMNS = tuple(f"k_{i}{j}" for i in range(1, 4) for j in range(1, 7))
"""Names of the 18 gains, row i and column j of ``K`` (paper eq. 24)."""

N_VALUES = 18
"""Values interpolated at each grid point: the gains of :data:`GAIN_COLUMNS`. A constant,
so that the compiled interpolation unrolls and vectorises over them."""

SLOPE_TERMS = 3
"""Values of :func:`interp_cell_slope_terms` per axis: the gain's slope along it times the state,
one per row of ``K``."""


@dataclass(frozen=True)
class GainTable:
    """Solved SDRE gains at every breakpoint of a 6-D grid.

    Attributes
    ----------
    breakpoints : tuple of 6 ndarrays
        Strictly increasing breakpoints of each axis of :data:`AXES`
        (sigma dimensionless, omega in rad/s).
    gains : ndarray, shape (N, 3, 6)
        ``K`` at each of the ``N`` grid points, in C order of the axes
        (``sigma_1`` slowest, ``omega_3`` fastest).
    p_min_eig, care_residual, closed_loop_max_real : ndarray, shape (N,)
        Validation figures of each point (see :class:`~sdre_cli.core.riccati.CareCheck`).
    """

    breakpoints: tuple[np.ndarray, ...]
    gains: np.ndarray
    p_min_eig: np.ndarray
    care_residual: np.ndarray
    closed_loop_max_real: np.ndarray

    @property
    def shape(self) -> tuple[int, ...]:
        """Number of breakpoints on each axis."""
        return tuple(len(b) for b in self.breakpoints)

    def points(self) -> np.ndarray:
        """All grid points, shape (N, 6), in the order of :attr:`gains`."""
        return grid_points(self.breakpoints)

    @cached_property
    def _kernel_args(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return flatten_breakpoints(self.breakpoints) + (np.ascontiguousarray(self.gains.reshape(-1, 18)),)

    def kernel_args(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Flat arrays ``(breakpoints, axis_offsets, values)`` for :func:`interp_gains` (computed once)."""
        return self._kernel_args

    @cached_property
    def gain_bound(self) -> np.ndarray:
        """Largest ``|k_ij|`` over the grid (18, row-major): a bound of every interpolated gain,
        which is a convex combination of corner gains (:func:`interp_gains`)."""
        return np.abs(self.kernel_args()[2]).max(axis=0)

    def gain(self, x: np.ndarray) -> np.ndarray:
        """Interpolated gain ``K(x)`` (3x6) at the state ``x = [sigma, omega_e]``."""
        out = np.empty(18)
        interp_gains(np.asarray(x, dtype=float), *self.kernel_args(), out, interp_workspace(len(self.gains), 1))
        return out.reshape(3, 6)


def grid_points(breakpoints: tuple[np.ndarray, ...]) -> np.ndarray:
    """Cartesian product of the breakpoints, shape (N, 6), C order."""
    return np.array(list(itertools.product(*breakpoints)), dtype=float)


def flatten_breakpoints(breakpoints: tuple[np.ndarray, ...]) -> tuple[np.ndarray, np.ndarray]:
    """Concatenated breakpoints and the offsets of each axis (length 7)."""
    sizes = [len(b) for b in breakpoints]
    offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    return np.concatenate([np.asarray(b, dtype=float) for b in breakpoints]), offsets


def weights(q1: float, q2: float, r: float) -> tuple[np.ndarray, np.ndarray]:
    """Weight matrices of paper eq. 26: ``Q = diag(q1 I3, q2 I3)``, ``R = r I3``."""
    return np.diag([q1] * 3 + [q2] * 3), r * np.eye(3)


BUILD_CHUNK_POINTS = 8192
"""Grid points solved together by :func:`build_gain_table` (bounds its peak memory)."""


def build_gain_table(
    inertia: np.ndarray, q1: float, q2: float, r: float, breakpoints: tuple[np.ndarray, ...]
) -> GainTable:
    """Solve and validate the SDRE at every breakpoint.

    Parameters
    ----------
    inertia : ndarray, shape (3, 3)
        The controller's (nominal) inertia, kg m^2.
    q1, q2, r : float
        Weights of paper eq. 26 (Table 1).
    breakpoints : tuple of 6 ndarrays
        See :attr:`GainTable.breakpoints`.

    Raises
    ------
    RiccatiError
        Naming the first breakpoint whose solution fails validation.
    """
    # Imported here: the integrator's workers need the tables, not scipy.
    from sdre_cli.core.riccati import (
        CareCheck,
        check_care,
        check_care_batch,
        check_problem,
        solve_care,
        solve_care_batch,
    )

    I = np.asarray(inertia, dtype=float)
    I_inv = np.linalg.inv(I)
    Q, R = weights(q1, q2, r)
    B = sdc_B(I_inv)
    pts = grid_points(breakpoints)
    gains = np.empty((len(pts), 3, 6))
    checks = np.empty((len(pts), 3))
    # In chunks: the batched solver holds about 38 kB per point, so a 7^6 grid in one piece
    # would need 4.5 GB; a chunk bounds the peak whatever the grid.
    for lo in range(0, len(pts), BUILD_CHUNK_POINTS):
        chunk = pts[lo : lo + BUILD_CHUNK_POINTS]
        A = np.stack([sdc_A(x[:3], x[3:], I, I_inv) for x in chunk])
        P = solve_care_batch(A, B, Q, R)
        chunk_checks = check_care_batch(A, B, Q, R, P)
        for k in range(len(chunk)):
            check = CareCheck(*chunk_checks[k])
            if check_problem(check, P[k]) is None:
                continue
            # The batched solver missed this point: solve it alone with the Schur method.
            where = "breakpoint " + ", ".join(f"{a}={v:.6g}" for a, v in zip(AXES, chunk[k]))
            try:
                P[k] = solve_care(A[k], B, Q, R)
            except (RiccatiError, np.linalg.LinAlgError, ValueError) as exc:
                raise RiccatiError(f"{where}: {exc}") from None
            check = check_care(A[k], B, Q, R, P[k])
            problem = check_problem(check, P[k])
            if problem is not None:
                raise RiccatiError(f"{where}: {problem}")
            chunk_checks[k] = (check.p_min_eig, check.care_residual, check.closed_loop_max_real)
        gains[lo : lo + len(chunk)] = np.linalg.solve(R, B.T @ P)
        checks[lo : lo + len(chunk)] = chunk_checks
        del A, P
    return GainTable(
        breakpoints=tuple(np.asarray(b, dtype=float) for b in breakpoints),
        gains=gains,
        p_min_eig=checks[:, 0],
        care_residual=checks[:, 1],
        closed_loop_max_real=checks[:, 2],
    )


InterpWork = namedtuple("InterpWork", ["coeffs", "slot_of_cell", "cell_of_slot", "next_fill"])
InterpWork.__doc__ = """Work buffers of :func:`interp_gains` (:func:`interp_workspace`): a cache of the
multilinear coefficients of the cells visited last.

Attributes
----------
coeffs : ndarray, shape (S, 64 * N_VALUES)
    ``S`` slots of one cell's coefficients each (:func:`cell_coefficients`).
slot_of_cell : ndarray of int64, shape (N,)
    The slot holding each cell (keyed by the grid row of its lower corner), -1: none.
cell_of_slot : ndarray of int64, shape (S,)
    The cell each slot holds, -1: none.
next_fill : ndarray of int64, shape (1,)
    Count of slots filled so far: the next fill takes slot ``next_fill % S`` (round robin).
"""

CELL_SLOTS = 64
"""Cells whose coefficients a run's workspace keeps (0.6 MB a thread and table). A run near the
equilibrium (the grid's middle node, where 64 cells meet) moves among a few dozen cells, back and
forth; the cache computes each of them once instead of at every crossing. The paper's case 2
dispersed, run after run on one thread: 2.7 set-ups a metrics-only run (4.3 keeping its trajectory)
with 32 slots, 0.5 (1.0) with 48, none with 64, at about 2 us each (README, Speed)."""


@njit(cache=True)
def interp_workspace(n_points: int, n_slots: int = CELL_SLOTS) -> InterpWork:
    """Empty :class:`InterpWork` for a grid of ``n_points`` points, keeping ``n_slots`` cells."""
    return InterpWork(
        np.empty((n_slots, 64 * N_VALUES)),
        np.full(n_points, -1, np.int64),
        np.full(n_slots, -1, np.int64),
        np.zeros(1, np.int64),
    )


@inner_jit
def cell_coefficients(row0: int, steps: tuple, values: np.ndarray, coeffs: np.ndarray) -> None:
    """The multilinear polynomial of one grid cell (:func:`interp_gains`), into ``coeffs``.

    Inside a cell the interpolant is ``v(f) = sum_c a_c prod_{k in c} f_k``, a
    polynomial in the fractions ``f_k`` of the 6 axes whose terms are the 64 subsets
    ``c`` of the axes (bit ``b`` of ``c`` stands for axis ``5 - b``). Row ``c`` of
    ``coeffs`` (flat, :data:`N_VALUES` values each) receives ``a_c``: the corner
    values gathered into one contiguous block, then differenced along each axis in
    turn (the Moebius transform of the corner values), so ``a_0`` is the lower
    corner's value, exactly.

    Parameters
    ----------
    row0 : int
        Row of ``values`` (N, :data:`N_VALUES`) at the cell's lower corner.
    steps : tuple of 6 ints
        Row step to the upper corner along each axis; 0 on an axis where the cell
        is degenerate (the last breakpoint): its differences are then exactly 0, so
        a state clamped to the upper edge gets the edge's value exactly.
    values, coeffs : ndarray
    """
    m = N_VALUES
    for c in range(64):
        row = row0
        for k in range(6):
            if (c >> (5 - k)) & 1:
                row += steps[k]
        for g in range(m):
            coeffs[c * m + g] = values[row, g]
    # Difference along each axis: afterwards row c holds the coefficient of prod_{k in c} f_k.
    for b in range(6):
        for c in range(64):
            if (c >> b) & 1:
                hi = c * m
                lo = (c ^ (1 << b)) * m
                for g in range(m):
                    coeffs[hi + g] -= coeffs[lo + g]


# Horner's scheme over the 6 axes, one level per axis: ``_horner_k`` evaluates the
# polynomial in the fractions ``f`` (a 6-tuple) of axes k..5 whose coefficient rows
# start at element ``o``, for value ``g``. Straight-line code per value, so that the
# loop over the values in :func:`interp_gains` is vectorised across them; each level is
# one fused multiply-add, which halves the operations (the interpolation is most of a
# table run's time).
@njit(cache=True, inline="always")
def _horner_5(a, o, g, f):
    return fma(f[5], a[o + N_VALUES + g], a[o + g])


@njit(cache=True, inline="always")
def _horner_4(a, o, g, f):
    return fma(f[4], _horner_5(a, o + 2 * N_VALUES, g, f), _horner_5(a, o, g, f))


@njit(cache=True, inline="always")
def _horner_3(a, o, g, f):
    return fma(f[3], _horner_4(a, o + 4 * N_VALUES, g, f), _horner_4(a, o, g, f))


@njit(cache=True, inline="always")
def _horner_2(a, o, g, f):
    return fma(f[2], _horner_3(a, o + 8 * N_VALUES, g, f), _horner_3(a, o, g, f))


@njit(cache=True, inline="always")
def _horner_1(a, o, g, f):
    return fma(f[1], _horner_2(a, o + 16 * N_VALUES, g, f), _horner_2(a, o, g, f))


@njit(cache=True, inline="always")
def _axis_position(x, k: int, breakpoints: np.ndarray, axis_offsets: np.ndarray) -> tuple:
    """Lower corner ``i``, fraction ``f`` in [0, 1) and breakpoint count ``n`` of ``x[k]`` on axis ``k``.

    Clamped to the axis: below it ``(0, 0)``; at or above its last breakpoint the
    degenerate cell ``(n - 1, 0)`` (:func:`cell_coefficients`), so the edge's value is exact.
    """
    lo = axis_offsets[k]
    n = axis_offsets[k + 1] - lo
    xk = x[k]
    if xk <= breakpoints[lo]:
        return 0, 0.0, n
    if xk >= breakpoints[lo + n - 1]:
        return n - 1, 0.0, n
    i = 0
    while breakpoints[lo + i + 1] <= xk:
        i += 1
    return i, (xk - breakpoints[lo + i]) / (breakpoints[lo + i + 1] - breakpoints[lo + i]), n


@njit(cache=True, inline="always")
def _cell_position(x, breakpoints: np.ndarray, axis_offsets: np.ndarray) -> tuple:
    """:func:`_axis_position` on the six axes: the lower corners, fractions and breakpoint counts, as three
    6-tuples (unrolled: numba indexes only homogeneous tuples)."""
    i0, f0, n0 = _axis_position(x, 0, breakpoints, axis_offsets)
    i1, f1, n1 = _axis_position(x, 1, breakpoints, axis_offsets)
    i2, f2, n2 = _axis_position(x, 2, breakpoints, axis_offsets)
    i3, f3, n3 = _axis_position(x, 3, breakpoints, axis_offsets)
    i4, f4, n4 = _axis_position(x, 4, breakpoints, axis_offsets)
    i5, f5, n5 = _axis_position(x, 5, breakpoints, axis_offsets)
    return (i0, i1, i2, i3, i4, i5), (f0, f1, f2, f3, f4, f5), (n0, n1, n2, n3, n4, n5)


@kernel_jit
def interp_gains(
    x,
    breakpoints: np.ndarray,
    axis_offsets: np.ndarray,
    values: np.ndarray,
    out: np.ndarray,
    work: InterpWork,
) -> None:
    """Multilinear interpolation of the 18 gains at ``x``, clamped to the grid's box.

    Parameters
    ----------
    x : 6-vector
        State ``[sigma, omega_e]`` (omega in rad/s).
    breakpoints, axis_offsets : ndarray
        Concatenated breakpoints and axis offsets (:func:`flatten_breakpoints`).
    values : ndarray, shape (N, 18)
        Values (:data:`N_VALUES` of them) at the grid points in C order of the axes.
    out : ndarray, shape (18,)
        Receives the interpolated values.
    work : InterpWork
        Work buffers (:func:`interp_workspace`).

    Notes
    -----
    The cell's multilinear polynomial (:func:`cell_coefficients`) is computed
    when the state enters a cell not in the cache, and evaluated by Horner's scheme over the
    axes: 63 fused multiply-adds per value instead of 64 corner weights times 64 values,
    vectorised across the values (the count is a compile-time constant for that).
    The result equals the corner-weighted sum to rounding and is exact at every
    breakpoint. No fastmath anywhere in the kernel: with it, a freshly compiled
    kernel and the one loaded from numba's cache differed in the last bit, which
    broke exact reproducibility.
    """
    i, f, n = _cell_position(x, breakpoints, axis_offsets)
    # A view of the slot, indexed from 0: offsets known to be non-negative compile
    # without numba's wraparound of negative indices, and vectorise.
    a = work.coeffs[_cell_slot(i, n, values, work)]
    for g in range(N_VALUES):
        out[g] = fma(f[0], _horner_1(a, 32 * N_VALUES, g, f), _horner_1(a, 0, g, f))


@njit(cache=True, inline="always")
def _cell_slot(i, n, values: np.ndarray, work: InterpWork) -> int:
    """The slot of ``work`` holding the coefficients of the cell with lower corner ``i`` (6 indices)
    on axes of ``n`` breakpoints (:func:`cell_coefficients`), computed first if it holds none."""
    i0, i1, i2, i3, i4, i5 = i
    n0, n1, n2, n3, n4, n5 = n
    # The cell's key is the row of its lower corner (C order of the axes).
    cell = ((((i0 * n1 + i1) * n2 + i2) * n3 + i3) * n4 + i4) * n5 + i5
    slot = work.slot_of_cell[cell]
    if slot < 0:
        n_slots = work.cell_of_slot.shape[0]
        slot = work.next_fill[0] % n_slots
        work.next_fill[0] += 1
        evicted = work.cell_of_slot[slot]
        if evicted >= 0:
            work.slot_of_cell[evicted] = -1
        work.cell_of_slot[slot] = cell
        work.slot_of_cell[cell] = slot
        s4 = n5
        s3 = s4 * n4
        s2 = s3 * n3
        s1 = s2 * n2
        s0 = s1 * n1
        steps = (
            s0 if i0 < n0 - 1 else 0,
            s1 if i1 < n1 - 1 else 0,
            s2 if i2 < n2 - 1 else 0,
            s3 if i3 < n3 - 1 else 0,
            s4 if i4 < n4 - 1 else 0,
            1 if i5 < n5 - 1 else 0,
        )
        cell_coefficients(cell, steps, values, work.coeffs[slot])
    return slot


@njit(cache=True, inline="always")
def _with_axis(k: int, v, t0, t1, t2, t3, t4, t5):
    """The 6-tuple ``(t0, ..., t5)`` with entry ``k`` replaced by ``v`` (a homogeneous tuple, as numba indexes)."""
    return (
        v if k == 0 else t0,
        v if k == 1 else t1,
        v if k == 2 else t2,
        v if k == 3 else t3,
        v if k == 4 else t4,
        v if k == 5 else t5,
    )


@njit(cache=True, inline="always")
def axis_cell(x, k: int, breakpoints: np.ndarray, axis_offsets: np.ndarray) -> int:
    """The cell of ``x[k]`` on axis ``k`` (the lower corner's index, clamped as in :func:`interp_gains`)."""
    return _axis_position(x, k, breakpoints, axis_offsets)[0]


# The derivative of a cell's polynomial along one axis j: the polynomial in the other five fractions
# whose coefficients are the rows that hold axis j (bit 5 - j set), by Horner's scheme over those five
# axes as _horner_1 to _horner_5 over axes 1 to 5, but with the five axes' fractions ``f`` and row
# strides ``s`` (elements) given, from the row offset ``o`` of the first such row.
@njit(cache=True, inline="always")
def _slope_5(a, o, g, f, s):
    return fma(f[4], a[o + s[4] + g], a[o + g])


@njit(cache=True, inline="always")
def _slope_4(a, o, g, f, s):
    return fma(f[3], _slope_5(a, o + s[3], g, f, s), _slope_5(a, o, g, f, s))


@njit(cache=True, inline="always")
def _slope_3(a, o, g, f, s):
    return fma(f[2], _slope_4(a, o + s[2], g, f, s), _slope_4(a, o, g, f, s))


@njit(cache=True, inline="always")
def _slope_2(a, o, g, f, s):
    return fma(f[1], _slope_3(a, o + s[1], g, f, s), _slope_3(a, o, g, f, s))


@inner_jit
def _axis_slope(a: np.ndarray, j: int, f, width: float, out: np.ndarray) -> None:
    """``d/df_j`` of the cell polynomial ``a`` (:func:`cell_coefficients`, here with
    :data:`SLOPE_TERMS` values a row: the contracted rows of :func:`interp_cell_slope_terms`) at the
    fractions ``f`` (a 6-tuple; ``f[j]`` unused) over ``width``, into ``out``: compiled once, on its own."""
    # Axis k is bit 5 - k of a row, its stride 2**(5 - k) rows; the other axes in order.
    # Unsigned offsets: numba then indexes without its wraparound of negative indices, and the loop
    # over the values vectorises.
    m = (0 if j > 0 else 1, 1 if j > 1 else 2, 2 if j > 2 else 3, 3 if j > 3 else 4, 4 if j > 4 else 5)
    fs = (f[m[0]], f[m[1]], f[m[2]], f[m[3]], f[m[4]])
    row = np.uint64(SLOPE_TERMS)
    one = np.uint64(1)
    o = (one << np.uint64(5 - j)) * row
    s = ((one << np.uint64(5 - m[0])) * row, (one << np.uint64(5 - m[1])) * row, (one << np.uint64(5 - m[2])) * row)
    s = s + ((one << np.uint64(5 - m[3])) * row, (one << np.uint64(5 - m[4])) * row)
    for g in range(row):
        out[g] = fma(fs[0], _slope_2(a, o + s[0], g, fs, s), _slope_2(a, o, g, fs, s)) / width


@inner_jit
def interp_cell_slope_terms(
    x,
    k: int,
    c: int,
    breakpoints: np.ndarray,
    axis_offsets: np.ndarray,
    values: np.ndarray,
    out: np.ndarray,
    work: InterpWork,
    rows: np.ndarray,
) -> None:
    """The slope terms ``(dK/dx_j) x`` of the interpolated gain inside one cell, the axes but one at
    ``x``'s cell and fraction (clamped as in :func:`interp_gains`): ``out[j, i] = sum_m x_m
    dK_im/dx_j``, what the linearisation's ``K_lin`` adds to ``K(x)`` (docs/model.md §M14).

    ``k >= 0``: along axis ``k`` in the cell ``c`` of that axis (``0 <= c`` < its breakpoints - 1),
    into ``out[k]``. ``k < 0``: along every axis ``j`` in the cell that holds ``x``, into ``out[j]``
    (0 on an axis where that cell is the degenerate one at the last breakpoint; ``c`` unused).
    ``out`` is (6, :data:`SLOPE_TERMS`); ``rows`` (64 * :data:`SLOPE_TERMS`) is scratch.

    The interpolation is multilinear in the cell's fractions: row ``r`` of the cell's coefficients
    (:func:`cell_coefficients`) multiplies the monomial of the fractions of the axes in ``r``, and so
    does that row contracted with ``x`` (``sum_m a_r[6 i + m] x_m``, into ``rows``) in the polynomial
    of ``K(y) x`` at a fixed ``x``. Its derivative along axis ``j`` is the polynomial in the other five
    fractions whose coefficients are the 32 rows that hold axis ``j`` (:func:`_axis_slope`, Horner's
    scheme), over the cell's width: exact to rounding and from this one cell's coefficients (kept in
    ``work`` as :func:`interp_gains` keeps them), the cell's position found once for all six axes.
    Contracted first, the slopes cost about a third of those of the 18 gains.
    """
    (i0, i1, i2, i3, i4, i5), f, n = _cell_position(x, breakpoints, axis_offsets)
    i = (i0, i1, i2, i3, i4, i5) if k < 0 else _with_axis(k, c, i0, i1, i2, i3, i4, i5)
    a = work.coeffs[_cell_slot(i, n, values, work)]
    x0, x1, x2, x3, x4, x5 = x[0], x[1], x[2], x[3], x[4], x[5]
    for r in range(64):
        if k >= 0 and not (r >> (5 - k)) & 1:
            continue  # only the rows that hold axis k enter its slope
        for o in range(SLOPE_TERMS):
            e = r * N_VALUES + 6 * o
            acc = fma(a[e + 1], x1, a[e] * x0)
            acc = fma(a[e + 2], x2, acc)
            acc = fma(a[e + 3], x3, acc)
            acc = fma(a[e + 4], x4, acc)
            rows[r * SLOPE_TERMS + o] = fma(a[e + 5], x5, acc)
    for j in range(6):
        if k >= 0 and j != k:
            continue
        if i[j] >= n[j] - 1:  # the degenerate cell: its rows along j are 0 (cell_coefficients)
            out[j, :] = 0.0
            continue
        lo = axis_offsets[j] + i[j]
        _axis_slope(rows, j, f, breakpoints[lo + 1] - breakpoints[lo], out[j])
