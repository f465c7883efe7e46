"""Demodulation of blocks: fundamental, harmonics, DC and residual noise.

A block holds ``N`` samples, close to a whole number of periods of the excitation
frequency ``f``. The channel signal is fitted by least squares with a constant and the
sines and cosines of the orders ``k = 1..H`` below Nyquist,

    s(n) ≈ dc + sum_k (a_k sin k theta(n) + b_k cos k theta(n)),

which is exact for any block length (no leakage, unlike a plain correlation over a
non-integer number of periods). With the excitation ``A sin theta(n)``, the phasor of order
``k`` (convention of :mod:`sinelab.data.frf`) is ``Z_k = a_k + j b_k``.

The fit's Gram matrix depends only on ``f``, ``fs``, ``N`` and ``H``: it is inverted once
per point. A block that starts at excitation phase ``phi`` is fitted in the local phase
``theta_local = 2 pi f n / fs`` and rotated, ``Z_k = Z_k,local exp(-j k phi)``. The
residual energy follows from the normal equations, ``sum s^2 - c . w``, without
reconstructing the signal. White noise of RMS ``sigma`` gives ``Z_k`` the standard
uncertainty ``sigma sqrt(Ginv_aa + Ginv_bb)`` (≈ ``2 sigma / sqrt(N)``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, eq=False)
class BlockEstimate:
    """Estimates from one block, for ``C`` channels and ``H`` orders.

    Attributes
    ----------
    z : ndarray, complex, shape (C, H)
        Phasors against the excitation phase, channel units.
    dc : ndarray, shape (C,)
        Fitted constant.
    residual_ss : ndarray, shape (C,)
        Residual sum of squares (unit squared).
    dof : int
        Degrees of freedom of the residual, ``N - 1 - 2H``.
    unit_u : ndarray, shape (H,)
        Standard uncertainty of each order's phasor per unit residual RMS.
    """

    z: np.ndarray
    dc: np.ndarray
    residual_ss: np.ndarray
    dof: int
    unit_u: np.ndarray

    @property
    def sigma(self) -> np.ndarray:
        """Residual RMS per channel (unit); NaN when the block has no spare samples."""
        if self.dof <= 0:
            return np.full(self.dc.shape, np.nan)
        return np.sqrt(self.residual_ss / self.dof)

    @property
    def u(self) -> np.ndarray:
        """Standard uncertainty of the fundamental from the residual, shape (C,)."""
        return self.sigma * self.unit_u[0]


class Demodulator:
    """Least-squares demodulator of one point's blocks.

    Parameters
    ----------
    frequency_hz : float
        Excitation frequency, Hz.
    sample_rate_hz : float
    block_samples : int
        Samples per block ``N``.
    harmonics : int
        Orders fitted, ``H >= 1`` (all must lie below Nyquist).
    """

    def __init__(self, frequency_hz: float, sample_rate_hz: float, block_samples: int,
                 harmonics: int):
        self.h = int(harmonics)
        self.n = int(block_samples)
        n = np.arange(self.n)
        omega = 2.0 * np.pi * frequency_hz / sample_rate_hz
        theta = omega * n
        self.basis = np.empty((1 + 2 * self.h, self.n))
        self.basis[0] = 1.0
        # order k from order 1 by complex multiplication: one sin and cos for all orders
        e1 = np.cos(theta) + 1j * np.sin(theta)
        ek = e1
        for k in range(1, self.h + 1):
            if k > 1:
                ek = ek * e1
            self.basis[k] = ek.imag
            self.basis[self.h + k] = ek.real
        gram = self.basis @ self.basis.T
        self.ginv = np.linalg.inv(gram)
        d = np.diag(self.ginv)
        self.unit_u = np.sqrt(d[1:self.h + 1] + d[self.h + 1:])
        #: excitation phase advance over one block, rad
        self.step = omega * self.n
        self._orders = np.arange(1, self.h + 1)

    @property
    def sin1(self) -> np.ndarray:
        return self.basis[1]

    @property
    def cos1(self) -> np.ndarray:
        return self.basis[self.h + 1]

    def excitation(self, amplitude: float, phase: float) -> np.ndarray:
        """``amplitude * sin(phase + theta_local)`` over one block."""
        return amplitude * (np.cos(phase) * self.sin1 + np.sin(phase) * self.cos1)

    def block(self, data: np.ndarray, phase: float) -> BlockEstimate:
        """Fit one block.

        Parameters
        ----------
        data : ndarray, shape (C, N)
            Samples of every channel, channel units.
        phase : float
            Excitation phase at the block's first sample, rad.
        """
        w = data @ self.basis.T                   # (C, 1 + 2H)
        coef = w @ self.ginv                      # Gram matrix is symmetric
        h = self.h
        z = (coef[:, 1:h + 1] + 1j * coef[:, h + 1:]) * np.exp(-1j * self._orders * phase)
        ss = np.einsum("ij,ij->i", data, data) - np.einsum("ij,ij->i", coef, w)
        return BlockEstimate(z=z, dc=coef[:, 0], residual_ss=np.maximum(ss, 0.0),
                             dof=self.n - 1 - 2 * h, unit_u=self.unit_u)

    def blocks(self, data: np.ndarray, phases: np.ndarray) -> BlockEstimate:
        """Fit ``B`` consecutive blocks at once.

        Parameters
        ----------
        data : ndarray, shape (C, B, N)
        phases : ndarray, shape (B,)
            Excitation phase at each block's first sample, rad.

        Returns
        -------
        BlockEstimate
            With a leading block axis: ``z`` (B, C, H), ``dc`` and ``residual_ss`` (B, C).
        """
        c, b, n = data.shape
        w = (data.reshape(c * b, n) @ self.basis.T).reshape(c, b, -1).transpose(1, 0, 2)
        coef = w @ self.ginv                      # (B, C, 1 + 2H)
        h = self.h
        rot = np.exp(-1j * np.outer(phases, self._orders))[:, None, :]
        z = (coef[..., 1:h + 1] + 1j * coef[..., h + 1:]) * rot
        ss = np.einsum("cbn,cbn->bc", data, data) - np.einsum("bck,bck->bc", coef, w)
        return BlockEstimate(z=z, dc=coef[..., 0], residual_ss=np.maximum(ss, 0.0),
                             dof=self.n - 1 - 2 * h, unit_u=self.unit_u)

    def excitation_blocks(self, amplitude: float, phases: np.ndarray) -> np.ndarray:
        """``amplitude * sin`` over ``len(phases)`` consecutive blocks, flattened."""
        return (amplitude * (np.cos(phases)[:, None] * self.sin1
                             + np.sin(phases)[:, None] * self.cos1)).ravel()


@dataclass(frozen=True, eq=False)
class PointEstimate:
    """Combination of the integration blocks of one point.

    Attributes
    ----------
    z : ndarray, complex, shape (C, H)
        Mean phasors over the blocks.
    u : ndarray, shape (C, H)
        Standard uncertainty: the residual-noise value, or the block scatter when the
        scatter is significantly larger than the noise explains (then ``excess`` is set).
    u_noise, u_scatter : ndarray, shape (C, H)
    dc, sigma : ndarray, shape (C,)
        Mean and residual RMS.
    excess : ndarray of bool, shape (C,)
        Block scatter of the fundamental larger than the residual noise explains (99.9 %).
    """

    z: np.ndarray
    u: np.ndarray
    u_noise: np.ndarray
    u_scatter: np.ndarray
    dc: np.ndarray
    sigma: np.ndarray
    excess: np.ndarray

    @property
    def thd(self) -> np.ndarray:
        """sqrt(sum_{k>=2} |Z_k|^2) / |Z_1| per channel; NaN without harmonics."""
        if self.z.shape[1] < 2:
            return np.full(self.z.shape[0], np.nan)
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.sqrt(np.sum(np.abs(self.z[:, 1:]) ** 2, axis=1)) / np.abs(self.z[:, 0])

    @property
    def snr_db(self) -> np.ndarray:
        """Fundamental RMS over residual RMS, dB (inf for a noise-free channel)."""
        with np.errstate(divide="ignore", invalid="ignore"):
            return 20.0 * np.log10(np.abs(self.z[:, 0]) / np.sqrt(2.0) / self.sigma)


def _gamma_p(a: float, x: float) -> float:
    """Regularised lower incomplete gamma function P(a, x): the series below a + 1, the
    continued fraction of Q = 1 - P above (Numerical Recipes, 3rd ed., section 6.2)."""
    if x <= 0.0:
        return 0.0
    log_front = -x + a * math.log(x) - math.lgamma(a)
    if x < a + 1.0:
        term = total = 1.0 / a
        n = a
        while abs(term) > abs(total) * 1e-17:
            n += 1.0
            term *= x / n
            total += term
        return total * math.exp(log_front)
    tiny = 1e-300
    b = x + 1.0 - a
    c, d = 1.0 / tiny, 1.0 / b
    h = d
    i = 0
    while True:
        i += 1
        an = -i * (i - a)
        b += 2.0
        d = an * d + b
        d = tiny if abs(d) < tiny else d
        c = b + an / c
        c = tiny if abs(c) < tiny else c
        d = 1.0 / d
        step = d * c
        h *= step
        if abs(step - 1.0) < 1e-16 or i > 10_000:
            break
    return 1.0 - math.exp(log_front) * h


def chi2_quantile(p: float, dof: int) -> float:
    """The ``p`` quantile of the chi-square distribution with ``dof`` degrees of freedom
    (scipy's ``chi2.ppf``, without importing scipy: about 0.3 s a process). Newton's
    method on P(dof/2, x/2) from the Wilson-Hilferty approximation, safeguarded by
    bisection; relative accuracy about 1e-12 for p up to 0.999, the one this module
    uses (tests/test_demod.py checks it against scipy; nearer 1, 1 - P loses digits)."""
    if not (0.0 < p < 1.0) or dof < 1:
        raise ValueError(f"chi2_quantile: p = {p!r} must be in (0, 1), dof = {dof!r} >= 1")
    a = dof / 2.0
    z = math.sqrt(2.0) * _erfinv(2.0 * p - 1.0)
    k = 2.0 / (9.0 * dof)
    x = max(dof * (1.0 - k + z * math.sqrt(k)) ** 3, 1e-3) / 2.0   # in units of P(a, .)
    lo, hi = 0.0, math.inf
    for _ in range(200):
        f = _gamma_p(a, x) - p
        if f > 0:
            hi = x
        else:
            lo = x
        dens = math.exp(-x + (a - 1.0) * math.log(x) - math.lgamma(a))
        nxt = x - f / dens if dens > 0 else math.nan
        if not (lo < nxt < hi) or not math.isfinite(nxt):
            nxt = (lo + hi) / 2.0 if math.isfinite(hi) else 2.0 * x
        if abs(nxt - x) <= 1e-15 * x:
            x = nxt
            break
        x = nxt
    return 2.0 * x


def _erfinv(y: float) -> float:
    """Inverse error function: M. Giles' approximation (2010) refined by two Newton
    steps on math.erf (only the starting point of the chi-square Newton iteration)."""
    w = -math.log((1.0 - y) * (1.0 + y))
    if w < 5.0:
        w -= 2.5
        x = 2.81022636e-08
        for c in (3.43273939e-07, -3.5233877e-06, -4.39150654e-06, 0.00021858087,
                  -0.00125372503, -0.00417768164, 0.246640727, 1.50140941):
            x = c + x * w
    else:
        w = math.sqrt(w) - 3.0
        x = -0.000200214257
        for c in (0.000100950558, 0.00134934322, -0.00367342844, 0.00573950773,
                  -0.0076224613, 0.00943887047, 1.00167406, 2.83297682):
            x = c + x * w
    x *= y
    for _ in range(2):
        x -= (math.erf(x) - y) / (2.0 / math.sqrt(math.pi) * math.exp(-x * x))
    return x


_CHI2_CACHE: dict[int, float] = {}


def _chi2_999(dof: int) -> float:
    if dof not in _CHI2_CACHE:
        _CHI2_CACHE[dof] = chi2_quantile(0.999, dof)
    return _CHI2_CACHE[dof]


def combine(blocks) -> PointEstimate:
    """Mean of equal-length block estimates, with uncertainty from residual and scatter.

    ``blocks`` is a list of single-block estimates or one estimate with a block axis
    (from :meth:`Demodulator.blocks`).
    """
    if isinstance(blocks, BlockEstimate):
        z_all, dc_all, ss_all = blocks.z, blocks.dc, blocks.residual_ss
        dof1, unit_u = blocks.dof, blocks.unit_u
    else:
        z_all = np.stack([e.z for e in blocks])         # (B, C, H)
        dc_all = np.stack([e.dc for e in blocks])
        ss_all = np.stack([e.residual_ss for e in blocks])
        dof1, unit_u = blocks[0].dof, blocks[0].unit_u
    b = z_all.shape[0]
    z = z_all.mean(axis=0)
    dc = dc_all.mean(axis=0)
    dof = dof1 * b
    if dof > 0:
        sigma = np.sqrt(ss_all.sum(axis=0) / dof)
    else:
        sigma = np.full(dc.shape, np.nan)
    u_noise = sigma[:, None] * unit_u[None, :] / np.sqrt(b)
    if b >= 2:
        dev = np.abs(z_all - z) ** 2
        u_scatter = np.sqrt(dev.sum(axis=0) / (b * (b - 1)))
        # for white noise, 2 sum_b |dz_b|^2 / u_block^2 ~ chi2(2 (B - 1)), u_block^2 = B u^2
        with np.errstate(divide="ignore", invalid="ignore"):
            q = 2.0 * dev[:, :, 0].sum(axis=0) / (u_noise[:, 0] ** 2 * b)
        excess = (q > _chi2_999(2 * (b - 1))) | ~np.isfinite(u_noise[:, 0])
        # scatter at round-off level is not a finding
        excess &= u_scatter[:, 0] > 1e-10 * np.abs(z[:, 0])
    else:
        u_scatter = np.full(z.shape, np.nan)
        excess = np.zeros(z.shape[0], dtype=bool)
    u = np.where(excess[:, None] | ~np.isfinite(u_noise), u_scatter, u_noise)
    u = np.where(np.isfinite(u), u, np.inf)
    return PointEstimate(z=z, u=u, u_noise=u_noise, u_scatter=u_scatter, dc=dc,
                         sigma=sigma, excess=excess)
