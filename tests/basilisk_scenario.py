"""The paper scenario flown in Basilisk with sdre's own controller (issue #14; imported only when bsk is there).

Basilisk integrates the rigid body in the inertial frame ``N`` with its own orbit, its own MRP
kinematics and its own gravity-gradient effector. Only the control law is sdre's: a Python
flight-software module (:class:`SdreFlightSoftware`) reads Basilisk's spacecraft state at each
control instant ``t_k = k T_c``, forms the attitude relative to the orbit frame, calls sdre's
compiled law (:func:`sdre_cli.core.controllers.applied_torque`) with the pack that
:meth:`~sdre_cli.study.simulate.GainTableController.control_law` builds, and writes the torque to
an ``extForceTorque`` effector, which holds it until ``t_(k+1)`` (the zero-order hold of
docs/model.md §M11).

The orbit frame ``O`` is built from Basilisk's own ``r_BN_N`` and ``v_BN_N``, never from sdre's
formulas: ``z_o = -r/|r|`` (nadir), ``y_o = -h/|h|`` with ``h = r x v`` (minus the orbit normal),
``x_o = y_o x z_o`` (along track); it turns at ``omega_ON = h / |r|^2`` (exact for a Kepler orbit).
Then ``[BO] = [BN][ON]'``, ``sigma_BO`` from ``[BO]``, ``omega_BO = omega_BN - [BN] omega_ON^N``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from Basilisk.architecture import messaging, sysModel
from Basilisk.simulation import GravityGradientEffector, extForceTorque, spacecraft, svIntegrators
from Basilisk.utilities import RigidBodyKinematics as rbk
from Basilisk.utilities import SimulationBaseClass, macros, simIncludeGravBody
from numba import njit

from sdre_cli.core.controllers import ControlLaw, applied_torque, law_workspace
from sdre_cli.core.orbit import MU_EARTH_M3_S2, R_EARTH_M
from sdre_cli.study.config import StudyConfig
from sdre_cli.study.simulate import Controller, RunResult, Scenario, simulate_closed_loop

CONTROL_PERIOD_S = 0.1
"""The sampled controller's period of every cross-validation run (s)."""

SDRE_TOLERANCES = {"rtol": 1e-10, "atol_sigma": 1e-13, "atol_omega_rad_s": 1e-15}
"""sdre's step control for the comparison, tighter than the defaults (1e-7, 1e-9, 1e-11) so that sdre's
own integration error is far below the tolerances of the comparison."""

INTEGRATORS = ("rk4", "rkf45", "rkf78")
"""Basilisk state integrators :func:`fly` knows: fixed-step RK4 (Basilisk's default) and the
variable-step ``svIntegratorRKF45`` / ``svIntegratorRKF78``."""


@dataclass
class BasiliskRun:
    """Histories at the control instants ``t_k`` (what the flight software saw and commanded).

    Attributes
    ----------
    t : ndarray, shape (N,)
        Control instants (s), from Basilisk's integer-nanosecond clock.
    sigma : ndarray, shape (N, 3)
        ``sigma_BO``, MRP of the body relative to the orbit frame, ``|sigma| <= 1``.
    omega_e : ndarray, shape (N, 3)
        ``omega_BO`` in body axes (rad/s).
    tau : ndarray, shape (N, 3)
        Torque commanded at ``t_k`` and held over ``[t_k, t_(k+1))`` (N m, body axes); the last
        row's, at the horizon's end, is commanded but never applied.
    radius_m : ndarray, shape (N,)
        ``|r_BN|`` (m), to show the orbit stayed circular.
    """

    t: np.ndarray
    sigma: np.ndarray
    omega_e: np.ndarray
    tau: np.ndarray
    radius_m: np.ndarray


def orbit_frame(r_N: np.ndarray, v_N: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``[ON]`` (rows: the orbit axes in ``N`` components) and ``omega_ON^N`` (rad/s) from position and velocity.

    ``z_o`` to nadir, ``y_o = -h/|h|``, ``x_o = y_o x z_o`` along track (docs/model.md §M1's orbit
    frame, in which ``omega_io^o = [0, -n, 0]`` on a circular orbit).
    """
    C_ON = np.empty((3, 3))
    omega_ON_N = np.empty(3)
    _orbit_frame(np.asarray(r_N, dtype=float), np.asarray(v_N, dtype=float), C_ON, omega_ON_N)
    return C_ON, omega_ON_N


# The flight software runs 30 000 times a run; in numpy (or Basilisk's pure-Python
# RigidBodyKinematics) these few 3x3 operations cost ~150 us a call, in numba ~2 us.
# test_basilisk.py checks them against RigidBodyKinematics.


@njit(cache=True)
def _cross(a, b, out) -> None:
    out[0] = a[1] * b[2] - a[2] * b[1]
    out[1] = a[2] * b[0] - a[0] * b[2]
    out[2] = a[0] * b[1] - a[1] * b[0]


@njit(cache=True)
def _orbit_frame(r, v, C_ON, omega_ON_N) -> None:
    h = np.empty(3)
    _cross(r, v, h)
    r2 = r[0] * r[0] + r[1] * r[1] + r[2] * r[2]
    rn = np.sqrt(r2)
    hn = np.sqrt(h[0] * h[0] + h[1] * h[1] + h[2] * h[2])
    for i in range(3):
        C_ON[2, i] = -r[i] / rn
        C_ON[1, i] = -h[i] / hn
        omega_ON_N[i] = h[i] / r2
    x = np.empty(3)
    _cross(C_ON[1], C_ON[2], x)
    for i in range(3):
        C_ON[0, i] = x[i]


@njit(cache=True)
def mrp_to_dcm(sigma) -> np.ndarray:
    """Passive DCM ``[BN]`` of the MRP ``sigma``: ``I + (8 S^2 - 4 (1 - s^2) S) / (1 + s^2)^2``, ``S = skew(sigma)``."""
    s2 = sigma[0] * sigma[0] + sigma[1] * sigma[1] + sigma[2] * sigma[2]
    S = np.array([[0.0, -sigma[2], sigma[1]], [sigma[2], 0.0, -sigma[0]], [-sigma[1], sigma[0], 0.0]])
    return np.eye(3) + (8.0 * (S @ S) - 4.0 * (1.0 - s2) * S) / (1.0 + s2) ** 2


@njit(cache=True)
def dcm_to_mrp(C) -> np.ndarray:
    """The MRP (``|sigma| <= 1``) of a passive DCM, through the Euler parameters (Sheppard's method)."""
    tr = C[0, 0] + C[1, 1] + C[2, 2]
    b2 = np.array([1.0 + tr, 1.0 + 2.0 * C[0, 0] - tr, 1.0 + 2.0 * C[1, 1] - tr, 1.0 + 2.0 * C[2, 2] - tr]) / 4.0
    k = np.argmax(b2)
    b = np.empty(4)
    bk = np.sqrt(b2[k])
    if k == 0:
        b[0] = bk
        b[1] = (C[1, 2] - C[2, 1]) / (4.0 * bk)
        b[2] = (C[2, 0] - C[0, 2]) / (4.0 * bk)
        b[3] = (C[0, 1] - C[1, 0]) / (4.0 * bk)
    elif k == 1:
        b[1] = bk
        b[0] = (C[1, 2] - C[2, 1]) / (4.0 * bk)
        b[2] = (C[0, 1] + C[1, 0]) / (4.0 * bk)
        b[3] = (C[2, 0] + C[0, 2]) / (4.0 * bk)
    elif k == 2:
        b[2] = bk
        b[0] = (C[2, 0] - C[0, 2]) / (4.0 * bk)
        b[1] = (C[0, 1] + C[1, 0]) / (4.0 * bk)
        b[3] = (C[1, 2] + C[2, 1]) / (4.0 * bk)
    else:
        b[3] = bk
        b[0] = (C[0, 1] - C[1, 0]) / (4.0 * bk)
        b[1] = (C[2, 0] + C[0, 2]) / (4.0 * bk)
        b[2] = (C[1, 2] + C[2, 1]) / (4.0 * bk)
    if b[0] < 0.0:
        b = -b  # the short way round: |sigma| <= 1
    return b[1:] / (1.0 + b[0])


@njit(cache=True)
def relative_state(r_N, v_N, sigma_BN, omega_BN_B):
    """``sigma_BO`` (``|sigma| <= 1``) and ``omega_BO^B`` (rad/s) from Basilisk's inertial state.

    ``[BO] = [BN][ON]'`` and ``omega_BO = omega_BN - [BN] omega_ON^N`` with the orbit frame of
    :func:`orbit_frame`.
    """
    C_ON = np.empty((3, 3))
    omega_ON_N = np.empty(3)
    _orbit_frame(r_N, v_N, C_ON, omega_ON_N)
    C_BN = mrp_to_dcm(sigma_BN)
    return dcm_to_mrp(C_BN @ C_ON.T), omega_BN_B - C_BN @ omega_ON_N


class SdreFlightSoftware(sysModel.SysModel):
    """Flight software: sdre's control law on Basilisk's state, once per control period.

    Parameters
    ----------
    law : ControlLaw
        sdre's continuous pack (``hold_period = 0``): the hold is this module's period, the
        torque it writes being held by the effector until the next call.
    """

    def __init__(self, law: ControlLaw):
        super().__init__()
        self.ModelTag = "sdreFsw"
        self.stateInMsg = messaging.SCStatesMsgReader()
        self.cmdTorqueOutMsg = messaging.CmdTorqueBodyMsg()
        self.law = law
        self.work = law_workspace(law)
        self.law_state = np.zeros(0)
        self.payload = messaging.CmdTorqueBodyMsgPayload()
        self.rows: list[tuple] = []
        self.stale_reads = 0

    def Reset(self, CurrentSimNanos):
        self.rows = []
        self.stale_reads = 0

    def UpdateState(self, CurrentSimNanos):
        state = self.stateInMsg()
        # The law must see the state at t_k itself: the dynamics task runs first at each instant.
        if self.stateInMsg.timeWritten() != CurrentSimNanos:
            self.stale_reads += 1
        r = np.array(state.r_BN_N, dtype=float)
        sigma_BO, omega_BO_B = relative_state(
            r,
            np.array(state.v_BN_N, dtype=float),
            np.array(state.sigma_BN, dtype=float),
            np.array(state.omega_BN_B, dtype=float),
        )
        t = CurrentSimNanos * 1e-9
        tau, _, _ = applied_torque(self.law, self.law_state, t, sigma_BO, omega_BO_B, self.work)
        self.payload.torqueRequestBody = [float(tau[0]), float(tau[1]), float(tau[2])]
        self.cmdTorqueOutMsg.write(self.payload, CurrentSimNanos, self.moduleID)
        self.rows.append((CurrentSimNanos, *sigma_BO, *omega_BO_B, *tau, float(np.sqrt(r @ r))))


def fly(
    law: ControlLaw,
    true_inertia: np.ndarray,
    sigma0_BO: np.ndarray,
    omega0_BO_B: np.ndarray,
    mu_m3_s2: float,
    radius_m: float,
    horizon_s: float,
    control_period_s: float,
    dynamics_step_s: float,
    gravity_gradient: bool = False,
    integrator: str = "rk4",
    rel_tol: float = 1e-12,
    abs_tol: float = 1e-14,
) -> BasiliskRun:
    """Fly one closed-loop run in Basilisk.

    Parameters
    ----------
    law : ControlLaw
        sdre's continuous control-law pack (the flight software's).
    true_inertia : ndarray, shape (3, 3)
        The spacecraft's inertia about its centre of mass (kg m^2).
    sigma0_BO, omega0_BO_B : ndarray, shape (3,)
        Initial MRP relative to the orbit frame and ``omega_BO`` (rad/s, body axes).
    mu_m3_s2, radius_m : float
        Earth's gravitational parameter (m^3/s^2) and the circular orbit's radius (m), sdre's.
    horizon_s, control_period_s, dynamics_step_s : float
        Run length, flight-software period and Basilisk's dynamics step (s); the step must
        divide the period so the torque changes only at step ends.
    gravity_gradient : bool
        Add Basilisk's ``GravityGradientEffector``.
    integrator : str
        One of :data:`INTEGRATORS`.
    rel_tol, abs_tol : float
        Tolerances of the variable-step integrators (ignored by RK4).
    """
    if integrator not in INTEGRATORS:
        raise ValueError(f"integrator must be one of {INTEGRATORS}, got {integrator!r}")
    sim = SimulationBaseClass.SimBaseClass()
    proc = sim.CreateNewProcess("proc")
    # Higher priority runs first at an instant: the dynamics integrate up to t_k and publish the
    # state, then the flight software computes the torque held over [t_k, t_k + T_c).
    proc.addTask(sim.CreateNewTask("dynamics", macros.sec2nano(dynamics_step_s)), 200)
    proc.addTask(sim.CreateNewTask("fsw", macros.sec2nano(control_period_s)), 100)

    sc = spacecraft.Spacecraft()
    sc.ModelTag = "sdreSc"
    sc.hub.mHub = 100.0  # with the centre of mass at B the mass enters neither the attitude nor the gravity gradient
    sc.hub.r_BcB_B = [[0.0], [0.0], [0.0]]
    sc.hub.IHubPntBc_B = np.asarray(true_inertia, dtype=float).tolist()
    if integrator != "rk4":
        integ = (svIntegrators.svIntegratorRKF45 if integrator == "rkf45" else svIntegrators.svIntegratorRKF78)(sc)
        integ.relTol = rel_tol
        integ.absTol = abs_tol
        sc.setIntegrator(integ)
    sim.AddModelToTask("dynamics", sc)

    grav = simIncludeGravBody.gravBodyFactory()
    earth = grav.createEarth()
    earth.isCentralBody = True
    earth.mu = mu_m3_s2  # sdre's (WGS-84); Basilisk's default differs in the 10th digit
    grav.addBodiesTo(sc)

    # The circular orbit: r along N x, v along N y (a = sdre's semi-major axis).
    r0 = np.array([radius_m, 0.0, 0.0])
    v0 = np.array([0.0, np.sqrt(mu_m3_s2 / radius_m), 0.0])
    C_ON, omega_ON_N = orbit_frame(r0, v0)
    C_BO0 = np.asarray(rbk.MRP2C(np.asarray(sigma0_BO, dtype=float)))
    C_BN0 = C_BO0 @ C_ON
    sc.hub.r_CN_NInit = r0.reshape(3, 1).tolist()
    sc.hub.v_CN_NInit = v0.reshape(3, 1).tolist()
    sc.hub.sigma_BNInit = np.asarray(rbk.C2MRP(C_BN0), dtype=float).reshape(3, 1).tolist()
    sc.hub.omega_BN_BInit = (np.asarray(omega0_BO_B, dtype=float) + C_BN0 @ omega_ON_N).reshape(3, 1).tolist()

    ext = extForceTorque.ExtForceTorque()
    ext.ModelTag = "sdreTorque"
    sc.addDynamicEffector(ext)

    if gravity_gradient:
        gg = GravityGradientEffector.GravityGradientEffector()
        gg.ModelTag = "gravityGradient"
        gg.addPlanetName(earth.planetName)
        sc.addDynamicEffector(gg)
        sim.AddModelToTask("dynamics", gg)

    fsw = SdreFlightSoftware(law)
    fsw.stateInMsg.subscribeTo(sc.scStateOutMsg)
    ext.cmdTorqueInMsg.subscribeTo(fsw.cmdTorqueOutMsg)
    # The effector latches its input message in its own UpdateState: run it right after the
    # flight software in the same task (lower model priority), or the torque would lag one period.
    sim.AddModelToTask("fsw", fsw, ModelPriority=20)
    sim.AddModelToTask("fsw", ext, ModelPriority=10)

    sim.InitializeSimulation()
    sim.ConfigureStopTime(macros.sec2nano(horizon_s))
    sim.ExecuteSimulation()
    if fsw.stale_reads:
        raise RuntimeError(f"the flight software read a stale state {fsw.stale_reads} times")
    rows = np.array(fsw.rows)
    return BasiliskRun(
        t=rows[:, 0] * 1e-9, sigma=rows[:, 1:4], omega_e=rows[:, 4:7], tau=rows[:, 7:10], radius_m=rows[:, 10]
    )


def sdre_reference(
    cfg: StudyConfig, controller: Controller, true_inertia: np.ndarray, gravity_gradient: bool
) -> RunResult:
    """sdre's sampled-controller run of ``cfg`` (control period :data:`CONTROL_PERIOD_S`), tight tolerances."""
    sim = dataclasses.replace(cfg.simulation, max_steps=2_000_000, **SDRE_TOLERANCES)
    scenario = dataclasses.replace(
        Scenario.from_config(cfg), simulation=sim, control_period_s=CONTROL_PERIOD_S, gravity_gradient=gravity_gradient
    )
    res = simulate_closed_loop(controller, scenario, true_inertia)
    if res.status != "ok":
        raise RuntimeError(f"sdre's reference run failed: {res.reason}")
    return res


def fly_config(
    cfg: StudyConfig,
    controller: Controller,
    true_inertia: np.ndarray,
    gravity_gradient: bool,
    dynamics_step_s: float,
    integrator: str = "rk4",
) -> BasiliskRun:
    """:func:`fly` on ``cfg``'s orbit and initial state with ``controller``'s law and sdre's Earth constants.

    The radius is sdre's semi-major axis ``R_EARTH_M + altitude`` (:func:`sdre_cli.core.orbit.mean_motion`)
    and ``mu`` sdre's :data:`~sdre_cli.core.orbit.MU_EARTH_M3_S2`; the law's ``n`` is the config's.
    """
    return fly(
        controller.control_law(cfg.mean_motion_rad_s),
        true_inertia,
        cfg.sigma0,
        cfg.omega0_rad_s,
        MU_EARTH_M3_S2,
        R_EARTH_M + cfg.altitude_km * 1e3,
        cfg.simulation.horizon_s,
        CONTROL_PERIOD_S,
        dynamics_step_s,
        gravity_gradient=gravity_gradient,
        integrator=integrator,
    )


def max_differences(run: BasiliskRun, ref: RunResult) -> tuple[float, float]:
    """Largest ``|d sigma|`` and ``|d tau|`` (N m), over all axes, at sdre's output samples.

    Every sdre sample must be one of Basilisk's control instants (matched on Basilisk's integer
    nanoseconds). An sdre sample stores the torque the plant feels over the interval it opens
    (docs/model.md §M11): the flight software's row at that instant, the torque it holds from then
    on. The sample at the horizon's end opens no interval and stores the torque of the last one, the
    one it closes: the row of the instant before. The flight software's row at the end commands a
    torque that no step of Basilisk's applies, and is compared with nothing.
    """
    ns = np.round(run.t * 1e9).astype(np.int64)
    want = np.round(ref.t * 1e9).astype(np.int64)
    idx = np.searchsorted(ns, want)
    if np.any(idx >= ns.size) or np.any(ns[np.minimum(idx, ns.size - 1)] != want):
        raise ValueError("sdre's output samples are not all Basilisk control instants")
    if ns[-1] != want[-1] or idx[-1] == 0:
        raise ValueError("sdre's last sample is not Basilisk's last control instant, after a first one")
    held = idx.copy()
    held[-1] -= 1
    d_sigma = float(np.max(np.abs(run.sigma[idx] - ref.sigma)))
    d_tau = float(np.max(np.abs(run.tau[held] - ref.tau)))
    return d_sigma, d_tau
