"""Where a cold compile of the kernel goes: per compiled function and specialisation, self time.

Runs one workload in this process on an empty numba cache (a fresh temporary ``NUMBA_CACHE_DIR``
unless one is given) and records numba's ``numba:compile`` events: one per dispatcher and
signature that numba compiles (an ``inline='always'`` function is never compiled on its own: its
cost is in its callers' rows). A compile event of a caller encloses those of the callees it meets
while typing, so every row gives *self* time, the enclosing event's minus its children's, in wall
and in CPU seconds (this process's ``time.process_time``: the machine is shared, and CPU time is
what other load moves less), and of its CPU seconds those under numba's LLVM lock (``llvm s``:
LLVM's optimisation and code generation of the function's module, which numba links with the code
of every callee that is not inlined; the rest is numba's own typing and lowering). The time the
workload spent outside every compile event (import, tables, the runs, saving the cache) is its own
row.

Workloads:

- ``warm``: :func:`sdre_cli.core.engine.warm_kernel`, what :func:`sdre_cli.study.kernel.ensure_kernel`
  compiles before a study's runs, of the kernel variant ``--variant`` (``plain``, the default: the
  paper's laws; ``full``: the online SDRE and sampled laws);
- ``simulate``: ``sdre simulate configs/paper.yaml`` in this process (in an empty working directory,
  so the gain tables are solved);
- ``study``: ``sdre montecarlo configs/paper.yaml --jobs 1 --runs 8`` in this process (a study's
  worker compiles the same kernels: ``--jobs 1`` keeps the compile in this process).

Run: ``python benchmarks/bench_compile.py [simulate|study|warm] [--variant plain|full]``; prints the
table sorted by CPU seconds and the totals.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "configs" / "paper.yaml"


def _signature(args) -> str:
    text = ", ".join(str(a) for a in args)
    # Record types print their whole field list: keep the type's name only.
    out, depth, i = [], 0, 0
    while i < len(text):
        c = text[i]
        if c == "(" and depth == 0 and text[max(0, i - 6) : i].endswith("Record"):
            depth = 1
        elif depth:
            depth += c == "("
            depth -= c == ")"
        else:
            out.append(c)
        i += 1
    sig = "".join(out)
    return sig if len(sig) < 140 else sig[:137] + "..."


class CompileRecorder:
    """Keeps the self time of each ``numba:compile`` event (numba's ``Listener`` protocol)."""

    def __init__(self) -> None:
        self.stack: list[list] = []
        self.rows: list[tuple[str, str, float, float, float]] = []
        self._llvm_depth = 0
        self._llvm_c0 = 0.0

    def on_start(self, event) -> None:
        self.stack.append([event.data, time.perf_counter(), time.process_time(), 0.0, 0.0, 0.0])

    def on_end(self, event) -> None:
        data, w0, c0, child_w, child_c, llvm = self.stack.pop()
        wall, cpu = time.perf_counter() - w0, time.process_time() - c0
        if self.stack:
            self.stack[-1][3] += wall
            self.stack[-1][4] += cpu
        disp = data["dispatcher"]
        name = f"{disp.py_func.__module__.rsplit('.', 1)[-1]}.{disp.py_func.__name__}"
        self.rows.append((name, _signature(data["args"]), wall - child_w, cpu - child_c, llvm))

    def llvm_start(self, event) -> None:
        if self._llvm_depth == 0:
            self._llvm_c0 = time.process_time()
        self._llvm_depth += 1

    def llvm_end(self, event) -> None:
        # numba holds its LLVM lock while it optimises and emits the code of the function it is
        # compiling (the innermost open compile; a callee's compile closes before its caller lowers).
        self._llvm_depth -= 1
        if self._llvm_depth == 0 and self.stack:
            self.stack[-1][5] += time.process_time() - self._llvm_c0


def _workload(kind: str, variant: str) -> None:
    if kind == "warm":
        from sdre_cli.core.engine import warm_kernel

        warm_kernel(variant)
        return
    from sdre_cli.cli import app

    argv = ["simulate", str(PAPER)]
    if kind == "study":
        out = tempfile.mkdtemp(prefix="sdre-bench-compile-")
        argv = ["montecarlo", str(PAPER), "--jobs", "1", "--runs", "8", "--out", out, "--overwrite"]
    os.chdir(tempfile.mkdtemp(prefix="sdre-bench-cwd-"))
    try:
        app(argv, standalone_mode=False)
    except SystemExit as exc:  # pragma: no cover - a failing command
        if exc.code:
            raise


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("workload", nargs="?", default="simulate", choices=("simulate", "study", "warm"))
    parser.add_argument("--variant", default="plain", choices=("plain", "full"), help="the kernel variant (warm)")
    args = parser.parse_args()
    os.environ.setdefault("NUMBA_CACHE_DIR", tempfile.mkdtemp(prefix="sdre-nc-compile-"))
    w0, c0 = time.perf_counter(), time.process_time()
    from numba.core import event

    recorder = CompileRecorder()

    class Listener(event.Listener):  # numba accepts only its own Listener subclasses
        on_start, on_end = staticmethod(recorder.on_start), staticmethod(recorder.on_end)

    class LLVMListener(event.Listener):
        on_start, on_end = staticmethod(recorder.llvm_start), staticmethod(recorder.llvm_end)

    event.register("numba:compile", Listener())
    event.register("numba:llvm_lock", LLVMListener())
    _workload(args.workload, args.variant)
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    rows = sorted(recorder.rows, key=lambda r: -r[3])
    width = max([len(r[0]) for r in rows] + [8])
    print(f"{args.workload}: NUMBA_CACHE_DIR={os.environ['NUMBA_CACHE_DIR']}")
    print(f"{'function':<{width}}  {'wall s':>7}  {'cpu s':>7}  {'llvm s':>7}  signature")
    for name, sig, w, c, llvm in rows:
        print(f"{name:<{width}}  {w:7.2f}  {c:7.2f}  {llvm:7.2f}  ({sig})")
    cw, cc, cl = (sum(r[i] for r in rows) for i in (2, 3, 4))
    print(f"{'compiles':<{width}}  {cw:7.2f}  {cc:7.2f}  {cl:7.2f}  {len(rows)} specialisations")
    print(f"{'the rest':<{width}}  {wall - cw:7.2f}  {cpu - cc:7.2f}  import, tables, runs, cache writes")
    print(f"{'total':<{width}}  {wall:7.2f}  {cpu:7.2f}")
    sys.stdout.flush()


if __name__ == "__main__":
    main()
