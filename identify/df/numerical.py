"""Numerical describing functions of any static or hysteretic nonlinearity.

The describing function of an element ``w = phi(x)`` is the complex gain of the first
harmonic of its output for the input ``x = a sin(theta)``::

    N(a) = (b1 + j a1) / a,   b1 = (1/pi) ∫ w sin(theta) dtheta,
                              a1 = (1/pi) ∫ w cos(theta) dtheta   (over one period)

the convention of :mod:`sinelab.instruments.models` and of python-control: an output that
lags the input (a relay with hysteresis) has a negative imaginary part.

Method
------
**Reduction.** For a memoryless ``phi``, ``phi(a sin theta) cos theta`` is the derivative
of ``Phi(a sin theta)/a`` (``Phi`` an antiderivative of ``phi``), so ``a1 = 0`` exactly and is
not integrated; and the falling half-period repeats the rising one (``theta -> pi - theta``
leaves ``sin theta`` unchanged), so ``N(a) = (2/(pi a)) ∫_{-pi/2}^{pi/2} phi(a sin theta)
sin theta dtheta``, halved once more to ``[0, pi/2]`` when the caller says ``phi`` is odd.
A rate-independent hysteretic element is a static function on each branch (rising, from
``-a`` to ``a``; falling, back), so the same machinery integrates ``w (sin + j cos)`` over
the two branches of one period, ``theta`` in ``[-pi/2, 3pi/2]``.

**Quadrature.** The integrand has kinks (a dead zone, a saturation) or jumps (a relay) at
``theta = asin(x_k / a)``, a different place for every amplitude. A trapezoid rule (what
python-control uses, 100 points) converges only as ``h^2`` at a kink and ``h`` at a jump.
Here every amplitude gets its own globally adaptive integration, but all amplitudes advance
together, vectorised: each pass evaluates ``phi`` once, in one array call, on the nodes
of every interval still to be refined, of every amplitude; then, per amplitude, it halves
each interval whose error estimate exceeds its share (``tol / number of intervals``) of
the amplitude's tolerance ``max(rtol |I|, atol, 50 eps ∫|integrand|)``. An amplitude stops
when the sum of its estimates meets its tolerance, so its cost does not depend on the
other amplitudes. The rule on each interval is 17-point Clenshaw-Curtis (both interval
ends among the nodes; smooth pieces are exact to rounding at once); its error estimate is
4 times the largest of the Chebyshev coefficients ``c_12..c_16`` of the interpolant
through the same 17 samples, which bounds the true error of a kink or a jump anywhere in
the interval (Gonnet's "explicit interpolant" estimate; the constants below say which
simpler estimates failed and why). An interval holding a kink or jump is halved 20-40
times. Kinks at ``x = 0`` fall on an interval end (``theta = 0``) and cost nothing.

**Breakpoints.** Kinks the caller knows can be passed as ``breakpoints`` (x values): they
become interval ends, so a piecewise-smooth ``phi`` converges in one pass (51 samples per
amplitude for a dead zone). With 8 or more amplitudes and none given, a pilot run on the
largest amplitude alone (cut 8-fold per pass, to a tolerance of 1e-13) finds where a
memoryless ``phi`` has kinks, since they sit at the same ``x`` for every amplitude, and
hands narrow brackets around them to all amplitudes as breakpoints. Breakpoints only add
interval ends: a wrong one costs samples, never accuracy. For 1000 amplitudes of a dead
zone this cuts the samples per amplitude from about 950 to 140.

Features of ``phi`` narrower than the spacing of the samples, with no effect on the samples
(a narrow pulse), cannot be seen by any sampling method: pass them as ``breakpoints``.

Rejected alternatives: ``scipy.integrate.quad_vec`` with the amplitudes as the vector
dimension shares one set of intervals between all amplitudes, so every amplitude pays for
every other one's kinks: 0.1 s for 10 and 0.7 s for 100 amplitudes of a dead zone at
rtol 1e-10 (this module: 1.3 and 1.8 ms); ``scipy.integrate.quad`` per amplitude is a
Python loop over scalar calls; trusting kinks located in ``x`` beforehand is fragile
(here the pilot only proposes interval ends, the adaptive integration still checks).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from sinelab.data.errors import ConfigError, SinelabError
from sinelab.instruments.models import Nonlinearity, Relay

__all__ = ["DescribingFunctionError", "NumericDF", "describing_function"]


class DescribingFunctionError(SinelabError, ArithmeticError):
    """The adaptive integration did not reach the requested tolerance."""


def _interpolatory(nodes: np.ndarray, tail) -> np.ndarray:
    """Weights of the interpolatory rule on ``nodes`` in [-1, 1] and the rows taking the
    samples to the Chebyshev coefficients ``tail`` of their interpolant: (n, 1 + len(tail))."""
    n = nodes.size
    inv = np.linalg.inv(np.polynomial.chebyshev.chebvander(nodes, n - 1))
    moments = np.zeros(n)  # ∫ T_j over [-1, 1]: 2 / (1 - j^2) for even j, 0 for odd
    moments[::2] = 2.0 / (1.0 - np.arange(0, n, 2) ** 2)
    return np.concatenate(((moments @ inv)[:, None], inv[list(tail)].T), axis=1)


# The rule on each interval: the 17 Clenshaw-Curtis nodes cos(k pi / 16), both interval
# ends among them, the two end nodes moved 1e-12 half-widths inside (so a jump sitting on
# an interval end, sign(x) at theta = 0 or a relay threshold passed as a breakpoint, is
# sampled from the interval's own side), with the interpolatory weights of exactly these
# nodes (exact to degree 16). Its error estimate is _KAPPA times the largest of the
# Chebyshev coefficients c_12..c_16 of the interpolant through the same 17 samples
# (Gonnet's "explicit interpolant" estimate): for a kink or a jump anywhere in the
# interval the true error is at most 1.03 resp. 1.8 times that largest coefficient
# (checked on 20001 kink positions). Two cheaper estimates failed here: |K15 - G7| (the
# Gauss-Kronrod nodes miss the interval ends, so a dead-zone kink between the last node
# and an end was invisible: error 1e-5, estimate 0), and |CC17 - CC9|, which for a kink
# vanishes at some kink positions (up to 5000 times too small; a 1e-9 error slipped
# through at 2 of 1000 amplitudes).
_NODES = np.cos(np.arange(17) * np.pi / 16)
_NODES[[0, -1]] *= 1.0 - 1e-12
_W = _interpolatory(_NODES, range(12, 17))
_W_HI = _W[:, 0]
_KAPPA = 4.0

_EPS = np.finfo(float).eps
#: from this many amplitudes on, a pilot run first learns where phi has kinks
_PILOT_MIN = 8
#: the pilot homes in on the kinks closer than the amplitudes need, so that the brackets
#: it hands on are narrow for smaller amplitudes too
_PILOT_RTOL = 1e-13


@dataclass(frozen=True, eq=False)
class NumericDF:
    """A describing function and how it was obtained.

    Attributes
    ----------
    amplitude : ndarray
        Input amplitudes ``a`` (input unit), the shape the caller gave.
    value : ndarray of complex
        ``N(a)``, same shape (output unit per input unit).
    error : ndarray
        Estimated absolute error of ``value`` (0 for a closed form).
    evaluations : int
        Number of points at which ``phi`` was evaluated (0 for a closed form).
    method : str
        ``"closed-form"``, ``"static"``, ``"static-odd"`` or ``"hysteretic"``.
    """

    amplitude: np.ndarray
    value: np.ndarray
    error: np.ndarray
    evaluations: int
    method: str


def _amplitudes(amplitudes) -> np.ndarray:
    try:
        a = np.asarray(amplitudes, dtype=float)
    except (TypeError, ValueError):
        raise ConfigError(f"amplitudes = {amplitudes!r}: must be numbers > 0") from None
    bad = ~(np.isfinite(a) & (a > 0))
    if bad.any():
        i = np.unravel_index(int(np.flatnonzero(bad.ravel())[0]), a.shape) if a.ndim else ()
        where = f"amplitudes[{', '.join(map(str, i))}]" if a.ndim else "amplitudes"
        raise ConfigError(
            f"{where} = {float(a[i])!r}: every amplitude must be a finite number > 0")
    return a


def _tolerance(name: str, value: float) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (
            np.isfinite(value) and value >= 0):
        raise ConfigError(f"{name} = {value!r}: must be a number >= 0")
    return float(value)


class _Caller:
    """Call ``phi`` on a 1-D array; fall back to element-wise calls if it is not
    vectorised (raises TypeError/ValueError on an array, or returns the wrong shape)."""

    def __init__(self, phi: Callable, what: str):
        self.phi = phi
        self.what = what
        self.vectorised: bool | None = None
        self.count = 0

    def _elementwise(self, x: np.ndarray) -> np.ndarray:
        phi = self.phi
        return np.vectorize(lambda v: float(np.squeeze(phi(v))), otypes=[float])(x)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        self.count += x.size
        if self.vectorised is None:
            try:
                y = np.asarray(self.phi(x), dtype=float)
                self.vectorised = y.shape == x.shape
            except (TypeError, ValueError):
                self.vectorised = False
            if not self.vectorised:
                y = self._elementwise(x)
        elif self.vectorised:
            y = np.asarray(self.phi(x), dtype=float)
            if y.shape != x.shape:
                raise ConfigError(f"{self.what} returned shape {y.shape} for an input of "
                                  f"shape {x.shape}: it must return one value per sample")
        else:
            y = self._elementwise(x)
        if not np.all(np.isfinite(y)):
            k = int(np.flatnonzero(~np.isfinite(y))[0])
            raise ConfigError(f"{self.what} returned {float(y[k])!r} at x = {float(x[k])!r}: "
                              "the describing function needs finite values")
        return y


def _static_evaluator(call: _Caller, amps: np.ndarray):
    def evaluate(idx, theta):
        s = np.sin(theta)
        x = amps[idx][:, None] * s
        w = call(x.ravel()).reshape(x.shape)
        # w cos(theta) is not integrated (a1 = 0), only watched: see _rule
        return w * s, w * np.cos(theta)
    return evaluate


def _hysteretic_evaluator(call: _Caller, amps: np.ndarray):
    half = 0.5 * np.pi

    def evaluate(idx, theta):
        w = np.empty(theta.shape)
        order = np.argsort(idx, kind="stable")
        cuts = np.flatnonzero(np.diff(idx[order])) + 1
        for rows in np.split(order, cuts):
            a = amps[idx[rows[0]]]
            t = theta[rows].ravel()
            o = np.argsort(t)
            ts = t[o]
            nr = int(np.searchsorted(ts, half))
            # reach +a and -a first (the element forgets its past at an extremum), then
            # sweep the rising nodes up, reach +a, sweep the falling nodes down
            seq = np.concatenate(([a, -a], a * np.sin(ts[:nr]), [a], a * np.sin(ts[nr:])))
            y = call(seq)
            vals = np.concatenate((y[2:2 + nr], y[3 + nr:]))
            out = np.empty_like(vals)
            out[o] = vals
            w[rows] = out.reshape(len(rows), -1)
        return w * (np.sin(theta) + 1j * np.cos(theta)), None
    return evaluate


def _rule(evaluate, idx, lo, hi):
    """The 17-point value, error estimate and ∫|g| of each interval ``[lo, hi]``.

    The error estimate comes from the Chebyshev tail of the integrand ``g`` and, for a
    static element, also of its companion ``w cos(theta)``: at ``theta = 0`` the factor
    ``sin(theta)`` hides which branch of ``phi`` the end sample belongs to (a saturation
    kink just right of 0, at a large amplitude, was otherwise missed), ``cos(theta)``
    shows it.
    """
    half = 0.5 * (hi - lo)
    theta = (0.5 * (hi + lo))[:, None] + half[:, None] * _NODES
    g, watch = evaluate(idx, theta)
    kk = g @ _W
    tail = np.max(np.abs(kk[:, 1:]), axis=1)
    if watch is not None:
        tail = np.maximum(tail, np.max(np.abs(watch @ _W[:, 1:]), axis=1))
    absint = (np.abs(g) @ _W_HI) * half
    return kk[:, 0] * half, _KAPPA * tail * half, absint


def _sum(idx, v, n):
    if np.iscomplexobj(v):
        return np.bincount(idx, v.real, n) + 1j * np.bincount(idx, v.imag, n)
    return np.bincount(idx, v, n)


def _adaptive(evaluate, n, edges, rtol, atol_int, max_intervals, final=None, split=2):
    """Integrate ``evaluate`` for ``n`` amplitudes over the rows of ``edges`` (n, k+1).

    An interval to refine is cut into ``split`` equal parts: 2 needs the fewest samples,
    more needs fewer passes (cheaper when the per-pass overhead dominates, as for one
    amplitude). Returns the integrals, their error estimates and which amplitudes failed;
    appends the retired intervals ``(lo, hi, err)`` to the list ``final`` if one is given.
    """
    lo = edges[:, :-1].ravel()
    hi = edges[:, 1:].ravel()
    idx = np.repeat(np.arange(n), edges.shape[1] - 1)
    keep = hi > lo
    idx, lo, hi = idx[keep], lo[keep], hi[keep]
    val, err, aint = _rule(evaluate, idx, lo, hi)
    value = np.zeros(n, dtype=val.dtype)
    error = np.zeros(n)
    failed = np.zeros(n, dtype=bool)
    while idx.size:
        tot = _sum(idx, val, n)
        terr = np.bincount(idx, err, n)
        tol = np.maximum(np.maximum(rtol * np.abs(tot), atol_int),
                         50.0 * _EPS * np.bincount(idx, aint, n))
        cnt = np.bincount(idx, minlength=n)
        ok = terr <= tol
        refine = ~ok[idx] & (err > tol[idx] / np.maximum(cnt[idx], 1))
        # an interval too narrow to cut (or too many intervals) is a failure
        splittable = refine & ((hi - lo) > 16 * _EPS * np.maximum(np.abs(lo), 1.0))
        can = np.bincount(idx, splittable, n) > 0
        stuck = (cnt > 0) & ~ok & (~can | (cnt >= max_intervals))
        retire = (cnt > 0) & (ok | stuck)
        value[retire] = tot[retire]
        error[retire] = terr[retire]
        failed |= stuck
        live = ~retire[idx]
        if final is not None:
            final.append((lo[~live], hi[~live], err[~live]))
        sel = live & splittable
        rest = live & ~splittable
        frac = np.arange(split + 1) / split
        cuts = lo[sel, None] + (hi[sel] - lo[sel])[:, None] * frac
        cuts[:, -1] = hi[sel]
        cidx = np.repeat(idx[sel], split)
        clo = cuts[:, :-1].ravel()
        chi = cuts[:, 1:].ravel()
        if cidx.size:
            cv, ce, ca = _rule(evaluate, cidx, clo, chi)
        else:
            cv, ce, ca = val[:0], err[:0], aint[:0]
        idx = np.concatenate((idx[rest], cidx))
        lo = np.concatenate((lo[rest], clo))
        hi = np.concatenate((hi[rest], chi))
        val = np.concatenate((val[rest], cv))
        err = np.concatenate((err[rest], ce))
        aint = np.concatenate((aint[rest], ca))
    return value, error, failed


def _learn_breakpoints(evaluate, amp, base, rtol, atol_int, max_intervals):
    """Where one (pilot) amplitude's integration had to refine deeply, as ``x`` values.

    A static ``phi`` has its kinks at the same ``x`` for every amplitude. The pilot run
    (the largest amplitude, which sees all of them) cuts its way down to each kink; the
    narrowest interval(s) of each such nest bracket the kink, and the two ends, mapped to
    ``x``, are handed to all amplitudes as breakpoints. They only add interval ends, so
    they cannot make a result wrong; a wrong guess costs a few samples.
    """
    final: list = []
    _adaptive(evaluate, 1, base[None, :], rtol, atol_int, max_intervals, final, split=8)
    lo, hi, err = (np.concatenate(parts) for parts in zip(*final))
    o = np.argsort(lo)
    lo, hi, err = lo[o], hi[o], err[o]
    w = hi - lo
    deep = w < (base[1] - base[0]) / 32768.0
    if not deep.any():
        return np.zeros(0)
    # runs of consecutive deep intervals, one nest around each kink
    starts = np.flatnonzero(deep & ~np.concatenate(([False], deep[:-1])))
    ends = np.flatnonzero(deep & ~np.concatenate((deep[1:], [False]))) + 1
    xs = []
    for i, j in zip(starts, ends):
        # the narrowest intervals are siblings; the kink is in the one with the largest
        # error estimate (or, on a boundary between two, in both)
        narrow = np.flatnonzero(w[i:j] <= 1.5 * np.min(w[i:j])) + i
        kink = narrow[err[narrow] >= 0.01 * np.max(err[narrow])]
        xs.extend((lo[kink[0]], hi[kink[-1]]))
    return amp * np.sin(np.asarray(xs))


def _closed_form(nl: Nonlinearity) -> bool:
    return type(nl).describing_function is not Nonlinearity.describing_function


def describing_function(phi, amplitudes, *, rtol: float = 1e-10, atol: float = 0.0,
                        odd: bool = False, hysteretic: bool | None = None,
                        breakpoints=None, numeric: bool = False,
                        max_intervals: int = 4000, learn: bool = True,
                        full_output: bool = False):
    """Describing function ``N(a)`` of any nonlinearity, by adaptive quadrature.

    Parameters
    ----------
    phi : callable or Nonlinearity
        A memoryless element: a vectorised function of ``x`` (called with 1-D float arrays,
        returning an array of the same shape). A function that is not vectorised (raises
        TypeError or ValueError on an array, or returns a scalar) is detected on the first
        call and then called through ``np.vectorize``, one Python call per sample: slow.
        With ``hysteretic=True``, a rate-independent element with memory: a callable
        taking input samples in time order (1-D array) and returning the output samples,
        starting from the same state on every call; it must forget its past when the input
        reaches an extremum (relays, backlash, play operators, Preisach models do). A
        :class:`~sinelab.instruments.models.Nonlinearity` gives its closed form when it
        has one (unless ``numeric``), else its ``phi`` is integrated (a ``Relay`` with
        hysteresis as a hysteretic element).
    amplitudes : array_like
        Input amplitudes ``a`` > 0 (input unit), any shape.
    rtol, atol : float
        Per amplitude, stop when the estimated error of ``N(a)`` is below
        ``max(rtol |N(a)|, atol)`` (or 50 machine epsilons of ``∫|integrand|``).
    odd : bool
        ``phi(-x) = -phi(x)``: integrate a quarter period only (about half the work).
        Not checked: a wrong claim gives a wrong answer. Ignored for a hysteretic element.
    hysteretic : bool, optional
        ``phi`` has memory (see ``phi``). Default False, or True for a ``Relay`` with
        hysteresis.
    breakpoints : array_like, optional
        ``x`` values (input unit) where ``phi`` or its slope jumps, if known; they become
        interval ends, so a piecewise-smooth ``phi`` converges in one pass.
    numeric : bool
        Integrate a ``Nonlinearity`` even when it has a closed form.
    max_intervals : int
        Most intervals one amplitude may use.
    learn : bool
        With 8 or more amplitudes of a memoryless ``phi`` and no ``breakpoints`` given,
        first integrate the largest
        amplitude alone, closer than ``rtol``, to learn where ``phi`` has kinks, and hand
        them to all amplitudes as breakpoints: a speed-up (about 6 times for 1000
        amplitudes of a dead zone) that can only add interval ends, never loosen the
        tolerance.
    full_output : bool
        Return a :class:`NumericDF` (with error estimates) instead of the values.

    Returns
    -------
    ndarray of complex or NumericDF
        ``N(a)``, shape of ``amplitudes`` (output unit per input unit). Exactly real for a
        memoryless element.

    Raises
    ------
    ConfigError
        An amplitude <= 0 or not finite, a bad tolerance, or ``phi`` returning
        non-finite values or the wrong shape.
    DescribingFunctionError
        The tolerance was not reached within ``max_intervals`` (or the intervals became
        too narrow to halve): ``phi`` may be discontinuous in too many places, or ``rtol``
        below what rounding allows.

    Examples
    --------
    >>> n = describing_function(lambda x: x**3, [1.0, 2.0])   # 3 a^2 / 4
    >>> bool(np.allclose(n, [0.75, 3.0], rtol=1e-12))
    True
    """
    a = _amplitudes(amplitudes)
    rtol = _tolerance("rtol", rtol)
    atol = _tolerance("atol", atol)
    if (isinstance(max_intervals, bool) or not isinstance(max_intervals, int)
            or max_intervals < 4):
        raise ConfigError(f"max_intervals = {max_intervals!r}: must be an integer >= 4")
    if isinstance(phi, Nonlinearity):
        if _closed_form(phi) and not numeric:
            v = np.asarray(phi.describing_function(a), dtype=complex).reshape(a.shape)
            if not full_output:
                return v
            return NumericDF(amplitude=a, value=v, error=np.zeros(a.shape), evaluations=0,
                             method="closed-form")
        if hysteretic is None:
            hysteretic = isinstance(phi, Relay) and phi.hysteresis > 0
        what = f"{type(phi).__name__}.phi"
        phi = phi.phi
    elif not callable(phi):
        raise ConfigError(f"phi = {phi!r}: must be a callable or a Nonlinearity")
    else:
        what = "phi"
    hysteretic = bool(hysteretic)
    flat = a.ravel()
    n = flat.size
    call = _Caller(phi, what)
    if hysteretic:
        base = np.array([-0.5, 0.0, 0.5, 1.0, 1.5]) * np.pi
        lo_end, hi_end, scale, method = -0.5 * np.pi, 1.5 * np.pi, 1.0 / np.pi, "hysteretic"
        evaluate = _hysteretic_evaluator(call, flat)
    elif odd:
        base = np.array([0.0, 0.25, 0.5]) * np.pi
        lo_end, hi_end, scale, method = 0.0, 0.5 * np.pi, 4.0 / np.pi, "static-odd"
        evaluate = _static_evaluator(call, flat)
    else:
        base = np.array([-0.5, -0.25, 0.0, 0.25, 0.5]) * np.pi
        lo_end, hi_end, scale, method = -0.5 * np.pi, 0.5 * np.pi, 2.0 / np.pi, "static"
        evaluate = _static_evaluator(call, flat)
    edges = np.broadcast_to(base, (n, base.size))
    xb = np.zeros(0)
    if breakpoints is not None:
        xb = np.atleast_1d(np.asarray(breakpoints, dtype=float)).ravel()
        if not np.all(np.isfinite(xb)):
            raise ConfigError(f"breakpoints = {breakpoints!r}: must be finite numbers")
    if n >= _PILOT_MIN and not hysteretic and learn and breakpoints is None:
        pilot = flat[[int(np.argmax(flat))]]
        xb = np.concatenate((xb, _learn_breakpoints(
            _static_evaluator(call, pilot), pilot[0], base, min(rtol, _PILOT_RTOL),
            atol * pilot[0] / scale, max_intervals)))
    if xb.size:
        tb = np.arcsin(np.clip(xb[None, :] / flat[:, None], -1.0, 1.0))
        if hysteretic:  # each x is crossed once rising and once falling
            tb = np.concatenate((tb, np.pi - tb), axis=1)
        tb = np.clip(tb, lo_end, hi_end)
        edges = np.concatenate((edges, tb), axis=1)
    edges = np.sort(edges, axis=1)
    if n == 0:
        value, error, failed = np.zeros(0, complex), np.zeros(0), np.zeros(0, bool)
    else:
        atol_int = atol * flat / scale
        value, error, failed = _adaptive(evaluate, n, edges, rtol, atol_int, max_intervals)
    value = (scale / flat) * value
    error = (scale / flat) * error
    if failed.any():
        k = int(np.flatnonzero(failed)[0])
        raise DescribingFunctionError(
            f"describing_function: rtol = {rtol:g} not reached at {int(failed.sum())} of {n} "
            f"amplitude(s) (first a = {float(flat[k])!r}, estimated error {error[k]:.3g} of "
            f"|N| = {abs(value[k]):.3g}) within max_intervals = {max_intervals}; phi may jump "
            "in too many places (pass breakpoints, raise max_intervals or rtol)")
    value = np.asarray(value, dtype=complex).reshape(a.shape)
    if not full_output:
        return value
    return NumericDF(amplitude=a, value=value, error=error.reshape(a.shape),
                     evaluations=call.count, method=method)
