"""Metrics-only runs (docs/model.md §M13): the kernel skips the torque of the output samples that
provably change no metric, and the metrics stay the same, bit for bit."""

from dataclasses import replace

import numpy as np
import pytest

from sdre_cli.core.attitude import shadow_set
from sdre_cli.core.controllers import command_bound, initial_law_state, interp_cache
from sdre_cli.core.engine import make_plant, make_samples, make_step_control, simulate_kernel
from sdre_cli.core.gain_table import GainTable
from sdre_cli.core.metrics import ACC_EVALUATED, sample_metrics
from sdre_cli.study.simulate import LqrController, Scenario, make_controller

SCENARIOS = {
    "plain": {},
    "saturated": {"torque_limit_Nm": np.array([0.02, 0.015, 0.02])},
    "held": {"control_period_s": 2.5},
    "gravity gradient": {"gravity_gradient": True},
    "large error": {"sigma0": np.array([0.6, -0.5, 0.4]), "omega0_rad_s": np.radians([0.3, -0.2, 0.25])},
}


def _scenario(cfg, **changes) -> Scenario:
    return replace(Scenario.from_config(cfg), **changes)


def _same(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(a[k] == b[k] or (np.isnan(a[k]) and np.isnan(b[k])) for k in a)


def _small_table(cfg):
    """A grid that the runs leave (gains clamped at its edge), holding the case-2 LQR gain varied per point."""
    lqr = LqrController(cfg.inertia, cfg.case("case2"))
    bps = tuple(np.array([-0.1, 0.0, 0.1]) if k < 3 else np.radians([-0.05, 0.0, 0.05]) for k in range(6))
    scale = 1.0 + 0.3 * np.sin(np.arange(3**6))[:, None, None]
    return GainTable(bps, lqr.gain * scale, *(np.ones(3**6),) * 3)


@pytest.mark.parametrize("scenario", list(SCENARIOS))
@pytest.mark.parametrize("controller", ["sdre-table", "lqr", "sdre-online", "small table"])
def test_metrics_only_runs_have_the_same_metrics(paper_cfg, paper_tables, controller, scenario):
    case = paper_cfg.case("case1")  # the case whose torque saturates at 0.02 N m
    if controller == "small table":
        ctl = make_controller("sdre-table", _small_table(paper_cfg), paper_cfg.inertia, case)
    else:
        ctl = make_controller(controller, paper_tables["case1"], paper_cfg.inertia, case)
    sc = _scenario(paper_cfg, **SCENARIOS[scenario])
    S = np.diag(np.sqrt([1.08, 0.93, 1.02]))
    I_t = S @ paper_cfg.inertia @ S
    full = ctl.simulate(sc, I_t)
    lean = ctl.simulate(sc, I_t, keep_trajectory=False)
    assert full.status == lean.status == "ok"
    assert _same(full.metrics, lean.metrics), (full.metrics, lean.metrics)
    assert (full.n_steps, full.n_rejected) == (lean.n_steps, lean.n_rejected)
    assert lean.t is None and lean.sigma is None and lean.tau is None and lean.tau_command is None
    if scenario == "saturated" and controller != "small table":  # (its case-2 gain does not saturate)
        assert 0.0 < full.metrics["saturated_fraction"] < 1.0
    if controller == "small table" and scenario == "plain":
        assert 0.0 < full.metrics["off_grid_fraction"] < 1.0
    # The metrics are those of the stored samples (the definitions of sdre_cli.core.metrics).
    m = full.metrics
    assert m["max_torque_Nm"] == np.abs(full.tau).max()
    assert m["max_torque_norm_Nm"] == np.sqrt((full.tau**2).sum(axis=1)).max()
    assert m["max_command_torque_Nm"] == np.abs(full.tau_command).max()
    # The RMS torque rides with the state, as the effort does: bit for bit above, and the same quadrature.
    assert 0.0 < m["rms_torque_Nm"] <= m["max_torque_norm_Nm"]


def test_a_failed_run_has_the_same_metrics(paper_cfg, paper_tables):
    ctl = make_controller("sdre-table", paper_tables["case2"], paper_cfg.inertia, paper_cfg.case("case2"))
    sc = _scenario(paper_cfg)
    sc = replace(sc, simulation=replace(sc.simulation, max_steps=60))
    full = ctl.simulate(sc, paper_cfg.inertia)
    lean = ctl.simulate(sc, paper_cfg.inertia, keep_trajectory=False)
    assert full.status == lean.status == "failed" and full.reason == lean.reason
    assert _same(full.metrics, lean.metrics)
    good = np.isfinite(full.sigma).all(axis=1)
    assert 0 < good.sum() < len(good)
    assert full.metrics["max_torque_Nm"] == np.abs(full.tau[good]).max()
    assert np.isnan(full.metrics["settling_time_s"])


def _evaluated(ctl, cfg, keep: bool) -> tuple[int, int]:
    sc = Scenario.from_config(cfg)
    sim = sc.simulation
    law = ctl.control_law(sc.mean_motion_rad_s)
    samples = make_samples(sim.output_times(), keep_torque=keep)
    metrics = sample_metrics(1.0)
    simulate_kernel(
        np.concatenate([sc.sigma0, sc.omega0_rad_s]),
        make_plant(cfg.inertia, sc.mean_motion_rad_s),
        law,
        initial_law_state(law),
        make_step_control(sim.rtol, sim.atol_sigma, sim.atol_omega_rad_s, sim.max_steps, sim.omega_limit_rad_s),
        samples,
        metrics,
        interp_cache(law),
    )
    return int(metrics.acc[ACC_EVALUATED]), len(samples.t)


def test_most_torques_are_skipped_but_never_the_online_sdres(paper_cfg, paper_tables):
    """Case 2 evaluates the torque at about a tenth of its 3,001 samples; the exact SDRE at all of them
    (each solve warm-starts the next, so skipping one would change the run)."""
    case = paper_cfg.case("case2")
    table = make_controller("sdre-table", paper_tables["case2"], paper_cfg.inertia, case)
    evaluated, n = _evaluated(table, paper_cfg, keep=False)
    assert n == 3001 and 0 < evaluated < 0.15 * n
    assert _evaluated(table, paper_cfg, keep=True) == (n, n)
    online = make_controller("sdre-online", None, paper_cfg.inertia, case)
    assert _evaluated(online, paper_cfg, keep=False) == (n, n)


@pytest.mark.parametrize("controller", ["sdre-table", "lqr", "small table"])
def test_the_command_bound_holds_at_every_sample(paper_cfg, paper_tables, controller):
    """|command_i| <= b_i at every stored sample, the bound computed without the gain; and near the
    peak it is not loose by orders of magnitude (else nothing would be skipped)."""
    case = paper_cfg.case("case1")
    table = _small_table(paper_cfg) if controller == "small table" else paper_tables["case1"]
    ctl = make_controller("sdre-table" if controller != "lqr" else "lqr", table, paper_cfg.inertia, case)
    sc = _scenario(paper_cfg, **SCENARIOS["large error"])
    res = ctl.simulate(sc, paper_cfg.inertia)
    law = ctl.control_law(sc.mean_motion_rad_s)
    bounds = np.array([command_bound(law, shadow_set(tuple(s)), tuple(w)) for s, w in zip(res.sigma, res.omega_e)])
    assert (np.abs(res.tau_command) <= bounds).all()
    ratio = np.abs(res.tau_command).max(axis=1) / bounds.max(axis=1)
    assert ratio[0] > 0.1
