"""Engine speed: sdre's compiled kernel vs a straightforward scipy baseline, and vs another checkout, side by side.

Scenario: the paper's case 2, 3000 s horizon, 1 s output steps, 200 runs with
perturbed inertias (10 % principal-moment dispersion, 5 deg axis rotation).
The baseline is what a hand-written study would do: ``solve_ivp`` (RK45,
rtol 1e-6) with a Python right-hand side and ``RegularGridInterpolator`` for
the gains. It lives only here, for comparison.

``--against DIR`` also times the engine of another checkout of sdre (for
example one of commit 53f2a8c, the reference of issue #13 point 6) on the same
runs. Each tree's engine runs in its own subprocess (two versions of the
package cannot share one interpreter); the subprocesses alternate, ``--rounds``
times each, so that a change of the machine's load hits both alike. The other
tree's numba cache goes to a directory under the system's temp dir, so that the
checkout is left as it was (it compiles once, on the first round).

``--poles`` times, in this process, the same runs with and without ``analysis.poles: all`` (the
per-run ``cl_`` columns, docs/model.md §M14): the two alternate pass by pass, ``--rounds`` rounds of
one pass each (the first of a round alternating too), so that a change of the machine's load hits
both alike; it prints both medians, the median of the rounds' differences and its ratio to the
runs without. The tree timed is the package the interpreter imports (``PYTHONPATH``), so this
script also times an older checkout.

Run: ``python benchmarks/bench_engine.py [--runs 200] [--baseline-runs 5] [--controller lqr]
[--against /tmp/sdre-old --rounds 3] [--metrics-only] [--poles --rounds 10]``. ``--metrics-only``
times runs that keep no trajectory, as a study's do (the baseline always keeps one), in both trees.
Prints medians of CPU time per run (process time, so that other load on the
machine counts less); ``--baseline-runs 0`` skips the baseline.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.integrate import solve_ivp
from scipy.interpolate import RegularGridInterpolator

from sdre_cli.study import simulate
from sdre_cli.study.config import Level, load_config
from sdre_cli.study.dispersion import sample_inertia
from sdre_cli.study.tables import build_case_table

ROOT = Path(__file__).resolve().parents[1]
# The worker of an older checkout (--against) imports that checkout's package, which may predate these names.
CONTROLLERS = getattr(simulate, "CONTROLLERS", ("sdre-table",))
Scenario = simulate.Scenario


def S(v):
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def baseline_run(table, case, I_c, I_t, scenario, torque_at_samples=True):
    """The hand-written scipy study: RK45 + RegularGridInterpolator (and, unless told not to, the
    torque recomputed at every output sample)."""
    rgi = RegularGridInterpolator(table.breakpoints, table.gains.reshape(*table.shape, 18))
    lo = np.array([b[0] for b in table.breakpoints])
    hi = np.array([b[-1] for b in table.breakpoints])
    n = scenario.mean_motion_rad_s
    I_t_inv = np.linalg.inv(I_t)

    def R(s):
        s2 = s @ s
        return np.eye(3) - 4 * (1 - s2) / (1 + s2) ** 2 * S(s) + 8 / (1 + s2) ** 2 * S(s) @ S(s)

    def torque(y):
        s, w = y[:3], y[3:6]
        K = rgi(np.clip(y[:6], lo, hi))[0].reshape(3, 6)
        wo = R(s) @ np.array([0.0, -n, 0.0])
        return -K @ y[:6] + S(w) @ I_c @ wo + S(wo) @ I_c @ w + S(wo) @ I_c @ wo - I_c @ S(w) @ wo

    def rhs(t, y):
        s, w = y[:3], y[3:6]
        tau = torque(y)
        wo = R(s) @ np.array([0.0, -n, 0.0])
        wib = w + wo
        G = 0.25 * ((1 - s @ s) * np.eye(3) + 2 * S(s) + 2 * np.outer(s, s))
        return np.concatenate([G @ w, I_t_inv @ (tau - S(wib) @ I_t @ wib) + S(w) @ wo])

    t = scenario.simulation.output_times()
    y0 = np.concatenate([scenario.sigma0, scenario.omega0_rad_s])
    sol = solve_ivp(rhs, (0, t[-1]), y0, method="RK45", rtol=1e-6, t_eval=t)
    return sol.y, (np.array([torque(y) for y in sol.y.T]) if torque_at_samples else None)


def _bench_runs(root: Path, runs: int, controller: str):
    """``(controller, scenario, inertias)`` of the benchmark's runs (case 2 of ``root``'s paper config)."""
    cfg = load_config(root / "configs" / "paper.yaml")
    case = cfg.case("case2")
    table = build_case_table(cfg, case)
    if hasattr(simulate, "make_controller"):
        ctl = simulate.make_controller(controller, table, cfg.inertia, case)
    elif controller == "sdre-table":
        ctl = simulate.GainTableController(table, cfg.inertia, case)
    else:
        raise SystemExit(f"{root} has no controller {controller!r}")
    scenario = simulate.Scenario.from_config(cfg)
    level = Level("bench", "principal", 10.0, 5.0)
    inertias = [sample_inertia(cfg.inertia, level, 1, k)[0] for k in range(1, runs + 1)]
    return ctl, scenario, inertias


def _pass(ctl, scenario, inertias, keep: bool) -> float:
    """CPU seconds per run of one pass over ``inertias``."""
    c0 = time.process_time()
    for I_t in inertias:
        ctl.simulate(scenario, I_t, keep)
    return (time.process_time() - c0) / len(inertias)


def engine_passes(root: Path, runs: int, repeats: int, controller: str, metrics_only: bool = False) -> list[float]:
    """CPU seconds per run of ``repeats`` passes over ``runs`` runs of the engine of this process's package.

    ``metrics_only``: the runs keep no trajectory (``keep_trajectory=False``, what a study's runs do
    unless told to keep them), else they keep it.

    ``root`` is the checkout whose ``configs/paper.yaml`` is used. A checkout older than the
    controller seam has no ``make_controller``: there the table controller is built directly.
    """
    ctl, scenario, inertias = _bench_runs(root, runs, controller)
    keep = not metrics_only
    ctl.simulate(scenario, inertias[0], keep)  # warm: load the compiled kernel
    return [_pass(ctl, scenario, inertias, keep) for _ in range(repeats)]


def poles_passes(root: Path, runs: int, rounds: int, controller: str, metrics_only: bool) -> tuple[list, list]:
    """CPU seconds per run of ``rounds`` interleaved pairs of passes without and with the per-run
    linearisation (``analysis.poles: all``), in this process: ``(without, with)``."""
    ctl, scenario, inertias = _bench_runs(root, runs, controller)
    poles = dataclasses.replace(scenario, linearise=True)
    keep = not metrics_only
    ctl.simulate(scenario, inertias[0], keep)  # warm: load the compiled kernel and linearisation
    ctl.simulate(poles, inertias[0], keep)
    off, on = [], []
    for r in range(rounds):
        for lin in (False, True) if r % 2 == 0 else (True, False):
            (on if lin else off).append(_pass(ctl, poles if lin else scenario, inertias, keep))
    return off, on


def tree_passes(root: Path, args: argparse.Namespace, cache_dir: Path | None) -> list[float]:
    """:func:`engine_passes` of the checkout ``root``, in a subprocess that imports that checkout's package."""
    env = dict(os.environ, PYTHONPATH=str(root))
    if cache_dir is not None:
        env["NUMBA_CACHE_DIR"] = str(cache_dir)
    cmd = [sys.executable, __file__, "--worker", str(root), "--runs", str(args.runs)]
    cmd += ["--repeats", str(args.repeats), "--controller", args.controller]
    cmd += ["--metrics-only"] if args.metrics_only else []
    out = subprocess.run(cmd, env=env, check=True, capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def _report(label: str, passes: list[float], what: str) -> float:
    """Print the median (ms per run) of ``passes`` (s per run) and every pass; return the median."""
    ms = 1e3 * statistics.median(passes)
    print(
        f"{label:9s}: {ms:8.3f} ms CPU per run  (median of {len(passes)} passes over {what}; "
        f"passes {', '.join(f'{1e3 * v:.3f}' for v in passes)})"
    )
    return ms


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=200)
    ap.add_argument("--baseline-runs", type=int, default=5)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--controller", choices=CONTROLLERS, default="sdre-table")
    ap.add_argument("--against", type=Path, help="another checkout of sdre to time side by side")
    ap.add_argument("--rounds", type=int, default=3, help="alternating subprocesses per tree, with --against")
    ap.add_argument("--against-cache", type=Path, help="NUMBA_CACHE_DIR of the other tree (default: one under tmp)")
    ap.add_argument("--metrics-only", action="store_true", help="runs that keep no trajectory (a study's)")
    ap.add_argument("--poles", action="store_true", help="this tree with and without analysis.poles: all")
    ap.add_argument("--worker", type=Path, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker is not None:
        print(json.dumps(engine_passes(args.worker, args.runs, args.repeats, args.controller, args.metrics_only)))
        return

    cfg = load_config(ROOT / "configs" / "paper.yaml")
    case = cfg.case("case2")
    scenario = Scenario.from_config(cfg)
    print(
        f"scenario: case2, {scenario.simulation.horizon_s:g} s horizon, {scenario.simulation.output_step_s:g} s "
        f"output, perturbed inertias, controller {args.controller}, "
        + ("metrics only" if args.metrics_only else "trajectory kept")
    )
    if args.poles:
        off, on = poles_passes(ROOT, args.runs, args.rounds, args.controller, args.metrics_only)
        print(f"tree     : {Path(simulate.__file__).parents[2]}, {args.rounds} rounds of one pass each")
        o_ms = _report("poles off", off, f"{args.runs} runs")
        n_ms = _report("poles on", on, f"{args.runs} runs")
        diffs = [b - a for a, b in zip(off, on)]
        d_ms = 1e3 * statistics.median(diffs)
        print(
            f"added    : {d_ms:8.4f} ms CPU per run  (median of the rounds' differences; "
            f"{n_ms - o_ms:.4f} ms between the medians)"
        )
        print(f"ratio    : {100 * d_ms / o_ms:+8.1f} %  (added / poles off)")
        return
    if args.against is None:
        engine = engine_passes(ROOT, args.runs, args.repeats, args.controller, args.metrics_only)
        other: list[float] = []
    else:
        engine, other = [], []
        other_cache = args.against_cache or Path(tempfile.gettempdir()) / "sdre-bench-numba-cache"
        for r in range(args.rounds):
            # Alternate which tree goes first, so that neither always runs on a warmer machine.
            for which in ("this", "other") if r % 2 == 0 else ("other", "this"):
                if which == "this":
                    engine += tree_passes(ROOT, args, None)
                else:
                    other += tree_passes(args.against.resolve(), args, other_cache)
    e_ms = _report("engine", engine, f"{args.runs} runs")
    if other:
        o_ms = _report("against", other, str(args.against))
        print(f"speed-up : {o_ms / e_ms:8.2f} x  (against / engine)")
    base = []
    if args.baseline_runs > 0:
        table = build_case_table(cfg, case)
        level = Level("bench", "principal", 10.0, 5.0)
        for k in range(1, args.baseline_runs + 1):
            I_t = sample_inertia(cfg.inertia, level, 1, k)[0]
            c0 = time.process_time()
            baseline_run(table, case, cfg.inertia, I_t, scenario)
            base.append(time.process_time() - c0)
    if base:
        b_ms = 1e3 * statistics.median(base)
        print(
            f"baseline : {b_ms:8.1f} ms CPU per run  (median of {len(base)} runs; scipy RK45 rtol 1e-6 + "
            f"RegularGridInterpolator)"
        )
        print(f"ratio    : {b_ms / e_ms:8.0f} x")


if __name__ == "__main__":
    main()
