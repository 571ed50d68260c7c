"""Study configuration: YAML in, validated immutable dataclasses out. The public entry.

Every error names the file and the field's path (``cases[2].r: must be > 0``);
unknown keys are errors, so a typo is never silently ignored. Rates are given
in deg/s where the key says so (``omega_deg_s``) and held in rad/s.

The file is read by :mod:`sdre_cli.study.yaml_reader` (bounded size, nodes, depth; strict
UTF-8; no duplicate keys), its keys are declared in :mod:`sdre_cli.study.keys` (types, bounds,
defaults, units), and it becomes the dataclasses of :mod:`sdre_cli.study.model`. This module
checks what the declarations cannot say alone (one key against another, the inertia's
physics, the grids) and builds the model; every quoted value is cut to about 80 characters
(:func:`~sdre_cli.study.quoting.short_repr`).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import numpy as np

from sdre_cli.errors import ConfigError
from sdre_cli.study.fields import Fields, name_problem, number, vector
from sdre_cli.study.keys import KEY, MAX_MOMENT_KG_M2, MAX_RUNS, MAX_SAMPLES_PER_RUN, MIN_MOMENT_KG_M2, default_of
from sdre_cli.study.model import (
    DEFAULT_CONTROLLER,
    Case,
    ControllerSpec,
    Level,
    MonteCarlo,
    Requirements,
    Simulation,
    StudyConfig,
    config_levels,
    normalized,
    sweep_levels,
)
from sdre_cli.study.quoting import format_number, short_repr
from sdre_cli.study.registry import CONTROLLERS
from sdre_cli.study.yaml_reader import MAX_CONFIG_BYTES, parse_yaml, read_config_text

__all__ = [
    "DEFAULT_CONTROLLER",
    "MAX_CONFIG_BYTES",
    "Case",
    "ControllerSpec",
    "Level",
    "MonteCarlo",
    "Requirements",
    "Simulation",
    "StudyConfig",
    "config_levels",
    "load_config",
    "name_problem",
    "parse_config",
    "parse_trajectories",
    "parse_yaml",
    "short_repr",
    "sweep_levels",
    "validate_runs",
    "with_overrides",
    "with_runs",
]


def _breakpoints(f: Fields, key: str, scale: float, bound: float, what: str) -> list[np.ndarray]:
    """One list for all three axes, or a list of three lists, each within ``[-bound, bound]`` (file units)."""
    value = f.get(key)
    path = f.sub(key)
    if isinstance(value, list) and value and all(isinstance(v, list) for v in value):
        if len(value) != 3:
            f.fail(path, f"must be one list for all axes or three lists, got {len(value)} lists")
        axes = [vector(v, f"{path}[{i}]", None, f.fail) for i, v in enumerate(value)]
        paths = [f"{path}[{i}]" for i in range(3)]
    else:
        axes = [vector(value, path, None, f.fail)] * 3
        paths = [path] * 3
    for b, p in zip(axes, paths):
        if len(b) < 2:
            f.fail(p, f"needs at least 2 breakpoints, got {len(b)}")
        if np.any(np.abs(b) > bound):
            f.fail(
                p,
                f"must lie within +-{format_number(bound)} ({what}), "
                f"got {format_number(b.min())} to {format_number(b.max())}",
            )
        if np.any(np.diff(b) <= 0):
            f.fail(p, "must be strictly increasing")
    return [b * scale for b in axes]


def _grid(f: Fields, omega_limit_deg_s: float) -> tuple[np.ndarray, ...]:
    """The ``breakpoints`` section of ``f`` (the study's, or a controller entry's): six axes, omega in rad/s."""
    bp = f.section("breakpoints")
    grid = tuple(
        _breakpoints(bp, "sigma", 1.0, bp.key("sigma").le, "a shadow-switched MRP has |sigma_i| <= 1")
        + _breakpoints(
            bp, "omega_deg_s", math.pi / 180.0, omega_limit_deg_s * (1 + 1e-12), "simulation.omega_limit_rad_s"
        )
    )
    bp.done()
    return grid


def parse_config(data: Any, source: str = "<config>") -> StudyConfig:
    """Validate a parsed YAML document and build the :class:`StudyConfig`.

    Each key's type, bounds and default are its declaration's (:data:`~sdre_cli.study.keys.KEYS`,
    the README's configuration table). Checked here besides, between keys or beyond one value:

    - inertia: symmetric, positive definite, the triangle inequality, principal moments within
      ``[MIN_MOMENT_KG_M2, MAX_MOMENT_KG_M2]`` (:func:`sdre_cli.core.inertia.inertia_problem`);
    - ``initial_state.omega_deg_s``: ``|omega| <= simulation.omega_limit_rad_s``;
    - ``simulation``: ``output_step_s`` and ``control_period_s`` at most ``horizon_s``,
      ``horizon_s / output_step_s <= MAX_SAMPLES_PER_RUN`` samples;
    - breakpoints: at least 2 per axis, strictly increasing; omega within ``+-omega_limit_rad_s``;
    - names: case names (and level and controller names) must differ in more than letter case;
      a controller's name has no ``--``; ``cases[i].controller`` not beside ``controllers``;
    - levels: ``axis_angle_deg`` only for mode ``principal``; ``|omega0| + sqrt(3) r`` within
      ``omega_limit_rad_s``;
    - ``montecarlo.sweep`` (instead of ``levels``): distinct percentages that round-trip their
      level names, ``max(percent) * axis_angle_deg_per_percent < 180`` deg (:func:`sweep_levels`);
    - ``montecarlo.trajectory_step_s``: a whole multiple of ``simulation.output_step_s``.

    Raises
    ------
    ConfigError
        Naming ``source`` and the field's path.
    """
    top = Fields(data, "", source)
    name = top.string("name")

    sc = top.section("spacecraft")
    rows = sc.get("inertia_kg_m2")
    ipath = sc.sub("inertia_kg_m2")
    if not isinstance(rows, list) or len(rows) != 3:
        sc.fail(ipath, "must be a 3x3 matrix (three rows of three numbers)")
    inertia = np.array([vector(r, f"{ipath}[{i}]", 3, sc.fail) for i, r in enumerate(rows)])
    bound = sc.key("inertia_kg_m2").le
    for (i, j), v in np.ndenumerate(inertia):
        if abs(v) > bound:
            sc.fail(f"{ipath}[{i}][{j}]", f"must lie within +-{format_number(bound)} kg m^2, got {format_number(v)}")
    from sdre_cli.core.inertia import inertia_problem

    problem = inertia_problem(inertia, compiled=False)  # one check: no wait for the compiled code
    if problem is not None:
        sc.fail(ipath, problem)
    moments = np.linalg.eigvalsh(inertia)
    if moments[0] < MIN_MOMENT_KG_M2 or moments[2] > MAX_MOMENT_KG_M2:
        sc.fail(
            ipath,
            f"principal moments must lie within "
            f"[{format_number(MIN_MOMENT_KG_M2)}, {format_number(MAX_MOMENT_KG_M2)}] kg m^2, "
            f"got {format_number(moments[0])} to {format_number(moments[2])}",
        )
    sc.done()

    orbit = top.section("orbit")
    altitude_km = orbit.number("altitude_km")
    orbit.done()

    init = top.section("initial_state")
    sigma0 = init.vector("sigma")
    omega0_deg_s = init.vector("omega_deg_s")
    omega0 = np.radians(omega0_deg_s)
    init.done()

    sim = top.section("simulation")
    simulation = Simulation(**sim.values())
    if simulation.output_step_s > simulation.horizon_s:
        sim.fail(sim.sub("output_step_s"), "must not be longer than simulation.horizon_s")
    if simulation.control_period_s is not None and simulation.control_period_s > simulation.horizon_s:
        sim.fail(
            sim.sub("control_period_s"),
            f"must not be longer than simulation.horizon_s ({format_number(simulation.horizon_s)} s), "
            f"got {format_number(simulation.control_period_s)}",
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
        c = top.entry("cases", i, rc)
        controller = c.read("controller")
        cases.append(Case(c.string("name"), c.number("q1"), c.number("q2"), c.number("r"), controller))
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

    req = top.section("requirements")
    requirements = Requirements(**req.values())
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
            gravity_gradient = env.boolean("gravity_gradient")
        env.done()
    margins = default_of("analysis.margins")
    poles = default_of("analysis.poles")
    if "analysis" in top.data:
        an = top.section("analysis")
        if "margins" in an.data:
            margins = an.string("margins")
        if "poles" in an.data:
            poles = an.string("poles")
        an.done()

    montecarlo = None
    if "montecarlo" in top.data:
        mc = top.section("montecarlo")
        seed = mc.get("seed")
        if isinstance(seed, bool) or not isinstance(seed, int) or not mc.key("seed").ge <= seed <= mc.key("seed").le:
            mc.fail(mc.sub("seed"), f"must be a non-negative integer below 2**128, got {short_repr(seed)}")
        sweep = None
        if "sweep" in mc.data:
            if "levels" in mc.data:
                mc.fail(mc.sub("sweep"), "cannot be given beside montecarlo.levels (the sweep generates the levels)")
            sweep = _sweep(mc.section("sweep"), omega0_deg_s, omega_limit_deg_s)
            levels = sweep_levels(sweep)
        else:
            raw_levels = mc.get("levels", ...)  # required unless a sweep
            if not isinstance(raw_levels, list) or not raw_levels:
                mc.fail(mc.sub("levels"), "must be a non-empty list")
            levels = []
            for i, rl in enumerate(raw_levels):
                lv = mc.entry("levels", i, rl)
                mode = lv.string("mode")
                levels.append(
                    Level(
                        name=lv.string("name"),
                        mode=mode,
                        percent=lv.number("percent"),
                        axis_angle_deg=lv.number("axis_angle_deg"),
                        **_initial_dispersion(lv, omega0_deg_s, omega_limit_deg_s),
                    )
                )
                if mode == "elementwise" and levels[-1].axis_angle_deg != 0.0:
                    lv.fail(lv.sub("axis_angle_deg"), "applies only to mode 'principal'")
                lv.done()
            _unique([lv.name for lv in levels], "montecarlo.levels", top)
        montecarlo = MonteCarlo(
            runs=mc.integer("runs"),
            seed=int(seed),
            levels=tuple(levels),
            batch_size=mc.integer("batch_size"),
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
        margins=margins,
        poles=poles,
        source=source,
    )
    object.__setattr__(cfg, "normalized", normalized(cfg))
    object.__setattr__(cfg, "document", data)
    return cfg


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
    source = str(Path(path))
    return parse_config(parse_yaml(read_config_text(path), source), source)


def _torque_limit(act: Fields) -> np.ndarray:
    """``actuator.torque_limit_Nm``: one positive number for every axis, or three (N m), as ndarray(3)."""
    value = act.get("torque_limit_Nm")
    path = act.sub("torque_limit_Nm")
    if isinstance(value, list):
        limit = vector(value, path, 3, act.fail)
        paths = [f"{path}[{i}]" for i in range(3)]
    else:
        limit = np.full(3, number(value, path, act.fail))
        paths = [path] * 3
    key = act.key("torque_limit_Nm")
    for x, p in zip(limit, paths):
        if not x > key.gt:
            act.fail(p, f"must be > {format_number(key.gt)} N m (a positive actuator limit), got {format_number(x)}")
        if x > key.le:
            act.fail(p, f"must be <= {format_number(key.le)} N m, got {format_number(x)}")
    return limit


def _initial_dispersion(f: Fields, omega0_deg_s: np.ndarray, omega_limit_deg_s: float) -> dict[str, float]:
    """The optional ``initial_angle_deg`` (within [0, 180] deg) and ``initial_rate_deg_s`` (>= 0 deg/s)
    of a level or sweep: only those given. The largest dispersed initial rate,
    ``|omega0| + sqrt(3) r``, must stay within ``simulation.omega_limit_rad_s``."""
    out = {}
    if "initial_angle_deg" in f.data:
        out["initial_angle_deg"] = f.number("initial_angle_deg")
    if "initial_rate_deg_s" in f.data:
        r = f.number("initial_rate_deg_s")
        worst = math.hypot(*omega0_deg_s) + math.sqrt(3.0) * r
        if worst > omega_limit_deg_s:
            f.fail(
                f.sub("initial_rate_deg_s"),
                f"|omega0| + sqrt(3) r = {format_number(worst)} deg/s exceeds simulation.omega_limit_rad_s "
                f"({format_number(omega_limit_deg_s)} deg/s)",
            )
        out["initial_rate_deg_s"] = r
    return out


def _sweep(sw: Fields, omega0_deg_s: np.ndarray, omega_limit_deg_s: float) -> dict:
    """``montecarlo.sweep`` validated and normalized (defaults filled in; see :func:`sweep_levels`)."""
    mode = sw.string("mode")
    raw = sw.get("percent")
    path = sw.sub("percent")
    if not isinstance(raw, list) or not raw:
        sw.fail(path, "must be a non-empty list of percentages")
    key = sw.key("percent")
    if len(raw) > key.length:
        sw.fail(path, f"must have at most {key.length} entries, got {len(raw)}")
    percent = [number(v, f"{path}[{i}]", sw.fail, ge=key.ge, lt=key.lt) for i, v in enumerate(raw)]
    seen: dict[str, int] = {}
    for i, p in enumerate(percent):
        # The level's name seeds its random streams, so names stay f"{p:g}pct"; a percent
        # that name does not read back as (99.9999999 -> '100pct') is refused, not renamed.
        name = f"{p:g}pct"
        if float(name.removesuffix("pct")) != p:
            sw.fail(
                f"{path}[{i}]",
                f"{format_number(raw[i])} would name its level {name!r}, which reads back as another percentage; "
                "give at most 6 significant digits",
            )
        if name in seen:
            sw.fail(
                f"{path}[{i}]", f"duplicate percentage {format_number(p)} (level {name!r}, first at [{seen[name]}])"
            )
        seen[name] = i
    per = sw.number("axis_angle_deg_per_percent")
    if mode == "elementwise" and per != 0.0:
        sw.fail(sw.sub("axis_angle_deg_per_percent"), "applies only to mode 'principal'")
    worst = max(percent) * per
    if not worst < 180.0:
        sw.fail(
            sw.sub("axis_angle_deg_per_percent"),
            f"gives an axis angle of {format_number(worst)} deg at {format_number(max(percent))} %; must be < 180 deg",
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
    key = KEY["montecarlo.trajectories"]
    if isinstance(value, bool) or not isinstance(value, int) or not key.ge <= value <= key.le:
        fail(path, f"must be all, none or a number of runs N >= 0, got {short_repr(value)}")
    return int(value)


def _trajectory_step(mc: Fields, simulation: Simulation) -> float:
    """``montecarlo.trajectory_step_s``: a whole multiple of ``simulation.output_step_s``."""
    step = mc.number("trajectory_step_s", le=simulation.horizon_s)
    ratio = step / simulation.output_step_s
    if ratio < 1 or abs(ratio - round(ratio)) > 1e-9 * ratio:
        mc.fail(
            mc.sub("trajectory_step_s"),
            f"must be a whole multiple of simulation.output_step_s ({format_number(simulation.output_step_s)} s), "
            f"got {format_number(step)}",
        )
    return step


def _controllers(top: Fields, known: tuple[str, ...], omega_limit_deg_s: float) -> tuple[ControllerSpec, ...]:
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
        f = top.entry("controllers", i, entry)
        name = f.string("name")
        kind = f.string("kind", name if name in known else ...)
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


def _unique(names: list[str], path: str, f: Fields) -> None:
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
    object.__setattr__(new, "normalized", normalized(new))
    return new
