"""Error dynamics: kernel vs the readable reference, SDC exactness, and an
independent inertial-frame simulation."""

import numpy as np
import reference as ref
from scipy.integrate import solve_ivp

from sdre_cli.core import dynamics as dyn
from sdre_cli.core.attitude import dcm_to_mrp, mrp_to_dcm
from sdre_cli.core.controllers import constant_gain_law, gain_table_law, initial_law_state, law_workspace
from sdre_cli.core.engine import closed_loop_rhs, make_plant

N_ORBIT = 0.00106  # rad/s


def _perturbed(rng, I):
    J = I + np.diag(rng.uniform(-0.5, 0.5, 3))
    J[0, 1] = J[1, 0] = J[0, 1] + 0.05
    return J


def test_kernel_equations_equal_reference(rng):
    I = ref.PAPER_INERTIA
    for _ in range(200):
        s, w, tau = ref.random_point(rng)
        K = rng.normal(size=(3, 6))
        It = _perturbed(rng, I)
        sd, wd = dyn.error_dynamics(s, w, tau, np.zeros(3), It, np.linalg.inv(It), N_ORBIT)
        sd_ref, wd_ref = ref.plant(s, w, tau, It, N_ORBIT)
        np.testing.assert_allclose(sd, sd_ref, rtol=0, atol=1e-12 * (1 + np.abs(sd_ref).max()))
        np.testing.assert_allclose(wd, wd_ref, rtol=0, atol=1e-12 * (1 + np.abs(wd_ref).max()))
        np.testing.assert_allclose(dyn.torque_law(K, s, w, I, N_ORBIT), ref.torque(K, s, w, I, N_ORBIT), atol=1e-12)
        np.testing.assert_allclose(dyn.orbit_rate_body(s, N_ORBIT), ref.R(s) @ ref.omega_io(N_ORBIT), atol=1e-15)


def test_closed_loop_rhs_equals_reference(rng, paper_tables):
    table = paper_tables["case2"]
    I = ref.PAPER_INERTIA
    law = gain_table_law(I, N_ORBIT, 0.1, 1e-6, 1000.0, *table.kernel_args())
    work = law_workspace(law)
    dy = np.empty(8)
    for _ in range(200):
        y = np.concatenate([ref.random_mrp(rng, 1.5), rng.normal(scale=0.05, size=3), [0.0, 0.0]])
        It = _perturbed(rng, I)
        closed_loop_rhs(rng.uniform(0, 3000), y, make_plant(It, N_ORBIT), law, initial_law_state(law), work, dy)
        expect, _ = ref.closed_loop(y, table, I, It, N_ORBIT, 0.1, 1e-6, 1000.0)
        np.testing.assert_allclose(dy, expect, rtol=1e-12, atol=1e-15)


def test_closed_loop_rhs_constant_gain_equals_reference(rng):
    """The constant-gain law is the same torque law with a fixed K (and the cost with u = -K x)."""
    I = ref.PAPER_INERTIA
    K = rng.normal(size=(3, 6))
    law = constant_gain_law(I, N_ORBIT, 0.1, 1e-6, 1000.0, K)
    work = law_workspace(law)
    dy = np.empty(8)
    for _ in range(100):
        s, w = ref.random_mrp(rng, 1.5), rng.normal(scale=0.05, size=3)
        It = _perturbed(rng, I)
        closed_loop_rhs(0.0, np.concatenate([s, w, [0.0, 0.0]]), make_plant(It, N_ORBIT), law, np.zeros(0), work, dy)
        ss = ref.shadow(s)
        tau = ref.torque(K, ss, w, I, N_ORBIT)
        u = -K @ np.concatenate([ss, w])
        sd, wd = ref.plant(s, w, tau, It, N_ORBIT)
        expect = np.concatenate([sd, wd, [0.1 * ss @ ss + 1e-6 * w @ w + 1000.0 * u @ u, np.linalg.norm(tau)]])
        np.testing.assert_allclose(dy, expect, rtol=1e-12, atol=1e-15)


def test_sdc_form_is_exact_with_virtual_input(rng):
    """With I_t = I: xdot = A(x) x + B u, u = tau - feedforward (docs/model.md §M3)."""
    I = ref.PAPER_INERTIA
    I_inv = np.linalg.inv(I)
    for _ in range(100):
        s, w, tau = ref.random_point(rng)
        sd, wd = dyn.error_dynamics(s, w, tau, np.zeros(3), I, I_inv, N_ORBIT)
        u = tau - np.array(dyn.feedforward_torque(w, dyn.orbit_rate_body(s, N_ORBIT), I))
        x = np.concatenate([s, w])
        xdot = dyn.sdc_A(s, w, I, I_inv) @ x + dyn.sdc_B(I_inv) @ u
        np.testing.assert_allclose(np.concatenate([sd, wd]), xdot, atol=1e-15)
    # The paper's eq. 15 has a stray "- I R omega_io" term: it is not exact.
    s, w = np.array([0.2, -0.1, 0.3]), np.array([0.01, 0.02, -0.01])
    wio = ref.R(s) @ ref.omega_io(N_ORBIT)
    u_paper = -ref.S(wio) @ I @ w - I @ wio - ref.S(w) @ I @ wio - ref.S(wio) @ I @ wio - I @ ref.S(w) @ wio
    _, wd = dyn.error_dynamics(s, w, np.zeros(3), np.zeros(3), I, I_inv, N_ORBIT)
    assert np.abs(-I_inv @ ref.S(w) @ I @ w + I_inv @ u_paper - wd).max() > 1e-4


def _rot2(angle):
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0, -s], [0, 1, 0], [s, 0, c]])


def test_inertial_frame_simulation_matches_error_coordinates(rng):
    """Propagate the body attitude in inertial space and the orbit frame separately
    (quaternions, Euler's equations with the true inertia), form sigma_e and omega_e,
    and compare with the error-coordinate integration under the same torque law."""
    I = ref.PAPER_INERTIA
    It = _perturbed(rng, I)
    K = np.hstack([0.01 * np.eye(3), 0.5 * np.eye(3)])
    n = N_ORBIT

    def law(sigma, omega_e):
        return dyn.torque_law(K, ref.shadow(sigma), omega_e, I, n)

    def err_rhs(t, y):
        sd, wd = ref.plant(y[:3], y[3:], law(y[:3], y[3:]), It, n)
        return np.concatenate([sd, wd])

    def C_oi(t):  # orbit frame rotating with omega_io^o = [0, -n, 0]
        return _rot2(-n * t)

    def inertial_rhs(t, y):
        q, w_ib = y[:4], y[4:]
        C_bi = _quat_dcm(q)
        C_bo = C_bi @ C_oi(t).T
        sigma = dcm_to_mrp(C_bo)
        omega_e = w_ib - C_bo @ np.array([0.0, -n, 0.0])
        tau = law(sigma, omega_e)
        wdot = np.linalg.solve(It, tau - np.cross(w_ib, It @ w_ib))
        qv, q4 = q[:3], q[3]
        qdot = 0.5 * np.concatenate([q4 * w_ib + np.cross(qv, w_ib), [-qv @ w_ib]])
        return np.concatenate([qdot, wdot])

    sigma0 = np.array([0.3333, -0.3333, -0.3333])
    omega0 = np.radians([0.5, -0.2, 0.3])
    ts = np.linspace(0, 600, 13)
    a = solve_ivp(
        err_rhs, (0, 600), np.concatenate([sigma0, omega0]), method="DOP853", rtol=1e-11, atol=1e-13, t_eval=ts
    )
    C_bo0 = mrp_to_dcm(sigma0)
    q0 = _dcm_quat(C_bo0)  # C_oi(0) = I
    w_ib0 = omega0 + C_bo0 @ np.array([0.0, -n, 0.0])
    b = solve_ivp(
        inertial_rhs, (0, 600), np.concatenate([q0, w_ib0]), method="DOP853", rtol=1e-11, atol=1e-13, t_eval=ts
    )
    for k, t in enumerate(ts):
        C_bo = _quat_dcm(b.y[:4, k]) @ C_oi(t).T
        np.testing.assert_allclose(mrp_to_dcm(a.y[:3, k]), C_bo, atol=1e-8)
        omega_e = b.y[4:, k] - C_bo @ np.array([0.0, -n, 0.0])
        np.testing.assert_allclose(a.y[3:, k], omega_e, atol=1e-10)
    assert np.degrees(4 * np.arctan(np.linalg.norm(a.y[:3, -1]))) < 60  # the law did move it


def _quat_dcm(q):
    q = q / np.linalg.norm(q)
    qv, q4 = q[:3], q[3]
    return (q4**2 - qv @ qv) * np.eye(3) + 2 * np.outer(qv, qv) - 2 * q4 * ref.S(qv)


def _dcm_quat(C):
    from sdre_cli.core.attitude import dcm_to_quat

    return dcm_to_quat(C)
