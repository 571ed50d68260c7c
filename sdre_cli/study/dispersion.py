"""Inertia dispersions of a Monte Carlo study.

Modes (``p = percent / 100``, ``a = axis_angle_deg``):

- ``principal`` (default): with ``I = V diag(J) V'`` the nominal principal
  decomposition, draw ``d_k ~ U(-p, p)`` and scale ``J_k' = J_k (1 + d_k)``;
  draw a rotation ``D`` about an axis uniform on the unit sphere by an angle
  ``~ U(0, a)``; then ``I_t = (D V) diag(J') (D V)'``.
- ``elementwise``: each of the six independent entries
  ``Ixx Iyy Izz Ixy Ixz Iyz`` is scaled by its own ``1 + U(-p, p)``.

A sample that is not physical (see :func:`sdre_cli.core.inertia.inertia_problem`)
is drawn again; the number of redraws is recorded.

Random streams come from ``numpy.random.SeedSequence(seed, spawn_key=(level_key, run))``:
a run's inertia depends only on the master seed, the level's name and the run
index, never on the case, worker count or order of execution. Every case of a
level therefore meets the same perturbed spacecraft (paired comparison).
"""

from __future__ import annotations

import zlib

import numpy as np

from sdre_cli.core.inertia import is_physical
from sdre_cli.errors import ConfigError
from sdre_cli.study.config import Level

MAX_REDRAWS = 1000

INERTIA_ENTRIES = (("Ixx", (0, 0)), ("Iyy", (1, 1)), ("Izz", (2, 2)), ("Ixy", (0, 1)), ("Ixz", (0, 2)), ("Iyz", (1, 2)))
"""The six independent inertia entries and their (row, column), paper eq. 11 layout: ``Ixy`` is entry (1,2)."""


def level_key(level_name: str) -> int:
    """Stable integer key of a level's name, used in the seed's spawn key."""
    return zlib.crc32(level_name.encode("utf-8"))


def run_rng(seed: int, level_name: str, run: int) -> np.random.Generator:
    """The random generator of one run, keyed by (master seed, level, run)."""
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(level_key(level_name), run)))


def _axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    """Active rotation matrix about the unit ``axis`` by ``angle`` (rad), Rodrigues' formula."""
    K = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return np.eye(3) + np.sin(angle) * K + (1.0 - np.cos(angle)) * (K @ K)


def _draw(nominal: np.ndarray, level: Level, rng: np.random.Generator) -> np.ndarray:
    p = level.percent / 100.0
    if level.mode == "elementwise":
        f = 1.0 + rng.uniform(-p, p, size=6)
        I = nominal.copy()
        for k, (_, (i, j)) in enumerate(INERTIA_ENTRIES):
            I[i, j] = I[j, i] = nominal[i, j] * f[k]
        return I
    moments, V = np.linalg.eigh(nominal)
    scaled = moments * (1.0 + rng.uniform(-p, p, size=3))
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = np.radians(rng.uniform(0.0, level.axis_angle_deg))
    W = _axis_angle(axis, angle) @ V
    I = W @ np.diag(scaled) @ W.T
    return 0.5 * (I + I.T)


def sample_inertia(nominal: np.ndarray, level: Level, seed: int, run: int) -> tuple[np.ndarray, int]:
    """The true inertia of one run (kg m^2) and the number of redraws it needed.

    Run 0 is the nominal inertia exactly.
    """
    nominal = np.asarray(nominal, dtype=float)
    if run == 0:
        return nominal.copy(), 0
    rng = run_rng(seed, level.name, run)
    for redraws in range(MAX_REDRAWS + 1):
        I = _draw(nominal, level, rng)
        if is_physical(I):
            return I, redraws
    raise ConfigError(f"montecarlo.levels: level {level.name!r} drew no physical inertia in {MAX_REDRAWS} tries")
