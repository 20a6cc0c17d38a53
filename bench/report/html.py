"""The report's HTML kit: the page's style and security policy, escaping, notes, images, tables, sections.

Everything the page is made of is inline (CSS here, figures as data: URIs), so
a report opens offline and the content security policy :data:`CSP` forbids
every outside load.
"""

from __future__ import annotations

import base64
import html
import re
from dataclasses import dataclass
from typing import Any, Iterable, Sequence

CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",sans-serif;margin:0 auto;max-width:1400px;padding:1em 2em;
color:#222;background:#fff;line-height:1.4}
h1{font-size:1.6em;margin-bottom:.2em}h2{border-bottom:2px solid #ccd;padding-bottom:.2em;margin-top:2em}
h3{margin-top:1.6em}h4{margin:1.2em 0 .4em}
table{border-collapse:collapse;margin:.5em 0 1em;font-size:.85em}
th,td{border:1px solid #ccd;padding:.25em .55em;text-align:right;vertical-align:top}
th{background:#eef;text-align:center}td.text,th.text{text-align:left}
td.best{font-weight:bold;background:#e3f5e1}tr.truth td{color:#555;font-style:italic}
tr.failed td{color:#a00}tr.baseline td{background:#f3f3f5;color:#555}
td.floor{background:#fde0dc}td.busy{color:#777;font-style:italic;white-space:nowrap}
.flag{color:#b00;font-weight:bold;margin-left:.25em}
.tag{font-size:.8em;color:#666;margin-left:.3em}
.interval{font-size:.85em;color:#555;white-space:nowrap}
.tie{font-weight:bold;margin-left:.2em}
.note{background:#fff8e0;border-left:4px solid #e0b000;padding:.4em .8em;margin:.6em 0}
img{max-width:100%;height:auto;display:block;margin:.4em 0}
code,pre{font-family:ui-monospace,Menlo,Consolas,monospace;font-size:.85em}
pre{background:#f6f6f8;padding:.6em;overflow-x:auto;white-space:pre-wrap}
nav ul{columns:3;font-size:.9em}.job{white-space:nowrap}.swatch{display:inline-block;width:.9em;height:.9em;margin-right:.3em;
vertical-align:middle;border-radius:2px}
"""


CSP = "default-src 'none'; img-src data:; style-src 'unsafe-inline'"


def escape(value: Any) -> str:
    return html.escape(str(value), quote=True)


def slug(*parts: Any) -> str:
    text = "-".join(str(p) for p in parts)
    return re.sub(r"[^A-Za-z0-9_-]+", "-", text).strip("-") or "section"


def note(text: str) -> str:
    return f'<p class="note">{escape(text)}</p>'


def image(data: bytes, alt: str) -> str:
    encoded = base64.b64encode(data).decode("ascii")
    return f'<img alt="{escape(alt)}" src="data:image/png;base64,{encoded}">'


def coloured(label: str, colour: str) -> str:
    """``label`` (escaped) after a square of ``colour``."""
    return f'<span class="job"><span class="swatch" style="background:{escape(colour)}"></span>{escape(label)}</span>'


@dataclass
class Cell:
    """A table cell: escaped HTML content and CSS classes."""

    content: str
    classes: tuple[str, ...] = ()

    def html(self) -> str:
        cls = f' class="{" ".join(self.classes)}"' if self.classes else ""
        return f"<td{cls}>{self.content}</td>"


def table(headers: Sequence[str], rows: Iterable[tuple[str, Sequence[Cell]]]) -> str:
    """An HTML table; ``rows`` are (row class, cells); headers are plain text."""
    head = "".join(f"<th>{escape(h)}</th>" for h in headers)
    lines = []
    for cls, cells in rows:
        attribute = f' class="{cls}"' if cls else ""
        lines.append(f"<tr{attribute}>{''.join(c.html() for c in cells)}</tr>")
    body = "".join(lines)
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def time_label(t_s: float) -> str:
    """An instant in s, ms or µs, whichever keeps it readable (0.1 s; 8.4 µs, not 8.40116e-06 s)."""
    if t_s == 0 or abs(t_s) >= 0.1:
        return f"{t_s:g} s"
    if abs(t_s) >= 1e-4:
        return f"{t_s * 1e3:.3g} ms"
    return f"{t_s * 1e6:.3g} µs"


def section(kind: str, anchor: str, title: str, body: str, level: int = 3) -> str:
    return f'<section class="{kind}" id="{anchor}"><h{level}>{escape(title)}</h{level}>{body}</section>'
