"""One closed-loop run: a controller, a true inertia, a scenario.

The controller is a replaceable part of a run. :class:`GainTableController`
is the paper's interpolated SDRE; a constant-gain LQR is the same controller
on a table that holds one gain, and further variants implement the same
``simulate`` method.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from sdre_cli.core.engine import STATUS_NONFINITE, STATUS_OK, STATUS_REASONS, simulate_kernel
from sdre_cli.core.gain_table import GainTable
from sdre_cli.core.inertia import check_inertia
from sdre_cli.core.metrics import METRIC_UNITS, run_metrics
from sdre_cli.study.config import Case, Simulation, StudyConfig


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
    """

    sigma0: np.ndarray
    omega0_rad_s: np.ndarray
    mean_motion_rad_s: float
    simulation: Simulation
    settle_threshold_deg: float = 1.0

    @classmethod
    def from_config(cls, cfg: StudyConfig) -> Scenario:
        """The scenario of a study config."""
        return cls(
            sigma0=cfg.sigma0,
            omega0_rad_s=cfg.omega0_rad_s,
            mean_motion_rad_s=cfg.mean_motion_rad_s,
            simulation=cfg.simulation,
            settle_threshold_deg=cfg.requirements.settle_threshold_deg,
        )


@dataclass
class RunResult:
    """Samples and metrics of one run.

    Attributes
    ----------
    t : ndarray, shape (N,)
        Sample times (s).
    sigma : ndarray, shape (N, 3)
        MRP relative to the orbit frame, ``|sigma| <= 1``.
    omega_e : ndarray, shape (N, 3)
        ``omega_ob^b`` (rad/s).
    tau : ndarray, shape (N, 3)
        Applied torque (N m).
    status : str
        ``"ok"`` or ``"failed"``.
    reason : str
        Why a run failed ("" when ok).
    metrics : dict
        See :mod:`sdre_cli.core.metrics`.
    """

    t: np.ndarray
    sigma: np.ndarray
    omega_e: np.ndarray
    tau: np.ndarray
    status: str
    reason: str
    metrics: dict = field(default_factory=dict)
    n_steps: int = 0
    n_rejected: int = 0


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

    def simulate(self, scenario: Scenario, true_inertia: np.ndarray) -> RunResult:
        """Run the closed loop on a plant with ``true_inertia`` (kg m^2).

        Never raises for a run that goes wrong numerically: such a run has
        ``status == "failed"`` and a reason.

        Raises
        ------
        InertiaError
            When ``true_inertia`` is not physical (checked before integrating).
        """
        I_t = check_inertia(true_inertia, "true inertia")
        sim = scenario.simulation
        t = sim.output_times()
        sigma = np.empty((len(t), 3))
        omega = np.empty((len(t), 3))
        tau = np.empty((len(t), 3))
        bp, off, values = self.table.kernel_args()
        status, t_end, cost, effort, n_steps, n_rej = simulate_kernel(
            np.asarray(scenario.sigma0, dtype=float),
            np.asarray(scenario.omega0_rad_s, dtype=float),
            np.ascontiguousarray(self.inertia, dtype=float),
            np.ascontiguousarray(I_t),
            float(scenario.mean_motion_rad_s),
            bp,
            off,
            values,
            np.array([self.case.q1, self.case.q2, self.case.r]),
            t,
            sim.rtol,
            sim.atol_sigma,
            sim.atol_omega_rad_s,
            sim.max_steps,
            sim.omega_limit_rad_s,
            sigma,
            omega,
            tau,
        )
        ok = status == STATUS_OK and bool(np.isfinite(tau[-1]).all() and np.isfinite(sigma[-1]).all())
        if status == STATUS_OK and not ok:
            status = STATUS_NONFINITE
        reason = "" if ok else f"{STATUS_REASONS.get(status, 'unknown failure')} at t={t_end:.6g} s"
        good = slice(None) if ok else np.all(np.isfinite(sigma), axis=1) & np.all(np.isfinite(tau), axis=1)
        if ok or good.any():
            metrics = run_metrics(t[good], sigma[good], tau[good], effort, cost, scenario.settle_threshold_deg)
        else:
            metrics = {k: float("nan") for k in METRIC_UNITS}
        if not ok:
            metrics["settling_time_s"] = float("nan")
        return RunResult(t, sigma, omega, tau, "ok" if ok else "failed", reason, metrics, n_steps, n_rej)
