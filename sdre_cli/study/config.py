"""Study configuration: YAML in, validated immutable dataclasses out.

Every error names the file and the field's path (``cases[2].r: must be > 0``);
unknown keys are errors, so a typo is never silently ignored. Rates are given
in deg/s where the key says so (``omega_deg_s``) and held in rad/s here.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from sdre_cli.core.gain_table import AXES
from sdre_cli.core.inertia import inertia_problem
from sdre_cli.core.orbit import MU_EARTH_M3_S2, R_EARTH_M, mean_motion
from sdre_cli.errors import ConfigError

DISPERSION_MODES = ("principal", "elementwise")


@dataclass(frozen=True)
class Case:
    """A weight case of Table 1: ``Q = diag(q1 I3, q2 I3)``, ``R = r I3`` (paper eq. 26)."""

    name: str
    q1: float
    q2: float
    r: float


@dataclass(frozen=True)
class Level:
    """A named inertia-uncertainty level (see :mod:`sdre_cli.study.dispersion`).

    Attributes
    ----------
    percent : float
        ``p`` in percent: moments (or entries) scale by ``1 + U(-p, p)/100``.
    axis_angle_deg : float
        ``a`` (deg): principal axes rotate by ``U(0, a)`` (``principal`` mode only).
    """

    name: str
    mode: str
    percent: float
    axis_angle_deg: float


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

    def output_times(self) -> np.ndarray:
        """Sample times ``0, dt, 2 dt, ...`` up to the horizon, which is always the last (s)."""
        n = int(math.floor(self.horizon_s / self.output_step_s + 1e-9))
        t = self.output_step_s * np.arange(n + 1, dtype=float)
        if self.horizon_s - t[-1] > 1e-9 * self.horizon_s:
            t = np.append(t, self.horizon_s)
        return t


@dataclass(frozen=True)
class Requirements:
    """Pass/fail requirements of a run."""

    torque_limit_Nm: float = 0.02
    settle_threshold_deg: float = 1.0
    settling_time_max_s: float = 1000.0


@dataclass(frozen=True)
class MonteCarlo:
    """Perturbed-inertia study: ``runs`` per scenario, from one master ``seed``."""

    runs: int
    seed: int
    levels: tuple[Level, ...]
    batch_size: int = 25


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
    source: str = ""
    normalized: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def mean_motion_rad_s(self) -> float:
        """Orbit mean motion ``n`` (rad/s)."""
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
        raise ConfigError(f"{self.source}: no case named {name!r}")

    def table_key(self, case: Case) -> str:
        """Hash of everything a case's gain table depends on: inertia, weights, grid."""
        return stable_hash(
            {
                "inertia_kg_m2": self.inertia.tolist(),
                "q1": case.q1,
                "q2": case.q2,
                "r": case.r,
                "breakpoints": [b.tolist() for b in self.breakpoints],
                "solver": "laub-schur+newton/1",
            }
        )


def stable_hash(obj: Any) -> str:
    """16 hex digits of the SHA-256 of canonical JSON of ``obj``."""
    text = json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


class _Fields:
    """Reads one mapping of the YAML, naming every problem by its path."""

    def __init__(self, data: Any, path: str, source: str):
        self.path = path
        self.source = source
        if not isinstance(data, dict):
            self.fail(path, "must be a mapping")
        self.data = data
        self.used: set[str] = set()

    def fail(self, path: str, msg: str):
        raise ConfigError(f"{self.source}: {path or '<top>'}: {msg}")

    def sub(self, key: str) -> str:
        return f"{self.path}.{key}" if self.path else key

    def get(self, key: str, default: Any = ..., required: bool = True) -> Any:
        self.used.add(key)
        if key in self.data:
            return self.data[key]
        if default is not ...:
            return default
        self.fail(self.sub(key), "is required")

    def number(
        self, key: str, default: Any = ..., *, gt: float | None = None, ge: float | None = None, lt: float | None = None
    ) -> float:
        value = self.get(key, default)
        path = self.sub(key)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            self.fail(path, f"must be a finite number, got {value!r}")
        if gt is not None and not value > gt:
            self.fail(path, f"must be > {gt:g}")
        if ge is not None and not value >= ge:
            self.fail(path, f"must be >= {ge:g}")
        if lt is not None and not value < lt:
            self.fail(path, f"must be < {lt:g}")
        return float(value)

    def integer(self, key: str, default: Any = ..., *, ge: int | None = None) -> int:
        value = self.get(key, default)
        path = self.sub(key)
        if isinstance(value, bool) or not isinstance(value, int):
            self.fail(path, f"must be an integer, got {value!r}")
        if ge is not None and value < ge:
            self.fail(path, f"must be >= {ge}")
        return int(value)

    def string(self, key: str, default: Any = ..., choices: tuple[str, ...] | None = None) -> str:
        value = self.get(key, default)
        path = self.sub(key)
        if not isinstance(value, str) or not value.strip():
            self.fail(path, f"must be a non-empty string, got {value!r}")
        if choices is not None and value not in choices:
            self.fail(path, f"must be one of {', '.join(choices)}; got {value!r}")
        if choices is None and not all(ch.isalnum() or ch in "-_." for ch in value):
            self.fail(path, f"may hold only letters, digits, '-', '_' and '.'; got {value!r}")
        return value

    def vector(self, key: str, length: int | None = None, default: Any = ...) -> np.ndarray:
        value = self.get(key, default)
        return _vector(value, self.sub(key), length, self.fail)

    def section(self, key: str, default: Any = ...) -> _Fields:
        return _Fields(self.get(key, default), self.sub(key), self.source)

    def done(self) -> None:
        extra = sorted(set(self.data) - self.used, key=str)
        if extra:
            self.fail(self.sub(str(extra[0])), "unknown key")


def _vector(value: Any, path: str, length: int | None, fail) -> np.ndarray:
    if not isinstance(value, (list, tuple)):
        fail(path, "must be a list of numbers")
    for i, v in enumerate(value):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            fail(f"{path}[{i}]", f"must be a finite number, got {v!r}")
    if length is not None and len(value) != length:
        fail(path, f"must have {length} entries, got {len(value)}")
    return np.array(value, dtype=float)


def _breakpoints(f: _Fields, key: str, scale: float) -> list[np.ndarray]:
    """One list for all three axes, or a list of three lists."""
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
        if np.any(np.diff(b) <= 0):
            f.fail(p, "must be strictly increasing")
    return [b * scale for b in axes]


def parse_config(data: Any, source: str = "<config>") -> StudyConfig:
    """Validate a parsed YAML document and build the :class:`StudyConfig`.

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
    problem = inertia_problem(inertia)
    if problem is not None:
        sc.fail(ipath, problem)
    sc.done()

    orbit = top.section("orbit")
    altitude_km = orbit.number("altitude_km", gt=0.0)
    orbit.done()

    init = top.section("initial_state")
    sigma0 = init.vector("sigma", 3)
    omega0 = np.radians(init.vector("omega_deg_s", 3, default=[0.0, 0.0, 0.0]))
    init.done()

    sim = top.section("simulation")
    simulation = Simulation(
        horizon_s=sim.number("horizon_s", gt=0.0),
        output_step_s=sim.number("output_step_s", gt=0.0),
        rtol=sim.number("rtol", Simulation.rtol, gt=0.0, lt=1.0),
        atol_sigma=sim.number("atol_sigma", Simulation.atol_sigma, gt=0.0),
        atol_omega_rad_s=sim.number("atol_omega_rad_s", Simulation.atol_omega_rad_s, gt=0.0),
        max_steps=sim.integer("max_steps", Simulation.max_steps, ge=1),
        omega_limit_rad_s=sim.number("omega_limit_rad_s", Simulation.omega_limit_rad_s, gt=0.0),
    )
    if simulation.output_step_s > simulation.horizon_s:
        sim.fail(sim.sub("output_step_s"), "must not be longer than simulation.horizon_s")
    sim.done()

    bp = top.section("breakpoints")
    breakpoints = tuple(_breakpoints(bp, "sigma", 1.0) + _breakpoints(bp, "omega_deg_s", math.pi / 180.0))
    bp.done()

    raw_cases = top.get("cases")
    if not isinstance(raw_cases, list) or not raw_cases:
        top.fail("cases", "must be a non-empty list")
    cases = []
    for i, rc in enumerate(raw_cases):
        c = _Fields(rc, f"cases[{i}]", source)
        cases.append(Case(c.string("name"), c.number("q1", gt=0.0), c.number("q2", gt=0.0), c.number("r", gt=0.0)))
        c.done()
    _unique([c.name for c in cases], "cases", top)

    req = top.section("requirements", default={})
    requirements = Requirements(
        torque_limit_Nm=req.number("torque_limit_Nm", Requirements.torque_limit_Nm, gt=0.0),
        settle_threshold_deg=req.number("settle_threshold_deg", Requirements.settle_threshold_deg, gt=0.0),
        settling_time_max_s=req.number("settling_time_max_s", Requirements.settling_time_max_s, gt=0.0),
    )
    req.done()

    montecarlo = None
    if "montecarlo" in top.data:
        mc = top.section("montecarlo")
        seed = mc.get("seed")
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            mc.fail(mc.sub("seed"), f"must be a non-negative integer, got {seed!r}")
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
                )
            )
            if mode == "elementwise" and levels[-1].axis_angle_deg != 0.0:
                lv.fail(lv.sub("axis_angle_deg"), "applies only to mode 'principal'")
            lv.done()
        _unique([lv.name for lv in levels], "montecarlo.levels", top)
        montecarlo = MonteCarlo(
            runs=mc.integer("runs", ge=0),
            seed=int(seed),
            levels=tuple(levels),
            batch_size=mc.integer("batch_size", MonteCarlo.batch_size, ge=1),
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
        source=source,
    )
    object.__setattr__(cfg, "normalized", _normalized(cfg))
    return cfg


def _unique(names: list[str], path: str, f: _Fields) -> None:
    seen = set()
    for i, n in enumerate(names):
        if n in seen:
            f.fail(f"{path}[{i}].name", f"duplicate name {n!r}")
        seen.add(n)


def _normalized(cfg: StudyConfig) -> dict:
    """Plain-JSON view of every value of the config (defaults filled in), for hashing."""
    mc = cfg.montecarlo
    return {
        "name": cfg.name,
        "inertia_kg_m2": cfg.inertia.tolist(),
        "altitude_km": cfg.altitude_km,
        "sigma0": cfg.sigma0.tolist(),
        "omega0_rad_s": cfg.omega0_rad_s.tolist(),
        "breakpoints": {a: b.tolist() for a, b in zip(AXES, cfg.breakpoints)},
        "cases": [vars(c) for c in cfg.cases],
        "simulation": vars(cfg.simulation),
        "requirements": vars(cfg.requirements),
        "montecarlo": None
        if mc is None
        else {"runs": mc.runs, "seed": mc.seed, "batch_size": mc.batch_size, "levels": [vars(lv) for lv in mc.levels]},
    }


def load_config(path: str | Path) -> StudyConfig:
    """Read and validate a study config file.

    Raises
    ------
    ConfigError
        When the file is missing, unreadable, not YAML, or has an invalid field.
    """
    p = Path(path)
    try:
        text = p.read_text()
    except FileNotFoundError:
        raise ConfigError(f"{p}: config file not found") from None
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read config file: {exc.strerror}") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise ConfigError(f"{p}: not valid YAML{where}: {problem}") from None
    return parse_config(data, str(p))


def with_runs(cfg: StudyConfig, runs: int) -> StudyConfig:
    """The same study with ``montecarlo.runs`` replaced (CLI ``--runs``)."""
    if cfg.montecarlo is None:
        raise ConfigError(f"{cfg.source}: montecarlo: section is required for a Monte Carlo study")
    mc = MonteCarlo(
        runs=runs, seed=cfg.montecarlo.seed, levels=cfg.montecarlo.levels, batch_size=cfg.montecarlo.batch_size
    )
    new = StudyConfig(**{**{k: getattr(cfg, k) for k in cfg.__dataclass_fields__}, "montecarlo": mc})
    object.__setattr__(new, "normalized", _normalized(new))
    return new
