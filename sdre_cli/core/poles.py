"""The closed loop's poles and their figures, and the sampled plant (docs/model.md §M14), compiled.

:func:`real_eigvals` (the 6x6 eigenvalues, LAPACK ``dgeev``), :func:`continuous_poles` (a sampled
loop's ``z`` as ``s``), :func:`pole_figures` (slowest time constant, least damping) and
:func:`zero_order_hold` (the plant sampled with the hold): the parts of the linearisation
(:mod:`sdre_cli.core.linear_jit`) that do not reach the law, in a module of their own.
"""

from __future__ import annotations

import cmath
import math

import numpy as np
from numba import njit, types

# Pade approximant of degree 13 of exp (Higham 2005, Table 2.3 and eq. 2.3), with its scaling bound.
_PADE13 = (
    64764752532480000.0,
    32382376266240000.0,
    7771770303897600.0,
    1187353796428800.0,
    129060195264000.0,
    10559470521600.0,
    670442572800.0,
    33522128640.0,
    1323241920.0,
    40840800.0,
    960960.0,
    16380.0,
    182.0,
    1.0,
)
_THETA13 = 5.371920351148152

_RGEEV = types.ExternalFunction(
    "numba_ez_rgeev",
    types.intc(
        types.char,  # kind: "d"
        types.char,  # jobvl
        types.char,  # jobvr
        types.intp,  # n
        types.CPointer(types.float64),  # a (Fortran order)
        types.intp,  # lda
        types.CPointer(types.float64),  # wr
        types.CPointer(types.float64),  # wi
        types.CPointer(types.float64),  # vl
        types.intp,  # ldvl
        types.CPointer(types.float64),  # vr
        types.intp,  # ldvr
    ),
)
"""LAPACK ``dgeev`` on a real matrix, as numba's own ``np.linalg.eigvals`` calls it (its C helper of
that name, with the workspace query): numba's ``eigvals`` of a real matrix refuses complex
eigenvalues, and the complex ``zgeev`` it takes instead costs twice as much. A symbol, not an
address: the compiled function stays cacheable."""


@njit(cache=True, no_cpython_wrapper=True, no_cfunc_wrapper=True)
def real_eigvals(M):
    """Eigenvalues (complex, shape (n,)) of the real square matrix ``M``: LAPACK ``dgeev``, as numpy's
    ``np.linalg.eigvals`` of a real matrix; NaN when it fails to converge."""
    n = M.shape[0]
    a = np.ascontiguousarray(M.T)  # M in Fortran order
    wr = np.empty(n)
    wi = np.empty(n)
    v = np.empty(1)  # the eigenvectors are not referenced
    info = _RGEEV(ord("d"), ord("N"), ord("N"), n, a.ctypes, n, wr.ctypes, wi.ctypes, v.ctypes, 1, v.ctypes, 1)
    w = np.empty(n, np.complex128)
    for i in range(n):
        w[i] = complex(wr[i], wi[i]) if info == 0 else complex(np.nan, np.nan)
    if a.size + v.size == 0:  # keeps a and v alive over the call (.ctypes does not)
        w[:] = 0.0
    return w


@njit(cache=True)
def zero_order_hold(A, B, period_s):
    """The plant ``(A, B)`` sampled with a zero-order hold of ``period_s`` (s): ``(Ad, Bd)``.

    ``expm([[A, B], [0, 0]] T) = [[Ad, Bd], [0, I]]`` (Van Loan), the exponential by scaling and
    squaring of the degree-13 Pade approximant (Higham 2005, the method of ``scipy.linalg.expm``
    without its lower degrees for small norms: backward error at the unit roundoff either way).
    """
    n, m = B.shape
    N = n + m
    M = np.zeros((N, N))
    M[:n, :n] = A * period_s
    M[:n, n:] = B * period_s
    norm1 = 0.0
    for j in range(N):
        norm1 = max(norm1, np.sum(np.abs(M[:, j])))
    s = 0
    if norm1 > _THETA13:
        s = int(math.ceil(math.log2(norm1 / _THETA13)))
    M = M / 2.0**s
    b = _PADE13
    eye = np.eye(N)
    M2 = M @ M
    M4 = M2 @ M2
    M6 = M4 @ M2
    U = M @ (M6 @ (b[13] * M6 + b[11] * M4 + b[9] * M2) + b[7] * M6 + b[5] * M4 + b[3] * M2 + b[1] * eye)
    V = M6 @ (b[12] * M6 + b[10] * M4 + b[8] * M2) + b[6] * M6 + b[4] * M4 + b[2] * M2 + b[0] * eye
    E = np.ascontiguousarray(np.linalg.solve(V - U, V + U))
    for _ in range(s):
        E = E @ E
    return E[:n, :n].copy(), E[:n, n:].copy()


@njit(cache=True)
def continuous_poles(p, period_s):
    """Poles as ``s`` (1/s): ``p`` itself when ``period_s`` is 0 (continuous), else a sampled loop's
    ``z`` mapped by ``s = ln(z) / T`` (principal branch; ``z = 0`` gives ``s = -inf``)."""
    if period_s == 0.0:
        return p.copy()
    s = np.empty(p.size, np.complex128)
    for i in range(p.size):
        s[i] = cmath.log(p[i]) / period_s
    return s


@njit(cache=True)
def pole_figures(s):
    """Slowest time constant (s) and least damping ratio of closed-loop poles ``s`` (1/s, complex).

    The time constant of a pole is ``-1 / Re s``; ``inf`` when some pole has ``Re s >= 0`` (the
    loop is not asymptotically stable). The damping ratio is ``-Re s / |s|`` (1 for a real stable
    pole, negative for an unstable one; a pole at ``s = -inf``, a sampled loop's ``z = 0``, has 1).
    """
    slowest = 0.0
    zeta = np.inf
    for i in range(s.size):
        re = s[i].real
        if re >= 0.0:
            slowest = np.inf
        elif slowest < np.inf:
            slowest = max(slowest, -1.0 / re)
        mag = abs(s[i])
        z = 1.0 if math.isinf(mag) else -re / mag if mag > 0.0 else 0.0
        zeta = min(zeta, z)
    return slowest, zeta
