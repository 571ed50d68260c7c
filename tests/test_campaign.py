"""Controllers crossed with cases, metrics-first storage, resumable studies, sdre rerun."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
import yaml
from test_montecarlo import small_config

from sdre_cli.core.metrics import METRIC_UNITS
from sdre_cli.errors import ConfigError, StorageError
from sdre_cli.pipeline import open_study, rerun_run, run_study
from sdre_cli.storage.results import read_runs, read_trajectories, trajectory_dataset
from sdre_cli.storage.schema import SCHEMA_VERSION
from sdre_cli.storage.staging import KILLED, STUDY_STAGING
from sdre_cli.study.config import load_config, parse_config
from sdre_cli.study.resources import ResourceError, check_resources

QUIET = {"say": lambda m: None}
ROOT = Path(__file__).resolve().parents[1]
DATA = [c for c in ("t", "sigma_1", "sigma_2", "sigma_3", "omega_1", "omega_2", "omega_3", "tau_1", "tau_2", "tau_3")]


def _crossed(runs=3, controllers=("sdre-table", "lqr"), **kw):
    d = small_config(runs=runs, **kw)
    d["cases"] = d["cases"][:2]
    d["montecarlo"]["levels"] = d["montecarlo"]["levels"][:1]
    d["controllers"] = list(controllers)
    return d


def _fail(d, match):
    with pytest.raises(ConfigError, match=match) as exc:
        parse_config(d, "c.yaml")
    assert "\n" not in str(exc.value)


# ---------------------------------------------------------------- the controllers list


def test_bad_controllers_lists_name_the_field():
    _fail(_crossed(controllers=["sdre-table", "pid"]), r"c.yaml: controllers\[1\]: unknown controller 'pid'")
    _fail(_crossed(controllers=[]), "c.yaml: controllers: must be a non-empty list")
    _fail(_crossed(controllers=["lqr", "lqr"]), r"controllers\[1\]: duplicate controller 'lqr'")
    d = _crossed()
    d["cases"][0]["controller"] = "lqr"
    _fail(d, r"c.yaml: cases\[0\].controller: cannot be given beside the top-level controllers list")
    _fail(
        _crossed(controllers=[{"name": "x", "kind": "lqr", "breakpoints": {"sigma": [-1, 1], "omega_deg_s": [-5, 5]}}]),
        r"controllers\[0\].breakpoints: applies only to kind 'sdre-table'",
    )
    _fail(_crossed(controllers=[{"name": "fine"}]), r"controllers\[0\].kind")


def test_a_grid_too_big_is_refused_with_its_size(monkeypatch):
    from sdre_cli.study import resources

    monkeypatch.setattr(resources, "available_memory", lambda: 20 * 2**30)
    big = {"sigma": np.linspace(-1, 1, 31).tolist(), "omega_deg_s": np.linspace(-5, 5, 31).tolist()}
    cfg = parse_config(
        _crossed(controllers=["lqr", {"name": "huge", "kind": "sdre-table", "breakpoints": big}]), "g.yaml"
    )
    with pytest.raises(
        ResourceError, match=r"g.yaml: controllers\[1\].breakpoints: a gain table of 887,503,681 points"
    ):
        check_resources(cfg, None, what="montecarlo")


def test_the_refinement_grids_pass_the_memory_estimate():
    cfg = load_config(ROOT / "configs" / "refinement.yaml")
    est = check_resources(cfg, None, what="table")
    assert est.grid_points == 7**6
    assert est.table_memory_bytes < 4e9  # 4 GB: the bound on building the 7-point table
    assert [s.name for s in cfg.controllers] == ["table3", "table5", "table7", "sdre-online"]


def test_new_keys_enter_the_hash_only_when_set():
    cfg = load_config(ROOT / "configs" / "paper.yaml")
    assert "controllers" not in cfg.normalized
    assert not {"trajectories", "trajectory_step_s"} & set(cfg.normalized["montecarlo"])
    d = yaml.safe_load((ROOT / "configs" / "paper.yaml").read_text())
    d["montecarlo"]["trajectories"] = "all"  # the default, spelled out
    assert parse_config(d).config_hash == cfg.config_hash
    d["montecarlo"]["trajectories"] = 5
    assert parse_config(d).config_hash != cfg.config_hash
    d["montecarlo"]["trajectories"] = "all"
    d["montecarlo"]["trajectory_step_s"] = 2.0
    assert parse_config(d).config_hash != cfg.config_hash


# ---------------------------------------------------------------- crossed studies


@pytest.fixture(scope="module")
def crossed(tmp_path_factory):
    out = tmp_path_factory.mktemp("x") / "s"
    run_study(parse_config(_crossed(), "x.yaml"), out, jobs=1, **QUIET)
    return out


def test_every_case_runs_with_every_controller_on_paired_spacecraft(crossed):
    runs, meta = read_runs(crossed)
    assert meta["schema_version"] == SCHEMA_VERSION == 6
    pairs = list(dict.fromkeys(zip(runs["case"], runs["controller"])))
    assert pairs == [("case1", "sdre-table"), ("case1", "lqr"), ("case2", "sdre-table"), ("case2", "lqr")]
    inertia = ["Ixx", "Iyy", "Izz", "Ixy", "Ixz", "Iyz"]
    by_run = runs.groupby("run")[inertia].nunique()
    assert (by_run == 1).all().all()  # run k: the same spacecraft under every case and controller
    assert runs.groupby("run")["Ixx"].first().nunique() == 4  # and runs differ from each other
    # Tables only for the table controller, one per case.
    assert sorted(p.name for p in (crossed / "tables").iterdir()) == [
        "case1--sdre-table.parquet",
        "case2--sdre-table.parquet",
    ]
    parts = sorted(str(p.relative_to(crossed / "trajectories").parent) for p in crossed.rglob("part-*.parquet"))
    assert "case1/controller=lqr/level=10pct".replace("case1", "case=case1") in parts
    ds = trajectory_dataset(crossed)
    assert {"case", "controller", "level"} <= set(ds.schema.names)
    # The controllers really differ: LQR's nominal torque is not the table's.
    a = read_trajectories(crossed, "case2", "10pct", [0], "sdre-table")
    b = read_trajectories(crossed, "case2", "10pct", [0], "lqr")
    assert len(a) == len(b) > 0 and not np.allclose(a["tau_1"], b["tau_1"])


def test_kept_trajectories_and_coarser_step(tmp_path, crossed):
    d = _crossed()
    d["montecarlo"]["trajectory_step_s"] = 60.0  # 3x the output step of 20 s
    out = tmp_path / "k"
    runs = run_study(parse_config(d, "k.yaml"), out, jobs=1, trajectories="2", **QUIET)
    full, _ = read_runs(crossed)
    metrics = [*METRIC_UNITS, "n_steps", "n_rejected"]
    # The runs table has every run, and its metrics are those on the full output step (and those of
    # runs that kept their trajectories, though runs 2 and on ran metrics-only, docs/model.md §M13).
    assert len(runs) == len(full)
    pd.testing.assert_frame_equal(runs[metrics], full[metrics])
    traj = trajectory_dataset(out).to_table().to_pandas()
    assert sorted(traj["run"].unique()) == [0, 1]
    assert np.allclose(np.diff(np.sort(traj["t"].unique())), 60.0)
    stored = read_trajectories(crossed, "case1", "10pct", [1], "lqr")
    coarse = read_trajectories(out, "case1", "10pct", [1], "lqr")
    pd.testing.assert_frame_equal(coarse[DATA], stored[DATA].iloc[::3].reset_index(drop=True))
    meta = read_runs(out)[1]
    assert meta["trajectories"] == {"runs": 2, "step_s": 60.0}
    with pytest.raises(ConfigError, match="must be a whole multiple of simulation.output_step_s"):
        d["montecarlo"]["trajectory_step_s"] = 30.0
        parse_config(d, "k.yaml")


def test_rerun_rebuilds_a_stored_run_bit_for_bit(crossed, tmp_path):
    out = tmp_path / "r.parquet"
    row, path = rerun_run(crossed, "case2", "10pct", 2, "lqr", out)
    stored = read_trajectories(crossed, "case2", "10pct", [2], "lqr")
    new = pq.read_table(path).to_pandas()
    for c in DATA:
        assert np.array_equal(new[c].to_numpy(), stored[c].to_numpy()), c
    runs, _ = read_runs(crossed)
    r = runs[(runs["case"] == "case2") & (runs["controller"] == "lqr") & (runs["run"] == 2)].iloc[0]
    for m in ("cost_J", "max_torque_Nm", "effort_Nms", "Ixx", "Iyz"):
        assert row[m] == r[m]
    with pytest.raises(ConfigError, match="--controller: the study ran sdre-table, lqr; name one"):
        rerun_run(crossed, "case2", "10pct", 2)
    with pytest.raises(ConfigError, match=r"--run: must be within 0..3"):
        rerun_run(crossed, "case2", "10pct", 9, "lqr")


def test_rerun_cli_prints_metrics(crossed, tmp_path):
    r = subprocess.run(
        [sys.executable, "-m", "sdre_cli.cli", "rerun", str(crossed), "--case", "case1", "--level", "10pct",
         "--run", "1", "--controller", "sdre-table"],
        capture_output=True, text=True,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    runs, _ = read_runs(crossed)
    cost = runs[(runs["case"] == "case1") & (runs["controller"] == "sdre-table") & (runs["run"] == 1)]["cost_J"]
    assert "case1/sdre-table/10pct run 1: ok" in r.stdout
    assert f"{cost.iloc[0]:.6g}" in r.stdout


# ---------------------------------------------------------------- killed and resumed


def _write_cfg(tmp_path, d, name="k.yaml"):
    p = tmp_path / name
    p.write_text(yaml.safe_dump(d))
    return p


def _sdre(*args):
    return [sys.executable, "-m", "sdre_cli.cli", *args]


def test_sigkilled_study_resumes_to_the_same_result(tmp_path):
    d = small_config(runs=23, horizon=3000.0, step=10.0)
    d["montecarlo"]["batch_size"] = 2
    d["cases"] = d["cases"][1:2]
    cfg_path = _write_cfg(tmp_path, d)
    whole, killed = tmp_path / "whole", tmp_path / "killed"
    subprocess.run(_sdre("montecarlo", str(cfg_path), "--out", str(whole), "--jobs", "1"), check=True,
                   capture_output=True)  # fmt: skip
    proc = subprocess.Popen(_sdre("montecarlo", str(cfg_path), "--out", str(killed), "--jobs", "1"),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    batches = killed / STUDY_STAGING / "batches"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and len(list(batches.rglob("rows-*.parquet"))) < 5:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done_before = len(list(batches.rglob("rows-*.parquet")))
    assert 5 <= done_before < 24  # 24 batches of 2 runs: killed mid-study
    assert not (killed / "runs.parquet").exists() and not (killed / "trajectories").exists()
    # A plain run refuses; a changed config cannot resume it.
    r = subprocess.run(_sdre("montecarlo", str(cfg_path), "--out", str(killed)), capture_output=True, text=True)
    assert r.returncode == 2 and r.stderr.strip().endswith(KILLED) and len(r.stderr.strip().splitlines()) == 1
    d2 = dict(d, montecarlo=dict(d["montecarlo"], seed=1))
    r = subprocess.run(_sdre("montecarlo", str(_write_cfg(tmp_path, d2, "k2.yaml")), "--out", str(killed), "--resume"),
                       capture_output=True, text=True)  # fmt: skip
    assert r.returncode == 2 and "--resume: the killed study here ran another config" in r.stderr
    r = subprocess.run(_sdre("montecarlo", str(cfg_path), "--out", str(killed), "--resume", "--jobs", "1"),
                       capture_output=True, text=True)  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert f"resuming: {done_before} finished batches kept" in r.stderr
    a, b = open_study(whole), open_study(killed)
    pd.testing.assert_frame_equal(a.runs, b.runs)
    ta = a.dataset.to_table().to_pandas().sort_values(["case", "controller", "level", "run", "t"], ignore_index=True)
    tb = b.dataset.to_table().to_pandas().sort_values(["case", "controller", "level", "run", "t"], ignore_index=True)
    pd.testing.assert_frame_equal(ta, tb)
    assert not (killed / STUDY_STAGING).exists()


def test_resume_with_nothing_to_resume_and_overwrite_discards(tmp_path):
    cfg = parse_config(_crossed(runs=1), "x.yaml")
    with pytest.raises(StorageError, match="--resume: no killed study to resume here"):
        run_study(cfg, tmp_path / "new", resume=True, **QUIET)
    assert not (tmp_path / "new").exists()
    out = tmp_path / "s"
    (out / STUDY_STAGING).mkdir(parents=True)
    (out / STUDY_STAGING / "study.json").write_text('{"config_hash": "x"}')
    with pytest.raises(StorageError, match=KILLED):
        run_study(cfg, out, **QUIET)
    run_study(cfg, out, overwrite=True, **QUIET)
    assert not (out / STUDY_STAGING).exists() and (out / "runs.parquet").is_file()
    with pytest.raises(StorageError, match="--resume: holds a complete study result"):
        run_study(cfg, out, resume=True, **QUIET)


def test_batches_are_fsynced(tmp_path, monkeypatch):
    """Each finished batch's files and their directories are fsynced before the batch counts as done."""
    from sdre_cli.storage import atomic

    synced = []
    real = atomic.fsync_path
    monkeypatch.setattr(atomic, "fsync_path", lambda p: (synced.append(Path(p)), real(p))[1])
    run_study(parse_config(_crossed(runs=1, controllers=["lqr"]), "x.yaml"), tmp_path / "s", jobs=1, **QUIET)
    names = [p.name for p in synced]
    assert sum(n.startswith(".rows-") for n in names) == 2  # two scenarios, one batch each (tmp names)
    assert sum(n.startswith(".part-") for n in names) == 2
    assert sum(n == "level=10pct" for n in names) >= 4  # each file's directory after its rename


@pytest.mark.parametrize(
    "args, msg",
    [
        (["--trajectories", "-1"], "--trajectories: must be all, none or a number of runs N >= 0, got -1"),
        (["--trajectories", "some"], "--trajectories: must be all, none or a number of runs N >= 0, got 'some'"),
        (["--backend", "spark"], "--backend: must be one of serial, threads, loky, dask, got 'spark'"),
        (["--resume"], "--resume: no killed study to resume here"),
        (["--resume", "--overwrite"], "--resume and --overwrite: choose one"),
    ],
)
def test_bad_campaign_options(tmp_path, args, msg):
    cfg_path = _write_cfg(tmp_path, _crossed(runs=1))
    out = tmp_path / "out"
    r = subprocess.run(_sdre("montecarlo", str(cfg_path), "--out", str(out), *args), capture_output=True, text=True)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and msg in lines[0], r.stderr
    assert not out.exists()


def test_keyboard_interrupt_keeps_finished_batches_for_resume(tmp_path, monkeypatch):
    from conftest import interrupt_on_write

    cfg = parse_config(_crossed(runs=7), "x.yaml")  # 4 scenarios x 2 batches of 4
    whole = run_study(cfg, tmp_path / "whole", jobs=1, **QUIET)
    interrupt_on_write(monkeypatch, 3)
    out = tmp_path / "s"
    with pytest.raises(KeyboardInterrupt):
        run_study(cfg, out, jobs=1, **QUIET)
    monkeypatch.undo()
    assert len(list((out / STUDY_STAGING).rglob("rows-*.parquet"))) == 2
    resumed = run_study(cfg, out, jobs=1, resume=True, **QUIET)
    pd.testing.assert_frame_equal(whole, resumed)
    assert os.listdir(out) and not (out / STUDY_STAGING).exists()


# ---------------------------------------------------------------- older layouts

OLD = Path(__file__).parent / "data" / "study-v3"
"""A study written by sdre with schema version 3 (the golden set before controllers were crossed with
cases): trajectories ``case=/level=``, tables ``tables/<case>.parquet``; kept as it was written."""


def test_a_version_3_study_reads_as_sdre_table(tmp_path):
    from sdre_cli.storage.consistency import check_consistent
    from sdre_cli.storage.tables import find_table, read_table

    runs, meta = read_runs(OLD)
    assert meta["schema_version"] == 3 and set(runs["controller"]) == {"sdre-table"}
    assert (OLD / "trajectories" / "case=case2" / "level=20pct").is_dir()
    traj = read_trajectories(OLD, "case2", "20pct", [0])
    assert len(traj) > 0 and traj["t"].is_monotonic_increasing
    assert len(read_trajectories(OLD, "case2", "20pct", [0], controller="lqr")) == 0  # v3 ran sdre-table only
    index = check_consistent(OLD)
    assert index.present("case2", "20pct", "sdre-table") == set(runs[runs["case"] == "case2"]["run"])
    table, _ = read_table(find_table(OLD, "case2", "sdre-table"))
    assert find_table(OLD, "case2").name == "case2.parquet" and table.gains.shape[1:] == (3, 6)
    # sdre rerun needs the stored config, which version 3 did not keep: one line says so.
    with pytest.raises(StorageError, match="holds no stored config"):
        rerun_run(OLD, "case2", "20pct", 0)


def test_a_study_just_starting_is_in_use_not_foreign(tmp_path):
    """Between taking its lock and writing study.json, a study's directory holds only the lock and an
    empty .study-staging/: a second writer must hear that it is in use, not that it is foreign."""
    from sdre_cli.storage.directory import DirectoryLock

    out = tmp_path / "s"
    (out / STUDY_STAGING).mkdir(parents=True)
    with DirectoryLock(out, exclusive=True, what="x"):
        with pytest.raises(StorageError, match=f"in use by sdre process {os.getpid()}"):
            run_study(parse_config(_crossed(runs=1), "x.yaml"), out, **QUIET)
