"""The gain of the linear-quadratic regulator the paper contrasts the SDRE with (docs/model.md §M5).

Computed once per controller, in the parent process, from the CARE at ``x = 0``; the constant-gain
law of :mod:`sdre_cli.core.controllers` applies it. scipy is imported only when a gain is solved:
the integrator's workers need the gain, not scipy.
"""

from __future__ import annotations

import numpy as np


def lqr_gain(inertia: np.ndarray, q1: float, q2: float, r: float) -> np.ndarray:
    """LQR gain ``K = R^-1 B' P`` (3x6) of the CARE at ``x = 0`` (paper eqs. 19-22, docs/model.md §M5).

    ``A(0) = [[0, I/4], [0, 0]]``, ``B = [0; I^-1]`` with the nominal ``inertia``
    (kg m^2) and the weights of paper eq. 26.

    Raises
    ------
    RiccatiError
        When the solution does not validate (see :func:`sdre_cli.core.riccati.check_problem`).
    """
    # Imported here: the integrator's workers need the gain, not scipy.
    from sdre_cli.core.dynamics import sdc_A, sdc_B
    from sdre_cli.core.gain_table import weights
    from sdre_cli.core.riccati import care_gain, check_care, check_problem, solve_care
    from sdre_cli.errors import RiccatiError

    I = np.ascontiguousarray(inertia, dtype=float)
    I_inv = np.linalg.inv(I)
    A = sdc_A(np.zeros(3), np.zeros(3), I, I_inv)
    B = sdc_B(I_inv)
    Q, R = weights(q1, q2, r)
    P = solve_care(A, B, Q, R)
    problem = check_problem(check_care(A, B, Q, R, P), P)
    if problem is not None:
        raise RiccatiError(f"LQR at x = 0: {problem}")
    return care_gain(B, R, P)
