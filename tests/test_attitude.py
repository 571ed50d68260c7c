"""Kinematics and conversions against independent derivations and scipy's Rotation."""

import numpy as np
import pytest
from reference import G as G_paper
from reference import R as R_paper
from reference import S, random_mrp
from scipy.integrate import solve_ivp
from scipy.spatial.transform import Rotation

from sdre_cli.core import attitude as att


@pytest.mark.parametrize("max_norm", [1.0, 3.0])
def test_dcm_orthonormal_det_one(rng, max_norm):
    for _ in range(200):
        C = att.mrp_to_dcm(random_mrp(rng, max_norm))
        np.testing.assert_allclose(C @ C.T, np.eye(3), atol=1e-14)
        assert np.linalg.det(C) == pytest.approx(1.0, abs=1e-14)


def test_dcm_and_G_match_paper_eqs_3_and_6(rng):
    for _ in range(100):
        s = random_mrp(rng, 2.0)
        np.testing.assert_allclose(att.mrp_to_dcm(s), R_paper(s), atol=1e-14)
        np.testing.assert_allclose(att.mrp_G(s), G_paper(s), atol=1e-14)


def test_G_is_never_singular(rng):
    for _ in range(100):
        s = random_mrp(rng, 3.0)
        Gm = att.mrp_G(s)
        np.testing.assert_allclose(Gm.T @ Gm, ((1 + s @ s) / 4) ** 2 * np.eye(3), atol=1e-13)


def test_dcm_against_scipy_rotation_transpose(rng):
    # scipy uses the active convention: its matrix is C_bo transposed.
    for _ in range(200):
        s = random_mrp(rng, 1.0)
        np.testing.assert_allclose(att.mrp_to_dcm(s), Rotation.from_mrp(s).as_matrix().T, atol=1e-13)


def test_quaternion_and_dcm_conversions_against_scipy(rng):
    for _ in range(200):
        s = random_mrp(rng, 1.0)
        q = att.mrp_to_quat(s)
        q_sp = Rotation.from_mrp(s).as_quat()
        np.testing.assert_allclose(q * np.sign(q[3]), q_sp * np.sign(q_sp[3]), atol=1e-13)
        C = att.mrp_to_dcm(s)
        qc = att.dcm_to_quat(C)
        np.testing.assert_allclose(qc * np.sign(qc[3]), q * np.sign(q[3]), atol=1e-12)
        np.testing.assert_allclose(att.dcm_to_mrp(C), Rotation.from_matrix(C.T).as_mrp(), atol=1e-12)
        np.testing.assert_allclose(att.quat_to_mrp(q_sp), s, atol=1e-12)


def test_euler321_against_scipy(rng):
    for _ in range(200):
        psi, phi = rng.uniform(-np.pi, np.pi, 2)
        theta = rng.uniform(-1.5, 1.5)
        C = att.euler321_to_dcm(psi, theta, phi)
        np.testing.assert_allclose(C, Rotation.from_euler("ZYX", [psi, theta, phi]).as_matrix().T, atol=1e-13)
        np.testing.assert_allclose(att.dcm_to_euler321(C), (psi, theta, phi), atol=1e-12)
        s = att.euler321_to_mrp(psi, theta, phi)
        np.testing.assert_allclose(att.mrp_to_dcm(s), C, atol=1e-12)


def test_sigma0_is_paper_euler_set():
    psi, theta, phi = np.degrees(att.mrp_to_euler321(np.array([1, -1, -1]) / 3))
    np.testing.assert_allclose([psi, theta, phi], [-90.0, 0.0, 90.0], atol=1e-12)
    assert np.degrees(att.principal_angle(np.array([1, -1, -1]) / 3)) == pytest.approx(120.0, abs=1e-12)
    # The config's rounded 0.3333 is within 0.01 deg of it.
    np.testing.assert_allclose(
        np.degrees(att.mrp_to_euler321(np.array([0.3333, -0.3333, -0.3333]))), [-90, 0, 90], atol=0.01
    )


def test_shadow_set_same_attitude(rng):
    for _ in range(200):
        s = random_mrp(rng, 4.0)
        sh = att.mrp_shadow(s)
        assert np.linalg.norm(sh) <= 1.0 + 1e-15
        np.testing.assert_allclose(att.mrp_to_dcm(sh), att.mrp_to_dcm(s), atol=1e-13)
        if s @ s > 1:
            np.testing.assert_allclose(sh, -s / (s @ s))


def test_dcm_rate_by_finite_difference():
    """Along sigma_dot = G(sigma) omega, dR/dt (central difference) = -S(omega) R (correction 1)."""

    def omega(t):
        return np.array([0.02 * np.sin(0.3 * t), -0.01 + 0.005 * t, 0.015 * np.cos(0.2 * t)])

    sol = solve_ivp(
        lambda t, s: att.mrp_G(s) @ omega(t),
        (0, 20),
        [0.2, -0.3, 0.1],
        rtol=1e-12,
        atol=1e-14,
        dense_output=True,
        method="DOP853",
    )
    h = 1e-4
    for t in [1.0, 7.5, 15.0]:
        Rp, Rm, R0 = (att.mrp_to_dcm(sol.sol(tt)) for tt in (t + h, t - h, t))
        fd = (Rp - Rm) / (2 * h)
        np.testing.assert_allclose(fd, -S(omega(t)) @ R0, atol=1e-8)
        assert np.abs(fd - S(omega(t)) @ R0).max() > 1e-3  # the paper's sign (+S) is clearly wrong
