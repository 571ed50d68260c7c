"""Realism of the closed loop: actuator saturation (docs/model.md §M10), the
gravity-gradient torque (§M2a), a sampled controller with a zero-order hold
(§M11), the gain table's edge (§M6), and reading older run tables (schema 3)."""

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import reference as ref
from scipy.integrate import solve_ivp
from scipy.spatial.transform import Rotation

from sdre_cli.core.disturbances import GRAVITY_GRADIENT, disturbance_torque, gravity_gradient_torque
from sdre_cli.core.engine import make_plant
from sdre_cli.core.gain_table import GainTable
from sdre_cli.core.metrics import METRIC_UNITS
from sdre_cli.storage.results import read_runs
from sdre_cli.storage.schema import FILLED_BEFORE_V3, FILLED_BEFORE_V5, FILLED_BEFORE_V6, SCHEMA_VERSION
from sdre_cli.study.simulate import GainTableController, LqrController, Scenario

N_ORBIT = 1.0634e-3  # rad/s
GOLDEN = Path(__file__).resolve().parents[1] / "results" / "golden"


def _scenario(cfg, **changes):
    s = Scenario.from_config(cfg)
    sim = {k: changes.pop(k) for k in list(changes) if hasattr(s.simulation, k) and not hasattr(s, k)}
    return replace(s, simulation=replace(s.simulation, **sim), **changes)


def _mrp(rot: Rotation) -> np.ndarray:
    """MRP of the body relative to the orbit frame for scipy's (active) rotation ``rot`` (docs/model.md)."""
    q = rot.as_quat()  # scalar last
    return q[:3] / (1.0 + q[3])


# --- gravity gradient (docs/model.md §M2a) -------------------------------------------------------


def test_gravity_gradient_vanishes_with_a_principal_axis_to_nadir():
    I = np.diag([9.0, 11.0, 13.0])
    for sigma in (np.zeros(3), np.array([np.tan(np.pi / 8), 0.0, 0.0]), np.array([0.0, 0.0, 0.3])):
        # sigma = 0; a 90 deg rotation about x (nadir along -y_b); any yaw about z.
        assert np.abs(gravity_gradient_torque(sigma, I, N_ORBIT)).max() < 1e-20


@pytest.mark.parametrize("theta_deg", [10.0, 30.0, 45.0, -60.0, 120.0])
def test_gravity_gradient_pitch_closed_form(theta_deg):
    """A rotation by theta about body y with I = diag(Ix, Iy, Iz): scipy gives z_b = [-sin, 0, cos],
    so z_b x I z_b = [0, (Iz - Ix) sin cos, 0]."""
    Ix, Iy, Iz = 9.0, 11.0, 13.5
    I = np.diag([Ix, Iy, Iz])
    theta = np.radians(theta_deg)
    rot = Rotation.from_rotvec([0.0, theta, 0.0])
    z_b = rot.as_matrix().T @ [0.0, 0.0, 1.0]  # scipy is active: its matrix is R(sigma)'
    np.testing.assert_allclose(z_b, [-np.sin(theta), 0.0, np.cos(theta)], atol=1e-15)
    tau = np.array(gravity_gradient_torque(_mrp(rot), I, N_ORBIT))
    expected = 3 * N_ORBIT**2 * (Iz - Ix) * np.sin(theta) * np.cos(theta)
    np.testing.assert_allclose(tau, [0.0, expected, 0.0], rtol=0, atol=1e-14 * abs(expected) + 1e-22)


def test_gravity_gradient_against_scipy_rotation(rng):
    """Random attitudes (either MRP set) and a full true inertia, through the plant pack."""
    It = ref.PAPER_INERTIA + np.diag([0.4, -0.3, 0.2])
    plant = make_plant(It, N_ORBIT, GRAVITY_GRADIENT)
    for rot in Rotation.random(50, random_state=7):
        z_b = rot.as_matrix().T @ [0.0, 0.0, 1.0]
        expected = 3 * N_ORBIT**2 * np.cross(z_b, It @ z_b)
        sigma = _mrp(rot)
        shadow = -sigma / (sigma @ sigma)
        for s in (sigma, shadow):
            tau = np.array(disturbance_torque(plant, 0.0, s, np.zeros(3)))
            np.testing.assert_allclose(tau, expected, rtol=0, atol=1e-12 * np.abs(expected).max())
            np.testing.assert_allclose(ref.gravity_gradient(s, It, N_ORBIT), expected, rtol=0, atol=1e-18)


def _lqr_rhs(K, I_c, I_t, n, gg=False, limit=None):
    """The LQR law (docs/model.md §M4) on the truth plant (§M2), in numpy, with optional GG and clip."""

    def law(s, w):
        tau = ref.torque(K, s, w, I_c, n)
        return tau if limit is None else np.clip(tau, -limit, limit)

    def rhs(t, y):
        s, w = y[:3], y[3:]
        tau_dist = ref.gravity_gradient(s, I_t, n) if gg else np.zeros(3)
        sd, wd = ref.plant(s, w, law(s, w), I_t, n, tau_dist)
        return np.concatenate([sd, wd])

    return law, rhs


def test_gravity_gradient_run_matches_scipy_integration(paper_cfg):
    """Case 2 LQR on a perturbed plant with gravity gradient against DOP853 (rtol 1e-10)."""
    case = paper_cfg.case("case2")
    I = paper_cfg.inertia
    It = I @ np.diag([1.15, 0.9, 1.05])
    It = (It + It.T) / 2
    ctl = LqrController(I, case)
    s_gg = _scenario(paper_cfg, gravity_gradient=True)
    res = ctl.simulate(s_gg, It)
    assert res.status == "ok"
    n = s_gg.mean_motion_rad_s
    law, rhs = _lqr_rhs(ctl.gain, I, It, n, gg=True)
    t = res.t
    sol = solve_ivp(
        rhs, (0, t[-1]), np.concatenate([s_gg.sigma0, s_gg.omega0_rad_s]), "DOP853", t_eval=t, rtol=1e-10, atol=1e-12
    )
    sigma = sol.y[:3].T
    assert np.linalg.norm(sigma, axis=1).max() < 1.0
    tau = np.array([law(y[:3], y[3:]) for y in sol.y.T])
    assert np.abs(res.sigma - sigma).max() < 1e-6
    assert np.abs(res.tau - tau).max() < 1e-8
    # It does change the run: the controller does not know of it.
    plain = ctl.simulate(_scenario(paper_cfg), It)
    assert np.abs(plain.tau - res.tau).max() > 1e-7


# --- actuator saturation (docs/model.md §M10) ----------------------------------------------------


def test_saturation_clips_the_applied_torque(paper_cfg):
    """Case 1 exceeds 0.02 N m: with that limit the plant feels the clipped command."""
    case = paper_cfg.case("case1")
    I = paper_cfg.inertia
    ctl = LqrController(I, case)
    free = ctl.simulate(_scenario(paper_cfg), I)
    assert free.metrics["max_torque_Nm"] > 0.02
    assert free.metrics["max_command_torque_Nm"] == free.metrics["max_torque_Nm"]
    assert free.metrics["saturated_fraction"] == 0.0
    np.testing.assert_array_equal(free.tau, free.tau_command)

    limit = np.array([0.02, 0.015, 0.02])
    # rtol 1e-9: the clip puts kinks in the torque, which the step control meets at its tolerance.
    sc = _scenario(paper_cfg, torque_limit_Nm=limit, rtol=1e-9, max_steps=2_000_000)
    res = ctl.simulate(sc, I)
    assert res.status == "ok"
    # tau is the clip of the command, the command is the law at the sample's state.
    np.testing.assert_array_equal(res.tau, np.clip(res.tau_command, -limit, limit))
    n = sc.mean_motion_rad_s
    cmd = np.array([ref.torque(ctl.gain, s, w, I, n) for s, w in zip(res.sigma, res.omega_e)])
    np.testing.assert_allclose(res.tau_command, cmd, rtol=0, atol=1e-13)
    m = res.metrics
    assert np.abs(res.tau).max() <= limit.max()
    assert m["max_torque_Nm"] == pytest.approx(0.02, abs=1e-15)
    assert m["max_command_torque_Nm"] == pytest.approx(np.abs(res.tau_command).max(), abs=0)
    assert m["max_command_torque_Nm"] > 0.02
    at_limit = (np.abs(res.tau) >= limit * (1 - 1e-12)).any(axis=1)
    assert m["saturated_fraction"] == pytest.approx(at_limit.mean(), abs=0)
    assert 0.0 < m["saturated_fraction"] < 1.0
    # The plant felt the clipped torque: DOP853 of the clipped law.
    law, rhs = _lqr_rhs(ctl.gain, I, I, n, limit=limit)
    y0 = np.concatenate([sc.sigma0, sc.omega0_rad_s])
    sol = solve_ivp(rhs, (0, res.t[-1]), y0, "DOP853", t_eval=res.t, rtol=1e-10, atol=1e-12)
    assert np.abs(res.sigma - sol.y[:3].T).max() < 1e-6
    assert np.abs(res.sigma - free.sigma).max() > 1e-3


# --- sampled controller, zero-order hold (docs/model.md §M11) -------------------------------------


def _zoh_reference(K, I, n, y0, period, t_end):
    """Integrate the LQR with a zero-order hold in numpy: hold the law's torque over each period."""
    ts, sig, taus = [0.0], [y0[:3]], []
    y = np.asarray(y0, dtype=float)
    for k in range(int(round(t_end / period))):
        tau = ref.torque(K, y[:3], y[3:], I, n)
        taus.append(tau)

        def rhs(t, x, tau=tau):
            sd, wd = ref.plant(x[:3], x[3:], tau, I, n)
            return np.concatenate([sd, wd])

        sol = solve_ivp(rhs, (k * period, (k + 1) * period), y, "DOP853", rtol=1e-11, atol=1e-13)
        y = sol.y[:, -1]
        ts.append((k + 1) * period)
        sig.append(y[:3])
    taus.append(taus[-1])  # the sample at t_end stores the torque of the interval it closes (§M11)
    return np.array(ts), np.array(sig), np.array(taus)


def test_zero_order_hold_matches_a_piecewise_reference(paper_cfg):
    """Case 2 LQR held every 2 s against DOP853 run interval by interval with the held torque."""
    case = paper_cfg.case("case2")
    I = paper_cfg.inertia
    ctl = LqrController(I, case)
    sc = _scenario(paper_cfg, control_period_s=2.0, horizon_s=200.0, output_step_s=2.0)
    res = ctl.simulate(sc, I)
    assert res.status == "ok"
    y0 = np.concatenate([sc.sigma0, sc.omega0_rad_s])
    t, sigma, tau = _zoh_reference(ctl.gain, I, sc.mean_motion_rad_s, y0, 2.0, 200.0)
    np.testing.assert_allclose(res.t, t, rtol=0, atol=1e-9)
    assert np.abs(res.sigma - sigma).max() < 1e-6
    assert np.abs(res.tau - tau).max() < 1e-8
    # Effort integrates the held torque: exactly sum ||tau_k|| * period.
    assert res.metrics["effort_Nms"] == pytest.approx(2.0 * np.linalg.norm(tau[:-1], axis=1).sum(), rel=1e-9)
    # And the RMS torque the held torque's square: exactly sqrt(sum ||tau_k||^2 * period / T).
    rms = np.sqrt(2.0 * (np.linalg.norm(tau[:-1], axis=1) ** 2).sum() / 200.0)
    assert res.metrics["rms_torque_Nm"] == pytest.approx(rms, rel=1e-9)


@pytest.mark.parametrize("controller", ["lqr", "sdre-table"])
def test_held_torque_is_piecewise_constant(paper_cfg, paper_tables, controller):
    """Samples every 0.25 s, period 1 s: tau is constant on [k, k+1), and jumps at the boundaries."""
    case = paper_cfg.case("case2")
    I = paper_cfg.inertia
    ctl = LqrController(I, case) if controller == "lqr" else GainTableController(paper_tables["case2"], I, case)
    sc = _scenario(paper_cfg, control_period_s=1.0, horizon_s=60.0, output_step_s=0.25)
    res = ctl.simulate(sc, I)
    assert res.status == "ok"
    tau = res.tau.reshape(-1)[: 240 * 3].reshape(60, 4, 3)  # [period, sample within it, axis]
    np.testing.assert_array_equal(tau, np.broadcast_to(tau[:, :1, :], tau.shape))
    assert (np.abs(np.diff(tau[:, 0, :], axis=0)).max(axis=1) > 0).all()
    # The continuous controller is not piecewise constant.
    cont = ctl.simulate(_scenario(paper_cfg, horizon_s=60.0, output_step_s=0.25), I)
    assert np.abs(np.diff(cont.tau[:4], axis=0)).max() > 0


def _zoh_differences(ctl, cfg, periods):
    I = cfg.inertia
    cont = ctl.simulate(_scenario(cfg), I)
    out = {}
    for p in periods:
        res = ctl.simulate(_scenario(cfg, control_period_s=p, max_steps=2_000_000), I)
        assert res.status == "ok"
        out[p] = (np.abs(res.sigma - cont.sigma).max(), np.abs(res.tau - cont.tau).max())
    return out


def test_zero_order_hold_converges_to_the_continuous_controller(paper_cfg, paper_tables):
    """Case 2, nominal, 3000 s: the differences from the continuous run shrink about linearly with the period."""
    case = paper_cfg.case("case2")
    ctl = GainTableController(paper_tables["case2"], paper_cfg.inertia, case)
    d = _zoh_differences(ctl, paper_cfg, (1.0, 0.1, 0.01))
    for coarse, fine in ((1.0, 0.1), (0.1, 0.01)):
        for k in (0, 1):
            ratio = d[coarse][k] / d[fine][k]
            assert 5.0 < ratio < 20.0, (coarse, fine, k, d)


# --- the gain table's edge (docs/model.md §M6) -----------------------------------------------------


def test_off_grid_fraction(paper_cfg, paper_tables):
    case = paper_cfg.case("case2")
    I = paper_cfg.inertia
    sc = _scenario(paper_cfg)
    lqr = LqrController(I, case)
    assert lqr.simulate(sc, I).metrics["off_grid_fraction"] == 0.0  # no table: no edge
    full = GainTableController(paper_tables["case2"], I, case).simulate(sc, I)
    assert full.metrics["off_grid_fraction"] == 0.0  # the paper's grid holds the whole run
    # A small grid holding the LQR gain everywhere: the same flight, partly off the grid.
    bps = tuple(np.array([-0.1, 0.0, 0.1]) if k < 3 else np.radians([-0.05, 0.0, 0.05]) for k in range(6))
    gains = np.broadcast_to(lqr.gain, (3**6, 3, 6)).copy()
    small = GainTable(bps, gains, *(np.ones(3**6),) * 3)
    res = GainTableController(small, I, case).simulate(sc, I)
    x = np.hstack([res.sigma, res.omega_e])
    lo = np.array([b[0] for b in bps])
    hi = np.array([b[-1] for b in bps])
    expected = ((x < lo) | (x > hi)).any(axis=1).mean()
    assert 0.0 < expected < 1.0
    assert res.metrics["off_grid_fraction"] == expected


# --- run table, schema version 3 (and on) ---------------------------------------------------------------------


def test_new_metrics_are_run_columns():
    assert SCHEMA_VERSION == 6
    for name in FILLED_BEFORE_V3:
        assert name in METRIC_UNITS


@pytest.mark.skipif(not (GOLDEN / "runs.parquet").exists(), reason="no golden set")
def test_older_runs_tables_get_the_new_columns_filled():
    import pyarrow.parquet as pq

    stored = pq.read_table(GOLDEN / "runs.parquet").column_names
    runs, meta = read_runs(GOLDEN)
    missing = [c for c in (*FILLED_BEFORE_V5, *FILLED_BEFORE_V3, *FILLED_BEFORE_V6) if c not in stored]
    assert meta.get("filled_columns", []) == missing
    if set(FILLED_BEFORE_V3) & set(missing):
        np.testing.assert_array_equal(runs["max_command_torque_Nm"], runs["max_torque_Nm"])
        assert (runs["saturated_fraction"] == 0.0).all()
        assert runs["off_grid_fraction"].isna().all()


def test_one_pack_type_with_and_without_the_actuator(paper_cfg, paper_tables):
    """A limited law has the numba type of a plain one, and every sampled law one type: one compiled
    kernel for each of the two variants (tests/test_kernel_variants.py), whatever the controller."""
    import numba

    from sdre_cli.core.controllers import with_actuator

    case = paper_cfg.case("case2")
    plain = LqrController(paper_cfg.inertia, case).control_law(N_ORBIT)
    table = GainTableController(paper_tables["case2"], paper_cfg.inertia, case).control_law(N_ORBIT)
    limited = with_actuator(table, np.array([0.02, 0.02, 0.01]), None)
    assert numba.typeof(plain) == numba.typeof(limited) == numba.typeof(with_actuator(plain, None, None))
    wrapped = with_actuator(table, np.array([0.02, 0.02, 0.01]), 0.5)
    assert numba.typeof(wrapped) == numba.typeof(with_actuator(plain, None, 2.0)) != numba.typeof(plain)
