"""Campaign scale: the whole command against the engine and plain scipy, and 10^4-run studies.

Everything is measured side by side in one run (these machines are noisy) and
reported as medians and ratios. Scenario: the paper's case 2, 3000 s, 1 s output,
10 % level.

1. **Whole command vs engine** (``--jobs 1``, ``--trajectories none``): the whole
   command's per-run time is ``(wall(--runs N) - wall(--runs 0)) / N``; the
   engine's is the CPU time per run of ``controller.simulate`` (as
   ``benchmarks/bench_engine.py`` measures it, trajectory kept). Goal: at most 1.3x.
   Also printed: the engine's metrics-only run (``keep_trajectory=False``, what the
   study runs for a run it keeps no trajectory of), the like-for-like ratio.
2. **Whole command vs plain scipy**: ``solve_ivp`` RK45, rtol 1e-6, ``t_eval`` at
   the output step, ``RegularGridInterpolator`` gains in a Python right-hand side,
   no torque evaluated at the samples. Goal: at least 400x.
3. **Scale**: one case, one level, metrics for every run, trajectories of runs
   0-99: wall time and peak RSS of the ``sdre`` process with ``--backend loky
   --jobs 2`` and ``--backend dask --scheduler`` on an already running 2-worker
   cluster on loopback; wall time against N (1,000 to 10,000 runs) fitted as
   ``t = a + b N``.

Run: ``python benchmarks/bench_campaign.py [--runs 10000] [--repeats 3] [--no-dask] [--no-scale]``.
"""

from __future__ import annotations

import argparse
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

sys.path.insert(0, str(Path(__file__).parent))
from bench_engine import baseline_run  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def study_config(tmp: Path, batch_size: int) -> Path:
    d = yaml.safe_load((ROOT / "configs" / "paper.yaml").read_text())
    d["name"] = "campaign"
    d["cases"] = [c for c in d["cases"] if c["name"] == "case2"]
    d["montecarlo"]["levels"] = d["montecarlo"]["levels"][:1]
    d["montecarlo"]["batch_size"] = batch_size
    path = tmp / "campaign.yaml"
    path.write_text(yaml.safe_dump(d))
    return path


def sdre(*args: str) -> list[str]:
    return [sys.executable, "-c", "from sdre_cli.cli import main; main()", *args]


def run_measured(cmd: list[str], env: dict | None = None) -> tuple[float, int]:
    """Wall time (s) and peak RSS (bytes, VmHWM) of the command's own process."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env, cwd=ROOT)
    peak = 0
    while proc.poll() is None:
        try:
            for line in Path(f"/proc/{proc.pid}/status").read_text().splitlines():
                if line.startswith("VmHWM:"):
                    peak = max(peak, int(line.split()[1]) * 1024)
        except (OSError, ValueError):
            pass
        time.sleep(0.02)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed: {proc.stderr.read().decode()[-2000:]}")
    return wall, peak


def engine_per_run(runs: int, repeats: int) -> tuple:
    """CPU time per run of the engine (s): ``controller.simulate`` over perturbed inertias, keeping
    the trajectory (as ``bench_engine.py`` measures it) and metrics-only (as the study runs it)."""
    from sdre_cli.study.config import Level, load_config
    from sdre_cli.study.dispersion import sample_inertia
    from sdre_cli.study.simulate import Scenario, make_controller
    from sdre_cli.study.tables import build_case_table

    cfg = load_config(ROOT / "configs" / "paper.yaml")
    case = cfg.case("case2")
    ctl = make_controller("sdre-table", build_case_table(cfg, case), cfg.inertia, case)
    scenario = Scenario.from_config(cfg)
    level = Level("bench", "principal", 10.0, 5.0)
    inertias = [sample_inertia(cfg.inertia, level, 1, k)[0] for k in range(1, runs + 1)]
    ctl.simulate(scenario, inertias[0])
    ctl.simulate(scenario, inertias[0], keep_trajectory=False)
    passes = {True: [], False: []}
    for _ in range(repeats):
        for keep in (True, False):
            c0 = time.process_time()
            for I_t in inertias:
                ctl.simulate(scenario, I_t, keep_trajectory=keep)
            passes[keep].append((time.process_time() - c0) / runs)
    return statistics.median(passes[True]), statistics.median(passes[False]), cfg, case, scenario, inertias


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_cluster(tmp: Path) -> tuple[str, list[subprocess.Popen]]:
    port = free_port()
    env = {**os.environ, "OMP_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "1"}
    procs = [
        subprocess.Popen(
            [sys.executable, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1", "--port", str(port),
             "--no-dashboard"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env, cwd=tmp,
        )
    ]  # fmt: skip
    address = f"tcp://127.0.0.1:{port}"
    time.sleep(2.0)
    for _ in range(2):
        procs.append(
            subprocess.Popen(
                [sys.executable, "-m", "distributed.cli.dask_worker", address, "--nthreads", "1", "--nworkers", "1",
                 "--no-dashboard", "--host", "127.0.0.1"],
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env, cwd=tmp,
            )
        )  # fmt: skip
    from distributed import Client

    with Client(address, timeout=30) as client:
        client.wait_for_workers(2, timeout=60)
    return address, procs


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=10_000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--batch-size", type=int, default=100)
    ap.add_argument("--baseline-runs", type=int, default=3)
    ap.add_argument("--no-dask", action="store_true")
    ap.add_argument("--no-scale", action="store_true")
    args = ap.parse_args()
    n = args.runs

    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        cfg_path = study_config(tmp, args.batch_size)
        out = tmp / "study"
        common = ["--out", str(out), "--overwrite", "--jobs", "1", "--trajectories", "none"]
        run_measured(sdre("montecarlo", str(cfg_path), *common, "--runs", "0"))  # warm caches and tables
        e_s, lean_s, cfg, case, scenario, inertias = engine_per_run(200, args.repeats)
        w0, wn = [], []
        for _ in range(args.repeats):
            w0.append(run_measured(sdre("montecarlo", str(cfg_path), *common, "--runs", "0"))[0])
            wn.append(run_measured(sdre("montecarlo", str(cfg_path), *common, "--runs", str(n)))[0])
        whole_s = (statistics.median(wn) - statistics.median(w0)) / n
        print(f"case2, 3000 s, 1 s output, --jobs 1, --trajectories none, batch_size {args.batch_size}, N = {n:,}")
        print(f"  engine (controller.simulate, CPU)   {1e3 * e_s:7.3f} ms/run (median of {args.repeats} passes)")
        print(f"  engine, metrics-only (CPU)          {1e3 * lean_s:7.3f} ms/run (keep_trajectory=False)")
        print(
            f"  whole command                        {1e3 * whole_s:7.3f} ms/run  (walls --runs {n}: "
            f"{', '.join(f'{w:.2f}' for w in wn)} s; --runs 0: {', '.join(f'{w:.2f}' for w in w0)} s)"
        )
        print(f"  whole / engine                       {whole_s / e_s:7.2f} x   (goal <= 1.3)")
        print(f"  whole / engine metrics-only          {whole_s / lean_s:7.2f} x   (like for like)")
        if args.baseline_runs:
            from sdre_cli.study.tables import build_case_table

            table = build_case_table(cfg, case)
            base = []
            for I_t in inertias[: args.baseline_runs]:
                c0 = time.process_time()
                baseline_run(table, case, cfg.inertia, I_t, scenario, torque_at_samples=False)
                base.append(time.process_time() - c0)
            b = statistics.median(base)
            print(f"  plain scipy (RK45 + RGI, CPU)        {1e3 * b:7.1f} ms/run (median of {len(base)})")
            print(f"  scipy / whole command                {b / whole_s:7.0f} x   (goal >= 400)")
        if args.no_scale:
            return

        print("\nscale: trajectories of runs 0-99, metrics of all, 2 workers")
        scale = ["--out", str(out), "--overwrite", "--trajectories", "100"]
        rows = {}
        for runs in (1_000, 2_500, 5_000, n):
            rows[runs] = run_measured(sdre("montecarlo", str(cfg_path), *scale, "--jobs", "2", "--runs", str(runs)))
            wall, rss = rows[runs]
            print(f"  loky --jobs 2, N = {runs:>6,}: wall {wall:7.2f} s, peak RSS {rss / 2**20:6.0f} MiB")
        N = np.array(sorted(rows), dtype=float)
        T = np.array([rows[k][0] for k in sorted(rows)])
        b, a = np.polyfit(N, T, 1)
        resid = T - (a + b * N)
        print(f"  fit t = a + b N: a = {a:.2f} s, b = {1e3 * b:.3f} ms/run, max residual {np.abs(resid).max():.2f} s")
        if args.no_dask:
            return
        address, procs = start_cluster(tmp)
        try:
            cmd = sdre("montecarlo", str(cfg_path), *scale, "--backend", "dask", "--scheduler", address,
                       "--runs", str(n))  # fmt: skip
            run_measured(cmd)  # the workers load the kernel once
            dask = [run_measured(cmd) for _ in range(1)]
            wall_d, rss_d = dask[0]
            print(f"  dask (2 workers), N = {n:>6,}: wall {wall_d:7.2f} s, peak RSS {rss_d / 2**20:6.0f} MiB")
            print(f"  dask / loky wall                     {wall_d / rows[n][0]:7.2f} x   (goal <= 1.3)")
        finally:
            for p in procs[::-1]:
                p.terminate()
            for p in procs:
                p.wait(timeout=30)


if __name__ == "__main__":
    main()
