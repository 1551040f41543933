"""Self-contained HTML pages of plotly figures, tables and images: one file that opens with no
network (plotly's JavaScript is embedded once per page).

A page records in its own DOM how its scripts went, so that a headless browser's dump shows it
(`tests/test_report.py`): ``<body data-plots=N data-rendered=M data-webgl=K>`` once loaded (plots,
plots drawn, 3D scenes with a WebGL context) and each JavaScript error as an ``<li>`` of
``#js-errors``.
"""

from __future__ import annotations

import base64
import html
from pathlib import Path

import cv2
import numpy as np

from ..data.files import atomic_write_text

_ERRORS = """<script>
window.__errors = [];
window.addEventListener('error', function (e) {
  window.__errors.push(String(e.message || e));
  var ul = document.getElementById('js-errors');
  if (ul) { var li = document.createElement('li'); li.textContent = String(e.message || e); ul.appendChild(li); }
});
</script>"""
_CHECK = """<script>
window.addEventListener('load', function () {
  setTimeout(function () {
    var plots = Array.prototype.slice.call(document.querySelectorAll('.js-plotly-plot'));
    var drawn = plots.filter(function (p) { return p._fullLayout && p.querySelector('.main-svg'); });
    var gl = plots.filter(function (p) {
      var s = p._fullLayout && p._fullLayout.scene;
      return s && s._scene && s._scene.glplot;
    });
    document.body.setAttribute('data-plots', plots.length);
    document.body.setAttribute('data-rendered', drawn.length);
    document.body.setAttribute('data-webgl', gl.length);
  }, 500);
});
</script>"""
_STYLE = """<style>
body { font-family: system-ui, sans-serif; margin: 1.5em auto; max-width: 1200px; color: #222; }
table { border-collapse: collapse; margin: 0.6em 0; font-size: 0.9em; }
th, td { border: 1px solid #ccc; padding: 0.25em 0.6em; text-align: right; }
th { background: #f2f2f2; } td.l, th.l { text-align: left; }
.warn { color: #a40; } .muted { color: #777; } img.thumb { max-height: 72px; }
.tracks { display: flex; flex-wrap: wrap; gap: 1em; } figure { margin: 0; }
</style>"""


class Page:
    """An HTML page built part by part; `write` puts it into one file (atomically)."""

    def __init__(self, title: str):
        self.title = title
        self.parts: list[str] = []
        self._figures = 0

    def heading(self, text: str, level: int = 2) -> None:
        self.parts.append(f"<h{level}>{html.escape(text)}</h{level}>")

    def text(self, text: str, css: str = "") -> None:
        cls = f' class="{css}"' if css else ""
        self.parts.append(f"<p{cls}>{html.escape(text)}</p>")

    def raw(self, markup: str) -> None:
        self.parts.append(markup)

    def items(self, lines, css: str = "") -> None:
        cls = f' class="{css}"' if css else ""
        self.parts.append(f"<ul{cls}>" + "".join(f"<li>{html.escape(str(x))}</li>" for x in lines) + "</ul>")

    def table(self, header: list[str], rows: list[list], left: int = 1) -> None:
        """A table; the first `left` columns are text (left-aligned). Cells are escaped unless they
        are `Markup`."""
        def cell(v, tag, k):
            cls = ' class="l"' if k < left else ""
            if isinstance(v, Markup):
                return f"<{tag}{cls}>{v}</{tag}>"
            if isinstance(v, float):
                v = f"{v:.3f}" if abs(v) < 100 else f"{v:.1f}"
            return f"<{tag}{cls}>{html.escape('' if v is None else str(v))}</{tag}>"
        head = "<tr>" + "".join(cell(h, "th", k) for k, h in enumerate(header)) + "</tr>"
        body = "".join("<tr>" + "".join(cell(v, "td", k) for k, v in enumerate(r)) + "</tr>" for r in rows)
        self.parts.append(f"<table>{head}{body}</table>")

    def figure(self, fig) -> None:
        """A plotly figure, or a plain figure dict (written without plotly's validation), its data
        embedded; the library once per page."""
        import plotly.io as pio

        self._figures += 1
        self.parts.append(pio.to_html(fig, full_html=False, include_plotlyjs=False, div_id=f"fig{self._figures}",
                                      config={"displaylogo": False, "responsive": True},
                                      validate=not isinstance(fig, dict)))

    def write(self, path: str | Path) -> Path:
        from plotly.offline import get_plotlyjs

        path = Path(path)
        doc = ("<!DOCTYPE html><html><head><meta charset='utf-8'>"
               f"<title>{html.escape(self.title)}</title>{_STYLE}{_ERRORS}"
               f"<script>{get_plotlyjs()}</script></head><body>"
               f"<h1>{html.escape(self.title)}</h1>" + "\n".join(self.parts)
               + "<ul id='js-errors' class='warn'></ul>" + _CHECK + "</body></html>")
        atomic_write_text(path, doc)
        return path


class Markup(str):
    """A table cell that is HTML already."""


def image_tag(image: np.ndarray, max_side: int = 160, css: str = "thumb", alt: str = "") -> Markup:
    """An ``<img>`` of an RGB image (downsized to `max_side`), embedded as JPEG."""
    h, w = image.shape[:2]
    s = min(1.0, max_side / max(h, w))
    if s < 1:
        image = cv2.resize(image, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2BGR),
                           [cv2.IMWRITE_JPEG_QUALITY, 85])
    data = base64.b64encode(buf.tobytes()).decode() if ok else ""
    return Markup(f'<img class="{css}" alt="{html.escape(alt)}" src="data:image/jpeg;base64,{data}">')


def link(href: str, text: str) -> Markup:
    return Markup(f'<a href="{html.escape(href)}">{html.escape(text)}</a>')


def rendered_state(dom: str) -> dict:
    """From a browser's DOM dump of a page written here: plots, plots drawn, WebGL scenes and the
    JavaScript errors (None when the page's check never ran)."""
    import re

    m = re.search(r"<body[^>]*>", dom)
    attrs = dict(re.findall(r'data-(\w+)="([^"]*)"', m.group(0))) if m else {}
    errors = re.search(r'<ul id="js-errors"[^>]*>(.*?)</ul>', dom, re.S)
    items = re.findall(r"<li>(.*?)</li>", errors.group(1), re.S) if errors else []
    if "plots" not in attrs:
        return {"plots": None, "rendered": None, "webgl": None, "errors": [html.unescape(x) for x in items]}
    return {"plots": int(attrs["plots"]), "rendered": int(attrs["rendered"]), "webgl": int(attrs["webgl"]),
            "errors": [html.unescape(x) for x in items]}


