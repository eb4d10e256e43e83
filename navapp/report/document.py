"""A report as data, written three ways: ``report.html``, ``report.json`` and the PNGs.

Why one model for all: every figure the page shows must also be in the JSON (a script
compares runs by reading it), and every plot must exist as a PNG beside the page. The
page is self-contained (styles inline, plots as base64 data URIs): it opens from a USB
stick on a clinic PC without a network.
"""

from __future__ import annotations

import base64
import html
import json
import math
import platform
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from navapp import atomicio

MEASURED = "measured"
NEEDS_TRUTH = "needs ground truth"
NOT_MEASURED = "not measured"


@dataclass
class Table:
    title: str
    columns: list[str]
    rows: list[list]  # cells: str, int, float or None (shown as "-")


@dataclass
class Plot:
    name: str  # file stem of the PNG: letters, digits, "_" and "-"
    title: str
    png: bytes


@dataclass
class Section:
    """One experiment or check: its figures (``data``), tables, plots and notes."""

    key: str  # the section's key in report.json
    title: str
    status: str = MEASURED  # MEASURED, NEEDS_TRUTH or NOT_MEASURED
    summary: str = ""  # one or two sentences: what was measured, how
    data: dict = field(default_factory=dict)  # machine-readable figures
    tables: list[Table] = field(default_factory=list)
    plots: list[Plot] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


@dataclass
class Report:
    title: str
    kind: str  # "navapp-bench-paper/1", "navapp-qa/1", ...
    sections: list[Section]
    meta: dict = field(default_factory=dict)  # command, machine, timings, ...
    verdicts: list[dict] = field(default_factory=list)  # plain per-camera verdicts (qa)
    intro: str = ""

    def section(self, key: str) -> Section:
        return next(s for s in self.sections if s.key == key)


def machine() -> str:
    """The machine a figure was measured on (timings mean little without it)."""
    import os

    return (
        f"{platform.machine()}, {platform.processor() or 'cpu'}, {os.cpu_count()} cores, "
        f"Python {platform.python_version()}"
    )


def jsonable(x):
    """numpy scalars and arrays as plain JSON; NaN and infinities as null."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(float(x)) else None
    if isinstance(x, (np.bool_,)):
        return bool(x)
    return x


def to_json(report: Report) -> dict:
    return jsonable(
        {
            "kind": report.kind,
            "title": report.title,
            "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "meta": report.meta,
            "verdicts": report.verdicts,
            "sections": {
                s.key: {
                    "title": s.title,
                    "status": s.status,
                    "summary": s.summary,
                    **s.data,
                    "tables": [
                        {"title": t.title, "columns": t.columns, "rows": t.rows} for t in s.tables
                    ],
                    "plots": [f"{p.name}.png" for p in s.plots],
                    "notes": s.notes,
                }
                for s in report.sections
            },
        }
    )


def cell(x) -> str:
    """A table cell as people read it: 3 significant decimals, "-" for nothing."""
    if x is None:
        return "-"
    if isinstance(x, (bool, np.bool_)):
        return "yes" if x else "no"
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    if isinstance(x, (float, np.floating)):
        v = float(x)
        if not math.isfinite(v):
            return "-"
        if v == 0:
            return "0"
        if abs(v) >= 100:
            return f"{v:.1f}"
        if abs(v) >= 1:
            return f"{v:.2f}"
        return f"{v:.3g}" if abs(v) < 0.001 else f"{v:.4f}".rstrip("0").rstrip(".")
    return str(x)


CSS = """
body{font-family:system-ui,-apple-system,'Segoe UI',sans-serif;margin:2em auto;max-width:70em;
padding:0 1em;color:#1d2733;line-height:1.45}
h1{font-size:1.6em;margin-bottom:.2em}h2{margin-top:2em;border-bottom:2px solid #d8dee6;
padding-bottom:.2em}h3{font-size:1.05em;margin:1.2em 0 .4em}
table{border-collapse:collapse;margin:.4em 0 1em;font-size:.92em}
th,td{border:1px solid #c9d1db;padding:.25em .6em;text-align:right}
th{background:#eef2f6}td:first-child,th:first-child{text-align:left}
.status{display:inline-block;padding:.05em .6em;border-radius:.8em;font-size:.8em;
font-weight:600;vertical-align:middle;margin-left:.5em}
.measured{background:#d9f2e1;color:#145c2e}.needs{background:#fde8c8;color:#7a4a00}
.not{background:#e3e6ea;color:#444}
.meta{color:#56606b;font-size:.9em}.note{color:#56606b;font-size:.9em;margin:.2em 0}
figure{margin:1em 0}figure img{max-width:100%;border:1px solid #e1e6ec}
figcaption{font-size:.9em;color:#56606b}
.verdict-ok{color:#145c2e;font-weight:600}.verdict-check{color:#9a5b00;font-weight:600}
.verdict-bad{color:#a3191b;font-weight:600}
"""


def _table_html(t: Table) -> str:
    head = "".join(f"<th>{html.escape(str(c))}</th>" for c in t.columns)
    body = "".join(
        "<tr>" + "".join(f"<td>{html.escape(cell(x))}</td>" for x in row) + "</tr>"
        for row in t.rows
    )
    return f"<h3>{html.escape(t.title)}</h3><table><tr>{head}</tr>{body}</table>"


def _status_html(status: str) -> str:
    cls = {MEASURED: "measured", NEEDS_TRUTH: "needs"}.get(status, "not")
    return f'<span class="status {cls}">{html.escape(status)}</span>'


def _verdict_class(verdict: str) -> str:
    if verdict.startswith("ok"):
        return "verdict-ok"
    if verdict.startswith("recalibrate") or verdict.startswith("no "):
        return "verdict-bad"
    return "verdict-check"


def to_html(report: Report) -> str:
    parts = [
        "<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>",
        f"<title>{html.escape(report.title)}</title><style>{CSS}</style></head><body>",
        f"<h1>{html.escape(report.title)}</h1>",
    ]
    if report.intro:
        parts.append(f"<p>{html.escape(report.intro)}</p>")
    meta = "; ".join(f"{k}: {v}" for k, v in report.meta.items() if not isinstance(v, dict))
    parts.append(f"<p class='meta'>{html.escape(meta)}</p>")
    if report.verdicts:
        parts.append(
            "<h2>Verdict per camera</h2><table><tr><th>camera</th><th>verdict</th><th>why</th></tr>"
        )
        for v in report.verdicts:
            parts.append(
                f"<tr><td>{html.escape(v['camera'])}</td>"
                f"<td class='{_verdict_class(v['verdict'])}'>{html.escape(v['verdict'])}</td>"
                f"<td>{html.escape(v['why'])}</td></tr>"
            )
        parts.append("</table>")
    parts.append(
        "<p>"
        + " · ".join(
            f"<a href='#{html.escape(s.key)}'>{html.escape(s.title)}</a>" for s in report.sections
        )
        + "</p>"
    )
    for s in report.sections:
        parts.append(
            f"<h2 id='{html.escape(s.key)}'>{html.escape(s.title)}{_status_html(s.status)}</h2>"
        )
        if s.summary:
            parts.append(f"<p>{html.escape(s.summary)}</p>")
        parts.extend(_table_html(t) for t in s.tables)
        for p in s.plots:
            b64 = base64.b64encode(p.png).decode("ascii")
            parts.append(
                f"<figure><img alt='{html.escape(p.title)}' src='data:image/png;base64,{b64}'>"
                f"<figcaption>{html.escape(p.title)} ({html.escape(p.name)}.png)</figcaption>"
                "</figure>"
            )
        parts.extend(f"<p class='note'>{html.escape(n)}</p>" for n in s.notes)
    parts.append("</body></html>")
    return "\n".join(parts)


def prepare_out_dir(out_dir: str | Path) -> Path:
    """The report folder, made if missing and checked writable before minutes of work."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    atomicio.check_writable(out / "report.json")
    return out


def write_report(report: Report, out_dir: str | Path) -> list[Path]:
    """``report.html``, ``report.json`` and one PNG per plot into ``out_dir`` (made if
    missing); each file written atomically. Returns the paths written."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for s in report.sections:
        for p in s.plots:
            path = out / f"{p.name}.png"
            atomicio.write_bytes(path, p.png)
            written.append(path)
    for name, text in (
        ("report.json", json.dumps(to_json(report), indent=1)),
        ("report.html", to_html(report)),
    ):
        atomicio.write_text(out / name, text)
        written.append(out / name)
    return written
