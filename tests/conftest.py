import os
import signal
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "configs" / "paper.yaml"


@pytest.fixture(scope="session")
def paper_cfg():
    from sdre_cli.study.config import load_config

    return load_config(PAPER)


@pytest.fixture(scope="session")
def paper_tables(paper_cfg):
    from sdre_cli.study.tables import build_case_table

    return {c.name: build_case_table(paper_cfg, c) for c in paper_cfg.cases}


@pytest.fixture
def sigint_delivered():
    """A Ctrl-C raises KeyboardInterrupt in this process, and a process it starts gets Python's own
    handler (a caught signal is reset to its default at exec; an ignored one stays ignored): what a
    test of sdre's Ctrl-C needs, also when the suite runs in a background job of a shell without
    job control, where SIGINT is ignored in every process (POSIX), so that sdre, rightly, ignores it."""
    old = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, old)


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


def interrupt_on_write(monkeypatch, nth: int) -> dict:
    """Make the ``nth`` batch write raise KeyboardInterrupt (as a Ctrl-C mid-study): the write of its
    rows, which every batch makes (on the study's thread, or on the batch writer's when a worker wrote
    the batch's trajectories) and which marks it done; returns the call counter."""
    from sdre_cli.storage.staging import StudyStaging

    calls = {"n": 0}
    original = StudyStaging.stage_rows

    def flaky(self, *a, **k):
        calls["n"] += 1
        if calls["n"] == nth:
            raise KeyboardInterrupt
        return original(self, *a, **k)

    monkeypatch.setattr(StudyStaging, "stage_rows", flaky)
    return calls


def pytest_report_header(config):
    """The resolved versions of every installed distribution (``pip freeze`` without pip), at the top
    of the log: a break can be traced to a release."""
    from importlib.metadata import distributions

    names = sorted({f"{d.metadata['Name']}=={d.version}" for d in distributions() if d.metadata["Name"]}, key=str.lower)
    return ["installed: " + " ".join(names)]


def pytest_configure(config):
    """On a whole-suite run (no paths given), compile every kernel variant the tests use in one
    background process as the run starts, one variant after another, each under the compile lock of
    :func:`sdre_cli.study.kernel.ensure_kernel`.

    The tests would compile them anyway, each variant in the first process that needs it. Started
    first, the compile runs beside the tests that need no kernel, and a test that needs a variant
    still being compiled waits for that one on the lock (the behaviour tests/test_kernel_cache.py
    checks) instead of compiling it while the other core idles on the same lock: a fresh clone's
    `pytest` took 586 s with it and 749 s without. In one process a later variant also reuses what
    an earlier one compiled (153 s of CPU for the four, against about 166 s in four processes). On a
    warm cache the process only loads them.
    """
    import subprocess
    import tempfile

    if hasattr(config, "workerinput") or config.args_source != pytest.Config.ArgsSource.TESTPATHS:
        return
    from test_kernel_cache import PROBE_ENV, cold_here, start_fresh_probe

    from sdre_cli.core.controllers import KERNEL_VARIANTS
    from sdre_cli.study.kernel import known_variants

    if cold_here():
        # Both probes of tests/test_kernel_cache.py start now on this machine's empty cache; the one
        # that compiles the kernel is the one every test needs, and the first goes on with the other
        # variants: it is the background compile, and the kernel is not compiled twice.
        work = Path(tempfile.mkdtemp(prefix="sdre-kernel-probe-"))
        procs = start_fresh_probe(work, tuple(v for v in known_variants() if v not in KERNEL_VARIANTS))
        config.sdre_kernel_compile, config.sdre_fresh_probe = procs[0], (work, procs)
        os.environ[PROBE_ENV] = str(work)  # for the pytest-xdist worker that runs the test
        return
    code = "from sdre_cli.study.kernel import ensure_kernel as e, known_variants as k\nfor v in k(): e((v,))"
    config.sdre_kernel_compile = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.DEVNULL)


def pytest_collection_modifyitems(session, config, items):
    """Start the fresh-compile probe of tests/test_kernel_cache.py now, when that test is to run: it
    compiles the kernel for about 70 s on one core, beside the other tests, instead of after them
    (on a cold cache pytest_configure has started it already).

    Not in a pytest-xdist worker: every worker collects every test, and only one of them runs this
    one, so there the test starts the probe itself (while the other worker goes on), unless the
    controller started it on a cold cache."""
    import tempfile

    if hasattr(config, "workerinput") or hasattr(config, "sdre_fresh_probe"):
        return
    if any(item.nodeid.startswith("tests/test_kernel_cache.py") for item in items):
        from test_kernel_cache import start_fresh_probe

        work = Path(tempfile.mkdtemp(prefix="sdre-kernel-probe-"))
        config.sdre_fresh_probe = (work, start_fresh_probe(work))


def pytest_unconfigure(config):
    compiling = getattr(config, "sdre_kernel_compile", None)
    if compiling is not None and compiling.poll() is None:
        compiling.kill()
        compiling.wait()
    started = getattr(config, "sdre_fresh_probe", None)
    if started is not None:
        work, procs = started
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        import shutil

        shutil.rmtree(work, ignore_errors=True)
