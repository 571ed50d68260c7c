"""The runner's packs (``study.simulate._RunPacks``): a thread passes the kernel and the linearisation
the very same objects run after run, rewriting the inertia and the initial state in place. A run must
then be the same, bit for bit, whatever ran before it on its thread, and its second run must reach the
compiled code without numba's fingerprints (what the packs are for)."""

import threading
from dataclasses import replace

import numpy as np
import pytest

from sdre_cli.study.simulate import Scenario, make_controller

SCENARIOS = {
    "plain": {},
    "saturated and held": {"torque_limit_Nm": np.array([0.02, 0.015, 0.02]), "control_period_s": 2.5},
    "gravity gradient": {"gravity_gradient": True},
    "large error": {"sigma0": np.array([0.6, -0.5, 0.4]), "omega0_rad_s": np.radians([0.3, -0.2, 0.25])},
    "short horizon": {},  # another simulation: other scratch samples
    "finer output": {},  # another simulation of as many samples: the same scratch samples, other times
}


def _scenarios(cfg) -> dict[str, Scenario]:
    base = Scenario.from_config(cfg)
    out = {name: replace(base, linearise=True, **changes) for name, changes in SCENARIOS.items()}
    out["short horizon"] = replace(out["short horizon"], simulation=replace(base.simulation, horizon_s=700.0))
    finer = replace(
        base.simulation, horizon_s=base.simulation.horizon_s / 2, output_step_s=base.simulation.output_step_s / 2
    )
    assert finer.n_samples == base.simulation.n_samples
    out["finer output"] = replace(out["finer output"], simulation=finer)
    return out


def _inertias(cfg) -> list[np.ndarray]:
    out = []
    for factors in ([1.08, 0.93, 1.02], [0.9, 1.1, 0.97]):
        S = np.diag(np.sqrt(factors))
        out.append(S @ cfg.inertia @ S)
    return out


def _fingerprint(res) -> tuple:
    arrays = tuple(None if a is None else a.tobytes() for a in (res.t, res.sigma, res.omega_e, res.tau))
    return (res.status, res.reason, res.n_steps, res.n_rejected, repr(res.metrics), repr(res.linear), arrays)


def _in_fresh_thread(fn):
    out = {}

    def run():
        try:
            out["value"] = fn()
        except BaseException as exc:  # raised again in the test's thread
            out["error"] = exc

    worker = threading.Thread(target=run)
    worker.start()
    worker.join()
    if "error" in out:
        raise out["error"]
    return out["value"]


@pytest.mark.parametrize("controller", ["sdre-table", "lqr"])
def test_a_run_is_the_same_whatever_ran_before_it_on_its_thread(paper_cfg, paper_tables, controller):
    case = paper_cfg.case("case1")
    ctl = make_controller(controller, paper_tables["case1"], paper_cfg.inertia, case)
    other = make_controller(controller, paper_tables["case3"], paper_cfg.inertia, paper_cfg.case("case3"))
    scenarios = _scenarios(paper_cfg)
    inertias = _inertias(paper_cfg)
    runs = [(name, k, keep) for name in scenarios for k in range(len(inertias)) for keep in (False, True)]
    # Each run on a thread of its own: packs, scratch samples and interpolation cells all new.
    alone = {
        r: _in_fresh_thread(lambda r=r: _fingerprint(ctl.simulate(scenarios[r[0]], inertias[r[1]], r[2]))) for r in runs
    }
    # The same runs on one thread, in another order, each after runs of other scenarios, inertias and
    # of another controller's law.
    for r in reversed(runs):
        other.simulate(scenarios["plain"], inertias[1 - r[1]], keep_trajectory=False)
        assert _fingerprint(ctl.simulate(scenarios[r[0]], inertias[r[1]], r[2])) == alone[r], r
    assert alone[("plain", 0, False)] != alone[("plain", 1, False)]  # the inertia was rewritten
    assert alone[("plain", 0, False)] != alone[("large error", 0, False)]  # and the initial state
    assert alone[("plain", 0, False)] != alone[("finer output", 0, False)]  # and the sample times


def test_a_runners_second_run_reaches_the_compiled_code_without_fingerprints(paper_cfg, paper_tables, monkeypatch):
    ctl = make_controller("sdre-table", paper_tables["case2"], paper_cfg.inertia, paper_cfg.case("case2"))
    scenario = replace(Scenario.from_config(paper_cfg), linearise=True)
    first, second = _inertias(paper_cfg)
    # A fresh thread: its first run builds the packs (and may be the process's first call of the
    # signatures), the second must reach the compiled code without a key.
    assert _in_fresh_thread(lambda: _second_run_keys(ctl, scenario, first, second, monkeypatch)) == []


def _second_run_keys(ctl, scenario, first, second, monkeypatch) -> list:
    import sdre_cli.core.jit as jit

    ctl.simulate(scenario, first, keep_trajectory=False)
    seen = []
    fingerprint = jit.compute_fingerprint
    monkeypatch.setattr(jit, "compute_fingerprint", lambda arg: seen.append(type(arg)) or fingerprint(arg))
    res = ctl.simulate(scenario, second, keep_trajectory=False)
    assert res.status == "ok" and np.isfinite(res.linear["cl_slowest_time_constant_s"])
    keys = list(seen)  # none: neither the kernel's call nor the linearisation's built a key
    ctl.simulate(scenario, second, keep_trajectory=True)  # a kept trajectory's samples are new each run
    assert np.ndarray in seen
    return keys


def test_the_linearisations_pack_reads_the_inertia_rewritten_in_place(paper_cfg, paper_tables):
    """The runner's :class:`~sdre_cli.core.linear_pack.LinearPack` holds its plant's very arrays, built
    once: after ``set_plant_inertia`` rewrites them for another spacecraft, the same pack linearises
    that spacecraft's loop, bit for bit as a pack built for it, and its buffers carry nothing over."""
    from sdre_cli.core.controllers import interp_cache
    from sdre_cli.core.engine import make_plant, set_plant_inertia
    from sdre_cli.core.linear_jit import LINEAR_OUT_SIZE, linearise_loop
    from sdre_cli.core.linear_pack import linear_pack
    from sdre_cli.study.simulate import closed_loop_packs

    ctl = make_controller("sdre-table", paper_tables["case2"], paper_cfg.inertia, paper_cfg.case("case2"))
    scenario = replace(Scenario.from_config(paper_cfg), gravity_gradient=True)
    first, second = _inertias(paper_cfg)
    law, plant = closed_loop_packs(ctl, scenario, first.copy())  # a copy: the plant holds the array given
    pack = linear_pack(plant, law, interp_cache(law))
    start = np.full((1, 3), 2e-4)  # off the equilibrium: the solve takes steps

    def linearised(p) -> np.ndarray:
        out = np.empty(LINEAR_OUT_SIZE)
        status, slowest, damping, steps = linearise_loop(p, start, out)
        assert status == 0 and steps >= 1
        return np.concatenate([out, [slowest, damping, steps]])

    before = linearised(pack)
    set_plant_inertia(plant, second)
    after = linearised(pack)
    fresh = linearised(linear_pack(make_plant(second, plant.n, plant.disturbance_kind), law, interp_cache(law)))
    np.testing.assert_array_equal(after, fresh)
    assert np.abs(after - before).max() > 1e-6  # another spacecraft: another loop
    set_plant_inertia(plant, first)
    np.testing.assert_array_equal(linearised(pack), before)


def test_the_linearisation_of_an_empty_run_starts_at_the_origin(paper_cfg, paper_tables):
    """No rows of ``sigma`` (the compiled entry does no bounds checks) start the equilibrium's solve at
    the origin: the very result of the origin given as a row."""
    from sdre_cli.core.controllers import interp_cache
    from sdre_cli.core.linear_jit import LINEAR_OUT_SIZE, linearise_loop
    from sdre_cli.core.linear_pack import linear_pack
    from sdre_cli.study.simulate import closed_loop_packs

    ctl = make_controller("sdre-table", paper_tables["case2"], paper_cfg.inertia, paper_cfg.case("case2"))
    scenario = replace(Scenario.from_config(paper_cfg), gravity_gradient=True)
    law, plant = closed_loop_packs(ctl, scenario, _inertias(paper_cfg)[0].copy())
    pack = linear_pack(plant, law, interp_cache(law))
    results = []
    for start in (np.zeros((1, 3)), np.empty((0, 3))):
        out = np.empty(LINEAR_OUT_SIZE)
        results.append(np.concatenate([out, linearise_loop(pack, start, out)]))
    assert results[0][-4] == 0 and results[0][-1] >= 1  # solved, in steps: gravity gradient moves it
    np.testing.assert_array_equal(results[1], results[0])


def test_an_online_sdre_run_is_the_same_after_another_on_its_thread(paper_cfg):
    """The online law keeps its CARE's warm start in its state: a run, and its ``cl_`` columns, must not
    depend on the spacecraft and attitudes the thread's previous run went through."""
    ctl = make_controller("sdre-online", None, paper_cfg.inertia, paper_cfg.case("case2"))
    base = Scenario.from_config(paper_cfg)
    short = replace(base.simulation, horizon_s=300.0)
    first = replace(base, linearise=True, simulation=short)
    second = replace(first, sigma0=np.array([0.3, -0.2, 0.25]), gravity_gradient=True)
    a, b = _inertias(paper_cfg)
    alone = _in_fresh_thread(lambda: _fingerprint(ctl.simulate(second, b, False)))
    ctl.simulate(first, a, keep_trajectory=False)
    after = _fingerprint(ctl.simulate(second, b, False))
    assert after == alone
    assert alone[0] == "ok" and "nan" not in alone[5]  # its columns were computed
