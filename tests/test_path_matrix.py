"""The path-safety matrix: every command x every path-valued argument x every hostile target.

The commands and their path arguments are read from the CLI itself (the Typer app's parameter
list and each callback's type hints), so a new command or option is covered without anyone
remembering to add it: a command with a path argument but no entry in :data:`BASE` fails
:func:`test_every_path_argument_is_in_the_matrix`.

Each cell runs the command in this process (Typer's runner: milliseconds a cell) with the target
in place of that one argument and valid values for the others, in a fresh sandbox holding a
small study ``S`` and the user's files. It must either refuse in one line (exit 2, ``error: ...``)
leaving the sandbox byte for byte as it was, or succeed writing only where the rules of
:mod:`sdre_cli.storage.directory` allow: never a user's file, never the study's own files.
"""

from __future__ import annotations

import contextlib
import hashlib
import inspect
import os
import shutil
import signal
import stat
import subprocess
from pathlib import Path

import pytest
import typer
import yaml
from test_montecarlo import small_config
from typer.testing import CliRunner

from sdre_cli.cli import app
from sdre_cli.pipeline import run_study
from sdre_cli.pipeline_worstcase import run_worstcase, worstcase_scenarios
from sdre_cli.study.config import parse_config
from sdre_cli.study.executors import SerialExecutor

CASE, LEVEL = "case1", "10pct"


def _study_doc() -> dict:
    d = small_config(runs=2, step=5.0, horizon=50.0)
    d["name"] = "s"
    d["cases"] = d["cases"][:1]
    d["montecarlo"]["levels"] = d["montecarlo"]["levels"][:1]
    return d


BASE: dict[str, dict[str, object]] = {
    # command -> {parameter: value}: valid values for every argument of the command; paths are
    # names in the sandbox (S: the study, cfg.yaml: its config, new/...: fresh paths).
    "build-table": {"config": "cfg.yaml", "out": "new/tables-out"},
    "simulate": {"config": "cfg.yaml", "tables": "S"},
    "montecarlo": {"config": "cfg.yaml", "out": "new/study-out", "jobs": "1", "backend": "serial"},
    "rerun": {"study_dir": "S", "case": CASE, "level": LEVEL, "run": "1", "out": "new/run.parquet"},
    "report": {"study_dir": "S", "out": "new/report-out", "worstcase": "W"},
    "regress": {"golden": "new/golden-out", "config": "cfg.yaml", "update": True},
    "worstcase": {
        "config": "cfg.yaml",
        "metric": "final_angle_deg",
        "budget": "10",
        "jobs": "1",
        "backend": "serial",
        "out": "new/worstcase-out",
        "study": "S",
    },
}
"""A complete, valid invocation of every command that takes a path."""

USER_FILES = {
    "thesis.tex": b"five years of work",
    "docs/notes.txt": b"my notes",
    "copy/tables/table2.tex": b"\\begin{table}",
}
"""The user's own files in the sandbox: no cell may change or remove one."""

TARGETS = {
    "user file": "thesis.tex",
    "user directory": "docs",
    "user directory with a copied runs.parquet": "copy",
    "the study's runs.parquet": "S/runs.parquet",
    "a part file": f"S/trajectories/case={CASE}/controller=sdre-table/level={LEVEL}/part-00000.parquet",
    "a gain table": f"S/tables/{CASE}--sdre-table.parquet",
    "the study's marker": "S/.sdre.json",
    "the study's lock": "S/.sdre.lock",
    "a link to a user file": "link",
    "a FIFO": "fifo",
    "inside a read-only directory": "ro/new",
    "inside the study's data": "S/trajectories/x",
}


def path_parameters() -> list[tuple[str, str, str]]:
    """(command, parameter, flag or "" for a positional argument) of every path-valued argument."""
    group = typer.main.get_command(app)
    found = []
    for name, command in sorted(group.commands.items()):
        hints = inspect.signature(command.callback, eval_str=True).parameters
        for param in command.params:
            annotation = hints[param.name].annotation
            if annotation is Path or Path in getattr(annotation, "__args__", ()):
                flag = "" if param.param_type_name == "argument" else param.opts[0]
                found.append((name, param.name, flag))
    return found


def _argv(command: str, values: dict[str, object]) -> list[str]:
    group = typer.main.get_command(app)
    positional, options = [], []
    for param in group.commands[command].params:
        if param.name not in values:
            continue
        value = values[param.name]
        if param.param_type_name == "argument":
            positional.append(str(value))
        elif value is True:
            options.append(param.opts[0])
        else:
            options += [param.opts[0], str(value)]
    return [command, *positional, *options]


@pytest.fixture(scope="module")
def template(tmp_path_factory) -> Path:
    """The sandbox every cell starts from: the study S, its config, the user's files."""
    box = tmp_path_factory.mktemp("box") / "box"
    box.mkdir()
    doc = _study_doc()
    (box / "cfg.yaml").write_text(yaml.safe_dump(doc))
    cfg = parse_config(doc, "cfg.yaml")
    run_study(cfg, box / "S", jobs=1)
    # The study's worst cases (report --worstcase W), of one scenario: a small search.
    run_worstcase(cfg, box / "W", "final_angle_deg", worstcase_scenarios(cfg, CASE, None, LEVEL), 10, SerialExecutor())
    for rel, data in USER_FILES.items():
        (box / rel).parent.mkdir(parents=True, exist_ok=True)
        (box / rel).write_bytes(data)
    shutil.copyfile(box / "S" / "runs.parquet", box / "copy" / "runs.parquet")
    (box / "ro").mkdir()
    (box / "ro" / "keep.txt").write_text("read only")
    return box


@contextlib.contextmanager
def sandbox(template: Path, where: Path):
    """A fresh copy of the template, with the link, the FIFO and the read-only directory made."""
    box = where / "box"
    shutil.copytree(template, box, symlinks=True)
    (box / "link").symlink_to(box / "thesis.tex")
    os.mkfifo(box / "fifo")
    ro = box / "ro"
    immutable = subprocess.run(["chattr", "+i", str(ro)], capture_output=True).returncode == 0
    if not immutable:
        ro.chmod(0o555)
    try:
        yield box
    finally:
        if immutable:
            subprocess.run(["chattr", "-i", str(ro)], check=True)
        ro.chmod(0o755)


def _snapshot(root: Path) -> dict[str, str]:
    """Every entry below ``root``: a file's SHA-256, a link's target, a directory or FIFO's kind."""
    out = {}
    for p in sorted(root.rglob("*")):
        rel = str(p.relative_to(root))
        mode = p.lstat().st_mode
        if stat.S_ISLNK(mode):
            out[rel] = f"link -> {os.readlink(p)}"
        elif stat.S_ISREG(mode):
            out[rel] = hashlib.sha256(p.read_bytes()).hexdigest()
        else:
            out[rel] = "dir" if stat.S_ISDIR(mode) else "special"
    return out


class CellTimeout(Exception):
    pass


def _invoke(argv: list[str], cwd: Path):
    def alarm(signum, frame):
        raise CellTimeout(f"sdre {' '.join(argv)} still running after 60 s (blocked?)")

    old_handler = signal.signal(signal.SIGALRM, alarm)
    old_cwd = os.getcwd()
    os.chdir(cwd)
    signal.alarm(60)
    try:
        return CliRunner().invoke(app, argv, catch_exceptions=False)
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old_handler)
        os.chdir(old_cwd)


SDRE_NAMES = (".sdre.json", ".sdre.lock", "runs.parquet", "index.html")


def _allowed_new(rel: str) -> bool:
    """A new entry in a place that is not the study: only what sdre writes (results, markers, locks,
    tables, trajectory parts, report files) under a directory the cell created or owns."""
    parts = Path(rel).parts
    return parts[0] in ("new", "copy", "docs") or parts[-1] in SDRE_NAMES


CELLS = [(c, p, f, t) for c, p, f in path_parameters() for t in TARGETS]


@pytest.mark.parametrize("command, param, flag, target", CELLS, ids=[f"{c}-{p}-{t}" for c, p, _, t in CELLS])
def test_cell(template, tmp_path, command, param, flag, target):
    with sandbox(template, tmp_path) as box:
        before = _snapshot(box)
        argv = _argv(command, {**BASE[command], param: TARGETS[target]})
        result = _invoke(argv, box)
        after = _snapshot(box)
    where = f"sdre {' '.join(argv)} ({target})"
    assert result.exit_code in (0, 2), f"{where}: exit {result.exit_code}\n{result.output}"
    if result.exit_code == 2:
        lines = result.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: "), f"{where}: {result.stderr}"
        assert after == before, f"{where}: refused, but changed {_changes(before, after)}"
        return
    changes = _changes(before, after)
    for rel in USER_FILES:
        assert after.get(rel) == before[rel], f"{where}: touched the user's {rel}"
    touched_study = [c for c in changes if c.startswith("S/") and c != "S/.sdre.lock"]
    assert not touched_study, f"{where}: changed the study's own files {touched_study}"
    assert all(_allowed_new(c) for c in changes), f"{where}: wrote outside the rules: {changes}"


def _changes(before: dict, after: dict) -> list[str]:
    return sorted(k for k in set(before) | set(after) if before.get(k) != after.get(k))


def test_every_path_argument_is_in_the_matrix():
    params = path_parameters()
    assert len(params) >= 16  # build-table, simulate, montecarlo, rerun, regress: two each; worstcase, report three
    missing = [(c, p) for c, p, _ in params if c not in BASE or p not in BASE[c]]
    assert not missing, f"add these to BASE (a valid invocation) so the matrix covers them: {missing}"


@pytest.mark.parametrize("command", ["build-table", "montecarlo", "rerun", "report", "regress", "worstcase"])
def test_the_writers_refuse_every_hostile_out(template, tmp_path, command):
    """Where a command writes (its --out, or --golden for regress --update), every target of the
    matrix is refused: none is new, and none is sdre's own for that purpose, except a user
    directory holding a copied runs.parquet, which older sdre results look like, for build-table."""
    param = "golden" if command == "regress" else "out"
    accepted = []
    for target, rel in TARGETS.items():
        with sandbox(template, tmp_path / target.replace(" ", "_")) as box:
            argv = _argv(command, {**BASE[command], param: rel})
            if _invoke(argv, box).exit_code == 0:
                accepted.append(target)
    expected = ["user directory with a copied runs.parquet"] if command == "build-table" else []
    assert accepted == expected
