"""The Dask backend: a real scheduler and two workers over loopback TCP, a worker killed mid-study, bad input.

Every address here is 127.0.0.1. The tests that need ``dask.distributed`` skip
when it is not installed, except under ``CI=true``, where a missing Dask is a
failure (CI installs the ``dask`` extra).
"""

import contextlib
import importlib.util
import json
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pandas as pd
import pytest
import yaml
from conftest import PAPER, ROOT

from sdre_cli.pipeline import run_study
from sdre_cli.storage.results import read_runs, read_trajectories
from sdre_cli.study.config import parse_config
from sdre_cli.study.executors import DASK_INSTALL, BackendError, DaskExecutor, make_executor, map_ordered
from sdre_cli.study.loky_pool import ONE_THREAD_ENV
from sdre_cli.study.montecarlo import warm_up

HAVE_DASK = importlib.util.find_spec("distributed") is not None
needs_dask = pytest.mark.skipif(
    not HAVE_DASK and os.environ.get("CI") != "true",
    reason=f"dask.distributed is not installed ({DASK_INSTALL}); under CI=true this is a failure",
)


def _config(cases=("case1", "case2"), levels=2, runs=3, batch_size=2, horizon=600.0, step=20.0):
    d = yaml.safe_load(PAPER.read_text())
    d["name"] = "dask"
    d["simulation"].update(horizon_s=horizon, output_step_s=step)
    d["cases"] = [c for c in d["cases"] if c["name"] in cases]
    d["montecarlo"].update(runs=runs, batch_size=batch_size)
    d["montecarlo"]["levels"] = d["montecarlo"]["levels"][:levels]
    return parse_config(d, "dask.yaml")


def _data(study_dir):
    """The runs table and every trajectory sample, sorted by (case, controller, level, run[, t])."""
    runs, _ = read_runs(study_dir)
    traj = pd.concat(
        [
            read_trajectories(study_dir, c, lv).assign(case=c, level=lv)
            for c, lv in runs[["case", "level"]].drop_duplicates().values
        ]
    )
    keys = [k for k in ("case", "controller", "level", "run") if k in runs.columns]
    runs = runs.sort_values(keys, kind="stable").reset_index(drop=True)
    traj = traj.sort_values([k for k in keys if k in traj.columns] + ["t"], kind="stable").reset_index(drop=True)
    return runs, traj


def _assert_bitwise_equal(a: pd.DataFrame, b: pd.DataFrame) -> None:
    assert list(a.columns) == list(b.columns) and len(a) == len(b) > 0
    for col in a.columns:
        va, vb = a[col].to_numpy(), b[col].to_numpy()
        if va.dtype.kind in "fiu":
            assert va.dtype == vb.dtype and va.tobytes() == vb.tobytes(), col
        else:
            assert list(va) == list(vb), col


def _alive(pid: int) -> bool:
    import psutil

    try:
        return psutil.Process(pid).status() != psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return False


@contextlib.contextmanager
def _tcp_cluster(tmp_path, n_workers=2):
    """``dask scheduler`` and ``n_workers`` x ``dask worker --nworkers 1 --nthreads 1``, all on 127.0.0.1.

    Yields the scheduler's address and the processes; whatever is still running at the end is killed.
    """
    # This worktree first, so the workers import the same sdre_cli as the test (and this module's functions).
    path = [str(ROOT), str(ROOT / "tests"), os.environ.get("PYTHONPATH", "")]
    env = {**os.environ, **ONE_THREAD_ENV, "PYTHONPATH": os.pathsep.join(path)}
    sched_file = tmp_path / "scheduler.json"
    log = open(tmp_path / "cluster.log", "w")  # noqa: SIM115 - closed below
    common = dict(env=env, stdout=log, stderr=subprocess.STDOUT, cwd=tmp_path)
    procs = [
        subprocess.Popen(
            [sys.executable, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1", "--port", "0"]
            + ["--scheduler-file", str(sched_file), "--no-dashboard", "--idle-timeout", "600"],
            **common,
        )
    ]
    try:
        deadline = time.monotonic() + 60
        while not (sched_file.exists() and sched_file.stat().st_size > 0):
            assert procs[0].poll() is None and time.monotonic() < deadline, (tmp_path / "cluster.log").read_text()
            time.sleep(0.1)
        address = json.loads(sched_file.read_text())["address"]
        assert address.startswith("tcp://127.0.0.1:")
        for k in range(n_workers):
            procs.append(
                subprocess.Popen(
                    [sys.executable, "-m", "distributed.cli.dask_worker", address, "--nworkers", "1", "--nthreads", "1"]
                    + ["--host", "127.0.0.1", "--no-dashboard", "--death-timeout", "60", "--name", f"w{k}"],
                    **common,
                )
            )
        from distributed import Client

        with Client(address, timeout=30, set_as_default=False) as client:
            client.wait_for_workers(n_workers, timeout=60)
        yield address, procs
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
            p.wait(timeout=30)
        log.close()


@pytest.fixture(scope="module")
def tcp_cluster(tmp_path_factory):
    with _tcp_cluster(tmp_path_factory.mktemp("cluster")) as cluster:
        yield cluster


@needs_dask
def test_study_on_tcp_cluster_matches_loky_bitwise(tcp_cluster, tmp_path):
    address, _ = tcp_cluster
    cfg = _config()  # 2 cases x 2 levels x runs 0..3, in tasks of 2 runs
    loky, dask = tmp_path / "loky", tmp_path / "dask"
    executor = DaskExecutor(jobs=5, scheduler=address, warm_up=warm_up)  # jobs is ignored with a scheduler
    run_study(cfg, loky, jobs=2)
    assert executor.jobs == 2  # the cluster's two worker threads
    run_study(cfg, dask, executor=executor)
    assert executor._closed
    runs_l, traj_l = _data(loky)
    runs_d, traj_d = _data(dask)
    assert len(runs_l) == 2 * 2 * 4 and len(traj_l) == 2 * 2 * 4 * 31  # 31 samples: 0..600 s every 20 s
    assert set(runs_l["status"]) == {"ok"}
    _assert_bitwise_equal(runs_l, runs_d)
    _assert_bitwise_equal(traj_l, traj_d)


def _fails_on_5(path, x):
    with open(path, "a") as f:  # one line per call: how often the worker ran it
        f.write(f"{x}\n")
    if x == 5:
        raise ValueError(f"bad item {x}")
    return x


def _square(x):
    return x * x


@needs_dask
def test_dask_fn_error_surfaces_once_and_items_are_drawn_lazily(tcp_cluster, tmp_path):
    import functools

    address, _ = tcp_cluster
    calls = tmp_path / "calls.txt"
    drawn = []

    def items():
        for k in range(10**9):  # far more than could be listed
            drawn.append(k)
            yield k

    with make_executor(1, backend="dask", scheduler=address) as ex:
        assert map_ordered(ex, _square, range(7)) == [0, 1, 4, 9, 16, 25, 36]
        for _ in zip(range(5), ex.map_unordered(_square, items())):
            pass
        # 5 consumed, then at most one refill per result beyond the 3 per worker thread in flight.
        assert len(drawn) <= 5 + 3 * 2
        with pytest.raises(ValueError, match="bad item 5"):
            list(ex.map_unordered(functools.partial(_fails_on_5, str(calls)), range(40)))
        # A function from a module only this process can import: the workers say so, in one line.
        (tmp_path / "client_only_module.py").write_text("def f(x):\n    return x\n")
        sys.path.insert(0, str(tmp_path))
        try:
            from client_only_module import f
        finally:
            sys.path.remove(str(tmp_path))
        with pytest.raises(
            BackendError, match=r"^a Dask worker cannot import .*'client_only_module'.*on every worker$"
        ):
            list(ex.map_unordered(f, range(3)))
    time.sleep(0.5)  # a retry, had there been one, would have run by now
    ran = [int(v) for v in calls.read_text().split()]
    assert ran.count(5) == 1 and len(ran) == len(set(ran))


def _slow_square(x):
    time.sleep(0.2)
    return x * x


def _sdre_tasks(dask_scheduler):
    return [str(k) for k in dask_scheduler.tasks if str(k).startswith("sdre-")]


@needs_dask
def test_stopping_a_map_cancels_its_tasks(tcp_cluster):
    """A caller that stops early (Ctrl-C in the loop) leaves no task of its map on the cluster; close is idempotent."""
    address, _ = tcp_cluster
    ex = DaskExecutor(1, scheduler=address)
    gen = ex.map_unordered(_slow_square, range(100))
    assert next(gen) in {k * k for k in range(6)}
    assert 0 < len(ex.client.run_on_scheduler(_sdre_tasks)) <= 3 * 2  # the rest in flight, none beyond
    gen.close()  # what a KeyboardInterrupt in the caller's loop does to the generator
    deadline = time.monotonic() + 10
    while ex.client.run_on_scheduler(_sdre_tasks) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert ex.client.run_on_scheduler(_sdre_tasks) == []
    ex.close()
    ex.close()


@needs_dask
def test_tcp_cluster_shuts_down_cleanly(tcp_cluster):
    """Runs last: retire the workers, close the scheduler; every process exits and nothing is left."""
    from distributed import Client

    address, procs = tcp_cluster
    with Client(address, timeout=30, set_as_default=False) as client:
        worker_pids = list(client.run(os.getpid).values())  # the worker processes the nannies started
        assert len(worker_pids) == 2
        client.retire_workers()
        client.shutdown()
    assert [p.wait(timeout=30) for p in procs] == [0, 0, 0]
    deadline = time.monotonic() + 10
    while any(_alive(pid) for pid in worker_pids) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not any(_alive(pid) for pid in worker_pids)
    with pytest.raises(BackendError, match="cannot reach"):
        DaskExecutor(1, scheduler=address, connect_timeout_s=1.0)


def _thread_settings():
    import numba

    return numba.config.NUMBA_NUM_THREADS, os.environ.get("OMP_NUM_THREADS"), os.environ.get("OPENBLAS_NUM_THREADS")


@needs_dask
def test_worker_killed_mid_study_results_unchanged(tmp_path):
    """A LocalCluster of 2 workers (one BLAS and numba thread each); SIGKILL the busier one after 3 tasks."""
    cfg = _config(cases=("case2",), levels=1, runs=23, batch_size=1)  # 24 tasks of one run
    total = 24
    executor = DaskExecutor(jobs=2, warm_up=warm_up)  # the workers load the kernel during the serial run
    run_study(cfg, tmp_path / "serial", jobs=1)
    pids = executor.client.run(os.getpid)  # worker address -> PID
    assert len(pids) == 2
    assert list(executor.client.run(_thread_settings).values()) == [(1, "1", "1")] * 2
    seen = {"runs": 0}
    killed = {}
    finished = threading.Event()

    def progress(n):
        seen["runs"] += n

    def killer():
        # Once 3 runs are in, kill a worker the moment it holds tasks, so that work is lost.
        # (Polled on a thread of its own: the study keeps taking results meanwhile, so there
        # are tasks in flight at almost every instant.)
        while not finished.is_set():
            if seen["runs"] >= 3:
                busy = executor.client.processing()
                address = max(pids, key=lambda w: len(busy.get(w, ())))
                if busy.get(address):
                    killed.update(pid=pids[address], tasks=len(busy[address]), done=seen["runs"])
                    os.kill(pids[address], signal.SIGKILL)
                    return
            time.sleep(0.005)

    thread = threading.Thread(target=killer, daemon=True)
    thread.start()
    try:
        run_study(cfg, tmp_path / "dask", executor=executor, progress=progress)
    finally:
        finished.set()
        thread.join()
    assert killed, "the study ended before the kill"
    assert 0 < killed["done"] < total and killed["tasks"] >= 1  # mid-study, with tasks of its own
    assert seen["runs"] == total  # every run reported once, the lost ones included
    assert not _alive(killed["pid"])
    runs_s, traj_s = _data(tmp_path / "serial")
    runs_d, traj_d = _data(tmp_path / "dask")
    assert np.array_equal(runs_s["run"], np.arange(total))
    _assert_bitwise_equal(runs_s, runs_d)
    _assert_bitwise_equal(traj_s, traj_d)


@needs_dask
def test_unreachable_scheduler_is_one_line_within_the_timeout(tmp_path):
    out = tmp_path / "study"
    t0 = time.monotonic()
    with pytest.raises(BackendError) as err:
        run_study(_config(), out, executor=DaskExecutor(1, scheduler="tcp://127.0.0.1:1", connect_timeout_s=1.5))
    elapsed = time.monotonic() - t0
    assert str(err.value) == "cannot reach the Dask scheduler at tcp://127.0.0.1:1 within 1.5 s"
    assert 1.0 < elapsed < 1.5 + 3.0  # the timeout, plus importing distributed on a loaded machine
    assert not out.exists()
    with pytest.raises(BackendError, match=r"^--scheduler: not a Dask scheduler address, 'http://x:1' \("):
        DaskExecutor(1, scheduler="http://x:1")


def test_unknown_backend_lists_the_choices():
    with pytest.raises(BackendError) as err:
        make_executor(2, backend="spark")
    assert str(err.value) == "--backend: must be one of serial, threads, loky, dask, got 'spark'"
    with pytest.raises(BackendError, match="^--scheduler: needs --backend dask, got --backend loky$"):
        make_executor(2, scheduler="tcp://127.0.0.1:8786")


def test_missing_dask_says_how_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "distributed", None)  # as if not installed: importing it raises ImportError
    with pytest.raises(BackendError) as err:
        make_executor(2, backend="dask")
    msg = str(err.value)
    assert "\n" not in msg and msg.startswith("--backend dask: dask.distributed is not importable")
    assert msg.endswith("pip install 'sdre-cli[dask]'")
