"""The per-run linearisation's pack: what :func:`sdre_cli.core.linear_jit.linearise_loop` is given,
as one numba structref.

A call from Python converts each argument into its native form, field by field for a ``namedtuple``
pack: the plant, the control law and the interpolation workspace hold some twenty arrays, about
1.4 us a call in a loop of it (README, Speed), beside the linearisation's own 6.5 us. A
structref is converted by reading one pointer (0.2 us a call with two arrays), so
:class:`LinearPack` holds those packs, built once per runner (a thread's law, plant and workspace:
:mod:`sdre_cli.study.simulate`), with the scratch buffers the law's compiled path writes into.
The pack holds the arrays themselves, not copies: the plant's inertia, rewritten in place for each
run (:func:`sdre_cli.core.engine.set_plant_inertia`), is the one the next call reads.

:func:`linear_pack` builds it. This module holds its type (numba pickles the type into its cache by
reference), its buffers (:class:`LinearWork`) and its constructor; :mod:`sdre_cli.core.linear_jit`
the computation.
"""

from __future__ import annotations

from collections import namedtuple

import numpy as np
from numba import njit
from numba.core import types
from numba.experimental import structref
from numba.extending import overload

from sdre_cli.core.controllers import (
    ADVANCE_PROBE,
    ONLINE_SDRE,
    ONLINE_STATE_SIZE,
    PROBE_STATE_SIZE,
    ControlLaw,
    law_workspace,
    plain_law_type,
)
from sdre_cli.core.engine import Samples
from sdre_cli.core.gain_table import SLOPE_TERMS
from sdre_cli.core.metrics import ACC_SIZE, SampleMetrics
from sdre_cli.core.poles import ZOH_WORK

LINEAR_PACK_FIELDS = ("plant", "law", "interp", "scratch", "work", "hold_period")
"""The fields of :class:`LinearPack`: the truth plant (``Plant``), the law without its hold
(:func:`continuous_law`), its interpolation workspace (``InterpWork``), the
buffers of its compiled sample path and of the linearisation (:class:`LinearWork`), and the hold's
period (s; 0 when continuous)."""


@structref.register
class LinearPackType(types.StructRef):
    """numba's type of :class:`LinearPack`: its fields' types, literals widened (a pack built from a
    constant holds the same type as one built from a variable)."""

    def preprocess_fields(self, fields):
        return tuple((name, types.unliteral(typ)) for name, typ in fields)


class LinearPack(structref.StructRefProxy):
    """What the per-run linearisation reads (:data:`LINEAR_PACK_FIELDS`), from Python an opaque handle:
    build it with :func:`linear_pack`."""

    __slots__ = ()


structref.define_proxy(LinearPack, LinearPackType, list(LINEAR_PACK_FIELDS))


LinearWork = namedtuple(
    "LinearWork",
    [
        "x",  # (6,) the equilibrium's state, [sigma, omega_e]
        "tau",  # (3,) the law's applied torque there, N m
        "command",  # (3,) and its command, N m
        "gains",  # (18,) and its gain, row-major
        "unevaluated",  # (3,) the solve's last step, taken without an evaluation of the law
        "delta",  # (3,) a chord step
        "f",  # (6,) the plant's right-hand side
        "residual",  # (3,)
        "chord",  # (3, 3) the chord method's Jacobian
        "solve",  # (3, 3) its elimination's scratch
        "J",  # (9, 6) the plant's and the feedforward's Jacobians
        "jacobian_work",  # (5, 3, 3) their scratch
        "A",  # (6, 6)
        "B",  # (6, 3)
        "K",  # (3, 6) the loop gain, -dc/dx
        "Ad",  # (6, 6) the plant sampled with the hold
        "Bd",  # (6, 3)
        "zoh",  # (ZOH_WORK, 9, 9) the hold's discretisation's scratch
        "M",  # (6, 6) the closed loop
        "terms",  # (6, 3) the gain's slope terms, (dK/dx_k) x
        "own",  # (6, 3) those of the cell that holds x
        "other",  # (6, 3) those of a neighbouring cell
        "rows",  # (64 * 3,) a cell's rows contracted with x
        "fd_slopes",  # (6, 18) the online gain's slopes by central differences
        "fd_point",  # (6,)
        "fd_values",  # (4, 18)
        "fd_gains",  # (18,)
        "fd_tau",  # (3,)
        "fd_command",  # (3,)
        "eig_a",  # (6, 6) the eigenvalues' scratch
        "eig_v",  # (6,)
        "eig_wr",  # (6,)
        "eig_wi",  # (6,)
        "poles",  # (6,) complex: of the loop, z when sampled
        "s_poles",  # (6,) complex: as s, 1/s
    ],
)
"""The per-run linearisation's buffers (:func:`linear_work`), held by its :class:`LinearPack`: it
then allocates nothing (each of its thirty-odd arrays cost a call about 0.1 us to allocate and free)."""


@njit(cache=True)
def linear_work() -> LinearWork:
    """Fresh :class:`LinearWork` buffers (their contents undefined until written)."""
    return LinearWork(
        np.zeros(6),
        np.empty(3),
        np.empty(3),
        np.empty(18),
        np.zeros(3),
        np.empty(3),
        np.empty(6),
        np.empty(3),
        np.empty((3, 3)),
        np.empty((3, 3)),
        np.empty((9, 6)),
        np.empty((5, 3, 3)),
        np.empty((6, 6)),
        np.zeros((6, 3)),
        np.empty((3, 6)),
        np.empty((6, 6)),
        np.empty((6, 3)),
        np.empty((ZOH_WORK, 9, 9)),
        np.empty((6, 6)),
        np.zeros((6, SLOPE_TERMS)),
        np.empty((6, SLOPE_TERMS)),
        np.empty((6, SLOPE_TERMS)),
        np.empty(64 * SLOPE_TERMS),
        np.empty((6, 18)),
        np.empty(6),
        np.empty((4, 18)),
        np.empty(18),
        np.empty(3),
        np.empty(3),
        np.empty((6, 6)),
        np.empty(6),
        np.empty(6),
        np.empty(6),
        np.empty(6, np.complex128),
        np.empty(6, np.complex128),
    )


@njit(cache=True)
def continuous_law(law):
    """``law`` without its hold (``hold_period`` 0): the sampled law computes its command with the
    continuous one (docs/model.md §M11), and the hold is the discretisation's business."""
    return ControlLaw(
        law.kind,
        law.I_c,
        law.n,
        law.weights_q1_q2_r,
        law.breakpoints,
        law.axis_offsets,
        law.grid_gains,
        law.K,
        law.torque_limit,
        0.0,
        law.gain_bound,
        law.feedforward_scale,
    )


@njit(cache=True, no_cpython_wrapper=True, no_cfunc_wrapper=True)
def _scratch(law, interp):
    """The buffers the law's compiled functions need: state, workspace, one output sample, metrics."""
    size = ONLINE_STATE_SIZE if law.kind == ONLINE_SDRE else PROBE_STATE_SIZE if law.kind == ADVANCE_PROBE else 0
    keep = law.hold_period == 0.0  # True (a continuous law), typed as the runtime bool the kernel's packs hold
    samples = Samples(np.zeros(1), np.empty((1, 3)), np.empty((1, 3)), np.empty((1, 3)), np.empty((1, 3)), keep)
    metrics = SampleMetrics(np.zeros(2), np.full(6, -np.inf), np.full(6, np.inf), np.zeros(ACC_SIZE))
    return np.zeros(size), law_workspace(law, interp), samples, metrics


def _continuous(law):
    """:func:`continuous_law`; a :class:`~sdre_cli.core.controllers.PlainLaw` itself (never sampled, never
    online: picked by the pack's numba type as in :mod:`sdre_cli.core.controllers`, so that its pack
    holds no ``ControlLaw`` copy, whose linearisation would compile the online CARE and the hold of
    the "full" law path, about half of its cold compile)."""
    return continuous_law(law)


def _same_law(law):
    return law


@overload(_continuous, inline="always")
def _continuous_typed(law):
    return _same_law if plain_law_type(law) else _continuous


@njit(cache=True)
def linear_pack(plant, law, interp):
    """The :class:`LinearPack` of ``law``'s loop on ``plant``: what
    :func:`~sdre_cli.core.linear_jit.linearise_loop` reads, the very arrays given (``plant``'s inertia
    may be rewritten in place between calls), with the law without its hold (:func:`continuous_law`)
    and the buffers of its compiled sample path and of the linearisation, allocated here once.

    Parameters
    ----------
    plant : Plant
        The truth plant's pack (:func:`sdre_cli.core.engine.make_plant`).
    law : ControlLaw
        The law with its actuator; with a hold (``hold_period > 0``) the loop is sampled.
    interp : InterpWork
        The law's interpolation workspace (:func:`sdre_cli.core.controllers.interp_cache`).
    """
    period = law.hold_period
    continuous = _continuous(law)
    return LinearPack(plant, continuous, interp, _scratch(continuous, interp), linear_work(), period)
