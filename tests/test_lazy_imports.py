"""Start-up: what a command does not use, it does not import.

Each check runs in a fresh interpreter and inspects its ``sys.modules`` (no timing: the figures
are ``benchmarks/bench_startup.py``'s).
"""

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "configs" / "paper.yaml"

HEAVY = ("numba", "pandas", "matplotlib", "dask", "distributed", "control", "rich", "pyarrow.dataset", "scipy.linalg")


def loaded_after(code: str, cwd: Path = ROOT) -> tuple[dict[str, bool], subprocess.CompletedProcess]:
    """Which of :data:`HEAVY` a fresh interpreter has imported after running ``code``."""
    probe = f"{code}\nimport json, sys\nprint(json.dumps({{m: m in sys.modules for m in {HEAVY!r}}}))"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    run = subprocess.run([sys.executable, "-c", probe], cwd=cwd, env=env, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    return json.loads(run.stdout.strip().splitlines()[-1]), run


def test_config_module_imports_no_numba_nor_the_engine():
    loaded, _ = loaded_after(
        "import sys, sdre_cli.study.config\n"
        "assert not [m for m in sys.modules if m.startswith(('sdre_cli.core', 'sdre_cli.study.simulate'))]"
    )
    assert not any(loaded.values()), loaded


def test_loading_a_config_imports_no_engine():
    # The controller names come from study/registry.py: checking them needs no simulation module.
    loaded, run = loaded_after(
        f"import sys\nfrom sdre_cli.study.config import load_config\ncfg = load_config({str(PAPER)!r})\n"
        "assert 'sdre_cli.study.simulate' not in sys.modules and 'sdre_cli.core.engine' not in sys.modules\n"
        "print([c.name for c in cfg.cases])"
    )
    assert "['case1', 'case2', 'case3', 'case4']" in run.stdout
    assert not loaded["pandas"] and not loaded["matplotlib"] and not loaded["rich"]


def test_pipeline_imports_no_pandas():
    loaded, _ = loaded_after("import sdre_cli.pipeline")
    assert loaded["numba"]  # the engine's home; its import is cheap next to pandas' or scipy's
    assert not loaded["pandas"] and not loaded["pyarrow.dataset"] and not loaded["scipy.linalg"], loaded
    assert not loaded["matplotlib"] and not loaded["dask"] and not loaded["rich"]


def test_simulate_imports_no_dataframe_plot_or_cluster_library(tmp_path):
    # The command itself, in an empty directory (no stored tables: it solves them); app() rather than
    # main(), which ends with os._exit before the probe could print.
    loaded, run = loaded_after(
        f"import sys\nsys.argv = ['sdre', 'simulate', {str(PAPER)!r}]\nfrom sdre_cli.cli import app\n"
        "try:\n    app()\nexcept SystemExit as exc:\n    assert not exc.code, exc.code",
        cwd=tmp_path,
    )
    lines = [ln.split() for ln in run.stdout.splitlines()]
    assert [ln[0] for ln in lines if len(ln) > 1 and ln[1] == "sdre-table"] == ["case1", "case2", "case3", "case4"]
    for name in ("pandas", "matplotlib", "dask", "distributed", "control", "rich", "pyarrow.dataset", "scipy.linalg"):
        assert not loaded[name], name  # scipy.linalg: the tables' batched solve is numpy's; numba's LAPACK below
    assert not list(tmp_path.iterdir())  # simulate writes nothing


def test_numba_lapack_calls_load_scipys_bindings_but_not_scipy_linalg():
    """Numba's compiled LAPACK calls need only scipy's two Cython binding modules (sdre_cli.core.lapack):
    the whole scipy.linalg package is not imported for them; imported later, it is whole."""
    loaded, run = loaded_after(
        "import sys, numpy as np\n"
        "from sdre_cli.core.inertia import inertia_problem\n"
        "from sdre_cli.core.engine import make_plant\n"
        "assert inertia_problem(np.diag([1.0, 2.0, 2.5])) is None\n"
        "make_plant(np.diag([1.0, 2.0, 2.5]), 0.001)\n"
        "print('linalg before:', 'scipy.linalg' in sys.modules)\n"
        "import scipy.linalg\n"
        "assert scipy.linalg.cython_lapack is sys.modules['scipy.linalg.cython_lapack']\n"
        "assert scipy.linalg.cython_blas is sys.modules['scipy.linalg.cython_blas']\n"
        "assert np.allclose(scipy.linalg.solve(np.eye(2) * 2.0, np.ones(2)), 0.5)\n"
    )
    assert "linalg before: False" in run.stdout, run.stdout


def test_worstcase_module_imports_no_dataframe_or_optimiser():
    # The CLI checks --metric and --budget with it before the workers start: pandas, scipy.optimize
    # and scipy.stats (about 1.2 s of CPU) load when the search runs.
    loaded, _ = loaded_after(
        "import sys, sdre_cli.study.worstcase\n"
        "assert not [m for m in ('scipy.optimize', 'scipy.stats') if m in sys.modules]"
    )
    assert not loaded["pandas"] and not loaded["control"] and not loaded["matplotlib"], loaded


def test_simulate_imports_neither_pydantic_nor_pyarrow(tmp_path):
    # pydantic: typer's coercion of plain values is done without it (sdre_cli.console_values); pyarrow (and
    # the storage layer): only stored tables to read need it (sdre_cli.pipeline_nominal), and in an empty
    # directory there are none. Together about 0.2 s of a warm simulate's 1 s.
    loaded, _ = loaded_after(
        f"import sys\nsys.argv = ['sdre', 'simulate', {str(PAPER)!r}]\nfrom sdre_cli.cli import app\n"
        "try:\n    app()\nexcept SystemExit as exc:\n    assert not exc.code, exc.code\n"
        "assert 'pydantic' not in sys.modules and 'pyarrow' not in sys.modules, "
        "[m for m in sys.modules if m.startswith(('pydantic', 'pyarrow'))]",
        cwd=tmp_path,
    )


def test_a_batch_trajectory_part_is_written_without_pandas(tmp_path):
    """A run thread writes its batch's trajectory part without pyarrow's conversion, whose first call
    imports pandas (a study on threads loads pandas beside the runs: the run thread would wait for that
    import); the part holds the arrays as they were, with their units."""
    _, run = loaded_after(
        "import sys\n"
        "import numpy as np\n"
        "from pathlib import Path\n"
        "from sdre_cli.storage.staging import StudyStaging\n"
        "from sdre_cli.study.montecarlo import Task, TaskResult\n"
        f"staging = StudyStaging.open(Path({str(tmp_path / 's')!r}), {{'config_hash': 'h'}})\n"
        "rng = np.random.default_rng(1)\n"
        "cols = {'run': np.repeat(np.arange(3, dtype=np.int32), 4), 't': np.tile(np.arange(4.0), 3)}\n"
        "cols |= {f'{p}_{i}': rng.normal(size=12) for p in ('sigma', 'omega', 'tau') for i in (1, 2, 3)}\n"
        "task = Task('case1', 'sdre-table', '10pct', 0, 0, 3)\n"
        "[(tmp, final)] = staging.stage_trajectories(TaskResult(task, [], cols))\n"
        "print('pandas loaded by the write:', 'pandas' in sys.modules)\n"
        "import pyarrow.parquet as pq\n"
        "table = pq.read_table(tmp)\n"
        "assert final.name == 'part-00000.parquet' and table.column_names == list(cols)\n"
        "assert all(np.array_equal(table[c].to_numpy(), v) for c, v in cols.items())\n"
        "assert table.schema.field('omega_1').metadata[b'unit'] == b'rad/s'",
    )
    assert "pandas loaded by the write: False" in run.stdout


def test_a_study_imports_pandas_off_its_main_thread(tmp_path):
    """A study's process imports pandas (the runs table's) on a thread of its own while the runs compute,
    never on its main thread: there a Ctrl-C during the import of pandas' C extensions came back as an
    ImportError that pyarrow took for "no pandas" (the Ctrl-C lost, the study failing at its end)."""
    config = tmp_path / "small.yaml"
    config.write_text(
        "name: small\nspacecraft: {inertia_kg_m2: [[10, 0, 0], [0, 9, 0], [0, 0, 8]]}\n"
        "orbit: {altitude_km: 686}\ninitial_state: {sigma: [0.3, -0.3, -0.3], omega_deg_s: [0, 0, 0]}\n"
        "simulation: {horizon_s: 50, output_step_s: 5}\n"
        "breakpoints: {sigma: [-1, 0, 1], omega_deg_s: [-5, 0, 5]}\n"
        "cases: [{name: case1, q1: 0.1, q2: 1.0e-6, r: 1000}]\n"
        "requirements: {torque_limit_Nm: 0.02, settle_threshold_deg: 1, settling_time_max_s: 1000}\n"
        "montecarlo: {runs: 3, seed: 1, levels: [{name: 10pct, mode: principal, percent: 10, axis_angle_deg: 5}]}\n"
    )
    _, run = loaded_after(
        "import sys, threading\n"
        "first = []\n"
        "class Watch:\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name == 'pandas' and not first:\n"
        "            first.append(threading.current_thread().name)\n"
        "        return None\n"
        "sys.meta_path.insert(0, Watch())\n"
        "from pathlib import Path\n"
        "from sdre_cli.pipeline import run_study\n"
        "from sdre_cli.study.config import load_config\n"
        f"run_study(load_config({str(config)!r}), Path({str(tmp_path / 'out')!r}), jobs=1)\n"
        "print('pandas first imported on:', first)",
        cwd=tmp_path,
    )
    line = next(x for x in run.stdout.splitlines() if x.startswith("pandas first imported on:"))
    assert "MainThread" not in line and "sdre-import-pandas" in line, line
