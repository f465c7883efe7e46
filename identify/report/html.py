"""Writing a :class:`~sinelab.identify.report.build.Report`: one self-contained HTML file
(figures inline as SVG, no scripts, no network), a PDF (matplotlib's PdfPages), or one
image per figure. Every output is written to a temporary file and renamed into place.

The HTML is built for reading and for checking: each section has an id (``overview``,
``bode``, ``nyquist``, ``margins``, ``dropout``, ``df``, ``time``, ``summary``,
``provenance``), each figure is a ``<figure id="fig-ID" data-measured="n"
data-predicted="m">``, each table a ``<table id="table-ID">`` whose numeric cells carry
their full value in ``data-value``.
"""

from __future__ import annotations

import html
import io
import math
from pathlib import Path
from typing import Sequence

from sinelab.data.errors import ConfigError

from sinelab.identify.report.build import Report, Table, config_text
from sinelab.identify.report.figures import ReportFigure, build_figures, close_figures

SECTIONS = (("overview", "Overview"), ("bode", "Bode diagrams: measured against predicted"),
            ("nyquist", "Nyquist plots and the circle criterion"),
            ("margins", "Stability margins"), ("dropout", "Dropout levels"),
            ("df", "The describing function"), ("time", "Time series"),
            ("summary", "Differences per curve and band"), ("provenance", "Provenance"))

FORMATS = ("html", "pdf")
FIGURE_FORMATS = ("svg", "png")

_CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",sans-serif;margin:2em auto;max-width:1100px;
padding:0 1em;color:#222;line-height:1.45}
h1{font-size:1.7em;margin-bottom:.2em}h2{border-bottom:1px solid #ccc;padding-bottom:.2em;
margin-top:2em}
.meta{color:#555;font-size:.9em}nav a{margin-right:1em}
figure{margin:1.5em 0}figure svg{max-width:100%;height:auto}
figcaption{font-size:.9em;color:#444}
table{border-collapse:collapse;font-size:.85em;margin:.8em 0}
th,td{border:1px solid #ccc;padding:.2em .5em;text-align:right}
th{background:#f2f2f2}td.text{text-align:left}
.agrees{color:#176317;font-weight:600}.differs{color:#a31515;font-weight:600}
p.text{max-width:60em}pre{background:#f7f7f7;padding:.6em;overflow-x:auto;font-size:.8em}
"""


def _fmt(v) -> tuple[str, str | None]:
    """Display text and the full value (for ``data-value``) of a table cell."""
    if isinstance(v, bool) or v is None:
        return ("" if v is None else ("yes" if v else "no")), None
    if isinstance(v, int):
        return str(v), str(v)
    if isinstance(v, float) or hasattr(v, "dtype"):
        x = float(v)
        if math.isnan(x):
            return "–", "nan"
        if math.isinf(x):
            return ("∞" if x > 0 else "-∞"), repr(x)
        return f"{x:.4g}", repr(x)
    return str(v), None


def table_html(t: Table) -> str:
    head = "".join(f"<th>{html.escape(c)}</th>" for c in t.columns)
    body = []
    for row in t.rows:
        cells = []
        for v in row:
            text, full = _fmt(v)
            cls = ' class="text"' if full is None else ""
            if isinstance(v, str) and v.startswith(("agrees", "differs")):
                cls = f' class="text {v.split(":")[0]}"'
            data = f' data-value="{html.escape(full)}"' if full is not None else ""
            cells.append(f"<td{cls}{data}>{html.escape(text)}</td>")
        body.append("<tr>" + "".join(cells) + "</tr>")
    note = f'<p class="meta">{html.escape(t.note)}</p>' if t.note else ""
    return (f'<h3>{html.escape(t.title)}</h3><table id="table-{html.escape(t.id)}">'
            f'<thead><tr>{head}</tr></thead><tbody>{"".join(body)}</tbody></table>{note}')


def _svg(fig: ReportFigure) -> str:
    import matplotlib

    buf = io.StringIO()
    with matplotlib.rc_context({"svg.hashsalt": fig.id, "svg.fonttype": "path"}):
        fig.figure.savefig(buf, format="svg")
    text = buf.getvalue()
    return text[text.index("<svg"):]


def _caption(f: ReportFigure) -> str:
    """The figure's caption (how to read it); its title is in the figure."""
    return f"<figcaption>{html.escape(f.caption)}</figcaption>" if f.caption else ""


def _text(report: Report, key: str) -> str:
    t = report.texts.get(key)
    return f'<p class="text">{html.escape(t)}</p>' if t else ""


def _overview(report: Report) -> Table:
    rows = []
    for c in report.curves:
        for r, v in c.verdict(report.tolerance_db, report.tolerance_deg).items():
            rows.append((c.label, r, c.measured.status, len(c.measured), v))
    return Table("overview", "Verdict per curve and response",
                 ("curve", "response", "status", "points", "verdict"), tuple(rows))


def _circle_table(report: Report) -> Table | None:
    lim = report.limits
    if lim is None:
        return None
    rows = [("measured", lim.circle_measured.min_re_g, lim.circle_measured.frequency_hz,
             lim.circle_measured.alpha_max, lim.alpha, lim.circle_measured.holds_for(lim.alpha))]
    if lim.circle_predicted is not None:
        cp = lim.circle_predicted
        rows.append(("predicted", cp.min_re_g, cp.frequency_hz, cp.alpha_max, lim.alpha,
                     cp.holds_for(lim.alpha)))
    return Table("circle", f"Circle criterion from the linear limits {lim.low.label} and "
                 f"{lim.high.label}", ("source", "min Re G [1]", "at [Hz]",
                                        "alpha guaranteed below", "alpha", "holds"),
                 tuple(rows), "Absolute stability for every sector [0, alpha] nonlinearity "
                 "with Re G > -1/alpha at all frequencies.")


def render_html(report: Report, figures: Sequence[ReportFigure]) -> str:
    by_section: dict[str, list[str]] = {k: [] for k, _ in SECTIONS}
    for f in figures:
        by_section[f.section].append(
            f'<figure id="fig-{html.escape(f.id)}" data-measured="{f.drawn["measured"]}" '
            f'data-predicted="{f.drawn["predicted"]}" data-fitted="{f.drawn.get("fitted", 0)}" '
            f'data-hb="{f.drawn.get("hb", 0)}">'
            f'{_svg(f)}{_caption(f)}</figure>{_text(report, f.id)}')
    by_section["overview"].append(table_html(_overview(report)))
    margins = report.margins_table()
    if margins.rows:
        by_section["margins"].append(table_html(margins))
    circle = _circle_table(report)
    if circle is not None:
        by_section["margins"].append(table_html(circle))
    for t in report.tables:
        by_section["margins" if t.id.startswith("table-i") else "overview"].append(table_html(t))
    summary = report.summary_table()
    if summary.rows:
        by_section["summary"].append(table_html(summary))
    flagged = report.flagged_table()
    by_section["summary"].append(table_html(flagged) if flagged.rows
                                 else "<p>No flagged points.</p>")
    by_section["provenance"].append(_provenance(report))
    parts = []
    nav = []
    for key, title in SECTIONS:
        if not by_section[key]:
            continue
        nav.append(f'<a href="#{key}">{html.escape(title.split(":")[0])}</a>')
        parts.append(f'<section id="{key}"><h2>{html.escape(title)}</h2>{_text(report, key)}'
                     + "".join(by_section[key]) + "</section>")
    sources = ", ".join(html.escape(s) for s in report.sources)
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>{html.escape(report.title)}</title><style>{_CSS}</style></head><body>"
            f"<h1>{html.escape(report.title)}</h1><p class=\"meta\">sinelab "
            f"{html.escape(report.software_version)}, {html.escape(report.created_utc)}; "
            f"from {sources}</p><nav>{''.join(nav)}</nav>{''.join(parts)}</body></html>\n")


def _provenance(report: Report) -> str:
    out = [table_html(report.provenance_table())]
    for camp in report.campaigns:
        out.append(f"<details><summary>campaign {html.escape(str(camp.get('name', '')))} "
                   f"({html.escape(str(camp.get('file', '')))}, sinelab "
                   f"{html.escape(str(camp.get('software_version', '')))}, updated "
                   f"{html.escape(str(camp.get('updated_utc', '')))})</summary><pre>"
                   f"{html.escape(str(camp.get('campaign_toml', '')))}</pre></details>")
    for c in report.curves:
        out.append(f"<details><summary>config of {html.escape(c.measured.name)}</summary>"
                   f"<pre>{html.escape(config_text(c.measured))}</pre></details>")
    for ds in report.dropout:
        out.append(f"<details><summary>dropout study {html.escape(ds.name)} (sinelab "
                   f"{html.escape(str(ds.metadata.get('software_version', '')))}, "
                   f"{html.escape(str(ds.metadata.get('created_utc', '')))})</summary><pre>"
                   f"{html.escape(str(ds.metadata.get('config_toml', '')))}</pre></details>")
    for ts in report.simulations:
        out.append(f"<details><summary>simulation {html.escape(ts.name)} (sinelab "
                   f"{html.escape(str(ts.metadata.get('software_version', '')))}, "
                   f"{html.escape(str(ts.metadata.get('created_utc', '')))})</summary><pre>"
                   f"{html.escape(str(ts.metadata.get('config_toml', '')))}</pre></details>")
    return "".join(out)


def write_report(report: Report, output, *, fmt: str | None = None,
                 figures_dir=None, figure_format: str = "svg") -> dict:
    """Write ``report`` as HTML or PDF to ``output`` (format from ``fmt``, else the
    suffix), and with ``figures_dir`` also each figure as ``ID.svg`` or ``ID.png``.
    Returns ``{"figures": n, "files": [paths]}``. Every file is written in one piece
    (:func:`sinelab.data.atomic.atomic_path`)."""
    from sinelab.data.atomic import atomic_path, write_atomically

    out = Path(output)
    fmt = fmt or (out.suffix.lstrip(".").lower() or "html")
    if fmt not in FORMATS:
        raise ConfigError(f"fmt = {fmt!r}: must be one of {', '.join(FORMATS)}")
    if figure_format not in FIGURE_FORMATS:
        raise ConfigError(f"figure_format = {figure_format!r}: must be one of "
                          f"{', '.join(FIGURE_FORMATS)}")
    if figures_dir is not None and not Path(figures_dir).is_dir():
        if Path(figures_dir).exists():
            raise ConfigError(f"figures_dir = {str(figures_dir)!r}: not a folder")
        if not Path(figures_dir).parent.is_dir():
            raise ConfigError(f"figures_dir = {str(figures_dir)!r}: folder "
                              f"{str(Path(figures_dir).parent)!r} does not exist")
    if not out.parent.is_dir():
        raise ConfigError(f"output = {str(output)!r}: folder {str(out.parent)!r} does not "
                          "exist")
    figures = build_figures(report)
    files = []
    try:
        if fmt == "html":
            write_atomically(out, render_html(report, figures), parameter="output")
        else:
            with atomic_path(out, parameter="output") as tmp:
                _write_pdf(report, figures, tmp)
        files.append(out)
        if figures_dir is not None:
            d = Path(figures_dir)
            d.mkdir(exist_ok=True)
            for f in figures:
                path = d / f"{f.id}.{figure_format}"
                with atomic_path(path, parameter="figures_dir") as tmp:
                    f.figure.savefig(tmp, format=figure_format, dpi=120)
                files.append(path)
    finally:
        close_figures(figures)
    return {"figures": len(figures), "files": files}


def _write_pdf(report: Report, figures: Sequence[ReportFigure], path) -> None:
    """A title page with the overview, every figure, then the tables (PdfPages)."""
    import matplotlib.pyplot as plt
    from matplotlib.backends.backend_pdf import PdfPages

    tables = [_overview(report), report.margins_table(), *( [_circle_table(report)]
              if report.limits is not None else []), *report.tables,
              report.summary_table(), report.flagged_table(), report.provenance_table()]
    with PdfPages(path, metadata={"Title": report.title, "Creator": "sinelab"}) as pdf:
        fig = plt.figure(figsize=(8.27, 11.69))
        lines = [report.title, "", f"sinelab {report.software_version}, {report.created_utc}",
                 "from " + ", ".join(report.sources), ""]
        lines += [f"{k}: {v}" for k, v in report.texts.items() if k in ("overview",)]
        fig.text(0.08, 0.92, "\n".join(lines), va="top", fontsize=10, wrap=True)
        pdf.savefig(fig)
        plt.close(fig)
        for f in figures:
            pdf.savefig(f.figure)
        for t in tables:
            if not t.rows:
                continue
            for start in range(0, len(t.rows), 40):
                fig, ax = plt.subplots(figsize=(11.69, 8.27))
                ax.axis("off")
                ax.set_title(t.title, fontsize=10)
                cells = [[_fmt(v)[0][:40] for v in row] for row in t.rows[start:start + 40]]
                tab = ax.table(cellText=cells, colLabels=list(t.columns), loc="upper center")
                tab.auto_set_font_size(False)
                tab.set_fontsize(6)
                pdf.savefig(fig)
                plt.close(fig)
