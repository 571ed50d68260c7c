"""Quoting a user's values in one-line error messages: short, bounded in time, and exact.

A refusal quotes what it refuses; a 1 MB string, a 400-digit integer or a list of 100,000
items must still give one short line, and a quoted bound must read back as the same number.
"""

from __future__ import annotations

import math
import re
import reprlib
from typing import Any

import numpy as np


class _ShortRepr(reprlib.Repr):
    """:mod:`reprlib` with small limits and no giant integers (``repr`` of one raises past 4300 digits)."""

    def __init__(self) -> None:
        super().__init__()
        self.maxlevel = 3
        self.maxstring = 60
        self.maxother = 60
        self.maxlong = 40
        self.maxlist = self.maxtuple = 6
        self.maxdict = self.maxset = self.maxfrozenset = 4

    def repr_int(self, x: int, level: int) -> str:
        if x.bit_length() > 128:
            return f"<integer of about {int(x.bit_length() * math.log10(2)) + 1} digits>"
        return super().repr_int(x, level)


_SHORT_REPR = _ShortRepr()
SHORT_REPR_CHARS = 80
"""Longest quoted value in an error message (characters)."""


def short_repr(value: Any, limit: int = SHORT_REPR_CHARS) -> str:
    """``repr(value)`` cut to about ``limit`` characters, on one line, in bounded time.

    Use it wherever an error message quotes a user's value: a 1 MB string, a
    400-digit integer or a list of 100,000 items gives a short, single line.
    """
    return cut(_SHORT_REPR.repr(value), limit)


def cut(text: str, limit: int) -> str:
    """``text`` on one line, cut to ``limit`` characters (ending in ``...`` when cut)."""
    text = " ".join(str(text).splitlines())
    return text if len(text) <= limit else text[: limit - 3] + "..."


_PLAIN_KEY = re.compile(r"[A-Za-z0-9_.-]{1,60}")


def _key_text(key: Any) -> str:
    """A mapping key as a component of a field path (quoted and cut unless it is a plain name)."""
    if isinstance(key, str) and _PLAIN_KEY.fullmatch(key):
        return key
    return short_repr(key, 60)


def join_path(path: str, key: Any) -> str:
    """The field path of ``key`` inside the mapping at ``path`` (``simulation.rtol``)."""
    k = _key_text(key)
    return f"{path}.{k}" if path else k


def format_number(x: Any) -> str:
    """A number as message text that reads back as the same value, so that a refusal never
    contradicts itself ("must be <= 180, got 180"): compact where that is exact (``180``,
    ``1e-07``), else the shortest round-trip repr (``180.0001``); an integer as given (cut
    by :func:`short_repr`)."""
    if isinstance(x, (int, np.integer)) and not isinstance(x, bool):
        return short_repr(int(x))
    x = float(x)
    text = f"{x:g}"
    return text if not math.isfinite(x) or float(text) == x else repr(x)
