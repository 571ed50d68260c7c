"""Control laws of the closed loop, as model codes with a parameter pack.

A law is a :class:`ControlLaw` pack whose ``kind`` code selects the gain; the
kernel (:mod:`sdre_cli.core.engine`) calls only the five functions here:

- :func:`applied_torque`: the torque the plant feels, and the law's running cost.
  It is the only place the applied torque is computed: the right-hand side and
  the output samples both call it, so the stored ``tau_i`` is the torque the
  plant felt. The actuator limit (a per-axis clip, ``ControlLaw.torque_limit``)
  and the zero-order hold of a sampled law (``ControlLaw.hold_period``, the
  held command in the law state) are applied here, once, for every kind;
- :func:`command_bound`: a cheap bound of the command at a state, with which a
  metrics-only run skips the torque of the output samples that cannot change a
  metric (docs/model.md §M13);
- :func:`advance`: the law's state (a float array beside the pack) moves on,
  called by the integrator only where the solution is committed; a sampled
  law recomputes its held command there at a hold boundary;
- :func:`law_workspace`: scratch buffers, allocated once per run but for the
  interpolation's cell cache, which the runs of a thread share (:func:`interp_cache`);
- :func:`law_failed`: whether the law could not compute its gain (``ONLINE_SDRE``), which
  ends the run (docs/model.md §M12).

Every law applies the SDRE torque law (docs/model.md §M4, replaces paper
eq. 25) with the controller's nominal inertia ``I_c``:
``u = -K x``, ``tau = u + S(omega_e) I_c w + S(w) I_c omega_e + S(w) I_c w - I_c S(omega_e) w``,
``x = [sigma_s, omega_e]`` with ``sigma_s`` the MRP set with ``|sigma_s| <= 1``;
only the gain ``K`` differs between kinds.

Codes
-----
``GAIN_TABLE`` (0)
    The paper's controller: ``K(x)`` interpolated from the SDRE gains solved on a
    6-D grid (paper eq. 24, :func:`sdre_cli.core.gain_table.interp_gains`).
``CONSTANT_GAIN`` (1)
    A constant ``K``: with the CARE gain at ``x = 0`` (:func:`lqr_gain`), the
    linear-quadratic regulator the paper contrasts the SDRE with.
``ADVANCE_PROBE`` (2)
    A test instrument: ``CONSTANT_GAIN`` whose :func:`advance` counts its calls
    and the times that went backwards in its state (:data:`PROBE_STATE_SIZE`).
``ONLINE_SDRE`` (3)
    The exact pointwise SDRE: ``K(x) = R^-1 B' P(x)`` with the CARE at ``x`` solved at
    every evaluation, in the kernel (:mod:`sdre_cli.core.care`, docs/model.md §M12),
    warm-started from the last solution (:data:`ONLINE_STATE_SIZE`). Its solver
    settings ride in ``ControlLaw.K`` (:func:`online_sdre_law`).

Every pack has the same fields whatever its kind (a constant-gain law carries a
dummy 2-point grid, a table law a dummy ``K``), so one compiled kernel serves them
all; but for one split: a continuous law that is not ``ONLINE_SDRE`` (the paper's)
is a :class:`PlainLaw`, a type of its own, whose kernel (the ``"plain"`` variant,
:func:`kernel_variant`) compiles neither the online CARE solve nor the hold, which
its runs never take: a fifth less of a cold compile for such a study.
"""

from __future__ import annotations

import math
import threading
import weakref
from collections import namedtuple

import numpy as np
from numba import njit
from numba.extending import overload

from sdre_cli.core.attitude import shadow_set
from sdre_cli.core.care import MAX_ITER, RESIDUAL_TOL, care_workspace
from sdre_cli.core.dynamics import feedforward_torque, orbit_rate_body
from sdre_cli.core.gain_table import CELL_SLOTS, InterpWork, flatten_breakpoints, interp_gains, interp_workspace
from sdre_cli.core.jit import inner_jit
from sdre_cli.core.lqr import lqr_gain as lqr_gain  # re-exported: the LQR's law is built here
from sdre_cli.core.online import ONLINE_EVALS as ONLINE_EVALS  # the online state's layout, re-exported
from sdre_cli.core.online import ONLINE_FAIL_TIME as ONLINE_FAIL_TIME
from sdre_cli.core.online import ONLINE_FAILED as ONLINE_FAILED
from sdre_cli.core.online import ONLINE_FALLBACKS as ONLINE_FALLBACKS
from sdre_cli.core.online import ONLINE_K_MAX_ITER as ONLINE_K_MAX_ITER
from sdre_cli.core.online import ONLINE_K_TOL as ONLINE_K_TOL
from sdre_cli.core.online import ONLINE_MAX_STEPS as ONLINE_MAX_STEPS
from sdre_cli.core.online import ONLINE_P as ONLINE_P
from sdre_cli.core.online import ONLINE_STATE_SIZE as ONLINE_STATE_SIZE
from sdre_cli.core.online import ONLINE_STEPS as ONLINE_STEPS
from sdre_cli.core.online import ONLINE_WARM as ONLINE_WARM
from sdre_cli.core.online import online_gains

GAIN_TABLE = 0
CONSTANT_GAIN = 1
ADVANCE_PROBE = 2
ONLINE_SDRE = 3

LAW_KINDS = {
    GAIN_TABLE: "gain table",
    CONSTANT_GAIN: "constant gain",
    ADVANCE_PROBE: "advance probe",
    ONLINE_SDRE: "online SDRE",
}
"""Every control-law code and its name."""

PROBE_STATE_SIZE = 3
"""Law state of ``ADVANCE_PROBE``: ``[calls, time of the last call (s), calls whose time went backwards]``."""

ControlLaw = namedtuple(
    "ControlLaw",
    [
        "kind",
        "I_c",
        "n",
        "weights_q1_q2_r",
        "breakpoints",
        "axis_offsets",
        "grid_gains",
        "K",
        "torque_limit",
        "hold_period",
        "gain_bound",
        "feedforward_scale",
    ],
)
ControlLaw.__doc__ = """Parameter pack of a control law (one numba type for every kind; :class:`PlainLaw`, the
continuous laws but the online SDRE, has a type of its own).

Attributes
----------
kind : int
    One of the law codes (:data:`LAW_KINDS`).
I_c : ndarray, shape (3, 3)
    The controller's (nominal) inertia (kg m^2), used in the feedforward terms.
n : float
    Orbit mean motion (rad/s), for ``w = R(sigma) [0, -n, 0]``.
weights_q1_q2_r : ndarray, shape (3,)
    ``q1, q2, r`` of paper eq. 26 (``Q = diag(q1 I, q2 I)``, ``R = r I``), for the
    running cost of paper eq. 18.
breakpoints, axis_offsets : ndarray
    The gain grid's concatenated breakpoints and axis offsets
    (:func:`sdre_cli.core.gain_table.flatten_breakpoints`; omega in rad/s).
grid_gains : ndarray, shape (N, 18)
    Row-major ``K`` at every grid point (``GAIN_TABLE``).
K : ndarray, shape (18,)
    Row-major constant gain (``CONSTANT_GAIN``, ``ADVANCE_PROBE``), N m per unit of the state.
    ``ONLINE_SDRE``: the CARE solver's settings, ``K[0]`` the most Newton steps per attempt
    and ``K[1]`` the residual tolerance (:func:`online_sdre_law`); the rest unused.
torque_limit : ndarray, shape (3,)
    Actuator limit per body axis (N m): the command torque is clipped to
    ``[-limit_i, limit_i]`` (docs/model.md §M10). ``inf``: no limit (the default).
hold_period : float
    Sampled controller (docs/model.md §M11): the command is computed at
    ``t0 + k hold_period`` (s) and held in between (zero-order hold). ``0``: continuous
    (the default). Any kind can be sampled (:func:`with_actuator`).
gain_bound : ndarray, shape (18,)
    ``|K_ij(x)| <= gain_bound`` at every state (row-major; :func:`command_bound`): the
    largest ``|k_ij|`` of the grid for ``GAIN_TABLE`` (multilinear interpolation is a convex
    combination of the corners), ``|K|`` for a constant gain, ``inf`` for ``ONLINE_SDRE``.
feedforward_scale : float
    ``||I_c||_F |n|`` (N m s): the feedforward's bound in :func:`command_bound`.
"""

LawWork = namedtuple("LawWork", ["x", "gains", "interp", "care"])
LawWork.__doc__ = """Scratch buffers of a law: the state ``x`` (6) the law sees, the gains (18) it
used last, the interpolation's (:class:`sdre_cli.core.gain_table.InterpWork`; one cell's room
for the kinds that do not interpolate) and the CARE solver's
(:func:`sdre_cli.core.care.care_workspace`, used by ``ONLINE_SDRE``; None for a :class:`PlainLaw`:
the kernel's calls carry a hundred words fewer). Contents never change a result."""


class PlainLaw(ControlLaw):
    """A :class:`ControlLaw` that is continuous and not ``ONLINE_SDRE`` (a gain table, a constant gain):
    the paper's laws. Its own numba type, so that the kernel compiled for it has neither the online
    CARE solve nor the zero-order hold (:func:`kernel_variant`): about a fifth of the whole kernel's
    compile that a study of such laws never runs. The builders choose the class; :func:`with_actuator`
    makes a sampled law a :class:`ControlLaw`."""

    __slots__ = ()


KERNEL_VARIANTS = ("plain", "full")  # the compiled kernel's variants: for PlainLaw packs, for every law


def kernel_variant(law: ControlLaw) -> str:
    """The kernel variant (:data:`KERNEL_VARIANTS`) that runs ``law``: ``"plain"`` for a
    :class:`PlainLaw`, ``"full"`` (every kind, the hold) for any other pack."""
    return "plain" if isinstance(law, PlainLaw) else "full"


# The dummy grid of a law without a table: two breakpoints per axis, zero gains.
_DUMMY_GRID = (*flatten_breakpoints((np.array([-1.0, 1.0]),) * 6), np.zeros((64, 18)))
_NO_LIMIT = np.full(3, np.inf)

HOLD_STATE_SIZE = 7
"""Law state appended by a sampled law (``hold_period > 0``): ``[index k of the last
hold boundary, held command torque (3, N m), held virtual input u (3, N m)]``."""


def _law(
    kind: int,
    I_c: np.ndarray,
    n: float,
    q1: float,
    q2: float,
    r: float,
    grid: tuple[np.ndarray, np.ndarray, np.ndarray],
    K: np.ndarray,
    gain_bound: np.ndarray,
) -> ControlLaw:
    """The pack of every builder: continuous, no limit; ``grid`` is (breakpoints, offsets, gains)."""
    I_c = np.ascontiguousarray(I_c, dtype=float)
    breakpoints, axis_offsets, grid_gains = grid
    return (ControlLaw if kind == ONLINE_SDRE else PlainLaw)(
        kind,
        I_c,
        float(n),
        np.array([q1, q2, r], dtype=float),
        np.ascontiguousarray(breakpoints, dtype=float),
        np.ascontiguousarray(axis_offsets, dtype=np.int64),
        np.ascontiguousarray(grid_gains, dtype=float),
        np.ascontiguousarray(K, dtype=float),
        _NO_LIMIT.copy(),
        0.0,
        np.ascontiguousarray(gain_bound, dtype=float),
        math.sqrt(sum(v * v for v in I_c.ravel().tolist())) * abs(float(n)),
    )


def gain_table_law(
    I_c: np.ndarray,
    n: float,
    q1: float,
    q2: float,
    r: float,
    breakpoints: np.ndarray,
    axis_offsets: np.ndarray,
    grid_gains: np.ndarray,
    gain_bound: np.ndarray | None = None,
) -> ControlLaw:
    """The ``GAIN_TABLE`` law: SDRE gains interpolated from a grid (paper eq. 24).

    ``breakpoints, axis_offsets, grid_gains`` are
    :meth:`sdre_cli.core.gain_table.GainTable.kernel_args`; ``I_c`` in kg m^2, ``n`` in rad/s.
    ``gain_bound`` is the largest ``|k_ij|`` over the grid (18; :attr:`ControlLaw.gain_bound`),
    computed from ``grid_gains`` when not given (pass :meth:`GainTable.gain_bound
    <sdre_cli.core.gain_table.GainTable.gain_bound>` to compute it once per table).
    """
    if gain_bound is None:
        gain_bound = np.abs(grid_gains).max(axis=0)
    return _law(GAIN_TABLE, I_c, n, q1, q2, r, (breakpoints, axis_offsets, grid_gains), np.zeros(18), gain_bound)


def constant_gain_law(
    I_c: np.ndarray, n: float, q1: float, q2: float, r: float, K: np.ndarray, kind: int = CONSTANT_GAIN
) -> ControlLaw:
    """A constant-gain law: ``K`` (3x6, N m per unit of the state) at every state.

    ``kind`` is ``CONSTANT_GAIN`` or, in tests, ``ADVANCE_PROBE``.
    """
    if kind not in (CONSTANT_GAIN, ADVANCE_PROBE):
        raise ValueError(f"constant_gain_law: kind {kind} is not a constant-gain code")
    K = np.asarray(K, dtype=float)
    if K.shape != (3, 6):
        raise ValueError(f"constant_gain_law: K must be 3x6, got shape {K.shape}")
    K = K.reshape(18)
    return _law(int(kind), I_c, n, q1, q2, r, _DUMMY_GRID, K, np.abs(K))


def online_sdre_law(
    I_c: np.ndarray,
    n: float,
    q1: float,
    q2: float,
    r: float,
    max_iter: int = MAX_ITER,
    tol: float = RESIDUAL_TOL,
) -> ControlLaw:
    """The ``ONLINE_SDRE`` law: the CARE at ``x`` solved at every evaluation (docs/model.md §M12).

    ``I_c`` in kg m^2, ``n`` in rad/s, ``q1, q2, r`` the weights of paper eq. 26.
    ``max_iter`` caps the Newton steps of each attempt (warm start, then from scratch) and
    ``tol`` is the convergence threshold of the relative CARE residual
    (:data:`sdre_cli.core.care.RESIDUAL_TOL`). Carries the dummy grid of a constant-gain law.
    """
    if not (max_iter >= 0 and tol > 0.0):
        raise ValueError(f"online_sdre_law: need max_iter >= 0 and tol > 0, got {max_iter}, {tol}")
    settings = np.zeros(18)
    settings[ONLINE_K_MAX_ITER] = float(max_iter)
    settings[ONLINE_K_TOL] = float(tol)
    return _law(ONLINE_SDRE, I_c, n, q1, q2, r, _DUMMY_GRID, settings, np.full(18, np.inf))


def with_actuator(law: ControlLaw, torque_limit_Nm: np.ndarray | None, hold_period_s: float | None) -> ControlLaw:
    """``law`` with an actuator limit and/or a zero-order hold, for any kind of law (a sampled law is
    a :class:`ControlLaw`, not a :class:`PlainLaw`).

    Parameters
    ----------
    law : ControlLaw
    torque_limit_Nm : ndarray, shape (3,), optional
        Limit per body axis (N m), > 0; None: no limit.
    hold_period_s : float, optional
        Control period (s), > 0; None: continuous.
    """
    if torque_limit_Nm is None and hold_period_s is None:
        return law  # the packs are built without a limit or a hold
    limit = _NO_LIMIT.copy() if torque_limit_Nm is None else np.array(torque_limit_Nm, dtype=float).reshape(3)
    period = 0.0 if hold_period_s is None else float(hold_period_s)
    law = law._replace(torque_limit=limit, hold_period=period)
    return ControlLaw(*law) if period > 0.0 else law


def initial_law_state(law: ControlLaw) -> np.ndarray:
    """A fresh state array for ``law``: the kind's own state (empty for the stateless kinds), then,
    for a sampled law, the :data:`HOLD_STATE_SIZE` entries of the hold.

    Raises
    ------
    ValueError
        For a :class:`PlainLaw` that is sampled or online (made with ``_replace``, not the builders):
        its kernel has neither path.
    """
    if isinstance(law, PlainLaw) and (law.hold_period > 0.0 or law.kind == ONLINE_SDRE):
        raise ValueError("initial_law_state: a sampled or online law must be a ControlLaw, not a PlainLaw")
    size = PROBE_STATE_SIZE if law.kind == ADVANCE_PROBE else ONLINE_STATE_SIZE if law.kind == ONLINE_SDRE else 0
    if law.hold_period > 0.0:
        size += HOLD_STATE_SIZE
    return np.zeros(size)


@njit(cache=True)
def law_workspace(law, interp=None) -> LawWork:
    """Scratch buffers for ``law`` (:class:`LawWork`); ``interp`` the interpolation's to use
    (:func:`interp_cache`), a fresh one when None."""
    care = _care_workspace(law)
    if interp is None:
        n_slots = CELL_SLOTS if law.kind == GAIN_TABLE else 1
        return LawWork(np.empty(6), np.empty(18), interp_workspace(law.grid_gains.shape[0], n_slots), care)
    return LawWork(np.empty(6), np.empty(18), interp, care)


_INTERP_CACHES = threading.local()


def interp_cache(law: ControlLaw, n_slots: int = CELL_SLOTS) -> InterpWork:
    """The interpolation workspace of ``law``'s gain grid, kept for the later runs of this thread.

    The cell coefficients it caches are a function of the grid's values alone
    (:func:`~sdre_cli.core.gain_table.interp_gains`), so a run that finds a cell set up by an
    earlier run gets the same bits as one that sets it up; keeping them spares a table run its
    twenty-odd cell set-ups. Keyed by the grid's array itself (through a weak reference, so a new
    table gets a new workspace) and ``n_slots``, the cells it keeps (a gain table's; one for the
    other kinds). The per-run linearisation reads the runs' own (its cells, at the equilibrium, are
    among those a settled run last used). One per thread, so that concurrent runs never share one.
    """
    store = getattr(_INTERP_CACHES, "store", None)
    if store is None:
        store = _INTERP_CACHES.store = {}
    grid = law.grid_gains
    key = (id(grid), n_slots)
    hit = store.get(key)
    if hit is not None and hit[0]() is grid:
        return hit[1]
    for stale in [k for k, (ref, _) in store.items() if ref() is None]:
        del store[stale]
    work = interp_workspace(grid.shape[0], n_slots if law.kind == GAIN_TABLE else 1)
    store[key] = (weakref.ref(grid), work)
    return work


@njit(cache=True, inline="always")
def law_failed(law, law_state) -> bool:
    """Whether the law failed in this run (an ``ONLINE_SDRE`` CARE solve that did not converge)."""
    return law.kind == ONLINE_SDRE and law_state[ONLINE_FAILED] != 0.0


@njit(cache=True, inline="always")
def law_gains(law, law_state, t: float, x, work) -> None:
    """Row-major gain ``K`` (18) of ``law`` at time ``t`` (s) and state ``x = [sigma_s, omega_e]``, in ``work.gains``.

    ``K(x)`` interpolated from the grid (paper eq. 24) for ``GAIN_TABLE``, the CARE's gain at ``x``
    for ``ONLINE_SDRE`` (:func:`online_gains`), ``law.K`` otherwise.
    """
    gains = work.gains
    if law.kind == GAIN_TABLE:
        interp_gains(
            x,
            law.breakpoints,
            law.axis_offsets,
            law.grid_gains,
            gains,
            work.interp,
        )
    elif law.kind == ONLINE_SDRE:
        _online_gains(law, law_state, t, x, gains, work.care)
    else:
        K = law.K
        for g in range(18):
            gains[g] = K[g]


@njit(cache=True, inline="always")
def law_command(law, law_state, t: float, sigma_s, omega_e, x, work):
    """The continuous law's command at ``x = [sigma_s, omega_e]`` (``x`` is ``work.x``, filled) and time ``t`` (s).

    Returns the command torque (N m, ``u`` plus the feedforward of docs/model.md
    §M4) and the virtual input ``u = -K(x) x`` (paper eq. 21), as tuples.
    """
    law_gains(law, law_state, t, x, work)
    k = work.gains
    u0 = 0.0
    u1 = 0.0
    u2 = 0.0
    for j in range(6):
        u0 -= k[j] * x[j]
        u1 -= k[6 + j] * x[j]
        u2 -= k[12 + j] * x[j]
    ff = feedforward_torque(omega_e, orbit_rate_body(sigma_s, law.n), law.I_c)
    return (u0 + ff[0], u1 + ff[1], u2 + ff[2]), (u0, u1, u2)


@njit(cache=True, inline="always")
def _clip(v: float, limit: float) -> float:
    # Comparisons, not min/max: a NaN command stays NaN (the run fails, docs/model.md §M8).
    if v > limit:
        return limit
    if v < -limit:
        return -limit
    return v


@njit(cache=True, inline="always")
def applied_torque(law, law_state, t: float, sigma, omega_e, work):
    """The torque the plant feels at time ``t`` (s) and state ``(sigma, omega_e)``, and the running cost.

    Parameters
    ----------
    law : ControlLaw
    law_state : ndarray
        The law's state (:func:`initial_law_state`); read, never written here, except by
        ``ONLINE_SDRE``, which keeps its warm start and diagnostics there (docs/model.md §M12).
    t : float
        Time (s).
    sigma : 3-vector
        MRP relative to the orbit frame, either set (the law sees the one with ``|sigma| <= 1``).
    omega_e : 3-vector
        ``omega_ob^b`` (rad/s).
    work : LawWork
        ``work.x`` receives ``[sigma_s, omega_e]``.

    Returns
    -------
    tau : tuple of 3 floats
        Applied torque (N m): the command clipped per axis to ``law.torque_limit``
        (docs/model.md §M10).
    command : tuple of 3 floats
        The command torque before the clip (N m): ``u`` plus the feedforward of
        docs/model.md §M4, or, for a sampled law, the command held since the last
        hold boundary (§M11).
    cost_rate : float
        ``x'Qx + u'Ru``, the integrand of paper eq. 18, with the virtual input
        ``u = -K(x) x`` (paper eq. 21; the held one for a sampled law) and the current ``x``.
    """
    sigma_s = shadow_set(sigma)
    x = work.x
    for i in range(3):
        x[i] = sigma_s[i]
        x[3 + i] = omega_e[i]
    if law.hold_period > 0.0:
        o = law_state.shape[0] - HOLD_STATE_SIZE
        cmd = (law_state[o + 1], law_state[o + 2], law_state[o + 3])
        u = (law_state[o + 4], law_state[o + 5], law_state[o + 6])
    else:
        cmd, u = law_command(law, law_state, t, sigma_s, omega_e, x, work)
    q = law.weights_q1_q2_r
    cost_rate = q[0] * (x[0] ** 2 + x[1] ** 2 + x[2] ** 2) + q[1] * (x[3] ** 2 + x[4] ** 2 + x[5] ** 2)
    cost_rate += q[2] * (u[0] ** 2 + u[1] ** 2 + u[2] ** 2)
    lim = law.torque_limit
    tau = (_clip(cmd[0], lim[0]), _clip(cmd[1], lim[1]), _clip(cmd[2], lim[2]))
    return tau, cmd, cost_rate


@njit(cache=True, inline="always")
def command_bound(law, sigma_s, omega_e):
    """Bounds ``b_i >= |command_i|`` (N m) of the law's command at ``(sigma_s, omega_e)``, without its gain.

    The command is ``ff - K(x) x`` with ``x = [sigma_s, omega_e]`` (``|sigma_s| <= 1``) and the
    feedforward ``ff`` of docs/model.md §M4. ``|K_ij(x)| <= gain_bound_ij``
    (:attr:`ControlLaw.gain_bound`), and every term of ``ff`` is a cross product or product with
    ``I_c`` of ``omega_e`` and ``w``, ``|w| = n``: ``|ff_i| <= ||I_c||_F n (3 |omega_e| + n)``
    (:attr:`ControlLaw.feedforward_scale`), with ``|omega_e| <= |omega_1| + |omega_2| + |omega_3|``. So
    ``b_i = ||I_c||_F n (3 |omega_e|_1 + n) + sum_j gain_bound_ij |x_j|``: a few dozen flops
    against the interpolation's thousand, with which a metrics-only run skips the torque of a
    sample it proves changes no metric (docs/model.md §M13). ``inf`` for a sampled law (its held
    command is read, not computed) and for ``ONLINE_SDRE`` (its every evaluation warm-starts the
    next one, so none may be skipped).
    """
    if law.hold_period > 0.0 or law.kind == ONLINE_SDRE:
        return (math.inf, math.inf, math.inf)
    w1 = abs(omega_e[0]) + abs(omega_e[1]) + abs(omega_e[2])
    ff = law.feedforward_scale * (3.0 * w1 + abs(law.n))
    x = (sigma_s[0], sigma_s[1], sigma_s[2], omega_e[0], omega_e[1], omega_e[2])
    g = law.gain_bound
    b0 = ff
    b1 = ff
    b2 = ff
    for j in range(6):
        xj = abs(x[j])
        b0 += g[j] * xj
        b1 += g[6 + j] * xj
        b2 += g[12 + j] * xj
    return (b0, b1, b2)


@njit(cache=True, inline="always")
def advance(law, law_state, t: float, sigma, omega_e, work, at_boundary: bool) -> bool:
    """Commit the law to the solution ``(sigma, omega_e)`` at time ``t`` (s); update ``law_state``.

    The integrator calls this only where the solution is committed: at the
    initial state, at every output sample, and at the end of every accepted
    step (after a shadow-set switch), never on a rejected step or an
    intermediate stage. ``sigma`` has ``|sigma| <= 1``. ``at_boundary`` is True
    at the initial state and at the end of a step that landed on a hold
    boundary ``t0 + k law.hold_period`` (only for a sampled law): there the held
    command and virtual input are recomputed from this state (docs/model.md §M11).

    Returns
    -------
    bool
        True when the law's torque at a given state may have changed, so the
        integrator evaluates the derivative at the step's end again: a sampled
        law at a boundary. False for ``GAIN_TABLE``, ``CONSTANT_GAIN`` and ``ONLINE_SDRE`` otherwise
        (the online law's warm start moves the gain only within the solver's tolerance).
    """
    if law.kind == ADVANCE_PROBE:
        law_state[0] += 1.0
        if law_state[0] > 1.0 and t < law_state[1]:
            law_state[2] += 1.0
        law_state[1] = t
    if at_boundary and law.hold_period > 0.0:
        _hold_command(law, law_state, t, sigma, omega_e, work)
        return True
    return False


@inner_jit
def hold_command(law, law_state, t: float, sigma, omega_e, work) -> None:
    """A sampled law at a hold boundary: recompute and hold the command and virtual input at
    ``(sigma, omega_e)`` and time ``t`` (s) (docs/model.md §M11). Compiled apart from
    :func:`advance`, which is inlined at every output sample, where it is never needed."""
    x = work.x
    for i in range(3):
        x[i] = sigma[i]
        x[3 + i] = omega_e[i]
    cmd, u = law_command(law, law_state, t, (sigma[0], sigma[1], sigma[2]), omega_e, x, work)
    o = law_state.shape[0] - HOLD_STATE_SIZE
    law_state[o] += 1.0
    for i in range(3):
        law_state[o + 1 + i] = cmd[i]
        law_state[o + 4 + i] = u[i]


# What a PlainLaw never needs, picked by the pack's numba type (an overload's implementation is chosen
# for the types; an inlined njit function is typed whole): for it neither the CARE nor a second law copy.
def _online_gains(law, law_state, t, x, gains, care) -> None:
    """:func:`online_gains` in the kernel; for a :class:`PlainLaw` (never online) NaN gains."""
    online_gains(law, law_state, t, x, gains, care)


def _hold_command(law, law_state, t, sigma, omega_e, work) -> None:
    """:func:`hold_command` in the kernel; for a :class:`PlainLaw` (never sampled) nothing."""
    hold_command(law, law_state, t, sigma, omega_e, work)


def plain_law_type(law) -> bool:
    """Whether the numba type ``law`` is a :class:`PlainLaw`'s (for an ``@overload`` that picks what a
    PlainLaw's compiled code leaves out)."""
    return isinstance(getattr(law, "instance_class", None), type) and issubclass(law.instance_class, PlainLaw)


def _nan_gains(law, law_state, t, x, gains, care) -> None:
    for g in range(18):
        gains[g] = math.nan


def _no_hold(law, law_state, t, sigma, omega_e, work) -> None:
    return None


@overload(_online_gains, inline="always")
def _online_gains_typed(law, law_state, t, x, gains, care):
    return _nan_gains if plain_law_type(law) else _online_gains


@overload(_hold_command, inline="always")
def _hold_command_typed(law, law_state, t, sigma, omega_e, work):
    return _no_hold if plain_law_type(law) else _hold_command


def _care_workspace(law):
    """The CARE solver's buffers for ``law`` (:func:`care_workspace`); for a :class:`PlainLaw` None."""
    q = law.weights_q1_q2_r
    return care_workspace(law.I_c, q[0], q[1])


def _no_care(law) -> None:
    return None


@overload(_care_workspace, inline="always")
def _care_workspace_typed(law):
    return _no_care if plain_law_type(law) else _care_workspace
