"""One closed-loop run: a controller, a true inertia, a scenario.

The controller is a replaceable part of a run: anything that satisfies
:class:`Controller`. It builds the compiled kernel's control-law pack
(:mod:`sdre_cli.core.controllers`); :func:`simulate_closed_loop` runs the
kernel with it and is the one run logic every controller's ``simulate`` uses.

- :class:`GainTableController` (``"sdre-table"``): the paper's SDRE, gains
  interpolated from a table solved on a grid of breakpoints.
- :class:`LqrController` (``"lqr"``): the linear-quadratic baseline the paper
  contrasts its design with: the same torque law, feedforward terms included,
  with one constant gain, the CARE gain at ``x = 0``.
- :class:`OnlineSdreController` (``"sdre-online"``): the exact pointwise SDRE, the
  same torque law with the CARE at ``x`` solved in the kernel at every evaluation
  (docs/model.md §M12); it needs no table.

:func:`make_controller` builds one by name (:data:`CONTROLLERS`).
"""

from __future__ import annotations

import threading
import weakref
from dataclasses import dataclass, field
from typing import ClassVar, Protocol, runtime_checkable

import numpy as np

from sdre_cli.core.care import MAX_ITER, RESIDUAL_TOL
from sdre_cli.core.controllers import (
    GAIN_TABLE,
    ONLINE_FAIL_TIME,
    ONLINE_SDRE,
    ControlLaw,
    constant_gain_law,
    gain_table_law,
    initial_law_state,
    interp_cache,
    kernel_variant,
    lqr_gain,
    online_sdre_law,
    with_actuator,
)
from sdre_cli.core.disturbances import GRAVITY_GRADIENT, NO_DISTURBANCE
from sdre_cli.core.engine import (
    STATUS_LAW_FAILED,
    STATUS_NONFINITE,
    STATUS_OK,
    STATUS_REASONS,
    Plant,
    Samples,
    make_plant,
    make_samples,
    make_step_control,
    set_plant_inertia,
    simulate_kernel,
)
from sdre_cli.core.gain_table import GainTable
from sdre_cli.core.inertia import check_inertia
from sdre_cli.core.jit import CompiledEntry
from sdre_cli.core.linear_jit import LINEAR_COLUMNS, linearise_loop
from sdre_cli.core.linear_pack import LinearPack, linear_pack
from sdre_cli.core.metrics import ACC_LAST_GOOD, run_metrics, sample_metrics
from sdre_cli.study.config import Case, Simulation, StudyConfig
from sdre_cli.study.kernel import LINEAR_PREFIX, ensure_variant
from sdre_cli.study.registry import CONTROLLERS


@dataclass(frozen=True)
class Scenario:
    """Everything of a run but the controller and the true inertia.

    Attributes
    ----------
    sigma0 : ndarray, shape (3,)
        Initial MRP relative to the orbit frame (|sigma| > 1 is switched to the shadow set).
    omega0_rad_s : ndarray, shape (3,)
        Initial ``omega_e`` (rad/s).
    mean_motion_rad_s : float
        Orbit rate ``n`` (rad/s).
    simulation : Simulation
        Horizon, output step and tolerances.
    settle_threshold_deg : float
        Threshold of ``settling_time_s`` (deg).
    torque_limit_Nm : ndarray, shape (3,), optional
        Actuator limit per axis (N m); the applied torque is clipped to it. None: no limit.
    gravity_gradient : bool
        Whether the truth plant feels the gravity-gradient torque (the controller does not know of it).
    control_period_s : float, optional
        Sampled controller: the torque is computed at multiples of this period (s) and held
        between them (zero-order hold). None: continuous.
    linearise : bool
        Whether each run's closed loop is linearised at its equilibrium for its ``cl_`` columns
        (``analysis.poles: all``; docs/model.md §M14). False: they stay null.
    """

    sigma0: np.ndarray
    omega0_rad_s: np.ndarray
    mean_motion_rad_s: float
    simulation: Simulation
    settle_threshold_deg: float = 1.0
    torque_limit_Nm: np.ndarray | None = None
    gravity_gradient: bool = False
    control_period_s: float | None = None
    linearise: bool = False

    @classmethod
    def from_config(cls, cfg: StudyConfig) -> Scenario:
        """The scenario of a study config."""
        return cls(
            sigma0=cfg.sigma0,
            omega0_rad_s=cfg.omega0_rad_s,
            mean_motion_rad_s=cfg.mean_motion_rad_s,
            simulation=cfg.simulation,
            settle_threshold_deg=cfg.requirements.settle_threshold_deg,
            torque_limit_Nm=cfg.torque_limit_Nm,
            gravity_gradient=cfg.gravity_gradient,
            control_period_s=cfg.simulation.control_period_s,
            linearise=cfg.poles == "all",
        )

    @property
    def hold_period_s(self) -> float | None:
        """The control period of the run (s): :attr:`control_period_s`, else the simulation's; None: continuous."""
        if self.control_period_s is not None:
            return self.control_period_s
        return getattr(self.simulation, "control_period_s", None)


@dataclass
class RunResult:
    """Samples and metrics of one run.

    A metrics-only run (``keep_trajectory=False``) has its metrics, status and counts, and None for
    every array of samples: it did not keep them.

    Attributes
    ----------
    t : ndarray, shape (N,), or None
        Sample times (s).
    sigma : ndarray, shape (N, 3), or None
        MRP relative to the orbit frame, ``|sigma| <= 1``.
    omega_e : ndarray, shape (N, 3), or None
        ``omega_ob^b`` (rad/s).
    tau : ndarray, shape (N, 3), or None
        Applied torque (N m): after the actuator clip, the torque the plant felt.
    status : str
        ``"ok"`` or ``"failed"``.
    reason : str or None
        Why a run failed (None when ok: stored as a null).
    metrics : dict
        See :mod:`sdre_cli.core.metrics`.
    n_steps, n_rejected : int
        Accepted and rejected integrator steps.
    tau_command : ndarray, shape (N, 3), optional
        The control law's command torque before the clip (N m; docs/model.md §M10); None as ``tau``.
    law_state : ndarray, optional
        The control law's state at the end of the run (:func:`sdre_cli.core.controllers.initial_law_state`;
        for ``sdre-online`` its solver diagnostics, :data:`sdre_cli.core.controllers.ONLINE_STATE_SIZE`).
    linear : dict
        The run's closed loop linearised at its equilibrium (docs/model.md §M14), under its
        ``runs.parquet`` names (:data:`sdre_cli.core.linear_jit.LINEAR_COLUMNS`): the slowest time
        constant (s) and the least damping ratio; NaN when it has no equilibrium near the origin.
    """

    t: np.ndarray | None
    sigma: np.ndarray | None
    omega_e: np.ndarray | None
    tau: np.ndarray | None
    status: str
    reason: str | None
    metrics: dict = field(default_factory=dict)
    n_steps: int = 0
    n_rejected: int = 0
    tau_command: np.ndarray | None = None
    law_state: np.ndarray | None = None
    linear: dict = field(default_factory=dict)


@runtime_checkable
class Controller(Protocol):
    """What a controller offers the runner.

    Attributes
    ----------
    name : str
        One of :data:`CONTROLLERS`; the ``controller`` column of a study's rows.
    inertia : ndarray, shape (3, 3)
        The controller's (nominal) inertia (kg m^2).
    case : Case
        The weights (paper eq. 26, Table 1), for the design and the cost ``J`` of paper eq. 18.
    """

    name: ClassVar[str]
    inertia: np.ndarray
    case: Case

    def control_law(self, mean_motion_rad_s: float) -> ControlLaw:
        """The kernel's control-law pack for an orbit of mean motion ``n`` (rad/s)."""
        ...

    def simulate(self, scenario: Scenario, true_inertia: np.ndarray, keep_trajectory: bool = True) -> RunResult:
        """Run the closed loop on a plant with ``true_inertia`` (kg m^2); see :func:`simulate_closed_loop`."""
        ...


_SCRATCH = threading.local()

_NO_MATRICES = np.empty(0)
"""``linearise_loop``'s buffer when only its figures are wanted (the ``cl_`` columns): it stores nothing."""

_FROM_ORIGIN = np.zeros((1, 3))
"""``linearise_loop``'s start after a run that did not finish: the origin (a metrics-only run's
scratch rows after a failure hold an earlier run's samples)."""

_linearise_loop = CompiledEntry(linearise_loop)
""":func:`~sdre_cli.core.linear_jit.linearise_loop` past numba's typing of its arguments
(:class:`~sdre_cli.core.jit.CompiledEntry`)."""

_simulate_kernel = CompiledEntry(simulate_kernel)
""":func:`~sdre_cli.core.engine.simulate_kernel` past numba's typing of its packs: 2 to 3 us a run less,
about 1 % of a metrics-only run (README, Speed)."""


def _scratch_samples(sim: Simulation) -> Samples:
    """Metrics-only :class:`~sdre_cli.core.engine.Samples` at the output times of ``sim`` on this
    thread's scratch arrays, allocated once per sample count (fresh ones cost a run 50 us of page
    faults), their times written when another simulation's were there."""
    store = getattr(_SCRATCH, "samples", None)
    if store is None:
        store = _SCRATCH.samples = {}
    n = sim.n_samples
    held = store.get(n)
    if held is None or (held[0] is not sim and held[0] != sim):
        t = sim.output_times()
        held = store[n] = (sim, held[1] if held is not None else make_samples(t, keep_torque=False))
        held[1].t[:] = t
    return held[1]


def _linear_pack(law: ControlLaw, packs: _RunPacks, interp) -> LinearPack:
    """This thread's :class:`~sdre_cli.core.linear_pack.LinearPack` of ``law`` on ``packs``' plant
    with ``interp``, the workspace of its runs: one, built when any of them is another object than
    the last call's (a task's runs share them). It holds the law, as the last call's packs do
    (:func:`_run_packs`): the one of this thread's latest run, never an older study's table."""
    held = getattr(_SCRATCH, "linear", None)
    if held is None or held[0] is not packs or held[1] is not law or held[2] is not interp:
        held = _SCRATCH.linear = (packs, law, interp, linear_pack(packs.plant, law, interp))
    return held[3]


def _actuated_law(controller: Controller, scenario: Scenario) -> ControlLaw:
    """The controller's law with the scenario's actuator (limit, zero-order hold; docs/model.md §M10,
    §M11), which wraps whatever law the controller builds: built once per controller and actuator,
    as the law itself is (:func:`_cached_law`), so that a run passes the very pack of the last."""
    law = controller.control_law(float(scenario.mean_motion_rad_s))
    limit, period = scenario.torque_limit_Nm, scenario.hold_period_s
    if limit is None and period is None:
        return law
    key = (id(law), None if limit is None else tuple(np.asarray(limit, dtype=float).ravel()), period)
    laws = controller.__dict__.setdefault("_actuated", {})  # not a field: a frozen dataclass's cache
    held = laws.get(key)
    if held is None or held[0] is not law:
        if len(laws) >= _MAX_PACKS:  # a controller that builds a new law per call: keep the latest only
            laws.clear()
        held = laws[key] = (law, with_actuator(law, limit, period))
    return held[1]


def _disturbance(scenario: Scenario) -> int:
    return GRAVITY_GRADIENT if scenario.gravity_gradient else NO_DISTURBANCE  # the plant's (§M2a)


def closed_loop_packs(controller: Controller, scenario: Scenario, true_inertia: np.ndarray) -> tuple[ControlLaw, Plant]:
    """The kernel's law and plant packs of ``controller``'s run on a plant with ``true_inertia`` (kg m^2).

    Raises
    ------
    InertiaError
        When ``true_inertia`` is not physical.
    """
    I_t = check_inertia(true_inertia, "true inertia")
    return _actuated_law(controller, scenario), make_plant(I_t, scenario.mean_motion_rad_s, _disturbance(scenario))


@dataclass(frozen=True)
class _RunPacks:
    """What the kernel and the linearisation are given run after run of one law on one thread, built
    once per law and simulation: the very same objects each run, so that their compiled entries are
    called without a key (:class:`~sdre_cli.core.jit.CompiledEntry`). ``x0`` and ``plant``'s inertia
    and its inverse are written for each run; ``metrics``' accumulators are reset by the kernel
    (``start_sample_metrics``).

    They hold no reference to their law (its table may be large, and a long-lived worker thread
    serves study after study): ``grid`` is a weak one to its gains, which with its kind and hold
    tell the law they were built for (what they depend on: the grid's box and the law state)."""

    grid: weakref.ref
    kind: int
    hold_period: float
    x0: np.ndarray
    plant: Plant
    steps: tuple
    metrics: tuple
    law_state: np.ndarray | None  # a stateless law's (empty, never written); None: a fresh one each run

    def fit(self, law: ControlLaw) -> bool:
        return self.grid() is law.grid_gains and self.kind == law.kind and self.hold_period == law.hold_period


_MAX_PACKS = 16
"""Sets of :class:`_RunPacks` a thread keeps (a study has one per law; more, and it starts again)."""


def _run_packs(law: ControlLaw, scenario: Scenario) -> _RunPacks:
    """This thread's :class:`_RunPacks` of ``law`` in ``scenario``."""
    # The last call's law and scenario, the very objects (a runner's), held until the next call.
    last = getattr(_SCRATCH, "last_packs", None)
    if last is not None and last[0] is law and last[1] is scenario:
        return last[2]
    store = getattr(_SCRATCH, "packs", None)
    if store is None:
        store = _SCRATCH.packs = {}
    sim = scenario.simulation
    n, threshold = float(scenario.mean_motion_rad_s), float(scenario.settle_threshold_deg)
    key = (id(law.grid_gains), law.kind, law.hold_period, sim, threshold, n, _disturbance(scenario))
    packs = store.get(key)
    if packs is None or not packs.fit(law):
        if len(store) >= _MAX_PACKS:
            store.clear()
        state = initial_law_state(law)
        packs = store[key] = _RunPacks(
            weakref.ref(law.grid_gains),
            law.kind,
            law.hold_period,
            np.zeros(6),
            make_plant(np.eye(3), n, _disturbance(scenario)),
            make_step_control(sim.rtol, sim.atol_sigma, sim.atol_omega_rad_s, sim.max_steps, sim.omega_limit_rad_s),
            sample_metrics(threshold, (law.breakpoints, law.axis_offsets) if law.kind == GAIN_TABLE else None),
            state if state.size == 0 else None,
        )
    _SCRATCH.last_packs = (law, scenario, packs)
    return packs


def simulate_closed_loop(
    controller: Controller, scenario: Scenario, true_inertia: np.ndarray, keep_trajectory: bool = True
) -> RunResult:
    """Run ``controller``'s closed loop on a plant with ``true_inertia`` (kg m^2).

    ``keep_trajectory`` False: only the metrics are wanted. The kernel then evaluates the torque
    at an output sample only where it may change a metric (docs/model.md §M13), on scratch arrays:
    the metrics are the same, bit for bit, and the result's arrays are None.

    Never raises for a run that goes wrong numerically: such a run has
    ``status == "failed"`` and a reason.

    Raises
    ------
    InertiaError
        When ``true_inertia`` is not physical (checked before integrating).
    """
    I_t = check_inertia(true_inertia, "true inertia")
    law = _actuated_law(controller, scenario)
    variant = kernel_variant(law)
    ensure_variant(variant)  # compiled once per machine, under the lock, if no one has
    if scenario.linearise:
        ensure_variant(LINEAR_PREFIX + variant)
    packs = _run_packs(law, scenario)
    plant, x0 = packs.plant, packs.x0
    set_plant_inertia(plant, I_t)
    x0[:3] = scenario.sigma0
    x0[3:] = scenario.omega0_rad_s
    samples = (
        make_samples(scenario.simulation.output_times()) if keep_trajectory else _scratch_samples(scenario.simulation)
    )
    t = samples.t
    metrics = packs.metrics
    law_state = initial_law_state(law) if packs.law_state is None else packs.law_state
    interp = interp_cache(law)
    status, t_end, cost, effort, torque_square, n_steps, n_rej = _simulate_kernel(
        x0, plant, law, law_state, packs.steps, samples, metrics, interp
    )
    linear = {}  # the cl_ columns: null unless asked for (analysis.poles; README, Speed)
    if scenario.linearise:
        # The run's own cells: a settled run ends among those of its equilibrium, where the solve starts.
        rows = samples.sigma if status == STATUS_OK else _FROM_ORIGIN
        _, slowest, damping, _ = _linearise_loop(_linear_pack(law, packs, interp), rows, _NO_MATRICES)
        linear = {LINEAR_COLUMNS[0]: slowest, LINEAR_COLUMNS[1]: damping}
    _, sigma, omega, tau, tau_cmd, _ = samples
    # OK when the kernel finished and the last sample is good (finite MRP and torque).
    ok = status == STATUS_OK and int(metrics.acc[ACC_LAST_GOOD]) == len(t) - 1
    if status == STATUS_OK and not ok:
        status = STATUS_NONFINITE
    if ok:
        reason = None
    elif status == STATUS_LAW_FAILED and law.kind == ONLINE_SDRE:
        reason = f"online SDRE: CARE did not converge at t={law_state[ONLINE_FAIL_TIME]:.6g} s"
    else:
        reason = f"{STATUS_REASONS.get(status, 'unknown failure')} at t={t_end:.6g} s"
    values = run_metrics(metrics, t, sigma, effort, cost, torque_square, t_end)
    if not ok:
        values["settling_time_s"] = float("nan")
    if not keep_trajectory:
        t = sigma = omega = tau = tau_cmd = None  # scratch, reused by the next run
    status_text = "ok" if ok else "failed"
    return RunResult(t, sigma, omega, tau, status_text, reason, values, n_steps, n_rej, tau_cmd, law_state, linear)


def _cached_law(controller: Controller, mean_motion_rad_s: float, build) -> ControlLaw:
    """``build(n)``, the controller's law pack for the mean motion ``n`` (rad/s), built once per
    controller and orbit: the pack is read-only data, and building it cost a metrics-only run 1 to 2 %."""
    laws = controller.__dict__.setdefault("_laws", {})  # not a field: a frozen dataclass's cache
    n = float(mean_motion_rad_s)
    law = laws.get(n)
    if law is None:
        law = laws[n] = build(n)
    return law


@dataclass(frozen=True)
class GainTableController:
    """The paper's controller: SDRE gains interpolated from a table, nominal inertia.

    Attributes
    ----------
    table : GainTable
        Solved gains.
    inertia : ndarray, shape (3, 3)
        The controller's (nominal) inertia (kg m^2), used in the feedforward terms.
    case : Case
        Weights, for the cost ``J`` of paper eq. 18.
    """

    table: GainTable
    inertia: np.ndarray
    case: Case
    name: ClassVar[str] = "sdre-table"

    def control_law(self, mean_motion_rad_s: float) -> ControlLaw:
        """The ``GAIN_TABLE`` pack of :mod:`sdre_cli.core.controllers`."""
        c, t = self.case, self.table
        return _cached_law(
            self,
            mean_motion_rad_s,
            lambda n: gain_table_law(self.inertia, n, c.q1, c.q2, c.r, *t.kernel_args(), t.gain_bound),
        )

    def simulate(self, scenario: Scenario, true_inertia: np.ndarray, keep_trajectory: bool = True) -> RunResult:
        """Run the closed loop on a plant with ``true_inertia`` (kg m^2); see :func:`simulate_closed_loop`."""
        return simulate_closed_loop(self, scenario, true_inertia, keep_trajectory)


@dataclass(frozen=True)
class LqrController:
    """Constant-gain LQR: the CARE gain at ``x = 0`` in the SDRE's torque law, nominal inertia.

    Attributes
    ----------
    inertia : ndarray, shape (3, 3)
        The controller's (nominal) inertia (kg m^2), used in the design and the feedforward terms.
    case : Case
        Weights of the design (paper eq. 26) and of the cost ``J`` (paper eq. 18).
    gain : ndarray, shape (3, 6)
        ``K = R^-1 B' P`` of the CARE at ``A(0)``, ``B`` (:func:`sdre_cli.core.controllers.lqr_gain`),
        solved at construction (N m per unit of the state).

    Raises
    ------
    RiccatiError
        When the CARE at ``x = 0`` has no valid stabilising solution.
    """

    inertia: np.ndarray
    case: Case
    gain: np.ndarray = field(init=False, repr=False)
    name: ClassVar[str] = "lqr"

    def __post_init__(self) -> None:
        # Solved once here, in the parent: a worker gets the gain with the
        # pickled controller and never imports scipy.
        object.__setattr__(self, "gain", lqr_gain(self.inertia, self.case.q1, self.case.q2, self.case.r))

    def control_law(self, mean_motion_rad_s: float) -> ControlLaw:
        """The ``CONSTANT_GAIN`` pack of :mod:`sdre_cli.core.controllers`."""
        c = self.case
        return _cached_law(
            self, mean_motion_rad_s, lambda n: constant_gain_law(self.inertia, n, c.q1, c.q2, c.r, self.gain)
        )

    def simulate(self, scenario: Scenario, true_inertia: np.ndarray, keep_trajectory: bool = True) -> RunResult:
        """Run the closed loop on a plant with ``true_inertia`` (kg m^2); see :func:`simulate_closed_loop`."""
        return simulate_closed_loop(self, scenario, true_inertia, keep_trajectory)


@dataclass(frozen=True)
class OnlineSdreController:
    """The exact pointwise SDRE: the CARE at ``x`` solved at every control evaluation, nominal inertia.

    The same torque law as :class:`GainTableController`, feedforward terms included; only
    the gain differs: ``K(x) = R^-1 B' P(x)`` exactly instead of interpolated (docs/model.md §M12).

    Attributes
    ----------
    inertia : ndarray, shape (3, 3)
        The controller's (nominal) inertia (kg m^2), used in ``A(x)``, ``B`` and the feedforward terms.
    case : Case
        Weights of the CARE (paper eq. 26) and of the cost ``J`` (paper eq. 18).
    max_iter : int
        Most Newton steps per attempt of a solve (:data:`sdre_cli.core.care.MAX_ITER`).
    tol : float
        Convergence threshold of the relative CARE residual (:data:`sdre_cli.core.care.RESIDUAL_TOL`).
    """

    inertia: np.ndarray
    case: Case
    max_iter: int = MAX_ITER
    tol: float = RESIDUAL_TOL
    name: ClassVar[str] = "sdre-online"

    def control_law(self, mean_motion_rad_s: float) -> ControlLaw:
        """The ``ONLINE_SDRE`` pack of :mod:`sdre_cli.core.controllers`."""
        c = self.case
        return _cached_law(
            self,
            mean_motion_rad_s,
            lambda n: online_sdre_law(self.inertia, n, c.q1, c.q2, c.r, self.max_iter, self.tol),
        )

    def simulate(self, scenario: Scenario, true_inertia: np.ndarray, keep_trajectory: bool = True) -> RunResult:
        """Run the closed loop on a plant with ``true_inertia`` (kg m^2); see :func:`simulate_closed_loop`."""
        return simulate_closed_loop(self, scenario, true_inertia, keep_trajectory)


def make_controller(name: str, table: GainTable | None, inertia: np.ndarray, case: Case) -> Controller:
    """The controller ``name`` (:data:`CONTROLLERS`) for ``case`` with the nominal ``inertia`` (kg m^2).

    ``table`` is the case's gain table; ``"sdre-table"`` needs it, ``"lqr"`` and ``"sdre-online"``
    ignore it (None is fine).

    Raises
    ------
    ValueError
        For an unknown name, or ``"sdre-table"`` without a table.
    RiccatiError
        When the LQR's CARE has no valid stabilising solution.
    """
    if name == "sdre-table":
        if table is None:
            raise ValueError("controller 'sdre-table' needs a gain table")
        return GainTableController(table, inertia, case)
    if name == "lqr":
        return LqrController(inertia, case)
    if name == "sdre-online":
        return OnlineSdreController(inertia, case)
    raise ValueError(f"unknown controller {name!r}; known: {', '.join(CONTROLLERS)}")
