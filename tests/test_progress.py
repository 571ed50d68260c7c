"""Progress and quiet: the report's stage lines and figure count, the plain-line ETA, the pre-flight
line and ``--dry-run``, and no loky or multiprocessing warning in a report, a study, or after a kill."""

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from test_montecarlo import small_config

from sdre_cli.console import ETA_MIN_S, ETA_MIN_UPDATES, Rate
from sdre_cli.pipeline import run_study
from sdre_cli.study.config import parse_config

NOISE = re.compile(r"warning|leaked", re.IGNORECASE)


def _sdre(*args, cwd=None, **kw):
    return subprocess.run(
        [sys.executable, "-m", "sdre_cli.cli", *map(str, args)], capture_output=True, text=True, cwd=cwd, **kw
    )


def _noise(stderr: str) -> list[str]:
    return [line for line in stderr.splitlines() if NOISE.search(line)]


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    d = small_config(runs=3, step=10.0, horizon=2000.0)
    d["montecarlo"]["levels"] = d["montecarlo"]["levels"][:1]
    d["cases"] = d["cases"][:1]
    out = tmp_path_factory.mktemp("study") / "small"
    run_study(parse_config(d, "small.yaml"), out, jobs=1, say=lambda m: None)
    return out


def test_report_prints_its_stages_and_a_figure_count_equal_to_the_pngs_written(study, tmp_path):
    out = tmp_path / "report"
    r = _sdre("report", study, "--out", out)
    assert r.returncode == 0, r.stderr
    lines = [line for line in r.stderr.splitlines() if line.startswith("report:")]
    stages = [line.split(":")[1].strip().split(",")[0] for line in lines[:-1]]
    # Every stage, in order (the figure groups of a one-controller study: nominal runs, then Monte Carlo).
    expected = [
        "read and checked the study",
        "nominal-run figures",
        "Monte Carlo figures",
        "tables and pages",
        "commit",
    ]
    seen = [s for s in dict.fromkeys(stages) if s in expected]
    assert seen == expected, lines
    pngs = sorted(p.name for p in out.glob("*.png"))
    # One case: 2 nominal-run figures, 2 Monte Carlo figures for the one level, the distributions, and
    # the sensitivity figure (one per case).
    assert len(pngs) == 2 + 2 + 1 + 1 and "fig_sensitivity_case1.png" in pngs
    final = re.fullmatch(r"report: (\d+)/(\d+) figures, (\d+\.\d) s", lines[-1])
    assert final, lines[-1]
    assert int(final[1]) == int(final[2]) == len(pngs)
    assert _noise(r.stderr) == []
    # A refusal is the one line printed, also one that comes after the study was read (a foreign --out):
    # no progress line before the checks are done.
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "mine.txt").write_text("not sdre's")
    r = _sdre("report", study, "--out", foreign)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and r.stderr.startswith(f"error: {foreign}: ")


def test_a_loky_worker_holding_memory_is_neither_restarted_nor_warned_about(tmp_path):
    """A worker's memory after a large read (a report job's) is not a leak: loky must not restart it and warn."""
    code = (
        "from sdre_cli.study.executors import LokyExecutor, map_ordered\n"
        "from tests_helper import hold\n"
        "with LokyExecutor(2) as ex:\n"
        "    pids = map_ordered(ex, hold, range(8))\n"
        "print(len(set(pids)))\n"
    )
    # Each task keeps 350 MB more resident than the worker had after its first task, as the
    # allocators keep what a report job drew: past loky's 300 MB leak threshold.
    (tmp_path / "tests_helper.py").write_text(
        "import os, time\n"
        "_held = []\n"
        "def hold(i):\n"
        "    if i >= 2 and not _held:\n"
        "        _held.append(bytearray(350 * 2**20))\n"
        "        _held[0][:: 4096] = b'x' * len(range(0, len(_held[0]), 4096))\n"
        "    time.sleep(0.6)\n"
        "    return os.getpid()\n"
    )
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), *sys.path])}
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "2"  # the two workers ran every task: none was restarted
    assert _noise(r.stderr) == []


def test_sigkill_of_a_study_leaves_no_leaked_semlock_line_and_its_semaphores_cleaned(tmp_path):
    d = small_config(runs=400, step=1.0, horizon=3000.0)
    cfg = tmp_path / "k.yaml"
    cfg.write_text(yaml.safe_dump(d))
    err = tmp_path / "killed.err"
    with open(err, "w") as f:
        p = subprocess.Popen(
            [sys.executable, "-m", "sdre_cli.cli", "montecarlo", cfg, "--out", tmp_path / "out", "--jobs", "2"],
            stdout=subprocess.DEVNULL,
            stderr=f,
        )
    try:
        deadline = time.monotonic() + 120
        while "runs (" not in err.read_text() and time.monotonic() < deadline and p.poll() is None:
            time.sleep(0.2)
        assert p.poll() is None, err.read_text()  # running its batches, on two workers
        assert [n for n in os.listdir("/dev/shm") if n.startswith(f"sem.loky-{p.pid}-")]
    finally:
        os.kill(p.pid, signal.SIGKILL)
        p.wait()
    # Its workers exit within PARENT_POLL_S, then its resource tracker unlinks the semaphores
    # (and used to warn about them on the dead study's stderr).
    deadline = time.monotonic() + 15
    while [n for n in os.listdir("/dev/shm") if n.startswith(f"sem.loky-{p.pid}-")] and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not [n for n in os.listdir("/dev/shm") if n.startswith(f"sem.loky-{p.pid}-")]
    time.sleep(0.5)  # anything the tracker writes, it writes before it exits
    nxt = _sdre("report", tmp_path / "nothing")
    assert nxt.returncode == 2
    assert _noise(err.read_text()) == [] and _noise(nxt.stderr) == []


def _write(tmp_path, d, name="s.yaml") -> Path:
    path = tmp_path / name
    path.write_text(yaml.safe_dump(d))
    return path


def test_dry_run_prints_the_plan_writes_nothing_and_starts_no_worker(tmp_path):
    d = small_config(runs=6, step=20.0, horizon=600.0)
    cfg = _write(tmp_path, d)
    before = sorted(p.name for p in tmp_path.iterdir())
    t0 = time.perf_counter()
    r = _sdre("montecarlo", cfg, "--out", tmp_path / "out", "--jobs", "2", "--dry-run", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # no out dir, no results/, no lock
    assert r.stdout == ""
    plan = [line for line in r.stderr.splitlines() if line.startswith("plan:")]
    assert len(plan) == 1, r.stderr
    n_runs = len(d["cases"]) * len(d["montecarlo"]["levels"]) * (6 + 1)
    m = re.match(
        r"plan: ([\d,]+) runs, about ([\d.]+) (B|KiB|MiB|GiB) of disk and ([\d.]+) (KiB|MiB|GiB) of memory, "
        r"about ([\d.]+) (s|min|h) of runs with 2 job\(s\) \((basis: .+)\)$",
        plan[0],
    )
    assert m, plan[0]
    assert int(m[1].replace(",", "")) == n_runs
    # Disk: every run's 31 samples x 11 float64 columns kept, plus a 256-byte row each, plus the tables.
    disk = float(m[2]) * {"B": 1, "KiB": 2**10, "MiB": 2**20, "GiB": 2**30}[m[3]]
    assert n_runs * (31 * 11 * 8 + 256) <= disk <= 1.2 * n_runs * (31 * 11 * 8 + 256) + 4 * 729 * 27 * 8
    assert "measured" in m[8]
    assert "error" not in r.stderr and _noise(r.stderr) == []
    assert "compiling" not in r.stderr and "running" not in r.stderr  # no kernel, no worker, no run
    assert time.perf_counter() - t0 < 60


def test_a_small_study_runs_on_threads_unless_a_backend_is_named(tmp_path):
    d = small_config(runs=6, step=20.0, horizon=600.0)
    cfg = _write(tmp_path, d)
    r = _sdre("montecarlo", cfg, "--out", tmp_path / "out", "--jobs", "2", "--dry-run", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    note = [line for line in r.stderr.splitlines() if line.startswith("note:")]
    assert len(note) == 1 and note[0].endswith("they run on 2 threads of this process (--backend threads)"), r.stderr
    for named in ("loky", "threads"):
        r = _sdre("montecarlo", cfg, "--out", tmp_path / "out", "--jobs", "2", "--backend", named, "--dry-run")
        assert r.returncode == 0 and "note:" not in r.stderr, r.stderr
    # The study itself: no worker process, and the line at the end says threads.
    r = _sdre("montecarlo", cfg, "--out", tmp_path / "out", "--jobs", "2", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert re.search(r"wrote 56 runs to .* with 2 job\(s\) \(threads\)$", r.stderr.strip()), r.stderr
    assert _noise(r.stderr) == []


def test_dry_run_refusal_is_one_line_and_exit_2(tmp_path):
    d = small_config(runs=6, step=20.0, horizon=600.0)
    r = _sdre("montecarlo", _write(tmp_path, d), "--out", tmp_path / "out", "--runs", 10**9, "--dry-run")
    assert r.returncode == 2
    assert len(r.stderr.splitlines()) == 1 and r.stderr.startswith("error: ") and "of disk" in r.stderr
    assert not (tmp_path / "out").exists()


def test_plain_eta_waits_for_enough_work_and_counts_from_the_first_batch():
    # The first batch finished after a 300 s compile; then 21 runs every 0.5 s.
    rate, total, done, now = Rate(), 924, 21, 300.0
    rate.update(done, now)
    assert rate.eta_s(done, total, now) is None
    etas = []
    while done < total:
        done, now = min(done + 21, total), now + 0.5
        rate.update(done, now)
        etas.append((rate.updates, now - 300.0, rate.eta_s(done, total, now), (total - done) / 21 * 0.5))
    for updates, since, eta, truth in etas:
        if updates < ETA_MIN_UPDATES or since < ETA_MIN_S:
            assert eta is None
        else:
            assert eta == pytest.approx(truth)  # the rate since the first batch: exact for a steady one
    assert any(e is not None for _, _, e, _ in etas)
    assert rate.eta_s(total, total, now) == 0.0


def test_report_figure_count_covers_overlays_and_refinement_figures(tmp_path):
    """Several controllers: the overlay and refinement figures are counted as well, against the whole plan."""
    from test_report_controllers import TABLE4

    from sdre_cli.report.build import build_report

    d = small_config(runs=1, step=20.0, horizon=1000.0)
    d["montecarlo"]["levels"] = d["montecarlo"]["levels"][:1]
    d["cases"] = d["cases"][:1]
    d["controllers"] = ["sdre-table", {"name": "table4", "kind": "sdre-table", "breakpoints": TABLE4}]
    out = tmp_path / "multi"
    run_study(parse_config(d, "multi.yaml"), out, jobs=1, say=lambda m: None)
    calls = []
    rep = build_report(out, tmp_path / "rep", say=lambda m: None, progress=lambda *c: calls.append(c))
    pngs = sorted(p.name for p in rep.glob("*.png"))
    # 2 controllers: 2 nominal-run and 2 Monte Carlo figures each, 1 overlay, the distributions,
    # the refinement figure (two table sizes of the one case) and the sensitivity figure of the case.
    assert "fig_refinement_case1.png" in pngs and "fig_sensitivity_case1.png" in pngs
    assert len(pngs) == 2 * 2 + 2 * 2 + 1 + 1 + 1 + 1
    stage, done, total = calls[-1]
    assert (stage, done, total) == ("commit", len(pngs), len(pngs))
    assert all(t == total for _, _, t in calls[1:])  # planned whole before the first figure
    assert [d for _, d, _ in calls] == sorted(d for _, d, _ in calls)
    assert "controller overlays" in {s for s, _, _ in calls}


def test_first_report_compiles_the_margins_linearisation_first_with_a_status(study, tmp_path, monkeypatch):
    """On a cache without the linearisation that the report's margins need, ``sdre report`` compiles it
    (one process, under the compile lock) before the figures start, with a status line and an estimate,
    instead of a worker compiling it silently after the figures' progress said they were done."""
    from typer.testing import CliRunner

    import sdre_cli.study.kernel as kernel
    from sdre_cli.cli import app
    from sdre_cli.pipeline import margin_variants

    assert margin_variants(study) == ("linear-plain",)
    cached = kernel.kernel_is_cached
    asked = []
    monkeypatch.setattr(
        kernel, "kernel_is_cached", lambda v=kernel.DEFAULT_VARIANTS: cached(v) and "linear-plain" not in v
    )
    monkeypatch.setattr(kernel, "ensure_kernel", lambda variants=None: asked.append(tuple(variants)))
    r = CliRunner().invoke(app, ["report", str(study), "--out", str(tmp_path / "rep")])
    assert r.exit_code == 0, r.output
    assert asked == [("linear-plain",)]
    lines = r.output.splitlines()
    start = next(i for i, x in enumerate(lines) if x.startswith("compiling the loop's linearisation for the margins"))
    done = next(i for i, x in enumerate(lines) if x.startswith("compiled the loop's linearisation for the margins"))
    first_figure = next(i for i, x in enumerate(lines) if x.startswith("report:"))
    assert start < done < first_figure
    assert re.search(r"once per machine; about \d+ s", lines[start])


def test_margin_variants_of_an_unreadable_study_are_none(study, tmp_path):
    """A study whose runs table cannot be read asks for no compile: the report then says what is wrong."""
    from sdre_cli.pipeline import margin_variants

    assert margin_variants(tmp_path / "nowhere") == ()
    damaged = tmp_path / "damaged"
    damaged.mkdir()
    (damaged / "runs.parquet").write_bytes((study / "runs.parquet").read_bytes()[:200])
    assert margin_variants(damaged) == ()
