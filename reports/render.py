"""A report's sections as one self-contained HTML page (figures embedded as PNG, no
network, readable on a phone) and as a PDF of the same page (WeasyPrint)."""

from __future__ import annotations

import base64
import html
import io
from pathlib import Path

from matplotlib.figure import Figure

from stackarena.reports.parts import Section, fmt


def _png(fig: Figure) -> str:
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=110)
    return base64.b64encode(buffer.getvalue()).decode()


CSS = """
body{font-family:system-ui,-apple-system,'DejaVu Sans',sans-serif;margin:0 auto;max-width:1100px;
padding:12px;color:#222;line-height:1.4} h1{font-size:1.5em} h2{font-size:1.2em;
border-bottom:1px solid #ccc} .scroll{overflow-x:auto} table{border-collapse:collapse;
font-size:.85em;margin:.5em 0} td,th{border:1px solid #ddd;padding:3px 6px;text-align:right}
th{background:#f3f3f3} td:first-child,th:first-child{text-align:left}
td,th{overflow-wrap:break-word}
img{max-width:100%;height:auto} .note{margin:.2em 0} .warning{margin:.3em 0;padding:.3em .5em;
background:#fff4e5;border-left:4px solid #e69500} .headline .note{font-size:1.05em}
.sql{font-family:monospace;font-size:.75em;color:#555;word-break:break-all}
figcaption{font-size:.85em;color:#444} figure{margin:.5em 0}
@page{size:A4 portrait;margin:14mm 12mm;@bottom-right{content:counter(page) " / " counter(pages);
font-size:8pt;color:#666}}
@media print{body{max-width:none;padding:0;font-size:9.5pt} .scroll{overflow:visible}
table{font-size:6.5pt;width:100%;table-layout:fixed} td,th{padding:1px 3px;
overflow-wrap:anywhere;word-break:break-word} h2{break-after:avoid}
figure,tr{break-inside:avoid} img{max-height:120mm;width:auto;max-width:100%}
.sql{font-size:6pt}}
"""


def to_html(title: str, sections: list[Section]) -> str:
    """The page: each section's notes, tables and figures; every table names the query its
    rows came from, and the queries are written out once, in an appendix at the end."""
    queries: dict[str, int] = {}  # each distinct query (or source) → its number
    parts = [
        f"<!doctype html><html lang='en'><head><meta charset='utf-8'><meta name='viewport' "
        f"content='width=device-width, initial-scale=1'><title>{html.escape(title)}</title>"
        f"<style>{CSS}</style></head><body><h1>{html.escape(title)}</h1>"
    ]
    if len(sections) > 3:  # a study's report: a table of contents first
        items = "".join(f"<li><a href='#s{i}'>{html.escape(s.title)}</a></li>"
                        for i, s in enumerate(sections))  # fmt: skip
        parts.append(f"<nav class='toc'><h2>Contents</h2><ol>{items}</ol></nav>")
    for i, s in enumerate(sections):
        css = s.title.lower().split()[0]
        parts.append(f"<section class='{html.escape(css)}' id='s{i}'>"
                     f"<h2>{html.escape(s.title)}</h2>")  # fmt: skip
        for n in s.notes:
            kind = "warning" if n.startswith("Warning") else "note"
            parts.append(f"<p class='{kind}'>{html.escape(n)}</p>")
        for caption, frame, sql in s.tables:
            head = "".join(f"<th>{html.escape(str(c))}</th>" for c in frame.columns)
            body = "".join(
                "<tr>" + "".join(f"<td>{html.escape(fmt(v))}</td>" for v in row) + "</tr>"
                for row in frame.itertuples(index=False)
            )
            q = queries.setdefault(sql, len(queries) + 1)
            parts.append(
                f"<p><b>{html.escape(caption)}</b></p><div class='scroll'><table>"
                f"<tr>{head}</tr>{body}</table></div>"
                f"<p class='sql'>rows: <a href='#query-{q}'>query {q}</a></p>"
            )
        for caption, fig in s.figures:
            parts.append(
                f"<figure><img alt='{html.escape(caption)}' "
                f"src='data:image/png;base64,{_png(fig)}'><figcaption>"
                f"{html.escape(caption)}</figcaption></figure>"
            )
        parts.append("</section>")
    if queries:
        parts.append("<section class='queries'><h2>Appendix: the queries</h2>")
        parts += [
            f"<p class='sql' id='query-{q}'>{q}. {html.escape(sql)}</p>"
            for sql, q in queries.items()
        ]
        parts.append("</section>")
    parts.append("</body></html>")
    return "\n".join(parts)


def to_pdf(path: Path, page: str) -> None:
    """The HTML page laid out by WeasyPrint: A4 portrait, tables as tables, figures
    scaled to the page, page numbers."""
    import logging

    import weasyprint

    logging.getLogger("fontTools").setLevel(logging.WARNING)
    weasyprint.HTML(string=page).write_pdf(path)
