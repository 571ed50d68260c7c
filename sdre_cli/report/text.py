"""Numbers as text, the same in the terminal and in the report."""

from __future__ import annotations

import math

import numpy as np


def fmt_value(v: object, spec: str = ".4g") -> str:
    """A cell's text: strings as they are, NaN and None as ``n/a``, +inf as ``never`` (a settling time
    that never comes), integers exactly, other numbers with ``spec``."""
    if isinstance(v, str):
        return v
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "n/a"
    if v == math.inf:
        return "never"
    if isinstance(v, (int, np.integer)):
        return str(v)
    return format(v, spec)


def percent(x: float) -> str:
    """A fraction in percent to 0.1 %, whole when it is (``97 %``, ``95.5 %``), never rounded to 0 %
    or 100 % when it is not (``99.9 %`` for 0.9996); ``n/a`` for NaN."""
    if math.isnan(x):
        return "n/a"
    if x in (0, 1):
        return f"{100 * x:.0f} %"
    p = min(max(round(100 * x, 1), 0.1), 99.9)
    return f"{p:.0f} %" if p == round(p) else f"{p:.1f} %"


def text_table(header: list[str], rows: list[list[str]]) -> str:
    """A right-aligned plain-text table with a rule under the header."""
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(header)]
    lines = ["  ".join(h.rjust(w) for h, w in zip(header, widths))]
    lines.append("  ".join("-" * w for w in widths))
    lines += ["  ".join(c.rjust(w) for c, w in zip(r, widths)) for r in rows]
    return "\n".join(lines)
