"""``sweep report`` and ``sweep reproduce``: reports of measured against predicted
(:mod:`sinelab.identify.report`), and the reference paper reproduced
(:mod:`sinelab.sweep.workflows.reproduce`, with one BLAS thread); a command module of the
``sweep`` CLI, registered by :mod:`sinelab.sweep.cli.app`.
"""

from __future__ import annotations

import sys
import time

import click

from sinelab.sweep.cli.flags import parameter_flags
from sinelab.sweep.cli.format import count, fmt_s


@click.command("report")
@click.argument("files", nargs=-1, required=True)
@click.option("-o", "--output", required=True, help="Report file to write (.html or .pdf).")
@click.option("--format", "fmt", type=click.Choice(["html", "pdf"]), default=None,
              help="Output format (default: from the suffix, else html).")
@click.option("--figures", "figures_dir", default=None,
              help="Also write each figure into this folder (created if missing).")
@click.option("--figure-format", type=click.Choice(["svg", "png"]), default="svg",
              show_default=True, help="Image format of --figures.")
@click.option("--tolerance-db", type=float, default=1.0, show_default=True,
              help="Verdict: worst magnitude difference allowed, dB.")
@click.option("--tolerance-deg", type=float, default=10.0, show_default=True,
              help="Verdict: worst phase difference allowed, deg.")
@click.option("--thd-max", type=float, default=0.1, show_default=True,
              help="Describing-function validity: THD limit of the nonlinearity's input.")
@click.option("--title", default=None, help="Report title (default: the campaign's name).")
@parameter_flags(output="--output", fmt="--format", figures_dir="--figures",
                 figure_format="--figure-format", tolerance_db="--tolerance-db",
                 tolerance_deg="--tolerance-deg", thd_max="--thd-max", title="--title")
def report(files, output, fmt, figures_dir, figure_format, tolerance_db, tolerance_deg,
           thd_max, title):
    """Measured against predicted, from FILES (campaigns, sweeps with their NAME-pred
    predictions, dropout studies, simulations): one self-contained HTML file (figures
    inline as SVG) or a PDF."""
    from sinelab.identify.report.build import build_report
    from sinelab.identify.report.html import write_report

    rep = build_report(files, title=title, thd_max=thd_max, tolerance_db=tolerance_db,
                       tolerance_deg=tolerance_deg)
    res = write_report(rep, output, fmt=fmt, figures_dir=figures_dir,
                       figure_format=figure_format)
    extra = f" and {len(res['files']) - 1} figure files in {figures_dir}" if figures_dir else ""
    click.echo(f"wrote {output}: {count(len(rep.curves), 'curve')}, "
               f"{count(res['figures'], 'figure')}{extra}")


@click.command("reproduce")
@click.argument("paper", type=click.Choice(["heertjes2006"]))
@click.option("-o", "--output-dir", required=True,
              help="Folder for the files and report.html (created if missing).")
@click.option("-j", "--jobs", type=int, default=2, show_default=True,
              help="Worker processes for the campaign.")
@click.option("--force", is_flag=True, help="Measure everything again (default: reuse what "
              "the folder holds from an earlier run with the same settings).")
@click.option("--points", type=int, default=None,
              help="Frequency points per sweep and dropout study (a quick look, not the "
                   "paper's grid; default as shipped).")
@click.option("--pdf", is_flag=True, help="Also write report.pdf.")
@parameter_flags(out_dir="--output-dir", jobs="--jobs", force="--force", points="--points",
                 dropout_points="--points")
def reproduce(paper, output_dir, jobs, force, points, pdf, quiet=False):
    """Reproduce a paper on the simulated instruments: PAPER = heertjes2006 runs the shipped
    campaign of Heertjes et al. (2006) with its predictions, the dropout study and the time
    series, and writes report.html with the paper's figures, Table I and its numbers."""
    from pathlib import Path

    from sinelab.data.errors import ConfigError
    from sinelab.sweep.threads import one_blas_thread

    out = Path(output_dir)
    if not out.parent.is_dir():
        raise ConfigError(f"--output-dir {output_dir}: folder {out.parent} does not exist")
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--output-dir {output_dir}: not a folder")
    t0 = time.perf_counter()

    def progress(stage, info):
        if quiet:   # -q (sinelab.sweep.cli.app)
            return
        if isinstance(info, dict) and info.get("event") in ("start", "resume", "reused",
                                                           "finished"):
            ev = info["event"]
            extra = f" in {fmt_s(info['wall_s'])}" if "wall_s" in info else ""
            click.echo(f"{paper}: {stage}: {ev}{extra}", err=True)

    with one_blas_thread():
        from sinelab.identify.report.html import write_report
        from sinelab.sweep.workflows.paper import heertjes2006_report
        from sinelab.sweep.workflows.reproduce import run_heertjes2006

        try:
            rep = run_heertjes2006(out, jobs=jobs, progress=progress, force=force,
                                   points=points, dropout_points=points)
        except KeyboardInterrupt:
            click.echo(f"\ninterrupted: what was measured is kept in {out}; run again to "
                       "continue", err=True)
            sys.exit(130)
        report = heertjes2006_report(rep)
        write_report(report, out / "report.html")
        if pdf:
            write_report(report, out / "report.pdf")
    click.echo(f"{'figure':<16} {'quantity':<62} {'source':<9} {'reproduced':>11}  paper")
    for t in rep.numbers:
        q = t.quantity if len(t.quantity) <= 62 else t.quantity[:59] + "..."
        click.echo(f"{t.figure:<16} {q:<62} {t.source:<9} {t.reproduced:>11.4g} {t.unit:<4} "
                   f"{t.paper}{'' if t.agrees else '  (DIFFERS)'}")
    agree = sum(t.agrees for t in rep.numbers)
    note = "" if points is None else f" (quick run with {points} points: not the paper's grid)"
    click.echo(f"wrote {out / 'report.html'}{' and report.pdf' if pdf else ''}: "
               f"{agree}/{len(rep.numbers)} quantities agree with the paper{note}, "
               f"{fmt_s(time.perf_counter() - t0)}")
