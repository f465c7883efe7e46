"""``sweep campaign``: many sweeps into one crash-proof HDF5 file (a command module of the
``sweep`` CLI, registered by :mod:`sinelab.sweep.cli.app`): parse, call
:func:`sinelab.sweep.campaign.run.run_campaign` with one BLAS thread
(:func:`sinelab.sweep.threads.one_blas_thread`: every executor then gives the same sweeps
bit for bit), print progress.
"""

from __future__ import annotations

import sys
import time

import click

from sinelab.sweep.cli.flags import parameter_flags
from sinelab.sweep.cli.format import fmt_s
from sinelab.sweep.cli.live import live_options


@click.command()
@click.argument("campaign_file", metavar="CAMPAIGN")
@click.option("-o", "--output", required=True, help="HDF5 file of the campaign (.h5).")
@click.option("--resume", is_flag=True, help="Continue an interrupted campaign: measure only what is missing.")
@click.option("--force", is_flag=True, help="Start over: replace an existing output and its journal.")
@click.option("-j", "--jobs", default=1, show_default=True, type=int,
              help="Sweeps measured in parallel local processes (simulated instruments).")
@click.option("--executor", type=click.Choice(["local", "dask"]), default="local", show_default=True)
@click.option("--scheduler", default=None, help="Dask scheduler address (with --executor dask).")
@click.option("-q", "--quiet", is_flag=True, help="No progress output.")
@live_options
@parameter_flags(output="--output", resume="--resume", overwrite="--force", jobs="--jobs",
                 executor="--executor", scheduler="--scheduler")
def campaign(campaign_file, output, resume, force, jobs, executor, scheduler, quiet, live):
    """Measure every variant of CAMPAIGN (TOML) into one HDF5 file; crash-proof, resumable;
    with --live, watch it in a browser (every sweep, and which are running)."""
    from sinelab.data.errors import ConfigError
    from sinelab.sweep.threads import one_blas_thread

    if resume and force:
        raise click.UsageError("--resume and --force exclude each other")
    if jobs < 1:
        raise ConfigError(f"--jobs {jobs!r}: must be an integer >= 1")
    if executor == "dask" and not scheduler:
        raise ConfigError("--executor dask needs --scheduler ADDRESS (a running Dask scheduler)")
    with one_blas_thread():
        _campaign(campaign_file, output, resume, force, jobs, executor, scheduler, quiet,
                  live)


def _campaign(campaign_file, output, resume, force, jobs, executor, scheduler, quiet,
              live=None):
    try:
        from sinelab.sweep.campaign.journal import journal_dir
        from sinelab.sweep.campaign.run import run_campaign
        from sinelab.sweep.campaign.spec import load_campaign

        camp = load_campaign(campaign_file)
    except KeyboardInterrupt:   # while importing and validating: nothing written yet
        click.echo("\ninterrupted before measuring: nothing written", err=True)
        sys.exit(130)
    feed = server = None
    if live is not None:
        from sinelab.sweep.cli.live import start_live

        feed, server = start_live(f"campaign {camp.name}", *live)
    try:
        _run(camp, output, resume, force, jobs, executor, scheduler, quiet, feed,
             journal_dir, run_campaign)
    finally:
        if server is not None:
            from sinelab.sweep.cli.live import stop_live

            stop_live(server)


def _live_line(feed, camp, state) -> None:
    """The campaign's progress for the live page: the points the output holds of those
    planned, and an ETA at the pace since the first points were saved."""
    done, total = feed.counts()
    now = time.perf_counter()
    if state.get("first") is None and done > 0:
        state["first"] = (now, done)
    eta = "estimating"
    if state.get("first") is not None:
        t0, d0 = state["first"]
        if done > d0 and now > t0:
            eta = fmt_s((total - done) * (now - t0) / (done - d0))
    feed.progress(f"{camp.name}: {state['done']}/{len(camp.variants)} variants done, "
                  f"{state['saved']} points saved", eta=eta)


def _run(camp, output, resume, force, jobs, executor, scheduler, quiet, feed, journal_dir,
         run_campaign):
    total = sum(len(v.sweep_names()) for v in camp.variants)
    state = {"done": 0, "last": 0.0, "saved": 0}
    tty = sys.stderr.isatty()

    def progress(event, info):
        if event == "saved":
            state["saved"] = info
        elif event == "sweep-done":
            state["done"] += 1
        if feed is not None and event in ("saved", "sweep-done"):
            _live_line(feed, camp, state)
        if quiet:
            return
        now = time.perf_counter()
        if event == "sweep-done":
            click.echo(("\r" if tty else "") + f"{camp.name}: variant {info} done "
                       f"({state['done']}/{len(camp.variants)} variants, {total} sweeps)"
                       .ljust(100), err=True)
        elif event == "point" and (tty or now - state["last"] >= 2.0):
            sweep, k, n, f = info
            line = (f"{camp.name}: {sweep} point {k}/{n} {f:10.4g} Hz "
                    f"({state['done']}/{len(camp.variants)} variants done, "
                    f"{state['saved']} points saved)")
            click.echo(("\r" + line.ljust(100)) if tty else line, nl=not tty, err=True)
            state["last"] = now
        elif event == "saved" and state["done"] < len(camp.variants) and (
                now - state["last"] >= (0.5 if tty else 2.0)):
            # worker processes measure: the file's point count is the progress
            line = (f"{camp.name}: {info} points saved ({state['done']}/{len(camp.variants)} "
                    "variants done)")
            click.echo(("\r" + line.ljust(100)) if tty else line, nl=not tty, err=True)
            state["last"] = now

    try:
        predictor = None
        if camp.predict:
            from sinelab.identify.df.predict import PlanPredictor

            predictor = PlanPredictor()
        stats = run_campaign(camp, output, resume=resume, overwrite=force, jobs=jobs,
                             executor=executor, scheduler=scheduler, progress=progress,
                             predictor=predictor, observers=[feed] if feed is not None else ())
    except KeyboardInterrupt:
        if feed is not None:
            feed.finish("interrupted", f"Ctrl-C; {state['saved']} points kept in {output}")
        click.echo(f"\ninterrupted: every finished point is kept ({state['saved']} in {output}, "
                   f"all in {journal_dir(output).name}); continue with --resume", err=True)
        sys.exit(130)
    except BaseException as exc:
        if feed is not None:
            feed.finish("failed", (str(exc).splitlines() or [type(exc).__name__])[0])
        raise
    if feed is not None:
        feed.finish("finished", f"{stats.points} points in {output}")
    click.echo(f"wrote campaign {camp.name} to {output}: {stats.measured} variants measured, "
               f"{stats.skipped} already complete, {stats.points} points, {fmt_s(stats.wall_s)}")
