"""A gain table's slope terms inside a cell (:func:`sdre_cli.core.gain_table.interp_cell_slope_terms`,
the linearisation's ``(dK/dx_k) x``) against differences of scipy's ``RegularGridInterpolator``: the
interpolation is affine along each axis inside a cell, so the difference of its values at the cell's
two faces over the width is the slope, exact but for rounding; times ``x`` as a 3x6 ``K``."""

import numpy as np
from numba import njit
from scipy.interpolate import RegularGridInterpolator

from sdre_cli.core.gain_table import N_VALUES, SLOPE_TERMS, interp_cell_slope_terms, interp_workspace

_terms = njit(lambda *a: interp_cell_slope_terms(*a))  # no Python wrapper of its own: called from compiled code


def _reference(interp, bps, x, k, c):
    """Slope term along axis ``k`` in that axis's cell ``c``, the other axes at ``x`` (clamped to the
    box): the 18 gains' slopes as ``K`` (3x6) times ``x``."""
    lo = np.array([b[0] for b in bps])
    hi = np.array([b[-1] for b in bps])
    p = np.clip(x, lo, hi)
    a, b = p.copy(), p.copy()
    a[k], b[k] = bps[k][c], bps[k][c + 1]
    return ((interp(b)[0] - interp(a)[0]) / (bps[k][c + 1] - bps[k][c])).reshape(3, 6) @ x


def test_slope_terms_of_the_own_cell_and_of_a_neighbour_match_differences(paper_tables, rng):
    table = paper_tables["case2"]
    bps = table.breakpoints
    interp = RegularGridInterpolator(bps, table.gains.reshape(*table.shape, N_VALUES), method="linear")
    bp, off, values = table.kernel_args()
    work = interp_workspace(len(values), 4)  # few slots: set-ups and evictions on the way
    lo = np.array([b[0] for b in bps])
    hi = np.array([b[-1] for b in bps])
    scale = np.abs(table.gains).max() / (hi - lo).min() * np.abs(np.concatenate([lo, hi])).max() * 6
    out = np.empty((6, SLOPE_TERMS))
    rows = np.empty(64 * SLOPE_TERMS)
    for trial in range(300):
        x = rng.uniform(lo - 0.1 * (hi - lo), hi + 0.1 * (hi - lo)) if trial % 3 == 0 else rng.uniform(lo, hi)
        if trial % 5 == 1:  # on a breakpoint of some axes, as omega_e* = 0 always is
            for k in rng.choice(6, 3, replace=False):
                x[k] = bps[k][rng.integers(0, len(bps[k]))]
        _terms(x, -1, 0, bp, off, values, out, work, rows)
        p = np.clip(x, lo, hi)
        for k in range(6):
            c = min(int(np.searchsorted(bps[k], p[k], side="right")) - 1, len(bps[k]) - 1)
            want = np.zeros(SLOPE_TERMS) if c == len(bps[k]) - 1 else _reference(interp, bps, x, k, c)
            np.testing.assert_allclose(out[k], want, rtol=0, atol=1e-12 * scale)
        k = int(rng.integers(0, 6))
        c = int(rng.integers(0, len(bps[k]) - 1))
        _terms(x, k, c, bp, off, values, out, work, rows)
        np.testing.assert_allclose(out[k], _reference(interp, bps, x, k, c), rtol=0, atol=1e-12 * scale)
