"""Reading one mapping of a parsed config, naming every problem by its field path.

Every error is one line, ``<file>: <field path>: <problem>``; unknown keys are errors, so a
typo is never silently ignored; every number is finite and within its declared bounds.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from sdre_cli.errors import ConfigError
from sdre_cli.study.keys import KEY, KEYS, NAME_PATTERN, REQUIRED, UNSET, Key
from sdre_cli.study.quoting import format_number, join_path, short_repr

_DECLARED: Any = object()
"""A method's default argument: the key's declared default."""


class Fields:
    """Reads one mapping of the YAML, naming every problem by its path.

    Parameters
    ----------
    data : Any
        The mapping (anything else is refused).
    path : str
        Its field path in the file (``cases[2]``), for the messages.
    source : str
        The file, for the messages.
    decl : str
        Its path among the declarations (``cases[]``); every key read is declared there, and
        takes its type, bounds and default from :data:`~sdre_cli.study.keys.KEYS`.
    """

    def __init__(self, data: Any, path: str, source: str, decl: str | None = None):
        self.path = path
        self.source = source
        self.decl = path if decl is None else decl
        if not isinstance(data, dict):
            self.fail(path, f"must be a mapping, got {short_repr(data)}")
        self.data = data
        self.used: set[str] = set()

    def fail(self, path: str, msg: str):
        raise ConfigError(f"{self.source}: {path or '<top>'}: {msg}")

    def sub(self, key: str) -> str:
        return join_path(self.path, key)

    def key(self, key: str) -> Key:
        """The declaration of ``key`` in this mapping."""
        return KEY[f"{self.decl}.{key}" if self.decl else key]

    def get(self, key: str, default: Any = _DECLARED) -> Any:
        """The raw value of ``key``, else ``default`` (the declared one; None for an unset optional key)."""
        self.used.add(key)
        if key in self.data:
            return self.data[key]
        if default is _DECLARED:
            default = self.key(key).default
        if default is UNSET:
            return None
        if default is REQUIRED or default is ...:
            self.fail(self.sub(key), "is required")
        return default

    def number(self, key: str, default: Any = _DECLARED, **bounds: float) -> float:
        """``key`` as a finite float within its declared bounds (or those given)."""
        k = self.key(key)
        limits = {"gt": k.gt, "ge": k.ge, "lt": k.lt, "le": k.le, **bounds}
        return number(self.get(key, default), self.sub(key), self.fail, **limits)

    def integer(self, key: str, default: Any = _DECLARED) -> int:
        """``key`` as an int (not a bool) within its declared bounds."""
        k = self.key(key)
        value = self.get(key, default)
        path = self.sub(key)
        if isinstance(value, bool) or not isinstance(value, int):
            self.fail(path, f"must be an integer, got {short_repr(value)}")
        if k.ge is not None and value < k.ge:
            self.fail(path, f"must be >= {k.ge}, got {short_repr(value)}")
        if k.le is not None and value > k.le:
            self.fail(path, f"must be <= {k.le:_}, got {short_repr(value)}")
        return int(value)

    def string(self, key: str, default: Any = _DECLARED) -> str:
        """``key`` as one of its declared choices, or as a safe name."""
        choices = self.key(key).choices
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

    def boolean(self, key: str) -> bool:
        """``key`` as true or false."""
        value = self.get(key)
        if not isinstance(value, bool):
            self.fail(self.sub(key), f"must be true or false, got {short_repr(value)}")
        return value

    def vector(self, key: str, default: Any = _DECLARED) -> np.ndarray:
        """``key`` as its declared number of finite numbers."""
        return vector(self.get(key, default), self.sub(key), self.key(key).length, self.fail)

    def section(self, key: str, default: Any = _DECLARED) -> Fields:
        """The mapping under ``key``."""
        return Fields(self.get(key, default), self.sub(key), self.source, self.key(key).path)

    def entry(self, key: str, i: int, value: Any) -> Fields:
        """Entry ``i`` (the mapping ``value``) of the list under ``key``."""
        return Fields(value, f"{self.sub(key)}[{i}]", self.source, self.key(key).path + "[]")

    def read(self, key: str) -> Any:
        """``key`` read by its declared type (one of the plain types), or None for an unset optional key."""
        k = self.key(key)
        if k.default is UNSET and key not in self.data:
            self.used.add(key)
            return None
        reader = {
            "number": self.number,
            "integer": self.integer,
            "name": self.string,
            "choice": self.string,
            "boolean": self.boolean,
            "vector": self.vector,
        }[k.type]
        return reader(key)

    def values(self) -> dict[str, Any]:
        """Every declared key of this mapping, read by :meth:`read` in declaration order.

        For a section of plain keys only (``simulation``): a key declared there is read with
        no more code, and its dataclass gets it by name.
        """
        prefix = f"{self.decl}." if self.decl else ""
        names = [k.name for k in KEYS if k.parent == self.decl and k.path.startswith(prefix)]
        return {name: self.read(name) for name in names}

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


Bound = float | None
"""A bound of :func:`number`; None: none."""


def number(
    value: Any, path: str, fail, *, gt: Bound = None, ge: Bound = None, lt: Bound = None, le: Bound = None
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
