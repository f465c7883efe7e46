"""The predicting commands of ``sweep``: ``predict`` (describing function or harmonic
balance, in the measurement layout), ``margins`` (the paper's Table I) and ``dropout``
(dropout levels, predicted and searched in the time domain); registered by
:mod:`sinelab.sweep.cli.app`.

They call :mod:`sinelab.sweep.workflows.predictions` and :mod:`sinelab.identify.df.dropout`
and print; their flags are checked here, and the library's parameters named by them (see
:mod:`sinelab.sweep.cli.flags`).
"""

from __future__ import annotations

import click

from sinelab.sweep.cli.flags import parameter_flags


@click.command()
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
@parameter_flags(output="--output", model="--model", method="--method",
                 harmonics="--harmonics", suffix="--suffix", append="--append",
                 overwrite="--force")
def predict(config, output, model, method, harmonics, suffix, append, force):
    """Predictions of CONFIG's sweeps (describing function, or harmonic balance with
    --method hb), in the measurement layout."""
    from sinelab.data.errors import ConfigError

    if append and force:
        raise click.UsageError("--append and --force exclude each other")
    if method == "hb" and harmonics is None:
        raise ConfigError("--method hb needs --harmonics H (an integer >= 1)")
    if method != "hb" and harmonics is not None:
        raise ConfigError(f"--harmonics {harmonics!r}: only with --method hb")

    import numpy as np

    from sinelab.data.store import Store
    from sinelab.sweep.config import load_config
    from sinelab.sweep.workflows.predictions import run_predictions

    cfg = load_config(config)
    names = run_predictions(cfg, output, model=model, append=append, overwrite=force,
                            suffix=suffix, method=method, harmonics=harmonics)
    with Store(output, "r") as st:
        for n in names:
            ds = st.read(n)
            multi = int(np.count_nonzero(ds.diagnostics.get("solutions", np.ones(1)) > 1))
            how = f"{model} model" + (f", harmonic balance H = {harmonics}" if method == "hb" else "")
            click.echo(f"predicted {n} ({how}): {len(ds)} points"
                       + (f", {multi} with several solutions (jumps)" if multi else ""))
    click.echo(f"wrote {output}")


def _alphas(text: str) -> list[float]:
    """The gain limits of ``--alpha``: comma-separated numbers >= 0."""
    from sinelab.data.errors import ConfigError

    try:
        values = [float(a) for a in text.split(",") if a.strip()]
    except ValueError:
        raise ConfigError(f"--alpha {text!r}: must be comma-separated numbers") from None
    if not values or any(not (v >= 0) for v in values):
        raise ConfigError(f"--alpha {text!r}: must be numbers >= 0")
    return values


@click.command()
@click.argument("config")
@click.option("--alpha", "alphas", default="0,1,2,5,10,20", show_default=True,
              help="Comma-separated gain limits (the nonlinearity as a constant gain).")
@click.option("--model", type=click.Choice(["continuous", "discrete"]), default="continuous",
              show_default=True, help="continuous: the paper's model; discrete: the simulator's.")
@click.option("--response", default="OL", show_default=True, help="The open-loop response.")
@parameter_flags(alphas="--alpha", model="--model", response="--response")
def margins(config, alphas, model, response):
    """Stability margins of CONFIG's loop per gain limit (the paper's Table I)."""
    from sinelab.sweep.config import load_config
    from sinelab.sweep.workflows.predictions import margins_table

    values = _alphas(alphas)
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


@click.command("dropout")
@click.argument("config")
@click.option("-o", "--output", required=True, help="HDF5 file to write (.h5).")
@click.option("--append", is_flag=True, help="Add the study to an existing sinelab file.")
@click.option("--force", is_flag=True, help="Replace an existing output file.")
@click.option("-q", "--quiet", is_flag=True, help="No progress output.")
@parameter_flags(output="--output", append="--append", overwrite="--force")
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
