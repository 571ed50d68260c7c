"""The closed loop's poles and their figures, and the sampled plant (docs/model.md §M14), compiled.

:func:`eigvals_into` (the 6x6 eigenvalues, Hessenberg QR), :func:`continuous_poles_into` (a sampled
loop's ``z`` as ``s``), :func:`pole_figures` (slowest time constant, least damping) and
:func:`zero_order_hold` (the plant sampled with the hold): the parts of the linearisation
(:mod:`sdre_cli.core.linear_jit`) that do not reach the law, in a module of their own.
"""

from __future__ import annotations

import cmath
import math

import numpy as np
from numba import njit

from sdre_cli.core.jit import inner_jit, kernel_jit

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

_eig_jit = njit(cache=True, no_cpython_wrapper=True, no_cfunc_wrapper=True, error_model="numpy")
"""The eigenvalue routines' decorator: called from compiled code only (no wrappers), and IEEE division
(``error_model="numpy"``: a zero divisor gives inf or NaN, as in LAPACK's Fortran, where numba's
default would raise ``ZeroDivisionError`` out of the linearisation: such a division, met by a non-finite
matrix, ends as NaN eigenvalues)."""

_eig_into_jit = njit(cache=True, _nrt=False, no_cpython_wrapper=True, no_cfunc_wrapper=True, error_model="numpy")
""":data:`_eig_jit` without reference counting (:data:`sdre_cli.core.jit.inner_jit`), for
:func:`eigvals_into`, which allocates nothing."""

_eig_step = njit(inline="always")
"""The steps of :func:`eigvals_into`, each called once: inlined into it (one compile, about 2 s of
CPU less than four functions compiled on their own), its error model theirs."""

HQR_MAX_ITER = 30
"""Most QR iterations per eigenvalue (or pair) of :func:`eigvals_into` (EISPACK's limit; a 6x6 closed
loop takes 2 to 4); then it reports no convergence (NaN eigenvalues)."""


@_eig_step
def _balance(a):
    """``a`` (n x n) scaled in place by a diagonal similarity of powers of 2 (exact: no rounding) until
    each row's and column's off-diagonal 1-norms are within a factor 2 of each other (Parlett and
    Reinsch; the scaling of LAPACK ``dgebal``, without its permutations). The closed loop couples
    rates and attitudes of very different sizes (entries 1e-12 to 0.25): balanced, its QR iteration
    takes half the steps, and it is the form ``dgeev`` works on."""
    n = a.shape[0]
    done = False
    while not done:
        done = True
        for i in range(n):
            c = r = 0.0
            for j in range(n):
                if j != i:
                    c += abs(a[j, i])
                    r += abs(a[i, j])
            if not (0.0 < c < math.inf and 0.0 < r < math.inf):  # nothing to balance, or not finite
                continue
            total = c + r
            f = 1.0
            while c < 0.5 * r:
                f *= 2.0
                c *= 4.0
            while c > 2.0 * r:
                f *= 0.5
                c *= 0.25
            if (c + r) / f < 0.95 * total:
                done = False
                for j in range(n):
                    a[i, j] /= f
                    a[j, i] *= f


@_eig_step
def _hessenberg(a, v):
    """``a`` (n x n) reduced in place to upper Hessenberg form by Householder similarity transforms
    (LAPACK ``dgehd2``'s method; the reflectors are not kept: only the eigenvalues are wanted);
    ``v`` (n) is scratch."""
    n = a.shape[0]
    for k in range(n - 2):
        scale = 0.0
        for i in range(k + 1, n):
            scale = max(scale, abs(a[i, k]))
        if scale == 0.0:
            continue
        norm = 0.0
        for i in range(k + 1, n):
            norm += (a[i, k] / scale) ** 2
        norm = scale * math.sqrt(norm)  # scaled: no overflow or underflow of the squares
        alpha = -math.copysign(norm, a[k + 1, k])
        for i in range(k + 1, n):
            v[i] = a[i, k]
        v[k + 1] -= alpha
        vv = 0.0
        for i in range(k + 1, n):
            vv += v[i] * v[i]
        beta = 2.0 / vv
        for j in range(k, n):  # a = (I - beta v v^T) a, rows k+1..n-1
            d = 0.0
            for i in range(k + 1, n):
                d += v[i] * a[i, j]
            d *= beta
            for i in range(k + 1, n):
                a[i, j] -= d * v[i]
        for i in range(n):  # a = a (I - beta v v^T), columns k+1..n-1
            d = 0.0
            for j in range(k + 1, n):
                d += a[i, j] * v[j]
            d *= beta
            for j in range(k + 1, n):
                a[i, j] -= d * v[j]
        a[k + 1, k] = alpha
        for i in range(k + 2, n):
            a[i, k] = 0.0


@_eig_step
def _hessenberg_qr(a, wr, wi):
    """Eigenvalues ``wr + i wi`` of the upper Hessenberg ``a`` (overwritten): Francis's double-shift
    QR with EISPACK's deflation test and exceptional shifts (``hqr``, as in Press et al., Numerical
    Recipes, 2nd ed., section 11.6). Returns False when an eigenvalue took more than
    :data:`HQR_MAX_ITER` iterations."""
    n = a.shape[0]
    anorm = 0.0
    for i in range(n):
        for j in range(max(i - 1, 0), n):
            anorm += abs(a[i, j])
    nn = n - 1
    t = 0.0  # the exceptional shifts' sum
    x = y = w = p = q = r = z = 0.0
    while nn >= 0:
        its = 0
        while True:
            l = nn  # noqa: E741 - the textbook's name: the active block's first row
            while l >= 1:  # a negligible subdiagonal element splits the matrix
                s = abs(a[l - 1, l - 1]) + abs(a[l, l])
                if s == 0.0:
                    s = anorm
                if abs(a[l, l - 1]) + s == s:
                    a[l, l - 1] = 0.0
                    break
                l -= 1  # noqa: E741
            x = a[nn, nn]
            if l == nn:  # one real root
                wr[nn] = x + t
                wi[nn] = 0.0
                nn -= 1
                break
            y = a[nn - 1, nn - 1]
            w = a[nn, nn - 1] * a[nn - 1, nn]
            if l == nn - 1:  # the 2x2 block's two roots
                p = 0.5 * (y - x)
                q = p * p + w
                z = math.sqrt(abs(q))
                x += t
                if q >= 0.0:
                    z = p + math.copysign(z, p)
                    wr[nn - 1] = wr[nn] = x + z
                    if z != 0.0:
                        wr[nn] = x - w / z
                    wi[nn - 1] = wi[nn] = 0.0
                else:
                    wr[nn - 1] = wr[nn] = x + p
                    wi[nn - 1] = -z
                    wi[nn] = z
                nn -= 2
                break
            if its == HQR_MAX_ITER:
                return False
            if its == 10 or its == 20:  # exceptional shift
                t += x
                for i in range(nn + 1):
                    a[i, i] -= x
                s = abs(a[nn, nn - 1]) + abs(a[nn - 1, nn - 2])
                y = x = 0.75 * s
                w = -0.4375 * s * s
            its += 1
            m = nn - 2
            while m >= l:  # two consecutive small subdiagonal elements: start the bulge at m
                z = a[m, m]
                r = x - z
                s = y - z
                p = (r * s - w) / a[m + 1, m] + a[m, m + 1]
                q = a[m + 1, m + 1] - z - r - s
                r = a[m + 2, m + 1]
                s = abs(p) + abs(q) + abs(r)
                p /= s
                q /= s
                r /= s
                if m == l:
                    break
                u = abs(a[m, m - 1]) * (abs(q) + abs(r))
                v = abs(p) * (abs(a[m - 1, m - 1]) + abs(z) + abs(a[m + 1, m + 1]))
                if u + v == v:
                    break
                m -= 1
            for i in range(m + 2, nn + 1):
                a[i, i - 2] = 0.0
                if i != m + 2:
                    a[i, i - 3] = 0.0
            for k in range(m, nn):  # the double-shift QR step on rows and columns l..nn
                if k != m:
                    p = a[k, k - 1]
                    q = a[k + 1, k - 1]
                    r = a[k + 2, k - 1] if k != nn - 1 else 0.0
                    x = abs(p) + abs(q) + abs(r)
                    if x != 0.0:
                        p /= x
                        q /= x
                        r /= x
                s = math.copysign(math.sqrt(p * p + q * q + r * r), p)
                if s == 0.0:
                    continue
                if k == m:
                    if l != m:
                        a[k, k - 1] = -a[k, k - 1]
                else:
                    a[k, k - 1] = -s * x
                p += s
                x = p / s
                y = q / s
                z = r / s
                q /= p
                r /= p
                for j in range(k, nn + 1):
                    p = a[k, j] + q * a[k + 1, j]
                    if k != nn - 1:
                        p += r * a[k + 2, j]
                        a[k + 2, j] -= p * z
                    a[k + 1, j] -= p * y
                    a[k, j] -= p * x
                for i in range(l, min(nn, k + 3) + 1):
                    p = x * a[i, k] + y * a[i, k + 1]
                    if k != nn - 1:
                        p += z * a[i, k + 2]
                        a[i, k + 2] -= p * r
                    a[i, k + 1] -= p * q
                    a[i, k] -= p
    return True


@_eig_into_jit
def eigvals_into(M, a, v, wr, wi, w):
    """Eigenvalues (complex, in no particular order) of the real square matrix ``M`` (n x n) into
    ``w`` (n, complex): balanced (:func:`_balance`), reduced to Hessenberg form by Householder's
    reflections (:func:`_hessenberg`) and Francis's double-shift QR (:func:`_hessenberg_qr`): the steps
    of LAPACK's ``dgeev`` (which ``np.linalg.eigvals`` calls), all backward stable; NaN when the QR
    iteration does not converge. ``a`` (n x n), ``v``, ``wr`` and ``wi`` (n) are scratch, so that the
    per-run linearisation allocates nothing here (:func:`real_eigvals` allocates them).

    Compiled here rather than LAPACK's for the small matrices of the per-run linearisation:
    ``dgeev`` of a 6x6 cost about 5 us, most of it in the general code's overheads (balancing,
    blocked reflectors, scaled norms)."""
    n = M.shape[0]
    for i in range(n):  # a loop: an array assigned to a slice is copied first (an allocation)
        for j in range(n):
            a[i, j] = M[i, j]
    _balance(a)
    _hessenberg(a, v)
    ok = _hessenberg_qr(a, wr, wi)
    for i in range(n):
        w[i] = complex(wr[i], wi[i]) if ok else complex(np.nan, np.nan)


@_eig_jit
def real_eigvals(M):
    """Eigenvalues (complex, shape (n,), in no particular order) of the real square matrix ``M``
    (:func:`eigvals_into`, its buffers allocated)."""
    n = M.shape[0]
    w = np.empty(n, np.complex128)
    eigvals_into(M, np.empty((n, n)), np.empty(n), np.empty(n), np.empty(n), w)
    return w


ZOH_WORK = 8
"""Matrices of :func:`zero_order_hold_into`'s scratch ``work``, each ``(n + m) x (n + m)``."""


@njit(cache=True)
def zero_order_hold(A, B, period_s):
    """The plant ``(A, B)`` sampled with a zero-order hold of ``period_s`` (s): ``(Ad, Bd)``
    (:func:`zero_order_hold_into`, its buffers allocated)."""
    n, m = B.shape
    Ad, Bd = np.empty((n, n)), np.empty((n, m))
    zero_order_hold_into(A, B, period_s, Ad, Bd, np.empty((ZOH_WORK, n + m, n + m)))
    return Ad, Bd


@inner_jit
def _matmul(a, b, out):
    """``a @ b`` into ``out`` (square, all the same size; ``out`` neither of them)."""
    N = a.shape[0]
    for i in range(N):
        for j in range(N):
            acc = 0.0
            for k in range(N):
                acc += a[i, k] * b[k, j]
            out[i, j] = acc


@inner_jit
def _combine(out, c2, M2, c4, M4, c6, M6, c0):
    """``out += c2 M2 + c4 M4 + c6 M6 + c0 I`` (a term of the Pade approximant)."""
    N = out.shape[0]
    for i in range(N):
        for j in range(N):
            out[i, j] += c2 * M2[i, j] + c4 * M4[i, j] + c6 * M6[i, j] + (c0 if i == j else 0.0)


@inner_jit
def solve_into(P, Q, X):
    """``P^-1 Q`` into ``X`` (``P`` n x n; ``Q`` and ``X`` n x k) by Gaussian elimination with partial
    pivoting (LAPACK ``dgesv``'s method), ``P`` and ``Q`` overwritten; False, and ``X`` undefined,
    when a pivot is 0 (``P`` singular; a NaN entry gives NaN in ``X``). The one elimination of the linearisation:
    the hold's Pade quotient here, the chord step of :mod:`sdre_cli.core.linear_jit`."""
    N, K = P.shape[0], Q.shape[1]
    for c in range(N):
        p = c
        for i in range(c + 1, N):
            if abs(P[i, c]) > abs(P[p, c]):
                p = i
        if not P[p, c] != 0.0:
            return False
        if p != c:
            for j in range(N):
                P[c, j], P[p, j] = P[p, j], P[c, j]
            for j in range(K):
                Q[c, j], Q[p, j] = Q[p, j], Q[c, j]
        for i in range(c + 1, N):
            f = P[i, c] / P[c, c]
            for j in range(c + 1, N):
                P[i, j] -= f * P[c, j]
            for j in range(K):
                Q[i, j] -= f * Q[c, j]
    for j in range(K):
        for i in range(N - 1, -1, -1):
            acc = Q[i, j]
            for k in range(i + 1, N):
                acc -= P[i, k] * X[k, j]
            X[i, j] = acc / P[i, i]
    return True


@inner_jit
def zero_order_hold_into(A, B, period_s, Ad, Bd, work):
    """The plant ``(A, B)`` (n x n, n x m) sampled with a zero-order hold of ``period_s`` (s), into
    ``Ad`` and ``Bd``; ``work`` (:data:`ZOH_WORK`, n + m, n + m) is scratch, so that the per-run
    linearisation allocates nothing here.

    ``expm([[A, B], [0, 0]] T) = [[Ad, Bd], [0, I]]`` (Van Loan), the exponential by scaling and
    squaring of the degree-13 Pade approximant (Higham 2005, the method of ``scipy.linalg.expm``
    without its lower degrees for small norms: backward error at the unit roundoff either way).
    """
    n, m = B.shape
    N = n + m
    M, M2, M4, M6, U, V, T, E = work[0], work[1], work[2], work[3], work[4], work[5], work[6], work[7]
    for i in range(N):
        for j in range(N):
            M[i, j] = 0.0 if i >= n else A[i, j] * period_s if j < n else B[i, j - n] * period_s
    norm1 = 0.0
    finite = True
    for j in range(N):
        col = 0.0
        for i in range(N):
            col += abs(M[i, j])
        finite = finite and math.isfinite(col)  # max() would pass over a NaN
        norm1 = max(norm1, col)
    if not finite:  # no exponential to scale: NaN, as LAPACK's solve would not give one
        Ad[:, :] = np.nan
        Bd[:, :] = np.nan
        return
    s = 0
    if norm1 > _THETA13:
        s = int(math.ceil(math.log2(norm1 / _THETA13)))
    scale = 2.0**s
    for i in range(N):
        for j in range(N):
            M[i, j] /= scale
    b = _PADE13
    _matmul(M, M, M2)
    _matmul(M2, M2, M4)
    _matmul(M4, M2, M6)
    # U = M (M6 (b13 M6 + b11 M4 + b9 M2) + b7 M6 + b5 M4 + b3 M2 + b1 I), into T
    E[:, :] = 0.0
    _combine(E, b[9], M2, b[11], M4, b[13], M6, 0.0)
    _matmul(M6, E, V)
    _combine(V, b[3], M2, b[5], M4, b[7], M6, b[1])
    _matmul(M, V, T)
    # V = M6 (b12 M6 + b10 M4 + b8 M2) + b6 M6 + b4 M4 + b2 M2 + b0 I
    E[:, :] = 0.0
    _combine(E, b[8], M2, b[10], M4, b[12], M6, 0.0)
    _matmul(M6, E, V)
    _combine(V, b[2], M2, b[4], M4, b[6], M6, b[0])
    for i in range(N):  # (V - U) E = V + U, in M2 and M4 (no longer needed)
        for j in range(N):
            M2[i, j] = V[i, j] - T[i, j]
            M4[i, j] = V[i, j] + T[i, j]
    if not solve_into(M2, M4, E):  # the Pade denominator of a finite matrix is not singular: never met
        Ad[:, :] = np.nan
        Bd[:, :] = np.nan
        return
    for _ in range(s):  # squaring: E = E E
        _matmul(E, E, U)
        for i in range(N):
            for j in range(N):
                E[i, j] = U[i, j]
    for i in range(n):
        for j in range(n):
            Ad[i, j] = E[i, j]
        for j in range(m):
            Bd[i, j] = E[i, n + j]


@kernel_jit
def continuous_poles_into(p, period_s, s):
    """Poles as ``s`` (1/s), into ``s`` (complex, the size of ``p``): ``p`` itself when ``period_s`` is 0
    (continuous), else a sampled loop's ``z`` mapped by ``s = ln(z) / T`` (principal branch; ``z = 0``
    gives ``s = -inf``)."""
    for i in range(p.size):
        s[i] = p[i] if period_s == 0.0 else cmath.log(p[i]) / period_s


@njit(cache=True)
def continuous_poles(p, period_s):
    """:func:`continuous_poles_into` into a new array."""
    s = np.empty(p.size, np.complex128)
    continuous_poles_into(p, period_s, s)
    return s


@kernel_jit
def pole_figures(s):
    """Slowest time constant (s) and least damping ratio of closed-loop poles ``s`` (1/s, complex).

    The time constant of a pole is ``-1 / Re s``; ``inf`` when some pole has ``Re s >= 0`` (the
    loop is not asymptotically stable). The damping ratio is ``-Re s / |s|`` (1 for a real stable
    pole, negative for an unstable one; a pole at ``s = -inf``, a sampled loop's ``z = 0``, has 1).
    Both are NaN when a pole's real part is NaN (the eigenvalue iteration did not converge).
    """
    slowest = 0.0
    zeta = np.inf
    for i in range(s.size):
        re = s[i].real
        if math.isnan(re):  # an unconverged eigenvalue solve (z = 0 gives -inf, not NaN): no figures
            return np.nan, np.nan
        if re >= 0.0:
            slowest = np.inf
        elif slowest < np.inf:
            slowest = max(slowest, -1.0 / re)
        mag = abs(s[i])
        z = 1.0 if math.isinf(mag) else -re / mag if mag > 0.0 else 0.0
        zeta = min(zeta, z)
    return slowest, zeta
