"""Continuous algebraic Riccati equation (CARE) and the SDRE gain.

Model-notes correction 5 (the paper's eq. 19 and its gain formula are garbled):

- ``A' P + P A - P B R^-1 B' P + Q = 0``, ``P`` the stabilising SPD solution;
- ``K = R^-1 B' P`` and ``u = -K x``.

All Riccati numerics of sdre live here. scipy.linalg (0.2 to 0.4 s to import) is imported only by
the one-point solver and its checks: a gain table's batched solve (:func:`solve_care_batch`) is
numpy's, and needs them only for a point it missed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sdre_cli.errors import RiccatiError


@dataclass(frozen=True)
class CareCheck:
    """Validation figures of one CARE solution.

    Attributes
    ----------
    p_min_eig : float
        Smallest eigenvalue of ``P`` (must be > 0).
    care_residual : float
        ``||A'P + PA - P B R^-1 B' P + Q||_F / ||Q||_F`` (dimensionless).
    closed_loop_max_real : float
        Largest real part of the eigenvalues of ``A - B K`` (1/s, must be < 0).
    """

    p_min_eig: float
    care_residual: float
    closed_loop_max_real: float


RESIDUAL_TOL = 1e-8
"""Largest accepted :attr:`CareCheck.care_residual`."""


def solve_care(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Stabilising solution ``P`` of the CARE.

    Laub's method (ordered real Schur form of the Hamiltonian), followed by one
    Newton-Kleinman step, which brings the residual to round-off level.

    Parameters
    ----------
    A : ndarray, shape (n, n)
    B : ndarray, shape (n, m)
    Q : ndarray, shape (n, n), symmetric positive semi-definite
    R : ndarray, shape (m, m), symmetric positive definite

    Returns
    -------
    P : ndarray, shape (n, n), symmetric

    Raises
    ------
    RiccatiError
        When the Hamiltonian has no n-dimensional stable invariant subspace.
    """
    from scipy.linalg import schur, solve, solve_continuous_lyapunov

    n = A.shape[0]
    BRB = B @ solve(R, B.T, assume_a="pos")
    H = np.block([[A, -BRB], [-Q, -A.T]])
    _, Z, sdim = schur(H, sort="lhp")
    if sdim != n:
        raise RiccatiError(f"Hamiltonian has {sdim} stable eigenvalues, expected {n}")
    P = solve(Z[:n, :n].T, Z[n:, :n].T).T
    P = 0.5 * (P + P.T)
    # One Newton-Kleinman step: (A - BK)' P + P (A - BK) = -(Q + K' R K).
    K = solve(R, B.T @ P, assume_a="pos")
    Ac = A - B @ K
    P = solve_continuous_lyapunov(Ac.T, -(Q + K.T @ R @ K))
    return 0.5 * (P + P.T)


def _newton_step_batch(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, P: np.ndarray) -> np.ndarray:
    """One Newton-Kleinman step for a stack of CAREs: solve the Lyapunov equations
    ``Ac' X + X Ac = -(Q + K' R K)``, ``Ac = A - B K``, as Kronecker linear systems."""
    n = A.shape[-1]
    K = np.linalg.solve(R, B.T @ P)  # (N, m, n)
    Ac = A - B @ K
    rhs = -(Q + np.swapaxes(K, -1, -2) @ R @ K)
    eye = np.eye(n)
    # vec (row-major) of Ac' X + X Ac is (kron(Ac', I) + kron(I, Ac')) vec(X).
    AcT = np.swapaxes(Ac, -1, -2)
    L = np.einsum("...ij,kl->...ikjl", AcT, eye).reshape(-1, n * n, n * n)
    L += np.einsum("ij,...kl->...ikjl", eye, AcT).reshape(-1, n * n, n * n)
    X = np.linalg.solve(L, rhs.reshape(-1, n * n, 1)).reshape(-1, n, n)
    return 0.5 * (X + np.swapaxes(X, -1, -2))


def _solve_spd(R: np.ndarray, M: np.ndarray) -> np.ndarray:
    """``R^-1 M`` for a symmetric positive definite ``R``, as ``scipy.linalg.solve(R, M, assume_a="pos")``.

    A diagonal ``R`` (every table's: ``r I``, paper eq. 26) needs no scipy: the Cholesky solve's
    operations spelled out, ``(M s) s`` with ``s = 1 / sqrt(diag R)`` per row. That is what LAPACK's
    ``potrs`` does there with the OpenBLAS that scipy's wheels carry (its triangular solves multiply
    by the inverted diagonal), so the tables are the same bits as with scipy (every table of
    ``configs/`` was compared); and, as elementwise IEEE operations, the same on any BLAS.
    """
    d = np.diag(R)
    if np.array_equal(R, np.diag(d)) and np.all(d > 0.0):
        s = (1.0 / np.sqrt(d))[:, None]
        return (M * s) * s
    from scipy.linalg import solve

    return solve(R, M, assume_a="pos")


def solve_care_batch(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, newton_steps: int = 2) -> np.ndarray:
    """Stabilising CARE solutions for a stack of ``A`` matrices sharing ``B``, ``Q``, ``R``.

    The stable invariant subspace of each Hamiltonian comes from one batched
    eigendecomposition; Newton-Kleinman steps then refine every solution to
    round-off level. Points whose result is not finite are NaN; the caller
    validates each point (:func:`check_care_batch`) and falls back to
    :func:`solve_care` where needed.

    Parameters
    ----------
    A : ndarray, shape (N, n, n)
    B, Q, R : ndarray
        As in :func:`solve_care`.

    Returns
    -------
    P : ndarray, shape (N, n, n)
    """
    N, n, _ = A.shape
    BRB = B @ _solve_spd(R, B.T)
    H = np.empty((N, 2 * n, 2 * n))
    H[:, :n, :n] = A
    H[:, :n, n:] = -BRB
    H[:, n:, :n] = -Q
    H[:, n:, n:] = -np.swapaxes(A, -1, -2)
    w, V = np.linalg.eig(H)
    order = np.argsort(w.real, axis=-1)[:, :n]
    Vs = np.take_along_axis(V, order[:, None, :], axis=-1)
    X1, X2 = Vs[:, :n, :], Vs[:, n:, :]
    with np.errstate(all="ignore"):
        try:
            P = np.swapaxes(np.linalg.solve(np.swapaxes(X1, -1, -2), np.swapaxes(X2, -1, -2)), -1, -2).real
        except np.linalg.LinAlgError:
            P = np.full((N, n, n), np.nan)
        P = 0.5 * (P + np.swapaxes(P, -1, -2))
        for _ in range(newton_steps):
            try:
                P = _newton_step_batch(A, B, Q, R, P)
            except np.linalg.LinAlgError:
                P = np.full((N, n, n), np.nan)
    return P


def check_care_batch(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, P: np.ndarray) -> np.ndarray:
    """:class:`CareCheck` figures of a stack of solutions, shape (N, 3):
    ``p_min_eig``, ``care_residual``, ``closed_loop_max_real``; NaN where ``P`` is not finite."""
    N = len(P)
    out = np.full((N, 3), np.nan)
    good = np.all(np.isfinite(P), axis=(1, 2))
    if not good.any():
        return out
    A, P = A[good], P[good]
    K = np.linalg.solve(R, B.T @ P)
    residual = np.swapaxes(A, -1, -2) @ P + P @ A - P @ B @ K + Q
    out[good, 0] = np.linalg.eigvalsh(P)[:, 0]
    out[good, 1] = np.linalg.norm(residual, axis=(1, 2)) / np.linalg.norm(Q)
    out[good, 2] = np.max(np.linalg.eigvals(A - B @ K).real, axis=-1)
    return out


def care_gain(B: np.ndarray, R: np.ndarray, P: np.ndarray) -> np.ndarray:
    """SDRE gain ``K = R^-1 B' P``."""
    from scipy.linalg import solve

    return solve(R, B.T @ P, assume_a="pos")


def check_care(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, P: np.ndarray) -> CareCheck:
    """Validation figures of a CARE solution ``P`` (see :class:`CareCheck`)."""
    K = care_gain(B, R, P)
    residual = A.T @ P + P @ A - P @ B @ K + Q
    return CareCheck(
        p_min_eig=float(np.linalg.eigvalsh(0.5 * (P + P.T))[0]),
        care_residual=float(np.linalg.norm(residual) / np.linalg.norm(Q)),
        closed_loop_max_real=float(np.max(np.linalg.eigvals(A - B @ K).real)),
    )


def check_problem(check: CareCheck, P: np.ndarray) -> str | None:
    """Say why a CARE solution is not acceptable, or ``None`` if it is."""
    if np.max(np.abs(P - P.T)) > 1e-12 * np.max(np.abs(P)):
        return "P is not symmetric"
    if not check.p_min_eig > 0.0:
        return f"P is not positive definite (min eigenvalue {check.p_min_eig:.3g})"
    if not check.care_residual <= RESIDUAL_TOL:
        return f"CARE residual {check.care_residual:.3g} exceeds {RESIDUAL_TOL:g} of ||Q||"
    if not check.closed_loop_max_real < 0.0:
        return f"A - BK is not Hurwitz (max real part {check.closed_loop_max_real:.3g} 1/s)"
    return None
