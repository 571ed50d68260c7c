"""Sensitivity (#22 point 2): the first-order estimator against known answers, the sample rules, and
the report's sensitivity.csv against scipy.stats.spearmanr recomputed from runs.parquet."""

import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy.stats import spearmanr
from test_montecarlo import small_config
from test_report_verdict import _Page

from sdre_cli.pipeline import run_study, stored_config, study_controllers, study_tables
from sdre_cli.report import margins as RM
from sdre_cli.report import sensitivity as RS
from sdre_cli.report import verdict as V
from sdre_cli.report.build import build_report
from sdre_cli.report.names import Names
from sdre_cli.storage.results import read_runs
from sdre_cli.study import sensitivity as S
from sdre_cli.study.config import parse_config
from sdre_cli.study.dispersion import parameter_names
from sdre_cli.study.margins import run_margins


def test_first_order_of_a_linear_sum_of_uniforms():
    # Y = a X1 + b X2, X_i ~ U(-1, 1) independent: S1 = a^2 / (a^2 + b^2), b^2 / (a^2 + b^2), and 0
    # for an independent X3.
    rng = np.random.default_rng(7)
    n, a, b = 5000, 2.0, 1.0
    x1, x2, x3 = rng.uniform(-1.0, 1.0, (3, n))
    y = a * x1 + b * x2
    truth = (a * a / (a * a + b * b), b * b / (a * a + b * b), 0.0)
    for x, t in zip((x1, x2, x3), truth):
        assert S.first_order(x, y) == pytest.approx(t, abs=0.02)
        lo, hi = S.bootstrap_interval(x, y, np.random.default_rng(1))
        assert lo - 0.01 <= t <= hi + 0.01 and hi - lo < 0.1


def test_first_order_sees_what_a_rank_correlation_misses():
    # Y = X^2 on a symmetric X: Spearman about 0, the first-order index about 1.
    x = np.random.default_rng(3).uniform(-1.0, 1.0, 2000)
    assert abs(S.spearman(x, x * x)) < 0.1
    assert S.first_order(x, x * x) == pytest.approx(1.0, abs=0.01)


def test_epsilon_squared_by_hand():
    # n = 9, B = 3 bins of 3 sorted pairs: SS_between, SS_within by hand.
    x = np.array([9.0, 1, 5, 2, 8, 3, 7, 4, 6])
    y = np.array([3.0, 1, 2, 0, 5, 2, 4, 1, 3])
    order = np.argsort(x)
    ys = y[order].reshape(3, 3)
    sst = ((y - y.mean()) ** 2).sum()
    ssb = (3 * (ys.mean(axis=1) - y.mean()) ** 2).sum()
    expected = (ssb - 2 * (sst - ssb) / 6) / sst
    assert S.first_order(x, y) == pytest.approx(expected, rel=1e-12)
    assert math.isnan(S.first_order(x, np.ones(9)))
    # A constant whose mean rounds (a peak torque the inertia does not move): no index, not 1.
    y = np.full(200, 2.02e-4)
    assert np.ptp(y - y.mean()) == 0 and (y - y.mean()).any()
    assert math.isnan(S.first_order(np.random.default_rng(0).uniform(size=200), y))


def _runs(n, seed=0):
    rng = np.random.default_rng(seed)
    d1, d2 = rng.uniform(-0.1, 0.1, (2, n))
    df = pd.DataFrame(
        {
            "case": "c",
            "controller": "k",
            "level": "L",
            "run": np.arange(n),
            "status": "ok",
            "disp_factor_1": d1,
            "disp_factor_2": d2,
            "disp_factor_3": np.nan,
            "cost_J": 3 * d1 + d2 + rng.normal(0, 0.01, n),
        }
    )
    df.loc[0, ["disp_factor_1", "disp_factor_2"]] = 0.0
    return df


def test_sample_rules():
    df = _runs(50)
    df.loc[5, "status"] = "failed"
    df.loc[7, "cost_J"] = np.nan
    df.loc[9, "cost_J"] = np.inf
    t = S.sensitivity_table(df.sample(frac=1.0, random_state=1), seed=11, metrics=["cost_J"])
    assert list(t.columns) == list(S.COLUMNS)
    assert list(t["parameter"]) == ["disp_factor_1", "disp_factor_2"]  # the all-NaN one is not drawn
    used = df[(df["run"] >= 1) & (df["status"] == "ok") & np.isfinite(df["cost_J"])]
    for r in t.itertuples():
        assert r.spearman == spearmanr(used[r.parameter], used["cost_J"]).statistic
    # The same study gives the same intervals; another seed other ones.
    again = S.sensitivity_table(df, seed=11, metrics=["cost_J"])
    pd.testing.assert_frame_equal(t, again)
    other = S.sensitivity_table(df, seed=12, metrics=["cost_J"])
    assert not np.array_equal(other["first_order_low"], t["first_order_low"])


def test_at_most_max_runs_the_first_by_run_number(monkeypatch):
    monkeypatch.setattr(S, "MAX_RUNS", 30)
    df = _runs(100)
    t = S.sensitivity_table(df.iloc[::-1], seed=1, metrics=["cost_J"])
    first = df[(df["run"] >= 1) & (df["run"] <= 30)]
    r = t.iloc[0]
    assert r.spearman == spearmanr(first["disp_factor_1"], first["cost_J"]).statistic
    assert r.first_order == S.first_order(first["disp_factor_1"].to_numpy(), first["cost_J"].to_numpy())


# ------------------------------------------------------------------------------------------ the report

RUNS = 40


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    """case2, two levels, 40 perturbed runs, no trajectories: the report's sensitivity and margins."""
    d = small_config(runs=RUNS, step=10.0, horizon=1500.0)
    d["cases"] = [c for c in d["cases"] if c["name"] == "case2"]
    d["montecarlo"].update(trajectories="none", batch_size=100)
    study = tmp_path_factory.mktemp("s") / "study"
    run_study(parse_config(d, "s.yaml"), study, jobs=1)
    return study, build_report(study, say=lambda m: None)


def test_sensitivity_csv_is_spearmanr_of_runs_parquet(report):
    study, rep = report
    runs, meta = read_runs(study)
    table, prov = V.read_csv(rep / RS.FILE)
    assert list(table.columns) == list(S.COLUMNS)
    assert prov["kind"] == "sensitivity" and prov["config_hash"] == meta["config_hash"]
    cfg = stored_config(meta, study / "runs.parquet")
    levels = {lv.name: lv for lv in cfg.montecarlo.levels}
    for (_, _, level), g in table.groupby(["case", "controller", "level"]):
        assert list(dict.fromkeys(g["parameter"])) == list(parameter_names(levels[level]))
        assert set(g["metric"]) == set(S.METRICS)
    checked = 0
    for r in table.itertuples():
        s = runs[(runs["case"] == r.case) & (runs["level"] == r.level) & (runs["run"] >= 1)]
        s = s[(s["status"] == "ok") & np.isfinite(s[r.metric])]
        x, y = s[r.parameter].to_numpy(), s[r.metric].to_numpy()
        if np.ptp(y) == 0:  # the peak torque: the command at t = 0, the same in every run
            assert math.isnan(r.spearman) and math.isnan(r.first_order)
            continue
        assert len(s) == RUNS
        assert r.spearman == pytest.approx(spearmanr(x, y).statistic, abs=1e-12)
        assert r.first_order_low <= r.first_order_high
        checked += 1
    assert checked >= 2 * 5 * 6


def test_margins_csv_rows_are_run_margins(report):
    study, rep = report
    runs, meta = read_runs(study)
    table, prov = V.read_csv(rep / RM.FILE)
    assert prov["kind"] == "margins" and list(table.columns) == list(RM.COLUMNS)
    assert [tuple(r) for r in table[["case", "level", "run"]].itertuples(index=False)] == [
        ("case2", "10pct", 0),
        ("case2", "20pct", 0),
    ]
    cfg = stored_config(meta, study / "runs.parquet")
    controllers = study_controllers(cfg, study_tables(cfg, study)[0])
    rows = table.set_index(["case", "level"])
    m = run_margins(cfg, controllers, "case2", "sdre-table", "20pct", 0)
    for level in ("10pct", "20pct"):  # run 0 of every level is the same loop: one row, repeated
        got = rows.loc[("case2", level)]
        assert (got["disk_margin"], got["disk_gain_margin_dB"], got["disk_phase_margin_deg"]) == (
            m.disk_margin,
            m.disk_gain_margin_dB,
            m.disk_phase_margin_deg,
        )
    assert m.disk_margin > 0.5


def test_index_html_has_the_sections(report):
    _, rep = report
    page = _Page()
    page.feed((rep / "index.html").read_text())
    assert {"sensitivity", "sensitivity-case2", "margins"} <= set(page.links) <= page.ids
    shown = {img["src"] for img in page.imgs}
    assert "fig_sensitivity_case2.png" in shown
    assert all((rep / f).is_file() for f in shown)
    assert not list(rep.glob("fig_sensitivity_*_*.png"))  # one figure per case, not per level
    margins_text = " ".join(d for where, d in page.text if where and where[0] == "margins")
    assert "margins.csv" in margins_text and "once" in margins_text


def test_a_study_without_disp_values_gets_a_note():
    runs = _runs(20)
    runs["disp_factor_1"] = runs["disp_factor_2"] = np.nan  # as schema 4 and older read
    rows, note = RS.table(runs, {"montecarlo": {"seed": 1}})
    assert rows is None and note == RS.NO_PARAMETERS
    sec = RS.section(None, [], None, note)
    assert len(sec.blocks) == 1 and "no dispersion parameters" in sec.blocks[0].text and not sec.subsections
    assert RS.table(runs[runs["run"] == 0], {}) == (None, RS.NO_PERTURBED)
    rows, note = RM.nominal_table(Path("x"), {"config_hash": "0"}, [("c", "k", "L")])
    assert rows is None and "no stored config" in note


def test_widest_level_is_the_largest_percent_the_last_such():
    config = {"montecarlo": {"levels": [{"name": n, "percent": p} for n, p in (("a", 5), ("b", 20), ("c", 20))]}}
    assert RS.widest_level(config, ["a", "b", "c"]) == "c"
    assert RS.widest_level(config, ["a", "b"]) == "b"


def test_a_loop_without_an_equilibrium_has_a_nan_row_and_a_note(report, monkeypatch):
    study, _ = report
    _, meta = read_runs(study)

    def no_equilibrium(controller, scenario, true_inertia):
        raise ArithmeticError("the closed loop's equilibrium: a singular Jacobian")

    monkeypatch.setattr(RM, "linearise_run", no_equilibrium)
    rows, note = RM.nominal_table(study, meta, [("case2", "sdre-table", "10pct")])
    assert rows[list(RM.COLUMNS[4:])].isna().all(axis=None) and len(rows) == 1
    assert note == "case2/sdre-table: no margins (the closed loop's equilibrium: a singular Jacobian)"
    assert RM.section(rows, note, Names(rows.assign(run=0), meta["config"])).blocks[-1].warn


def test_margins_through_the_parallel_path_are_the_same(report, monkeypatch):
    study, rep = report
    _, meta = read_runs(study)
    expected, _ = V.read_csv(rep / RM.FILE)
    monkeypatch.setattr(RM, "PARALLEL_FROM", 1)
    monkeypatch.setattr(RM, "_MEMO", {})
    rows, note = RM.nominal_table(study, meta, [("case2", "sdre-table", lv) for lv in ("10pct", "20pct")])
    assert note == ""
    pd.testing.assert_frame_equal(rows, expected, check_exact=True)


def test_spearman_is_scipys_on_ties():
    # Ties in both variables (rounded draws, a repeated block, a shared maximum): the average ranks and
    # their Pearson correlation are scipy's, to round-off (here bit for bit: the same arithmetic).
    rng = np.random.default_rng(5)
    from scipy.stats import rankdata

    for n in (4, 7, 40, 201):
        x = np.round(rng.normal(size=n), 1)
        y = np.round(x + rng.normal(size=n), 0)
        x[: n // 3] = x[0]
        assert np.ptp(x) > 0 and np.ptp(y) > 0
        for a, b in ((x, y), (y, x), (x, -x), (x, rng.permutation(y))):
            assert np.array_equal(S.average_ranks(a), rankdata(a))
            assert S.spearman(a, b) == pytest.approx(spearmanr(a, b).statistic, abs=1e-12)
    assert math.isnan(S.spearman(np.ones(5), np.arange(5.0))) and math.isnan(S.spearman([1.0], [2.0]))


def test_a_large_studys_report_leaves_every_task_to_the_workers_with_the_same_results(report, monkeypatch, tmp_path):
    # From RS.PARALLEL_FROM sampled runs on, the report's own process (holding the runs table) takes no task
    # and the pool has a worker per core: the tables and figures are those of the render that helps.
    import sdre_cli.report.jobs as J

    study, rep = report
    made = []
    real_pool = J.pool
    monkeypatch.setattr(J, "pool", lambda cores, helps=True: made.append((cores, helps)) or real_pool(cores, helps))
    monkeypatch.setattr(J, "usable_cores", lambda: 2)
    monkeypatch.setattr(RS, "PARALLEL_FROM", 1)
    queues = []

    class Running(J.Running):
        def __init__(self, n, queue, future, done):
            queues.append(queue)  # None: this process takes none of the tasks
            super().__init__(n, queue, future, done)

    monkeypatch.setattr(J, "Running", Running)
    other = build_report(study, tmp_path / "rep", say=lambda m: None)
    assert made == [(2, False)] and queues == [None]
    for name in (RS.FILE, RM.FILE, V.FILE):
        assert (other / name).read_text().splitlines()[1:] == (rep / name).read_text().splitlines()[1:], name
    assert sorted(p.name for p in other.glob("*.png")) == sorted(p.name for p in rep.glob("*.png"))
