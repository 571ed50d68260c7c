"""Cross-validation against Basilisk (issue #14): the paper scenario flown in an independent simulator.

Basilisk (AVS Lab, ``pip install 'sdre-cli[validate]'``) integrates the rigid body in the inertial
frame with its own orbit, MRP kinematics and gravity-gradient effector; only the control law is
sdre's (``tests/basilisk_scenario.py``). sdre integrates the error coordinates of docs/model.md
§M1-§M2 relative to the orbit frame. A slip in a sign, a frame or a feedforward term of those
equations would show as a difference in the attitude and the torque histories.

The runs: case 2 of configs/paper.yaml for 3000 s with a 0.1 s sampled controller (§M11), (a)
nominal, (b) the perturbed inertia of run 1 of level ``10pct`` (§M9), (c) nominal with the gravity
gradient (§M2a; Basilisk's ``GravityGradientEffector``). Tolerances: 1e-6 in sigma and 1e-8 N m in
torque (the issue's target). Basilisk's fixed-step RK4 at the 0.1 s control period already agrees
with sdre to round-off (at most 2.0e-15 in sigma and 1.2e-17 N m; README "Validation" has the
step-size study), so the tolerances leave room for platform round-off and nothing else.

Without bsk the tests skip, saying how to install it; under ``CI=true`` a missing bsk fails them,
so that a broken install cannot pass as a skip.
"""

from __future__ import annotations

import functools
import os
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.basilisk

INSTALL_HINT = "pip install 'sdre-cli[validate]'"

SIGMA_TOL = 1e-6
"""Largest accepted ``|d sigma|`` (-), any axis, any sample (issue #14)."""

TORQUE_TOL = 1e-8
"""Largest accepted ``|d tau|`` (N m), any axis, any sample (issue #14)."""

DYNAMICS_STEP_S = 0.1
"""Basilisk's RK4 step (s): the control period. Finer steps change nothing above round-off
(README "Validation"), and each run costs about 5 s of the CI budget at this step."""

PAPER = Path(__file__).resolve().parents[1] / "configs" / "paper.yaml"

RUNS = ("nominal", "10pct-run1", "gravity-gradient")


def _basilisk():
    """The scenario module; skips (or fails under ``CI=true``) when Basilisk cannot be imported."""
    try:
        import Basilisk  # noqa: F401
    except ImportError as exc:
        reason = f"Basilisk (bsk) is not installed ({exc}); install it with {INSTALL_HINT}"
        if os.environ.get("CI") == "true":
            pytest.fail(f"CI=true and {reason}", pytrace=False)
        pytest.skip(reason)
    import basilisk_scenario

    return basilisk_scenario


@functools.cache
def _controller():
    from sdre_cli.study.config import load_config
    from sdre_cli.study.simulate import GainTableController
    from sdre_cli.study.tables import build_case_table

    cfg = load_config(PAPER)
    case = cfg.case("case2")
    return cfg, GainTableController(build_case_table(cfg, case), cfg.inertia, case)


def _run_setup(name: str) -> tuple[np.ndarray, bool]:
    """True inertia (kg m^2) and gravity gradient of one run."""
    from sdre_cli.study.dispersion import sample_run

    cfg, _ = _controller()
    if name == "10pct-run1":
        level = next(lv for lv in cfg.montecarlo.levels if lv.name == "10pct")
        I_t, _, sigma0, omega0 = sample_run(cfg.inertia, level, cfg.montecarlo.seed, 1, cfg.sigma0, cfg.omega0_rad_s)
        # The level disperses the inertia only: the scenario's initial state is the nominal one.
        assert np.array_equal(sigma0, cfg.sigma0) and np.array_equal(omega0, cfg.omega0_rad_s)
        return I_t, False
    return cfg.inertia, name == "gravity-gradient"


@functools.cache
def _sdre(name: str):
    bsk = _basilisk()
    cfg, ctrl = _controller()
    I_t, gg = _run_setup(name)
    return bsk.sdre_reference(cfg, ctrl, I_t, gg)


@functools.cache
def _flown(name: str):
    bsk = _basilisk()
    cfg, ctrl = _controller()
    I_t, gg = _run_setup(name)
    return bsk.fly_config(cfg, ctrl, I_t, gg, DYNAMICS_STEP_S)


def test_orbit_frame_and_attitude_conversions_match_basilisk_and_model_conventions():
    """The flight software's frame and MRP conversions against Basilisk's RigidBodyKinematics and sdre's convention.

    The frame built from (r, v) is right-handed, ``z`` to nadir, ``x`` along track, and turns at
    ``[0, -n, 0]`` in its own axes (docs/model.md §M1); both codes use the passive MRP DCM.
    """
    bsk = _basilisk()
    from Basilisk.utilities import RigidBodyKinematics as rbk

    from sdre_cli.core.attitude import mrp_to_dcm
    from sdre_cli.core.orbit import MU_EARTH_M3_S2, R_EARTH_M

    cfg, _ = _controller()
    a = R_EARTH_M + cfg.altitude_km * 1e3
    # An inclined circular orbit, so no axis lines up by accident.
    r = a * np.array([0.6, -0.48, 0.64])
    v_dir = np.cross([0.0, 0.3, 1.0], r)
    v = np.sqrt(MU_EARTH_M3_S2 / a) * v_dir / np.linalg.norm(v_dir)
    C_ON, omega_ON_N = bsk.orbit_frame(r, v)
    np.testing.assert_allclose(C_ON @ C_ON.T, np.eye(3), atol=1e-15)
    assert np.linalg.det(C_ON) == pytest.approx(1.0, abs=1e-15)
    np.testing.assert_allclose(C_ON[2], -r / a, atol=1e-15)  # z to nadir
    np.testing.assert_allclose(C_ON[0], v / np.linalg.norm(v), atol=1e-15)  # x along track (circular)
    np.testing.assert_allclose(C_ON @ omega_ON_N, [0.0, -cfg.mean_motion_rad_s, 0.0], rtol=0, atol=1e-17)

    rng = np.random.default_rng(14)
    # Attitudes up to 360 deg (|sigma| up to 1.5, both MRP sets), so every branch of Sheppard's method runs.
    for sigma in rng.uniform(-1.5, 1.5, size=(200, 3)):
        C = np.asarray(rbk.MRP2C(sigma))
        np.testing.assert_allclose(bsk.mrp_to_dcm(sigma), C, atol=1e-15)
        np.testing.assert_allclose(mrp_to_dcm(sigma), C, atol=1e-15)
        short = np.asarray(rbk.MRP2C(rbk.C2MRP(C)))  # Basilisk's set may differ; the attitude may not
        assert np.linalg.norm(bsk.dcm_to_mrp(C)) <= 1.0 + 1e-15
        np.testing.assert_allclose(bsk.mrp_to_dcm(bsk.dcm_to_mrp(C)), short, atol=1e-14)
        omega_BN_B = rng.normal(scale=1e-2, size=3)
        sigma_BO, omega_BO_B = bsk.relative_state(r, v, sigma, omega_BN_B)
        np.testing.assert_allclose(bsk.mrp_to_dcm(sigma_BO), C @ C_ON.T, atol=1e-14)
        np.testing.assert_allclose(omega_BO_B, omega_BN_B - C @ omega_ON_N, atol=1e-17)


@pytest.mark.parametrize("name", RUNS)
def test_basilisk_agrees_with_sdre(name):
    """Attitude relative to the orbit frame and torque, Basilisk against sdre, at every output sample (1 s).

    The torque of a sample is the one held over the interval it opens; at t = T, the one held over
    the last interval, which it closes (docs/model.md §M11, :func:`basilisk_scenario.max_differences`).
    """
    bsk = _basilisk()
    run, ref = _flown(name), _sdre(name)
    assert ref.t[-1] == pytest.approx(3000.0) and run.t[-1] == pytest.approx(3000.0)
    d_sigma, d_tau = bsk.max_differences(run, ref)
    # One assertion for both, so that a failure reports the torque too.
    assert d_sigma <= SIGMA_TOL and d_tau <= TORQUE_TOL, (
        f"{name}: max |d sigma| = {d_sigma:.3e} (tolerance {SIGMA_TOL:g}), "
        f"max |d tau| = {d_tau:.3e} N m (tolerance {TORQUE_TOL:g} N m)"
    )
    # The comparison is not of two idle runs: the law works hard and the attitude settles.
    assert np.max(np.abs(ref.tau)) > 1e-3
    assert np.max(np.abs(ref.sigma[0])) > 0.3 and np.max(np.abs(ref.sigma[-1])) < 1e-2
    # Basilisk's orbit stayed on sdre's circle (its own integration of r, with sdre's mu and a).
    cfg, _ = _controller()
    from sdre_cli.core.orbit import R_EARTH_M

    assert np.max(np.abs(run.radius_m / (R_EARTH_M + cfg.altitude_km * 1e3) - 1.0)) < 1e-12


def test_perturbed_and_gravity_gradient_runs_differ_from_nominal_beyond_tolerance():
    """Runs (b) and (c) test something of their own: each moves the torque far more than the tolerance."""
    _basilisk()
    nominal = _sdre("nominal")
    for name, at_least in (("10pct-run1", 1e-5), ("gravity-gradient", 1e-7)):
        other = _sdre(name)
        assert np.max(np.abs(other.tau - nominal.tau)) > at_least, name
