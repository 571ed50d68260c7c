"""The worst spacecraft inside each level's set (``sdre worstcase``) in the report: "worst inside the set".

A study's worst-case directory is ``<study dir>/worstcase/`` (where ``sdre worstcase`` writes by
default when the study is ``results/<study name>``), or the one ``sdre report --worstcase WCDIR``
names. Its rows join the verdict section (per case, per controller and level that has one, the
worst value of each searched metric, whether that spacecraft meets the requirements, and the
study's Monte Carlo maximum of the same metric beside it) and the sweep figure (the worst cases'
largest requirement violation per level), and are written to ``worstcase.csv``.

A worst-case directory belongs to the study when both ran the same config: the hash of the
worst-case search's config equals that of the study's stored config document before the CLI's
``--runs`` and ``--trajectories`` (which change no set). A named directory of another config is
refused in one line; the default one is then left out with a note. Without one, the report is as
before.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from sdre_cli.errors import SdreError, StorageError
from sdre_cli.storage.directory import CUT_COMMIT, commit_pending
from sdre_cli.storage.worstcase import WORSTCASE_FILE, read_worstcase
from sdre_cli.study.config import Requirements, parse_config
from sdre_cli.study.worstcase import monte_carlo_max

DEFAULT_DIR = "worstcase"
"""The study's worst-case directory, inside the study directory."""

FILE = "worstcase.csv"
"""The report's table of the worst cases beside the Monte Carlo maxima."""

TITLE = "Worst inside the set"

INF_MARGIN = "inf (fails or never settles)"
"""How the verdict shows an infinite requirement margin (a run that failed or never settles)."""

TEXT = (
    "Worst inside the set: the spacecraft of the level's uncertainty set that maximises each searched metric "
    "(`sdre worstcase`: differential evolution and a local polish over the set the level samples), beside the "
    "largest value of the study's runs of that level. A worst case that does not meet the requirements is a "
    "failing spacecraft inside the set, whatever the pass rate of the Monte Carlo runs."
)


@dataclass
class WorstCases:
    """The worst cases a report shows.

    Attributes
    ----------
    table : DataFrame or None
        :func:`table` (the rows of ``worstcase.csv``); None without a worst-case directory of the study.
    note : str
        Why a worst-case directory at the default place is left out ("" when none is).
    """

    table: pd.DataFrame | None = None
    note: str = ""


def _base_hash(meta: dict) -> str | None:
    """The hash of the config a result ran, before ``--runs`` and ``--trajectories``."""
    doc = meta.get("document")
    if isinstance(doc, dict):
        try:
            return parse_config(doc, "the stored config").config_hash
        except SdreError:
            return None
    return meta.get("config_hash")


def load(
    study_dir: Path, study_meta: dict, runs: pd.DataFrame, req: Requirements, named: Path | None = None
) -> WorstCases:
    """The worst cases of the study (module docstring): those of ``named`` when given, else of
    ``study_dir/worstcase`` when it holds a worst-case result.

    Raises
    ------
    StorageError
        One line when ``named`` is not a worst-case result, was cut short, or ran another config.
    """
    wc_dir = Path(named) if named is not None else Path(study_dir) / DEFAULT_DIR
    if named is None and not (wc_dir / WORSTCASE_FILE).is_file():
        return WorstCases()
    try:
        if commit_pending(wc_dir):
            raise StorageError(f"{wc_dir}: {CUT_COMMIT}")
        rows, meta = read_worstcase(wc_dir)
        mine, theirs = _base_hash(study_meta), _base_hash(meta)
        if mine is None or mine != theirs:
            raise StorageError(
                f"{wc_dir}: worst cases of another config (hash {theirs}) than the study's ({mine}); "
                "run `sdre worstcase` on the study's config"
            )
    except StorageError as e:
        if named is not None:
            raise
        return WorstCases(note=f"{e}: left out of the report")
    return WorstCases(table(rows, runs, req))


def table(worst: pd.DataFrame, runs: pd.DataFrame, req: Requirements) -> pd.DataFrame:
    """One row per stored worst case: its scenario and metric, the worst value, whether that spacecraft
    meets the requirements, its largest requirement violation over its limit (above 0: it fails),
    its disk margins, the study's Monte Carlo maximum of the metric (run 0 included; NaN when the
    study has no run of that scenario) and runs, and the search's runs."""
    out = []
    for r in worst.itertuples(index=False):
        mc, n = monte_carlo_max(runs, r.case, r.controller, r.level, r.metric, req)
        out.append(
            {
                "case": r.case,
                "controller": r.controller,
                "level": r.level,
                "metric": r.metric,
                "worst_value": float(r.value),
                "meets_requirements": bool(r.meets_requirements),
                "requirement_margin": float(r.requirement_margin),
                "disk_margin": float(r.disk_margin),
                "disk_gain_margin_dB": float(r.disk_gain_margin_dB),
                "disk_phase_margin_deg": float(r.disk_phase_margin_deg),
                "monte_carlo_max": mc,
                "monte_carlo_runs": n,
                "runs_used": int(r.runs_used),
            }
        )
    return pd.DataFrame(out, columns=list(_DISPLAY))


_DISPLAY = {
    "case": "case",
    "controller": "controller",
    "level": "level",
    "metric": "metric",
    "worst_value": "worst inside the set",
    "meets_requirements": "meets requirements",
    "requirement_margin": "largest violation / limit",
    "disk_margin": "disk margin",
    "disk_gain_margin_dB": "disk gain margin [dB]",
    "disk_phase_margin_deg": "disk phase margin [deg]",
    "monte_carlo_max": "Monte Carlo max",
    "monte_carlo_runs": "Monte Carlo runs (run 0 included)",
    "runs_used": "search runs",
}


def display(t: pd.DataFrame, case: str, several: bool) -> pd.DataFrame:
    """The rows of ``t`` (:func:`table`) of ``case`` as the verdict section shows them."""
    d = t[t["case"] == case].drop(columns=["case"] + ([] if several else ["controller"])).copy()
    d["meets_requirements"] = d["meets_requirements"].map(lambda v: "yes" if v else "no")
    d["requirement_margin"] = [v if v != math.inf else INF_MARGIN for v in d["requirement_margin"]]
    for col in ("worst_value", "monte_carlo_max"):  # a margin's inf is not a settling time's "never"
        d[col] = [INF_MARGIN if m == "requirement_margin" and v == math.inf else v for m, v in zip(d["metric"], d[col])]
    d["monte_carlo_max"] = [v if n else "not in the study" for v, n in zip(d["monte_carlo_max"], d["monte_carlo_runs"])]
    return d.rename(columns=_DISPLAY)


def sweep_marks(t: pd.DataFrame | None) -> pd.DataFrame | None:
    """Per (case, controller, level), the largest requirement violation over its limit among the stored
    worst cases (any searched metric; above 0: a spacecraft inside the set fails), for the sweep
    figure: columns ``case, controller, level, requirement_margin``; None without worst cases."""
    if t is None or t.empty:
        return None
    g = t.groupby(["case", "controller", "level"], sort=False, observed=True)["requirement_margin"]
    return g.max().reset_index()


def failing_count(t: pd.DataFrame) -> int:
    """Scenarios with a worst case that misses the requirements."""
    bad = t[~t["meets_requirements"]]
    return len(bad.groupby(["case", "controller", "level"], sort=False)) if len(bad) else 0
