"""The JSON Schema for editors: made from the key declarations, kept in the repository, named by
every shipped config, and in agreement with the loader on what it can express.

Editors (the YAML language server) read YAML 1.2, where ``1e-7`` is a number and ``yes`` a
string; PyYAML reads YAML 1.1. The configs are therefore read here as YAML 1.2 reads them
(:class:`Yaml12Loader`) before the schema judges them, as an editor would.
"""

import copy
import json
import re
from pathlib import Path

import jsonschema
import pytest
import test_config_hardening as hardening
import yaml
from conftest import PAPER
from typer.testing import CliRunner

from sdre_cli.cli import app
from sdre_cli.study.config import load_config
from sdre_cli.study.config_schema import SCHEMA_FILE, config_table, json_schema
from sdre_cli.study.keys import KEYS

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = sorted((ROOT / "configs").glob("*.yaml"))
MODELINE = re.compile(r"^# yaml-language-server: \$schema=(\S+)$")


class Yaml12Loader(yaml.SafeLoader):
    """PyYAML's safe loader with the YAML 1.2 core schema's plain scalars (booleans, null, int, float)."""

    yaml_implicit_resolvers: dict = {}


for tag, regexp, first in [
    ("bool", r"^(?:true|True|TRUE|false|False|FALSE)$", "tTfF"),
    ("null", r"^(?:~|null|Null|NULL|)$", ["~", "n", "N", ""]),
    ("int", r"^(?:[-+]?[0-9]+|0x[0-9a-fA-F]+)$", "-+0123456789"),
    (
        "float",
        r"^(?:[-+]?(?:\.[0-9]+|[0-9]+(?:\.[0-9]*)?)(?:[eE][-+]?[0-9]+)?|[-+]?\.(?:inf|Inf|INF)|\.(?:nan|NaN|NAN))$",
        "-+.0123456789",
    ),
]:
    Yaml12Loader.add_implicit_resolver(f"tag:yaml.org,2002:{tag}", re.compile(regexp), list(first))


def yaml12(text: str):
    return yaml.load(text, Loader=Yaml12Loader)  # noqa: S506 - a SafeLoader subclass


VALIDATOR = jsonschema.Draft202012Validator(json_schema())


def test_yaml12_loader_reads_as_an_editor_does():
    doc = yaml12("a: 1e-7\nb: 2E5\nc: yes\nd: 3000\ne: .inf\nf: ~\ng: true\nh: 0x1f\n")
    assert doc == {"a": 1e-7, "b": 2e5, "c": "yes", "d": 3000, "e": float("inf"), "f": None, "g": True, "h": 31}
    assert isinstance(doc["d"], int) and isinstance(doc["a"], float)
    assert yaml.safe_load("a: 1e-7")["a"] == "1e-7"  # why: YAML 1.1 (PyYAML) reads a string


def test_schema_is_valid_draft_2020_12():
    schema = json_schema()
    assert schema["$schema"] == "https://json-schema.org/draft/2020-12/schema"
    jsonschema.Draft202012Validator.check_schema(schema)


def test_schema_file_is_what_sdre_schema_prints():
    r = CliRunner().invoke(app, ["schema"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout) == json_schema()
    assert (ROOT / SCHEMA_FILE).read_text() == r.stdout, "regenerate: sdre schema > " + SCHEMA_FILE


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.name)
def test_shipped_config_names_the_schema_and_passes_it(path):
    first = path.read_text().splitlines()[0]
    match = MODELINE.match(first)
    assert match, f"{path.name}: first line must be the schema modeline, got {first!r}"
    assert (path.parent / match.group(1)).resolve() == (ROOT / SCHEMA_FILE).resolve()
    doc = yaml12(path.read_text())
    errors = [f"{'/'.join(map(str, e.absolute_path))}: {e.message}" for e in VALIDATOR.iter_errors(doc)]
    assert not errors, errors
    load_config(path)  # and the loader agrees


def test_every_declared_key_is_in_the_schema():
    def walk(schema: dict, prefix: str, out: set):
        for alt in schema.get("anyOf", []):
            walk(alt, prefix, out)
        if schema.get("type") == "array" and isinstance(schema.get("items"), dict):
            walk(schema["items"], prefix + "[]", out)
        for name, sub in schema.get("properties", {}).items():
            path = f"{prefix}.{name}" if prefix else name
            out.add(path)
            walk(sub, path, out)
        return out

    paths = walk(json_schema(), "", set())
    # The grids' "[]" are their own axes, not entries of a mapping: only mapping keys count.
    assert paths == {k.path for k in KEYS}


def test_schema_describes_bounds_defaults_and_units():
    props = json_schema()["properties"]
    rtol = props["simulation"]["properties"]["rtol"]
    assert rtol["default"] == 1e-7 and rtol["minimum"] == 1e-14 and rtol["exclusiveMaximum"] == 1.0
    assert props["simulation"]["required"] == ["horizon_s", "output_step_s"]
    assert props["orbit"]["properties"]["altitude_km"]["description"].endswith("(km)")
    assert props["montecarlo"]["properties"]["seed"]["maximum"] == 2**128 - 1
    assert props["cases"]["items"]["properties"]["controller"]["enum"] == ["sdre-table", "lqr", "sdre-online"]


def test_readme_configuration_table_matches_the_declarations():
    text = (ROOT / "README.md").read_text()
    block = re.search(r"<!-- config-table -->\n(.*?)<!-- /config-table -->", text, re.S)
    assert block, "README: the table between <!-- config-table --> and <!-- /config-table --> is missing"
    hint = "paste python -c 'from sdre_cli.study.config_schema import config_table as t; print(t(), end=\"\")'"
    assert block.group(1) == config_table(), hint
    assert len(config_table().splitlines()) == len(KEYS) + 2


# ---------------------------------------------------------------- the hardening suite's bad configs


def _marks(test, argnames: str) -> list:
    return next(m.args[1] for m in test.pytestmark if m.name == "parametrize" and m.args[0] == argnames)


def _bad_documents() -> list[tuple[str, object]]:
    """The hardening suite's invalid configs that are valid YAML, each as (its refusal, document)."""
    base = yaml12(PAPER.read_text())
    out = []
    mutations = _marks(hardening.test_physical_bounds, "mutate,parts")
    mutations += [(m, [p]) for m, p in hardening.ISSUE12_BAD]
    mutations += [(m, [p]) for m, p in _marks(hardening.test_refusals_print_the_value_as_given, "mutate,part")]
    for mutate, parts in mutations:
        doc = copy.deepcopy(base)
        mutate(doc)
        out.append((parts[0], doc))
    for name in _marks(hardening.test_unsafe_names_are_refused, "name"):
        for where, path in _marks(hardening.test_unsafe_names_are_refused, "where,path"):
            doc = copy.deepcopy(base)
            where(doc, name)
            out.append((f"{path}: {name!r}", doc))
    for key, value, parts in _marks(hardening.test_huge_and_odd_numbers, "key,value,parts"):
        try:
            doc = yaml12(hardening._set_line(key, value))
        except (yaml.YAMLError, ValueError, AttributeError):  # not YAML (1.2) at all: not the schema's business
            continue
        out.append((parts[0], doc))
    return out


# What the loader refuses and a JSON Schema cannot say, each with the reason.
BEYOND_THE_SCHEMA = {
    "spacecraft.inertia_kg_m2: principal moments": "eigenvalues of the tensor",
    "simulation.output_step_s: gives 3e+303 samples": "horizon_s / output_step_s",
    "initial_state.omega_deg_s: |omega| = 1e+06": "the norm against another key, omega_limit_rad_s",
    "initial_state.omega_deg_s: |omega| = 1.": "the same",
    "simulation.control_period_s: must not be longer": "against another key, horizon_s",
    "cases[3].q2: must be a finite number, got nan": "NaN passes every JSON Schema bound (comparisons are false)",
    "simulation.horizon_s: must be a finite number, got nan": "the same",
    "initial_state.sigma[1]: must be a finite number": "a 401-digit integer is a JSON number; sigma has no bound",
}


def _schema_rejects(doc) -> bool | None:
    """Whether the schema rejects ``doc``; None when jsonschema cannot judge it (an integer past
    Python's 4300 digits of str(), which its messages format)."""
    try:
        return not VALIDATOR.is_valid(doc)
    except ValueError:
        return None


def test_hardening_bad_configs_are_rejected_by_the_schema_too():
    from sdre_cli.errors import ConfigError
    from sdre_cli.study.config import parse_config

    verdicts: dict[bool | None, list[str]] = {True: [], False: [], None: []}
    for refusal, doc in _bad_documents():
        with pytest.raises(ConfigError):
            parse_config(doc, "x.yaml")
        verdicts[_schema_rejects(doc)].append(refusal)
    assert len(verdicts[True]) >= 20, verdicts
    missed = {known for known in BEYOND_THE_SCHEMA for r in verdicts[False] if r.startswith(known)}
    assert missed == set(BEYOND_THE_SCHEMA) and len(verdicts[False]) == len(BEYOND_THE_SCHEMA), verdicts[False]
    assert len(verdicts[None]) <= 1  # the 5000-digit horizon_s: jsonschema cannot format it
