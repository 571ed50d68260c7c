"""``sdre report``: figures, Table 1, summaries and ``index.html`` from a study directory.

The report is rendered into a staging directory and moved into place only when
complete; a study directory that is not a whole result is rejected before
anything is written. Trajectories are read one scenario at a time.

The page opens with the verdict (:mod:`sdre_cli.report.verdict`), then, each from its own module:
provenance, missing and failed runs (:mod:`~sdre_cli.report.honesty`), Table 1
(:mod:`~sdre_cli.report.table1`), the controller comparison (:mod:`~sdre_cli.report.comparison`),
the sweep (:mod:`~sdre_cli.report.sweep`), the nominal runs (:mod:`~sdre_cli.report.nominal`),
the Monte Carlo runs (:mod:`~sdre_cli.report.montecarlo`), the sensitivity to the dispersion
parameters (:mod:`~sdre_cli.report.sensitivity`) and the nominal loops' disk margins
(:mod:`~sdre_cli.report.margins`); :mod:`~sdre_cli.report.page` renders
that outline as ``index.html`` and ``summary.md``, :mod:`~sdre_cli.report.jobs` draws the figures.

Every section is per (case, controller), and the paper figures are (named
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

from collections.abc import Callable
from pathlib import Path

import pyarrow as pa

from sdre_cli.errors import StorageError
from sdre_cli.report import figures as F
from sdre_cli.report import honesty, montecarlo, nominal, page, table1
from sdre_cli.report import margins as M
from sdre_cli.report import sensitivity as S
from sdre_cli.report import verdict as V
from sdre_cli.report import worstcase as W
from sdre_cli.report.checks import CheckedStudy, check_out_dir, check_study
from sdre_cli.report.comparison import Comparison
from sdre_cli.report.honesty import lacking_lines
from sdre_cli.report.jobs import (
    GROUP,
    PARALLEL_FROM,
    Counter,
    Stage,
    Workers,
    distributions_figure,
    no_progress,
    plan,
    png_count,
    render_job,
    run_tasks,
    sweep_figure,
)
from sdre_cli.report.metric_figures import distribution_columns
from sdre_cli.report.names import Names
from sdre_cli.report.sweep import T1_COLUMN, Sweep
from sdre_cli.storage.atomic import remove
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
from sdre_cli.storage.results import check_runs_file, kept_runs
from sdre_cli.study.config import Requirements, config_levels
from sdre_cli.study.executors import usable_cores
from sdre_cli.study.summary import PASS_FRACTION, failed_runs, scenario_summary, sweep_table
from sdre_cli.study.verdict import verdict_table


def build_report(
    study_dir: Path,
    out_dir: Path | None = None,
    say: Callable[[str], None] = print,
    progress: Stage | None = None,
    worstcase_dir: Path | None = None,
    all_levels: bool = False,
    workers: Workers | None = None,
    prepare: Callable[[], None] | None = None,
) -> Path:
    """Render the report of ``study_dir`` into ``out_dir`` (default ``study_dir/report``), with the worst
    cases of ``worstcase_dir`` (default ``study_dir/worstcase`` when it holds some;
    :mod:`sdre_cli.report.worstcase`).

    A (case, controller) with more than :data:`~sdre_cli.report.montecarlo.FEW_LEVELS` levels gets the
    Monte Carlo figures of its deciding levels only (:func:`~sdre_cli.report.montecarlo.deciding_levels`),
    every level's with ``all_levels``.

    ``workers``: the render's worker pool (:class:`~sdre_cli.report.workers.Workers`; by default one of its
    own), perhaps started already (:meth:`~sdre_cli.report.workers.Workers.start_for`).

    ``prepare()``, when given, is called once the study and the report directory are accepted and
    before anything is staged or rendered: the CLI compiles the margins' linearisation there, with
    its status, so that a damaged study on a cold cache gets its one-line refusal and no compile.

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
        data entries, or a directory sdre did not write), or ``worstcase_dir`` is not a worst-case
        result of the study's config.
    """
    study_dir = Path(study_dir)
    out_dir = Path(out_dir) if out_dir is not None else study_dir / "report"
    if not study_dir.is_dir():
        raise StorageError(f"{study_dir}: not a directory")
    check_out_dir(study_dir, out_dir)
    if commit_pending(study_dir):
        raise StorageError(f"{study_dir}: {CUT_COMMIT}")
    progress = progress or no_progress
    check_runs_file(study_dir)  # a study result, before its lock file is touched (its footer: no row read)
    with DirectoryLock(study_dir, exclusive=False, what="then render the report"):
        checked = check_study(study_dir)
        runs, meta, config = checked.runs, checked.meta, checked.config
        req = Requirements(**config.get("requirements", {}))
        missing, lacking = checked.missing, checked.lacking
        names = Names(runs, config)
        if missing:
            say("missing scenarios (reported without them): " + ", ".join(names.scenario(*s) for s in missing))
        for line in lacking_lines(lacking, names):
            say(line)
        worst = W.load(study_dir, meta, runs, req, worstcase_dir)
        if worst.note:
            say(worst.note)

        with claimed(out_dir, ("report",), "report"), storage_errors(out_dir):
            # A report killed outright left its staging in the report (or, in older versions, beside it).
            # Older versions staged a report beside its directory; a killed one's staging is ours.
            remove_dead_staging(out_dir.parent, prefix=f".{out_dir.name}.staging")
            old = owned_entries(out_dir)
            if prepare is not None:  # after the claim's refusals; holds the study's shared lock through a cold compile
                prepare()
            staging = staging_dir(out_dir)
            # Only now, the study and the report directory accepted: a refusal is the one line printed.
            progress("read and checked the study", 0, 0)
            try:
                figures = render(staging, study_dir, checked, req, names, say, progress, worst, workers, all_levels)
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


def figure_jobs(
    study: CheckedStudy,
    req: Requirements,
    names: Names,
    kept: int | None,
    gaps: dict,
    compared: dict[str, list[str]],
    all_levels: bool = False,
) -> tuple[list[dict], dict[tuple[str, str], montecarlo.Deciding]]:
    """The render jobs of the figures (:func:`~sdre_cli.report.jobs.plan`; ``kept``, ``gaps``, ``compared``
    as it takes them) and the deciding levels of each (case, controller) with more than
    :data:`~sdre_cli.report.montecarlo.FEW_LEVELS` levels, the only ones whose Monte Carlo figures are
    drawn (none with ``all_levels``: every level's are)."""
    # Levels judged by the sweep's rule (the verdict's too), for a study of explicit levels as well.
    levels = sweep_table(study.runs, req, config_levels(study.config))
    deciding = {} if all_levels else montecarlo.deciding_levels(levels)
    skip = {(*pair, lv) for pair, d in deciding.items() for lv in d.skipped}
    return plan(study.runs, study.present, study.index, kept, gaps, names, compared, skip), deciding


def render(
    out: Path,
    study_dir: Path,
    study: CheckedStudy,
    req: Requirements,
    names: Names,
    say: Callable[[str], None] = print,
    progress: Stage | None = None,
    worst: W.WorstCases | None = None,
    workers: Workers | None = None,
    all_levels: bool = False,
) -> Counter:
    """Write every file of the report into ``out``, the page's sections in order; return its figure count.
    ``worst``: the study's worst cases (:func:`sdre_cli.report.worstcase.load`), shown in the verdict and
    the sweep figure. ``workers``: the worker pool the figures, the sensitivity and the margins share
    (:class:`~sdre_cli.report.jobs.Workers`; by default one of the render's own). ``all_levels``: the
    Monte Carlo figures of every level, not only the deciding ones of a many-level (case, controller).

    Failed runs and runs whose trajectories are missing are listed in the report and noted on their
    figures, never dropped silently; so are runs without a row in ``runs.parquet`` (counted as missing
    in the summary). Runs the study did not keep trajectories for (``montecarlo.trajectories``,
    recorded in the provenance) are not missing: the Monte Carlo figures draw the kept runs and say so.
    """
    if workers is None:
        with Workers() as own:
            return render(out, study_dir, study, req, names, say, progress, worst, own, all_levels)
    runs, meta, config, present = study.runs, study.meta, study.config, study.present
    kept = kept_runs(meta)
    comparison = Comparison(runs, config, names)
    gaps = honesty.missing_runs(runs, present, study.index, kept)
    jobs, deciding = figure_jobs(study, req, names, kept, gaps, comparison.cases, all_levels)
    sensitivity = S.start(runs, config)
    # Enough work for the workers: then every figure, the sensitivity and the margins are their tasks, and
    # this process only computes the tables and writes the pages meanwhile.
    pooled = (
        workers.started
        or workers.pools(len(jobs))
        or (sensitivity.runs >= S.PARALLEL_FROM and workers.pools(PARALLEL_FROM))
    )
    # A large study's runs table already fills this process (about 0.8 GB at 10^6 runs): it then takes no
    # tasks (their arrays would come on top) and the workers are one per core.
    helps = sensitivity.runs < S.PARALLEL_FROM
    if pooled:  # they boot while the tables are computed
        workers.start(helps)
    summary = honesty.with_missing(scenario_summary(runs, req), study.lacking)
    actuator = (config.get("actuator") or {}).get("torque_limit_Nm")
    verdict = verdict_table(runs, req, actuator is not None)
    t1 = table1.table1(runs, summary, config, req.torque_limit_Nm)
    sweep = Sweep.of(runs, config, req, names)
    counter = Counter(progress or no_progress)
    if sweep is not None:
        t1[T1_COLUMN] = sweep.table1_column(t1)
        sweep.table.to_csv(out / "sweep.csv", index=False)
    failed = failed_runs(runs)
    gap_lines = honesty.gap_lines(gaps, names)
    for line in gap_lines:
        say(line)

    # Figures: every one is planned (above) before the first is drawn, so that the count runs against its whole.
    counter.plan(
        (sweep is not None)
        + sum(png_count(j) for j in jobs)
        + comparison.n_refinement_figures
        + 1
        + sensitivity.figure_count
    )
    limits = F.Limits.of(req, config)
    tasks = []
    if sweep is not None:
        marks = W.sweep_marks(worst.table if worst is not None else None)
        failing = F.failing_requirement(runs, req)
        tasks.append(("sweep", sweep_figure, out, sweep.table, PASS_FRACTION, failing, marks))
    tasks += [(j["kind"], render_job, study_dir, out, limits, j) for j in jobs]
    tasks.append(("distributions", distributions_figure, out, runs[distribution_columns(runs)], limits))
    tasks += sensitivity.tasks(out, config, names.several)
    n_margins = 0
    if pooled:  # else computed here, below (from 8 loops on, on the workers)
        margin_tasks = M.tasks(study_dir, meta, present, usable_cores())
        n_margins = len(margin_tasks)
        tasks += [("margins", *t) for t in margin_tasks]
    running = run_tasks(tasks, counter, workers, pooled, helps)
    if not pooled:
        margins, margins_note = M.nominal_table(study_dir, meta, present, workers)
    # Tables for other tools, and the verdict's section, while the workers draw.
    summary.to_csv(out / "summary.csv", index=False)
    write_parquet(
        out / "summary.parquet",
        pa.Table.from_pandas(summary, preserve_index=False),
        {"kind": "summary", "config_hash": meta.get("config_hash")},
    )
    t1_flat = table1.flatten(t1)
    t1_flat.to_csv(out / "table1.csv", index=False)
    failed.to_csv(out / "failed_runs.csv", index=False)
    V.write_csv(out / V.FILE, verdict, meta)
    if worst is not None and worst.table is not None:
        V.write_csv(out / W.FILE, worst.table, meta, kind="worstcase")
    verdict_section = V.section(verdict, names, V.actuator_text(actuator), worst)
    results = running.result()
    if pooled:
        margins, margins_note = M.table(present, [r for _, r in results[len(results) - n_margins :]])
    sens, sens_note, sens_figs = sensitivity.collect([r for k, r in results if k.startswith("sensitivity")])
    done = [r for k, r in results if k in GROUP]
    nominal_figs = [(d["case"], d["controller"], d["label"], *d["files"]) for d in done if d["kind"] == "nominal"]
    steady = {(d["case"], d["controller"]): d["steady"] for d in done if d["kind"] == "nominal"}
    mc_figs = [
        (d["case"], d["controller"], d["label"], d["level"], *d["files"]) for d in done if d["kind"] == "montecarlo"
    ]
    comparison.overlays = {d["case"]: d["files"][0] for d in done if d["kind"] == "overlay"}
    counter.stage("refinement figures" if comparison.n_refinement_figures else "distribution figure")
    comparison.render(out)
    counter.wrote("distribution figure", comparison.n_refinement_figures)
    say(f"rendered {2 * len(nominal_figs)} nominal-run and {2 * len(mc_figs)} Monte Carlo figures")
    if skipped := sum(len(d.skipped) for d in deciding.values()):
        say(f"{skipped} scenario(s) besides the deciding levels have no Monte Carlo figures (see --all-levels)")
    if comparison.cases:
        say(f"compared {len(names.controllers)} controllers on {len(comparison.cases)} case(s): comparison.csv")
    if len(failed):
        say(f"{len(failed)} failed run(s), listed in the report")
    counter.wrote("tables and pages", 0)  # the distributions figure was counted when it was written
    S.write_csv(out, sens, meta)
    M.write_csv(out, margins, meta)

    # The page, in the order a reader needs it: the verdict first.
    record = honesty.Honesty(failed, gap_lines, honesty.kept_text(kept), honesty.lacking_lines(study.lacking, names))
    sections = [
        verdict_section,
        *honesty.sections(meta, study.missing, record, names),
        table1.section(t1_flat, summary, req),
        comparison.section(),
        sweep.section() if sweep is not None else None,
        nominal.section(nominal_figs, names, nominal.steady_table(runs, steady, config)),
        montecarlo.figures_section(mc_figs, names, deciding, sweep is not None),
        *montecarlo.statistics_sections(summary, montecarlo.off_grid_table(runs)),
        S.section(sens, sens_figs, names, sens_note),
        M.section(margins, margins_note, names),
    ]
    sections = [s for s in sections if s is not None]
    title = f"SDRE study report: {meta.get('study')}"
    (out / "summary.md").write_text(page.markdown_page(title, sections))
    (out / "index.html").write_text(page.html_page(title, sections))
    return counter
