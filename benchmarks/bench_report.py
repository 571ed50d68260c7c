"""Report cost: wall time and peak memory of ``sdre report`` on one study, against another git revision.

Each render is ``sdre report STUDY --out TMP`` in a fresh subprocess that runs the command in-process
and then reads ``resource.getrusage``: the peak RSS of that process (``RUSAGE_SELF``) and of its
largest finished child (``RUSAGE_CHILDREN``: the render workers). The larger of the two is the peak
RSS of the largest process, the issue's memory figure (issue #21 point 4: a 10^6-run metrics-only
study, ``benchmarks/million.yaml``, must report in at most 30 s and 1 GB).

``--against REV`` extracts that revision of this repository (``git archive``) into a temporary
directory and renders the same study with it too; the two trees alternate, ``--rounds`` times each, so
that a change of the machine's load hits both alike. The figure is the median wall time of the rounds
and the largest peak RSS. The study is read only (the report locks it while it renders, so the
renders run one at a time); every render writes into a fresh temporary directory, removed after.

``--study-config CONFIG`` makes the study itself, side by side: every round first runs ``sdre
montecarlo CONFIG`` (with the config's own jobs and trajectories) into a temporary directory, timed the
same way, and then renders that study with each tree (one untimed study and render of each tree come
first: a tree extracted afresh compiles its numba kernel there), so that the report's cost is given against its
study's on the same load (issue #21 point 4: the sweep's report must take at most as long as its study).

Run: ``python benchmarks/bench_report.py STUDY [--against main] [--rounds 3]``, or
``python benchmarks/bench_report.py --study-config configs/sweep.yaml [--rounds 3]``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# Runs one report in this interpreter, then prints its wall time and peak RSS (kB on Linux) as JSON.
_CHILD = r"""
import json, resource, sys, time
tree, argv = sys.argv[1], json.loads(sys.argv[2])
sys.path.insert(0, tree)
sys.argv = ["sdre", *argv]
from sdre_cli.cli import app
t0 = time.perf_counter()
try:
    app()
except SystemExit as exc:
    if exc.code not in (0, None):
        raise
wall = time.perf_counter() - t0
me = resource.getrusage(resource.RUSAGE_SELF)
kids = resource.getrusage(resource.RUSAGE_CHILDREN)
print(json.dumps({
    "wall_s": wall, "self_kB": me.ru_maxrss, "children_kB": kids.ru_maxrss,
    "cpu_s": me.ru_utime + me.ru_stime, "children_cpu_s": kids.ru_utime + kids.ru_stime,
}))
"""


def run_sdre(tree: Path, argv: list[str]) -> dict:
    """``sdre *argv`` by the package in ``tree``, in a fresh subprocess: ``wall_s``, ``self_kB``,
    ``children_kB``, ``cpu_s`` and ``children_cpu_s`` (user + system), and the 1-minute load average
    before and after."""
    env = {**os.environ, "PYTHONPATH": str(tree)}
    load0 = os.getloadavg()[0]
    proc = subprocess.run(
        [sys.executable, "-c", _CHILD, str(tree), json.dumps(argv)], env=env, capture_output=True, text=True
    )
    if proc.returncode != 0:
        sys.exit(f"error: {tree}: sdre {argv[0]} failed:\n{proc.stderr.strip()[-2000:]}")
    return {**json.loads(proc.stdout.strip().splitlines()[-1]), "load": (load0, os.getloadavg()[0])}


def render(tree: Path, study: Path) -> dict:
    """One report of ``study`` by the package in ``tree`` (:func:`run_sdre`), into a fresh directory."""
    with tempfile.TemporaryDirectory(prefix="bench-report-") as tmp:
        return run_sdre(tree, ["report", str(study), "--out", str(Path(tmp) / "report")])


def extract(rev: str, into: Path) -> Path:
    """The tree of ``rev`` of this repository, written under ``into`` (the repository is left alone)."""
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", rev], capture_output=True)
    if archive.returncode != 0:
        sys.exit(f"error: --against: {rev}: {archive.stderr.decode().strip()}")
    into.mkdir(parents=True, exist_ok=True)
    subprocess.run(["tar", "-x", "-C", str(into)], input=archive.stdout, check=True)
    return into


def summary(name: str, rows: list[dict]) -> str:
    walls = [r["wall_s"] for r in rows]
    wall = statistics.median(walls)
    each = " ".join(f"{w:.1f}" for w in walls)
    me = max(r["self_kB"] for r in rows) / 1024
    kids = max(r["children_kB"] for r in rows) / 1024
    cpu = statistics.median(r["cpu_s"] for r in rows)
    kid_cpu = statistics.median(r["children_cpu_s"] for r in rows)
    loads = [x for r in rows for x in r["load"]]
    return (
        f"{name:>8}: {wall:7.1f} s median of {len(rows)} (each: {each}), "
        f"peak RSS {max(me, kids):6.0f} MB (main {me:.0f} MB, largest worker {kids:.0f} MB); "
        f"CPU median {cpu:.1f} s main + {kid_cpu:.1f} s workers; 1-min load {min(loads):.1f}-{max(loads):.1f}"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("study", type=Path, nargs="?", help="the study directory to report")
    ap.add_argument("--study-config", type=Path, help="make the study of this config each round, timed too")
    ap.add_argument("--against", help="a git revision of this repository to render side by side (e.g. main)")
    ap.add_argument("--rounds", type=int, default=3, help="renders per tree (the median is reported)")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench-report-tree-"))
    if args.study_config is not None:
        if not args.study_config.is_file():
            sys.exit(f"error: --study-config: {args.study_config}: no such file")
        args.study = tmp / "study"
    elif args.study is None or not (args.study / "runs.parquet").is_file():
        sys.exit(f"error: {args.study}: not a study (no runs.parquet)")
    trees = {"this": ROOT}
    studies: list[dict] = []
    try:
        if args.against:
            trees[args.against] = extract(args.against, tmp / "tree")
        rows: dict[str, list[dict]] = {name: [] for name in trees}
        if args.study_config is not None:
            run_sdre(ROOT, ["montecarlo", str(args.study_config.resolve()), "--out", str(args.study), "--overwrite"])
        for tree in trees.values():  # untimed: numba compiles what an extracted tree has not cached yet
            render(tree, args.study.resolve())
        for k in range(args.rounds):
            if args.study_config is not None:
                argv = ["montecarlo", str(args.study_config.resolve()), "--out", str(args.study), "--overwrite"]
                studies.append(run_sdre(ROOT, argv))
                r = studies[-1]
                print(
                    f"round {k + 1}/{args.rounds}, the study: {r['wall_s']:.1f} s wall, CPU {r['cpu_s']:.1f} s "
                    f"main + {r['children_cpu_s']:.1f} s workers",
                    flush=True,
                )
            for name, tree in trees.items():
                rows[name].append(render(tree, args.study.resolve()))
                r = rows[name][-1]
                print(
                    f"round {k + 1}/{args.rounds}, {name}: {r['wall_s']:.1f} s wall, CPU {r['cpu_s']:.1f} s main + "
                    f"{r['children_cpu_s']:.1f} s workers, load {r['load'][0]:.1f} -> {r['load'][1]:.1f}",
                    flush=True,
                )
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print(f"study {args.study_config or args.study}")
    if studies:
        print(summary("study", studies))
    for name, r in rows.items():
        print(summary(name, r))
    if studies:
        study_s = statistics.median(r["wall_s"] for r in studies)
        for name, r in rows.items():
            ratio = statistics.median(x["wall_s"] for x in r) / study_s
            print(f"{name:>8}: the report takes {ratio:.2f}x its study's wall time (medians)")


if __name__ == "__main__":
    main()
