"""Harmonic-balance predictions of Lur'e loops: the periodic steady state with H harmonics.

The loop is cut open at its nonlinearity ``w = phi(x)`` as in
:mod:`sinelab.identify.describing`: every signal is ``s = S0(f) i + Sw(f) w`` and the
nonlinearity's input ``x = T0(f) i + G(f) w``. Under the excitation ``i = A sin(theta)``,
``theta = 2 pi f t``, the steady state is periodic; written with the orders ``k = 0..H``
(DC, odd and even),

    x(theta) = X_0 + sum_k Im(X_k exp(j k theta)),     k = 1..H

(the phasor convention of :mod:`sinelab.sweep.demod`: ``X_k = a_k + j b_k`` for
``a_k sin + b_k cos``, against the excitation's phase, so ``I_1 = A`` is real and a
block's phasor is its frequency response times its input's). Harmonic balance asks

    R_k = X_k - T0(k f) I_k - G(k f) W_k(X) = 0,     I_1 = A, I_k = 0 otherwise,

with ``W_k`` the same harmonics of ``phi(x(theta))``, computed by alternating frequency
and time (AFT): ``x`` on ``N`` equally spaced phases per period (an inverse real FFT),
``phi`` sample by sample, a real FFT back. The real unknowns are packed as
``y = [X_0, Re X_1, Im X_1, ..., Re X_H, Im X_H]`` (``2H + 1``; ``X_0`` is real). The
residual is in the unit of the nonlinearity's input. Newton's method (damped by
backtracking on the residual norm) solves it, started from the describing-function
solution (with ``H = 1`` and an odd nonlinearity the HB solution is the DF solution);
every loop signal's harmonics then follow as ``S_k = S0(k f) I_k + Sw(k f) W_k``.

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

Harmonics at or above Nyquist in the ``"discrete"`` model. The simulated loop runs sample
by sample: ``w[n] = phi(x[n])``. If ``x[n] = x~(n/fs)`` for a ``1/f``-periodic function
``x~``, then ``w[n]`` is the sampling of the periodic ``phi(x~(t))``, and each of its
harmonics, sampled, is a sampled sinusoid of frequency ``k f``, which a discrete block
answers with its response ``H(exp(j 2 pi k f / fs))`` at ``k f`` whatever ``k``: the
aliased response, periodic in ``f`` with period ``fs``. So the HB equations with the
discrete blocks' response at every ``k f`` are exact for the sampled loop as ``H`` grows,
Nyquist or not; only their convergence in ``H`` is slower above Nyquist, where the
discrete responses stop rolling off. ``x~`` between the samples is then not what an
analogue loop would do, but it is never observed: the channels are its samples. (The
measured harmonics stop below Nyquist; :func:`predict_plan_hb` leaves those orders NaN
as the measurement does.)

``model = "continuous"`` uses the continuous transfer functions (the paper's model).

A pole of ``G`` at DC (an integrator in the loop) makes the DC balance ``W_0 = 0`` (the
integrator holds whatever DC of ``x`` that needs); that row of the residual is then
``-|G(f)| W_0``, and every signal's DC is ``(Sw / G)(0) X_0``.

Limits: a solution is a periodic steady state with finitely many harmonics; an ideal
relay in a fast loop may chatter or slide (many switches per period), which no
truncated HB represents: Newton then stalls and the solution says ``converged=False``.
Stability of a solution (Hill's method, Floquet) and continuation through folds are
:mod:`sinelab.identify.hb_continuation`'s, on this module's residual and Jacobians.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from sinelab.data.errors import ConfigError
from sinelab.data.frf import FRFPoint

from .describing import linearise, solve
from .predict import PREDICTION_EXTRA

#: per-point diagnostics of an HB prediction: the DF layout, the HB residual and iterations
HB_PREDICTION_EXTRA = PREDICTION_EXTRA + (("hb_residual", "f8", ""),
                                          ("hb_iterations", "i8", "1"))
#: most harmonics accepted
MAX_HARMONICS = 1000
#: relative step of the frequency derivative (central difference of the linear part)
FREQUENCY_STEP = 1e-6
#: the DC responses of a loop with a pole at DC are taken at this fraction of f
DC_STEP = 1e-7


@dataclass(frozen=True, eq=False)
class _Linear:
    """The loop cut open at the orders 0..H of one frequency: ``s0``, ``sw`` (H+1, S),
    ``t0``, ``g`` (H+1,); ``dc_ratio`` (S,) when ``G`` has a pole at DC, else None."""

    s0: np.ndarray
    sw: np.ndarray
    t0: np.ndarray
    g: np.ndarray
    signals: tuple
    dc_ratio: np.ndarray | None


def default_samples(harmonics: int) -> int:
    """Phase-grid samples per period for ``harmonics``: a power of two >= 16 (H + 1), >= 512."""
    return max(512, 1 << math.ceil(math.log2(16 * (harmonics + 1))))


@dataclass(frozen=True, eq=False)
class HBSolution:
    """A harmonic-balance solution at one frequency and excitation amplitude.

    Attributes
    ----------
    frequency_hz, amplitude : float
        Excitation frequency (Hz) and peak amplitude (the excited input's unit).
    harmonics : int
        ``H``: orders 0..H.
    x : ndarray, complex, shape (H+1,)
        The nonlinearity input's harmonics, order 0 (DC, real) to H, phasors against the
        excitation's phase (see the module docstring), its unit.
    signals : dict of str to ndarray, complex, shape (H+1,)
        Every loop signal's harmonics, the same way.
    residual_norm : float
        Euclidean norm of the final residual (the nonlinearity input's unit).
    iterations : int
        Newton steps taken.
    converged : bool
        Whether the residual fell below the tolerance.
    """

    frequency_hz: float
    amplitude: float
    harmonics: int
    x: np.ndarray
    signals: dict[str, np.ndarray]
    residual_norm: float
    iterations: int
    converged: bool

    def thd(self, signal: str, orders: int | None = None) -> float:
        """``sqrt(sum_{k=2..orders} |S_k|^2) / |S_1|`` of ``signal`` (all orders by default)."""
        s = self.signals[signal]
        top = self.harmonics if orders is None else min(int(orders), self.harmonics)
        return float(np.sqrt(np.sum(np.abs(s[2:top + 1]) ** 2)) / np.abs(s[1]))


def _check_harmonics(harmonics) -> int:
    if (isinstance(harmonics, bool) or not isinstance(harmonics, (int, np.integer))
            or not 1 <= harmonics <= MAX_HARMONICS):
        raise ConfigError(f"harmonics = {harmonics!r}: must be an integer from 1 to "
                          f"{MAX_HARMONICS}")
    return int(harmonics)


def _check_model(model) -> str:
    if model not in ("discrete", "continuous"):
        raise ConfigError(f"model = {model!r}: must be 'discrete' or 'continuous'")
    return model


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
    """A nonlinearity spec -> a _Memoryless or the Relay itself."""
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


class HBSystem:
    """Harmonic-balance equations of a Lur'e loop under one sinusoidal excitation.

    Parameters
    ----------
    loop, program : Loop, Program
        The loop and its compilation at the simulator's rate (its discrete blocks).
    excitation : str
        The driven input (``"i"``).
    harmonics : int
        ``H >= 1``: the orders 0..H are balanced.
    model : {"discrete", "continuous"}
        The simulator's exact discrete blocks, or the continuous transfer functions.
    nonlinearity : None, Nonlinearity, callable, (phi, dphi) or object with ``phi``
        None: the loop's own. A callable is ``phi(x)`` (vectorised), differentiated by
        central differences; a pair or an object's ``derivative`` gives ``phi'`` itself.
        A loop without nonlinearity is solved as linear (``phi = 0`` at the excitation).
    samples : int, optional
        Phase-grid samples per period of the AFT (``>= 2H + 2``); default
        :func:`default_samples`.
    """

    def __init__(self, loop, program, *, excitation: str, harmonics: int,
                 model: str = "discrete", nonlinearity=None, samples: int | None = None):
        self.harmonics = h = _check_harmonics(harmonics)
        self.model = _check_model(model)
        if samples is None:
            samples = default_samples(h)
        if (isinstance(samples, bool) or not isinstance(samples, (int, np.integer))
                or samples < 2 * h + 2):
            raise ConfigError(f"samples = {samples!r}: must be an integer >= 2 harmonics + 2 "
                              f"= {2 * h + 2}")
        self.samples = n = int(samples)
        if loop.nonlinearity is None:
            if nonlinearity is not None:
                raise ConfigError(f"loop {loop.name!r} has no nonlinearity element to put "
                                  f"nonlinearity = {nonlinearity!r} in")
            from dataclasses import replace

            from sinelab.instruments.loop import NonlinearElement
            from sinelab.instruments.models import DeadZone

            if excitation not in loop.inputs:
                raise ConfigError(f"excitation {excitation!r} is not an input of the loop; "
                                  "inputs: " + ", ".join(loop.inputs))
            loop_nl = replace(loop, nonlinearity=NonlinearElement(excitation, "__w__",
                                                                  DeadZone(0.0, 0.0)))
            spec = loop_nl.nonlinearity.nonlinearity
        else:
            loop_nl = loop
            spec = loop.nonlinearity.nonlinearity if nonlinearity is None else nonlinearity
        self.loop, self.program, self.excitation = loop, program, excitation
        self._loop_nl = loop_nl
        self.nonlinearity = spec
        self._nl = _resolve_nonlinearity(spec)
        self._is_relay = not isinstance(self._nl, _Memoryless)
        # validates the excitation and the model; gives the signal names
        lin = linearise(loop_nl, program, [1.0], excitation=excitation, model=model)
        self.signals = tuple(s for s in lin.signals if s != "__w__")
        self.nl_input, self.nl_output = lin.nl_input, lin.nl_output
        self.n_unknowns = 2 * h + 1
        self._theta = 2.0 * np.pi * np.arange(n) / n
        k = np.arange(1, h + 1)
        # Jacobian index tables: packed row/column i <-> (order, kind), kind 0 sin, 1 cos
        order = np.concatenate(([0], np.repeat(k, 2)))
        kind = np.concatenate(([1], np.tile([0, 1], h)))
        self._jk = (order[:, None], order[None, :], kind[:, None], kind[None, :])
        self._scale = np.full(self.n_unknowns, 2.0)
        self._scale[0] = 1.0                                     # W = scale * <w, b> / N
        self._cache: OrderedDict[float, Any] = OrderedDict()
        self._prepared: dict[float, Any] = {}

    @classmethod
    def from_instrument(cls, instrument, *, excitation, harmonics, model="discrete",
                        nonlinearity=None, samples=None):
        """The HB system of a simulated instrument (via :func:`~.predict.loop_of`)."""
        from .predict import loop_of

        loop, program = loop_of(instrument)
        return cls(loop, program, excitation=excitation, harmonics=harmonics, model=model,
                   nonlinearity=nonlinearity, samples=samples)

    def __repr__(self) -> str:
        return (f"HBSystem(loop={self.loop.name!r}, harmonics={self.harmonics}, "
                f"model={self.model!r}, samples={self.samples})")

    # -- packing -------------------------------------------------------------------------
    def pack(self, x: np.ndarray) -> np.ndarray:
        """Complex harmonics (H+1,) -> real ``[X0, Re X1, Im X1, ...]`` (2H+1,); ``Im X0``
        is dropped (a real signal's DC is real)."""
        x = np.asarray(x, dtype=complex)
        if x.shape != (self.harmonics + 1,):
            raise ConfigError(f"x has shape {x.shape}: must be ({self.harmonics + 1},)")
        y = np.empty(self.n_unknowns)
        y[0] = x[0].real
        y[1::2] = x[1:].real
        y[2::2] = x[1:].imag
        return y

    def unpack(self, y: np.ndarray) -> np.ndarray:
        """Real packed (2H+1,) -> complex harmonics (H+1,)."""
        y = np.asarray(y, dtype=float)
        if y.shape != (self.n_unknowns,):
            raise ConfigError(f"y has shape {y.shape}: must be ({self.n_unknowns},)")
        x = np.empty(self.harmonics + 1, dtype=complex)
        x[0] = y[0]
        x[1:] = y[1::2] + 1j * y[2::2]
        return x

    # -- the linear part -----------------------------------------------------------------
    def _linearised(self, frequency_hz: float) -> _Linear:
        f = float(frequency_hz)
        if not (np.isfinite(f) and f > 0):
            raise ConfigError(f"frequency_hz = {frequency_hz!r}: must be a number > 0 (Hz)")
        hit = self._prepared.get(f)
        if hit is None:
            hit = self._cache.get(f)
        if hit is not None:
            return hit
        return self.prepare([f], keep=False)[0]

    def prepare(self, frequency_hz, *, keep: bool = True) -> list:
        """Compute the linear part at the orders 0..H of every frequency in one vectorised
        pass (a plan's frequencies before solving them); ``keep`` holds them until the
        next ``prepare``, else they join a small cache of the latest frequencies."""
        f = np.atleast_1d(np.asarray(frequency_hz, dtype=float))
        if f.ndim != 1 or np.any(~np.isfinite(f)) or np.any(f <= 0):
            raise ConfigError(f"frequency_hz = {frequency_hz!r}: must be numbers > 0 (Hz)")
        n_k = self.harmonics + 1
        grid = np.concatenate((np.outer(f, np.arange(n_k)).ravel(), DC_STEP * f))
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            lin = linearise(self._loop_nl, self.program, grid, excitation=self.excitation,
                            model=self.model)
        ix = lin.index(self.nl_input)
        nf = f.size
        s0_all = lin.s0[: nf * n_k].reshape(nf, n_k, -1)
        sw_all = lin.sw[: nf * n_k].reshape(nf, n_k, -1)
        s0_dc, sw_dc = lin.s0[nf * n_k:], lin.sw[nf * n_k:]
        out = []
        if keep:
            self._prepared = {}
        for j, fj in enumerate(f):
            s0, sw = s0_all[j].copy(), sw_all[j].copy()
            ratio = None
            if abs(sw_dc[j, ix]) > 1e4 * max(np.max(np.abs(sw[1:, ix])), 1e-300):
                # a pole of G at DC (an integrator in the loop): the DC balance is W_0 = 0,
                # every signal's DC is (Sw / G)(0) X_0 (the integrator holds what it needs)
                ratio = (sw_dc[j] / sw_dc[j, ix]).real
                s0[0], sw[0] = s0_dc[j], sw_dc[j]
            elif not (np.all(np.isfinite(s0[0])) and np.all(np.isfinite(sw[0]))):
                s0[0], sw[0] = s0_dc[j], sw_dc[j]       # a pole elsewhere: the limit
            s0[0], sw[0] = s0[0].real, sw[0].real
            g = sw[:, ix].copy()
            entry = _Linear(s0=s0, sw=sw, t0=s0[:, ix].copy(), g=g,
                            signals=lin.signals, dc_ratio=ratio)
            out.append(entry)
            if keep:
                self._prepared[float(fj)] = entry
            else:
                self._cache[float(fj)] = entry
                if len(self._cache) > 16:
                    self._cache.popitem(last=False)
        return out

    def linear_part(self, frequency_hz: float) -> tuple[np.ndarray, np.ndarray]:
        """``T0(k f)`` and ``G(k f)`` for ``k = 0..H``, complex (H+1,) each (DC real)."""
        lin = self._linearised(frequency_hz)
        return lin.t0.copy(), lin.g.copy()

    @staticmethod
    def _gmul(g: np.ndarray, a: np.ndarray) -> np.ndarray:
        """``G(k f)`` times packed harmonics ``a`` (2H+1,) or rows of them (2H+1, M): the
        block-diagonal real form of the complex products, without a matrix."""
        out = np.empty_like(a)
        re = g[1:].real.reshape((-1,) + (1,) * (a.ndim - 1))
        im = g[1:].imag.reshape(re.shape)
        out[0] = g[0].real * a[0]
        out[1::2] = re * a[1::2] - im * a[2::2]
        out[2::2] = im * a[1::2] + re * a[2::2]
        return out

    # -- the nonlinearity in the frequency domain ---------------------------------------
    def _x_time(self, y: np.ndarray) -> np.ndarray:
        """``x`` on the phase grid (N,) from packed ``y`` (an inverse real FFT)."""
        n = self.samples
        c = np.zeros(n // 2 + 1, dtype=complex)
        c[0] = n * y[0]
        c[1:self.harmonics + 1] = -0.5j * n * (y[1::2] + 1j * y[2::2])
        return np.fft.irfft(c, n)

    def _w(self, y: np.ndarray) -> np.ndarray:
        """Packed harmonics of phi(x(theta)) (2H+1,)."""
        if self._is_relay:
            return self._relay(y)[0]
        x = self._x_time(y)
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

    def w_harmonics(self, x: np.ndarray) -> np.ndarray:
        """Harmonics (H+1,) of ``phi(x(theta))`` for the input's harmonics ``x`` (H+1,), by
        the AFT (the relay: exactly, from its switching phases)."""
        return self.unpack(self._w(self.pack(x)))

    def _dw(self, y: np.ndarray) -> np.ndarray:
        """d W / d y, (2H+1, 2H+1)."""
        if self._is_relay:
            return self._relay(y)[1]
        x = self._x_time(y)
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
        x = self._x_time(y)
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

    # -- the equations -------------------------------------------------------------------
    def _forcing(self, t0: np.ndarray, amplitude: float) -> np.ndarray:
        out = np.zeros(self.n_unknowns)
        out[1], out[2] = (t0[1] * amplitude).real, (t0[1] * amplitude).imag
        return out

    def residual(self, y, frequency_hz: float, amplitude: float) -> np.ndarray:
        """``R = X - T0 I - G W(X)``, packed like ``y`` (the nonlinearity input's unit).

        With a pole of ``G`` at DC (an integrator in the loop) the DC row is
        ``-|G(f)| W_0``: the integrator's balance ``W_0 = 0``, scaled to the same unit."""
        y = np.asarray(y, dtype=float)
        lin = self._linearised(frequency_hz)
        w = self._w(y)
        r = y - self._forcing(lin.t0, amplitude) - self._gmul(lin.g, w)
        if lin.dc_ratio is not None:
            r[0] = -abs(lin.g[1]) * w[0]
        return r

    def jacobian(self, y, frequency_hz: float, amplitude: float) -> np.ndarray:
        """``d R / d y``, (2H+1, 2H+1)."""
        y = np.asarray(y, dtype=float)
        lin = self._linearised(frequency_hz)
        dw = self._dw(y)
        jac = np.eye(self.n_unknowns) - self._gmul(lin.g, dw)
        if lin.dc_ratio is not None:
            jac[0] = -abs(lin.g[1]) * dw[0]
        return jac

    def dresidual_dparameter(self, y, frequency_hz, amplitude, which: str) -> np.ndarray:
        """``d R / d frequency_hz`` (a central difference: ``W`` does not depend on the
        frequency at fixed ``y``, only the linear part does) or ``d R / d amplitude``
        (exact)."""
        y = np.asarray(y, dtype=float)
        if which == "amplitude":
            return -self._forcing(self._linearised(frequency_hz).t0, 1.0)
        if which != "frequency":
            raise ConfigError(f"which = {which!r}: must be 'frequency' or 'amplitude'")
        f = float(frequency_hz)
        h = FREQUENCY_STEP * f
        return (self.residual(y, f + h, amplitude) - self.residual(y, f - h, amplitude)) / (2 * h)

    # -- solving -------------------------------------------------------------------------
    def _df_function(self):
        if self._is_relay:
            return self._nl.describing_function
        if self._nl.df is not None:
            return self._nl.df
        # a user function: N(a) by the AFT of phi(a sin theta)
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

    def df_solutions(self, frequency_hz: float, amplitude: float) -> np.ndarray:
        """Every describing-function solution's packed start (K, 2H+1), ascending in the
        amplitude at the nonlinearity (the linear solution when there is none)."""
        from .describing import LinearisedLoop

        ll = self._linearised(frequency_hz)
        t0, g = ll.t0, ll.g
        lin = LinearisedLoop(frequency_hz=np.array([float(frequency_hz)]), signals=ll.signals,
                             s0=ll.s0[1:2], sw=ll.sw[1:2], nl_input=self.nl_input,
                             nl_output=self.nl_output, model=self.model)
        sol = solve(lin, self._df_function(), [float(amplitude)])
        gains = sol.gain[0, 0][np.isfinite(sol.amplitude[0, 0])]
        if gains.size == 0:
            gains = np.zeros(1, dtype=complex)
        x1 = t0[1] * amplitude / (1.0 - gains * g[1])
        out = np.zeros((gains.size, self.n_unknowns))
        out[:, 1], out[:, 2] = x1.real, x1.imag
        return out

    def df_start(self, frequency_hz, amplitude, *, branch: int = 0) -> np.ndarray:
        """The packed start from the DF solution (``branch``: index among the solutions,
        ascending in amplitude; 0 the smallest, -1 the largest)."""
        starts = self.df_solutions(frequency_hz, amplitude)
        return starts[min(branch, starts.shape[0] - 1) if branch >= 0 else branch]

    def solve(self, frequency_hz, amplitude, *, start=None, tol=1e-12, max_iter=50) -> HBSolution:
        """Newton's method with backtracking from ``start`` (packed ``y``; default the DF
        start). Converged when ``|R| <= tol * max(|y|, |T0(f)| A)``."""
        f, a = float(frequency_hz), float(amplitude)
        if not (np.isfinite(a) and a > 0):
            raise ConfigError(f"amplitude = {amplitude!r}: must be a number > 0")
        y = self.df_start(f, a) if start is None else np.array(start, dtype=float)
        if y.shape != (self.n_unknowns,):
            raise ConfigError(f"start has shape {y.shape}: must be ({self.n_unknowns},)")
        ref = abs(self._linearised(f).t0[1]) * a
        r = self.residual(y, f, a)
        rn = float(np.linalg.norm(r))
        it = 0
        converged = rn <= tol * max(np.linalg.norm(y), ref)
        while not converged and it < max_iter:
            it += 1
            jac = self.jacobian(y, f, a)
            try:
                dy = np.linalg.solve(jac, -r)
            except np.linalg.LinAlgError:
                dy = np.linalg.lstsq(jac, -r, rcond=None)[0]
            lam = 1.0
            while True:
                y_new = y + lam * dy
                r_new = self.residual(y_new, f, a)
                rn_new = float(np.linalg.norm(r_new))
                if rn_new <= (1.0 - 1e-4 * lam) * rn or lam < 1.0 / 1024:
                    break
                lam *= 0.5
            stalled = rn_new >= rn and lam < 1.0 / 1024
            y, r, rn = y_new, r_new, rn_new
            converged = rn <= tol * max(np.linalg.norm(y), ref)
            if stalled:
                break
        return self.solution(y, f, a, residual_norm=rn, iterations=it, converged=converged)

    def solution(self, y, frequency_hz, amplitude, *, tol=1e-9, residual_norm=None,
                 iterations=0, converged=None) -> HBSolution:
        """The :class:`HBSolution` of a packed ``y``: every signal's harmonics (``converged``
        when the residual is below ``tol`` relative, unless given)."""
        y = np.asarray(y, dtype=float)
        f, a = float(frequency_hz), float(amplitude)
        lin = self._linearised(f)
        if residual_norm is None:
            residual_norm = float(np.linalg.norm(self.residual(y, f, a)))
        if converged is None:
            converged = residual_norm <= tol * max(np.linalg.norm(y), abs(lin.t0[1]) * a)
        wp = self._w(y)
        w = np.empty(self.harmonics + 1, dtype=complex)
        w[0] = wp[0]
        w[1:] = wp[1::2] + 1j * wp[2::2]
        exc = np.zeros(self.harmonics + 1, dtype=complex)
        exc[1] = a
        sig = lin.s0 * exc[:, None] + lin.sw * w[:, None]       # (H+1, S)
        if lin.dc_ratio is not None:
            sig[0] = lin.dc_ratio * y[0]
        out = {s: sig[:, j].copy() for j, s in enumerate(lin.signals) if s != "__w__"}
        return HBSolution(frequency_hz=f, amplitude=a, harmonics=self.harmonics,
                          x=self.unpack(y), signals=out, residual_norm=float(residual_norm),
                          iterations=int(iterations), converged=bool(converged))


# -- sweep plans ------------------------------------------------------------------------


def predict_plan_hb(instrument, plan, responses, *, harmonics: int, model="discrete",
                    samples: int | None = None):
    """HB predictions of one sweep plan, as :func:`~.predict.predict_plan` gives the DF's.

    Returns ``(points, solutions)``: FRFPoints in the plan's order, every channel's phasors
    of the orders ``1 .. plan.integration.harmonics + 1`` from the HB (NaN above ``H`` and
    at or above Nyquist, as a measurement leaves them), its DC, its THD from those orders,
    the responses from the first harmonics; and the :class:`HBSolution` per point. Each
    point starts from the previous point's solution, so up and down sweeps follow their
    branch through a jump region the way a measurement does; the first point starts from
    the smallest-amplitude DF solution (a sweep starts from rest). A point whose Newton
    iteration fails from there is retried from every DF solution (the closest converged
    one to the previous point is kept). ``diagnostics``: ``nl_amplitude`` is ``|X_1|``,
    ``solutions`` the number of DF solutions there, ``hb_residual`` and ``hb_iterations``.
    """
    system = HBSystem.from_instrument(instrument, excitation=plan.excitation_channel,
                                      harmonics=harmonics, model=model, samples=samples)
    program = system.program
    f = plan.frequency_hz
    amps = plan.amplitude
    from .describing import LinearisedLoop

    prepared = system.prepare(f)
    lin = LinearisedLoop(frequency_hz=f, signals=prepared[0].signals,
                         s0=np.array([e.s0[1] for e in prepared]),
                         sw=np.array([e.sw[1] for e in prepared]), nl_input=system.nl_input,
                         nl_output=system.nl_output, model=model)
    df_count = solve(lin, system._df_function(), amps, per_row=True).count[:, 0]
    record = dict(program.record)
    fs = program.sample_rate_hz
    orders = plan.integration.harmonics + 1
    sols: list[HBSolution] = []
    points = []
    prev = None
    for k in range(f.size):
        start = system.df_start(f[k], amps[k]) if prev is None else prev
        sol = system.solve(f[k], amps[k], start=start)
        if not sol.converged:
            ref = start if prev is None else prev
            tried = [system.solve(f[k], amps[k], start=y0)
                     for y0 in system.df_solutions(f[k], amps[k])]
            tried = [s for s in tried if s.converged]
            if tried:
                sol = min(tried, key=lambda s: np.linalg.norm(system.pack(s.x) - ref))
        prev = system.pack(sol.x)
        sols.append(sol)
        points.append(_frf_point(k, sol, df_count[k], responses, record, fs, orders))
    return points, sols


def _frf_point(k, sol: HBSolution, count, responses, record, fs, orders) -> FRFPoint:
    ph, un, dc, zero, thd = {}, {}, {}, {}, {}
    order = np.arange(1, orders + 1)
    valid = (order <= sol.harmonics) & (order * sol.frequency_hz < 0.5 * fs)
    for ch, sig in record.items():
        s = sol.signals[sig]
        z = np.full(orders, np.nan + 0j)
        z[valid] = s[order[valid]]
        ph[ch], un[ch] = z, np.where(valid, 0.0, np.nan)
        dc[ch], zero[ch] = float(s[0].real), 0.0
        hz = z[1:][valid[1:]]
        with np.errstate(divide="ignore", invalid="ignore"):
            thd[ch] = (float(np.sqrt(np.sum(np.abs(hz) ** 2)) / np.abs(z[0])) if hz.size
                       else float("nan"))
    resp = {}
    for r in responses:
        num = sol.signals[record.get(r.numerator, r.numerator)][1]
        den = sol.signals[record.get(r.denominator, r.denominator)][1]
        resp[r.name] = complex(r.sign * num / den)
    return FRFPoint(
        index=k, frequency_hz=sol.frequency_hz, amplitude=sol.amplitude, phasor=ph,
        uncertainty=un, dc=dc, noise_rms=zero, thd=thd,
        snr_db={c: float("inf") for c in ph}, response=resp,
        response_uncertainty={r.name: 0.0 for r in responses},
        settled=sol.converged, transient=0.0, settle_s=0.0, integration_s=0.0,
        settle_blocks=0, flags={},
        extra={"nl_amplitude": float(abs(sol.x[1])), "solutions": int(count),
               "hb_residual": sol.residual_norm, "hb_iterations": sol.iterations})


class HBPredictor:
    """The HB prediction of one sweep plan, as campaigns store it beside each sweep (the
    interface of :class:`~.predict.PlanPredictor`)."""

    extra = HB_PREDICTION_EXTRA

    def __init__(self, harmonics: int, model: str = "discrete"):
        self.harmonics = _check_harmonics(harmonics)
        self.model = _check_model(model)
        self.attrs = {"kind": "prediction", "model": self.model,
                      "method": "harmonic balance", "harmonics": self.harmonics}

    def __repr__(self) -> str:
        return f"HBPredictor(harmonics={self.harmonics}, model={self.model!r})"

    def __call__(self, instrument, plan, responses) -> list[FRFPoint]:
        return predict_plan_hb(instrument, plan, responses, harmonics=self.harmonics,
                               model=self.model)[0]
