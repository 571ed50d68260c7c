"""Whole-command timings, from process start to exit, side by side in one run.

- ``sdre simulate configs/paper.yaml`` cold (empty numba cache: compiles) and warm;
- ``sdre build-table configs/paper.yaml`` warm (2916 Riccati solves);
- ``sdre montecarlo configs/paper.yaml`` warm (4 cases x 2 levels x 101 runs), with a
  breakdown into start-up, simulation and writing;
- ``sdre report`` of that study.

Run: ``python benchmarks/bench_cli.py [--repeats 3]``; prints medians (wall, s).
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "configs" / "paper.yaml"


def wall(cmd: list[str], env: dict | None = None) -> float:
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env, cwd=ROOT)
    return time.perf_counter() - t0


def sdre(*args: str) -> list[str]:
    return [sys.executable, "-c", "from sdre_cli.cli import main; main()", *args]


def breakdown(out: Path, jobs: int) -> dict[str, float]:
    """In-process phases of the Monte Carlo study (each phase starts its own worker pool)."""
    from sdre_cli.pipeline import study_controllers, study_tables
    from sdre_cli.storage.staging import BatchWriter, StagedBatch, StudyStaging
    from sdre_cli.study.config import load_config
    from sdre_cli.study.executors import LokyExecutor
    from sdre_cli.study.montecarlo import execute, make_context, warm_up

    cfg = load_config(PAPER)
    t0 = time.perf_counter()
    tables, _ = study_tables(cfg, out, say=lambda m: None)
    t_tables = time.perf_counter() - t0
    context = make_context(cfg, study_controllers(cfg, tables))
    t0 = time.perf_counter()
    with LokyExecutor(jobs, warm_up) as ex:
        list(ex.map_unordered(abs, []))  # waits for the warm-up
    t_pool = time.perf_counter() - t0
    t0 = time.perf_counter()
    with LokyExecutor(jobs, warm_up) as ex:
        execute(cfg, context, ex, lambda result: None)
    t_sim = time.perf_counter() - t0 - t_pool
    with tempfile.TemporaryDirectory() as tmp:
        staging = StudyStaging.open(Path(tmp), {"config_hash": cfg.config_hash})
        t0 = time.perf_counter()
        # As run_study stores them: a worker writes the batches that keep trajectories, this process the rest.
        with LokyExecutor(jobs, warm_up) as ex, BatchWriter(staging.stage, staging.stage_rows) as writer:

            def store(result) -> None:
                if isinstance(result, StagedBatch):
                    writer.put_staged(result)
                else:
                    writer.put(result)

            execute(cfg, context, ex, store, then=staging.stage_batch)
        t_write = time.perf_counter() - t0 - t_pool - t_sim
    return {
        "gain tables (reused from disk)": t_tables,
        f"worker pool start ({jobs} workers)": t_pool,
        "simulation (808 runs, all workers)": t_sim,
        "storing batches (zstd Parquet in the workers, fsync)": t_write,
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    r = args.repeats
    with tempfile.TemporaryDirectory() as tmp:
        env = {**os.environ, "NUMBA_CACHE_DIR": str(Path(tmp) / "numba")}
        cold = wall(sdre("simulate", str(PAPER)), env)
        warm = statistics.median(wall(sdre("simulate", str(PAPER)), env) for _ in range(r))
        out = Path(tmp) / "paper"
        build = statistics.median(wall(sdre("build-table", str(PAPER), "--out", str(out)), env) for _ in range(r))
        mc = statistics.median(
            wall(sdre("montecarlo", str(PAPER), "--out", str(out), "--overwrite"), env) for _ in range(r)
        )
        mc1 = statistics.median(
            wall(sdre("montecarlo", str(PAPER), "--out", str(out), "--overwrite", "--jobs", "1"), env) for _ in range(r)
        )
        startup = statistics.median(
            wall([sys.executable, "-c", "import sdre_cli.cli, sdre_cli.pipeline"], env) for _ in range(r)
        )
        rep = statistics.median(wall(sdre("report", str(out)), env) for _ in range(r))
        os.environ["NUMBA_CACHE_DIR"] = env["NUMBA_CACHE_DIR"]
        phases = breakdown(out, os.cpu_count() or 1)
    print(f"sdre simulate (4 nominal runs)  cold {cold:6.2f} s   warm {warm:6.2f} s")
    print(f"sdre build-table (2916 CAREs)   warm {build:6.2f} s")
    print(f"sdre montecarlo (808 runs)      warm {mc:6.2f} s with all cores, {mc1:6.2f} s with --jobs 1")
    print(f"  start-up (interpreter + imports)        {startup:6.2f} s")
    for k, v in phases.items():
        print(f"  {k:40s}{v:6.2f} s")
    print(f"sdre report (24 figures + tables)  {rep:6.2f} s")


if __name__ == "__main__":
    main()
