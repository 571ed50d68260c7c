"""The nominal runs' section: paper Figs. 1-8 per (case, controller), and the steady-state pointing
under gravity gradient."""

from __future__ import annotations

import numpy as np
import pandas as pd

from sdre_cli.core.attitude import principal_angle
from sdre_cli.report.names import Names, Scenario
from sdre_cli.report.page import Figure, Section, Table, Text, anchor
from sdre_cli.storage.consistency import TrajectoryIndex

STEADY_WINDOW_S = 500.0
"""Window at the end of a run over which the steady-state pointing error is averaged (s)."""

STEADY_TEXT = (
    "Gravity gradient (tau_gg = 3 n^2 z_b x I_t z_b) acts on the plant; the controller does not know it. "
    f"Steady-state pointing error: the nominal run's mean principal angle over its last {STEADY_WINDOW_S:g} s."
)


def steady_angle_deg(run0: pd.DataFrame) -> float:
    """Mean principal angle of a run over its last :data:`STEADY_WINDOW_S` (deg); NaN without finite samples."""
    t = run0["t"].to_numpy(dtype=float)
    sigma = run0[["sigma_1", "sigma_2", "sigma_3"]].to_numpy(dtype=float)
    ok = np.isfinite(sigma).all(axis=1)
    if not ok.any():
        return float("nan")
    window = ok & (t >= t[ok].max() - STEADY_WINDOW_S)
    return float(np.degrees(principal_angle(sigma[window])).mean())


def steady_table(runs: pd.DataFrame, steady: dict[tuple[str, str], float], config: dict) -> pd.DataFrame | None:
    """The steady-state pointing error of each (case, controller)'s nominal run, when the plant feels
    gravity gradient; else None."""
    if not (config.get("environment") or {}).get("gravity_gradient"):
        return None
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
    return pd.DataFrame(rows)


def nominal_source(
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


def section(figs: list[tuple[str, str, str, str, str]], names: Names, steady: pd.DataFrame | None) -> Section:
    """Paper Figs. 1-8: a subsection per (case, controller) with its attitude and torque figures
    (``figs``: ``(case, controller, title, attitude file, torque file)``), then the steady state."""
    fig_no = {c: k for k, c in enumerate(dict.fromkeys(f[0] for f in figs))}
    subs = []
    for case, ctrl, title, a, b in figs:
        k = fig_no[case]
        subs.append(
            Section(
                anchor("nominal", names.tag(case, ctrl)),
                f"{title}: nominal run",
                [
                    Figure(a, f"Fig. {2 * k + 1}: attitude error, {title}"),
                    Figure(b, f"Fig. {2 * k + 2}: torque, {title}"),
                ],
            )
        )
    if steady is not None:
        subs.append(
            Section(
                "steady-state",
                "Steady-state pointing under gravity gradient",
                [Text(STEADY_TEXT), Table(steady, keys=2)],
            )
        )
    return Section("nominal", "Nominal runs (paper Figs. 1-8)", [], subs)
