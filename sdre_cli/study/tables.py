"""Gain tables of a study's cases."""

from __future__ import annotations

import warnings

from scipy.linalg import LinAlgWarning

from sdre_cli.core.gain_table import GainTable, build_gain_table
from sdre_cli.errors import RiccatiError
from sdre_cli.study.config import Case, StudyConfig


def build_case_table(cfg: StudyConfig, case: Case) -> GainTable:
    """Solve and validate the SDRE at every breakpoint of ``cfg`` for ``case``.

    Raises
    ------
    RiccatiError
        Naming the case and the first breakpoint that fails validation.
    """
    try:
        # Ill-conditioned points warn from inside scipy; the validation of every point decides
        # the outcome, and a warning line would only stand before the one-line error.
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            warnings.simplefilter("ignore", LinAlgWarning)
            return build_gain_table(cfg.inertia, case.q1, case.q2, case.r, cfg.breakpoints)
    except RiccatiError as exc:
        raise RiccatiError(f"case {case.name}: {exc}") from None
