"""Issue 12: actuator limit, gravity gradient, control period, initial-condition dispersion,
final-pointing requirement, robustness sweep and its report."""

import copy
import math

import numpy as np
import pandas as pd
import pytest
import yaml
from conftest import PAPER, ROOT
from scipy.spatial.transform import Rotation

from sdre_cli.core.attitude import mrp_to_dcm
from sdre_cli.errors import ConfigError
from sdre_cli.study.config import Level, Requirements, config_levels, load_config, parse_config, sweep_levels, with_runs
from sdre_cli.study.dispersion import (
    rotate_attitude,
    sample_inertia,
    sample_inertia_rng,
    sample_initial_state,
    sample_run,
)
from sdre_cli.study.summary import (
    PASS_FRACTION,
    largest_passing_level,
    requirement_flags,
    scenario_summary,
    sweep_table,
    wilson_interval,
)

BASE = yaml.safe_load(PAPER.read_text())
SIGMA0 = np.array([0.3333, -0.3333, -0.3333])


def _cfg(**changes):
    d = copy.deepcopy(BASE)
    for path, value in changes.items():
        node = d
        keys = path.split("__")
        for k in keys[:-1]:
            node = node.setdefault(k, {})
        if value is _DELETE:
            del node[keys[-1]]
        else:
            node[keys[-1]] = value
    return d


_DELETE = object()


def _error(d, *parts):
    with pytest.raises(ConfigError) as exc:
        parse_config(d, "x.yaml")
    msg = str(exc.value)
    assert "\n" not in msg and len(msg) < 300, msg
    assert msg.startswith("x.yaml: "), msg
    for p in parts:
        assert p in msg, (p, msg)
    return msg


SWEEP = {"mode": "principal", "percent": [0, 5, 10, 12.5], "axis_angle_deg_per_percent": 0.5}


# ---------------------------------------------------------------- config keys


def test_new_keys_parse_and_enter_the_hash_only_when_set():
    paper = parse_config(copy.deepcopy(BASE), "p.yaml")
    assert paper.torque_limit_Nm is None and paper.gravity_gradient is False
    assert paper.simulation.control_period_s is None and paper.requirements.final_angle_max_deg is None
    for key in ("actuator", "environment"):
        assert key not in paper.normalized
    assert "control_period_s" not in paper.normalized["simulation"]
    assert "final_angle_max_deg" not in paper.normalized["requirements"]
    assert all("initial_angle_deg" not in lv for lv in paper.normalized["montecarlo"]["levels"])
    assert load_config(PAPER).config_hash == paper.config_hash

    d = _cfg(
        actuator__torque_limit_Nm=0.02,
        environment__gravity_gradient=True,
        simulation__control_period_s=0.5,
        requirements__final_angle_max_deg=0.25,
    )
    d["montecarlo"]["levels"][0].update(initial_angle_deg=20, initial_rate_deg_s=0.05)
    cfg = parse_config(d, "x.yaml")
    np.testing.assert_array_equal(cfg.torque_limit_Nm, [0.02, 0.02, 0.02])
    assert cfg.torque_limit_Nm.shape == (3,) and cfg.torque_limit_Nm.dtype == float
    assert cfg.gravity_gradient is True
    assert cfg.simulation.control_period_s == 0.5
    assert cfg.requirements.final_angle_max_deg == 0.25
    lv0, lv1 = cfg.montecarlo.levels
    assert (lv0.initial_angle_deg, lv0.initial_rate_deg_s) == (20.0, 0.05) and lv0.has_initial_dispersion
    assert lv1.initial_angle_deg is None and not lv1.has_initial_dispersion
    n = cfg.normalized
    assert n["actuator"] == {"torque_limit_Nm": [0.02, 0.02, 0.02]}
    assert n["environment"] == {"gravity_gradient": True}
    assert n["simulation"]["control_period_s"] == 0.5
    assert n["requirements"]["final_angle_max_deg"] == 0.25
    assert n["montecarlo"]["levels"][0]["initial_angle_deg"] == 20.0
    assert "initial_angle_deg" not in n["montecarlo"]["levels"][1]
    assert cfg.config_hash != paper.config_hash
    # Each key changes the hash on its own.
    hashes = {paper.config_hash}
    for k, v in [
        ("actuator__torque_limit_Nm", 0.02),
        ("environment__gravity_gradient", True),
        ("simulation__control_period_s", 1.0),
        ("requirements__final_angle_max_deg", 1.0),
    ]:
        hashes.add(parse_config(_cfg(**{k: v}), "x.yaml").config_hash)
    assert len(hashes) == 5
    # A list of three limits; a false gravity_gradient is the default (same hash as absent).
    three = parse_config(_cfg(actuator__torque_limit_Nm=[0.01, 0.02, 0.03]), "x.yaml")
    np.testing.assert_array_equal(three.torque_limit_Nm, [0.01, 0.02, 0.03])
    assert parse_config(_cfg(environment__gravity_gradient=False), "x.yaml").config_hash == paper.config_hash
    # --runs keeps the new keys.
    again = with_runs(cfg, 3)
    assert again.montecarlo.runs == 3 and again.normalized["actuator"] == n["actuator"]


@pytest.mark.parametrize(
    "changes,parts",
    [
        ({"actuator__torque_limit_Nm": 0}, ["actuator.torque_limit_Nm:", "must be > 0"]),
        ({"actuator__torque_limit_Nm": -0.02}, ["actuator.torque_limit_Nm:", "must be > 0"]),
        ({"actuator__torque_limit_Nm": [0.02, 0, 0.02]}, ["actuator.torque_limit_Nm[1]:", "must be > 0"]),
        ({"actuator__torque_limit_Nm": [0.02, 0.02]}, ["actuator.torque_limit_Nm:", "3 entries"]),
        ({"actuator__torque_limit_Nm": "big"}, ["actuator.torque_limit_Nm:", "finite number"]),
        ({"actuator__torque_limit_Nm": math.nan}, ["actuator.torque_limit_Nm:", "finite number"]),
        ({"actuator__max_torque": 1}, ["actuator.max_torque:", "unknown key"]),
        ({"environment__gravity_gradient": "yes"}, ["environment.gravity_gradient:", "true or false"]),
        ({"environment__gravity_gradient": 1}, ["environment.gravity_gradient:", "true or false"]),
        ({"environment__drag": True}, ["environment.drag:", "unknown key"]),
        ({"simulation__control_period_s": 0}, ["simulation.control_period_s:", "must be > 0"]),
        ({"simulation__control_period_s": -1}, ["simulation.control_period_s:", "must be > 0"]),
        ({"simulation__control_period_s": 3001}, ["simulation.control_period_s:", "horizon_s"]),
        ({"requirements__final_angle_max_deg": 0}, ["requirements.final_angle_max_deg:", "must be > 0"]),
        ({"requirements__final_angle_max_deg": 200}, ["requirements.final_angle_max_deg:", "<= 180"]),
    ],
)
def test_bad_new_keys(changes, parts):
    _error(_cfg(**changes), *parts)


@pytest.mark.parametrize(
    "extra,parts",
    [
        ({"initial_angle_deg": 180.5}, ["montecarlo.levels[0].initial_angle_deg:", "<= 180"]),
        ({"initial_angle_deg": -1}, ["montecarlo.levels[0].initial_angle_deg:", ">= 0"]),
        ({"initial_rate_deg_s": -0.1}, ["montecarlo.levels[0].initial_rate_deg_s:", ">= 0"]),
        ({"initial_rate_deg_s": 500}, ["montecarlo.levels[0].initial_rate_deg_s:", "omega_limit_rad_s"]),
        ({"initial_rate_deg_s": "fast"}, ["montecarlo.levels[0].initial_rate_deg_s:", "finite number"]),
    ],
)
def test_bad_initial_dispersion(extra, parts):
    d = copy.deepcopy(BASE)
    d["montecarlo"]["levels"][0].update(extra)
    _error(d, *parts)


def test_initial_angle_of_180_is_accepted():
    d = copy.deepcopy(BASE)
    d["montecarlo"]["levels"][0]["initial_angle_deg"] = 180
    assert parse_config(d, "x.yaml").montecarlo.levels[0].initial_angle_deg == 180.0


# ---------------------------------------------------------------- sweep


def _sweep_cfg(sweep=SWEEP, **mc):
    d = copy.deepcopy(BASE)
    del d["montecarlo"]["levels"]
    d["montecarlo"]["sweep"] = copy.deepcopy(sweep)
    d["montecarlo"].update(mc)
    return d


def test_sweep_expands_into_levels():
    cfg = parse_config(_sweep_cfg(), "x.yaml")
    lv = cfg.montecarlo.levels
    assert [x.name for x in lv] == ["0pct", "5pct", "10pct", "12.5pct"]
    assert [x.percent for x in lv] == [0.0, 5.0, 10.0, 12.5]
    assert [x.axis_angle_deg for x in lv] == [0.0, 2.5, 5.0, 6.25]
    assert {x.mode for x in lv} == {"principal"}
    assert all(x.initial_angle_deg is None and x.initial_rate_deg_s is None for x in lv)
    # The normalized config keeps the sweep as written; the levels are derived from it.
    mc = cfg.normalized["montecarlo"]
    assert "levels" not in mc
    assert mc["sweep"] == {"mode": "principal", "percent": [0.0, 5.0, 10.0, 12.5], "axis_angle_deg_per_percent": 0.5}
    assert sweep_levels(mc["sweep"]) == lv
    assert [x["name"] for x in config_levels(cfg.normalized)] == ["0pct", "5pct", "10pct", "12.5pct"]
    assert config_levels(load_config(PAPER).normalized) == load_config(PAPER).normalized["montecarlo"]["levels"]
    # Another sweep, another hash; --runs keeps the sweep.
    other = parse_config(_sweep_cfg({**SWEEP, "axis_angle_deg_per_percent": 0.4}), "x.yaml")
    assert other.config_hash != cfg.config_hash
    assert with_runs(cfg, 2).normalized["montecarlo"]["sweep"] == mc["sweep"]
    # Initial-condition dispersion is carried to every level.
    ic = parse_config(_sweep_cfg({**SWEEP, "initial_angle_deg": 10, "initial_rate_deg_s": 0.01}), "x.yaml")
    assert {(x.initial_angle_deg, x.initial_rate_deg_s) for x in ic.montecarlo.levels} == {(10.0, 0.01)}
    assert ic.normalized["montecarlo"]["sweep"]["initial_angle_deg"] == 10.0


@pytest.mark.parametrize(
    "sweep,parts",
    [
        ({**SWEEP, "percent": []}, ["montecarlo.sweep.percent:", "non-empty list"]),
        ({**SWEEP, "percent": 5}, ["montecarlo.sweep.percent:", "non-empty list"]),
        ({**SWEEP, "percent": [0, 100]}, ["montecarlo.sweep.percent[1]:", "< 100"]),
        ({**SWEEP, "percent": [0, -5]}, ["montecarlo.sweep.percent[1]:", ">= 0"]),
        ({**SWEEP, "percent": [5, 5.0]}, ["montecarlo.sweep.percent[1]:", "duplicate"]),
        ({**SWEEP, "axis_angle_deg_per_percent": 20}, ["montecarlo.sweep.axis_angle_deg_per_percent:", "180"]),
        ({**SWEEP, "axis_angle_deg_per_percent": -1}, ["montecarlo.sweep.axis_angle_deg_per_percent:", ">= 0"]),
        ({**SWEEP, "mode": "elementwise"}, ["montecarlo.sweep.axis_angle_deg_per_percent:", "principal"]),
        ({**SWEEP, "mode": "spherical"}, ["montecarlo.sweep.mode:", "one of"]),
        ({**SWEEP, "initial_angle_deg": 181}, ["montecarlo.sweep.initial_angle_deg:", "<= 180"]),
        ({**SWEEP, "levels": 3}, ["montecarlo.sweep.levels:", "unknown key"]),
        ("0 to 50", ["montecarlo.sweep:", "mapping"]),
    ],
)
def test_bad_sweeps(sweep, parts):
    _error(_sweep_cfg(sweep), *parts)


def test_sweep_beside_levels_is_refused():
    d = copy.deepcopy(BASE)
    d["montecarlo"]["sweep"] = copy.deepcopy(SWEEP)
    _error(d, "montecarlo.sweep:", "beside montecarlo.levels")


def test_shipped_configs():
    sweep = load_config(ROOT / "configs" / "sweep.yaml")
    lv = sweep.montecarlo.levels
    assert [x.name for x in lv] == [f"{p}pct" for p in range(0, 55, 5)]
    assert [x.axis_angle_deg for x in lv] == [0.5 * p for p in range(0, 55, 5)]
    assert sweep.montecarlo.runs == 200 and [c.name for c in sweep.cases] == ["case1", "case2", "case3", "case4"]
    np.testing.assert_array_equal(sweep.torque_limit_Nm, [0.02] * 3)
    assert sweep.gravity_gradient and sweep.requirements.final_angle_max_deg is not None
    assert (sweep.simulation.horizon_s, sweep.simulation.output_step_s) == (3000.0, 1.0)
    sat = load_config(ROOT / "configs" / "saturation.yaml")
    paper = load_config(PAPER)
    np.testing.assert_array_equal(sat.torque_limit_Nm, [0.02] * 3)
    assert sat.montecarlo.levels == paper.montecarlo.levels and sat.cases == paper.cases
    assert {k: v for k, v in sat.normalized.items() if k not in ("name", "actuator")} == {
        k: v for k, v in paper.normalized.items() if k != "name"
    }


# ---------------------------------------------------------------- initial-condition dispersion


def test_rotate_attitude_matches_scipy(rng):
    for _ in range(50):
        sigma0 = rng.uniform(-0.6, 0.6, 3)
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        angle = rng.uniform(0, np.pi)
        s = rotate_attitude(sigma0, axis, angle)
        assert np.linalg.norm(s) <= 1 + 1e-12
        # Passive DCMs: R(sigma) is the transpose of scipy's (active) matrix of the same rotation vector.
        C0 = Rotation.from_mrp(sigma0).as_matrix().T
        D = Rotation.from_rotvec(axis * angle).as_matrix().T
        np.testing.assert_allclose(mrp_to_dcm(s), D @ C0, atol=1e-12)
        np.testing.assert_allclose(mrp_to_dcm(sigma0), C0, atol=1e-12)
        rel = Rotation.from_matrix(mrp_to_dcm(s) @ mrp_to_dcm(sigma0).T)
        assert rel.magnitude() == pytest.approx(angle, abs=1e-9)


def test_initial_dispersion_bounds_and_pairing(paper_cfg):
    nominal = paper_cfg.inertia
    plain = Level("20pct", "principal", 20.0, 10.0)
    ic = Level("20pct", "principal", 20.0, 10.0, initial_angle_deg=30.0, initial_rate_deg_s=0.05)
    omega0 = np.radians([0.01, -0.02, 0.0])
    angles, rates = [], []
    for run in range(0, 300):
        I, redraws, sigma, omega = sample_run(nominal, ic, 7, run, SIGMA0, omega0)
        I_plain, redraws_plain = sample_inertia(nominal, plain, 7, run)
        np.testing.assert_array_equal(I, I_plain)  # the inertia samples do not move
        assert redraws == redraws_plain
        if run == 0:
            np.testing.assert_array_equal(sigma, SIGMA0)
            np.testing.assert_array_equal(omega, omega0)
            continue
        assert np.linalg.norm(sigma) <= 1 + 1e-12
        rel = Rotation.from_matrix(mrp_to_dcm(sigma) @ mrp_to_dcm(SIGMA0).T)
        angles.append(np.degrees(rel.magnitude()))
        rates.append(np.degrees(omega - omega0))
        # The same (seed, level, run) gives the same state, whatever the case: paired.
        again = sample_run(nominal, ic, 7, run, SIGMA0, omega0)
        np.testing.assert_array_equal(again[2], sigma)
        np.testing.assert_array_equal(again[3], omega)
    angles, rates = np.array(angles), np.array(rates)
    assert angles.min() >= 0 and angles.max() <= 30 + 1e-9
    assert angles.max() > 25 and angles.min() < 5  # the whole range is used
    assert np.abs(rates).max() <= 0.05 + 1e-12 and np.abs(rates).max() > 0.045
    # Another run or seed gives another state.
    a = sample_run(nominal, ic, 7, 5, SIGMA0, omega0)
    assert not np.array_equal(a[2], sample_run(nominal, ic, 8, 5, SIGMA0, omega0)[2])
    assert not np.array_equal(a[2], sample_run(nominal, ic, 7, 6, SIGMA0, omega0)[2])


def test_initial_state_only_rate_or_only_angle(paper_cfg):
    nominal = paper_cfg.inertia
    rate = Level("x", "principal", 10.0, 5.0, initial_rate_deg_s=0.1)
    _, _, rng = sample_inertia_rng(nominal, rate, 3, 4)
    sigma, omega = sample_initial_state(SIGMA0, np.zeros(3), rate, 4, rng)
    np.testing.assert_array_equal(sigma, SIGMA0)
    assert np.all(np.abs(np.degrees(omega)) <= 0.1) and np.any(omega != 0)
    angle = Level("x", "principal", 10.0, 5.0, initial_angle_deg=5.0)
    _, _, rng = sample_inertia_rng(nominal, angle, 3, 4)
    sigma, omega = sample_initial_state(SIGMA0, np.zeros(3), angle, 4, rng)
    np.testing.assert_array_equal(omega, np.zeros(3))
    assert not np.array_equal(sigma, SIGMA0)
    assert sample_inertia_rng(nominal, angle, 3, 0)[2] is None


# ---------------------------------------------------------------- requirements and the Wilson interval


def test_wilson_interval_known_values():
    # k = 197, n = 200 by hand: p = 0.985, z^2 = 3.8416,
    # (p + z^2/2n - z sqrt(p(1-p)/n + z^2/4n^2)) / (1 + z^2/n) = (0.994604 - 0.019392) / 1.019208 = 0.95683
    lo, hi = wilson_interval(197, 200)
    assert lo == pytest.approx(0.956834, abs=2e-6)
    assert hi == pytest.approx(0.994886, abs=2e-6)
    # With 200 runs a lower bound >= 0.95 allows at most three failures.
    assert wilson_interval(197, 200)[0] >= 0.95 > wilson_interval(196, 200)[0]
    assert max(f for f in range(201) if wilson_interval(200 - f, 200)[0] >= 0.95) == 3
    assert wilson_interval(200, 200) == (pytest.approx(200 / (200 + 1.96**2)), 1.0)
    assert wilson_interval(0, 10)[0] == 0.0
    assert all(math.isnan(v) for v in wilson_interval(0, 0))
    for k, n in [(0, 1), (3, 7), (50, 100), (99, 100)]:
        lo, hi = wilson_interval(k, n)
        assert 0 <= lo <= k / n <= hi <= 1
        # The bounds solve |p_hat - p| = z sqrt(p (1 - p) / n).
        for b in (lo, hi):
            if 0 < b < 1:
                assert abs(k / n - b) == pytest.approx(1.96 * math.sqrt(b * (1 - b) / n), rel=1e-9)
    with pytest.raises(ValueError):
        wilson_interval(5, 4)


def _runs(case, level, n_fail, n=200, final=0.1):
    rows = [dict(case=case, level=level, run=0, status="ok", max_torque_Nm=0.01, settling_time_s=100.0)]
    for r in range(1, n + 1):
        rows.append(
            dict(
                case=case,
                level=level,
                run=r,
                status="ok",
                max_torque_Nm=0.01,
                settling_time_s=2000.0 if r <= n_fail else 100.0,
            )
        )
    df = pd.DataFrame(rows)
    df["final_angle_deg"] = final
    df["effort_Nms"] = 1.0
    df["reason"] = ""
    return df


def test_final_pointing_requirement():
    runs = pd.concat([_runs("a", "x", 0, n=4, final=0.1), _runs("b", "x", 0, n=4, final=0.5)], ignore_index=True)
    runs.loc[runs["run"] == 2, "final_angle_deg"] = np.nan
    base = requirement_flags(runs, Requirements())
    assert "final_pointing_ok" not in base and base["meets_requirements"].all()
    flags = requirement_flags(runs, Requirements(final_angle_max_deg=0.25))
    assert list(flags["final_pointing_ok"]) == [True, True, False, True, True] + [False] * 5
    assert (flags["meets_requirements"] == flags["final_pointing_ok"]).all()
    s = scenario_summary(runs, Requirements(final_angle_max_deg=0.25))
    assert list(s["frac_final_pointing_ok"]) == [0.8, 0.0]
    assert list(s["frac_meets_requirements"]) == [0.8, 0.0]
    assert "frac_final_pointing_ok" not in scenario_summary(runs, Requirements())


def test_largest_passing_level_uses_the_lower_bound():
    levels = [{"name": f"{p}pct", "percent": p} for p in (0, 5, 10, 15)]
    runs = pd.concat(
        [_runs("a", "0pct", 0), _runs("a", "5pct", 3), _runs("a", "10pct", 4), _runs("a", "15pct", 30)]
        + [_runs("b", "0pct", 4), _runs("b", "5pct", 10), _runs("b", "10pct", 20), _runs("b", "15pct", 30)],
        ignore_index=True,
    )
    t = sweep_table(runs, Requirements(), levels)
    assert list(t["n"]) == [200] * 8  # the perturbed runs only
    assert list(t[t["case"] == "a"]["k"]) == [200, 197, 196, 170]
    assert list(t["passes"]) == [True, True, False, False, False, False, False, False]
    # 196 of 200 is 98 %, above 0.95, but its lower bound is not: it does not pass.
    row = t[(t["case"] == "a") & (t["level"] == "10pct")].iloc[0]
    assert row["fraction"] == 0.98 and row["wilson_low"] < PASS_FRACTION
    assert set(t["controller"]) == {"sdre-table"}  # runs without a controller column: the table controller
    assert largest_passing_level(t) == {("a", "sdre-table"): "5pct", ("b", "sdre-table"): None}
    # Per (case, controller): a second controller's runs are judged on their own.
    other = runs[runs["case"] == "a"].assign(controller="lqr")
    other.loc[other["level"] == "5pct", "settling_time_s"] = 2000.0  # every 5pct run of lqr misses
    both = pd.concat([runs.assign(controller="sdre-table"), other], ignore_index=True)
    t2 = sweep_table(both, Requirements(), levels)
    assert list(zip(t2["case"], t2["controller"]))[::4] == [("a", "sdre-table"), ("b", "sdre-table"), ("a", "lqr")]
    assert list(t2[t2["controller"] == "lqr"]["k"]) == [200, 0, 196, 170]
    assert largest_passing_level(t2) == {("a", "sdre-table"): "5pct", ("b", "sdre-table"): None, ("a", "lqr"): "0pct"}


# ---------------------------------------------------------------- a tiny sweep study, rendered


@pytest.fixture(scope="module")
def sweep_study(tmp_path_factory):
    from sdre_cli.pipeline import run_study

    d = _sweep_cfg({"mode": "principal", "percent": [0, 20], "axis_angle_deg_per_percent": 0.5, "initial_angle_deg": 5})
    d["name"] = "tinysweep"
    d["cases"] = d["cases"][:2]
    d["simulation"].update(horizon_s=400.0, output_step_s=40.0)
    d["montecarlo"].update(runs=3, batch_size=4)
    d["actuator"] = {"torque_limit_Nm": 0.02}
    d["requirements"]["final_angle_max_deg"] = 5.0
    cfg = parse_config(d, "tinysweep.yaml")
    out = tmp_path_factory.mktemp("sweep") / "tinysweep"
    runs = run_study(cfg, out, jobs=1, say=lambda m: None)
    return out, runs


def test_sweep_study_runs_and_disperses_initial_state(sweep_study):
    _, runs = sweep_study
    assert set(runs["level"]) == {"0pct", "20pct"} and len(runs) == 2 * 2 * 4
    # Paired: the same inertia for every case of a level.
    a = runs[runs["case"] == "case1"].reset_index(drop=True)
    b = runs[runs["case"] == "case2"].reset_index(drop=True)
    np.testing.assert_array_equal(a[["Ixx", "Iyy", "Izz", "Ixy"]], b[["Ixx", "Iyy", "Izz", "Ixy"]])
    # The 0pct level keeps the nominal inertia.
    zero = runs[runs["level"] == "0pct"]
    assert np.allclose(zero["Ixx"], 9.8194, atol=1e-12)


def test_sweep_report(sweep_study, tmp_path):
    from sdre_cli.report.build import build_report

    study, runs = sweep_study
    out = build_report(study, tmp_path / "rep", say=lambda m: None)
    page = (out / "index.html").read_text()
    assert "Robustness sweep" in page and "fig_sweep.png" in page
    assert "95 % Wilson" in page and "LOWER bound" in page
    assert "largest level meeting the requirements in &gt;= 95 % of runs" in page
    assert "met by construction" in page  # the actuator limit is set
    assert "final pointing" in page
    assert (out / "fig_sweep.png").stat().st_size > 10_000
    table = pd.read_csv(out / "sweep.csv")
    assert list(table["level"]) == ["0pct", "20pct", "0pct", "20pct"] and set(table["n"]) == {3}
    assert set(table["controller"]) == {"sdre-table"}
    t1 = pd.read_csv(out / "table1.csv")
    assert any(c.startswith("largest sweep level") for c in t1.columns)
    md = (out / "summary.md").read_text()
    assert "## Robustness sweep" in md and "LOWER bound" in md
    if "off_grid_fraction" in runs.columns:
        assert "left the gain table" in page


def test_report_without_sweep_has_no_sweep_section(tmp_path):
    from sdre_cli.report.montecarlo import off_grid_table
    from sdre_cli.report.names import Names
    from sdre_cli.report.sweep import Sweep
    from sdre_cli.report.verdict import actuator_text

    runs = _runs("a", "x", 0, n=3)
    config = {"montecarlo": {"levels": [{"name": "x", "percent": 1}]}}
    assert Sweep.of(runs, config, Requirements(), Names(runs, config)) is None
    assert (config.get("actuator") or {}).get("torque_limit_Nm") is None and off_grid_table(runs) is None
    assert actuator_text(None) == ""


def test_steady_state_pointing_under_gravity_gradient_is_reported(tmp_path):
    """The report's steady-state pointing error equals the mean principal angle of run 0 over the last
    500 s, computed here from the stored trajectory; the clipped torque never exceeds the limit."""
    from sdre_cli.pipeline import run_study
    from sdre_cli.report.build import build_report
    from sdre_cli.storage.results import read_trajectories

    d = yaml.safe_load(PAPER.read_text())
    d["cases"] = d["cases"][:2]
    d["montecarlo"].update(runs=1, levels=d["montecarlo"]["levels"][:1])
    d["simulation"].update(horizon_s=900.0, output_step_s=10.0)
    d["environment"] = {"gravity_gradient": True}
    d["actuator"] = {"torque_limit_Nm": 0.02}
    out = tmp_path / "gg"
    runs = run_study(parse_config(d, "gg.yaml"), out, jobs=1)
    assert runs["max_torque_Nm"].max() <= 0.02 + 1e-15
    assert runs.loc[runs["case"] == "case1", "max_command_torque_Nm"].min() > 0.02  # case 1 saturates
    assert runs.loc[runs["case"] == "case1", "saturated_fraction"].min() > 0
    md = (build_report(out, say=lambda m: None) / "summary.md").read_text()
    assert "## Steady-state pointing under gravity gradient" in md
    assert "met by construction" in md
    for case in ("case1", "case2"):
        tr = read_trajectories(out, case, "10pct", runs=[0])
        last = tr[tr["t"] >= 900.0 - 500.0]
        s = np.sqrt((last[["sigma_1", "sigma_2", "sigma_3"]].to_numpy() ** 2).sum(axis=1))
        expected = np.degrees(4 * np.arctan(s)).mean()
        section = md.split("## Steady-state pointing under gravity gradient")[1]
        row = next(ln for ln in section.splitlines() if ln.startswith(f"| {case} |"))
        assert f"{expected:.4g}" in row, (row, expected)


# ---------------------------------------------------------------- a many-level sweep: figures at its deciding levels

FIVE = [0, 10, 20, 30, 40]
SETTLE_MAX_S = 97.0  # case 1 settles in 95 s at 0 %; from 20 % some runs take 100 s: later levels fail


@pytest.fixture(scope="module")
def five_level_study(tmp_path_factory):
    """Case 1 under a 5-level sweep, 80 perturbed runs per level (enough to pass: 73 are needed), two
    trajectories kept per level (cheap figures)."""
    from sdre_cli.pipeline import run_study

    d = _sweep_cfg({"mode": "principal", "percent": FIVE, "axis_angle_deg_per_percent": 0.5})
    d["name"] = "fivesweep"
    d["cases"] = d["cases"][:1]
    d["simulation"].update(horizon_s=400.0, output_step_s=5.0)
    d["montecarlo"].update(runs=80, trajectories=2)
    d["requirements"].update(torque_limit_Nm=0.1, settling_time_max_s=SETTLE_MAX_S)
    out = tmp_path_factory.mktemp("five") / "fivesweep"
    run_study(parse_config(d, "fivesweep.yaml"), out, jobs=1, say=lambda m: None)
    return out


def _expected_figure_levels(study) -> tuple[list[str], list[str]]:
    """The levels whose Monte Carlo figures the report draws, and the others, recomputed here from
    ``runs.parquet``: a level passes when the Wilson lower bound (z = 1.96) of its perturbed runs
    meeting every requirement is at least 0.95; drawn are the widest passing, the narrowest failing
    and the widest level."""
    runs = pd.read_parquet(study / "runs.parquet")
    z = 1.96
    passes = {}
    for p in FIVE:
        g = runs[(runs["level"] == f"{p}pct") & (runs["run"] >= 1)]
        ok = (g["status"] == "ok") & (g["max_torque_Nm"] <= 0.1) & (g["settling_time_s"] <= SETTLE_MAX_S)
        n, f = len(g), ok.mean()
        low = (f + z * z / (2 * n) - z * math.sqrt(f * (1 - f) / n + z * z / (4 * n * n))) / (1 + z * z / n)
        passes[p] = low >= 0.95
    passing, failing = [p for p in FIVE if passes[p]], [p for p in FIVE if not passes[p]]
    # The fixture is meant to have both, and levels between them (else it tests less than it claims).
    assert passing and failing, passes
    drawn = {max(passing), min(failing), max(FIVE)}
    return [f"{p}pct" for p in FIVE if p in drawn], [f"{p}pct" for p in FIVE if p not in drawn]


def _mc_levels(report) -> set[str]:
    files = {p.name for p in report.glob("fig_mc_*.png")}
    levels = {n.removeprefix("fig_mc_attitude_case1_").removesuffix(".png") for n in files if "attitude" in n}
    assert files == {f"fig_mc_{k}_case1_{lv}.png" for lv in levels for k in ("attitude", "torque")}
    return levels


def test_many_level_report_draws_the_deciding_levels_and_names_the_others(five_level_study, tmp_path):
    from sdre_cli.report import verdict as V
    from sdre_cli.report.build import build_report

    drawn, skipped = _expected_figure_levels(five_level_study)
    assert skipped  # 5 levels, at most 3 drawn
    lines = []
    out = build_report(five_level_study, tmp_path / "rep", say=lines.append)
    assert _mc_levels(out) == set(drawn)
    # The written tables judge each level as the recomputation does (the same rule, three places).
    sweep = pd.read_csv(out / "sweep.csv")
    table, _ = V.read_csv(out / V.FILE)
    every = table[table["requirement"] == V.ALL]
    assert list(every["verdict"] == V.PASS) == list(sweep["passes"])
    widest_pass = sweep.loc[sweep["passes"], "percent"].max()
    narrowest_fail = sweep.loc[~sweep["passes"], "percent"].min()
    assert {f"{widest_pass:g}pct", f"{narrowest_fail:g}pct", "40pct"} == set(drawn)
    # The page: a subsection per drawn level only, and one sentence naming the others, why and how.
    md = (out / "summary.md").read_text()
    section = md.split("## Monte Carlo runs")[1].split("\n## ")[0]
    assert [ln.removeprefix("### case1, ") for ln in section.splitlines() if ln.startswith("### ")] == drawn
    (sentence,) = [ln for ln in section.splitlines() if ln.startswith("- case1:")]
    assert f"{len(skipped)} of its 5 levels have no Monte Carlo figures ({', '.join(skipped)})" in sentence
    assert "--all-levels" in sentence and "only the deciding ones" in sentence
    assert f"{widest_pass:g}pct (the widest that passes)" in sentence
    assert f"{narrowest_fail:g}pct (the narrowest that fails)" in sentence
    page = (out / "index.html").read_text()
    assert f"have no Monte Carlo figures ({', '.join(skipped)})" in page
    assert any(f"{len(skipped)} scenario(s) besides the deciding levels" in ln for ln in lines)


def test_all_levels_plans_every_level(five_level_study, tmp_path, monkeypatch):
    """``--all-levels`` reaches the render, whose figure plan then has every level (a second render of the
    study would cost ~20 s of CPU, mostly the figures every report draws; the one above renders what is
    planned)."""
    from typer.testing import CliRunner

    from sdre_cli.cli import app
    from sdre_cli.report import build
    from sdre_cli.report.checks import check_study
    from sdre_cli.report.names import Names

    study = check_study(five_level_study)
    names, req = Names(study.runs, study.config), Requirements(**study.config["requirements"])
    drawn, _ = _expected_figure_levels(five_level_study)
    for all_levels, levels in ((True, [f"{p}pct" for p in FIVE]), (False, drawn)):
        jobs, deciding = build.figure_jobs(study, req, names, None, {}, {}, all_levels)
        mc = [j for j in jobs if j["kind"] == "montecarlo"]
        assert [j["level"] for j in mc] == levels
        assert [f for j in mc for f in j["files"]] == [
            f"fig_mc_{k}_case1_{lv}.png" for lv in levels for k in ("attitude", "torque")
        ]
        assert (deciding == {}) == all_levels
    seen = []
    monkeypatch.setattr(build, "build_report", lambda *a, **k: seen.append(k["all_levels"]) or tmp_path)
    for flag in ([], ["--all-levels"]):
        r = CliRunner().invoke(app, ["report", str(five_level_study), *flag])
        assert r.exit_code == 0, r.output
    assert seen == [False, True]


def test_few_levels_draw_every_level():
    """A (case, controller) with at most 3 levels keeps every level's figures (paper.yaml: 2)."""
    from sdre_cli.report.montecarlo import FEW_LEVELS, Deciding, deciding_levels

    runs = pd.concat([_runs("a", f"{p}pct", 10 * k) for k, p in enumerate((0, 5, 10))], ignore_index=True)
    levels = [{"name": f"{p}pct", "percent": p} for p in (0, 5, 10)]
    assert FEW_LEVELS == 3 and deciding_levels(sweep_table(runs, Requirements(), levels)) == {}
    # A fourth level: the deciding ones only. 0 % and 15 % pass (no failure), 5 % and 10 % fail (10 and
    # 20 of 200): 15 % is the widest passing and the widest, 5 % the narrowest failing.
    runs = pd.concat([runs, _runs("a", "15pct", 0)], ignore_index=True)
    d = deciding_levels(sweep_table(runs, Requirements(), [*levels, {"name": "15pct", "percent": 15}]))
    expected = Deciding(passing="15pct", failing="5pct", widest="15pct", skipped=("0pct", "10pct"))
    assert d == {("a", "sdre-table"): expected}
