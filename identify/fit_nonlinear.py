"""Identify the drive's nonlinearity (dead zone: gain limit ``alpha``, length ``delta``)
from measured sweeps at several excitation levels.

The drive is ``o = C_nom[e + C_add[phi(e)]]``, ``phi`` the dead zone of
:class:`~sinelab.instruments.models.DeadZone`; only its free parameters are fitted, the
linear blocks stay as each sweep's own instrument table gives them.

``method = "describing-function"``: the measured response (``C = o/e``) at every point
against the describing-function prediction of the same sweep's plan
(:func:`~sinelab.identify.predict.predict_plan`, trial dead zone); residuals are the
log-magnitude and phase of ``predicted / measured`` over ``sigma = u / (sqrt 2 |H|)``,
floored at :data:`DF_SIGMA_FLOOR`. The describing function holds for a sinusoidal input;
where ``e`` carries harmonics (THD 0.1-0.2 between 20 and 100 Hz on the paper's drive) the
prediction is off by degrees and the fit is biased (simulated drive, 1/3/9 mN: ``delta``
+5.6 to +9 %, ``alpha`` +1.5 to +3 %; with ``thd_max = 0.05`` 1.2-2.4 % and 0.3-0.4 %),
beyond its intervals.

``method = "harmonic"``: exact at the nonlinearity. The periodic input ``x(theta) = dc +
sum_k Im(X_k e^{jk theta})`` is rebuilt from its measured harmonics on
:data:`GRID_SAMPLES` samples of a period, the trial dead zone applied, and the Fourier
coefficients of its output (orders 1 .. H+1 below Nyquist) compared with the measured
harmonics ``W_k`` of the nonlinearity's output, real and imaginary parts over
``u_W / sqrt 2``. Input noise smooths the dead zone the harmonics see: the model is
``E phi(x + n)``, ``n`` Gaussian of RMS ``input_noise_rms`` or else the input channel's
residual RMS at each point (without it the drive's 1 nm sensor noise biases ``delta`` by
-0.2 %). It needs, found from the instrument's record unless ``channels`` names them:

* the nonlinearity's input channel (``phi_in``, else ``e`` on the CD drive);
* its output channel (``phi_out``), used with its own uncertainty; or else a channel fixed
  by the nonlinearity's input and output alone: the controller output
  ``o = C_nom[x + C_add[w]]`` gives ``W_k = (O_k - A_k X_k) / B_k``, ``A = C_nom`` and
  ``B = C_nom C_add`` from the loop's blocks at ``k f`` (``kind = "discrete"``: exactly
  what the simulator runs). The input's noise cancels from that ``W_k``, so the propagated
  uncertainty (used for a first fit) is far too large; the fit is repeated with the one a
  recorded output would have had (:func:`_derived_sigma`) at the estimate.

What it leaves approximate: the input's harmonics the sweep did not record (the nominal
drive's ``delta`` comes out +0.15 % off with ``integration.harmonics = 4``, within 0.02 %
with 8) and the grid (kinks: error ~ ``GRID_SAMPLES^-2``).

Points are left out when unsettled or flagged (``saturated``, ``track_loss``, ...), not for
``excess_scatter`` (their uncertainty is then the block scatter). The fit is
:func:`scipy.optimize.least_squares` (trust region, bounds ``>= 0``) in coordinates scaled
by the start values; estimates, covariance and 95 % intervals from
:func:`~sinelab.identify.fit_result.estimates_from_jacobian`.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, replace
from typing import Any, Mapping, Sequence

import numpy as np

from sinelab.data.errors import ConfigError
from sinelab.data.frf import FRFDataset

from .fit_result import FitResult, estimates_from_jacobian

MODEL = "cd-drive-nonlinearity"
#: the dead zone's parameters and their units
PARAMETERS = ("alpha", "delta")
UNITS = {"alpha": "1", "delta": "m"}
METHODS = ("describing-function", "harmonic")
#: relative floor of the DF method's sigma (log-magnitude; phase in rad): 0.0087 dB, 0.057°
DF_SIGMA_FLOOR = 1e-3
#: floor of the harmonic method's sigma, relative to the point's |W_1| (round-off guard)
HARMONIC_SIGMA_FLOOR = 1e-6
#: samples of one period on which the dead zone is applied (harmonic method)
GRID_SAMPLES = 4096
#: flags that do not exclude a point (the uncertainty already reflects them)
IGNORED_FLAGS = ("excess_scatter",)


# -- the sweeps, prepared ---------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class _Sweep:
    name: str
    dataset: FRFDataset
    table: dict                      # instrument table, overrides applied
    loop: Any
    program: Any
    plan: Any                        # the sweep's plan, cut to the points measured
    responses: tuple                 # the config's ResponseSpecs
    used: np.ndarray                 # bool (n,): points that enter the fit
    n_flagged: int
    n_thd: int


class _Trial:
    """An instrument as :func:`~sinelab.identify.predict.predict_plan` sees it: the
    sweep's loop with the trial dead zone. The compiled linear blocks do not depend on
    ``alpha``, ``delta``, so this equals reopening the instrument with them."""

    def __init__(self, sweep: _Sweep, alpha: float, delta: float):
        from sinelab.instruments.loop import NonlinearElement
        from sinelab.instruments.models import DeadZone

        nle = sweep.loop.nonlinearity
        self.loop = replace(sweep.loop, nonlinearity=NonlinearElement(
            nle.input, nle.output, DeadZone(alpha, delta)))
        self.program = sweep.program


def _with_overrides(table: Mapping[str, Any], parameters: Mapping[str, Any]) -> dict:
    """The instrument table with ``parameters`` set; the dead zone's go into the
    ``nonlinearity`` table of a ``sim:loop``, at the top level otherwise."""
    out = dict(table)
    for k, v in parameters.items():
        if k in PARAMETERS and out.get("kind") == "sim:loop":
            out["nonlinearity"] = dict(out.get("nonlinearity", {}), **{k: v})
        else:
            out[k] = v
    return out


def _prepare(datasets, parameters, thd_max, method, response) -> list[_Sweep]:
    from sinelab.instruments import open_instrument
    from sinelab.instruments.models import DeadZone
    from sinelab.sweep.config import config_from_table

    from .compare import quality_flags
    from .predict import loop_of

    datasets = [datasets] if isinstance(datasets, FRFDataset) else list(datasets)
    if not datasets:
        raise ConfigError("datasets = []: give at least one measured sweep")
    if thd_max is not None and (isinstance(thd_max, bool) or not isinstance(
            thd_max, (int, float)) or not thd_max > 0):
        raise ConfigError(f"thd_max = {thd_max!r}: must be a number > 0 or None")
    sweeps = []
    for ds in datasets:
        if not isinstance(ds, FRFDataset):
            raise ConfigError(f"datasets: {type(ds).__name__} is not an FRFDataset (read "
                              "sweeps with sinelab.data.store.read_sweep)")
        raw = ds.metadata.get("config_json")
        if not raw:
            raise ConfigError(f"sweep {ds.name!r}: has no config_json; the fit rebuilds "
                              "each sweep's plan and instrument from it")
        cfg = config_from_table(json.loads(raw))
        table = _with_overrides(cfg.instrument, parameters or {})
        loop, program = loop_of(open_instrument(table))
        nle = loop.nonlinearity
        if nle is None or not isinstance(nle.nonlinearity, DeadZone):
            what = "none" if nle is None else type(nle.nonlinearity).__name__
            raise ConfigError(f"sweep {ds.name!r}: instrument.kind = {table.get('kind')!r} "
                              f"has nonlinearity {what}; fit_nonlinearity needs a dead zone "
                              "(alpha, delta)")
        plans = cfg.plans()
        plan = next((p for p in plans if p.name == ds.name), None)
        if plan is None:
            d = ds.metadata.get("direction")
            plan = next((p for p in plans if p.direction == d), plans[0])
        n = len(ds)
        if n > len(plan.points) or not np.allclose(plan.frequency_hz[:n], ds.frequency_hz,
                                                   rtol=1e-9, atol=0.0):
            raise ConfigError(f"sweep {ds.name!r}: its frequencies are not those of its "
                              "config's plan")
        plan = replace(plan, points=plan.points[:n])
        if method == "describing-function":
            ds.response(response)
            if response not in {r.name for r in cfg.responses}:
                raise ConfigError(f"response = {response!r}: not in the config of sweep "
                                  f"{ds.name!r}; responses: "
                                  + ", ".join(r.name for r in cfg.responses))
        bad = np.zeros(n, dtype=bool)
        for v in quality_flags(ds, ignore=IGNORED_FLAGS).values():
            bad |= v
        used = ~bad
        n_thd = 0
        if thd_max is not None:
            thd = np.asarray(ds.channels[_input_channel(ds, loop, program, None)].thd, float)
            with np.errstate(invalid="ignore"):
                high = ~(thd <= thd_max)
            n_thd = int(np.sum(high & used))
            used &= ~high
        sweeps.append(_Sweep(ds.name, ds, table, loop, program, plan, tuple(cfg.responses),
                             used, int(bad.sum()), n_thd))
    return sweeps


def _recorded(program, signal: str) -> list[str]:
    return [ch for ch, sig in program.record if sig == signal]


def _input_channel(ds, loop, program, name) -> str:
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


# -- the describing-function method ----------------------------------------------------


def _df_measured(sweeps, response):
    """Measured response and sigma (log-magnitude and phase alike) of the used points."""
    meas, sig = [], []
    for s in sweeps:
        r = s.dataset.response(response)
        h, u = r.value[s.used], r.uncertainty[s.used]
        with np.errstate(divide="ignore", invalid="ignore"):
            sg = u / (np.sqrt(2.0) * np.abs(h))
        meas.append(h)
        sig.append(np.where(np.isfinite(sg), np.maximum(sg, DF_SIGMA_FLOOR), np.inf))
    return meas, sig


def _df_predict(sweeps, values, response, kind) -> list[np.ndarray]:
    from .predict import predict_plan

    out = []
    for s in sweeps:
        spec = next(r for r in s.responses if r.name == response)
        pts, _ = predict_plan(_Trial(s, values["alpha"], values["delta"]), s.plan, [spec],
                              model=kind)
        out.append(np.array([p.response[response] for p in pts])[s.used])
    return out


def _df_residuals(pred, meas, sig) -> np.ndarray:
    parts = []
    for hp, hm, sg in zip(pred, meas, sig):
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = hp / hm
            parts.append(np.concatenate((np.log(np.abs(ratio)) / sg, np.angle(ratio) / sg)))
    r = np.concatenate(parts)
    return np.where(np.isfinite(r), r, 0.0)


# -- the harmonic method ---------------------------------------------------------------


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
    return _dead_zone_harmonics(x, n_k, alpha, delta, s, derivatives)


def _periodic(x_phasors, x_dc, grid: int) -> np.ndarray:
    """``dc + sum_k Im(X_k exp(j k theta))`` on ``grid`` samples of a period, (P, grid)."""
    n_p, n_k = x_phasors.shape
    theta = 2.0 * np.pi * np.arange(grid) / grid
    dc = np.broadcast_to(np.asarray(x_dc, dtype=float), (n_p,))[:, None]
    return dc + (x_phasors @ np.exp(1j * np.outer(np.arange(1, n_k + 1), theta))).imag


def _dead_zone_harmonics(x, n_k, alpha, delta, noise, derivatives):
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
class _HarmonicData:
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


def _harmonic_data(sweeps, channels, kind, noise_rms) -> list[_HarmonicData]:
    out = []
    for s in sweeps:
        ds, loop, program, u = s.dataset, s.loop, s.program, s.used
        nle = loop.nonlinearity
        in_name = _input_channel(ds, loop, program, None if channels is None else channels[0])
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
        out.append(_HarmonicData(s.name, x, _periodic(x, cin.dc[u], GRID_SAMPLES), noise,
                                 np.where(valid, w, 0.0), sg, source, **extra))
    return out


def _noise_level(rms: np.ndarray) -> np.ndarray:
    """Per point, the input channel's residual RMS (NaN: the sweep's median, or 0)."""
    ok = np.isfinite(rms)
    return np.where(ok, rms, float(np.median(rms[ok])) if np.any(ok) else 0.0)


def _derived_sigma(hd: _HarmonicData, alpha: float, delta: float) -> _HarmonicData:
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
    from .describing import _block_response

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
            m[:, idx[b.output], idx[b.input]] -= _block_response(b, program, f, kind)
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


def _harmonic_residuals(hds, values, free, scale):
    """Weighted residuals (re and im of every used order) and their Jacobian in the
    scaled coordinates."""
    parts, jacs = [], []
    for hd in hds:
        f, da, dd = _dead_zone_harmonics(hd.xt, hd.x.shape[1], values["alpha"],
                                         values["delta"], hd.noise, True)
        d = {"alpha": da, "delta": dd}
        keep = np.isfinite(hd.sigma).ravel()
        r = ((f - hd.w) / hd.sigma).ravel()[keep]
        parts.append(np.concatenate((r.real, r.imag)))
        cols = [(d[k] * sc / hd.sigma).ravel()[keep] for k, sc in zip(free, scale)]
        jacs.append(np.stack([np.concatenate((c.real, c.imag)) for c in cols], axis=1))
    return np.concatenate(parts), np.concatenate(jacs)


# -- the fit ---------------------------------------------------------------------------


def _check_arguments(free, method, kind, parameters, channels, input_noise_rms):
    free = (free,) if isinstance(free, str) else tuple(free)
    if not free:
        raise ConfigError("free = (): name at least one of 'alpha', 'delta'")
    for name in free:
        if name not in PARAMETERS:
            raise ConfigError(f"free = {free!r}: {name!r} is not a parameter of the dead "
                              "zone; allowed: 'alpha', 'delta'")
    if len(set(free)) != len(free):
        raise ConfigError(f"free = {free!r}: a parameter is named twice")
    if method not in METHODS:
        raise ConfigError(f"method = {method!r}: must be one of "
                          + ", ".join(repr(m) for m in METHODS))
    if kind not in ("discrete", "continuous"):
        raise ConfigError(f"kind = {kind!r}: must be 'discrete' or 'continuous'")
    if parameters is not None and not isinstance(parameters, Mapping):
        raise ConfigError(f"parameters = {parameters!r}: must be a mapping of instrument keys")
    if channels is not None:
        if not (isinstance(channels, (tuple, list)) and len(channels) == 2
                and all(isinstance(c, str) for c in channels)):
            raise ConfigError(f"channels = {channels!r}: must be (input channel, output "
                              "channel)")
        if method != "harmonic":
            raise ConfigError(f"channels = {channels!r}: only method = 'harmonic' uses them")
    if input_noise_rms is not None and (isinstance(input_noise_rms, bool) or not isinstance(
            input_noise_rms, (int, float)) or not 0 <= input_noise_rms < np.inf):
        raise ConfigError(f"input_noise_rms = {input_noise_rms!r}: must be a number >= 0 "
                          "(the input's unit) or None")
    return free


def _start_values(base, free, start) -> dict[str, float]:
    out = dict(base)
    if start is not None:
        if not isinstance(start, Mapping):
            raise ConfigError(f"start = {start!r}: must be a mapping of free parameter values")
        for k, v in start.items():
            if k not in free:
                raise ConfigError(f"start.{k}: not a free parameter; free: {', '.join(free)}")
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 < v < np.inf:
                raise ConfigError(f"start.{k} = {v!r}: must be a number > 0")
            out[k] = float(v)
    for k in free:
        if not out[k] > 0:
            raise ConfigError(f"start.{k} = {out[k]!r}: a free parameter must start > 0 "
                              "(give start)")
    return out


def fit_nonlinearity(datasets: Sequence[FRFDataset] | FRFDataset, *,
                     free: Sequence[str] = ("alpha", "delta"), response: str = "C",
                     method: str = "describing-function", kind: str = "discrete",
                     parameters: Mapping[str, Any] | None = None,
                     start: Mapping[str, float] | None = None,
                     thd_max: float | None = None,
                     channels: tuple[str, str] | None = None,
                     input_noise_rms: float | None = None) -> FitResult:
    """Fit the dead zone's ``alpha`` and ``delta`` to measured sweeps of the drive.

    Parameters
    ----------
    datasets : FRFDataset or sequence of them
        Measured sweeps, each with its ``config_json`` (its plan and instrument), e.g. the
        drive at 1, 3 and 9 mN.
    free : sequence of {"alpha", "delta"}
        The parameters fitted; the other keeps its value (``parameters``, else each
        sweep's instrument).
    response : str
        The response the describing-function method fits (``"C"``: ``o/e``).
    method : {"describing-function", "harmonic"}
        See the module docstring.
    kind : {"discrete", "continuous"}
        Model of the linear blocks: the simulator's exact discrete ones, or the continuous
        transfer functions (DF prediction; harmonic method from a controller channel).
    parameters : mapping, optional
        Overrides of every sweep's instrument table (any of its keys).
    start : mapping, optional
        Start values of the free parameters; default ``parameters``, else the first
        sweep's instrument (for a simulated sweep that is the truth: give a start).
    thd_max : float, optional
        Leave out points whose nonlinearity-input THD exceeds it (or is unknown).
    channels : (str, str), optional
        Harmonic method: the nonlinearity's input channel and its output channel, or a
        controller channel such as ``"o"``; default from the instrument's record, the
        recorded output (``phi_out``) first.
    input_noise_rms : float, optional
        Harmonic method: RMS of the random part of the nonlinearity's input, whose
        smoothing of the dead zone the model includes; default at each point the input
        channel's residual RMS; 0 for none.

    Returns
    -------
    FitResult
        ``model = "cd-drive-nonlinearity"``; ``info`` holds the method, the start values,
        the points used, flagged and above ``thd_max`` per sweep, the harmonic method's
        input noise (median per sweep), the optimiser's status and ``runtime_s``.
    """
    from scipy.optimize import least_squares

    t0 = time.perf_counter()
    free = _check_arguments(free, method, kind, parameters, channels, input_noise_rms)
    sweeps = _prepare(datasets, parameters, thd_max, method, response)
    nl = sweeps[0].loop.nonlinearity.nonlinearity
    base = {"alpha": float(nl.alpha), "delta": float(nl.delta)}
    x_start = _start_values(base, free, start)
    if sum(int(s.used.sum()) for s in sweeps) == 0:
        raise ConfigError("datasets: no point is left to fit (all flagged or above thd_max)")
    scale = np.array([x_start[k] for k in free])

    def values_of(z):
        return dict(x_start, **{k: float(zi * si) for k, zi, si in zip(free, z, scale)})

    lsq = dict(bounds=(np.zeros(len(free)), np.full(len(free), np.inf)), method="trf",
               xtol=1e-10, ftol=1e-10, gtol=1e-10, max_nfev=200)
    z0 = np.ones(len(free))
    info: dict[str, Any] = {}
    if method == "describing-function":
        meas, sig = _df_measured(sweeps, response)
        res = least_squares(lambda z: _df_residuals(
            _df_predict(sweeps, values_of(z), response, kind), meas, sig), z0,
            diff_step=1e-6, **lsq)
        pred = _df_predict(sweeps, values_of(res.x), response, kind)
        ratio = np.concatenate([hp / hm for hp, hm in zip(pred, meas)])
        responses = (response,)
        info["source"] = f"{response} against its DF prediction ({kind} blocks)"
    else:
        hds = _harmonic_data(sweeps, channels, kind, input_noise_rms)

        def run(hds, z_init):
            memo: dict[bytes, tuple] = {}

            def both(z):      # residuals and Jacobian from one evaluation
                key = np.asarray(z, float).tobytes()
                if key not in memo:
                    memo.clear()
                    memo[key] = _harmonic_residuals(hds, values_of(z), free, scale)
                return memo[key]

            return least_squares(lambda z: both(z)[0], z_init, jac=lambda z: both(z)[1], **lsq)

        # a derived w starts with its propagated (start-independent) uncertainty, then
        # refits twice with the uncertainty at the estimate
        res = run(hds, z0)
        for _ in range(2 if any(hd.derived for hd in hds) else 0):
            v = values_of(res.x)
            hds = [_derived_sigma(hd, v["alpha"], v["delta"]) for hd in hds]
            res = run(hds, res.x)
        v = values_of(res.x)
        ratio = []                  # fundamental of w, model / measured, well above noise
        for hd in hds:
            f1 = _dead_zone_harmonics(hd.xt, 1, v["alpha"], v["delta"], hd.noise, False)[:, 0]
            big = np.abs(hd.w[:, 0]) > 10.0 * hd.sigma[:, 0]
            ratio.append(f1[big] / hd.w[big, 0])
        ratio = np.concatenate(ratio)
        responses = tuple(dict.fromkeys(hd.source for hd in hds))
        info["source"] = "; ".join(responses)
        info["input_noise_rms"] = {hd.name: float(np.median(hd.noise)) if hd.noise.size
                                   else 0.0 for hd in hds}
    r = res.fun
    cost = float(np.sum(r ** 2))
    est, cov, dof = estimates_from_jacobian(free, UNITS, res.x, res.jac, cost, r.size, scale)
    ratio = ratio[np.isfinite(ratio) & (ratio != 0)]
    rms_db = rms_deg = float("nan")
    if ratio.size:
        rms_db = float(np.sqrt(np.mean((20 * np.log10(np.abs(ratio))) ** 2)))
        rms_deg = float(np.sqrt(np.mean(np.degrees(np.angle(ratio)) ** 2)))
    info.update({
        "method": method, "kind": kind, "start": {k: x_start[k] for k in free},
        "nfev": int(res.nfev), "status": int(res.status), "message": str(res.message),
        "success": bool(res.success), "thd_max": thd_max,
        "points_used": {s.name: int(s.used.sum()) for s in sweeps},
        "points_flagged": {s.name: s.n_flagged for s in sweeps},
        "points_above_thd": {s.name: s.n_thd for s in sweeps},
        "runtime_s": time.perf_counter() - t0,
    })
    return FitResult(model=MODEL, estimates=est,
                     fixed={k: base[k] for k in PARAMETERS if k not in free},
                     covariance=cov, cost=cost, n_residuals=int(r.size), dof=dof,
                     residual_rms_db=rms_db, residual_rms_deg=rms_deg, responses=responses,
                     sweeps=tuple(s.name for s in sweeps), info=info)
