"""Dask that never hangs: non-Dask listeners, a scheduler without workers, a task whose worker dies.

Every address is 127.0.0.1; every listener here is made by the test and closed
with it, and every wait is bounded. As in tests/test_dask.py, the tests that
need ``dask.distributed`` skip without it, except under ``CI=true``.
"""

import contextlib
import http.server
import os
import socket
import struct
import subprocess
import sys
import threading
import time

import pytest
import yaml
from conftest import ROOT
from test_dask import _assert_bitwise_equal, _config, _data, needs_dask

from sdre_cli.pipeline import run_study
from sdre_cli.study.executors import BackendError, DaskExecutor
from sdre_cli.study.montecarlo import warm_up

PROBE_S = 1.5
"""The probe's deadline in the executor-level tests (s)."""

CLI_PROBE_S = 10.0
"""The CLI's probe deadline (s): fixed, as the README says."""

STARTUP_SLACK_S = 30.0
"""What starting ``sdre`` (Python, numpy, pandas, distributed: 2 s of CPU) may add on a loaded machine (s;
19 s were seen at a load of 9 on 2 cores). The executor-level tests check the deadlines to the second."""


@contextlib.contextmanager
def _listener(on_accept):
    """A TCP listener on 127.0.0.1 that runs ``on_accept(conn)`` on a thread per connection; yields its address."""
    server = socket.create_server(("127.0.0.1", 0))
    conns = []
    stop = threading.Event()

    def serve():
        server.settimeout(0.1)
        while not stop.is_set():
            try:
                conn, _ = server.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            conns.append(conn)
            threading.Thread(target=on_accept, args=(conn,), daemon=True).start()

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    try:
        yield f"tcp://127.0.0.1:{server.getsockname()[1]}"
    finally:
        stop.set()
        thread.join(5)
        server.close()
        for conn in conns:
            conn.close()


def _never_writes(conn):
    """Accept and hold the connection, reading and discarding, never writing."""
    with contextlib.suppress(OSError):
        while conn.recv(4096):
            pass


def _answers_400(conn):
    """A proxy's answer to bytes it cannot parse, as soon as any arrive."""
    with contextlib.suppress(OSError):
        if conn.recv(4096):
            conn.sendall(b"HTTP/1.1 400 Bad Request\r\nContent-Length: 0\r\nConnection: close\r\n\r\n")


def _closes(conn):
    conn.close()


def _huge_frame_count(conn):
    """A plausible first length (40 bytes), then a frame count no message could hold."""
    with contextlib.suppress(OSError):
        conn.sendall(struct.pack("<Q", 40) + struct.pack("<Q", 2**60) + b"\0" * 32)
        _never_writes(conn)


@contextlib.contextmanager
def _http_server():
    """``python -m http.server``'s server, on a thread."""
    httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _QuietHandler)
    thread = threading.Thread(target=httpd.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"tcp://127.0.0.1:{httpd.server_address[1]}"
    finally:
        httpd.shutdown()
        httpd.server_close()
        thread.join(5)


class _QuietHandler(http.server.SimpleHTTPRequestHandler):
    def log_message(self, *args):
        pass


@contextlib.contextmanager
def _scheduler(n_workers=0):
    """A Dask scheduler in this process (and ``n_workers`` thread workers), on 127.0.0.1 over TCP."""
    from distributed import LocalCluster

    with LocalCluster(
        n_workers=n_workers,
        threads_per_worker=1,
        processes=False,
        protocol="tcp",
        host="127.0.0.1",
        dashboard_address=None,
    ) as cluster:
        yield cluster


def _raised(limit_s, fn, *args, **kwargs):
    """The exception ``fn(*args, **kwargs)`` raises, run on a thread so that a hang fails the test after
    ``limit_s`` (s) instead of stalling it (the thread, a daemon, is left behind)."""
    box = {}

    def run():
        try:
            box["value"] = fn(*args, **kwargs)
        except BaseException as exc:
            box["error"] = exc

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    thread.join(limit_s)
    assert not thread.is_alive(), f"still running after {limit_s} s"
    assert "error" in box, f"returned {box.get('value')!r}"
    return box["error"]


def _refused(address, timeout_s=PROBE_S):
    """The BackendError message the executor gives for ``address``, and how long it took (s)."""
    import distributed.comm.tcp  # noqa: F401 - imported before the clock starts (1 s on a loaded machine)
    import distributed.comm.ws  # noqa: F401

    t0 = time.monotonic()
    err = _raised(timeout_s + 10, DaskExecutor, 1, scheduler=address, connect_timeout_s=timeout_s, scheduler_wait_s=1.0)
    assert isinstance(err, BackendError), repr(err)
    return str(err), time.monotonic() - t0


@needs_dask
@pytest.mark.parametrize(
    ("serve", "problem", "fast"),
    [
        (_answers_400, "something other than Dask answers there (it sent 'HTTP/1.1 400 Bad Request')", True),
        (_closes, "it closed the connection before sending a complete Dask handshake", True),
        (_huge_frame_count, "something other than Dask answers there (it sent '(\\x00\\x00\\x00", True),
        (_never_writes, f"it accepted the connection but sent no complete Dask handshake within {PROBE_S:g} s", False),
    ],
    ids=["http-400", "closes", "huge-frame-count", "never-writes"],
)
def test_probe_of_a_non_dask_listener_is_one_line_within_the_deadline(serve, problem, fast):
    with _listener(serve) as address:
        msg, elapsed = _refused(address)
    assert msg.startswith(f"cannot reach the Dask scheduler at {address}: {problem}") and "\n" not in msg
    # A peer that answers is judged at once; a silent one at the deadline, never later.
    assert elapsed < 1.0 if fast else PROBE_S - 0.1 < elapsed < PROBE_S + 1.0


@needs_dask
def test_probe_of_an_http_server_and_of_a_dask_worker():
    """``python -m http.server`` answers our line break (HTTP/0.9: a bare HTML page); a worker is not a scheduler."""
    with _http_server() as address:
        msg, elapsed = _refused(address)
    not_dask = "something other than Dask answers there (it sent '<!DOCTYPE HTML>')"
    assert msg == f"cannot reach the Dask scheduler at {address}: {not_dask}"
    assert elapsed < 1.0
    with _scheduler(n_workers=1) as cluster:
        worker = next(iter(cluster.scheduler_info["workers"]))
        msg, elapsed = _refused(worker)
        assert msg == f"cannot reach the Dask scheduler at {worker}: a Dask Worker answers there, not a scheduler"
        assert elapsed < 1.0
        # The probe left the real scheduler as it was: a study's executor connects, and sees the one worker.
        with DaskExecutor(1, scheduler=cluster.scheduler_address, connect_timeout_s=PROBE_S) as ex:
            assert ex.jobs == 1


@needs_dask
def test_probe_through_dasks_own_comm_is_bounded_too():
    """Other schemes than tcp:// go through distributed's comm: without length bounds, but under the same
    deadline, and a failure is still one line naming the address."""
    with _http_server() as address:
        for scheme in ("ws", "tls"):  # tls without a TLS config fails at once, ws on the HTTP answer
            addr = address.replace("tcp://", f"{scheme}://")
            msg, elapsed = _refused(addr)
            assert msg.startswith(f"cannot reach the Dask scheduler at {addr}: the handshake failed (")
            assert "\n" not in msg and elapsed < 1.0
    with _listener(_never_writes) as address:
        addr = address.replace("tcp://", "ws://")
        msg, elapsed = _refused(addr)
        assert msg == f"cannot reach the Dask scheduler at {addr} within {PROBE_S:g} s"
        assert PROBE_S - 0.1 < elapsed < PROBE_S + 1.0


@needs_dask
def test_scheduler_without_workers_is_one_line_after_the_wait(tmp_path):
    with _scheduler() as cluster:
        address = cluster.scheduler_address
        clients = set(cluster.scheduler.clients)
        t0 = time.monotonic()
        err = _raised(30, DaskExecutor, 1, scheduler=address, connect_timeout_s=PROBE_S, scheduler_wait_s=1.0)
        elapsed = time.monotonic() - t0
        assert isinstance(err, BackendError)
        assert str(err) == f"the Dask scheduler at {address} has no workers after 1 s (--scheduler-wait)"
        assert 1.0 <= elapsed < 1.0 + 1.5
        err = _raised(30, DaskExecutor, 1, scheduler=address, connect_timeout_s=PROBE_S, scheduler_wait_s=0.0)
        assert str(err) == f"the Dask scheduler at {address} has no workers after 0 s (--scheduler-wait)"
        deadline = time.monotonic() + 5
        while set(cluster.scheduler.clients) != clients:  # our clients closed: the scheduler forgets them
            assert time.monotonic() < deadline, set(cluster.scheduler.clients) - clients
            time.sleep(0.05)


def test_scheduler_wait_must_be_a_duration():
    from sdre_cli.study.executors import make_executor

    for bad in (-1.0, float("nan"), float("inf")):
        with pytest.raises(BackendError) as err:
            make_executor(1, backend="dask", scheduler="tcp://127.0.0.1:1", scheduler_wait_s=bad)
        assert str(err.value).startswith("--scheduler-wait: must be a number of seconds >= 0, got ")


# --- the real command -------------------------------------------------------------------------


def _kernel_cached():
    """The kernel in the cache, so that no 'compiling' line precedes the refusal (compiles it once if not)."""
    from sdre_cli.core import kernel_is_cached

    if not kernel_is_cached():
        warm_up()


@needs_dask
def test_cli_refuses_non_dask_and_workerless_schedulers_in_one_line(tmp_path):
    """``sdre montecarlo --backend dask --scheduler ADDR`` against an HTTP server, a listener that never
    writes, a closed port and a scheduler without workers: exit 2, one ``error:`` line, within the limit,
    nothing written. The four commands run side by side, so the test takes about the longest of them."""
    _kernel_cached()
    cfg_path = tmp_path / "small.yaml"
    cfg_path.write_text(yaml.safe_dump(_config(cases=("case1",), levels=1, runs=1).document))
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    with (
        _http_server() as http_addr,
        _listener(_never_writes) as silent_addr,
        _scheduler() as cluster,
    ):
        idle_addr = cluster.scheduler_address
        with socket.create_server(("127.0.0.1", 0)) as free:  # a port nothing listens on once closed
            closed_addr = f"tcp://127.0.0.1:{free.getsockname()[1]}"
        cases = {
            # name: (address, extra options, what the line says, (least, most) seconds)
            "http": (
                http_addr,
                [],
                f"cannot reach the Dask scheduler at {http_addr}: something other than Dask answers there (it sent "
                "'<!DOCTYPE HTML>')",
                (0, CLI_PROBE_S + STARTUP_SLACK_S),
            ),
            "closed": (
                closed_addr,
                [],
                f"cannot reach the Dask scheduler at {closed_addr} within 10 s",
                (CLI_PROBE_S, CLI_PROBE_S + STARTUP_SLACK_S),
            ),
            "silent": (
                silent_addr,
                [],
                f"cannot reach the Dask scheduler at {silent_addr}: it accepted the connection but sent no complete "
                "Dask handshake within 10 s",
                (CLI_PROBE_S, CLI_PROBE_S + STARTUP_SLACK_S),
            ),
            "idle": (
                idle_addr,
                ["--scheduler-wait", "3"],
                f"the Dask scheduler at {idle_addr} has no workers after 3 s (--scheduler-wait)",
                (3.0, 3.0 + STARTUP_SLACK_S),
            ),
        }
        results = {}

        def run(name, address, extra):
            cmd = [sys.executable, "-m", "sdre_cli.cli", "montecarlo", str(cfg_path), "--out", str(tmp_path / name)]
            cmd += ["--backend", "dask", "--scheduler", address, *extra]
            t0 = time.monotonic()
            try:
                r = subprocess.run(cmd, env=env, cwd=tmp_path, capture_output=True, text=True, timeout=120)
            except subprocess.TimeoutExpired:  # killed by subprocess.run: a hang, reported below
                results[name] = (None, "", "hung", time.monotonic() - t0)
                return
            results[name] = (r.returncode, r.stdout, r.stderr, time.monotonic() - t0)

        threads = [threading.Thread(target=run, args=(n, a, x)) for n, (a, x, _, _) in cases.items()]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    for name, (_, _, line, (least, most)) in cases.items():
        code, out, err, elapsed = results[name]
        assert (code, out) == (2, ""), (name, err)
        assert err == f"error: {line}\n", name  # one line, and only it
        assert least <= elapsed < most, (name, elapsed)
        assert not (tmp_path / name).exists(), name


# --- a task whose workers die -------------------------------------------------------------------


async def _lose_worker(address, expected, dask_scheduler=None):
    """On the scheduler: drop ``address``, as when its process dies (``expected`` false: its tasks count a
    death) or when it leaves (``expected`` true: its tasks go back to wait for another worker)."""
    await dask_scheduler.remove_worker(address, stimulus_id="sdre-test-worker-lost", expected=expected, close=True)


@needs_dask
@pytest.mark.parametrize("how", ["dies", "leaves"])
def test_lost_worker_is_a_failed_batch_that_resume_recomputes(tmp_path, monkeypatch, how):
    """The only worker is lost after 2 of 12 batches, while it runs the 3rd:

    - ``dies`` (``allowed-failures: 0``): its tasks fail with KilledWorker at once;
    - ``leaves``: its tasks wait for a worker, and none comes within ``--scheduler-wait`` (1 s).

    Either way the study stops with one line, keeps its 2 finished batches, and ``--resume`` (here on the
    serial backend) computes only the rest, equal to an uninterrupted run on every data column.

    The loss is the scheduler's own handling of one (what it does when a worker's process vanishes), on
    a thread worker in this process: a SIGKILLed worker process would cost a nanny restart that closing
    waits for. Being in this process, the worker's runs from run 2 on wait for the test, so the loss finds
    it busy.
    """
    import dask
    import distributed  # noqa: F401 - its config defaults first: leaving dask.config.set restores, not deletes, them

    from sdre_cli.study import montecarlo

    cfg = _config(cases=("case2",), levels=1, runs=11, batch_size=1)  # 12 tasks of one run
    run_study(cfg, tmp_path / "whole", jobs=1)
    release = threading.Event()
    run_one = montecarlo.run_one

    def gated(context, case, controller, level, run):
        if run >= 2 and threading.current_thread() is not threading.main_thread():
            release.wait(30)
        return run_one(context, case, controller, level, run)

    monkeypatch.setattr(montecarlo, "run_one", gated)
    out = tmp_path / "study"
    seen = {"runs": 0}
    said = []
    with dask.config.set({"distributed.scheduler.allowed-failures": 0}), _scheduler(n_workers=1) as cluster:
        address = cluster.scheduler_address
        (worker,) = cluster.scheduler_info["workers"]
        executor = DaskExecutor(1, scheduler=address, connect_timeout_s=PROBE_S, scheduler_wait_s=1.0)

        def progress(n):
            # On the study's thread, after the 2nd batch is stored: the worker holds the next tasks.
            seen["runs"] += n
            if seen["runs"] == 2:
                assert executor.client.processing()[worker]  # run 2, waiting
                executor.client.run_on_scheduler(_lose_worker, worker, how == "leaves")
                release.set()

        t0 = time.monotonic()
        try:
            err = _raised(30, run_study, cfg, out, executor=executor, progress=progress, say=said.append)
        finally:
            release.set()
        elapsed = time.monotonic() - t0
    msg = str(err)
    assert isinstance(err, BackendError) and "\n" not in msg  # a domain error: the CLI prints it as one line
    if how == "dies":
        assert msg == (
            "a Dask task failed: 1 worker died while running it (more than distributed.scheduler.allowed-failures"
            f" = 0), the last at {worker}; see the worker logs"
        )
    else:
        assert msg == f"the Dask scheduler at {address} has had no workers for 1 s (--scheduler-wait)"
        assert elapsed < 1.0 + 5.0  # the wait, the watch's period, loading the tables
    assert executor._closed and seen["runs"] == 2
    assert any("--resume continues the study" in s for s in said)
    assert not (out / "runs.parquet").exists()

    said = []
    run_study(cfg, out, jobs=1, resume=True, say=said.append)
    assert "resuming: 2 finished batches kept" in said  # not recomputed
    runs_w, traj_w = _data(tmp_path / "whole")
    runs_r, traj_r = _data(out)
    assert list(runs_r["run"]) == list(range(12))
    _assert_bitwise_equal(runs_w, runs_r)
    _assert_bitwise_equal(traj_w, traj_r)


_WARM_UP_GATE = threading.Event()


def _gated_warm_up():
    """A warm-up that lasts until the test opens the gate (the worker runs in this process)."""
    _WARM_UP_GATE.wait(30)


def _square(x):
    return x * x


@needs_dask
def test_worker_gone_during_the_warm_up_is_one_line():
    """The only worker leaves while it runs its warm-up: the warm-up waits for a worker, and after
    ``--scheduler-wait`` (1 s) the map says so in one line instead of waiting for ever."""
    _WARM_UP_GATE.clear()
    with _scheduler(n_workers=1) as cluster:
        address = cluster.scheduler_address
        (worker,) = cluster.scheduler_info["workers"]
        ex = DaskExecutor(1, scheduler=address, warm_up=_gated_warm_up, scheduler_wait_s=1.0)
        try:
            deadline = time.monotonic() + 10
            while not ex.client.processing()[worker]:  # the warm-up has reached the worker
                assert time.monotonic() < deadline
                time.sleep(0.01)
            ex.client.run_on_scheduler(_lose_worker, worker, True)
            _WARM_UP_GATE.set()
            t0 = time.monotonic()
            err = _raised(30, lambda: list(ex.map_unordered(_square, range(3))))
            assert (
                isinstance(err, BackendError)
                and str(err) == f"the Dask scheduler at {address} has had no workers for 1 s (--scheduler-wait)"
            )
            assert 1.0 <= time.monotonic() - t0 < 1.0 + 2.0
        finally:
            _WARM_UP_GATE.set()
            ex.close()


@needs_dask
def test_a_worker_that_joins_late_loads_the_kernel_before_its_first_task(tmp_path):
    """The warm-up reaches a worker that joins mid-study through the map's worker plugin, before the
    worker runs any task (each process records when its warm-up and its tasks ran)."""
    from distributed import LocalCluster

    marks = tmp_path / "marks"
    marks.mkdir()

    def warm():
        (marks / f"warm-{os.getpid()}").write_text(repr(time.time()))

    def task(item):
        (marks / f"task-{os.getpid()}-{item}").write_text(repr(time.time()))
        time.sleep(0.25)
        return os.getpid()

    with LocalCluster(
        n_workers=1, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=None
    ) as cluster:
        with DaskExecutor(1, scheduler=cluster.scheduler_address, warm_up=warm) as executor:
            results = executor.map_unordered(task, range(40))
            pids = {next(results)}
            cluster.scale(2)  # a worker joins while the map runs
            pids |= set(results)
    assert len(pids) == 2, "the late worker took no task"
    for pid in pids:
        warmed = float((marks / f"warm-{pid}").read_text())
        first_task = min(float(p.read_text()) for p in marks.glob(f"task-{pid}-*"))
        assert warmed <= first_task, pid
