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

Initial-condition dispersion (optional per level, :func:`sample_initial_state`),
drawn from the same stream *after* the inertia, so the inertia samples are those
of a level without it and the draws stay paired across cases and controllers:

- ``initial_angle_deg = b``: the initial attitude is rotated by a principal angle
  ``phi ~ U(0, b)`` about an axis ``e`` uniform on the unit sphere, *in the body
  frame*: ``R(sigma_run) = R(delta) R(sigma0)`` with ``delta = e tan(phi / 4)``
  (``R`` the passive DCM ``C_bo`` of paper eq. 6), returned with ``|sigma_run| <= 1``;
- ``initial_rate_deg_s = r``: each axis of ``omega_e`` is offset by ``U(-r, r)`` deg/s.

Run 0 keeps the nominal initial state, as it keeps the nominal inertia.
"""

from __future__ import annotations

import functools
import threading
import zlib

import numpy as np
from numba import njit

from sdre_cli.core.attitude import dcm_to_mrp, mrp_to_dcm
from sdre_cli.core.inertia import is_physical, rotated_inertia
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


_PCG_MULTIPLIER = (2549297995355413924 << 64) | 4865540595714422341
_MASK128 = (1 << 128) - 1
_THREAD = threading.local()


def _uint32_words(n: int) -> list[int]:
    # numpy's _int_to_uint32_array: little-endian 32-bit words, [0] for 0.
    words = [n & 0xFFFFFFFF]
    while n > 0xFFFFFFFF:
        n >>= 32
        words.append(n & 0xFFFFFFFF)
    return words


@njit(cache=True)
def _seed_state_words(entropy: np.ndarray) -> np.ndarray:
    """``SeedSequence(entropy words).generate_state(4, uint64)``: numpy's hash (pool of 4), on
    uint32 words held in uint64s."""
    mask, shift = np.uint64(0xFFFFFFFF), np.uint64(16)
    mult_a, mix_l, mix_r = np.uint64(0x931E8875), np.uint64(0xCA01F9DD), np.uint64(0x4973F715)
    h = np.uint64(0x43B0D7E5)
    pool = np.zeros(4, np.uint64)
    n = entropy.shape[0]
    for i in range(4):
        v = (entropy[i] if i < n else np.uint64(0)) ^ h
        h = (h * mult_a) & mask
        v = (v * h) & mask
        pool[i] = v ^ (v >> shift)
    for src in range(max(4, n)):
        for dst in range(4):
            if src < 4 and src == dst:
                continue
            v = (pool[src] if src < 4 else entropy[src]) ^ h
            h = (h * mult_a) & mask
            v = (v * h) & mask
            v ^= v >> shift
            r = (mix_l * pool[dst] - mix_r * v) & mask
            pool[dst] = r ^ (r >> shift)
    hb, mult_b = np.uint64(0x8B51F9DD), np.uint64(0x58F38DED)
    out = np.zeros(4, np.uint64)
    for i in range(8):
        v = pool[i % 4] ^ hb
        hb = (hb * mult_b) & mask
        v = (v * hb) & mask
        v ^= v >> shift
        out[i // 2] |= v << np.uint64(32 * (i % 2))
    return out


def _reseeded_rng(seed: int, level_name: str, run: int) -> np.random.Generator:
    """:func:`run_rng`'s stream, bit for bit, on this thread's one PCG64, reseeded: a fifth of the
    cost (numpy's SeedSequence and PCG64 seeding take 50 us a run in Python). The generator is
    valid until the next call on the thread, so it must not leave its caller (:func:`sample_run`)."""
    bit_generator = getattr(_THREAD, "pcg64", None)
    if bit_generator is None:
        bit_generator = _THREAD.pcg64 = np.random.PCG64(0)
    entropy = _uint32_words(seed)
    entropy += [0] * (4 - len(entropy))  # numpy pads the run entropy when there is a spawn key
    entropy += _uint32_words(level_key(level_name)) + _uint32_words(run)
    w = _seed_state_words(np.array(entropy, dtype=np.uint64)).tolist()
    # PCG64's seeding: inc = (seq << 1) | 1, one step from 0, add the initial state, one step.
    inc = ((((w[2] << 64) | w[3]) << 1) | 1) & _MASK128
    state = ((((inc + ((w[0] << 64) | w[1])) & _MASK128) * _PCG_MULTIPLIER) + inc) & _MASK128
    bit_generator.state = {
        "bit_generator": "PCG64",
        "state": {"state": state, "inc": inc},
        "has_uint32": 0,
        "uinteger": 0,
    }
    return np.random.Generator(bit_generator)


@functools.lru_cache(maxsize=16)
def _principal_axes(nominal_bytes: bytes) -> tuple[np.ndarray, np.ndarray]:
    # The nominal's principal moments and axes, once per nominal rather than at every run.
    return np.linalg.eigh(np.frombuffer(nominal_bytes).reshape(3, 3))


def _draw(nominal: np.ndarray, level: Level, rng: np.random.Generator) -> np.ndarray:
    p = level.percent / 100.0
    if level.mode == "elementwise":
        f = 1.0 + rng.uniform(-p, p, size=6)
        I = nominal.copy()
        for k, (_, (i, j)) in enumerate(INERTIA_ENTRIES):
            I[i, j] = I[j, i] = nominal[i, j] * f[k]
        return I
    moments, V = _principal_axes(np.ascontiguousarray(nominal, dtype=float).tobytes())
    scaled = moments * (1.0 + rng.uniform(-p, p, size=3))
    axis = rng.normal(size=3)
    angle = np.radians(rng.uniform(0.0, level.axis_angle_deg))
    return rotated_inertia(V, scaled, axis, float(angle))


def sample_inertia(nominal: np.ndarray, level: Level, seed: int, run: int) -> tuple[np.ndarray, int]:
    """The true inertia of one run (kg m^2) and the number of redraws it needed.

    Run 0 is the nominal inertia exactly.
    """
    I, redraws, _ = sample_inertia_rng(nominal, level, seed, run)
    return I, redraws


def sample_inertia_rng(
    nominal: np.ndarray, level: Level, seed: int, run: int
) -> tuple[np.ndarray, int, np.random.Generator | None]:
    """:func:`sample_inertia` and the run's generator in its state after the inertia draws.

    Returns
    -------
    inertia : ndarray, shape (3, 3)
        The true inertia (kg m^2).
    redraws : int
        Non-physical samples drawn again.
    rng : numpy.random.Generator or None
        The run's stream after the inertia (for :func:`sample_initial_state`); None for run 0.
    """
    nominal = np.asarray(nominal, dtype=float)
    if run == 0:
        return nominal.copy(), 0, None
    rng = run_rng(seed, level.name, run)
    I, redraws = _physical_draw(nominal, level, rng)
    return I, redraws, rng


def _physical_draw(nominal: np.ndarray, level: Level, rng: np.random.Generator) -> tuple[np.ndarray, int]:
    for redraws in range(MAX_REDRAWS + 1):
        I = _draw(nominal, level, rng)
        if is_physical(I):
            return I, redraws
    raise ConfigError(f"montecarlo.levels: level {level.name!r} drew no physical inertia in {MAX_REDRAWS} tries")


def rotate_attitude(sigma0: np.ndarray, axis: np.ndarray, angle_rad: float) -> np.ndarray:
    """The attitude ``sigma0`` rotated in the body frame about the unit ``axis`` by ``angle_rad`` (rad).

    Returns the MRP (``|sigma| <= 1``) of ``R(delta) R(sigma0)``, ``delta = axis tan(angle / 4)``,
    with ``R`` the passive DCM of :func:`sdre_cli.core.attitude.mrp_to_dcm`.
    """
    delta = np.asarray(axis, dtype=float) * np.tan(angle_rad / 4.0)
    C = mrp_to_dcm(delta) @ mrp_to_dcm(np.asarray(sigma0, dtype=float))
    return dcm_to_mrp(C)


def sample_initial_state(
    sigma0: np.ndarray, omega0_rad_s: np.ndarray, level: Level, run: int, rng: np.random.Generator | None
) -> tuple[np.ndarray, np.ndarray]:
    """The initial state of one run under the level's initial-condition dispersion.

    Parameters
    ----------
    sigma0 : ndarray, shape (3,)
        Nominal initial MRP (-).
    omega0_rad_s : ndarray, shape (3,)
        Nominal initial ``omega_e`` (rad/s).
    level : Level
        Its ``initial_angle_deg`` ``b`` (deg) and ``initial_rate_deg_s`` ``r`` (deg/s); None or 0: none.
    run : int
        Run number; run 0 is nominal.
    rng : numpy.random.Generator or None
        The run's stream after its inertia draws (:func:`sample_inertia_rng`).

    Returns
    -------
    sigma : ndarray, shape (3,)
        ``sigma0`` rotated in the body frame by ``U(0, b)`` about a uniform axis (``|sigma| <= 1``),
        or ``sigma0`` itself when ``b`` is unset.
    omega : ndarray, shape (3,)
        ``omega0_rad_s`` plus ``U(-r, r)`` per axis (rad/s).

    Draw order: the axis (3 normals) and angle, then the 3 rates; each only when its bound is set.
    """
    sigma = np.array(sigma0, dtype=float)
    omega = np.array(omega0_rad_s, dtype=float)
    if run == 0 or rng is None:
        return sigma, omega
    if level.initial_angle_deg:
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        angle = np.radians(rng.uniform(0.0, level.initial_angle_deg))
        sigma = rotate_attitude(sigma, axis, angle)
    if level.initial_rate_deg_s:
        r = np.radians(level.initial_rate_deg_s)
        omega = omega + rng.uniform(-r, r, size=3)
    return sigma, omega


def sample_run(
    nominal: np.ndarray, level: Level, seed: int, run: int, sigma0: np.ndarray, omega0_rad_s: np.ndarray
) -> tuple[np.ndarray, int, np.ndarray, np.ndarray]:
    """Everything random of one run: inertia (kg m^2), redraws, initial MRP and ``omega_e`` (rad/s).

    The inertia is :func:`sample_inertia`'s, bit for bit; the initial state is
    :func:`sample_initial_state`'s from the same stream after it.
    """
    if run == 0:
        I, redraws, rng = np.array(nominal, dtype=float), 0, None
    else:
        if seed < 0:
            raise ValueError(f"seed must be non-negative, got {seed}")  # as SeedSequence says
        rng = _reseeded_rng(seed, level.name, run)
        I, redraws = _physical_draw(np.asarray(nominal, dtype=float), level, rng)
    sigma, omega = sample_initial_state(sigma0, omega0_rad_s, level, run, rng)
    return I, redraws, sigma, omega
