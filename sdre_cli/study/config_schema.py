"""The config's JSON Schema (draft 2020-12) and the README's configuration table, both made
from the key declarations of :mod:`sdre_cli.study.keys`.

The schema is for editors (the YAML language server: completion, hover text, red squiggles):
every key with its type, bounds, default and description, unknown keys refused. It says what
one key may hold; the rules that tie keys together (``output_step_s <= horizon_s``, rate
breakpoints within ``omega_limit_rad_s``, the inertia's triangle inequalities) are checked
only by :func:`sdre_cli.study.config.parse_config`, which stays the authority.
"""

from __future__ import annotations

import json
from typing import Any

from sdre_cli.study.keys import KEYS, REQUIRED, UNSET, Key

DRAFT = "https://json-schema.org/draft/2020-12/schema"
SCHEMA_FILE = "schema/sdre-config.schema.json"
"""Where the repository keeps the schema (``configs/*.yaml`` point their editors at it)."""

NAME_SCHEMA = {"type": "string", "pattern": "^[A-Za-z0-9._-]{1,100}$", "not": {"enum": [".", ".."]}}

# Rules between the keys of one section that JSON Schema can say (the others: see the docstring).
_SECTION_RULES: dict[str, dict[str, Any]] = {
    "montecarlo": {"oneOf": [{"required": ["levels"]}, {"required": ["sweep"]}]},
}


def _children(parent: str) -> list[Key]:
    return [k for k in KEYS if k.parent == parent]


def _bounds(k: Key) -> dict[str, Any]:
    pairs = (("exclusiveMinimum", k.gt), ("minimum", k.ge), ("exclusiveMaximum", k.lt), ("maximum", k.le))
    return {name: value for name, value in pairs if value is not None}


def _number(k: Key) -> dict[str, Any]:
    return {"type": "number", **_bounds(k)}


def _array(items: dict[str, Any], least: int | None = None, most: int | None = None) -> dict[str, Any]:
    out: dict[str, Any] = {"type": "array", "items": items}
    if least is not None:
        out["minItems"] = least
    if most is not None:
        out["maxItems"] = most
    return out


def _object(decl: str) -> dict[str, Any]:
    keys = _children(decl)
    out: dict[str, Any] = {
        "type": "object",
        "properties": {k.name: _schema(k) for k in keys},
        "additionalProperties": False,
    }
    required = [k.name for k in keys if k.default is REQUIRED]
    if required:
        out["required"] = required
    return out | _SECTION_RULES.get(decl, {})


def _list(k: Key) -> dict[str, Any]:
    entry = _object(k.path + "[]")
    if k.choices is not None:
        entry = {"anyOf": [{"type": "string", "enum": list(k.choices)}, entry]}
    return _array(entry, 1)


def _grid(k: Key) -> dict[str, Any]:
    axis = _array({"type": "number", **_bounds(k)}, 2)
    return {"anyOf": [axis, _array(axis, 3, 3)]}


def _trajectories(k: Key) -> dict[str, Any]:
    count = {"type": "integer", **_bounds(k)}
    return {"anyOf": [{"enum": ["all", "none"]}, count, {"type": "string", "pattern": r"^\s*\+?[0-9]+\s*$"}]}


_BODY = {
    "number": _number,
    "integer": lambda k: {"type": "integer", **_bounds(k)},
    "name": lambda k: dict(NAME_SCHEMA),
    "choice": lambda k: {"type": "string", "enum": list(k.choices)},
    "boolean": lambda k: {"type": "boolean"},
    "vector": lambda k: _array({"type": "number"}, k.length, k.length),
    "matrix": lambda k: _array(_array({"type": "number", **_bounds(k)}, 3, 3), 3, 3),
    "grid": _grid,
    "torque": lambda k: {"anyOf": [_number(k), _array(_number(k), 3, 3)]},
    "trajectories": _trajectories,
    "percents": lambda k: _array(_number(k), 1, k.length),
    "section": lambda k: _object(k.path),
    "list": _list,
}


def _description(k: Key) -> str:
    return f"{k.doc} ({k.unit})" if k.unit else k.doc


def _schema(k: Key) -> dict[str, Any]:
    out = {"description": _description(k), **_BODY[k.type](k)}
    if k.default not in (REQUIRED, UNSET):
        out["default"] = k.default
    return out


def json_schema() -> dict[str, Any]:
    """The JSON Schema of a study config (draft 2020-12)."""
    return {
        "$schema": DRAFT,
        "title": "sdre study config",
        "description": "One sdre study (a YAML file); made by `sdre schema` from sdre_cli/study/keys.py.",
        **_object(""),
    }


def schema_text() -> str:
    """:func:`json_schema` as the text ``sdre schema`` prints and the repository keeps."""
    return json.dumps(json_schema(), indent=2) + "\n"


# ---------------------------------------------------------------- the README's table

_TYPE_TEXT = {
    "number": "number",
    "integer": "integer",
    "name": "name",
    "choice": "one of",
    "boolean": "true/false",
    "vector": "{length} numbers",
    "matrix": "3x3 numbers",
    "grid": "list, or 3 lists",
    "torque": "number, or 3",
    "trajectories": "all, none or N",
    "percents": "list of numbers",
    "section": "mapping",
    "list": "list",
}


def _num(x: float) -> str:
    if isinstance(x, int) and abs(x) >= 2**31 - 2:
        return f"{x:_}".replace("_", ",") if x < 10**12 else f"2^{x.bit_length()} - 1"
    return f"{x:g}"


def _range(k: Key) -> str:
    """The tightest bounds as an interval: ``(0, 1e+06]``, ``[1e-14, 1)``, ``>= 0``."""
    low = [(v, "(") for v in (k.gt,) if v is not None] + [(v, "[") for v in (k.ge,) if v is not None]
    high = [(v, ")") for v in (k.lt,) if v is not None] + [(v, "]") for v in (k.le,) if v is not None]
    lo = max(low, key=lambda p: (p[0], p[1] == "("), default=None)
    hi = min(high, key=lambda p: (p[0], p[1] == "]"), default=None)
    if k.type == "choice" or (k.type == "list" and k.choices):
        return ", ".join(f"`{c}`" for c in k.choices)
    if lo and hi:
        return f"{lo[1]}{_num(lo[0])}, {_num(hi[0])}{hi[1]}"
    if lo:
        return f"{'>' if lo[1] == '(' else '>='} {_num(lo[0])}"
    if hi:
        return f"{'<' if hi[1] == ')' else '<='} {_num(hi[0])}"
    return ""


def _default(k: Key) -> str:
    if k.default is REQUIRED:
        return "required"
    if k.default is UNSET:
        return "unset"
    return f"`{json.dumps(k.default)}`"


def config_table() -> str:
    """The README's configuration table (Markdown), one row per declared key."""
    rows = ["| key | type | default | bounds | unit | description |", "| --- | --- | --- | --- | --- | --- |"]
    for k in KEYS:
        kind = _TYPE_TEXT[k.type].format(length=k.length)
        cells = [f"`{k.path}`", kind, _default(k), _range(k), k.unit, k.doc]
        rows.append("| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |")
    return "\n".join(rows) + "\n"
