"""Gain tables of a study's cases."""

from __future__ import annotations

import warnings

from sdre_cli.core.gain_table import GainTable, build_gain_table
from sdre_cli.errors import RiccatiError
from sdre_cli.study.config import Case, ControllerSpec, StudyConfig


def build_case_table(cfg: StudyConfig, case: Case, spec: ControllerSpec | None = None) -> GainTable:
    """Solve and validate the SDRE for ``case`` at every breakpoint of ``spec``'s grid (default: the study's).

    Raises
    ------
    RiccatiError
        Naming the case and the first breakpoint that fails validation.
    """
    try:
        # Ill-conditioned points warn from inside numpy or scipy; the validation of every point
        # decides the outcome, and a warning line would only stand before the one-line error.
        # scipy's LinAlgWarning is a RuntimeWarning (and scipy.linalg is imported only by the
        # fallback solver of a point the batched one missed).
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            return build_gain_table(cfg.inertia, case.q1, case.q2, case.r, cfg.grid(spec))
    except RiccatiError as exc:
        label = case.name if spec is None or spec.breakpoints is None else f"{case.name}/{spec.name}"
        raise RiccatiError(f"case {label}: {exc}") from None
