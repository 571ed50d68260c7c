"""The hardened YAML reader: a config file's text and its one YAML document, within bounds.

Hostile input gets one line, never a traceback or a hang: the file must be a regular file of
at most :data:`MAX_CONFIG_BYTES` of strict UTF-8; the YAML is composed into a node graph whose
depth, node count and alias expansion are bounded before any Python object is built; duplicate
keys and anchors are errors. What the document means is :mod:`sdre_cli.study.config`'s business.
"""

from __future__ import annotations

import os
import re
import stat
from pathlib import Path
from typing import Any

import yaml

from sdre_cli.errors import ConfigError
from sdre_cli.study.quoting import cut, join_path, short_repr

MAX_CONFIG_BYTES = 1_000_000
"""Largest config file (bytes) that is read at all."""

MAX_YAML_NODES = 100_000
"""Most nodes of the YAML tree, counting every alias as a full copy of its anchor."""

MAX_YAML_DEPTH = 100
"""Deepest nesting of YAML collections."""

MAX_INT_DIGITS = 1000
"""Longest integer literal (characters) the YAML loader converts."""

_BAD_VALUE_ERRORS = (ValueError, TypeError, ArithmeticError, AttributeError, LookupError)
"""What PyYAML's safe constructors raise on a malformed value besides :class:`yaml.YAMLError`
(``!!int zz``: ValueError, ``!!timestamp x``: AttributeError, ``2001-13-45``: ValueError)."""

_TOO_DEEP = f"nested more than {MAX_YAML_DEPTH} levels deep"

_FLOAT_WITHOUT_DOT = re.compile(r"^[-+]?[0-9][0-9_]*(?:\.[0-9_]*)?[eE][-+]?[0-9]+$")
"""YAML 1.2 floats that YAML 1.1 (PyYAML) reads as strings: ``1e-7``, ``2E5``, ``1.0e300``."""


try:  # libyaml's event parser (with this module's Python composer) is ten times faster
    from yaml._yaml import CParser as _CParser
except ImportError:  # pragma: no cover - PyYAML without libyaml
    _CParser = None

_PARSER_BASES = (_CParser,) if _CParser is not None else (yaml.reader.Reader, yaml.scanner.Scanner, yaml.parser.Parser)


class _Loader(yaml.composer.Composer, *_PARSER_BASES, yaml.constructor.SafeConstructor, yaml.resolver.Resolver):
    """A bounded safe YAML loader: libyaml's (or PyYAML's) event parser, PyYAML's Python
    composer, :class:`yaml.constructor.SafeConstructor`.

    Composition stops past :data:`MAX_YAML_DEPTH` levels of nesting or
    :data:`MAX_YAML_NODES` composed nodes; :meth:`check_tree` then walks the node
    graph once (each distinct node once, however many aliases point at it) to
    refuse alias expansions past :data:`MAX_YAML_NODES` nodes, recursive aliases
    and duplicate keys, before any Python object is built. Integer literals
    longer than :data:`MAX_INT_DIGITS` characters are refused, and YAML 1.2
    floats without a dot (``1e-7``) are floats.
    """

    def __init__(self, text: str, source: str):
        if _CParser is not None:
            _CParser.__init__(self, text)
        else:  # pragma: no cover
            yaml.reader.Reader.__init__(self, text)
            yaml.scanner.Scanner.__init__(self)
            yaml.parser.Parser.__init__(self)
        yaml.composer.Composer.__init__(self)
        yaml.constructor.SafeConstructor.__init__(self)
        yaml.resolver.Resolver.__init__(self)
        self.source = source
        self._depth = 0
        self._composed = 0

    def compose_node(self, parent, index):
        self._composed += 1
        if self._composed > MAX_YAML_NODES:
            mark = self.peek_event().start_mark
            raise yaml.composer.ComposerError(None, None, f"more than {MAX_YAML_NODES} nodes", mark)
        if self._depth >= MAX_YAML_DEPTH:
            mark = self.peek_event().start_mark
            raise yaml.composer.ComposerError(None, None, _TOO_DEEP, mark)
        # The alias and anchor checks are this module's, before PyYAML's own, so the
        # sentence does not depend on the PyYAML release.
        event = self.peek_event()
        if isinstance(event, yaml.AliasEvent) and event.anchor not in self.anchors:
            raise yaml.composer.ComposerError(
                None, None, f"undefined alias *{cut(str(event.anchor), 60)}", event.start_mark
            )
        if not isinstance(event, yaml.AliasEvent) and event.anchor is not None and event.anchor in self.anchors:
            first = self.anchors[event.anchor].start_mark.line + 1
            problem = f"duplicate anchor &{cut(str(event.anchor), 60)} (first at line {first})"
            raise yaml.composer.ComposerError(None, None, problem, event.start_mark)
        self._depth += 1
        try:
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1

    def construct_object(self, node, deep=False):
        try:
            return super().construct_object(node, deep=deep)
        except yaml.YAMLError:
            raise
        except _BAD_VALUE_ERRORS:
            kind = cut(str(node.tag).rsplit(":", 1)[-1], 40)
            value = f" {short_repr(node.value, 60)}" if isinstance(node, yaml.ScalarNode) else ""
            raise yaml.constructor.ConstructorError(None, None, f"not a valid {kind}{value}", node.start_mark) from None

    def construct_yaml_int(self, node):
        if len(node.value) > MAX_INT_DIGITS:
            raise yaml.constructor.ConstructorError(
                None, None, f"integer of {len(node.value)} characters (at most {MAX_INT_DIGITS})", node.start_mark
            )
        return yaml.constructor.SafeConstructor.construct_yaml_int(self, node)

    def fail(self, path: str, msg: str):
        raise ConfigError(f"{self.source}: {path or '<top>'}: {msg}")

    def check_tree(self, root: yaml.Node) -> None:
        """Refuse alias expansion past :data:`MAX_YAML_NODES`, recursive aliases and duplicate keys.

        Iterative depth-first walk with one count per distinct node, so its
        cost is linear in the size of the file whatever the aliases expand to.
        """
        counts: dict[int, int] = {}
        open_nodes: set[int] = set()
        stack: list[tuple[yaml.Node, str, bool]] = [(root, "", False)]
        while stack:
            node, path, closing = stack.pop()
            nid = id(node)
            if closing:
                open_nodes.discard(nid)
                total = 1 + sum(counts[id(c)] for _, c in _children(node, path))
                if total > MAX_YAML_NODES:
                    self.fail(path, f"YAML aliases expand this value to more than {MAX_YAML_NODES} nodes")
                counts[nid] = total
                continue
            if nid in counts:
                continue
            open_nodes.add(nid)
            stack.append((node, path, True))
            if isinstance(node, yaml.MappingNode):
                self._check_keys(node, path)
            for child_path, child in reversed(_children(node, path)):  # reversed: visit in file order
                if id(child) in open_nodes:
                    self.fail(child_path, "recursive YAML alias (a value that contains itself)")
                if id(child) not in counts:
                    stack.append((child, child_path, False))

    def _check_keys(self, node: yaml.MappingNode, path: str) -> None:
        seen: dict[Any, yaml.Node] = {}
        for key_node, _ in node.value:
            if not isinstance(key_node, yaml.ScalarNode) or key_node.tag == "tag:yaml.org,2002:merge":
                continue
            key = self.construct_object(key_node, deep=True)
            try:
                first = seen.setdefault(key, key_node)
            except TypeError:  # unhashable: the constructor reports it
                continue
            if first is not key_node:
                self.fail(
                    join_path(path, key),
                    f"duplicate key at {_where(key_node.start_mark)} (first at {_where(first.start_mark)})",
                )


_Loader.add_constructor("tag:yaml.org,2002:int", _Loader.construct_yaml_int)
_Loader.add_implicit_resolver("tag:yaml.org,2002:float", _FLOAT_WITHOUT_DOT, list("-+0123456789"))


def _where(mark) -> str:
    return f"line {mark.line + 1}, column {mark.column + 1}"


def _children(node: yaml.Node, path: str):
    """``(path, child)`` of every child node (mapping keys share the mapping's path)."""
    if isinstance(node, yaml.SequenceNode):
        return [(f"{path}[{i}]", c) for i, c in enumerate(node.value)]
    if isinstance(node, yaml.MappingNode):
        out = []
        for k, v in node.value:
            out.append((path, k))
            key = k.value if isinstance(k, yaml.ScalarNode) else "?"
            out.append((join_path(path, key), v))
        return out
    return []


def parse_yaml(text: str, source: str = "<config>") -> Any:
    """Parse one YAML document within the limits of this module (see :class:`_Loader`).

    Raises
    ------
    ConfigError
        ``<source>: not valid YAML at line L, column C: <problem>``, or naming the
        field path of an alias bomb, a recursive alias or a duplicate key.
    """
    loader = None
    try:
        loader = _Loader(text, source)  # PyYAML's reader checks the characters here
        node = loader.get_single_node()
        if node is None:
            return None
        loader.check_tree(node)
        return loader.construct_document(node)
    except yaml.reader.ReaderError as exc:
        # libyaml counts the position in bytes of UTF-8, PyYAML in characters.
        before = text.encode("utf-8", "surrogatepass")[: exc.position] if _CParser is not None else text[: exc.position]
        line = before.count(b"\n" if _CParser is not None else "\n") + 1
        raise ConfigError(
            f"{source}: not valid YAML at line {line}: unacceptable character #x{exc.character:04x}"
        ) from None
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        problem = exc.problem or exc.context or "malformed"
        if isinstance(exc, yaml.scanner.ScannerError) and "nesting depth" in (exc.problem or ""):
            # libyaml >= 0.2.6 (PyYAML >= 6.0.5) scans ahead and stops at its own limit of
            # 1000 levels, before the composer's check of MAX_YAML_DEPTH sees the nodes:
            # past 1000 levels the file is past ours too, so it gets this module's sentence.
            problem = _TOO_DEEP
        elif exc.problem and exc.context:
            started = f" at line {exc.context_mark.line + 1}" if exc.context_mark else ""
            problem = f"{exc.problem} ({exc.context}{started})"
        raise ConfigError(f"{source}: not valid YAML{where}: {cut(problem, 150)}") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{source}: not valid YAML: {cut(str(exc), 150)}") from None
    except RecursionError:
        raise ConfigError(f"{source}: not valid YAML: nested too deeply") from None
    except _BAD_VALUE_ERRORS as exc:
        raise ConfigError(f"{source}: not valid YAML: bad value: {cut(str(exc), 150)}") from None
    finally:
        if loader is not None:
            loader.dispose()


def read_config_text(path: str | Path) -> str:
    """The text of a config file: a regular file (or a symlink to one) of at most
    :data:`MAX_CONFIG_BYTES` (1 MB) of strict UTF-8.

    Raises
    ------
    ConfigError
        When the file is missing, unreadable, not a regular file, too large or not UTF-8.
    """
    p = Path(path)
    try:
        # O_NONBLOCK: a FIFO opens at once instead of waiting for a writer, and is then
        # refused by the fstat below, as is a device, a directory or a socket.
        fd = os.open(p, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
        try:
            mode = os.fstat(fd).st_mode
            if not stat.S_ISREG(mode):
                raise ConfigError(f"{p}: config must be a regular file (or a symlink to one), not {_file_kind(mode)}")
            os.set_blocking(fd, True)
            with os.fdopen(fd, "rb", closefd=False) as fh:
                raw = fh.read(MAX_CONFIG_BYTES + 1)
        finally:
            os.close(fd)
    except FileNotFoundError:
        raise ConfigError(f"{p}: config file not found") from None
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read config file: {exc.strerror or exc}") from None
    except ValueError as exc:  # e.g. a NUL in the path
        raise ConfigError(f"{p}: cannot read config file: {cut(str(exc), 80)}") from None
    if len(raw) > MAX_CONFIG_BYTES:
        raise ConfigError(f"{p}: config file is larger than {MAX_CONFIG_BYTES:_} bytes (1 MB); refusing to read it")
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = raw.count(b"\n", 0, exc.start) + 1
        raise ConfigError(
            f"{p}: not valid UTF-8 at line {line} (byte {exc.start}: {raw[exc.start : exc.start + 1]!r})"
        ) from None


def _file_kind(mode: int) -> str:
    """What a non-regular file is, for a refusal."""
    kinds = [
        (stat.S_ISDIR, "a directory"),
        (stat.S_ISFIFO, "a FIFO (named pipe)"),
        (stat.S_ISCHR, "a character device"),
        (stat.S_ISBLK, "a block device"),
        (stat.S_ISSOCK, "a socket"),
    ]
    return next((what for test, what in kinds if test(mode)), "a special file")
