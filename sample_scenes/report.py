"""The study's report: the sections of `skel_study.study` as ``report.md`` (figures linked)
and ``report.html`` (one self-contained file: styles inline, figures embedded as PNG data).

A section is the plain dict described in `skel_study.study`; the report formats its numbers
(three significant figures, ``-`` for an undefined value) and adds a table of stage times.
"""

from __future__ import annotations

import base64
import html
import math
import re
from pathlib import Path

from skel.errors import SkelError
from skel.io.atomic import atomic_path


def format_number(value) -> str:
    """A table cell: numbers to three significant figures without exponents for the usual
    magnitudes, ``-`` for None or NaN, anything else as text."""
    if value is None:
        return "-"
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return str(value)
    if isinstance(value, int):
        return f"{value:d}"
    if not math.isfinite(value):
        return "-"
    magnitude = abs(value)
    if magnitude >= 100:
        return f"{value:.0f}"
    if magnitude >= 10:
        return f"{value:.1f}"
    if magnitude >= 1 or magnitude == 0:
        return f"{value:.2f}"
    if magnitude >= 1e-3:
        return f"{value:#.3g}"
    return f"{value:.2e}"


def _md_cell(value) -> str:
    return format_number(value).replace("|", "\\|").replace("\n", " ")


def _md_table(table: dict) -> str:
    header = table["header"]
    lines = [f"*{table['caption']}*", "",
             "| " + " | ".join(_md_cell(h) for h in header) + " |",
             "| " + " | ".join("---" for _ in header) + " |"]
    lines += ["| " + " | ".join(_md_cell(v) for v in row) + " |" for row in table["rows"]]
    return "\n".join(lines)


def stage_table(timings, wall: float | None = None) -> dict:
    """``timings``: ``(stage, seconds, reused)`` triples -> a table (the total of this run
    counts only what ran); ``wall``, the run's wall-clock time, is less than that total when
    stages ran side by side."""
    rows = [[title, seconds, "reused" if reused else "ran"] for title, seconds, reused in timings]
    ran = sum(seconds for _, seconds, reused in timings if not reused)
    rows.append(["total of this run (the stages' times added)", ran, ""])
    if wall is not None:
        rows.append(["wall clock of this run (stages side by side)", wall, ""])
    return {"caption": "Time of each stage (s); a reused stage shows the time it took when it "
                       "ran", "header": ["stage", "time (s)", "this run"], "rows": rows}


def to_markdown(sections, *, title: str, preface: str = "") -> str:
    parts = [f"# {title}", ""]
    if preface:
        parts += [preface, ""]
    parts += ["## Contents", ""]
    parts += [f"- [{s['title']}](#{_anchor(s['title'])})" for s in sections]
    parts.append("")
    for s in sections:
        parts += [f"## {s['title']}", "", s["text"].strip(), ""]
        for table in s["tables"]:
            parts += [_md_table(table), ""]
        for figure in s["figures"]:
            parts += [f"![{figure['caption']}]({figure['path']})", "",
                      f"*{figure['caption']}*", ""]
    return "\n".join(parts).rstrip() + "\n"


def _anchor(title: str) -> str:
    """GitHub's heading anchors: lower case, punctuation dropped, spaces to hyphens."""
    return re.sub(r"[^\w\- ]", "", title.lower()).replace(" ", "-")


_INLINE = [(re.compile(r"`([^`]+)`"), r"<code>\1</code>"),
           (re.compile(r"\*\*([^*]+)\*\*"), r"<strong>\1</strong>"),
           (re.compile(r"(?<![\w*])\*([^*\s][^*]*)\*(?![\w*])"), r"<em>\1</em>"),
           (re.compile(r"\[([^\]]+)\]\(([^)\s]+)\)"), r'<a href="\2">\1</a>')]


def _inline(text: str) -> str:
    text = html.escape(text, quote=False)
    for pattern, replacement in _INLINE:
        text = pattern.sub(replacement, text)
    return text


def _html_text(text: str) -> str:
    """The sections' Markdown subset: paragraphs, ``- `` lists, code, bold, italics, links."""
    out = []
    for block in re.split(r"\n\s*\n", text.strip()):
        lines = block.splitlines()
        if all(line.lstrip().startswith("- ") for line in lines):
            items = "".join(f"<li>{_inline(line.lstrip()[2:])}</li>" for line in lines)
            out.append(f"<ul>{items}</ul>")
        else:
            out.append(f"<p>{_inline(' '.join(lines))}</p>")
    return "\n".join(out)


def _html_table(table: dict) -> str:
    head = "".join(f"<th>{html.escape(format_number(h))}</th>" for h in table["header"])
    body = "".join("<tr>" + "".join(
        f"<td class=\"{'num' if isinstance(v, (int, float)) and not isinstance(v, bool) else ''}"
        f"\">{html.escape(format_number(v))}</td>" for v in row) + "</tr>"
        for row in table["rows"])
    return (f"<table><caption>{_inline(table['caption'])}</caption>"
            f"<thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>")


def _embedded_png(path: Path) -> str:
    data = path.read_bytes()
    if not data.startswith(b"\x89PNG\r\n\x1a\n"):
        raise SkelError("expected a PNG figure", source=path)
    return "data:image/png;base64," + base64.b64encode(data).decode("ascii")


_STYLE = """
body{font-family:system-ui,-apple-system,"Segoe UI",sans-serif;max-width:1100px;margin:2em auto;
padding:0 1em;color:#222;line-height:1.45}
h1{border-bottom:2px solid #246;padding-bottom:.2em}h2{margin-top:2em;color:#246}
table{border-collapse:collapse;margin:1em 0;font-size:.92em}
caption{text-align:left;font-style:italic;padding:.3em 0}
th,td{border:1px solid #ccc;padding:.25em .6em}th{background:#eef2f7}
td.num{text-align:right;font-variant-numeric:tabular-nums}
figure{margin:1em 0}figure img{max-width:100%;border:1px solid #ddd}
figcaption{font-style:italic;font-size:.92em}code{background:#f3f3f3;padding:0 .2em}
nav li{margin:.1em 0}
"""


def to_html(sections, out: Path, *, title: str, preface: str = "") -> str:
    """One HTML file with every figure embedded (figure paths are relative to ``out``)."""
    parts = ["<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">',
             f"<title>{html.escape(title)}</title><style>{_STYLE}</style></head><body>",
             f"<h1>{html.escape(title)}</h1>"]
    if preface:
        parts.append(_html_text(preface))
    parts.append("<nav><h2>Contents</h2><ul>" + "".join(
        f'<li><a href="#{html.escape(s["id"])}">{html.escape(s["title"])}</a></li>'
        for s in sections) + "</ul></nav>")
    for s in sections:
        parts.append(f'<section id="{html.escape(s["id"])}"><h2>{html.escape(s["title"])}</h2>')
        parts.append(_html_text(s["text"]))
        parts += [_html_table(table) for table in s["tables"]]
        for figure in s["figures"]:
            parts.append(f'<figure><img src="{_embedded_png(Path(out) / figure["path"])}" '
                         f'alt="{html.escape(figure["caption"])}"><figcaption>'
                         f'{_inline(figure["caption"])}</figcaption></figure>')
        parts.append("</section>")
    parts.append("</body></html>")
    return "\n".join(parts) + "\n"


def check_sections(sections) -> None:
    ids = [s["id"] for s in sections]
    repeated = sorted({i for i in ids if ids.count(i) > 1})
    if repeated:
        raise SkelError(f"expected unique section ids, found {repeated} more than once",
                        field="sections")


def write_report(out, sections, *, title: str = "Skel report", preface: str = "",
                 overwrite: bool = True) -> tuple[Path, Path]:
    """``out/report.md`` and ``out/report.html`` from ``sections``, each through a temporary
    file; returns their paths. A missing figure is an error naming it."""
    out = Path(out)
    check_sections(sections)
    for s in sections:
        for figure in s["figures"]:
            if not (out / figure["path"]).is_file():
                raise SkelError(f"section {s['id']!r}: figure not found", source=out /
                                figure["path"])
    paths = out / "report.md", out / "report.html"
    texts = (to_markdown(sections, title=title, preface=preface),
             to_html(sections, out, title=title, preface=preface))
    for path, text in zip(paths, texts):
        with atomic_path(path, overwrite=overwrite) as tmp:
            Path(tmp).write_text(text, encoding="utf-8")
    return paths


__all__ = ["format_number", "stage_table", "to_markdown", "to_html", "write_report"]
