"""The per-run linearisation's pack: what :func:`sdre_cli.core.linear_jit.linearise_loop` is given,
as one numba structref.

A call from Python converts each argument into its native form, field by field for a ``namedtuple``
pack: the plant, the control law and the interpolation workspace hold some twenty arrays, about
1.4 us a call in a loop of it and 4 us right after a kernel run (README, Speed), beside the
linearisation's own 10 to 13 us. A structref is converted by reading one pointer, so
:class:`LinearPack` holds those packs, built once per runner (a thread's law, plant and workspace:
:mod:`sdre_cli.study.simulate`), with the scratch buffers the law's compiled path writes into.
The pack holds the arrays themselves, not copies: the plant's inertia, rewritten in place for each
run (:func:`sdre_cli.core.engine.set_plant_inertia`), is the one the next call reads.

:func:`sdre_cli.core.linear_jit.linear_pack` builds it; this module defines its type (importable on
its own: numba pickles the type into its cache by reference) and its buffers, :class:`LinearWork`.
"""

from __future__ import annotations

from collections import namedtuple

import numpy as np
from numba import njit
from numba.core import types
from numba.experimental import structref

from sdre_cli.core.gain_table import SLOPE_TERMS
from sdre_cli.core.poles import ZOH_WORK

LINEAR_PACK_FIELDS = ("plant", "law", "interp", "scratch", "work", "hold_period")
"""The fields of :class:`LinearPack`: the truth plant (``Plant``), the law without its hold
(:func:`sdre_cli.core.linear_jit.continuous_law`), its interpolation workspace (``InterpWork``), the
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
    build it with :func:`sdre_cli.core.linear_jit.linear_pack`."""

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
