"""The ``ONLINE_SDRE`` law's gain: the exact pointwise SDRE, the CARE at ``x`` solved at every
evaluation in the kernel (docs/model.md §M12), warm-started from the last solution; its layout of the
law state and of its settings in ``ControlLaw.K``. :mod:`sdre_cli.core.controllers` builds the pack
(:func:`~sdre_cli.core.controllers.online_sdre_law`) and calls :func:`online_gains`.
"""

from __future__ import annotations

import math

from sdre_cli.core.care import CARE_OK, sdre_care
from sdre_cli.core.jit import inner_jit

# Law state of ONLINE_SDRE (indices). The warm start (valid flag and P) is what the law
# reads; the rest are diagnostics the kernel writes and never reads back.
ONLINE_WARM = 0
ONLINE_FAILED = 1
ONLINE_FAIL_TIME = 2
ONLINE_EVALS = 3
ONLINE_STEPS = 4
ONLINE_FALLBACKS = 5
ONLINE_MAX_STEPS = 6
ONLINE_P = 7
ONLINE_STATE_SIZE = ONLINE_P + 36
"""Law state of ``ONLINE_SDRE``: ``[warm start valid (0/1), failed (0/1), time of the first failed
solve (s), evaluations, Newton steps (Lyapunov solves) over all evaluations, from-scratch solves,
most Newton steps of one evaluation, P of the last solution (36, row-major)]``."""

# ControlLaw.K of ONLINE_SDRE: the solver's settings.
ONLINE_K_MAX_ITER = 0
ONLINE_K_TOL = 1


@inner_jit
def online_gains(law, law_state, t: float, x, gains, care) -> None:
    """``ONLINE_SDRE``: ``K(x) = R^-1 B' P(x)`` (18, row-major) into ``gains``, the CARE solved at ``x``.

    Warm-started from the law state's ``P`` (the last successful solve of this run) and,
    on success, leaves its solution there for the next evaluation (docs/model.md §M12 says
    why that keeps runs deterministic). A failed solve at a finite state marks the law
    state failed with the time ``t`` (s) of the first failure, and the gains NaN, then and at
    every later evaluation; the kernel ends the run at its next step (:func:`law_failed`).
    A non-finite state (a trial stage of a step that blew up) gives NaN gains without a
    failure: the step is rejected, as for any non-finite derivative (docs/model.md §M8).
    """
    # After a failure every evaluation is NaN: no sample after it looks valid.
    finite = law_state[ONLINE_FAILED] == 0.0
    for i in range(6):
        if not math.isfinite(x[i]):
            finite = False
    if not finite:
        for g in range(18):
            gains[g] = math.nan
        return
    settings = law.K
    status, steps, fallback = sdre_care(
        (x[0], x[1], x[2]),
        (x[3], x[4], x[5]),
        law.I_c,
        care.q_diag,
        law.weights_q1_q2_r[2],
        law_state,
        ONLINE_P,
        law_state[ONLINE_WARM] != 0.0,
        int(settings[ONLINE_K_MAX_ITER]),
        settings[ONLINE_K_TOL],
        care,
    )
    law_state[ONLINE_EVALS] += 1.0
    law_state[ONLINE_STEPS] += steps
    if fallback:
        law_state[ONLINE_FALLBACKS] += 1.0
    if steps > law_state[ONLINE_MAX_STEPS]:
        law_state[ONLINE_MAX_STEPS] = steps
    if status != CARE_OK:
        if law_state[ONLINE_FAILED] == 0.0:
            law_state[ONLINE_FAILED] = 1.0
            law_state[ONLINE_FAIL_TIME] = t
        for g in range(18):
            gains[g] = math.nan
        return
    P, K = care.P, care.K
    for i in range(6):
        for j in range(6):
            law_state[ONLINE_P + 6 * i + j] = P[i, j]
    law_state[ONLINE_WARM] = 1.0
    for i in range(3):
        for j in range(6):
            gains[6 * i + j] = K[i, j]
