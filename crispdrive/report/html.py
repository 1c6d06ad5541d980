"""The report document: a list of blocks (headings, paragraphs, tables, figures) written two ways — one
self-contained HTML file (CSS inline, every image a base64 data URI, no external URL anywhere, a small inline script
that records on window load how many images decoded) and a Markdown file with the images saved as PNG files beside
it."""

from __future__ import annotations

import base64
import html
import re
from dataclasses import dataclass, field
from pathlib import Path

from .tables import Table, table_html, table_markdown


@dataclass
class Heading:
    text: str
    level: int = 2
    key: str = ""


@dataclass
class Para:
    text: str
    cls: str = ""  # "provenance", "skip", "lead" or ""


@dataclass
class Bullets:
    items: list[str]
    cls: str = ""


@dataclass
class TableBlock:
    table: Table
    collapsed: bool = False  # HTML: inside <details>


@dataclass
class FigureBlock:
    name: str  # file stem for the Markdown copy
    png: bytes
    caption: str
    provenance: str = ""
    alt: str = ""


@dataclass
class Report:
    title: str
    blocks: list = field(default_factory=list)
    subtitle: str = ""

    def add(self, block):
        self.blocks.append(block)
        return block

    @property
    def figures(self) -> list[FigureBlock]:
        return [b for b in self.blocks if isinstance(b, FigureBlock)]


def slug(text: str) -> str:
    s = re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-")
    return s or "section"


CSS = """
:root { --fg: #1d232a; --muted: #5b6570; --line: #d5dae0; --paper: #f3f4f6; --accent: #2563eb; }
* { box-sizing: border-box; }
body { font: 15px/1.45 system-ui, -apple-system, "Segoe UI", Roboto, "DejaVu Sans", sans-serif; color: var(--fg);
       margin: 0; background: #fff; }
main { max-width: 1180px; margin: 0 auto; padding: 24px 28px 60px; }
h1 { font-size: 26px; margin: 0 0 4px; }
h2 { font-size: 20px; margin: 34px 0 10px; padding-bottom: 4px; border-bottom: 2px solid var(--line); }
h3 { font-size: 16px; margin: 22px 0 8px; }
p { margin: 6px 0 10px; }
p.subtitle { color: var(--muted); margin-bottom: 14px; }
p.provenance, ul.provenance, ul.notes, figcaption .provenance { color: var(--muted); font-size: 12.5px; }
p.skip { background: #fff7e6; border-left: 4px solid #f0a020; padding: 6px 10px; font-size: 13.5px; }
p.lead { font-size: 14.5px; }
nav.toc { background: var(--paper); border: 1px solid var(--line); border-radius: 6px; padding: 8px 14px;
          font-size: 13.5px; margin: 12px 0 20px; }
nav.toc a { color: var(--accent); text-decoration: none; }
nav.toc ul { margin: 4px 0; padding-left: 18px; }
.table-block { margin: 14px 0 20px; }
.table-title { font-weight: 600; margin-bottom: 6px; }
.scroll { overflow-x: auto; }
table.data { border-collapse: collapse; font-size: 13px; font-variant-numeric: tabular-nums; }
table.data th, table.data td { border: 1px solid var(--line); padding: 3px 7px; text-align: right;
                               white-space: nowrap; }
table.data th[scope=row] { text-align: left; font-weight: 500; }
table.data thead th { background: var(--paper); text-align: center; }
table.data td.paper, table.data th.paper { background: #f7f7f9; color: #4a5560; font-style: italic; }
table.data tr.paper-row td, table.data tr.paper-row th { color: #4a5560; }
table.data tr.group td { background: #eef2f7; text-align: left; font-weight: 600; font-size: 12.5px; }
table.data td.na { color: #a0a8b0; }
table.data td.text { text-align: left; white-space: normal; min-width: 90px; font-size: 12px; }
table.data td.note { text-align: left; white-space: normal; font-size: 12px; color: var(--muted); }
span.n { color: #8a939c; font-size: 11px; }
figure { margin: 14px 0 24px; }
figure img { max-width: 100%; height: auto; border: 1px solid var(--line); display: block; }
figcaption { font-size: 13.5px; margin-top: 6px; }
details { margin: 8px 0 16px; }
summary { cursor: pointer; color: var(--accent); font-size: 14px; }
code { background: var(--paper); padding: 0 3px; border-radius: 3px; font-size: 12.5px; }
"""

# Counts decoded images on window load: <body data-images-loaded=".." data-images-total="..">.
LOAD_SCRIPT = """
window.addEventListener('load', function () {
  var imgs = document.getElementsByTagName('img'), ok = 0;
  for (var i = 0; i < imgs.length; i++) { if (imgs[i].complete && imgs[i].naturalWidth > 0) { ok++; } }
  document.body.dataset.imagesLoaded = String(ok);
  document.body.dataset.imagesTotal = String(imgs.length);
  document.body.dataset.reportReady = '1';
});
"""


def _h(s) -> str:
    return html.escape(str(s), quote=True)


def _inline(text: str) -> str:
    """Escape, then `code` spans."""
    return re.sub(r"`([^`]+)`", r"<code>\1</code>", _h(text))


def figure_names(rep: Report) -> dict[int, str]:
    """A unique, file-safe name per figure (its slug, numbered when two figures share one)."""
    out, used = {}, set()
    for b in rep.figures:
        base = slug(b.name)
        name, k = base, 2
        while name in used:
            name, k = f"{base}-{k}", k + 1
        used.add(name)
        out[id(b)] = name
    return out


def to_html(rep: Report) -> str:
    heads = [b for b in rep.blocks if isinstance(b, Heading) and b.level == 2]
    toc = "".join(f'<li><a href="#{_h(b.key or slug(b.text))}">{_h(b.text)}</a></li>' for b in heads)
    body: list[str] = [f"<h1>{_h(rep.title)}</h1>"]
    if rep.subtitle:
        body.append(f'<p class="subtitle">{_inline(rep.subtitle)}</p>')
    if toc:
        body.append(f'<nav class="toc"><strong>Contents</strong><ul>{toc}</ul></nav>')
    fig_no = 0
    names = figure_names(rep)
    for b in rep.blocks:
        if isinstance(b, Heading):
            body.append(f'<h{b.level} id="{_h(b.key or slug(b.text))}">{_h(b.text)}</h{b.level}>')
        elif isinstance(b, Para):
            cls = f' class="{b.cls}"' if b.cls else ""
            body.append(f"<p{cls}>{_inline(b.text)}</p>")
        elif isinstance(b, Bullets):
            cls = f' class="{b.cls}"' if b.cls else ""
            body.append(f"<ul{cls}>" + "".join(f"<li>{_inline(i)}</li>" for i in b.items) + "</ul>")
        elif isinstance(b, TableBlock):
            t = table_html(b.table)
            body.append(f"<details><summary>{_h(b.table.title)}</summary>{t}</details>" if b.collapsed else t)
        elif isinstance(b, FigureBlock):
            fig_no += 1
            uri = "data:image/png;base64," + base64.b64encode(b.png).decode("ascii")
            prov = f'<br><span class="provenance">{_inline(b.provenance)}</span>' if b.provenance else ""
            body.append(f'<figure id="fig-{names[id(b)]}"><img src="{uri}" alt="{_h(b.alt or b.caption)}">'
                        f"<figcaption><strong>Figure {fig_no}.</strong> {_inline(b.caption)}{prov}</figcaption>"
                        "</figure>")
        else:  # pragma: no cover
            raise TypeError(f"unknown report block {type(b).__name__}")
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            "<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">"
            f"<title>{_h(rep.title)}</title><style>{CSS}</style></head>\n<body><main>\n" + "\n".join(body) +
            f"\n</main><script>{LOAD_SCRIPT}</script></body></html>\n")


def to_markdown(rep: Report, image_dir: str = "images") -> tuple[str, dict[str, bytes]]:
    """(Markdown text, {relative path: PNG bytes}) — the images go to `image_dir` beside the Markdown file."""
    out = [f"# {rep.title}", ""]
    if rep.subtitle:
        out += [rep.subtitle, ""]
    files: dict[str, bytes] = {}
    fig_no = 0
    names = figure_names(rep)
    for b in rep.blocks:
        if isinstance(b, Heading):
            out += ["#" * b.level + " " + b.text, ""]
        elif isinstance(b, Para):
            out += [("> " if b.cls == "skip" else "") + (f"*{b.text}*" if b.cls == "provenance" else b.text), ""]
        elif isinstance(b, Bullets):
            out += [f"- {i}" for i in b.items] + [""]
        elif isinstance(b, TableBlock):
            out += [table_markdown(b.table)]
        elif isinstance(b, FigureBlock):
            fig_no += 1
            rel = f"{image_dir}/{names[id(b)]}.png"
            files[rel] = b.png
            out += [f"![{b.alt or b.caption}]({rel})", "",
                    f"**Figure {fig_no}.** {b.caption}" + (f" *{b.provenance}*" if b.provenance else ""), ""]
    return "\n".join(out), files


def write(rep: Report, out_dir: Path) -> dict[str, Path]:
    from ..utils.atomic import atomic_write_text

    out_dir.mkdir(parents=True, exist_ok=True)
    html_path, md_path = out_dir / "report.html", out_dir / "report.md"
    md, files = to_markdown(rep)
    for rel, data in files.items():
        p = out_dir / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(data)
    atomic_write_text(html_path, to_html(rep))
    atomic_write_text(md_path, md)
    return {"html": html_path, "markdown": md_path, "images": out_dir / "images"}
