"""Monte Carlo: dispersions, reproducibility, output schema, faults and bad input."""

import os
import subprocess
import sys
from itertools import permutations

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
import yaml
from conftest import PAPER, interrupt_on_write

from sdre_cli.core.inertia import is_physical
from sdre_cli.errors import StorageError
from sdre_cli.pipeline import run_study
from sdre_cli.storage import results
from sdre_cli.storage.directory import write_marker
from sdre_cli.storage.results import read_runs, read_trajectories
from sdre_cli.storage.schema import RUN_COLUMNS, TRAJECTORY_COLUMNS
from sdre_cli.study.config import Level, parse_config
from sdre_cli.study.dispersion import sample_inertia


def small_config(runs=6, levels=None, step=20.0, horizon=600.0):
    d = yaml.safe_load(PAPER.read_text())
    d["name"] = "small"
    d["simulation"].update(horizon_s=horizon, output_step_s=step)
    d["montecarlo"].update(runs=runs, batch_size=4)
    if levels is not None:
        d["montecarlo"]["levels"] = levels
    return d


def test_principal_dispersion_bounds(paper_cfg):
    nominal = paper_cfg.inertia
    J, V = np.linalg.eigh(nominal)
    lv = Level("x", "principal", 20.0, 10.0)
    for run in range(1, 200):
        I, redraws = sample_inertia(nominal, lv, 7, run)
        assert redraws == 0 and is_physical(I)
        moments = np.linalg.eigvalsh(I)
        # The principal moments are the nominal ones scaled by factors within 1 +/- 20 %
        # (a rotation keeps them; scaling may reorder them).
        assert any(np.all(np.abs(moments[list(p)] / J - 1) <= 0.2 + 1e-12) for p in permutations(range(3)))
    I0, r0 = sample_inertia(nominal, lv, 7, 0)
    np.testing.assert_array_equal(I0, nominal)
    # Same (seed, level, run) -> same inertia; another run or seed -> another one.
    a, _ = sample_inertia(nominal, lv, 7, 5)
    np.testing.assert_array_equal(a, sample_inertia(nominal, lv, 7, 5)[0])
    assert not np.array_equal(a, sample_inertia(nominal, lv, 8, 5)[0])
    assert not np.array_equal(a, sample_inertia(nominal, lv, 7, 6)[0])


def test_principal_rotation_angle_bounded():
    nominal = np.diag([10.0, 12.0, 14.0])  # distinct moments: axes are well defined
    lv = Level("x", "principal", 0.0, 10.0)
    angles = []
    for run in range(1, 300):
        I, _ = sample_inertia(nominal, lv, 3, run)
        _, W = np.linalg.eigh(I)
        # angle between each nominal axis and the perturbed one
        ang = np.degrees(np.arccos(np.clip(np.abs(np.diag(W)), 0, 1)))
        angles.append(ang.max())
        np.testing.assert_allclose(np.linalg.eigvalsh(I), [10, 12, 14], rtol=1e-12)
    assert max(angles) <= 10.0 + 1e-6
    assert max(angles) > 7.0  # the range is used


def test_elementwise_dispersion_scales_entries(paper_cfg):
    lv = Level("e", "elementwise", 10.0, 0.0)
    nominal = paper_cfg.inertia
    for run in range(1, 100):
        I, _ = sample_inertia(nominal, lv, 1, run)
        ratio = I / nominal
        assert np.all(np.abs(ratio - 1) <= 0.1 + 1e-12)
        np.testing.assert_array_equal(I, I.T)


def test_redraws_recorded_for_extreme_level():
    nominal = np.diag([1.0, 1.0, 1.9])  # near the triangle-inequality edge
    lv = Level("e", "elementwise", 60.0, 0.0)
    draws = [sample_inertia(nominal, lv, 2, run) for run in range(1, 60)]
    assert all(is_physical(I) for I, _ in draws)
    assert sum(r for _, r in draws) > 0


def _data(study_dir):
    runs, _ = read_runs(study_dir)
    traj = pd.concat(
        [read_trajectories(study_dir, c, lv) for c in runs["case"].unique() for lv in runs["level"].unique()]
    )
    return runs, traj


@pytest.mark.parametrize("backend", ["loky", "threads"])
def test_jobs_1_and_2_identical_byte_for_byte(tmp_path, backend):
    from sdre_cli.study.executors import make_executor

    cfg = parse_config(small_config(), "small.yaml")
    a, b = tmp_path / "a", tmp_path / "b"
    run_study(cfg, a, jobs=1, say=lambda m: None)
    run_study(cfg, b, executor=make_executor(2, backend=backend), say=lambda m: None)
    ra, ta = _data(a)
    rb, tb = _data(b)
    pd.testing.assert_frame_equal(ra, rb, check_exact=True)
    assert len(ra) == 4 * 2 * 7
    for col in ta.columns:
        va, vb = ta[col].to_numpy(), tb[col].to_numpy()
        if va.dtype.kind == "f":
            assert va.tobytes() == vb.tobytes(), col
        else:
            assert list(va) == list(vb), col
    # Part files are the same bytes too, apart from the creation time in the metadata.
    for f in sorted((a / "trajectories").rglob("*.parquet")):
        g = b / f.relative_to(a)
        assert pq.read_table(f).replace_schema_metadata(None).equals(pq.read_table(g).replace_schema_metadata(None))


def test_thread_executor_yields_every_result_and_raises_a_task_or_warm_up_error():
    from sdre_cli.study.thread_pool import ThreadExecutor

    with ThreadExecutor(2) as ex:
        assert sorted(ex.map_unordered(lambda x: x * x, range(50))) == [x * x for x in range(50)]
        with pytest.raises(ZeroDivisionError):
            list(ex.map_unordered(lambda x: 1 / x, [1, 0, 2]))
    with ThreadExecutor(2, warm_up=lambda: 1 / 0) as ex, pytest.raises(ZeroDivisionError):
        list(ex.map_unordered(abs, [1]))


def test_loky_workers_store_the_batches_that_keep_trajectories_themselves(tmp_path, monkeypatch):
    """A batch that keeps trajectories has its trajectory part written by the loky worker that ran it
    (this process stages only its rows); one that keeps none hands its rows back and is staged here;
    the study is the serial one."""
    from sdre_cli.storage.staging import StudyStaging

    cfg = parse_config(small_config(runs=6), "small.yaml")  # batches of 4: runs 0-3 and 4-6
    serial = tmp_path / "serial"
    run_study(cfg, serial, jobs=1, trajectories=2, say=lambda m: None)
    staged_here, rows_here = [], []
    original, original_rows = StudyStaging.stage, StudyStaging.stage_rows

    def recording(self, result):
        staged_here.append(result.task.key)
        return original(self, result)

    def recording_rows(self, task, rows):
        rows_here.append(task.key)
        return original_rows(self, task, rows)

    monkeypatch.setattr(StudyStaging, "stage", recording)  # this process only: the workers are fresh ones
    monkeypatch.setattr(StudyStaging, "stage_rows", recording_rows)
    loky = tmp_path / "loky"
    run_study(cfg, loky, jobs=2, trajectories=2, say=lambda m: None)
    scenarios = [(c.name, s.name, lv.name) for c, s in cfg.scenario_pairs() for lv in cfg.montecarlo.levels]
    assert sorted(staged_here) == sorted((*sc, 1) for sc in scenarios)  # batch 1 kept none: staged here
    assert sorted(rows_here) == sorted((*sc, b) for sc in scenarios for b in (0, 1))  # every batch's rows here
    assert len(list((loky / "trajectories").rglob("part-*.parquet"))) == len(scenarios)  # batch 0's, by workers
    (ra, ta), (rb, tb) = _data(serial), _data(loky)
    pd.testing.assert_frame_equal(ra, rb, check_exact=True)
    pd.testing.assert_frame_equal(ta.reset_index(drop=True), tb.reset_index(drop=True), check_exact=True)
    assert sorted(tb["run"].unique()) == [0, 1]


def test_output_schema_and_provenance(tmp_path):
    cfg = parse_config(small_config(runs=3), "small.yaml")
    out = tmp_path / "s"
    runs = run_study(cfg, out, jobs=1, say=lambda m: None)
    assert list(runs.columns) == list(RUN_COLUMNS)
    assert set(runs["status"]) == {"ok"}
    nominal = runs[runs["run"] == 0]
    np.testing.assert_allclose(
        nominal[["Ixx", "Iyy", "Izz", "Ixy", "Ixz", "Iyz"]].to_numpy()[0],
        [9.8194, 9.7030, 9.7309, -0.0721, -0.2893, -0.1011],
    )
    _, meta = read_runs(out)
    for key in ("config_hash", "table_hashes", "package_version", "seed", "created_utc"):
        assert meta[key] is not None, key
    assert meta["config_hash"] == cfg.config_hash and meta["seed"] == cfg.montecarlo.seed
    assert set(meta["table_hashes"]) == {f"case{i}--sdre-table" for i in range(1, 5)}
    md = pq.read_metadata(out / "runs.parquet")
    assert md.row_group(0).column(0).compression == "ZSTD"
    parts = sorted((out / "trajectories").rglob("*.parquet"))
    assert parts[0].parent.name.startswith("level=") and parts[0].parent.parent.name == "controller=sdre-table"
    assert parts[0].parent.parent.parent.name.startswith("case=")
    tmeta = results.dataset_meta(out)
    assert tmeta["config_hash"] == cfg.config_hash and tmeta["kind"] == "trajectories"
    tr = read_trajectories(out, "case2", "10pct")
    assert list(tr.columns) == list(TRAJECTORY_COLUMNS)
    assert len(tr) == 4 * 31 and tr["t"].max() == 600.0
    # The stored nominal trajectory is the engine's run.
    ds = results.trajectory_dataset(out).to_table().to_pandas()
    assert {"case", "controller", "level"} <= set(ds.columns)


def test_existing_result_refused_then_overwritten(tmp_path):
    cfg = parse_config(small_config(runs=1), "small.yaml")
    out = tmp_path / "s"
    run_study(cfg, out, jobs=1, say=lambda m: None)
    with pytest.raises(StorageError, match="--overwrite"):
        run_study(cfg, out, jobs=1, say=lambda m: None)
    (out / "report").mkdir()  # a report of the old result, written by sdre
    write_marker(out / "report", "report", files=[])
    (out / "notes").mkdir()  # the user's own
    (out / "notes" / "n.txt").write_text("mine")
    (out / ".staging-999999").mkdir()  # left by a study that was killed outright
    cfg2 = parse_config(small_config(runs=2), "small.yaml")
    run_study(cfg2, out, jobs=1, say=lambda m: None, overwrite=True)
    assert not (out / "report").exists()
    assert (out / "notes" / "n.txt").read_text() == "mine"
    runs, meta = read_runs(out)
    assert len(runs) == 4 * 2 * 3 and meta["config_hash"] == cfg2.config_hash
    assert len(read_trajectories(out, "case1", "20pct")["run"].unique()) == 3
    assert not any(p.name.startswith(".staging") for p in out.iterdir())


def test_overwrite_keeps_a_report_directory_sdre_did_not_write(tmp_path):
    cfg = parse_config(small_config(runs=1), "small.yaml")
    out = tmp_path / "s"
    run_study(cfg, out, jobs=1, say=lambda m: None)
    (out / "report").mkdir()
    (out / "report" / "draft.tex").write_text("my thesis")
    run_study(cfg, out, jobs=1, say=lambda m: None, overwrite=True)
    assert (out / "report" / "draft.tex").read_text() == "my thesis"


def test_interrupt_leaves_no_partial_result(tmp_path, monkeypatch):
    cfg = parse_config(small_config(runs=12), "small.yaml")
    out = tmp_path / "s"
    interrupt_on_write(monkeypatch, 1)
    with pytest.raises(KeyboardInterrupt):
        run_study(cfg, out, jobs=1, say=lambda m: None)
    assert not out.exists()  # no batch had finished: the study created it, and nothing of it is left
    # Into an existing directory, interrupted after 2 finished batches: nothing under a final name
    # (tables are committed with the runs, not before); the finished batches are kept for --resume.
    out.mkdir()
    monkeypatch.undo()
    said = []
    interrupt_on_write(monkeypatch, 3)
    with pytest.raises(KeyboardInterrupt):
        run_study(cfg, out, jobs=1, say=said.append)
    assert sorted(p.name for p in out.iterdir()) == [".study-staging"]  # the finished batches; the lock it made goes
    assert len(list((out / ".study-staging").rglob("rows-*.parquet"))) == 2
    assert any("--resume continues the study" in m for m in said)


@pytest.mark.parametrize("backend", [[], ["--backend", "threads"]])
def test_sigint_during_parallel_run_exits_nonzero_and_cleans_up(tmp_path, backend, sigint_delivered):
    cfg_path = tmp_path / "big.yaml"
    d = small_config(runs=400, step=1.0, horizon=3000.0)
    cfg_path.write_text(yaml.safe_dump(d))
    out = tmp_path / "out"
    proc = subprocess.Popen(
        [sys.executable, "-m", "sdre_cli.cli", "montecarlo", str(cfg_path), "--out", str(out), "--jobs", "2", *backend],
        stderr=subprocess.PIPE,
        text=True,
    )
    # Wait until the study is running (its staging directory exists), then Ctrl-C.
    import time

    t0 = time.time()
    while time.time() - t0 < 120:
        if out.exists() and any(p.name.startswith(".study-staging") for p in out.iterdir()):
            break
        time.sleep(0.05)
    time.sleep(1.0)
    proc.send_signal(2)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "Traceback" not in err
    assert "nothing was written under a final name" in err
    # Created by the study: removed with everything in it, unless finished batches are kept for --resume.
    if out.exists():
        assert sorted(p.name for p in out.iterdir()) == [
            ".study-staging"
        ]  # the finished batches; the lock it made goes
        assert list((out / ".study-staging").rglob("rows-*.parquet")) and "--resume continues" in err


@pytest.mark.parametrize(
    "mutate,args,message",
    [
        (lambda d: d["montecarlo"]["levels"][0].update(percent=-1), [], "montecarlo.levels[0].percent: must be >= 0"),
        (lambda d: d["montecarlo"]["levels"][0].update(percent=100), [], "montecarlo.levels[0].percent: must be < 100"),
        (lambda d: d["montecarlo"].update(runs=-3), [], "montecarlo.runs: must be >= 0"),
        (lambda d: d["montecarlo"].update(seed="abc"), [], "montecarlo.seed: must be a non-negative integer"),
        (lambda d: d["montecarlo"]["levels"][1].update(mode="normal"), [], "montecarlo.levels[1].mode: must be one"),
        (lambda d: None, ["--jobs", "0"], "--jobs: must be >= 1"),
        (lambda d: None, ["--runs", "-1"], "--runs: must be >= 0"),
    ],
)
def test_bad_montecarlo_input(tmp_path, mutate, args, message):
    d = small_config()
    mutate(d)
    p = tmp_path / "c.yaml"
    p.write_text(yaml.safe_dump(d))
    out = tmp_path / "out"
    r = subprocess.run(
        [sys.executable, "-m", "sdre_cli.cli", "montecarlo", str(p), "--out", str(out), *args],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 2, r.stderr
    assert message in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert not out.exists()


def test_runs_zero_gives_nominal_runs_only(tmp_path):
    d = small_config()
    p = tmp_path / "c.yaml"
    p.write_text(yaml.safe_dump(d))
    out = tmp_path / "out"
    r = subprocess.run(
        [sys.executable, "-m", "sdre_cli.cli", "montecarlo", str(p), "--out", str(out), "--runs", "0", "--jobs", "1"],
        capture_output=True,
        text=True,
        env={**os.environ},
    )
    assert r.returncode == 0, r.stderr
    runs, _ = read_runs(out)
    assert list(runs["run"].unique()) == [0] and len(runs) == 8
    assert "case1" in r.stdout and "torque p50" in r.stdout


def test_existing_result_refused_by_cli_in_one_line(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text(yaml.safe_dump(small_config(runs=1)))
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "sdre_cli.cli", "montecarlo", str(p), "--out", str(out), "--jobs", "2"]
    # The existing result, written on one process (two loky workers would only cost their start-up).
    assert subprocess.run([*cmd[:-1], "1"], capture_output=True, text=True).returncode == 0
    before = (out / "runs.parquet").read_bytes()
    r = subprocess.run(cmd, capture_output=True, text=True)
    assert r.returncode == 2
    assert r.stderr.strip() == f"error: {out}: already holds a study result; pass --overwrite to replace it"
    assert (out / "runs.parquet").read_bytes() == before


@pytest.mark.parametrize("seed", [0, 1, 7, 2**40 + 3, 2**80 + 5])
def test_sample_run_is_the_seedsequence_stream(paper_cfg, seed):
    """sample_run reseeds one PCG64 per thread with its own SeedSequence hash: the same draws, bit
    for bit, as numpy's SeedSequence(seed, spawn_key=(level, run)) (run_rng), for every kind of level."""
    from sdre_cli.study.dispersion import sample_inertia_rng, sample_initial_state, sample_run

    levels = [
        Level("10pct", "principal", 10.0, 5.0),
        Level("elem", "elementwise", 30.0, 0.0),
        Level("ic", "principal", 20.0, 10.0, initial_angle_deg=30.0, initial_rate_deg_s=0.05),
    ]
    sigma0, omega0 = paper_cfg.sigma0, np.radians([0.01, -0.02, 0.0])
    for level in levels:
        for run in (0, 1, 2, 17, 10**6, 2**33 + 1):
            I, redraws, sigma, omega = sample_run(paper_cfg.inertia, level, seed, run, sigma0, omega0)
            I_ref, redraws_ref, rng = sample_inertia_rng(paper_cfg.inertia, level, seed, run)
            sigma_ref, omega_ref = sample_initial_state(sigma0, omega0, level, run, rng)
            np.testing.assert_array_equal(I, I_ref)
            np.testing.assert_array_equal(sigma, sigma_ref)
            np.testing.assert_array_equal(omega, omega_ref)
            assert redraws == redraws_ref
