"""The noise floor: every channel recorded with the excitation at zero, before a run.

What it is for. The steady-state check (:mod:`sinelab.sweep.steady`) must tell a transient
from noise, and a point's uncertainty must describe its noise. Both need the noise *at the
point's frequency* (in-loop noise is coloured: the drive's sensor noise reaches ``e``
through the sensitivity function) and its correlation between channels (the noise enters
a loop once, so the errors of ``o`` and ``e`` move together). The residual of a block fit
is no measure of it: it holds the ringing of modes away from the excitation, and the
distortion above the fitted harmonics, as much as noise.

So before the ramp-in the engine records :func:`floor_samples` samples of every channel
with the output at zero. For each point, :meth:`NoiseFloor.at` cuts the record into blocks
of the point's length and demodulates them exactly as the point's blocks are
(:class:`~sinelab.sweep.demod.Demodulator`, the same phase progression): the block
phasors of pure noise. Their mean square is the noise variance of one block estimate at
that frequency, per channel and harmonic order, and their cross products the covariance
between channels.

The point's estimate is the mean of ``n`` such blocks, and its noise is *not* that of one
block over ``n`` where the noise is coloured. Noise far from the point's frequency reaches
a block estimate through the fit's sidelobes, mostly at the block's edges, and the edges
between successive blocks cancel in the mean: for the drive's in-loop noise below a few
hundred hertz the mean's variance is a tenth of one block's over ``n`` (``n`` = 10). So
the floor is also averaged over every window of ``n`` successive blocks, exactly as the
point's integration is, and the covariance of those means is the point's (the windows
overlap; where the edges dominate they are nearly independent, and for white noise about
``1.5 K / n`` of them count). Where the windows agree with independent blocks (white
noise), independent blocks are used: they have ``K`` degrees of freedom. The record holds
:data:`~sinelab.sweep.plan.FLOOR_WINDOWS` integrations of every point
(:func:`~sinelab.sweep.plan.floor_samples`).

:meth:`NoiseFloor.summary` is what the file keeps of the record: its length, every
channel's RMS and a Welch power spectral density.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sinelab.sweep.demod import Demodulator
from sinelab.sweep.steady import drift_leaks
from sinelab.sweep.plan import FLOOR_WINDOWS
from sinelab.sweep.quantiles import chi2_quantile

#: floor blocks of a point's fundamental (more where FLOOR_WINDOWS integrations need more)
FLOOR_BLOCKS = 64
#: floor blocks demodulated through the whole fit, for the harmonics
HARMONIC_BLOCKS = 8
#: fewest integration windows from which the integrated covariance is taken
MIN_WINDOWS = 8
#: longest Welch segment of the stored spectrum, samples
PSD_SEGMENT_MAX = 4096


@dataclass(frozen=True, eq=False)
class FloorAt:
    """The floor demodulated at one point (``C`` channels, ``H`` orders).

    Attributes
    ----------
    u_block : ndarray, shape (C, H)
        Standard uncertainty of one block's phasor of each order from noise alone,
        ``sqrt(E|w|^2)``, channel units.
    cov_block : ndarray, complex, shape (C, C)
        Covariance ``E[w_a conj(w_b)]`` of one block's fundamental phasors.
    u_mean : ndarray, shape (C, H)
        Standard uncertainty of the mean of ``n`` successive blocks (the integration);
        for the harmonics, from ``HARMONIC_BLOCKS`` blocks taken as independent.
    cov_mean : ndarray, complex, shape (C, C)
        Covariance of the fundamentals' mean over ``n`` successive blocks.
    blocks : int
        Floor blocks used (complex degrees of freedom of ``cov_block``).
    noisy : bool
        Some channel of the floor is not silent (not a noise-free simulation).
    leak_var : ndarray, shape (C,)
        Mean square over integrations of the drift estimate from noise alone
        (:func:`sinelab.sweep.steady.drift_leaks`).
    windows : int
        Integration windows averaged for ``cov_mean`` (0: ``cov_mean`` is ``cov_block /
        n``, successive blocks independent: they agreed with the windows, or the record
        holds too few of them).
    dof : float
        Complex degrees of freedom of ``cov_mean``: the blocks when taken as independent,
        about ``1.5 K / n`` of the overlapping windows otherwise (white noise; where the
        blocks' edges dominate, more).
    """

    u_block: np.ndarray
    cov_block: np.ndarray
    u_mean: np.ndarray
    cov_mean: np.ndarray
    blocks: int
    windows: int
    noisy: bool = True
    leak_var: np.ndarray | None = None
    dof: float = np.inf


class NoiseFloor:
    """A recorded noise floor.

    Parameters
    ----------
    record : ndarray, shape (C, n)
        Every channel with the excitation at zero, channel units.
    sample_rate_hz : float
    channels : sequence of str

    Channels that are zero throughout (the excitation as played) or equal to another
    (a loop's aliases: ``phi_in`` is ``e``, and ``u = o + i`` is ``o`` while ``i`` is zero)
    are analysed once. The record is kept in single precision for the per-point analysis
    (the floor's statistics are good to a few per cent; 1e-7 changes nothing).
    """

    def __init__(self, record: np.ndarray, sample_rate_hz: float, channels):
        self.record = np.ascontiguousarray(record, dtype=float)
        self.sample_rate_hz = float(sample_rate_hz)
        self.channels = tuple(channels)
        rows: list[int] = []
        self.source = np.full(len(self.channels), -1, dtype=int)   # -1: zero channel
        for i, row in enumerate(self.record):
            if not np.any(row):
                continue
            same = next((j for j, r in enumerate(rows) if np.array_equal(self.record[r], row)),
                        None)
            if same is None:
                rows.append(i)
                same = len(rows) - 1
            self.source[i] = same
        self._rows = rows
        self._single = np.ascontiguousarray(self.record[rows], dtype=np.float32)

    @property
    def samples(self) -> int:
        return int(self.record.shape[1])

    def _expand(self, m: np.ndarray) -> np.ndarray:
        """A (D, D) matrix over the distinct channels as (C, C) over all of them."""
        c = len(self.channels)
        out = np.zeros((c, c), dtype=m.dtype)
        idx = np.flatnonzero(self.source >= 0)
        src = self.source[idx]
        out[np.ix_(idx, idx)] = m[np.ix_(src, src)]
        return out

    def at(self, dem: Demodulator, n_integration: int = 1) -> FloorAt | None:
        """The floor seen through ``dem``'s blocks and an integration of ``n_integration``
        of them; None when the record holds fewer than two blocks. The record's end is
        used (a simulator's noise starts with the record: its slow closed-loop modes are
        still settling at the beginning)."""
        n = dem.n
        nb = int(n_integration)
        have = self.samples // n
        k = min(have, max(FLOOR_BLOCKS, FLOOR_WINDOWS * nb + 8))
        if k < 2:
            return None
        c = len(self.channels)
        d = len(self._rows)
        start = self.samples - k * n
        # the fundamental through the fit's own filter (two products a sample), rotated
        # by the phase progression of the point's blocks; channel by channel, so that the
        # blocks are views of the record, not copies
        filt = np.concatenate((dem.fundamental_filter(), dem.dc_filter()[:, None]),
                              axis=1).astype(np.float32)
        loc = np.empty((d, k, 3), dtype=np.float32)
        for i in range(d):
            np.matmul(self._single[i, start:].reshape(k, n), filt, out=loc[i])
        rot = np.exp(-1j * ((dem.step * np.arange(k)) % (2.0 * np.pi)))
        w = ((loc[..., 0] + 1j * loc[..., 1]) * rot).T           # (k, D)
        # the drift estimate of noise alone, over every integration window
        lk = drift_leaks(loc[..., 2].T.astype(float), dem.drift_leak(),
                         (dem.step * np.arange(k)) % (2.0 * np.pi))
        if k >= nb:
            cl = np.concatenate((np.zeros((1, d), complex), np.cumsum(lk, axis=0)))
            lm = (cl[nb:] - cl[:-nb]) / nb
            leak_var_d = np.mean(np.abs(lm) ** 2, axis=0)
        else:
            leak_var_d = np.mean(np.abs(lk) ** 2, axis=0)
        cov = np.einsum("ka,kb->ab", w, np.conj(w)) / k
        windows = k - nb + 1
        cov_mean = cov / nb
        dof = float(k)
        if nb > 1 and windows >= MIN_WINDOWS and d:
            cs = np.concatenate((np.zeros((1, d), complex), np.cumsum(w, axis=0)))
            m = (cs[nb:] - cs[:-nb]) / nb                          # (windows, D)
            slide = np.einsum("ka,kb->ab", m, np.conj(m)) / windows
            if not _agrees(slide, cov_mean, 1.5 * k / nb):
                cov_mean = slide
                dof = 1.5 * k / nb
            else:
                windows = 0
        else:
            windows = 0
        # the harmonics from the last few blocks, through the whole fit (distinct channels)
        kh = min(k, HARMONIC_BLOCKS)
        u = np.zeros((c, dem.h))
        if d:
            tail = np.ascontiguousarray(self.record[self._rows, self.samples - kh * n:])
            full = dem.blocks(tail.reshape(d, kh, n),
                              (dem.step * np.arange(k - kh, k)) % (2.0 * np.pi))
            ud = np.sqrt(np.mean(np.abs(full.z) ** 2, axis=0))          # (D, H)
            u[self.source >= 0] = ud[self.source[self.source >= 0]]
        cov = self._expand(cov)
        cov_mean = self._expand(cov_mean)
        u[:, 0] = np.sqrt(np.real(np.diag(cov)))
        u_mean = u / np.sqrt(nb)
        u_mean[:, 0] = np.sqrt(np.maximum(np.real(np.diag(cov_mean)), 0.0))
        leak_var = np.zeros(c)
        leak_var[self.source >= 0] = leak_var_d[self.source[self.source >= 0]]
        return FloorAt(u_block=u, cov_block=cov, u_mean=u_mean, cov_mean=cov_mean,
                       blocks=k, windows=windows, noisy=bool(d),
                       leak_var=leak_var, dof=dof)

    def summary(self) -> dict:
        """Length, RMS per channel and a Welch PSD (Hann, 50 % overlap), JSON-able."""
        n = self.samples
        rms = np.sqrt(np.mean(self.record ** 2, axis=1)) if n else np.full(
            len(self.channels), np.nan)
        seg = 1 << max(3, int(math.floor(math.log2(max(n // 4, 8)))))
        seg = min(seg, PSD_SEGMENT_MAX)
        if n >= seg:
            win = np.hanning(seg)
            hop = seg // 2
            starts = range(0, n - seg + 1, hop)
            spec = np.zeros((len(self.channels), seg // 2 + 1))
            for s in starts:
                x = self.record[:, s:s + seg]
                x = (x - x.mean(axis=1, keepdims=True)) * win
                spec += np.abs(np.fft.rfft(x, axis=1)) ** 2
            spec /= len(starts) * self.sample_rate_hz * np.sum(win ** 2)
            spec[:, 1:-1] *= 2.0                                # one-sided
            freq = np.fft.rfftfreq(seg, 1.0 / self.sample_rate_hz)
        else:
            spec = np.zeros((len(self.channels), 0))
            freq = np.zeros(0)
        return {"duration_s": n / self.sample_rate_hz, "samples": n,
                "channels": list(self.channels), "rms": rms.tolist(),
                "frequency_hz": freq.tolist(), "psd": spec.tolist()}


def _agrees(slide: np.ndarray, independent: np.ndarray, dof: float) -> bool:
    """Whether the windows' covariance of the integrated mean is consistent with the one
    successive independent blocks give (then that, which has ``k`` degrees of freedom
    rather than about ``1.5 k / n``, is used): every eigenvalue of the one whitened by
    the other within the 99.9 % range of a chi-square of ``2 dof`` (Bonferroni over the
    channels)."""
    dim = slide.shape[0]
    ev, vec = np.linalg.eigh(independent)
    keep = ev > 1e-12 * max(ev.max(), 1e-300)
    if not np.any(keep):
        return True
    wh = vec[:, keep] / np.sqrt(ev[keep])
    lam = np.linalg.eigvalsh(wh.conj().T @ slide @ wh)
    p = 0.001 / dim
    nu = max(2.0 * dof, 2.0)
    lo = chi2_quantile(p / 2, int(round(nu))) / nu
    hi = chi2_quantile(1 - p / 2, int(round(nu))) / nu
    return bool(np.all((lam >= lo) & (lam <= hi)))
