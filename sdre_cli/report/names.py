"""File names, titles and scenario labels of the report."""

from __future__ import annotations

import pandas as pd

from sdre_cli.storage.validate import config_controllers
from sdre_cli.study.verdict import scenario_label

Scenario = tuple[str, str, str]
"""``(case, controller, level)``."""


def distinct(frame: pd.DataFrame, columns: str | list[str]) -> list:
    """The distinct values of ``frame[columns]`` in order of first appearance: of one column (a name),
    its values; of several (a list), tuples. As ``list(dict.fromkeys(zip(...)))`` over the rows, in
    whole-column operations (that loop takes about 4 s over a 10^6-run study's three name columns)."""
    if isinstance(columns, str):
        return frame[columns].unique().tolist()
    return list(frame[list(columns)].drop_duplicates().itertuples(index=False, name=None))


class Names:
    """File names, titles and scenario labels.

    A study with one controller keeps the names of a study from before controllers were
    crossed with cases (``fig_attitude_<case>.png``, ``case/level``); with several, the
    controller joins them (``fig_attitude_<case>_<controller>.png``, ``case/controller/level``),
    so that no controller's figure overwrites another's.
    """

    def __init__(self, runs: pd.DataFrame, config: dict):
        order = [ctrl for c in config.get("cases", []) for ctrl in config_controllers(config, c)]
        ran = distinct(runs, "controller") if "controller" in runs.columns else []
        self.controllers = list(dict.fromkeys(order + [str(c) for c in ran]))
        self.several = len(self.controllers) > 1

    def tag(self, case: str, controller: str) -> str:
        return f"{case}_{controller}" if self.several else case

    def label(self, case: str, controller: str) -> str:
        return f"{case}, {controller}" if self.several else case

    def scenario(self, case: str, controller: str, level: str) -> str:
        return scenario_label(case, controller, level, self.several)
