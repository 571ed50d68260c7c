"""The command line's own failures are one line too: parse errors, a closed stdout, a broken pipe."""

import os
import subprocess
import sys

import pyarrow.parquet as pq
import pytest
import yaml
from conftest import PAPER
from typer.testing import CliRunner

from sdre_cli.cli import EXIT_OUTPUT_GONE, app

runner = CliRunner()


def _tiny(tmp_path, name="tiny"):
    """One case, one level, 2 perturbed runs of 50 s: a study in a few seconds."""
    d = yaml.safe_load(PAPER.read_text())
    d["name"] = name
    d["simulation"].update(horizon_s=50, output_step_s=5)
    d["cases"] = d["cases"][:1]
    d["montecarlo"].update(runs=2, batch_size=4)
    d["montecarlo"]["levels"] = d["montecarlo"]["levels"][:1]
    p = tmp_path / f"{name}.yaml"
    p.write_text(yaml.safe_dump(d, sort_keys=False))
    return p


def _sdre(*args, **kw):
    return subprocess.run([sys.executable, "-m", "sdre_cli.cli", *map(str, args)], text=True, **kw)


def _one_error_line(stderr: str, *parts: str) -> str:
    lines = stderr.strip().splitlines()
    assert len(lines) == 1, stderr
    line = lines[0]
    assert line.startswith("error: "), line
    assert "Traceback" not in stderr and "╭" not in stderr
    for part in parts:
        assert part in line, (part, line)
    return line


@pytest.mark.parametrize(
    "args,parts",
    [
        (["rerun", "S", "--case", "c", "--level", "l", "--run", "abc"], ["error: --run: ", "'sdre rerun --help'"]),
        (["montecarlo", "c.yaml", "--runs", "1.5"], ["error: --runs: "]),
        (["montecarlo", "c.yaml", "--jobs", "many"], ["error: --jobs: "]),
        (["simulate", "c.yaml", "--bogus"], ["error: --bogus: no such option"]),
        (["simulate", "c.yaml", "--tabels", "x"], ["error: --tabels: no such option; did you mean --tables?"]),
        (["simulate"], ["error: CONFIG: missing"]),
        (["report"], ["error: DIR: missing"]),
        (["rerun", "S", "--case", "c", "--run", "1"], ["error: --level: missing"]),
        (["simulate", "a.yaml", "b.yaml"], ["error: ", "b.yaml"]),
        (["nonsense"], ["error: ", "nonsense", "'sdre --help'"]),
        (["--nonsense"], ["error: --nonsense: no such option"]),
    ],
    ids=lambda v: "_".join(v)[:40] if isinstance(v, list) and v and v[0] != "error: " else None,
)
def test_parse_errors_are_one_line_exit_2(tmp_path, args, parts):
    r = runner.invoke(app, args, prog_name="sdre")
    assert r.exit_code == 2, (r.exit_code, r.output)
    _one_error_line(r.stderr, *parts)
    assert r.stdout == ""


def test_parse_error_through_the_console_entry(tmp_path):
    r = _sdre("montecarlo", "c.yaml", "--runs", "1.5", capture_output=True, cwd=tmp_path)
    assert r.returncode == 2, r.stderr
    _one_error_line(r.stderr, "--runs")
    assert list(tmp_path.iterdir()) == []


def test_help_and_no_args_still_work():
    r = runner.invoke(app, ["--help"], prog_name="sdre")
    assert r.exit_code == 0 and "montecarlo" in r.stdout and "Usage" in r.stdout
    r = runner.invoke(app, ["simulate", "--help"], prog_name="sdre")
    assert r.exit_code == 0 and "Usage: sdre simulate" in r.stdout
    r = runner.invoke(app, [], prog_name="sdre")
    assert r.exit_code == 2 and "Usage" in r.stdout and "error" not in r.output


def _no_stdout():
    os.close(1)


def test_closed_stdout_and_broken_pipe_end_quietly(tmp_path):
    """``montecarlo >&-``: the study is whole, then 141 and no error line; ``simulate`` the same
    with stdout closed and with a pipe whose reader has gone."""
    config, study = _tiny(tmp_path), tmp_path / "S"
    r = _sdre(
        "montecarlo", config, "--out", study, "--backend", "serial",
        stderr=subprocess.PIPE, preexec_fn=_no_stdout, timeout=300,
    )  # fmt: skip
    assert r.returncode == EXIT_OUTPUT_GONE == 141, r.stderr
    assert "error" not in r.stderr and "Traceback" not in r.stderr, r.stderr
    runs = pq.read_table(study / "runs.parquet")
    assert runs.num_rows == 3 and sorted(runs.column("run").to_pylist()) == [0, 1, 2]
    assert not (study / ".study-staging").exists()

    r = _sdre("simulate", config, "--tables", study, stderr=subprocess.PIPE, preexec_fn=_no_stdout, timeout=300)
    assert r.returncode == 141, r.stderr
    assert "error" not in r.stderr and "Traceback" not in r.stderr, r.stderr

    proc = subprocess.Popen(
        [sys.executable, "-m", "sdre_cli.cli", "simulate", str(config), "--tables", str(study)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    proc.stdout.close()  # the reader goes away before anything is printed
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 141, err
    assert "error" not in err and "Traceback" not in err and "Broken pipe" not in err, err


def test_help_into_a_closed_pipe():
    proc = subprocess.Popen(
        [sys.executable, "-m", "sdre_cli.cli", "montecarlo", "--help"], stdout=subprocess.PIPE, stderr=subprocess.PIPE
    )
    proc.stdout.close()
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 141 and err == b"", err


# ---------------------------------------------------------------- help


def _help(*command: str) -> str:
    r = runner.invoke(app, [*command, "--help"], prog_name="sdre", env={"COLUMNS": "300", "NO_COLOR": "1"})
    assert r.exit_code == 0, r.output
    return r.stdout


@pytest.mark.parametrize(
    "command,usage,shown",
    [
        ("build-table", "sdre build-table [OPTIONS] CONFIG", ["--out", "DIR", "[default: (results/<study name>)]"]),
        (
            "simulate",
            "sdre simulate [OPTIONS] CONFIG",
            ["--tables", "[default: (results/<study name>)]", "case x controller"],
        ),
        (
            "montecarlo",
            "sdre montecarlo [OPTIONS] CONFIG",
            [
                "[default: (results/<study name>)]",
                "[default: (all usable cores)]",
                "serial|threads|loky|dask",
                "[default: (loky, or threads for a study of a few seconds)]",
                "all|none|N",
                "ADDR",
            ],
        ),
        ("rerun", "sdre rerun [OPTIONS] DIR", ["--case", " C ", " L ", " K ", "FILE"]),
        ("report", "sdre report [OPTIONS] DIR", ["OUTDIR", "[default: (DIR/report)]"]),
        ("regress", "sdre regress [OPTIONS]", ["[default: 40]", "[default: (results/golden here"]),
    ],
)
def test_help_shows_defaults_and_metavars(command, usage, shown):
    text = _help(command)
    assert usage in text, text
    for part in shown:
        assert part in text, (part, text)
    assert "<bool>" not in text and "{" not in text.split("Usage")[1].splitlines()[0]
    # Every "[default" that typer writes closes; none is eaten, leaving "directory ." behind.
    assert " ." not in text.replace("...", ""), text


def test_root_help_and_version():
    from sdre_cli import __version__

    text = _help()
    assert "--version" in text and "<bool>" not in text
    r = runner.invoke(app, ["--version"], prog_name="sdre")
    assert r.exit_code == 0 and r.stdout == f"sdre {__version__}\n"


def test_unknown_case_lists_the_cases(paper_cfg):
    from sdre_cli.errors import ConfigError

    with pytest.raises(ConfigError) as exc:
        paper_cfg.case("case9")
    assert str(exc.value).endswith("no case named 'case9'; known: case1, case2, case3, case4"), exc.value


# ---------------------------------------------------------------- validation before any progress


@pytest.fixture
def cold_kernel(monkeypatch):
    """As on a fresh machine: the commands would print "compiling the simulation kernel..." next."""
    import sdre_cli.core

    monkeypatch.setattr(sdre_cli.core, "kernel_is_cached", lambda: False)


def _refusals(tmp_path):
    config = _tiny(tmp_path)
    user = tmp_path / "user"
    user.mkdir()
    (user / "notes.txt").write_text("mine")
    a_file = tmp_path / "file"
    a_file.write_text("x")
    return [
        (["montecarlo", config, "--out", user, "--jobs", "999"], "not a directory sdre wrote"),
        (["montecarlo", config, "--out", a_file, "--scheduler", "tcp://127.0.0.1:1", "--jobs", "2"], str(a_file)),
        (["montecarlo", config, "--out", tmp_path / "new", "--resume"], "--resume: no killed study to resume here"),
        (["montecarlo", config, "--out", tmp_path / "new", "--runs", str(2**40)], "--runs"),
        (["simulate", config, "--tables", a_file], "--tables: "),
        (["simulate", config, "--tables", tmp_path / "absent"], "no such directory"),
        (["build-table", config, "--out", user], "not a directory sdre wrote"),
        (["build-table", config, "--out", a_file], str(a_file)),
    ]


def test_refusals_come_before_any_progress_or_compile_line(tmp_path, cold_kernel):
    for args, part in _refusals(tmp_path):
        r = runner.invoke(app, [str(a) for a in args], prog_name="sdre")
        assert r.exit_code == 2, (args, r.output)
        _one_error_line(r.stderr, part)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file", "tiny.yaml", "user"]
    assert [p.name for p in (tmp_path / "user").iterdir()] == ["notes.txt"]
