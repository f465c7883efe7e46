"""The harmonic-balance equations of a Lur'e loop: :class:`HBSystem` and :class:`HBSolution`.

:mod:`sinelab.identify.hb.predict`'s docstring derives the equations ``R_k = X_k - T0(k f)
I_k - G(k f) W_k(X) = 0``, the phasor convention, the packing of the unknowns, the
discrete model above Nyquist and the DC balance of a loop with an integrator. Here: the
system (packing, the loop's linear part at the orders ``0..H``, the residual, its
Jacobians, the describing-function starts, Newton's method) and its solution. The
nonlinearity's harmonics and their Jacobian (the AFT, the relay's exact switching) are
the system's :class:`~sinelab.identify.hb.aft.AFT`; predictions of sweep plans are
:func:`sinelab.identify.hb.predict.predict_plan_hb`'s.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any

import numpy as np
from sinelab.data.errors import ConfigError

from sinelab.instruments.base import require_loop

from sinelab.identify.df.describing import (LinearisedLoop, check_linear_model, linearise,
                                            solve, zero_nonlinearity_loop)
from sinelab.identify.hb.aft import AFT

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
        excitation's phase (see :mod:`sinelab.identify.hb.predict`), its unit.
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


def check_harmonics(harmonics) -> int:
    """``harmonics`` as an int if it is an integer from 1 to :data:`MAX_HARMONICS`, else a
    ConfigError naming the parameter."""
    if (isinstance(harmonics, bool) or not isinstance(harmonics, (int, np.integer))
            or not 1 <= harmonics <= MAX_HARMONICS):
        raise ConfigError(f"harmonics = {harmonics!r}: must be an integer from 1 to "
                          f"{MAX_HARMONICS}")
    return int(harmonics)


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

    Attributes
    ----------
    aft : AFT
        The nonlinearity in the frequency domain (:class:`~sinelab.identify.hb.aft.AFT`):
        its harmonics ``W(y)``, their Jacobian and its describing function.
    """

    def __init__(self, loop, program, *, excitation: str, harmonics: int,
                 model: str = "discrete", nonlinearity=None, samples: int | None = None):
        self.harmonics = h = check_harmonics(harmonics)
        self.model = check_linear_model(model)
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
            if excitation not in loop.inputs:
                raise ConfigError(f"excitation {excitation!r} is not an input of the loop; "
                                  "inputs: " + ", ".join(loop.inputs))
            loop_nl = zero_nonlinearity_loop(loop, excitation)
            spec = loop_nl.nonlinearity.nonlinearity
        else:
            loop_nl = loop
            spec = loop.nonlinearity.nonlinearity if nonlinearity is None else nonlinearity
        self.loop, self.program, self.excitation = loop, program, excitation
        self._loop_nl = loop_nl
        self.nonlinearity = spec
        self.aft = AFT(spec, h, n)
        # validates the excitation and the model; gives the signal names
        lin = linearise(loop_nl, program, [1.0], excitation=excitation, model=model)
        self.signals = tuple(s for s in lin.signals if s != "__w__")
        self.nl_input, self.nl_output = lin.nl_input, lin.nl_output
        self.n_unknowns = 2 * h + 1
        self._cache: OrderedDict[float, Any] = OrderedDict()
        self._prepared: dict[float, Any] = {}

    @classmethod
    def from_instrument(cls, instrument, *, excitation, harmonics, model="discrete",
                        nonlinearity=None, samples=None):
        """The HB system of a simulated instrument (its loop and program:
        :func:`sinelab.instruments.base.require_loop`)."""
        loop, program = require_loop(instrument)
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
        w = self.aft.w(y)
        r = y - self._forcing(lin.t0, amplitude) - self._gmul(lin.g, w)
        if lin.dc_ratio is not None:
            r[0] = -abs(lin.g[1]) * w[0]
        return r

    def jacobian(self, y, frequency_hz: float, amplitude: float) -> np.ndarray:
        """``d R / d y``, (2H+1, 2H+1)."""
        y = np.asarray(y, dtype=float)
        lin = self._linearised(frequency_hz)
        dw = self.aft.dw(y)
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
    def df_function(self):
        """The nonlinearity's describing function ``N(a)`` (:meth:`AFT.df_function
        <sinelab.identify.hb.aft.AFT.df_function>`)."""
        return self.aft.df_function()

    def w_harmonics(self, x: np.ndarray) -> np.ndarray:
        """Harmonics (H+1,) of ``phi(x(theta))`` for the input's harmonics ``x`` (H+1,), by
        the AFT (the relay: exactly, from its switching phases)."""
        return self.unpack(self.aft.w(self.pack(x)))

    def df_solutions(self, frequency_hz: float, amplitude: float) -> np.ndarray:
        """Every describing-function solution's packed start (K, 2H+1), ascending in the
        amplitude at the nonlinearity (the linear solution when there is none)."""
        ll = self._linearised(frequency_hz)
        t0, g = ll.t0, ll.g
        lin = LinearisedLoop(frequency_hz=np.array([float(frequency_hz)]), signals=ll.signals,
                             s0=ll.s0[1:2], sw=ll.sw[1:2], nl_input=self.nl_input,
                             nl_output=self.nl_output, model=self.model)
        sol = solve(lin, self.df_function(), [float(amplitude)])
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
        wp = self.aft.w(y)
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
