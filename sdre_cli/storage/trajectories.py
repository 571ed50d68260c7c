"""Trajectory part files, written by the Monte Carlo workers.

Kept apart from :mod:`sdre_cli.storage.results` so that a worker process
imports only pyarrow, not pandas.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa

from sdre_cli.storage.parquet import write_parquet
from sdre_cli.study.simulate import RunResult


class ParquetTrajectorySink:
    """Writes each task's trajectories as one zstd Parquet part file (picklable)."""

    def __init__(self, root: Path, meta: dict):
        self.root = Path(root)
        self.meta = meta

    def write(self, case: str, level: str, batch: int, runs: list[tuple[int, RunResult]]) -> None:
        if not runs:
            return
        n = len(runs[0][1].t)
        cols = {
            "run": np.repeat(np.array([r for r, _ in runs], dtype=np.int32), n),
            "t": np.concatenate([res.t for _, res in runs]),
        }
        for name, attr in (("sigma", "sigma"), ("omega", "omega_e"), ("tau", "tau")):
            block = np.concatenate([getattr(res, attr) for _, res in runs])
            for i in range(3):
                cols[f"{name}_{i + 1}"] = np.ascontiguousarray(block[:, i])
        part_dir = self.root / f"case={case}" / f"level={level}"
        part_dir.mkdir(parents=True, exist_ok=True)
        write_parquet(part_dir / f"part-{batch:05d}.parquet", pa.table(cols), self.meta)
