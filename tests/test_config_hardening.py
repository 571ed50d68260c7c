"""Hostile configs get one short line, never a traceback, a hang or a file written.

Covers the limits of :mod:`sdre_cli.study.config` (safe names, file size, UTF-8,
YAML alias bombs, nesting, duplicate keys, huge numbers, physical bounds) and
the resource estimates of :mod:`sdre_cli.study.resources`.
"""

import re
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import PAPER
from typer.testing import CliRunner

from sdre_cli.cli import app
from sdre_cli.errors import ConfigError, SdreError
from sdre_cli.study import resources
from sdre_cli.study.config import (
    MAX_CONFIG_BYTES,
    Simulation,
    load_config,
    parse_config,
    short_repr,
    with_runs,
)
from sdre_cli.study.resources import (
    ResourceError,
    StudyEstimate,
    capped_jobs,
    check_resources,
    estimate_study,
    format_bytes,
)

runner = CliRunner()
GiB = 2**30


def _id(value) -> str:
    """Short test ids for long parameters."""
    return re.sub(r"\W+", "_", repr(value))[:24] if isinstance(value, str) else None


def _paper() -> dict:
    return yaml.safe_load(PAPER.read_text())


def _write(tmp_path: Path, content, name: str = "c.yaml") -> Path:
    p = tmp_path / name
    if isinstance(content, dict):
        content = yaml.safe_dump(content, sort_keys=False)
    if isinstance(content, str):
        content = content.encode()
    p.write_bytes(content)
    return p


def _set_line(key: str, value: str) -> str:
    """paper.yaml's text with the first ``key:`` line's value replaced."""
    text = PAPER.read_text()
    new, n = re.subn(rf"^(\s*){key}:.*$", lambda m: f"{m.group(1)}{key}: {value}", text, count=1, flags=re.M)
    assert n == 1, key
    return new


def _one_line(msg: str, *parts: str) -> None:
    assert "\n" not in msg, msg
    assert len(msg) < 300, (len(msg), msg[:400])
    for part in parts:
        assert part in msg, (part, msg)


def _load_error(path: Path, *parts: str) -> str:
    with pytest.raises(ConfigError) as exc:
        load_config(path)
    _one_line(str(exc.value), *parts)
    return str(exc.value)


def _parse_error(data: dict, *parts: str) -> str:
    with pytest.raises(ConfigError) as exc:
        parse_config(data, "x.yaml")
    _one_line(str(exc.value), *parts)
    return str(exc.value)


def _cli_refuses(tmp_path: Path, config: Path, *parts: str) -> None:
    """``sdre build-table CONFIG --out DIR``: exit 2, one ``error:`` line, nothing created."""
    out = tmp_path / "out"
    before = sorted(tmp_path.rglob("*"))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a numpy RuntimeWarning would be printed before the error line
        r = runner.invoke(app, ["build-table", str(config), "--out", str(out)])
    assert r.exit_code == 2, (r.exit_code, r.output, r.exception)
    err = r.stderr
    assert err.startswith("error: "), err
    assert "Traceback" not in r.output
    _one_line(err.strip(), *parts)
    assert not out.exists()
    assert sorted(tmp_path.rglob("*")) == before


# ---------------------------------------------------------------- safe names


@pytest.mark.parametrize(
    "name",
    ["..", ".", "a" * 101, "a" * 300, "ñame", "名前", "a/b", "a\\b", "a b", "", " ", "a\nb", "x\x00"],
    ids=_id,
)
@pytest.mark.parametrize(
    "where,path",
    [
        (lambda d, v: d.update(name=v), "name"),
        (lambda d, v: d["cases"][1].update(name=v), "cases[1].name"),
        (lambda d, v: d["montecarlo"]["levels"][1].update(name=v), "montecarlo.levels[1].name"),
    ],
)
def test_unsafe_names_are_refused(name, where, path):
    d = _paper()
    where(d, name)
    _parse_error(d, f"x.yaml: {path}: must be")


@pytest.mark.parametrize("name", ["a", "A-b_c.d", "x" * 100, "..a", "a..", "10pct"])
def test_safe_names_load(name):
    d = _paper()
    d["name"] = name
    d["cases"][0]["name"] = name
    assert parse_config(d, "x.yaml").name == name


def test_case_names_must_differ_in_more_than_case():
    d = _paper()
    d["cases"][2]["name"] = "CASE1"
    _parse_error(d, "cases[2].name:", "only in letter case")


def test_dotdot_name_writes_nothing_in_the_working_directory(tmp_path, monkeypatch):
    # Without --out the study directory is results/<name>: '..' would be the working directory.
    cfg = _write(tmp_path, _set_line("name", '".."'))
    monkeypatch.chdir(tmp_path)
    r = runner.invoke(app, ["build-table", str(cfg)])
    assert r.exit_code == 2 and r.stderr.startswith("error: ")
    _one_line(r.stderr.strip(), "name: must be 1 to 100 ASCII")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.yaml"]


def test_long_name_is_refused_by_the_cli(tmp_path):
    _cli_refuses(tmp_path, _write(tmp_path, _set_line("name", "a" * 300)), "name: must be 1 to 100")


# ---------------------------------------------------------------- the file


def test_file_over_1_mb_is_refused_before_parsing(tmp_path):
    text = PAPER.read_text()
    big = text + "#" * (MAX_CONFIG_BYTES - len(text.encode())) + "\n"
    _load_error(_write(tmp_path, big), "larger than 1_000_000 bytes")
    # A file just within the limit loads.
    ok = text + "#" * (MAX_CONFIG_BYTES - len(text.encode()) - 1) + "\n"
    assert len(ok.encode()) == MAX_CONFIG_BYTES
    assert load_config(_write(tmp_path, ok, "ok.yaml")).name == "paper"


@pytest.mark.skipif(not Path("/dev/zero").exists(), reason="needs /dev/zero")
def test_endless_file_is_refused(tmp_path):
    # An endless stream is not a regular file: refused before a byte is read, at once.
    t0 = time.perf_counter()
    _load_error(Path("/dev/zero"), "/dev/zero: config must be a regular file", "not a character device")
    assert time.perf_counter() - t0 < 1


def test_not_utf8(tmp_path):
    raw = PAPER.read_bytes().replace(b"name: paper", b"name: pa\xffper")
    _load_error(_write(tmp_path, raw), "c.yaml: not valid UTF-8 at line 4")
    _cli_refuses(tmp_path, tmp_path / "c.yaml", "not valid UTF-8")


def test_utf16_file(tmp_path):
    _load_error(_write(tmp_path, PAPER.read_text().encode("utf-16")), "not valid UTF-8")


def _bomb(levels: int = 9, width: int = 9) -> str:
    lines = ["a: &a [" + ", ".join(['"lol"'] * width) + "]"]
    prev = "a"
    for i in range(1, levels):
        name = f"l{i}"
        lines.append(f"{name}: &{name} [" + ", ".join([f"*{prev}"] * width) + "]")
        prev = name
    return "\n".join(lines), prev


@pytest.mark.parametrize("field", ["horizon_s", "name"])
def test_alias_bomb_is_refused_fast(tmp_path, field):
    defs, last = _bomb()
    text = PAPER.read_text()
    # The anchors live under an unknown top-level key, used by one field: no anchor
    # is defined on a value the loader would take as is.
    text = text.replace("name: paper", f"bombs:\n  {defs.replace(chr(10), chr(10) + '  ')}\nname: paper", 1)
    if field == "name":
        text = text.replace("name: paper", f"name: *{last}", 1)
    else:
        text = text.replace("horizon_s: 3000", f"horizon_s: *{last}", 1)
    assert len(text) < 4000
    p = _write(tmp_path, text)
    t0 = time.perf_counter()
    _load_error(p, "YAML aliases expand this value to more than 100000 nodes")
    assert time.perf_counter() - t0 < 0.5


def test_alias_bomb_via_merge_keys_is_refused_fast(tmp_path):
    lines = ["m0: &m0 {a: 1, b: 2, c: 3, d: 4, e: 5, f: 6, g: 7, h: 8, i: 9}"]
    for i in range(1, 9):
        lines.append(f"m{i}: &m{i} {{<<: [" + ", ".join([f"*m{i - 1}"] * 9) + "]}")
    p = _write(tmp_path, "\n".join(lines) + "\n" + PAPER.read_text())
    t0 = time.perf_counter()
    _load_error(p, "YAML aliases expand")
    assert time.perf_counter() - t0 < 0.5


def test_moderate_aliases_are_fine(tmp_path):
    text = (
        PAPER.read_text()
        .replace("  - {name: case1,", "  - &c1 {name: case1,")
        .replace("  - {name: case2, q1: 0.1,   q2: 1.0e-6, r: 1000}", "  - {<<: *c1, name: case2, r: 1000}")
    )
    cfg = load_config(_write(tmp_path, text))
    assert (cfg.cases[1].name, cfg.cases[1].q1, cfg.cases[1].r) == ("case2", 0.1, 1000)


def test_recursive_alias(tmp_path):
    _load_error(_write(tmp_path, "x: &x [1, *x]\n" + PAPER.read_text()), "x[1]: recursive YAML alias")


@pytest.mark.parametrize("opener", ["[", "{a: "])
def test_deep_nesting(tmp_path, opener):
    p = _write(tmp_path, "name: " + opener * 100_000)
    t0 = time.perf_counter()
    # The sentence is sdre's whichever of its checks or libyaml's (PyYAML >= 6.0.5 stops at
    # 1000 levels while scanning ahead) sees the depth first.
    msg = _load_error(p, "not valid YAML at line 1", "nested more than 100 levels deep")
    assert msg.startswith(f"{p}: "), msg
    assert time.perf_counter() - t0 < 5
    _cli_refuses(tmp_path, p, str(p), "nested more than 100 levels deep")


@pytest.mark.parametrize("depth", [101, 999, 1001, 5000])
def test_nesting_past_the_limit_gets_one_sentence(tmp_path, depth):
    """Just past sdre's limit, at and past libyaml's: the same sentence, line and file."""
    for text in ("x: 1\nname: " + "[" * depth + "]" * depth, "x: 1\nname: " + "{a: " * depth + "}" * depth):
        p = _write(tmp_path, text)
        _load_error(p, f"{p}: not valid YAML at line 2", "nested more than 100 levels deep")


def test_nesting_at_the_limit_is_yaml(tmp_path):
    # 100 levels below the top mapping's value: the YAML is fine (the field then is not).
    p = _write(tmp_path, "name: " + "[" * 99 + "]" * 99)
    _load_error(p, f"{p}: name: must be")


def test_aliases_and_anchors_in_our_words(tmp_path):
    _load_error(_write(tmp_path, "a: *nope\n"), "not valid YAML at line 1, column 4: undefined alias *nope")
    dup = _write(tmp_path, "a: &x 1\nb: &x 2\n")
    _load_error(dup, "not valid YAML at line 2, column 4: duplicate anchor &x (first at line 1)")


def test_deep_block_nesting(tmp_path):
    text = "".join(" " * i + f"k{i}:\n" for i in range(150)) + " " * 150 + "v: 1\n"
    _load_error(_write(tmp_path, text), "nested more than 100 levels deep")


@pytest.mark.parametrize(
    "text,parts",
    [
        (PAPER.read_text().replace("name: paper", "name: paper\nname: other"), ["c.yaml: name: duplicate key at line"]),
        (
            PAPER.read_text().replace("  output_step_s: 1\n", "  output_step_s: 1\n  horizon_s: 5\n"),
            ["simulation.horizon_s: duplicate key at line 23, column 3 (first at line 21, column 3)"],
        ),
        (
            PAPER.read_text().replace("{name: case3, q1: 0.001,", "{name: case3, q1: 0.001, q1: 0.5,"),
            ["cases[2].q1: duplicate key at line 31, column 30 (first at line 31, column 19)"],
        ),
        # 1 and 1.0 are the same key to Python: the second would silently replace the first.
        ("x: {1: a, 1.0: b}\n" + PAPER.read_text(), ["x.1.0: duplicate key at line 1, column 11"]),
    ],
    ids=["top-level", "nested", "flow-mapping", "1-and-1.0"],
)
def test_duplicate_keys(tmp_path, text, parts):
    _load_error(_write(tmp_path, text), *parts)


def test_duplicate_key_in_cli(tmp_path):
    p = _write(tmp_path, PAPER.read_text().replace("name: paper", "name: paper\nname: other"))
    _cli_refuses(tmp_path, p, "name: duplicate key")


@pytest.mark.parametrize(
    "text,parts",
    [
        (_set_line("name", "x" * 900_000), ["name: must be", "..."]),
        (_set_line("name", "'" + "x\\n" * 300_000 + "'"), ["name: must be"]),
        (PAPER.read_text() + "? " + "k" * 900_000 + "\n: 1\n", ["unknown key"]),
        (_set_line("seed", "s" * 900_000), ["montecarlo.seed: must be a non-negative integer"]),
        (_set_line("horizon_s", "[" + ", ".join(["x"] * 200_000) + "]"), ["not valid YAML", "more than 100000 nodes"]),
        (_set_line("horizon_s", "!" + "t" * 900_000 + " 3"), ["not valid YAML at line"]),
        (_set_line("horizon_s", "*" + "u" * 900_000), ["not valid YAML at line", "undefined alias *uuu", "..."]),
        (_set_line("sigma", "[" + "9" * 999 + ", 0, 0]"), ["initial_state.sigma[0]: must be a finite number"]),
    ],
    ids=["long-name", "escaped-newlines", "long-key", "long-seed", "long-list", "long-tag", "long-alias", "999-digits"],
)
def test_quoted_values_are_cut(tmp_path, text, parts):
    _load_error(_write(tmp_path, text), *parts)


def test_short_repr():
    assert short_repr("x" * 10**6).startswith("'xxx") and len(short_repr("x" * 10**6)) <= 80
    assert short_repr(10**5000) == "<integer of about 5001 digits>"
    assert "\n" not in short_repr("a\nb")
    assert len(short_repr(list(range(10**5)))) <= 80
    assert short_repr(3.5) == "3.5"


# ---------------------------------------------------------------- numbers


BIG = "1" + "0" * 400


@pytest.mark.parametrize(
    "key,value,parts",
    [
        ("horizon_s", BIG, ["simulation.horizon_s: must be a finite number, got <integer of about 401 digits>"]),
        ("altitude_km", BIG, ["orbit.altitude_km: must be a finite number"]),
        ("sigma", f"[0, {BIG}, 0]", ["initial_state.sigma[1]: must be a finite number"]),
        ("torque_limit_Nm", f"-{BIG}", ["requirements.torque_limit_Nm: must be a finite number"]),
        ("runs", BIG, ["montecarlo.runs: must be <= 2_147_483_646"]),
        ("seed", BIG, ["montecarlo.seed: must be a non-negative integer below 2**128"]),
        ("seed", str(2**128), ["montecarlo.seed: must be a non-negative integer below 2**128"]),
        ("runs", str(2**63), ["montecarlo.runs: must be <="]),
        ("runs", "1.5", ["montecarlo.runs: must be an integer"]),
        ("output_step_s", "1\n  max_steps: " + "1" + "0" * 30, ["simulation.max_steps: must be <= 100_000_000"]),
        ("runs", "100\n  batch_size: " + BIG, ["montecarlo.batch_size: must be <="]),
        ("horizon_s", "1" * 5000, ["not valid YAML at line 21", "integer of 5000 characters"]),
        ("horizon_s", "0x" + "f" * 5000, ["integer of 5002 characters"]),
        ("horizon_s", ":".join(["1"] * 3000), ["integer of"]),
        ("horizon_s", "2001-13-45", ["not valid YAML at line 21, column 14: not a valid timestamp '2001-13-45'"]),
        ("horizon_s", "!!timestamp x", ["not a valid timestamp 'x'"]),
        ("horizon_s", "!!int zz", ["not a valid int 'zz'"]),
        ("horizon_s", ".nan", ["simulation.horizon_s: must be a finite number, got nan"]),
        ("horizon_s", "-.inf", ["simulation.horizon_s: must be a finite number, got -inf"]),
        ("horizon_s", "1.0e+999", ["simulation.horizon_s: must be a finite number, got inf"]),
    ],
    ids=lambda v: _id(v) if isinstance(v, str) else "",
)
def test_huge_and_odd_numbers(tmp_path, key, value, parts):
    _load_error(_write(tmp_path, _set_line(key, value)), *parts)


def test_huge_integer_in_matrix_and_breakpoints(tmp_path):
    text = PAPER.read_text().replace("- [ 9.8194, -0.0721, -0.2893]", f"- [ 9.8194, {BIG}, -0.2893]")
    _load_error(_write(tmp_path, text), "spacecraft.inertia_kg_m2[0][1]: must be a finite number")
    text = PAPER.read_text().replace("omega_deg_s: [-5, 0, 5]", f"omega_deg_s: [-5, 0, {BIG}]")
    _load_error(_write(tmp_path, text), "breakpoints.omega_deg_s[2]: must be a finite number")
    _cli_refuses(tmp_path, tmp_path / "c.yaml", "breakpoints.omega_deg_s[2]")


def test_yaml_12_floats(tmp_path):
    cfg = load_config(_write(tmp_path, _set_line("output_step_s", "5e-1")))
    assert cfg.simulation.output_step_s == 0.5 and cfg.simulation.n_samples == 6001


def test_with_runs_validates():
    cfg = load_config(PAPER)
    assert with_runs(cfg, 7).montecarlo.runs == 7
    for bad, part in [(2**70, "--runs: must be <= 2_147_483_646"), (-1, "--runs: must be >= 0"), (True, "integer")]:
        with pytest.raises(ConfigError) as exc:
            with_runs(cfg, bad)
        _one_line(str(exc.value), part)


def _tiny_inertia(d):
    d["spacecraft"]["inertia_kg_m2"] = [[1e-300, 0, 0], [0, 1e-300, 0], [0, 0, 1e-300]]


@pytest.mark.parametrize(
    "mutate,parts",
    [
        (_tiny_inertia, ["spacecraft.inertia_kg_m2: principal moments must lie within [1e-06, 1e+09] kg m^2"]),
        (
            lambda d: d["spacecraft"].update(inertia_kg_m2=[[1e12, 0, 0], [0, 1e12, 0], [0, 0, 1e12]]),
            ["spacecraft.inertia_kg_m2[0][0]: must lie within +-1e+09 kg m^2"],
        ),
        (
            lambda d: d["spacecraft"].update(inertia_kg_m2=[[1e308, 0, 0], [0, 1e308, 0], [0, 0, -1e308]]),
            ["spacecraft.inertia_kg_m2[0][0]: must lie within"],
        ),
        (
            lambda d: d["breakpoints"].update(sigma=[-1e300, 0, 1e300]),
            ["breakpoints.sigma: must lie within +-1 (a shadow-switched MRP has |sigma_i| <= 1)"],
        ),
        (lambda d: d["breakpoints"].update(sigma=[[-1, 1], [-1, 1], [-1, 1.5]]), ["breakpoints.sigma[2]: must lie"]),
        (
            lambda d: d["breakpoints"].update(omega_deg_s=[-1e6, 0, 1e6]),
            ["breakpoints.omega_deg_s: must lie within +-572.9577951313962 (simulation.omega_limit_rad_s)"],
        ),
        (lambda d: d["breakpoints"].update(omega_deg_s=[-1.7e308, 1.7e308]), ["breakpoints.omega_deg_s: must lie"]),
        (lambda d: d["orbit"].update(altitude_km=1e300), ["orbit.altitude_km: must be <= 1e+06"]),
        (lambda d: d["orbit"].update(altitude_km=0), ["orbit.altitude_km: must be > 0"]),
        (lambda d: d["simulation"].update(horizon_s=1e300), ["simulation.horizon_s: must be <= 1e+12"]),
        (lambda d: d["simulation"].update(horizon_s=1e-9, output_step_s=1e-9), ["simulation.horizon_s: must be >="]),
        (
            lambda d: d["simulation"].update(output_step_s=1e-300),
            ["simulation.output_step_s: gives 3e+303 samples per run"],
        ),
        (lambda d: d["simulation"].update(rtol=1e-30), ["simulation.rtol: must be >= 1e-14"]),
        (lambda d: d["simulation"].update(rtol=1.0), ["simulation.rtol: must be < 1"]),
        (lambda d: d["simulation"].update(atol_sigma=10.0), ["simulation.atol_sigma: must be <= 1"]),
        (lambda d: d["simulation"].update(atol_omega_rad_s=1e-300), ["simulation.atol_omega_rad_s: must be >="]),
        (lambda d: d["simulation"].update(max_steps=0), ["simulation.max_steps: must be >= 1"]),
        (lambda d: d["simulation"].update(omega_limit_rad_s=1e300), ["simulation.omega_limit_rad_s: must be <= 1000"]),
        (
            lambda d: d["initial_state"].update(omega_deg_s=[1e6, 0, 0]),
            ["initial_state.omega_deg_s: |omega| = 1e+06 deg/s exceeds simulation.omega_limit_rad_s"],
        ),
        (
            lambda d: d["initial_state"].update(omega_deg_s=[-1e300, 1e300, 0]),
            ["initial_state.omega_deg_s: |omega| = 1."],
        ),
        (lambda d: d["cases"][0].update(q1=1e300), ["cases[0].q1: must be <= 1e+12"]),
        (lambda d: d["cases"][3].update(r=1e-300), ["cases[3].r: must be >= 1e-12"]),
        (lambda d: d["cases"][3].update(q2=float("nan")), ["cases[3].q2: must be a finite number, got nan"]),
    ],
)
def test_physical_bounds(mutate, parts):
    d = _paper()
    mutate(d)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        _parse_error(d, *parts)


def test_tiny_inertia_in_cli(tmp_path):
    # Before: LinAlgError traceback deep in the gain-table build, after overflow warnings.
    d = _paper()
    _tiny_inertia(d)
    _cli_refuses(tmp_path, _write(tmp_path, d), "spacecraft.inertia_kg_m2: principal moments")


def test_every_repo_config_still_loads():
    configs = sorted((PAPER.parent).glob("*.yaml"))
    assert len(configs) >= 2
    for path in configs:
        cfg = load_config(path)
        check_resources(cfg, None, what="montecarlo")


# ---------------------------------------------------------------- resource estimates


@pytest.fixture
def machine(monkeypatch):
    """A 24 GiB machine with 20 GiB available and 100 GiB of free disk."""
    monkeypatch.setattr(resources, "available_memory", lambda: 20 * GiB)
    monkeypatch.setattr(resources, "_free_disk", lambda p: (100 * GiB, Path("/fake")))


def _cfg(**sim) -> object:
    d = _paper()
    d["simulation"].update(sim)
    return parse_config(d, "x.yaml")


def test_estimate_of_the_paper_study():
    cfg = load_config(PAPER)
    est = estimate_study(cfg, jobs=2)
    assert isinstance(est, StudyEstimate)
    assert est.n_runs == 4 * 2 * 101 and est.samples_per_run == 3001 and est.grid_points == 729
    assert est.output_bytes == est.n_runs * (3001 * 11 * 8 + resources.RUN_ROW_DISK_BYTES)
    # The grid fits one build chunk: the chunk's solver memory plus the finished table's, for each of
    # the tables built at once (one per core, at most the four: study.tables.table_threads).
    at_once = min(4, resources.table_cores())
    assert resources.table_threads(729, 4, resources.table_cores()) == at_once
    assert est.table_memory_bytes == at_once * 729 * (
        resources.TABLE_BUILD_BYTES_PER_POINT + resources.TABLE_BUILT_BYTES_PER_POINT
    )
    assert est.batch_runs == 100
    # 2 workers with 100 runs of samples each, x3 for the Arrow conversion, and the rest.
    assert est.peak_memory_bytes >= 2 * 100 * 3001 * 80 * 3 + est.n_runs * resources.RUN_ROW_MEMORY_BYTES
    assert est.peak_memory_bytes < 1 * GiB
    assert estimate_study(cfg, runs=0).n_runs == 8


def test_paper_study_passes_on_this_machine(tmp_path):
    cfg = load_config(PAPER)
    for what in resources.WHAT:
        check_resources(cfg, tmp_path / "new" / "dir", jobs=2, what=what)
    assert not (tmp_path / "new").exists()


@pytest.mark.parametrize(
    "sim,what,parts",
    [
        ({"output_step_s": 1e-7}, "simulate", ["x.yaml: simulation: 30,000,000,001 samples per run", "of memory"]),
        ({"horizon_s": 1e12}, "simulate", ["x.yaml: simulation: 1,000,000,000,001 samples per run", "of memory"]),
        ({"output_step_s": 1e-7}, "montecarlo", ["x.yaml: simulation: the results", "PiB of disk, 100 GiB free"]),
        ({"horizon_s": 1e12}, "montecarlo", ["x.yaml: simulation: the results"]),
    ],
)
def test_absurd_sample_counts_are_refused(machine, monkeypatch, sim, what, parts):
    cfg = _cfg(**sim)

    def no_allocation(self):
        raise AssertionError("output_times() must not be called by the estimate")

    monkeypatch.setattr(Simulation, "output_times", no_allocation)
    with pytest.raises(ResourceError) as exc:
        check_resources(cfg, Path("/fake/out"), jobs=1, what=what)
    _one_line(str(exc.value), *parts)


def test_absurd_samples_without_disk_check_hit_memory(machine):
    with pytest.raises(ResourceError) as exc:
        check_resources(_cfg(output_step_s=1e-5), None, jobs=2, what="montecarlo")
    _one_line(str(exc.value), "x.yaml: simulation: needs about", "of memory for samples", "20 GiB available")


def test_big_batches_name_batch_size(machine):
    d = _paper()
    d["simulation"]["output_step_s"] = 0.01  # 300,001 samples per run: 72 MB per run in a worker
    d["montecarlo"].update(runs=1000, batch_size=1000)
    with pytest.raises(ResourceError) as exc:
        check_resources(parse_config(d, "x.yaml"), None, jobs=2)
    _one_line(str(exc.value), "x.yaml: montecarlo.batch_size: needs about")


@pytest.mark.parametrize("runs", [10**9, 2**70, 10**400])
def test_absurd_run_counts_are_refused_fast(machine, runs):
    cfg = load_config(PAPER)
    t0 = time.perf_counter()
    with pytest.raises(ResourceError) as exc:
        check_resources(cfg, Path("/fake/out"), jobs=2, runs=runs)
    assert time.perf_counter() - t0 < 0.05
    _one_line(str(exc.value), "paper.yaml: --runs: the results", "of disk, 100 GiB free in '/fake'")


def test_runs_in_config_refused_by_disk(machine, tmp_path):
    cfg = load_config(_write(tmp_path, _set_line("runs", "1000000000")))
    with pytest.raises(ResourceError) as exc:
        check_resources(cfg, tmp_path / "out", jobs=1)
    _one_line(str(exc.value), "c.yaml: montecarlo.runs: the results (8,000,000,008 runs x 3,001 samples)")
    # Without a disk check the rows alone do not fit in memory.
    with pytest.raises(ResourceError) as exc:
        check_resources(cfg, None, jobs=1)
    _one_line(str(exc.value), "c.yaml: montecarlo.runs: needs about", "for the rows of 8,000,000,008 runs")


def test_real_disk_check(tmp_path):
    cfg = load_config(PAPER)
    with pytest.raises(ResourceError) as exc:
        check_resources(cfg, tmp_path / "a" / "b", runs=2**40)
    _one_line(str(exc.value), "of disk", "free in")
    assert not (tmp_path / "a").exists()


def _grid(k: int):
    d = _paper()
    d["breakpoints"] = {
        "sigma": np.linspace(-1, 1, k).tolist(),
        "omega_deg_s": np.linspace(-5, 5, k).tolist(),
    }
    return parse_config(d, "g.yaml")


def test_table_memory(machine):
    # The paper's 3-point grid and a 7-point grid (117,649 points) fit a 24 GiB machine.
    for k in (3, 7):
        est = check_resources(_grid(k), Path("/fake/out"), what="table")
        assert est.grid_points == k**6
    # Built in chunks, the 7-point table stays far below the 4 GB the refinement study allows.
    assert est.table_memory_bytes < 1 * GiB
    # A 31-point grid (887,503,681 points) does not, whatever the command.
    for what in resources.WHAT:
        with pytest.raises(ResourceError) as exc:
            check_resources(_grid(31), Path("/fake/out"), what=what)
        _one_line(str(exc.value), "g.yaml: breakpoints: a gain table of 887,503,681 points needs about 827 GiB")


def test_unreadable_meminfo_skips_the_memory_checks(monkeypatch):
    monkeypatch.setattr(resources, "available_memory", lambda: None)
    check_resources(_grid(31), None, what="table")


def test_available_memory_reads_meminfo():
    mem = resources.available_memory()
    assert mem is None or mem > 0


def test_n_samples_matches_output_times():
    for h, dt in [(3000, 1), (3000, 20), (3000, 7), (1, 0.1), (0.3, 0.1), (10, 3), (1, 1), (5000, 0.37), (1e4, 1e-3)]:
        sim = Simulation(horizon_s=h, output_step_s=dt)
        assert sim.n_samples == len(sim.output_times()), (h, dt)
    assert Simulation(horizon_s=1e300, output_step_s=1e-300).n_samples == 2**62


def test_capped_jobs():
    cores = resources.usable_cores()
    assert capped_jobs(None) == (cores, None)
    assert capped_jobs(1) == (1, None)
    jobs, warning = capped_jobs(10**6)
    assert jobs == cores
    _one_line(warning, "--jobs 1,000,000 exceeds the", "usable cores")
    for bad in (0, -3, True):
        with pytest.raises(ResourceError):
            capped_jobs(bad)


def test_resource_error_is_a_domain_error():
    assert issubclass(ResourceError, SdreError)


def test_format_bytes():
    assert format_bytes(0) == "0 B"
    assert format_bytes(1023) == "1023 B"
    assert format_bytes(22 * GiB + GiB // 10) == "22.1 GiB"
    assert format_bytes(3 * 2**60 * 1024) == "3.07e+03 EiB"
    assert format_bytes(10**400).startswith("about 10^")


# ---------------------------------------------------------------- issue 12 keys: one line, exit 2, nothing written


def _issue12(mutate) -> dict:
    d = _paper()
    mutate(d)
    return d


ISSUE12_BAD = [
    (lambda d: d.update(actuator={"torque_limit_Nm": 0}), "actuator.torque_limit_Nm: must be > 0"),
    (lambda d: d.update(actuator={"torque_limit_Nm": -0.02}), "actuator.torque_limit_Nm: must be > 0"),
    (lambda d: d.update(actuator={"torque_limit_Nm": [0.02, -1, 0.02]}), "actuator.torque_limit_Nm[1]: must be > 0"),
    (lambda d: d["simulation"].update(control_period_s=0), "simulation.control_period_s: must be > 0"),
    (lambda d: d["simulation"].update(control_period_s=-2), "simulation.control_period_s: must be > 0"),
    (lambda d: d["simulation"].update(control_period_s=3000.5), "simulation.control_period_s: must not be longer"),
    (lambda d: d["montecarlo"]["levels"][1].update(initial_angle_deg=190), "levels[1].initial_angle_deg: must be <="),
    (
        lambda d: d["montecarlo"].update(sweep={"percent": []}) or d["montecarlo"].pop("levels"),
        "montecarlo.sweep.percent: must be a non-empty list",
    ),
    (lambda d: d["montecarlo"].update(sweep={"percent": [0, 5]}), "montecarlo.sweep: cannot be given beside"),
]


@pytest.mark.parametrize("mutate,part", ISSUE12_BAD, ids=[p for _, p in ISSUE12_BAD])
def test_issue12_bad_input_is_one_line_exit_2_nothing_written(tmp_path, mutate, part):
    config = _write(tmp_path, _issue12(mutate))
    _load_error(config, part)
    _cli_refuses(tmp_path, config, part)


def test_issue12_keys_unset_keep_the_paper_hash():
    plain = parse_config(_paper(), "x.yaml")
    assert plain.config_hash == load_config(PAPER).config_hash
    assert set(plain.normalized) == {
        "name",
        "inertia_kg_m2",
        "altitude_km",
        "sigma0",
        "omega0_rad_s",
        "breakpoints",
        "cases",
        "simulation",
        "requirements",
        "montecarlo",
    }


# ---------------------------------------------------------------- values as given


def _sweep(percent) -> dict:
    d = _paper()
    d["montecarlo"].pop("levels")
    d["montecarlo"]["sweep"] = {"percent": percent}
    return d


@pytest.mark.parametrize(
    "mutate,part",
    [
        (
            lambda d: d["montecarlo"]["levels"][0].update(initial_angle_deg=180.0001),
            "montecarlo.levels[0].initial_angle_deg: must be <= 180, got 180.0001",
        ),
        (
            lambda d: d["montecarlo"]["levels"][0].update(initial_angle_deg=180.00000000000003),
            "initial_angle_deg: must be <= 180, got 180.00000000000003",
        ),
        (
            lambda d: d["montecarlo"]["levels"][1].update(percent=100.00000001),
            "montecarlo.levels[1].percent: must be < 100, got 100.00000001",
        ),
        (lambda d: d["cases"][0].update(r=-1e-300), "cases[0].r: must be > 0, got -1e-300"),
        (lambda d: d["orbit"].update(altitude_km=-0.0000001), "orbit.altitude_km: must be > 0, got -1e-07"),
        (
            lambda d: d.update(actuator={"torque_limit_Nm": [0.02, -0.0000123456789, 0.02]}),
            "actuator.torque_limit_Nm[1]: must be > 0 N m (a positive actuator limit), got -1.23456789e-05",
        ),
    ],
    ids=["180.0001", "180+ulp", "percent", "r", "altitude", "torque"],
)
def test_refusals_print_the_value_as_given(mutate, part):
    d = _paper()
    mutate(d)
    msg = _parse_error(d, part)
    assert msg.endswith(part), msg  # the value read back equals the one refused


@pytest.mark.parametrize(
    "percent,part",
    [
        ([99.9999999], "montecarlo.sweep.percent[0]: 99.9999999 would name its level '100pct'"),
        ([0, 5, 5.0000001], "montecarlo.sweep.percent[2]: 5.0000001 would name its level '5pct'"),
        ([12.3456789], "montecarlo.sweep.percent[0]: 12.3456789 would name its level '12.3457pct'"),
        ([0, 5, 5.0], "montecarlo.sweep.percent[2]: duplicate percentage 5 (level '5pct', first at [1])"),
    ],
    ids=["100pct", "5-beside-5", "7-digits", "true-duplicate"],
)
def test_sweep_percent_must_round_trip_its_level_name(tmp_path, percent, part):
    _parse_error(_sweep(percent), part)
    config = _write(tmp_path, _sweep(percent))
    _cli_refuses(tmp_path, config, part)


def test_sweep_level_names_are_unchanged():
    # Names seed the random streams: every name a sweep gave before stays the same.
    percent = [0, 0.1, 2.5, 5, 12.5, 33.3333, 49.9999, 99.5, 1e-05]
    cfg = parse_config(_sweep(percent), "x.yaml")
    assert [lv.name for lv in cfg.montecarlo.levels] == [f"{float(p):g}pct" for p in percent]
    assert [lv.name for lv in cfg.montecarlo.levels][:4] == ["0pct", "0.1pct", "2.5pct", "5pct"]


# ---------------------------------------------------------------- not a regular file


def test_fifo_config_is_refused_not_waited_on(tmp_path):
    """A FIFO would block open() until a writer comes: one line at once, for the FIFO and a symlink to it."""
    import os
    import subprocess
    import sys

    fifo = tmp_path / "c.yaml"
    os.mkfifo(fifo)
    (tmp_path / "link.yaml").symlink_to(fifo)
    for config in (fifo, tmp_path / "link.yaml"):
        t0 = time.perf_counter()
        r = subprocess.run(
            [sys.executable, "-m", "sdre_cli.cli", "build-table", str(config), "--out", str(tmp_path / "out")],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert time.perf_counter() - t0 < 30
        assert r.returncode == 2, r.stderr
        _one_line(r.stderr.strip(), f"error: {config}: config must be a regular file", "a FIFO")
        assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("kind", ["directory", "char-device"])
def test_config_that_is_not_a_regular_file(tmp_path, kind):
    path = tmp_path if kind == "directory" else Path("/dev/null")
    what = "a directory" if kind == "directory" else "a character device"
    _load_error(path, f"{path}: config must be a regular file (or a symlink to one), not {what}")
    _cli_refuses(tmp_path, path, f"{path}: config must be a regular file")


def test_symlink_to_a_regular_config_is_read(tmp_path):
    (tmp_path / "link.yaml").symlink_to(PAPER)
    assert load_config(tmp_path / "link.yaml").config_hash == load_config(PAPER).config_hash


# ---------------------------------------------------------------- what the study writes, RLIMIT_AS


def _mc(runs: int, **mc) -> object:
    d = _paper()
    d["montecarlo"].update(runs=runs, **mc)
    return parse_config(d, "x.yaml")


def test_disk_estimate_counts_only_what_is_written(machine, monkeypatch):
    # 300,000 runs of 3000 s (8 scenarios x 37,500): metrics only, the rows are 77 MB, not 74 GiB.
    cfg = _mc(37_499, trajectories="none")
    est = estimate_study(cfg)
    assert est.n_runs == 300_000 and est.kept_runs == 0
    assert est.output_bytes == 300_000 * resources.RUN_ROW_DISK_BYTES
    monkeypatch.setattr(resources, "_free_disk", lambda p: (1 * GiB, Path("/fake")))
    check_resources(cfg, Path("/fake/out"), jobs=1)
    # Keeping every trajectory does not fit 1 GiB, and the refusal says so.
    with pytest.raises(ResourceError) as exc:
        check_resources(_mc(37_499), Path("/fake/out"), jobs=1)
    _one_line(str(exc.value), "x.yaml: montecarlo.runs: the results (300,000 runs x 3,001 samples)", "GiB of disk")
    # 5 kept runs per scenario every 10th sample: 8 x 5 runs x 301 samples.
    est = estimate_study(_mc(37_499, trajectories=5, trajectory_step_s=10))
    assert (est.kept_runs, est.kept_samples_per_run) == (40, 301)
    assert est.output_bytes == 40 * 301 * 88 + 300_000 * resources.RUN_ROW_DISK_BYTES
    # Kept trajectories that do not fit are blamed on montecarlo.trajectories.
    monkeypatch.setattr(resources, "_free_disk", lambda p: (100 * 2**20, Path("/fake")))
    with pytest.raises(ResourceError) as exc:
        check_resources(_mc(37_499, trajectories=1000), Path("/fake/out"), jobs=1)
    _one_line(str(exc.value), "x.yaml: montecarlo.trajectories: the results (300,000 rows, 8,000 kept trajectories")


def test_kept_trajectory_estimate_matches_a_real_study(tmp_path):
    """The estimate's kept runs and samples are the rows the study really writes."""
    import pyarrow.dataset as ds

    from sdre_cli.pipeline import run_study

    d = _paper()
    d["cases"] = d["cases"][:1]
    d["montecarlo"]["levels"] = d["montecarlo"]["levels"][:1]
    d["simulation"].update(horizon_s=60, output_step_s=2)
    d["montecarlo"].update(runs=4, batch_size=2, trajectories=2, trajectory_step_s=6)
    cfg = parse_config(d, "x.yaml")
    est = estimate_study(cfg)
    run_study(cfg, tmp_path / "s", jobs=1, say=lambda m: None)
    rows = ds.dataset(tmp_path / "s" / "trajectories", format="parquet").count_rows()
    assert (est.kept_runs, est.kept_samples_per_run) == (2, 11)  # runs 0, 1; t = 0, 6, ..., 60
    assert rows == est.kept_runs * est.kept_samples_per_run


def _limit(monkeypatch, mib: float) -> None:
    monkeypatch.setattr(resources, "address_space_limit", lambda: int(mib * 2**20))


def test_rlimit_as_is_checked_per_process(machine, monkeypatch):
    cfg = load_config(PAPER)
    base = resources.MAIN_VM_BYTES + resources.EXECUTOR_VM_BYTES
    # The paper study: its main process needs 900 MiB + its rows and one task, a worker 600 MiB + a task.
    _limit(monkeypatch, 2048)
    check_resources(cfg, None, jobs=2)
    _limit(monkeypatch, 880)
    with pytest.raises(ResourceError) as exc:
        check_resources(cfg, None, jobs=2)
    _one_line(str(exc.value), "ulimit -v: the sdre process needs about", "RLIMIT_AS", "of 880 MiB")
    # Big tasks are blamed on montecarlo.batch_size, whichever process they overflow.
    d = _paper()
    d["simulation"]["output_step_s"] = 0.1  # 30,001 samples: 7.2 MB per kept run in a worker
    d["montecarlo"].update(runs=1000, batch_size=1000)
    big = parse_config(d, "x.yaml")
    task = estimate_study(big).worker_sample_bytes
    assert task == 1000 * 30_001 * 80 * 3
    _limit(monkeypatch, (base + task) / 2**20 - 1)
    with pytest.raises(ResourceError) as exc:
        check_resources(big, None, jobs=1)
    _one_line(str(exc.value), "x.yaml: montecarlo.batch_size: the sdre process needs about", "of virtual memory")
    # Metrics only: a worker holds one run at a time, and the same study fits.
    d["montecarlo"]["trajectories"] = "none"
    check_resources(parse_config(d, "x.yaml"), None, jobs=1)
    # simulate and build-table need no executor.
    _limit(monkeypatch, 850)
    check_resources(cfg, None, jobs=1, what="simulate")
    check_resources(cfg, None, jobs=1, what="table")
    _limit(monkeypatch, 700)
    for what in resources.WHAT:
        with pytest.raises(ResourceError) as exc:
            check_resources(cfg, None, jobs=1, what=what)
        _one_line(str(exc.value), "ulimit -v: ", "of 700 MiB")


def _rlimit_as(n_bytes: int):
    def set_limit():
        import resource

        resource.setrlimit(resource.RLIMIT_AS, (n_bytes, n_bytes))

    return set_limit


@pytest.mark.parametrize("mib,part", [(450, "before any data"), (880, "the sdre process needs about")])
def test_montecarlo_under_ulimit_v_is_one_line(tmp_path, mib, part):
    """A real ``ulimit -v``: one line naming the limit and exit 2, not a MemoryError (or a hang)."""
    import subprocess
    import sys

    out = tmp_path / "out"
    r = subprocess.run(
        [sys.executable, "-m", "sdre_cli.cli", "montecarlo", str(PAPER), "--out", str(out), "--jobs", "2"],
        capture_output=True,
        text=True,
        timeout=120,
        preexec_fn=_rlimit_as(mib * 2**20),
    )
    assert r.returncode == 2, r.stderr[-2000:]
    _one_line(r.stderr.strip(), "error: ulimit -v: ", part, f"(RLIMIT_AS) of {mib} MiB")
    assert "MemoryError" not in r.stderr and not out.exists()
