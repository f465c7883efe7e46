"""Linear time-invariant blocks and their exact sampled-data discretisation.

A continuous transfer function ``num(s)/den(s) · exp(-s·delay_s)`` driven through a
zero-order hold (a DAC holding each sample for one period ``T``) and sampled every ``T`` is
*exactly* a discrete-time system. With the delay split as ``delay_s = d·T + tau`` (``d``
whole samples, ``0 <= tau < T``), the state update is (Franklin, Powell & Workman, *Digital
Control of Dynamic Systems*, §4.3.4, the modified z-transform)::

    x[k+1] = Phi x[k] + Gamma0 u[k-d] + Gamma1 u[k-d-1]
    Phi    = exp(A T)
    Gamma0 = ∫_0^{T-tau} exp(A s) ds B
    Gamma1 = exp(A (T-tau)) ∫_0^{tau} exp(A s) ds B

which for ``tau = 0`` is scipy's ``cont2discrete(..., method="zoh")`` followed by ``z^-d``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sinelab.data.errors import ConfigError


def _phi_gamma(a: np.ndarray, b: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """``exp(A h)`` and ``∫_0^h exp(A s) ds B`` from one augmented matrix exponential."""
    from scipy.linalg import expm

    n = a.shape[0]
    m = np.zeros((n + 1, n + 1))
    m[:n, :n] = a * h
    m[:n, n] = b * h
    e = expm(m)
    return e[:n, :n], e[:n, n]


@dataclass(frozen=True)
class TransferFunction:
    """A continuous-time transfer function with an optional input delay.

    Parameters
    ----------
    numerator, denominator : tuple of float
        Polynomial coefficients in descending powers of ``s``.
    delay_s : float
        Pure time delay in seconds (>= 0).
    """

    numerator: tuple[float, ...]
    denominator: tuple[float, ...]
    delay_s: float = 0.0

    def __post_init__(self) -> None:
        num = np.trim_zeros(np.asarray(self.numerator, dtype=float), "f")
        den = np.trim_zeros(np.asarray(self.denominator, dtype=float), "f")
        if den.size == 0:
            raise ConfigError(f"denominator = {list(self.denominator)!r}: must not be all zeros")
        if num.size == 0:
            raise ConfigError(f"numerator = {list(self.numerator)!r}: must not be all zeros")
        if num.size > den.size:
            raise ConfigError(
                f"numerator = {list(self.numerator)!r}: degree {num.size - 1} exceeds the "
                f"denominator's {den.size - 1}; the transfer function must be proper"
            )
        if not (self.delay_s >= 0 and np.isfinite(self.delay_s)):
            raise ConfigError(f"delay_s = {self.delay_s!r}: must be a number >= 0 (s)")
        object.__setattr__(self, "numerator", tuple(float(v) for v in num))
        object.__setattr__(self, "denominator", tuple(float(v) for v in den))

    def poles(self) -> np.ndarray:
        return np.roots(self.denominator)

    def is_stable(self) -> bool:
        p = self.poles()
        return bool(np.all(p.real < 0))

    def freqresp(self, frequency_hz) -> np.ndarray:
        """Complex response at ``frequency_hz`` (array, Hz) of the continuous system."""
        s = 2j * np.pi * np.asarray(frequency_hz, dtype=float)
        return (np.polyval(self.numerator, s) / np.polyval(self.denominator, s)
                * np.exp(-s * self.delay_s))

    def discretise(self, sample_rate_hz: float) -> "DiscreteSS":
        """Exact ZOH discretisation at ``sample_rate_hz``, delay included (see module doc)."""
        from scipy.signal import tf2ss

        t = 1.0 / sample_rate_hz
        # Round the delay to whole samples when it is within 1e-9 of one, so that a delay
        # given as 2/fs in decimal is not split into 1 sample + 0.99999999 T.
        ratio = self.delay_s / t
        if abs(ratio - round(ratio)) < 1e-9:
            ratio = float(round(ratio))
        d = int(np.floor(ratio))
        tau = (ratio - d) * t
        a, b, c, dd = tf2ss(self.numerator, self.denominator)
        b = b[:, 0] if b.size else np.zeros(0)
        c = c[0] if c.size else np.zeros(0)
        d_ff = float(dd[0, 0]) if dd.size else 0.0
        n = a.shape[0]
        if n == 0:
            phi = np.zeros((0, 0))
            g0 = g1 = np.zeros(0)
        elif tau == 0.0:
            phi, g0 = _phi_gamma(a, b, t)
            g1 = np.zeros(n)
        else:
            phi, _ = _phi_gamma(a, b, t)
            phi_r, g0 = _phi_gamma(a, b, t - tau)
            _, gam_tau = _phi_gamma(a, b, tau)
            g1 = phi_r @ gam_tau
        # The feedthrough sees u((kT) - delay): u[k-d] for tau == 0, else u[k-d-1].
        d0, d1 = (d_ff, 0.0) if tau == 0.0 else (0.0, d_ff)
        return DiscreteSS(phi=phi, g0=g0, g1=g1, c=np.asarray(c, float), d0=d0, d1=d1,
                          delay_samples=d, sample_rate_hz=float(sample_rate_hz))


@dataclass(frozen=True, eq=False)
class DiscreteSS:
    """Discrete SISO state space with a whole-sample input delay (see module docstring).

    ``x[k+1] = phi x + g0 u[k-d] + g1 u[k-d-1]``, ``y[k] = c x + d0 u[k-d] + d1 u[k-d-1]``.
    """

    phi: np.ndarray
    g0: np.ndarray
    g1: np.ndarray
    c: np.ndarray
    d0: float
    d1: float
    delay_samples: int
    sample_rate_hz: float

    @property
    def order(self) -> int:
        return self.phi.shape[0]

    def freqresp(self, frequency_hz) -> np.ndarray:
        """Complex response ``H(exp(j 2 pi f / fs))`` at ``frequency_hz`` (array, Hz)."""
        f = np.atleast_1d(np.asarray(frequency_hz, dtype=float))
        z = np.exp(2j * np.pi * f / self.sample_rate_hz)
        n = self.order
        out = np.empty(f.shape, dtype=complex)
        eye = np.eye(n)
        for i, zi in enumerate(z):
            zinv = 1.0 / zi
            if n:
                x = np.linalg.solve(zi * eye - self.phi, self.g0 + self.g1 * zinv)
                h = self.c @ x
            else:
                h = 0.0
            out[i] = (h + self.d0 + self.d1 * zinv) * zinv ** self.delay_samples
        return out.reshape(np.shape(frequency_hz))
