"""The ``sweep`` command: a thin shell over the library.

Every command parses its arguments, calls library functions and prints. A
:class:`~sinelab.data.errors.SinelabError` becomes one line on stderr and exit status 2;
Ctrl-C during a measurement keeps the completed points (the sweep is marked partial) and
exits with status 130. Heavy modules (numpy, scipy, numba, h5py, matplotlib) are imported
inside the commands, so ``sweep --help`` stays fast.
"""

from __future__ import annotations

import sys
import time

import click


class _Group(click.Group):
    """Turns sinelab's own errors into a one-line message and exit status 2."""

    def invoke(self, ctx):
        from sinelab.data.errors import SinelabError

        try:
            return super().invoke(ctx)
        except SinelabError as exc:
            click.echo(f"error: {exc}", err=True)
            ctx.exit(2)


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="sinelab", prog_name="sweep")
def main() -> None:
    """sinelab: stepped-sine frequency-response measurement.

    Measure with `sweep run CONFIG.toml -o OUT.h5`, inspect with `sweep show`, `sweep
    plot` and `sweep export`; `sweep plan` prints a plan without measuring; `sweep demo`
    runs the whole chain on the built-in simulated system; `sweep simulate` runs a
    time-domain scenario (sine, shock, black dot) on a simulator; `sweep campaign` many
    sweeps; `sweep report` compares measured with predicted; `sweep reproduce
    heertjes2006` reproduces the reference paper; `sweep fit` fits models to measured
    FRFs; `sweep devices` lists sound cards and DAQ devices.
    """


def _fmt_s(seconds: float) -> str:
    seconds = max(0.0, float(seconds))
    if seconds < 60:
        return f"{seconds:.1f} s"
    m, s = divmod(int(round(seconds)), 60)
    h, m = divmod(m, 60)
    return f"{h:d}:{m:02d}:{s:02d}" if h else f"{m:d}:{s:02d}"


class _Progress:
    """Point k of n, frequency, ETA; a rewritten line on a terminal, sparse lines otherwise."""

    def __init__(self, plans, quiet: bool = False):
        self.quiet = quiet
        self.total = sum(len(p.points) for p in plans)
        # the noise floor recorded before the first point counts in the time
        self.floor_s = sum(p.floor_samples / p.sample_rate_hz for p in plans)
        self.est_total = sum(p.point_time_s(q) for p in plans for q in p.points) + self.floor_s
        self.done = 0
        self.est_done = self.floor_s
        self.t0 = time.perf_counter()
        self.last = 0.0
        self.tty = sys.stderr.isatty()

    def __call__(self, plan, point, k, signal_s) -> None:
        self.done += 1
        self.est_done += plan.point_time_s(point)
        if self.quiet:
            return
        now = time.perf_counter()
        elapsed = now - self.t0
        rate = elapsed / self.est_done if self.est_done > 0 else 0.0
        eta = (self.est_total - self.est_done) * rate
        line = (f"{plan.name}: point {k}/{len(plan.points)} ({self.done}/{self.total})  "
                f"{point.frequency_hz:10.4g} Hz  elapsed {_fmt_s(elapsed)}  ETA {_fmt_s(eta)}")
        final = self.done == self.total
        if self.tty:
            click.echo("\r" + line.ljust(100), nl=final, err=True)
        elif final or now - self.last >= 2.0 or self.done == 1:
            click.echo(line, err=True)
            self.last = now


def _measure(cfg, output, *, append=False, force=False, quiet=False):
    from sinelab.data.errors import SinelabError
    from sinelab.data.store import Store

    from sinelab.sweep.measure import run_config

    plans = cfg.plans()
    progress = _Progress(plans, quiet)

    def started():
        if progress.floor_s and not quiet:
            click.echo(f"{cfg.name}: recording the noise floor first "
                       f"({_fmt_s(progress.floor_s)} with the excitation at zero)", err=True)

    try:
        stats = run_config(cfg, output, append=append, overwrite=force, progress=progress,
                           on_start=started)
    except KeyboardInterrupt:
        kept = ""
        try:
            with Store(output, "r") as s:
                kept = ", ".join(f"{d['name']}: {d['points']} points ({d['status']})"
                                 for d in s.summaries())
        except SinelabError:
            pass
        click.echo(f"\ninterrupted: kept {kept or 'nothing'} in {output}", err=True)
        sys.exit(130)
    return stats


def _noise_limited_note(stats) -> str | None:
    """Lines on the unsettled points (by reason), the points flagged excess_scatter, and
    the settled points whose estimated transient exceeds the tolerance (within their own
    noise); None when there is nothing to say."""
    lines = []
    if stats.unsettled:
        why = ", ".join(f"{n} {r or 'unknown'}" for r, n in sorted(
            stats.reasons.items(), key=lambda kv: (-kv[1], kv[0])))
        lines.append(f"note: {stats.unsettled} point(s) not settled within settling.max_s "
                     f"({why}); diagnostics/reason in the file has it per point")
    if stats.excess:
        lines.append(f"note: {stats.excess} point(s) scatter more than the noise floor "
                     "explains (flag excess_scatter): their uncertainty is their own scatter")
    if stats.noise_limited:
        lines.append(f"note: {stats.noise_limited} settled point(s) met the settling "
                     f"tolerance only within their own noise: estimated transient up to "
                     f"{stats.noise_limited_max:.2g} (relative); diagnostics/transient in "
                     f"the file has it per point")
    return "\n".join(lines) or None


def _summary_line(d: dict) -> str:
    flagged = f", {d['unsettled']} unsettled" if d["unsettled"] else ""
    return (f"{d['name']:<24} {d['kind']:<11} {d['status']:<8} {d['points']:>4}/"
            f"{d['points_planned']:<4} points  {d['f_min_hz']:.4g}..{d['f_max_hz']:.4g} Hz  "
            f"responses: {', '.join(d['responses']) or '-'}{flagged}  {d['started_utc']}")


@main.command()
@click.argument("config")
@click.option("-o", "--output", required=True, help="HDF5 file to write (.h5).")
@click.option("--append", is_flag=True, help="Add the sweeps to an existing sinelab file.")
@click.option("--force", is_flag=True, help="Replace an existing output file.")
@click.option("-q", "--quiet", is_flag=True, help="No progress output.")
def run(config, output, append, force, quiet):
    """Measure the sweep(s) of CONFIG (TOML) into OUTPUT (HDF5)."""
    from sinelab.sweep.config import load_config

    if append and force:
        raise click.UsageError("--append and --force exclude each other")
    cfg = load_config(config)
    stats = _measure(cfg, output, append=append, force=force, quiet=quiet)
    click.echo(f"wrote {', '.join(stats.sweeps)} to {output}: {stats.points} points, "
               f"{stats.unsettled} unsettled, {_fmt_s(stats.signal_s)} of excitation in "
               f"{_fmt_s(stats.wall_s)}")
    if note := _noise_limited_note(stats):
        click.echo(note)


@main.command()
@click.argument("config")
@click.option("--points/--no-points", default=True, help="List every point (default) or totals only.")
def plan(config, points):
    """Print the plan of CONFIG and its estimated measurement time, without measuring."""
    from sinelab.sweep.config import load_config

    cfg = load_config(config)
    plans = cfg.plans()
    click.echo(f"{cfg.name}: {cfg.instrument.get('kind')} at {cfg.sample_rate_hz:g} Hz, "
               f"excitation {cfg.excitation_channel!r}, settling {cfg.settling.mode} "
               f"(tolerance {cfg.settling.tolerance:g}), {cfg.integration.harmonics} harmonics")
    total_lo = total_hi = 0.0
    for p in plans:
        lo, hi = p.estimate_s()
        total_lo += lo
        total_hi += hi
        click.echo(f"sweep {p.name} ({p.direction}): {len(p.points)} points")
        if p.floor_samples:
            click.echo(f"  noise floor first: {_fmt_s(p.floor_samples / p.sample_rate_hz)} "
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
    if abs(total_hi - total_lo) < 1e-12:
        click.echo(f"estimated measurement time: {_fmt_s(total_lo)} (excitation time)")
    else:
        click.echo(f"estimated measurement time: {_fmt_s(total_lo)} to {_fmt_s(total_hi)} "
                   "(excitation time; adaptive settling decides)")


@main.command()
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
        camp = campaign_summary(s.file)
    if camp is not None:
        st = camp["by_status"]
        click.echo(f"campaign {camp['name']}: {camp['variants']} variants, {camp['sweeps']} "
                   f"sweeps ({st['complete']} complete, {st['partial']} partial, "
                   f"{st['pending']} pending), {camp['points']}/{camp['planned']} points, "
                   f"varied: {', '.join(camp['varied']) or '-'}, predictions: "
                   f"{'yes' if camp['predict'] else 'no'}, updated {camp['updated_utc']}")
    if not rows and not sims and not drops:
        click.echo(f"{file}: no sweeps")
    for d in rows:
        click.echo(_summary_line(d))
    for d in sims:
        click.echo(_simulation_line(d))
    for d in drops:
        click.echo(f"{d['name']:<24} {d['kind']:<11} {d['points']:>4} frequencies  "
                   f"{d['start_hz']:.4g}..{d['stop_hz']:.4g} Hz  variants: "
                   f"{', '.join(d['variants'])} (searched: {', '.join(d['measured']) or '-'})  "
                   f"{d['model_kind']} model  {d['created_utc']}")


@main.command()
@click.argument("file")
@click.option("--sweep", "sweep_name", default=None, help="Sweep to export (needed when the file holds several).")
@click.option("-o", "--output", required=True, help="CSV file to write.")
@click.option("--uncertainty", is_flag=True, help="Add R_u, R_mag_db_u and R_phase_deg_u columns.")
def export(file, sweep_name, output, uncertainty):
    """Export one sweep's responses to CSV: frequency_hz, R_re, R_im, R_mag_db, R_phase_deg."""
    from sinelab.data.store import read_sweep

    ds = read_sweep(file, sweep_name)
    import pandas as pd

    cols = {"frequency_hz": ds.frequency_hz}
    for r in ds.responses.values():
        cols[f"{r.name}_re"] = r.value.real
        cols[f"{r.name}_im"] = r.value.imag
        cols[f"{r.name}_mag_db"] = r.mag_db
        cols[f"{r.name}_phase_deg"] = r.phase_deg
        if uncertainty:
            cols[f"{r.name}_u"] = r.uncertainty
            cols[f"{r.name}_mag_db_u"] = r.mag_db_uncertainty
            cols[f"{r.name}_phase_deg_u"] = r.phase_deg_uncertainty
    _write_atomic(output, lambda path: pd.DataFrame(cols).to_csv(path, index=False,
                                                                 float_format="%.10g"))
    click.echo(f"wrote {len(ds)} points of {ds.name} to {output}")


def _write_atomic(output, write) -> None:
    """Write via a temporary file in the same folder, so no half-written file remains."""
    from sinelab.data.store import write_path_atomically

    write_path_atomically(output, write)


@main.command()
@click.argument("file")
@click.option("--sweep", "sweeps", multiple=True, help="Sweep(s) to plot (default: all).")
@click.option("--response", "responses", multiple=True, help="Response(s) to plot (default: all).")
@click.option("-o", "--output", required=True, help="Image file (.png, .svg, .pdf).")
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
    click.echo(f"wrote {output}: {n} curves")


@main.command("simulate")
@click.argument("config")
@click.option("-o", "--output", required=True, help="HDF5 file to write (.h5).")
@click.option("--plot", "plot_path", default=None,
              help="Image of the time series (.png, .svg, .pdf; default: OUTPUT with .png).")
@click.option("--append", is_flag=True, help="Add the simulation to an existing sinelab file.")
@click.option("--force", is_flag=True, help="Replace an existing output file.")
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
    png = Path(plot_path) if plot_path is not None else Path(output).with_suffix(".png")
    image_format(png, "--plot")
    if png.resolve() == Path(output).resolve():
        raise ConfigError(f"--plot {png}: is the HDF5 output; choose another file")
    if not png.parent.is_dir():
        raise ConfigError(f"--plot {png}: folder {png.parent} does not exist")
    check_simulation_target(output, cfg.name, append=append, overwrite=force)
    ts = simulate(cfg)
    write_simulation(output, ts, append=append, overwrite=force)
    save_time_series(ts, png, write=_write_atomic)
    fired = ts.first_flagged_s()
    flags = ", ".join(f"{k} from {v * 1e3:.4g} ms" for k, v in fired.items()) or "none"
    click.echo(f"wrote simulation {ts.name} ({cfg.scenario.kind}, {ts.duration_s:.4g} s, "
               f"{len(ts)} samples at {ts.sample_rate_hz:g} Hz; channels "
               f"{', '.join(ts.channels)}) to {output} and {png}; flags: {flags}")


def _simulation_line(d: dict) -> str:
    fired = ", ".join(f"{k} (from {v * 1e3:.4g} ms)" for k, v in d["flags_fired"].items())
    return (f"{d['name']:<24} {d['kind']:<11} {d['scenario_kind']:<9} {d['duration_s']:.4g} s "
            f"({d['samples']} samples at {d['sample_rate_hz']:g} Hz)  channels: "
            f"{', '.join(d['channels']) or '-'}  flags: {fired or 'none'}  {d['created_utc']}")


@main.command()
@click.argument("config")
@click.option("-o", "--output", required=True, help="HDF5 file to write the predictions to.")
@click.option("--model", type=click.Choice(["discrete", "continuous"]), default="discrete",
              show_default=True,
              help="discrete: the simulator's exact blocks; continuous: the transfer functions.")
@click.option("--method", type=click.Choice(["df", "hb"]), default="df", show_default=True,
              help="df: the describing function; hb: harmonic balance (with --harmonics).")
@click.option("--harmonics", type=int, default=None,
              help="Harmonics of the harmonic balance (--method hb), e.g. 15.")
@click.option("--suffix", default="", help="Appended to every sweep name (e.g. -pred, -hb).")
@click.option("--append", is_flag=True, help="Add the predictions to an existing sinelab file.")
@click.option("--force", is_flag=True, help="Replace an existing output file.")
def predict(config, output, model, method, harmonics, suffix, append, force):
    """Predictions of CONFIG's sweeps (describing function, or harmonic balance with
    --method hb), in the measurement layout."""
    import numpy as np

    from sinelab.identify.df.predict import run_predictions

    from sinelab.sweep.config import load_config

    if append and force:
        raise click.UsageError("--append and --force exclude each other")
    cfg = load_config(config)
    names = run_predictions(cfg, output, model=model, append=append, overwrite=force,
                            suffix=suffix, method=method, harmonics=harmonics)
    from sinelab.data.store import Store

    with Store(output, "r") as st:
        for n in names:
            ds = st.read(n)
            multi = int(np.count_nonzero(ds.diagnostics.get("solutions", np.ones(1)) > 1))
            how = f"{model} model" + (f", harmonic balance H = {harmonics}" if method == "hb" else "")
            click.echo(f"predicted {n} ({how}): {len(ds)} points"
                       + (f", {multi} with several solutions (jumps)" if multi else ""))
    click.echo(f"wrote {output}")


@main.command()
@click.argument("config")
@click.option("--alpha", "alphas", default="0,1,2,5,10,20", show_default=True,
              help="Comma-separated gain limits (the nonlinearity as a constant gain).")
@click.option("--model", type=click.Choice(["continuous", "discrete"]), default="continuous",
              show_default=True, help="continuous: the paper's model; discrete: the simulator's.")
@click.option("--response", default="OL", show_default=True, help="The open-loop response.")
def margins(config, alphas, model, response):
    """Stability margins of CONFIG's loop per gain limit (the paper's Table I)."""
    from sinelab.data.errors import ConfigError
    from sinelab.identify.df.predict import margins_table

    from sinelab.sweep.config import load_config

    try:
        values = [float(a) for a in alphas.split(",") if a.strip()]
    except ValueError:
        raise ConfigError(f"--alpha = {alphas!r}: must be comma-separated numbers") from None
    if not values or any(not (v >= 0) for v in values):
        raise ConfigError(f"--alpha = {alphas!r}: must be numbers >= 0")
    cfg = load_config(config)
    rows, circle = margins_table(cfg, values, model=model, response=response)
    click.echo(f"{cfg.name}: margins of the linear high-gain limit ({model} model, "
               f"{response} = {next(r.expression for r in cfg.responses if r.name == response)})")
    click.echo(f"{'alpha':>7} {'crossover_hz':>13} {'phase_margin_deg':>17} {'gain_margin_db':>15} "
               f"{'phase_crossover_hz':>19} {'modulus_margin':>15} {'circle':>7}")
    for a, m in zip(values, rows):
        click.echo(f"{a:>7g} {m.crossover_hz:>13.1f} {m.phase_margin_deg:>17.2f} "
                   f"{m.gain_margin_db:>15.2f} {m.phase_crossover_hz:>19.1f} "
                   f"{m.modulus_margin:>15.3f} {'holds' if circle.holds_for(a) else 'fails':>7}")
    click.echo(f"circle criterion: min Re G = {circle.min_re_g:.4f} at {circle.frequency_hz:.0f} Hz"
               f" -> absolutely stable for a sector [0, alpha] with alpha < {circle.alpha_max:.1f}")


@main.command("dropout")
@click.argument("config")
@click.option("-o", "--output", required=True, help="HDF5 file to write (.h5).")
@click.option("--append", is_flag=True, help="Add the study to an existing sinelab file.")
@click.option("--force", is_flag=True, help="Replace an existing output file.")
@click.option("-q", "--quiet", is_flag=True, help="No progress output.")
def dropout_command(config, output, append, force, quiet):
    """Dropout levels of CONFIG (TOML with [dropout]): predicted (eqs. 14-15) and searched
    in the time domain (bisection on the force until track loss or saturation)."""
    from sinelab.data.dropout_store import check_dropout_target, write_dropout
    from sinelab.identify.df.dropout import load_dropout_config, run_dropout

    if append and force:
        raise click.UsageError("--append and --force exclude each other")
    cfg = load_dropout_config(config)
    check_dropout_target(output, cfg.name, append=append, overwrite=force)

    def progress(ev):
        if not quiet and ev.finished:
            click.echo(f"{ev.variant:<9} {ev.frequency_hz:9.4g} Hz  {ev.amplitude * 1e3:9.4g} mN"
                       f"  ({ev.fired}, {ev.trials} trials)", err=True)

    ds = run_dropout(cfg, progress=progress)
    write_dropout(output, ds, append=append, overwrite=force)
    n = ds.nominal
    low = ds.levels.get("low_gain")
    ratio = ds.improvement() if low is not None and low.measured else None
    for k, f in enumerate(ds.frequency_hz):
        line = (f"{f:9.4g} Hz  measured {n.i_drop_measured[k] * 1e3:8.4g} mN "
                f"({n.limit_measured[k]})  predicted {n.i_drop_predicted[k] * 1e3:8.4g} mN "
                f"({n.limit_predicted[k]})")
        if ratio is not None:
            line += f"  improvement {ratio[k]:.3g}x over alpha = 0"
        click.echo(line)
    click.echo(f"wrote dropout study {ds.name} ({len(ds)} frequencies) to {output}")


@main.command()
@click.option("-o", "--output-dir", default="sinelab-demo", show_default=True,
              help="Folder for demo.h5 and demo-bode.png.")
def demo(output_dir):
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
    stats = _measure(cfg, h5, force=True)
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
    if note := _noise_limited_note(stats):
        click.echo(note)
    click.echo(f"largest deviation from the exact response: {err_db:.2g} dB, {err_deg:.2g} deg "
               f"(noise_rms = {inst.get('noise_rms', 0)})")
    click.echo(f"next: sweep show {h5}; sweep export {h5} -o demo.csv; sweep plan {path}")


def _channel_span(names) -> str:
    """``ai0..ai15`` for a contiguous run of channels, else the names."""
    import re

    parts = [re.fullmatch(r"([a-z]+)(\d+)", n) for n in names]
    if names and all(parts) and len({m.group(1) for m in parts}) == 1:
        nums = [int(m.group(2)) for m in parts]
        if nums == list(range(nums[0], nums[0] + len(nums))) and len(nums) > 2:
            return f"{names[0]}..{names[-1]}"
    return ", ".join(names) or "-"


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
                     f"({_channel_span(d.ai_channels)})  {len(d.ao_channels):>3} AO "
                     f"({_channel_span(d.ao_channels)})" + ("  simulated" if d.simulated else ""))
    return lines


@main.command()
def devices():
    """List the sound cards (PortAudio) and NI-DAQmx devices of this machine, for the
    instrument.device key of kind = "soundcard" and kind = "daq" configs."""
    for line in _audio_device_lines() + _daq_device_lines():
        click.echo(line)


# further command modules (click only at import; their commands import lazily)
from sinelab.sweep.cli.campaign import campaign  # noqa: E402
from sinelab.sweep.cli.fit import fit  # noqa: E402
from sinelab.sweep.cli.report import report, reproduce  # noqa: E402

for _command in (campaign, fit, report, reproduce):
    main.add_command(_command)


def entry() -> None:
    """The ``sweep`` console script: :func:`main`, then a quick exit.

    Everything is written and closed when a command returns. The interpreter's last
    garbage collection would then walk the whole heap (numpy, numba, h5py, matplotlib):
    0.2 s of every command, longer than a short simulated sweep. Freezing the heap skips
    it; memory is the operating system's to reclaim. (Not in :func:`main`, which the tests
    call in-process.)"""
    try:
        main()   # click's standalone mode: ends in SystemExit
    finally:
        import gc

        gc.freeze()


if __name__ == "__main__":  # pragma: no cover
    entry()
