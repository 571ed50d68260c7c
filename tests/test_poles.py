"""The closed loop's eigenvalues (:func:`sdre_cli.core.poles.real_eigvals`, a compiled Hessenberg QR)
against LAPACK's ``dgeev`` through ``numpy.linalg.eigvals``."""

import numpy as np
import pytest
from numba import njit

from sdre_cli.core.linear import pole_figures
from sdre_cli.core.poles import real_eigvals, solve_into, zero_order_hold

eigvals = njit(lambda M: real_eigvals(M))  # real_eigvals has no Python wrapper: called from compiled code
solve = njit(lambda P, Q, X: solve_into(P, Q, X))  # nor has solve_into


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


def test_zero_order_hold_matches_scipy_expm_of_the_van_loan_block():
    """``zero_order_hold`` (a Pade approximant with scaling and squaring, compiled without allocation:
    its own elimination and products) against ``scipy.linalg.expm([[A, B], [0, 0]] T)``, over norms
    from 1e-6 to 1e4 (no squaring to about 10 squarings) and the sizes it is used at and others."""
    from scipy.linalg import expm

    rng = np.random.default_rng(20261225)
    for trial in range(300):
        n, m = (6, 3) if trial % 2 else (int(rng.integers(1, 7)), int(rng.integers(1, 4)))
        A = rng.standard_normal((n, n)) * 10.0 ** rng.uniform(-3.0, 1.0)
        B = rng.standard_normal((n, m)) * 10.0 ** rng.uniform(-3.0, 1.0)
        T = 10.0 ** rng.uniform(-3.0, 2.0)
        block = np.zeros((n + m, n + m))
        block[:n, :n], block[:n, n:] = A * T, B * T
        E = expm(block)
        Ad, Bd = zero_order_hold(A, B, T)
        scale = max(np.abs(E).max(), 1.0)
        assert np.abs(Ad - E[:n, :n]).max() <= 1e-12 * scale * max(1.0, np.linalg.norm(block, 1)), trial
        assert np.abs(Bd - E[:n, n:]).max() <= 1e-12 * scale * max(1.0, np.linalg.norm(block, 1)), trial


def test_zero_order_hold_of_a_pure_integrator_is_exact():
    """``A = 0``: ``Ad = I`` and ``Bd = B T`` exactly (the Pade approximant of a nilpotent block)."""
    B = np.array([[0.0], [0.0], [2.0]])
    Ad, Bd = zero_order_hold(np.zeros((3, 3)), B, 0.5)
    np.testing.assert_array_equal(Ad, np.eye(3))
    np.testing.assert_allclose(Bd, B * 0.5, rtol=1e-15, atol=0)


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_zero_order_hold_of_a_nonfinite_plant_is_nan_not_a_hang(bad):
    A = -np.eye(6)
    A[1, 4] = bad
    Ad, Bd = zero_order_hold(A, np.ones((6, 3)), 2.0)
    assert np.all(np.isnan(Ad)) and np.all(np.isnan(Bd))


def test_pole_figures_against_their_definitions():
    """Slowest time constant -1/Re s and least damping -Re s/|s| by hand; a sampled loop's z = 0
    (s = -inf, whose imaginary part is NaN) has damping 1; an unconverged solve's NaN poles give NaN."""
    s = np.array([-1 + 2j, -1 - 2j, -0.5, complex(-np.inf, np.nan)])
    slowest, damping = pole_figures(s)
    assert slowest == pytest.approx(2.0, rel=1e-15) and damping == pytest.approx(1 / np.sqrt(5), rel=1e-15)
    assert pole_figures(np.array([-1.0 + 0j, 0.5]))[0] == np.inf
    assert np.isnan(pole_figures(np.array([-1.0 + 0j, complex(np.nan, np.nan)]))).all()


def test_the_elimination_matches_lapacks_solve_and_reports_a_singular_matrix():
    """``solve_into`` (the hold's quotient and the chord step) against ``numpy.linalg.solve``
    (LAPACK ``dgesv``) over sizes 1 to 9 and one to nine right-hand sides, to a few units of
    roundoff times the condition number; a singular matrix is refused, a NaN one solves to NaN."""
    rng = np.random.default_rng(7)
    for _ in range(300):
        n, k = int(rng.integers(1, 10)), int(rng.integers(1, 10))
        P, Q = rng.standard_normal((n, n)), rng.standard_normal((n, k))
        X = np.empty((n, k))
        assert solve(P.copy(), Q.copy(), X)
        want = np.linalg.solve(P, Q)
        assert np.abs(X - want).max() <= 1e-13 * np.linalg.cond(P) * np.abs(want).max()
    singular = np.array([[1.0, 2.0], [2.0, 4.0]])
    assert not solve(singular, np.ones((2, 1)), np.empty((2, 1)))
    X = np.zeros((2, 1))
    assert solve(np.array([[np.nan, 1.0], [1.0, 2.0]]), np.ones((2, 1)), X) and np.isnan(X).all()
