"""``core.cached_load``: sdre's compiled functions load from numba's cache without numba's registries,
with the same bits as numba's own load, and a compile afterwards in the same process still works.

Each side is a fresh process on this machine's warm cache (the conftest's compile fills it): one
loads as sdre does, one as numba does (``cached_load.uninstall`` before anything loads). Both count
numba's target refreshes (``BaseContext.refresh``, what the shortcut leaves out) while they load and
run the same closed loops: every kernel variant (a table, an online SDRE, a held and limited law),
the gain table's solve, the inertia check, and the per-run linearisation continuous and held (its
hold's ``expm`` solves through LAPACK). Then each compiles a function of its own (``np.linalg`` in
it) and runs the loops again.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sdre_cli.core import cached_load

ROOT = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.skipif(not cached_load.applies(), reason="the shortcut is off under this numba")

SCRIPT = """
import json, sys
from dataclasses import replace

import numba.core.base as base
import numpy as np

refreshes = []
numba_refresh = base.BaseContext.refresh
base.BaseContext.refresh = lambda self: (refreshes.append(1), numba_refresh(self))[1]

from sdre_cli.core import cached_load
if sys.argv[2] == "numba":
    cached_load.uninstall()
from sdre_cli.study.config import Level, load_config
from sdre_cli.study.dispersion import sample_inertia
from sdre_cli.study.simulate import Scenario, make_controller
from sdre_cli.study.tables import build_case_table


def runs():
    cfg = load_config(sys.argv[3] + "/configs/paper.yaml")
    case = cfg.case("case2")
    table = build_case_table(cfg, case)
    sc = Scenario.from_config(cfg)
    sc = replace(sc, simulation=replace(sc.simulation, horizon_s=300.0))
    held = replace(sc, torque_limit_Nm=np.full(3, 0.002), control_period_s=2.5)
    I_t = sample_inertia(cfg.inertia, Level("t", "principal", 10.0, 5.0), 1, 3)[0]
    out = {"gains": table.gains}
    for name, ctl, s in (
        ("table", "sdre-table", replace(sc, linearise=True)),
        ("online", "sdre-online", sc),
        ("held", "sdre-table", replace(held, linearise=True)),
    ):
        r = make_controller(ctl, table, cfg.inertia, case).simulate(s, I_t)
        out[name + "_sigma"] = r.sigma
        out[name + "_tau"] = r.tau
        out[name + "_values"] = np.array([r.metrics[k] for k in sorted(r.metrics)] + list(r.linear.values()))
    return out


first = runs()
loading = len(refreshes)
from numba import njit


@njit
def mine(a):
    return np.linalg.inv(a).sum() + a.sum()


a = np.array([[2.0, 1.0], [1.0, 3.0]])
compiled = float(mine(a))
again = runs()
np.savez(sys.argv[1], **first)
print(json.dumps({
    "refreshes_loading": loading,
    "refreshes_compiling": len(refreshes) - loading,
    "compiled": compiled,
    "expected": float(np.linalg.inv(a).sum() + a.sum()),
    "same_after_compile": all(np.array_equal(first[k], again[k], equal_nan=True) for k in first),
}))
"""


def _load(tmp_path: Path, how: str) -> tuple[dict, dict]:
    out = tmp_path / f"{how}.npz"
    r = subprocess.run(
        [sys.executable, "-c", SCRIPT, str(out), how, str(ROOT)],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
        timeout=900,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    with np.load(out) as data:
        arrays = dict(data)
    return json.loads(r.stdout.strip().splitlines()[-1]), arrays


def test_sdre_loads_without_numbas_registries_and_the_same_bits_as_numbas_load(tmp_path):
    from sdre_cli.study.kernel import ensure_kernel, known_variants

    for variant in known_variants():  # the cache warm for both sides (compiled here if it is not)
        ensure_kernel((variant,))
    # numba's own load first: it also compiles, and caches, what the loops use beyond the kernel (the
    # table's solve, the dispersion) when no test before has; sdre's then loads every one of them.
    theirs, their_arrays = _load(tmp_path, "numba")
    ours, our_arrays = _load(tmp_path, "sdre")
    assert ours["refreshes_loading"] == 0
    assert theirs["refreshes_loading"] > 0  # the counter sees numba's own load (or compile) refresh it
    assert our_arrays.keys() == their_arrays.keys()
    for key in our_arrays:
        np.testing.assert_array_equal(our_arrays[key], their_arrays[key], err_msg=key)
    assert np.isfinite(our_arrays["held_values"][-2:]).all()  # the held loop's cl_ columns computed
    # A compile after the shortcut's loads refreshes the target itself, and gives the right number;
    # the loaded functions still give the same bits afterwards.
    assert ours["refreshes_compiling"] > 0
    assert ours["compiled"] == pytest.approx(ours["expected"], rel=1e-15)
    assert ours["same_after_compile"] and theirs["same_after_compile"]


SYMBOLS = r"""
import json, pickle, struct, sys

import llvmlite.binding as ll
from numba.core.registry import cpu_target
from numba.core.runtime import rtsys

from sdre_cli.core import cache_dir


class Stub:  # whatever the payload names: its bytes (the object code) are all that is read
    def __new__(cls, *a, **k):
        return object.__new__(cls)

    def __init__(self, *a, **k):
        pass

    def __setstate__(self, state):
        pass


class Skeleton(pickle.Unpickler):  # no class, function or module of the payload is imported or run
    def find_class(self, module, name):
        return Stub


def objects(payload):
    if isinstance(payload, tuple):
        if len(payload) == 3 and payload[1] == "object" and isinstance(payload[2], tuple):
            yield payload[2][0]
        else:
            for part in payload:
                yield from objects(part)


def undefined(obj):
    if obj[:4] != b"\x7fELF" or obj[4] != 2 or obj[5] != 1:
        sys.exit(3)  # not ELF64 little-endian: not this check's platform
    (shoff,) = struct.unpack_from("<Q", obj, 0x28)
    shentsize, shnum = struct.unpack_from("<HH", obj, 0x3A)
    sections = [struct.unpack_from("<IIQQQQIIQQ", obj, shoff + i * shentsize) for i in range(shnum)]
    for _, kind, _, _, offset, size, link, _, _, _ in sections:
        if kind != 2:  # SHT_SYMTAB
            continue
        strings = sections[link][4]
        for k in range(size // 24):
            name, _, _, shndx, _, _ = struct.unpack_from("<IBBHQQ", obj, offset + 24 * k)
            if shndx == 0 and name:  # SHN_UNDEF: linked against
                yield obj[strings + name : obj.index(b"\0", strings + name)].decode()


files, names = 0, set()
for path in cache_dir().rglob("*.nbc"):
    files += 1
    with open(path, "rb") as f:
        for obj in objects(Skeleton(f).load()):
            names |= set(undefined(obj))
unresolved = lambda: sorted(n for n in names if ll.address_of_symbol(n) is None)
before = unresolved()
rtsys.initialize(cpu_target.target_context)  # all that the shortcut does before numba's load
loaded = sorted(sys.modules.keys() & {"numba.cpython.hashing", "numba.np.arraymath", "numba.np.linalg"})
print(json.dumps({"files": files, "names": len(names), "before": before, "after": unresolved(), "imported": loaded}))
"""


def test_every_symbol_the_cached_code_links_against_resolves_without_the_registries(tmp_path):
    """An unresolved symbol would not fail a load (LLVM binds it to address 0): the process would die
    where the code uses it. Every undefined symbol of every cached object code of sdre resolves in a
    process that has imported sdre's core and initialised numba's runtime, as the shortcut does, and
    no more: none of numba's registries, and none of the modules a load would import."""
    from sdre_cli.study.kernel import ensure_kernel, known_variants

    for variant in known_variants():  # every variant in the cache (compiled here if it is not)
        ensure_kernel((variant,))
    r = subprocess.run(
        [sys.executable, "-c", SYMBOLS],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
        timeout=300,
    )
    if r.returncode == 3:
        pytest.skip("the cached object code is not ELF64 little-endian")
    assert r.returncode == 0, r.stderr[-3000:]
    got = json.loads(r.stdout.strip().splitlines()[-1])
    assert got["files"] >= 20 and got["names"] >= 20
    assert got["imported"] == []  # nothing registered a symbol behind the check's back
    assert any(n.startswith("NRT_") for n in got["before"])  # the check sees an unresolved symbol
    assert got["after"] == []


def _cache_of(module: str):
    """A numba ``FunctionCache`` of a function of ``module`` (not made on disk: only its class and
    function are read)."""
    from numba.core.caching import FunctionCache

    cache = FunctionCache.__new__(FunctionCache)
    cache._py_func = type("F", (), {"__module__": module})()
    return cache


class _OtherCache:
    def __init__(self, module):
        self._py_func = type("F", (), {"__module__": module})()


def test_only_sdres_functions_and_verified_numbas_take_the_shortcut():
    assert cached_load._ours(_cache_of("sdre_cli.core.engine"))
    assert not cached_load._ours(_cache_of("somebody_else.kernels"))
    assert not cached_load._ours(_cache_of("sdre_cli_fork.engine"))  # a package named alike: not ours
    assert not cached_load._ours(_OtherCache("sdre_cli.core.engine"))  # a ufunc's or cfunc's cache
    assert not cached_load._ours(object())
    assert cached_load.applies("0.68.1")
    assert not cached_load.applies("0.59.1") and not cached_load.applies("1.0.0")
