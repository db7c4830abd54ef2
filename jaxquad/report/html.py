"""The report as one self-contained HTML file (jinja2, autoescaped).

Inline CSS, figures as base64 PNG data URIs and a Content-Security-Policy that forbids fetching
anything: the file reads the same offline, mailed, or on a phone. Tables fit a 1280 px window
(cells wrap between words, never inside one); on a phone they scroll inside their own box. The
print rules of the same stylesheet make the PDF (``pdf``, WeasyPrint). Every piece of
study-provided text goes through jinja2's autoescaping.
"""

from __future__ import annotations

import base64
import re

import jinja2
from markupsafe import Markup, escape

from jaxquad.report.document import Figure, Report, Table, Text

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
       font: 15px/1.5 "DejaVu Sans", -apple-system, "Segoe UI", Roboto, "Helvetica Neue", Arial, sans-serif; }
main { max-width: 1360px; margin: 0 auto; padding: 1rem 1.5rem 3rem; }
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
nav a { color: var(--accent); text-decoration: none; margin-right: 0.9rem; white-space: nowrap;
        display: inline-block; }
/* Tables fit the page: cells wrap between words (a value and its CI part at the space), never inside
   one; only a phone-narrow window makes a table scroll, inside its own box. */
.wrap { overflow-x: auto; margin: 0.4rem 0; }
table { border-collapse: collapse; font-size: 0.85rem; width: 100%; }
th, td {
  padding: 0.3rem 0.55rem;
  border-bottom: 1px solid var(--rule);
  text-align: left;
  vertical-align: top;
  overflow-wrap: normal;
  word-break: normal;
  hyphens: manual;
}
th { background: var(--band); font-weight: 600; }
td { font-variant-numeric: tabular-nums; }
table.prose td { min-width: 7em; }
.v { white-space: nowrap; }
.ci { white-space: nowrap; color: var(--muted); }
td.verdict { font-weight: 600; white-space: nowrap; }
.v-reproduced { color: #006b4f; }
.v-partly-reproduced { color: #9a5b00; }
.v-not-reproduced { color: #b23c00; }
.v-not-evaluated { color: var(--muted); }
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
figure img { width: 100%; max-width: 1000px; height: auto; display: block; border: 1px solid var(--rule); }
figcaption, .note { color: var(--muted); font-size: 0.85rem; margin-top: 0.3rem; }
pre { background: var(--band); padding: 0.7rem; overflow-x: auto; font-size: 0.8rem; border-radius: 4px; }
code { font-size: 0.85em; background: var(--band); padding: 0 0.2em; border-radius: 3px; }
td code { white-space: nowrap; }
@media (max-width: 600px) {
  body { font-size: 14px; }
  main { padding: 0.6rem 0.6rem 2rem; }
  dl.prov { grid-template-columns: 1fr; }
  dl.prov dd { margin-bottom: 0.3rem; }
}
/* The PDF is this page through WeasyPrint: A4 landscape, numbered pages, each section on a new page,
   the first page the title with the verdicts. */
@page {
  size: A4 landscape;
  margin: 13mm 12mm 15mm;
  @bottom-left { content: "{{ r.title | css_string }}"; font: 7.5pt "DejaVu Sans", sans-serif; color: #555; }
  @bottom-right { content: "page " counter(page) " of " counter(pages); font: 7.5pt "DejaVu Sans", sans-serif;
                  color: #555; }
}
@media print {
  body { font-size: 9pt; }
  main { max-width: none; padding: 0; }
  nav { display: none; }
  h2 { break-before: page; margin-top: 0; }
  section.first h2 { break-before: avoid; }
  h2, h3 { break-after: avoid; }
  .wrap { overflow: visible; }
  table { font-size: 7.5pt; }
  figcaption, .note { font-size: 7.5pt; }
  thead { display: table-header-group; }
  tr, figure { break-inside: avoid; }
  figure img { width: auto; max-width: 100%; max-height: 150mm; }
  pre { white-space: pre-wrap; overflow-wrap: anywhere; font-size: 7pt; }
}
</style>
</head>
<body>
<main>
<h1>{{ r.title }}</h1>
{% if r.subtitle %}<p class="subtitle">{{ r.subtitle }}</p>{% endif %}
<nav>{% for s in r.sections %}<a href="#{{ s.id }}">{{ s.title }}</a>{% endfor %}
<a href="#appendix">Interpretation defaults</a><a href="#provenance">Provenance</a></nav>

{% for s in r.sections %}
<section id="{{ s.id }}"{% if loop.first %} class="first"{% endif %}>
<h2>{{ s.title }}</h2>
{% for b in s.blocks %}
{% if b.kind == "table" %}
<h3>{{ b.title }}</h3>
<div class="wrap"><table{% if b.wrap %} class="prose"{% endif %}>
<thead><tr>{% for h in b.headers %}<th>{{ h }}</th>{% endfor %}</tr></thead>
<tbody>
{% for row in b.rows %}<tr>
{%- for c in row %}{% if loop.index0 in b.verdicts %}
<td class="verdict v-{{ c | replace(" ", "-") }}">{{ c }}</td>
{%- else %}<td>{{ c | cell }}</td>{% endif %}{% endfor %}</tr>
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
</section>
{% endfor %}

<section id="appendix">
<h2>Appendix: interpretation defaults in force</h2>
<p class="note">The readings of the paper this version of jaxquad uses.</p>
{% for b in appendix %}
{% if b[0] == "h" %}{% if b[1] > 1 %}<h3>{{ b[2] | inline }}</h3>{% endif %}
{% elif b[0] == "p" %}<p>{{ b[1] | inline }}</p>
{% else %}
<div class="wrap"><table class="prose">
<thead><tr>{% for h in b[1] %}<th>{{ h | inline }}</th>{% endfor %}</tr></thead>
<tbody>{% for row in b[2] %}<tr>{% for c in row %}<td>{{ c | inline }}</td>{% endfor %}</tr>
{% endfor %}</tbody>
</table></div>
{% endif %}
{% endfor %}
</section>

<section id="provenance">
<h2>Provenance</h2>
<dl class="prov">
{% for k, v in r.provenance %}<dt>{{ k }}</dt><dd>{{ v }}</dd>
{% endfor %}</dl>
</section>
</main>
</body>
</html>
"""

#: A value and its CI, "0.1234 [0.12, 0.13]" or "+1.2% [+0.3%, +2.0%]" (with an optional tail): wraps
#: only between the two.
_WITH_CI = re.compile(r"^(\S+) (\[[^\]]*\])(.*)$")


#: A word with a hyphen or a slash inside (non-finite, controllers/mpc.py, do-afmpc): one unit in a table.
_JOINED = re.compile(r"(?<![\w>])([\w.]+(?:[-/][\w.]+)+)")


def _unbroken(escaped: str) -> str:
    """Escaped text whose joined words cannot break at their hyphen or slash (only between words)."""
    return _JOINED.sub(r'<span class="v">\1</span>', escaped)


def _cell(text: str):
    """Escape a table cell; a value with its CI becomes two unbreakable parts, a joined word one."""
    m = _WITH_CI.match(str(text))
    if m is None:
        return Markup(_unbroken(str(escape(text))))
    value, ci, tail = (escape(g) for g in m.groups())
    return Markup(f'<span class="v">{value}</span> <span class="ci">{ci}{_unbroken(tail)}</span>')


def _css_string(text: str):
    """Text for a CSS string inside <style>, where HTML escapes are not decoded: every character but
    letters, digits and a few safe ones as a CSS escape, so nothing can close the string or the tag."""
    return Markup("".join(c if c.isalnum() or c in " -_.:" else f"\\{ord(c):06x}" for c in str(text)))


def _inline(text: str):
    """Escape, then render `code` and **bold** of the notes' markdown."""
    s = _unbroken(str(escape(text)))
    s = re.sub(r"`([^`]+)`", r"<code>\1</code>", s)
    s = re.sub(r"\*\*([^*]+)\*\*", r"<strong>\1</strong>", s)
    return Markup(s)


def _block(b) -> dict:
    if isinstance(b, Table):
        return {
            "kind": "table",
            "title": b.title,
            "headers": b.headers,
            "rows": b.rows,
            "note": b.note,
            "wrap": b.wrap,
            # Columns of verdicts ("verdict", "verdict under the reading"): coloured by their value.
            "verdicts": {i for i, h in enumerate(b.headers) if h.startswith("verdict")},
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
    env.filters["cell"] = _cell
    env.filters["css_string"] = _css_string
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
