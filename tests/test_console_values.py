"""The command-line values converted without pydantic (sdre_cli.console_values) are those typer's own
coercion gives, value for value and error for error; and a command's start-up imports no pydantic."""

import os
import subprocess
import sys
from pathlib import Path

import pytest
import typer.core
from typer.main import get_command

from sdre_cli.cli import app
from sdre_cli.console_values import _PlainCoercion

ROOT = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.skipif(
    not hasattr(typer.core, "_TyperParameter"), reason="this typer parses with click's types (no pydantic)"
)

VALUES = [
    None,
    "",
    "0",
    "7",
    "0007",
    "12345678901234567890123",
    "-3",
    "+3",
    " 4",
    "4 ",
    "2.0",
    "1e3",
    "x",
    "٣",
    "²",
    "true",
    "no",
    "results/paper",
    ".",
    "-",
    "~/x",
    "a b",
    3,
    0,
    2.5,
    60.0,
    True,
    False,
    Path("p"),
]


def _params():
    cli = get_command(app)
    for name, cmd in cli.commands.items():
        ctx = typer.Context(cmd, info_name=name)
        for p in [*cmd.params, cmd.get_help_option(ctx)]:
            if p is not None and isinstance(p._runtime_param, _PlainCoercion):
                yield name, p, ctx


def _outcome(runtime, value, param, ctx):
    try:
        out = runtime.coerce(value, param=param, ctx=ctx)
        return ("ok", type(out), out)
    except Exception as exc:  # the error a user sees: its type and message
        return ("error", type(exc), str(getattr(exc, "message", exc)))


def test_every_plain_parameter_converts_as_typer_does(tmp_path, monkeypatch):
    from typer._coercion import build_runtime_param

    monkeypatch.chdir(tmp_path)
    (tmp_path / "results").mkdir()
    (tmp_path / "results" / "paper").write_text("")
    params = list(_params())
    assert len(params) > 30  # every command's paths, names, counts and --help
    kinds = set()
    for name, p, ctx in params:
        own = build_runtime_param(p.type_descriptor)
        kinds.add(p._runtime_param._base)
        for value in VALUES:
            fast = _outcome(p._runtime_param, value, p, ctx)
            assert fast == _outcome(own, value, p, ctx), (name, p.name, value)
    assert kinds == {Path, str, int, float, bool}


def test_a_command_imports_no_pydantic(tmp_path):
    code = (
        "import sys\nfrom sdre_cli.cli import app\n"
        f"try:\n    app(['montecarlo', {str(ROOT / 'configs' / 'paper.yaml')!r}, '--jobs', '2', '--runs', '3', "
        "'--trajectories', 'none', '--scheduler-wait', '60', '--dry-run'])\n"
        "except SystemExit as exc:\n    assert not exc.code, exc.code\n"
        "print('pydantic' in sys.modules)"
    )
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    run = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    # --scheduler-wait 60 is a text to convert to a float: pydantic's job, imported for it alone.
    assert run.stdout.split()[-1] == "True"
    run = subprocess.run(
        [sys.executable, "-c", code.replace(", '--scheduler-wait', '60'", "")],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
    )
    assert run.returncode == 0, run.stderr
    assert run.stdout.split()[-1] == "False"
