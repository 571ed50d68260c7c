"""The closed-loop engine against independent integrations, its metrics, and failures."""

import numpy as np
import pytest
import reference as ref
from scipy.integrate import solve_ivp
from test_dynamics import _quat_dcm

from sdre_cli.core.attitude import dcm_to_mrp, dcm_to_quat, mrp_to_dcm
from sdre_cli.core.gain_table import GainTable
from sdre_cli.core.metrics import add_bounded_sample, run_metrics, sample_metrics, start_sample_metrics
from sdre_cli.errors import InertiaError
from sdre_cli.study.config import Simulation
from sdre_cli.study.simulate import GainTableController, Scenario


def _scenario(cfg, **sim):
    s = Scenario.from_config(cfg)
    if sim:
        s = Scenario(s.sigma0, s.omega0_rad_s, s.mean_motion_rad_s, Simulation(**{**vars(s.simulation), **sim}))
    return s


def _reference_run(table, case, I_c, I_t, scenario):
    """scipy DOP853 at rtol 1e-10 on the readable reference equations."""
    n = scenario.mean_motion_rad_s
    t = scenario.simulation.output_times()
    y0 = np.concatenate([scenario.sigma0, scenario.omega0_rad_s, [0.0, 0.0]])
    sol = solve_ivp(
        lambda tt, y: ref.closed_loop(y, table, I_c, I_t, n, case.q1, case.q2, case.r)[0],
        (0, t[-1]),
        y0,
        method="DOP853",
        rtol=1e-10,
        atol=1e-14,
        t_eval=t,
    )
    tau = np.array([ref.closed_loop(y, table, I_c, I_t, n, case.q1, case.q2, case.r)[1] for y in sol.y.T])
    return sol.y[:3].T, sol.y[3:6].T, tau, sol.y[6, -1], sol.y[7, -1]


@pytest.mark.parametrize("case_name,perturb", [("case1", False), ("case2", False), ("case2", True), ("case4", True)])
def test_engine_matches_reference_integration(paper_cfg, paper_tables, case_name, perturb):
    case = paper_cfg.case(case_name)
    I_t = paper_cfg.inertia.copy()
    if perturb:
        I_t = I_t @ np.diag([1.1, 0.92, 1.05])
        I_t = 0.5 * (I_t + I_t.T)
    scenario = _scenario(paper_cfg)
    res = GainTableController(paper_tables[case_name], paper_cfg.inertia, case).simulate(scenario, I_t)
    assert res.status == "ok"
    sigma, omega, tau, J, E = _reference_run(paper_tables[case_name], case, paper_cfg.inertia, I_t, scenario)
    assert len(res.t) == 3001
    assert np.abs(res.sigma - sigma).max() < 1e-6
    assert np.abs(res.tau - tau).max() < 1e-8
    assert np.abs(res.omega_e - omega).max() < 1e-8
    # The quadratures ride along without steering the step size: ~1e-5 relative.
    assert res.metrics["effort_Nms"] == pytest.approx(E, rel=1e-5)
    assert res.metrics["cost_J"] == pytest.approx(J, rel=1e-5)


def test_metrics_against_independent_formulas(paper_cfg, paper_tables):
    case = paper_cfg.case("case3")
    res = GainTableController(paper_tables["case3"], paper_cfg.inertia, case).simulate(
        _scenario(paper_cfg), paper_cfg.inertia
    )
    m = res.metrics
    assert m["max_torque_Nm"] == np.abs(res.tau).max()
    assert m["max_torque_norm_Nm"] == pytest.approx(max(np.linalg.norm(v) for v in res.tau), rel=1e-15)
    # Effort: trapezoid on the 1 s samples approximates the integrated value.
    assert m["effort_Nms"] == pytest.approx(np.trapezoid(np.linalg.norm(res.tau, axis=1), res.t), rel=1e-3)
    T = res.t[-1] - res.t[0]
    rms = np.sqrt(np.trapezoid((res.tau**2).sum(axis=1), res.t) / T)
    assert m["rms_torque_Nm"] == pytest.approx(rms, rel=1e-3)
    angle = np.degrees(4 * np.arctan(np.linalg.norm(res.sigma, axis=1)))
    k = [i for i in range(len(angle)) if np.all(angle[i:] < 1.0)][0]
    assert m["settling_time_s"] == res.t[k]
    assert m["final_angle_deg"] == pytest.approx(angle[-1])
    assert _settling(np.array([5, 0.5, 2, 0.1]), 1.0) == 3.0
    assert _settling(np.array([0.5, 0.1, 0.2]), 1.0) == 0.0
    assert np.isnan(_settling(np.array([0.5, 0.1, 2.0]), 1.0))
    # At the threshold itself (inside the band where the angle is computed): not below.
    assert _settling(np.array([0.5, 1.0, 0.2]), 1.0) == 2.0


def _settling(angles_deg: np.ndarray, threshold_deg: float) -> float:
    """The kernel's settling time of samples at t = 0, 1, 2, ... s with these principal angles."""
    m = sample_metrics(threshold_deg)
    start_sample_metrics(m)
    sigma = np.zeros((len(angles_deg), 3))
    sigma[:, 0] = np.tan(np.radians(angles_deg) / 4.0)
    for k, s in enumerate(sigma):
        add_bounded_sample(m, k, (s[0], s[1], s[2]), (0.0, 0.0, 0.0))
    return run_metrics(m, np.arange(float(len(angles_deg))), sigma, 0.0, 0.0, 0.0, float(len(angles_deg) - 1))[
        "settling_time_s"
    ]


def test_table1_comments_from_nominal_runs(paper_cfg, paper_tables):
    m = {}
    for case in paper_cfg.cases:
        res = GainTableController(paper_tables[case.name], paper_cfg.inertia, case).simulate(
            _scenario(paper_cfg), paper_cfg.inertia
        )
        m[case.name] = res.metrics
    assert m["case1"]["max_torque_Nm"] > 0.02
    assert m["case2"]["max_torque_Nm"] < 0.02
    assert m["case3"]["max_torque_Nm"] < 0.02
    assert min(m, key=lambda c: m[c]["max_torque_Nm"]) == "case4"
    assert max(m, key=lambda c: m[c]["settling_time_s"]) == "case4"


def test_shadow_switching_through_180_deg(paper_cfg, paper_tables):
    """Start near 180 deg spinning past it. Samples keep |sigma| <= 1, sigma jumps to
    its shadow set, and the attitude matches a quaternion (singularity-free) reference."""
    case = paper_cfg.case("case4")
    table = paper_tables["case4"]
    axis = np.array([1.0, 2.0, -1.0]) / np.sqrt(6)
    sigma0 = np.tan(np.radians(170) / 4) * axis
    omega0 = np.radians(0.5) * axis
    # Tight tolerances: the torque law is discontinuous at the switch, and this test is
    # about the switching itself, not the default error budget.
    s = _scenario(paper_cfg, horizon_s=200.0, rtol=1e-10, atol_sigma=1e-12, atol_omega_rad_s=1e-14)
    s = Scenario(sigma0, omega0, s.mean_motion_rad_s, s.simulation)
    res = GainTableController(table, paper_cfg.inertia, case).simulate(s, paper_cfg.inertia)
    norms = np.linalg.norm(res.sigma, axis=1)
    assert norms.max() <= 1.0 + 1e-12
    jumps = np.linalg.norm(np.diff(res.sigma, axis=0), axis=1)
    assert jumps.max() > 1.0  # a shadow-set switch happened
    n = s.mean_motion_rad_s
    I = paper_cfg.inertia

    def law(sigma, omega_e):
        ss = ref.shadow(sigma)
        return ref.torque(table.gain(np.concatenate([ss, omega_e])), ss, omega_e, I, n)

    def rhs(t, y):
        q, w_ib = y[:4], y[4:]
        C_bo = _quat_dcm(q) @ _rot2(-n * t).T
        omega_e = w_ib - C_bo @ np.array([0.0, -n, 0.0])
        tau = law(dcm_to_mrp(C_bo), omega_e)
        qv, q4 = q[:3], q[3]
        return np.concatenate(
            [
                0.5 * np.concatenate([q4 * w_ib + np.cross(qv, w_ib), [-qv @ w_ib]]),
                np.linalg.solve(I, tau - np.cross(w_ib, I @ w_ib)),
            ]
        )

    C0 = mrp_to_dcm(sigma0)
    y0 = np.concatenate([dcm_to_quat(C0), omega0 + C0 @ np.array([0.0, -n, 0.0])])
    sol = solve_ivp(rhs, (0, 200), y0, method="DOP853", rtol=1e-11, atol=1e-13, t_eval=res.t[::10])
    for k, t in enumerate(sol.t):
        C_ref = _quat_dcm(sol.y[:4, k]) @ _rot2(-n * t).T
        np.testing.assert_allclose(res.sigma[10 * k], dcm_to_mrp(C_ref), atol=1e-8)


def _rot2(angle):
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0, -s], [0, 1, 0], [s, 0, c]])


def test_failed_run_is_reported_not_raised(paper_cfg, paper_tables):
    t = paper_tables["case1"]
    unstable = GainTable(t.breakpoints, -50 * t.gains, t.p_min_eig, t.care_residual, t.closed_loop_max_real)
    case = paper_cfg.case("case1")
    res = GainTableController(unstable, paper_cfg.inertia, case).simulate(_scenario(paper_cfg), paper_cfg.inertia)
    assert res.status == "failed"
    assert "diverged" in res.reason or "step" in res.reason
    assert np.isnan(res.metrics["settling_time_s"])
    assert np.isnan(res.sigma[-1]).all()
    res = GainTableController(t, paper_cfg.inertia, case).simulate(_scenario(paper_cfg, max_steps=5), paper_cfg.inertia)
    assert res.status == "failed" and "maximum number" in res.reason


def test_nonphysical_true_inertia_rejected(paper_cfg, paper_tables):
    ctl = GainTableController(paper_tables["case1"], paper_cfg.inertia, paper_cfg.case("case1"))
    with pytest.raises(InertiaError, match="triangle"):
        ctl.simulate(_scenario(paper_cfg), np.diag([1.0, 1.0, 3.0]))
    with pytest.raises(InertiaError, match="positive definite"):
        ctl.simulate(_scenario(paper_cfg), np.diag([1.0, -1.0, 1.0]))


def test_initial_mrp_outside_unit_ball_is_switched(paper_cfg, paper_tables):
    ctl = GainTableController(paper_tables["case2"], paper_cfg.inertia, paper_cfg.case("case2"))
    base = _scenario(paper_cfg, horizon_s=50.0)
    s_in = np.array([0.3333, -0.3333, -0.3333])
    s_out = -s_in / (s_in @ s_in)
    a = ctl.simulate(base, paper_cfg.inertia)
    b = ctl.simulate(Scenario(s_out, base.omega0_rad_s, base.mean_motion_rad_s, base.simulation), paper_cfg.inertia)
    np.testing.assert_allclose(b.sigma, a.sigma, atol=1e-14)
