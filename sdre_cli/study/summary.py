"""Per-scenario statistics of a Monte Carlo study.

Percentiles are over the runs of a scenario whose status is ``ok``
(numpy's default linear interpolation); a run that never settles counts as an
infinite settling time. A run *meets the requirements* when it
is ok, its ``max_torque_Nm`` is at most ``torque_limit_Nm`` and its
``settling_time_s`` is at most ``settling_time_max_s`` (never for NaN), and,
when ``final_angle_max_deg`` is set, its ``final_angle_deg`` is at most that.
The nominal value of a metric is run 0's; a failed run 0 has NaN metrics in
the summary (it has no settling time, not an infinite one).
Failed runs are listed with their reasons by :func:`failed_runs`.

A robustness sweep is judged by :func:`sweep_table`: per scenario (case, controller, level), the fraction
of perturbed runs meeting the requirements with its 95 % Wilson interval
(:func:`wilson_interval`); a level *passes* when the interval's lower bound is at
least :data:`PASS_FRACTION` (0.95), and :func:`largest_passing_level` gives the
largest such level per (case, controller).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pandas as pd

from sdre_cli.study.config import DEFAULT_CONTROLLER, Requirements

STAT_METRICS = ("max_torque_Nm", "settling_time_s", "effort_Nms")
FAILED_COLUMNS = ("case", "controller", "level", "run", "reason")
PASS_FRACTION = 0.95
"""A sweep level passes when the 95 % Wilson lower bound of its fraction meeting the requirements is at least this."""


@dataclass(frozen=True)
class Requirement:
    """One pass/fail requirement of a run: ``runs[column] <= limit`` (and the run ok).

    Attributes
    ----------
    name : str
        What it is called in the report and the console (``"peak torque"``).
    flag : str
        Its boolean column in :func:`requirement_flags` (``"within_torque_limit"``).
    column : str
        The ``runs.parquet`` metric it bounds (NaN never passes: a settling time that never comes).
    limit : float
        The bound, in ``unit``.
    unit : str
        The metric's unit.
    """

    name: str
    flag: str
    column: str
    limit: float
    unit: str

    @property
    def header(self) -> str:
        """``"peak torque <= 0.02 N m"``."""
        return f"{self.name} <= {self.limit:g} {self.unit}"


def requirements(req: Requirements) -> list[Requirement]:
    """The requirements of a config, in the order the report and the console show them.

    A new requirement is one more entry here (its metric a column of ``runs.parquet``, its limit a
    field of :class:`~sdre_cli.study.config.Requirements`): the flags, the summary fractions, the
    verdict, ``verdict.csv`` and the console all follow.
    """
    out = [
        Requirement("peak torque", "within_torque_limit", "max_torque_Nm", req.torque_limit_Nm, "N m"),
        Requirement("settling", "settled_in_time", "settling_time_s", req.settling_time_max_s, "s"),
    ]
    if req.final_angle_max_deg is not None:
        out.append(
            Requirement("final pointing", "final_pointing_ok", "final_angle_deg", req.final_angle_max_deg, "deg")
        )
    return out


def requirement_flags(runs: pd.DataFrame, req: Requirements) -> pd.DataFrame:
    """Boolean columns, one per requirement of :func:`requirements` (``within_torque_limit``,
    ``settled_in_time``, ``final_pointing_ok`` only when ``req.final_angle_max_deg`` is set), and
    ``meets_requirements`` (all of them). A failed run meets none."""
    ok = runs["status"] == "ok"
    cols = {r.flag: ok & (runs[r.column] <= r.limit) for r in requirements(req)}
    meets = ok
    for flag in cols.values():
        meets = meets & flag
    cols["meets_requirements"] = meets
    return pd.DataFrame(cols, index=runs.index)


def wilson_interval(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion ``k / n``.

    ``(p + z^2/2n -+ z sqrt(p (1 - p)/n + z^2/4n^2)) / (1 + z^2/n)`` with ``p = k/n``;
    ``z = 1.96`` gives the 95 % interval. ``(nan, nan)`` when ``n == 0``.

    Parameters
    ----------
    k : int
        Successes, ``0 <= k <= n``.
    n : int
        Trials.
    z : float
        Standard-normal quantile of the two-sided confidence level.

    Returns
    -------
    (float, float)
        Lower and upper bounds, within [0, 1].
    """
    if n <= 0:
        return (math.nan, math.nan)
    if not 0 <= k <= n:
        raise ValueError(f"wilson_interval: need 0 <= k <= n, got k={k}, n={n}")
    p = k / n
    z2 = z * z
    centre = p + z2 / (2 * n)
    half = z * math.sqrt(p * (1.0 - p) / n + z2 / (4 * n * n))
    denom = 1.0 + z2 / n
    lo = 0.0 if k == 0 else max(0.0, (centre - half) / denom)  # exact at the ends, not 1 - 1e-16
    hi = 1.0 if k == n else min(1.0, (centre + half) / denom)
    return (lo, hi)


def _with_controller(runs: pd.DataFrame) -> pd.DataFrame:
    """``runs`` with a ``controller`` column (a table written before controllers were crossed with
    cases ran :data:`~sdre_cli.study.config.DEFAULT_CONTROLLER` only)."""
    return runs if "controller" in runs.columns else runs.assign(controller=DEFAULT_CONTROLLER)


SWEEP_COLUMNS = ("case", "controller", "level", "percent", "n", "k", "fraction", "wilson_low", "wilson_high", "passes")


def sweep_table(runs: pd.DataFrame, req: Requirements, levels: list[dict]) -> pd.DataFrame:
    """Per case, controller and sweep level: the fraction of runs meeting the requirements and its
    95 % Wilson interval.

    Counted over the perturbed runs (``run >= 1``; over all runs when a scenario has only run 0).

    Parameters
    ----------
    runs : pandas.DataFrame
        The study's runs (without a ``controller`` column: all ``sdre-table``).
    req : Requirements
        What a run must meet (:func:`requirement_flags`).
    levels : list of dict
        The sweep's levels in order, each with ``name`` and ``percent``.

    Returns
    -------
    pandas.DataFrame
        Columns :data:`SWEEP_COLUMNS`: ``case``, ``controller``, ``level``, ``percent``, ``n``,
        ``k`` (runs meeting the requirements), ``fraction``, ``wilson_low``, ``wilson_high``,
        ``passes`` (``wilson_low >= PASS_FRACTION``); (case, controller) pairs in order of
        appearance, levels in sweep order; scenarios without runs are left out.
    """
    runs = _with_controller(runs)
    df = pd.concat([runs[["case", "controller", "level", "run"]], requirement_flags(runs, req)], axis=1)
    out = []
    for case, controller in dict.fromkeys(zip(df["case"], df["controller"])):
        pair = df[(df["case"] == case) & (df["controller"] == controller)]
        for lv in levels:
            g = pair[pair["level"] == lv["name"]]
            if not len(g):
                continue
            perturbed = g[g["run"] >= 1]
            g = perturbed if len(perturbed) else g
            n, k = len(g), int(g["meets_requirements"].sum())
            lo, hi = wilson_interval(k, n)
            out.append(
                {
                    "case": case,
                    "controller": controller,
                    "level": lv["name"],
                    "percent": float(lv["percent"]),
                    "n": n,
                    "k": k,
                    "fraction": k / n,
                    "wilson_low": lo,
                    "wilson_high": hi,
                    "passes": bool(lo >= PASS_FRACTION),
                }
            )
    return pd.DataFrame(out, columns=list(SWEEP_COLUMNS))


def largest_passing_level(table: pd.DataFrame) -> dict[tuple[str, str], str | None]:
    """Per (case, controller) of a :func:`sweep_table`, the level of largest percent that passes
    (Wilson lower bound >= 0.95), or None when no level does."""
    out: dict[tuple[str, str], str | None] = {}
    for (case, controller), g in table.groupby(["case", "controller"], sort=False):
        passing = g[g["passes"]]
        out[(case, controller)] = None if passing.empty else str(passing.loc[passing["percent"].idxmax(), "level"])
    return out


def scenario_summary(runs: pd.DataFrame, req: Requirements) -> pd.DataFrame:
    """One row per scenario (case, controller, level), in order of appearance.

    Columns: ``runs``, ``ok``, ``failed``, nominal values (run 0) of
    :data:`STAT_METRICS`, their p50/p95/max over ok runs, and the fractions of
    runs within the torque limit, settled in time, and meeting both.
    """
    runs = _with_controller(runs)
    flags = requirement_flags(runs, req)
    df = pd.concat([runs, flags], axis=1)
    out = []
    for (case, controller, level), g in df.groupby(["case", "controller", "level"], sort=False, observed=True):
        ok = g[g["status"] == "ok"]
        row = {
            "case": case,
            "controller": controller,
            "level": level,
            "runs": len(g),
            "ok": len(ok),
            "failed": len(g) - len(ok),
        }
        nominal = g[g["run"] == 0]
        nominal_ok = len(nominal) > 0 and nominal["status"].iloc[0] == "ok"
        for m in STAT_METRICS:
            # An ok run that never settles counts as an infinite settling time.
            never = np.inf if m == "settling_time_s" else np.nan
            vals = np.nan_to_num(ok[m].to_numpy(dtype=float), nan=never)
            row[f"{m}_nominal"] = float(np.nan_to_num(nominal[m].iloc[0], nan=never)) if nominal_ok else np.nan
            for name, q in (("p50", 50), ("p95", 95)):
                row[f"{m}_{name}"] = _percentile(vals, q)
            row[f"{m}_max"] = float(np.max(vals)) if len(vals) else np.nan
        for flag in flags.columns:  # frac_within_torque_limit, ..., frac_meets_requirements
            row[f"frac_{flag}"] = float(g[flag].mean())
        out.append(row)
    return pd.DataFrame(out)


def failed_runs(runs: pd.DataFrame) -> pd.DataFrame:
    """The runs whose status is not ``ok``: columns :data:`FAILED_COLUMNS`, in the order of ``runs``."""
    runs = _with_controller(runs)
    bad = runs[runs["status"] != "ok"]
    out = bad[list(FAILED_COLUMNS)].reset_index(drop=True)
    out["run"] = out["run"].astype(int)
    out["reason"] = [r if isinstance(r, str) and r else f"status {s}" for r, s in zip(bad["reason"], bad["status"])]
    return out


def _percentile(vals: np.ndarray, q: float) -> float:
    if not len(vals):
        return float("nan")
    with np.errstate(invalid="ignore"):
        p = float(np.percentile(vals, q))
    return float("inf") if np.isnan(p) else p
