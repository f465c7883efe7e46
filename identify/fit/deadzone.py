"""Identify the drive's nonlinearity (dead zone: gain limit ``alpha``, length ``delta``)
from measured sweeps at several excitation levels.

The drive is ``o = C_nom[e + C_add[phi(e)]]``, ``phi`` the dead zone of
:class:`~sinelab.instruments.models.DeadZone`; only its free parameters are fitted, the
linear blocks stay as each sweep's own instrument table gives them.

``method = "describing-function"``: the measured response (``C = o/e``) at every point
against the describing-function prediction of the same sweep's plan
(:func:`~sinelab.identify.df.predict.predict_plan`, trial dead zone); residuals are the
log-magnitude and phase of ``predicted / measured`` over ``sigma = u / (sqrt 2 |H|)``,
floored at :data:`DF_SIGMA_FLOOR`. The describing function holds for a sinusoidal input;
where ``e`` carries harmonics (THD 0.1-0.2 between 20 and 100 Hz on the paper's drive) the
prediction is off by degrees and the fit is biased (simulated drive, 1/3/9 mN: ``delta``
+5.6 to +9 %, ``alpha`` +1.5 to +3 %; with ``thd_max = 0.05`` 1.2-2.4 % and 0.3-0.4 %),
beyond its intervals.

``method = "harmonic"``: exact at the nonlinearity. The periodic input ``x(theta) = dc +
sum_k Im(X_k e^{jk theta})`` is rebuilt from its measured harmonics on
:data:`~sinelab.identify.fit.deadzone_harmonic.GRID_SAMPLES` samples of a period, the trial
dead zone applied, and the Fourier coefficients of its output (orders 1 .. H+1 below
Nyquist) compared with the measured harmonics ``W_k`` of the nonlinearity's output, real
and imaginary parts over ``u_W / sqrt 2``. Input noise smooths the dead zone the
harmonics see: the model is ``E phi(x + n)``, ``n`` Gaussian of RMS ``input_noise_rms`` or
else the input channel's residual RMS at each point (without it the drive's 1 nm sensor
noise biases ``delta`` by -0.2 %). It needs, found from the instrument's record unless
``channels`` names them:

* the nonlinearity's input channel (``phi_in``, else ``e`` on the CD drive);
* its output channel (``phi_out``), used with its own uncertainty; or else a channel fixed
  by the nonlinearity's input and output alone: the controller output
  ``o = C_nom[x + C_add[w]]`` gives ``W_k = (O_k - A_k X_k) / B_k``, ``A = C_nom`` and
  ``B = C_nom C_add`` from the loop's blocks at ``k f`` (``kind = "discrete"``: exactly
  what the simulator runs). The input's noise cancels from that ``W_k``, so the propagated
  uncertainty (used for a first fit) is far too large; the fit is repeated with the one a
  recorded output would have had
  (:func:`~sinelab.identify.fit.deadzone_harmonic.derived_sigma`) at the estimate.

What it leaves approximate: the input's harmonics the sweep did not record (the nominal
drive's ``delta`` comes out +0.15 % off with ``integration.harmonics = 4``, within 0.02 %
with 8) and the grid (kinks: error ~ ``GRID_SAMPLES^-2``).

Points are left out when unsettled or flagged (``saturated``, ``track_loss``, ...), not for
``excess_scatter`` (their uncertainty is then the block scatter). The fit is
:func:`scipy.optimize.least_squares` (trust region, bounds ``>= 0``) in coordinates scaled
by the start values; estimates, covariance and 95 % intervals from
:func:`~sinelab.identify.fit.result.estimates_from_jacobian`.

Each sweep is rebuilt from what its file holds: the instrument and the responses from its
stored config (the sweep's ``config_json``), the points (their frequencies, amplitudes and
order) from the measurement itself.

The harmonic method's machinery (the dead zone's harmonics, the measured harmonics, their
residuals) is :mod:`sinelab.identify.fit.deadzone_harmonic`'s; this module holds the
sweeps' preparation, the describing-function method and the driver
:func:`fit_nonlinearity`.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, replace
from types import SimpleNamespace
from typing import Any, Mapping, Sequence

import numpy as np

from sinelab.data.errors import ConfigError
from sinelab.data.frf import FRFDataset, parse_responses
from sinelab.instruments.base import require_loop

from sinelab.identify.df.describing import check_linear_model
from sinelab.identify.fit.deadzone_harmonic import (dead_zone_harmonics, derived_sigma,
                                                    harmonic_data, harmonic_residuals,
                                                    input_channel)
from sinelab.identify.fit.result import FitResult, estimates_from_jacobian

MODEL = "cd-drive-nonlinearity"
#: the dead zone's parameters and their units
PARAMETERS = ("alpha", "delta")
UNITS = {"alpha": "1", "delta": "m"}
METHODS = ("describing-function", "harmonic")
#: relative floor of the DF method's sigma (log-magnitude; phase in rad): 0.0087 dB, 0.057°
DF_SIGMA_FLOOR = 1e-3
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
    plan: Any                        # the measured points, as a plan (_measured_plan)
    responses: tuple                 # the config's ResponseSpecs
    used: np.ndarray                 # bool (n,): points that enter the fit
    n_flagged: int
    n_thd: int


class _Trial:
    """An instrument as :func:`~sinelab.identify.df.predict.predict_plan` sees it: the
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


def _stored_config(ds: FRFDataset) -> Mapping[str, Any]:
    """The sweep's config as its file stores it (``config_json``), parsed."""
    raw = ds.metadata.get("config_json")
    if not raw:
        raise ConfigError(f"sweep {ds.name!r}: has no config_json; the fit rebuilds "
                          "each sweep's instrument and responses from it")
    try:
        config = json.loads(raw)
    except ValueError:
        raise ConfigError(f"sweep {ds.name!r}: its config_json is not JSON") from None
    if not isinstance(config, Mapping) or not isinstance(config.get("instrument"), Mapping):
        raise ConfigError(f"sweep {ds.name!r}: its config_json has no [instrument] table")
    return config


def _measured_plan(ds: FRFDataset, config: Mapping[str, Any]) -> SimpleNamespace:
    """What :func:`~sinelab.identify.df.predict.predict_plan` needs of a plan, from the
    measured points themselves (frequencies, amplitudes, measuring order), so a partial
    sweep is fitted at the points it has."""
    excitation = config.get("excitation")
    channel = ds.metadata.get("excitation_channel") or (
        excitation.get("channel", "") if isinstance(excitation, Mapping) else "")
    return SimpleNamespace(
        name=ds.name, frequency_hz=np.asarray(ds.frequency_hz, dtype=float),
        amplitude=np.asarray(ds.amplitude, dtype=float), excitation_channel=str(channel),
        integration=SimpleNamespace(harmonics=max(int(np.size(ds.harmonics)) - 1, 0)))


def _prepare(datasets, parameters, thd_max, method, response) -> list[_Sweep]:
    from sinelab.instruments import open_instrument
    from sinelab.instruments.models import DeadZone

    from sinelab.identify.compare import quality_flags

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
        config = _stored_config(ds)
        table = _with_overrides(config["instrument"], parameters or {})
        loop, program = require_loop(open_instrument(table))
        nle = loop.nonlinearity
        if nle is None or not isinstance(nle.nonlinearity, DeadZone):
            what = "none" if nle is None else type(nle.nonlinearity).__name__
            raise ConfigError(f"sweep {ds.name!r}: instrument.kind = {table.get('kind')!r} "
                              f"has nonlinearity {what}; fit_nonlinearity needs a dead zone "
                              "(alpha, delta)")
        responses = parse_responses(config.get("responses", {}))
        plan = _measured_plan(ds, config)
        n = len(ds)
        if method == "describing-function":
            ds.response(response)
            if response not in {r.name for r in responses}:
                raise ConfigError(f"response = {response!r}: not in the config of sweep "
                                  f"{ds.name!r}; responses: "
                                  + ", ".join(r.name for r in responses))
        bad = np.zeros(n, dtype=bool)
        for v in quality_flags(ds, ignore=IGNORED_FLAGS).values():
            bad |= v
        used = ~bad
        n_thd = 0
        if thd_max is not None:
            thd = np.asarray(ds.channels[input_channel(ds, loop, program, None)].thd, float)
            with np.errstate(invalid="ignore"):
                high = ~(thd <= thd_max)
            n_thd = int(np.sum(high & used))
            used &= ~high
        sweeps.append(_Sweep(ds.name, ds, table, loop, program, plan, tuple(responses),
                             used, int(bad.sum()), n_thd))
    return sweeps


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
    from sinelab.identify.df.predict import predict_plan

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
    check_linear_model(kind, "kind")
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
                              "(give start; on the command line --start NAME=VALUE)")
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
        hds = harmonic_data(sweeps, channels, kind, input_noise_rms)

        def run(hds, z_init):
            memo: dict[bytes, tuple] = {}

            def both(z):      # residuals and Jacobian from one evaluation
                key = np.asarray(z, float).tobytes()
                if key not in memo:
                    memo.clear()
                    memo[key] = harmonic_residuals(hds, values_of(z), free, scale)
                return memo[key]

            return least_squares(lambda z: both(z)[0], z_init, jac=lambda z: both(z)[1], **lsq)

        # a derived w starts with its propagated (start-independent) uncertainty, then
        # refits twice with the uncertainty at the estimate
        res = run(hds, z0)
        for _ in range(2 if any(hd.derived for hd in hds) else 0):
            v = values_of(res.x)
            hds = [derived_sigma(hd, v["alpha"], v["delta"]) for hd in hds]
            res = run(hds, res.x)
        v = values_of(res.x)
        ratio = []                  # fundamental of w, model / measured, well above noise
        for hd in hds:
            f1 = dead_zone_harmonics(hd.xt, 1, v["alpha"], v["delta"], hd.noise, False)[:, 0]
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
