"""The harmonic method of :func:`sinelab.identify.fit.deadzone.fit_nonlinearity` (see the
module docstring there): the dead zone's output harmonics for a periodic input rebuilt from
its measured harmonics (:func:`nonlinearity_harmonics`, noise-smoothed; on a sampled period
:func:`dead_zone_harmonics`), the measured input and output harmonics of each sweep
(:func:`harmonic_data`: the output channel, or ``w`` derived from a controller channel
through the loop's blocks, with its uncertainty :func:`derived_sigma`), and the weighted
residuals with their Jacobian (:func:`harmonic_residuals`). Also the lookup of the
nonlinearity's input channel (:func:`input_channel`), which the ``thd_max`` cut of either
method uses.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from sinelab.data.errors import ConfigError

#: floor of the harmonic method's sigma, relative to the point's |W_1| (round-off guard)
HARMONIC_SIGMA_FLOOR = 1e-6
#: samples of one period on which the dead zone is applied (harmonic method)
GRID_SAMPLES = 4096


# -- the channels ----------------------------------------------------------------------


def _recorded(program, signal: str) -> list[str]:
    return [ch for ch, sig in program.record if sig == signal]


def input_channel(ds, loop, program, name) -> str:
    """The channel of sweep ``ds`` that records the nonlinearity's input: ``name`` (the
    caller's ``channels[0]``) if given, else the recorded one (``phi_in`` first)."""
    if name is not None:
        if name not in ds.channels:
            raise ConfigError(f"channels = ({name!r}, ...): sweep {ds.name!r} has no channel "
                              f"{name!r}; channels: {', '.join(ds.channels)}")
        return name
    names = sorted(_recorded(program, loop.nonlinearity.input), key=lambda c: c != "phi_in")
    for ch in names:
        if ch in ds.channels:
            return ch
    raise ConfigError(f"sweep {ds.name!r}: records no channel of the nonlinearity's input "
                      f"{loop.nonlinearity.input!r}; channels: {', '.join(ds.channels)}")


# -- the harmonics ---------------------------------------------------------------------


def nonlinearity_harmonics(x_phasors, x_dc, alpha: float, delta: float, *, noise_rms=0.0,
                           grid: int = GRID_SAMPLES, derivatives: bool = False):
    """Harmonics of a dead zone's output for a periodic input given by its harmonics.

    Parameters
    ----------
    x_phasors : array, complex, shape (P, K)
        Input phasors of orders 1..K (convention of :mod:`sinelab.data.frf`:
        ``x = dc + sum_k Im(X_k exp(j k theta))``), input unit.
    x_dc : array, shape (P,)
        Input DC.
    alpha, delta : float
        The dead zone (``delta`` in the input's unit).
    noise_rms : float or array of shape (P,)
        RMS of Gaussian noise on the input, independent of its periodic part: the periodic
        part of the output is then that of ``E phi(x + n) = alpha [r(x - delta) -
        r(-x - delta)]``, ``r(z) = z Phi(z/s) + s phi(z/s)``. 0: the dead zone itself.
    grid : int
        Samples of one period.
    derivatives : bool
        Also return the derivatives by ``alpha`` and by ``delta``.

    Returns
    -------
    ndarray, complex, shape (P, K)
        Output phasors of orders 1..K (same convention); with ``derivatives`` the tuple
        ``(w, dw_dalpha, dw_ddelta)``.
    """
    x_phasors = np.atleast_2d(np.asarray(x_phasors, dtype=complex))
    n_p, n_k = x_phasors.shape
    if grid < 2 * n_k + 2:
        raise ConfigError(f"grid = {grid!r}: must be at least {2 * n_k + 2} for {n_k} orders")
    x = _periodic(x_phasors, x_dc, grid)
    s = np.broadcast_to(np.asarray(noise_rms, dtype=float), (n_p,))
    return dead_zone_harmonics(x, n_k, alpha, delta, s, derivatives)


def _periodic(x_phasors, x_dc, grid: int) -> np.ndarray:
    """``dc + sum_k Im(X_k exp(j k theta))`` on ``grid`` samples of a period, (P, grid)."""
    n_p, n_k = x_phasors.shape
    theta = 2.0 * np.pi * np.arange(grid) / grid
    dc = np.broadcast_to(np.asarray(x_dc, dtype=float), (n_p,))[:, None]
    return dc + (x_phasors @ np.exp(1j * np.outer(np.arange(1, n_k + 1), theta))).imag


def dead_zone_harmonics(x, n_k, alpha, delta, noise, derivatives):
    """Orders 1..n_k of the (noise-smoothed) dead zone of ``x`` (P, M) sampled over one
    period; ``noise`` (P,). See :func:`nonlinearity_harmonics`."""
    grid = x.shape[1]
    s = noise[:, None]
    sgn = np.sign(x)
    out = np.abs(x) > delta
    core = np.where(out, x - delta * sgn, 0.0)                       # phi / alpha
    ddelta = np.where(out, -sgn, 0.0)                               # d(phi/alpha)/d delta
    if np.any(s > 0):
        from scipy.special import ndtr

        sg = np.where(s > 0, s, 1.0)
        up, lo = x - delta, -x - delta
        cp, cm = ndtr(up / sg), ndtr(lo / sg)
        root = sg / np.sqrt(2.0 * np.pi)
        smooth = (up * cp - lo * cm
                  + root * (np.exp(-0.5 * (up / sg) ** 2) - np.exp(-0.5 * (lo / sg) ** 2)))
        core = np.where(s > 0, smooth, core)
        ddelta = np.where(s > 0, cm - cp, ddelta)
    if not derivatives:
        return alpha * 1j * (2.0 / grid) * np.fft.rfft(core, axis=-1)[:, 1:n_k + 1]
    both = 1j * (2.0 / grid) * np.fft.rfft(np.stack((core, ddelta)), axis=-1)[:, :, 1:n_k + 1]
    return alpha * both[0], both[0], alpha * both[1]


@dataclass(frozen=True, eq=False)
class HarmonicData:
    """One sweep's measured harmonics at the used points, as the harmonic method fits them."""

    name: str
    x: np.ndarray                     # (P, K) input phasors, 0 where not recorded
    xt: np.ndarray                    # (P, GRID_SAMPLES) the periodic input over a period
    noise: np.ndarray                 # (P,) RMS of the input's random part
    w: np.ndarray                     # (P, K) output phasors, 0 where not recorded
    sigma: np.ndarray                 # (P, K) per component; inf where not used
    source: str
    derived: bool = False             # w from a controller channel
    x_rms: np.ndarray | None = None   # (P,) the input channel's residual RMS
    x_unit: np.ndarray | None = None  # (P, K) its uncertainty per unit residual RMS
    bound: np.ndarray | None = None   # (P, K) the propagated sigma (an upper bound)


def harmonic_data(sweeps, channels, kind, noise_rms) -> list[HarmonicData]:
    """The :class:`HarmonicData` of every prepared sweep (``loop``, ``program``,
    ``dataset``, ``used``): the nonlinearity's input and output harmonics from ``channels``
    (or the instrument's record), ``w`` derived from a controller channel where the output
    is not recorded (``kind`` blocks), the input noise ``noise_rms`` (None: each point's
    residual RMS)."""
    out = []
    for s in sweeps:
        ds, loop, program, u = s.dataset, s.loop, s.program, s.used
        nle = loop.nonlinearity
        in_name = input_channel(ds, loop, program, None if channels is None else channels[0])
        cin = ds.channels[in_name]
        x, ux = cin.phasor[u], np.asarray(cin.uncertainty[u], float)
        rms = np.asarray(cin.noise_rms[u], float)
        noise = _noise_level(rms) if noise_rms is None else np.full(rms.shape,
                                                                    float(noise_rms))
        if channels is not None:
            out_name = channels[1]
            if out_name not in ds.channels:
                raise ConfigError(f"channels = (..., {out_name!r}): sweep {ds.name!r} has no "
                                  f"channel {out_name!r}; channels: {', '.join(ds.channels)}")
        else:
            rec = [c for c in _recorded(program, nle.output) if c in ds.channels]
            out_name = rec[0] if rec else None
        signal_of = dict(program.record)
        extra: dict[str, Any] = {}
        if out_name is not None and signal_of.get(out_name) == nle.output:
            cw = ds.channels[out_name]
            w, uw = cw.phasor[u], np.asarray(cw.uncertainty[u], float)
            source = f"{out_name} vs {in_name}"
        else:
            out_name = _controller_channel(ds, loop, program, out_name)
            a, b = _output_map(loop, program, ds.frequency_hz[u], x.shape[1],
                               signal_of[out_name], kind)
            cc = ds.channels[out_name]
            uc = np.asarray(cc.uncertainty[u], float)
            with np.errstate(divide="ignore", invalid="ignore"):
                w = (cc.phasor[u] - a * x) / b
                uw = np.sqrt(uc ** 2 + np.abs(a) ** 2 * ux ** 2) / np.abs(b)
                extra = dict(derived=True, x_rms=rms, x_unit=ux / rms[:, None],
                             bound=uw / np.sqrt(2.0))
            source = f"w = ({out_name} - A {in_name}) / B ({kind} blocks) vs {in_name}"
        valid = np.isfinite(x) & np.isfinite(w)
        floor = HARMONIC_SIGMA_FLOOR * np.abs(np.where(valid[:, :1], w[:, :1], 0.0))
        with np.errstate(invalid="ignore"):
            sg = np.maximum(uw / np.sqrt(2.0), floor)
        sg = np.where(valid & np.isfinite(sg) & (sg > 0), sg, np.inf)
        x = np.where(valid, x, 0.0)
        out.append(HarmonicData(s.name, x, _periodic(x, cin.dc[u], GRID_SAMPLES), noise,
                                 np.where(valid, w, 0.0), sg, source, **extra))
    return out


def _noise_level(rms: np.ndarray) -> np.ndarray:
    """Per point, the input channel's residual RMS (NaN: the sweep's median, or 0)."""
    ok = np.isfinite(rms)
    return np.where(ok, rms, float(np.median(rms[ok])) if np.any(ok) else 0.0)


def derived_sigma(hd: HarmonicData, alpha: float, delta: float) -> HarmonicData:
    """For ``w`` derived from a controller channel: the uncertainty a recorded output
    would have had, the demodulator's ``unit_u * residual RMS`` with the residual of ``w``
    made of the input's residual through the dead zone's noise gain
    ``sqrt(mean phi'(x)^2)`` and of the output's harmonics above the recorded orders (both
    from the trial dead zone). Where that gives ``w = 0`` throughout, the propagated
    bound is kept. (On the simulated drive it is within 10 % of ``phi_out``'s own.)"""
    if not hd.derived:
        return hd
    n_k, x = hd.x.shape[1], hd.xt
    gain = alpha * np.sqrt(np.mean(np.abs(x) > delta, axis=1))
    w = alpha * np.sign(x) * np.maximum(np.abs(x) - delta, 0.0)
    above = np.fft.rfft(w, axis=1)[:, n_k + 1:] * (2.0 / GRID_SAMPLES)
    rest = np.sqrt(0.5 * np.sum(np.abs(above) ** 2, axis=1))
    with np.errstate(invalid="ignore"):
        u = hd.x_unit * np.sqrt((gain * hd.x_rms) ** 2 + rest ** 2)[:, None] / np.sqrt(2.0)
    sg = np.where(np.isfinite(u) & (u > 0), u, hd.bound)
    return replace(hd, sigma=np.where(np.isfinite(hd.sigma) & np.isfinite(sg) & (sg > 0),
                                      sg, np.inf))


def _controller_channel(ds, loop, program, name) -> str:
    """A recorded channel fixed by the nonlinearity's input and output alone."""
    nle = loop.nonlinearity
    signal_of = dict(program.record)
    names = [name] if name is not None else [c for c, _ in program.record if c in ds.channels]
    for c in names:
        sig = signal_of.get(c)
        if sig is not None and sig not in (nle.input, nle.output, *loop.inputs) \
                and _fixed_by_nonlinearity(loop, program, sig):
            return c
    if name is not None:
        raise ConfigError(f"channels = (..., {name!r}): channel {name!r} of sweep {ds.name!r} "
                          f"is neither the nonlinearity's output {nle.output!r} nor fixed by "
                          f"its input {nle.input!r} and output alone")
    raise ConfigError(f"sweep {ds.name!r}: the harmonic method needs the nonlinearity's "
                      f"output {nle.output!r} (phi_out) or a channel fixed by its input and "
                      "output alone (the controller output o); channels: "
                      + ", ".join(ds.channels))


def _sources(loop, program, f, kind):
    """Responses of every signal to the nonlinearity's input (its producer removed), its
    output and the loop inputs: ``(index, S)``, S of shape (F, signals, 2 + inputs)."""
    from sinelab.identify.df.describing import block_response

    nle = loop.nonlinearity
    idx = {s: k for k, s in enumerate(loop.signals)}
    srcs = [nle.input, nle.output, *loop.inputs]
    m = np.zeros((f.size, len(idx), len(idx)), dtype=complex)
    rhs = np.zeros((f.size, len(idx), len(srcs)), dtype=complex)
    m[:, np.arange(len(idx)), np.arange(len(idx))] = 1.0
    for j, s in enumerate(srcs):
        rhs[:, idx[s], j] = 1.0
    for b in loop.blocks:
        if b.output != nle.input:
            m[:, idx[b.output], idx[b.input]] -= block_response(b, program, f, kind)
    for jn in loop.junctions:
        if jn.output != nle.input:
            for sig, coef in jn.terms:
                m[:, idx[jn.output], idx[sig]] -= coef
    return idx, np.linalg.solve(m, rhs)


def _fixed_by_nonlinearity(loop, program, signal) -> bool:
    f = np.array([1.0, 100.0, 1000.0])
    idx, sol = _sources(loop, program, f[f < 0.5 * program.sample_rate_hz], "discrete")
    row = sol[:, idx[signal]]
    scale = np.max(np.abs(row[:, :2]), axis=1)[:, None]
    return bool(np.all(np.abs(row[:, 1]) > 0) and np.all(np.abs(row[:, 2:]) <= 1e-9 * scale))


def _output_map(loop, program, f, n_orders, signal, kind):
    """``A, B`` of ``signal = A x + B w`` at the orders 1..K of every frequency, (P, K);
    NaN at and above Nyquist."""
    fk = np.outer(f, np.arange(1, n_orders + 1)).ravel()
    below = fk < 0.5 * program.sample_rate_hz
    a = np.full(fk.shape, np.nan + 0j)
    b = np.full(fk.shape, np.nan + 0j)
    if np.any(below):
        idx, sol = _sources(loop, program, fk[below], kind)
        a[below], b[below] = sol[:, idx[signal], 0], sol[:, idx[signal], 1]
    return a.reshape(f.size, n_orders), b.reshape(f.size, n_orders)


def harmonic_residuals(hds, values, free, scale):
    """Weighted residuals (re and im of every used order) and their Jacobian in the
    scaled coordinates."""
    parts, jacs = [], []
    for hd in hds:
        f, da, dd = dead_zone_harmonics(hd.xt, hd.x.shape[1], values["alpha"],
                                         values["delta"], hd.noise, True)
        d = {"alpha": da, "delta": dd}
        keep = np.isfinite(hd.sigma).ravel()
        r = ((f - hd.w) / hd.sigma).ravel()[keep]
        parts.append(np.concatenate((r.real, r.imag)))
        cols = [(d[k] * sc / hd.sigma).ravel()[keep] for k, sc in zip(free, scale)]
        jacs.append(np.stack([np.concatenate((c.real, c.imag)) for c in cols], axis=1))
    return np.concatenate(parts), np.concatenate(jacs)
