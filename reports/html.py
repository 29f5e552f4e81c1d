"""Self-contained HTML pages: one file, inline CSS and figures (PNG as data URIs), no scripts,
no network access; readable on a laptop screen and printable.

Every number a page shows goes through :func:`num` so that tests can read it back (the
``data-key`` attribute names the figure it came from).

Pages rendered from templates (``reports/templates``, :func:`render_template`) use Jinja2 with
autoescape on: every value a template prints is escaped unless it is markup made here (the
``num``, ``evidence`` filters, :data:`CSS`), so a certificate string cannot inject HTML.
"""

from __future__ import annotations

import base64
import functools
import html
import io
import math
import pathlib
from collections.abc import Iterable, Sequence
from typing import Any

from adaptcert.plumbing import run_main
from adaptcert.plumbing import write_text as write  # noqa: F401 (the reports' atomic write)

CSS = """
body{font-family:system-ui,-apple-system,'Segoe UI',Roboto,sans-serif;margin:0 auto;max-width:1100px;
padding:1.2em 1.6em;color:#1d1d1f;line-height:1.45}
h1{font-size:1.6em;margin-bottom:.2em}h2{font-size:1.25em;border-bottom:1px solid #ccc;padding-bottom:.2em;margin-top:1.6em}
h3{font-size:1.05em;margin-bottom:.3em}
table{border-collapse:collapse;margin:.5em 0 1em 0;font-size:.92em}
th,td{border:1px solid #d0d0d0;padding:.25em .6em;text-align:left;vertical-align:top}
th{background:#f2f2f4}td.n{text-align:right;font-variant-numeric:tabular-nums}
.ev{display:inline-block;padding:0 .45em;border-radius:.6em;font-size:.85em;font-weight:600}
.ev-verified{background:#d8f0dc;color:#14532d}.ev-sampled{background:#dde8fb;color:#1e3a8a}
.ev-undecided{background:#fdf0c8;color:#713f12}.ev-falsified{background:#fbd9d9;color:#7f1d1d}
.verdict{font-size:1.1em;padding:.6em .9em;border-radius:.4em;background:#f6f6f8;border-left:5px solid #888;margin:.6em 0}
.verdict.good{border-color:#15803d}.verdict.bad{border-color:#b91c1c}.verdict.mixed{border-color:#a16207}
figure{margin:.6em 0 1.2em 0;page-break-inside:avoid}figure img{max-width:100%;height:auto;border:1px solid #eee}
figcaption{font-size:.88em;color:#444;max-width:900px}
.small{font-size:.85em;color:#555}code{font-size:.9em;background:#f4f4f6;padding:0 .2em}
.grid{display:flex;flex-wrap:wrap;gap:1em}.grid>figure{flex:1 1 460px}
.claim{font-size:1.08em;margin:0 0 .5em 0}.claim b{font-weight:700}
.sets{font-size:.88em;margin:.3em 0 .6em 0;background:#fff}.sets td{vertical-align:top}
ul.notes{margin:.2em 0 0 0;padding-left:1.2em;font-size:.92em}ul.notes li{margin:.1em 0}
details.how summary{cursor:pointer;color:#555;font-size:.9em}details.how div{font-size:.85em;color:#444}
@media print{body{max-width:none;padding:0}h2{page-break-after:avoid}}
"""


def esc(text: Any) -> str:
    return html.escape(str(text), quote=True)


def fmt(value: Any, digits: int = 4) -> str:
    """A number as the page shows it: 4 significant digits, None as an en dash."""
    if value is None:
        return "–"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return f"{value:.{digits}g}"
    return esc(value)


def num(value: Any, key: str | None = None, digits: int = 4) -> str:
    """A number in a span; ``data-value`` carries the full repr so tests can compare exactly."""
    attrs = f' data-key="{esc(key)}"' if key else ""
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        attrs += f' data-value="{esc(repr(value))}"'
    return f'<span class="num"{attrs}>{fmt(value, digits)}</span>'


def evidence(level: str | None) -> str:
    level = level or "undecided"
    return f'<span class="ev ev-{esc(level)}">{esc(level)}</span>'


def table(header: Sequence[str], rows: Iterable[Sequence[Any]], numeric: Sequence[bool] | None = None) -> str:
    """Cells are HTML already (use :func:`num` / :func:`esc`)."""
    numeric = numeric or [False] * len(header)
    out = ["<table><thead><tr>", *(f"<th>{esc(h)}</th>" for h in header), "</tr></thead><tbody>"]
    for row in rows:
        out.append("<tr>" + "".join(f'<td class="n">{c}</td>' if n else f"<td>{c}</td>" for c, n in zip(row, numeric)) + "</tr>")
    out.append("</tbody></table>")
    return "".join(out)


def figure_png(fig, caption: str, name: str) -> str:
    """A matplotlib figure as an inline PNG (closed afterwards)."""
    data = png_base64(fig)
    return (f'<figure data-figure="{esc(name)}"><img alt="{esc(caption)}" src="data:image/png;base64,{data}">'
            f"<figcaption>{caption}</figcaption></figure>")


def png_base64(fig, dpi: int = 110) -> str:
    """A matplotlib figure as base64 PNG data (closed afterwards), for ``data:image/png;base64,`` sources."""
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    plt.close(fig)
    return base64.b64encode(buf.getvalue()).decode("ascii")


TEMPLATES = pathlib.Path(__file__).resolve().parent / "templates"


@functools.lru_cache(maxsize=1)
def environment():
    """The Jinja2 environment of ``reports/templates``: autoescape on for every template, undefined
    names an error, and the filters ``num`` / ``evidence`` / ``fmt`` (markup built here, with the
    values escaped inside)."""
    import jinja2
    from markupsafe import Markup

    env = jinja2.Environment(loader=jinja2.FileSystemLoader(str(TEMPLATES)), autoescape=True,
                             undefined=jinja2.StrictUndefined, trim_blocks=True, lstrip_blocks=True,
                             keep_trailing_newline=True)
    env.filters["num"] = lambda value, key=None, digits=4: Markup(num(value, key, digits))
    env.filters["evidence"] = lambda level: Markup(evidence(level))
    env.filters["fmt"] = lambda value, digits=4: Markup(fmt(value, digits))
    env.globals["CSS"] = Markup(CSS)
    return env


def render_template(name: str, **context: Any) -> str:
    """A page from ``reports/templates/<name>`` (autoescaped)."""
    return environment().get_template(name).render(**context)


def page(title: str, body: str) -> str:
    return (f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
            f'<meta name="viewport" content="width=device-width, initial-scale=1">'
            f"<title>{esc(title)}</title><style>{CSS}</style></head><body>{body}</body></html>\n")


def pyplot():
    """matplotlib.pyplot on the non-interactive Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def run_cli(body, out_arg: str, threads: int | None = None) -> int:
    """Run a report command's body (returns the path written) with ``threads`` torch threads: bad
    input becomes one line on stderr and exit code 2 (no traceback; the atomic writes leave no
    partial file)."""

    def run() -> int:
        print(f"wrote {body()}")
        return 0

    return run_main(run, threads=threads, out_arg=out_arg)
