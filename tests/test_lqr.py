"""The constant-gain LQR baseline, and the kernel seam it plugs into: its gain against
scipy's CARE, its closed loop against an independent scipy integration, the plant's
disturbance input, and the control law's advance hook."""

import numba
import numpy as np
import pytest
import reference as ref
from scipy.integrate import solve_ivp
from scipy.linalg import solve_continuous_are

from sdre_cli.core import dynamics as dyn
from sdre_cli.core.controllers import (
    ADVANCE_PROBE,
    CONSTANT_GAIN,
    ControlLaw,
    constant_gain_law,
    initial_law_state,
    interp_cache,
)
from sdre_cli.core.engine import Plant, make_plant, make_samples, make_step_control, simulate_kernel
from sdre_cli.core.gain_table import GainTable
from sdre_cli.core.metrics import sample_metrics
from sdre_cli.study.config import Simulation
from sdre_cli.study.simulate import (
    CONTROLLERS,
    Controller,
    GainTableController,
    LqrController,
    Scenario,
    make_controller,
)

N_ORBIT = 0.00106  # rad/s


def _scipy_lqr_gain(I, case):
    """K = R^-1 B' P at x = 0, written from paper eq. 22 (A(0) = [[0, G(0)], [0, 0]], G(0) = I/4)."""
    A = np.zeros((6, 6))
    A[:3, 3:] = 0.25 * np.eye(3)
    B = np.vstack([np.zeros((3, 3)), np.linalg.inv(I)])
    Q = np.diag([case.q1] * 3 + [case.q2] * 3)
    R = case.r * np.eye(3)
    P = solve_continuous_are(A, B, Q, R)
    return np.linalg.solve(R, B.T @ P)


@pytest.mark.parametrize("case_name", ["case1", "case2", "case3", "case4"])
def test_lqr_gain_equals_scipy_care(paper_cfg, case_name):
    case = paper_cfg.case(case_name)
    K = LqrController(paper_cfg.inertia, case).gain
    K_ref = _scipy_lqr_gain(paper_cfg.inertia, case)
    assert K.shape == (3, 6)
    assert np.abs(K - K_ref).max() <= 1e-9 * np.abs(K_ref).max()


def test_lqr_run_matches_scipy_integration(paper_cfg):
    """Nominal case 2 with the study-layer LQR against DOP853 (rtol 1e-10) on a plain
    numpy right-hand side of the same law: tau = -K x + feedforward (docs/model.md §M4) on the truth plant (§M2)."""
    case = paper_cfg.case("case2")
    I = paper_cfg.inertia
    ctl = make_controller("lqr", None, I, case)
    scenario = Scenario.from_config(paper_cfg)
    res = ctl.simulate(scenario, I)
    assert res.status == "ok"
    n = scenario.mean_motion_rad_s
    K = _scipy_lqr_gain(I, case)
    o = np.array([0.0, -n, 0.0])

    def law(s, w):
        wo = ref.R(s) @ o
        feedforward = ref.S(w) @ I @ wo + ref.S(wo) @ I @ w + ref.S(wo) @ I @ wo - I @ ref.S(w) @ wo
        return -K @ np.concatenate([s, w]) + feedforward

    def rhs(t, y):
        s, w = y[:3], y[3:]
        wo = ref.R(s) @ o
        wib = w + wo
        wdot = np.linalg.solve(I, law(s, w) - ref.S(wib) @ I @ wib) + ref.S(w) @ wo
        return np.concatenate([ref.G(s) @ w, wdot])

    t = scenario.simulation.output_times()
    y0 = np.concatenate([scenario.sigma0, scenario.omega0_rad_s])
    sol = solve_ivp(rhs, (0, t[-1]), y0, method="DOP853", rtol=1e-10, atol=1e-12, t_eval=t)
    sigma = sol.y[:3].T
    assert np.linalg.norm(sigma, axis=1).max() < 1.0  # no shadow switch for the reference to mirror
    tau = np.array([law(y[:3], y[3:]) for y in sol.y.T])
    assert len(res.t) == 3001
    assert np.abs(res.sigma - sigma).max() < 1e-6
    assert np.abs(res.tau - tau).max() < 1e-8
    assert res.metrics["settling_time_s"] > 0


def test_lqr_is_the_table_law_with_a_constant_gain(paper_cfg, paper_tables):
    """Only the gain differs between the controllers: a table holding K everywhere flies as the LQR."""
    case = paper_cfg.case("case3")
    lqr = LqrController(paper_cfg.inertia, case)
    t = paper_tables["case3"]
    flat = GainTable(t.breakpoints, np.broadcast_to(lqr.gain, t.gains.shape).copy(), *(t.p_min_eig,) * 3)
    scenario = Scenario.from_config(paper_cfg)
    a = lqr.simulate(scenario, paper_cfg.inertia)
    b = GainTableController(flat, paper_cfg.inertia, case).simulate(scenario, paper_cfg.inertia)
    np.testing.assert_allclose(a.sigma, b.sigma, rtol=0, atol=1e-12)
    np.testing.assert_allclose(a.tau, b.tau, rtol=0, atol=1e-14)
    assert a.metrics["cost_J"] == pytest.approx(b.metrics["cost_J"], rel=1e-10)
    # ... and the SDRE table does differ from it.
    c = GainTableController(t, paper_cfg.inertia, case).simulate(scenario, paper_cfg.inertia)
    assert np.abs(c.tau - a.tau).max() > 1e-4


def test_controller_factory(paper_cfg, paper_tables):
    case = paper_cfg.case("case2")
    assert CONTROLLERS == ("sdre-table", "lqr", "sdre-online")
    for name in CONTROLLERS:
        ctl = make_controller(name, paper_tables["case2"], paper_cfg.inertia, case)
        assert ctl.name == name
        assert isinstance(ctl, Controller)
    table_ctl = make_controller("sdre-table", paper_tables["case2"], paper_cfg.inertia, case)
    assert isinstance(table_ctl, GainTableController)
    assert isinstance(make_controller("lqr", paper_tables["case2"], paper_cfg.inertia, case), LqrController)
    # One compiled kernel serves each variant: the table's and the LQR's packs have one numba type
    # (the plain variant), the online SDRE's another (the full one), which any law takes as a ControlLaw.
    table, lqr, online = [
        make_controller(name, paper_tables["case2"], paper_cfg.inertia, case).control_law(N_ORBIT)
        for name in CONTROLLERS
    ]
    assert numba.typeof(table) == numba.typeof(lqr) != numba.typeof(online)
    assert numba.typeof(ControlLaw(*table)) == numba.typeof(ControlLaw(*lqr)) == numba.typeof(online)
    with pytest.raises(ValueError, match="needs a gain table"):
        make_controller("sdre-table", None, paper_cfg.inertia, case)
    with pytest.raises(ValueError, match="unknown controller 'pid'"):
        make_controller("pid", None, paper_cfg.inertia, case)


def test_disturbance_adds_to_the_torque_in_the_plant(rng):
    """error_dynamics(tau, tau_dist) is the reference plant under tau + tau_dist."""
    I = ref.PAPER_INERTIA
    for _ in range(100):
        s, w, tau = ref.random_point(rng)
        tau_dist = rng.normal(scale=1e-4, size=3)
        It = I + np.diag(rng.uniform(-0.5, 0.5, 3))
        sd, wd = dyn.error_dynamics(s, w, tau, tau_dist, It, np.linalg.inv(It), N_ORBIT)
        sd_ref, wd_ref = ref.plant(s, w, tau, It, N_ORBIT, tau_dist)
        np.testing.assert_allclose(sd, sd_ref, rtol=0, atol=1e-12 * (1 + np.abs(sd_ref).max()))
        np.testing.assert_allclose(wd, wd_ref, rtol=0, atol=1e-12 * (1 + np.abs(wd_ref).max()))
        # Only omega_e feels it, by I_t^-1 tau_dist.
        _, wd0 = dyn.error_dynamics(s, w, tau, np.zeros(3), It, np.linalg.inv(It), N_ORBIT)
        np.testing.assert_allclose(np.subtract(wd, wd0), np.linalg.solve(It, tau_dist), rtol=1e-9, atol=1e-18)


def test_unknown_disturbance_code_fails_the_run():
    with pytest.raises(ValueError, match="unknown disturbance code"):
        make_plant(np.eye(3), N_ORBIT, disturbance_kind=7)
    plant = make_plant(np.eye(3), N_ORBIT)
    bad = Plant(plant.I_t, plant.I_t_inv, plant.n, 7, plant.disturbance_params)
    law = constant_gain_law(np.eye(3), N_ORBIT, 1.0, 1.0, 1.0, np.zeros((3, 6)))
    samples = make_samples(np.arange(3.0))
    status, *_ = simulate_kernel(
        np.array([0.1, 0.0, 0.0, 0.0, 0.0, 0.0]),
        bad,
        law,
        initial_law_state(law),
        make_step_control(1e-7, 1e-9, 1e-11, 1000, 10.0),
        samples,
        sample_metrics(1.0),
        interp_cache(law),
    )
    assert status != 0
    assert np.isnan(samples.sigma[-1]).all()


def _probe_run(paper_cfg, **sim):
    case = paper_cfg.case("case2")
    K = LqrController(paper_cfg.inertia, case).gain
    s = Scenario.from_config(paper_cfg)
    simulation = Simulation(**{**vars(s.simulation), **sim})
    out = {}
    for kind in (CONSTANT_GAIN, ADVANCE_PROBE):
        law = constant_gain_law(paper_cfg.inertia, s.mean_motion_rad_s, case.q1, case.q2, case.r, K, kind=kind)
        state = initial_law_state(law)
        samples = make_samples(simulation.output_times())
        result = simulate_kernel(
            np.concatenate([s.sigma0, s.omega0_rad_s]),
            make_plant(paper_cfg.inertia @ np.diag([1.1, 0.95, 1.0]), s.mean_motion_rad_s),
            law,
            state,
            make_step_control(
                simulation.rtol,
                simulation.atol_sigma,
                simulation.atol_omega_rad_s,
                simulation.max_steps,
                simulation.omega_limit_rad_s,
            ),
            samples,
            sample_metrics(1.0),
            interp_cache(law),
        )
        out[kind] = result, state, samples
    return out


@pytest.mark.parametrize("sim,truncate", [({}, False), ({"output_step_s": 7.0, "rtol": 1e-9}, False), ({}, True)])
def test_advance_runs_once_per_accepted_step_and_sample(paper_cfg, sim, truncate):
    """The law's state moves only at accepted steps and output samples (in time order),
    never on rejected steps or intermediate stages; also in a run cut short."""
    runs = _probe_run(paper_cfg, **sim)
    if truncate:
        # One attempt short of the whole run: it fails with the step limit after its rejections.
        _, _, _, _, _, n_steps, n_rejected = runs[ADVANCE_PROBE][0]
        runs = _probe_run(paper_cfg, **sim, max_steps=n_steps + n_rejected - 1)
    (status, t_end, J, E, E2, n_steps, n_rejected), state, samples = runs[ADVANCE_PROBE]
    emitted = int(np.isfinite(samples.tau[:, 0]).sum())
    assert n_rejected > 0  # there were rejected steps to leave out
    assert state[0] == n_steps + emitted
    assert state[2] == 0  # never back in time
    assert state[1] == t_end
    if truncate:
        assert status != 0 and emitted < len(samples.t)
    else:
        assert status == 0 and emitted == len(samples.t)
    # The probe changes nothing else: bit for bit the constant-gain run.
    ref_result, ref_state, ref_samples = runs[CONSTANT_GAIN]
    assert ref_state.size == 0
    assert ref_result == (status, t_end, J, E, E2, n_steps, n_rejected)
    for a, b in zip(ref_samples, samples):
        np.testing.assert_array_equal(a, b)
