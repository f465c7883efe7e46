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

from dataclasses import dataclass

import numpy as np

from sinelab.sweep.quantiles import chi2_quantile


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
        self._drift: np.ndarray | None = None
        self._check: np.ndarray | None = None
        self._orders = np.arange(1, self.h + 1)

    def drift_leak(self) -> np.ndarray:
        """What a slow drift through a block adds to its fundamental, per unit of its slope
        and curvature: ``[Z(t), Z(t^2)]`` (local phase), the fit's fundamental of the
        block's own time ``t`` (in blocks, centred: -1/2..1/2) and of ``t^2`` (less its
        mean). A drift ``a0 + a1 t + a2 t^2`` through a block (a mode far below the
        excitation frequency ringing, a lag decaying, a drifting offset) puts ``a1 Z(t) +
        a2 Z(t^2)`` into it; the constant goes into the fit's DC."""
        if self._drift is None:
            t = (np.arange(self.n) - (self.n - 1) / 2.0) / self.n
            polys = np.stack((t, t * t - np.mean(t * t)))
            coef = polys @ self.basis.T @ self.ginv
            self._drift = coef[:, 1] + 1j * coef[:, self.h + 1]
        return self._drift

    def dc_filter(self) -> np.ndarray:
        """The fit's constant as one filter, shape (N,): ``data @ filter`` is a block's DC."""
        return np.ascontiguousarray(self.basis.T @ self.ginv[:, 0])

    def check_filter(self) -> np.ndarray:
        """What the steady-state check needs of a block, as three filters, shape (N, 3):
        the fundamental's local real and imaginary parts and the DC, exactly as
        :meth:`blocks` gives them, at three products a sample instead of ``1 + 2H``
        (the harmonics are demodulated for the integrated blocks only)."""
        if self._check is None:
            h = self.h
            self._check = np.ascontiguousarray(self.basis.T @ self.ginv[:, [1, h + 1, 0]])
        return self._check

    def fundamental_filter(self) -> np.ndarray:
        """The fit's fundamental as one linear filter, shape (N, 2): ``data @ filter`` gives
        the local phasor's real and imaginary parts exactly as :meth:`block` does (the
        rows of ``ginv`` that make the fundamental, applied to the basis), at two products
        per sample instead of ``1 + 2H``."""
        h = self.h
        return np.ascontiguousarray(self.basis.T @ self.ginv[:, [1, h + 1]])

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
