"""Dropout levels of the CD drive: predicted (eqs. 14-15) and searched in the time domain.

The **dropout level** at a frequency is the largest sinusoidal force amplitude ``î`` (N) at
the process input at which the drive keeps track. Two limits end it: the radial error
passes ``e_max`` (track loss) or the controller output reaches ``o_sat`` (saturation; the
drive then loses track soon after).

**Prediction** (:func:`predicted_dropout`), with the loop's blocks ``P``, ``C_nom``,
``C_add`` (continuous model, or the simulator's exact discrete blocks) and a
describing-function gain ``D``::

    C(jw; D)  = C_nom (1 + D C_add)                controller        [N/m]
    PS(jw; D) = -P / (1 + P C(jw; D))              process sensitivity [m/N]
    i_track   = e_max / |PS(jw; D(e_max))|          eq. (14)
    o_hat     = |C(jw; D(e_max))| e_max             eq. (15), must stay <= o_sat

If ``o_hat <= o_sat`` the limit is ``"track"`` and ``i_drop = i_track``. Otherwise the
output saturates first (``"saturation"``) at ``i_drop = i_sat < i_track``:

* ``saturation = "simple"``: ``i_sat = o_sat / |C PS|`` at ``D(e_max)`` (error amplitude
  taken as ``e_max``);
* ``saturation = "balance"`` (default): the amplitude balance of the describing function,
  the smallest error amplitude ``ê <= e_max`` with ``|C(jw; D(ê))| ê = o_sat``, and then
  ``i_sat = ê / |PS(jw; D(ê))|``. Identical to "simple" for a constant gain (the linear
  limits); for the dead zone ``D(ê) < D(e_max)`` there.

Three gain settings are predicted: ``nominal`` (the dead zone's ``D(e_max)``),
``low_gain`` (``D = 0``, the linear low-gain limit alpha = 0) and ``high_gain``
(``D = alpha``, the high-gain limit). Their ratio is the paper's dropout improvement.

**Search** (:func:`search_dropout`, from :mod:`sinelab.identify.df.dropout_search`): a
bisection on ``î`` per frequency, each trial simulated from rest (ramp-in, then steady
periods checked for the flags ``track_loss`` and ``saturated``), to a relative bracket
width ``rtol``; it reports which limit fired first.

A config (:func:`load_dropout_config`, every key checked) runs both and the linear
limits; :func:`run_dropout` returns a :class:`sinelab.data.dropout_store.DropoutDataset`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

from sinelab.data.dropout_store import DropoutDataset, DropoutLevels
from sinelab.data.errors import ConfigError
from sinelab.data.validate import Section, check_name, parse_toml, read_toml

from sinelab.instruments.base import MAX_FREQUENCY_RATIO
from sinelab.identify.df.dropout_search import (FLAG_LIMITS, DropoutSearch, TrialEvent,
                             frequencies, search_dropout)

__all__ = ["DropoutConfig", "DropoutPrediction", "DropoutSearch", "FLAG_LIMITS",
           "PredictedLevels", "TrialEvent", "dropout_config_from_table",
           "load_dropout_config", "parse_dropout_config", "predicted_dropout", "run_dropout",
           "search_dropout"]

MODEL_KINDS = ("continuous", "discrete")
SATURATION = ("balance", "simple")


# -- prediction ------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class PredictedLevels:
    """Predicted dropout of one gain setting; arrays have shape (n,), forces in N.

    Attributes
    ----------
    gain : ndarray
        Describing-function gain ``D(e_max)`` (1).
    i_track : ndarray
        ``e_max / |PS|``, eq. (14).
    o_hat : ndarray
        ``|C| e_max``, eq. (15).
    i_sat : ndarray
        Force amplitude at which the output reaches ``o_sat`` (see the module docstring).
    i_drop : ndarray
        Achievable amplitude: ``i_track`` where ``o_hat <= o_sat``, else ``i_sat``.
    limit : tuple of str
        ``"track"`` or ``"saturation"``.
    """

    gain: np.ndarray
    i_track: np.ndarray
    o_hat: np.ndarray
    i_sat: np.ndarray
    i_drop: np.ndarray
    limit: tuple[str, ...]

    def __post_init__(self) -> None:
        n = len(self.limit)
        for key in ("gain", "i_track", "o_hat", "i_sat", "i_drop"):
            a = np.array(getattr(self, key), dtype=float)
            if a.shape != (n,):
                raise ConfigError(f"{key}: shape {a.shape}, expected ({n},)")
            a.setflags(write=False)
            object.__setattr__(self, key, a)
        object.__setattr__(self, "limit", tuple(self.limit))


@dataclass(frozen=True, eq=False)
class DropoutPrediction:
    """Eqs. (14)-(15) at every frequency for the nominal drive and its linear limits.

    ``i_drop``, ``i_track``, ``o_hat``, ``i_sat`` and ``limit`` are the nominal drive's.
    """

    frequency_hz: np.ndarray
    model_kind: str
    saturation: str
    e_max_m: float
    o_sat_n: float
    nominal: PredictedLevels
    low_gain: PredictedLevels
    high_gain: PredictedLevels

    def __post_init__(self) -> None:
        f = frequencies(self.frequency_hz)
        f.setflags(write=False)
        object.__setattr__(self, "frequency_hz", f)
        for key in ("nominal", "low_gain", "high_gain"):
            if len(getattr(self, key).limit) != f.size:
                raise ConfigError(f"{key}: levels for {len(getattr(self, key).limit)} "
                                  f"frequencies, expected {f.size}")

    i_drop = property(lambda self: self.nominal.i_drop)
    i_track = property(lambda self: self.nominal.i_track)
    o_hat = property(lambda self: self.nominal.o_hat)
    i_sat = property(lambda self: self.nominal.i_sat)
    limit = property(lambda self: self.nominal.limit)

    def improvement(self, of: str = "nominal", *, track_only: bool = False) -> np.ndarray:
        """``i_drop(of) / i_drop(low_gain)``; ``track_only`` compares eq. (14) alone."""
        key = "i_track" if track_only else "i_drop"
        return getattr(getattr(self, of), key) / getattr(self.low_gain, key)


def _blocks(model, f: np.ndarray, model_kind: str, instrument):
    if model_kind == "continuous":
        return (model.plant().freqresp(f), model.c_nom().freqresp(f),
                model.c_add().freqresp(f))
    fs = float(model.sample_rate_hz)
    if np.any(f >= fs / 2):
        raise ConfigError(f"frequency_hz = {float(f.max())!r}: the discrete model needs "
                          f"frequencies below half the sample rate ({fs / 2:g} Hz)")
    disc = (instrument.program.discrete if instrument is not None
            else model.loop().compile(fs).discrete)
    return (disc["P"].freqresp(f), disc["C_nom"].freqresp(f), disc["C_add"].freqresp(f))


def _balance(cn, ca, df, e_max: float, o_sat: float) -> tuple[float, float]:
    """Smallest ``a <= e_max`` with ``a |C_nom (1 + D(a) C_add)| = o_sat``, and ``D(a)``."""
    from scipy.optimize import brentq

    def h(a):
        return a * abs(cn * (1.0 + df(a) * ca)) - o_sat

    grid = np.geomspace(e_max * 1e-6, e_max, 241)
    d = df(grid)
    vals = grid * np.abs(cn * (1.0 + d * ca)) - o_sat
    up = np.nonzero((vals[:-1] < 0) & (vals[1:] >= 0))[0]
    if up.size == 0:  # saturates at any amplitude of the grid: take its bottom
        return float(grid[0]), float(d[0])
    k = int(up[0])
    a = brentq(h, grid[k], grid[k + 1], xtol=e_max * 1e-12, rtol=1e-12)
    return float(a), float(df(a))


def _levels(P, cn, ca, df, e_max: float, o_sat: float, saturation: str) -> PredictedLevels:
    gain = np.full(P.shape, float(df(e_max)))
    C = cn * (1.0 + gain * ca)
    PS = -P / (1.0 + P * C)
    i_track = e_max / np.abs(PS)
    o_hat = np.abs(C) * e_max
    i_sat = o_sat / np.abs(C * PS)
    limit = []
    for k in range(P.size):
        if o_hat[k] <= o_sat:
            limit.append("track")
            continue
        limit.append("saturation")
        if saturation == "balance":
            a, d = _balance(cn[k], ca[k], df, e_max, o_sat)
            ck = cn[k] * (1.0 + d * ca[k])
            i_sat[k] = a / abs(P[k] / (1.0 + P[k] * ck))
    sat = np.array([x == "saturation" for x in limit])
    return PredictedLevels(gain=gain, i_track=i_track, o_hat=o_hat, i_sat=i_sat,
                           i_drop=np.where(sat, i_sat, i_track), limit=tuple(limit))


def predicted_dropout(model, frequency_hz, *, model_kind: str = "continuous",
                      instrument=None, saturation: str = "balance") -> DropoutPrediction:
    """Predicted dropout levels, eqs. (14)-(15), for the drive and its linear limits.

    Parameters
    ----------
    model : CDDriveModel
        The drive (``plant``, ``c_nom``, ``c_add``, ``nonlinearity``, ``p`` with
        ``e_max``, ``o_sat``, ``alpha``).
    frequency_hz : float or array_like
        Frequencies, Hz (> 0).
    model_kind : {"continuous", "discrete"}
        The continuous model (the paper's way) or the simulator's exact discrete blocks
        (``instrument.program.discrete`` when ``instrument`` is given, else compiled from
        ``model.loop()``); then the linear limits are exact for the simulated drive.
    instrument : CDDrive, optional
        The simulated drive whose discrete blocks to use.
    saturation : {"balance", "simple"}
        How the saturation-limited level is found (see the module docstring).

    Returns
    -------
    DropoutPrediction
    """
    if model_kind not in MODEL_KINDS:
        raise ConfigError(f"model_kind = {model_kind!r}: must be one of "
                          + ", ".join(repr(k) for k in MODEL_KINDS))
    if saturation not in SATURATION:
        raise ConfigError(f"saturation = {saturation!r}: must be one of "
                          + ", ".join(repr(k) for k in SATURATION))
    f = frequencies(frequency_hz)
    P, cn, ca = _blocks(model, f, model_kind, instrument)
    e_max, o_sat, alpha = (float(model.p[k]) for k in ("e_max", "o_sat", "alpha"))
    dz = model.nonlinearity()

    def df_nominal(a):
        return np.real(dz.describing_function(a))

    def const(g):
        return lambda a: np.full(np.shape(a), g) if np.ndim(a) else g

    args = (P, cn, ca)
    return DropoutPrediction(
        frequency_hz=f, model_kind=model_kind, saturation=saturation, e_max_m=e_max,
        o_sat_n=o_sat,
        nominal=_levels(*args, df_nominal, e_max, o_sat, saturation),
        low_gain=_levels(*args, const(0.0), e_max, o_sat, saturation),
        high_gain=_levels(*args, const(alpha), e_max, o_sat, saturation))


# -- configuration ---------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class DropoutConfig:
    """A validated dropout config (see :func:`dropout_config_from_table`)."""

    name: str
    instrument: dict
    frequency_hz: np.ndarray
    periods: int = 20
    ramp_periods: float = 10.0
    rtol: float = 1e-2
    model_kind: str = "continuous"
    saturation: str = "balance"
    compare_linear: bool = False
    description: str = ""
    source: str = ""
    path: Path | None = None
    raw: dict = field(default_factory=dict)

    def variant_instrument(self, variant: str) -> dict:
        """The ``[instrument]`` table of a gain setting: ``low_gain`` sets alpha = 0,
        ``high_gain`` delta = 0 (gain alpha everywhere)."""
        inst = dict(self.instrument)
        if variant == "low_gain":
            inst["alpha"] = 0.0
        elif variant == "high_gain":
            inst["delta"] = 0.0
        return inst


def _grid(sec: Section) -> np.ndarray:
    keys = ("start_hz", "stop_hz", "points")
    if sec.has("list_hz"):
        given = [k for k in keys if sec.has(k)]
        if given:
            raise ConfigError(f"dropout.{given[0]} = {sec.raw(given[0])!r}: give either list_hz "
                              "or start_hz/stop_hz/points, not both")
        f = np.array(sec.numbers("list_hz", unit="Hz", gt=0))
        if f.size > 1 and not np.all(np.diff(f) > 0):
            raise ConfigError(f"dropout.list_hz = {f.tolist()!r}: must be strictly increasing "
                              "(Hz)")
        return f
    for k in keys:
        if not sec.has(k):
            raise ConfigError(f"dropout.{k} is missing: give start_hz, stop_hz and points, or "
                              "list_hz")
    start = sec.number("start_hz", unit="Hz", gt=0)
    stop = sec.number("stop_hz", unit="Hz", gt=start)
    points = sec.number("points", integer=True, ge=2, le=10_000)
    return np.geomspace(start, stop, points)


def dropout_config_from_table(table: Mapping[str, Any], *, source: str = "",
                              path: Path | None = None) -> DropoutConfig:
    """Validate a dropout config given as nested mappings (as parsed from TOML)::

        name = "cd-dropout"                 # letters, digits, _ . -
        description = "..."                 # optional
        [instrument]                        # kind = "sim:cd-drive" and its overrides
        [dropout]
        start_hz, stop_hz, points           # log-spaced, Hz | list_hz = [...]
        periods = 20                        # steady periods per trial (integer >= 1)
        ramp_periods = 10                   # raised-cosine ramp-in (>= 0)
        rtol = 0.01                         # relative bracket width (1e-6 .. 0.5)
        model = "continuous"                # prediction: "continuous" | "discrete"
        saturation = "balance"              # "balance" | "simple"
        compare_linear = false              # also search alpha = 0 and delta = 0
    """
    top = Section(table, "")
    name = top.string("name")
    check_name(name)
    description = top.string("description", "")
    inst = top.raw("instrument")
    if not isinstance(inst, Mapping):
        raise ConfigError(f"[instrument] must be a table, got {inst!r}")
    if inst.get("kind") != "sim:cd-drive":
        raise ConfigError(f"instrument.kind = {inst.get('kind')!r}: a dropout study needs "
                          "'sim:cd-drive' (its model gives the predictions)")
    sec = Section(top.raw("dropout"), "dropout")
    freqs = _grid(sec)
    periods = sec.number("periods", 20, integer=True, ge=1, le=100_000)
    ramp = float(sec.number("ramp_periods", 10.0, unit="periods", ge=0, le=100_000))
    rtol = float(sec.number("rtol", 1e-2, ge=1e-6, le=0.5))
    model_kind = sec.string("model", "continuous", choices=MODEL_KINDS)
    saturation = sec.string("saturation", "balance", choices=SATURATION)
    compare = sec.boolean("compare_linear", False)
    sec.finish()
    top.finish()
    from sinelab.instruments.registry import open_instrument

    with open_instrument(dict(inst)) as opened:  # checks every instrument key
        fs = float(opened.sample_rate_hz)
    top_f = MAX_FREQUENCY_RATIO * fs
    if freqs.max() > top_f:
        what = ("dropout.list_hz contains" if sec.has("list_hz") else "dropout.stop_hz =")
        raise ConfigError(f"{what} {float(freqs.max())!r}: must be <= {top_f:g} Hz "
                          f"({MAX_FREQUENCY_RATIO:g} x the sample rate {fs:g} Hz)")
    return DropoutConfig(name=name, instrument=dict(inst), frequency_hz=freqs,
                         periods=int(periods), ramp_periods=ramp, rtol=rtol,
                         model_kind=model_kind, saturation=saturation,
                         compare_linear=compare, description=description, source=source,
                         path=path, raw=dict(table))


def load_dropout_config(path) -> DropoutConfig:
    """Read and validate a TOML dropout config (errors name the key and value)."""
    table, text = read_toml(path)
    return dropout_config_from_table(table, source=text, path=Path(path))


def parse_dropout_config(text: str, *, path: Path | None = None) -> DropoutConfig:
    return dropout_config_from_table(parse_toml(text, path), source=text, path=path)


# -- running a study -------------------------------------------------------------------

def _as_levels(pred: PredictedLevels, found: DropoutSearch | None) -> DropoutLevels:
    kw = dict(i_drop_predicted=pred.i_drop, i_track_predicted=pred.i_track,
              i_sat_predicted=pred.i_sat, o_hat_predicted=pred.o_hat,
              gain_predicted=pred.gain, limit_predicted=pred.limit)
    if found is not None:
        kw.update(i_drop_measured=found.i_drop, i_drop_measured_lo=found.i_lo,
                  i_drop_measured_hi=found.i_hi, limit_measured=found.limit,
                  trials=found.trials)
    return DropoutLevels(**kw)


def run_dropout(config: DropoutConfig, *,
                progress: Callable[[TrialEvent], None] | None = None) -> DropoutDataset:
    """Predict and search the dropout levels of a config; the linear limits are always
    predicted, and searched too when ``compare_linear``.

    Returns
    -------
    DropoutDataset
        Ready for :func:`sinelab.data.dropout_store.write_dropout`.
    """
    from sinelab.data.store import software_version, utc_now
    from sinelab.instruments.registry import open_instrument

    f = config.frequency_hz
    variants = ("nominal", "low_gain", "high_gain") if config.compare_linear else ("nominal",)
    found: dict[str, DropoutSearch] = {}
    description = None
    pred = None
    for variant in variants:
        with open_instrument(config.variant_instrument(variant)) as inst:
            if variant == "nominal":
                description = inst.describe()
                pred = predicted_dropout(inst.model, f, model_kind=config.model_kind,
                                         instrument=inst, saturation=config.saturation)

            def tagged(ev, variant=variant):
                if progress is not None:
                    progress(TrialEvent(ev.index, ev.frequency_hz, ev.amplitude, ev.fired,
                                        ev.trials, ev.finished, variant))

            found[variant] = search_dropout(inst, f, periods=config.periods,
                                            ramp_periods=config.ramp_periods,
                                            rtol=config.rtol, progress=tagged)
    levels = {v: _as_levels(getattr(pred, v), found.get(v))
              for v in ("nominal", "low_gain", "high_gain")}
    metadata = {
        "description": config.description,
        "config_toml": config.source,
        "config": config.raw,
        "instrument": description,
        "model_kind": config.model_kind,
        "saturation": config.saturation,
        "e_max_m": pred.e_max_m,
        "o_sat_n": pred.o_sat_n,
        "periods": config.periods,
        "ramp_periods": config.ramp_periods,
        "rtol": config.rtol,
        "compare_linear": config.compare_linear,
        "software_version": software_version(),
        "created_utc": utc_now(),
    }
    json.dumps(metadata, default=str)  # provenance must serialise
    return DropoutDataset(name=config.name, frequency_hz=f, levels=levels, metadata=metadata)
