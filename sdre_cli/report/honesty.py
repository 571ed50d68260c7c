"""The report's honesty sections: its provenance, what is missing (scenarios, runs, trajectories) and
the failed runs, never dropped silently."""

from __future__ import annotations

import pandas as pd

from sdre_cli.report.names import Names, Scenario
from sdre_cli.report.page import Items, Section, Table, Text
from sdre_cli.storage.consistency import TrajectoryIndex, run_ranges
from sdre_cli.storage.results import RUNS_FILE

MAX_LISTED = 200
"""Most failed runs listed in index.html and summary.md; ``failed_runs.csv`` has them all."""


class Honesty:
    """What the report must show besides the statistics: failed runs and missing trajectories."""

    def __init__(
        self, failed: pd.DataFrame, gap_lines: list[str], kept_text: str | None = None, run_lines: list[str] = ()
    ):
        self.failed = failed
        self.gap_lines = gap_lines
        self.kept_text = kept_text
        self.run_lines = list(run_lines)  # runs without a row in runs.parquet

    @property
    def shown(self) -> pd.DataFrame:
        return self.failed.head(MAX_LISTED)

    @property
    def more(self) -> str:
        n = len(self.failed) - MAX_LISTED
        return f"... and {n} more failed runs: see failed_runs.csv." if n > 0 else ""

    def kept_present_text(self) -> str:
        kept = "kept " if self.kept_text else ""
        return f"Trajectories of every {kept}run are present."


def lacking_lines(lacking: dict, names: Names) -> list[str]:
    """One line per scenario with runs missing from ``runs.parquet``."""
    why = "(counted as missing, not in the statistics)"
    return [f"{names.scenario(*s)}: runs {run_ranges(r)} missing from {RUNS_FILE} {why}" for s, r in lacking.items()]


def with_missing(summary: pd.DataFrame, lacking: dict) -> pd.DataFrame:
    """``summary`` with the runs missing from ``runs.parquet`` counted: ``runs`` is then the config's
    number of runs, of which ``ok``, ``failed`` and ``missing``. Unchanged when none is missing."""
    if not lacking:
        return summary
    keys = zip(summary["case"], summary["controller"], summary["level"])
    n = [len(lacking.get(k, [])) for k in keys]
    out = summary.copy()
    out.insert(out.columns.get_loc("failed") + 1, "missing", n)
    out["runs"] = out["runs"] + out["missing"]
    return out


def kept_text(kept: int | None) -> str | None:
    """What the study kept of its trajectories, when not every run's."""
    if kept is None:
        return None
    runs = "no run" if kept == 0 else f"runs {run_ranges(set(range(kept)))}"
    return (
        f"The study keeps trajectories for {runs} of each scenario (montecarlo.trajectories = {kept}); the "
        "statistics cover every run, the Monte Carlo figures (lines and 5-95 % band) only the kept runs."
    )


def missing_runs(
    runs: pd.DataFrame, present: list[Scenario], index: TrajectoryIndex, kept: int | None = None
) -> dict[Scenario, list[int]]:
    """Per scenario of ``present``, the runs of ``runs.parquet`` that should have a trajectory on disk
    and do not: runs ``0 .. kept - 1`` (every run when ``kept`` is None)."""
    gaps = {}
    for (case, ctrl, level), g in runs.groupby(["case", "controller", "level"], sort=False, observed=True):
        if (case, ctrl, level) not in present:
            continue
        wanted = {int(r) for r in g["run"] if kept is None or int(r) < kept}
        lacking = sorted(wanted - index.present(case, level, ctrl))
        if lacking:
            gaps[(case, ctrl, level)] = lacking
    return gaps


def gap_lines(gaps: dict[Scenario, list[int]], names: Names) -> list[str]:
    return [f"{names.scenario(*s)}: trajectories missing for runs {run_ranges(r)}" for s, r in gaps.items()]


def provenance_rows(meta: dict) -> list[tuple[str, str]]:
    return [
        ("study", str(meta.get("study"))),
        ("config hash", str(meta.get("config_hash"))),
        ("master seed", str(meta.get("seed"))),
        ("package version", str(meta.get("package_version"))),
        ("results created (UTC)", str(meta.get("created_utc"))),
        ("gain-table hashes", ", ".join(f"{k}: {v}" for k, v in (meta.get("table_hashes") or {}).items())),
    ]


def sections(meta: dict, missing: list[Scenario], honesty: Honesty, names: Names) -> list[Section]:
    """Provenance (with the missing scenarios and runs), missing trajectories, failed runs."""
    prov = pd.DataFrame(provenance_rows(meta), columns=["provenance", "value"])
    head = [Table(prov)]
    if missing:
        head.append(Text("Missing scenarios: " + ", ".join(names.scenario(*m) for m in missing), warn=True))
    if honesty.run_lines:
        head += [Text("Missing runs:", warn=True), Items(honesty.run_lines, warn=True)]
    gaps = [Text(honesty.kept_text)] if honesty.kept_text else []
    gaps.append(Items(honesty.gap_lines, warn=True) if honesty.gap_lines else Text(honesty.kept_present_text()))
    if len(honesty.failed):
        failed = [Table(honesty.shown, keys=3)] + ([Text(honesty.more)] if honesty.more else [])
    else:
        failed = [Text("no failed runs")]
    return [
        Section("provenance", "Provenance", head),
        Section("missing-trajectories", "Missing trajectories", gaps),
        Section("failed-runs", "Failed runs", failed),
    ]
