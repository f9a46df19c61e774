"""The report page: sections of figures and tables, written as one self-contained folder."""

from __future__ import annotations

import html
import json

import numpy as np


def esc(x) -> str:
    return html.escape(str(x))


def fmt(x, digits: int = 3) -> str:
    if x is None or (isinstance(x, float) and not np.isfinite(x)):
        return "–"
    if isinstance(x, (float, np.floating)):
        return f"{x:.{digits}f}"
    return esc(x)


def table(header: list, rows: list) -> str:
    head = "".join(f"<th>{esc(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{c if isinstance(c, str) else fmt(c)}</td>" for c in r) + "</tr>"
                   for r in rows)
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def figure(name: str, caption: str) -> str:
    return (f'<figure><img src="{esc(name)}" alt="{esc(caption)}">'
            f"<figcaption>{esc(caption)}</figcaption></figure>")


def matrix(m) -> str:
    m = np.atleast_2d(np.asarray(m, float))
    return "<pre>" + esc("\n".join("  ".join(f"{v:12.5g}" for v in row) for row in m)) + "</pre>"


STYLE = """
body{font-family:system-ui,sans-serif;margin:1.5em auto;max-width:1400px;color:#222}
h1{margin-bottom:0}h2{border-bottom:2px solid #ccc;padding-bottom:.2em;margin-top:2em}
table{border-collapse:collapse;margin:.5em 0}td,th{border:1px solid #ccc;padding:.25em .6em;text-align:right}
th{background:#f0f0f0}td:first-child,th:first-child{text-align:left}
figure{display:inline-block;margin:.4em;vertical-align:top}figure img{max-width:440px;border:1px solid #ddd}
figcaption{font-size:.85em;color:#555;max-width:440px}
.bad{color:#b00;font-weight:bold}.ok{color:#070;font-weight:bold}.note{color:#555}
pre{background:#f7f7f7;padding:.4em;display:inline-block;margin:.2em}
nav a{margin-right:1em}
"""


def page(title: str, sections: list) -> str:
    """The whole HTML document; ``sections`` is a list of (anchor, heading, body html)."""
    nav = "".join(f'<a href="#{esc(a)}">{esc(h)}</a>' for a, h, _ in sections)
    body = "".join(f'<section id="{esc(a)}"><h2>{esc(h)}</h2>{b}</section>' for a, h, b in sections)
    return (f"<!DOCTYPE html><html lang=\"en\"><head><meta charset=\"utf-8\"><title>{esc(title)}</title>"
            f"<style>{STYLE}</style></head><body><h1>{esc(title)}</h1><nav>{nav}</nav>{body}"
            "</body></html>\n")


def jsonable_summary(obj) -> str:
    return f"<pre>{esc(json.dumps(obj, indent=1, default=str))}</pre>"
