"""Sensitivity (#22 point 2): the first-order estimator against known answers, the sample rules, and
the report's sensitivity.csv against scipy.stats.spearmanr recomputed from runs.parquet."""

import math

import numpy as np
import pandas as pd
import pytest
from scipy.stats import spearmanr

from sdre_cli.study import sensitivity as S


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
