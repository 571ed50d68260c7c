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

No equation of the model is written again here: every derivative is taken of the functions the
kernel runs, and the way each one is taken is chosen for its accuracy:

- ``A``: central differences of :func:`sdre_cli.core.engine.closed_loop_rhs` under a law that
  applies no torque (gain 0, feedforward inertia 0): exactly the plant at ``tau = 0``. The plant
  is affine in ``tau`` with a coefficient that does not depend on ``x``, so that is ``dF/dx`` at
  every torque. Richardson's extrapolation of steps ``h`` and ``h/2`` (:data:`FD_STEP`) leaves an
  ``O(h^4)`` truncation error (``F`` is smooth; quadratic, so exact, in ``omega_e``).
- ``B``: read from the code, ``error_dynamics`` applies ``I_t^-1`` to the torque: the plant
  pack's own ``I_t_inv``.
- ``K(x*)``: the gain the law computes at ``x*`` (its ``law_work.gains`` after
  :func:`sdre_cli.core.engine.sample_torque_at`), exact.
- ``d ff/dx``: central differences, extrapolated as for ``A``, of
  :func:`sdre_cli.core.dynamics.torque_law` with a zero gain, the feedforward alone.
- ``dK/dx_k``: for a gain table, exactly: the multilinear interpolation (§M6) is affine along
  each axis inside a cell, so its slope is the difference of :func:`interp_gains` at the cell's
  two faces over the cell's width. Where ``x*_k`` lies on a breakpoint (within :data:`NODE_TOL`;
  ``omega_e* = 0`` always does, at the paper grid's middle node) the interpolant has a kink and
  no derivative; the linearisation then takes the symmetric one, the mean of the two cells' slopes (what a
  central difference converges to), and 0 outside the box (clamped). Its weight is ``|x*|``,
  a few 1e-5 at most. For ``sdre-online`` (a smooth ``K(x)``) central differences of the CARE
  solution, extrapolated; 0 for a constant gain.
- the actuator clip (§M10): an axis saturated at ``x*`` has a zero row in ``dc/dx``.

The truncation errors are below 1e-11 relative to the largest entry of each block, and
rounding adds about ``1e-16 |F| / h``; the tests hold the result to an independent finite
difference of a separately written right-hand side (``tests/test_margins.py``).

The equilibrium: ``sigma_dot = G(sigma) omega_e`` with ``G`` never singular gives
``omega_e* = 0`` exactly, so Newton's method solves the three equations ``omegadot_e(sigma, 0) = 0``
from ``sigma = 0``, with the Jacobian of the linearisation at each iterate. In a nominal run
without gravity gradient the origin is exact (the feedforward cancels the plant's terms there);
otherwise ``x*`` is within a fraction of a degree (§M4's ``K_s sigma* = tau_dist - S(w*) dI w*``).

Every evaluation goes through compiled functions the kernel already has (no new compile but
``torque_law``'s, once); the matrices are numpy arrays, and ``scipy.linalg.expm`` is imported only
for a sampled loop. CPU cost from Python (case 2): about 1 ms at an exact origin, 2 to 5 ms with a
Newton solve (three linearisations of about 60 evaluations, mostly call overhead), and 4 to 9 ms
more for a sampled loop.

Per run in compiled code (the ``cl_`` columns): the loop here is plain arithmetic over functions
that are already compiled, so numba compiles it as it is; what a kernel without reference
counting lacks is an allocation-free 6x6 eigenvalue solver (a Hessenberg QR; or the figures are
computed in ``simulate_kernel``'s frame, which allocates) and, for a sampled loop, ``expm``
(a Pade scaling and squaring of the 9x9 block matrix). Inlined, an evaluation costs well under a
microsecond; to stay within a few per cent of a 1.2 ms table run, the Newton steps would reuse the
Jacobian at the origin (it moves by ``|x*|``, about 1e-4 relative, so each step gains four digits)
and only the final linearisation be taken afresh.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sdre_cli.core.controllers import (
    CONSTANT_GAIN,
    GAIN_TABLE,
    ONLINE_SDRE,
    constant_gain_law,
    initial_law_state,
    law_workspace,
)
from sdre_cli.core.dynamics import torque_law
from sdre_cli.core.engine import closed_loop_rhs, make_samples, sample_torque_at
from sdre_cli.core.gain_table import interp_gains, interp_workspace
from sdre_cli.core.metrics import sample_metrics

FD_STEP = 1e-3
"""First step of the central differences (``sigma`` dimensionless, ``omega_e`` in rad/s), halved once
for Richardson's extrapolation. ``F`` and the feedforward vary on the scale 1 of ``sigma`` and are
quadratic in ``omega_e``, so the truncation error is about ``h^4 = 1e-12`` relative, and rounding
``1e-16 |F| / h``."""

ONLINE_FD_STEP = 1e-4
"""First step of the central differences of the ``sdre-online`` gain ``K(x)`` (CARE solved to
1e-13 relative residual: a noise of 1e-9 relative in the slope, which ``|x*|`` then multiplies)."""

NODE_TOL = 1e-9
"""A state coordinate within this fraction of its axis's span from a breakpoint counts as on it
(:func:`_table_gain_slopes`): the kink is then closer than any perturbation the linearisation
stands for, and the symmetric slope is the one a central difference sees."""

NEWTON_MAX_ITER = 12
"""Most Newton steps of the equilibrium solve (it takes 2 to 4)."""

NEWTON_TOL = 1e-15
"""The equilibrium's Newton solve stops when a step moves ``sigma`` by less than this (4e-15 rad)."""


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
        Newton steps the equilibrium took.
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

    @property
    def closed_loop(self) -> np.ndarray:
        """The closed-loop matrix: ``A - B K`` (continuous) or ``Ad - Bd K`` (sampled), 6x6."""
        if self.period_s is None:
            return self.A - self.B @ self.K
        return self.Ad - self.Bd @ self.K

    def poles(self) -> np.ndarray:
        """Closed-loop poles: in ``s`` (1/s) when continuous, in ``z`` when sampled (6, complex)."""
        return np.linalg.eigvals(self.closed_loop)

    def continuous_poles(self) -> np.ndarray:
        """The poles as ``s`` (1/s): a sampled loop's ``z`` mapped by ``s = ln(z) / T`` (principal branch)."""
        p = self.poles()
        if self.period_s is None:
            return p
        with np.errstate(divide="ignore"):
            return np.log(p.astype(complex)) / self.period_s

    def equilibrium_angle_deg(self) -> float:
        """Principal angle of the equilibrium attitude, ``4 atan|sigma*|`` (deg)."""
        return math.degrees(4.0 * math.atan(float(np.linalg.norm(self.x_eq[:3]))))


def pole_figures(s_poles: np.ndarray) -> tuple[float, float]:
    """Slowest time constant (s) and least damping ratio of closed-loop poles ``s`` (1/s).

    The time constant of a pole is ``-1 / Re s``; ``inf`` when some pole has ``Re s >= 0`` (the
    loop is not asymptotically stable). The damping ratio is ``-Re s / |s|`` (1 for a real stable
    pole, negative for an unstable one; a pole at ``s = -inf``, a sampled loop's ``z = 0``, has 1).
    """
    s = np.asarray(s_poles, dtype=complex)
    re = s.real
    if np.any(re >= 0.0):
        slowest = math.inf
    else:
        slowest = float(np.max(-1.0 / re))
    mag = np.abs(s)
    with np.errstate(invalid="ignore"):
        zeta = np.where(np.isinf(mag), 1.0, np.where(mag > 0.0, -re / np.where(mag > 0.0, mag, 1.0), 0.0))
    return slowest, float(np.min(zeta))


class _Evaluator:
    """The kernel's compiled functions at arbitrary states, on scratch buffers of one law and plant."""

    def __init__(self, plant, law) -> None:
        # The law without its hold: the sampled law computes its command with the continuous one
        # (docs/model.md §M11), and the hold is the discretisation's business.
        self.law = law._replace(hold_period=0.0)
        self.plant = plant
        self.work = law_workspace(self.law)
        self.state = initial_law_state(self.law)
        self.samples = make_samples(np.zeros(1))
        self.metrics = sample_metrics(1.0)
        self.y = np.zeros(8)
        self.dy = np.empty(8)
        # No torque at all: gain 0 and a zero feedforward inertia (every feedforward term has I_c).
        q = self.law.weights_q1_q2_r
        self.null_law = constant_gain_law(np.zeros((3, 3)), self.law.n, q[0], q[1], q[2], np.zeros((3, 6)))
        self.null_state = initial_law_state(self.null_law)
        self.null_work = law_workspace(constant_gain_law(np.eye(3), self.law.n, 1.0, 1.0, 1.0, np.zeros((3, 6))))
        self.zero_gain = np.zeros((3, 6))

    def closed_loop(self, x: np.ndarray) -> np.ndarray:
        """``[sigma_dot, omegadot_e]`` of the closed loop at ``x`` (the kernel's right-hand side)."""
        if self.law.kind == ONLINE_SDRE:
            self.state[:] = 0.0  # a cold solve: the same gain whatever was evaluated before
        self.y[:6] = x
        closed_loop_rhs(0.0, self.y, self.plant, self.law, self.state, self.work, self.dy)
        return self.dy[:6].copy()

    def plant_rhs(self, x: np.ndarray) -> np.ndarray:
        """The truth plant's ``[sigma_dot, omegadot_e]`` at ``x`` under no control torque."""
        self.y[:6] = x
        closed_loop_rhs(0.0, self.y, self.plant, self.null_law, self.null_state, self.null_work, self.dy)
        return self.dy[:6].copy()

    def law_at(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Applied torque, command (N m) and gain ``K(x)`` (3x6) of the law at ``x`` (``|sigma| <= 1``)."""
        if self.law.kind == ONLINE_SDRE:
            self.state[:] = 0.0
        sample_torque_at(
            np.int64(0),
            (float(x[0]), float(x[1]), float(x[2])),
            (float(x[3]), float(x[4]), float(x[5])),
            self.law,
            self.state,
            self.work,
            self.samples,
            self.metrics,
        )
        return self.samples.tau[0].copy(), self.samples.tau_command[0].copy(), self.work.gains.reshape(3, 6).copy()

    def feedforward(self, x: np.ndarray) -> np.ndarray:
        """The law's feedforward torque at ``x`` (N m, nominal inertia): its torque law with a zero gain."""
        return torque_law(self.zero_gain, x[:3].copy(), x[3:].copy(), self.law.I_c, self.law.n)


def _jacobian(fun, x: np.ndarray, h: float) -> np.ndarray:
    """``d fun / dx`` by central differences of steps ``h`` and ``h/2``, extrapolated (Richardson)."""
    cols = []
    for k in range(x.shape[0]):
        e = np.zeros_like(x)
        e[k] = 1.0
        d1 = (fun(x + h * e) - fun(x - h * e)) / (2.0 * h)
        d2 = (fun(x + 0.5 * h * e) - fun(x - 0.5 * h * e)) / h
        cols.append((4.0 * d2 - d1) / 3.0)
    return np.column_stack(cols)


def _table_gain_slopes(law, x: np.ndarray) -> np.ndarray:
    """``dK/dx_k`` (6, 3, 6) of a gain table at ``x``: exact cell slopes, their mean on a breakpoint."""
    bp, offsets, values = law.breakpoints, law.axis_offsets, law.grid_gains
    work = interp_workspace(values.shape[0], 1)
    out = np.empty(18)

    def gain_with(k: int, v: float) -> np.ndarray:
        p = x.copy()
        p[k] = v
        interp_gains(p, bp, offsets, values, out, work)
        return out.reshape(3, 6).copy()

    slopes = np.zeros((6, 3, 6))
    for k in range(6):
        b = bp[offsets[k] : offsets[k + 1]]
        xk = x[k]
        span = NODE_TOL * (b[-1] - b[0])
        if xk < b[0] - span or xk > b[-1] + span:
            continue  # clamped: K does not move with x_k there
        on = np.flatnonzero(np.abs(b - xk) <= span)
        if on.size == 0:
            i = int(np.searchsorted(b, xk)) - 1  # b[i] < xk < b[i + 1]
            slopes[k] = (gain_with(k, b[i + 1]) - gain_with(k, b[i])) / (b[i + 1] - b[i])
            continue
        j = int(on[0])
        sides = []
        if j > 0:
            sides.append((gain_with(k, b[j]) - gain_with(k, b[j - 1])) / (b[j] - b[j - 1]))
        else:
            sides.append(np.zeros((3, 6)))
        if j < b.size - 1:
            sides.append((gain_with(k, b[j + 1]) - gain_with(k, b[j])) / (b[j + 1] - b[j]))
        else:
            sides.append(np.zeros((3, 6)))
        slopes[k] = 0.5 * (sides[0] + sides[1])
    return slopes


def _gain_slopes(ev: _Evaluator, x: np.ndarray) -> np.ndarray:
    """``dK/dx_k`` (6, 3, 6) of the law's gain at ``x`` (module docstring)."""
    law = ev.law
    if law.kind == GAIN_TABLE:
        return _table_gain_slopes(law, x)
    if law.kind == ONLINE_SDRE:
        flat = _jacobian(lambda p: ev.law_at(p)[2].ravel(), x, ONLINE_FD_STEP)  # (18, 6)
        return flat.T.reshape(6, 3, 6)
    return np.zeros((6, 3, 6))  # CONSTANT_GAIN and its test probe


def _linear_parts(ev: _Evaluator, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(A, B, K, tau)`` of the loop at the state ``x`` (module docstring)."""
    A = _jacobian(ev.plant_rhs, x, FD_STEP)
    B = np.zeros((6, 3))
    B[3:, :] = ev.plant.I_t_inv
    tau, command, K_x = ev.law_at(x)
    slopes = _gain_slopes(ev, x)
    K = K_x + np.einsum("kij,j->ik", slopes, x) - _jacobian(ev.feedforward, x, FD_STEP)
    saturated = np.abs(command) > ev.law.torque_limit
    K[saturated, :] = 0.0
    return A, B, K, tau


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
        When Newton's method does not converge to the equilibrium (a loop without one near the origin).
    """
    if law.kind not in (GAIN_TABLE, CONSTANT_GAIN, ONLINE_SDRE):
        raise ValueError(f"linearise: law kind {law.kind} has no linearisation")
    ev = _Evaluator(plant, law)
    x = np.zeros(6)
    steps = 0
    while True:
        A, B, K, tau = _linear_parts(ev, x)
        if steps == NEWTON_MAX_ITER:
            raise ArithmeticError(f"the closed loop's equilibrium: no convergence in {NEWTON_MAX_ITER} Newton steps")
        residual = ev.closed_loop(x)[3:]
        if not np.all(np.isfinite(residual)):
            raise ArithmeticError("the closed loop's equilibrium: a non-finite right-hand side")
        jac = (A - B @ K)[3:, :3]
        delta = np.linalg.solve(jac, -residual)
        if not np.all(np.isfinite(delta)):
            raise ArithmeticError("the closed loop's equilibrium: a singular Jacobian")
        if float(np.max(np.abs(delta))) <= NEWTON_TOL:
            break  # x, and the parts computed at it, are the equilibrium's
        x = x.copy()
        x[:3] += delta
        steps += 1
    period = law.hold_period if law.hold_period > 0.0 else None
    Ad = Bd = None
    if period is not None:
        Ad, Bd = zero_order_hold(A, B, period)
    return Linearisation(x, tau, A, B, K, period, Ad, Bd, steps)


def zero_order_hold(A: np.ndarray, B: np.ndarray, period_s: float) -> tuple[np.ndarray, np.ndarray]:
    """The plant ``(A, B)`` sampled with a zero-order hold of ``period_s`` (s): ``(Ad, Bd)``.

    ``expm([[A, B], [0, 0]] T) = [[Ad, Bd], [0, I]]`` (Van Loan), with ``scipy.linalg.expm``.
    """
    from scipy.linalg import expm  # only a sampled loop needs scipy.linalg (start-up, docs/model.md §M14)

    n, m = B.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n] = A
    M[:n, n:] = B
    E = expm(M * float(period_s))
    return E[:n, :n], E[:n, n:]
