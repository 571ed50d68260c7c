"""Physical validity of inertia tensors."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from sdre_cli.errors import InertiaError

_REL_TOL = 1e-12


@njit(cache=True)
def _figures(I: np.ndarray) -> tuple:
    # What inertia_problem judges, in one compiled call (numpy's dozen small calls cost a
    # Monte Carlo run 50 us): finite?, largest |I - I'|, largest |I_ij|, ascending moments.
    scale = 0.0
    asym = 0.0
    for i in range(3):
        for j in range(3):
            if not math.isfinite(I[i, j]):
                return False, 0.0, 0.0, 0.0, 0.0, 0.0
            scale = max(scale, abs(I[i, j]))
            asym = max(asym, abs(I[i, j] - I[j, i]))
    m = np.linalg.eigvalsh(I)
    return True, asym, scale, m[0], m[1], m[2]


def inertia_problem(I: np.ndarray, compiled: bool = True) -> str | None:
    """Say why ``I`` (kg m^2) is not a physical inertia tensor, or ``None`` if it is.

    A physical tensor is symmetric, positive definite, and its principal
    moments satisfy the triangle inequality ``I_i + I_j >= I_k``. ``compiled=False`` runs the
    same check interpreted (numba's ``py_func``): for a one-off check, such as a config load,
    that should not wait for the compiled code to load from numba's cache (about 0.5 s, once).
    """
    I = np.ascontiguousarray(I, dtype=float)
    if I.shape != (3, 3):
        return f"must be a 3x3 matrix, got shape {I.shape}"
    finite, asym, scale, m0, m1, m2 = (_figures if compiled else _figures.py_func)(I)
    if not finite:
        return "has non-finite entries"
    if asym > _REL_TOL * (scale or 1.0):
        return "is not symmetric"
    if m0 <= 0.0:
        moments = np.array2string(np.array([m0, m1, m2]), precision=4)
        return f"is not positive definite (principal moments {moments} kg m^2)"
    if m0 + m1 < m2 * (1.0 - _REL_TOL):
        return f"breaks the triangle inequality of principal moments ({m0:.4g} + {m1:.4g} < {m2:.4g} kg m^2)"
    return None


def is_physical(I: np.ndarray) -> bool:
    """True when ``I`` is a physical inertia tensor (see :func:`inertia_problem`)."""
    return inertia_problem(I) is None


def check_inertia(I: np.ndarray, what: str = "inertia") -> np.ndarray:
    """Return ``I`` as a float array, or raise :class:`InertiaError` naming ``what``."""
    problem = inertia_problem(I)
    if problem is not None:
        raise InertiaError(f"{what}: {problem}")
    return np.asarray(I, dtype=float)


@njit(cache=True)
def rotated_inertia(V: np.ndarray, moments: np.ndarray, axis: np.ndarray, angle_rad: float) -> np.ndarray:
    """``(D V) diag(moments) (D V)'``, symmetrised (kg m^2): principal axes ``V`` (columns) turned by
    the rotation ``D`` about ``axis`` (normalised here) by ``angle_rad`` (Rodrigues' formula).

    The principal dispersion of :mod:`sdre_cli.study.dispersion`, compiled: in numpy its dozen
    3x3 products cost a Monte Carlo run about 100 us.
    """
    norm = math.sqrt(axis[0] ** 2 + axis[1] ** 2 + axis[2] ** 2)
    a = axis / norm
    K = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    D = np.eye(3) + math.sin(angle_rad) * K + (1.0 - math.cos(angle_rad)) * (K @ K)
    W = D @ V
    I = (W * moments) @ W.T
    return 0.5 * (I + I.T)
