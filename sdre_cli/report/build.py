"""``sdre report``: figures, Table 1, summaries and ``index.html`` from a study directory.

The report is rendered into a staging directory and moved into place only when
complete; a study directory that is not a whole result is rejected before
anything is written. Trajectories are read one scenario at a time.
"""

from __future__ import annotations

import functools
import html
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa

from sdre_cli.core.attitude import principal_angle
from sdre_cli.errors import StorageError
from sdre_cli.report import figures as F
from sdre_cli.report.table1 import RULE, table1
from sdre_cli.report.text import fmt_value
from sdre_cli.storage.atomic import remove
from sdre_cli.storage.consistency import TrajectoryIndex, check_consistent, run_ranges
from sdre_cli.storage.directory import (
    DirectoryLock,
    claimed,
    commit_entries,
    remove_dead_staging,
    report_files,
    staging_dir,
    storage_errors,
)
from sdre_cli.storage.parquet import write_parquet
from sdre_cli.storage.results import RUNS_FILE, TRAJ_DIR, dataset_meta, read_runs, read_trajectories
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


def build_report(study_dir: Path, out_dir: Path | None = None, say: Callable[[str], None] = print) -> Path:
    """Render the report of ``study_dir`` into ``out_dir`` (default ``study_dir/report``).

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
    read_runs(study_dir)  # a study result, before its lock file is touched
    with DirectoryLock(study_dir, exclusive=False, what="then render the report"):
        runs, meta = read_runs(study_dir)
        dataset_meta(study_dir)  # the trajectories must exist and parse before anything is written
        index = check_consistent(study_dir)  # files of one study run, before anything is written
        config = meta.get("config") or {}
        req = Requirements(**config.get("requirements", {}))

        expected = [(c["name"], lv["name"]) for c in config.get("cases", []) for lv in config_levels(config)]
        present = list(dict.fromkeys(zip(runs["case"], runs["level"])))
        missing = [s for s in expected if s not in present]
        if missing:
            say("missing scenarios (reported without them): " + ", ".join(f"{c}/{lv}" for c, lv in missing))

        with claimed(out_dir, ("report",), "report"), storage_errors(out_dir):
            # A report killed outright left its staging in the report (or, in older versions, beside it).
            remove_dead_staging(out_dir)
            remove_dead_staging(out_dir.parent, prefix=f".{out_dir.name}.staging")
            old = report_files(out_dir)
            staging = staging_dir(out_dir)
            try:
                _render(staging, study_dir, runs, meta, config, req, present, missing, say, index)
                new = sorted(p.name for p in staging.iterdir())
                commit_entries(
                    out_dir,
                    staging,
                    new,
                    last="index.html",
                    drop=[f for f in old if f not in new],
                    marker={
                        "kind": "report",
                        "study": meta.get("study"),
                        "config_hash": meta.get("config_hash"),
                        "files": new,
                    },
                )
            finally:
                remove(staging)
    return out_dir


def _check_out_dir(study_dir: Path, out_dir: Path) -> None:
    """Refuse a report directory that is the study itself, a parent of it, or inside its data entries."""
    study, out = study_dir.resolve(), out_dir.resolve()
    if out == study or out in study.parents:
        raise StorageError(f"{out_dir}: is the study directory {study_dir} or holds it; choose another --out")
    for entry in (RUNS_FILE, TRAJ_DIR, "tables"):
        data = study / entry
        if out == data or data in out.parents:
            raise StorageError(f"{out_dir}: is inside the study's {entry}; choose another --out")


def _render(
    out, study_dir, runs, meta, config, req, present, missing, say, index: TrajectoryIndex | None = None
) -> None:
    """Write every file of the report into ``out``.

    ``index`` is the result of :func:`~sdre_cli.storage.consistency.check_consistent`
    (computed here when not given): the runs whose trajectories are on disk.
    Failed runs and runs whose trajectories are missing are listed in the report
    and noted on their figures, never dropped silently.
    """
    if index is None:
        index = check_consistent(study_dir)
    summary = scenario_summary(runs, req)
    t1 = table1(runs, summary, config, req.torque_limit_Nm)
    extra = _Extra(runs, config, req)
    if extra.sweep is not None:
        t1[SWEEP_T1_COLUMN] = [extra.largest.get(c) or "none" for c in t1["case"]]
        extra.sweep.to_csv(out / "sweep.csv", index=False)
        F.save(F.sweep(extra.sweep, PASS_FRACTION), out / "fig_sweep.png", svg=True)
    failed = failed_runs(runs)
    gaps = _missing_runs(runs, present, index)
    for line in _gap_lines(gaps):
        say(line)

    cases = list(dict.fromkeys(runs["case"]))
    jobs = [("nominal", k, case, *_nominal_source(runs, present, index, case)) for k, case in enumerate(cases)]
    jobs += [("montecarlo", 0, case, level, _scenario_note(runs, gaps, case, level)) for case, level in present]
    done = _parallel_map(_render_job, [(study_dir, out, req, *j) for j in jobs])
    nominal_figs = [d[1:4] for d in done if d[0] == "nominal"]
    extra.set_steady(runs, {d[1]: d[4] for d in done if d[0] == "nominal"}, config)
    mc_figs = [d[1:] for d in done if d[0] == "montecarlo"]
    say(f"rendered {2 * len(nominal_figs)} nominal-run and {2 * len(mc_figs)} Monte Carlo figures")
    if len(failed):
        say(f"{len(failed)} failed run(s), listed in the report")
    F.save(F.distributions(runs, req.torque_limit_Nm, req.settling_time_max_s), out / "fig_distributions.png", svg=True)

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

    honesty = _Honesty(failed, _gap_lines(gaps))
    md = _markdown(meta, t1_flat, summary, req, missing, honesty, extra)
    (out / "summary.md").write_text(md)
    (out / "index.html").write_text(_html(meta, t1_flat, summary, req, missing, nominal_figs, mc_figs, honesty, extra))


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

    def __init__(self, runs: pd.DataFrame, config: dict, req: Requirements):
        mc = config.get("montecarlo") or {}
        self.sweep: pd.DataFrame | None = None
        self.largest: dict[str, str | None] = {}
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
                g.groupby(["case", "level"], sort=False, observed=True)
                .agg(runs=("run", "size"), left_grid=("off", "sum"))
                .reset_index()
                .rename(columns={"left_grid": "runs that left the grid"})
            )
            self.off_grid["runs that left the grid"] = self.off_grid["runs that left the grid"].astype(int)

    def set_steady(self, runs: pd.DataFrame, steady: dict[str, float], config: dict) -> None:
        """The steady-state pointing error of each case's nominal run, when the plant feels gravity gradient."""
        if not (config.get("environment") or {}).get("gravity_gradient"):
            return
        horizon = float((config.get("simulation") or {}).get("horizon_s", np.nan))
        rows = []
        for case, angle in steady.items():
            nominal = runs[(runs["case"] == case) & (runs["run"] == 0)]
            settle = float(nominal["settling_time_s"].iloc[0]) if len(nominal) else float("nan")
            converged = np.isfinite(settle) and settle <= horizon - STEADY_WINDOW_S
            rows.append(
                {
                    "case": case,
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
            f"{case}: largest level meeting the requirements in >= 95 % of runs (Wilson lower bound >= "
            f"{PASS_FRACTION:g}): {lv if lv is not None else 'none'}"
            for case, lv in self.largest.items()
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

    def __init__(self, failed: pd.DataFrame, gap_lines: list[str]):
        self.failed = failed
        self.gap_lines = gap_lines

    @property
    def shown(self) -> pd.DataFrame:
        return self.failed.head(MAX_LISTED)

    @property
    def more(self) -> str:
        n = len(self.failed) - MAX_LISTED
        return f"... and {n} more failed runs: see failed_runs.csv." if n > 0 else ""


def _missing_runs(runs: pd.DataFrame, present: list, index: TrajectoryIndex) -> dict[tuple[str, str], list[int]]:
    """Per scenario of ``present``, the runs of ``runs.parquet`` whose trajectories are not on disk."""
    gaps = {}
    for (case, level), g in runs.groupby(["case", "level"], sort=False, observed=True):
        if (case, level) not in present:
            continue
        lacking = sorted(set(int(r) for r in g["run"]) - index.present(case, level))
        if lacking:
            gaps[(case, level)] = lacking
    return gaps


def _gap_lines(gaps: dict[tuple[str, str], list[int]]) -> list[str]:
    return [f"{c}/{lv}: trajectories missing for runs {run_ranges(r)}" for (c, lv), r in gaps.items()]


def _nominal_source(runs: pd.DataFrame, present: list, index: TrajectoryIndex, case: str) -> tuple[str, str | None]:
    """The level whose run 0 draws ``case``'s nominal figures, and the note to show on them.

    The first level of the case, or the first whose run-0 trajectory is on disk
    (run 0 has the nominal inertia at every level).
    """
    levels = [lv for c, lv in present if c == case]
    first = levels[0]
    level = next((lv for lv in levels if 0 in index.present(case, lv)), first)
    notes = []
    row = runs[(runs["case"] == case) & (runs["level"] == level) & (runs["run"] == 0)]
    if len(row) and row["status"].iloc[0] != "ok":
        notes.append(f"run 0 failed: {row['reason'].iloc[0] or row['status'].iloc[0]}")
    if 0 not in index.present(case, level):
        notes.append(f"trajectory of run 0 missing ({case}/{level}: part file absent)")
    elif level != first:
        notes.append(f"drawn from {case}/{level}: the run-0 trajectory of {case}/{first} is missing")
    return level, "; ".join(notes) or None


def _scenario_note(runs: pd.DataFrame, gaps: dict, case: str, level: str) -> str | None:
    """Failed and missing runs of one scenario, for its Monte Carlo figures."""
    g = runs[(runs["case"] == case) & (runs["level"] == level)]
    bad = g.loc[g["status"] != "ok", "run"]
    notes = []
    if len(bad):
        notes.append(f"{len(bad)} of {len(g)} runs failed (drawn up to the failure): runs {run_ranges(set(bad))}")
    if (case, level) in gaps:
        notes.append(f"trajectories missing for runs {run_ranges(gaps[(case, level)])}")
    return "; ".join(notes) or None


def _render_job(
    study_dir: Path, out: Path, req: Requirements, kind: str, k: int, case: str, level: str, note: str | None
) -> tuple:
    """Render the figures of one case's nominal run, or of one scenario's Monte Carlo runs.

    Each job reads only the trajectories it draws, so memory stays bounded.
    ``note`` (failed or missing runs) is shown on the figures.
    """
    if kind == "nominal":
        run0 = read_trajectories(study_dir, case, level, runs=[0])
        a, b = f"fig_attitude_{case}.png", f"fig_torque_{case}.png"
        F.save(F.nominal_attitude(run0, case, req.settle_threshold_deg, 2 * k + 1, note), out / a, svg=True)
        F.save(F.nominal_torque(run0, case, req.torque_limit_Nm, 2 * k + 2, note), out / b, svg=True)
        return ("nominal", case, a, b, _steady_angle_deg(run0))
    traj = read_trajectories(study_dir, case, level)
    a, b = f"fig_mc_attitude_{case}_{level}.png", f"fig_mc_torque_{case}_{level}.png"
    F.save(F.montecarlo_attitude(traj, case, level, 9, note), out / a)
    F.save(F.montecarlo_torque(traj, case, level, req.torque_limit_Nm, 10, note), out / b)
    return ("montecarlo", case, level, a, b)


def _parallel_map(fn, arg_list: list[tuple]) -> list:
    """``fn(*args)`` for each entry, in order, on all cores when there is enough work."""
    jobs = usable_cores() if len(arg_list) >= 4 else 1
    with make_executor(jobs) as executor:
        return map_ordered(executor, functools.partial(_star, fn), arg_list)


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
        "level": "level",
        "ok": "ok",
        "failed": "failed",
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


def _markdown(meta, t1, summary, req, missing, honesty: _Honesty, extra: _Extra | None = None) -> str:
    parts = [f"# SDRE study report: {meta.get('study')}", ""]
    parts += [f"- {k}: {v}" for k, v in _provenance_rows(meta)]
    if missing:
        parts += ["", "Missing scenarios: " + ", ".join(f"{c}/{lv}" for c, lv in missing)]
    parts += ["", "## Missing trajectories", ""]
    parts += [f"- {line}" for line in honesty.gap_lines] or ["Trajectories of every run are present."]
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


def _html(
    meta, t1, summary, req, missing, nominal_figs, mc_figs, honesty: _Honesty, extra: _Extra | None = None
) -> str:
    esc = html.escape
    prov = "".join(f"<tr><th>{esc(k)}</th><td>{esc(v)}</td></tr>" for k, v in _provenance_rows(meta))
    fig = '<figure><img src="{0}" alt="{1}"><figcaption>{1}</figcaption></figure>'
    blocks = []
    for k, (case, a, b) in enumerate(nominal_figs):
        blocks.append(f"<h3>{esc(case)}: nominal run</h3>")
        blocks.append(fig.format(a, esc(f"Fig. {2 * k + 1}: attitude error, {case}")))
        blocks.append(fig.format(b, esc(f"Fig. {2 * k + 2}: torque, {case}")))
    mc = []
    for case, level, a, b in mc_figs:
        mc.append(f"<h3>{esc(case)}, {esc(level)}</h3>")
        mc.append(fig.format(a, esc(f"Fig. 9 for {case}, {level}: attitude error, all runs")))
        mc.append(fig.format(b, esc(f"Fig. 10 for {case}, {level}: torque, all runs")))
    miss = (
        f"<p class='warn'>Missing scenarios: {esc(', '.join(f'{c}/{lv}' for c, lv in missing))}</p>" if missing else ""
    )
    if honesty.gap_lines:
        gaps = "<ul class='warn'>" + "".join(f"<li>{esc(line)}</li>" for line in honesty.gap_lines) + "</ul>"
    else:
        gaps = "<p>Trajectories of every run are present.</p>"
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
