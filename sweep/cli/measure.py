"""The measuring commands of ``sweep``: ``run``, ``plan``, ``demo``, ``simulate`` and the
commands that look at what was measured, ``show``, ``plot``, ``export``, and at the
machine, ``devices`` (registered by :mod:`sinelab.sweep.cli.app`).

Each parses its arguments, calls :mod:`sinelab.sweep` (and :mod:`sinelab.data`,
:mod:`sinelab.instruments`, the plots of :mod:`sinelab.identify.report`), and prints
through :mod:`sinelab.sweep.cli.format`. Heavy modules are imported inside the commands.
"""

from __future__ import annotations

import sys
from functools import partial

import click

from sinelab.sweep.cli.flags import parameter_flags
from sinelab.sweep.cli.format import (Progress, channel_span, count, fmt_s, noise_limited_note,
                                      simulation_line, summary_line)
from sinelab.sweep.cli.live import live_options

#: the library parameters these commands pass from their flags (see sinelab.sweep.cli.flags)
OUTPUT_FLAGS = {"output": "--output", "append": "--append", "overwrite": "--force"}


def _measure(cfg, output, *, append=False, force=False, resume=False, quiet=False,
             live=None):
    """:func:`sinelab.sweep.measure.run_config` with the progress line; Ctrl-C keeps the
    completed points and exits with status 130. ``live=(host, port)``: the live view
    (:mod:`sinelab.sweep.cli.live`) serves the run while it lasts, started before
    anything is measured and closed however the run ends."""
    from sinelab.data.errors import SinelabError
    from sinelab.data.store import Store

    from sinelab.sweep.measure import run_config

    plans = cfg.plans()
    feed = server = None
    if live is not None:
        from sinelab.sweep.cli.live import start_live

        feed, server = start_live(cfg.name, *live)
    progress = Progress(plans, quiet, on_line=feed.progress if feed is not None else None)

    def started():
        floor = (f"{cfg.name}: recording the noise floor first "
                 f"({fmt_s(progress.floor_s)} with the excitation at zero)")
        if progress.floor_s and feed is not None:
            feed.progress(floor)
        if progress.floor_s and not quiet:
            click.echo(floor, err=True)

    try:
        stats = run_config(cfg, output, append=append, overwrite=force, resume=resume,
                           progress=progress, on_start=started,
                           observers=[feed] if feed is not None else ())
        progress.finish()
        if feed is not None:
            feed.finish("finished", f"{stats.points} points in {output}")
    except KeyboardInterrupt:
        kept = ""
        try:
            with Store(output, "r") as s:
                kept = ", ".join(f"{d['name']}: {d['points']} points ({d['status']})"
                                 for d in s.summaries())
        except SinelabError:
            pass
        if feed is not None:
            _catch_up(feed, output)
            feed.finish("interrupted", f"Ctrl-C; kept {kept or 'nothing'} in {output}")
        click.echo(f"\ninterrupted: kept {kept or 'nothing'} in {output}; continue with "
                   f"--resume", err=True)
        sys.exit(130)
    except BaseException as exc:
        if feed is not None:
            _catch_up(feed, output)
            feed.finish("failed", (str(exc).splitlines() or [type(exc).__name__])[0])
        raise
    finally:
        if server is not None:
            from sinelab.sweep.cli.live import stop_live

            stop_live(server)
    return stats


def _catch_up(feed, output) -> None:
    """The live page shows what the file holds after an interrupted run (the point a
    Ctrl-C caught between the store and the page; :meth:`LiveFeed.catch_up`). The file
    is what counts: a file the page cannot read back (interrupted before it had a sweep)
    leaves the page as it was, and the log says why."""
    import logging

    from sinelab.data.errors import SinelabError

    try:
        feed.catch_up(output)
    except (SinelabError, OSError, KeyError, ValueError) as exc:
        logging.getLogger(__name__).info("live view: %s not read back after the "
                                         "interruption (%s)", output, exc)


def _write_atomic(output, write, *, parameter: str = "output") -> None:
    """``write(tmp)`` into a temporary file in the same folder, then renamed over
    ``output``: no half-written file remains (:func:`sinelab.data.atomic.atomic_path`)."""
    from sinelab.data.atomic import atomic_path

    with atomic_path(output, parameter=parameter) as tmp:
        write(tmp)


@click.command()
@click.argument("config")
@click.option("-o", "--output", required=True, help="HDF5 file to write (.h5).")
@click.option("--append", is_flag=True, help="Add the sweeps to an existing sinelab file.")
@click.option("--force", is_flag=True, help="Replace an existing output file.")
@click.option("--resume", is_flag=True,
              help="Continue an interrupted run of CONFIG in OUTPUT: a partial sweep goes on "
                   "after its stored points, complete ones are kept.")
@click.option("-q", "--quiet", is_flag=True, help="No progress output.")
@live_options
@parameter_flags(**OUTPUT_FLAGS, resume="--resume")
def run(config, output, append, force, resume, quiet, live):
    """Measure the sweep(s) of CONFIG (TOML) into OUTPUT (HDF5); with --live, watch it in a
    browser (a local page whose URL is printed)."""
    from sinelab.sweep.config import load_config

    from sinelab.data.errors import ConfigError

    if sum((append, force, resume)) > 1:
        raise ConfigError("--append, --force and --resume exclude each other: give one")
    cfg = load_config(config)
    stats = _measure(cfg, output, append=append, force=force, resume=resume, quiet=quiet,
                     live=live)
    if resume and not stats.sweeps:
        click.echo(f"{output}: every sweep of {cfg.name} is complete; nothing to resume")
        return
    click.echo(f"wrote {', '.join(stats.sweeps)} to {output}: {stats.points} points, "
               f"{stats.unsettled} unsettled, {fmt_s(stats.signal_s)} of excitation in "
               f"{fmt_s(stats.wall_s)}")
    if note := noise_limited_note(stats):
        click.echo(note)


@click.command()
@click.argument("config")
@click.option("--points/--no-points", default=True, help="List every point (default) or totals only.")
def plan(config, points):
    """Print the plan of CONFIG and its estimated measurement time, without measuring.

    The dry run: everything `sweep run` would refuse for the config is refused here too
    (the instrument's keys and model included), but no hardware is opened."""
    from sinelab.instruments.registry import check_instrument
    from sinelab.sweep.config import load_config
    from sinelab.sweep.measure import layout_for
    from sinelab.sweep.scheduler import check_plans

    cfg = load_config(config)
    plans = cfg.plans()
    with check_instrument(cfg.instrument) as inst:
        check_plans(inst, plans, cfg.responses)
        layout_for(inst, cfg)
    click.echo(f"{cfg.name}: {cfg.instrument.get('kind')} at {cfg.sample_rate_hz:g} Hz, "
               f"excitation {cfg.excitation_channel!r}, settling {cfg.settling.mode} "
               f"(tolerance {cfg.settling.tolerance:g}), {cfg.integration.harmonics} harmonics")
    total_lo = total_hi = 0.0
    for p in plans:
        lo, hi = p.estimate_s()
        total_lo += lo
        total_hi += hi
        res = p.resolution
        if res.auto:
            how = ("stepped monotonically in the sweep's direction from the trend of the "
                   "last points" if res.monotonic else "inserted after the grid where a "
                   "step is too big")
            click.echo(f"sweep {p.name} ({p.direction}): {len(p.points)} points on the "
                       f"coarse grid; resolution auto: the rest is decided while measuring "
                       f"({how}) until every response changes by at most "
                       f"{res.max_step_db:g} dB and {res.max_step_deg:g} deg between "
                       f"neighbours, never closer than a ratio of {res.min_step_ratio:g}, "
                       f"at most {res.max_points} points in all")
        else:
            click.echo(f"sweep {p.name} ({p.direction}): {len(p.points)} points")
        if p.floor_samples:
            click.echo(f"  noise floor first: {fmt_s(p.floor_samples / p.sample_rate_hz)} "
                       "with the excitation at zero (settling.noise_floor_s, lengthened to "
                       "6 integrations of every point)")
        if points:
            click.echo(f"  {'#':>4} {'frequency_hz':>13} {'amplitude':>11} {'periods/blk':>11} "
                       f"{'samples/blk':>11} {'settle blk':>12} {'int blk':>7} {'time_s':>17}")
            for q in p.points:
                settle = (f"{q.settle_blocks_min}" if q.settle_blocks_min == q.settle_blocks_max
                          else f"{q.settle_blocks_min}-{q.settle_blocks_max}")
                t_lo, t_hi = p.point_time_s(q, "min"), p.point_time_s(q, "max")
                t = f"{t_lo:.4g}" if t_lo == t_hi else f"{t_lo:.4g}-{t_hi:.4g}"
                click.echo(f"  {q.index + 1:>4} {q.frequency_hz:>13.6g} {q.amplitude:>11.4g} "
                           f"{q.periods_per_block:>11} {q.block_samples:>11} {settle:>12} "
                           f"{q.integration_blocks:>7} {t:>17}")
    auto = any(p.resolution.auto for p in plans)
    of = " of the coarse grid" if auto else ""
    if abs(total_hi - total_lo) < 1e-12:
        click.echo(f"estimated measurement time{of}: {fmt_s(total_lo)} (excitation time)")
    else:
        click.echo(f"estimated measurement time{of}: {fmt_s(total_lo)} to "
                   f"{fmt_s(total_hi)} (excitation time; adaptive settling decides)")
    if auto:
        # the points auto resolution may add, at the grid's mean (shortest) point time
        extra = [(max(p.resolution.max_points - len(p.points), 0),
                  sum(p.point_time_s(q) for q in p.points) / max(len(p.points), 1))
                 for p in plans if p.resolution.auto]
        click.echo(f"auto resolution may add up to {sum(n for n, _ in extra)} points, about "
                   f"{fmt_s(sum(n * t for n, t in extra))} more at the grid's mean point "
                   "time; the file's points_planned is the coarse grid's count")


@click.command()
@click.argument("file")
def show(file):
    """List the sweeps, simulations and dropout studies in FILE, a line each."""
    from sinelab.data.dropout_store import dropout_summaries
    from sinelab.data.store import Store
    from sinelab.data.timeseries import simulation_summaries

    from sinelab.sweep.campaign.output import campaign_summary

    with Store(file, "r") as s:
        rows = s.summaries()
        sims = simulation_summaries(s.file)
        drops = dropout_summaries(s.file)
        camp = campaign_summary(s)
    if camp is not None:
        st = camp["by_status"]
        click.echo(f"campaign {camp['name']}: {camp['variants']} variants, {camp['sweeps']} "
                   f"sweeps ({st['complete']} complete, {st['partial']} partial, "
                   f"{st['pending']} pending), {camp['points']}/{camp['planned']} points, "
                   f"varied: {', '.join(camp['varied']) or '-'}, predictions: "
                   f"{'yes' if camp['predict'] else 'no'}, updated {camp['updated_utc']}")
    if not rows and not sims and not drops:
        click.echo(f"{file}: no sweeps")
    # one column for the names, as wide as the longest (at least 24)
    width = max([24] + [len(d["name"]) for d in (*rows, *sims, *drops)])
    for d in rows:
        click.echo(summary_line(d, width))
    for d in sims:
        click.echo(simulation_line(d, width))
    for d in drops:
        click.echo(f"{d['name']:<{width}} {d['kind']:<11} {d['points']:>4} frequencies  "
                   f"{d['start_hz']:.4g}..{d['stop_hz']:.4g} Hz  variants: "
                   f"{', '.join(d['variants'])} (searched: {', '.join(d['measured']) or '-'})  "
                   f"{d['model_kind']} model  {d['created_utc']}")


#: how ``export`` names the formats in its line
FORMAT_TITLES = {"csv": "CSV", "mat": "MATLAB 5 .mat", "uff": "UFF 58b",
                 "netcdf": "netCDF"}


@click.command()
@click.argument("file")
@click.option("-o", "--output", required=True,
              help="File to write; its suffix picks the format: .csv, .mat, .uff or .unv, .nc.")
@click.option("--format", "fmt", default=None, metavar="FORMAT",
              help="csv, mat, uff or netcdf, whatever the suffix of --output.")
@click.option("--sweep", "sweeps", multiple=True,
              help="Sweep to export; repeat for several (default: all; a CSV holds one).")
@click.option("--uncertainty", is_flag=True,
              help="CSV: add R_u, R_mag_db_u and R_phase_deg_u columns; UFF: add a real "
                   "record R_u per response (a .mat or .nc always has them).")
@parameter_flags(path="--output", output="--output", fmt="--format", name="--sweep",
                 uncertainty="--uncertainty")
def export(file, output, fmt, sweeps, uncertainty):
    """Export the sweeps of FILE to OUTPUT, in frequency order.

    \b
    .csv  one sweep (name it with --sweep when FILE holds several): frequency_hz, then per
          response R: R_re, R_im, R_mag_db, R_phase_deg
    .mat  MATLAB 5 file: one sweep's variables at top level, for
          frd(H, frequency_hz, 'FrequencyUnit', 'Hz'): frequency_hz, each response and
          its R_u, settled, flags, <channel>_phasor with harmonic_orders, amplitude,
          units, responses, names, config, sweep_name; several sweeps: a struct
          sweeps.<name> each (names made MATLAB identifiers, the table in `names`)
    .uff  universal file (also .unv): a dataset 58 (binary 58b, double) per response of
          every sweep, function type 4 (FRF), frequency in Hz, id1 = sweep/response
    .nc   netCDF (xarray), every sweep
    """
    from pathlib import Path

    from sinelab.data.errors import ConfigError
    from sinelab.data.export import export as write, format_for
    from sinelab.data.store import Store

    kind = format_for(output, fmt)
    if Path(output).resolve() == Path(file).resolve():
        raise ConfigError(f"--output {output}: is FILE itself; choose another file")
    with Store(file, "r") as s:
        names = list(dict.fromkeys(sweeps)) or s.names()
        if not names:
            s.read()   # raises: the file holds no sweeps
        if kind == "csv" and len(names) != 1:
            held = (f"{len(names)} sweeps given" if sweeps
                    else f"{file} holds {len(names)} sweeps")
            raise ConfigError(f"--sweep: {held} ({', '.join(names)}) and a CSV file holds "
                              "one: give --sweep once, or export to .mat, .uff or .nc")
        datasets = [s.read(n) for n in names]   # an unknown name: refused, sweeps listed
        # a whole campaign to netCDF: its sweeps stacked along the parameters too
        campaign = s.read_campaign() if kind == "netcdf" and not sweeps else None
    try:
        write(datasets, output, kind, uncertainty=uncertainty, campaign=campaign)
    except ConfigError as e:
        if campaign is None:
            raise
        write(datasets, output, kind, uncertainty=uncertainty)
        click.echo(f"note: the campaign's sweeps are not stacked in {output} ({e}); each "
                   "is in its own group", err=True)
    points = sum(len(ds) for ds in datasets)
    if kind == "csv":
        click.echo(f"wrote {points} points of {datasets[0].name} to {output}")
    else:
        what = (datasets[0].name if len(datasets) == 1
                else f"{len(datasets)} sweeps ({', '.join(names)})")
        click.echo(f"wrote {points} points of {what} to {output} ({FORMAT_TITLES[kind]})")


@click.command()
@click.argument("file")
@click.option("--sweep", "sweeps", multiple=True, help="Sweep(s) to plot (default: all).")
@click.option("--response", "responses", multiple=True, help="Response(s) to plot (default: all).")
@click.option("-o", "--output", required=True, help="Image file (.png, .svg, .pdf).")
@parameter_flags(output="--output", name="--sweep", responses="--response")
def plot(file, sweeps, responses, output):
    """Bode plot (magnitude and phase) of the responses in FILE."""
    from sinelab.data.store import Store
    from sinelab.identify.report.plots import save_bode

    with Store(file, "r") as s:
        names = list(sweeps) or s.names()
        if not names:
            s.read()  # raises: the file holds no sweeps
        datasets = [s.read(n) for n in names]
    n = save_bode(datasets, output, responses=list(responses) or None, write=_write_atomic)
    click.echo(f"wrote {output}: {count(n, 'curve')}")


@click.command("simulate")
@click.argument("config")
@click.option("-o", "--output", required=True, help="HDF5 file to write (.h5).")
@click.option("--plot", "plot_path", default=None,
              help="Image of the time series (.png, .svg, .pdf; default: OUTPUT with .png, "
                   "or OUTPUT-NAME.png with --append, NAME the simulation's).")
@click.option("--append", is_flag=True, help="Add the simulation to an existing sinelab file.")
@click.option("--force", is_flag=True, help="Replace an existing output file.")
@parameter_flags(**OUTPUT_FLAGS, plot_path="--plot")
def simulate_command(config, output, plot_path, append, force):
    """Run the time-domain scenario of CONFIG (TOML: sine, shock, black-dot) into OUTPUT."""
    from pathlib import Path

    from sinelab.data.errors import ConfigError
    from sinelab.data.timeseries import check_simulation_target, write_simulation
    from sinelab.identify.report.plots import image_format, save_time_series

    from sinelab.sweep.simulate import load_simulation_config, simulate

    if append and force:
        raise click.UsageError("--append and --force exclude each other")
    cfg = load_simulation_config(config)
    # a default name never replaces another simulation's image (the overwrite rules of
    # sinelab.sweep.cli): an appended simulation's is named after it
    out = Path(output)
    png = (Path(plot_path) if plot_path is not None
           else out.with_name(f"{out.stem}-{cfg.name}.png") if append
           else out.with_suffix(".png"))
    image_format(png, "plot_path")
    if png.resolve() == Path(output).resolve():
        raise ConfigError(f"--plot {png}: is the HDF5 output; choose another file")
    if not png.parent.is_dir():
        raise ConfigError(f"--plot {png}: folder {png.parent} does not exist")
    check_simulation_target(output, cfg.name, append=append, overwrite=force)
    ts = simulate(cfg)
    write_simulation(output, ts, append=append, overwrite=force)
    save_time_series(ts, png, write=partial(_write_atomic, parameter="plot_path"))
    fired = ts.first_flagged_s()
    flags = ", ".join(f"{k} from {v * 1e3:.4g} ms" for k, v in fired.items()) or "none"
    click.echo(f"wrote simulation {ts.name} ({cfg.scenario.kind}, {ts.duration_s:.4g} s, "
               f"{len(ts)} samples at {ts.sample_rate_hz:g} Hz; channels "
               f"{', '.join(ts.channels)}) to {output} and {png}; flags: {flags}")


@click.command()
@click.option("-o", "--output-dir", default="sinelab-demo", show_default=True,
              help="Folder for demo.h5 and demo-bode.png.")
def demo(output_dir, quiet=False):
    """Measure the built-in simulated system and plot it: the whole chain in one command."""
    from pathlib import Path

    from sinelab.data import shipped_path
    from sinelab.data.store import read_sweep
    from sinelab.identify.report.plots import save_bode

    from sinelab.sweep.config import load_config

    path = shipped_path("examples/demo.toml")
    cfg = load_config(path)
    out = Path(output_dir)
    out.mkdir(parents=True, exist_ok=True)
    h5 = out / "demo.h5"
    click.echo(f"measuring {cfg.name}: {cfg.description}")
    stats = _measure(cfg, h5, force=True, quiet=quiet)   # quiet: -q (sinelab.sweep.cli.app)
    ds = read_sweep(h5)
    png = out / "demo-bode.png"
    save_bode([ds], png, write=_write_atomic)
    from sinelab.instruments.models import TransferFunction

    inst = cfg.instrument
    truth = TransferFunction(tuple(inst["numerator"]), tuple(inst["denominator"]),
                             float(inst.get("delay_s", 0.0))).discretise(cfg.sample_rate_hz)
    import numpy as np

    h = ds.response("H").value
    ref = truth.freqresp(ds.frequency_hz)
    err_db = np.max(np.abs(20 * np.log10(np.abs(h / ref))))
    err_deg = np.max(np.abs(np.degrees(np.angle(h / ref))))
    click.echo(f"wrote {h5} ({stats.points} points, {stats.unsettled} unsettled) and {png}")
    if note := noise_limited_note(stats):
        click.echo(note)
    click.echo(f"largest deviation from the exact response: {err_db:.2g} dB, {err_deg:.2g} deg "
               f"(noise_rms = {inst.get('noise_rms', 0)})")
    click.echo(f"next: sweep show {h5}; sweep export {h5} -o demo.csv; sweep plan {path}")


def _audio_device_lines() -> list[str]:
    """Sound cards as PortAudio (sounddevice) reports them; one line when unavailable."""
    from sinelab.instruments.base import InstrumentUnavailable
    from sinelab.instruments.soundcard import list_devices

    try:
        devs = list_devices()
    except InstrumentUnavailable as exc:
        return [f"audio: no audio devices: {exc}"]
    if not devs:
        return ["audio: PortAudio finds no devices"]
    width = max(24, *(len(d["name"]) for d in devs))
    lines = [f"audio devices (PortAudio, {len(devs)}):",
             f"  {'#':>3}  {'name':<{width}}  {'host API':<18} {'in':>4} {'out':>4} "
             f"{'default_hz':>10}"]
    for d in devs:
        lines.append(f"  {d['index']:>3}  {d['name']:<{width}}  {d['host_api']:<18} "
                     f"{d['inputs']:>4} {d['outputs']:>4} {d['default_hz']:>10g}")
    return lines


def _daq_device_lines() -> list[str]:
    """NI-DAQmx devices; one line without the driver or the nidaqmx package."""
    from sinelab.instruments.base import InstrumentUnavailable
    from sinelab.instruments.daq import DriverNotFound, list_devices

    try:
        version, devs = list_devices()
    except DriverNotFound:
        return ["NI-DAQmx driver not found: no DAQ devices"]
    except InstrumentUnavailable:
        return ["nidaqmx is not installed: no DAQ devices (pip install 'sinelab[daq]')"]
    if not devs:
        return [f"NI-DAQmx {version}: no DAQ devices"]
    width = max(8, *(len(d.name) for d in devs))
    lines = [f"DAQ devices (NI-DAQmx {version}, {len(devs)}):"]
    for d in devs:
        lines.append(f"  {d.name:<{width}}  {d.product_type:<16} {len(d.ai_channels):>3} AI "
                     f"({channel_span(d.ai_channels)})  {len(d.ao_channels):>3} AO "
                     f"({channel_span(d.ao_channels)})" + ("  simulated" if d.simulated else ""))
    return lines


@click.command()
def devices():
    """List the sound cards (PortAudio) and NI-DAQmx devices of this machine, for the
    instrument.device key of kind = "soundcard" and kind = "daq" configs."""
    for line in _audio_device_lines() + _daq_device_lines():
        click.echo(line)
