"""External disturbance torques on the truth plant, as model codes.

A disturbance acts on the truth plant only: :func:`disturbance_torque` adds to the
applied control torque in ``I_t omegadot_ib = -S(omega_ib) I_t omega_ib + tau + tau_dist``
(:func:`sdre_cli.core.dynamics.error_dynamics`). The controller never sees it except
through the state, and it counts in neither the effort nor the cost of a run.

The model is chosen by the plant pack's ``disturbance_kind`` code with its
``disturbance_params`` (see :class:`sdre_cli.core.engine.Plant`); the kernel stays
one compiled function for every model (why codes, not functions: see
:mod:`sdre_cli.core.engine`).

Codes
-----
``NO_DISTURBANCE`` (0)
    ``tau_dist = 0``; no parameters. The paper's model.
``GRAVITY_GRADIENT`` (1)
    ``tau_gg = 3 n^2 z_b x (I_t z_b)`` (docs/model.md §M2a), ``z_b = R(sigma) [0, 0, 1]``
    the orbit frame's nadir axis in body components, ``I_t`` the plant's true
    inertia, ``n`` its mean motion; no parameters beyond those of the plant.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from sdre_cli.core.attitude import cross, mrp_rotate, mrp_rotate_jacobian
from sdre_cli.core.dynamics import gyroscopic_jacobian, mat_vec

NO_DISTURBANCE = 0
GRAVITY_GRADIENT = 1

DISTURBANCE_KINDS = {NO_DISTURBANCE: "none", GRAVITY_GRADIENT: "gravity gradient"}
"""Every disturbance code and its name."""


@njit(cache=True, inline="always")
def disturbance_torque(plant, t: float, sigma, omega_e):
    """Disturbance torque on the truth plant at time ``t`` (s) and state ``(sigma, omega_e)``, N m.

    Parameters
    ----------
    plant : Plant
        The truth plant's pack; ``plant.disturbance_kind`` selects the model.
    t : float
        Time (s).
    sigma, omega_e : 3-vectors
        MRP relative to the orbit frame (any set) and ``omega_ob^b`` (rad/s).

    Returns
    -------
    tuple of 3 floats
        Body components (N m); NaN for an unknown code, so that a run with a
        pack the kernel does not know fails instead of running without it.
    """
    if plant.disturbance_kind == NO_DISTURBANCE:
        return (0.0, 0.0, 0.0)
    if plant.disturbance_kind == GRAVITY_GRADIENT:
        return gravity_gradient_torque(sigma, plant.I_t, plant.n)
    return (math.nan, math.nan, math.nan)


@njit(cache=True, inline="always")
def gravity_gradient_torque(sigma, I_t, n: float):
    """Gravity-gradient torque ``3 n^2 z_b x (I_t z_b)`` (N m, body axes; docs/model.md §M2a).

    Parameters
    ----------
    sigma : 3-vector
        MRP of the body relative to the orbit frame (either set: ``R`` is the same).
    I_t : ndarray, shape (3, 3)
        True inertia (kg m^2).
    n : float
        Orbit mean motion (rad/s); ``n^2 = mu / a^3`` on a circular orbit.
    """
    z_b = mrp_rotate(sigma, (0.0, 0.0, 1.0))
    c = cross(z_b, mat_vec(I_t, z_b))
    k = 3.0 * n * n
    return (k * c[0], k * c[1], k * c[2])


@njit(cache=True, no_cpython_wrapper=True, no_cfunc_wrapper=True)
def disturbance_jacobian(plant, sigma, out: np.ndarray, dz: np.ndarray, gyro: np.ndarray) -> None:
    """``d tau_dist / d sigma`` (3x3, N m) of :func:`disturbance_torque` at ``sigma``, into ``out``: for the
    linearisation (:mod:`sdre_cli.core.linear_jit`), which allocates nothing (``dz`` and ``gyro``, 3x3,
    are scratch). Neither model depends on ``omega_e`` or ``t``; NaN for an unknown code, as the torque.

    The gravity gradient's: ``3 n^2 (S(z_b) I_t - S(I_t z_b)) d z_b / d sigma``
    (:func:`~sdre_cli.core.dynamics.gyroscopic_jacobian`, :func:`~sdre_cli.core.attitude.mrp_rotate_jacobian`).
    """
    if plant.disturbance_kind == NO_DISTURBANCE:
        out[:, :] = 0.0
    elif plant.disturbance_kind == GRAVITY_GRADIENT:
        e3 = (0.0, 0.0, 1.0)
        mrp_rotate_jacobian(sigma, e3, dz)
        gyroscopic_jacobian(plant.I_t, mrp_rotate(sigma, e3), gyro)
        k = 3.0 * plant.n * plant.n
        for i in range(3):
            for j in range(3):
                out[i, j] = k * (gyro[i, 0] * dz[0, j] + gyro[i, 1] * dz[1, j] + gyro[i, 2] * dz[2, j])
    else:
        out[:, :] = np.nan
