"""The time-domain dropout search: bisection on the force amplitude of a simulated loop.

At each frequency a bisection on the amplitude ``î`` in log scale. Each trial simulates
from rest (``reset()``) a raised-cosine ramp-in over ``ramp_periods`` periods and then
``periods`` periods at ``î``, and checks the instrument's flags ``track_loss`` (|e| >
e_max) and ``saturated`` (the output clipped) over those steady periods only; it stops at
the first block where one fires, and when both fire in one block the recorded signals tell
which came first. The bracket ``[lo, hi]`` (``lo`` keeps track, ``hi`` does not) shrinks
until ``hi/lo - 1 < rtol``; the reported level is ``sqrt(lo hi)``, within ``rtol/2`` of the
boundary the simulation draws -- if it is unique: a loop with a jump phenomenon can have
more than one, and the bisection then finds one of them.

The first guesses are the predicted levels
(:func:`sinelab.identify.df.dropout_prediction.predicted_dropout`); a study runs both
(:func:`sinelab.identify.df.dropout.run_dropout`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Mapping

import numpy as np

from sinelab.data.errors import ConfigError, SinelabError
from sinelab.data.validate import check_number
from sinelab.instruments.base import MAX_FREQUENCY_RATIO

from sinelab.identify.df.dropout_prediction import frequencies, predicted_dropout

#: instrument flag -> dropout limit it stands for
FLAG_LIMITS = {"track_loss": "track", "saturated": "saturation"}
#: widening factor and most widening steps when a bracket end is on the wrong side
WIDEN = 4.0
MAX_WIDEN = 15
#: samples per run() call in the steady part (at least one period)
CHUNK_SAMPLES = 8192


@dataclass(frozen=True)
class TrialEvent:
    """What ``progress`` receives after every simulated trial.

    ``fired`` is the limit that fired (None: the drive kept track); ``finished`` is True
    for the last trial of a frequency; ``variant`` is set by :func:`run_dropout`.
    """

    index: int
    frequency_hz: float
    amplitude: float
    fired: str | None
    trials: int
    finished: bool
    variant: str = ""


@dataclass(frozen=True, eq=False)
class DropoutSearch:
    """Time-domain dropout levels; arrays have shape (n,), forces in the output's unit.

    Attributes
    ----------
    frequency_hz : ndarray
    i_drop : ndarray
        ``sqrt(i_lo i_hi)`` (NaN where no bracket was found).
    i_lo, i_hi : ndarray
        Largest amplitude tried that kept track, smallest that did not (NaN: none).
    limit : tuple of str
        What fired first at ``i_hi``: ``"track"``, ``"saturation"``, or ``"none"``.
    trials : ndarray of int
        Simulations run per frequency.
    periods, ramp_periods, rtol
        The search settings.
    """

    frequency_hz: np.ndarray
    i_drop: np.ndarray
    i_lo: np.ndarray
    i_hi: np.ndarray
    limit: tuple[str, ...]
    trials: np.ndarray
    periods: int
    ramp_periods: float
    rtol: float


def _output(inst, channel):
    outputs = [c.name for c in inst.outputs]
    if channel is None:
        if len(outputs) != 1:
            raise ConfigError(f"channel is missing: {inst.kind} has outputs "
                              f"{', '.join(outputs)}; name the one to drive")
        channel = outputs[0]
    if channel not in outputs:
        raise ConfigError(f"channel = {channel!r}: {inst.kind} can drive only "
                          + ", ".join(outputs))
    return channel, next(c for c in inst.outputs if c.name == channel).full_scale


def _thresholds(inst) -> dict[str, tuple[str, float]]:
    """flag -> (recorded channel, threshold) for telling which limit fired first."""
    loop, program = getattr(inst, "loop", None), getattr(inst, "program", None)
    if loop is None or program is None:
        return {}
    channel_of = {}
    for ch, sig in program.record:
        channel_of.setdefault(sig, ch)
    out = {}
    for a in loop.alarms:
        if a.signal in channel_of:
            out[a.flag] = (channel_of[a.signal], float(a.threshold))
    for lim in loop.limits:
        if lim.signal in channel_of:
            # a clipped sample is recorded at the limit itself
            out[lim.flag] = (channel_of[lim.signal], float(lim.limit) * (1 - 1e-12))
    return out


class _Trials:
    """Simulates trials at one frequency: reset, ramp-in, steady periods, flags."""

    def __init__(self, inst, channel: str, frequency_hz: float, periods: int,
                 ramp_periods: float, thresholds):
        fs = float(inst.sample_rate_hz)
        self.inst, self.channel, self.thresholds = inst, channel, thresholds
        self.n_ramp = int(round(ramp_periods * fs / frequency_hz))
        n = self.n_ramp + int(math.ceil(periods * fs / frequency_hz))
        t = np.arange(n) / fs
        w = np.ones(n)
        if self.n_ramp:
            w[:self.n_ramp] = 0.5 * (1.0 - np.cos(np.pi * np.arange(self.n_ramp) / self.n_ramp))
        self.unit = w * np.sin(2 * np.pi * frequency_hz * t)
        self.chunk = max(CHUNK_SAMPLES, int(math.ceil(fs / frequency_hz)))
        self.count = 0

    def __call__(self, amplitude: float) -> str | None:
        self.count += 1
        inst, x = self.inst, amplitude * self.unit
        inst.reset()
        if self.n_ramp:
            inst.run({self.channel: x[:self.n_ramp]})
        for k0 in range(self.n_ramp, x.size, self.chunk):
            rec = inst.run({self.channel: x[k0:k0 + self.chunk]})
            fired = [f for f in FLAG_LIMITS if rec.flags.get(f)]
            if fired:
                return FLAG_LIMITS[self._first(rec, fired)]
        return None

    def _first(self, rec, fired: list[str]) -> str:
        if len(fired) == 1:
            return fired[0]
        first = {}
        for flag in fired:
            ch, thr = self.thresholds.get(flag, (None, 0.0))
            if ch is None or ch not in rec.data:
                first[flag] = math.inf
                continue
            hit = np.nonzero(np.abs(rec.data[ch]) > thr)[0]
            first[flag] = int(hit[0]) if hit.size else math.inf
        # a tie (or no recorded signal): saturation, which makes the drive lose track
        return min(fired, key=lambda fl: (first[fl], fl != "saturated"))


def _guesses(inst, f: np.ndarray) -> np.ndarray:
    model = getattr(inst, "model", None)
    if model is not None and hasattr(model, "nonlinearity"):
        try:
            pred = predicted_dropout(model, f, model_kind="discrete", instrument=inst)
            g = pred.i_drop
            if np.all(np.isfinite(g) & (g > 0)):
                return g
        except SinelabError:
            pass
    return np.ones(f.size)


def _per_frequency(name: str, value, n: int):
    if value is None:
        return [None] * n
    a = np.atleast_1d(np.asarray(value, dtype=float))
    if a.size == 1:
        a = np.full(n, a[0])
    if a.shape != (n,) or not np.all(np.isfinite(a) & (a > 0)):
        raise ConfigError(f"{name} = {np.asarray(value).tolist()!r}: must be an amplitude > 0, "
                          f"or one per frequency ({n})")
    return [float(v) for v in a]


def _search_one(trial: _Trials, lo: float, hi: float, rtol: float, top: float, report):
    """Bracket then bisect; returns (i_lo, i_hi, limit at i_hi)."""

    def run(amp):
        fired = trial(amp)
        report(amp, fired)
        return fired

    fired_hi = run(hi)
    lo_keeps = False
    steps = 0
    while fired_hi is None:  # widen upwards; the old hi kept track
        if hi >= top or steps >= MAX_WIDEN:
            return hi, math.nan, "none"
        lo, lo_keeps = hi, True
        hi, steps = min(hi * WIDEN, top), steps + 1
        fired_hi = run(hi)
    steps = 0
    while not lo_keeps:  # widen downwards; the old lo lost track
        fired_lo = run(lo)
        if fired_lo is None:
            break
        hi, fired_hi = lo, fired_lo
        if steps >= MAX_WIDEN:
            return math.nan, hi, fired_hi
        lo, steps = lo / WIDEN, steps + 1
    while hi / lo - 1.0 >= rtol:
        mid = math.sqrt(lo * hi)
        fired = run(mid)
        if fired is None:
            lo = mid
        else:
            hi, fired_hi = mid, fired
    return lo, hi, fired_hi


def search_dropout(instrument_config, frequency_hz, *, periods: int = 20,
                   ramp_periods: float = 10.0, rtol: float = 1e-2, lo=None, hi=None,
                   channel: str | None = None,
                   progress: Callable[[TrialEvent], None] | None = None) -> DropoutSearch:
    """Time-domain dropout levels by bisection on the force amplitude (log scale).

    Parameters
    ----------
    instrument_config : mapping or Instrument
        An ``[instrument]`` table (opened and closed here) or an open simulated instrument
        with ``reset()`` (reused as it is). It must raise ``track_loss`` and/or
        ``saturated``.
    frequency_hz : float or array_like
        Frequencies, Hz (> 0, <= 0.4 x the sample rate).
    periods : int
        Steady periods per trial at the full amplitude, checked for the flags (>= 1).
    ramp_periods : float
        Raised-cosine ramp-in before them, periods (>= 0; not checked for flags).
    rtol : float
        Stop when ``hi / lo - 1 < rtol`` (0 < rtol < 1).
    lo, hi : float or array_like, optional
        First bracket (output unit; one value or one per frequency). Default: the
        discrete-model prediction / and x 1.5 for a CD drive, else 1/1.5 and 1.5. Each end
        is checked and widened by x 4 (at most 15 times) when on the wrong side.
    channel : str, optional
        Output to drive (default: the instrument's only output).
    progress : callable, optional
        Called with a :class:`TrialEvent` after every trial.

    Returns
    -------
    DropoutSearch
    """
    f = frequencies(frequency_hz)
    periods = int(check_number("periods", periods, integer=True, ge=1))
    ramp_periods = float(check_number("ramp_periods", ramp_periods, unit="periods", ge=0))
    rtol = float(check_number("rtol", rtol, gt=0, lt=1))
    owned = isinstance(instrument_config, Mapping)
    if owned:
        from sinelab.instruments.registry import open_instrument

        inst = open_instrument(instrument_config)
    else:
        inst = instrument_config
    try:
        if not hasattr(inst, "reset"):
            raise ConfigError(f"instrument {inst.kind}: a dropout search needs an instrument "
                              "that can restart from rest (reset()), a simulator")
        if not set(FLAG_LIMITS) & set(inst.flag_names):
            raise ConfigError(f"instrument {inst.kind}: raises none of the flags "
                              f"{', '.join(FLAG_LIMITS)} a dropout search watches")
        fs = float(inst.sample_rate_hz)
        top_f = MAX_FREQUENCY_RATIO * fs
        if np.any(f > top_f):
            raise ConfigError(f"frequency_hz = {float(f.max())!r}: must be <= {top_f:g} Hz "
                              f"({MAX_FREQUENCY_RATIO:g} x the sample rate {fs:g} Hz)")
        out, full_scale = _output(inst, channel)
        los, his = _per_frequency("lo", lo, f.size), _per_frequency("hi", hi, f.size)
        guess = _guesses(inst, f) if (lo is None or hi is None) else None
        thresholds = _thresholds(inst)
        res = {k: np.full(f.size, math.nan) for k in ("lo", "hi")}
        limits, trials = [], np.zeros(f.size, dtype=np.int64)
        for k, fk in enumerate(f):
            a = los[k] if los[k] is not None else guess[k] / 1.5
            b = his[k] if his[k] is not None else guess[k] * 1.5
            if not a < b:
                raise ConfigError(f"lo = {a!r}: must be < hi = {b!r} (at {fk:g} Hz)")
            b = min(b, full_scale)
            a = min(a, b)
            trial = _Trials(inst, out, float(fk), periods, ramp_periods, thresholds)

            def report(amp, fired, k=k, fk=fk, trial=trial):
                if progress is not None:
                    progress(TrialEvent(k, float(fk), float(amp), fired, trial.count, False))

            i_lo, i_hi, lim = _search_one(trial, a, b, rtol, full_scale, report)
            res["lo"][k], res["hi"][k] = i_lo, i_hi
            limits.append(lim)
            trials[k] = trial.count
            if progress is not None:
                progress(TrialEvent(k, float(fk), float(math.sqrt(i_lo * i_hi)), lim,
                                    trial.count, True))
    finally:
        if owned:
            inst.close()
    return DropoutSearch(frequency_hz=f, i_drop=np.sqrt(res["lo"] * res["hi"]),
                         i_lo=res["lo"], i_hi=res["hi"], limit=tuple(limits), trials=trials,
                         periods=periods, ramp_periods=ramp_periods, rtol=rtol)
