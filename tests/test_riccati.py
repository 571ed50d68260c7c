"""CARE solutions against scipy and python-control, and checks at every breakpoint."""

import control
import numpy as np
import pytest
from scipy.linalg import solve_continuous_are

from sdre_cli.core.dynamics import sdc_A, sdc_B
from sdre_cli.core.gain_table import GAIN_COLUMNS, grid_points, weights
from sdre_cli.core.riccati import check_care, solve_care, solve_care_batch


def _A_stack(I, pts):
    I_inv = np.linalg.inv(I)
    return np.stack([sdc_A(x[:3], x[3:], I, I_inv) for x in pts]), sdc_B(I_inv)


@pytest.mark.parametrize("q1,q2,r", [(0.1, 1e-6, 1), (0.1, 1e-6, 1000), (0.001, 1e-6, 1), (0.001, 1e-6, 1000)])
def test_solvers_agree_with_scipy_and_control(paper_cfg, rng, q1, q2, r):
    pts = np.column_stack([rng.uniform(-1, 1, (20, 3)), rng.uniform(-0.09, 0.09, (20, 3))])
    A, B = _A_stack(paper_cfg.inertia, pts)
    Q, R = weights(q1, q2, r)
    P_batch = solve_care_batch(A, B, Q, R)
    for k in range(len(pts)):
        P_sp = solve_continuous_are(A[k], B, Q, R)
        K_ctrl, P_ctrl, _ = control.lqr(A[k], B, Q, R)
        scale = np.abs(P_sp).max()
        np.testing.assert_allclose(P_batch[k], P_sp, atol=1e-9 * scale)
        np.testing.assert_allclose(solve_care(A[k], B, Q, R), P_sp, atol=1e-9 * scale)
        np.testing.assert_allclose(P_batch[k], P_ctrl, atol=1e-8 * scale)
        np.testing.assert_allclose(np.linalg.solve(R, B.T @ P_batch[k]), K_ctrl, atol=1e-8 * np.abs(K_ctrl).max())


def test_every_breakpoint_of_every_paper_case_is_valid(paper_cfg, paper_tables):
    pts = grid_points(paper_cfg.breakpoints)
    assert len(pts) == 729
    A, B = _A_stack(paper_cfg.inertia, pts)
    for case in paper_cfg.cases:
        table = paper_tables[case.name]
        Q, R = weights(case.q1, case.q2, case.r)
        assert table.gains.shape == (729, 3, 6)
        assert len(GAIN_COLUMNS) == 18
        for k in range(729):
            K = table.gains[k]
            # Recover P from the gains independently: K = R^-1 B' P gives P's lower rows;
            # re-solve with scipy and compare the gain, then check the closed loop.
            P = solve_continuous_are(A[k], B, Q, R)
            np.testing.assert_allclose(K, np.linalg.solve(R, B.T @ P), rtol=1e-7, atol=1e-12)
            chk = check_care(A[k], B, Q, R, P)
            assert chk.p_min_eig > 0
            assert np.max(np.linalg.eigvals(A[k] - B @ K).real) < 0
        assert np.all(table.p_min_eig > 0)
        assert np.all(table.care_residual < 1e-8)
        assert np.all(table.closed_loop_max_real < 0)


@pytest.mark.parametrize("r", [1.0, 1000.0, 0.3, 7.0, 1e-6, 2.5e4])
def test_spd_solve_is_scipys_bit_for_bit(rng, r):
    """The batched solver's ``R^-1 M`` without scipy (a diagonal ``R``): the bits of
    ``scipy.linalg.solve(R, M, assume_a="pos")``, which the tables were built with before."""
    from scipy.linalg import solve

    from sdre_cli.core.riccati import _solve_spd

    M = rng.normal(size=(3, 6)) * 10.0 ** rng.integers(-3, 3, size=(3, 6))
    R = weights(0.1, 1e-6, r)[1]
    assert _solve_spd(R, M).tobytes() == solve(R, M, assume_a="pos").tobytes()
    full = R + 0.1 * r * np.ones((3, 3))  # not diagonal: scipy's own solve
    np.testing.assert_array_equal(_solve_spd(full, M), solve(full, M, assume_a="pos"))
