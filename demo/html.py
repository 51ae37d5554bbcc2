"""The demo's report page: a self-contained HTML page (images beside it, no network) and its
check in a real browser.

The page carries a tiny script that, once loaded, records on ``<body>`` how many images it
has, how many failed to load, and every error the page raised, so that
:func:`check_in_browser` can load it in headless Chromium and read the verdict back from
the DOM (``--dump-dom``) — the report is checked as a person's browser shows it, not parsed.

Public objects
--------------
:class:`Report` (sections, tables, figures → HTML), :func:`check_in_browser`,
:func:`screenshot`.
"""

from __future__ import annotations

import html
import json
import os
import re
import shutil
import subprocess
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rigs.atomic import atomic_write_text
from rigs.errors import DemoError

CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  "--allow-file-access-from-files", "--hide-scrollbars"]

_CHECK_SCRIPT = """
<script>
window.__unlightErrors = [];
window.addEventListener('error', function (e) {
  var t = e.target;
  var what = (t && t.tagName) ? (t.tagName + ' ' + (t.src || t.href || '')) : (e.message || 'error');
  window.__unlightErrors.push(String(what));
}, true);
window.addEventListener('load', function () {
  var imgs = Array.prototype.slice.call(document.images);
  var broken = imgs.filter(function (i) { return !(i.complete && i.naturalWidth > 0); });
  document.body.setAttribute('data-images', String(imgs.length));
  document.body.setAttribute('data-images-broken', String(broken.length));
  document.body.setAttribute('data-broken', JSON.stringify(broken.map(function (i) { return i.getAttribute('src'); })));
  document.body.setAttribute('data-errors', JSON.stringify(window.__unlightErrors));
  document.body.setAttribute('data-loaded', '1');
});
</script>
"""

_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:0 auto;max-width:1180px;
     padding:24px;color:#1d1d1f;background:#fafaf8;line-height:1.45}
h1{font-size:1.9em;margin-bottom:0.1em} h2{margin-top:1.8em;border-bottom:2px solid #d8d4c8;padding-bottom:4px}
.sub{color:#666;margin-top:0} table{border-collapse:collapse;margin:10px 0 18px 0;font-size:0.92em}
th,td{border:1px solid #d6d3cc;padding:4px 9px;text-align:left;vertical-align:top}
th{background:#efece4} td.num{text-align:right;font-variant-numeric:tabular-nums}
.pass{color:#11772d;font-weight:600} .fail{color:#b3261e;font-weight:600}
.figs{display:flex;flex-wrap:wrap;gap:14px} figure{margin:0;max-width:100%}
figure img{max-width:100%;border:1px solid #ccc;background:#222;image-rendering:auto}
figcaption{font-size:0.85em;color:#444;max-width:560px} .note{font-size:0.9em;color:#444}
code{background:#eee;padding:1px 4px;border-radius:3px}
pre{white-space:pre-wrap;word-break:break-all;font-size:0.85em;background:#f1efe9;padding:8px}
"""


class ReportError(DemoError):
    """The report could not be written or checked."""


@dataclass
class _Section:
    title: str
    blocks: list[str] = field(default_factory=list)


class Report:
    """Build the report page section by section; images are files under ``assets``.

    Parameters
    ----------
    out_dir : path-like
        Where ``report.html`` goes; images are referenced relative to it.
    title, subtitle : str
    """

    def __init__(self, out_dir: str | os.PathLike, title: str, subtitle: str = ""):
        self.out_dir = Path(out_dir)
        self.title = title
        self.subtitle = subtitle
        self.sections: list[_Section] = []

    def section(self, title: str) -> Report:
        self.sections.append(_Section(title))
        return self

    def _cur(self) -> _Section:
        if not self.sections:
            self.section("")
        return self.sections[-1]

    def text(self, text: str, *, cls: str = "note") -> Report:
        self._cur().blocks.append(f'<p class="{cls}">{html.escape(text)}</p>')
        return self

    def html(self, fragment: str) -> Report:
        """Add trusted HTML (our own markup only)."""
        self._cur().blocks.append(fragment)
        return self

    def table(self, header: list[str], rows: list[list[Any]], *, caption: str | None = None) -> Report:
        h = "".join(f"<th>{html.escape(str(c))}</th>" for c in header)
        body = []
        for row in rows:
            cells = []
            for v in row:
                if isinstance(v, Verdict):
                    cells.append(f'<td class="{"pass" if v.ok else "fail"}">{html.escape(v.text)}</td>')
                elif isinstance(v, (int, float)) and not isinstance(v, bool):
                    cells.append(f'<td class="num">{html.escape(_num(v))}</td>')
                else:
                    cells.append(f"<td>{html.escape(str(v))}</td>")
            body.append("<tr>" + "".join(cells) + "</tr>")
        cap = f"<caption>{html.escape(caption)}</caption>" if caption else ""
        self._cur().blocks.append(f"<table>{cap}<thead><tr>{h}</tr></thead><tbody>{''.join(body)}</tbody></table>")
        return self

    def figures(self, items: list[tuple[str | os.PathLike, str]], *, width: int | None = None) -> Report:
        """A row of figures: (image path, caption); paths must exist (checked now)."""
        figs = []
        for path, caption in items:
            p = Path(path)
            if not p.is_file():
                raise ReportError(f"report figure {p}: no such file")
            rel = os.path.relpath(p, self.out_dir)
            w = f' width="{int(width)}"' if width else ""
            figs.append(f'<figure><img src="{html.escape(rel)}" alt="{html.escape(caption)}"{w}>'
                        f"<figcaption>{html.escape(caption)}</figcaption></figure>")
        self._cur().blocks.append('<div class="figs">' + "".join(figs) + "</div>")
        return self

    def render(self) -> str:
        parts = ["<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>",
                 f"<title>{html.escape(self.title)}</title><style>{_CSS}</style>{_CHECK_SCRIPT}</head><body>",
                 f"<h1>{html.escape(self.title)}</h1>"]
        if self.subtitle:
            parts.append(f'<p class="sub">{html.escape(self.subtitle)}</p>')
        for s in self.sections:
            if s.title:
                parts.append(f"<h2>{html.escape(s.title)}</h2>")
            parts.extend(s.blocks)
        parts.append("</body></html>\n")
        return "\n".join(parts)

    def write(self, name: str = "report.html") -> Path:
        self.out_dir.mkdir(parents=True, exist_ok=True)
        path = self.out_dir / name
        atomic_write_text(path, self.render())
        return path


@dataclass(frozen=True)
class Verdict:
    """A table cell that passes or fails (green / red)."""

    text: str
    ok: bool


def _num(v: float) -> str:
    if isinstance(v, int):
        return str(v)
    if v != v:
        return "—"
    a = abs(v)
    if a != 0 and (a < 1e-3 or a >= 1e5):
        return f"{v:.3g}"
    return f"{v:.4g}"


def find_chromium() -> str | None:
    for name in ("chromium", "chromium-browser", "google-chrome", "chrome"):
        p = shutil.which(name)
        if p:
            return p
    return None


def check_in_browser(html_path: str | os.PathLike, *, timeout_s: float = 60.0) -> dict[str, Any]:
    """Load a report in headless Chromium and read back what the page recorded.

    Returns
    -------
    dict
        ``loaded`` (bool), ``images`` (count), ``broken`` (list of src), ``errors`` (list).

    Raises
    ------
    ReportError
        No Chromium found, or it failed to load the page.
    """
    exe = find_chromium()
    if exe is None:
        raise ReportError("no Chromium found (Debian: apt-get install chromium)")
    url = Path(html_path).resolve().as_uri()
    with tempfile.TemporaryDirectory(prefix="unlight-chromium-") as profile:
        cmd = [exe, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", "--virtual-time-budget=10000",
               "--dump-dom", url]
        try:
            r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s)
        except subprocess.TimeoutExpired:
            raise ReportError(f"Chromium did not finish loading {url} in {timeout_s:g} s") from None
    m = re.search(r"<body([^>]*)>", r.stdout)
    if r.returncode != 0 or not m:
        raise ReportError(f"Chromium failed on {url} (exit {r.returncode}): {r.stderr.strip()[-300:]}")
    attrs = dict(re.findall(r'([\w-]+)="([^"]*)"', m.group(1)))

    def j(name: str) -> Any:
        return json.loads(html.unescape(attrs.get(name, "[]")))

    return {"loaded": attrs.get("data-loaded") == "1", "images": int(attrs.get("data-images", "0")),
            "broken": j("data-broken"), "errors": j("data-errors")}


def screenshot(html_path: str | os.PathLike, png_path: str | os.PathLike, *, width: int = 1280,
               height: int = 2400, timeout_s: float = 60.0) -> Path:
    """Screenshot a page with headless Chromium (for the README's picture of the report)."""
    exe = find_chromium()
    if exe is None:
        raise ReportError("no Chromium found (Debian: apt-get install chromium)")
    out = Path(png_path).resolve()
    with tempfile.TemporaryDirectory(prefix="unlight-chromium-") as profile:
        cmd = [exe, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", "--virtual-time-budget=10000",
               f"--window-size={width},{height}", f"--screenshot={out}", Path(html_path).resolve().as_uri()]
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s)
    if r.returncode != 0 or not out.is_file():
        raise ReportError(f"Chromium screenshot failed (exit {r.returncode}): {r.stderr.strip()[-300:]}")
    return out
