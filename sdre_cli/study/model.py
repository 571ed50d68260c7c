"""The study model: the immutable dataclasses a config becomes, and its normalized, hashed form.

Rates are held in rad/s here (the file gives deg/s where the key says so). What a config may
hold is declared in :mod:`sdre_cli.study.keys` and checked by :mod:`sdre_cli.study.config`.
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sdre_cli.errors import ConfigError
from sdre_cli.study.keys import default_of
from sdre_cli.study.quoting import cut, short_repr

# The core is imported where it is used: importing sdre_cli.core imports numba (~0.4 s), which
# neither this module's importers (the workers' start-up, --help) nor a refusal need.

DEFAULT_CONTROLLER = "sdre-table"


@dataclass(frozen=True)
class Case:
    """A weight case of Table 1: ``Q = diag(q1 I3, q2 I3)``, ``R = r I3`` (paper eq. 26).

    ``controller`` is the case's controller (one of
    :data:`sdre_cli.study.registry.CONTROLLERS`), or None for the default,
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
        The controller (one of :data:`sdre_cli.study.registry.CONTROLLERS`). A plain name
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
    # The defaults are the declared ones (sdre_cli.study.keys); the fields are the section's keys.
    rtol: float = default_of("simulation.rtol")
    atol_sigma: float = default_of("simulation.atol_sigma")
    atol_omega_rad_s: float = default_of("simulation.atol_omega_rad_s")
    max_steps: int = default_of("simulation.max_steps")
    omega_limit_rad_s: float = default_of("simulation.omega_limit_rad_s")
    control_period_s: float | None = None
    """Sampled controller period (s), zero-order hold; None: continuous. Hashed only when set."""

    @property
    def n_samples(self) -> int:
        """Number of samples :meth:`output_times` returns, computed without allocating them.

        Capped at ``2**62`` when ``horizon_s / output_step_s`` is not even finite; a loaded
        config never gets near (:data:`~sdre_cli.study.keys.MAX_SAMPLES_PER_RUN`).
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

    torque_limit_Nm: float = default_of("requirements.torque_limit_Nm")
    settle_threshold_deg: float = default_of("requirements.settle_threshold_deg")
    settling_time_max_s: float = default_of("requirements.settling_time_max_s")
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
    batch_size: int = default_of("montecarlo.batch_size")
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
    margins : str
        ``analysis.margins``: ``"all"`` stores every run's disk margins in ``runs.parquet``;
        ``"nominal"`` (the default) none there.
    poles : str
        ``analysis.poles``: ``"all"`` stores every run's ``cl_`` columns (the closed loop's slowest
        time constant and least damping); ``"none"`` (the default) leaves them null.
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
    margins: str = default_of("analysis.margins")
    poles: str = default_of("analysis.poles")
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
        known = cut(", ".join(c.name for c in self.cases), 150)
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


def normalized(cfg: StudyConfig) -> dict:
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
    analysis = {
        key: value
        for key, value in (("margins", cfg.margins), ("poles", cfg.poles))
        if value != default_of(f"analysis.{key}")
    }
    if analysis:  # only what differs from the defaults: older configs keep their hash
        out["analysis"] = analysis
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
