"""``report.html``: one self-contained page beside every Markdown report.

The page is the Markdown report (converted by Python-Markdown, with raw HTML in it escaped, so a
subject id or file name cannot inject markup), preceded by a box of the result file's warnings and
a summary (what was fitted, on what, the solver's status, the error per task, the parameters with
their intervals), and followed by the provenance (command, problem and data files with their SHA-256,
versions).  Figures are embedded as ``data:`` URIs: the file opens anywhere, sent by mail or moved.

Every report writer builds a :class:`Summary` from its result document and calls :func:`write_html`
into the same temporary folder as its Markdown, so both land (or neither) with the result.
"""

from __future__ import annotations

import base64
import datetime as _dt
import hashlib
import html
import platform
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path

from .. import __version__
from ..fileio import atomic_write_text, process_command
from .tables import Table

#: a folder given as provenance input contributes at most this many files (a cohort of 1 000 subjects
#: would otherwise list 2 000 checksums; the page says how many were left out)
MAX_FILES_PER_FOLDER = 40
MAX_PROVENANCE_FILES = 200


@dataclass
class Summary:
    """The top of a report page.

    ``status`` is ``"ok"``, ``"warning"`` or ``"failed"`` (the colour of the status line);
    ``facts`` are (label, text) pairs; ``tables`` follow them.
    """

    title: str
    status_text: str
    status: str = "ok"
    facts: list[tuple[str, str]] = field(default_factory=list)
    tables: list[Table] = field(default_factory=list)


def _markdown_to_html(text: str) -> str:
    import markdown  # only the report writers need it

    md = markdown.Markdown(extensions=["tables", "sane_lists"], output_format="html")
    # Raw HTML in a report comes from user data (ids, file names, messages): show it, never run it.
    md.preprocessors.deregister("html_block")
    md.inlinePatterns.deregister("html")
    return md.convert(text)


_IMG = re.compile(r'<img([^>]*?)src="([^"]*)"([^>]*)>')
_HREF = re.compile(r'href="([^"]*)"')
_SCHEME = re.compile(r"^\s*([a-zA-Z][a-zA-Z0-9+.-]*):")
#: link targets a report may carry; anything else (javascript:, data:, file:, //host) loses its link
_SAFE_SCHEMES = ("http", "https", "mailto")


def _data_uri(folder: Path, name: str) -> str | None:
    name = html.unescape(name)
    path = folder / name
    if not name or "/" in name or "\\" in name or ":" in name or name.startswith(".") or not path.is_file():
        return None
    kind = {".png": "image/png", ".svg": "image/svg+xml", ".jpg": "image/jpeg"}.get(path.suffix.lower())
    if kind is None:
        return None
    return f"data:{kind};base64," + base64.b64encode(path.read_bytes()).decode("ascii")


def _safe_href(target: str) -> bool:
    raw = html.unescape(target).strip()
    if raw.startswith(("//", "\\")):
        return False
    scheme = _SCHEME.match(raw)
    return scheme is None or scheme.group(1).lower() in _SAFE_SCHEMES


def _embed_images(body: str, folder: Path) -> tuple[str, set[str]]:
    """Every ``<img>`` of the converted Markdown becomes a ``data:`` URI of a figure of ``folder``, or, where
    there is no such figure (missing, or a path or address from user text), a visible note: a page never
    loads anything from elsewhere. Links keep only relative, http(s) and mailto targets."""
    used: set[str] = set()

    def sub(m):
        uri = _data_uri(folder, m.group(2))
        if uri is None:
            return f'<span class="missing">[figure not available: {m.group(2)}]</span>'
        used.add(html.unescape(m.group(2)))
        return f'<img{m.group(1)}src="{uri}" data-file="{m.group(2)}"{m.group(3)}>'

    body = _HREF.sub(lambda m: m.group(0) if _safe_href(m.group(1)) else 'href="#" data-unsafe-link=""', body)
    return _IMG.sub(sub, body), used


def sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _visible_files(folder: Path, depth: int = 2) -> list[Path]:
    """The visible files of ``folder`` and of its visible subfolders, ``depth`` levels down (a folder of
    subject folders: each subject's files), sorted."""
    out = []
    try:
        entries = sorted(folder.iterdir())
    except OSError:
        return out
    for q in entries:
        if q.name.startswith("."):
            continue
        if q.is_file():
            out.append(q)
        elif q.is_dir() and depth > 1:
            out += _visible_files(q, depth - 1)
    return out


def _input_files(inputs) -> tuple[list[Path], int]:
    """The files behind ``inputs`` (a folder stands for its visible files and its subfolders'), and how many
    were left out."""
    files, left = [], 0
    for p in inputs:
        p = Path(p)
        if p.is_dir():
            inner = _visible_files(p)
            files += inner[:MAX_FILES_PER_FOLDER]
            left += max(0, len(inner) - MAX_FILES_PER_FOLDER)
        elif p.is_file():
            files.append(p)
    seen, unique = set(), []
    for f in files:
        key = f.resolve()
        if key not in seen:
            seen.add(key)
            unique.append(f)
    left += max(0, len(unique) - MAX_PROVENANCE_FILES)
    return unique[:MAX_PROVENANCE_FILES], left


def _versions() -> list[tuple[str, str]]:
    out = [("myocal", __version__), ("Python", platform.python_version())]
    for name in ("casadi", "numpy", "scipy", "matplotlib"):
        mod = sys.modules.get(name)
        if mod is not None:
            out.append((name, getattr(mod, "__version__", "?")))
    return out


_CSS = """
body{font:15px/1.45 system-ui,-apple-system,"Segoe UI",Roboto,sans-serif;margin:0;color:#1d2430;background:#f6f7f9}
.page{max-width:1180px;margin:0 auto;padding:18px 28px 40px;background:#fff;min-height:100vh}
h1{font-size:1.55em;margin:.2em 0 .1em}h2{font-size:1.2em;margin:1.4em 0 .5em;border-bottom:1px solid #dde1e6;padding-bottom:.2em}
h3{font-size:1.05em}.meta{color:#5b6573;font-size:.9em;margin:0 0 12px}
code{font:.92em ui-monospace,SFMono-Regular,Menlo,monospace;background:#f0f2f5;padding:0 .25em;border-radius:3px}
table{border-collapse:collapse;margin:.5em 0 1em;font-size:.9em}th,td{border:1px solid #d6dae0;padding:3px 7px;text-align:left;vertical-align:top}
th{background:#eef1f5}tr:nth-child(even) td{background:#fafbfc}
img{max-width:100%;height:auto;border:1px solid #e3e6ea;margin:.4em 0}
.warnings{border:2px solid #d08700;background:#fff8e6;border-radius:6px;padding:6px 14px;margin:8px 0 12px;max-height:11em;overflow:auto}
.warnings h2{border:0;margin:.2em 0;font-size:1.05em;color:#7a4f00}.warnings li{margin:.15em 0;font-size:.9em}
.summary{border:1px solid #c9d3df;background:#f7f9fc;border-radius:6px;padding:8px 16px 4px;margin:0 0 14px}
.summary h2{border:0;margin:.3em 0}.status{font-weight:600;font-size:1.08em;padding:3px 8px;border-radius:4px;display:inline-block}
.status.ok{background:#e3f4e6;color:#145a22}.status.warning{background:#fff1cc;color:#6b4a00}.status.failed{background:#fde2e2;color:#8a1414}
dl.facts{display:grid;grid-template-columns:max-content 1fr;gap:2px 14px;margin:8px 0}dl.facts dt{color:#5b6573}dl.facts dd{margin:0}
.tables{display:flex;flex-wrap:wrap;gap:4px 28px}.tables figure{margin:0}.tables figcaption{font-weight:600;font-size:.9em}
.note{color:#5b6573;font-size:.85em}.missing{color:#8a1414;font-style:italic}.provenance td{font-size:.85em;word-break:break-all}
"""


def _table_html(t: Table) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in t.header)
    rows = "".join("<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in r) + "</tr>" for r in t.rows)
    note = f'<div class="note">{html.escape(t.note)}</div>' if t.note else ""
    return (f"<figure><figcaption>{html.escape(t.caption)}</figcaption>"
            f"<table><thead><tr>{head}</tr></thead><tbody>{rows}</tbody></table>{note}</figure>")


def _warning_text(w) -> str:
    if isinstance(w, dict):
        return str(w.get("message") or w.get("code") or "")
    return "" if w is None else str(w)


def render(folder: Path, summary: Summary, markdown_text: str, warnings=(), inputs=(), command: str | None = None,
           result_files=()) -> str:
    """The page as a string; figures are read from ``folder`` (the result's own files)."""
    folder = Path(folder)
    # the page's header carries the title; the Markdown's own first heading would repeat it
    markdown_text = re.sub(r"\A# [^\n]*\n", "", markdown_text)
    body, used = _embed_images(_markdown_to_html(markdown_text), folder)
    loose = [(n, _data_uri(folder, n)) for n in sorted(p.name for p in folder.glob("*.png") if p.name not in used)]
    loose = [(n, uri) for n, uri in loose if uri is not None]
    if loose:
        body += "<h2>Figures</h2>" + "".join(
            f'<figure><img alt="{html.escape(n)}" src="{uri}" data-file="{html.escape(n)}">'
            f"<figcaption>{html.escape(n)}</figcaption></figure>" for n, uri in loose)
    warnings = [t for t in (_warning_text(w) for w in warnings) if t]
    warn_html = ""
    if warnings:
        items = "".join(f"<li>{html.escape(w)}</li>" for w in warnings)
        warn_html = (f'<section class="warnings" id="warnings"><h2>{len(warnings)} warning'
                     f'{"s" if len(warnings) != 1 else ""}</h2><ul>{items}</ul></section>')
    facts = "".join(f"<dt>{html.escape(k)}</dt><dd>{html.escape(v)}</dd>" for k, v in summary.facts)
    tables = "".join(_table_html(t) for t in summary.tables)
    summary_html = (f'<section class="summary" id="summary"><h2>Summary</h2>'
                    f'<div class="status {summary.status}" id="status">{html.escape(summary.status_text)}</div>'
                    f'<dl class="facts">{facts}</dl><div class="tables">{tables}</div></section>')
    files, left = _input_files(inputs)
    rows = "".join(f"<tr><td>{html.escape(str(f))}</td><td><code>{sha256(f)}</code></td></tr>" for f in files)
    if left:
        rows += f"<tr><td colspan=2>{left} more input files not listed</td></tr>"
    versions = ", ".join(f"{k} {v}" for k, v in _versions())
    written = _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat()
    command = command if command is not None else process_command()
    result_list = ", ".join(f"<code>{html.escape(r)}</code>" for r in result_files)
    prov = (f'<section class="provenance" id="provenance"><h2>Provenance</h2><dl class="facts">'
            f"<dt>command</dt><dd><code>{html.escape(command)}</code></dd>"
            f"<dt>written</dt><dd>{written}</dd><dt>versions</dt><dd>{html.escape(versions)}</dd>"
            + (f"<dt>result files</dt><dd>{result_list}</dd>" if result_files else "")
            + "</dl>" + (f"<table><thead><tr><th>input file</th><th>SHA-256 (when the report was written)</th></tr>"
                         f"</thead><tbody>{rows}</tbody></table>" if rows else "") + "</section>")
    title = html.escape(summary.title)
    return (f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
            f'<meta name="viewport" content="width=device-width, initial-scale=1"><title>{title}</title>'
            f'<meta name="generator" content="myocal {__version__}"><style>{_CSS}</style></head>'
            f'<body><div class="page"><header><h1>{title}</h1><p class="meta">myocal {__version__}, {written}</p>'
            f"</header>{warn_html}{summary_html}<main id=\"report\">{body}</main>{prov}</div></body></html>\n")


def write_html(folder: Path, summary: Summary, markdown_text: str, warnings=(), inputs=(), name: str = "report.html",
               command: str | None = None, result_files=()) -> None:
    """Write ``folder/name`` (atomically) from the report's Markdown and summary."""
    atomic_write_text(Path(folder) / name, render(folder, summary, markdown_text, warnings, inputs, command,
                                                  result_files))


def write_report(folder: Path, markdown_text: str, summary: Summary, warnings=(), inputs=(),
                 markdown_name: str = "report.md", command: str | None = None, result_files=()) -> None:
    """A result's two reports, each written atomically: ``folder/markdown_name`` and ``folder/report.html``
    (the Markdown, headed by ``summary`` and ``warnings``; see :func:`render`)."""
    atomic_write_text(Path(folder) / markdown_name, markdown_text)
    files = list(result_files) if markdown_name in result_files else [markdown_name, *result_files]
    write_html(folder, summary, markdown_text, warnings, inputs, command=command, result_files=files)


def listing(names, limit: int = 6) -> str:
    """``a, b, c ...``: the first ``limit`` of ``names`` (a summary line, not the full table)."""
    names = list(names)
    return ", ".join(names[:limit]) + (" ..." if len(names) > limit else "")


