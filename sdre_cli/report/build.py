"""``sdre report``: figures, Table 1, summaries and ``index.html`` from a study directory.

The report is rendered into a staging directory and moved into place only when
complete; a study directory that is not a whole result is rejected before
anything is written. Trajectories are read one scenario at a time.

Every section is per (case, controller): Table 1, the statistics, the failed runs, the
off-grid, steady-state and sweep sections, and the paper figures (named
``fig_attitude_<case>.png`` ... when the study has one controller, as before controllers
were crossed with cases, and ``fig_attitude_<case>_<controller>.png`` ... when it has
several). A study with several controllers gets the comparison of
:mod:`sdre_cli.report.compare` per case: ``comparison.csv``, its table and paragraph,
``fig_compare_<case>.png`` (the nominal runs overlaid) and, for a refinement study,
``fig_refinement_<case>.png``. Runs whose trajectories the study did not keep
(``montecarlo.trajectories``) are not reported missing; figures over many runs draw the kept
ones and say so.
"""

from __future__ import annotations

import functools
import html
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa

from sdre_cli.core.attitude import principal_angle
from sdre_cli.errors import StorageError
from sdre_cli.report import compare as C
from sdre_cli.report import figures as F
from sdre_cli.report.envelopes import Envelope, scenario_envelope
from sdre_cli.report.table1 import RULE, table1
from sdre_cli.report.text import fmt_value
from sdre_cli.storage.atomic import remove
from sdre_cli.storage.consistency import TrajectoryIndex, check_consistent, run_ranges
from sdre_cli.storage.directory import (
    CUT_COMMIT,
    DirectoryLock,
    claimed,
    commit_entries,
    commit_pending,
    owned_entries,
    remove_dead_staging,
    staging_dir,
    storage_errors,
)
from sdre_cli.storage.parquet import write_parquet
from sdre_cli.storage.results import RUNS_FILE, TRAJ_DIR, dataset_meta, kept_runs, read_runs, read_trajectories
from sdre_cli.storage.schema import TRAJECTORY_COLUMNS
from sdre_cli.storage.validate import config_controllers, expected_scenarios, missing_runs
from sdre_cli.study.config import Requirements, config_levels
from sdre_cli.study.executors import make_executor, map_ordered, usable_cores
from sdre_cli.study.summary import (
    PASS_FRACTION,
    failed_runs,
    largest_passing_level,
    scenario_summary,
    sweep_table,
    wilson_interval,
)

MIN_PASSING_RUNS = next(n for n in range(1, 10_000) if wilson_interval(n, n)[0] >= PASS_FRACTION)
"""Fewest runs per level with which a sweep level can pass at all (73: every run meeting the requirements)."""


Stage = Callable[[str, int, int], None]
"""``progress(stage, figures done, figures planned)``: what the report is doing (see :func:`build_report`)."""


def _no_progress(stage: str, done: int, total: int) -> None:
    return None


def build_report(
    study_dir: Path, out_dir: Path | None = None, say: Callable[[str], None] = print, progress: Stage | None = None
) -> Path:
    """Render the report of ``study_dir`` into ``out_dir`` (default ``study_dir/report``).

    ``progress(stage, done, total)`` is called at each stage (once the study is read and checked,
    then each group of figures as they are written, the tables and pages, the commit) with the PNG
    figures written so far and planned (0 planned until the figures are known).

    The study is read under a shared lock (no ``sdre montecarlo`` can replace
    it meanwhile). The report is rendered into ``out_dir/.staging-<pid>`` and
    then replaces only the files an earlier report wrote there
    (``index.html`` last); anything else in ``out_dir`` is left alone.

    Raises
    ------
    StorageError
        When ``study_dir`` is not a study result, a file of it is corrupt, its
        files come from different study runs, or ``out_dir`` is not a place the
        report may be written (the study itself, a parent of it, one of its
        data entries, or a directory sdre did not write).
    """
    study_dir = Path(study_dir)
    out_dir = Path(out_dir) if out_dir is not None else study_dir / "report"
    if not study_dir.is_dir():
        raise StorageError(f"{study_dir}: not a directory")
    _check_out_dir(study_dir, out_dir)
    if commit_pending(study_dir):
        raise StorageError(f"{study_dir}: {CUT_COMMIT}")
    progress = progress or _no_progress
    read_runs(study_dir)  # a study result, before its lock file is touched
    with DirectoryLock(study_dir, exclusive=False, what="then render the report"):
        checked = check_study(study_dir)
        runs, meta, index, config = checked.runs, checked.meta, checked.index, checked.config
        req = Requirements(**config.get("requirements", {}))
        present, missing, lacking = checked.present, checked.missing, checked.lacking
        names = _Names(runs, config)
        if missing:
            say("missing scenarios (reported without them): " + ", ".join(names.scenario(*s) for s in missing))
        for line in _lacking_lines(lacking, names):
            say(line)

        with claimed(out_dir, ("report",), "report"), storage_errors(out_dir):
            # A report killed outright left its staging in the report (or, in older versions, beside it).
            # Older versions staged a report beside its directory; a killed one's staging is ours.
            remove_dead_staging(out_dir.parent, prefix=f".{out_dir.name}.staging")
            old = owned_entries(out_dir)
            staging = staging_dir(out_dir)
            # Only now, the study and the report directory accepted: a refusal is the one line printed.
            progress("read and checked the study", 0, 0)
            try:
                figures = _render(
                    staging, study_dir, runs, meta, config, req, present, missing, say, index, names, lacking, progress
                )
                progress("commit", figures.done, figures.total)
                new = sorted(p.name for p in staging.iterdir())
                commit_entries(
                    out_dir,
                    staging,
                    new,
                    last="index.html",
                    replace=old,
                    marker={"kind": "report", "study": meta.get("study"), "config_hash": meta.get("config_hash")},
                )
            finally:
                remove(staging)
    return out_dir


@dataclass(frozen=True)
class CheckedStudy:
    """A study read and checked for its report (:func:`check_study`).

    Attributes
    ----------
    runs, meta
        ``runs.parquet`` and its provenance (:func:`~sdre_cli.storage.results.read_runs`).
    index
        The runs whose trajectories are on disk.
    config
        The stored (normalized) config.
    present, missing
        The scenarios ``(case, controller, level)`` with rows, in order, and those of the config without any.
    lacking
        Per present scenario, the run numbers of the config that have no row.
    """

    runs: pd.DataFrame
    meta: dict
    index: TrajectoryIndex
    config: dict
    present: list
    missing: list
    lacking: dict


def check_study(study_dir: Path) -> CheckedStudy:
    """Everything the report reads and checks before it writes anything: ``runs.parquet`` (every
    column and provenance field, one row per run), every trajectory part file's provenance and
    place, every gain table's content hash, and which scenarios and runs are missing. Writes nothing.

    Raises
    ------
    StorageError
        In one line naming the file and the field, the column or the row.
    """
    runs, meta = read_runs(study_dir)
    index = check_consistent(study_dir)  # files of one study run, tables included, before anything is written
    if kept_runs(meta) != 0:  # a study that keeps no trajectory (montecarlo.trajectories: none) has none
        dataset_meta(study_dir)  # the trajectories must exist and parse before anything is written
    config = meta["config"]
    present = list(dict.fromkeys(zip(runs["case"], runs["controller"], runs["level"])))
    missing = [s for s in expected_scenarios(config) if s not in present]
    return CheckedStudy(runs, meta, index, config, present, missing, missing_runs(runs, meta))


def _lacking_lines(lacking: dict, names: _Names) -> list[str]:
    """One line per scenario with runs missing from ``runs.parquet``."""
    why = "(counted as missing, not in the statistics)"
    return [f"{names.scenario(*s)}: runs {run_ranges(r)} missing from {RUNS_FILE} {why}" for s, r in lacking.items()]


def _check_out_dir(study_dir: Path, out_dir: Path) -> None:
    """Refuse a report directory that is the study itself, a parent of it, or inside its data entries."""
    study, out = study_dir.resolve(), out_dir.resolve()
    if out == study or out in study.parents:
        raise StorageError(f"{out_dir}: is the study directory {study_dir} or holds it; choose another --out")
    for entry in (RUNS_FILE, TRAJ_DIR, "tables"):
        data = study / entry
        if out == data or data in out.parents:
            raise StorageError(f"{out_dir}: is inside the study's {entry}; choose another --out")


class _Names:
    """File names, titles and scenario labels.

    A study with one controller keeps the names of a study from before controllers were
    crossed with cases (``fig_attitude_<case>.png``, ``case/level``); with several, the
    controller joins them (``fig_attitude_<case>_<controller>.png``, ``case/controller/level``),
    so that no controller's figure overwrites another's.
    """

    def __init__(self, runs: pd.DataFrame, config: dict):
        order = [ctrl for c in config.get("cases", []) for ctrl in config_controllers(config, c)]
        ran = runs["controller"] if "controller" in runs.columns else []
        self.controllers = list(dict.fromkeys(order + [str(c) for c in ran]))
        self.several = len(self.controllers) > 1

    def tag(self, case: str, controller: str) -> str:
        return f"{case}_{controller}" if self.several else case

    def label(self, case: str, controller: str) -> str:
        return f"{case}, {controller}" if self.several else case

    def scenario(self, case: str, controller: str, level: str) -> str:
        return f"{case}/{controller}/{level}" if self.several else f"{case}/{level}"


def _render(
    out,
    study_dir,
    runs,
    meta,
    config,
    req,
    present,
    missing,
    say,
    index: TrajectoryIndex | None = None,
    names: _Names | None = None,
    lacking: dict | None = None,
    progress: Stage | None = None,
) -> _Figures:
    """Write every file of the report into ``out``; return its figure count.

    ``index`` is the result of :func:`~sdre_cli.storage.consistency.check_consistent`
    (computed here when not given): the runs whose trajectories are on disk.
    Failed runs and runs whose trajectories are missing are listed in the report
    and noted on their figures, never dropped silently; so are runs without a row in ``runs.parquet``
    (``lacking``, see :func:`check_study`: counted as missing in the summary). Runs the study did not keep
    trajectories for (``montecarlo.trajectories``, recorded in the provenance) are not
    missing: the Monte Carlo figures draw the kept runs and say so.
    """
    if index is None:
        index = check_consistent(study_dir)
    if names is None:
        names = _Names(runs, config)
    kept = kept_runs(meta)
    summary = _with_missing(scenario_summary(runs, req), lacking or {})
    t1 = table1(runs, summary, config, req.torque_limit_Nm)
    extra = _Extra(runs, config, req, names)
    comparison = _Comparison(runs, config, names)
    figures = _Figures(progress or _no_progress)
    if extra.sweep is not None:
        t1[SWEEP_T1_COLUMN] = [extra.largest.get(p) or "none" for p in zip(t1["case"], t1["controller"])]
        extra.sweep.to_csv(out / "sweep.csv", index=False)
    failed = failed_runs(runs)
    gaps = _missing_runs(runs, present, index, kept)
    gap_lines = _gap_lines(gaps, names)
    for line in gap_lines:
        say(line)

    pairs = list(dict.fromkeys(zip(runs["case"], runs["controller"])))
    case_no = {c: k for k, c in enumerate(dict.fromkeys(runs["case"]))}
    sources = {p: _nominal_source(runs, present, index, *p, kept=kept) for p in pairs}
    jobs = []
    for case, ctrl in pairs:
        tag = names.tag(case, ctrl)
        jobs.append(
            {
                "kind": "nominal",
                "case": case,
                "controller": ctrl,
                "label": names.label(case, ctrl),
                "k": case_no[case],
                "level": sources[(case, ctrl)][0],
                "note": sources[(case, ctrl)][1],
                "settle_s": F.settling_s(runs, case, ctrl, sources[(case, ctrl)][0], run=0),
                "files": (f"fig_attitude_{tag}.png", f"fig_torque_{tag}.png"),
            }
        )
    for case, ctrl, level in present:
        tag = names.tag(case, ctrl)
        jobs.append(
            {
                "kind": "montecarlo",
                "case": case,
                "controller": ctrl,
                "label": names.label(case, ctrl),
                "level": level,
                "note": _scenario_note(runs, gaps, case, ctrl, level, kept),
                "settle_s": F.settling_s(runs, case, ctrl, level),
                "files": (f"fig_mc_attitude_{tag}_{level}.png", f"fig_mc_torque_{tag}_{level}.png"),
            }
        )
    for case, ctrls in comparison.cases.items():
        jobs.append(
            {
                "kind": "overlay",
                "case": case,
                "sources": [(c, *sources[(case, c)]) for c in ctrls],
                "files": (f"fig_compare_{case}.png",),
            }
        )
    # Every figure is planned before the first is drawn, so that the count runs against its whole.
    sweep = extra.sweep is not None
    figures.plan(sweep + sum(_png_count(j) for j in jobs) + comparison.n_refinement_figures + 1)
    if sweep:
        figures.stage("sweep figure")
        F.save(F.sweep(extra.sweep, PASS_FRACTION, F.failing_requirement(runs, req)), out / "fig_sweep.png", svg=True)
        figures.wrote("sweep figure", 1)
    # The jobs finish out of order: the stage is the latest group any finished job belongs to.
    group = [0]

    def job_done(d: dict) -> None:
        group[0] = max(group[0], _GROUPS.index(d["kind"]))
        figures.wrote(_GROUP[_GROUPS[group[0]]], _png_count(d))

    if jobs:
        figures.stage(_GROUP[jobs[0]["kind"]])
    limits = F.Limits.of(req, config)
    done = _parallel_map(_render_job, [(study_dir, out, limits, {**j, "kept": kept}) for j in jobs], on_done=job_done)
    nominal_figs = [(d["case"], d["controller"], d["label"], *d["files"]) for d in done if d["kind"] == "nominal"]
    extra.set_steady(runs, {(d["case"], d["controller"]): d["steady"] for d in done if d["kind"] == "nominal"}, config)
    mc_figs = [(d["label"], d["level"], *d["files"]) for d in done if d["kind"] == "montecarlo"]
    comparison.overlays = {d["case"]: d["files"][0] for d in done if d["kind"] == "overlay"}
    figures.stage("refinement figures" if comparison.n_refinement_figures else "distribution figure")
    comparison.render(out)
    figures.wrote("distribution figure", comparison.n_refinement_figures)
    say(f"rendered {2 * len(nominal_figs)} nominal-run and {2 * len(mc_figs)} Monte Carlo figures")
    if comparison.cases:
        say(f"compared {len(names.controllers)} controllers on {len(comparison.cases)} case(s): comparison.csv")
    if len(failed):
        say(f"{len(failed)} failed run(s), listed in the report")
    F.save(F.distributions(runs, limits), out / "fig_distributions.png", svg=True)
    figures.wrote("tables and pages", 1)

    # Tables for other tools.
    summary.to_csv(out / "summary.csv", index=False)
    write_parquet(
        out / "summary.parquet",
        pa.Table.from_pandas(summary, preserve_index=False),
        {"kind": "summary", "config_hash": meta.get("config_hash")},
    )
    t1_flat = _flatten(t1)
    t1_flat.to_csv(out / "table1.csv", index=False)
    failed.to_csv(out / "failed_runs.csv", index=False)

    honesty = _Honesty(failed, gap_lines, _kept_text(kept), _lacking_lines(lacking or {}, names))
    md = _markdown(meta, t1_flat, summary, req, missing, honesty, extra, names, comparison)
    (out / "summary.md").write_text(md)
    page = _html(meta, t1_flat, summary, req, missing, nominal_figs, mc_figs, honesty, extra, names, comparison)
    (out / "index.html").write_text(page)
    return figures


_GROUP = {"nominal": "nominal-run figures", "montecarlo": "Monte Carlo figures", "overlay": "controller overlays"}
"""The figure group of each render job's kind, as the progress names it."""

_GROUPS = list(_GROUP)
"""The render jobs' kinds in the order :func:`_render` submits them."""


def _png_count(job: dict) -> int:
    return sum(f.endswith(".png") for f in job["files"])


class _Figures:
    """The report's PNG figures, planned and written, told to ``progress`` as they are written."""

    def __init__(self, progress: Stage):
        self.progress = progress
        self.done = 0
        self.total = 0

    def plan(self, n: int) -> None:
        self.total += n

    def stage(self, name: str) -> None:
        self.progress(name, self.done, self.total)

    def wrote(self, stage: str, n: int) -> None:
        """``n`` more figures are written; the report is now at ``stage``."""
        self.done += n
        self.progress(stage, self.done, self.total)


def _with_missing(summary: pd.DataFrame, lacking: dict) -> pd.DataFrame:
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


def _kept_text(kept: int | None) -> str | None:
    """What the study kept of its trajectories, when not every run's."""
    if kept is None:
        return None
    runs = "no run" if kept == 0 else f"runs {run_ranges(set(range(kept)))}"
    return (
        f"The study keeps trajectories for {runs} of each scenario (montecarlo.trajectories = {kept}); the "
        "statistics cover every run, the Monte Carlo figures (lines and 5-95 % band) only the kept runs."
    )


class _Comparison:
    """The controller comparison of a study with several controllers (issue 11, point 4):
    :func:`~sdre_cli.report.compare.comparison_table`, the nominal-run overlays, the refinement
    figure and the quotable paragraph, per case with two or more controllers."""

    def __init__(self, runs: pd.DataFrame, config: dict, names: _Names):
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

    RULE = (
        "Nominal: run 0 (nominal inertia). p50/p95: over the ok perturbed runs (run >= 1) of the level; the "
        "runs are paired, run k meets the same spacecraft under every controller. 'vs X [%]' is "
        "100 (value - value of X) / value of X, X being the exact SDRE (sdre-online) when the study has it, "
        "else the first listed controller. A settling time that never comes counts as infinite. "
        "File: comparison.csv."
    )


STEADY_WINDOW_S = 500.0
"""Window at the end of a run over which the steady-state pointing error is averaged (s)."""


def _steady_angle_deg(run0: pd.DataFrame) -> float:
    """Mean principal angle of a run over its last :data:`STEADY_WINDOW_S` (deg); NaN without finite samples."""
    t = run0["t"].to_numpy(dtype=float)
    sigma = run0[["sigma_1", "sigma_2", "sigma_3"]].to_numpy(dtype=float)
    ok = np.isfinite(sigma).all(axis=1)
    if not ok.any():
        return float("nan")
    window = ok & (t >= t[ok].max() - STEADY_WINDOW_S)
    return float(np.degrees(principal_angle(sigma[window])).mean())


SWEEP_T1_COLUMN = "largest sweep level meeting requirements (Wilson lower bound >= 0.95)"

SWEEP_RULE = (
    "A sweep level passes when the 95 % Wilson score interval (z = 1.96) of the fraction of its perturbed runs "
    f"(run >= 1) meeting the requirements has a LOWER bound of at least {PASS_FRACTION:g}; with 200 runs that "
    "allows at most three failures. The largest level of a case is the passing level of largest percent "
    "(Table 1's last column uses the same rule)."
)


class _Extra:
    """Report parts that exist only for some studies: the robustness sweep, the actuator limit,
    the runs that left the gain table's grid."""

    def __init__(self, runs: pd.DataFrame, config: dict, req: Requirements, names: _Names | None = None):
        self.names = names or _Names(runs, config)
        mc = config.get("montecarlo") or {}
        self.sweep: pd.DataFrame | None = None
        self.largest: dict[tuple[str, str], str | None] = {}
        if mc.get("sweep"):
            self.sweep = sweep_table(runs, req, config_levels(config))
            self.largest = largest_passing_level(self.sweep)
        limit = (config.get("actuator") or {}).get("torque_limit_Nm")
        self.actuator_limit = limit
        self.off_grid: pd.DataFrame | None = None
        self.steady: pd.DataFrame | None = None  # see set_steady
        if "off_grid_fraction" in runs.columns:
            g = runs.assign(off=runs["off_grid_fraction"].to_numpy(dtype=float) > 0)
            self.off_grid = (
                g.groupby(["case", "controller", "level"], sort=False, observed=True)
                .agg(runs=("run", "size"), left_grid=("off", "sum"))
                .reset_index()
                .rename(columns={"left_grid": "runs that left the grid"})
            )
            self.off_grid["runs that left the grid"] = self.off_grid["runs that left the grid"].astype(int)

    def set_steady(self, runs: pd.DataFrame, steady: dict[tuple[str, str], float], config: dict) -> None:
        """The steady-state pointing error of each (case, controller)'s nominal run, when the plant feels
        gravity gradient."""
        if not (config.get("environment") or {}).get("gravity_gradient"):
            return
        horizon = float((config.get("simulation") or {}).get("horizon_s", np.nan))
        rows = []
        for (case, controller), angle in steady.items():
            nominal = runs[(runs["case"] == case) & (runs["controller"] == controller) & (runs["run"] == 0)]
            settle = float(nominal["settling_time_s"].iloc[0]) if len(nominal) else float("nan")
            converged = np.isfinite(settle) and settle <= horizon - STEADY_WINDOW_S
            rows.append(
                {
                    "case": case,
                    "controller": controller,
                    f"mean principal angle, last {STEADY_WINDOW_S:g} s [deg]": angle,
                    "nominal settling time [s]": settle,
                    "converged by then": "yes" if converged else "no: still settling, the mean overstates the offset",
                }
            )
        self.steady = pd.DataFrame(rows)

    def steady_text(self) -> str:
        return (
            "Gravity gradient (tau_gg = 3 n^2 z_b x I_t z_b) acts on the plant; the controller does not know it. "
            f"Steady-state pointing error: the nominal run's mean principal angle over its last {STEADY_WINDOW_S:g} s."
        )

    def actuator_text(self) -> str:
        if self.actuator_limit is None:
            return ""
        lim = self.actuator_limit
        text = ", ".join(f"{v:g}" for v in lim) if isinstance(lim, list) else f"{lim:g}"
        return (
            f"Actuator limit: the applied torque is clipped to |tau_i| <= ({text}) N m per axis, so the torque "
            "requirement is met by construction wherever the limit is within it; pass/fail then rests on "
            "settling and final pointing."
        )

    def sweep_display(self) -> pd.DataFrame:
        d = self.sweep.copy()
        d["fraction"] = d["fraction"].map(lambda v: f"{100 * v:.1f} %")
        d["95 % Wilson interval"] = [f"[{lo:.3f}, {hi:.3f}]" for lo, hi in zip(d["wilson_low"], d["wilson_high"])]
        d["passes"] = d["passes"].map(lambda v: "yes" if v else "no")
        d = d.rename(columns={"n": "runs", "k": "meeting requirements", "percent": "percent [%]"})
        return d[
            [
                "case",
                "controller",
                "level",
                "percent [%]",
                "runs",
                "meeting requirements",
                "fraction",
                "95 % Wilson interval",
                "passes",
            ]
        ]

    def largest_lines(self) -> list[str]:
        lines = [
            f"{self.names.label(case, ctrl)}: largest level meeting the requirements in >= 95 % of runs (Wilson "
            f"lower bound >= {PASS_FRACTION:g}): {lv if lv is not None else 'none'}"
            for (case, ctrl), lv in self.largest.items()
        ]
        n = int(self.sweep["n"].min()) if len(self.sweep) else 0
        best = wilson_interval(n, n)[0] if n else 0.0
        if best < PASS_FRACTION:
            lines.append(
                f"With {n} runs per level even no failure gives a lower bound of {best:.3f}, below "
                f"{PASS_FRACTION:g}: no level can pass (at least {MIN_PASSING_RUNS} runs are needed)."
            )
        return lines


MAX_LISTED = 200
"""Most failed runs listed in index.html and summary.md; ``failed_runs.csv`` has them all."""


class _Honesty:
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


Scenario = tuple[str, str, str]
"""``(case, controller, level)``."""


def _missing_runs(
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


def _gap_lines(gaps: dict[Scenario, list[int]], names: _Names) -> list[str]:
    return [f"{names.scenario(*s)}: trajectories missing for runs {run_ranges(r)}" for s, r in gaps.items()]


def _nominal_source(
    runs: pd.DataFrame,
    present: list[Scenario],
    index: TrajectoryIndex,
    case: str,
    controller: str,
    kept: int | None = None,
) -> tuple[str, str | None]:
    """The level whose run 0 draws the nominal figures of ``(case, controller)``, and the note to show on them.

    The first level of the pair, or the first whose run-0 trajectory is on disk
    (run 0 has the nominal inertia at every level).
    """
    levels = [lv for c, k, lv in present if c == case and k == controller]
    first = levels[0]
    level = next((lv for lv in levels if 0 in index.present(case, lv, controller)), first)
    notes = []
    row = runs[(runs["case"] == case) & (runs["controller"] == controller) & (runs["level"] == level)]
    row = row[row["run"] == 0]
    if len(row) and row["status"].iloc[0] != "ok":
        notes.append(f"run 0 failed: {row['reason'].iloc[0] or row['status'].iloc[0]}")
    if kept == 0:
        notes.append("trajectories not kept (montecarlo.trajectories = 0)")
    elif 0 not in index.present(case, level, controller):
        notes.append(f"trajectory of run 0 missing ({case}/{level}: part file absent)")
    elif level != first:
        notes.append(f"drawn from {case}/{level}: the run-0 trajectory of {case}/{first} is missing")
    return level, "; ".join(notes) or None


def _scenario_note(
    runs: pd.DataFrame, gaps: dict, case: str, controller: str, level: str, kept: int | None = None
) -> str | None:
    """Failed, missing and not-kept runs of one scenario, for its Monte Carlo figures."""
    g = runs[(runs["case"] == case) & (runs["controller"] == controller) & (runs["level"] == level)]
    bad = g.loc[g["status"] != "ok", "run"]
    notes = []
    if kept is not None and kept < len(g):
        shown = run_ranges(set(range(kept))) if kept else "none"
        notes.append(
            f"trajectories kept for runs {shown} of {len(g)} (montecarlo.trajectories = {kept}): only those are drawn"
        )
    if len(bad):
        notes.append(f"{len(bad)} of {len(g)} runs failed (drawn up to the failure): runs {run_ranges(set(bad))}")
    if (case, controller, level) in gaps:
        notes.append(f"trajectories missing for runs {run_ranges(gaps[(case, controller, level)])}")
    return "; ".join(notes) or None


def _read(study_dir: Path, job: dict, case: str, level: str, runs: list[int] | None, ctrl: str) -> pd.DataFrame:
    """The trajectories a job draws; none (an empty frame) when the study keeps none."""
    if job.get("kept") == 0:
        return pd.DataFrame({c: pd.Series(dtype=float) for c in TRAJECTORY_COLUMNS})
    return read_trajectories(study_dir, case, level, runs=runs, controller=ctrl)


def _render_job(study_dir: Path, out: Path, limits: F.Limits, job: dict) -> dict:
    """Render the figures of one (case, controller)'s nominal run, of one scenario's Monte Carlo runs,
    or the overlay of one case's nominal runs under every controller.

    Each job reads only the trajectories it draws, so memory stays bounded.
    ``job["note"]`` (failed, missing or not-kept runs) is shown on the figures.
    Returns ``job`` with what was drawn (and, for a nominal run, its steady-state angle).
    """
    kind, case, files, kept = job["kind"], job["case"], job["files"], job.get("kept")
    if kind == "overlay":
        traj, notes = {}, {}
        for ctrl, level, note in job["sources"]:
            traj[ctrl] = _read(study_dir, job, case, level, [0], ctrl)
            if note:
                notes[ctrl] = note
        fig = F.controller_overlay(traj, case, limits.threshold_deg, limits.torque_Nm, notes, limits)
        F.save(fig, out / files[0], svg=True)
        return job
    ctrl, label, level, note = job["controller"], job["label"], job["level"], job["note"]
    a, b = files
    if kind == "nominal":
        run0 = _read(study_dir, job, case, level, [0], ctrl)
        k = job["k"]
        settle = job["settle_s"]
        F.save(F.nominal_attitude(run0, label, limits, settle, 2 * k + 1, note), out / a, svg=True)
        F.save(F.nominal_torque(run0, label, limits, settle, 2 * k + 2, note), out / b, svg=True)
        return {**job, "steady": _steady_angle_deg(run0)}
    settle = job["settle_s"]
    zoom = None if settle is None else F.ZOOM_SETTLING_TIMES * settle
    env = Envelope(t=np.zeros(0)) if kept == 0 else scenario_envelope(study_dir, case, level, ctrl, zoom)
    F.save(F.montecarlo_attitude(env, label, level, limits, settle, 9, note), out / a)
    F.save(F.montecarlo_torque(env, label, level, limits, settle, 10, note), out / b)
    return job


def _parallel_map(fn, arg_list: list[tuple], on_done: Callable | None = None) -> list:
    """``fn(*args)`` for each entry, in order, on all cores when there is enough work;
    ``on_done(result)`` as each finishes."""
    jobs = usable_cores() if len(arg_list) >= 4 else 1
    with make_executor(jobs) as executor:
        return map_ordered(executor, functools.partial(_star, fn), arg_list, on_done=on_done)


def _star(fn, args: tuple):
    return fn(*args)


def _flatten(t1: pd.DataFrame) -> pd.DataFrame:
    """Split the (p50, p95) pairs into text cells for display."""
    out = t1.copy()
    for col in out.columns:
        if out[col].map(lambda v: isinstance(v, tuple)).any():
            out[col] = out[col].map(lambda v: " / ".join(fmt_value(x) for x in v) if isinstance(v, tuple) else v)
        elif col.endswith("meeting requirements"):
            out[col] = out[col].map(lambda v: f"{100 * v:.0f} %")
    return out


def _summary_display(summary: pd.DataFrame) -> pd.DataFrame:
    cols = {
        "case": "case",
        "controller": "controller",
        "level": "level",
        "ok": "ok",
        "failed": "failed",
        "missing": "missing",
        "max_torque_Nm_p50": "peak torque p50 [N m]",
        "max_torque_Nm_p95": "p95 [N m]",
        "max_torque_Nm_max": "max [N m]",
        "settling_time_s_p50": "settling p50 [s]",
        "settling_time_s_p95": "p95 [s]",
        "settling_time_s_max": "max [s]",
        "effort_Ns_p50": "effort p50 [N m s]",
        "effort_Ns_p95": "p95 [N m s]",
        "frac_within_torque_limit": "within torque limit",
        "frac_settled_in_time": "settled in time",
        "frac_final_pointing_ok": "final pointing ok",
        "frac_meets_requirements": "meets all",
    }
    if "missing" not in summary.columns:
        del cols["missing"]
    if "frac_final_pointing_ok" not in summary.columns:
        del cols["frac_final_pointing_ok"]
        cols["frac_meets_requirements"] = "meets both"
    d = summary[list(cols)].rename(columns=cols).copy()
    for c in list(cols.values())[-4:]:
        if c.startswith(("within", "settled", "final", "meets")):
            d[c] = d[c].map(lambda v: f"{100 * v:.0f} %")
    return d


def _provenance_rows(meta: dict) -> list[tuple[str, str]]:
    return [
        ("study", str(meta.get("study"))),
        ("config hash", str(meta.get("config_hash"))),
        ("master seed", str(meta.get("seed"))),
        ("package version", str(meta.get("package_version"))),
        ("results created (UTC)", str(meta.get("created_utc"))),
        ("gain-table hashes", ", ".join(f"{k}: {v}" for k, v in (meta.get("table_hashes") or {}).items())),
    ]


def _requirements_text(req: Requirements) -> str:
    final = (
        ""
        if req.final_angle_max_deg is None
        else f"; final pointing: principal angle at the last sample <= {req.final_angle_max_deg:g} deg"
    )
    return (
        f"Requirements: peak torque max|tau_i| <= {req.torque_limit_Nm:g} N m; settling (principal angle "
        f"below {req.settle_threshold_deg:g} deg to the end) within {req.settling_time_max_s:g} s{final}."
    )


def _md_table(df: pd.DataFrame) -> str:
    cells = [[fmt_value(v) for v in row] for row in df.itertuples(index=False)]
    lines = ["| " + " | ".join(df.columns) + " |", "|" + "---|" * len(df.columns)]
    lines += ["| " + " | ".join(r) + " |" for r in cells]
    return "\n".join(lines)


def _md_comparison(comparison: _Comparison | None) -> list[str]:
    """The controller comparison section of ``summary.md`` (nothing with one controller per case)."""
    if comparison is None or not comparison.cases:
        return []
    parts = ["## Controller comparison", "", *comparison.paragraphs, ""]
    for case in comparison.cases:
        parts += [f"### {case} (reference: {comparison.reference(case)})", "", _md_table(comparison.display(case)), ""]
        if case in comparison.overlays:
            parts += [f"![nominal runs of every controller, {case}]({comparison.overlays[case]})", ""]
        if case in comparison.refinement_figs:
            parts += [f"![table refinement, {case}]({comparison.refinement_figs[case]})", ""]
    return parts + [_Comparison.RULE, ""]


def _kept_present_text(honesty: _Honesty) -> str:
    kept = "kept " if honesty.kept_text else ""
    return f"Trajectories of every {kept}run are present."


def _markdown(
    meta,
    t1,
    summary,
    req,
    missing,
    honesty: _Honesty,
    extra: _Extra | None = None,
    names: _Names | None = None,
    comparison: _Comparison | None = None,
) -> str:
    label = names.scenario if names is not None else (lambda c, k, lv: f"{c}/{lv}")
    parts = [f"# SDRE study report: {meta.get('study')}", ""]
    parts += [f"- {k}: {v}" for k, v in _provenance_rows(meta)]
    if missing:
        parts += ["", "Missing scenarios: " + ", ".join(label(*m) for m in missing)]
    if honesty.run_lines:
        parts += ["", "Missing runs:", ""] + [f"- {line}" for line in honesty.run_lines]
    parts += ["", "## Missing trajectories", ""]
    if honesty.kept_text:
        parts += [honesty.kept_text, ""]
    parts += [f"- {line}" for line in honesty.gap_lines] or [_kept_present_text(honesty)]
    parts += ["", "## Failed runs", ""]
    if len(honesty.failed):
        parts += [_md_table(honesty.shown)] + ([honesty.more] if honesty.more else [])
    else:
        parts += ["no failed runs"]
    parts += [
        "",
        "## Table 1, reproduced",
        "",
        _md_table(t1),
        "",
        RULE.format(limit=req.torque_limit_Nm),
        "",
        _requirements_text(req),
        "",
    ]
    if extra is not None and extra.actuator_limit is not None:
        parts += [extra.actuator_text(), ""]
    parts += _md_comparison(comparison)
    if extra is not None and extra.sweep is not None:
        parts += ["## Robustness sweep", "", _md_table(extra.sweep_display()), "", SWEEP_RULE, ""]
        parts += [f"- {line}" for line in extra.largest_lines()] + ["", "![sweep](fig_sweep.png)", ""]
    if extra is not None and extra.off_grid is not None:
        parts += ["## Runs that left the gain table's grid", "", _md_table(extra.off_grid), ""]
    if extra is not None and extra.steady is not None:
        parts += ["## Steady-state pointing under gravity gradient", "", extra.steady_text(), ""]
        parts += [_md_table(extra.steady), ""]
    parts += [
        "## Monte Carlo statistics per scenario",
        "",
        _md_table(_summary_display(summary)),
        "",
    ]
    return "\n".join(parts)


def _html_table(df: pd.DataFrame) -> str:
    head = "".join(f"<th>{html.escape(str(c))}</th>" for c in df.columns)
    body = "".join(
        "<tr>" + "".join(f"<td>{html.escape(fmt_value(v))}</td>" for v in row) + "</tr>"
        for row in df.itertuples(index=False)
    )
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def _html_comparison(comparison: _Comparison | None, fig: str) -> str:
    """The controller comparison section of ``index.html`` (empty with one controller per case)."""
    if comparison is None or not comparison.cases:
        return ""
    esc = html.escape
    out = ["<h2>Controller comparison</h2>"]
    out += [f"<p>{esc(p)}</p>" for p in comparison.paragraphs]
    for case in comparison.cases:
        out.append(f"<h3>{esc(case)} (reference: {esc(comparison.reference(case))})</h3>")
        out.append(_html_table(comparison.display(case)))
        if case in comparison.overlays:
            caption = f"{case}: nominal runs (run 0) of every controller, principal angle and peak torque"
            out.append(fig.format(comparison.overlays[case], esc(caption)))
        if case in comparison.refinement_figs:
            caption = f"{case}: cost J and peak torque against the table's breakpoints per axis"
            out.append(fig.format(comparison.refinement_figs[case], esc(caption)))
    out.append(f"<p>{esc(_Comparison.RULE)}</p>")
    out.append('<p>File: <a href="comparison.csv">comparison.csv</a>.</p>')
    return "\n".join(out)


def _html(
    meta,
    t1,
    summary,
    req,
    missing,
    nominal_figs,
    mc_figs,
    honesty: _Honesty,
    extra: _Extra | None = None,
    names: _Names | None = None,
    comparison: _Comparison | None = None,
) -> str:
    esc = html.escape
    label = names.scenario if names is not None else (lambda c, k, lv: f"{c}/{lv}")
    prov = "".join(f"<tr><th>{esc(k)}</th><td>{esc(v)}</td></tr>" for k, v in _provenance_rows(meta))
    fig = '<figure><img src="{0}" alt="{1}"><figcaption>{1}</figcaption></figure>'
    blocks = []
    fig_no = {c: k for k, c in enumerate(dict.fromkeys(n[0] for n in nominal_figs))}
    for case, _ctrl, title, a, b in nominal_figs:
        k = fig_no[case]
        blocks.append(f"<h3>{esc(title)}: nominal run</h3>")
        blocks.append(fig.format(a, esc(f"Fig. {2 * k + 1}: attitude error, {title}")))
        blocks.append(fig.format(b, esc(f"Fig. {2 * k + 2}: torque, {title}")))
    mc = []
    for title, level, a, b in mc_figs:
        mc.append(f"<h3>{esc(title)}, {esc(level)}</h3>")
        mc.append(fig.format(a, esc(f"Fig. 9 for {title}, {level}: attitude error, all kept runs")))
        mc.append(fig.format(b, esc(f"Fig. 10 for {title}, {level}: torque, all kept runs")))
    miss = f"<p class='warn'>Missing scenarios: {esc(', '.join(label(*m) for m in missing))}</p>" if missing else ""
    if honesty.run_lines:
        miss += "<p class='warn'>Missing runs:</p><ul class='warn'>"
        miss += "".join(f"<li>{esc(line)}</li>" for line in honesty.run_lines) + "</ul>"
    gaps = f"<p>{esc(honesty.kept_text)}</p>" if honesty.kept_text else ""
    if honesty.gap_lines:
        gaps += "<ul class='warn'>" + "".join(f"<li>{esc(line)}</li>" for line in honesty.gap_lines) + "</ul>"
    else:
        gaps += f"<p>{_kept_present_text(honesty)}</p>"
    if len(honesty.failed):
        failed = _html_table(honesty.shown) + (f"<p>{esc(honesty.more)}</p>" if honesty.more else "")
    else:
        failed = "<p>no failed runs</p>"
    actuator = sweep = off_grid = ""
    if extra is not None and extra.actuator_limit is not None:
        actuator = f"<p>{esc(extra.actuator_text())}</p>"
    if extra is not None and extra.sweep is not None:
        largest = "".join(f"<li>{esc(line)}</li>" for line in extra.largest_lines())
        sweep = (
            "<h2>Robustness sweep</h2>\n"
            + fig.format(
                "fig_sweep.png", "Fraction of runs meeting the requirements per sweep level, 95 % Wilson intervals"
            )
            + _html_table(extra.sweep_display())
            + f"<p>{esc(SWEEP_RULE)}</p><ul>{largest}</ul>"
            + '<p>File: <a href="sweep.csv">sweep.csv</a>.</p>'
        )
    if extra is not None and extra.off_grid is not None:
        off_grid = "<h2>Runs that left the gain table's grid</h2>\n" + _html_table(extra.off_grid)
    if extra is not None and extra.steady is not None:
        off_grid += "<h2>Steady-state pointing under gravity gradient</h2>\n"
        off_grid += f"<p>{esc(extra.steady_text())}</p>" + _html_table(extra.steady)
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8">
<title>SDRE study report: {esc(str(meta.get("study")))}</title>
<style>
body {{ font-family: sans-serif; max-width: 1200px; margin: 2em auto; padding: 0 1em; color: #222; }}
table {{ border-collapse: collapse; margin: 1em 0; font-size: 0.9em; }}
th, td {{ border: 1px solid #bbb; padding: 0.3em 0.6em; text-align: right; }}
th {{ background: #f0f0f0; }}
figure {{ margin: 1em 0; }} img {{ max-width: 100%; border: 1px solid #ddd; }}
.warn {{ color: #a00; font-weight: bold; }}
</style></head><body>
<h1>SDRE study report: {esc(str(meta.get("study")))}</h1>
<h2>Provenance</h2><table>{prov}</table>
{miss}
<h2>Missing trajectories</h2>
{gaps}
<h2>Failed runs</h2>
{failed}
<h2>Table 1, reproduced from the results</h2>
{_html_table(t1)}
<p>{esc(RULE.format(limit=req.torque_limit_Nm))}</p>
<p>{esc(_requirements_text(req))}</p>
{actuator}
{_html_comparison(comparison, fig)}
{sweep}
{off_grid}
<h2>Nominal runs (paper Figs. 1-8)</h2>
{"".join(blocks)}
<h2>Monte Carlo runs (paper Figs. 9-10, every case)</h2>
{"".join(mc)}
<h2>Distributions of per-run metrics</h2>
{fig.format("fig_distributions.png", "Settling time, peak torque and effort per scenario")}
<h2>Monte Carlo statistics per scenario</h2>
{_html_table(_summary_display(summary))}
<p>Percentiles over the runs with status ok; a run that never settles counts as an infinite settling time.
Files: <a href="summary.md">summary.md</a>, <a href="summary.csv">summary.csv</a>,
<a href="summary.parquet">summary.parquet</a>, <a href="table1.csv">table1.csv</a>,
<a href="failed_runs.csv">failed_runs.csv</a>.</p>
</body></html>
"""
