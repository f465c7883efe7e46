"""Stability margins read from frequency responses (measured or predicted).

The open loop ``L`` follows the paper's sign convention, ``OL = -o/u = P C``: the closed
loop is stable with margins when ``L`` passes right of -1.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sinelab.data.errors import ConfigError


@dataclass(frozen=True)
class Crossover:
    """Gain crossover of an open loop.

    Attributes
    ----------
    frequency_hz : float
        Where ``|L|`` falls through 1 (0 dB), interpolated linearly in log-frequency.
    phase_margin_deg : float
        ``180 + arg L`` there, deg, the phase interpolated (unwrapped) the same way.
    index : int
        The measured point just below the crossover.
    """

    frequency_hz: float
    phase_margin_deg: float
    index: int


def crossover(frequency_hz, open_loop) -> Crossover:
    """The first downward 0 dB crossing of ``open_loop`` and the phase margin there.

    Parameters
    ----------
    frequency_hz : ndarray, shape (n,)
        Increasing frequencies, Hz.
    open_loop : ndarray, complex, shape (n,)

    Raises
    ------
    ConfigError
        When ``|L|`` does not cross 1 inside the frequency range.
    """
    f = np.asarray(frequency_hz, dtype=float)
    ol = np.asarray(open_loop, dtype=complex)
    if f.shape != ol.shape or f.ndim != 1 or f.size < 2:
        raise ConfigError("crossover: frequency_hz and open_loop must be 1-D of equal length >= 2")
    mag_db = 20.0 * np.log10(np.abs(ol))
    down = np.flatnonzero((mag_db[:-1] >= 0.0) & (mag_db[1:] < 0.0))
    if down.size == 0:
        raise ConfigError(
            f"crossover: |L| does not fall through 0 dB between {f[0]:g} and {f[-1]:g} Hz")
    i = int(down[0])
    t = mag_db[i] / (mag_db[i] - mag_db[i + 1])
    logf = np.log(f[i]) + t * (np.log(f[i + 1]) - np.log(f[i]))
    phase = np.unwrap(np.angle(ol[i:i + 2]))
    ph = phase[0] + t * (phase[1] - phase[0])
    pm = (np.degrees(ph) + 180.0 + 180.0) % 360.0 - 180.0
    return Crossover(frequency_hz=float(np.exp(logf)), phase_margin_deg=float(pm), index=i)


@dataclass(frozen=True)
class Margins:
    """Stability margins of an open loop ``L`` (the paper's ``OL = -o/u``).

    Attributes
    ----------
    crossover_hz, phase_margin_deg : float
        First downward 0 dB crossing and ``180 + arg L`` there.
    gain_margin_db, phase_crossover_hz : float
        ``-20 log10 |L|`` where ``arg L`` passes -180 deg above the gain crossover (``inf``
        and NaN when it does not within the data).
    modulus_margin, modulus_frequency_hz : float
        ``min |1 + L|`` (the distance of the Nyquist curve to -1) and where.
    phase_margin_u_deg, gain_margin_u_db, modulus_margin_u : float
        Standard uncertainties from the response's uncertainty (0 for predictions).
    """

    crossover_hz: float
    phase_margin_deg: float
    gain_margin_db: float
    phase_crossover_hz: float
    modulus_margin: float
    modulus_frequency_hz: float
    phase_margin_u_deg: float = 0.0
    gain_margin_u_db: float = 0.0
    modulus_margin_u: float = 0.0


def _interp_at(t, lo, hi):
    return lo + t * (hi - lo)


def margins(frequency_hz, open_loop, uncertainty=None) -> Margins:
    """Gain, phase and modulus margins of a sampled open loop, interpolated between the
    points linearly in log-frequency (magnitude in dB, phase unwrapped).

    Parameters
    ----------
    frequency_hz : ndarray, shape (n,)
    open_loop : ndarray, complex, shape (n,)
    uncertainty : ndarray, shape (n,), optional
        Standard uncertainty of ``open_loop`` (complex, both components together).
    """
    f = np.asarray(frequency_hz, dtype=float)
    ol = np.asarray(open_loop, dtype=complex)
    u = np.zeros(f.shape) if uncertainty is None else np.asarray(uncertainty, dtype=float)
    xo = crossover(f, ol)
    i = xo.index
    # phase margin uncertainty: the phase's own, and the crossover's shift from |L|'s error
    rel = u / np.abs(ol) / np.sqrt(2.0)
    u_phase = np.degrees(_interp_at(0.5, rel[i], rel[i + 1]))
    mag_db = 20 * np.log10(np.abs(ol))
    slope_db = (mag_db[i + 1] - mag_db[i]) / np.log(f[i + 1] / f[i])
    slope_ph = np.degrees(np.diff(np.unwrap(np.angle(ol[i:i + 2])))[0]) / np.log(f[i + 1] / f[i])
    u_mag_db = 20 / np.log(10) * _interp_at(0.5, rel[i], rel[i + 1])
    u_pm = float(np.hypot(u_phase, slope_ph * u_mag_db / slope_db)) if slope_db else float("inf")
    # phase crossover above the gain crossover: Im L changes sign with Re L < 0
    gm, fpc, u_gm = float("inf"), float("nan"), 0.0
    im = ol.imag
    for k in range(i, f.size - 1):
        if np.signbit(im[k]) != np.signbit(im[k + 1]) and (ol[k].real < 0 or ol[k + 1].real < 0):
            t = im[k] / (im[k] - im[k + 1])
            logf = _interp_at(t, np.log(f[k]), np.log(f[k + 1]))
            m = _interp_at(t, mag_db[k], mag_db[k + 1])
            gm, fpc = float(-m), float(np.exp(logf))
            u_gm = float(20 / np.log(10) * _interp_at(t, rel[k], rel[k + 1]))
            break
    d = np.abs(1 + ol)
    j = int(np.argmin(d))
    return Margins(crossover_hz=xo.frequency_hz, phase_margin_deg=xo.phase_margin_deg,
                   gain_margin_db=gm, phase_crossover_hz=fpc, modulus_margin=float(d[j]),
                   modulus_frequency_hz=float(f[j]), phase_margin_u_deg=u_pm,
                   gain_margin_u_db=u_gm, modulus_margin_u=float(u[j]))


@dataclass(frozen=True)
class CircleCriterion:
    """The circle criterion for a sector [0, alpha] nonlinearity in the loop ``e = -G w``.

    The loop is absolutely stable for every alpha with ``Re G(jw) > -1/alpha`` at all
    frequencies: the Nyquist curve of G stays right of the line through ``-1/alpha``.

    Attributes
    ----------
    min_re_g : float
        ``min Re G`` over the frequencies given.
    frequency_hz : float
        Where it occurs.
    alpha_max : float
        ``-1 / min Re G`` (``inf`` when ``min Re G >= 0``): the largest gain limit the
        criterion guarantees.
    """

    min_re_g: float
    frequency_hz: float
    alpha_max: float

    def holds_for(self, alpha: float) -> bool:
        return alpha < self.alpha_max


def circle_criterion(frequency_hz, g) -> CircleCriterion:
    """Circle criterion from ``G(jw)`` sampled at ``frequency_hz`` (sampled minimum,
    refined by a parabola through its neighbours in log-frequency)."""
    f = np.asarray(frequency_hz, dtype=float)
    re = np.asarray(g, dtype=complex).real
    j = int(np.argmin(re))
    fmin, mmin = f[j], re[j]
    if 0 < j < f.size - 1:
        x = np.log(f[j - 1:j + 2])
        a, b, c = np.polyfit(x, re[j - 1:j + 2], 2)
        if a > 0:
            xv = -b / (2 * a)
            if x[0] <= xv <= x[2]:
                fmin, mmin = float(np.exp(xv)), float(c - b * b / (4 * a))
    alpha_max = float("inf") if mmin >= 0 else -1.0 / mmin
    return CircleCriterion(min_re_g=float(mmin), frequency_hz=float(fmin), alpha_max=alpha_max)


def g_from_linear_limits(ps_low, c_low, c_high, alpha: float):
    """The Lur'e ``G = P C_nom C_add / (1 + P C_nom)`` from measured responses of the two
    linear limits: ``PS`` and ``C`` at alpha = 0, and ``C`` at gain ``alpha`` (delta = 0):
    ``C_high - C_low = alpha C_nom C_add``, ``PS_low = -P / (1 + P C_nom)``."""
    if not alpha > 0:
        raise ConfigError(f"alpha = {alpha!r}: the high-gain limit needs alpha > 0")
    return -np.asarray(ps_low) * (np.asarray(c_high) - np.asarray(c_low)) / alpha


def dataset_margins(dataset, response: str = "OL") -> Margins:
    """:func:`margins` of a measured or predicted open-loop response in an FRFDataset,
    with the measured uncertainty propagated (the points in frequency order,
    :meth:`~sinelab.data.frf.FRFDataset.by_frequency`)."""
    dataset = dataset.by_frequency()
    r = dataset.response(response)
    return margins(dataset.frequency_hz, r.value, r.uncertainty)


def measured_circle_criterion(low, high, alpha: float) -> CircleCriterion:
    """Circle criterion from measured sweeps of the two linear limits (responses ``PS``
    and ``C`` in ``low`` at alpha = 0, ``C`` in ``high`` at gain ``alpha``), which must
    share their frequencies."""
    if low.frequency_hz.shape != high.frequency_hz.shape or not np.allclose(
            low.frequency_hz, high.frequency_hz, rtol=1e-12):
        raise ConfigError("the two linear-limit sweeps must be measured at the same frequencies")
    g = g_from_linear_limits(low.response("PS").value, low.response("C").value,
                             high.response("C").value, alpha)
    return circle_criterion(low.frequency_hz, g)
