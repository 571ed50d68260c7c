"""Study configuration: YAML in, validated immutable dataclasses out.

Every error names the file and the field's path (``cases[2].r: must be > 0``);
unknown keys are errors, so a typo is never silently ignored. Rates are given
in deg/s where the key says so (``omega_deg_s``) and held in rad/s here.

Hostile input gets one line, never a traceback or a hang: the file is read
with a size limit and must be UTF-8; the YAML is composed into a node graph
whose depth, node count and alias expansion are bounded before any Python
object is built; duplicate keys are errors; every number is finite and within
physical bounds (see the ``MAX_*``/``MIN_*`` constants); every quoted value is
cut to about 80 characters (:func:`short_repr`).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import os
import re
import reprlib
import stat
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from sdre_cli.errors import ConfigError
from sdre_cli.study.registry import CONTROLLERS

# The core is imported where it is used: importing sdre_cli.core imports numba (~0.4 s), which
# neither this module's importers (the workers' start-up, --help) nor a refusal need.

DISPERSION_MODES = ("principal", "elementwise")
DEFAULT_CONTROLLER = "sdre-table"

MAX_CONFIG_BYTES = 1_000_000
"""Largest config file (bytes) that is read at all."""

MAX_YAML_NODES = 100_000
"""Most nodes of the YAML tree, counting every alias as a full copy of its anchor."""

MAX_YAML_DEPTH = 100
"""Deepest nesting of YAML collections."""

MAX_INT_DIGITS = 1000
"""Longest integer literal (characters) the YAML loader converts."""

NAME_PATTERN = re.compile(r"[A-Za-z0-9._-]{1,100}")
"""Study, case and level names: 1 to 100 ASCII letters, digits, '.', '_', '-' (and not '.' or '..').
They become path components (``case=<name>``) and file names (``tables/<case>--<controller>.parquet``)."""

MIN_MOMENT_KG_M2 = 1e-6
"""Smallest principal moment of inertia (kg m^2)."""

MAX_MOMENT_KG_M2 = 1e9
"""Largest principal moment of inertia (kg m^2); also bounds every entry of the tensor."""

MAX_ALTITUDE_KM = 1e6
"""Highest orbit altitude (km)."""

MIN_HORIZON_S = 1e-3
"""Shortest horizon (s)."""

MAX_HORIZON_S = 1e12
"""Longest horizon (s); what a run's samples cost is judged by :mod:`sdre_cli.study.resources`."""

MAX_SAMPLES_PER_RUN = 10**12
"""Most output samples per run (``horizon_s / output_step_s``) a config may ask for at all."""

MIN_RTOL = 1e-14
"""Smallest relative tolerance: below about 50 ulp the step-size control cannot meet it."""

MIN_ATOL = 1e-20
"""Smallest absolute tolerance (in the state's units)."""

MAX_ATOL = 1.0
"""Largest absolute tolerance (in the state's units)."""

MAX_STEPS = 100_000_000
"""Largest ``simulation.max_steps`` (integrator steps, accepted plus rejected)."""

MAX_OMEGA_LIMIT_RAD_S = 1e3
"""Largest ``simulation.omega_limit_rad_s`` (rad/s)."""

MIN_WEIGHT = 1e-12
"""Smallest weight ``q1``, ``q2``, ``r``."""

MAX_WEIGHT = 1e12
"""Largest weight ``q1``, ``q2``, ``r``."""

MAX_RUNS = 2**31 - 2
"""Largest ``montecarlo.runs``: run numbers ``0..runs`` are stored as int32. Whether a study of that
size fits the machine is judged by :mod:`sdre_cli.study.resources`."""

MAX_BATCH_SIZE = 2**31 - 1
"""Largest ``montecarlo.batch_size`` (runs)."""

MAX_SEED = 2**128 - 1
"""Largest master seed: 128 bits, the entropy of a :class:`numpy.random.SeedSequence`."""

MAX_TORQUE_LIMIT_NM = 1e6
"""Largest ``actuator.torque_limit_Nm`` entry (N m)."""

MAX_INITIAL_ANGLE_DEG = 180.0
"""Largest ``levels[i].initial_angle_deg`` (deg): a principal angle beyond 180 deg is the same
attitude as a smaller one about the opposite axis."""

MAX_SWEEP_LEVELS = 1000
"""Most levels a ``montecarlo.sweep`` may generate."""


@dataclass(frozen=True)
class Case:
    """A weight case of Table 1: ``Q = diag(q1 I3, q2 I3)``, ``R = r I3`` (paper eq. 26).

    ``controller`` is the case's controller (one of
    :data:`sdre_cli.study.simulate.CONTROLLERS`), or None for the default,
    ``sdre-table``; only a set value enters the normalized config and its hash.
    """

    name: str
    q1: float
    q2: float
    r: float
    controller: str | None = None

    @property
    def controller_name(self) -> str:
        """The controller this case runs with."""
        return self.controller or DEFAULT_CONTROLLER


@dataclass(frozen=True)
class ControllerSpec:
    """One entry of the top-level ``controllers:`` list: every case runs with each entry.

    Attributes
    ----------
    name : str
        The entry's label: the ``controller`` column of its runs, its trajectory partition
        ``controller=<name>`` and its table file ``tables/<case>--<name>.parquet``.
    kind : str
        The controller (one of :data:`sdre_cli.study.simulate.CONTROLLERS`). A plain name
        entry (``- lqr``) has ``kind == name``.
    breakpoints : tuple of 6 ndarrays, optional
        A ``sdre-table`` entry's own grid (omega in rad/s); None: the study's ``breakpoints``.
    """

    name: str
    kind: str
    breakpoints: tuple[np.ndarray, ...] | None = None

    @property
    def uses_table(self) -> bool:
        """True when this controller interpolates a gain table (it has a table file)."""
        return self.kind == DEFAULT_CONTROLLER


@dataclass(frozen=True)
class Level:
    """A named inertia-uncertainty level (see :mod:`sdre_cli.study.dispersion`).

    Attributes
    ----------
    percent : float
        ``p`` in percent: moments (or entries) scale by ``1 + U(-p, p)/100``.
    axis_angle_deg : float
        ``a`` (deg): principal axes rotate by ``U(0, a)`` (``principal`` mode only).
    initial_angle_deg : float, optional
        ``b`` (deg): the initial attitude is rotated by a principal angle ``U(0, b)`` about an
        axis uniform on the unit sphere. None: no attitude dispersion.
    initial_rate_deg_s : float, optional
        ``r`` (deg/s): each axis of the initial ``omega_e`` is offset by ``U(-r, r)``. None: none.

    Only the set optional values enter the normalized config and its hash.
    """

    name: str
    mode: str
    percent: float
    axis_angle_deg: float
    initial_angle_deg: float | None = None
    initial_rate_deg_s: float | None = None

    @property
    def has_initial_dispersion(self) -> bool:
        """Whether the level disperses the initial attitude or rate (see :mod:`sdre_cli.study.dispersion`)."""
        return bool(self.initial_angle_deg) or bool(self.initial_rate_deg_s)


@dataclass(frozen=True)
class Simulation:
    """Horizon, output step (s) and integrator settings."""

    horizon_s: float
    output_step_s: float
    rtol: float = 1e-7
    atol_sigma: float = 1e-9
    atol_omega_rad_s: float = 1e-11
    max_steps: int = 200_000
    omega_limit_rad_s: float = 10.0
    control_period_s: float | None = None
    """Sampled controller period (s), zero-order hold; None: continuous. Hashed only when set."""

    @property
    def n_samples(self) -> int:
        """Number of samples :meth:`output_times` returns, computed without allocating them.

        Capped at ``2**62`` when ``horizon_s / output_step_s`` is not even finite; a loaded
        config never gets near (:data:`MAX_SAMPLES_PER_RUN`).
        """
        n = self._n_steps()
        if n is None:
            return 2**62
        return n + 1 + (1 if self.horizon_s - self.output_step_s * n > 1e-9 * self.horizon_s else 0)

    def _n_steps(self) -> int | None:
        """Whole output steps within the horizon, or None when the ratio is not finite."""
        ratio = self.horizon_s / self.output_step_s + 1e-9
        if not ratio < 2.0**62:
            return None
        return int(math.floor(ratio))

    def output_times(self) -> np.ndarray:
        """Sample times ``0, dt, 2 dt, ...`` up to the horizon, which is always the last (s).

        Allocates :attr:`n_samples` floats: check that figure first
        (:func:`sdre_cli.study.resources.check_resources`) for a config that did not come from
        :func:`load_config`. A fresh copy of times computed once per config.
        """
        return _output_times(self).copy()


@functools.lru_cache(maxsize=8)
def _output_times(sim: Simulation) -> np.ndarray:
    # Cached here, not on the instance: vars(simulation) is the config's hashed document.
    n = sim._n_steps()
    if n is None:
        raise ConfigError(f"simulation: horizon_s / output_step_s = {sim.horizon_s / sim.output_step_s:g} samples")
    t = sim.output_step_s * np.arange(n + 1, dtype=float)
    if sim.horizon_s - t[-1] > 1e-9 * sim.horizon_s:
        t = np.append(t, sim.horizon_s)
    t.flags.writeable = False
    return t


@dataclass(frozen=True)
class Requirements:
    """Pass/fail requirements of a run.

    ``final_angle_max_deg`` (deg), when set, also requires ``final_angle_deg <= final_angle_max_deg``;
    None: no final-pointing requirement (and it is not hashed).
    """

    torque_limit_Nm: float = 0.02
    settle_threshold_deg: float = 1.0
    settling_time_max_s: float = 1000.0
    final_angle_max_deg: float | None = None


@dataclass(frozen=True)
class MonteCarlo:
    """Perturbed-inertia study: ``runs`` per scenario, from one master ``seed``.

    ``sweep`` is the normalized ``montecarlo.sweep`` mapping when the levels were generated
    by a robustness sweep (:func:`sweep_levels`), else None. ``trajectories`` (``N``): runs
    ``0 .. N - 1`` of each scenario keep their trajectories, None: all of them;
    ``trajectory_step_s``: their sample step (s), None: the output step.
    """

    runs: int
    seed: int
    levels: tuple[Level, ...]
    batch_size: int = 100
    sweep: dict | None = None
    trajectories: int | None = None
    trajectory_step_s: float | None = None


@dataclass(frozen=True)
class StudyConfig:
    """A whole study, as read from one YAML file.

    Attributes
    ----------
    inertia : ndarray, shape (3, 3)
        Nominal inertia (kg m^2), paper eq. 11 layout.
    altitude_km : float
        Circular-orbit altitude (km).
    sigma0 : ndarray, shape (3,)
        Initial MRP relative to the orbit frame.
    omega0_rad_s : ndarray, shape (3,)
        Initial ``omega_e`` (rad/s).
    breakpoints : tuple of 6 ndarrays
        Gain-table grid in the order of :data:`~sdre_cli.core.gain_table.AXES` (omega in rad/s).
    torque_limit_Nm : ndarray, shape (3,), optional
        Actuator limit per body axis (N m), ``actuator.torque_limit_Nm``; the applied torque is
        clipped to it. None: no limit.
    gravity_gradient : bool
        ``environment.gravity_gradient``: the truth plant feels the gravity-gradient torque.
    """

    name: str
    inertia: np.ndarray
    altitude_km: float
    sigma0: np.ndarray
    omega0_rad_s: np.ndarray
    breakpoints: tuple[np.ndarray, ...]
    cases: tuple[Case, ...]
    simulation: Simulation
    requirements: Requirements
    montecarlo: MonteCarlo | None
    torque_limit_Nm: np.ndarray | None = None
    gravity_gradient: bool = False
    controllers: tuple[ControllerSpec, ...] | None = None
    source: str = ""
    normalized: dict = field(default_factory=dict, repr=False, compare=False)
    document: Any = field(default=None, repr=False, compare=False)
    """The parsed YAML document the config was built from (plain JSON types): stored with a study
    so that ``sdre rerun`` can rebuild any run from the study alone."""

    @property
    def mean_motion_rad_s(self) -> float:
        """Orbit mean motion ``n`` (rad/s)."""
        from sdre_cli.core.orbit import MU_EARTH_M3_S2, R_EARTH_M, mean_motion

        return mean_motion(self.altitude_km * 1e3, MU_EARTH_M3_S2, R_EARTH_M)

    @property
    def config_hash(self) -> str:
        """SHA-256 (hex, 16 digits) of the normalized config: any change of any value changes it."""
        return stable_hash(self.normalized)

    def case(self, name: str) -> Case:
        """The case called ``name``."""
        for c in self.cases:
            if c.name == name:
                return c
        known = _cut(", ".join(c.name for c in self.cases), 150)
        raise ConfigError(f"{self.source}: no case named {short_repr(name)}; known: {known}")

    def case_controllers(self, case: Case) -> tuple[ControllerSpec, ...]:
        """The controllers ``case`` runs with: the top-level ``controllers`` list when given,
        else the case's own ``controller`` (default ``sdre-table``)."""
        if self.controllers is not None:
            return self.controllers
        return (ControllerSpec(case.controller_name, case.controller_name),)

    def scenario_pairs(self) -> list[tuple[Case, ControllerSpec]]:
        """Every (case, controller) of the study, in config order (cases outer)."""
        return [(case, spec) for case in self.cases for spec in self.case_controllers(case)]

    def grid(self, spec: ControllerSpec | None = None) -> tuple[np.ndarray, ...]:
        """The breakpoints of ``spec``'s gain table: its own grid, else the study's."""
        if spec is not None and spec.breakpoints is not None:
            return spec.breakpoints
        return self.breakpoints

    def table_key(self, case: Case, spec: ControllerSpec | None = None) -> str:
        """Hash of everything a gain table depends on: inertia, the case's weights, the grid."""
        return stable_hash(
            {
                "inertia_kg_m2": self.inertia.tolist(),
                "q1": case.q1,
                "q2": case.q2,
                "r": case.r,
                "breakpoints": [b.tolist() for b in self.grid(spec)],
                "solver": "laub-schur+newton/1",
            }
        )


def stable_hash(obj: Any) -> str:
    """16 hex digits of the SHA-256 of canonical JSON of ``obj``."""
    text = json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


class _ShortRepr(reprlib.Repr):
    """:mod:`reprlib` with small limits and no giant integers (``repr`` of one raises past 4300 digits)."""

    def __init__(self) -> None:
        super().__init__()
        self.maxlevel = 3
        self.maxstring = 60
        self.maxother = 60
        self.maxlong = 40
        self.maxlist = self.maxtuple = 6
        self.maxdict = self.maxset = self.maxfrozenset = 4

    def repr_int(self, x: int, level: int) -> str:
        if x.bit_length() > 128:
            return f"<integer of about {int(x.bit_length() * math.log10(2)) + 1} digits>"
        return super().repr_int(x, level)


_SHORT_REPR = _ShortRepr()
SHORT_REPR_CHARS = 80
"""Longest quoted value in an error message (characters)."""


def short_repr(value: Any, limit: int = SHORT_REPR_CHARS) -> str:
    """``repr(value)`` cut to about ``limit`` characters, on one line, in bounded time.

    Use it wherever an error message quotes a user's value: a 1 MB string, a
    400-digit integer or a list of 100,000 items gives a short, single line.
    """
    return _cut(_SHORT_REPR.repr(value), limit)


def _cut(text: str, limit: int) -> str:
    text = " ".join(str(text).splitlines())
    return text if len(text) <= limit else text[: limit - 3] + "..."


_PLAIN_KEY = re.compile(r"[A-Za-z0-9_.-]{1,60}")


def _key_text(key: Any) -> str:
    """A mapping key as a component of a field path (quoted and cut unless it is a plain name)."""
    if isinstance(key, str) and _PLAIN_KEY.fullmatch(key):
        return key
    return short_repr(key, 60)


def _join(path: str, key: Any) -> str:
    k = _key_text(key)
    return f"{path}.{k}" if path else k


class _Fields:
    """Reads one mapping of the YAML, naming every problem by its path."""

    def __init__(self, data: Any, path: str, source: str):
        self.path = path
        self.source = source
        if not isinstance(data, dict):
            self.fail(path, f"must be a mapping, got {short_repr(data)}")
        self.data = data
        self.used: set[str] = set()

    def fail(self, path: str, msg: str):
        raise ConfigError(f"{self.source}: {path or '<top>'}: {msg}")

    def sub(self, key: str) -> str:
        return _join(self.path, key)

    def get(self, key: str, default: Any = ..., required: bool = True) -> Any:
        self.used.add(key)
        if key in self.data:
            return self.data[key]
        if default is not ...:
            return default
        self.fail(self.sub(key), "is required")

    def number(
        self,
        key: str,
        default: Any = ...,
        *,
        gt: float | None = None,
        ge: float | None = None,
        lt: float | None = None,
        le: float | None = None,
    ) -> float:
        return _number(self.get(key, default), self.sub(key), self.fail, gt=gt, ge=ge, lt=lt, le=le)

    def integer(self, key: str, default: Any = ..., *, ge: int | None = None, le: int | None = None) -> int:
        value = self.get(key, default)
        path = self.sub(key)
        if isinstance(value, bool) or not isinstance(value, int):
            self.fail(path, f"must be an integer, got {short_repr(value)}")
        if ge is not None and value < ge:
            self.fail(path, f"must be >= {ge}, got {short_repr(value)}")
        if le is not None and value > le:
            self.fail(path, f"must be <= {le:_}, got {short_repr(value)}")
        return int(value)

    def string(self, key: str, default: Any = ..., choices: tuple[str, ...] | None = None) -> str:
        value = self.get(key, default)
        path = self.sub(key)
        if not isinstance(value, str) or not value.strip():
            self.fail(path, f"must be a non-empty string, got {short_repr(value)}")
        if choices is not None and value not in choices:
            self.fail(path, f"must be one of {', '.join(choices)}; got {short_repr(value)}")
        if choices is None:
            problem = name_problem(value)
            if problem is not None:
                self.fail(path, problem)
        return value

    def vector(self, key: str, length: int | None = None, default: Any = ...) -> np.ndarray:
        value = self.get(key, default)
        return _vector(value, self.sub(key), length, self.fail)

    def section(self, key: str, default: Any = ...) -> _Fields:
        return _Fields(self.get(key, default), self.sub(key), self.source)

    def done(self) -> None:
        extra = sorted(set(self.data) - self.used, key=short_repr)
        if extra:
            self.fail(self.sub(extra[0]), "unknown key")


def name_problem(name: str) -> str | None:
    """Say why ``name`` is not a safe study, case or level name, or ``None`` if it is.

    A safe name matches :data:`NAME_PATTERN` (1 to 100 ASCII letters, digits,
    ``.``, ``_``, ``-``) and is not ``.`` or ``..``: it is used as a directory
    and file name.
    """
    if not NAME_PATTERN.fullmatch(name) or name in (".", ".."):
        return f"must be 1 to 100 ASCII letters, digits, '.', '_' or '-' (and not '.' or '..'); got {short_repr(name)}"
    return None


def _number(
    value: Any,
    path: str,
    fail,
    *,
    gt: float | None = None,
    ge: float | None = None,
    lt: float | None = None,
    le: float | None = None,
) -> float:
    """``value`` as a finite float within the given bounds (checked in that order), or ``fail``."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        fail(path, f"must be a finite number, got {short_repr(value)}")
    try:
        x = float(value)
    except OverflowError:
        x = math.inf
    if not math.isfinite(x):
        fail(path, f"must be a finite number, got {short_repr(value)}")
    if gt is not None and not x > gt:
        fail(path, f"must be > {_num(gt)}, got {_num(value)}")
    if ge is not None and not x >= ge:
        fail(path, f"must be >= {_num(ge)}, got {_num(value)}")
    if lt is not None and not x < lt:
        fail(path, f"must be < {_num(lt)}, got {_num(value)}")
    if le is not None and not x <= le:
        fail(path, f"must be <= {_num(le)}, got {_num(value)}")
    return x


def _num(x: Any) -> str:
    """A number as message text that reads back as the same value, so that a refusal never
    contradicts itself ("must be <= 180, got 180"): compact where that is exact (``180``,
    ``1e-07``), else the shortest round-trip repr (``180.0001``); an integer as given (cut
    by :func:`short_repr`)."""
    if isinstance(x, (int, np.integer)) and not isinstance(x, bool):
        return short_repr(int(x))
    x = float(x)
    text = f"{x:g}"
    return text if not math.isfinite(x) or float(text) == x else repr(x)


def _vector(value: Any, path: str, length: int | None, fail) -> np.ndarray:
    if not isinstance(value, (list, tuple)):
        fail(path, f"must be a list of numbers, got {short_repr(value)}")
    out = [_number(v, f"{path}[{i}]", fail) for i, v in enumerate(value)]
    if length is not None and len(out) != length:
        fail(path, f"must have {length} entries, got {len(out)}")
    return np.array(out, dtype=float)


def _breakpoints(f: _Fields, key: str, scale: float, bound: float, what: str) -> list[np.ndarray]:
    """One list for all three axes, or a list of three lists, each within ``[-bound, bound]`` (file units)."""
    value = f.get(key)
    path = f.sub(key)
    if isinstance(value, list) and value and all(isinstance(v, list) for v in value):
        if len(value) != 3:
            f.fail(path, f"must be one list for all axes or three lists, got {len(value)} lists")
        axes = [_vector(v, f"{path}[{i}]", None, f.fail) for i, v in enumerate(value)]
        paths = [f"{path}[{i}]" for i in range(3)]
    else:
        axes = [_vector(value, path, None, f.fail)] * 3
        paths = [path] * 3
    for b, p in zip(axes, paths):
        if len(b) < 2:
            f.fail(p, f"needs at least 2 breakpoints, got {len(b)}")
        if np.any(np.abs(b) > bound):
            f.fail(p, f"must lie within +-{_num(bound)} ({what}), got {_num(b.min())} to {_num(b.max())}")
        if np.any(np.diff(b) <= 0):
            f.fail(p, "must be strictly increasing")
    return [b * scale for b in axes]


def _grid(f: _Fields, omega_limit_deg_s: float) -> tuple[np.ndarray, ...]:
    """The ``breakpoints`` section of ``f`` (the study's, or a controller entry's): six axes, omega in rad/s."""
    bp = f.section("breakpoints")
    grid = tuple(
        _breakpoints(bp, "sigma", 1.0, 1.0, "a shadow-switched MRP has |sigma_i| <= 1")
        + _breakpoints(
            bp, "omega_deg_s", math.pi / 180.0, omega_limit_deg_s * (1 + 1e-12), "simulation.omega_limit_rad_s"
        )
    )
    bp.done()
    return grid


def parse_config(data: Any, source: str = "<config>") -> StudyConfig:
    """Validate a parsed YAML document and build the :class:`StudyConfig`.

    Bounds beyond the obvious ones (each named by its constant in this module):

    - inertia: every entry within ``+-MAX_MOMENT_KG_M2`` and the principal moments
      within ``[MIN_MOMENT_KG_M2, MAX_MOMENT_KG_M2]`` = [1e-6, 1e9] kg m^2;
    - ``orbit.altitude_km`` within (0, 1e6] km;
    - ``initial_state.omega_deg_s``: ``|omega| <= simulation.omega_limit_rad_s``;
    - ``simulation.horizon_s`` within [1e-3, 1e12] s, ``horizon_s / output_step_s <= 1e12``
      samples, ``rtol`` within [1e-14, 1), ``atol_*`` within [1e-20, 1],
      ``max_steps`` within [1, 1e8], ``omega_limit_rad_s`` within (0, 1e3] rad/s;
    - sigma breakpoints within [-1, 1] (a shadow-switched MRP has ``|sigma_i| <= 1``, so a
      wider grid is never used); omega breakpoints within ``+-omega_limit_rad_s``;
    - weights ``q1``, ``q2``, ``r`` within [1e-12, 1e12];
    - ``montecarlo.runs`` within [0, 2**31 - 2] (run numbers are int32), ``batch_size``
      within [1, 2**31 - 1], ``seed`` within [0, 2**128 - 1];
    - names: see :func:`name_problem`; case names (and level names) must differ in more
      than letter case;
    - optional (each enters the normalized config only when set): ``actuator.torque_limit_Nm``
      one number or three, each within (0, 1e6] N m; ``environment.gravity_gradient`` a bool;
      ``simulation.control_period_s`` within (0, ``horizon_s``] s;
      ``requirements.final_angle_max_deg`` within (0, 180] deg;
      ``levels[i].initial_angle_deg`` within [0, 180] deg, ``levels[i].initial_rate_deg_s`` >= 0 with
      ``|omega0| + sqrt(3) r`` within ``omega_limit_rad_s``;
    - ``montecarlo.sweep`` (instead of ``levels``): ``percent`` a non-empty list of distinct values
      within [0, 100) (at most 1000), ``axis_angle_deg_per_percent`` >= 0 with
      ``max(percent) * axis_angle_deg_per_percent < 180`` deg (see :func:`sweep_levels`).

    Raises
    ------
    ConfigError
        Naming ``source`` and the field's path.
    """
    top = _Fields(data, "", source)
    name = top.string("name")

    sc = top.section("spacecraft")
    rows = sc.get("inertia_kg_m2")
    ipath = sc.sub("inertia_kg_m2")
    if not isinstance(rows, list) or len(rows) != 3:
        sc.fail(ipath, "must be a 3x3 matrix (three rows of three numbers)")
    inertia = np.array([_vector(r, f"{ipath}[{i}]", 3, sc.fail) for i, r in enumerate(rows)])
    for (i, j), v in np.ndenumerate(inertia):
        if abs(v) > MAX_MOMENT_KG_M2:
            sc.fail(f"{ipath}[{i}][{j}]", f"must lie within +-{_num(MAX_MOMENT_KG_M2)} kg m^2, got {_num(v)}")
    from sdre_cli.core.inertia import inertia_problem

    problem = inertia_problem(inertia)
    if problem is not None:
        sc.fail(ipath, problem)
    moments = np.linalg.eigvalsh(inertia)
    if moments[0] < MIN_MOMENT_KG_M2 or moments[2] > MAX_MOMENT_KG_M2:
        sc.fail(
            ipath,
            f"principal moments must lie within [{_num(MIN_MOMENT_KG_M2)}, {_num(MAX_MOMENT_KG_M2)}] kg m^2, "
            f"got {_num(moments[0])} to {_num(moments[2])}",
        )
    sc.done()

    orbit = top.section("orbit")
    altitude_km = orbit.number("altitude_km", gt=0.0, le=MAX_ALTITUDE_KM)
    orbit.done()

    init = top.section("initial_state")
    sigma0 = init.vector("sigma", 3)
    omega0_deg_s = init.vector("omega_deg_s", 3, default=[0.0, 0.0, 0.0])
    omega0 = np.radians(omega0_deg_s)
    init.done()

    sim = top.section("simulation")
    simulation = Simulation(
        horizon_s=sim.number("horizon_s", gt=0.0, ge=MIN_HORIZON_S, le=MAX_HORIZON_S),
        output_step_s=sim.number("output_step_s", gt=0.0),
        rtol=sim.number("rtol", Simulation.rtol, gt=0.0, ge=MIN_RTOL, lt=1.0),
        atol_sigma=sim.number("atol_sigma", Simulation.atol_sigma, gt=0.0, ge=MIN_ATOL, le=MAX_ATOL),
        atol_omega_rad_s=sim.number("atol_omega_rad_s", Simulation.atol_omega_rad_s, gt=0.0, ge=MIN_ATOL, le=MAX_ATOL),
        max_steps=sim.integer("max_steps", Simulation.max_steps, ge=1, le=MAX_STEPS),
        omega_limit_rad_s=sim.number(
            "omega_limit_rad_s", Simulation.omega_limit_rad_s, gt=0.0, le=MAX_OMEGA_LIMIT_RAD_S
        ),
        control_period_s=sim.number("control_period_s", gt=0.0) if "control_period_s" in sim.data else None,
    )
    if simulation.output_step_s > simulation.horizon_s:
        sim.fail(sim.sub("output_step_s"), "must not be longer than simulation.horizon_s")
    if simulation.control_period_s is not None and simulation.control_period_s > simulation.horizon_s:
        sim.fail(
            sim.sub("control_period_s"),
            f"must not be longer than simulation.horizon_s ({_num(simulation.horizon_s)} s), "
            f"got {_num(simulation.control_period_s)}",
        )
    ratio = simulation.horizon_s / simulation.output_step_s
    if not ratio <= MAX_SAMPLES_PER_RUN:
        sim.fail(
            sim.sub("output_step_s"),
            f"gives {ratio:.3g} samples per run (horizon_s / output_step_s), more than {MAX_SAMPLES_PER_RUN:.0e}",
        )
    sim.done()
    omega_limit_deg_s = math.degrees(simulation.omega_limit_rad_s)
    omega0_norm = math.hypot(*omega0_deg_s)  # no overflow for huge entries
    if omega0_norm > omega_limit_deg_s:
        init.fail(
            init.sub("omega_deg_s"),
            f"|omega| = {omega0_norm:.4g} deg/s exceeds simulation.omega_limit_rad_s ({omega_limit_deg_s:.4g} deg/s)",
        )

    breakpoints = _grid(top, omega_limit_deg_s)

    raw_cases = top.get("cases")
    if not isinstance(raw_cases, list) or not raw_cases:
        top.fail("cases", "must be a non-empty list")
    cases = []
    for i, rc in enumerate(raw_cases):
        c = _Fields(rc, f"cases[{i}]", source)
        w = {"gt": 0.0, "ge": MIN_WEIGHT, "le": MAX_WEIGHT}
        controller = c.string("controller", None, choices=CONTROLLERS) if "controller" in c.data else None
        cases.append(Case(c.string("name"), c.number("q1", **w), c.number("q2", **w), c.number("r", **w), controller))
        c.done()
    _unique([c.name for c in cases], "cases", top)
    controllers = None
    if "controllers" in top.data:
        controllers = _controllers(top, CONTROLLERS, omega_limit_deg_s)
        for i, case in enumerate(cases):
            if case.controller is not None:
                top.fail(
                    f"cases[{i}].controller",
                    "cannot be given beside the top-level controllers list (every case runs with each of them)",
                )

    req = top.section("requirements", default={})
    requirements = Requirements(
        torque_limit_Nm=req.number("torque_limit_Nm", Requirements.torque_limit_Nm, gt=0.0),
        settle_threshold_deg=req.number("settle_threshold_deg", Requirements.settle_threshold_deg, gt=0.0),
        settling_time_max_s=req.number("settling_time_max_s", Requirements.settling_time_max_s, gt=0.0),
        final_angle_max_deg=req.number("final_angle_max_deg", gt=0.0, le=180.0)
        if "final_angle_max_deg" in req.data
        else None,
    )
    req.done()

    torque_limit = None
    if "actuator" in top.data:
        act = top.section("actuator")
        if "torque_limit_Nm" in act.data:
            torque_limit = _torque_limit(act)
        act.done()
    gravity_gradient = False
    if "environment" in top.data:
        env = top.section("environment")
        if "gravity_gradient" in env.data:
            gravity_gradient = env.get("gravity_gradient")
            if not isinstance(gravity_gradient, bool):
                env.fail(env.sub("gravity_gradient"), f"must be true or false, got {short_repr(gravity_gradient)}")
        env.done()

    montecarlo = None
    if "montecarlo" in top.data:
        mc = top.section("montecarlo")
        seed = mc.get("seed")
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0 or seed > MAX_SEED:
            mc.fail(mc.sub("seed"), f"must be a non-negative integer below 2**128, got {short_repr(seed)}")
        sweep = None
        if "sweep" in mc.data:
            if "levels" in mc.data:
                mc.fail(mc.sub("sweep"), "cannot be given beside montecarlo.levels (the sweep generates the levels)")
            sweep = _sweep(mc.section("sweep"), omega0_deg_s, omega_limit_deg_s)
            levels = sweep_levels(sweep)
        else:
            raw_levels = mc.get("levels")
            if not isinstance(raw_levels, list) or not raw_levels:
                mc.fail(mc.sub("levels"), "must be a non-empty list")
            levels = []
            for i, rl in enumerate(raw_levels):
                lv = _Fields(rl, f"montecarlo.levels[{i}]", source)
                mode = lv.string("mode", "principal", choices=DISPERSION_MODES)
                levels.append(
                    Level(
                        name=lv.string("name"),
                        mode=mode,
                        percent=lv.number("percent", ge=0.0, lt=100.0),
                        axis_angle_deg=lv.number("axis_angle_deg", 0.0, ge=0.0, lt=180.0),
                        **_initial_dispersion(lv, omega0_deg_s, omega_limit_deg_s),
                    )
                )
                if mode == "elementwise" and levels[-1].axis_angle_deg != 0.0:
                    lv.fail(lv.sub("axis_angle_deg"), "applies only to mode 'principal'")
                lv.done()
            _unique([lv.name for lv in levels], "montecarlo.levels", top)
        montecarlo = MonteCarlo(
            runs=mc.integer("runs", ge=0, le=MAX_RUNS),
            seed=int(seed),
            levels=tuple(levels),
            batch_size=mc.integer("batch_size", MonteCarlo.batch_size, ge=1, le=MAX_BATCH_SIZE),
            sweep=sweep,
            trajectories=parse_trajectories(mc.get("trajectories"), mc.sub("trajectories"), mc.fail)
            if "trajectories" in mc.data
            else None,
            trajectory_step_s=_trajectory_step(mc, simulation) if "trajectory_step_s" in mc.data else None,
        )
        mc.done()
    top.done()

    cfg = StudyConfig(
        name=name,
        inertia=inertia,
        altitude_km=altitude_km,
        sigma0=sigma0,
        omega0_rad_s=omega0,
        breakpoints=breakpoints,
        cases=tuple(cases),
        simulation=simulation,
        requirements=requirements,
        montecarlo=montecarlo,
        torque_limit_Nm=torque_limit,
        gravity_gradient=gravity_gradient,
        controllers=controllers,
        source=source,
    )
    object.__setattr__(cfg, "normalized", _normalized(cfg))
    object.__setattr__(cfg, "document", data)
    return cfg


def _torque_limit(act: _Fields) -> np.ndarray:
    """``actuator.torque_limit_Nm``: one positive number for every axis, or three (N m), as ndarray(3)."""
    value = act.get("torque_limit_Nm")
    path = act.sub("torque_limit_Nm")
    if isinstance(value, list):
        limit = _vector(value, path, 3, act.fail)
        paths = [f"{path}[{i}]" for i in range(3)]
    else:
        limit = np.full(3, _number(value, path, act.fail))
        paths = [path] * 3
    for x, p in zip(limit, paths):
        if not x > 0.0:
            act.fail(p, f"must be > 0 N m (a positive actuator limit), got {_num(x)}")
        if x > MAX_TORQUE_LIMIT_NM:
            act.fail(p, f"must be <= {_num(MAX_TORQUE_LIMIT_NM)} N m, got {_num(x)}")
    return limit


def _initial_dispersion(f: _Fields, omega0_deg_s: np.ndarray, omega_limit_deg_s: float) -> dict[str, float]:
    """The optional ``initial_angle_deg`` (within [0, 180] deg) and ``initial_rate_deg_s`` (>= 0 deg/s)
    of a level or sweep: only those given. The largest dispersed initial rate,
    ``|omega0| + sqrt(3) r``, must stay within ``simulation.omega_limit_rad_s``."""
    out = {}
    if "initial_angle_deg" in f.data:
        out["initial_angle_deg"] = f.number("initial_angle_deg", ge=0.0, le=MAX_INITIAL_ANGLE_DEG)
    if "initial_rate_deg_s" in f.data:
        r = f.number("initial_rate_deg_s", ge=0.0)
        worst = math.hypot(*omega0_deg_s) + math.sqrt(3.0) * r
        if worst > omega_limit_deg_s:
            f.fail(
                f.sub("initial_rate_deg_s"),
                f"|omega0| + sqrt(3) r = {_num(worst)} deg/s exceeds simulation.omega_limit_rad_s "
                f"({_num(omega_limit_deg_s)} deg/s)",
            )
        out["initial_rate_deg_s"] = r
    return out


def _sweep(sw: _Fields, omega0_deg_s: np.ndarray, omega_limit_deg_s: float) -> dict:
    """``montecarlo.sweep`` validated and normalized (defaults filled in; see :func:`sweep_levels`)."""
    mode = sw.string("mode", "principal", choices=DISPERSION_MODES)
    raw = sw.get("percent")
    path = sw.sub("percent")
    if not isinstance(raw, list) or not raw:
        sw.fail(path, "must be a non-empty list of percentages")
    if len(raw) > MAX_SWEEP_LEVELS:
        sw.fail(path, f"must have at most {MAX_SWEEP_LEVELS} entries, got {len(raw)}")
    percent = [_number(v, f"{path}[{i}]", sw.fail, ge=0.0, lt=100.0) for i, v in enumerate(raw)]
    seen: dict[str, int] = {}
    for i, p in enumerate(percent):
        # The level's name seeds its random streams, so names stay f"{p:g}pct"; a percent
        # that name does not read back as (99.9999999 -> '100pct') is refused, not renamed.
        name = f"{p:g}pct"
        if float(name.removesuffix("pct")) != p:
            sw.fail(
                f"{path}[{i}]",
                f"{_num(raw[i])} would name its level {name!r}, which reads back as another percentage; "
                "give at most 6 significant digits",
            )
        if name in seen:
            sw.fail(f"{path}[{i}]", f"duplicate percentage {_num(p)} (level {name!r}, first at [{seen[name]}])")
        seen[name] = i
    per = sw.number("axis_angle_deg_per_percent", 0.0, ge=0.0)
    if mode == "elementwise" and per != 0.0:
        sw.fail(sw.sub("axis_angle_deg_per_percent"), "applies only to mode 'principal'")
    worst = max(percent) * per
    if not worst < 180.0:
        sw.fail(
            sw.sub("axis_angle_deg_per_percent"),
            f"gives an axis angle of {_num(worst)} deg at {_num(max(percent))} %; must be < 180 deg",
        )
    out = {"mode": mode, "percent": percent, "axis_angle_deg_per_percent": per}
    out.update(_initial_dispersion(sw, omega0_deg_s, omega_limit_deg_s))
    sw.done()
    return out


def parse_trajectories(value: Any, path: str, fail) -> int | None:
    """``montecarlo.trajectories`` (or ``--trajectories``): ``all`` (None), ``none`` (0) or a run count N >= 0."""
    if value == "all":
        return None
    if value == "none":
        return 0
    if isinstance(value, str):
        try:
            value = int(value.strip())
        except ValueError:
            fail(path, f"must be all, none or a number of runs N >= 0, got {short_repr(value)}")
    if isinstance(value, bool) or not isinstance(value, int) or value < 0 or value > MAX_RUNS + 1:
        fail(path, f"must be all, none or a number of runs N >= 0, got {short_repr(value)}")
    return int(value)


def _trajectory_step(mc: _Fields, simulation: Simulation) -> float:
    """``montecarlo.trajectory_step_s``: a whole multiple of ``simulation.output_step_s``."""
    step = mc.number("trajectory_step_s", gt=0.0, le=simulation.horizon_s)
    ratio = step / simulation.output_step_s
    if ratio < 1 or abs(ratio - round(ratio)) > 1e-9 * ratio:
        mc.fail(
            mc.sub("trajectory_step_s"),
            f"must be a whole multiple of simulation.output_step_s ({_num(simulation.output_step_s)} s), "
            f"got {_num(step)}",
        )
    return step


def _controllers(top: _Fields, known: tuple[str, ...], omega_limit_deg_s: float) -> tuple[ControllerSpec, ...]:
    """The top-level ``controllers`` list: names, or ``{name, kind, breakpoints}`` mappings."""
    raw = top.get("controllers")
    if not isinstance(raw, list) or not raw:
        top.fail("controllers", "must be a non-empty list of controller names or {name, kind} entries")
    specs = []
    for i, entry in enumerate(raw):
        path = f"controllers[{i}]"
        if isinstance(entry, str):
            if entry not in known:
                top.fail(path, f"unknown controller {short_repr(entry)}; known: {', '.join(known)}")
            specs.append(ControllerSpec(entry, entry))
            continue
        f = _Fields(entry, path, top.source)
        name = f.string("name")
        kind = f.string("kind", name if name in known else ..., choices=known)
        grid = None
        if "breakpoints" in f.data:
            if kind != DEFAULT_CONTROLLER:
                f.fail(f.sub("breakpoints"), f"applies only to kind {DEFAULT_CONTROLLER!r}, not {kind!r}")
            grid = _grid(f, omega_limit_deg_s)
        f.done()
        specs.append(ControllerSpec(name, kind, grid))
    names = [s.name for s in specs]
    for i, n in enumerate(names):
        if n in names[:i]:
            top.fail(f"controllers[{i}]", f"duplicate controller {short_repr(n)}")
    _unique(names, "controllers", top)
    for i, n in enumerate(names):
        if "--" in n:
            top.fail(
                f"controllers[{i}]",
                f"name {short_repr(n)} must not contain '--' (it separates case and controller in file names)",
            )
    return tuple(specs)


def sweep_levels(sweep: dict) -> tuple[Level, ...]:
    """The levels of a robustness sweep (a normalized ``montecarlo.sweep`` mapping).

    One level per entry of ``percent``, in order: named ``f"{percent:g}pct"`` (``0pct``,
    ``5pct``, ...), with ``axis_angle_deg = percent * axis_angle_deg_per_percent`` (deg), the
    sweep's ``mode`` and its optional ``initial_angle_deg`` / ``initial_rate_deg_s``.
    """
    extra = {k: float(sweep[k]) for k in ("initial_angle_deg", "initial_rate_deg_s") if k in sweep}
    per = float(sweep.get("axis_angle_deg_per_percent", 0.0))
    mode = sweep.get("mode", "principal")
    return tuple(
        Level(name=f"{float(p):g}pct", mode=mode, percent=float(p), axis_angle_deg=float(p) * per, **extra)
        for p in sweep["percent"]
    )


def config_levels(config: dict) -> list[dict]:
    """The levels of a normalized config (as stored in a study's provenance), as plain mappings.

    A sweep's levels are derived from ``montecarlo.sweep`` (:func:`sweep_levels`); otherwise
    they are ``montecarlo.levels`` as stored. ``[]`` without a montecarlo section.
    """
    mc = config.get("montecarlo") or {}
    if mc.get("sweep"):
        return [_level_dict(lv) for lv in sweep_levels(mc["sweep"])]
    return list(mc.get("levels", []))


def _level_dict(level: Level) -> dict:
    return {k: v for k, v in vars(level).items() if v is not None}


def _unique(names: list[str], path: str, f: _Fields) -> None:
    """Names must differ, and differ in more than letter case (they become file names)."""
    seen: dict[str, str] = {}
    for i, n in enumerate(names):
        folded = n.lower()
        if folded in seen:
            if seen[folded] == n:
                f.fail(f"{path}[{i}].name", f"duplicate name {short_repr(n)}")
            f.fail(
                f"{path}[{i}].name",
                f"{short_repr(n)} differs from {short_repr(seen[folded])} only in letter case "
                "(their files would clash on a case-insensitive file system)",
            )
        seen[folded] = n


def _normalized(cfg: StudyConfig) -> dict:
    """Plain-JSON view of every value of the config (defaults filled in), for hashing."""
    from sdre_cli.core.gain_table import AXES

    mc = cfg.montecarlo
    out = {
        "name": cfg.name,
        "inertia_kg_m2": cfg.inertia.tolist(),
        "altitude_km": cfg.altitude_km,
        "sigma0": cfg.sigma0.tolist(),
        "omega0_rad_s": cfg.omega0_rad_s.tolist(),
        "breakpoints": {a: b.tolist() for a, b in zip(AXES, cfg.breakpoints)},
        "cases": [{k: v for k, v in vars(c).items() if not (k == "controller" and v is None)} for c in cfg.cases],
        "simulation": _set_only(vars(cfg.simulation)),
        "requirements": _set_only(vars(cfg.requirements)),
        "montecarlo": None if mc is None else _normalized_montecarlo(mc),
    }
    # Optional sections enter only when set, so configs without them keep their hashes.
    if cfg.torque_limit_Nm is not None:
        out["actuator"] = {"torque_limit_Nm": np.asarray(cfg.torque_limit_Nm, dtype=float).tolist()}
    if cfg.gravity_gradient:
        out["environment"] = {"gravity_gradient": True}
    if cfg.controllers is not None:
        out["controllers"] = [
            {"name": c.name, "kind": c.kind}
            | ({} if c.breakpoints is None else {"breakpoints": {a: b.tolist() for a, b in zip(AXES, c.breakpoints)}})
            for c in cfg.controllers
        ]
    return out


def _set_only(d: dict) -> dict:
    """``d`` without its optional entries that are unset (None)."""
    return {k: v for k, v in d.items() if v is not None}


def _normalized_montecarlo(mc: MonteCarlo) -> dict:
    out = {"runs": mc.runs, "seed": mc.seed, "batch_size": mc.batch_size}
    # Only when set, so configs without them keep their hashes.
    if mc.trajectories is not None:
        out["trajectories"] = mc.trajectories
    if mc.trajectory_step_s is not None:
        out["trajectory_step_s"] = mc.trajectory_step_s
    if mc.sweep is not None:
        out["sweep"] = dict(mc.sweep)  # the levels are derived from it (sweep_levels)
    else:
        out["levels"] = [_level_dict(lv) for lv in mc.levels]
    return out


_BAD_VALUE_ERRORS = (ValueError, TypeError, ArithmeticError, AttributeError, LookupError)
"""What PyYAML's safe constructors raise on a malformed value besides :class:`yaml.YAMLError`
(``!!int zz``: ValueError, ``!!timestamp x``: AttributeError, ``2001-13-45``: ValueError)."""

_TOO_DEEP = f"nested more than {MAX_YAML_DEPTH} levels deep"

_FLOAT_WITHOUT_DOT = re.compile(r"^[-+]?[0-9][0-9_]*(?:\.[0-9_]*)?[eE][-+]?[0-9]+$")
"""YAML 1.2 floats that YAML 1.1 (PyYAML) reads as strings: ``1e-7``, ``2E5``, ``1.0e300``."""


try:  # libyaml's event parser (with this module's Python composer) is ten times faster
    from yaml._yaml import CParser as _CParser
except ImportError:  # pragma: no cover - PyYAML without libyaml
    _CParser = None

_PARSER_BASES = (_CParser,) if _CParser is not None else (yaml.reader.Reader, yaml.scanner.Scanner, yaml.parser.Parser)


class _Loader(yaml.composer.Composer, *_PARSER_BASES, yaml.constructor.SafeConstructor, yaml.resolver.Resolver):
    """A bounded safe YAML loader: libyaml's (or PyYAML's) event parser, PyYAML's Python
    composer, :class:`yaml.constructor.SafeConstructor`.

    Composition stops past :data:`MAX_YAML_DEPTH` levels of nesting or
    :data:`MAX_YAML_NODES` composed nodes; :meth:`check_tree` then walks the node
    graph once (each distinct node once, however many aliases point at it) to
    refuse alias expansions past :data:`MAX_YAML_NODES` nodes, recursive aliases
    and duplicate keys, before any Python object is built. Integer literals
    longer than :data:`MAX_INT_DIGITS` characters are refused, and YAML 1.2
    floats without a dot (``1e-7``) are floats.
    """

    def __init__(self, text: str, source: str):
        if _CParser is not None:
            _CParser.__init__(self, text)
        else:  # pragma: no cover
            yaml.reader.Reader.__init__(self, text)
            yaml.scanner.Scanner.__init__(self)
            yaml.parser.Parser.__init__(self)
        yaml.composer.Composer.__init__(self)
        yaml.constructor.SafeConstructor.__init__(self)
        yaml.resolver.Resolver.__init__(self)
        self.source = source
        self._depth = 0
        self._composed = 0

    def compose_node(self, parent, index):
        self._composed += 1
        if self._composed > MAX_YAML_NODES:
            mark = self.peek_event().start_mark
            raise yaml.composer.ComposerError(None, None, f"more than {MAX_YAML_NODES} nodes", mark)
        if self._depth >= MAX_YAML_DEPTH:
            mark = self.peek_event().start_mark
            raise yaml.composer.ComposerError(None, None, _TOO_DEEP, mark)
        # The alias and anchor checks are this module's, before PyYAML's own, so the
        # sentence does not depend on the PyYAML release.
        event = self.peek_event()
        if isinstance(event, yaml.AliasEvent) and event.anchor not in self.anchors:
            raise yaml.composer.ComposerError(
                None, None, f"undefined alias *{_cut(str(event.anchor), 60)}", event.start_mark
            )
        if not isinstance(event, yaml.AliasEvent) and event.anchor is not None and event.anchor in self.anchors:
            first = self.anchors[event.anchor].start_mark.line + 1
            problem = f"duplicate anchor &{_cut(str(event.anchor), 60)} (first at line {first})"
            raise yaml.composer.ComposerError(None, None, problem, event.start_mark)
        self._depth += 1
        try:
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1

    def construct_object(self, node, deep=False):
        try:
            return super().construct_object(node, deep=deep)
        except yaml.YAMLError:
            raise
        except _BAD_VALUE_ERRORS:
            kind = _cut(str(node.tag).rsplit(":", 1)[-1], 40)
            value = f" {short_repr(node.value, 60)}" if isinstance(node, yaml.ScalarNode) else ""
            raise yaml.constructor.ConstructorError(None, None, f"not a valid {kind}{value}", node.start_mark) from None

    def construct_yaml_int(self, node):
        if len(node.value) > MAX_INT_DIGITS:
            raise yaml.constructor.ConstructorError(
                None, None, f"integer of {len(node.value)} characters (at most {MAX_INT_DIGITS})", node.start_mark
            )
        return yaml.constructor.SafeConstructor.construct_yaml_int(self, node)

    def fail(self, path: str, msg: str):
        raise ConfigError(f"{self.source}: {path or '<top>'}: {msg}")

    def check_tree(self, root: yaml.Node) -> None:
        """Refuse alias expansion past :data:`MAX_YAML_NODES`, recursive aliases and duplicate keys.

        Iterative depth-first walk with one count per distinct node, so its
        cost is linear in the size of the file whatever the aliases expand to.
        """
        counts: dict[int, int] = {}
        open_nodes: set[int] = set()
        stack: list[tuple[yaml.Node, str, bool]] = [(root, "", False)]
        while stack:
            node, path, closing = stack.pop()
            nid = id(node)
            if closing:
                open_nodes.discard(nid)
                total = 1 + sum(counts[id(c)] for _, c in _children(node, path))
                if total > MAX_YAML_NODES:
                    self.fail(path, f"YAML aliases expand this value to more than {MAX_YAML_NODES} nodes")
                counts[nid] = total
                continue
            if nid in counts:
                continue
            open_nodes.add(nid)
            stack.append((node, path, True))
            if isinstance(node, yaml.MappingNode):
                self._check_keys(node, path)
            for child_path, child in reversed(_children(node, path)):  # reversed: visit in file order
                if id(child) in open_nodes:
                    self.fail(child_path, "recursive YAML alias (a value that contains itself)")
                if id(child) not in counts:
                    stack.append((child, child_path, False))

    def _check_keys(self, node: yaml.MappingNode, path: str) -> None:
        seen: dict[Any, yaml.Node] = {}
        for key_node, _ in node.value:
            if not isinstance(key_node, yaml.ScalarNode) or key_node.tag == "tag:yaml.org,2002:merge":
                continue
            key = self.construct_object(key_node, deep=True)
            try:
                first = seen.setdefault(key, key_node)
            except TypeError:  # unhashable: the constructor reports it
                continue
            if first is not key_node:
                self.fail(
                    _join(path, key),
                    f"duplicate key at {_where(key_node.start_mark)} (first at {_where(first.start_mark)})",
                )


_Loader.add_constructor("tag:yaml.org,2002:int", _Loader.construct_yaml_int)
_Loader.add_implicit_resolver("tag:yaml.org,2002:float", _FLOAT_WITHOUT_DOT, list("-+0123456789"))


def _where(mark) -> str:
    return f"line {mark.line + 1}, column {mark.column + 1}"


def _children(node: yaml.Node, path: str):
    """``(path, child)`` of every child node (mapping keys share the mapping's path)."""
    if isinstance(node, yaml.SequenceNode):
        return [(f"{path}[{i}]", c) for i, c in enumerate(node.value)]
    if isinstance(node, yaml.MappingNode):
        out = []
        for k, v in node.value:
            out.append((path, k))
            key = k.value if isinstance(k, yaml.ScalarNode) else "?"
            out.append((_join(path, key), v))
        return out
    return []


def parse_yaml(text: str, source: str = "<config>") -> Any:
    """Parse one YAML document within the limits of this module (see :class:`_Loader`).

    Raises
    ------
    ConfigError
        ``<source>: not valid YAML at line L, column C: <problem>``, or naming the
        field path of an alias bomb, a recursive alias or a duplicate key.
    """
    loader = None
    try:
        loader = _Loader(text, source)  # PyYAML's reader checks the characters here
        node = loader.get_single_node()
        if node is None:
            return None
        loader.check_tree(node)
        return loader.construct_document(node)
    except yaml.reader.ReaderError as exc:
        # libyaml counts the position in bytes of UTF-8, PyYAML in characters.
        before = text.encode("utf-8", "surrogatepass")[: exc.position] if _CParser is not None else text[: exc.position]
        line = before.count(b"\n" if _CParser is not None else "\n") + 1
        raise ConfigError(
            f"{source}: not valid YAML at line {line}: unacceptable character #x{exc.character:04x}"
        ) from None
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        problem = exc.problem or exc.context or "malformed"
        if isinstance(exc, yaml.scanner.ScannerError) and "nesting depth" in (exc.problem or ""):
            # libyaml >= 0.2.6 (PyYAML >= 6.0.5) scans ahead and stops at its own limit of
            # 1000 levels, before the composer's check of MAX_YAML_DEPTH sees the nodes:
            # past 1000 levels the file is past ours too, so it gets this module's sentence.
            problem = _TOO_DEEP
        elif exc.problem and exc.context:
            started = f" at line {exc.context_mark.line + 1}" if exc.context_mark else ""
            problem = f"{exc.problem} ({exc.context}{started})"
        raise ConfigError(f"{source}: not valid YAML{where}: {_cut(problem, 150)}") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{source}: not valid YAML: {_cut(str(exc), 150)}") from None
    except RecursionError:
        raise ConfigError(f"{source}: not valid YAML: nested too deeply") from None
    except _BAD_VALUE_ERRORS as exc:
        raise ConfigError(f"{source}: not valid YAML: bad value: {_cut(str(exc), 150)}") from None
    finally:
        if loader is not None:
            loader.dispose()


def load_config(path: str | Path) -> StudyConfig:
    """Read and validate a study config file.

    The file must be at most :data:`MAX_CONFIG_BYTES` (1 MB) of UTF-8 holding one
    YAML document within the limits of :func:`parse_yaml`.

    Raises
    ------
    ConfigError
        When the file is missing, unreadable, too large, not UTF-8, not YAML, or has
        an invalid field.
    """
    p = Path(path)
    try:
        # O_NONBLOCK: a FIFO opens at once instead of waiting for a writer, and is then
        # refused by the fstat below, as is a device, a directory or a socket.
        fd = os.open(p, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
        try:
            mode = os.fstat(fd).st_mode
            if not stat.S_ISREG(mode):
                raise ConfigError(f"{p}: config must be a regular file (or a symlink to one), not {_file_kind(mode)}")
            os.set_blocking(fd, True)
            with os.fdopen(fd, "rb", closefd=False) as fh:
                raw = fh.read(MAX_CONFIG_BYTES + 1)
        finally:
            os.close(fd)
    except FileNotFoundError:
        raise ConfigError(f"{p}: config file not found") from None
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read config file: {exc.strerror or exc}") from None
    except ValueError as exc:  # e.g. a NUL in the path
        raise ConfigError(f"{p}: cannot read config file: {_cut(str(exc), 80)}") from None
    if len(raw) > MAX_CONFIG_BYTES:
        raise ConfigError(f"{p}: config file is larger than {MAX_CONFIG_BYTES:_} bytes (1 MB); refusing to read it")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = raw.count(b"\n", 0, exc.start) + 1
        raise ConfigError(
            f"{p}: not valid UTF-8 at line {line} (byte {exc.start}: {raw[exc.start : exc.start + 1]!r})"
        ) from None
    return parse_config(parse_yaml(text, str(p)), str(p))


def _file_kind(mode: int) -> str:
    """What a non-regular file is, for a refusal."""
    kinds = [
        (stat.S_ISDIR, "a directory"),
        (stat.S_ISFIFO, "a FIFO (named pipe)"),
        (stat.S_ISCHR, "a character device"),
        (stat.S_ISBLK, "a block device"),
        (stat.S_ISSOCK, "a socket"),
    ]
    return next((what for test, what in kinds if test(mode)), "a special file")


def validate_runs(runs: Any, what: str = "--runs") -> int:
    """``runs`` (perturbed runs per scenario) as an int within [0, :data:`MAX_RUNS`].

    Raises
    ------
    ConfigError
        ``<what>: must be ...``, e.g. for ``--runs 2**70``.
    """
    if isinstance(runs, bool) or not isinstance(runs, int):
        raise ConfigError(f"{what}: must be an integer, got {short_repr(runs)}")
    if runs < 0:
        raise ConfigError(f"{what}: must be >= 0, got {short_repr(runs)}")
    if runs > MAX_RUNS:
        raise ConfigError(f"{what}: must be <= {MAX_RUNS:_} (run numbers are int32), got {short_repr(runs)}")
    return int(runs)


def with_runs(cfg: StudyConfig, runs: int) -> StudyConfig:
    """The same study with ``montecarlo.runs`` replaced (CLI ``--runs``); see :func:`with_overrides`."""
    return with_overrides(cfg, runs=runs)


def with_overrides(cfg: StudyConfig, runs: Any = None, trajectories: Any = None) -> StudyConfig:
    """The same study with the CLI's ``--runs`` and ``--trajectories`` applied (None: keep the config's).

    Raises
    ------
    ConfigError
        Naming ``--runs`` or ``--trajectories`` when the value is not valid.
    """
    if cfg.montecarlo is None:
        raise ConfigError(f"{cfg.source}: montecarlo: section is required for a Monte Carlo study")
    mc = cfg.montecarlo
    if runs is not None:
        mc = dataclasses.replace(mc, runs=validate_runs(runs, "--runs"))
    if trajectories is not None:

        def fail(path: str, msg: str):
            raise ConfigError(f"{path}: {msg}")

        mc = dataclasses.replace(mc, trajectories=parse_trajectories(trajectories, "--trajectories", fail))
    new = StudyConfig(**{**{k: getattr(cfg, k) for k in cfg.__dataclass_fields__}, "montecarlo": mc})
    object.__setattr__(new, "normalized", _normalized(new))
    return new
