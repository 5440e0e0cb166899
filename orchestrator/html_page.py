"""A self-contained HTML page from parts (standard library only): every text is escaped with
``html.escape``, images are inline data URIs and the page's data an inline JSON block, so
the file opens anywhere, offline, and nothing is fetched."""

from __future__ import annotations

import base64
import json
from html import escape

STYLE = """
body { font-family: sans-serif; margin: 1.5em auto; max-width: 72em; padding: 0 1em; color: #222; }
h1 { font-size: 1.5em; } h2 { border-bottom: 1px solid #ccc; padding-bottom: .2em; margin-top: 1.6em; }
table { border-collapse: collapse; margin: .6em 0; font-size: .9em; }
th, td { border: 1px solid #ccc; padding: .2em .5em; text-align: left; vertical-align: top; }
th { background: #f2f2f2; }
figure { display: inline-block; margin: .5em 1em .5em 0; vertical-align: top; }
figure img { max-width: 100%; border: 1px solid #ddd; image-rendering: pixelated; }
figcaption { font-size: .85em; color: #555; }
.verdict { font-weight: bold; font-size: 1.1em; }
.ok { color: #1a7f37; } .bad { color: #b42318; }
"""


class Markup(str):
    """HTML already built (a link in a table cell): ``text`` leaves it as it is."""


def text(value, digits: int = 3) -> str:
    """``value`` as escaped text: '-' for None, floats to ``digits`` decimals, ``Markup`` as is."""
    if isinstance(value, Markup):
        return value
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return escape(str(value))


def table(headers, rows, digits: int = 3) -> str:
    head = "".join(f"<th>{escape(str(h))}</th>" for h in headers)
    body = "".join("<tr>" + "".join(f"<td>{text(v, digits)}</td>" for v in row) + "</tr>" for row in rows)
    body = body or f'<tr><td colspan="{len(headers)}">none</td></tr>'
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def fields(rows, digits: int = 3) -> str:
    """A two-column table of (name, value) rows, the names as row headers."""
    body = "".join(f"<tr><th>{escape(str(k))}</th><td>{text(v, digits)}</td></tr>" for k, v in rows)
    return f"<table><tbody>{body}</tbody></table>"


def folded(summary: str, *parts: str) -> str:
    """``parts`` behind a disclosure (closed until clicked)."""
    return f"<details><summary>{escape(summary)}</summary>{''.join(parts)}</details>"


def image(name: str, png: bytes, caption: str) -> str:
    """An inline PNG figure; ``name`` identifies it (its data-figure attribute)."""
    data = base64.b64encode(png).decode("ascii")
    return (
        f'<figure data-figure="{escape(name)}"><img alt="{escape(caption)}" '
        f'src="data:image/png;base64,{data}"><figcaption>{escape(caption)}</figcaption></figure>'
    )


def section(key: str, heading: str, *parts: str) -> str:
    """A section with id ``key`` (already-built HTML ``parts``)."""
    return f'<section id="{escape(key)}"><h2>{escape(heading)}</h2>{"".join(parts)}</section>'


def paragraph(words: str, css: str = "") -> str:
    cls = f' class="{escape(css)}"' if css else ""
    return f"<p{cls}>{escape(words)}</p>"


def link(href: str, label: str) -> Markup:
    return Markup(f'<a href="{escape(href)}">{escape(label)}</a>')


def page(title: str, sections: list[str], data: dict) -> str:
    """The whole page; ``data`` goes inline as JSON (``<script type="application/json"
    id="data">``), with '<' escaped so that no string in it can close the block."""
    blob = json.dumps(data, allow_nan=False, default=str).replace("<", "\\u003c")
    return (
        '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
        f"<title>{escape(title)}</title><style>{STYLE}</style></head><body>"
        f"<h1>{escape(title)}</h1>{''.join(sections)}"
        f'<script type="application/json" id="data">{blob}</script></body></html>\n'
    )


def flat_params(tree: dict, prefix: str = "") -> list[tuple[str, object]]:
    """A params tree as (dotted name, value) rows, in the tree's order."""
    rows = []
    for key, value in tree.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            rows += flat_params(value, name + ".")
        else:
            rows.append((name, value if isinstance(value, str) else json.dumps(value)))
    return rows
