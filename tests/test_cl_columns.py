"""The per-run linear columns of ``runs.parquet`` (schema version 6, docs/model.md §M14).

The ``cl_`` columns a study stores are held to the independent linearisation of
``tests/test_margins.py`` (a numpy closed loop, its equilibrium by a 6-state Newton solve and its
matrices by extrapolated central differences; python-control's ``c2d`` for the hold), on perturbed
inertias with the gravity gradient (so the equilibrium is off the origin), continuous and sampled.
``analysis.margins: all`` stores every run's disk margins, run 0's equal to the report's nominal ones.
"""

import math

import control
import numpy as np
import pyarrow as pa
import pytest
import yaml
from conftest import PAPER
from test_margins import ReferenceLoop, reference_linearisation

from sdre_cli.pipeline import run_study
from sdre_cli.storage.parquet import read_parquet, write_parquet
from sdre_cli.storage.results import read_runs
from sdre_cli.storage.schema import FILLED_BEFORE_V6, LINEAR_COLUMNS, RUN_COLUMNS
from sdre_cli.storage.tables import find_table, read_table
from sdre_cli.study.config import parse_config
from sdre_cli.study.kernel import kernel_variants
from sdre_cli.study.margins import MARGIN_COLUMNS, nominal_margins, row_inertia
from sdre_cli.study.simulate import Scenario, make_controller

CL = ("cl_slowest_time_constant_s", "cl_min_damping")


def _config(period, margins):
    d = yaml.safe_load(PAPER.read_text())
    d["cases"] = [c for c in d["cases"] if c["name"] == "case2"]
    d["simulation"]["horizon_s"] = 20.0  # the linear figures do not depend on the horizon
    if period is not None:
        d["simulation"]["control_period_s"] = period
    d["environment"] = {"gravity_gradient": True}
    d["analysis"] = {"margins": margins, "poles": "all"}
    d["montecarlo"]["runs"] = 2
    d["montecarlo"]["levels"] = [{"name": "20pct", "mode": "principal", "percent": 20, "axis_angle_deg": 10}]
    d["montecarlo"]["trajectories"] = "none"
    return parse_config(d, f"cl-{period}.yaml")


@pytest.fixture(scope="module", params=[None, 2.0], ids=["continuous", "sampled"])
def study(request, tmp_path_factory):
    period = request.param
    cfg = _config(period, "all" if period is None else "nominal")
    out = tmp_path_factory.mktemp("cl") / "s"
    run_study(cfg, out, jobs=1)
    runs, meta = read_runs(out)
    table, _ = read_table(find_table(out, "case2", "sdre-table"))
    return cfg, out, runs, table, period


def _reference_figures(cfg, table, I_t, period):
    """Slowest time constant and least damping of the independent linearisation (test_margins)."""
    loop = ReferenceLoop("sdre-table", cfg, cfg.case("case2"), I_t, True, table)
    x, A, B, K = reference_linearisation(loop)
    if period is None:
        s = np.linalg.eigvals(A - B @ K)
    else:
        sd = control.c2d(control.ss(A, B, np.eye(6), np.zeros((6, 3))), period, method="zoh")
        s = np.log(np.linalg.eigvals(sd.A - sd.B @ K).astype(complex)) / period
    return x, float(np.max(-1.0 / s.real)), float(np.min(-s.real / np.abs(s)))


def test_stored_pole_figures_match_an_independent_linearisation(study):
    cfg, _, runs, table, period = study
    assert list(runs.columns) == list(RUN_COLUMNS)
    assert len(runs) == 3 and set(runs["status"]) == {"ok"}
    for _, row in runs.iterrows():
        x, slowest, damping = _reference_figures(cfg, table, row_inertia(row), period)
        angle = math.degrees(4 * math.atan(np.linalg.norm(x[:3])))
        assert 1e-4 < angle < 0.5, angle  # the equilibrium is off the origin (gravity gradient)
        assert row["cl_slowest_time_constant_s"] == pytest.approx(slowest, rel=1e-6)
        assert row["cl_min_damping"] == pytest.approx(damping, rel=1e-6)
    # The perturbed spacecraft fly other loops than the nominal one.
    assert runs["cl_slowest_time_constant_s"].nunique() == 3


def test_the_units_are_in_the_file(study):
    _, out, _, _, _ = study
    table, meta = read_parquet(out / "runs.parquet")
    assert meta["schema_version"] == 6
    units = {f.name: (f.metadata or {}).get(b"unit") for f in table.schema}
    assert units["cl_slowest_time_constant_s"] == b"s" and units["cl_min_damping"] == b"1"
    assert units["disk_margin"] == b"1" and units["disk_gain_margin_dB"] == b"dB"
    assert units["disk_phase_margin_deg"] == b"deg"


def test_margins_all_stores_every_runs_disk_margins(study):
    cfg, out, runs, table, period = study
    stored, _ = read_parquet(out / "runs.parquet")
    if period is not None:  # analysis.margins: nominal, the default: none in the runs
        assert all(stored.column(c).null_count == len(runs) for c in MARGIN_COLUMNS)
        return
    assert all(stored.column(c).null_count == 0 for c in MARGIN_COLUMNS)
    controllers = {("case2", "sdre-table"): make_controller("sdre-table", table, cfg.inertia, cfg.case("case2"))}
    (report_row,) = nominal_margins(cfg, controllers)  # what the report's margins.csv holds
    run0 = runs[runs["run"] == 0].iloc[0]
    for c in MARGIN_COLUMNS:
        assert run0[c] == pytest.approx(report_row[c], abs=1e-4)
    assert 0.8 < run0["disk_margin"] < 2.0
    # Every run has its own loop, so its own margin.
    assert runs["disk_margin"].nunique() == 3


def test_older_studies_read_the_new_columns_as_null(study, tmp_path):
    _, out, runs, _, _ = study
    table, meta = read_parquet(out / "runs.parquet")
    old = table.drop_columns(list(LINEAR_COLUMNS))
    write_parquet(tmp_path / "runs.parquet", old, {**meta, "schema_version": 5})
    older, older_meta = read_runs(tmp_path)
    assert older_meta["filled_columns"] == list(FILLED_BEFORE_V6) == list(LINEAR_COLUMNS)
    assert list(older.columns) == list(RUN_COLUMNS)
    assert older[list(LINEAR_COLUMNS)].isna().all().all()
    others = [c for c in RUN_COLUMNS if c not in LINEAR_COLUMNS]
    assert older[others].equals(runs[others])
    # A version 6 file is read as written.
    again, again_meta = read_runs(out)
    assert "filled_columns" not in again_meta and again[list(CL)].notna().all().all()
    assert pa.types.is_floating(table.schema.field("cl_min_damping").type)


def test_analysis_margins_key():
    from sdre_cli.errors import ConfigError

    d = yaml.safe_load(PAPER.read_text())
    plain = parse_config(d, "p.yaml")
    assert plain.margins == "nominal" and "analysis" not in plain.normalized
    # The default, written out, is the same study (same hash); "all" is another one.
    assert parse_config({**d, "analysis": {"margins": "nominal"}}, "p.yaml").config_hash == plain.config_hash
    every = parse_config({**d, "analysis": {"margins": "all"}}, "p.yaml")
    assert every.margins == "all" and every.config_hash != plain.config_hash
    with pytest.raises(ConfigError, match=r"p\.yaml: analysis\.margins: must be one of nominal, all; got 'some'"):
        parse_config({**d, "analysis": {"margins": "some"}}, "p.yaml")
    with pytest.raises(ConfigError, match=r"analysis\.grid"):
        parse_config({**d, "analysis": {"grid": 3}}, "p.yaml")
    # analysis.poles: off by default (no cl_ columns, no linearisation compiled), "all" another study.
    assert plain.poles == "none" and not Scenario.from_config(plain).linearise
    assert "linear-plain" not in kernel_variants(plain)
    poles = parse_config({**d, "analysis": {"poles": "all"}}, "p.yaml")
    assert poles.config_hash != plain.config_hash and Scenario.from_config(poles).linearise
    assert kernel_variants(poles) == ("plain", "linear-plain")
    assert parse_config({**d, "analysis": {"poles": "none"}}, "p.yaml").config_hash == plain.config_hash
    with pytest.raises(ConfigError, match=r"p\.yaml: analysis\.poles: must be one of none, all; got 'yes'"):
        parse_config({**d, "analysis": {"poles": "yes"}}, "p.yaml")
