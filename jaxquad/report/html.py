"""The report as one self-contained HTML file (jinja2, autoescaped).

Inline CSS, figures as base64 PNG data URIs and a Content-Security-Policy that forbids fetching
anything: the file reads the same offline, mailed, or on a phone (max-width layout, tables
that scroll sideways, images at 100% width). Every piece of study-provided text goes through
jinja2's autoescaping.
"""

from __future__ import annotations

import base64
import re

import jinja2
from markupsafe import Markup, escape

from jaxquad.report.content import Figure, Report, Table, Text

CSP = "default-src 'none'; img-src data:; style-src 'unsafe-inline'; script-src 'none'"

TEMPLATE = r"""<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<meta http-equiv="Content-Security-Policy" content="{{ csp | safe }}">
<title>{{ r.title }}</title>
<style>
:root { --fg: #1a1a1a; --muted: #555; --rule: #d8d8d8; --band: #f4f6f8; --accent: #0072B2; }
* { box-sizing: border-box; }
body { margin: 0; color: var(--fg); background: #fff;
       font: 15px/1.5 -apple-system, "Segoe UI", Roboto, "Helvetica Neue", Arial, sans-serif; }
main { max-width: 980px; margin: 0 auto; padding: 1rem 1rem 3rem; }
h1 { font-size: 1.5rem; margin: 0.5rem 0 0.2rem; overflow-wrap: anywhere; }
h2 {
  font-size: 1.2rem;
  margin: 2.2rem 0 0.6rem;
  padding-bottom: 0.2rem;
  border-bottom: 2px solid var(--accent);
}
h3 { font-size: 1rem; margin: 1.4rem 0 0.4rem; }
.subtitle { color: var(--muted); margin: 0 0 1rem; overflow-wrap: anywhere; }
nav { background: var(--band); padding: 0.5rem 0.8rem; border-radius: 6px; font-size: 0.9rem; }
nav a {
  color: var(--accent);
  text-decoration: none;
  margin-right: 0.9rem;
  white-space: nowrap;
  display: inline-block;
}
.wrap { overflow-x: auto; -webkit-overflow-scrolling: touch; margin: 0.4rem 0; }
table { border-collapse: collapse; font-size: 0.85rem; min-width: 100%; }
th, td {
  padding: 0.3rem 0.55rem;
  border-bottom: 1px solid var(--rule);
  text-align: left;
  vertical-align: top;
}
th { background: var(--band); font-weight: 600; white-space: nowrap; }
td { font-variant-numeric: tabular-nums; }
table.num td { white-space: nowrap; }
dl.prov {
  display: grid;
  grid-template-columns: max-content 1fr;
  gap: 0.15rem 1rem;
  font-size: 0.88rem;
  margin: 0.5rem 0;
}
dl.prov dt { color: var(--muted); }
dl.prov dd { margin: 0; overflow-wrap: anywhere; }
figure { margin: 1rem 0; }
figure img { width: 100%; height: auto; display: block; border: 1px solid var(--rule); }
figcaption, .note { color: var(--muted); font-size: 0.85rem; margin-top: 0.3rem; }
pre { background: var(--band); padding: 0.7rem; overflow-x: auto; font-size: 0.8rem; border-radius: 4px; }
code { font-size: 0.85em; background: var(--band); padding: 0 0.2em; border-radius: 3px; }
tr.reproduced td:nth-child(2) { color: #006b4f; font-weight: 600; }
tr.partly-reproduced td:nth-child(2) { color: #9a5b00; font-weight: 600; }
tr.not-reproduced td:nth-child(2) { color: #b23c00; font-weight: 600; }
tr.not-evaluated td:nth-child(2) { color: var(--muted); font-weight: 600; }
tr.reproduced td:nth-child(2), tr.partly-reproduced td:nth-child(2),
tr.not-reproduced td:nth-child(2), tr.not-evaluated td:nth-child(2) { white-space: nowrap; }
@media (max-width: 600px) {
  body { font-size: 14px; }
  main { padding: 0.6rem 0.6rem 2rem; }
  dl.prov { grid-template-columns: 1fr; }
  dl.prov dd { margin-bottom: 0.3rem; }
}
</style>
</head>
<body>
<main>
<h1>{{ r.title }}</h1>
{% if r.subtitle %}<p class="subtitle">{{ r.subtitle }}</p>{% endif %}
<nav>{% for s in r.sections %}<a href="#{{ s.id }}">{{ s.title }}</a>{% endfor %}
<a href="#appendix">Interpretation defaults</a></nav>

<h2 id="provenance">Provenance</h2>
<dl class="prov">
{% for k, v in r.provenance %}<dt>{{ k }}</dt><dd>{{ v }}</dd>
{% endfor %}</dl>

{% for s in r.sections %}
<h2 id="{{ s.id }}">{{ s.title }}</h2>
{% for b in s.blocks %}
{% if b.kind == "table" %}
<h3>{{ b.title }}</h3>
<div class="wrap"><table{% if not b.wrap %} class="num"{% endif %}>
<thead><tr>{% for h in b.headers %}<th>{{ h }}</th>{% endfor %}</tr></thead>
<tbody>
{% for row in b.rows %}<tr{% if b.classes[loop.index0] %} class="{{ b.classes[loop.index0] }}"{% endif %}>
{%- for c in row %}<td>{{ c }}</td>{% endfor %}</tr>
{% endfor %}</tbody></table></div>
{% if b.note %}<p class="note">{{ b.note }}</p>{% endif %}
{% elif b.kind == "figure" %}
<figure>
<img src="{{ b.src }}" alt="{{ b.title }}">
<figcaption><strong>{{ b.title }}.</strong> {{ b.caption }}</figcaption>
</figure>
{% elif b.kind == "mono" %}
<pre>{{ b.text }}</pre>
{% else %}
<p>{{ b.text }}</p>
{% endif %}
{% endfor %}
{% endfor %}

<h2 id="appendix">Appendix: interpretation defaults in force</h2>
<p class="note">The readings of the paper this version of jaxquad uses (its docs/paper-notes.md).</p>
{% for b in appendix %}
{% if b[0] == "h" %}{% if b[1] > 1 %}<h3>{{ b[2] | inline }}</h3>{% endif %}
{% elif b[0] == "p" %}<p>{{ b[1] | inline }}</p>
{% else %}
<div class="wrap"><table>
<thead><tr>{% for h in b[1] %}<th>{{ h | inline }}</th>{% endfor %}</tr></thead>
<tbody>{% for row in b[2] %}<tr>{% for c in row %}<td>{{ c | inline }}</td>{% endfor %}</tr>
{% endfor %}</tbody>
</table></div>
{% endif %}
{% endfor %}
</main>
</body>
</html>
"""


def _inline(text: str):
    """Escape, then render `code` and **bold** of the notes' markdown."""
    s = str(escape(text))
    s = re.sub(r"`([^`]+)`", r"<code>\1</code>", s)
    s = re.sub(r"\*\*([^*]+)\*\*", r"<strong>\1</strong>", s)
    return Markup(s)


def _block(b) -> dict:
    if isinstance(b, Table):
        classes = b.row_classes or ("",) * len(b.rows)
        return {
            "kind": "table",
            "title": b.title,
            "headers": b.headers,
            "rows": b.rows,
            "note": b.note,
            "classes": classes,
            "wrap": b.wrap,
        }
    if isinstance(b, Figure):
        src = "data:image/png;base64," + base64.b64encode(b.png).decode("ascii")
        return {"kind": "figure", "title": b.title, "caption": b.caption, "src": src}
    if isinstance(b, Text):
        return {"kind": "mono" if b.mono else "text", "text": b.text}
    raise TypeError(f"unknown report block {type(b).__name__}")


def render_html(report: Report) -> str:
    env = jinja2.Environment(autoescape=True, undefined=jinja2.StrictUndefined)
    env.filters["inline"] = _inline
    sections = [
        {"id": s.id, "title": s.title, "blocks": [_block(b) for b in s.blocks]} for s in report.sections
    ]
    r = {
        "title": report.title,
        "subtitle": report.subtitle,
        "provenance": report.provenance,
        "sections": sections,
    }
    return env.from_string(TEMPLATE).render(r=r, appendix=report.appendix, csp=CSP)
