"""The ``sdre`` command line: a thin layer over study, storage and report.

Bad input (a :class:`~sdre_cli.errors.SdreError`) prints one line,
``error: <what>``, and exits with status 2; Ctrl-C exits with status 130.
"""

from __future__ import annotations

import functools
import sys
import time
from pathlib import Path
from typing import Optional

import typer

from sdre_cli.errors import SdreError

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    help="Batch studies of SDRE attitude control with Modified Rodrigues Parameters (Doruk).",
)


def _say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _guarded(fn):
    """Turn domain errors into one line and exit 2, Ctrl-C into exit 130."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except SdreError as exc:
            _say(f"error: {exc}")
            raise typer.Exit(2) from None
        except KeyboardInterrupt:
            _say("interrupted: nothing was written under a final name")
            raise typer.Exit(130) from None

    return wrapper


def _study_dir(cfg, out: Optional[Path]) -> Path:
    return out if out is not None else Path("results") / cfg.name


@app.command("build-table")
@_guarded
def build_table(
    config: Path = typer.Argument(..., help="Study config (YAML)."),
    out: Optional[Path] = typer.Option(None, "--out", help="Study directory [default: results/<study name>]."),
) -> None:
    """Solve and validate the SDRE gain table of every case; write DIR/tables/<case>.parquet."""
    from sdre_cli.storage.atomic import ensure_dir
    from sdre_cli.storage.tables import table_path, write_table
    from sdre_cli.study.config import load_config
    from sdre_cli.study.tables import build_case_table

    t0 = time.perf_counter()
    cfg = load_config(config)
    out_dir = _study_dir(cfg, out)
    tables_dir = ensure_dir(out_dir / "tables")
    tables = {case.name: build_case_table(cfg, case) for case in cfg.cases}
    rows = []
    for case in cfg.cases:
        table = tables[case.name]
        digest = write_table(table_path(out_dir, case.name), table, cfg, case)
        rows.append(
            [
                case.name,
                f"{case.q1:g}",
                f"{case.q2:g}",
                f"{case.r:g}",
                str(len(table.gains)),
                f"{table.p_min_eig.min():.3e}",
                f"{table.care_residual.max():.1e}",
                f"{table.closed_loop_max_real.max():.3e}",
                digest,
            ]
        )
    print(
        _format_table(
            ["case", "q1", "q2", "r", "points", "min eig P", "max CARE resid", "max Re(A-BK) [1/s]", "content hash"],
            rows,
        )
    )
    _say(f"wrote {len(rows)} tables to {tables_dir} in {time.perf_counter() - t0:.2f} s")


@app.command("simulate")
@_guarded
def simulate(config: Path = typer.Argument(..., help="Study config (YAML).")) -> None:
    """Run the nominal closed loop of every case and print its metrics (writes nothing)."""
    from sdre_cli.core.metrics import METRIC_UNITS
    from sdre_cli.study.config import load_config
    from sdre_cli.study.simulate import GainTableController, Scenario
    from sdre_cli.study.tables import build_case_table

    cfg = load_config(config)
    scenario = Scenario.from_config(cfg)
    rows = []
    for case in cfg.cases:
        controller = GainTableController(build_case_table(cfg, case), cfg.inertia, case)
        res = controller.simulate(scenario, cfg.inertia)
        rows.append([case.name, res.status] + [f"{res.metrics[m]:.6g}" for m in METRIC_UNITS])
    print(_format_table(["case", "status"] + [f"{m} [{u}]" for m, u in METRIC_UNITS.items()], rows))


def _format_table(header: list[str], rows: list[list[str]]) -> str:
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(header)]
    lines = ["  ".join(h.rjust(w) for h, w in zip(header, widths))]
    lines.append("  ".join("-" * w for w in widths))
    lines += ["  ".join(c.rjust(w) for c, w in zip(r, widths)) for r in rows]
    return "\n".join(lines)


def main() -> None:  # pragma: no cover - console-script entry point
    app()


if __name__ == "__main__":  # pragma: no cover
    main()
