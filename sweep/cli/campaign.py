"""``sweep campaign``: many sweeps into one crash-proof HDF5 file (a command module of the
``sweep`` CLI, registered by :mod:`sinelab.sweep.cli.app`; thin like it: parse, call
:mod:`sinelab.sweep.campaign.run`, print progress).
"""

from __future__ import annotations

import contextlib
import sys
import time

import click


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
def campaign(campaign_file, output, resume, force, jobs, executor, scheduler, quiet):
    """Measure every variant of CAMPAIGN (TOML) into one HDF5 file; crash-proof, resumable."""
    if resume and force:
        raise click.UsageError("--resume and --force exclude each other")
    with _one_blas_thread():
        _campaign(campaign_file, output, resume, force, jobs, executor, scheduler, quiet)


@contextlib.contextmanager
def _one_blas_thread():
    """One BLAS thread in every process of a campaign, set before numpy is first imported:
    the thread count changes the last bit of a demodulated result, and one thread is what
    pool workers and Dask workers run, so every executor gives the same sweeps bit for
    bit (and N processes on N cores do not oversubscribe them). Restored afterwards."""
    import os

    blas = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
    saved_env = {k: os.environ.get(k) for k in blas}
    for k in blas:
        os.environ.setdefault(k, "1")
    try:
        yield
    finally:
        for k, v in saved_env.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _campaign(campaign_file, output, resume, force, jobs, executor, scheduler, quiet):
    from sinelab.sweep.cli.app import _fmt_s

    try:
        from sinelab.sweep.campaign.run import journal_dir, load_campaign, run_campaign

        camp = load_campaign(campaign_file)
    except KeyboardInterrupt:   # while importing and validating: nothing written yet
        click.echo("\ninterrupted before measuring: nothing written", err=True)
        sys.exit(130)
    total = sum(len(v.sweep_names()) for v in camp.variants)
    state = {"done": 0, "last": 0.0, "saved": 0}
    tty = sys.stderr.isatty()

    def progress(event, info):
        if event == "saved":
            state["saved"] = info
        if quiet:
            return
        now = time.perf_counter()
        if event == "sweep-done":
            state["done"] += 1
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
                             predictor=predictor)
    except KeyboardInterrupt:
        click.echo(f"\ninterrupted: every finished point is kept ({state['saved']} in {output}, "
                   f"all in {journal_dir(output).name}); continue with --resume", err=True)
        sys.exit(130)
    click.echo(f"wrote campaign {camp.name} to {output}: {stats.measured} variants measured, "
               f"{stats.skipped} already complete, {stats.points} points, {_fmt_s(stats.wall_s)}")
