"""The truth plant's and the feedforward's Jacobians at an equilibrium, analytic (docs/model.md §M14).

:func:`state_jacobians`, for the linearisation (:mod:`sdre_cli.core.linear_jit`): the derivatives
of :func:`sdre_cli.core.dynamics.error_dynamics` (with the plant's disturbance) and of
:func:`sdre_cli.core.dynamics.feedforward_torque` at ``omega_e = 0``, where every equilibrium is,
written from those of the MRP rotation (:func:`~sdre_cli.core.attitude.mrp_rotate_jacobian`), the
gyroscopic term (:func:`~sdre_cli.core.dynamics.gyroscopic_jacobian`) and the disturbance
(:func:`~sdre_cli.core.disturbances.disturbance_jacobian`). ``tests/test_state_jacobians.py`` holds
them to finite differences of the model written again in numpy. Those three parts are compiled on
their own (called, not ``inline="always"``): numba's inlining of their seven call sites cost the
cold compile 2 s of CPU more than compiling each once (LLVM still inlines them).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from sdre_cli.core.attitude import mrp_kinematics, mrp_rotate_jacobian
from sdre_cli.core.disturbances import disturbance_jacobian
from sdre_cli.core.dynamics import gyroscopic_jacobian, mat_vec, orbit_rate_body
from sdre_cli.core.jit import inner_jit


@njit(cache=True, no_cpython_wrapper=True, no_cfunc_wrapper=True)
def state_jacobians(plant, I_c, n, x):
    """:func:`state_jacobians_into` into a new array (9, 6)."""
    J = np.empty((9, 6))
    state_jacobians_into(plant, I_c, n, x, J, np.empty((5, 3, 3)))
    return J


@inner_jit
def state_jacobians_into(plant, I_c, n, x, J, work):
    """``d/dx`` (9, 6, into ``J``) at ``x = [sigma, 0]`` (``omega_e = 0``, as at every equilibrium) of the plant at
    zero torque (rows 0-5, ``A``) and of the feedforward (rows 6-8, N m; the torque law's terms but
    the gain's, :func:`feedforward_torque` with the controller's inertia ``I_c`` and mean motion ``n``),
    analytic (docs/model.md §M14): with ``w = R(sigma) [0, -n, 0]``, ``W = dw/dsigma``
    (:func:`mrp_rotate_jacobian`), ``Gam(I, u) = d(u x I u)/du`` (:func:`gyroscopic_jacobian`) and
    ``T = dtau_dist/dsigma`` (:func:`disturbance_jacobian`),

    - ``d sigma_dot/dsigma = 0``, ``d sigma_dot/domega_e = G(sigma)`` (``sigma_dot = G omega_e``);
    - ``d omegadot_e/dsigma = I_t^-1 (T - Gam(I_t, w) W)``,
      ``d omegadot_e/domega_e = -I_t^-1 Gam(I_t, w) - S(w)``;
    - ``d ff/dsigma = Gam(I_c, w) W`` (the one term without ``omega_e``, ``S(w) I_c w``),
      ``d ff/domega_e = -S(I_c w) + S(w) I_c + I_c S(w)``.

    ``work`` (5, 3, 3) is scratch: the per-run linearisation allocates nothing here. Neither function
    reaches the law, so this is compiled on its own, once (:mod:`sdre_cli.core.linear_jit`)."""
    J[:, :] = 0.0
    sigma = (x[0], x[1], x[2])
    W, gam, T = work[0], work[1], work[2]
    # The plant, with its own mean motion.
    w = orbit_rate_body(sigma, plant.n)
    mrp_rotate_jacobian(sigma, (0.0, -plant.n, 0.0), W)
    gyroscopic_jacobian(plant.I_t, w, gam)
    disturbance_jacobian(plant, sigma, T, work[3], work[4])
    Ti = plant.I_t_inv
    for j in range(3):
        g = mrp_kinematics(sigma, (1.0 if j == 0 else 0.0, 1.0 if j == 1 else 0.0, 1.0 if j == 2 else 0.0))
        for i in range(3):
            J[i, 3 + j] = g[i]
    for i in range(3):
        for j in range(3):
            P = (
                T[0, j] - gam[0, 0] * W[0, j] - gam[0, 1] * W[1, j] - gam[0, 2] * W[2, j],
                T[1, j] - gam[1, 0] * W[0, j] - gam[1, 1] * W[1, j] - gam[1, 2] * W[2, j],
                T[2, j] - gam[2, 0] * W[0, j] - gam[2, 1] * W[1, j] - gam[2, 2] * W[2, j],
            )
            J[3 + i, j] = Ti[i, 0] * P[0] + Ti[i, 1] * P[1] + Ti[i, 2] * P[2]
            J[3 + i, 3 + j] = -(Ti[i, 0] * gam[0, j] + Ti[i, 1] * gam[1, j] + Ti[i, 2] * gam[2, j])
    Sw = ((0.0, -w[2], w[1]), (w[2], 0.0, -w[0]), (-w[1], w[0], 0.0))
    for i in range(3):
        for j in range(3):
            J[3 + i, 3 + j] -= Sw[i][j]
    # The feedforward, with the law's.
    w = orbit_rate_body(sigma, n)
    mrp_rotate_jacobian(sigma, (0.0, -n, 0.0), W)
    gyroscopic_jacobian(I_c, w, gam)
    Iw = mat_vec(I_c, w)
    Sw = ((0.0, -w[2], w[1]), (w[2], 0.0, -w[0]), (-w[1], w[0], 0.0))
    SIw = ((0.0, -Iw[2], Iw[1]), (Iw[2], 0.0, -Iw[0]), (-Iw[1], Iw[0], 0.0))
    for i in range(3):
        for j in range(3):
            J[6 + i, j] = gam[i, 0] * W[0, j] + gam[i, 1] * W[1, j] + gam[i, 2] * W[2, j]
            acc = -SIw[i][j]
            for k in range(3):
                acc += Sw[i][k] * I_c[k, j] + I_c[i, k] * Sw[k][j]
            J[6 + i, 3 + j] = acc
