"""Regression check of stored golden results (``sdre regress``).

The golden study (``configs/regression.yaml``) is rerun into a temporary
directory and compared with the files under ``results/golden/``: every gain,
every metric of every run, every trajectory sample, each column with the
tolerance of :data:`TOLERANCES` (the one place they are stated). Golden files
whose provenance says they came from another config (a different config hash)
or whose schema is not the current one are *stale*.

This layer sits on top of study and storage, beside the report.
"""

from __future__ import annotations

import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from sdre_cli.core.gain_table import GAIN_COLUMNS
from sdre_cli.core.metrics import METRIC_UNITS
from sdre_cli.errors import ConfigError, StorageError
from sdre_cli.pipeline import run_study
from sdre_cli.storage.directory import check_target
from sdre_cli.storage.results import (
    TRAJ_DIR,
    read_runs,
    read_trajectories,
    result_state,
    trajectory_dataset,
)
from sdre_cli.storage.schema import LINEAR_COLUMNS, TRAJECTORY_COLUMNS
from sdre_cli.storage.tables import find_table, read_table
from sdre_cli.study.config import StudyConfig
from sdre_cli.study.dispersion import DISPERSION_COLUMNS, INERTIA_ENTRIES


@dataclass(frozen=True)
class Tolerance:
    """``|new - stored| <= atol + rtol |stored|``, in the column's unit."""

    atol: float = 0.0
    rtol: float = 0.0

    def limit(self, stored: np.ndarray) -> np.ndarray:
        return self.atol + self.rtol * np.abs(stored)

    def __str__(self) -> str:
        parts = [f"atol {self.atol:g}" if self.atol else "", f"rtol {self.rtol:g}" if self.rtol else ""]
        return " + ".join(p for p in parts if p) or "exact"


TOLERANCES: dict[str, Tolerance] = {
    **{g: Tolerance(atol=1e-15, rtol=1e-9) for g in GAIN_COLUMNS},
    "p_min_eig": Tolerance(rtol=1e-9),
    "care_residual": Tolerance(atol=1e-9),
    "closed_loop_max_real": Tolerance(atol=1e-12, rtol=1e-9),
    **{c: Tolerance(atol=1e-12) for c, _ in INERTIA_ENTRIES},  # kg m^2
    **{c: Tolerance(atol=1e-12) for c in DISPERSION_COLUMNS},  # 1, rad, rad/s: the draw's parameters
    "max_torque_Nm": Tolerance(atol=1e-9),  # N m
    "max_torque_norm_Nm": Tolerance(atol=1e-9),  # N m
    "settling_time_s": Tolerance(atol=0.5),  # s
    "final_angle_deg": Tolerance(atol=1e-4),  # deg
    "effort_Nms": Tolerance(atol=1e-9, rtol=1e-6),  # N m s
    "rms_torque_Nm": Tolerance(atol=1e-9, rtol=1e-6),  # N m, a quadrature as the effort
    "cost_J": Tolerance(atol=1e-9, rtol=1e-6),
    "max_command_torque_Nm": Tolerance(atol=1e-9),  # N m
    "saturated_fraction": Tolerance(atol=1e-12),
    "off_grid_fraction": Tolerance(atol=1e-12),
    "cl_slowest_time_constant_s": Tolerance(rtol=1e-9),  # s; inf (an unstable loop) must stay inf
    "cl_min_damping": Tolerance(atol=1e-12),
    "disk_margin": Tolerance(atol=1e-6),
    "disk_gain_margin_dB": Tolerance(atol=1e-5),  # dB
    "disk_phase_margin_deg": Tolerance(atol=1e-4),  # deg
    "t": Tolerance(atol=1e-9),  # s
    **{f"sigma_{i}": Tolerance(atol=1e-7) for i in (1, 2, 3)},
    **{f"omega_{i}": Tolerance(atol=1e-9) for i in (1, 2, 3)},  # rad/s
    **{f"tau_{i}": Tolerance(atol=1e-9) for i in (1, 2, 3)},  # N m
}
"""Tolerance of every compared column. Columns not listed (status, redraws, ...) must be equal."""

EXACT_RUN_COLUMNS = ("status", "redraws")


@dataclass
class Difference:
    """One value out of tolerance."""

    where: str  # file or scenario
    run: str
    column: str
    time: str
    stored: str
    new: str
    difference: str
    tolerance: str


@dataclass
class Outcome:
    """What a regression check found."""

    differences: list[Difference]
    stale: list[str]
    compared: int

    @property
    def ok(self) -> bool:
        return not self.differences and not self.stale


def _num(v: float) -> str:
    return f"{v:.10g}"


def _compare_columns(where: str, old: pd.DataFrame, new: pd.DataFrame, columns, run_col=None, time_col=None):
    diffs = []
    count = 0
    for col in columns:
        a = old[col].to_numpy(dtype=float)
        b = new[col].to_numpy(dtype=float)
        tol = TOLERANCES[col]
        same = (np.isnan(a) & np.isnan(b)) | (a == b)  # equal infinities too
        bad = ~same & ~(np.abs(b - a) <= tol.limit(a))
        count += len(a)
        for i in np.nonzero(bad)[0]:
            diffs.append(
                Difference(
                    where,
                    str(old[run_col].iloc[i]) if run_col else "-",
                    col,
                    _num(old[time_col].iloc[i]) if time_col else "-",
                    _num(a[i]),
                    _num(b[i]),
                    _num(b[i] - a[i]),
                    str(tol),
                )
            )
    return diffs, count


def compare_studies(golden: Path, new: Path, cfg: StudyConfig) -> Outcome:
    """Compare a fresh study directory ``new`` with the stored ``golden`` one.

    Raises
    ------
    StorageError
        When a golden file is missing or does not parse.
    """
    old_runs, meta = read_runs(golden)
    stale = []
    if meta.get("config_hash") != cfg.config_hash:
        stale.append(
            f"{golden / 'runs.parquet'}: config hash {meta.get('config_hash')} differs from "
            f"{cfg.source} ({cfg.config_hash})"
        )
    golden_tables = {}
    table_pairs = [(case, spec) for case, spec in cfg.scenario_pairs() if spec.uses_table]
    for case, spec in table_pairs:
        path = find_table(golden, case.name, spec.name)
        golden_tables[(case.name, spec.name)], tmeta = read_table(path)
        if tmeta.get("table_key") != cfg.table_key(case, spec):
            stale.append(f"{path}: built for other weights, inertia or grid than {cfg.source}")
    trajectory_dataset(golden)  # schema check
    if stale:
        return Outcome([], stale, 0)

    diffs: list[Difference] = []
    compared = 0
    for case, spec in table_pairs:
        a = golden_tables[(case.name, spec.name)]
        b, _ = read_table(find_table(new, case.name, spec.name))
        cols = {g: a.gains.reshape(-1, 18)[:, i] for i, g in enumerate(GAIN_COLUMNS)}
        cols_new = {g: b.gains.reshape(-1, 18)[:, i] for i, g in enumerate(GAIN_COLUMNS)}
        for c in ("p_min_eig", "care_residual", "closed_loop_max_real"):
            cols[c], cols_new[c] = getattr(a, c), getattr(b, c)
        old_df, new_df = pd.DataFrame(cols), pd.DataFrame(cols_new)
        old_df["point"] = np.arange(len(old_df))
        d, n = _compare_columns(f"tables/{case.name}--{spec.name}", old_df, new_df, list(cols), run_col="point")
        diffs += d
        compared += n

    new_runs, _ = read_runs(new)
    key = ["case", "controller", "level", "run"]
    if not old_runs[key].equals(new_runs[key]):
        diffs.append(
            Difference(
                "runs.parquet",
                "-",
                "case/controller/level/run",
                "-",
                f"{len(old_runs)} rows",
                f"{len(new_runs)} rows",
                "different runs",
                "exact",
            )
        )
        return Outcome(diffs, [], compared)
    for col in EXACT_RUN_COLUMNS:
        for i in np.nonzero(old_runs[col].to_numpy() != new_runs[col].to_numpy())[0]:
            r = old_runs.iloc[i]
            diffs.append(
                Difference(
                    f"{r['case']}/{r['controller']}/{r['level']}",
                    str(r["run"]),
                    col,
                    "-",
                    str(r[col]),
                    str(new_runs[col].iloc[i]),
                    "differs",
                    "exact",
                )
            )
    # Columns a reader filled into an older golden file were not stored: not compared.
    filled = meta.get("filled_columns", ())
    metric_cols = [c for c, _ in INERTIA_ENTRIES] + [
        m for m in (*METRIC_UNITS, *DISPERSION_COLUMNS, *LINEAR_COLUMNS) if m not in filled
    ]
    for (c, x, lv), g in old_runs.groupby(["case", "controller", "level"], sort=False):
        where = f"{c}/{x}/{lv}"
        d, n = _compare_columns(where, g, new_runs.loc[g.index], metric_cols, run_col="run")
        diffs += d
        compared += n
        old_t = read_trajectories(golden, c, lv, controller=x)
        new_t = read_trajectories(new, c, lv, controller=x)
        if len(old_t) != len(new_t) or not (old_t["run"].to_numpy() == new_t["run"].to_numpy()).all():
            diffs.append(
                Difference(
                    where,
                    "-",
                    "trajectory rows",
                    "-",
                    str(len(old_t)),
                    str(len(new_t)),
                    "different samples",
                    "exact",
                )
            )
            continue
        cols = [k for k in TRAJECTORY_COLUMNS if k != "run"]
        d, n = _compare_columns(where, old_t, new_t, cols, run_col="run", time_col="t")
        diffs += d
        compared += n
    return Outcome(diffs, [], compared)


GOLDEN_DIR = Path("results") / "golden"
GOLDEN_CONFIG = Path("configs") / "regression.yaml"


def locate(golden: Path | None, config: Path | None) -> tuple[Path, Path]:
    """The golden directory and its config, resolved for ``sdre regress`` run from anywhere.

    ``golden`` defaults to ``results/golden`` of the working directory, else of
    the source repository of this sdre (an editable install). ``config``
    defaults to ``configs/regression.yaml`` of the repository that holds the
    golden directory (``<repo>/results/golden``). The config is never rebuilt
    from the golden files' own metadata: that would make the stale check
    meaningless.

    Raises
    ------
    ConfigError
        When no config is found; the message names ``--config``.
    """
    if golden is None:
        source_repo = Path(__file__).resolve().parents[1]
        golden = GOLDEN_DIR if GOLDEN_DIR.is_dir() else source_repo / GOLDEN_DIR
    if config is None:
        repo = Path(golden).resolve().parent.parent
        config = repo / GOLDEN_CONFIG
        if not config.is_file():
            raise ConfigError(
                f"{config}: config file not found (the default for the golden directory {golden}); "
                "pass --config with the golden study's config"
            )
    return Path(golden), Path(config)


def _check_golden_files(golden: Path, cfg: StudyConfig) -> None:
    if not golden.is_dir():
        raise StorageError(f"{golden}: golden directory not found (create it with `sdre regress --update`)")
    needed = [golden / "runs.parquet", golden / TRAJ_DIR] + [
        find_table(golden, c.name, s.name) for c, s in cfg.scenario_pairs() if s.uses_table
    ]
    for p in needed:
        if not p.exists():
            raise StorageError(f"{p}: golden file missing (regenerate with `sdre regress --update`)")


def rerun(cfg: StudyConfig, into: Path) -> None:
    """Run the golden study afresh into ``into`` (building its gain tables there)."""
    run_study(cfg, into, jobs=1, say=lambda m: None)


def check(cfg: StudyConfig, golden: Path) -> Outcome:
    """Rerun the golden study and compare it with ``golden``."""
    golden = Path(golden)
    _check_golden_files(golden, cfg)
    read_runs(golden)  # parse errors are bad input, found before the rerun
    with tempfile.TemporaryDirectory(prefix="sdre-regress-") as tmp:
        new = Path(tmp) / cfg.name
        rerun(cfg, new)
        return compare_studies(golden, new, cfg)


def update(cfg: StudyConfig, golden: Path, say: Callable[[str], None] = print) -> Outcome | None:
    """Regenerate ``golden`` from ``cfg``; returns what changed against the old files (None if there were none).

    The golden directory is replaced like any study result: only the tool's
    own entries, committed together, under the directory's lock.

    Raises
    ------
    StorageError
        When ``golden`` is not a directory sdre wrote, or cannot be written.
    """
    golden = Path(golden)
    check_target(golden, ("golden",), "golden set")
    outcome = None
    if result_state(golden) is not None:
        with tempfile.TemporaryDirectory(prefix="sdre-regress-") as tmp:
            new = Path(tmp) / cfg.name
            rerun(cfg, new)
            try:
                outcome = compare_studies(golden, new, cfg)
            except StorageError as exc:
                say(f"old golden files unreadable ({exc}); replacing them")
    run_study(cfg, golden, jobs=1, overwrite=True, say=lambda m: None, kind="golden")
    return outcome
