"""Physical validity of inertia tensors."""

from __future__ import annotations

import numpy as np

from sdre_cli.errors import InertiaError

_REL_TOL = 1e-12


def inertia_problem(I: np.ndarray) -> str | None:
    """Say why ``I`` (kg m^2) is not a physical inertia tensor, or ``None`` if it is.

    A physical tensor is symmetric, positive definite, and its principal
    moments satisfy the triangle inequality ``I_i + I_j >= I_k``.
    """
    I = np.asarray(I, dtype=float)
    if I.shape != (3, 3):
        return f"must be a 3x3 matrix, got shape {I.shape}"
    if not np.all(np.isfinite(I)):
        return "has non-finite entries"
    scale = float(np.max(np.abs(I))) or 1.0
    if np.max(np.abs(I - I.T)) > _REL_TOL * scale:
        return "is not symmetric"
    moments = np.linalg.eigvalsh(I)
    if moments[0] <= 0.0:
        return f"is not positive definite (principal moments {np.array2string(moments, precision=4)} kg m^2)"
    if moments[0] + moments[1] < moments[2] * (1.0 - _REL_TOL):
        return (
            "breaks the triangle inequality of principal moments "
            f"({moments[0]:.4g} + {moments[1]:.4g} < {moments[2]:.4g} kg m^2)"
        )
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
