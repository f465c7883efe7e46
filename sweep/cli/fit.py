"""``sweep fit``: models from measured FRFs (a second command module of the ``sweep``
CLI, registered by :mod:`sinelab.sweep.cli.app`): parse, call :mod:`sinelab.identify.fit`,
print.

- ``--model cd-drive --free m,c,k``: the drive's physical parameters (any of m, c, k,
  omega_a, delay_s, fitted on the plant estimate P = OL/C = y/u, or on PS/OL through the loop)
  and/or its dead zone's alpha, delta (fitted on the controller responses C at several
  excitation levels); ``-o FIT.toml`` is a parameter file for ``[instrument] parameters``.
- ``--model rational --response NAME --order N``: a rational transfer function;
  ``-o FIT.toml`` holds a ``sim:lti`` instrument table (domain s).
- ``--curves FIT.h5``: the fitted model at the measured points, ``NAME-fit`` sweeps that
  ``sweep report IN.h5 FIT.h5`` draws as a further predicted curve.
"""

from __future__ import annotations

import click

from sinelab.sweep.cli.flags import parameter_flags

PLANT = ("m", "c", "k", "omega_a", "delay_s")
NONLINEAR = ("alpha", "delta")


def _split(text: str | None) -> tuple[str, ...]:
    return tuple(t.strip() for t in (text or "").split(",") if t.strip())


def _order(text: str) -> tuple[int, int]:
    """``N`` (den order N, numerator N - relative degree guessed) or ``N/M`` (num/den)."""
    from sinelab.data.errors import ConfigError

    try:
        if "/" in text:
            num, den = text.split("/", 1)
            return int(num), int(den)
        return -1, int(text)
    except ValueError:
        raise ConfigError(f"--order {text!r}: must be N (denominator order) or NUM/DEN, "
                          "integers >= 0") from None


def _datasets(path, sweeps):
    from sinelab.data.errors import ConfigError
    from sinelab.identify.fit.params import load_datasets

    measured = load_datasets(path, list(sweeps) if sweeps else None)
    if not measured:
        raise ConfigError(f"{path}: holds no measured sweeps to fit")
    return measured


@click.command("fit")
@click.argument("input_file", metavar="IN.h5")
@click.option("-o", "--output", required=True,
              help="Result file (.toml): a drive parameter file, or a sim:lti table.")
@click.option("--model", type=click.Choice(["cd-drive", "rational"]), default="cd-drive",
              show_default=True)
@click.option("--free", default="m,c,k", show_default=True,
              help="cd-drive: free parameters, comma-separated (m, c, k, omega_a, delay_s; "
                   "alpha, delta).")
@click.option("--response", "responses", multiple=True,
              help="Response(s) to fit (cd-drive plant: P (= OL/C = y/u), PS or OL; dead zone: C; "
                   "rational: one response).")
@click.option("--sweep", "sweeps", multiple=True, help="Only these measured sweeps (repeatable).")
@click.option("--kind", type=click.Choice(["discrete", "continuous"]), default="discrete",
              show_default=True, help="cd-drive: the simulator's exact discrete model, or "
              "the continuous one (hardware).")
@click.option("--method", type=click.Choice(["harmonic", "describing-function"]),
              default="harmonic", show_default=True,
              help="Dead zone: exact harmonic balance at the nonlinearity, or the DF.")
@click.option("--f-min", type=float, default=None, help="Fit only from this frequency, Hz.")
@click.option("--f-max", type=float, default=None, help="Fit only up to this frequency, Hz.")
@click.option("--order", default=None, help="rational: N (denominator) or NUM/DEN.")
@click.option("--suggest-order", "suggest", type=int, default=None,
              help="rational: try orders 1..N and fit the suggested one.")
@click.option("--domain", type=click.Choice(["s", "z"]), default="s", show_default=True)
@click.option("--delay", default="0",
              help="rational: known delay in s, or 'fit' to estimate it.")
@click.option("--stable", is_flag=True, help="rational: enforce stable poles.")
@click.option("--start", "start", default=None,
              help="cd-drive: start values of free parameters, NAME=VALUE,... (e.g. "
                   "alpha=5,delta=2e-8); default: the sweeps' instrument values.")
@click.option("--curves", default=None,
              help="Also write the fitted model at the measured points (NAME-fit) into "
                   "this HDF5 file, for sweep report.")
@click.option("--force", is_flag=True, help="Replace existing output files.")
# (no output: the fit's writers name their own file parameters; the command checks
# --output and --curves itself before fitting)
@parameter_flags(free="--free", responses="--response", path="--output", output="--curves",
                 overwrite="--force",
                 response="--response", kind="--kind", method="--method",
                 frequency_range_hz="--f-min/--f-max", num_order="--order",
                 den_order="--order", max_order="--suggest-order", domain="--domain",
                 delay_s="--delay", fit_delay="--delay", stable="--stable", start="--start")
def fit(input_file, output, model, free, responses, sweeps, kind, method, f_min, f_max,
        order, suggest, domain, delay, stable, start, curves, force):
    """Fit a model to the measured FRFs of IN.h5, print the estimates with their 95 %
    intervals and the residuals, and write it to OUTPUT."""
    from pathlib import Path

    from sinelab.data.errors import ConfigError

    for opt, path in (("--output", output), ("--curves", curves)):
        if path is None:
            continue
        p = Path(path)
        if not p.parent.is_dir():
            raise ConfigError(f"{opt} {path}: folder {p.parent} does not exist")
        if p.exists() and not force:
            raise ConfigError(f"{opt} {path}: exists; use --force to replace it")
    if not Path(input_file).is_file():
        raise ConfigError(f"IN.h5 {input_file!r}: no such file")
    starts = _starts(start)
    if starts and model != "cd-drive":
        raise ConfigError(f"--start {start!r}: only the cd-drive model takes start values")
    data = _datasets(input_file, sweeps)
    band = (f_min, f_max) if (f_min is not None or f_max is not None) else None
    if model == "rational":
        result = _fit_rational(data, responses, order, suggest, domain, delay, stable, band)
        response = responses[0]
        fs = float(data[0].metadata.get("sample_rate_hz", 0.0) or 48_000.0)
        from sinelab.identify.fit.rational import write_rational_file

        write_rational_file(result, output, source=str(input_file), response=response,
                            sweeps=[d.name for d in data], sample_rate_hz=fs)
        click.echo(f"wrote {output}")
        curve_fit, curve_response = result, response
    else:
        result = _fit_drive(data, free, responses, kind, method, band, starts)
        from sinelab.identify.fit.params import write_parameter_file

        write_parameter_file(result, output)
        click.echo(f"wrote {output} (use as [instrument] parameters = \"{output}\")")
        curve_fit, curve_response = result, None
    if curves:
        from sinelab.identify.fit.curves import write_fit_curves

        names = write_fit_curves(curves, data, curve_fit, response=curve_response,
                                 source=str(output), overwrite=force)
        click.echo(f"wrote {curves}: {', '.join(names)}")


def _starts(text: str | None) -> dict[str, float]:
    """``--start NAME=VALUE,...`` as a mapping (values > 0 are checked by the fits)."""
    from sinelab.data.errors import ConfigError

    out: dict[str, float] = {}
    for item in _split(text):
        name, sep, value = item.partition("=")
        try:
            if not sep or not name.strip():
                raise ValueError
            out[name.strip()] = float(value)
        except ValueError:
            raise ConfigError(f"--start {text!r}: {item!r} is not NAME=VALUE (e.g. "
                              "alpha=5,delta=2e-8)") from None
    return out


def _fit_drive(data, free, responses, kind, method, band, starts=None):
    from sinelab.data.errors import ConfigError

    names = _split(free)
    if not names:
        raise ConfigError("--free '': give at least one parameter")
    unknown = [n for n in names if n not in PLANT + NONLINEAR]
    if unknown:
        raise ConfigError(f"--free {unknown[0]!r}: the cd-drive model has no such free "
                          f"parameter; allowed: {', '.join(PLANT + NONLINEAR)}")
    plant = tuple(n for n in names if n in PLANT)
    nonlin = tuple(n for n in names if n in NONLINEAR)
    starts = dict(starts or {})
    stray = [k for k in starts if k not in names]
    if stray:
        raise ConfigError(f"--start {stray[0]}=...: not a free parameter; free: "
                          f"{', '.join(names)}")
    result = None
    if plant:
        from sinelab.identify.fit.plant import fit_model

        rs = tuple(r for r in responses if r != "C") or None
        result = fit_model(data, model="cd-drive", free=plant, responses=rs, kind=kind,
                           frequency_range_hz=band,
                           start={k: v for k, v in starts.items() if k in plant} or None)
        click.echo(result.table())
    if nonlin:
        from sinelab.identify.fit.deadzone import fit_nonlinearity

        params = result.values() if result is not None else None
        nl = fit_nonlinearity(data, free=nonlin, response="C", method=method, kind=kind,
                              parameters=params,
                              start={k: v for k, v in starts.items() if k in nonlin} or None)
        click.echo(nl.table())
        result = nl if result is None else _merge(result, nl)
    return result


def _merge(plant, nl):
    """One result holding both fits' estimates (the plant's fit first)."""
    from dataclasses import replace

    est = dict(plant.estimates)
    est.update(nl.estimates)
    fixed = {k: v for k, v in plant.fixed.items() if k not in est}
    return replace(plant, estimates=est, fixed=fixed, model="cd-drive",
                   responses=tuple(dict.fromkeys(plant.responses + nl.responses)),
                   info={"plant": plant.info, "nonlinearity": nl.info})


def _fit_rational(data, responses, order, suggest, domain, delay, stable, band):
    import numpy as np
    from sinelab.data.errors import ConfigError
    from sinelab.identify.fit.rational import fit_rational, suggest_order

    if len(responses) != 1:
        raise ConfigError(f"--response {list(responses)!r}: the rational model fits exactly "
                          "one response; give --response NAME")
    name = responses[0]
    if len(data) != 1:
        raise ConfigError(f"{len(data)} measured sweeps: the rational model fits one sweep; "
                          f"choose it with --sweep ({', '.join(d.name for d in data)})")
    ds = data[0]
    if name not in ds.responses:
        raise ConfigError(f"--response {name!r}: not in sweep {ds.name!r}; responses: "
                          f"{', '.join(ds.responses) or 'none'}")
    if (order is None) == (suggest is None):
        raise ConfigError("rational: give exactly one of --order N and --suggest-order MAX")
    r = ds.responses[name]
    f = np.asarray(ds.frequency_hz, float)
    keep = np.asarray(ds.diagnostics.get("settled", np.ones(f.size, bool)), bool).copy()
    if band is not None:
        lo, hi = band
        keep &= (f >= (lo if lo is not None else -np.inf)) & (f <= (hi if hi is not None else np.inf))
    u = np.asarray(r.uncertainty, float)[keep]
    uncertainty = u if np.all(np.isfinite(u) & (u > 0)) else None
    fs = float(ds.metadata.get("sample_rate_hz", 0.0)) or None
    kw = dict(uncertainty=uncertainty, domain=domain, stable=stable,
              sample_rate_hz=fs if domain == "z" else None)
    if delay == "fit":
        kw["fit_delay"] = True
    else:
        try:
            kw["delay_s"] = float(delay)
        except ValueError:
            raise ConfigError(f"--delay {delay!r}: must be a delay in s or 'fit'") from None
    if suggest is not None:
        sug = suggest_order(f[keep], np.asarray(r.value)[keep], max_order=suggest, **kw)
        click.echo(sug.table())
        result = sug.best
    else:
        num, den = _order(order)
        if num < 0:
            from sinelab.identify.fit.rational import relative_degree_guess

            num = max(den - max(relative_degree_guess(f[keep], np.asarray(r.value)[keep]), 0), 0)
        result = fit_rational(f[keep], np.asarray(r.value)[keep], num_order=num, den_order=den,
                              **kw)
    click.echo(f"rational fit of {name} ({ds.name}), orders {result.num_order}/"
               f"{result.den_order}, domain {result.domain}, delay {result.delay_s:.6g} s")
    click.echo("poles: " + ", ".join(f"{p:.6g}" for p in result.poles))
    click.echo("zeros: " + ", ".join(f"{z:.6g}" for z in result.zeros))
    click.echo(f"residuals: {int(keep.sum())} points, rms {result.residual_rms_db:.3g} dB / "
               f"{result.residual_rms_deg:.3g} deg, relative {result.relative_rms:.3g}"
               + (f", chi2/dof {result.reduced_chi2:.3g}" if uncertainty is not None else ""))
    return result
