"""The CARE of the SDRE solved inside the compiled kernel: the exact pointwise gain (docs/model.md §M12).

``A(x)' P + P A(x) - P B R^-1 B' P + Q = 0`` for the 6x6 SDC pair of paper eq. 22
(:func:`sdre_cli.core.dynamics.fill_sdc`, the same construction as the gain table's),
``Q = diag(q1 I3, q2 I3)``, ``R = r I3`` (paper eq. 26), ``K = R^-1 B' P``.

Method
------
Newton's method on the Riccati map ``F(P) = A'P + PA - P S P + Q``, ``S = B R^-1 B'``,
in its defect form: with ``K = R^-1 B' P`` and ``Ac = A - B K``, solve the Lyapunov
equation ``Ac' D + D Ac = -F(P)`` and set ``P <- P + D``. This is the Newton-Kleinman
iteration (the same iterate as ``Ac' P+ + P+ Ac = -(Q + K'RK)``), but the linear
solve's round-off applies to the correction ``D`` only, not to ``P``.

- Lyapunov step: the 21 unknowns of the symmetric ``D`` (upper triangle), one 21x21
  linear system solved by Gaussian elimination with partial pivoting, in place.
- Warm start: the caller's ``P`` (the law keeps the solution at the last committed
  point in its state). A warm start is accepted only if its first Newton iterate is
  positive definite: by Lyapunov's theorem, with ``Q + K'RK > 0`` that holds exactly when
  ``A - B K`` is Hurwitz, so a non-stabilising warm start is detected, not followed.
- Fallback, from scratch: the gain ``K0 = I [a G^-1, M + b I3]`` (``G``, ``M`` the blocks
  of ``A``) makes ``A - B K0 = [[0, G], [-a G^-1, -b I3]]``, which in ``z = G^-1 sigma``
  is ``z'' = -a z - b z'``: Hurwitz for any ``a, b > 0``, at every state. One Kleinman
  step from it gives a stabilising ``P``, and Newton-Kleinman from a stabilising gain
  converges monotonically to the stabilising solution (Kleinman 1968). No eigen-solver:
  the kernel allocates nothing (:data:`sdre_cli.core.jit.kernel_jit`), and LAPACK's
  ``eig`` would.
- Converged: the relative residual ``||F(P)||_F / ||Q||_F <= tol`` (:data:`RESIDUAL_TOL`)
  and ``P`` positive definite (a Cholesky factorisation succeeds). With ``Q > 0`` the
  only positive semi-definite solution of the CARE is the stabilising one, so these two
  certify the solution. Otherwise, after ``max_iter`` Newton steps, the solve fails.

Everything here allocates nothing and raises nothing: the status says what happened.
"""

from __future__ import annotations

import math
from collections import namedtuple

import numpy as np
from numba import njit

from sdre_cli.core.dynamics import fill_sdc
from sdre_cli.core.jit import inner_jit

CARE_OK = 0
CARE_NOT_CONVERGED = 1
CARE_NOT_STABILISING = 2
"""Status codes of :func:`newton_care`: converged; no convergence in ``max_iter`` steps;
an iterate is not positive definite (the gain it came from is not stabilising), or not finite."""

CARE_STATUS = {CARE_OK: "converged", CARE_NOT_CONVERGED: "not converged", CARE_NOT_STABILISING: "not stabilising"}

RESIDUAL_TOL = 1e-13
"""Default convergence threshold of ``||F(P)||_F / ||Q||_F``. Tests put the gain within 1e-9 of
scipy's at this threshold (their measured worst case is far below; see docs/model.md §M12)."""

MAX_ITER = 60
"""Default cap on Newton steps of one solve (warm start and fallback each)."""

N_SYM = 21
"""Unknowns of the symmetric 6x6 Lyapunov step (its upper triangle)."""

CareWork = namedtuple("CareWork", ["A", "B", "P", "F", "Ac", "K", "L", "rhs", "chol", "I_inv", "sym_index", "q_diag"])
CareWork.__doc__ = """Buffers of :func:`newton_care` (:func:`care_workspace`): ``A`` (6, 6), ``B`` (6, 3),
the iterate ``P`` (6, 6), the residual ``F`` (6, 6), ``Ac = A - B K`` (6, 6), ``K`` (3, 6), the Lyapunov
system ``L`` (21, 21) and ``rhs`` (21), the Cholesky scratch ``chol`` (6, 6), the controller's
``I^-1`` (3, 3), ``sym_index`` (6, 6): the unknown of entry ``(i, j)`` of a symmetric matrix, and
``q_diag`` (6,): the diagonal of ``Q``."""


@njit(cache=True)
def care_workspace(I_c: np.ndarray, q1: float, q2: float) -> CareWork:
    """Buffers for the CARE of a controller with inertia ``I_c`` (kg m^2) and weights ``Q = diag(q1 I3, q2 I3)``."""
    idx = np.empty((6, 6), np.int64)
    k = 0
    for i in range(6):
        for j in range(i, 6):
            idx[i, j] = k
            idx[j, i] = k
            k += 1
    return CareWork(
        np.zeros((6, 6)),
        np.zeros((6, 3)),
        np.zeros((6, 6)),
        np.zeros((6, 6)),
        np.zeros((6, 6)),
        np.zeros((3, 6)),
        np.zeros((N_SYM, N_SYM)),
        np.zeros(N_SYM),
        np.zeros((6, 6)),
        np.linalg.inv(I_c),
        idx,
        np.array([q1, q1, q1, q2, q2, q2]),
    )


@inner_jit
def _gain_and_residual(A, B, q_diag, r: float, P, K, F) -> tuple:
    """``K = B'P / r`` and ``F = A'P + PA - r K'K + Q`` (``P S P = r K'K``).

    Returns ``||F||_F`` and the scale ``||T||_F`` of the terms, ``T = |A'P + PA| + |r K'K| + |Q|``
    entry by entry: round-off leaves ``||F||`` at a few ulps of that scale.
    """
    for i in range(3):
        for j in range(6):
            acc = 0.0
            for k in range(6):
                acc += B[k, i] * P[k, j]
            K[i, j] = acc / r
    norm2 = 0.0
    scale2 = 0.0
    for i in range(6):
        for j in range(i, 6):
            acc = 0.0
            for k in range(6):
                acc += A[k, i] * P[k, j] + P[i, k] * A[k, j]
            kk = K[0, i] * K[0, j] + K[1, i] * K[1, j] + K[2, i] * K[2, j]
            v = acc - r * kk
            t = abs(acc) + abs(r * kk)
            if i == j:
                v += q_diag[i]
                t += abs(q_diag[i])
            F[i, j] = v
            F[j, i] = v
            w = 1.0 if i == j else 2.0
            norm2 += w * v * v
            scale2 += w * t * t
    return math.sqrt(norm2), math.sqrt(scale2)


@inner_jit
def solve_lyapunov_sym(Ac, W, X, L, rhs, sym_index) -> bool:
    """Symmetric ``X`` (6x6) with ``Ac' X + X Ac = -W`` (``W`` symmetric), in place; False if singular.

    The equations of the upper triangle, ``sum_k Ac[k,i] X[k,j] + X[i,k] Ac[k,j] = -W[i,j]``
    for ``i <= j``, in the 21 unknowns ``X[p,q]``, ``p <= q`` (``sym_index``); Gaussian
    elimination with partial pivoting on ``L``, ``rhs``.
    """
    n = N_SYM
    for a in range(n):
        for b in range(n):
            L[a, b] = 0.0
    row = 0
    for i in range(6):
        for j in range(i, 6):
            for k in range(6):
                L[row, sym_index[k, j]] += Ac[k, i]
                L[row, sym_index[i, k]] += Ac[k, j]
            rhs[row] = -W[i, j]
            row += 1
    for c in range(n):
        p = c
        big = abs(L[c, c])
        for a in range(c + 1, n):
            v = abs(L[a, c])
            if v > big:
                big = v
                p = a
        if not big > 0.0:  # also catches NaN
            return False
        if p != c:
            for b in range(c, n):
                tmp = L[c, b]
                L[c, b] = L[p, b]
                L[p, b] = tmp
            tmp = rhs[c]
            rhs[c] = rhs[p]
            rhs[p] = tmp
        inv = 1.0 / L[c, c]
        for a in range(c + 1, n):
            f = L[a, c] * inv
            if f != 0.0:
                for b in range(c + 1, n):
                    L[a, b] -= f * L[c, b]
                rhs[a] -= f * rhs[c]
    for c in range(n - 1, -1, -1):
        acc = rhs[c]
        for b in range(c + 1, n):
            acc -= L[c, b] * rhs[b]
        rhs[c] = acc / L[c, c]
    for i in range(6):
        for j in range(6):
            X[i, j] = rhs[sym_index[i, j]]
    return True


@inner_jit
def is_positive_definite(P, chol) -> bool:
    """Whether the symmetric ``P`` (6x6) is positive definite: a Cholesky factorisation into ``chol`` succeeds."""
    for j in range(6):
        d = P[j, j]
        for k in range(j):
            d -= chol[j, k] * chol[j, k]
        if not d > 0.0:  # also catches NaN
            return False
        d = math.sqrt(d)
        chol[j, j] = d
        for i in range(j + 1, 6):
            acc = P[i, j]
            for k in range(j):
                acc -= chol[i, k] * chol[j, k]
            chol[i, j] = acc / d
    return True


@inner_jit
def newton_care(A, B, q_diag, r: float, max_iter: int, tol: float, work) -> tuple:
    """Newton-Kleinman (defect form) for the CARE of ``A`` (6x6), ``B`` (6x3), ``Q = diag(q_diag)``, ``R = r I3``.

    Starts from ``work.P`` (symmetric) and leaves the last iterate there; ``work.K`` is
    its gain ``R^-1 B' P``.

    Parameters
    ----------
    A, B : ndarray
        The pair (``work.A``, ``work.B`` or any other arrays of that shape).
    q_diag : ndarray, shape (6,)
        Diagonal of ``Q`` (> 0).
    r : float
        ``R = r I3`` (> 0).
    max_iter : int
        Most Newton steps (Lyapunov solves).
    tol : float
        Convergence threshold of ``||F(P)||_F / ||Q||_F``.
    work : CareWork

    Returns
    -------
    status : int
        :data:`CARE_OK`, :data:`CARE_NOT_CONVERGED` or :data:`CARE_NOT_STABILISING`.
    steps : int
        Lyapunov solves done.
    """
    P, F, Ac, K = work.P, work.F, work.Ac, work.K
    steps = 0
    while True:
        res, scale = _gain_and_residual(A, B, q_diag, r, P, K, F)
        if not math.isfinite(res):
            return CARE_NOT_STABILISING, steps
        if res <= tol * scale:
            if is_positive_definite(P, work.chol):
                return CARE_OK, steps
            return CARE_NOT_STABILISING, steps
        if steps >= max_iter:
            return CARE_NOT_CONVERGED, steps
        for i in range(6):
            for j in range(6):
                acc = A[i, j]
                for m in range(3):
                    acc -= B[i, m] * K[m, j]
                Ac[i, j] = acc
        # The correction D goes into F itself: the solve reads all of F into its system first.
        if not solve_lyapunov_sym(Ac, F, F, work.L, work.rhs, work.sym_index):
            return CARE_NOT_STABILISING, steps
        for i in range(6):
            for j in range(6):
                P[i, j] += F[i, j]
        steps += 1
        # The first iterate of a stabilising gain is positive definite (Lyapunov); one that
        # is not came from a gain that is not stabilising: stop rather than follow it.
        if steps == 1 and not is_positive_definite(P, work.chol):
            return CARE_NOT_STABILISING, steps


@inner_jit
def _cold_start(A, I_c, q_diag, r: float, work) -> bool:
    """``work.P`` from one Kleinman step of the stabilising gain ``K0 = I_c [a G^-1, M + b I3]``.

    ``A - B K0 = [[0, G], [-a G^-1, -b I3]]`` (``B = [0; I_c^-1]``), Hurwitz for ``a, b > 0``.
    ``a, b`` are those of the LQR of the double integrator ``z'' = v`` with the case's weights
    scaled to this state and inertia, so the start is of the solution's size. Returns False
    if the Lyapunov solve fails.
    """
    # G'G = g^2 I3 with g = (1 + s's)/4 (docs/model.md Conventions).
    g2 = 0.0
    for i in range(3):
        g2 += A[i, 3] * A[i, 3]
    g = math.sqrt(g2)
    jm = (I_c[0, 0] + I_c[1, 1] + I_c[2, 2]) / 3.0
    a = g * math.sqrt(q_diag[0] / r) / jm
    b = math.sqrt(q_diag[3] / (r * jm * jm) + 2.0 * a)
    Ac, K, W = work.Ac, work.K, work.F
    # G^-1 = G' / g^2.
    for i in range(6):
        for j in range(6):
            Ac[i, j] = 0.0
    for i in range(3):
        for j in range(3):
            Ac[i, 3 + j] = A[i, 3 + j]
            Ac[3 + i, j] = -a * A[j, 3 + i] / g2
        Ac[3 + i, 3 + i] = -b
    # K0 = I_c V with V = [a G^-1, M + b I3] (M = A[3:, 3:]).
    for i in range(3):
        for j in range(6):
            acc = 0.0
            for m in range(3):
                if j < 3:
                    v = a * A[j, 3 + m] / g2
                else:
                    v = A[3 + m, j] + (b if m == j - 3 else 0.0)
                acc += I_c[i, m] * v
            K[i, j] = acc
    for i in range(6):
        for j in range(6):
            W[i, j] = r * (K[0, i] * K[0, j] + K[1, i] * K[1, j] + K[2, i] * K[2, j])
        W[i, i] += q_diag[i]
    return solve_lyapunov_sym(Ac, W, work.P, work.L, work.rhs, work.sym_index)


@inner_jit
def sdre_care(
    sigma, omega_e, I_c, q_diag, r: float, P_warm, warm_offset: int, warm: bool, max_iter: int, tol: float, work
) -> tuple:
    """The stabilising CARE solution at the state ``x = [sigma, omega_e]``, in ``work.P``, its gain in ``work.K``.

    ``A(x), B`` from :func:`sdre_cli.core.dynamics.fill_sdc` with the controller's inertia
    ``I_c`` (kg m^2; ``work.I_inv`` its inverse). Newton-Kleinman from the warm start when
    ``warm``: ``P`` row-major in the flat array ``P_warm`` from index ``warm_offset`` (36 entries);
    if that does not converge, or the warm start is not stabilising, from scratch
    (:func:`_cold_start`). Each attempt takes at most ``max_iter`` Newton steps.

    Returns
    -------
    status : int
        :data:`CARE_OK`, or the failure of the last attempt.
    steps : int
        Lyapunov solves done, over both attempts.
    fallback : bool
        Whether the from-scratch solve ran.
    """
    A, B = work.A, work.B
    fill_sdc(sigma, omega_e, I_c, work.I_inv, A, B)
    steps = 0
    if warm:
        P = work.P
        for i in range(6):
            for j in range(6):
                P[i, j] = P_warm[warm_offset + 6 * i + j]
        status, steps = newton_care(A, B, q_diag, r, max_iter, tol, work)
        if status == CARE_OK:
            return status, steps, False
    if not _cold_start(A, I_c, q_diag, r, work):
        return CARE_NOT_STABILISING, steps + 1, True
    status, more = newton_care(A, B, q_diag, r, max_iter, tol, work)
    return status, steps + 1 + more, True


@njit(cache=True)
def care_solve(
    sigma: np.ndarray,
    omega_e: np.ndarray,
    I_c: np.ndarray,
    q1: float,
    q2: float,
    r: float,
    P_warm: np.ndarray,
    warm: bool,
    max_iter: int = MAX_ITER,
    tol: float = RESIDUAL_TOL,
) -> tuple:
    """:func:`sdre_care` with its own buffers, for tests and analysis.

    Returns ``(status, steps, fallback, P (6x6), K (3x6))``, ``K`` in N m per unit of the state.
    """
    work = care_workspace(I_c, q1, q2)
    warm_flat = np.ascontiguousarray(P_warm).reshape(36)
    status, steps, fallback = sdre_care(sigma, omega_e, I_c, work.q_diag, r, warm_flat, 0, warm, max_iter, tol, work)
    return status, steps, fallback, work.P.copy(), work.K.copy()


@njit(cache=True)
def newton_care_solve(
    A: np.ndarray, B: np.ndarray, q_diag: np.ndarray, r: float, P0: np.ndarray, max_iter: int, tol: float
) -> tuple:
    """:func:`newton_care` for any pair ``A`` (6x6), ``B`` (6x3) from ``P0``, with its own buffers (tests).

    Returns ``(status, steps, P, K)``.
    """
    work = care_workspace(np.eye(3), 1.0, 1.0)
    work.P[:, :] = P0
    status, steps = newton_care(A, B, q_diag, r, max_iter, tol, work)
    return status, steps, work.P.copy(), work.K.copy()
