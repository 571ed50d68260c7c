"""The verdict section, the page's first: one compact matrix per case, and ``verdict.csv``.

Each matrix has a row per controller and level and, per requirement of the config (its limit in the
header), the percent of the perturbed runs that pass with its 95 % Wilson interval and the verdict;
then all requirements together, the deciding requirement (lowest pass fraction), the nominal run 0
(shown apart: it does not count) and, with an actuator limit, the percent of runs that reached it.
The numbers are those of :func:`~sdre_cli.study.verdict.verdict_table`, which the console summary of
``sdre montecarlo`` and ``sdre report --fail-on-verdict`` read too.

``verdict.csv`` is that table, one row per scenario and requirement, under one first line
``# sdre: <provenance JSON>`` (read it with ``pandas.read_csv(path, skiprows=1)``).
"""

from __future__ import annotations

import json
import math
import warnings
from pathlib import Path

import pandas as pd

from sdre_cli.errors import StorageError
from sdre_cli.report import worstcase as W
from sdre_cli.report.names import Names
from sdre_cli.report.page import Files, Section, Table, Text, anchor
from sdre_cli.report.text import percent
from sdre_cli.storage.parquet import provenance
from sdre_cli.study.verdict import ALL, FAIL, NONE, PASS, RULE, failure_line

FILE = "verdict.csv"
PROVENANCE_PREFIX = "# sdre: "
"""The first line of ``verdict.csv`` starts so; the rest of it is the provenance record (JSON)."""


def _pct(x: float) -> str:
    return percent(x).removesuffix(" %")


def _cell(r: dict) -> str:
    """``"97 % [91.5, 99.0] PASS"``: pass percent, 95 % Wilson interval in percent, verdict."""
    if not r["runs"]:
        return "no runs"
    return f"{percent(r['fraction'])} [{_pct(r['wilson_low'])}, {_pct(r['wilson_high'])}] {r['verdict']}"


def _run0(rows: list[dict]) -> str:
    """What the nominal run 0 does, from the scenario's single-requirement rows."""
    known = [r for r in rows if not pd.isna(r["run0_passes"])]
    if not known:
        return "missing"
    failing = [r["requirement"] for r in known if not r["run0_passes"]]
    return "meets all" if not failing else "fails " + ", ".join(failing)


def matrix(table: pd.DataFrame, case: str, several: bool) -> pd.DataFrame:
    """The verdict matrix of one case (see the module docstring)."""
    # Plain records, grouped here in their order: pandas' groupby and itertuples per scenario cost 15 ms
    # each, 0.7 s for a sweep's 44 scenarios.
    scenarios: dict[tuple, list[dict]] = {}
    for r in table[table["case"] == case].to_dict("records"):
        scenarios.setdefault((r["controller"], r["level"]), []).append(r)
    rows = []
    for (ctrl, level), g in scenarios.items():
        allr = next(r for r in g if r["requirement"] == ALL)
        row = {"controller": ctrl} if several else {}
        row |= {"level": level, "runs": allr["runs"]}
        for r in g:
            head = ALL if r["requirement"] == ALL else f"{r['requirement']} <= {r['limit']:g} {r['unit']}"
            row[head] = _cell(r)
        row["deciding"] = next((r["requirement"] for r in g if r["deciding"]), NONE)
        row["run 0"] = _run0([r for r in g if r["requirement"] != ALL])
        if not math.isnan(allr["saturated_runs_fraction"]):
            row["runs reaching the actuator limit"] = percent(allr["saturated_runs_fraction"])
        rows.append(row)
    return pd.DataFrame(rows)


def section(table: pd.DataFrame, names: Names, actuator_text: str = "", worst: W.WorstCases | None = None) -> Section:
    """The verdict: a one-line outcome, a matrix per case, the rule; with ``worst`` (the study's worst
    cases, :mod:`sdre_cli.report.worstcase`), each case's worst inside the set beside its matrix."""
    line = failure_line(table, names.several)
    n = table.loc[table["requirement"] == ALL, "verdict"].size
    if line is None:
        head = Text(f"{PASS}: all {n} scenario(s) meet every requirement.")
    else:
        head = Text(line.replace("verdict: ", "", 1), warn=True)
    blocks = [head, Text(RULE)] + ([Text(actuator_text)] if actuator_text else []) + [Files([FILE])]
    worst = worst or W.WorstCases()
    if worst.note:
        blocks.append(Text(worst.note, warn=True))
    if worst.table is not None:
        bad = W.failing_count(worst.table)
        blocks.append(Text(W.TEXT))
        if bad:
            line = f"{bad} scenario(s) have a spacecraft inside the set that fails the requirements."
            blocks.append(Text(line, warn=True))
        blocks.append(Files([W.FILE]))
    subs = []
    for case in dict.fromkeys(table["case"]):
        m = matrix(table, case, names.several)
        keys = 2 if names.several else 1
        verdicts = table[(table["case"] == case) & (table["requirement"] == ALL)]["verdict"]
        title = f"Verdict: {case}, {FAIL if (verdicts == FAIL).any() else PASS}"
        tables = [Table(m, keys=keys)]
        if worst.table is not None and (worst.table["case"] == case).any():
            tables += [Text(f"{W.TITLE}:"), Table(W.display(worst.table, case, names.several), keys=keys)]
        subs.append(Section(anchor("verdict", case), title, tables))
    return Section("verdict", "Verdict", blocks, subs)


def write_csv(path: Path, table: pd.DataFrame, meta: dict, kind: str = "verdict") -> None:
    """``verdict.csv`` at ``path`` (the report's staging directory: the door commits it whole); with
    another ``kind``, another table of the report under the same provenance line."""
    record = provenance(kind=kind, study=meta.get("study"), config_hash=meta.get("config_hash"))
    with open(path, "w", newline="") as f:
        f.write(PROVENANCE_PREFIX + json.dumps(record) + "\n")
        table.to_csv(f, index=False)


def read_csv(path: Path) -> tuple[pd.DataFrame, dict]:
    """A ``verdict.csv`` and its provenance record."""
    with open(path) as f:
        first = f.readline()
        if not first.startswith(PROVENANCE_PREFIX):
            raise StorageError(f"{path}: first line is not the sdre provenance ({PROVENANCE_PREFIX.strip()} ...)")
        return _read_exact(f), json.loads(first[len(PROVENANCE_PREFIX) :])


def _read_exact(f) -> pd.DataFrame:
    """The CSV of ``f`` with every float as written: pandas' default parser (either engine) can be
    an ulp off; ``float_precision="round_trip"`` is exact, but deprecated from pandas 3.1 (a warning
    we silence here, since no exact replacement exists yet) and, once removed, the default is used."""
    start = f.tell()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FutureWarning)
            warnings.simplefilter("ignore", DeprecationWarning)
            return pd.read_csv(f, float_precision="round_trip")
    except (TypeError, ValueError):
        f.seek(start)
        return pd.read_csv(f)


def actuator_text(limit: float | list | None) -> str:
    """What an actuator limit does to the torque requirement ("" without one)."""
    if limit is None:
        return ""
    text = ", ".join(f"{v:g}" for v in limit) if isinstance(limit, list) else f"{limit:g}"
    return (
        f"Actuator limit: the applied torque is clipped to |tau_i| <= ({text}) N m per axis, so the torque "
        "requirement is met by construction wherever the limit is within it; pass/fail then rests on "
        "settling and final pointing."
    )
