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
from sdre_cli.storage.tables import copy_table, read_table
from sdre_cli.study.config import parse_config
from sdre_cli.study.dispersion import (
    DISPERSION_COLUMNS,
    INERTIA_ENTRIES,
    inertia_from_parameters,
    initial_state_from_parameters,
    parameter_names,
    sample_run,
)

ADDED_IN_V5 = ("rms_torque_Nm", *DISPERSION_COLUMNS)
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


def _inertia(row) -> np.ndarray:
    I = np.empty((3, 3))
    for name, (i, j) in INERTIA_ENTRIES:
        I[i, j] = I[j, i] = row[name]
    return I


def test_the_disp_columns_rebuild_each_runs_inertia_and_initial_state(study):
    cfg, out, runs = study
    levels = {lv.name: lv for lv in cfg.montecarlo.levels}
    traj = {lv: read_trajectories(out, "case1", lv) for lv in levels}
    sc = cfg.montecarlo
    for _, row in runs.iterrows():
        lv = levels[row["level"]]
        used = parameter_names(lv)
        unused = [c for c in DISPERSION_COLUMNS if c not in used]
        assert np.isnan(row[unused].to_numpy(dtype=float)).all(), unused
        values = row[list(used)].to_numpy(dtype=float)
        if row["run"] == 0:
            assert (values == 0).all()  # the set's centre
        I = inertia_from_parameters(cfg.inertia, lv, row)
        stored = _inertia(row)
        assert np.abs(I - stored).max() <= 1e-12 * np.abs(stored).max()
        # The initial state: the stored trajectory's first sample, and the sampler's own draw.
        sigma, omega = initial_state_from_parameters(cfg.sigma0, cfg.omega0_rad_s, lv, row)
        first = traj[row["level"]].query(f"run == {row['run']} and t == 0").iloc[0]
        np.testing.assert_allclose(sigma, first[["sigma_1", "sigma_2", "sigma_3"]].to_numpy(float), rtol=0, atol=1e-12)
        np.testing.assert_allclose(omega, first[["omega_1", "omega_2", "omega_3"]].to_numpy(float), rtol=0, atol=1e-15)
        _, _, sigma_ref, omega_ref = sample_run(cfg.inertia, lv, sc.seed, int(row["run"]), cfg.sigma0, cfg.omega0_rad_s)
        np.testing.assert_allclose(sigma, sigma_ref, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(omega, omega_ref)
        # Inside the set: the factors within [-p, p], the rotations within their angles.
        p = lv.percent / 100
        factors = [c for c in used if c.startswith("disp_factor")]
        assert (np.abs(row[factors].to_numpy(float)) <= p).all()
        if lv.mode == "principal":
            assert np.linalg.norm(row[["disp_rot_1", "disp_rot_2", "disp_rot_3"]].to_numpy(float)) <= np.radians(
                lv.axis_angle_deg
            )
        if lv.initial_angle_deg:
            rot = row[["disp_ic_rot_1", "disp_ic_rot_2", "disp_ic_rot_3"]].to_numpy(float)
            assert np.linalg.norm(rot) <= np.radians(lv.initial_angle_deg)
    assert set(runs["level"]) == {"p", "e"} and len(runs) == 8


def test_the_set_centre_is_the_nominal_exactly(paper_cfg):
    from sdre_cli.study.config import Level

    for lv in (Level("p", "principal", 20.0, 10.0, 5.0, 0.1), Level("e", "elementwise", 20.0, 0.0)):
        zeros = dict.fromkeys(parameter_names(lv), 0.0)
        np.testing.assert_array_equal(inertia_from_parameters(paper_cfg.inertia, lv, zeros), paper_cfg.inertia)
        sigma, omega = initial_state_from_parameters(np.array([0.1, 0.2, 0.3]), np.zeros(3), lv, zeros)
        np.testing.assert_array_equal(sigma, [0.1, 0.2, 0.3])
        np.testing.assert_array_equal(omega, np.zeros(3))
    # A pure turn of the principal axes keeps the moments; a pure scaling keeps the axes.
    lv = Level("p", "principal", 20.0, 10.0)
    J, V = np.linalg.eigh(paper_cfg.inertia)
    turned = dict.fromkeys(parameter_names(lv), 0.0) | {"disp_rot_3": 0.1}
    np.testing.assert_allclose(
        np.linalg.eigvalsh(inertia_from_parameters(paper_cfg.inertia, lv, turned)), J, rtol=1e-13
    )
    scaled = dict.fromkeys(parameter_names(lv), 0.0) | {"disp_factor_1": 0.1, "disp_factor_2": -0.05}
    expected = V @ np.diag(J * [1.1, 0.95, 1.0]) @ V.T
    np.testing.assert_allclose(inertia_from_parameters(paper_cfg.inertia, lv, scaled), expected, rtol=0, atol=1e-13)


def test_a_reused_table_of_an_older_sdre_gets_its_units(study, tmp_path):
    """A stored table without units (schema version <= 4) copied into a study gains them; its data
    and content hash are the stored ones."""
    _, out, _ = study
    src = next((out / "tables").glob("*.parquet"))
    table, meta = read_parquet(src)
    bare = pa.Table.from_arrays(table.columns, schema=pa.schema([f.remove_metadata() for f in table.schema]))
    write_parquet(tmp_path / "old.parquet", bare, meta)
    assert all(u is None for u in _stored_units(tmp_path / "old.parquet").values())
    copy_table(tmp_path / "old.parquet", tmp_path / "new.parquet")
    assert _stored_units(tmp_path / "new.parquet") == TABLE_COLUMNS
    (a, meta_a), (b, meta_b) = read_table(tmp_path / "old.parquet"), read_table(tmp_path / "new.parquet")
    assert meta_a == meta_b and np.array_equal(a.gains, b.gains) and np.array_equal(a.p_min_eig, b.p_min_eig)
