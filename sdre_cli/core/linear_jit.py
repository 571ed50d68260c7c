"""The closed loop's linearisation at its equilibrium in compiled code (docs/model.md §M14).

:mod:`sdre_cli.core.linear` describes the method; this module is its only implementation:
:func:`linearise_loop`, which the runner calls once per run for the ``cl_`` columns of
``runs.parquet`` (:data:`LINEAR_COLUMNS`) and :func:`sdre_cli.core.linear.linearise` for the
margins. The law's part is taken of the functions the kernel runs, the plant's and the
feedforward's are written out as derivatives:

- the law (torque, command, gain): the kernel's compiled sample path,
  :func:`sdre_cli.core.engine.sample_torque_at` (called, not inlined: no second copy of the law is
  compiled);
- a gain table's cell slopes, contracted with the state: :func:`sdre_cli.core.gain_table.interp_cell_slope_terms`;
- the plant (:func:`sdre_cli.core.dynamics.error_dynamics` with the plant's
  :func:`sdre_cli.core.disturbances.disturbance_torque`) and the feedforward
  (:func:`sdre_cli.core.dynamics.feedforward_torque`): their Jacobians at ``omega_e = 0``, where
  every equilibrium is, analytic (:func:`sdre_cli.core.plant_jacobians.state_jacobians_into`). Central
  differences of the plant took 18 evaluations, about 3 us a run.

The equilibrium is found by the chord method (Newton's steps with one Jacobian, the closed loop's
``d omegadot_e / d sigma`` at the start without the gain's slope term, :func:`_chord_jacobian`),
from the origin or, for a run, from its final attitude when that is within :data:`START_RADIUS`
(settled: a few 1e-10 from ``x*``). ``x*`` is a few 1e-4 from the origin at most, so that Jacobian is
within about 1e-4 relative of the one at ``x*`` and each step gains about four digits (one
evaluation of the closed loop each). The Jacobian is built from its parts and the law's gain from
the start's own evaluation, so it costs no evaluation of the law. Once the steps are small the
chord method converges at a steady rate, and a step whose successor is predicted below the
tolerance ends the solve without an evaluation at its end (:func:`_equilibrium`): from the origin
2 or 3 evaluations of the law, from a settled run's end 1 or 2. The loop is then linearised once,
at ``x*``, with the law's gain there: a table's interpolated at ``x*`` again when the last step was
not evaluated (one pass over a cell already set up), the online SDRE's that of the last evaluation
moved along its slopes by that step (about 1e-12: an error of its square), a constant gain's
itself; a nominal run without disturbance, whose origin is exact (a zero residual there), takes no
step from the origin.

Cost (README, Speed): the runner pays this once per run from Python beside a kernel call about
thirty times as long, so the evaluations of the law are counted, the slopes of a table
use the cell the state is in, and only as the loop gain needs them, contracted with the state
(:func:`~sdre_cli.core.gain_table.interp_cell_slope_terms`: 3 terms an axis instead of the 18 gains'
slopes; the faces through ``interp_gains`` would compute the neighbouring cells' coefficients, about
2 us each), in the runs' own interpolation workspace (64 cells,
:data:`~sdre_cli.core.gain_table.CELL_SLOTS`: a settled run ends among its equilibrium's cells;
beside a workspace of 32 for the runs, one of 64 of its own spared 2.2 set-ups a run, beside one of
64 sharing it is 1 to 3 us a run cheaper), the eigenvalues are compiled
(:func:`~sdre_cli.core.poles.eigvals_into`: a 6x6's through LAPACK's ``dgeev`` cost three times as
much), the entry returns scalars, with its matrices in one buffer only when asked (every array
returned to Python costs a conversion), and the runner calls it past numba's dispatch
(:class:`~sdre_cli.core.jit.CompiledEntry`). What it is given is one structref
(:class:`~sdre_cli.core.linear_pack.LinearPack`, :func:`~sdre_cli.core.linear_pack.linear_pack`),
built once per runner: its conversion from Python reads one pointer, where the plant's, the law's
and the workspace's packs cost 1.4 us a call. It holds every buffer
(:class:`~sdre_cli.core.linear_pack.LinearWork`), so the computation allocates nothing and runs
without reference counting, as the kernel does (:data:`~sdre_cli.core.jit.inner_jit`): its
thirty-odd arrays, allocated and freed, and the atomic counts of every array a helper bound (a
helper given the buffers' pack bound all of them) were about 40 % of its time.

Compile time: numba optimises and emits the module of every compiled function with the code of all
its callees linked in, so every function compiled on its own whose call tree reaches the kernel's
law compiles the law's code again (about 3.5 s of CPU each; a first version built of small functions
added 64 s to the cold compile). The helpers that reach the law (:func:`_law_at` and its callers)
are therefore ``inline="always"``, each called from one site (loops instead of repeated calls: every
inlined copy is compiled), into :func:`_linearise`, the one compiled function that links the law
besides its entry :func:`linearise_loop` (which must count references to read the structref, and
links :func:`_linearise` once more); the helpers that do not (the plant and feedforward Jacobians,
the table's slopes, and in :mod:`sdre_cli.core.poles` the hold, the eigenvalues, the pole figures)
are compiled on their own, once each; the online SDRE's gain slopes, a second site of the law, are
compiled only for the laws that may be online (not a ``PlainLaw``). README, Speed, has the cold
compile this adds.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numba.extending import overload

from sdre_cli.core.controllers import (
    GAIN_TABLE,
    ONLINE_SDRE,
    ControlLaw,
    plain_law_type,
)
from sdre_cli.core.disturbances import disturbance_torque
from sdre_cli.core.dynamics import error_dynamics
from sdre_cli.core.engine import sample_torque_at
from sdre_cli.core.gain_table import SLOPE_TERMS, axis_cell, interp_cell_slope_terms, interp_gains
from sdre_cli.core.jit import inner_jit
from sdre_cli.core.linear_pack import linear_pack
from sdre_cli.core.plant_jacobians import state_jacobians_into
from sdre_cli.core.poles import continuous_poles_into, eigvals_into, pole_figures, solve_into, zero_order_hold_into

ONLINE_FD_STEP = 1e-4
"""First step of the central differences of the ``sdre-online`` gain ``K(x)`` (CARE solved to
1e-13 relative residual: a noise of 1e-9 relative in the slope, which ``|x*|`` then multiplies)."""

NODE_TOL = 1e-9
"""A state coordinate within this fraction of its axis's span from a breakpoint counts as on it
(:func:`_table_slope_terms`): the kink is then closer than any perturbation the linearisation
stands for, and the symmetric slope is the one a central difference sees."""

NEWTON_MAX_ITER = 12
"""Most chord steps of the equilibrium solve (it takes 1 to 4)."""

NEWTON_TOL = 1e-15
"""The equilibrium's solve stops when a step moves ``sigma`` by less than this (4e-15 rad), or is
predicted to (:func:`_equilibrium`)."""

START_RADIUS = 1e-3
"""A start of the equilibrium's solve (:func:`linearise_loop`, a run's final ``sigma``) is taken when
every coordinate is within this of the origin (about 0.23 deg), else the origin is: ``x*`` is within a
fraction of a degree (docs/model.md §M14), and a run that ends farther has not settled there."""

LIN_OK = 0
LIN_NO_CONVERGENCE = 1
LIN_NONFINITE = 2
LIN_SINGULAR = 3

LIN_STATUS_REASONS = {
    LIN_OK: "",
    LIN_NO_CONVERGENCE: f"no convergence in {NEWTON_MAX_ITER} chord steps",
    LIN_NONFINITE: "a non-finite right-hand side",
    LIN_SINGULAR: "a singular Jacobian",
}
"""Why :func:`linearise_loop` found no equilibrium, by status code."""

LINEAR_COLUMNS = ("cl_slowest_time_constant_s", "cl_min_damping")
"""The figures of :func:`linearise_loop` under their ``runs.parquet`` names."""

_helper_jit = inner_jit
"""A helper of the linearisation (:data:`~sdre_cli.core.jit.inner_jit`): only compiled code calls it, so
numba builds neither of its wrappers, and it allocates nothing, so it needs no reference counting
(every array it binds would cost two atomic operations: a call passing the buffers' pack, about 1 us)."""


@njit(cache=True, inline="always")
def _law_at(law, ev, x, tau, command, gains):
    """Applied torque, command (N m) and gain (18, row-major) of the law at ``x`` (``|sigma| <= 1``):
    the kernel's compiled sample path (a continuous law's keeps its torque: ``samples.keep_torque``)."""
    state, work, samples, metrics = ev
    # A fresh state (the online SDRE's: a cold solve), whatever was evaluated before, in this call
    # or an earlier one of the same pack (:func:`~sdre_cli.core.linear_pack.linear_pack`).
    state[:] = 0.0
    sample_torque_at(np.int64(0), (x[0], x[1], x[2]), (x[3], x[4], x[5]), law, state, work, samples, metrics)
    for i in range(3):  # loops: an array assigned to a slice is copied first (an allocation)
        tau[i] = samples.tau[0, i]
        command[i] = samples.tau_command[0, i]
    for i in range(18):
        gains[i] = work.gains[i]


@_helper_jit
def _plant_at(plant, x, tau, out):
    """``[sigma_dot, omegadot_e]`` of the truth plant at ``x`` under the torque ``tau`` (N m, a 3-tuple),
    into ``out``: the kernel's right-hand side (:func:`sdre_cli.core.engine.rhs_inline`) without the law."""
    sigma = (x[0], x[1], x[2])
    omega = (x[3], x[4], x[5])
    tau_dist = disturbance_torque(plant, 0.0, sigma, omega)
    sd, wd = error_dynamics(sigma, omega, tau, tau_dist, plant.I_t, plant.I_t_inv, plant.n)
    for i in range(3):
        out[i] = sd[i]
        out[3 + i] = wd[i]


_OFFSETS = (1.0, -1.0, 0.5, -0.5)  # the online gain's central differences' points, in steps h


@_helper_jit
def _loop_gain(gains, terms, ff_jac, command, torque_limit, K):
    """``K_lin = -dc/dx`` (3x6, into ``K``) of the law at ``x``: its gain ``gains`` (18, row-major) plus the
    slope terms ``terms`` (6, 3: ``terms[k, i] = sum_j dK_ij/dx_k x_j``, :func:`_gain_and_slope_terms`)
    less the feedforward's Jacobian ``ff_jac`` (3, 6); a zero row on an axis whose ``command`` (N m)
    exceeds ``torque_limit`` (saturated: the applied torque does not move)."""
    for i in range(3):
        for k in range(6):
            K[i, k] = gains[6 * i + k] + terms[k, i] - ff_jac[i, k]
        if abs(command[i]) > torque_limit[i]:
            K[i, :] = 0.0


@_helper_jit
def _chord_jacobian(plant, law, gains, command, x, lw):
    """``d omegadot_e / d sigma`` (3x3, into ``lw.chord``) of the closed loop at the solve's start
    ``x = [sigma, 0]`` from its parts: the plant's and the feedforward's (:func:`state_jacobians_into`,
    into ``lw.J``) and the law's gain ``gains`` there, without the slope term ``dK/dx_k x`` (0 at the
    origin, where the table's kink does not show, ``K(x) x`` having the slope ``K(0)`` on every side;
    about ``|x|`` relative elsewhere). The chord method's fixed Jacobian (any close one converges),
    with no evaluation of the law."""
    J, jac = lw.J, lw.chord
    state_jacobians_into(plant, law.I_c, law.n, x, J, lw.jacobian_work)
    for i in range(3):
        for k in range(3):
            acc = J[3 + i, k]
            for j in range(3):
                # K's column k (:func:`_loop_gain` at x = 0): the gain less the feedforward's
                # slope, 0 on a saturated axis.
                K_jk = 0.0 if abs(command[j]) > law.torque_limit[j] else gains[6 * j + k] - J[6 + j, k]
                acc -= plant.I_t_inv[i, j] * K_jk
            jac[i, k] = acc


@_helper_jit
def _table_slope_terms(law, ev, x, lw):
    """The slope terms ``(dK/dx_k) x`` (6, 3, into ``lw.terms``: ``[k, i] = sum_j dK_ij/dx_k x_j``) of a
    gain table at ``x``: exact cell slopes (:func:`interp_cell_slope_terms`), their mean on a breakpoint, 0 outside the
    box (docs/model.md §M14). The cell that holds ``x`` gives them along all six axes in one pass (the
    cell of every axis not on a breakpoint, and one of the two of each axis on one); the other cell
    of an axis on a breakpoint, along that axis alone."""
    bp, offsets = law.breakpoints, law.axis_offsets
    terms, own, other, rows = lw.terms, lw.own, lw.other, lw.rows  # own: the cell that holds x's, every axis
    terms[:, :] = 0.0
    have_own = False
    for k in range(6):
        lo = offsets[k]
        size = offsets[k + 1] - lo
        xk = x[k]
        span = NODE_TOL * (bp[lo + size - 1] - bp[lo])
        if xk < bp[lo] - span or xk > bp[lo + size - 1] + span:
            continue  # clamped: K does not move with x_k there
        j = -1
        for i in range(size):
            if abs(bp[lo + i] - xk) <= span:
                j = i
                break
        own_cell = axis_cell(x, k, bp, offsets)
        # The cells whose slope counts: the one holding x_k (b[own_cell] < x_k < b[own_cell + 1]), or
        # the two beside its breakpoint (a missing one, at the box's edge, counts as slope 0).
        cells, weight = ((own_cell, -1), 1.0) if j < 0 else ((j - 1, j), 0.5)
        for c in cells:
            if c < 0 or c >= size - 1:
                continue
            if c == own_cell:
                if not have_own:
                    interp_cell_slope_terms(
                        x, np.int64(-1), np.int64(0), bp, offsets, law.grid_gains, own, ev[1].interp, rows
                    )
                    have_own = True
                t = own
            else:
                interp_cell_slope_terms(x, k, c, bp, offsets, law.grid_gains, other, ev[1].interp, rows)
                t = other
            for i in range(SLOPE_TERMS):
                terms[k, i] += weight * t[k, i]


@_helper_jit
def _plain_gain_and_slope_terms(law, ev, x, step, gains, lw):
    """The law's gain at ``x`` into ``gains`` (18; it holds the gain at ``x - step``, the solve's last
    evaluation) and the slope terms ``(dK/dx_k) x`` (6, 3) there into ``lw.terms``, for a gain table
    (:func:`interp_gains` at ``x`` when ``step`` is not 0, :func:`_table_slope_terms`) or a constant
    gain (the same gain, terms 0). At ``x = 0`` the terms are 0."""
    if law.kind == GAIN_TABLE and (step[0] != 0.0 or step[1] != 0.0 or step[2] != 0.0):
        interp_gains(x, law.breakpoints, law.axis_offsets, law.grid_gains, gains, ev[1].interp)
    if law.kind != GAIN_TABLE or not _any_nonzero(x):
        lw.terms[:, :] = 0.0
    else:
        _table_slope_terms(law, ev, x, lw)


@_helper_jit
def _any_nonzero(v):
    """Whether some entry of the 1-D array ``v`` is not 0 (no temporary array)."""
    for e in v:
        if e != 0.0:
            return True
    return False


def _gain_and_slope_terms(law, ev, x, step, gains, lw):
    """:func:`_plain_gain_and_slope_terms`, and for ``sdre-online`` the slopes by central differences
    of the CARE's gain, steps :data:`ONLINE_FD_STEP` and half of it, extrapolated: the gain moved along
    them by ``step`` (an error of its square), and their terms (into ``lw.terms``)."""
    if law.kind != ONLINE_SDRE:
        _plain_gain_and_slope_terms(law, ev, x, step, gains, lw)
        return
    slopes, p, f, g, tau, command = lw.fd_slopes, lw.fd_point, lw.fd_values, lw.fd_gains, lw.fd_tau, lw.fd_command
    h = ONLINE_FD_STEP
    for k in range(6):
        for m in range(4):
            for i in range(6):
                p[i] = x[k] + _OFFSETS[m] * h if i == k else x[i]
            _law_at(law, ev, p, tau, command, g)
            for i in range(18):
                f[m, i] = g[i]
        for i in range(18):
            d1 = (f[0, i] - f[1, i]) / (2.0 * h)
            d2 = (f[2, i] - f[3, i]) / h
            slopes[k, i] = (4.0 * d2 - d1) / 3.0
    terms = lw.terms
    terms[:, :] = 0.0
    for k in range(6):
        for i in range(SLOPE_TERMS):
            for j in range(6):
                terms[k, i] += slopes[k, 6 * i + j] * x[j]
    for i in range(18):
        gains[i] += slopes[0, i] * step[0] + slopes[1, i] * step[1] + slopes[2, i] * step[2]


def _plain_terms(law, ev, x, step, gains, lw):
    _plain_gain_and_slope_terms(law, ev, x, step, gains, lw)


@overload(_gain_and_slope_terms, inline="always")
def _gain_and_slope_terms_typed(law, ev, x, step, gains, lw):
    # A PlainLaw is never online: its linearisation compiles no second site of the law.
    return _plain_terms if plain_law_type(law) else _gain_and_slope_terms


@_helper_jit
def _solve3(M, r, out, a):
    """``M^-1 r`` for a 3x3 ``M`` into ``out`` (3; :func:`~sdre_cli.core.poles.solve_into` on a copy of
    ``M`` in ``a``, 3x3 scratch; ``r`` overwritten); False, and ``out`` undefined, when ``M`` is singular."""
    for i in range(3):
        for j in range(3):
            a[i, j] = M[i, j]
    return solve_into(a, r.reshape((3, 1)), out.reshape((3, 1)))


@_helper_jit
def _all_finite(v):
    """Whether every entry of the 1-D array ``v`` is finite (no temporary array)."""
    for e in v:
        if not math.isfinite(e):
            return False
    return True


@_helper_jit
def _closed_loop(Ad, Bd, K, M):
    """``Ad - Bd K`` (6x6) into ``M``, and whether all of it is finite: in loops, a 6x3 by 3x6 product
    costs less written out than through BLAS."""
    finite = True
    for i in range(Ad.shape[0]):
        for j in range(Ad.shape[1]):
            acc = 0.0
            for k in range(K.shape[0]):
                acc += Bd[i, k] * K[k, j]
            M[i, j] = Ad[i, j] - acc
            finite = finite and math.isfinite(M[i, j])
    return finite


@njit(cache=True, inline="always")
def _equilibrium(plant, law, ev, x, tau, command, gains, unevaluated, lw):
    """The chord method from ``x`` (module docstring), updated in place; on return ``tau``,
    ``command`` (N m) and ``gains`` hold the law's last evaluation, at ``x - unevaluated``: the last
    step (``unevaluated``, 3, else 0) is taken without one when the step after it is predicted below
    :data:`NEWTON_TOL`. The chord method converges linearly, each step the last one times the rate
    ``|delta_k| / |delta_k-1|``, once the steps are small enough that their quadratic part (the
    closed loop's curvature, of order 1 in ``sigma``) is below the tolerance: ``|delta_k-1|^2 <=``
    :data:`NEWTON_TOL` (from the origin, the second step's rate; from a settled run's final state,
    the first's). ``lw`` holds the buffers (:class:`~sdre_cli.core.linear_pack.LinearWork`). Returns
    ``(status, steps)``."""
    f, residual, delta, step, jac = lw.f, lw.residual, unevaluated, lw.delta, lw.chord
    steps = 0
    last = 0.0
    while True:  # one site of the law (each inlined copy costs the first compile)
        _law_at(law, ev, x, tau, command, gains)
        delta[:] = 0.0  # the law is evaluated at x
        _plant_at(plant, x, (tau[0], tau[1], tau[2]), f)
        if not _all_finite(f):
            return LIN_NONFINITE, steps
        if steps == 0:
            if f[3] == 0.0 and f[4] == 0.0 and f[5] == 0.0:  # the origin is x* (nominal, no disturbance)
                return LIN_OK, steps
            _chord_jacobian(plant, law, gains, command, x, lw)
        for i in range(3):
            residual[i] = -f[3 + i]
        if not _solve3(jac, residual, step, lw.solve) or not _all_finite(step):
            return LIN_SINGULAR, steps
        size = max(abs(step[0]), abs(step[1]), abs(step[2]))
        if size <= NEWTON_TOL:
            return LIN_OK, steps
        if steps == NEWTON_MAX_ITER:
            return LIN_NO_CONVERGENCE, steps
        for i in range(3):
            delta[i] = step[i]
            x[i] += step[i]
        steps += 1
        # The next step, size * (size / last), below the tolerance: x is converged (docstring).
        if last * last <= NEWTON_TOL and size * size <= NEWTON_TOL * last:
            return LIN_OK, steps
        last = size


LINEAR_OUT_FIELDS = (("x_eq", (6,)), ("tau_eq", (3,)), ("A", (6, 6)), ("B", (6, 3)), ("K", (3, 6)))
LINEAR_OUT_FIELDS += (("Ad", (6, 6)), ("Bd", (6, 3)), ("poles_real", (6,)), ("poles_imag", (6,)))
"""What :func:`linearise_loop` writes into its ``out`` buffer, in order, row-major (:func:`linearise_loop`)."""

LINEAR_OUT_SIZE = sum(math.prod(shape) for _, shape in LINEAR_OUT_FIELDS)
"""Length of :func:`linearise_loop`'s ``out`` buffer (float64)."""


@_helper_jit
def _store(out, x, tau, A, B, K, Ad, Bd, poles):
    """The linearisation into ``out`` in the order of :data:`LINEAR_OUT_FIELDS`."""
    o = 0
    for part in (x, tau):
        for i in range(part.size):
            out[o] = part[i]
            o += 1
    for mat in (A, B, K, Ad, Bd):
        for i in range(mat.shape[0]):
            for j in range(mat.shape[1]):
                out[o] = mat[i, j]
                o += 1
    for i in range(6):
        out[o + i] = poles[i].real
        out[o + 6 + i] = poles[i].imag


@njit(cache=True)
def linearise_loop(pack, sigma_rows, out):
    """The closed loop of ``law`` on ``plant`` linearised at its equilibrium (module docstring), its
    poles and their figures: what the runner stores per run and :mod:`sdre_cli.core.linear` returns.

    The one compiled entry: it reads the pack's fields and calls :func:`_linearise`, into which every
    helper that reaches the law is inlined (module docstring: the law's code is linked and optimised
    there and here only). It returns scalars and writes its matrices into one buffer: the runner
    calls it once per run from Python, where every array returned would cost a conversion (README,
    Speed).

    Parameters
    ----------
    pack : LinearPack
        The loop: the truth plant, the law with its actuator and its interpolation workspace
        (:func:`~sdre_cli.core.linear_pack.linear_pack`); with a hold (``hold_period > 0``) the loop
        is sampled, and the linearisation is of its continuous law
        (:func:`~sdre_cli.core.linear_pack.continuous_law`).
    sigma_rows : ndarray, shape (n, 3)
        Its last row is the ``sigma`` the equilibrium's solve starts from when every coordinate is
        within :data:`START_RADIUS` of 0, else the origin: 0, or the run's final attitude (the
        runner's: a finished run's sampled ``sigma``), a few 1e-10 from ``x*`` once settled, which
        spares the solve an evaluation of the law. The same ``x*`` to the solve's tolerance either way.
    out : ndarray, shape (LINEAR_OUT_SIZE,) or (0,)
        Empty: nothing is stored (the runner's call, which wants the figures only). Else receives,
        in the order of :data:`LINEAR_OUT_FIELDS`: ``x_eq`` (6: ``[sigma*, omega_e*]``, -, rad/s),
        ``tau_eq`` (3: the applied torque there, N m), ``A``, ``B``, ``K`` ((6, 6), (6, 3), (3, 6):
        ``dF/dx``, ``dF/dtau`` and ``-dc/dx`` at ``x*``), ``Ad``, ``Bd`` (the plant sampled with the
        hold, :func:`~sdre_cli.core.poles.zero_order_hold_into`; ``A, B`` when continuous), and the
        real and imaginary parts of the 6 poles of ``A - B K`` (1/s), or of ``Ad - Bd K`` (``z``) when
        sampled (:func:`~sdre_cli.core.poles.eigvals_into`).

    Returns
    -------
    status : int
        ``LIN_OK`` or why the equilibrium was not found (:data:`LIN_STATUS_REASONS`); the poles and
        figures are then NaN.
    slowest_time_constant_s, min_damping : float
        :func:`pole_figures` of the poles as ``s`` (:func:`~sdre_cli.core.poles.continuous_poles_into`).
    steps : int
        Chord steps taken.
    """
    return _linearise(pack.plant, pack.law, pack.scratch, pack.work, pack.hold_period, sigma_rows, out)


@inner_jit
def _linearise(plant, law, ev, lw, period, sigma_rows, out):
    """:func:`linearise_loop` on its pack's parts, without reference counting (it allocates nothing:
    its buffers are ``lw``, :class:`~sdre_cli.core.linear_pack.LinearWork`): the one compiled function
    that links the law (module docstring)."""
    x, tau, command, gains, step = lw.x, lw.tau, lw.command, lw.gains, lw.unevaluated
    x[:] = 0.0
    rows = sigma_rows.shape[0]  # no bounds checks here: an empty array starts at the origin
    start = sigma_rows[max(rows - 1, 0)]
    if rows and abs(start[0]) <= START_RADIUS and abs(start[1]) <= START_RADIUS and abs(start[2]) <= START_RADIUS:
        for i in range(3):  # else (farther, or not finite) the origin
            x[i] = start[i]
    step[:] = 0.0
    status, steps = _equilibrium(plant, law, ev, x, tau, command, gains, step, lw)
    # The loop at x*: the law's own gain there (the solve's last evaluation was at x - step), its
    # slope terms, and the plant's and the feedforward's Jacobians.
    J, A, B, K, M, poles = lw.J, lw.A, lw.B, lw.K, lw.M, lw.poles
    state_jacobians_into(plant, law.I_c, law.n, x, J, lw.jacobian_work)
    for i in range(6):
        for j in range(6):
            A[i, j] = J[i, j]
    _gain_and_slope_terms(law, ev, x, step, gains, lw)
    _loop_gain(gains, lw.terms, J[6:, :], command, law.torque_limit, K)
    for i in range(3):  # the applied torque moved by that step, dtau = -K dx (0 on a saturated axis)
        tau[i] -= K[i, 0] * step[0] + K[i, 1] * step[1] + K[i, 2] * step[2]
    for i in range(3):
        for j in range(3):
            B[3 + i, j] = plant.I_t_inv[i, j]  # B[:3] stays 0 (linear_work)
    Ad, Bd = _sampled_plant(law, A, B, period, lw)
    slowest = damping = np.nan
    if not _closed_loop(Ad, Bd, K, M) or status != LIN_OK:
        poles[:] = complex(np.nan, np.nan)
    else:
        eigvals_into(M, lw.eig_a, lw.eig_v, lw.eig_wr, lw.eig_wi, poles)
        continuous_poles_into(poles, period, lw.s_poles)
        slowest, damping = pole_figures(lw.s_poles)
    if out.size:  # an empty buffer: only the figures are wanted (the runner's cl_ columns)
        _store(out, x, tau, A, B, K, Ad, Bd, poles)
    return status, slowest, damping, steps


# What a PlainLaw (never sampled, never online) leaves out, picked by the pack's numba type as in
# sdre_cli.core.controllers: a PlainLaw's linearisation compiles no hold's discretisation (nor, its
# pack holding no ControlLaw copy, sdre_cli.core.linear_pack.linear_pack, the online CARE and the
# hold of the "full" law path: about half of its cold compile).
def _sampled_plant(law, A, B, period_s, lw):
    """``(A, B)`` sampled with the hold (:func:`~sdre_cli.core.poles.zero_order_hold_into`, into
    ``lw.Ad``, ``lw.Bd``) when ``period_s > 0``, else ``(A, B)``."""
    if period_s > 0.0:
        zero_order_hold_into(A, B, period_s, lw.Ad, lw.Bd, lw.zoh)
        return lw.Ad, lw.Bd
    return A, B


def _continuous_plant(law, A, B, period_s, lw):
    return A, B


@overload(_sampled_plant, inline="always")
def _sampled_plant_typed(law, A, B, period_s, lw):
    return _continuous_plant if plain_law_type(law) else _sampled_plant


def warm_linearisation(variant: str = "plain") -> None:
    """Load (or compile) :func:`linearise_loop` for the laws of a kernel ``variant``
    (:data:`~sdre_cli.core.controllers.KERNEL_VARIANTS`) on dummy packs: for worker start-up,
    beside :func:`sdre_cli.core.engine.warm_kernel` (a cold compile costs about as much again)."""
    from sdre_cli.core.controllers import KERNEL_VARIANTS, constant_gain_law, interp_cache
    from sdre_cli.core.engine import make_plant

    if variant not in KERNEL_VARIANTS:
        raise ValueError(f"warm_linearisation: no kernel variant {variant!r}; known: {', '.join(KERNEL_VARIANTS)}")
    law = constant_gain_law(np.eye(3), 0.001, 1.0, 1.0, 1.0, np.ones((3, 6)))
    if variant == "full":
        law = ControlLaw(*law)  # as in warm_kernel: any law that is not a PlainLaw has that numba type
    plant = make_plant(np.eye(3), 0.001)
    linearise_loop(linear_pack(plant, law, interp_cache(law)), np.zeros((1, 3)), np.empty(LINEAR_OUT_SIZE))
