"""The compiled kernel is compiled once per machine, and gives the same bits freshly compiled and
loaded from numba's on-disk cache.

Two subprocesses start at once on one empty cache directory, as two first runs (or two workers
of a study) do: exactly one compiles the kernel, both its variants (and fills the cache), under the compile lock of
:func:`sdre_cli.study.kernel.ensure_kernel`; the other waits and loads it. numba's own cache log
(``NUMBA_DEBUG_CACHE``) tells which saved and which loaded. The compile takes about 80 s of one
core, so conftest starts both (:func:`start_fresh_probe`) as soon as this test is collected, and
they compile beside the other tests; the test waits for them. Each then runs the same short closed
loops and saves every output array; the arrays must match bit for bit (a fastmath or a
CPU-dependent code path would show up here as last-bit differences), and match the same runs in
this process.

The empty cache is this machine's own when it lacks the kernel (a fresh clone's first suite run,
as in CI): the probes' compile is then the one every other test needs, and a whole-suite run
(conftest) makes the first probe its background compile, which goes on with the other variants,
instead of compiling the kernel twice. Otherwise it is an empty directory of the test's own.
"""

import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

SCRIPT = """
import sys

import numpy as np
from sdre_cli.core.controllers import KERNEL_VARIANTS
from sdre_cli.study.kernel import ensure_kernel
from tests_kernel_runs import runs

try:
    print("compiled" if ensure_kernel(KERNEL_VARIANTS) is not None else "loaded", flush=True)
    np.savez(sys.argv[1], **runs())
except BaseException:
    print("failed", flush=True)
    raise
print("probed", flush=True)
for variant in sys.argv[2:]:  # the suite's background compile goes on with the other variants
    ensure_kernel((variant,))
"""

RUNS = '''
from dataclasses import replace
from pathlib import Path

import numpy as np

from sdre_cli.study.config import Level, load_config
from sdre_cli.study.dispersion import sample_inertia
from sdre_cli.study.simulate import Scenario, make_controller
from sdre_cli.study.tables import build_case_table


def runs(root=Path(%r)):
    """Case 2 for 300 s: a table run, an LQR run, a table run with an actuator limit and a hold, and
    an online SDRE run (both kernel variants)."""
    cfg = load_config(root / "configs" / "paper.yaml")
    case = cfg.case("case2")
    table = build_case_table(cfg, case)
    base = Scenario.from_config(cfg)
    base = replace(base, simulation=replace(base.simulation, horizon_s=300.0))
    I_t = sample_inertia(cfg.inertia, Level("t", "principal", 10.0, 5.0), 1, 3)[0]
    out = {}
    for name, ctl, sc in (
        ("table", "sdre-table", base),
        ("lqr", "lqr", base),
        ("held", "sdre-table", replace(base, torque_limit_Nm=np.full(3, 0.002), control_period_s=2.5)),
        ("online", "sdre-online", base),
    ):
        r = make_controller(ctl, table, cfg.inertia, case).simulate(sc, I_t)
        for key in ("sigma", "omega_e", "tau", "tau_command"):
            out[name + "_" + key] = getattr(r, key)
        out[name + "_metrics"] = np.array([r.metrics[k] for k in sorted(r.metrics)])
        out[name + "_steps"] = np.array([r.n_steps, r.n_rejected])
    return out
'''


def _bits(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a).view(np.uint8)


PROBE_ENV = "SDRE_TEST_KERNEL_PROBE"
"""The directory of the probes a whole-suite run's controller started (conftest), for the worker that runs the test."""


def cold_here() -> bool:
    """Whether this machine's own cache lacks the kernel's variants (then the probes compile there)."""
    from sdre_cli.core.controllers import KERNEL_VARIANTS
    from sdre_cli.study.kernel import kernel_is_cached

    return not kernel_is_cached(KERNEL_VARIANTS)


def start_probe(work: Path, k: int, cache: Path, then: tuple[str, ...] = ()) -> subprocess.Popen:
    """Start probe ``k`` on the cache directory ``cache``; it compiles the variants ``then`` after its runs."""
    if not (work / "probe.py").exists():
        (work / "tests_kernel_runs.py").write_text(RUNS % str(ROOT))
        (work / "probe.py").write_text(SCRIPT)
    env = {
        **os.environ,
        "NUMBA_CACHE_DIR": str(cache),
        "PYTHONPATH": os.pathsep.join([str(ROOT), str(work)]),
        "NUMBA_DEBUG_CACHE": "1",
    }
    cmd = [sys.executable, str(work / "probe.py"), str(work / f"run{k}.npz"), *then]
    # The cache log is long: into files, so that a full pipe never stalls a probe nobody reads yet.
    with open(work / f"out{k}.txt", "w") as out, open(work / f"err{k}.txt", "w") as err:
        return subprocess.Popen(cmd, cwd=work, env=env, stdout=out, stderr=err, text=True)


def probe_cache(work: Path) -> Path:
    """The empty cache the probes share: this machine's own when it lacks the kernel, else ``work/numba-cache``."""
    from sdre_cli.core import cache_dir

    if cold_here():
        return cache_dir()
    (work / "numba-cache").mkdir(exist_ok=True)
    return work / "numba-cache"


def start_fresh_probe(work: Path, then: tuple[str, ...] = ()) -> list[subprocess.Popen]:
    """Start both probes at once on an empty cache (:func:`probe_cache`); the first one compiles the
    variants ``then`` after its runs (the suite's background compile, conftest)."""
    cache = probe_cache(work)
    return [start_probe(work, 0, cache, then), start_probe(work, 1, cache)]


def _wait_probed(out: Path, proc: subprocess.Popen | None) -> str:
    """Wait until a probe has saved its runs (or failed, or ended); its output. ``proc`` None: a probe
    started by another process (the suite's controller, under pytest-xdist), known by its files only."""
    deadline = time.monotonic() + 900
    while time.monotonic() < deadline and (proc is None or proc.poll() is None):
        if {"probed", "failed"} & set(out.read_text().splitlines()):
            break
        time.sleep(0.2)
    return out.read_text()


def _saved_kernels(log: str) -> int:
    """How many compiled kernels numba's cache log says this process saved (it compiled them)."""
    return sum("data saved" in line and "simulate_kernel" in line for line in log.splitlines())


def test_fresh_compile_and_cache_give_the_same_bits(request, tmp_path):
    started = getattr(request.config, "sdre_fresh_probe", None)
    if started is None and os.environ.get(PROBE_ENV):  # started by the suite's controller (pytest-xdist)
        started = (Path(os.environ[PROBE_ENV]), [None, None])
    if started is None:  # not started by conftest (run on its own, say): start them now
        started = (tmp_path, start_fresh_probe(tmp_path))
    work, procs = started
    outcome = []
    for k, proc in enumerate(procs):
        out = _wait_probed(work / f"out{k}.txt", proc)
        if proc is not None and len(proc.args) == 3:  # a probe only (not also the background compile): its end
            proc.wait(timeout=120)
            assert proc.returncode == 0, (work / f"err{k}.txt").read_text()
        assert "probed" in out.splitlines(), (work / f"err{k}.txt").read_text()
        said = [line for line in out.splitlines() if line in ("compiled", "loaded")]
        outcome.append((said[0], _saved_kernels(out), dict(np.load(work / f"run{k}.npz"))))
    # Exactly one of the two compiled the kernel and saved it; the other saved none: it loaded.
    assert sorted((said, saved > 0) for said, saved, _ in outcome) == [("compiled", True), ("loaded", False)]
    fresh = next(arrays for said, _, arrays in outcome if said == "compiled")
    cached = next(arrays for said, _, arrays in outcome if said == "loaded")
    assert sorted(fresh) == sorted(cached)
    sys.path.insert(0, str(work))
    try:
        from tests_kernel_runs import runs

        here = runs()
    finally:
        sys.path.remove(str(work))
        sys.modules.pop("tests_kernel_runs", None)
    for key in fresh:
        assert np.array_equal(_bits(fresh[key]), _bits(cached[key])), key
        assert np.array_equal(_bits(fresh[key]), _bits(here[key])), key
    # The runs did run: finite, settled toward the equilibrium, the held run at its limit somewhere.
    assert np.isfinite(fresh["table_tau"]).all() and np.isfinite(fresh["held_tau"]).all()
    assert np.isfinite(fresh["online_tau"]).all()
    assert np.abs(fresh["table_sigma"][-1]).max() < np.abs(fresh["table_sigma"][0]).max()
    assert np.isclose(np.abs(fresh["held_tau"]).max(), 0.002, rtol=0, atol=1e-15)


def test_compile_estimates_are_per_variant_and_written_whole(tmp_path, monkeypatch):
    """The estimate of a cold compile is the sum of each variant's last measured compile (the kernel's and
    the linearisation's differ), else the typical figure; a compile too short to be one (a load of what
    another process had just written) is not kept; each is written whole (renamed over the old)."""
    import sdre_cli.study.kernel as kernel

    cache = tmp_path / "machine" / "cache"
    cache.mkdir(parents=True)
    monkeypatch.setattr(kernel, "cache_dir", lambda: cache)
    assert kernel.compile_estimate_s(("plain",)) == kernel.TYPICAL_COMPILE_S
    kernel._record_compile("plain", 19.04)
    kernel._record_compile("linear-plain", 28.2)
    kernel._record_compile("full", kernel.MIN_MEASURED_COMPILE_S / 2)  # a load, not a compile
    assert kernel.compile_estimate_s(("plain", "linear-plain")) == 19.0 + 28.2
    assert kernel.compile_estimate_s(("full",)) == kernel.TYPICAL_COMPILE_S
    assert kernel.compile_estimate_s(()) == 0.0
    (cache.parent / kernel.LAST_COMPILE.format("plain")).write_text("not a number")
    assert kernel.compile_estimate_s(("plain",)) == kernel.TYPICAL_COMPILE_S
    assert sorted(p.name for p in cache.parent.iterdir()) == [
        ".sdre-compile-seconds-linear-plain",
        ".sdre-compile-seconds-plain",
        "cache",
    ]
