"""A worst-case search against a study of as many runs, side by side (issue #22: at most 1.5x).

Each round runs, in fresh processes and alternating which goes first:

- ``sdre worstcase CONFIG --case C --level L --metric M --budget N --jobs J --out TMP``;
- ``sdre montecarlo`` of a copy of ``CONFIG`` holding only case ``C`` and the sweep percent of level
  ``L``, with ``--runs N-1 --trajectories none --jobs J`` (``N`` closed-loop runs with run 0), the
  same scenario and run count as the search.

Both build their case's gain table (no stored table is found in their fresh output directories). The
figures are the wall time and the CPU of the process tree (``RUSAGE_CHILDREN`` of the command's
process, its workers included) per command, medians over the rounds, and the ratio of the medians.
The search's row is printed once, to show that every round found the same worst case.

Run: ``python benchmarks/bench_worstcase.py [--rounds 5] [--config configs/sweep.yaml] [--case case2]
[--level 25pct] [--metric final_angle_deg] [--budget 2000] [--jobs 2]``; prints medians.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]

# Runs one command in a child process and prints its wall time and the CPU of its process tree as JSON.
_TIMED = r"""
import json, resource, subprocess, sys, time
t0 = time.perf_counter()
done = subprocess.run(sys.argv[1:], capture_output=True, text=True)
wall = time.perf_counter() - t0
ru = resource.getrusage(resource.RUSAGE_CHILDREN)
if done.returncode != 0:
    sys.stderr.write(done.stdout + done.stderr)
    sys.exit(done.returncode)
print(json.dumps({"wall": wall, "cpu": ru.ru_utime + ru.ru_stime, "out": done.stdout}))
"""


def restricted_config(config: Path, case: str, level: str, out: Path) -> Path:
    """A copy of ``config`` with only ``case`` and the sweep percent of ``level`` (``"25pct"`` -> 25)."""
    doc = yaml.safe_load(config.read_text())
    doc["cases"] = [c for c in doc["cases"] if c["name"] == case]
    if not doc["cases"]:
        raise SystemExit(f"{config}: no case named {case!r}")
    m = re.fullmatch(r"(\d+(?:\.\d+)?)pct", level)
    sweep = doc.get("montecarlo", {}).get("sweep")
    if m is None or sweep is None:
        raise SystemExit(f"{config}: level {level!r} is not a sweep percent of it")
    sweep["percent"] = [float(m.group(1)) if "." in m.group(1) else int(m.group(1))]
    path = out / f"{config.stem}-{case}-{level}.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def timed(cmd: list[str]) -> dict:
    done = subprocess.run(
        [sys.executable, "-c", _TIMED, *cmd], capture_output=True, text=True, cwd=tempfile.gettempdir()
    )
    if done.returncode != 0:
        raise SystemExit(f"failed: {' '.join(cmd)}\n{done.stderr}")
    return json.loads(done.stdout)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--config", type=Path, default=ROOT / "configs" / "sweep.yaml")
    ap.add_argument("--case", default="case2")
    ap.add_argument("--level", default="25pct")
    ap.add_argument("--metric", default="final_angle_deg")
    ap.add_argument("--budget", type=int, default=2000)
    ap.add_argument("--jobs", type=int, default=2)
    args = ap.parse_args()
    sdre = [sys.executable, "-c", "from sdre_cli.cli import main; main()"]
    with tempfile.TemporaryDirectory(prefix="sdre-bench-wc-") as tmp:
        tmp = Path(tmp)
        small = restricted_config(args.config.resolve(), args.case, args.level, tmp)
        search = [*sdre, "worstcase", str(args.config.resolve()), "--case", args.case, "--level", args.level]
        search += ["--metric", args.metric, "--budget", str(args.budget), "--jobs", str(args.jobs)]
        study = [*sdre, "montecarlo", str(small), "--runs", str(args.budget - 1), "--trajectories", "none"]
        study += ["--jobs", str(args.jobs)]
        figures: dict[str, list[dict]] = {"search": [], "study": []}
        rows = set()
        for r in range(args.rounds):
            order = ["search", "study"] if r % 2 == 0 else ["study", "search"]
            for what in order:
                out = tmp / f"{what}-{r}"
                cmd = (search if what == "search" else study) + ["--out", str(out)]
                f = timed(cmd)
                figures[what].append(f)
                if what == "search":
                    rows.add(next((ln for ln in f["out"].splitlines() if args.level in ln), ""))
                print(
                    f"round {r + 1}/{args.rounds} {what:6s}: {f['wall']:6.2f} s wall, {f['cpu']:6.2f} s CPU", flush=True
                )
            load = os.getloadavg()[0]
            print(f"  1-min load {load:.1f}", flush=True)
        med = {
            k: (statistics.median(x["wall"] for x in v), statistics.median(x["cpu"] for x in v))
            for k, v in figures.items()
        }
        print(f"search ({args.budget} runs): {med['search'][0]:.2f} s wall, {med['search'][1]:.2f} s CPU (medians)")
        print(f"study  ({args.budget} runs): {med['study'][0]:.2f} s wall, {med['study'][1]:.2f} s CPU (medians)")
        print(f"ratio: {med['search'][0] / med['study'][0]:.2f}x wall, {med['search'][1] / med['study'][1]:.2f}x CPU")
        print(f"distinct worst-case rows over the rounds: {len(rows)}")
        for row in sorted(rows):
            print("  " + row.strip())


if __name__ == "__main__":
    t0 = time.perf_counter()
    main()
    print(f"(benchmark {time.perf_counter() - t0:.0f} s)")
