"""The test command (README, first lines) and CI (.ci/run): one command, and it leaves the main install alone.

Basilisk's pins would downgrade the tool's dependencies, so the main environment gets no ``validate``
extra and its run deselects the Basilisk tests; ``nox -s basilisk`` runs them in a venv of its own,
where, under ``CI=true``, a missing bsk is a failure (issue #20).
"""

import os
import re
import shlex
import subprocess
import sys

from conftest import ROOT


def _readme_test_command() -> str:
    block = re.search(r"```bash\n(.*?)```", (ROOT / "README.md").read_text(), re.S)
    lines = block.group(1).strip().splitlines()
    assert len(lines) == 2, "the README opens with two commands: the study, then the tests"
    return lines[1]


def _steps(command: str) -> list[list[str]]:
    steps, step = [], []
    for word in shlex.split(command):
        if word == "&&":
            steps.append(step)
            step = []
        else:
            step.append(word)
    return [*steps, step]


XDIST_OPTIONS = ("-n", "--dist")
"""pytest-xdist's options of the test command: they say where the tests run, not which."""


def _selection(args: list[str]) -> list[str]:
    """A pytest command's arguments without :data:`XDIST_OPTIONS` and their values (pytest-xdist
    reports no deselected count)."""
    kept, skip = [], False
    for word in args:
        if skip:
            skip = False
        elif word in XDIST_OPTIONS:
            skip = True
        elif not word.startswith(tuple(o + "=" for o in XDIST_OPTIONS)):
            kept.append(word)
    return kept


def _pytest(args: list[str], tmp_path) -> subprocess.CompletedProcess:
    """``python -m pytest ARGS`` from the checkout, under ``CI=true``, with Basilisk made unimportable."""
    blocked = tmp_path / "Basilisk"
    blocked.mkdir()
    (blocked / "__init__.py").write_text("raise ImportError('Basilisk blocked by tests/test_ci.py')\n")
    env = dict(os.environ, CI="true", PYTHONPATH=os.pathsep.join([str(tmp_path), os.environ.get("PYTHONPATH", "")]))
    return subprocess.run(
        [sys.executable, "-m", "pytest", "-p", "no:cacheprovider", *args],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_ci_runs_exactly_the_readme_test_command():
    ci = (ROOT / ".ci" / "run").read_text().splitlines()
    assert ci[ci.index("# The README's test command:") + 1] == _readme_test_command()


def test_main_environment_gets_no_validate_extra_and_deselects_basilisk_even_under_ci(tmp_path):
    install, main_run, session = _steps(_readme_test_command())
    assert install[:3] == ["pip", "install", "-e"] and "validate" not in install[3]
    assert session == ["nox", "-s", "basilisk"]
    assert main_run[:3] == ["python", "-m", "pytest"]
    # The main run's own selection, on the Basilisk tests, with bsk missing and CI=true: nothing runs, nothing fails.
    assert _selection(main_run[3:]) == ["-m", "not basilisk"]
    done = _pytest([*_selection(main_run[3:]), "tests/test_basilisk.py"], tmp_path)
    assert done.returncode == 5, done.stdout + done.stderr  # pytest's "no tests collected"
    assert re.search(r"\b5 deselected\b", done.stdout), done.stdout


def test_basilisk_session_selection_fails_without_basilisk_under_ci(tmp_path):
    done = _pytest(["-m", "basilisk", "tests/test_basilisk.py", "-k", "differ_from_nominal"], tmp_path)
    assert done.returncode == 1, done.stdout + done.stderr
    assert "CI=true and Basilisk (bsk) is not installed" in done.stdout
    assert re.search(r"\b1 failed\b", done.stdout), done.stdout
