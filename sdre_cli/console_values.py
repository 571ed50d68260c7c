"""Command-line values converted without importing pydantic, where pydantic would only convert them.

typer >= 0.29 coerces the value of every parameter (its default too) through a pydantic
``TypeAdapter``, and importing pydantic costs about 0.1 s of the start-up of every command (a
warm ``sdre simulate`` takes about 1 s in all). Most values need no validation: no value, a
default already of the parameter's type, a path, a text, an integer written in decimal digits.
:func:`fast_values` gives each plain parameter of a command a coercion that converts those as
typer's own does (a path is still checked by typer's own ``coerce_cli_path``, against the same
``exists``/``readable`` options), and hands every other value, with its error message, to typer's
own coercion, built the first time one comes. With a typer that has no such coercion (older ones
parse with click's types) nothing changes.
"""

from __future__ import annotations

import functools
import typing
from pathlib import Path
from typing import Any

_DIGITS_MAX = 18
"""Longest decimal integer converted here (below 2**63); a longer one goes to pydantic, as before."""


def _decimal(text: str) -> bool:
    """Whether ``text`` is an integer in plain ASCII decimal digits, at most :data:`_DIGITS_MAX` of them."""
    return 0 < len(text) <= _DIGITS_MAX and text.isascii() and text.isdigit()


def _plain_type(param) -> type | None:
    """The parameter's type when it is a plain ``Path``, ``str``, ``int``, ``float`` or ``bool`` (or
    ``Optional`` of one) with no constraint of typer's; else None."""
    desc = getattr(param, "type_descriptor", None)
    info = getattr(desc, "parameter_info", None)
    if desc is None or info is None or desc.file_annotation is not None:
        return None
    if param.multiple or param.nargs != 1:
        return None
    if any(getattr(info, k, None) is not None for k in ("parser", "min", "max", "path_type")):
        return None
    base = desc.annotation
    if base not in (Path, str, int, float, bool) or desc.validation_annotation not in (base, typing.Optional[base]):
        return None
    return base


class _PlainCoercion:
    """Converts the values of one parameter of type ``base`` that need no pydantic; hands the others
    to typer's own coercion (:func:`typer._coercion.build_runtime_param`)."""

    def __init__(self, param, base: type):
        self._param, self._base, self._full = param, base, None

    def coerce(self, value: Any, param, ctx) -> Any:
        base = self._base
        if value is None:  # as typer's RuntimeParam.coerce (a missing required value is raised after)
            return None
        if base is Path and isinstance(value, (str, Path)) and value != "":
            from typer._param_types import coerce_cli_path

            # A Path already: typer's own checks of the path (exists, readable, ...) without pydantic.
            info = self._param.type_descriptor.parameter_info
            return coerce_cli_path(Path(value), info, path_type=Path, param=param, ctx=ctx)
        if base is str and isinstance(value, str):
            return value
        if base is int and type(value) is int:
            return value
        if base is int and isinstance(value, str) and _decimal(value):
            return int(value)
        if base is float and type(value) is float:
            return value
        if base is bool and type(value) is bool:  # typer passes a flag's bool itself; ``--help``'s comes here
            return value
        if self._full is None:
            from typer._coercion import build_runtime_param

            self._full = build_runtime_param(self._param.type_descriptor)
        return self._full.coerce(value, param=param, ctx=ctx)


@functools.cache
def _typer_has_its_coercion() -> bool:
    """Whether typer's modules that :class:`_PlainCoercion` calls are where it expects them (found, not
    imported: one of them imports pydantic). A typer that moves them keeps its own coercion throughout."""
    from importlib.util import find_spec

    try:
        return all(find_spec(m) is not None for m in ("typer._coercion", "typer._param_types"))
    except (ImportError, ValueError):
        return False


def fast_values(params) -> None:
    """Give every plain parameter of ``params`` (a click command's) the coercion of this module,
    when typer coerces through pydantic (its parameters have ``_runtime_param``)."""
    if not _typer_has_its_coercion():
        return
    for p in params:
        if getattr(p, "_runtime_param", 0) is None and hasattr(p, "get_runtime_param"):
            base = _plain_type(p)
            if base is not None:
                p._runtime_param = _PlainCoercion(p, base)
