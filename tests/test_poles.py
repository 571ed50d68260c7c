"""The closed loop's eigenvalues (:func:`sdre_cli.core.poles.real_eigvals`, a compiled Hessenberg QR)
against LAPACK's ``dgeev`` through ``numpy.linalg.eigvals``."""

import numpy as np
import pytest
from numba import njit

from sdre_cli.core.poles import real_eigvals

eigvals = njit(lambda M: real_eigvals(M))  # real_eigvals has no Python wrapper: called from compiled code


def _matched_error(got: np.ndarray, want: np.ndarray) -> float:
    """Largest distance between the two sets of eigenvalues, each of ``got`` paired with its nearest
    remaining one of ``want``."""
    rest, worst = list(want), 0.0
    for z in got:
        j = int(np.argmin([abs(z - w) for w in rest]))
        worst = max(worst, abs(z - rest.pop(j)))
    return worst


def _cases(rng):
    for trial in range(1200):
        n = int(rng.integers(1, 9))
        M = rng.standard_normal((n, n))
        if trial % 3 == 1:  # entries over eight decades: what balancing is for
            M = M * 10.0 ** rng.uniform(-6.0, 2.0, (n, n))
        elif trial % 3 == 2:  # a closed loop's shape: [[0, G], [P, Q]] with small P, Q
            h = n // 2
            M[:h, :h] = 0.0
            M[h:, :] *= 1e-3
        yield M


def test_eigenvalues_match_lapack_to_roundoff():
    rng = np.random.default_rng(20100601)
    for M in _cases(rng):
        got = eigvals(np.ascontiguousarray(M))
        want = np.linalg.eigvals(M)
        assert got.shape == want.shape
        assert _matched_error(got, want) <= 1e-13 * max(np.linalg.norm(M, 2), 1e-300), M
        # Real matrix: real eigenvalues and conjugate pairs.
        assert _matched_error(got, np.conj(got)) <= 1e-13 * max(np.linalg.norm(M, 2), 1e-300)


@pytest.mark.parametrize(
    "M, want",
    [
        (np.zeros((6, 6)), np.zeros(6)),
        (np.eye(6), np.ones(6)),
        (np.diag([3.0, -1.0, 2.0, 0.5, -4.0, 7.0]), [3.0, -1.0, 2.0, 0.5, -4.0, 7.0]),
        (np.array([[0.0, 1.0], [-1.0, 0.0]]), [1j, -1j]),
        (np.array([[-0.1, 2.0], [-2.0, -0.1]]), [-0.1 + 2j, -0.1 - 2j]),
        (np.array([[5.0]]), [5.0]),
        (np.triu(np.arange(1.0, 37.0).reshape(6, 6)), np.diag(np.arange(1.0, 37.0).reshape(6, 6))),
    ],
)
def test_exact_eigenvalues(M, want):
    got = eigvals(np.ascontiguousarray(M))
    assert _matched_error(got, np.asarray(want, dtype=complex)) <= 1e-14 * max(1.0, np.abs(want).max())


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_a_nonfinite_matrix_gives_nan_not_a_hang(bad):
    M = np.eye(6) + 0.1
    M[2, 3] = bad
    assert np.all(np.isnan(eigvals(M)))
