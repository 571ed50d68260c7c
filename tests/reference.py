"""Readable reference of the model equations, written from docs/model.md in
matrix form. Tests hold the compiled kernel equal to it on random states.
"""

from __future__ import annotations

import numpy as np

PAPER_INERTIA = np.array([[9.8194, -0.0721, -0.2893], [-0.0721, 9.7030, -0.1011], [-0.2893, -0.1011, 9.7309]])


def S(v):
    """Paper eq. 4."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def G(s):
    """Paper eq. 3, as printed: (1/2) ((1 - s's)/2 I + S(s) + s s')."""
    return 0.5 * ((1 - s @ s) / 2 * np.eye(3) + S(s) + np.outer(s, s))


def R(s):
    """Paper eq. 6, as printed."""
    s2 = s @ s
    return np.eye(3) - 4 * (1 - s2) / (1 + s2) ** 2 * S(s) + 8 / (1 + s2) ** 2 * S(s) @ S(s)


def omega_io(n):
    return np.array([0.0, -n, 0.0])


def feedforward(sigma, omega_e, I, n):
    w = R(sigma) @ omega_io(n)
    return S(omega_e) @ I @ w + S(w) @ I @ omega_e + S(w) @ I @ w - I @ S(omega_e) @ w


def torque(K, sigma, omega_e, I, n):
    """Model-notes correction 4."""
    x = np.concatenate([sigma, omega_e])
    return -K @ x + feedforward(sigma, omega_e, I, n)


def plant(sigma, omega_e, tau, I_t, n, tau_dist=np.zeros(3)):
    """Model-notes correction 2, with a disturbance torque: (sigma_dot, omegadot_e)."""
    w = R(sigma) @ omega_io(n)
    omega_ib = omega_e + w
    omegadot_ib = np.linalg.solve(I_t, -S(omega_ib) @ I_t @ omega_ib + tau + tau_dist)
    return G(sigma) @ omega_e, omegadot_ib + S(omega_e) @ w


def shadow(s):
    s2 = s @ s
    return -s / s2 if s2 > 1 else s


def closed_loop(y, table, I_c, I_t, n, q1, q2, r):
    """Derivative of [sigma, omega_e, J, E] with the table controller."""
    sigma, omega_e = y[:3], y[3:6]
    ss = shadow(sigma)
    x = np.concatenate([ss, omega_e])
    K = table.gain(x)
    u = -K @ x
    tau = u + feedforward(ss, omega_e, I_c, n)
    sd, wd = plant(sigma, omega_e, tau, I_t, n)
    Jd = q1 * ss @ ss + q2 * omega_e @ omega_e + r * u @ u
    return np.concatenate([sd, wd, [Jd, np.linalg.norm(tau)]]), tau


def random_mrp(rng, max_norm=1.0):
    v = rng.normal(size=3)
    return v / np.linalg.norm(v) * rng.uniform(0.0, max_norm)


def random_point(rng):
    """A random state and torque to evaluate the equations at: (sigma, omega_e [rad/s], tau [N m])."""
    return random_mrp(rng, 1.0), rng.normal(scale=0.05, size=3), rng.normal(scale=0.01, size=3)


def gravity_gradient(sigma, I_t, n):
    """Gravity-gradient torque 3 n^2 z_b x I_t z_b (docs/model.md §M2a), z_b = R(sigma) [0, 0, 1] (N m)."""
    z_b = R(sigma) @ np.array([0.0, 0.0, 1.0])
    return 3.0 * n**2 * np.cross(z_b, I_t @ z_b)
