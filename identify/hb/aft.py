"""The nonlinearity of a harmonic-balance system in the frequency domain (the AFT).

The equations, the phasor convention and the packing ``y = [X_0, Re X_1, Im X_1, ...]``
are derived in :mod:`sinelab.identify.hb.predict`. This module holds :class:`AFT`, which
an :class:`~sinelab.identify.hb.system.HBSystem` holds: a nonlinearity spec resolved
(``phi`` with its slope, or the relay itself) on the phase grid of ``samples`` points,
mapping packed harmonics ``y`` to the nonlinearity output's harmonics ``W(y)``, their
Jacobian ``dW/dy`` and the describing function ``N(a)``.

Jacobian: ``dW/dy = A diag(phi'(x)) B`` (``B`` synthesis, ``A`` analysis on the phase
grid), exact for the grid's residual: the dead zone's and the saturation's ``phi'`` are
piecewise constant; a user function gives its derivative or gets a central difference of
``phi`` at the grid points (``2`` extra evaluations, not ``2(2H+1)`` residuals). The
relay (output ``±M``, switching at ``±h``, with memory) is not sampled on a grid at all:
its output is a square wave, so its harmonics follow exactly from the switching phases
(the crossings of ``x`` with ``±h``, refined on the trigonometric polynomial),
``W_k = sum_e dv_e exp(-j k theta_e) / (pi k)``, and their derivatives from
``d theta_e / dy = -b(theta_e) / x'(theta_e)``; a grid would make the residual piecewise
constant in ``y`` and Newton blind.

Accuracy of the AFT: a nonlinearity with a kink (dead zone, saturation) has harmonics
falling like ``k^-2``; the grid folds those above ``N`` back, an error of about
``2 / N^2`` of the fundamental (``N = 512``: 1e-5, 7e-5 dB). ``samples`` raises ``N``.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from sinelab.data.errors import ConfigError


class _Memoryless:
    """``phi`` sampled on the phase grid, with ``phi'`` given or by central differences."""

    def __init__(self, phi: Callable, derivative: Callable | None, df: Callable | None):
        self.phi = phi
        self.derivative = derivative
        self.df = df

    def slope(self, x: np.ndarray) -> np.ndarray:
        if self.derivative is not None:
            return np.broadcast_to(np.asarray(self.derivative(x), dtype=float), x.shape)
        h = 1e-6 * max(float(np.max(np.abs(x))), 1e-300) if x.size else 1e-6
        return (np.asarray(self.phi(x + h), float) - np.asarray(self.phi(x - h), float)) / (2 * h)


def _deadzone_slope(nl):
    return lambda x: np.where(np.abs(x) > nl.delta, nl.alpha, 0.0)


def _saturation_slope(nl):
    return lambda x: np.where(np.abs(nl.alpha * x) < nl.limit, nl.alpha, 0.0)


def _resolve_nonlinearity(spec):
    """A nonlinearity spec -> a _Memoryless or the Relay itself (see :class:`AFT`)."""
    from sinelab.instruments.models import DeadZone, Nonlinearity, Relay, Saturation

    if isinstance(spec, Relay):
        return spec
    if isinstance(spec, DeadZone):
        return _Memoryless(spec.phi, _deadzone_slope(spec), spec.describing_function)
    if isinstance(spec, Saturation):
        return _Memoryless(spec.phi, _saturation_slope(spec), spec.describing_function)
    if isinstance(spec, tuple) and len(spec) == 2 and all(callable(f) for f in spec):
        return _Memoryless(spec[0], spec[1], None)
    if isinstance(spec, Nonlinearity) or (hasattr(spec, "phi") and callable(spec.phi)):
        deriv = getattr(spec, "derivative", None)
        df = getattr(spec, "describing_function", None)
        try:   # the base class's describing_function raises TypeError
            if df is not None:
                df(np.array([1.0]))
        except TypeError:
            df = None
        return _Memoryless(spec.phi, deriv if callable(deriv) else None, df)
    if callable(spec):
        return _Memoryless(spec, None, None)
    raise ConfigError(f"nonlinearity = {spec!r}: must be a sinelab Nonlinearity, a callable "
                      "phi(x), a pair (phi, dphi) of callables, or an object with phi(x)")


class AFT:
    """A nonlinearity's harmonics by alternating frequency and time, and their Jacobian.

    Parameters
    ----------
    nonlinearity : Nonlinearity, callable, (phi, dphi) or object with ``phi``
        The spec (see :class:`~sinelab.identify.hb.system.HBSystem`): a project
        nonlinearity (a relay is handled exactly, from its switching phases), ``phi(x)``
        (differentiated by central differences), a pair ``(phi, dphi)`` or an object with
        ``phi`` and optionally ``derivative``.
    harmonics : int
        ``H``: the orders 0..H; packed vectors have ``2H + 1`` entries.
    samples : int
        ``N``, phase-grid samples per period (``>= 2H + 2``).
    """

    def __init__(self, nonlinearity, harmonics: int, samples: int):
        self.nonlinearity = nonlinearity
        self.harmonics = h = int(harmonics)
        self.samples = n = int(samples)
        self.n_unknowns = 2 * h + 1
        self._nl = _resolve_nonlinearity(nonlinearity)
        self.is_relay = not isinstance(self._nl, _Memoryless)
        self._theta = 2.0 * np.pi * np.arange(n) / n
        k = np.arange(1, h + 1)
        # Jacobian index tables: packed row/column i <-> (order, kind), kind 0 sin, 1 cos
        order = np.concatenate(([0], np.repeat(k, 2)))
        kind = np.concatenate(([1], np.tile([0, 1], h)))
        self._jk = (order[:, None], order[None, :], kind[:, None], kind[None, :])
        self._scale = np.full(self.n_unknowns, 2.0)
        self._scale[0] = 1.0                                     # W = scale * <w, b> / N

    def __repr__(self) -> str:
        return (f"AFT(nonlinearity={self.nonlinearity!r}, harmonics={self.harmonics}, "
                f"samples={self.samples})")

    def df_function(self):
        """The describing function ``N(a)`` (vectorised): the relay's or the
        nonlinearity's own closed form, else (a user function) by the AFT of
        ``phi(a sin theta)`` on the phase grid."""
        if self.is_relay:
            return self._nl.describing_function
        if self._nl.df is not None:
            return self._nl.df
        sin = np.sin(self._theta)
        cos = np.cos(self._theta)
        phi = self._nl.phi
        n = self.samples

        def df(a):
            a = np.asarray(a, dtype=float)
            w = np.asarray(phi(a.reshape(-1, 1) * sin[None, :]), dtype=float)
            w1 = (2.0 / n) * (w @ sin + 1j * (w @ cos))
            return (w1 / a.reshape(-1)).reshape(a.shape)

        return df

    def x_time(self, y: np.ndarray) -> np.ndarray:
        """``x`` on the phase grid (N,) from packed ``y`` (an inverse real FFT)."""
        n = self.samples
        c = np.zeros(n // 2 + 1, dtype=complex)
        c[0] = n * y[0]
        c[1:self.harmonics + 1] = -0.5j * n * (y[1::2] + 1j * y[2::2])
        return np.fft.irfft(c, n)

    def w(self, y: np.ndarray) -> np.ndarray:
        """Packed harmonics of phi(x(theta)) (2H+1,) for packed ``y`` (2H+1,)."""
        if self.is_relay:
            return self._relay(y)[0]
        x = self.x_time(y)
        w = np.asarray(self._nl.phi(x), dtype=float)
        if w.shape != x.shape:
            raise ConfigError(f"nonlinearity {self.nonlinearity!r}: phi(x) returned shape "
                              f"{w.shape} for x of shape {x.shape}; it must be vectorised")
        c = np.fft.rfft(w)[: self.harmonics + 1] / self.samples
        out = np.empty(self.n_unknowns)
        out[0] = c[0].real
        wk = 2j * c[1:]
        out[1::2] = wk.real
        out[2::2] = wk.imag
        return out

    def dw(self, y: np.ndarray) -> np.ndarray:
        """d W / d y, (2H+1, 2H+1)."""
        if self.is_relay:
            return self._relay(y)[1]
        x = self.x_time(y)
        d = self._nl.slope(x)
        # <d b_i, b_j> / N from the DFT of d: products of sines and cosines of orders k, m
        # are sums of orders k - m and k + m (indices mod N: exact on the grid)
        n = self.samples
        dd = np.fft.fft(d) / n
        cj, sj = dd.real, -dd.imag              # (1/N) sum d cos(j theta), d sin(j theta)
        ki, kj, ti, tj = self._jk
        dif, tot = (ki - kj) % n, (ki + kj) % n
        cc = 0.5 * (cj[dif] + cj[tot])          # cos k cos m (order 0 is the constant: cos 0)
        ss = 0.5 * (cj[dif] - cj[tot])          # sin k sin m
        sc = 0.5 * (sj[tot] + sj[dif])          # sin k cos m
        cs = 0.5 * (sj[tot] - sj[dif])          # cos k sin m
        m = np.where(ti == 1, np.where(tj == 1, cc, cs), np.where(tj == 1, sc, ss))
        return self._scale[:, None] * m

    def _trig(self, theta: np.ndarray) -> np.ndarray:
        """Basis rows b(theta), (E, 2H+1), and their theta-derivatives."""
        k = np.arange(1, self.harmonics + 1)
        kt = np.outer(theta, k)
        b = np.empty((theta.size, self.n_unknowns))
        db = np.empty_like(b)
        b[:, 0], db[:, 0] = 1.0, 0.0
        b[:, 1::2], b[:, 2::2] = np.sin(kt), np.cos(kt)
        db[:, 1::2], db[:, 2::2] = k * np.cos(kt), -k * np.sin(kt)
        return b, db

    def _relay(self, y: np.ndarray):
        """A relay's packed harmonics and their Jacobian, exactly, from its switching phases."""
        relay = self._nl
        m, hyst = relay.amplitude, relay.hysteresis
        x = self.x_time(y)
        n = self.samples
        xn = np.roll(x, -1)
        rise = np.flatnonzero((x <= hyst) & (xn > hyst))        # x rises through +h: -> +M
        fall = np.flatnonzero((x >= -hyst) & (xn < -hyst))      # x falls through -h: -> -M
        idx = np.concatenate((rise, fall))
        level = np.concatenate((np.full(rise.size, hyst), np.full(fall.size, -hyst)))
        target = np.concatenate((np.ones(rise.size), -np.ones(fall.size)))
        step = 2.0 * np.pi / n
        lo = idx * step
        hi = lo + step
        # refine each crossing on the trigonometric polynomial: Newton, kept in its bracket
        # [lo, hi] (x - level changes sign there; a root may sit on either end)
        f_lo = x[idx] - level
        th = lo + step * f_lo / (x[idx] - xn[idx])
        for _ in range(40):
            b, db = self._trig(th)
            f = b @ y - level
            same = np.sign(f) == np.sign(f_lo)
            lo, f_lo = np.where(same, th, lo), np.where(same, f, f_lo)
            hi = np.where(same, hi, th)
            with np.errstate(divide="ignore", invalid="ignore"):
                new = th - f / (db @ y)
            new = np.where(np.isfinite(new) & (new >= lo) & (new <= hi), new, 0.5 * (lo + hi))
            new = np.where(f == 0, th, new)
            done = np.abs(new - th) <= 1e-15 * (2 * np.pi)
            th = new
            if np.all(done):
                break
        order = np.argsort(th)
        th, target = th[order], target[order]
        # the periodic state: level logic at theta = 0, then two passes over the events
        s = 1.0
        if x[0] > hyst:
            s = 1.0
        elif x[0] < -hyst:
            s = -1.0
        for t in target:
            s = t
        # now s is the state at the end of the period (= at its start)
        keep = []
        for e, t in enumerate(target):
            if t != s:
                keep.append(e)
                s = t
        th, target = th[keep], target[keep]
        h = self.harmonics
        out = np.zeros(self.n_unknowns)
        if th.size == 0:
            out[0] = m * s
            return out, np.zeros((self.n_unknowns, self.n_unknowns))
        values = m * target                      # value after each switch
        jumps = 2.0 * values                     # alternating +-M
        span = (np.roll(th, -1) - th) % (2.0 * np.pi)
        out[0] = np.sum(values * span) / (2.0 * np.pi)
        k = np.arange(1, h + 1)
        ph = np.exp(-1j * np.outer(th, k))       # (E, H)
        wk = (jumps[:, None] * ph).sum(axis=0) / (np.pi * k)
        out[1::2], out[2::2] = wk.real, wk.imag
        # d W / d theta_e, (2H+1, E)
        dth = np.zeros((self.n_unknowns, th.size))
        dth[0] = -jumps / (2.0 * np.pi)
        dk = -1j * jumps[:, None] * ph / np.pi   # (E, H)
        dth[1::2], dth[2::2] = dk.real.T, dk.imag.T
        b, db = self._trig(th)
        dtheta_dy = -b / (db @ y)[:, None]       # (E, 2H+1)
        jac = dth @ dtheta_dy
        return out, jac
