"""The controller comparison of a study with several controllers (issue 11, point 4).

Per case, for every controller of the case: the cost ``J`` (paper eq. 18), the peak torque
``max|tau_i|``, the settling time and the effort, at the nominal run (run 0) and as the
median (p50) and 95th percentile (p95) over the ok perturbed runs (``run >= 1``) of each
level, each with its relative difference from the *reference* controller:

    ``diff = 100 (x - x_ref) / x_ref``  [%]

The reference is the case's ``sdre-online`` entry (the exact pointwise SDRE) when it has
one, else its first listed controller. A run that never settles counts as an infinite
settling time (as in :mod:`sdre_cli.study.summary`); a difference between two infinite
values is undefined (NaN), a finite value against an infinite reference is -100 %.

For a *refinement* study (two or more ``sdre-table`` entries on different grids) the
nominal cost and peak torque are set against the number of breakpoints per axis.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from sdre_cli.core.gain_table import AXES
from sdre_cli.report.names import distinct
from sdre_cli.report.page import cell

EXACT = "sdre-online"
"""The kind (and default name) of the exact pointwise SDRE: the comparison's reference when present."""
TABLE = "sdre-table"

METRICS: tuple[tuple[str, str, str], ...] = (
    ("cost_J", "cost J", "-"),
    ("max_torque_Nm", "peak torque", "N m"),
    ("settling_time_s", "settling time", "s"),
    ("effort_Nms", "effort", "N m s"),
)
"""``(runs column, label, unit)`` of each compared metric."""

NOMINAL = "nominal (run 0)"


def controller_kinds(config: dict, runs: pd.DataFrame) -> dict[str, str]:
    """Controller name -> kind, from the stored config's ``controllers`` list (a plain name is its own kind)."""
    kinds = {str(c["name"]): str(c.get("kind", c["name"])) for c in config.get("controllers") or []}
    for name in distinct(runs, "controller"):
        kinds.setdefault(str(name), str(name))
    return kinds


def reference_controller(controllers: list[str], kinds: dict[str, str]) -> str:
    """The controller the others are compared with: the exact SDRE when present, else the first listed."""
    exact = [c for c in controllers if kinds.get(c, c) == EXACT]
    return exact[0] if exact else controllers[0]


def header(label: str, unit: str) -> str:
    return f"{label} [{unit}]"


def diff_header(label: str) -> str:
    return f"{label} vs reference [%]"


def relative_diff(x: float, ref: float) -> float:
    """``100 (x - ref) / ref`` (%); NaN when either is NaN, both are infinite or ``ref`` is 0."""
    if math.isnan(x) or math.isnan(ref) or (math.isinf(x) and math.isinf(ref)) or ref == 0:
        return math.nan
    if math.isinf(ref):
        return -100.0
    if math.isinf(x):
        return math.copysign(math.inf, x)
    return 100.0 * (x - ref) / ref


def _values(g: pd.DataFrame, column: str) -> np.ndarray:
    """The metric over the ok runs of ``g``; a settling time that never comes is +inf."""
    ok = g[g["status"] == "ok"]
    v = ok[column].to_numpy(dtype=float)
    return np.nan_to_num(v, nan=np.inf) if column == "settling_time_s" else v


def _stat(values: np.ndarray, q: float) -> float:
    if not len(values):
        return math.nan
    with np.errstate(invalid="ignore"):
        p = float(np.percentile(values, q))
    return math.inf if math.isnan(p) and np.isinf(values).any() else p


def case_controllers(runs: pd.DataFrame, order: list[str]) -> dict[str, list[str]]:
    """Per case (in order of appearance), its controllers: those of ``order`` first, in that order."""
    ran: dict[str, list[str]] = {}
    for case, ctrl in distinct(runs, ["case", "controller"]):
        ran.setdefault(str(case), []).append(ctrl)
    return {case: [c for c in order if c in have] + [c for c in have if c not in order] for case, have in ran.items()}


def comparison_table(runs: pd.DataFrame, order: list[str], kinds: dict[str, str]) -> pd.DataFrame:
    """The comparison rows of every case with two or more controllers (see the module docstring).

    Parameters
    ----------
    runs : pandas.DataFrame
        The study's runs, with ``controller`` and the metrics of :data:`METRICS`.
    order : list of str
        The study's controllers in listed order (the reference fallback is the first of a case's).
    kinds : dict
        Controller name -> kind (:func:`controller_kinds`).

    Returns
    -------
    pandas.DataFrame
        One row per (case, controller, statistic): ``case``, ``controller``, ``reference``,
        ``level`` (the level a nominal run was read from, or the level of the percentile),
        ``statistic`` (``nominal (run 0)``, ``p50`` or ``p95``), ``runs`` (how many values),
        then per metric its value (``"cost J [-]"`` ...) and ``"... vs reference [%]"``.
    """
    rows = []
    for case, ctrls in case_controllers(runs, order).items():
        if len(ctrls) < 2:
            continue
        ref = reference_controller(ctrls, kinds)
        g_case = runs[runs["case"] == case]
        levels = list(dict.fromkeys(g_case["level"]))
        stats: dict[tuple[str, str, str], tuple[int, dict[str, float]]] = {}
        for ctrl in ctrls:
            g = g_case[g_case["controller"] == ctrl]
            nominal = g[g["run"] == 0].head(1)  # run 0 has the nominal inertia at every level: the first level's
            lv0 = str(nominal["level"].iloc[0]) if len(nominal) else levels[0]
            stats[(ctrl, lv0, NOMINAL)] = (
                len(_values(nominal, "cost_J")),
                {m: (float(_values(nominal, m)[0]) if len(_values(nominal, m)) else math.nan) for m, _, _ in METRICS},
            )
            for lv in levels:
                perturbed = g[(g["level"] == lv) & (g["run"] >= 1)]
                if not len(perturbed):
                    continue
                for name, q in (("p50", 50), ("p95", 95)):
                    vals = {m: _stat(_values(perturbed, m), q) for m, _, _ in METRICS}
                    stats[(ctrl, lv, name)] = (int((perturbed["status"] == "ok").sum()), vals)
        for (ctrl, lv, name), (n, vals) in stats.items():
            ref_key = (ref, lv, name) if name != NOMINAL else next(k for k in stats if k[0] == ref and k[2] == NOMINAL)
            ref_vals = stats.get(ref_key, (0, {}))[1]
            row = {"case": case, "controller": ctrl, "reference": ref, "level": lv, "statistic": name, "runs": n}
            for m, label, unit in METRICS:
                row[header(label, unit)] = vals[m]
                row[diff_header(label)] = relative_diff(vals[m], ref_vals.get(m, math.nan))
            rows.append(row)
    cols = ["case", "controller", "reference", "level", "statistic", "runs"]
    cols += [c for _, label, unit in METRICS for c in (header(label, unit), diff_header(label))]
    table = pd.DataFrame(rows, columns=cols)
    # Nominal rows first, then each level's p50 and p95; controllers in listed order within each.
    rank = {NOMINAL: 0, "p50": 1, "p95": 2}
    level_rank = {lv: i for i, lv in enumerate(distinct(runs, "level"))}
    ctrl_rank = {c: i for i, c in enumerate(order + [c for c in distinct(runs, "controller") if c not in order])}
    case_rank = {c: i for i, c in enumerate(distinct(runs, "case"))}
    key = [
        (
            case_rank[r.case],
            0 if r.statistic == NOMINAL else 1 + level_rank[r.level],
            rank[r.statistic],
            ctrl_rank[r.controller],
        )
        for r in table.itertuples()
    ]
    return table.iloc[sorted(range(len(table)), key=key.__getitem__)].reset_index(drop=True)


ROUND_OFF_PCT = 1e-9
"""A relative difference below this (%) is round-off (1e-11 of the value): shown as ``0 %``."""


def fmt_pct(v: float) -> str:
    """A relative difference as text: ``+1.23 %``, ``+1.5×10⁻⁵ %``, ``0 %`` below round-off
    (:data:`ROUND_OFF_PCT`), ``n/a`` for NaN."""
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "n/a"
    if math.isinf(v):
        return "+inf %" if v > 0 else "-inf %"
    if abs(v) < ROUND_OFF_PCT:
        return "0 %"
    return f"{'+' if v > 0 else ''}{cell(float(v), 3)} %"


SAME_PCT = 5e-4
"""Two values whose relative difference is below this (%) are "the same" in the paragraph."""


def fmt_pair(a: float, b: float, digits: int) -> tuple[str, str]:
    """``a`` and ``b`` to ``digits`` significant digits, or to as many more (up to 12) as it takes
    for two values the paragraph calls different (by more than :data:`SAME_PCT`) not to read the
    same (``2.7 against 2.7``)."""
    same = not math.isfinite(relative_diff(a, b)) or abs(relative_diff(a, b)) < SAME_PCT
    x, y = cell(float(a), digits), cell(float(b), digits)
    if same or x != y:
        return x, y
    for d in range(digits + 1, 13):  # trailing zeros kept: 2.7000 against 2.6997
        x, y = (
            format(float(v), f"#.{d}g").rstrip(".") if "e" not in format(float(v), f".{d}g") else cell(v, d)
            for v in (a, b)
        )
        if x != y:
            break
    return x, y


def _more(v: float, what: str) -> str:
    """``"1.23 % more J"`` / ``"0.5 % less J"`` / ``"the same J"`` for a relative difference ``v``."""
    if math.isnan(v):
        return f"an undefined difference in {what}"
    if math.isinf(v):
        return f"infinitely more {what}"
    if abs(v) < SAME_PCT:
        return f"the same {what}"
    return f"{abs(v):.3g} % {'more' if v > 0 else 'less'} {what}"


def _controller_phrase(name: str, kinds: dict[str, str]) -> str:
    kind = kinds.get(name, name)
    words = {TABLE: "the gain table", EXACT: "the exact SDRE", "lqr": "LQR"}
    return f"{words.get(kind, kind)} ({name})"


def paragraph(table: pd.DataFrame, kinds: dict[str, str]) -> list[str]:
    """One quotable paragraph per case of :func:`comparison_table`, with its numbers."""
    out = []
    for case, g in table.groupby("case", sort=False):
        ref = str(g["reference"].iloc[0])
        ref_text = _controller_phrase(ref, kinds)
        nominal = g[g["statistic"] == NOMINAL].set_index("controller")
        j = header("cost J", "-")
        tq = header("peak torque", "N m")
        others = [c for c in nominal.index if c != ref]
        parts = []
        for c in others:
            r = nominal.loc[c]
            j_own, j_ref = fmt_pair(r[j], nominal.loc[ref, j], 4)
            tq_own, tq_ref = fmt_pair(r[tq], nominal.loc[ref, tq], 3)
            parts.append(
                f"{_controller_phrase(c, kinds)} costs {_more(r[diff_header('cost J')], 'J')} than {ref_text} "
                f"(J = {j_own} against {j_ref}) with "
                f"{_more(r[diff_header('peak torque')], 'peak torque')} ({tq_own} N m against {tq_ref} N m)"
            )
        text = f"{case}, nominal run: " + "; ".join(parts) + "."
        p50 = g[g["statistic"] == "p50"]
        for lv, h in p50.groupby("level", sort=False):
            h = h.set_index("controller")
            if ref not in h.index:
                continue
            mc = [
                f"{_controller_phrase(c, kinds)} {fmt_pct(h.loc[c, diff_header('cost J')])} in J "
                f"and {fmt_pct(h.loc[c, diff_header('peak torque')])} in peak torque"
                for c in h.index
                if c != ref
            ]
            if mc:
                text += (
                    f" Over the {int(h.loc[ref, 'runs'])} ok perturbed runs of {lv}, the medians differ from "
                    f"those of {ref_text} by: " + "; ".join(mc) + "."
                )
        out.append(text)
    return out


def grid_sizes(config: dict) -> dict[str, tuple[int, ...]]:
    """Breakpoints per axis of every ``sdre-table`` entry of the stored config (its own grid, else the
    study's), in :data:`~sdre_cli.core.gain_table.AXES` order."""
    study = config.get("breakpoints") or {}
    out = {}
    for c in config.get("controllers") or []:
        if c.get("kind", c.get("name")) != TABLE:
            continue
        bp = c.get("breakpoints") or study
        out[str(c["name"])] = tuple(len(bp.get(a, [])) for a in AXES)
    return out


def refinement(table: pd.DataFrame, config: dict) -> pd.DataFrame | None:
    """The nominal and p50 cost and peak torque of each table entry against its breakpoints per axis,
    when the study has two or more table entries on grids of different sizes; else None.

    Columns ``case``, ``controller``, ``breakpoints per axis`` (the sigma axes' count when the
    axes differ), ``grid`` (counts of every axis), ``statistic``, ``level``, ``cost J [-]``,
    ``peak torque [N m]``.
    """
    sizes = grid_sizes(config)
    if len(set(sizes.values())) < 2:
        return None
    rows = table[table["controller"].isin(sizes) & table["statistic"].isin([NOMINAL, "p50"])]
    if rows.empty:
        return None
    rows = rows[["case", "controller", "statistic", "level", header("cost J", "-"), header("peak torque", "N m")]]
    rows = rows.copy()
    rows.insert(2, "breakpoints per axis", [sizes[c][0] for c in rows["controller"]])
    rows.insert(3, "grid", ["x".join(str(n) for n in sizes[c]) for c in rows["controller"]])
    return rows.sort_values(["case", "statistic", "breakpoints per axis"], kind="stable").reset_index(drop=True)
