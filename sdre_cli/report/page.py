"""The report's pages: one outline of sections, rendered as ``index.html`` and as ``summary.md``.

Each section module returns a :class:`Section` of blocks (:class:`Text`, :class:`Items`,
:class:`Table`, :class:`Figure`, :class:`Files`) and subsections; :func:`html_page` and
:func:`markdown_page` render the same outline, so that a new section is one new piece and the two
pages never disagree. The HTML page opens with a table of contents whose entries link the
sections' anchors. A table wider than :data:`MAX_COLUMNS` is split into several, each repeating its
key columns, so that every table fits a 1280 px page. Numbers are shown to significant digits
(:func:`cell`).
"""

from __future__ import annotations

import html
import math
import re
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from sdre_cli.report.text import fmt_value

MAX_COLUMNS = 12
"""Widest table shown: wider ones are split (:func:`split_columns`)."""


@dataclass
class Text:
    """A paragraph; ``warn``: shown as a warning."""

    text: str
    warn: bool = False


@dataclass
class Items:
    """A bulleted list."""

    lines: list[str]
    warn: bool = False


@dataclass
class Table:
    """A table; its first ``keys`` columns are repeated in each part when it is split."""

    df: pd.DataFrame
    keys: int = 1


@dataclass
class Figure:
    """An image of the report directory, with its caption (also its alt text)."""

    src: str
    caption: str


@dataclass
class Files:
    """``File(s): a, b.`` linking files of the report directory."""

    names: list[str]


@dataclass
class Section:
    """A titled part of the page: its ``anchor`` (HTML id), blocks, then subsections."""

    anchor: str
    title: str
    blocks: list = field(default_factory=list)
    subsections: list[Section] = field(default_factory=list)


def anchor(*parts: str) -> str:
    """An HTML id from ``parts``: lower-case letters, digits and dashes."""
    return re.sub(r"[^a-z0-9]+", "-", "-".join(parts).lower()).strip("-") or "section"


_SUPERSCRIPT = str.maketrans("-0123456789", "⁻⁰¹²³⁴⁵⁶⁷⁸⁹")


def cell(v: object, digits: int = 4) -> str:
    """A table cell's text: numbers to ``digits`` significant digits without float noise, very small
    or large ones as ``1.5×10⁻⁶`` (which does not wrap as ``1e-`` / ``06`` does); the words of
    :func:`~sdre_cli.report.text.fmt_value` otherwise (``n/a``, ``never``)."""
    if isinstance(v, (bool, np.bool_)):
        return "yes" if v else "no"
    if isinstance(v, (float, np.floating)) and math.isfinite(v) and v != 0:
        text = format(float(v), f".{digits}g")
        if "e" in text:
            mantissa, exp = text.split("e")
            power = "10" + str(int(exp)).translate(_SUPERSCRIPT)
            return power if mantissa == "1" else f"{mantissa}×{power}"
        return text
    return fmt_value(v)


def split_columns(df: pd.DataFrame, keys: int = 1, width: int = MAX_COLUMNS) -> list[pd.DataFrame]:
    """``df`` as tables of at most ``width`` columns, each starting with its first ``keys`` columns."""
    if len(df.columns) <= width:
        return [df]
    key, rest = list(df.columns[:keys]), list(df.columns[keys:])
    step = width - len(key)
    return [df[key + rest[i : i + step]] for i in range(0, len(rest), step)]


# ----------------------------------------------------------------------------------------------- HTML

STYLE = """
body { font-family: sans-serif; max-width: 1200px; margin: 2em auto; padding: 0 1em; color: #222; }
table { border-collapse: collapse; margin: 1em 0; font-size: 0.9em; }
th, td { border: 1px solid #bbb; padding: 0.3em 0.6em; text-align: right; }
td { white-space: nowrap; }
th { background: #f0f0f0; }
figure { margin: 1em 0; } img { max-width: 100%; border: 1px solid #ddd; }
.warn { color: #a00; font-weight: bold; }
.fail { color: #a00; font-weight: bold; }
nav ul { columns: 2; }
"""


def html_table(df: pd.DataFrame, keys: int = 1) -> str:
    """``df`` as HTML table(s) of at most :data:`MAX_COLUMNS` columns; a ``FAIL`` cell is marked."""
    out = []
    for part in split_columns(df, keys):
        head = "".join(f"<th>{html.escape(str(c))}</th>" for c in part.columns)
        body = "".join(
            "<tr>" + "".join(_td(cell(v)) for v in row) + "</tr>" for row in part.itertuples(index=False, name=None)
        )
        out.append(f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>")
    return "\n".join(out)


def _td(text: str) -> str:
    mark = ' class="fail"' if "FAIL" in text else ""
    return f"<td{mark}>{html.escape(text)}</td>"


def _html_block(b) -> str:
    esc = html.escape
    warn = " class='warn'" if getattr(b, "warn", False) else ""
    if isinstance(b, Text):
        return f"<p{warn}>{esc(b.text)}</p>"
    if isinstance(b, Items):
        return f"<ul{warn}>" + "".join(f"<li>{esc(line)}</li>" for line in b.lines) + "</ul>"
    if isinstance(b, Table):
        return html_table(b.df, b.keys)
    if isinstance(b, Figure):
        return (
            f'<figure><img src="{esc(b.src)}" alt="{esc(b.caption)}"><figcaption>{esc(b.caption)}</figcaption></figure>'
        )
    if isinstance(b, Files):
        links = ", ".join(f'<a href="{esc(n)}">{esc(n)}</a>' for n in b.names)
        return f"<p>File{'s' if len(b.names) > 1 else ''}: {links}.</p>"
    raise TypeError(f"not a page block: {b!r}")


def _html_section(s: Section, depth: int) -> str:
    h = f"h{min(depth, 6)}"
    parts = [f'<section id="{s.anchor}">', f"<{h}>{html.escape(s.title)}</{h}>"]
    parts += [_html_block(b) for b in s.blocks]
    parts += [_html_section(sub, depth + 1) for sub in s.subsections]
    return "\n".join(parts + ["</section>"])


def _toc(sections: list[Section], depth: int = 0) -> str:
    if not sections:
        return ""
    items = []
    for s in sections:
        sub = _toc(s.subsections, depth + 1) if depth < 1 else ""
        items.append(f'<li><a href="#{s.anchor}">{html.escape(s.title)}</a>{sub}</li>')
    return "<ul>" + "".join(items) + "</ul>"


def _unique(sections: list[Section], seen: set[str]) -> None:
    """Make every anchor unique (two case names may reduce to one id), in place."""
    for s in sections:
        base, k = s.anchor, 2
        while s.anchor in seen:
            s.anchor, k = f"{base}-{k}", k + 1
        seen.add(s.anchor)
        _unique(s.subsections, seen)


def html_page(title: str, sections: list[Section]) -> str:
    """``index.html``: the title, a table of contents (sections and their subsections), the sections."""
    esc = html.escape
    _unique(sections, {"contents"})
    body = "\n".join(_html_section(s, 2) for s in sections)
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8">
<title>{esc(title)}</title>
<style>{STYLE}</style></head><body>
<h1>{esc(title)}</h1>
<nav id="contents"><h2>Contents</h2>{_toc(sections)}</nav>
{body}
</body></html>
"""


# ------------------------------------------------------------------------------------------- Markdown


def md_table(df: pd.DataFrame, keys: int = 1) -> str:
    """``df`` as Markdown table(s) of at most :data:`MAX_COLUMNS` columns."""
    out = []
    for part in split_columns(df, keys):
        lines = ["| " + " | ".join(str(c) for c in part.columns) + " |", "|" + "---|" * len(part.columns)]
        lines += ["| " + " | ".join(cell(v) for v in row) + " |" for row in part.itertuples(index=False, name=None)]
        out.append("\n".join(lines))
    return "\n\n".join(out)


def _md_block(b) -> str:
    if isinstance(b, Text):
        return b.text
    if isinstance(b, Items):
        return "\n".join(f"- {line}" for line in b.lines)
    if isinstance(b, Table):
        return md_table(b.df, b.keys)
    if isinstance(b, Figure):
        return f"![{b.caption}]({b.src})"
    if isinstance(b, Files):
        return f"File{'s' if len(b.names) > 1 else ''}: " + ", ".join(b.names) + "."
    raise TypeError(f"not a page block: {b!r}")


def _md_section(s: Section, depth: int) -> list[str]:
    parts = ["#" * depth + " " + s.title, ""]
    for b in s.blocks:
        parts += [_md_block(b), ""]
    for sub in s.subsections:
        parts += _md_section(sub, depth + 1)
    return parts


def markdown_page(title: str, sections: list[Section]) -> str:
    """``summary.md``: the same outline as :func:`html_page`, without the table of contents."""
    parts = [f"# {title}", ""]
    for s in sections:
        parts += _md_section(s, 2)
    return "\n".join(parts)
