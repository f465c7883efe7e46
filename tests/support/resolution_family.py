"""Truths for auto resolution (issue 17): the exact response on a dense grid, the true
variation over every interval between measured points, the peaks, and an oracle.

* :func:`zoh_truth`: the exact sampled response of a continuous system, computed here
  with scipy.signal (``cont2discrete``, zero-order hold, at the sample rate, with the
  delay as a factor ``exp(-j w delay)``), independent of the simulator's own model.
* :func:`interval_variation`: over each interval between neighbouring measured points,
  the range (max - min) of the true magnitude (dB) and of the true unwrapped phase (deg)
  on the dense grid.
* :func:`oracle_count`: a greedy walk that knows the response: from the first frequency,
  each step as long as the true variation over it stays within the limits (never beyond
  the coarse step, never below ``min_step_ratio``).
* :func:`family`: the random modal systems of ``settling_family.py`` (2 to 6 modes with
  damping 0.002 to 0.05, zeros near modes, slow lags) and a few hand-made ones (a
  lone mode, a mode with a close anti-resonance).

Used by ``tests/sweep/test_resolution.py`` and ``bench/bench_resolution.py``.
"""

from __future__ import annotations

import numpy as np
import scipy.signal

import settling_family as sf
from sinelab.instruments.models import ModalSystem, Mode


def zoh_truth(system, sample_rate_hz: float, frequency_hz=None):
    """Exact ZOH response of ``system`` (a ModalSystem, or ``(num, den, delay_s)``) at
    ``frequency_hz``, through scipy.signal; without frequencies, the function of them."""
    t = 1.0 / sample_rate_hz
    if isinstance(system, ModalSystem):
        a, b, c, d = system.state_space()
        delay = system.delay_s
        ad, bd, cd, dd, _ = scipy.signal.cont2discrete(
            (a, b[:, None], c[None, :], np.array([[d]])), t, method="zoh")
        lam, v = np.linalg.eig(ad)
        res = (cd @ v).ravel() * np.linalg.solve(v, bd).ravel()

        def h_of(f):
            z = np.exp(2j * np.pi * f * t)
            return (res / (z[:, None] - lam[None, :])).sum(axis=1) + dd[0, 0]
    else:
        num, den, delay = system
        numd, dend, _ = scipy.signal.cont2discrete((num, den), t, method="zoh")

        def h_of(f):
            return scipy.signal.freqz(np.ravel(numd), dend, worN=f, fs=sample_rate_hz)[1]

    def truth(frequency_hz):
        f = np.atleast_1d(np.asarray(frequency_hz, dtype=float))
        return h_of(f) * np.exp(-2j * np.pi * f * delay)

    return truth if frequency_hz is None else truth(frequency_hz)


class Dense:
    """The truth on a dense log grid between ``f_lo`` and ``f_hi`` (``ratio`` apart)."""

    def __init__(self, system, sample_rate_hz, f_lo, f_hi, ratio=1.0 + 1e-5):
        n = int(np.ceil(np.log(f_hi / f_lo) / np.log(ratio))) + 1
        self.f = np.geomspace(f_lo, f_hi, n)
        self.at = zoh_truth(system, sample_rate_hz)
        self.h = self.at(self.f)
        self.db = 20 * np.log10(np.abs(self.h))
        self.deg = np.degrees(np.unwrap(np.angle(self.h)))
        self.system = system
        self.sample_rate_hz = sample_rate_hz

    def interval_variation(self, frequency_hz) -> tuple[np.ndarray, np.ndarray]:
        """Per interval between neighbouring measured frequencies (sorted): the range of
        the true dB over it (the dense points inside plus its two ends, exactly) and of
        the true phase in degrees (the dense points inside plus their neighbours outside,
        on the dense unwrapping). Vectorised (``reduceat``): the benchmarks call it on
        grids of millions of points."""
        fs = np.sort(np.asarray(frequency_hz, float))
        n = self.f.size
        idx = np.searchsorted(self.f, fs)
        a, b = idx[:-1], idx[1:]                     # inner dense points: [a, b)
        empty = b <= a
        starts = np.clip(a, 0, n - 1)

        def inner(y, reduce, fill):
            r = reduce.reduceat(y, np.append(starts, 0))[:-1] if starts.size else starts
            # reduceat gives y[start] for an empty slice: not inside, so no value
            return np.where(empty, fill, r)

        hdb = 20 * np.log10(np.abs(self.at(fs)))
        hi_db = np.maximum(np.maximum(hdb[:-1], hdb[1:]), inner(self.db, np.maximum, -np.inf))
        lo_db = np.minimum(np.minimum(hdb[:-1], hdb[1:]), inner(self.db, np.minimum, np.inf))
        left = np.clip(a - 1, 0, n - 1)
        right = np.clip(b, 0, n - 1)
        hi_deg = np.maximum(np.maximum(self.deg[left], self.deg[right]),
                            inner(self.deg, np.maximum, -np.inf))
        lo_deg = np.minimum(np.minimum(self.deg[left], self.deg[right]),
                            inner(self.deg, np.minimum, np.inf))
        return hi_db - lo_db, hi_deg - lo_deg

    def peaks(self, prominence_db: float = 3.0) -> list[tuple[float, float]]:
        """The true magnitude peaks (frequency, dB) standing out by ``prominence_db``."""
        from scipy.signal import find_peaks

        k, _ = find_peaks(self.db, prominence=prominence_db)
        return [(float(self.f[i]), float(self.db[i])) for i in k]

    def peak_errors(self, frequency_hz, value, prominence_db: float = 3.0) -> list[float]:
        """Per true peak, its height minus the largest measured magnitude within its
        half-prominence band (positive: the measurement shows it lower)."""
        from scipy.signal import find_peaks, peak_widths

        f = np.asarray(frequency_hz, float)
        mdb = 20 * np.log10(np.abs(np.asarray(value)))
        k, props = find_peaks(self.db, prominence=prominence_db)
        if not k.size:
            return []
        w = peak_widths(self.db, k, rel_height=0.5, prominence_data=(
            props["prominences"], props["left_bases"], props["right_bases"]))
        out = []
        for i, lo, hi in zip(k, w[2], w[3]):
            f_lo = self.f[int(np.floor(lo))]
            f_hi = self.f[min(int(np.ceil(hi)), self.f.size - 1)]
            inside = (f >= f_lo) & (f <= f_hi)
            out.append(float(self.db[i] - mdb[inside].max()) if inside.any() else np.inf)
        return out

    def oracle_count(self, grid_hz, max_step_db, max_step_deg, min_step_ratio) -> int:
        """Points of a greedy walk knowing the truth: from the grid's first frequency to
        its last, each step the longest whose true variation stays within the limits, at
        most the coarse grid step there and at least ``min_step_ratio``."""
        g = np.sort(np.asarray(grid_hz, float))
        f, db, deg = self.f, self.db, self.deg
        i = int(np.searchsorted(f, g[0]))
        end = int(np.searchsorted(f, g[-1]))
        count = 1
        min_n = max(1, int(np.ceil(np.log(min_step_ratio) / np.log(f[1] / f[0]))))
        while i < end:
            # the coarse step here: the grid interval holding f[i]
            j = int(np.clip(np.searchsorted(g, f[i], side="right"), 1, g.size - 1))
            coarse = g[j] / g[j - 1]
            stop = min(int(np.searchsorted(f, f[i] * coarse * (1 + 1e-12))), end)
            w_db, w_deg = db[i:stop + 1], deg[i:stop + 1]
            span_db = np.maximum.accumulate(w_db) - np.minimum.accumulate(w_db)
            span_deg = np.maximum.accumulate(w_deg) - np.minimum.accumulate(w_deg)
            ok = (span_db <= max_step_db) & (span_deg <= max_step_deg)
            bad = np.flatnonzero(~ok)
            n = (bad[0] - 1) if bad.size else (stop - i)
            n = max(n, min(min_n, end - i))
            i += n
            count += 1
        return count


def modal(modes, lags=(), delay_s=0.0) -> ModalSystem:
    return ModalSystem(tuple(Mode(*m) for m in modes), tuple(lags), 0.0, delay_s)


def hand_made() -> list[ModalSystem]:
    """A lone lightly damped mode, a mode with a close anti-resonance (a neighbour of
    opposite sign 3 % above), and two close modes."""
    return [modal([(47.0, 0.003, 1.0)]),
            modal([(200.0, 0.01, 1.0), (206.0, 0.01, -0.6), (1500.0, 0.02, 0.3)]),
            modal([(80.0, 0.002, 1.0), (84.0, 0.005, 0.5), (900.0, 0.05, -0.4)])]


def family(n: int, seed: int) -> list[ModalSystem]:
    """``n`` random modal systems of ``settling_family`` (seeded)."""
    return sf.family(n, seed)


FS = sf.FS
F_SWEEP = sf.F_SWEEP

__all__ = ["zoh_truth", "Dense", "modal", "hand_made", "family", "FS", "F_SWEEP"]


def small_system(rng: np.random.Generator, f_modes=(60.0, 1500.0)) -> ModalSystem:
    """A random modal system for measured sweeps (a narrower band than
    ``settling_family``'s, so a sweep is quick): 1 to 3 modes, damping 0.002 to 0.05
    (log-uniform), gains of both signs, half the time a neighbour of opposite sign 2..8 %
    beside a mode (a zero near it)."""
    n = int(rng.integers(1, 4))
    f = np.sort(np.exp(rng.uniform(np.log(f_modes[0]), np.log(f_modes[1]), n)))
    modes = []
    for fi in f:
        zeta = float(np.exp(rng.uniform(np.log(0.002), np.log(0.05))))
        gain = float(rng.choice([-1.0, 1.0]) * np.exp(rng.uniform(np.log(0.1), 0.0)))
        modes.append(Mode(float(fi), zeta, gain))
    if rng.random() < 0.5:
        m = modes[int(rng.integers(len(modes)))]
        ratio = 1.0 + rng.choice([-1, 1]) * rng.uniform(0.02, 0.08)
        modes.append(Mode(m.frequency_hz * ratio, m.damping, -m.gain * rng.uniform(0.3, 1.0)))
    return ModalSystem(tuple(modes))


def judge(d: Dense, f, grid, limits=(1.0, 10.0), min_ratio=1.0001, u=0.0):
    """How well the points ``f`` resolve the truth ``d``: ``(bad, intervals, peak_errors,
    oracle, worst)``. ``bad`` counts the intervals whose true variation exceeds 2x the
    limits (dB, deg), among those still splittable at ``min_ratio``; with a noise
    uncertainty ``u`` (of the complex values) the bound is widened by 5 standard
    uncertainties of the change (the placement ignores changes within 2, and the measured
    change is itself off by up to 3). ``oracle``: the greedy walk's point count
    (:meth:`Dense.oracle_count`); ``worst``: the worst interval over the limits."""
    f = np.asarray(f, float)
    fs = np.sort(f)
    vdb, vdeg = d.interval_variation(fs)
    if u:
        amp = np.abs(d.at(fs))
        sdb = 20 / np.log(10) * u / np.sqrt(2) / amp
        sdeg = np.degrees(u / np.sqrt(2) / amp)
        adb, adeg = 5 * np.hypot(sdb[1:], sdb[:-1]), 5 * np.hypot(sdeg[1:], sdeg[:-1])
    else:
        adb = adeg = 0.0
    splittable = fs[1:] / fs[:-1] >= min_ratio ** 2
    bad = ((vdb > 2 * limits[0] + adb) | (vdeg > 2 * limits[1] + adeg)) & splittable
    peaks = d.peak_errors(fs, d.at(fs))
    oracle = d.oracle_count(grid, *limits, min_ratio)
    worst = float(max(np.max(vdb) / limits[0], np.max(vdeg) / limits[1]))
    return int(bad.sum()), int(bad.size), peaks, oracle, worst
