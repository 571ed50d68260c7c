"""Attitude kinematics with Modified Rodrigues Parameters (MRP).

Conventions (see ``docs/model.md``):

- ``sigma`` is the MRP of the body frame ``b`` relative to the orbit frame ``o``.
- ``R(sigma) = C_bo`` is the *passive* direction cosine matrix: it maps
  orbit-frame components into body-frame components (paper eqs. 5-6).
- ``S(v)`` is the cross-product matrix, ``S(v) w = v x w`` (paper eq. 4).
- Quaternions are scalar-last ``[q1, q2, q3, q4]`` (as in scipy), describing
  the same rotation as ``sigma = q[:3] / (1 + q4)``.
- 3-2-1 Euler angles are ``(psi, theta, phi)`` = (yaw about z, pitch about y,
  roll about x), in rad, with ``C_bo = R1(phi) R2(theta) R3(psi)``.

The functions used inside the integrator are compiled with numba; they are
plain Python callables too.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, inline="always")
def cross(a, b):
    """Cross product ``a x b`` of two 3-vectors (arrays or tuples), as a tuple."""
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


@njit(cache=True)
def skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrix ``S(v)`` with ``S(v) w = v x w`` (paper eq. 4)."""
    out = np.zeros((3, 3))
    out[0, 1] = -v[2]
    out[0, 2] = v[1]
    out[1, 0] = v[2]
    out[1, 2] = -v[0]
    out[2, 0] = -v[1]
    out[2, 1] = v[0]
    return out


@njit(cache=True, inline="always")
def mrp_kinematics(sigma, omega):
    """MRP rate ``sigma_dot = G(sigma) omega`` (paper eqs. 2-3), as a tuple (1/s).

    ``G = ((1 - s's) I + 2 S(s) + 2 s s') / 4``, so
    ``G omega = ((1 - s's) omega + 2 s x omega + 2 s (s' omega)) / 4``.
    ``G' G = ((1 + s's)/4)^2 I``: ``G`` is never singular.

    Parameters
    ----------
    sigma : 3-vector
        MRP (dimensionless).
    omega : 3-vector
        Angular velocity of the frame whose attitude ``sigma`` is (rad/s).
    """
    s2 = sigma[0] * sigma[0] + sigma[1] * sigma[1] + sigma[2] * sigma[2]
    sw = sigma[0] * omega[0] + sigma[1] * omega[1] + sigma[2] * omega[2]
    c = cross(sigma, omega)
    return (
        0.25 * ((1.0 - s2) * omega[0] + 2.0 * c[0] + 2.0 * sigma[0] * sw),
        0.25 * ((1.0 - s2) * omega[1] + 2.0 * c[1] + 2.0 * sigma[1] * sw),
        0.25 * ((1.0 - s2) * omega[2] + 2.0 * c[2] + 2.0 * sigma[2] * sw),
    )


@njit(cache=True, inline="always")
def mrp_rotate(sigma, v):
    """Body-frame components ``R(sigma) v`` of a vector ``v`` given in the reference frame.

    Paper eq. 6 applied to a vector:
    ``R v = v - 4 (1 - s's) / (1 + s's)^2 s x v + 8 / (1 + s's)^2 s x (s x v)``.
    Returns a tuple.
    """
    s2 = sigma[0] * sigma[0] + sigma[1] * sigma[1] + sigma[2] * sigma[2]
    d = (1.0 + s2) * (1.0 + s2)
    a = 4.0 * (1.0 - s2) / d
    b = 8.0 / d
    sv = cross(sigma, v)
    ssv = cross(sigma, sv)
    return (v[0] - a * sv[0] + b * ssv[0], v[1] - a * sv[1] + b * ssv[1], v[2] - a * sv[2] + b * ssv[2])


@njit(cache=True, no_cpython_wrapper=True, no_cfunc_wrapper=True)
def mrp_rotate_jacobian(sigma, v, out: np.ndarray) -> None:
    """``d(R(sigma) v) / d sigma`` (3x3) of :func:`mrp_rotate` for a fixed ``v``, into ``out``.

    With ``p = 1 + s's``, ``a = 4 (1 - s's) / p^2`` and ``b = 8 / p^2`` (so ``da/d(s's) = (4 s's - 12) / p^3``
    and ``db/d(s's) = -16 / p^3``), ``d(s x v)/ds = -S(v)`` and ``d(s x (s x v))/ds = (s'v) I + s v' - 2 v s'``:
    ``d(Rv)/ds = 2 (db/d(s's) s x (s x v) - da/d(s's) s x v) s' + a S(v) + b ((s'v) I + s v' - 2 v s')``.
    The linearisation's plant and feedforward Jacobians (:mod:`sdre_cli.core.linear_jit`) are built on it.
    """
    s2 = sigma[0] * sigma[0] + sigma[1] * sigma[1] + sigma[2] * sigma[2]
    p = 1.0 + s2
    a = 4.0 * (1.0 - s2) / (p * p)
    b = 8.0 / (p * p)
    da = (4.0 * s2 - 12.0) / (p * p * p)
    db = -16.0 / (p * p * p)
    sv = cross(sigma, v)
    ssv = cross(sigma, sv)
    s_v = sigma[0] * v[0] + sigma[1] * v[1] + sigma[2] * v[2]
    Sv = ((0.0, -v[2], v[1]), (v[2], 0.0, -v[0]), (-v[1], v[0], 0.0))
    for i in range(3):
        for k in range(3):
            d = (s_v if i == k else 0.0) + sigma[i] * v[k] - 2.0 * v[i] * sigma[k]
            out[i, k] = 2.0 * sigma[k] * (db * ssv[i] - da * sv[i]) + a * Sv[i][k] + b * d


@njit(cache=True)
def _columns(sigma: np.ndarray, rotate: bool) -> np.ndarray:
    """The 3x3 matrix of the linear map ``v -> R(sigma) v`` (rotate) or ``v -> G(sigma) v``."""
    out = np.empty((3, 3))
    for j in range(3):
        e = np.zeros(3)
        e[j] = 1.0
        col = mrp_rotate(sigma, e) if rotate else mrp_kinematics(sigma, e)
        for i in range(3):
            out[i, j] = col[i]
    return out


@njit(cache=True)
def mrp_G(sigma: np.ndarray) -> np.ndarray:
    """Kinematic matrix ``G(sigma)`` of paper eq. 3 (3x3): columns of :func:`mrp_kinematics`."""
    return _columns(sigma, False)


@njit(cache=True)
def mrp_to_dcm(sigma: np.ndarray) -> np.ndarray:
    """Passive DCM ``R(sigma) = C_bo`` of paper eq. 6 (3x3): columns of :func:`mrp_rotate`."""
    return _columns(sigma, True)


@njit(cache=True, inline="always")
def shadow_set(sigma):
    """The MRP set with ``|sigma| <= 1`` for the same attitude, as a tuple.

    When ``|sigma| > 1`` this is the shadow set ``-sigma / (sigma' sigma)``;
    otherwise ``sigma`` itself. Both describe the same attitude; MRPs are
    singular at 360 deg, and the set with ``|sigma| <= 1`` stays far from it.
    """
    s2 = sigma[0] * sigma[0] + sigma[1] * sigma[1] + sigma[2] * sigma[2]
    if s2 > 1.0:
        return (-sigma[0] / s2, -sigma[1] / s2, -sigma[2] / s2)
    return (sigma[0] + 0.0, sigma[1] + 0.0, sigma[2] + 0.0)


@njit(cache=True)
def mrp_shadow(sigma: np.ndarray) -> np.ndarray:
    """:func:`shadow_set` as a new array."""
    s = shadow_set(sigma)
    return np.array([s[0], s[1], s[2]])


def principal_angle(sigma: np.ndarray) -> np.ndarray:
    """Principal rotation angle ``4 atan(|sigma|)`` in rad, over the last axis."""
    s = np.asarray(sigma, dtype=float)
    # The sum of squares spelled out: the same bits as np.linalg.norm(s, axis=-1) (which adds the
    # three squares in this order), in less than half its time on a run's 3,001 samples.
    return 4.0 * np.arctan(np.sqrt(s[..., 0] ** 2 + s[..., 1] ** 2 + s[..., 2] ** 2))


def quat_to_mrp(q: np.ndarray) -> np.ndarray:
    """MRP with ``|sigma| <= 1`` from a scalar-last unit quaternion."""
    q = np.asarray(q, dtype=float)
    q = q / np.linalg.norm(q)
    if q[3] < 0.0:  # the other sign of q gives the shadow set
        q = -q
    return q[:3] / (1.0 + q[3])


def mrp_to_quat(sigma: np.ndarray) -> np.ndarray:
    """Scalar-last unit quaternion from an MRP."""
    sigma = np.asarray(sigma, dtype=float)
    s2 = float(sigma @ sigma)
    return np.concatenate([2.0 * sigma, [1.0 - s2]]) / (1.0 + s2)


def dcm_to_quat(C: np.ndarray) -> np.ndarray:
    """Scalar-last unit quaternion from a passive DCM (Shepperd's method)."""
    C = np.asarray(C, dtype=float)
    tr = np.trace(C)
    # Pick the largest of the four squared components for numerical safety.
    b2 = np.array([1 + 2 * C[0, 0] - tr, 1 + 2 * C[1, 1] - tr, 1 + 2 * C[2, 2] - tr, 1 + tr]) / 4
    k = int(np.argmax(b2))
    b = np.empty(4)
    b[k] = np.sqrt(b2[k])
    # Off-diagonal relations of the passive DCM C = C(q), scalar last.
    d23, d31, d12 = C[1, 2] - C[2, 1], C[2, 0] - C[0, 2], C[0, 1] - C[1, 0]
    s23, s31, s12 = C[1, 2] + C[2, 1], C[2, 0] + C[0, 2], C[0, 1] + C[1, 0]
    if k == 3:
        b[0], b[1], b[2] = d23 / (4 * b[3]), d31 / (4 * b[3]), d12 / (4 * b[3])
    elif k == 0:
        b[3], b[1], b[2] = d23 / (4 * b[0]), s12 / (4 * b[0]), s31 / (4 * b[0])
    elif k == 1:
        b[3], b[0], b[2] = d31 / (4 * b[1]), s12 / (4 * b[1]), s23 / (4 * b[1])
    else:
        b[3], b[0], b[1] = d12 / (4 * b[2]), s31 / (4 * b[2]), s23 / (4 * b[2])
    return b / np.linalg.norm(b)


def dcm_to_mrp(C: np.ndarray) -> np.ndarray:
    """MRP with ``|sigma| <= 1`` from a passive DCM."""
    return quat_to_mrp(dcm_to_quat(C))


def _rot(axis: int, angle: float) -> np.ndarray:
    """Passive elementary rotation about body axis 1, 2 or 3 (rad)."""
    c, s = np.cos(angle), np.sin(angle)
    i, j = [(1, 2), (2, 0), (0, 1)][axis - 1]
    out = np.eye(3)
    out[i, i] = out[j, j] = c
    out[i, j] = s
    out[j, i] = -s
    return out


def euler321_to_dcm(psi: float, theta: float, phi: float) -> np.ndarray:
    """Passive DCM ``C = R1(phi) R2(theta) R3(psi)`` from 3-2-1 Euler angles (rad)."""
    return _rot(1, phi) @ _rot(2, theta) @ _rot(3, psi)


def dcm_to_euler321(C: np.ndarray) -> tuple[float, float, float]:
    """3-2-1 Euler angles ``(psi, theta, phi)`` in rad from a passive DCM."""
    C = np.asarray(C, dtype=float)
    psi = np.arctan2(C[0, 1], C[0, 0])
    theta = -np.arcsin(np.clip(C[0, 2], -1.0, 1.0))
    phi = np.arctan2(C[1, 2], C[2, 2])
    return float(psi), float(theta), float(phi)


def mrp_to_euler321(sigma: np.ndarray) -> tuple[float, float, float]:
    """3-2-1 Euler angles ``(psi, theta, phi)`` in rad from an MRP."""
    return dcm_to_euler321(mrp_to_dcm(np.asarray(sigma, dtype=float)))


def euler321_to_mrp(psi: float, theta: float, phi: float) -> np.ndarray:
    """MRP with ``|sigma| <= 1`` from 3-2-1 Euler angles (rad)."""
    return dcm_to_mrp(euler321_to_dcm(psi, theta, phi))
