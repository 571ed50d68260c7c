"""The declarations of the config's keys: type, bounds, default, unit and a one-line description.

Each key is declared once, in :data:`KEYS`; from it come the checks of a loaded config
(:class:`sdre_cli.study.fields.Fields` reads a key's type, bounds and default there), the
dataclass defaults of :mod:`sdre_cli.study.model`, the README's configuration table and the
JSON Schema that ``sdre schema`` prints (:mod:`sdre_cli.study.config_schema`). A new key is one
more :class:`Key` line (and, for its value to reach a study, a field of its dataclass); rules
that tie one key to another (``output_step_s <= horizon_s``) are :mod:`sdre_cli.study.config`'s.

A key's path is dotted; ``[]`` stands for every entry of a list (``cases[].q1``).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Any

from sdre_cli.study.registry import CONTROLLERS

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


DISPERSION_MODES = ("principal", "elementwise")
"""How a level disperses the inertia (see :mod:`sdre_cli.study.dispersion`)."""


MARGIN_MODES = ("nominal", "all")
"""``analysis.margins``: the disk margins of the nominal runs only (the report computes them), or of
every run, into ``runs.parquet`` (:mod:`sdre_cli.study.margins`)."""

POLE_MODES = ("none", "all")
"""``analysis.poles``: no per-run closed-loop poles, or every run's slowest time constant and least
damping (the ``cl_`` columns, :mod:`sdre_cli.core.linear_jit`). Off by default: it adds about 30 %
to a metrics-only run and a compile of its own on a cold cache (README, Speed)."""


class _Required:
    """The default of a key that must be given."""

    def __repr__(self) -> str:
        return "REQUIRED"


class _Unset:
    """The default of an optional key without one: absent means unset (and not hashed)."""

    def __repr__(self) -> str:
        return "UNSET"


REQUIRED: Any = _Required()
UNSET: Any = _Unset()

TYPES = (
    "number",  # a finite float within the bounds
    "integer",  # an int (not a bool) within the bounds
    "name",  # a safe name (NAME_PATTERN, not '.' or '..')
    "choice",  # one of `choices`
    "boolean",
    "vector",  # `length` finite numbers
    "matrix",  # 3 rows of 3 finite numbers, each within [ge, le]
    "grid",  # breakpoints: one list (>= 2, increasing) for all axes or three, each within [ge, le]
    "torque",  # one number or three, each within the bounds
    "trajectories",  # all, none or a run count N within [ge, le]
    "percents",  # a non-empty list of at most `length` numbers within the bounds
    "section",  # a mapping of the keys below it
    "list",  # a non-empty list of mappings of the keys below it (and of `choices` names, if given)
)


@dataclass(frozen=True)
class Key:
    """One key of the config: what it holds and how it is checked.

    Attributes
    ----------
    path : str
        Dotted path; ``[]`` for every entry of a list (``montecarlo.levels[].percent``).
    type : str
        One of :data:`TYPES`.
    doc : str
        One line: what the key means.
    unit : str
        Its unit (``s``, ``deg/s``, ``kg m^2``), empty when it has none.
    default : Any
        The value when the key is absent; :data:`REQUIRED` or :data:`UNSET` (optional, no value).
    gt, ge, lt, le : float, optional
        Bounds, checked in that order (each error names its own).
    choices : tuple of str, optional
        The allowed strings of a ``choice`` (and the plain names a ``list`` may hold).
    length : int, optional
        Entries of a ``vector``; most entries of ``percents``.
    """

    path: str
    type: str
    doc: str
    unit: str = ""
    default: Any = REQUIRED
    gt: float | None = None
    ge: float | None = None
    lt: float | None = None
    le: float | None = None
    choices: tuple[str, ...] | None = None
    length: int | None = None

    @property
    def name(self) -> str:
        """The last component of the path."""
        return self.path.rsplit(".", 1)[-1].removesuffix("[]")

    @property
    def parent(self) -> str:
        """The path of the section (or list entry) that holds the key; ``""`` at the top."""
        return self.path.rpartition(".")[0]


_W = {"type": "number", "gt": 0.0, "ge": MIN_WEIGHT, "le": MAX_WEIGHT}
_OMEGA_GRID_DEG_S = math.degrees(MAX_OMEGA_LIMIT_RAD_S)


def _grid(prefix: str) -> list[Key]:
    """The two axes of a breakpoint grid under ``prefix``."""
    return [
        Key(f"{prefix}.sigma", "grid", "MRP breakpoints: one list for all three axes, or three lists", ge=-1.0, le=1.0),
        Key(
            f"{prefix}.omega_deg_s",
            "grid",
            "rate breakpoints, one list or three; within +-simulation.omega_limit_rad_s",
            "deg/s",
            ge=-_OMEGA_GRID_DEG_S,
            le=_OMEGA_GRID_DEG_S,
        ),
    ]


def _initial_dispersion(prefix: str) -> list[Key]:
    """The optional initial-condition dispersion of a level (or of a sweep's levels)."""
    return [
        Key(
            f"{prefix}.initial_angle_deg",
            "number",
            "initial attitude rotated by U(0, b) about a random axis",
            "deg",
            UNSET,
            ge=0.0,
            le=MAX_INITIAL_ANGLE_DEG,
        ),
        Key(
            f"{prefix}.initial_rate_deg_s",
            "number",
            "each axis of the initial omega_e offset by U(-r, r); |omega0| + sqrt(3) r within the rate limit",
            "deg/s",
            UNSET,
            ge=0.0,
        ),
    ]


# fmt: off
KEYS: tuple[Key, ...] = (
    Key("name", "name", "the study's name: results go to results/<name>"),
    Key("spacecraft", "section", "the spacecraft"),
    Key("spacecraft.inertia_kg_m2", "matrix", "nominal inertia (paper eq. 11 layout), symmetric positive definite",
        "kg m^2", ge=-MAX_MOMENT_KG_M2, le=MAX_MOMENT_KG_M2),
    Key("orbit", "section", "the circular orbit"),
    Key("orbit.altitude_km", "number", "circular-orbit altitude", "km", gt=0.0, le=MAX_ALTITUDE_KM),
    Key("initial_state", "section", "the nominal initial state, relative to the orbit frame"),
    Key("initial_state.sigma", "vector", "initial MRP (|sigma| > 1 is switched to its shadow set)", length=3),
    Key("initial_state.omega_deg_s", "vector", "initial omega_e; |omega| within simulation.omega_limit_rad_s", "deg/s",
        [0.0, 0.0, 0.0], length=3),
    Key("simulation", "section", "horizon, output step and integrator"),
    Key("simulation.horizon_s", "number", "simulated time of every run", "s", gt=0.0, ge=MIN_HORIZON_S,
        le=MAX_HORIZON_S),
    Key("simulation.output_step_s", "number", "output sample step; at most horizon_s", "s", gt=0.0),
    Key("simulation.rtol", "number", "integrator relative tolerance", "", 1e-7, gt=0.0, ge=MIN_RTOL, lt=1.0),
    Key("simulation.atol_sigma", "number", "integrator absolute tolerance of sigma", "", 1e-9, gt=0.0, ge=MIN_ATOL,
        le=MAX_ATOL),
    Key("simulation.atol_omega_rad_s", "number", "integrator absolute tolerance of omega", "rad/s", 1e-11, gt=0.0,
        ge=MIN_ATOL, le=MAX_ATOL),
    Key("simulation.max_steps", "integer", "most integrator steps of a run (accepted plus rejected)", "", 200_000,
        ge=1, le=MAX_STEPS),
    Key("simulation.omega_limit_rad_s", "number", "a run whose |omega| exceeds this has diverged", "rad/s", 10.0,
        gt=0.0, le=MAX_OMEGA_LIMIT_RAD_S),
    Key("simulation.control_period_s", "number", "sampled controller (zero-order hold); unset: continuous", "s",
        UNSET, gt=0.0),
    Key("breakpoints", "section", "the gain table's grid"),
    *_grid("breakpoints"),
    Key("cases", "list", "the weight cases (paper Table 1): Q = diag(q1 I3, q2 I3), R = r I3"),
    Key("cases[].name", "name", "the case's name"),
    Key("cases[].q1", doc="attitude weight", **_W),
    Key("cases[].q2", doc="rate weight", **_W),
    Key("cases[].r", doc="torque weight", **_W),
    Key("cases[].controller", "choice", "the case's controller; not beside the top-level controllers", "", UNSET,
        choices=CONTROLLERS),
    Key("controllers", "list", "every case runs with each: a controller name or a {name, kind, breakpoints} entry",
        "", UNSET, choices=CONTROLLERS),
    Key("controllers[].name", "name", "the entry's label (no '--')"),
    Key("controllers[].kind", "choice", "the controller; unset: the name, when it is one", "", UNSET,
        choices=CONTROLLERS),
    Key("controllers[].breakpoints", "section", "an sdre-table entry's own grid; unset: the study's", "", UNSET),
    *_grid("controllers[].breakpoints"),
    Key("requirements", "section", "pass/fail requirements of a run", "", {}),
    Key("requirements.torque_limit_Nm", "number", "advisory torque limit a run must respect", "N m", 0.02, gt=0.0),
    Key("requirements.settle_threshold_deg", "number", "principal angle a run settles within", "deg", 1.0, gt=0.0),
    Key("requirements.settling_time_max_s", "number", "latest settling time", "s", 1000.0, gt=0.0),
    Key("requirements.final_angle_max_deg", "number", "a run must also end within this principal angle", "deg", UNSET,
        gt=0.0, le=180.0),
    Key("actuator", "section", "the actuator", "", UNSET),
    Key("actuator.torque_limit_Nm", "torque", "applied torque clipped per axis: one number or three", "N m", UNSET,
        gt=0.0, le=MAX_TORQUE_LIMIT_NM),
    Key("environment", "section", "the truth plant's environment", "", UNSET),
    Key("environment.gravity_gradient", "boolean", "the plant (not the controller) feels the gravity gradient", "",
        False),
    Key("analysis", "section", "what a study computes beside each run's metrics", "", UNSET),
    Key("analysis.margins", "choice", "disk margins of every run into runs.parquet (all; about 0.15 s a run) or none "
        "there (nominal: the report's)", "", "nominal", choices=MARGIN_MODES),
    Key("analysis.poles", "choice", "every run's closed-loop slowest time constant and least damping into "
        "runs.parquet (all; about 4.5 % more per metrics-only run) or none", "", "none", choices=POLE_MODES),
    Key("montecarlo", "section", "the Monte Carlo study: levels or sweep", "", UNSET),
    Key("montecarlo.runs", "integer", "perturbed runs per scenario, plus the nominal run 0", "", ge=0, le=MAX_RUNS),
    Key("montecarlo.seed", "integer", "the master seed (128 bits)", "", ge=0, le=MAX_SEED),
    Key("montecarlo.batch_size", "integer", "runs per task: the unit of work and of --resume", "", 100, ge=1,
        le=MAX_BATCH_SIZE),
    Key("montecarlo.trajectories", "trajectories", "runs 0..N-1 of each scenario keep their trajectories", "", UNSET,
        ge=0, le=MAX_RUNS + 1),
    Key("montecarlo.trajectory_step_s", "number", "kept trajectories' step: a whole multiple of output_step_s", "s",
        UNSET, gt=0.0),
    Key("montecarlo.levels", "list", "the uncertainty levels; required unless sweep is given", "", UNSET),
    Key("montecarlo.levels[].name", "name", "the level's name"),
    Key("montecarlo.levels[].mode", "choice", "principal moments and axes, or every entry", "", "principal",
        choices=DISPERSION_MODES),
    Key("montecarlo.levels[].percent", "number", "moments (or entries) scale by 1 + U(-p, p)/100", "%", ge=0.0,
        lt=100.0),
    Key("montecarlo.levels[].axis_angle_deg", "number", "principal axes rotate by U(0, a) (mode principal only)",
        "deg", 0.0, ge=0.0, lt=180.0),
    *_initial_dispersion("montecarlo.levels[]"),
    Key("montecarlo.sweep", "section", "a robustness sweep instead of levels: one level per percent", "", UNSET),
    Key("montecarlo.sweep.mode", "choice", "as a level's mode", "", "principal", choices=DISPERSION_MODES),
    Key("montecarlo.sweep.percent", "percents", "distinct percentages, at most 6 significant digits", "%", ge=0.0,
        lt=100.0, length=MAX_SWEEP_LEVELS),
    Key("montecarlo.sweep.axis_angle_deg_per_percent", "number", "each level's axis_angle_deg per percent", "deg/%",
        0.0, ge=0.0),
    *_initial_dispersion("montecarlo.sweep"),
)
# fmt: on

KEY = {k.path: k for k in KEYS}
"""The declarations by path."""


def default_of(path: str) -> Any:
    """The declared default of the key at ``path`` (for a dataclass field)."""
    return KEY[path].default
