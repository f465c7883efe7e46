"""Predicted dropout levels of the CD drive, eqs. (14)-(15) of the paper.

The **dropout level** at a frequency is the largest sinusoidal force amplitude ``î`` (N) at
the process input at which the drive keeps track. Two limits end it: the radial error
passes ``e_max`` (track loss) or the controller output reaches ``o_sat`` (saturation; the
drive then loses track soon after).

:func:`predicted_dropout`, with the loop's blocks ``P``, ``C_nom``, ``C_add`` (continuous
model, or the simulator's exact discrete blocks) and a describing-function gain ``D``::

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

The time-domain search is :mod:`sinelab.identify.df.dropout_search` (its first guesses
are these predictions), a study of both :mod:`sinelab.identify.df.dropout`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sinelab.data.errors import ConfigError

from sinelab.identify.df.describing import check_linear_model


def frequencies(frequency_hz, what: str = "frequency_hz") -> np.ndarray:
    """One or more frequencies > 0 (Hz) as a 1-D float array."""
    f = np.atleast_1d(np.asarray(frequency_hz, dtype=float))
    if f.ndim != 1 or f.size == 0 or not np.all(np.isfinite(f)) or not np.all(f > 0):
        raise ConfigError(f"{what} = {np.asarray(frequency_hz).tolist()!r}: must be one or more "
                          "frequencies > 0 (Hz)")
    return f



#: how the saturation-limited level is found (see the module docstring)
SATURATION = ("balance", "simple")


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
    check_linear_model(model_kind, "model_kind")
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
