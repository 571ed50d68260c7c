"""The linearisation's analytic plant and feedforward Jacobians (docs/model.md §M14) against finite
differences of the model written again in numpy (``reference.py``).

``plant_jacobians.state_jacobians`` writes ``d/dx`` of the truth plant at zero torque (rows 0-5) and of
the feedforward (rows 6-8) at ``x = [sigma, 0]`` (every equilibrium has ``omega_e = 0``) from the
derivatives of the MRP rotation, the gyroscopic term and the gravity gradient. The reference here is
central differences of steps ``h`` and ``h/2``, extrapolated (an ``O(h^4)`` error), of
``reference.plant`` and ``reference.feedforward``, which share no code with the kernel.
"""

import numpy as np
import pytest
import reference as ref
from numba import njit

from sdre_cli.core.disturbances import GRAVITY_GRADIENT, NO_DISTURBANCE
from sdre_cli.core.engine import make_plant
from sdre_cli.core.plant_jacobians import state_jacobians


@njit
def _jacobians(plant, I_c, n, x):
    return state_jacobians(plant, I_c, n, x)  # a helper without a Python wrapper of its own


def _reference(x, I_c, I_t, n, gg):
    def rows(p):
        dist = ref.gravity_gradient(p[:3], I_t, n) if gg else np.zeros(3)
        sd, wd = ref.plant(p[:3], p[3:], np.zeros(3), I_t, n, dist)
        return np.concatenate([sd, wd, ref.feedforward(p[:3], p[3:], I_c, n)])

    h = 1e-3
    cols = []
    for k in range(6):
        e = np.zeros(6)
        e[k] = h
        d1 = (rows(x + e) - rows(x - e)) / (2 * h)
        d2 = (rows(x + e / 2) - rows(x - e / 2)) / h
        cols.append((4 * d2 - d1) / 3)
    return np.column_stack(cols)


@pytest.mark.parametrize("gg", [False, True])
@pytest.mark.parametrize("sigma", [(0.0, 0.0, 0.0), (2.1e-5, 4e-15, -1.9e-5), (0.3, -0.2, 0.1), (-0.5, 0.4, 0.6)])
def test_analytic_jacobians_match_finite_differences(sigma, gg):
    rng = np.random.default_rng(7)
    I_c = np.array([[9.8194, -0.0721, -0.2893], [-0.0721, 9.7030, -0.1011], [-0.2893, -0.1011, 9.7309]])
    Q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    I_t = Q @ np.diag([8.0, 10.5, 12.0]) @ Q.T
    n = 1.0634e-3
    x = np.array([*sigma, 0.0, 0.0, 0.0])
    plant = make_plant(I_t, n, GRAVITY_GRADIENT if gg else NO_DISTURBANCE)
    got = _jacobians(plant, I_c, n, x)
    want = _reference(x, I_c, I_t, n, gg)
    assert np.all(got[:3, :3] == 0.0)  # sigma_dot = G(sigma) omega_e: no sigma dependence at omega_e = 0
    for rows in (slice(0, 3), slice(3, 6), slice(6, 9)):
        for cols in (slice(0, 3), slice(3, 6)):
            scale = np.max(np.abs(want[rows, cols]))
            if scale == 0.0:
                continue
            assert np.max(np.abs(got[rows, cols] - want[rows, cols])) <= 1e-9 * scale, (rows, cols)
