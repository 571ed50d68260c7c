"""The seams: a controller per case, schema versions, the executor interface, the Python API."""

import json
import re
import subprocess
import sys

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import yaml
from conftest import PAPER, ROOT
from test_montecarlo import small_config

from sdre_cli.errors import ConfigError, StorageError
from sdre_cli.pipeline import open_study, run_study
from sdre_cli.storage.parquet import read_parquet, write_parquet
from sdre_cli.storage.results import read_runs
from sdre_cli.storage.schema import RUN_COLUMNS, SCHEMA_VERSION
from sdre_cli.study.config import parse_config
from sdre_cli.study.executors import LokyExecutor, SerialExecutor, map_ordered

GOLDEN = ROOT / "results" / "golden"
V3_COLUMNS = ("max_command_torque_Nm", "saturated_fraction", "off_grid_fraction")


def test_controller_key_enters_the_config_hash_only_when_set():
    d = small_config()
    base = parse_config(d, "a.yaml")
    assert all("controller" not in c for c in base.normalized["cases"])
    d["cases"][1]["controller"] = "sdre-table"  # the default, but said: a different config
    said = parse_config(d, "b.yaml")
    assert said.normalized["cases"][1]["controller"] == "sdre-table"
    assert said.config_hash != base.config_hash
    # The gain table does not depend on the controller.
    assert said.table_key(said.cases[1]) == base.table_key(base.cases[1])
    d["cases"][1]["controller"] = "lqr"
    assert parse_config(d, "c.yaml").cases[1].controller_name == "lqr"


def test_golden_config_hash_is_unchanged():
    from sdre_cli.study.config import load_config

    cfg = load_config(ROOT / "configs" / "regression.yaml")
    meta = json.loads(pq.read_schema(GOLDEN / "runs.parquet").metadata[b"sdre"])
    assert meta["config_hash"] == cfg.config_hash


def test_unknown_controller_is_one_line():
    d = small_config()
    d["cases"][2]["controller"] = "pid"
    with pytest.raises(ConfigError) as exc:
        parse_config(d, "c.yaml")
    assert str(exc.value) == "c.yaml: cases[2].controller: must be one of sdre-table, lqr, sdre-online; got 'pid'"


def test_runs_record_their_controller(tmp_path):
    d = small_config(runs=1)
    d["cases"] = d["cases"][:2]
    d["montecarlo"]["levels"] = d["montecarlo"]["levels"][:1]
    d["cases"][1]["controller"] = "lqr"
    runs = run_study(parse_config(d, "c.yaml"), tmp_path / "s", jobs=1, say=lambda m: None)
    assert list(runs.columns) == list(RUN_COLUMNS)
    assert dict(zip(runs["case"], runs["controller"])) == {"case1": "sdre-table", "case2": "lqr"}
    # The LQR's constant gain gives another trajectory than the table's on the same weights.
    nominal = runs[runs["run"] == 0].set_index("case")
    assert set(runs["status"]) == {"ok"}
    assert nominal.loc["case2", "cost_J"] > 0
    _, meta = read_runs(tmp_path / "s")
    assert meta["schema_version"] == SCHEMA_VERSION == 6


def test_version_1_files_read_as_sdre_table(tmp_path):
    """A runs file as written before schema versions: no version key, no controller or newer columns."""
    table, meta = read_parquet(GOLDEN / "runs.parquet")
    old_columns = [c for c in table.column_names if c not in ("controller", *V3_COLUMNS)]
    meta = {k: v for k, v in meta.items() if k != "schema_version"}
    write_parquet(tmp_path / "runs.parquet", table.select(old_columns), meta)
    runs, meta = read_runs(tmp_path)
    assert "schema_version" not in meta
    assert list(runs.columns) == list(RUN_COLUMNS)
    assert set(runs["controller"]) == {"sdre-table"}
    # No clip before version 3: the command torque was the applied torque; nothing saturated.
    np.testing.assert_array_equal(runs["max_command_torque_Nm"], runs["max_torque_Nm"])
    assert (runs["saturated_fraction"] == 0).all() and runs["off_grid_fraction"].isna().all()


def test_unknown_schema_version_is_refused_by_name(tmp_path):
    table, meta = read_parquet(GOLDEN / "runs.parquet")
    write_parquet(tmp_path / "runs.parquet", table, {**meta, "schema_version": 7})
    (tmp_path / "trajectories").mkdir()
    with pytest.raises(StorageError, match=r"schema version 7 is not one this sdre reads \(1, 2, 3, 4, 5, 6\)"):
        read_runs(tmp_path)


def _square(x):
    return x * x


@pytest.mark.parametrize("make", [SerialExecutor, lambda: LokyExecutor(2)])
def test_executors_map_every_item_once(make):
    with make() as ex:
        got = sorted(ex.map_unordered(_square, iter(range(50))))
        assert got == [k * k for k in range(50)]
        assert map_ordered(ex, _square, range(7)) == [0, 1, 4, 9, 16, 25, 36]


def test_executor_draws_items_lazily():
    drawn = []

    def items():
        for k in range(10**9):  # far more than could be listed
            drawn.append(k)
            yield k

    with LokyExecutor(2) as ex:
        for _ in zip(range(5), ex.map_unordered(_square, items())):
            pass
    assert len(drawn) <= 5 + 2 * 2  # at most two tasks in flight per worker beyond those consumed


def test_readme_notebook_example_runs(tmp_path):
    """The README's Python example, run as a user would (its paths point into tmp_path)."""
    text = (ROOT / "README.md").read_text()
    block = re.search(r"```python\n(# notebook\n.*?)```", text, re.S)
    assert block, "README lost its notebook example"
    d = yaml.safe_load(PAPER.read_text())
    d["simulation"].update(horizon_s=300.0, output_step_s=10.0)
    d["montecarlo"]["runs"] = 3
    (tmp_path / "configs").mkdir()
    (tmp_path / "configs" / "paper.yaml").write_text(yaml.safe_dump(d))
    script = tmp_path / "example.py"
    script.write_text(block.group(1) + "\nprint('ROWS', len(runs), 'SAMPLES', len(traj))\n")
    r = subprocess.run([sys.executable, str(script)], cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    assert "ROWS 32 SAMPLES 31" in r.stdout  # 4 cases x 2 levels x 4 runs; 31 samples of run 0
    study = open_study(tmp_path / "results" / "paper")
    assert np.isclose(study.trajectories("case2", "10pct", runs=[0])["t"].max(), 300.0)
    assert isinstance(study.dataset.to_table(), pa.Table)


def test_cold_cache_is_detected_and_announced(tmp_path, monkeypatch):
    import os

    from typer.testing import CliRunner

    import sdre_cli.core
    from sdre_cli.cli import app

    probe = [sys.executable, "-c", "from sdre_cli.core import kernel_is_cached; print(kernel_is_cached())"]
    empty = subprocess.run(probe, capture_output=True, text=True, env={**os.environ, "NUMBA_CACHE_DIR": str(tmp_path)})
    assert empty.stdout.strip() == "False"
    monkeypatch.setattr(sdre_cli.core, "kernel_is_cached", lambda: False)
    d = small_config()
    d["cases"] = d["cases"][:1]
    cfg = tmp_path / "c.yaml"
    cfg.write_text(yaml.safe_dump(d))
    r = CliRunner().invoke(app, ["simulate", str(cfg)])
    assert r.exit_code == 0, r.output
    assert "compiling the simulation kernel (once per machine; about" in r.output
    assert "compiled the simulation kernel in" in r.output
