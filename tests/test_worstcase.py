"""sdre worstcase: the search stays in the set, is reproducible, and its worst case reruns bit for bit."""

from __future__ import annotations

import dataclasses
import importlib.util
import math

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
import reference as ref
import yaml
from scipy.integrate import solve_ivp
from scipy.spatial.transform import Rotation
from test_montecarlo import small_config
from typer.testing import CliRunner

from sdre_cli.cli import app
from sdre_cli.core.inertia import is_physical
from sdre_cli.pipeline import rerun_run, study_controllers, study_tables
from sdre_cli.pipeline_worstcase import run_worstcase, worstcase_scenarios
from sdre_cli.storage.worstcase import WORSTCASE_COLUMNS, read_worstcase
from sdre_cli.study.config import Level, parse_config
from sdre_cli.study.dispersion import INITIAL_RATE, INITIAL_ROTATION, parameter_names
from sdre_cli.study.executors import DaskExecutor, LokyExecutor, SerialExecutor
from sdre_cli.study.montecarlo import make_context, run_point
from sdre_cli.study.simulate import Scenario
from sdre_cli.study.worstcase import METRICS, SearchSpace, latin_hypercube, requirement_margin, search

CASE, CONTROLLER, LEVEL = "case2", "sdre-table", "20pct"
BUDGET = 24


def _doc() -> dict:
    d = small_config(runs=4, step=5.0, horizon=150.0)
    d["name"] = "wc"
    d["cases"] = [c for c in d["cases"] if c["name"] == CASE]
    d["requirements"] = {"torque_limit_Nm": 0.1, "settling_time_max_s": 120.0, "final_angle_max_deg": 2.0}
    return d


@pytest.mark.parametrize("n, d", [(90, 6), (5, 1), (15, 3), (1, 4)])
def test_latin_hypercube_is_scipys_values_and_draws(n, d):
    # The search's start (sdre's copy, so that scipy.stats is not imported) against scipy's own.
    from scipy.stats import qmc

    ours, theirs = np.random.default_rng([20100601, n, d]), np.random.default_rng([20100601, n, d])
    got = latin_hypercube(ours, n, d)
    want = qmc.LatinHypercube(d=d, rng=theirs).random(n)
    assert got.shape == (n, d) and got.tobytes() == want.tobytes()
    # rng left as scipy leaves it (one child spawned): DE then draws the same stream.
    assert ours.bit_generator.state == theirs.bit_generator.state
    assert ours.bit_generator.seed_seq.n_children_spawned == theirs.bit_generator.seed_seq.n_children_spawned == 1
    # A Latin hypercube: every column has exactly one point in each of the n strata.
    assert all(sorted(np.floor(got[:, j] * n).astype(int)) == list(range(n)) for j in range(d))


@pytest.fixture(scope="module")
def cfg():
    return parse_config(_doc(), "wc.yaml")


@pytest.fixture(scope="module")
def context(cfg):
    tables, _ = study_tables(cfg, None)
    return make_context(cfg, study_controllers(cfg, tables))


@pytest.fixture(scope="module")
def stored(cfg, tmp_path_factory):
    """A worst-case directory holding the final_angle_deg and requirement_margin searches."""
    out = tmp_path_factory.mktemp("wc") / "worst"
    scenarios = worstcase_scenarios(cfg, CASE, CONTROLLER, LEVEL)
    for metric in ("final_angle_deg", "requirement_margin"):
        run_worstcase(cfg, out, metric, scenarios, BUDGET, SerialExecutor())
    return out


class Counting(SerialExecutor):
    """Counts the closed-loop runs made through it (rows returned)."""

    def __init__(self):
        self.runs = 0

    def map_unordered(self, fn, items):
        for result in super().map_unordered(fn, items):
            self.runs += len(result[1])
            yield result


def test_same_result_for_one_and_two_jobs(context, cfg):
    serial = search(context, CASE, CONTROLLER, LEVEL, "final_angle_deg", cfg.requirements, BUDGET, SerialExecutor())
    with LokyExecutor(2) as loky:
        parallel = search(context, CASE, CONTROLLER, LEVEL, "final_angle_deg", cfg.requirements, BUDGET, loky)
    assert parallel.value == serial.value
    a, b = pd.Series(serial.row), pd.Series(parallel.row)
    pd.testing.assert_series_equal(a, b)  # every metric, inertia entry and parameter, bit for bit
    # Another metric is another search, seeded apart: another point.
    cost = search(context, CASE, CONTROLLER, LEVEL, "cost_J", cfg.requirements, BUDGET, SerialExecutor())
    assert cost.row["disp_factor_1"] != serial.row["disp_factor_1"]


@pytest.mark.parametrize("budget", [10, 17, 31])
def test_budget_is_never_exceeded(context, cfg, budget):
    counting = Counting()
    found = search(context, CASE, CONTROLLER, LEVEL, "cost_J", cfg.requirements, budget, counting)
    assert counting.runs == found.runs_used <= budget
    # This set holds only physical inertias (moments within 20 % of nearly equal ones), so every
    # point is a run, and the polish's step does not shrink to its floor within such a budget.
    assert found.runs_used == budget


def test_the_worst_case_lies_in_the_set_and_is_physical(stored, cfg):
    rows, _ = read_worstcase(stored)
    level = next(lv for lv in cfg.montecarlo.levels if lv.name == LEVEL)
    p, a = level.percent / 100, math.radians(level.axis_angle_deg)
    J, V = np.linalg.eigh(cfg.inertia)
    for row in rows.to_dict("records"):
        d = np.array([row[f"disp_factor_{k}"] for k in (1, 2, 3)])
        rot = np.array([row[f"disp_rot_{k}"] for k in (1, 2, 3)])
        assert np.all(np.abs(d) <= p) and np.linalg.norm(rot) <= a * (1 + 1e-15)
        assert math.isnan(row["disp_factor_Ixx"]) and math.isnan(row["disp_ic_rot_1"])
        # The stored inertia, rebuilt independently: axes turned by scipy's rotation vector.
        W = Rotation.from_rotvec(rot).as_matrix() @ V
        I = W @ np.diag(J * (1 + d)) @ W.T
        stored_I = np.array(
            [
                [row["Ixx"], row["Ixy"], row["Ixz"]],
                [row["Ixy"], row["Iyy"], row["Iyz"]],
                [row["Ixz"], row["Iyz"], row["Izz"]],
            ]
        )
        np.testing.assert_allclose(stored_I, I, rtol=0, atol=1e-12)
        assert is_physical(stored_I)
        assert row["runs_used"] == BUDGET


def test_stored_rows_and_their_values(stored, cfg):
    rows, meta = read_worstcase(stored)
    assert list(rows.columns) == list(WORSTCASE_COLUMNS)
    assert sorted(rows["metric"]) == ["final_angle_deg", "requirement_margin"]  # the second search kept the first
    assert meta["kind"] == "worstcase" and meta["seed"] == cfg.montecarlo.seed
    units = {f.name: (f.metadata or {}).get(b"unit") for f in pq.read_schema(stored / "worstcase.parquet")}
    assert units["final_angle_deg"] == b"deg" and units["disp_rot_1"] == b"rad" and units["Ixx"] == b"kg m^2"
    req = cfg.requirements
    for row in rows.to_dict("records"):
        # requirement_margin by hand: the largest violation over its limit.
        settle = row["settling_time_s"] if not math.isnan(row["settling_time_s"]) else math.inf
        margin = max(
            (row["max_torque_Nm"] - req.torque_limit_Nm) / req.torque_limit_Nm,
            (settle - req.settling_time_max_s) / req.settling_time_max_s,
            (row["final_angle_deg"] - req.final_angle_max_deg) / req.final_angle_max_deg,
        )
        assert row["requirement_margin"] == pytest.approx(margin, rel=1e-15)
        assert row["meets_requirements"] == (margin <= 0)
        assert row["value"] == row[row["metric"]]


def test_requirement_margin_counts_never_settling_and_failed_runs_as_inf(cfg):
    runs = pd.DataFrame(
        {
            "status": ["ok", "ok", "failed"],
            "max_torque_Nm": [0.05, 0.05, 0.05],
            "settling_time_s": [60.0, math.nan, 60.0],
            "final_angle_deg": [3.0, 0.1, 0.1],
        }
    )
    np.testing.assert_array_equal(requirement_margin(runs, cfg.requirements), [0.5, math.inf, math.inf])


def test_ball_parameterisation_covers_the_ball(cfg):
    level = next(lv for lv in cfg.montecarlo.levels if lv.name == LEVEL)
    space = SearchSpace.of(level)
    a = math.radians(level.axis_angle_deg)
    corner = space.parameters(np.concatenate([[0.2, -0.2, 0.0], [1.0, 1.0, 1.0]]))
    assert math.hypot(*(corner[f"disp_rot_{k}"] for k in (1, 2, 3))) == pytest.approx(a, rel=1e-15)
    face = space.parameters([0, 0, 0, 0.0, -0.5, 0.0])
    assert [face[f"disp_rot_{k}"] for k in (1, 2, 3)] == pytest.approx([0.0, -0.5 * a, 0.0], rel=1e-15)
    assert space.parameters(np.zeros(6))["disp_rot_1"] == 0.0


def test_rerun_rebuilds_the_worst_case_bit_for_bit(stored, cfg, context, tmp_path):
    rows, _ = read_worstcase(stored)
    want = rows[rows["metric"] == "final_angle_deg"].iloc[0]
    row, path = rerun_run(stored, CASE, LEVEL, None, CONTROLLER, tmp_path / "t.parquet", metric="final_angle_deg")
    for m in METRICS:
        if m != "requirement_margin":
            assert row[m] == want[m] or (math.isnan(row[m]) and math.isnan(want[m])), m
    traj = pq.read_table(path).to_pandas()
    # The same run, bit for bit: the controller on the stored inertia, straight from the file's numbers.
    I = np.array(
        [
            [want["Ixx"], want["Ixy"], want["Ixz"]],
            [want["Ixy"], want["Iyy"], want["Iyz"]],
            [want["Ixz"], want["Iyz"], want["Izz"]],
        ]
    )
    res = context.controllers[(CASE, CONTROLLER)].simulate(Scenario.from_config(cfg), I, keep_trajectory=True)
    np.testing.assert_array_equal(traj[["sigma_1", "sigma_2", "sigma_3"]].to_numpy(), res.sigma)
    np.testing.assert_array_equal(traj[["tau_1", "tau_2", "tau_3"]].to_numpy(), res.tau)
    assert res.metrics["final_angle_deg"] == want["final_angle_deg"]
    # An independent integration: scipy DOP853 on the readable reference equations, the table's gain.
    scenario = Scenario.from_config(cfg)
    case = cfg.case(CASE)
    table = context.controllers[(CASE, CONTROLLER)].table
    n = scenario.mean_motion_rad_s
    t = traj["t"].to_numpy()
    sol = solve_ivp(
        lambda tt, y: ref.closed_loop(y, table, cfg.inertia, I, n, case.q1, case.q2, case.r)[0],
        (0, t[-1]),
        np.concatenate([scenario.sigma0, scenario.omega0_rad_s, [0.0, 0.0]]),
        method="DOP853",
        rtol=1e-10,
        atol=1e-14,
        t_eval=t,
    )
    assert np.abs(traj[["sigma_1", "sigma_2", "sigma_3"]].to_numpy() - sol.y[:3].T).max() < 1e-6


def _cli(args, cwd):
    import os

    old = os.getcwd()
    os.chdir(cwd)
    try:
        return CliRunner().invoke(app, args, catch_exceptions=False)
    finally:
        os.chdir(old)


@pytest.mark.parametrize(
    "args, line",
    [
        (
            ["--metric", "max_torque_Nm"],
            "error: --metric: 'max_torque_Nm' is not one of settling_time_s, final_angle_deg, cost_J",
        ),
        (["--metric", "cost_J", "--budget", "3"], "error: --budget: must be at least 10, got 3"),
        (
            ["--metric", "cost_J", "--level", "99pct"],
            "error: --level: '99pct' is not one of the config's (10pct, 20pct)",
        ),
        (["--metric", "cost_J", "--case", "case9"], "error: --case: 'case9' is not one of the config's (case2)"),
    ],
)
def test_bad_input_is_one_line(tmp_path, args, line):
    (tmp_path / "wc.yaml").write_text(yaml.safe_dump(_doc()))
    result = _cli(["worstcase", "wc.yaml", *args, "--backend", "serial"], tmp_path)
    assert result.exit_code == 2
    assert result.stderr.strip().splitlines() == [result.stderr.strip()]
    assert result.stderr.startswith(line), result.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["wc.yaml"]  # nothing written


def test_rerun_names_the_worst_case_by_metric(stored, tmp_path):
    result = _cli(["rerun", str(stored), "--case", CASE, "--level", LEVEL, "--run", "1"], tmp_path)
    assert result.exit_code == 2 and "error: --run: " in result.stderr and "--metric" in result.stderr
    result = _cli(["rerun", str(stored), "--case", CASE, "--level", LEVEL, "--metric", "cost_J"], tmp_path)
    assert result.exit_code == 2
    assert "no worst case of 'cost_J'" in result.stderr and "final_angle_deg, requirement_margin" in result.stderr
    result = _cli(["rerun", str(stored), "--case", CASE, "--level", LEVEL, "--metric", "final_angle_deg"], tmp_path)
    assert result.exit_code == 0 and "worst case of final_angle_deg: ok" in result.stdout


needs_dask = pytest.mark.skipif(
    importlib.util.find_spec("distributed") is None, reason="dask.distributed is not installed (sdre-cli[dask])"
)


@needs_dask
def test_dask_gets_the_same_worst_case_and_the_context_once(context, cfg, monkeypatch):
    """Two Dask workers find what one process finds, and the search ships its context (the worker
    plugin holding the controllers) once, not once per generation."""
    serial = search(context, CASE, CONTROLLER, LEVEL, "final_angle_deg", cfg.requirements, BUDGET, SerialExecutor())
    with DaskExecutor(2) as dask:
        registered = []
        register = dask.client.register_plugin
        monkeypatch.setattr(
            dask.client, "register_plugin", lambda plugin, name: registered.append(name) or register(plugin, name=name)
        )
        found = search(context, CASE, CONTROLLER, LEVEL, "final_angle_deg", cfg.requirements, BUDGET, dask)
    pd.testing.assert_series_equal(pd.Series(found.row), pd.Series(serial.row))
    assert len(registered) == 1


@pytest.mark.parametrize(
    "level",
    [
        Level("e", "elementwise", 30.0, 0.0, initial_angle_deg=20.0, initial_rate_deg_s=0.5),
        Level("p", "principal", 10.0, 5.0, initial_rate_deg_s=0.2),
        Level("z", "principal", 0.0, 0.0),
    ],
    ids=["elementwise-with-initial-state", "principal-with-rates", "zero"],
)
def test_every_point_of_the_box_lies_in_the_set(level):
    space = SearchSpace.of(level)
    p, b, r = (
        level.percent / 100,
        math.radians(level.initial_angle_deg or 0),
        math.radians(level.initial_rate_deg_s or 0),
    )
    assert space.names == parameter_names(level)
    assert space.dim == (0 if level.name == "z" else len(space.names))
    rng = np.random.default_rng(3)
    for u in rng.uniform(size=(200, space.dim)):
        params = space.parameters(space.lower + u * (space.upper - space.lower))
        assert set(params) == set(space.names)
        for name, v in params.items():
            if "factor" in name:
                assert abs(v) <= p
            elif name in INITIAL_RATE:
                assert abs(v) <= r
        if level.initial_angle_deg:
            assert np.linalg.norm([params[c] for c in INITIAL_ROTATION]) <= b * (1 + 1e-15)


def test_a_level_with_an_initial_dispersion_searches_it(context, cfg):
    level = Level("ic", "principal", 10.0, 5.0, initial_angle_deg=30.0)
    ctx = dataclasses.replace(context, levels={**context.levels, "ic": level})
    found = search(ctx, CASE, CONTROLLER, "ic", "settling_time_s", cfg.requirements, 20, SerialExecutor())
    assert found.runs_used == 20
    rot = [found.row[c] for c in INITIAL_ROTATION]
    assert 0 < np.linalg.norm(rot) <= math.radians(30.0) * (1 + 1e-15)
    # The found run is the one at that point: run again through the public seam, same metrics.
    row, _ = run_point(ctx, CASE, CONTROLLER, "ic", found.row)
    np.testing.assert_equal([row[m] for m in METRICS if m in row], [found.row[m] for m in METRICS if m in row])
    assert math.isnan(found.row["settling_time_s"]) and found.value == math.inf  # never settles: the worst
    # A 0 % level is the nominal spacecraft: one run, the nominal run's value.
    zero = Level("z", "principal", 0.0, 0.0)
    ctx0 = dataclasses.replace(context, levels={**context.levels, "z": zero})
    nominal = search(ctx0, CASE, CONTROLLER, "z", "cost_J", cfg.requirements, 20, SerialExecutor())
    assert nominal.runs_used == 1 and nominal.row["Ixx"] == cfg.inertia[0, 0]


def test_ctrl_c_during_a_search_leaves_the_old_result(stored, cfg, monkeypatch, tmp_path):
    import sdre_cli.study.worstcase as wc

    before = {p.name: p.read_bytes() for p in stored.iterdir() if p.is_file()}

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(wc, "search", interrupted)
    scenarios = worstcase_scenarios(cfg, CASE, CONTROLLER, LEVEL)
    for out in (stored, tmp_path / "new"):
        with pytest.raises(KeyboardInterrupt):
            run_worstcase(cfg, out, "cost_J", scenarios, BUDGET, SerialExecutor())
    assert not (tmp_path / "new").exists()
    after = {p.name: p.read_bytes() for p in stored.iterdir() if p.is_file()}
    assert after == before and not [p for p in stored.iterdir() if "staging" in p.name]


def test_console_shows_the_study_maximum_of_the_same_set(cfg, tmp_path):
    from sdre_cli.pipeline import run_study

    doc = _doc()
    (tmp_path / "wc.yaml").write_text(yaml.safe_dump(doc))
    runs = run_study(parse_config(doc, "wc.yaml"), tmp_path / "S", jobs=1)
    other = _doc()
    other["montecarlo"]["levels"][0]["percent"] = 15  # 10pct is now another set of that name
    run_study(parse_config(other, "other.yaml"), tmp_path / "T", jobs=1)
    args = ["worstcase", "wc.yaml", "--metric", "final_angle_deg", "--budget", "12", "--backend", "serial"]
    result = _cli([*args, "--study", "S", "--out", "W"], tmp_path)
    assert result.exit_code == 0, result.output
    g = runs[(runs["case"] == CASE) & (runs["level"] == LEVEL)]
    line = next(x for x in result.stdout.splitlines() if f" {LEVEL} " in x)
    assert f"{g['final_angle_deg'].max():.6g} ({len(g)})" in line  # the study's own maximum, its 5 runs
    result = _cli([*args, "--study", "T", "--out", "W"], tmp_path)
    assert result.exit_code == 0, result.output
    assert "another set of that name" in next(x for x in result.stdout.splitlines() if " 10pct " in x)
    assert "another set" not in next(x for x in result.stdout.splitlines() if f" {LEVEL} " in x)


def test_non_physical_points_are_not_run(context, cfg):
    """At +-90 % per entry, many points of the box break the triangle inequality: they take points
    of the budget but no run, and the worst case returned is physical."""
    level = Level("wide", "elementwise", 90.0, 0.0)
    ctx = dataclasses.replace(context, levels={**context.levels, "wide": level})
    counting = Counting()
    found = search(ctx, CASE, CONTROLLER, "wide", "cost_J", cfg.requirements, 40, counting)
    assert found.points == 40 and counting.runs == found.runs_used < 40
    I = np.array([[found.row[f"I{a}{b}" if a <= b else f"I{b}{a}"] for b in "xyz"] for a in "xyz"])
    assert is_physical(I)


def test_each_worst_case_stores_its_loop_margins(stored, cfg, context):
    """The linear columns are python-control's figures of the worst case's own spacecraft: the inertia
    rebuilt here from its ``disp_`` parameters (scipy's rotation vector), not from the stored entries."""
    from sdre_cli.study.margins import loop_margins

    rows, _ = read_worstcase(stored)
    J, V = np.linalg.eigh(cfg.inertia)
    units = {f.name: (f.metadata or {}).get(b"unit") for f in pq.read_schema(stored / "worstcase.parquet")}
    assert units["disk_gain_margin_dB"] == b"dB" and units["disk_phase_margin_deg"] == b"deg"
    assert units["cl_slowest_time_constant_s"] == b"s" and units["disk_margin"] == b"1"
    for row in rows.to_dict("records"):
        d = np.array([row[f"disp_factor_{k}"] for k in (1, 2, 3)])
        W = Rotation.from_rotvec([row[f"disp_rot_{k}"] for k in (1, 2, 3)]).as_matrix() @ V
        m = loop_margins(context.controllers[(CASE, CONTROLLER)], context.scenario, W @ np.diag(J * (1 + d)) @ W.T)
        assert row["disk_margin"] == pytest.approx(m.disk_margin, rel=1e-9)
        assert row["disk_gain_margin_dB"] == pytest.approx(m.disk_gain_margin_dB, rel=1e-9)
        assert row["disk_phase_margin_deg"] == pytest.approx(m.disk_phase_margin_deg, rel=1e-9)
        assert row["cl_slowest_time_constant_s"] == pytest.approx(m.slowest_time_constant_s, rel=1e-9)
        assert row["cl_min_damping"] == pytest.approx(m.min_damping, rel=1e-9)
        # A stable loop with a real margin: alpha in (0, 2), gain margin (1 + a/2)/(1 - a/2) in dB.
        a = row["disk_margin"]
        assert 0 < a < 2 and row["disk_gain_margin_dB"] == pytest.approx(20 * math.log10((2 + a) / (2 - a)), rel=1e-9)


def test_an_older_worst_case_file_reads_with_nan_margins(stored, tmp_path):
    table = pq.read_table(stored / "worstcase.parquet")
    older = table.drop_columns(["disk_margin", "cl_min_damping"])
    pq.write_table(older.replace_schema_metadata(table.schema.metadata), tmp_path / "worstcase.parquet")
    rows, _ = read_worstcase(tmp_path)
    assert list(rows.columns) == list(WORSTCASE_COLUMNS)
    assert rows["disk_margin"].isna().all() and rows["cl_min_damping"].isna().all()
    assert rows["disk_phase_margin_deg"].notna().all()


def test_a_search_solves_only_its_own_tables_and_keeps_the_others_worst_cases(tmp_path):
    """Searching case3 solves case3's table alone (the search's cost is its own case's); a later search
    of case2 in the same directory keeps case3's worst case with its table, which still reruns it."""
    d = _doc()
    d["cases"] = [c for c in small_config(runs=4, step=5.0, horizon=150.0)["cases"] if c["name"] in ("case2", "case3")]
    cfg = parse_config(d, "wc2.yaml")
    out = tmp_path / "worst"
    run_worstcase(cfg, out, "cost_J", worstcase_scenarios(cfg, "case3", CONTROLLER, LEVEL), BUDGET, SerialExecutor())
    assert sorted(p.name for p in (out / "tables").iterdir()) == ["case3--sdre-table.parquet"]
    first, meta = read_worstcase(out)
    assert list(meta["table_hashes"]) == ["case3--sdre-table"]
    said: list[str] = []
    second = worstcase_scenarios(cfg, "case2", CONTROLLER, LEVEL)
    run_worstcase(cfg, out, "cost_J", second, BUDGET, SerialExecutor(), say=said.append)
    rows, meta = read_worstcase(out)
    assert sorted(rows["case"]) == ["case2", "case3"]
    assert sorted(meta["table_hashes"]) == ["case2--sdre-table", "case3--sdre-table"]
    assert "case3/sdre-table: gain table reused from" in " ".join(said)  # not solved again
    # The kept row is the first search's, and reruns from the stored table to its stored metrics.
    kept = rows[rows["case"] == "case3"].iloc[0]
    assert kept["cost_J"] == first["cost_J"].iloc[0]
    row, _ = rerun_run(out, "case3", LEVEL, None, CONTROLLER, None, metric="cost_J")
    assert row["cost_J"] == kept["cost_J"] and row["final_angle_deg"] == kept["final_angle_deg"]
