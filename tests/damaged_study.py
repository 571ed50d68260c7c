"""A real small study, made once per test session, and ways to damage a copy of it.

The study is the issue's ``S``: one case, horizon 50 s, output step 5 s (11 samples per run),
3 perturbed runs plus the nominal run 0, one level, every trajectory kept.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
from test_montecarlo import small_config

from sdre_cli.storage.directory import LOCK
from sdre_cli.study.config import parse_config

CASE, CTRL, LEVEL = "case1", "sdre-table", "10pct"
RUNS = 3
"""Perturbed runs: run numbers 0 .. 3."""
SAMPLES = 11
"""Samples per run: 50 s / 5 s + 1."""
PART = Path("trajectories") / f"case={CASE}" / f"controller={CTRL}" / f"level={LEVEL}" / "part-00000.parquet"
TABLE = Path("tables") / f"{CASE}--{CTRL}.parquet"

_TEMPLATE: dict[str, Path] = {}


def small_cfg():
    d = small_config(runs=RUNS, step=5.0, horizon=50.0)
    d["cases"] = d["cases"][:1]
    d["montecarlo"]["levels"] = d["montecarlo"]["levels"][:1]
    return parse_config(d, "base.yaml")


def template(tmp_path_factory) -> Path:
    """The study, made on the first call of the session (every test module shares it)."""
    if "S" not in _TEMPLATE:
        from sdre_cli.pipeline import run_study

        out = tmp_path_factory.mktemp("damaged-study-template") / "S"
        run_study(small_cfg(), out, jobs=1, say=lambda m: None)
        (out / LOCK).unlink(missing_ok=True)
        _TEMPLATE["S"] = out
    return _TEMPLATE["S"]


def copy_study(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def tree(path: Path) -> dict[str, str]:
    """SHA-256 of every file under ``path`` (the lock file aside: readers may create it)."""
    return {
        str(p.relative_to(path)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(path.rglob("*"))
        if p.is_file() and p.name != LOCK
    }


def read_with_meta(path: Path) -> tuple[pa.Table, dict]:
    table = pq.read_table(path)
    return table, json.loads(table.schema.metadata[b"sdre"])


def write_with_meta(path: Path, table: pa.Table, meta: dict | bytes) -> None:
    """Write ``table`` with the sdre key ``meta`` (a mapping as JSON, or raw bytes)."""
    raw = meta if isinstance(meta, bytes) else json.dumps(meta).encode()
    pq.write_table(table.replace_schema_metadata({**(table.schema.metadata or {}), b"sdre": raw}), path)


def set_field(meta: dict, dotted: str, value) -> dict:
    """``meta`` with the field at the dotted path (``config.cases.0.name``) set to ``value``;
    ``...`` as ``value`` deletes it. Intermediate entries that are not containers are replaced."""
    meta = json.loads(json.dumps(meta))
    keys = dotted.split(".")
    cur = meta
    for k in keys[:-1]:
        key = int(k) if isinstance(cur, list) else k
        if isinstance(cur, list):
            if not -len(cur) <= key < len(cur):
                return meta
        elif not isinstance(cur.get(key), (dict, list)):
            cur[key] = {}
        cur = cur[key]
    last = keys[-1]
    if isinstance(cur, list):
        i = int(last)
        if -len(cur) <= i < len(cur):
            if value is ...:
                del cur[i]
            else:
                cur[i] = value
    elif value is ...:
        cur.pop(last, None)
    else:
        cur[last] = value
    return meta


def edit_runs(study: Path, fn) -> None:
    """Rewrite ``runs.parquet`` as ``fn(table, meta) -> (table, meta)`` gives it."""
    path = study / "runs.parquet"
    table, meta = read_with_meta(path)
    table, meta = fn(table, meta)
    write_with_meta(path, table, meta)
