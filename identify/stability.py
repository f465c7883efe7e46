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
