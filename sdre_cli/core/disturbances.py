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

The gravity-gradient torque ``3 n^2 o_3 x I_t o_3`` (``o_3`` the nadir axis in
body components) is the next model; it needs no parameters beyond the plant's
``I_t`` and ``n``.
"""

from __future__ import annotations

import math

from numba import njit

NO_DISTURBANCE = 0

DISTURBANCE_KINDS = {NO_DISTURBANCE: "none"}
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
    return (math.nan, math.nan, math.nan)
