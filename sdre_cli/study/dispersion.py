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

The set's parameters (:data:`DISPERSION_COLUMNS`, the ``disp_`` columns of ``runs.parquet``).
One naming covers both modes; a column a run's level does not use is NaN:

- ``principal``: ``disp_factor_1..3``, the ``d_k`` in ``[-p, p]`` of the principal moments in
  ``numpy.linalg.eigh``'s order (ascending nominal moments), and ``disp_rot_1..3`` (rad), the
  rotation vector ``e angle`` of ``D`` (``|disp_rot| <= a``);
- ``elementwise``: ``disp_factor_Ixx ... disp_factor_Iyz``, each entry's ``d`` in ``[-p, p]``;
- ``initial_angle_deg`` set: ``disp_ic_rot_1..3`` (rad), the rotation vector ``e phi`` of the
  initial attitude's body-frame turn (``|disp_ic_rot| <= b``);
- ``initial_rate_deg_s`` set: ``disp_ic_rate_1..3`` (rad/s), the offsets of ``omega_e`` in
  ``[-r, r]`` (``r`` in rad/s).

Run 0 has every parameter its level uses at 0: the set's centre, which
:func:`inertia_from_parameters` and :func:`initial_state_from_parameters` map to the nominal
inertia and initial state exactly. A draw that needed redraws records the accepted one. These two
functions are the set's parameterisation, and the sampler builds every run through the same code
(:func:`_principal_inertia`, :func:`_entrywise_inertia`, :func:`rotate_attitude`): rebuilt from
the stored parameters, an inertia and an initial state agree with the stored ones to rounding
(the rotation vector's norm and direction, about 1e-16 relative), the elementwise inertia and
the rates exactly.
"""

from __future__ import annotations

import functools
import math
import threading
import zlib
from collections.abc import Mapping

import numpy as np
from numba import njit

from sdre_cli.core.attitude import dcm_to_mrp, mrp_to_dcm
from sdre_cli.core.inertia import is_physical, rotated_inertia
from sdre_cli.errors import ConfigError
from sdre_cli.study.config import Level

MAX_REDRAWS = 1000

INERTIA_ENTRIES = (("Ixx", (0, 0)), ("Iyy", (1, 1)), ("Izz", (2, 2)), ("Ixy", (0, 1)), ("Ixz", (0, 2)), ("Iyz", (1, 2)))
"""The six independent inertia entries and their (row, column), paper eq. 11 layout: ``Ixy`` is entry (1,2)."""

MOMENT_FACTORS = ("disp_factor_1", "disp_factor_2", "disp_factor_3")
AXIS_ROTATION = ("disp_rot_1", "disp_rot_2", "disp_rot_3")
ENTRY_FACTORS = tuple(f"disp_factor_{name}" for name, _ in INERTIA_ENTRIES)
INITIAL_ROTATION = ("disp_ic_rot_1", "disp_ic_rot_2", "disp_ic_rot_3")
INITIAL_RATE = ("disp_ic_rate_1", "disp_ic_rate_2", "disp_ic_rate_3")

DISPERSION_COLUMNS: dict[str, str] = {
    **{c: "1" for c in MOMENT_FACTORS},
    **{c: "rad" for c in AXIS_ROTATION},
    **{c: "1" for c in ENTRY_FACTORS},
    **{c: "rad" for c in INITIAL_ROTATION},
    **{c: "rad/s" for c in INITIAL_RATE},
}
"""The parameters of a run's draw and their units (see the module docstring)."""

_ANY_AXIS = np.array([1.0, 0.0, 0.0])  # the axis of a zero rotation: any, it turns by 0


def parameter_names(level: Level) -> tuple[str, ...]:
    """The ``disp_`` parameters ``level`` draws (the others of :data:`DISPERSION_COLUMNS` are NaN)."""
    names = ENTRY_FACTORS if level.mode == "elementwise" else MOMENT_FACTORS + AXIS_ROTATION
    if level.initial_angle_deg:
        names += INITIAL_ROTATION
    if level.initial_rate_deg_s:
        names += INITIAL_RATE
    return names


def run_parameters(level: Level, drawn: dict[str, float] | None) -> dict[str, float]:
    """Every :data:`DISPERSION_COLUMNS` entry of a run: its ``drawn`` parameters, 0 for the ones
    its level uses when nothing was drawn (run 0, the set's centre), NaN for the others."""
    out = dict.fromkeys(DISPERSION_COLUMNS, math.nan)
    out.update(dict.fromkeys(parameter_names(level), 0.0) if drawn is None else drawn)
    return out


def _rotation_vector(axis: np.ndarray, angle_rad: float) -> list[float]:
    # The unit axis as rotated_inertia normalises it, times the angle.
    norm = math.sqrt(axis[0] ** 2 + axis[1] ** 2 + axis[2] ** 2)
    return [float(a / norm * angle_rad) for a in axis]


def _axis_angle(rotation: np.ndarray) -> tuple[np.ndarray, float]:
    angle = math.sqrt(rotation[0] ** 2 + rotation[1] ** 2 + rotation[2] ** 2)
    return (rotation / angle if angle > 0.0 else _ANY_AXIS), angle


def _entrywise_inertia(nominal: np.ndarray, d: np.ndarray) -> np.ndarray:
    f = 1.0 + d
    I = nominal.copy()
    for k, (_, (i, j)) in enumerate(INERTIA_ENTRIES):
        I[i, j] = I[j, i] = nominal[i, j] * f[k]
    return I


def _principal_inertia(nominal: np.ndarray, d: np.ndarray, axis: np.ndarray, angle_rad: float) -> np.ndarray:
    moments, V = _principal_axes(np.ascontiguousarray(nominal, dtype=float).tobytes())
    return rotated_inertia(V, moments * (1.0 + d), axis, float(angle_rad))


def inertia_from_parameters(nominal: np.ndarray, level: Level, params: Mapping[str, float]) -> np.ndarray:
    """The inertia (kg m^2) of the point ``params`` of ``level``'s uncertainty set.

    Parameters
    ----------
    nominal : ndarray, shape (3, 3)
        Nominal inertia (kg m^2).
    level : Level
        Its ``mode`` picks the parameters: ``disp_factor_1..3`` (1) and ``disp_rot_1..3`` (rad) in
        ``principal`` mode, ``disp_factor_Ixx ... disp_factor_Iyz`` (1) in ``elementwise`` mode
        (module docstring); others in ``params`` are ignored. The bounds (``|d| <= p``,
        ``|disp_rot| <= a``) are the caller's to keep; the result may be unphysical outside them
        (:func:`sdre_cli.core.inertia.is_physical`).
    params : mapping
        ``disp_`` name -> value, e.g. a row of ``runs.parquet``.

    Returns
    -------
    ndarray, shape (3, 3)
        The nominal itself when every parameter is 0.
    """
    nominal = np.asarray(nominal, dtype=float)
    if level.mode == "elementwise":
        return _entrywise_inertia(nominal, np.array([float(params[c]) for c in ENTRY_FACTORS]))
    d = np.array([float(params[c]) for c in MOMENT_FACTORS])
    rotation = np.array([float(params[c]) for c in AXIS_ROTATION])
    if not (d.any() or rotation.any()):
        return nominal.copy()
    axis, angle = _axis_angle(rotation)
    return _principal_inertia(nominal, d, axis, angle)


def initial_state_from_parameters(
    sigma0: np.ndarray, omega0_rad_s: np.ndarray, level: Level, params: Mapping[str, float]
) -> tuple[np.ndarray, np.ndarray]:
    """The initial ``(sigma, omega_e)`` (-, rad/s) of the point ``params`` of ``level``'s
    initial-condition set: ``sigma0`` turned in the body frame by the rotation vector
    ``disp_ic_rot_1..3`` (rad; :func:`rotate_attitude`) when the level sets ``initial_angle_deg``,
    ``omega0_rad_s + disp_ic_rate_1..3`` (rad/s) when it sets ``initial_rate_deg_s``. A zero
    rotation keeps ``sigma0`` exactly."""
    sigma = np.array(sigma0, dtype=float)
    omega = np.array(omega0_rad_s, dtype=float)
    if level.initial_angle_deg:
        rotation = np.array([float(params[c]) for c in INITIAL_ROTATION])
        if rotation.any():
            sigma = rotate_attitude(sigma, *_axis_angle(rotation))
    if level.initial_rate_deg_s:
        omega = omega + np.array([float(params[c]) for c in INITIAL_RATE])
    return sigma, omega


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


def _draw(nominal: np.ndarray, level: Level, rng: np.random.Generator) -> tuple[np.ndarray, dict[str, float]]:
    # The inertia and its parameters. Principal: the drawn (unnormalised) axis goes to
    # rotated_inertia as it always did, so the stream's inertias stay bit for bit.
    p = level.percent / 100.0
    if level.mode == "elementwise":
        d = rng.uniform(-p, p, size=6)
        return _entrywise_inertia(nominal, d), dict(zip(ENTRY_FACTORS, d.tolist()))
    d = rng.uniform(-p, p, size=3)
    axis = rng.normal(size=3)
    angle = float(np.radians(rng.uniform(0.0, level.axis_angle_deg)))
    params = dict(zip(MOMENT_FACTORS, d.tolist())) | dict(zip(AXIS_ROTATION, _rotation_vector(axis, angle)))
    return _principal_inertia(nominal, d, axis, angle), params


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
    I, redraws, _ = _physical_draw(nominal, level, rng)
    return I, redraws, rng


def _physical_draw(
    nominal: np.ndarray, level: Level, rng: np.random.Generator
) -> tuple[np.ndarray, int, dict[str, float]]:
    for redraws in range(MAX_REDRAWS + 1):
        I, params = _draw(nominal, level, rng)
        if is_physical(I):
            return I, redraws, params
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
    sigma, omega, _ = _initial_draw(sigma0, omega0_rad_s, level, run, rng)
    return sigma, omega


def _initial_draw(
    sigma0: np.ndarray, omega0_rad_s: np.ndarray, level: Level, run: int, rng: np.random.Generator | None
) -> tuple[np.ndarray, np.ndarray, dict[str, float]]:
    # sample_initial_state and the parameters it drew (none for run 0).
    sigma = np.array(sigma0, dtype=float)
    omega = np.array(omega0_rad_s, dtype=float)
    params: dict[str, float] = {}
    if run == 0 or rng is None:
        return sigma, omega, params
    if level.initial_angle_deg:
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        angle = np.radians(rng.uniform(0.0, level.initial_angle_deg))
        sigma = rotate_attitude(sigma, axis, angle)
        params.update(zip(INITIAL_ROTATION, (axis * angle).tolist()))
    if level.initial_rate_deg_s:
        r = np.radians(level.initial_rate_deg_s)
        offset = rng.uniform(-r, r, size=3)
        omega = omega + offset
        params.update(zip(INITIAL_RATE, offset.tolist()))
    return sigma, omega, params


def sample_run(
    nominal: np.ndarray, level: Level, seed: int, run: int, sigma0: np.ndarray, omega0_rad_s: np.ndarray
) -> tuple[np.ndarray, int, np.ndarray, np.ndarray]:
    """Everything random of one run: inertia (kg m^2), redraws, initial MRP and ``omega_e`` (rad/s).

    The inertia is :func:`sample_inertia`'s, bit for bit; the initial state is
    :func:`sample_initial_state`'s from the same stream after it.
    """
    I, redraws, sigma, omega, _ = sample_run_parameters(nominal, level, seed, run, sigma0, omega0_rad_s)
    return I, redraws, sigma, omega


def sample_run_parameters(
    nominal: np.ndarray, level: Level, seed: int, run: int, sigma0: np.ndarray, omega0_rad_s: np.ndarray
) -> tuple[np.ndarray, int, np.ndarray, np.ndarray, dict[str, float]]:
    """:func:`sample_run` and the run's point of the set: every :data:`DISPERSION_COLUMNS` entry
    (:func:`run_parameters`), from which :func:`inertia_from_parameters` and
    :func:`initial_state_from_parameters` rebuild the inertia and the initial state."""
    if run == 0:
        I, redraws, rng, drawn = np.array(nominal, dtype=float), 0, None, None
    else:
        if seed < 0:
            raise ValueError(f"seed must be non-negative, got {seed}")  # as SeedSequence says
        rng = _reseeded_rng(seed, level.name, run)
        I, redraws, drawn = _physical_draw(np.asarray(nominal, dtype=float), level, rng)
    sigma, omega, ic = _initial_draw(sigma0, omega0_rad_s, level, run, rng)
    if drawn is not None:
        drawn |= ic
    return I, redraws, sigma, omega, run_parameters(level, drawn)
