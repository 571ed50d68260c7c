"""The controller comparison's section, for a study with several controllers (issue 11, point 4):
:func:`~sdre_cli.report.compare.comparison_table`, the nominal-run overlays, the refinement figure
and the quotable paragraph, per case with two or more controllers."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from sdre_cli.report import compare as C
from sdre_cli.report import figures as F
from sdre_cli.report.names import Names
from sdre_cli.report.page import Figure, Files, Section, Table, Text, anchor


class Comparison:
    """The comparison of every case with two or more controllers (none: :attr:`cases` is empty)."""

    RULE = (
        "Nominal: run 0 (nominal inertia). p50/p95: over the ok perturbed runs (run >= 1) of the level; the "
        "runs are paired, run k meets the same spacecraft under every controller. 'vs X [%]' is "
        "100 (value - value of X) / value of X, X being the exact SDRE (sdre-online) when the study has it, "
        "else the first listed controller. A settling time that never comes counts as infinite."
    )

    def __init__(self, runs: pd.DataFrame, config: dict, names: Names):
        self.kinds = C.controller_kinds(config, runs)
        self.cases = {c: k for c, k in C.case_controllers(runs, names.controllers).items() if len(k) > 1}
        self.table = C.comparison_table(runs, names.controllers, self.kinds) if self.cases else None
        self.refinement = C.refinement(self.table, config) if self.table is not None else None
        self.overlays: dict[str, str] = {}
        self.refinement_figs: dict[str, str] = {}
        self.paragraphs = C.paragraph(self.table, self.kinds) if self.table is not None else []

    @property
    def n_refinement_figures(self) -> int:
        """The refinement figures :meth:`render` writes: one per case of a refinement study."""
        return 0 if self.refinement is None else self.refinement["case"].nunique()

    def render(self, out: Path) -> None:
        """Write ``comparison.csv`` and the refinement figures (the overlays are render jobs)."""
        if self.table is None:
            return
        self.table.to_csv(out / "comparison.csv", index=False)
        if self.refinement is None:
            return
        for case, rows in self.refinement.groupby("case", sort=False):
            mine = self.table[self.table["case"] == case]
            exact = mine[[self.kinds.get(c, c) == C.EXACT for c in mine["controller"]]]
            exact_name = str(exact["controller"].iloc[0]) if len(exact) else None
            exact = exact[exact["controller"] == exact_name] if exact_name else None
            name = f"fig_refinement_{case}.png"
            F.save(F.refinement(rows, exact, case, exact_name), out / name, svg=True)
            self.refinement_figs[case] = name

    def display(self, case: str) -> pd.DataFrame:
        """The comparison rows of ``case`` as text cells, the reference named in the headers."""
        g = self.table[self.table["case"] == case]
        ref = str(g["reference"].iloc[0])
        d = g.drop(columns=["case", "reference"]).copy()
        own = (d["controller"] == ref).to_numpy()
        for _, label, _ in C.METRICS:
            cells = d[C.diff_header(label)].map(C.fmt_pct)
            d[C.diff_header(label)] = np.where(own, "reference", cells)
        d = d.rename(columns={C.diff_header(label): f"vs {ref} [%]" for _, label, _ in C.METRICS})
        return d.rename(columns={"runs": "ok runs"})

    def reference(self, case: str) -> str:
        return str(self.table.loc[self.table["case"] == case, "reference"].iloc[0])

    def section(self) -> Section | None:
        """The comparison section (None with one controller per case)."""
        if not self.cases:
            return None
        subs = []
        for case in self.cases:
            blocks = [Table(self.display(case), keys=3)]
            if case in self.overlays:
                caption = f"{case}: nominal runs (run 0) of every controller, principal angle and peak torque"
                blocks.append(Figure(self.overlays[case], caption))
            if case in self.refinement_figs:
                caption = f"{case}: cost J and peak torque against the table's breakpoints per axis"
                blocks.append(Figure(self.refinement_figs[case], caption))
            subs.append(Section(anchor("compare", case), f"{case} (reference: {self.reference(case)})", blocks))
        blocks = [Text(p) for p in self.paragraphs] + [Text(self.RULE), Files(["comparison.csv"])]
        return Section("comparison", "Controller comparison", blocks, subs)
