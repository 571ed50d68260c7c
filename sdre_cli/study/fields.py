"""Reading one mapping of a parsed config, naming every problem by its field path.

Every error is one line, ``<file>: <field path>: <problem>``; unknown keys are errors, so a
typo is never silently ignored; every number is finite and within its declared bounds.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from sdre_cli.errors import ConfigError
from sdre_cli.study.keys import NAME_PATTERN
from sdre_cli.study.quoting import format_number, join_path, short_repr


class Fields:
    """Reads one mapping of the YAML, naming every problem by its path."""

    def __init__(self, data: Any, path: str, source: str):
        self.path = path
        self.source = source
        if not isinstance(data, dict):
            self.fail(path, f"must be a mapping, got {short_repr(data)}")
        self.data = data
        self.used: set[str] = set()

    def fail(self, path: str, msg: str):
        raise ConfigError(f"{self.source}: {path or '<top>'}: {msg}")

    def sub(self, key: str) -> str:
        return join_path(self.path, key)

    def get(self, key: str, default: Any = ..., required: bool = True) -> Any:
        self.used.add(key)
        if key in self.data:
            return self.data[key]
        if default is not ...:
            return default
        self.fail(self.sub(key), "is required")

    def number(
        self,
        key: str,
        default: Any = ...,
        *,
        gt: float | None = None,
        ge: float | None = None,
        lt: float | None = None,
        le: float | None = None,
    ) -> float:
        return number(self.get(key, default), self.sub(key), self.fail, gt=gt, ge=ge, lt=lt, le=le)

    def integer(self, key: str, default: Any = ..., *, ge: int | None = None, le: int | None = None) -> int:
        value = self.get(key, default)
        path = self.sub(key)
        if isinstance(value, bool) or not isinstance(value, int):
            self.fail(path, f"must be an integer, got {short_repr(value)}")
        if ge is not None and value < ge:
            self.fail(path, f"must be >= {ge}, got {short_repr(value)}")
        if le is not None and value > le:
            self.fail(path, f"must be <= {le:_}, got {short_repr(value)}")
        return int(value)

    def string(self, key: str, default: Any = ..., choices: tuple[str, ...] | None = None) -> str:
        value = self.get(key, default)
        path = self.sub(key)
        if not isinstance(value, str) or not value.strip():
            self.fail(path, f"must be a non-empty string, got {short_repr(value)}")
        if choices is not None and value not in choices:
            self.fail(path, f"must be one of {', '.join(choices)}; got {short_repr(value)}")
        if choices is None:
            problem = name_problem(value)
            if problem is not None:
                self.fail(path, problem)
        return value

    def vector(self, key: str, length: int | None = None, default: Any = ...) -> np.ndarray:
        value = self.get(key, default)
        return vector(value, self.sub(key), length, self.fail)

    def section(self, key: str, default: Any = ...) -> Fields:
        return Fields(self.get(key, default), self.sub(key), self.source)

    def done(self) -> None:
        extra = sorted(set(self.data) - self.used, key=short_repr)
        if extra:
            self.fail(self.sub(extra[0]), "unknown key")


def name_problem(name: str) -> str | None:
    """Say why ``name`` is not a safe study, case or level name, or ``None`` if it is.

    A safe name matches :data:`NAME_PATTERN` (1 to 100 ASCII letters, digits,
    ``.``, ``_``, ``-``) and is not ``.`` or ``..``: it is used as a directory
    and file name.
    """
    if not NAME_PATTERN.fullmatch(name) or name in (".", ".."):
        return f"must be 1 to 100 ASCII letters, digits, '.', '_' or '-' (and not '.' or '..'); got {short_repr(name)}"
    return None


def number(
    value: Any,
    path: str,
    fail,
    *,
    gt: float | None = None,
    ge: float | None = None,
    lt: float | None = None,
    le: float | None = None,
) -> float:
    """``value`` as a finite float within the given bounds (checked in that order), or ``fail``."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        fail(path, f"must be a finite number, got {short_repr(value)}")
    try:
        x = float(value)
    except OverflowError:
        x = math.inf
    if not math.isfinite(x):
        fail(path, f"must be a finite number, got {short_repr(value)}")
    if gt is not None and not x > gt:
        fail(path, f"must be > {format_number(gt)}, got {format_number(value)}")
    if ge is not None and not x >= ge:
        fail(path, f"must be >= {format_number(ge)}, got {format_number(value)}")
    if lt is not None and not x < lt:
        fail(path, f"must be < {format_number(lt)}, got {format_number(value)}")
    if le is not None and not x <= le:
        fail(path, f"must be <= {format_number(le)}, got {format_number(value)}")
    return x


def vector(value: Any, path: str, length: int | None, fail) -> np.ndarray:
    if not isinstance(value, (list, tuple)):
        fail(path, f"must be a list of numbers, got {short_repr(value)}")
    out = [number(v, f"{path}[{i}]", fail) for i, v in enumerate(value)]
    if length is not None and len(out) != length:
        fail(path, f"must have {length} entries, got {len(out)}")
    return np.array(out, dtype=float)
