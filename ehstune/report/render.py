"""Rendering a report as HTML and Markdown, and writing every file of it.

The HTML is self-contained: inline CSS and the PNG figures embedded as base64 data URIs (the
PNGs are also written beside it, for the Markdown twin and for direct use).
"""

from __future__ import annotations

import base64
import html
import json
import os
from collections.abc import Sequence
from pathlib import Path

import pandas as pd

from ..analysis.worst import worst_file
from ..controllers import all_gain_columns
from ..fileio import FileWriteError, Owned, atomic_files, check_output, check_output_dir
from ..sim.metrics import METRIC_NAMES
from . import blocks as rb
from .appendix import extras_blocks, stability_blocks
from .blocks import Block
from .build import Report, build_report
from .data import ReportData
from .decision_blocks import decision_blocks
from .escape import user_markdown
from .figures import draw_all
from .phase_blocks import phase_blocks
from .resim_blocks import paired_blocks, time_domain_blocks
from .transfer_blocks import transfer_blocks


def report_blocks(rep: Report, figs: dict[str, Path]) -> list[Block]:
    """The report as blocks, in reading order."""
    d = rep.data
    return [
        *decision_blocks(d, rep.decision),
        *rb._overview(rep),
        *rb._fronts(rep, figs),
        *rb._recommended(d),
        *transfer_blocks(d),
        *paired_blocks(rep),
        *time_domain_blocks(d),
        *phase_blocks(d),
        *stability_blocks(d),
        *extras_blocks(d),
    ]


CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",Roboto,sans-serif;max-width:1180px;
margin:1.5em auto;padding:0 1em;color:#1b1b1b;line-height:1.45}
h1{font-size:1.6em;margin-bottom:.2em}h2{font-size:1.25em;border-bottom:1px solid #ccd;
padding-bottom:.15em;margin-top:1.6em}table{border-collapse:collapse;margin:.6em 0;font-size:.86em}
th,td{border:1px solid #ccd;padding:.25em .5em;text-align:left;vertical-align:top}
th{background:#eef1f6}tr:nth-child(even) td{background:#fafbfd}img{max-width:100%;
border:1px solid #dde;margin:.4em 0}figure{margin:.8em 0}figcaption{font-size:.85em;color:#555}
.note{background:#fff7e0;border-left:4px solid #e0a800;padding:.4em .8em}code{font-size:.92em}
"""

# Records page errors and checks every image after load, for the headless-browser test.
CHECK_JS = """(function(){var errs=[];
window.addEventListener('error',function(e){errs.push(String(e.message||e.type));},true);
var ce=console.error;console.error=function(){errs.push(Array.prototype.join.call(arguments,' '));
return ce.apply(console,arguments);};
window.addEventListener('load',function(){var im=document.images,ok=im.length>0;
for(var i=0;i<im.length;i++){if(!(im[i].complete&&im[i].naturalWidth>0)){ok=false;}}
var b=document.body;b.dataset.images=String(im.length);b.dataset.imagesOk=String(ok);
b.dataset.errors=String(errs.length);b.dataset.errorText=errs.join(' | ');});})();"""


def to_html(d: ReportData, blocks: list[Block], figs: dict[str, Path]) -> str:
    """Self-contained HTML: inline CSS, figures as base64 data URIs."""
    return html_page(f"ehstune report: {html.escape(d.name)}", blocks, figs)


def html_page(
    title: str, blocks: list[Block], figs: dict[str, Path], file_names: bool = True
) -> str:
    """A self-contained HTML page of ``blocks`` under ``title`` (HTML, escaped by the caller):
    inline CSS and browser check, figures as base64 data URIs, captioned with their file
    names when ``file_names``."""
    parts = [f"<h1>{title}</h1>"]
    for b in blocks:
        if b.kind == "h2":
            parts.append(f"<h2>{html.escape(b.text)}</h2>")
        elif b.kind == "p":
            parts.append(f"<p>{b.text}</p>")
        elif b.kind in ("ul", "note"):
            cls = ' class="note"' if b.kind == "note" else ""
            parts.append(f"<ul{cls}>" + "".join(f"<li>{i}</li>" for i in b.items) + "</ul>")
        elif b.kind == "table":
            head = "".join(f"<th>{html.escape(h)}</th>" for h in b.header)
            body = "".join("<tr>" + "".join(f"<td>{c}</td>" for c in r) + "</tr>" for r in b.rows)
            parts.append(f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>")
        elif b.kind == "img" and b.key in figs:
            data = base64.b64encode(figs[b.key].read_bytes()).decode("ascii")
            caption = f"{b.text} ({figs[b.key].name})" if file_names else b.text
            parts.append(
                f'<figure><img alt="{b.text}" src="data:image/png;base64,{data}">'
                f"<figcaption>{caption}</figcaption></figure>"
            )
    return (
        '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
        f"<title>{title}</title><style>{CSS}</style>"
        f"<script>{CHECK_JS}</script></head><body>\n" + "\n".join(parts) + "\n</body></html>\n"
    )


def md_text(s: str) -> str:
    """HTML fragment → Markdown text (the few tags the blocks use)."""
    s = user_markdown(s)  # user strings: escaped for Markdown (report.escape)
    for a, b in (("<b>", "**"), ("</b>", "**"), ("<code>", "`"), ("</code>", "`")):
        s = s.replace(a, b)
    return html.unescape(s)


def markdown_page(title: str, blocks: list[Block], figs: dict[str, Path]) -> str:
    """A page's blocks as Markdown under the heading ``title``; figures are linked as the
    PNG files beside it (the study report's and the identification report's twin)."""
    out = [f"# {title}", ""]
    for b in blocks:
        if b.kind == "h2":
            out += [f"## {b.text}", ""]
        elif b.kind == "p":
            out += [md_text(b.text), ""]
        elif b.kind in ("ul", "note"):
            pre = "> " if b.kind == "note" else ""
            out += [f"{pre}- {md_text(i)}" for i in b.items] + [""]
        elif b.kind == "table":
            cells = [[md_text(c).replace("|", "\\|") for c in r] for r in b.rows]
            out.append("| " + " | ".join(b.header) + " |")
            out.append("|" + "---|" * len(b.header))
            out += ["| " + " | ".join(r) + " |" for r in cells]
            out.append("")
        elif b.kind == "img" and b.key in figs:
            out += [f"![{md_text(b.text)}]({figs[b.key].name})", ""]
    return "\n".join(out)


def to_markdown(d: ReportData, blocks: list[Block], figs: dict[str, Path]) -> str:
    """The study report's Markdown twin."""
    return markdown_page(f"ehstune report: {d.name}", blocks, figs)


#: The files of a report (with its PNG figures and the worst-case caches it may write).
REPORT_FILES = ("report.html", "report.md", "fronts.csv", "dominance.csv", "*.png", "worst_*.json")


def check_report_dest(results_dir: str | Path, out: str | Path | None = None) -> Path:
    """The directory a report of ``results_dir`` goes to (``out``, default ``results_dir``),
    or FileWriteError: ``out`` must not be a symlink, a file, another results directory or an
    export directory, and no file of the report may be a symlink, a non-file or read-only."""
    src = Path(results_dir)
    dest = src if out is None else Path(out)
    if dest.exists() and src.exists() and os.path.samefile(dest, src):
        dest = src
    else:
        check_output_dir(dest, what="report --out")
    owned = (Owned(src, REPORT_FILES),)
    if dest.is_dir():
        # every file the report may replace, checked before anything is computed: the
        # decision (decision.json, validation.parquet) is written while the report is built
        drawn = {p.name for pattern in ("*.png", "worst_*.json") for p in dest.glob(pattern)}
        for name in ("report.html", "report.md", "fronts.csv", "dominance.csv", *sorted(drawn)):
            check_output(dest / name, owned, what="report")
    elif dest.exists():
        raise FileWriteError(f"{dest}: exists and is not a directory")
    return dest


def write_report(
    results_dir: str | Path,
    out: str | Path | None = None,
    formats: Sequence[str] = ("html", "md"),
    worst: bool = True,
) -> dict[str, Path]:
    """Build and write the report of ``results_dir`` into ``out`` (default: the same dir).

    Writes the PNG figures, ``fronts.csv``, ``dominance.csv`` and ``report.html`` /
    ``report.md`` per ``formats``; returns name → path of everything written. Every file is
    first written into a staging directory and all are moved into place together
    (:func:`ehstune.fileio.atomic_files`): a failure leaves the previous report whole and no
    partial files; nothing is ever written through a symbolic link. ``worst``: see
    :func:`~ehstune.report.build.build_report`.
    """
    dest = check_report_dest(results_dir, out)
    rep = build_report(results_dir, worst=worst)
    data = rep.data
    with atomic_files(dest) as stage:
        figs = draw_all(data, stage.staging)
        for p in figs.values():
            stage.path(p.name)
        staged: dict[str, Path] = dict(figs)
        fronts_table(data).to_csv(stage.path("fronts.csv"), index=False)
        staged["fronts.csv"] = stage.path("fronts.csv")
        staged["dominance.csv"] = dominance_csv(rep, stage.path("dominance.csv"))
        for w in rep.decision.worst.values():
            if w.record is not None:  # a worst case searched by this report: cache it
                name = worst_file(w.controller)
                text = json.dumps(w.record, indent=2, allow_nan=False) + "\n"
                staged[name] = stage.write_text(name, text)
        blocks = report_blocks(rep, figs)
        if "md" in formats:
            staged["report.md"] = stage.write_text("report.md", to_markdown(data, blocks, figs))
        if "html" in formats:
            staged["report.html"] = stage.write_text("report.html", to_html(data, blocks, figs))
    return {k: stage.final(p) for k, p in staged.items()}


def dominance_csv(rep: Report, path: Path) -> Path:
    """Write the dominance matrix and each controller's hypervolume (``dominance.csv``).

    One row per dominating controller: ``controller``, ``hypervolume``, then one column per
    dominated controller holding the share of its front dominated (empty on the diagonal).
    """
    s = rep.stats
    table = s.dominance.copy()
    table.insert(0, "hypervolume", s.hypervolume.reindex(table.index))
    table.index.name = "controller"
    table.columns.name = None
    table.reset_index().to_csv(path, index=False)
    return path


def fronts_table(data: ReportData) -> pd.DataFrame:
    """The feasible front points of every controller (the rows of ``fronts.csv``)."""
    frames = []
    for r in data.controllers.values():
        if len(r.front) == 0:
            continue
        df = r.front.copy()
        rec = -1 if r.recommended is None else int(r.recommended["trial"])
        df["recommended"] = df["trial"] == rec
        frames.append(df)
    if not frames:
        return pd.DataFrame(columns=["controller", "trial", *data.objectives, "recommended"])
    out = pd.concat(frames, ignore_index=True)
    gains = [g for g in all_gain_columns() if g in out]
    margins = [m for m in out.columns if m.startswith("margin_")]
    metrics = [m for m in METRIC_NAMES if m in out and m not in data.objectives]
    cols = ["controller", "trial", "recommended", *data.objectives, *metrics, *gains, *margins]
    return out[cols + (["is_paper"] if "is_paper" in out else [])]
