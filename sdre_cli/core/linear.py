"""The closed loop linearised at its equilibrium, broken at the plant input (docs/model.md §M14).

The closed loop of a run is the truth plant (docs/model.md §M2, §M2a) under the law's torque
(§M4 to §M6, §M10, §M12), ``xdot = F(x, c(x))`` with ``x = [sigma, omega_e]``. This module finds
its equilibrium ``x*`` and the three matrices of its linearisation there:

- the plant ``A = dF/dx`` (6x6, at fixed torque, with the run's true inertia, the orbit-rate
  terms and the disturbance's dependence on the state) and ``B = dF/dtau = [0; I_t^-1]`` (6x3);
- the controller's gain ``K = -dc/dx`` (3x6): the law's gain at ``x*`` plus the linearised
  feedforward terms (which use the nominal inertia) and the variation of the gain itself,
  ``K = K(x*) + [dK/dx_k x*]_k - d ff/dx``.

So ``tau = c(x*) - K dx``, the closed loop is ``A - B K`` and the loop broken at the plant input
is ``L(s) = K (sI - A)^-1 B``; with a zero-order hold of period ``T`` (§M11) it is the sampled
loop ``L(z) = K (zI - Ad)^-1 Bd`` with ``[Ad, Bd] = [I, 0] expm([[A, B], [0, 0]] T)``.

The law's derivatives are taken of the functions the kernel runs; the plant's and the
feedforward's, simple at an equilibrium, are written out:

- ``A``: analytic at ``omega_e* = 0`` (where every equilibrium is), from the derivatives of the
  orbit rate ``w = R(sigma) [0, -n, 0]`` (:func:`sdre_cli.core.attitude.mrp_rotate_jacobian`), the
  gyroscopic term (:func:`sdre_cli.core.dynamics.gyroscopic_jacobian`) and the disturbance
  (:func:`sdre_cli.core.disturbances.disturbance_jacobian`); ``tests/test_state_jacobians.py`` holds
  them to finite differences of the model written again in numpy. The plant is affine in ``tau``
  with a coefficient that does not depend on ``x``, so that is ``dF/dx`` at every torque.
- ``B``: read from the code, ``error_dynamics`` applies ``I_t^-1`` to the torque: the plant
  pack's own ``I_t_inv``.
- ``K(x*)``: the gain the law computes at ``x*`` (its ``law_work.gains`` after
  :func:`sdre_cli.core.engine.sample_torque_at`), exact.
- ``d ff/dx``: analytic as ``A``, of :func:`sdre_cli.core.dynamics.feedforward_torque` (the torque
  law's terms but the gain's, the controller's inertia).
- ``dK/dx_k``: for a gain table, exactly: the multilinear interpolation (§M6) is affine along
  each axis inside a cell, so its slope is the cell polynomial's derivative along that axis over
  the cell's width, taken only as ``K_lin`` needs it, times ``x*``
  (:func:`sdre_cli.core.gain_table.interp_cell_slope_terms`). Where ``x*_k``
  lies on a breakpoint (within :data:`NODE_TOL`; ``omega_e* = 0`` always does, at the paper grid's
  middle node) the interpolant has a kink and no derivative; the linearisation then takes the
  symmetric one, the mean of the two cells' slopes (what a central difference converges to), and 0
  outside the box (clamped). Its weight is ``|x*|``,
  a few 1e-5 at most. For ``sdre-online`` (a smooth ``K(x)``) central differences of the CARE
  solution, extrapolated; 0 for a constant gain.
- the actuator clip (§M10): an axis saturated at ``x*`` has a zero row in ``dc/dx``.

The online SDRE's slopes have truncation errors below 1e-11 relative; everything else is exact
to rounding. The tests hold the result to an independent finite difference of a separately
written right-hand side (``tests/test_margins.py``).

The equilibrium: ``sigma_dot = G(sigma) omega_e`` with ``G`` never singular gives
``omega_e* = 0`` exactly, so the three equations ``omegadot_e(sigma, 0) = 0`` are solved from
``sigma = 0`` (from a settled run's final attitude for the runner; the chord method, below). In a nominal run
without gravity gradient the origin is exact (the feedforward cancels the plant's terms there);
otherwise ``x*`` is within a fraction of a degree (§M4's ``K_s sigma* = tau_dist - S(w*) dI w*``).

The computation is compiled (:mod:`sdre_cli.core.linear_jit`, its only implementation): the
runner calls it once per run for the ``cl_`` columns of ``runs.parquet``
(:func:`~sdre_cli.core.linear_jit.linearise_loop`), and :func:`linearise` here for the
margins. The equilibrium's solve is the chord method: Newton's steps with one Jacobian, the closed
loop's at the start (the origin, or a settled run's final attitude; from its parts: no evaluation
of the law but the start's), within about ``|x*|``, a few 1e-4 relative, of the one at ``x*``, so
that each step gains four digits and costs one evaluation of the closed loop, but for the last
one, whose successor is predicted below the tolerance. The linearisation is then taken once, at
``x*``. CPU cost per
run: README, Speed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sdre_cli.core import linear_jit as _jit
from sdre_cli.core import poles as _poles
from sdre_cli.core.controllers import CONSTANT_GAIN, GAIN_TABLE, ONLINE_SDRE, interp_cache
from sdre_cli.core.linear_jit import NEWTON_MAX_ITER, NEWTON_TOL, NODE_TOL, ONLINE_FD_STEP
from sdre_cli.core.linear_pack import linear_pack

__all__ = [
    "NEWTON_MAX_ITER",
    "NEWTON_TOL",
    "NODE_TOL",
    "ONLINE_FD_STEP",
    "Linearisation",
    "linearise",
    "pole_figures",
    "zero_order_hold",
]


@dataclass(frozen=True)
class Linearisation:
    """The closed loop linearised at its equilibrium (module docstring).

    Attributes
    ----------
    x_eq : ndarray, shape (6,)
        Equilibrium ``[sigma*, omega_e*]`` (-, rad/s); ``omega_e* = 0``.
    tau_eq : ndarray, shape (3,)
        Torque applied there (N m).
    A, B : ndarray, shapes (6, 6), (6, 3)
        Plant at ``x*``: ``dF/dx`` (the state's rate per unit of the state; SI, omega in rad/s)
        and ``dF/dtau`` (rad/s^2 per N m).
    K : ndarray, shape (3, 6)
        Linearised controller, ``dtau = -K dx`` (N m per unit of the state).
    period_s : float or None
        Zero-order hold period (s); None: continuous.
    Ad, Bd : ndarray or None
        The plant discretised with the hold (shapes (6, 6), (6, 3)); None when continuous.
    newton_steps : int
        Chord (Newton) steps the equilibrium took.
    closed_loop_poles : ndarray, shape (6,), complex
        The poles of :attr:`closed_loop` (:meth:`poles`), as the ``cl_`` columns have them.
    """

    x_eq: np.ndarray
    tau_eq: np.ndarray
    A: np.ndarray
    B: np.ndarray
    K: np.ndarray
    period_s: float | None
    Ad: np.ndarray | None
    Bd: np.ndarray | None
    newton_steps: int
    closed_loop_poles: np.ndarray

    @property
    def closed_loop(self) -> np.ndarray:
        """The closed-loop matrix: ``A - B K`` (continuous) or ``Ad - Bd K`` (sampled), 6x6."""
        if self.period_s is None:
            return self.A - self.B @ self.K
        return self.Ad - self.Bd @ self.K

    def poles(self) -> np.ndarray:
        """Closed-loop poles: in ``s`` (1/s) when continuous, in ``z`` when sampled (6, complex), as
        the ``cl_`` columns have them (:func:`sdre_cli.core.linear_jit.linearise_loop`)."""
        return self.closed_loop_poles.copy()

    def continuous_poles(self) -> np.ndarray:
        """The poles as ``s`` (1/s): a sampled loop's ``z`` mapped by ``s = ln(z) / T`` (principal branch)."""
        return _poles.continuous_poles(self.poles(), self.period_s or 0.0)

    def equilibrium_angle_deg(self) -> float:
        """Principal angle of the equilibrium attitude, ``4 atan|sigma*|`` (deg)."""
        return math.degrees(4.0 * math.atan(float(np.linalg.norm(self.x_eq[:3]))))


def pole_figures(s_poles: np.ndarray) -> tuple[float, float]:
    """Slowest time constant (s) and least damping ratio of closed-loop poles ``s`` (1/s).

    The time constant of a pole is ``-1 / Re s``; ``inf`` when some pole has ``Re s >= 0`` (the
    loop is not asymptotically stable). The damping ratio is ``-Re s / |s|`` (1 for a real stable
    pole, negative for an unstable one; a pole at ``s = -inf``, a sampled loop's ``z = 0``, has 1).
    Both are NaN when a pole's real part is NaN. The compiled :func:`sdre_cli.core.poles.pole_figures`,
    which the ``cl_`` columns use.
    """
    slowest, zeta = _poles.pole_figures(np.ascontiguousarray(s_poles, dtype=np.complex128).ravel())
    return float(slowest), float(zeta)


def linearise(plant, law) -> Linearisation:
    """The closed loop of ``law`` on ``plant`` linearised at its equilibrium (module docstring).

    Parameters
    ----------
    plant : Plant
        The truth plant (:func:`sdre_cli.core.engine.make_plant`): true inertia, mean motion, disturbance.
    law : ControlLaw
        The control law with its actuator (:func:`sdre_cli.core.controllers.with_actuator`); a
        ``hold_period > 0`` gives the sampled loop.

    Raises
    ------
    ArithmeticError
        When the equilibrium is not found (a loop without one near the origin).
    """
    if law.kind not in (GAIN_TABLE, CONSTANT_GAIN, ONLINE_SDRE):
        raise ValueError(f"linearise: law kind {law.kind} has no linearisation")
    out = np.empty(_jit.LINEAR_OUT_SIZE)
    pack = linear_pack(plant, law, interp_cache(law))  # the runs' cells: those of a settled run's end
    status, _, _, steps = _jit.linearise_loop(pack, np.zeros((1, 3)), out)  # from the origin
    if status != _jit.LIN_OK:
        raise ArithmeticError(f"the closed loop's equilibrium: {_jit.LIN_STATUS_REASONS[status]}")
    parts, o = {}, 0
    for name, shape in _jit.LINEAR_OUT_FIELDS:
        size = math.prod(shape)
        parts[name] = out[o : o + size].reshape(shape).copy()
        o += size
    x, tau, A, B, K, Ad, Bd = (parts[n] for n in ("x_eq", "tau_eq", "A", "B", "K", "Ad", "Bd"))
    poles = parts["poles_real"] + 1j * parts["poles_imag"]
    if law.hold_period > 0.0:
        return Linearisation(x, tau, A, B, K, float(law.hold_period), Ad, Bd, int(steps), poles)
    return Linearisation(x, tau, A, B, K, None, None, None, int(steps), poles)


def zero_order_hold(A: np.ndarray, B: np.ndarray, period_s: float) -> tuple[np.ndarray, np.ndarray]:
    """The plant ``(A, B)`` sampled with a zero-order hold of ``period_s`` (s): ``(Ad, Bd)``.

    ``expm([[A, B], [0, 0]] T) = [[Ad, Bd], [0, I]]`` (Van Loan), compiled
    (:func:`sdre_cli.core.poles.zero_order_hold`, a scaled Pade approximant).
    """
    A = np.ascontiguousarray(A, dtype=float)
    B = np.ascontiguousarray(B, dtype=float)
    return _poles.zero_order_hold(A, B, float(period_s))
