"""Describing-function predictions of Lur'e loops.

With the nonlinearity ``w = phi(x)`` replaced by its describing function ``N(a)`` (the
gain of the first harmonic for ``x = a sin wt``), the loop is linear at each frequency.
Cutting the loop open at the nonlinearity's output, every signal is affine in the
excitation ``i`` and in ``w``::

    s = S0(w) i + Sw(w) w,     x = T0 i + G w      (x: the nonlinearity's input)

so with ``w = N x``: ``x = T0 i / (1 - N G)`` and ``s = S0 i + Sw N x``. The amplitude
balance at the nonlinearity's input,

    a = i_hat |T0| / |1 - N(a) G|,

can have several solutions (jumps, hysteresis between up and down sweeps). They are all
found: ``F(a) = a |1 - N(a) G| - i_hat |T0|`` is evaluated on a fine logarithmic grid of
``a``, every sign change is bracketed and refined (Illinois regula falsi, vectorised over
all brackets). Each solution gives the predicted phasor of every loop signal, and so of
any response ratio (``C = "o/e"``, ``OL = "-o/u"``, ...).

Two linear models of the blocks: ``"discrete"``, the simulator's exact discrete-time
blocks (what a simulated sweep measures), and ``"continuous"``, the continuous transfer
functions (the paper's way); a ``zoh`` block's continuous model includes the hold's half
sample of delay ``exp(-s T/2)``, so the CD drive's continuous loop carries the paper's
full two-sample delay. :data:`LINEAR_MODELS` names them and :func:`check_linear_model`
checks a choice of them for every module of :mod:`sinelab.identify` (describing
functions, harmonic balance, Floquet stability, the fits); :func:`block_response` is one
block's response in either.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from sinelab.data.errors import ConfigError
from sinelab.data.frf import ResponseSpec

#: points per decade of the bracketing grid
GRID_PER_DECADE = 60
#: the grid spans this many decades around the linear amplitudes
GRID_MARGIN_DECADES = 4
#: the linear models of a loop's blocks: the simulator's exact discrete blocks, or the
#: continuous transfer functions
LINEAR_MODELS = ("discrete", "continuous")


def check_linear_model(value, parameter: str = "model") -> str:
    """``value`` if it is one of :data:`LINEAR_MODELS`, else a ConfigError naming
    ``parameter`` (the caller's Python parameter: ``model``, ``kind``, ``model_kind``)."""
    if not isinstance(value, str) or value not in LINEAR_MODELS:
        raise ConfigError(f"{parameter} = {value!r}: must be 'discrete' or 'continuous'")
    return value


@dataclass(frozen=True, eq=False)
class LinearisedLoop:
    """A Lur'e loop's per-frequency responses with the nonlinearity cut open.

    Attributes
    ----------
    frequency_hz : ndarray, shape (F,)
    signals : tuple of str
        All loop signals, the order of the last axis below.
    s0, sw : ndarray, complex, shape (F, S)
        Response of every signal to a unit excitation (``w = 0``) and to a unit ``w``
        (no excitation).
    nl_input, nl_output : str
        The nonlinearity's input and output signals.
    model : str
        ``"discrete"`` or ``"continuous"``.
    """

    frequency_hz: np.ndarray
    signals: tuple[str, ...]
    s0: np.ndarray
    sw: np.ndarray
    nl_input: str
    nl_output: str
    model: str

    def index(self, signal: str) -> int:
        try:
            return self.signals.index(signal)
        except ValueError:
            raise ConfigError(f"signal {signal!r} is not in the loop; signals: "
                              + ", ".join(self.signals)) from None

    @property
    def t0(self) -> np.ndarray:
        """Excitation -> nonlinearity input, with the nonlinearity cut open, (F,)."""
        return self.s0[:, self.index(self.nl_input)]

    @property
    def g(self) -> np.ndarray:
        """Nonlinearity output -> its input, (F,) (the paper's ``-G``)."""
        return self.sw[:, self.index(self.nl_input)]

    def signal_phasors(self, n: np.ndarray, rows=None) -> np.ndarray:
        """Phasors of every signal per unit excitation for DF gains ``n``.

        ``n`` has shape (F, ...) (or (len(rows), ...) with ``rows`` selecting
        frequencies); returns shape n.shape + (S,).
        """
        rows = slice(None) if rows is None else rows
        t0, g = self.t0[rows], self.g[rows]
        extra = (None,) * (np.ndim(n) - 1)
        with np.errstate(divide="ignore", invalid="ignore"):   # NaN-padded solutions
            x = t0[(...,) + extra] / (1.0 - n * g[(...,) + extra])
        w = n * x
        s0 = self.s0[rows][(slice(None),) + extra + (slice(None),)]
        sw = self.sw[rows][(slice(None),) + extra + (slice(None),)]
        return s0 + sw * w[..., None]


def block_response(block, program, f, model: str) -> np.ndarray:
    """A loop block's frequency response at ``f`` (Hz) in the linear ``model``: the
    program's discrete block, or the continuous transfer function (a ``zoh`` block with the
    hold's half sample of delay)."""
    if model == "discrete":
        return program.discrete[block.name].freqresp(f)
    h = block.tf.freqresp(f)
    if block.method == "zoh":
        h = h * np.exp(-1j * np.pi * f / program.sample_rate_hz)
    return h


def zero_nonlinearity_loop(loop, excitation: str):
    """``loop`` (which has no nonlinearity) with a zero one, ``__w__ = 0`` fed from the
    excitation, so that it is cut open and solved like a Lur'e loop: with a zero
    describing function the only solution is the linear response."""
    from dataclasses import replace

    from sinelab.instruments.loop import NonlinearElement
    from sinelab.instruments.models import DeadZone

    return replace(loop, nonlinearity=NonlinearElement(excitation, "__w__", DeadZone(0.0, 0.0)))


def linearise(loop, program, frequency_hz, *, excitation: str, model: str = "discrete"):
    """Cut ``loop`` open at its nonlinearity and solve it at every frequency.

    Parameters
    ----------
    loop : Loop
    program : Program
        The loop compiled at the simulator's sample rate (its discrete blocks).
    frequency_hz : array
    excitation : str
        The input signal driven (``"i"``).
    model : {"discrete", "continuous"}
    """
    check_linear_model(model)
    if loop.nonlinearity is None:
        raise ConfigError(f"loop {loop.name!r} has no nonlinearity to describe")
    if excitation not in loop.inputs:
        raise ConfigError(f"excitation {excitation!r} is not an input of the loop; inputs: "
                          + ", ".join(loop.inputs))
    f = np.atleast_1d(np.asarray(frequency_hz, dtype=float))
    signals = loop.signals
    idx = {s: k for k, s in enumerate(signals)}
    n_f, n_s = f.size, len(signals)
    m = np.zeros((n_f, n_s, n_s), dtype=complex)
    rhs = np.zeros((n_f, n_s, 2), dtype=complex)
    for k in range(n_s):
        m[:, k, k] = 1.0
    for s in loop.inputs:
        if s == excitation:
            rhs[:, idx[s], 0] = 1.0
    for b in loop.blocks:
        m[:, idx[b.output], idx[b.input]] -= block_response(b, program, f, model)
    for j in loop.junctions:
        for sig, coef in j.terms:
            m[:, idx[j.output], idx[sig]] -= coef
    nle = loop.nonlinearity
    rhs[:, idx[nle.output], 1] = 1.0   # cut open: w is a source
    sol = np.linalg.solve(m, rhs)
    return LinearisedLoop(frequency_hz=f, signals=tuple(signals), s0=sol[:, :, 0],
                          sw=sol[:, :, 1], nl_input=nle.input, nl_output=nle.output,
                          model=model)


@dataclass(frozen=True, eq=False)
class DFSolutions:
    """All describing-function solutions for frequencies x excitation amplitudes.

    Attributes
    ----------
    frequency_hz : ndarray, shape (F,)
    excitation : ndarray, shape (A,) or (F, 1)
        Excitation amplitudes (peak); per frequency when solved ``per_row``.
    amplitude : ndarray, shape (F, A, K)
        Solved amplitudes of the nonlinearity's input, ascending, NaN-padded to the most
        solutions found (K).
    count : ndarray of int, shape (F, A)
        Solutions per frequency and excitation; more than one marks a jump region.
    gain : ndarray, complex, shape (F, A, K)
        The describing function at each solution.
    """

    frequency_hz: np.ndarray
    excitation: np.ndarray
    amplitude: np.ndarray
    count: np.ndarray
    gain: np.ndarray
    linearised: LinearisedLoop

    @property
    def multiple(self) -> np.ndarray:
        return self.count > 1


def _df_function(nonlinearity) -> Callable[[np.ndarray], np.ndarray]:
    if hasattr(nonlinearity, "describing_function"):
        return lambda a: np.asarray(nonlinearity.describing_function(a), dtype=complex)
    if callable(nonlinearity):
        return lambda a: np.asarray(nonlinearity(a), dtype=complex)
    raise ConfigError(f"{nonlinearity!r}: needs a describing_function(a) or is a callable N(a)")


def solve(lin: LinearisedLoop, nonlinearity, excitation, *, per_row: bool = False,
          grid_per_decade: int = GRID_PER_DECADE, iterations: int = 60) -> DFSolutions:
    """Every solution of the amplitude balance, per frequency and excitation amplitude.

    Parameters
    ----------
    lin : LinearisedLoop
    nonlinearity : Nonlinearity or callable
        Anything with ``describing_function(a)`` (vectorised), or ``N(a)`` itself.
    excitation : array, shape (A,)
        Excitation amplitudes, peak, in the excited input's unit: every amplitude at every
        frequency, or with ``per_row`` one amplitude per frequency (shape (F,); the
        result then has A = 1).
    """
    df = _df_function(nonlinearity)
    amps = np.atleast_1d(np.asarray(excitation, dtype=float))
    if np.any(~np.isfinite(amps)) or np.any(amps <= 0):
        raise ConfigError("excitation amplitudes must be finite and > 0")
    t0, g = lin.t0, lin.g
    if per_row:
        if amps.shape != t0.shape:
            raise ConfigError(f"per_row: {amps.size} amplitudes for {t0.size} frequencies")
        drive = (np.abs(t0) * amps)[:, None]                   # (F, 1)
    else:
        drive = np.abs(t0)[:, None] * amps[None, :]           # (F, A): i_hat |T0|
    positive = drive[drive > 0]
    if positive.size == 0:
        raise ConfigError("the excitation does not reach the nonlinearity at any frequency")
    lo = np.log10(positive.min()) - GRID_MARGIN_DECADES
    hi = np.log10(positive.max()) + GRID_MARGIN_DECADES
    grid = np.logspace(lo, hi, int(np.ceil((hi - lo) * grid_per_decade)) + 1)   # (E,)
    n_grid = df(grid)                                          # (E,)
    # F(a) = a |1 - N(a) G| - drive, on (F, A, E)
    mod = np.abs(1.0 - n_grid[None, :] * g[:, None])           # (F, E)
    fval = (grid[None, :] * mod)[:, None, :] - drive[:, :, None]
    sign = np.signbit(fval)
    cross = sign[..., :-1] != sign[..., 1:]
    exact = fval[..., :-1] == 0
    cross |= exact
    fi, ai, ei = np.nonzero(cross)
    a_lo, a_hi = grid[ei], grid[ei + 1]
    f_lo, f_hi = fval[fi, ai, ei], fval[fi, ai, ei + 1]
    roots = _refine(lambda a: a * np.abs(1.0 - df(a) * g[fi]) - drive[fi, ai],
                    a_lo, a_hi, f_lo, f_hi, iterations, scale=drive[fi, ai])
    count = np.zeros(drive.shape, dtype=np.int64)
    np.add.at(count, (fi, ai), 1)
    k_max = max(int(count.max()), 1)
    amp = np.full(drive.shape + (k_max,), np.nan)
    slot = np.zeros(drive.shape, dtype=np.int64)
    order = np.lexsort((roots, ai, fi))
    for r in order:                       # grid order is ascending: slots ascend too
        amp[fi[r], ai[r], slot[fi[r], ai[r]]] = roots[r]
        slot[fi[r], ai[r]] += 1
    gain = np.where(np.isnan(amp), np.nan + 0j, df(np.nan_to_num(amp, nan=1.0)))
    return DFSolutions(frequency_hz=lin.frequency_hz,
                       excitation=amps[:, None] if per_row else amps, amplitude=amp,
                       count=count, gain=gain, linearised=lin)


def _refine(fun, a_lo, a_hi, f_lo, f_hi, iterations, scale=None):
    """Illinois regula falsi in log(a), vectorised over brackets; a bracket is done when
    its residual is below 1e-14 of ``scale`` or its width below 1e-15 in log(a)."""
    x_lo, x_hi = np.log(a_lo), np.log(a_hi)
    f_lo, f_hi = f_lo.astype(float).copy(), f_hi.astype(float).copy()
    side = np.zeros(x_lo.shape, dtype=np.int8)
    done = f_lo == 0
    x = np.where(done, x_lo, 0.5 * (x_lo + x_hi))
    for _ in range(iterations):
        if x_lo.size == 0:
            break
        with np.errstate(divide="ignore", invalid="ignore"):
            xn = np.where(f_hi != f_lo, x_hi - f_hi * (x_hi - x_lo) / (f_hi - f_lo),
                          0.5 * (x_lo + x_hi))
        xn = np.where(np.isfinite(xn) & (xn > x_lo) & (xn < x_hi), xn, 0.5 * (x_lo + x_hi))
        xn = np.where(done, x, xn)
        fn = fun(np.exp(xn))
        same_lo = np.signbit(fn) == np.signbit(f_lo)
        # Illinois: halve the retained end's value when the same side moves twice
        x_lo = np.where(same_lo, xn, x_lo)
        f_lo_new = np.where(same_lo, fn, f_lo)
        f_hi_new = np.where(same_lo, np.where(side == 1, f_hi / 2, f_hi), fn)
        f_lo_new = np.where(~same_lo & (side == -1), f_lo_new / 2, f_lo_new)
        x_hi = np.where(same_lo, x_hi, xn)
        side = np.where(same_lo, 1, -1).astype(np.int8)
        f_lo, f_hi = f_lo_new, f_hi_new
        x = xn
        small = (np.abs(fn) <= 1e-14 * scale) if scale is not None else (fn == 0)
        done = done | small | (np.abs(x_hi - x_lo) < 1e-15)
        if np.all(done):
            break
    return np.exp(x)


def follow_branch(sol: DFSolutions, order: Sequence[int] | None = None) -> np.ndarray:
    """Pick one solution per point, as a sweep would follow it.

    For a single excitation amplitude per frequency (``sol.excitation`` of length 1 or
    the diagonal of a per-point amplitude): the first point takes its smallest-amplitude
    solution (a sweep starts from rest), every next point the solution closest in
    log-amplitude to the previous pick. Returns the chosen index per point, (F,).
    """
    f = sol.frequency_hz.size
    order = list(range(f)) if order is None else list(order)
    pick = np.zeros(f, dtype=np.int64)
    prev = None
    for k in order:
        a = sol.amplitude[k, 0]
        valid = np.flatnonzero(np.isfinite(a))
        if valid.size == 0:
            pick[k] = -1
            continue
        if prev is None:
            j = valid[0]
        else:
            j = valid[np.argmin(np.abs(np.log(a[valid]) - np.log(prev)))]
        pick[k] = j
        prev = a[j]
    return pick


def predict_responses(lin: LinearisedLoop, gain: np.ndarray,
                      responses: Sequence[ResponseSpec]) -> dict[str, np.ndarray]:
    """Response ratios for DF gains ``gain`` of shape (F, ...)."""
    ph = lin.signal_phasors(gain)
    out = {}
    for r in responses:
        num, den = lin.index(r.numerator), lin.index(r.denominator)
        with np.errstate(divide="ignore", invalid="ignore"):
            out[r.name] = r.sign * ph[..., num] / ph[..., den]
    return out
