"""Schema version 5: units in the files, the README's schema tables, and what v5 changed."""

import re

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest
from conftest import ROOT
from test_montecarlo import small_config

from sdre_cli.pipeline import run_study
from sdre_cli.storage.parquet import read_parquet, write_parquet
from sdre_cli.storage.results import read_runs, read_trajectories
from sdre_cli.storage.schema import RUN_COLUMNS, TABLE_COLUMNS, TRAJECTORY_COLUMNS
from sdre_cli.study.config import parse_config

ADDED_IN_V5 = ("rms_torque_Nm",)
"""Run columns schema version 5 added."""


def _readme_tables() -> list[dict[str, str]]:
    """The ``| column | unit | meaning |`` tables of the README's schema section, in order: each as
    column name -> unit cell (every backticked name of a row's first cell gets its unit)."""
    text = (ROOT / "README.md").read_text()
    section = text.split("## Output: Parquet schema", 1)[1].split("\n## ", 1)[0]
    tables, current = [], None
    for line in section.splitlines():
        if line.startswith("| column | unit | meaning |"):
            current = {}
            tables.append(current)
        elif current is not None and line.startswith("| ---"):
            continue
        elif current is not None and line.startswith("|"):
            cells = line.split("|")
            for name in re.findall(r"`([^`]+)`", cells[1]):
                assert name not in current, f"README lists {name} twice"
                current[name] = cells[2].strip()
        else:
            current = None
    return tables


def test_readme_lists_every_column_with_its_schema_unit():
    tables = _readme_tables()
    assert len(tables) == 3, "README's schema section: runs, trajectories, gain tables"
    for readme, declared in zip(tables, (RUN_COLUMNS, TRAJECTORY_COLUMNS, TABLE_COLUMNS)):
        assert readme == {name: unit or "" for name, unit in declared.items()}


def _stored_units(path) -> dict[str, str | None]:
    # Read with pyarrow alone: the field metadata as any Parquet reader sees it.
    out = {}
    for field in pq.read_schema(path):
        meta = field.metadata or {}
        out[field.name] = meta[b"unit"].decode() if b"unit" in meta else None
    return out


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    """A small study: one case, a principal level with an initial-condition dispersion and an
    elementwise one, every trajectory kept."""
    d = small_config(
        runs=3,
        levels=[
            {
                "name": "p",
                "mode": "principal",
                "percent": 20,
                "axis_angle_deg": 10,
                "initial_angle_deg": 5,
                "initial_rate_deg_s": 0.01,
            },
            {"name": "e", "mode": "elementwise", "percent": 20},
        ],
        horizon=200.0,
        step=0.1,
    )
    d["cases"] = d["cases"][:1]
    cfg = parse_config(d, "s.yaml")
    out = tmp_path_factory.mktemp("v5") / "s"
    runs = run_study(cfg, out, jobs=1, say=lambda m: None)
    return cfg, out, runs


def test_every_written_column_carries_its_schema_unit(study):
    _, out, _ = study
    assert _stored_units(out / "runs.parquet") == RUN_COLUMNS
    parts = sorted((out / "trajectories").rglob("part-*.parquet"))
    tables = sorted((out / "tables").glob("*.parquet"))
    assert len(parts) >= 2 and tables
    for part in parts:
        assert _stored_units(part) == TRAJECTORY_COLUMNS
    for table in tables:
        assert _stored_units(table) == TABLE_COLUMNS
    # The convention itself: dimensionless is "1", text has no unit.
    assert RUN_COLUMNS["cost_J"] == "1" and RUN_COLUMNS["reason"] is None


def _as_version_4(out, into):
    """``out``'s runs.parquet as sdre wrote it at schema version 4: ``effort_Ns``, ``reason`` "" for
    an ok run, none of the columns version 5 added."""
    table, meta = read_parquet(out / "runs.parquet")
    keep = [c for c in table.column_names if c not in ADDED_IN_V5]
    table = table.select(keep).rename_columns(["effort_Ns" if c == "effort_Nms" else c for c in keep])
    reason = pc.fill_null(table.column("reason"), "")
    table = table.set_column(table.column_names.index("reason"), "reason", reason)
    into.mkdir()
    write_parquet(into / "runs.parquet", table, {**meta, "schema_version": 4})
    return table


def test_a_version_4_file_reads_with_the_version_5_names(study, tmp_path):
    _, out, runs = study
    old = _as_version_4(out, tmp_path / "v4")
    assert "effort_Nms" not in old.column_names and "effort_Ns" in old.column_names
    got, meta = read_runs(tmp_path / "v4")
    assert list(got.columns) == list(RUN_COLUMNS)
    np.testing.assert_array_equal(got["effort_Nms"], old.column("effort_Ns").to_numpy())
    np.testing.assert_array_equal(got["effort_Nms"], runs["effort_Nms"])
    # Unknown before version 5, and said so.
    assert got["rms_torque_Nm"].isna().all() and set(ADDED_IN_V5) <= set(meta["filled_columns"])
    # "" of an ok run read as null, as version 5 writes it.
    assert (old.column("reason").to_pylist() == [""] * old.num_rows) and got["reason"].isna().all()


def test_an_ok_run_has_a_null_reason_and_a_failed_one_its_reason(study, tmp_path):
    _, out, runs = study
    stored = pq.read_table(out / "runs.parquet")
    assert stored.schema.field("reason").type == pa.large_string()
    assert set(runs["status"]) == {"ok"} and stored.column("reason").null_count == stored.num_rows
    d = small_config(runs=1, horizon=200.0, levels=[{"name": "p", "mode": "principal", "percent": 10}])
    d["cases"] = d["cases"][:1]
    d["simulation"]["max_steps"] = 5  # every run stops at its step limit
    failed = run_study(parse_config(d, "f.yaml"), tmp_path / "f", jobs=1, say=lambda m: None)
    assert set(failed["status"]) == {"failed"}
    reasons = pq.read_table(tmp_path / "f" / "runs.parquet").column("reason").to_pylist()
    assert all(r.startswith("maximum number of integration steps reached at t=") for r in reasons)


def test_the_version_3_fixture_reads_with_the_version_5_names():
    got, _ = read_runs(ROOT / "tests" / "data" / "study-v3")
    raw = pq.read_table(ROOT / "tests" / "data" / "study-v3" / "runs.parquet")
    assert "effort_Nms" in got.columns and "effort_Ns" not in got.columns
    np.testing.assert_array_equal(got["effort_Nms"], raw.column("effort_Ns").to_numpy())


def test_rms_torque_agrees_with_the_stored_trajectory(study):
    """sqrt(integral ||tau||^2 dt / T) by the trapezoid rule on the stored 0.1 s samples, against the
    value integrated with the state; and Cauchy-Schwarz: effort = integral ||tau|| <= T rms."""
    _, out, runs = study
    checked = 0
    for level in ("p", "e"):
        traj = read_trajectories(out, "case1", level)
        for run, g in traj.groupby("run"):
            row = runs[(runs["level"] == level) & (runs["run"] == run)].iloc[0]
            t = g["t"].to_numpy()
            tau2 = (g[["tau_1", "tau_2", "tau_3"]].to_numpy() ** 2).sum(axis=1)
            T = t[-1] - t[0]
            # The trapezoid's error at 0.1 s is ~3e-5 on case 1's sharp initial transient (6e-3 at 1 s,
            # 4e-7 at 0.01 s: it converges to the integrated value as h^2).
            assert row["rms_torque_Nm"] == pytest.approx(np.sqrt(np.trapezoid(tau2, t) / T), rel=2e-4)
            assert row["effort_Nms"] <= T * row["rms_torque_Nm"] * (1 + 1e-12)
            checked += 1
    assert checked == 8
