"""``sdre report``: figures, Table 1, summaries and ``index.html`` from a study directory.

The report is rendered into a staging directory and moved into place only when
complete; a study directory that is not a whole result is rejected before
anything is written. Trajectories are read one scenario at a time.
"""

from __future__ import annotations

import html
import math
import os
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa

from sdre_cli.report import figures as F
from sdre_cli.report.table1 import RULE, table1
from sdre_cli.storage.atomic import ensure_dir, remove
from sdre_cli.storage.parquet import write_parquet
from sdre_cli.storage.results import dataset_meta, read_runs, read_trajectories
from sdre_cli.study.config import Requirements
from sdre_cli.study.summary import scenario_summary


def build_report(study_dir: Path, out_dir: Path | None = None, say: Callable[[str], None] = print) -> Path:
    """Render the report of ``study_dir`` into ``out_dir`` (default ``study_dir/report``).

    Raises
    ------
    StorageError
        When ``study_dir`` is not a study result, or a file of it is corrupt.
    """
    study_dir = Path(study_dir)
    runs, meta = read_runs(study_dir)
    dataset_meta(study_dir)  # the trajectories must exist and parse before anything is written
    config = meta.get("config") or {}
    req = Requirements(**config.get("requirements", {}))
    out_dir = Path(out_dir) if out_dir is not None else study_dir / "report"

    expected = [
        (c["name"], lv["name"])
        for c in config.get("cases", [])
        for lv in (config.get("montecarlo") or {}).get("levels", [])
    ]
    present = list(dict.fromkeys(zip(runs["case"], runs["level"])))
    missing = [s for s in expected if s not in present]
    if missing:
        say("missing scenarios (reported without them): " + ", ".join(f"{c}/{lv}" for c, lv in missing))

    ensure_dir(out_dir.parent if out_dir.parent != Path("") else Path("."))
    staging = out_dir.with_name(f".{out_dir.name}.staging-{os.getpid()}")
    remove(staging)
    try:
        staging.mkdir(parents=True)
        _render(staging, study_dir, runs, meta, config, req, present, missing, say)
        remove(out_dir)
        os.replace(staging, out_dir)
    finally:
        remove(staging)
    return out_dir


def _render(out, study_dir, runs, meta, config, req, present, missing, say) -> None:
    summary = scenario_summary(runs, req)
    t1 = table1(runs, summary, config, req.torque_limit_Nm)

    cases = list(dict.fromkeys(runs["case"]))
    first_level = {c: next(lv for cc, lv in present if cc == c) for c in cases}
    jobs = [("nominal", k, case, first_level[case]) for k, case in enumerate(cases)]
    jobs += [("montecarlo", 0, case, level) for case, level in present]
    done = _parallel_map(_render_job, [(study_dir, out, req, *j) for j in jobs])
    nominal_figs = [d[1:] for d in done if d[0] == "nominal"]
    mc_figs = [d[1:] for d in done if d[0] == "montecarlo"]
    say(f"rendered {2 * len(nominal_figs)} nominal-run and {2 * len(mc_figs)} Monte Carlo figures")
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

    md = _markdown(meta, t1_flat, summary, req, missing)
    (out / "summary.md").write_text(md)
    (out / "index.html").write_text(_html(meta, t1_flat, summary, req, missing, nominal_figs, mc_figs))


def _render_job(study_dir: Path, out: Path, req: Requirements, kind: str, k: int, case: str, level: str) -> tuple:
    """Render the figures of one case's nominal run, or of one scenario's Monte Carlo runs.

    Each job reads only the trajectories it draws, so memory stays bounded.
    """
    if kind == "nominal":
        run0 = read_trajectories(study_dir, case, level, runs=[0])
        a, b = f"fig_attitude_{case}.png", f"fig_torque_{case}.png"
        F.save(F.nominal_attitude(run0, case, req.settle_threshold_deg, 2 * k + 1), out / a, svg=True)
        F.save(F.nominal_torque(run0, case, req.torque_limit_Nm, 2 * k + 2), out / b, svg=True)
        return ("nominal", case, a, b)
    traj = read_trajectories(study_dir, case, level)
    a, b = f"fig_mc_attitude_{case}_{level}.png", f"fig_mc_torque_{case}_{level}.png"
    F.save(F.montecarlo_attitude(traj, case, level, 9), out / a)
    F.save(F.montecarlo_torque(traj, case, level, req.torque_limit_Nm, 10), out / b)
    return ("montecarlo", case, level, a, b)


def _parallel_map(fn, arg_list: list[tuple]) -> list:
    """``fn(*args)`` for each entry, in order, on all cores (joblib) when there is enough work."""
    if len(arg_list) < 4:
        return [fn(*a) for a in arg_list]
    from joblib import Parallel, delayed

    from sdre_cli.study.montecarlo import default_jobs, stop_workers

    try:
        return Parallel(n_jobs=default_jobs(), backend="loky", max_nbytes=None)(delayed(fn)(*a) for a in arg_list)
    finally:
        stop_workers()


def _flatten(t1: pd.DataFrame) -> pd.DataFrame:
    """Split the (p50, p95) pairs into text cells for display."""
    out = t1.copy()
    for col in out.columns:
        if out[col].map(lambda v: isinstance(v, tuple)).any():
            out[col] = out[col].map(lambda v: " / ".join(_fmt(x) for x in v) if isinstance(v, tuple) else v)
        elif col.endswith("meeting requirements"):
            out[col] = out[col].map(lambda v: f"{100 * v:.0f} %")
    return out


def _fmt(v) -> str:
    if isinstance(v, str):
        return v
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "n/a"
    if v == math.inf:
        return "never"
    if isinstance(v, (int, np.integer)):
        return str(v)
    return f"{v:.4g}"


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
        "frac_meets_requirements": "meets both",
    }
    d = summary[list(cols)].rename(columns=cols).copy()
    for c in ("within torque limit", "settled in time", "meets both"):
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
    return (
        f"Requirements: peak torque max|tau_i| <= {req.torque_limit_Nm:g} N m; settling (principal angle "
        f"below {req.settle_threshold_deg:g} deg to the end) within {req.settling_time_max_s:g} s."
    )


def _md_table(df: pd.DataFrame) -> str:
    cells = [[_fmt(v) for v in row] for row in df.itertuples(index=False)]
    lines = ["| " + " | ".join(df.columns) + " |", "|" + "---|" * len(df.columns)]
    lines += ["| " + " | ".join(r) + " |" for r in cells]
    return "\n".join(lines)


def _markdown(meta, t1, summary, req, missing) -> str:
    parts = [f"# SDRE study report: {meta.get('study')}", ""]
    parts += [f"- {k}: {v}" for k, v in _provenance_rows(meta)]
    if missing:
        parts += ["", "Missing scenarios: " + ", ".join(f"{c}/{lv}" for c, lv in missing)]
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
        "## Monte Carlo statistics per scenario",
        "",
        _md_table(_summary_display(summary)),
        "",
    ]
    return "\n".join(parts)


def _html_table(df: pd.DataFrame) -> str:
    head = "".join(f"<th>{html.escape(str(c))}</th>" for c in df.columns)
    body = "".join(
        "<tr>" + "".join(f"<td>{html.escape(_fmt(v))}</td>" for v in row) + "</tr>"
        for row in df.itertuples(index=False)
    )
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def _html(meta, t1, summary, req, missing, nominal_figs, mc_figs) -> str:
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
<h2>Table 1, reproduced from the results</h2>
{_html_table(t1)}
<p>{esc(RULE.format(limit=req.torque_limit_Nm))}</p>
<p>{esc(_requirements_text(req))}</p>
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
<a href="summary.parquet">summary.parquet</a>, <a href="table1.csv">table1.csv</a>.</p>
</body></html>
"""
