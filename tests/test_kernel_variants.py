"""The kernel's two variants: which laws run on which, and which a study asks for.

A continuous law that is not the online SDRE is a ``PlainLaw``, a numba type of its own, whose
kernel has neither the online CARE solve nor the hold; every other law runs on the full kernel.
(That the variants give the runs' bits, and compile once per machine, is tests/test_kernel_cache.py's.)
"""

import pickle
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from numba import typeof

from sdre_cli.core.controllers import (
    ControlLaw,
    PlainLaw,
    constant_gain_law,
    gain_table_law,
    initial_law_state,
    kernel_variant,
    online_sdre_law,
    plain_law_type,
    with_actuator,
)
from sdre_cli.core.gain_table import flatten_breakpoints
from sdre_cli.study.config import load_config
from sdre_cli.study.kernel import kernel_variants
from sdre_cli.study.model import ControllerSpec

ROOT = Path(__file__).resolve().parents[1]


def _laws():
    grid = (*flatten_breakpoints((np.array([-1.0, 0.0, 1.0]),) * 6), np.ones((729, 18)))
    table = gain_table_law(np.eye(3), 0.001, 1.0, 1.0, 1.0, *grid)
    lqr = constant_gain_law(np.eye(3), 0.001, 1.0, 1.0, 1.0, np.ones((3, 6)))
    online = online_sdre_law(np.eye(3), 0.001, 1.0, 1.0, 1.0)
    return table, lqr, online


def test_the_paper_laws_are_plain_and_the_online_or_sampled_ones_full():
    table, lqr, online = _laws()
    limited = with_actuator(table, np.full(3, 0.01), None)
    held = with_actuator(lqr, None, 2.5)
    assert [kernel_variant(law) for law in (table, lqr, limited)] == ["plain"] * 3
    assert [kernel_variant(law) for law in (online, held, with_actuator(online, None, 1.0))] == ["full"] * 3
    assert type(held) is ControlLaw and held.hold_period == 2.5 and held.K.tolist() == lqr.K.tolist()
    # The class is what numba sees: a plain law has its own type, and the typed dispatch reads it.
    assert typeof(table) == typeof(lqr) != typeof(online) == typeof(held)
    assert plain_law_type(typeof(table)) and not plain_law_type(typeof(online)) and not plain_law_type(typeof(held))
    # Workers receive the packs pickled: the class survives.
    assert type(pickle.loads(pickle.dumps(table))) is PlainLaw


def test_a_plain_law_made_sampled_or_online_by_hand_is_refused():
    table, _, _ = _laws()
    assert initial_law_state(table).shape == (0,)
    for bad in (table._replace(hold_period=1.0), table._replace(kind=3)):
        with pytest.raises(ValueError, match="must be a ControlLaw, not a PlainLaw"):
            initial_law_state(bad)
    # A sampled law made continuous stays on the full kernel, which handles every law.
    held = with_actuator(table, None, 1.0)
    assert initial_law_state(held._replace(hold_period=0.0)).shape == (0,)


def test_a_study_asks_for_the_variants_its_runs_use():
    cfg = load_config(ROOT / "configs" / "paper.yaml")
    assert kernel_variants(cfg) == ("plain",)
    online = ControllerSpec("sdre-online", "sdre-online")
    lqr = ControllerSpec("lqr", "lqr")
    assert kernel_variants(replace(cfg, controllers=(lqr,))) == ("plain",)
    assert kernel_variants(replace(cfg, controllers=(lqr, online))) == ("plain", "full")
    sampled = replace(cfg, simulation=replace(cfg.simulation, control_period_s=2.0))
    assert kernel_variants(sampled) == ("full",)
