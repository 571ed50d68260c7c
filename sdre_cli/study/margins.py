"""Stability margins of a run's closed loop, with python-control (docs/model.md §M14).

The loop is :func:`sdre_cli.core.linear.linearise`'s: the run's true inertia, the controller's law
linearised at the closed loop's equilibrium (its feedforward terms included), broken at the plant
input, continuous or sampled with the hold. Two kinds of figure come out of it:

- from the closed-loop poles (:func:`sdre_cli.core.linear.pole_figures`): the slowest time constant
  (s) and the least damping ratio;
- the multiloop disk margins at the plant input, ``control.disk_margins`` with balanced skew
  (``skew = 0``: the disk of ``(S - T)/2``), one independent complex disk per torque axis (the
  structured singular value's upper bound, SLICOT's AB13MD through slycot): ``disk_margin`` (the
  disk's ``alpha``), ``disk_gain_margin_dB`` and ``disk_phase_margin_deg``.

The frequency grid (:func:`frequency_grid`): :data:`GRID_POINTS` log-spaced frequencies from
:data:`DECADES_AROUND` decades below the decade of the slowest closed-loop pole's magnitude to as
many above the fastest's (the loop's bandwidth lies between them), cut at the Nyquist frequency
``pi / T`` for a sampled loop. The grid's smallest disk margin is found without evaluating every point
(:func:`_grid_margins`: a coarse pass, then the grid's points around its minimum; the same point, bit
for bit, on every loop checked) and then refined by a bounded
scalar search (``scipy.optimize.minimize_scalar``) in ``log10(omega)`` between the grid neighbours
of the minimum; the gain and phase margins are those of the disk at the refined frequency (both
are increasing functions of ``alpha``).

python-control is imported only inside the functions that need it, so that a study, which never
computes margins, never imports it (the start-up of the first-five-minutes issue).
"""

from __future__ import annotations

import math
import threading
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from sdre_cli.core.linear import Linearisation, linearise, pole_figures
from sdre_cli.study.config import StudyConfig
from sdre_cli.study.dispersion import INERTIA_ENTRIES, sample_run
from sdre_cli.study.simulate import Controller, Scenario, closed_loop_packs

GRID_POINTS = 400
"""Frequencies of the grid (:func:`frequency_grid`): 400 (about 60 a decade) refined by the bounded
search give the four paper cases' margins to 8 digits of 2,000 points', at a fifth of the cost (0.3-0.4 s
against 1.7-3.5 s CPU each), and :func:`_grid_margins` evaluates about 110 of them (0.15 s CPU a loop
against 0.58 s, the sweep's loops)."""

DECADES_AROUND = 2
"""Decades of the grid below the slowest closed-loop pole's decade and above the fastest's."""

REFINE_XATOL = 1e-7
"""Tolerance of the refinement in ``log10(omega)`` (a relative 2.3e-7 in the frequency)."""

MARGIN_COLUMNS = ("disk_margin", "disk_gain_margin_dB", "disk_phase_margin_deg")
"""The disk-margin columns of a margins row (:func:`nominal_margins`)."""


@dataclass(frozen=True)
class LoopMargins:
    """The linear figures of a run's closed loop (module docstring).

    Attributes
    ----------
    slowest_time_constant_s : float
        ``max -1/Re s`` over the closed-loop poles (s); inf when the loop is not asymptotically stable.
    min_damping : float
        ``min -Re s / |s|`` over the closed-loop poles.
    disk_margin : float
        The balanced multiloop disk margin ``alpha`` at the plant input; 0 for an unstable loop.
    disk_gain_margin_dB, disk_phase_margin_deg : float
        The gain (dB) and phase (deg) variations, simultaneous and independent on every axis, that
        the disk covers; 0 for an unstable loop.
    frequency_rad_s : float
        The frequency of the smallest disk margin (rad/s); NaN for an unstable loop.
    equilibrium_angle_deg : float
        Principal angle of the equilibrium attitude (deg).
    """

    slowest_time_constant_s: float
    min_damping: float
    disk_margin: float
    disk_gain_margin_dB: float
    disk_phase_margin_deg: float
    frequency_rad_s: float
    equilibrium_angle_deg: float


def linearise_run(controller: Controller, scenario: Scenario, true_inertia: np.ndarray) -> Linearisation:
    """``controller``'s closed loop in ``scenario`` on a plant with ``true_inertia`` (kg m^2), linearised
    at its equilibrium (:func:`sdre_cli.core.linear.linearise`), with the run's actuator, hold and
    disturbance."""
    law, plant = closed_loop_packs(controller, scenario, true_inertia)
    return linearise(plant, law)


def is_stable(lin: Linearisation) -> bool:
    """Whether the linearised closed loop is asymptotically stable (poles in the open left half-plane,
    or inside the unit circle when sampled)."""
    p = lin.poles()
    return bool(np.all(np.abs(p) < 1.0)) if lin.period_s is not None else bool(np.all(p.real < 0.0))


def frequency_grid(lin: Linearisation, points: int = GRID_POINTS) -> np.ndarray:
    """The disk margins' frequency grid (rad/s) of the loop ``lin`` (module docstring)."""
    mag = np.abs(lin.continuous_poles())
    mag = mag[np.isfinite(mag) & (mag > 0.0)]
    if mag.size == 0:
        raise ValueError("the closed loop has no pole with a finite, non-zero frequency to set the grid")
    lo = math.floor(math.log10(float(mag.min()))) - DECADES_AROUND
    hi = math.ceil(math.log10(float(mag.max()))) + DECADES_AROUND
    if lin.period_s is not None:
        # Up to the Nyquist frequency, a hair below it: python-control warns at omega T > pi, and
        # 10 ** log10(pi / T) may round above.
        hi = min(hi, math.log10(math.pi / lin.period_s * (1.0 - 1e-12)))
        lo = min(lo, math.floor(hi) - 2 * DECADES_AROUND)  # a hold slower than the loop: still a span
    return np.logspace(lo, hi, points)


def import_in_background() -> threading.Thread:
    """Start importing python-control (about 0.6 s of CPU) on a daemon thread, and return it
    (:func:`sdre_cli.study.thread_pool.import_in_background`).

    For a command that computes margins after a stretch of waiting on its workers (``sdre
    worstcase``): the import then runs while the workers search instead of after them. A failed
    import is left for :func:`loop_transfer` to raise.
    """
    from sdre_cli.study.thread_pool import import_in_background as start

    return start("control")


def loop_transfer(lin: Linearisation):
    """The loop broken at the plant input, ``L = K (sI - A)^-1 B`` (or its sampled ``L(z)``), as a
    ``control.StateSpace`` (3 inputs, the torque axes; 3 outputs, the controller's torques)."""
    import control  # only here: a study never imports python-control

    if lin.period_s is None:
        return control.ss(lin.A, lin.B, lin.K, np.zeros((3, 3)))
    return control.ss(lin.Ad, lin.Bd, lin.K, np.zeros((3, 3)), lin.period_s)


COARSE_STRIDE = 4
"""Every so many points of the grid are evaluated first (:func:`_grid_margins`)."""


def _grid_margins(L, omega: np.ndarray) -> np.ndarray:
    """The disk margin ``alpha`` of ``L`` on the grid ``omega`` where it matters: NaN at the points not
    evaluated.

    Every :data:`COARSE_STRIDE`-th point first (and the last), then every point between the coarse
    neighbours of the coarse minimum, widened one coarse step at a time while the least evaluated point
    is at an edge of the evaluated window: the grid's minimum is found with a third of the evaluations
    (one ``ab13md`` call, about 1.5 ms, each), the same point as evaluating the whole grid wherever the
    margin has one minimum within a coarse step (0.07 decade at 400 points over 7 decades) of the grid's,
    as in every loop of the paper and sweep studies (checked against 4,000 points).
    """
    import control

    def at(idx: np.ndarray) -> None:
        idx = idx[np.isnan(dm[idx])]
        if idx.size:
            dm[idx] = control.disk_margins(L, omega[idx], skew=0.0, returnall=True)[0]

    n = omega.size
    dm = np.full(n, np.nan)
    coarse = np.unique(np.append(np.arange(0, n, COARSE_STRIDE), n - 1))
    at(coarse)
    j = int(np.nanargmin(dm[coarse]))
    lo, hi = coarse[max(j - 1, 0)], coarse[min(j + 1, coarse.size - 1)]
    while True:
        at(np.arange(lo, hi + 1))
        i = lo + int(np.argmin(dm[lo : hi + 1]))
        if i == lo and lo > 0:
            lo = max(lo - COARSE_STRIDE, 0)
        elif i == hi and hi < n - 1:
            hi = min(hi + COARSE_STRIDE, n - 1)
        else:
            return dm


def disk_margins_of(lin: Linearisation, omega: np.ndarray | None = None) -> tuple[float, float, float, float]:
    """Balanced multiloop disk margins at the plant input: ``(alpha, gain margin dB, phase margin deg,
    frequency rad/s)`` on the grid ``omega`` (default :func:`frequency_grid`), refined (module docstring).

    An unstable closed loop has no margin: ``(0, 0, 0, nan)``.
    """
    import control  # only here: a study never imports python-control
    from scipy.optimize import minimize_scalar

    if not is_stable(lin):
        return 0.0, 0.0, 0.0, math.nan
    omega = frequency_grid(lin) if omega is None else np.asarray(omega, dtype=float)
    L = loop_transfer(lin)
    dm = _grid_margins(L, omega)
    i = int(np.nanargmin(dm))
    u = np.log10(omega)

    def alpha(log_w: float) -> float:
        return float(control.disk_margins(L, np.array([10.0**log_w]), skew=0.0, returnall=True)[0][0])

    best_u = u[i]
    if omega.size > 1:
        res = minimize_scalar(
            alpha,
            bounds=(u[max(i - 1, 0)], u[min(i + 1, omega.size - 1)]),
            method="bounded",
            options={"xatol": REFINE_XATOL},
        )
        if res.fun < dm[i]:
            best_u = float(res.x)
    w = 10.0**best_u
    DM, DGM, DPM = control.disk_margins(L, np.array([w]), skew=0.0, returnall=True)
    return float(DM[0]), float(DGM[0]), float(DPM[0]), float(w)


def loop_margins(controller: Controller, scenario: Scenario, true_inertia: np.ndarray) -> LoopMargins:
    """The linear figures (:class:`LoopMargins`) of ``controller``'s run on a plant with ``true_inertia`` (kg m^2)."""
    lin = linearise_run(controller, scenario, true_inertia)
    slowest, damping = pole_figures(lin.continuous_poles())
    dm, dgm, dpm, w = disk_margins_of(lin)
    return LoopMargins(slowest, damping, dm, dgm, dpm, w, lin.equilibrium_angle_deg())


def warm_margins(linear_variants: tuple[str, ...] = ()) -> None:
    """The warm-up of a worker that computes margins (:func:`loop_columns`): python-control imported
    (about 0.8 s of CPU, more than a worst case's margins take), and the linearisation's compiled
    ``linear_variants`` (:data:`~sdre_cli.study.kernel.LINEAR_PREFIX`) loaded when this machine's
    cache holds them (else the first margins compile them, as they would anywhere)."""
    import control  # noqa: F401

    from sdre_cli.study.kernel import ensure_kernel, kernel_is_cached

    if linear_variants and kernel_is_cached(linear_variants):
        ensure_kernel(linear_variants)


def loop_columns(item: tuple[Controller, Scenario, np.ndarray]) -> dict[str, float]:
    """:func:`linear_columns` of :func:`loop_margins` of ``(controller, scenario, true_inertia)``: one
    worst case's loop figures, as one task of an executor."""
    return linear_columns(loop_margins(*item))


def row_inertia(row: Mapping[str, Any]) -> np.ndarray:
    """The true inertia (kg m^2) a stored run flew, from its entries ``Ixx Iyy Izz Ixy Ixz Iyz``."""
    inertia = np.empty((3, 3))
    for name, (i, j) in INERTIA_ENTRIES:
        inertia[i, j] = inertia[j, i] = float(row[name])
    return inertia


def linear_columns(m: LoopMargins) -> dict[str, float]:
    """``m`` under its column names: ``cl_slowest_time_constant_s``, ``cl_min_damping`` and
    :data:`MARGIN_COLUMNS` (as ``worstcase.parquet`` stores them)."""
    disk = (m.disk_margin, m.disk_gain_margin_dB, m.disk_phase_margin_deg)
    return {"cl_slowest_time_constant_s": m.slowest_time_constant_s, "cl_min_damping": m.min_damping} | dict(
        zip(MARGIN_COLUMNS, disk)
    )


def disk_margin_columns(controller: Controller, scenario: Scenario, row: Mapping[str, Any]) -> dict[str, float]:
    """The :data:`MARGIN_COLUMNS` of a study's run (``analysis.margins: all``): :func:`disk_margins_of`
    the loop of ``controller`` in ``scenario`` on the run's inertia (its ``row``'s entries,
    :func:`row_inertia`); NaN when the loop has no equilibrium near the origin. About 0.15 s of CPU a run."""
    try:
        lin = linearise_run(controller, scenario, row_inertia(row))
    except ArithmeticError:
        return dict.fromkeys(MARGIN_COLUMNS, math.nan)
    return dict(zip(MARGIN_COLUMNS, disk_margins_of(lin)[:3]))


def run_margins(
    cfg: StudyConfig,
    controllers: Mapping[tuple[str, str], Controller],
    case: str,
    controller: str,
    level: str,
    run: int,
) -> LoopMargins:
    """:func:`loop_margins` of run ``run`` of the scenario (``case``, ``controller``, ``level``) of ``cfg``'s
    study: the run's inertia as the study draws it (:func:`sdre_cli.study.dispersion.sample_run`), the
    controller from ``controllers`` (``(case, controller name) -> Controller``, as the study's context
    holds them). The equilibrium, and so the margins, do not depend on the initial state."""
    assert cfg.montecarlo is not None
    lv = {lv.name: lv for lv in cfg.montecarlo.levels}[level]
    scenario = Scenario.from_config(cfg)
    I_t = sample_run(cfg.inertia, lv, cfg.montecarlo.seed, run, scenario.sigma0, scenario.omega0_rad_s)[0]
    return loop_margins(controllers[(case, controller)], scenario, I_t)


def nominal_margins(cfg: StudyConfig, controllers: Mapping[tuple[str, str], Controller]) -> list[dict[str, Any]]:
    """The disk margins of the nominal run (run 0) of every scenario of ``cfg``'s study, for the report's
    ``margins.csv``: one row per (case, controller, level) with the keys ``case, controller, level, run``
    and :data:`MARGIN_COLUMNS`, in config order. ``controllers`` as in :func:`run_margins`; for a
    stored study, ``pipeline.study_controllers(cfg, pipeline.study_tables(cfg, study_dir)[0])``
    reuses its gain tables. About 0.15 s of CPU per (case, controller), the disk margins' grid.

    Run 0 of every level flies the nominal inertia, so a (case, controller) is computed once and its
    row repeated for each level.
    """
    assert cfg.montecarlo is not None
    scenario = Scenario.from_config(cfg)
    rows = []
    for case, spec in cfg.scenario_pairs():
        m = loop_margins(controllers[(case.name, spec.name)], scenario, cfg.inertia)
        disk = (m.disk_margin, m.disk_gain_margin_dB, m.disk_phase_margin_deg)
        rows += [margins_row(case.name, spec.name, lv.name, 0, disk) for lv in cfg.montecarlo.levels]
    return rows


def margins_row(case: str, controller: str, level: str, run: int, disk: tuple[float, ...]) -> dict[str, Any]:
    """One row of ``margins.csv``: the run's keys and its :data:`MARGIN_COLUMNS` (``disk``: the first three
    of :func:`disk_margins_of`, alpha, dB, deg)."""
    return {"case": case, "controller": controller, "level": level, "run": run} | dict(zip(MARGIN_COLUMNS, disk))
