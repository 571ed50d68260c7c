"""The robustness sweep's section: per (case, controller) and level the fraction of runs meeting the
requirements with its Wilson interval, and the largest passing level."""

from __future__ import annotations

import pandas as pd

from sdre_cli.report.names import Names
from sdre_cli.report.page import Figure, Files, Items, Section, Table, Text
from sdre_cli.report.text import percent
from sdre_cli.study.config import Requirements, config_levels
from sdre_cli.study.summary import PASS_FRACTION, largest_passing_level, sweep_table, wilson_interval
from sdre_cli.study.verdict import MIN_PASSING_RUNS

T1_COLUMN = "largest sweep level meeting requirements (Wilson lower bound >= 0.95)"

RULE = (
    "A sweep level passes when the 95 % Wilson score interval (z = 1.96) of the fraction of its perturbed runs "
    f"(run >= 1) meeting the requirements has a LOWER bound of at least {PASS_FRACTION:g}; with 200 runs that "
    "allows at most three failures. The largest level of a case is the passing level of largest percent "
    "(Table 1's last column uses the same rule)."
)


class Sweep:
    """The sweep of a study whose levels a robustness sweep generated (:meth:`of`)."""

    def __init__(self, table: pd.DataFrame, names: Names):
        self.table = table
        self.largest = largest_passing_level(table)
        self.names = names

    @classmethod
    def of(cls, runs: pd.DataFrame, config: dict, req: Requirements, names: Names) -> Sweep | None:
        """The sweep of the study, or None when its levels are not a sweep's."""
        if not (config.get("montecarlo") or {}).get("sweep"):
            return None
        return cls(sweep_table(runs, req, config_levels(config)), names)

    def display(self) -> pd.DataFrame:
        d = self.table.copy()
        d["fraction"] = d["fraction"].map(percent)
        d["95 % Wilson interval"] = [f"[{lo:.3f}, {hi:.3f}]" for lo, hi in zip(d["wilson_low"], d["wilson_high"])]
        d["passes"] = d["passes"].map(lambda v: "yes" if v else "no")
        d = d.rename(columns={"n": "runs", "k": "meeting requirements", "percent": "percent [%]"})
        cols = ["case", "controller", "level", "percent [%]", "runs", "meeting requirements", "fraction"]
        return d[cols + ["95 % Wilson interval", "passes"]]

    def largest_lines(self) -> list[str]:
        lines = [
            f"{self.names.label(case, ctrl)}: largest level meeting the requirements in >= 95 % of runs (Wilson "
            f"lower bound >= {PASS_FRACTION:g}): {lv if lv is not None else 'none'}"
            for (case, ctrl), lv in self.largest.items()
        ]
        n = int(self.table["n"].min()) if len(self.table) else 0
        best = wilson_interval(n, n)[0] if n else 0.0
        if best < PASS_FRACTION:
            lines.append(
                f"With {n} runs per level even no failure gives a lower bound of {best:.3f}, below "
                f"{PASS_FRACTION:g}: no level can pass (at least {MIN_PASSING_RUNS} runs are needed)."
            )
        return lines

    def table1_column(self, t1: pd.DataFrame) -> list[str]:
        """Table 1's last column: the largest passing level of each row's (case, controller)."""
        return [self.largest.get(p) or "none" for p in zip(t1["case"], t1["controller"])]

    def section(self) -> Section:
        caption = "Fraction of runs meeting the requirements per sweep level, 95 % Wilson intervals"
        blocks = [Figure("fig_sweep.png", caption), Items(self.largest_lines()), Text(RULE), Files(["sweep.csv"])]
        display = self.display()
        subs = [
            Section(f"sweep-{k}", f"Sweep: {self.names.label(case, ctrl)}", [Table(g.drop(columns=["case"]), keys=2)])
            for k, ((case, ctrl), g) in enumerate(display.groupby(["case", "controller"], sort=False))
        ]
        return Section("sweep", "Robustness sweep", blocks, subs)
