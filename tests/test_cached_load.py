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
    ours, our_arrays = _load(tmp_path, "sdre")
    theirs, their_arrays = _load(tmp_path, "numba")
    assert ours["refreshes_loading"] == 0
    assert theirs["refreshes_loading"] > 0  # the counter sees numba's own load refresh the target
    assert our_arrays.keys() == their_arrays.keys()
    for key in our_arrays:
        np.testing.assert_array_equal(our_arrays[key], their_arrays[key], err_msg=key)
    assert np.isfinite(our_arrays["held_values"][-2:]).all()  # the held loop's cl_ columns computed
    # A compile after the shortcut's loads refreshes the target itself, and gives the right number;
    # the loaded functions still give the same bits afterwards.
    assert ours["refreshes_compiling"] > 0
    assert ours["compiled"] == pytest.approx(ours["expected"], rel=1e-15)
    assert ours["same_after_compile"] and theirs["same_after_compile"]


class _FakeCache:
    def __init__(self, module):
        self._py_func = type("F", (), {"__module__": module})()


def test_only_sdres_functions_and_verified_numbas_take_the_shortcut():
    assert cached_load._ours(_FakeCache("sdre_cli.core.engine"))
    assert not cached_load._ours(_FakeCache("somebody_else.kernels"))
    assert not cached_load._ours(_FakeCache("sdre_cli_fork.engine"))  # a package named alike: not ours
    assert not cached_load._ours(object())
    assert cached_load.applies("0.68.1")
    assert not cached_load.applies("0.59.1") and not cached_load.applies("1.0.0")
