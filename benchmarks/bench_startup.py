"""Warm start-up: import times and the wall time of two short commands, against plain scipy, side by side.

Per tree (this checkout, and with ``--against DIR`` another one), warm (the numba cache holds
the kernel):

- ``python -X importtime -c "import M"`` for ``sdre_cli.cli``, ``sdre_cli.pipeline`` and
  ``sdre_cli.study.config``: the sum of the cumulative times of the modules that the import
  brings in beyond the interpreter's own start-up (s);
- the wall time of ``sdre simulate configs/paper.yaml`` (it solves the four gain tables: the
  working directory is an empty one, so no stored table is found) and of ``sdre montecarlo
  configs/paper.yaml --overwrite --out TMP --jobs 2`` (808 runs, trajectories kept), from
  process start to exit.

Beside them, in this process, the wall time of one plain scipy run (``solve_ivp`` RK45, rtol
1e-6, a ``RegularGridInterpolator`` gain: :func:`bench_engine.baseline_run` as
``bench_campaign.py`` times it: case 2, a perturbed inertia, no torque at the samples), so that
each command is also given as a number of such runs: a ratio that a change of the machine's load
moves less than seconds. The issue's goals: the paper study at most 4 such runs (1.5 s on a
quiet 2-core machine), ``simulate`` at most 2.5 (1.0 s).

Every figure is measured ``--rounds`` times; within a round the trees alternate (and which goes
first alternates), so that load from elsewhere hits both alike. Each tree runs once untimed
first (a cold kernel cache compiles there). The numba cache is the default one, which is keyed
by the core's source: two trees with the same core share it.

``--bytecode`` keeps the compiled bytecode of sdre's modules between runs (Python's default; this
machine's environment sets ``PYTHONDONTWRITEBYTECODE=1``, under which every start compiles them).

Run: ``python benchmarks/bench_startup.py [--rounds 5] [--against /tmp/sdre-main] [--bytecode]``;
prints medians.
"""

from __future__ import annotations

import argparse
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "configs" / "paper.yaml"
MODULES = ("sdre_cli.cli", "sdre_cli.pipeline", "sdre_cli.study.config")
_LINE = re.compile(r"^import time:\s+(\d+) \|\s+(\d+) \| ( *)(\S+)$")


BYTECODE = False
"""``--bytecode``: the commands run as Python does by default, writing and reading the compiled
bytecode of sdre's modules in ``__pycache__`` (the untimed first round writes it), instead of as this
machine's environment sets them up (``PYTHONDONTWRITEBYTECODE=1``: sdre's 22,000 lines compiled again
at every start, which a user's installation does not do)."""


def _env(tree: Path) -> dict[str, str]:
    env = {**os.environ, "PYTHONPATH": str(tree)}
    if BYTECODE:
        env.pop("PYTHONDONTWRITEBYTECODE", None)
    return env


def _top_level(stderr: str) -> dict[str, int]:
    """Cumulative microseconds of every top-level entry of an ``-X importtime`` report."""
    out = {}
    for line in stderr.splitlines():
        m = _LINE.match(line)
        if m and not m.group(3):
            out[m.group(4)] = int(m.group(2))
    return out


def import_time(tree: Path, module: str, cwd: Path) -> float:
    """Seconds that ``import module`` adds to the interpreter's start-up, by ``-X importtime``."""

    def report(code: str) -> dict[str, int]:
        cmd = [sys.executable, "-X", "importtime", "-c", code]
        run = subprocess.run(cmd, env=_env(tree), cwd=cwd, capture_output=True, text=True, check=True)
        return _top_level(run.stderr)

    startup = report("pass")
    return sum(us for name, us in report(f"import {module}").items() if name not in startup) / 1e6


def wall(tree: Path, args: list[str], cwd: Path) -> float:
    """Wall seconds of the ``sdre`` command ``args`` of ``tree``, from process start to exit."""
    cmd = [sys.executable, "-c", "from sdre_cli.cli import main; main()", *args]
    t0 = time.perf_counter()
    subprocess.run(cmd, env=_env(tree), cwd=cwd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - t0


def commands(out: Path) -> dict[str, list[str]]:
    return {
        "sdre simulate": ["simulate", str(PAPER)],
        "sdre montecarlo --jobs 2": ["montecarlo", str(PAPER), "--overwrite", "--out", str(out), "--jobs", "2"],
    }


def measure(tree: Path, work: Path) -> dict[str, float]:
    """One round of every figure of ``tree`` (s)."""
    figures = {f"import {m}": import_time(tree, m, work) for m in MODULES}
    figures.update({name: wall(tree, args, work) for name, args in commands(work / "study").items()})
    return figures


def scipy_run() -> float:
    """Wall seconds of one plain scipy run, in this process: case 2, a perturbed inertia (10 %
    level, run 1), no torque recomputed at the output samples, as ``bench_campaign.py`` times it."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from bench_engine import baseline_run

    from sdre_cli.study.config import Level, load_config
    from sdre_cli.study.dispersion import sample_inertia
    from sdre_cli.study.simulate import Scenario
    from sdre_cli.study.tables import build_case_table

    cfg = load_config(PAPER)
    case = cfg.case("case2")
    if not hasattr(scipy_run, "table"):
        scipy_run.table = build_case_table(cfg, case)
    I_t = sample_inertia(cfg.inertia, Level("bench", "principal", 10.0, 5.0), 1, 1)[0]
    t0 = time.perf_counter()
    baseline_run(scipy_run.table, case, cfg.inertia, I_t, Scenario.from_config(cfg), torque_at_samples=False)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--against", type=Path, help="another checkout of sdre to time side by side")
    ap.add_argument("--bytecode", action="store_true", help="keep sdre's compiled bytecode (__pycache__) between runs")
    args = ap.parse_args()
    global BYTECODE
    BYTECODE = args.bytecode
    trees = {"this": ROOT}
    if args.against is not None:
        trees["against"] = args.against.resolve()
    with tempfile.TemporaryDirectory() as tmp:
        work = {label: Path(tmp) / label for label in trees}
        for label, tree in trees.items():
            work[label].mkdir()
            for cmd in commands(work[label] / "study").values():  # untimed: a cold cache compiles here
                wall(tree, cmd, work[label])
        seen: dict[str, dict[str, list[float]]] = {label: {} for label in trees}
        base: list[float] = []
        for r in range(args.rounds):
            order = list(trees) if r % 2 == 0 else list(reversed(trees))
            for label in order:
                for name, value in measure(trees[label], work[label]).items():
                    seen[label].setdefault(name, []).append(value)
            base.append(scipy_run())
    b = statistics.median(base)
    setting = os.environ.get("PYTHONDONTWRITEBYTECODE", "")
    cached = "kept in __pycache__" if BYTECODE else f"PYTHONDONTWRITEBYTECODE={setting!r}"
    print(
        f"medians of {args.rounds} rounds (wall s; imports by -X importtime); load average "
        f"{os.getloadavg()[0]:.1f}; bytecode: {cached}"
    )
    print(f"plain scipy run (RK45 rtol 1e-6 + RegularGridInterpolator, case 2): {b:.3f} s")
    labels = list(trees)
    head = f"{'':34s}" + "".join(f"{label + ' [s]':>14s}{'x scipy':>9s}" for label in labels)
    print(head)
    for name in seen["this"]:
        row = f"{name:34s}"
        for label in labels:
            m = statistics.median(seen[label][name])
            row += f"{m:14.3f}{m / b:9.2f}"
        print(row)
    for label in labels:
        print(f"{label}: {trees[label]}")
        for name, values in seen[label].items():
            print(f"  {name:32s}" + " ".join(f"{v:.3f}" for v in values))
    print(f"scipy runs: {' '.join(f'{v:.3f}' for v in base)}")


if __name__ == "__main__":
    main()
