"""Floquet stability of harmonic-balance solutions of Lur'e loops.

**Stability: Floquet exponents.** With the nonlinearity cut open the loop is a linear
state space from the nonlinearity's output ``w`` to its input ``x``
(``xi' = A xi + B w, x = C xi + D w``; the simulator's exact discrete blocks, or the
continuous transfer functions with delays as Padé approximants). A perturbation of the
periodic solution ``x*(t)`` obeys ``xi' = (A + B q(t) C) xi`` with the periodic slope
``q = phi'(x*) / (1 - D phi'(x*))``; the solution is stable when every Floquet exponent
of that system has a negative real part. Two ways to them:

* **Monodromy** (the default): the state-transition matrix over one period, exactly:
  continuous, a product of matrix exponentials over the segments where ``q`` is constant
  (a dead zone's or saturation's switching phases located between 4096 samples per
  period), else over 512 midpoint segments; discrete, the product of the step matrices
  over ``p`` samples spanning ``r`` periods (``p / r`` the best rational approximation of
  the samples per period, ``r <= 32``). Its eigenvalues are the Floquet multipliers. No
  truncation, no selection; exact for the continuous model and for a whole number of
  samples per period. Otherwise the sampled loop is quasi-periodic: its samples drift
  across the dead zone's switching phases, while the ``p`` samples of the rational period
  lock to them, and for a slope with jumps the exponents then err by a few % (up to a
  factor 2 within 0.1 % of a fold: at 69.64 Hz on the test loop -7.5 /s against the
  sampled loop's long-run Lyapunov exponent -2.8 /s and Hill's -2.7 /s), though the
  verdicts there agree with Hill's.
* **Hill's method**: the ansatz ``xi = e^{lambda t} sum_k V_k e^{j k w t}`` (k = -K..K)
  gives the eigenvalue problem of the Hill matrix

      continuous:  lambda V_k = (A - j k w) V_k + B C sum_m Q_{k-m} V_m
      discrete:    mu e^{j k w T} V_k = A V_k + B C sum_m Q_{k-m} V_m,   mu = e^{lambda T}

  (``Q_m``: Fourier coefficients of ``q``, exact for a step function's jumps; a Toeplitz
  matrix). Every true exponent appears once per harmonic shift; truncation spoils the
  copies whose eigenvectors sit towards the edge harmonics, so ``n`` (the state's
  dimension) representatives are kept: those in the strip ``|Im lambda| <= w / 2``
  (Moore's criterion) first, then the most central eigenvectors (Lazarus & Thomas, C. R.
  Mécanique 338, 2010); the discrete model's pure delays (multipliers 0) are dropped.
  K defaults to the system's H, so the Hill matrix at ``lambda = 0`` is the HB
  Jacobian; the discrete model's K stays below Nyquist. The selection is a heuristic: it
  agrees with the monodromy on the test loops, but on the CD drive below ~100 Hz (loop
  modes at 0.6-7 kHz, strongly modulated by the dead zone) no K up to 36 picks the right
  representatives, which is why the monodromy is the default.

At a saddle-node fold a real multiplier passes through 1, so the verdict changes at each
fold and the branch between two folds is unstable. Relays (slope of delta pulses) are
refused.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from sinelab.data.errors import ConfigError

from sinelab.identify.df.describing import check_linear_model

METHODS = ("monodromy", "hill")
#: samples per period of the slope q(t) (a dead zone's or saturation's jumps are placed
#: between them by interpolation)
SLOPE_SAMPLES = 4096

@dataclass(frozen=True, eq=False)
class FloquetResult:
    """Floquet exponents of a periodic solution.

    Attributes
    ----------
    exponents : ndarray, complex, shape (E,)
        Exponents (1/s), largest real part first (``-inf`` for the discrete model's pure
        delays, multiplier 0); their imaginary parts are defined modulo the excitation's
        angular frequency (the monodromy's: modulo ``2 pi / duration``).
    max_real : float
        The largest real part, 1/s (negative: stable).
    method : str
        ``"monodromy"`` or ``"hill"``.
    harmonics : int
        Hill's truncation K (0 for the monodromy).
    """

    exponents: np.ndarray
    max_real: float
    method: str = "hill"
    harmonics: int = 0

    @property
    def stable(self) -> bool:
        return bool(self.max_real < 0)


@dataclass(frozen=True, eq=False)
class CutLoop:
    """The loop with the nonlinearity cut open as a state space from its output ``w`` to
    its input ``x``: ``xi' = A xi + B w``, ``x = C xi + D w`` (``xi[n+1]`` when
    ``sample_period_s`` is set: the discrete model)."""

    a: np.ndarray
    b: np.ndarray
    c: np.ndarray
    d: float
    sample_period_s: float | None


def _series(first, second):
    """State space of ``second(first(u))``."""
    a1, b1, c1, d1 = first
    a2, b2, c2, d2 = second
    n1, n2 = a1.shape[0], a2.shape[0]
    a = np.zeros((n1 + n2, n1 + n2))
    a[:n1, :n1] = a1
    a[n1:, :n1] = np.outer(b2, c1)
    a[n1:, n1:] = a2
    return a, np.concatenate((b1, b2 * d1)), np.concatenate((d2 * c1, c2)), d2 * d1


def _sos_ss(sos, delay_samples):
    """A DiscreteTF (transposed direct form II sections, then a delay) as a state space."""
    n = int(delay_samples)
    sysm = (np.eye(n, k=-1), np.eye(n)[:, 0] if n else np.zeros(0),
            np.eye(n)[n - 1] if n else np.zeros(0), 0.0 if n else 1.0)
    for b0, b1, b2, _, a1, a2 in np.asarray(sos, float):
        sec = (np.array([[-a1, 1.0], [-a2, 0.0]]), np.array([b1 - a1 * b0, b2 - a2 * b0]),
               np.array([1.0, 0.0]), float(b0))
        sysm = _series(sysm, sec)
    return sysm


def _pade_ss(delay_s, max_frequency_hz, max_order=8, error=1e-6):
    """Padé approximant of ``exp(-s delay)`` (lowest order with an error below ``error``
    up to ``max_frequency_hz``, at most ``max_order``) as a state space."""
    from math import factorial

    from sinelab.instruments.signal_np import tf2ss

    if delay_s <= 0:
        return np.zeros((0, 0)), np.zeros(0), np.zeros(0), 1.0
    wt = 2 * np.pi * max_frequency_hz * delay_s
    for m in range(1, max_order + 1):
        c = np.array([factorial(2 * m - k) * factorial(m)
                      / (factorial(2 * m) * factorial(k) * factorial(m - k)) for k in range(m + 1)])
        num, den = c * (-1.0) ** np.arange(m + 1), c           # ascending powers of s*delay
        sj = 1j * wt
        approx = np.polyval(num[::-1], sj) / np.polyval(den[::-1], sj)
        if abs(approx - np.exp(-sj)) <= error:
            break
    a, b, cc, d = tf2ss(num[::-1], den[::-1])                  # in sigma = s * delay
    return a / delay_s, b[:, 0] / delay_s, cc[0], float(d[0, 0])


def cut_loop(loop, program, *, model: str = "discrete",
             max_frequency_hz: float | None = None) -> CutLoop:
    """State space of ``loop`` from its nonlinearity's output to its input (see
    :class:`CutLoop`). ``"discrete"``: the simulator's blocks exactly; ``"continuous"``:
    the transfer functions, each delay (and a zoh block's half sample) as a Padé
    approximant accurate to 1e-6 up to ``max_frequency_hz`` (default: Nyquist)."""
    from sinelab.instruments.signal_np import tf2ss

    check_linear_model(model)
    nle = loop.nonlinearity
    if nle is None:
        raise ConfigError(f"loop {loop.name!r} has no nonlinearity to cut open")
    fs = program.sample_rate_hz
    fmax = fs / 2 if max_frequency_hz is None else float(max_frequency_hz)
    parts = []
    for blk in loop.blocks:
        if model == "discrete":
            dt = program.discrete[blk.name]
            parts.append(_sos_ss(dt.sos, dt.delay_samples))
        else:
            a, b, c, d = tf2ss(blk.tf.numerator, blk.tf.denominator)
            if len(blk.tf.denominator) == 1:
                a, b, c = np.zeros((0, 0)), np.zeros((0, 1)), np.zeros((1, 0))
            delay = blk.tf.delay_s + (0.5 / fs if blk.method == "zoh" else 0.0)
            parts.append(_series(_pade_ss(delay, fmax), (a, b[:, 0], c[0], float(d[0, 0]))))
    signals = list(loop.signals)
    idx = {s: i for i, s in enumerate(signals)}
    n_s = len(signals)
    n_x = sum(pt[0].shape[0] for pt in parts)
    a_blk = np.zeros((n_x, n_x))
    b_sel = np.zeros((n_x, n_s))
    c_x = np.zeros((n_s, n_x))
    f = np.zeros((n_s, n_s))
    o = 0
    for blk, (a, b, c, d) in zip(loop.blocks, parts):
        k = a.shape[0]
        a_blk[o:o + k, o:o + k] = a
        b_sel[o:o + k, idx[blk.input]] = b
        c_x[idx[blk.output], o:o + k] = c
        f[idx[blk.output], idx[blk.input]] += d
        o += k
    for j in loop.junctions:
        for sig, coef in j.terms:
            f[idx[j.output], idx[sig]] += coef
    e_w = np.zeros(n_s)
    e_w[idx[nle.output]] = 1.0
    m = np.linalg.inv(np.eye(n_s) - f)        # sources (inputs, w) have empty rows of f
    mc, me = m @ c_x, m @ e_w
    i_x = idx[nle.input]
    return CutLoop(a=a_blk + b_sel @ mc, b=b_sel @ me, c=mc[i_x], d=float(me[i_x]),
                   sample_period_s=1.0 / fs if model == "discrete" else None)


def _spectrum(q, switching, m_max):
    """Fourier coefficients ``Q_m``, m = -m_max..m_max (index m mod 2 m_max + 1), of the
    periodic slope sampled as ``q`` (N,). With ``switching`` (N,), a function whose sign
    changes locate the jumps of a piecewise-constant ``q``, the jumps are placed between
    the samples by linear interpolation of it and the coefficients are those of the step
    function (exact up to that interpolation), else the DFT of the samples."""
    n_t = q.size
    m = np.arange(-m_max, m_max + 1)
    if switching is None:
        return (np.fft.fft(q) / n_t)[m % n_t]
    g = np.asarray(switching, dtype=float)
    nxt = np.roll(np.arange(n_t), -1)
    jump = np.flatnonzero(q != q[nxt])
    if jump.size == 0:
        return np.where(m == 0, q[0], 0.0).astype(complex)
    with np.errstate(divide="ignore", invalid="ignore"):
        frac = g[jump] / (g[jump] - g[nxt[jump]])
    frac = np.where(np.isfinite(frac), np.clip(frac, 0.0, 1.0), 0.5)
    theta = 2 * np.pi * (jump + frac) / n_t                   # jump phases, ascending
    dq = q[nxt[jump]] - q[jump]
    out = np.empty(m.size, dtype=complex)
    nz = m != 0
    out[nz] = (dq[None, :] * np.exp(-1j * m[nz, None] * theta[None, :])).sum(1) \
        / (2j * np.pi * m[nz])
    # the mean: each level over its arc, from one jump to the next
    arcs = np.diff(np.concatenate((theta, [theta[0] + 2 * np.pi])))
    out[~nz] = (q[nxt[jump]] * arcs).sum() / (2 * np.pi)
    return out


def hill_exponents(cut: CutLoop, slope: np.ndarray, frequency_hz: float,
                   harmonics: int, *, switching: np.ndarray | None = None) -> FloquetResult:
    """Floquet exponents of ``xi' = (A + B q(t) C) xi`` by Hill's method.

    Parameters
    ----------
    cut : CutLoop
    slope : ndarray, shape (N,)
        ``phi'(x*(t))`` at ``t = n / (N f)``, one period (N > 4 K).
    frequency_hz : float
    harmonics : int
        K: the perturbation's harmonics -K..K.
    switching : ndarray, shape (N,), optional
        For a piecewise-constant slope: samples of a function whose sign changes are its
        jumps (a dead zone's ``|x| - delta``), to place them between the samples.
    """
    kk = int(harmonics)
    q = np.asarray(slope, dtype=float)
    n_t = q.size
    if n_t <= 4 * kk:
        raise ConfigError(f"slope: {n_t} samples for {kk} Hill harmonics; need more than 4 K")
    with np.errstate(divide="ignore", invalid="ignore"):
        q = q / (1.0 - cut.d * q)
    if not np.all(np.isfinite(q)):
        raise ConfigError("the loop is algebraically singular at the solution (1 = D phi')")
    qc = _spectrum(q, switching, 2 * kk)
    ks = np.arange(-kk, kk + 1)
    toep = qc[(ks[:, None] - ks[None, :]) + 2 * kk]               # Q_{k-m}
    n = cut.a.shape[0]
    w = 2 * np.pi * frequency_hz
    bc = np.outer(cut.b, cut.c)
    big = np.kron(toep, bc) + np.kron(np.eye(ks.size), cut.a).astype(complex)
    if cut.sample_period_s is None:
        big -= np.kron(np.diag(1j * ks * w), np.eye(n))
    else:
        big = np.kron(np.diag(np.exp(-1j * ks * w * cut.sample_period_s)), np.eye(n)) @ big
    lam, vec = np.linalg.eig(big)
    wgt = (np.abs(vec.reshape(ks.size, n, -1)) ** 2).sum(axis=1)
    centroid = np.abs((ks[:, None] * wgt).sum(axis=0) / wgt.sum(axis=0))
    if cut.sample_period_s is not None:
        # multipliers ~0 are pure delays (a defective eigenvalue 0, scattered by rounding
        # into ~1e-8 at random phases): no exponent of interest, dropped with their share
        zero = np.abs(lam) <= 1e-6 * np.abs(lam).max()
        n -= round(zero.sum() / ks.size)
        lam, centroid = lam[~zero], centroid[~zero]
        lam = np.log(lam.astype(complex)) / cut.sample_period_s
    # the representatives: in the strip |Im| <= w/2 first, then the most central
    strip = np.abs(lam.imag) <= 0.5 * w * (1 + 1e-9)
    lam = lam[np.lexsort((centroid, ~strip))[:max(n, 1)]]
    lam = lam[np.argsort(-lam.real)]
    return FloquetResult(exponents=lam, max_real=float(lam.real[0]) if lam.size else -np.inf,
                         method="hill", harmonics=kk)


def _normalised(m, log_scale):
    norm = np.linalg.norm(m)
    if norm == 0 or not np.isfinite(norm):
        return m, (-np.inf if norm == 0 else np.inf)
    return m / norm, log_scale + np.log(norm)


def _power(m, k):
    """``m ** k`` as a matrix of unit norm and the log of its scale (repeated squaring)."""
    res, lres = np.eye(m.shape[0]), 0.0
    base, lbase = _normalised(m, 0.0)
    while k:
        if k & 1:
            res, lres = _normalised(base @ res, lres + lbase)
        k >>= 1
        if k:
            base, lbase = _normalised(base @ base, 2 * lbase)
    return res, lres


def _rational_period(samples_per_period, max_periods):
    """``(r, p)``: ``r`` periods in ``p`` whole samples, ``p / r`` closest to the samples
    per period (the first within 1e-9 relative, else the best up to ``max_periods``)."""
    best = None
    for r in range(1, max_periods + 1):
        p = max(round(r * samples_per_period), 1)
        err = abs(p - r * samples_per_period) / (r * samples_per_period)
        if best is None or err < best[2]:
            best = (r, p, err)
        if err <= 1e-9:
            break
    return best[0], best[1]


def monodromy_exponents(cut: CutLoop, waveform: Callable, nonlinearity,
                        frequency_hz: float, *, samples: int = SLOPE_SAMPLES,
                        max_periods: int = 32) -> FloquetResult:
    """Floquet exponents of ``xi' = (A + B q(t) C) xi`` from its monodromy matrix.

    Continuous model: the product over one period of ``expm((A + B q C) dt)``, ``q``
    constant on each segment: between a dead zone's or saturation's switching phases
    (located between ``samples`` phases by interpolation), else on ``512`` segments at
    their midpoints (error O(N^-2)); ``A`` is balanced first. Discrete model: the product
    of the step matrices ``A + B q[n] C`` over ``p`` samples spanning ``r`` periods
    (``p / r`` the best rational approximation of ``fs / f`` with ``r <= max_periods``:
    exact for whole samples per period, else approximate, see the module docstring),
    runs of equal ``q`` as matrix powers. Products are renormalised (overflow-free).

    Parameters
    ----------
    cut : CutLoop
    waveform : callable
        ``x(theta)``: the nonlinearity's input at excitation phases ``theta`` (array).
    nonlinearity
        As :func:`slope_of`.
    frequency_hz : float
    """
    bc = np.outer(cut.b, cut.c)

    def slopes(theta):
        x = waveform(theta)
        q = slope_of(nonlinearity, x)
        with np.errstate(divide="ignore", invalid="ignore"):
            q = q / (1.0 - cut.d * q)
        if not np.all(np.isfinite(q)):
            raise ConfigError("the loop is algebraically singular at the solution (1 = D phi')")
        return x, q

    prod, logs = np.eye(cut.a.shape[0]), 0.0
    if cut.sample_period_s is None:
        from scipy.linalg import expm, matrix_balance

        _, tm = matrix_balance(cut.a)
        ti = np.linalg.inv(tm)
        a, bcb = ti @ cut.a @ tm, ti @ bc @ tm
        theta = 2 * np.pi * np.arange(samples) / samples
        x, q = slopes(theta)
        g = switching_of(nonlinearity, x)
        if g is not None:
            nxt = np.roll(np.arange(samples), -1)
            jump = np.flatnonzero(q != q[nxt])
            with np.errstate(divide="ignore", invalid="ignore"):
                frac = g[jump] / (g[jump] - g[nxt[jump]])
            frac = np.where(np.isfinite(frac), np.clip(frac, 0.0, 1.0), 0.5)
            edges = 2 * np.pi * (jump + frac) / samples
            if edges.size == 0:
                edges, levels = np.array([0.0]), q[:1]
            else:
                levels = q[nxt[jump]]                          # after each jump
            widths = np.diff(np.concatenate((edges, [edges[0] + 2 * np.pi])))
        else:
            n_seg = 512
            widths = np.full(n_seg, 2 * np.pi / n_seg)
            levels = slopes(2 * np.pi * (np.arange(n_seg) + 0.5) / n_seg)[1]
        w = 2 * np.pi * frequency_hz
        for width, level in zip(widths, levels):
            prod, logs = _normalised(expm((a + level * bcb) * (width / w)) @ prod, logs)
        duration = 1.0 / frequency_hz
    else:
        r, p = _rational_period(1.0 / (frequency_hz * cut.sample_period_s), max_periods)
        _, q = slopes(2 * np.pi * r * np.arange(p) / p)
        starts = np.concatenate(([0], np.flatnonzero(np.diff(q)) + 1))
        ends = np.concatenate((starts[1:], [p]))
        for s0, e0 in zip(starts, ends):
            step, lstep = _power(cut.a + q[s0] * bc, int(e0 - s0))
            prod, logs = _normalised(step @ prod, logs + lstep)
        duration = p * cut.sample_period_s
    mu = np.linalg.eigvals(prod).astype(complex)
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = (np.log(np.abs(mu)) + logs) / duration + 1j * np.angle(mu) / duration
    lam = np.where(np.isfinite(lam.real), lam, -np.inf + 0j)
    lam = lam[np.argsort(-lam.real)]
    return FloquetResult(exponents=lam, max_real=float(lam.real[0]), method="monodromy",
                         harmonics=0)


def slope_of(nonlinearity, x: np.ndarray) -> np.ndarray:
    """``phi'(x)`` of a project nonlinearity (exact, piecewise) or of a user function
    (``derivative(x)`` if it has one, else a central difference)."""
    from sinelab.instruments.models import DeadZone, Relay, Saturation

    x = np.asarray(x, dtype=float)
    if isinstance(nonlinearity, Relay):
        raise ConfigError("nonlinearity = relay: Hill's method needs a slope; a relay's is a "
                          "train of delta pulses (no stability verdict; use stability=False)")
    if isinstance(nonlinearity, DeadZone):
        return np.where(np.abs(x) > nonlinearity.delta, nonlinearity.alpha, 0.0)
    if isinstance(nonlinearity, Saturation):
        return np.where(np.abs(nonlinearity.alpha * x) < nonlinearity.limit,
                        nonlinearity.alpha, 0.0)
    if isinstance(nonlinearity, tuple) and len(nonlinearity) == 2:     # (phi, dphi)
        return np.broadcast_to(np.asarray(nonlinearity[1](x), dtype=float), x.shape)
    if callable(getattr(nonlinearity, "derivative", None)):
        return np.broadcast_to(np.asarray(nonlinearity.derivative(x), dtype=float), x.shape)
    phi = nonlinearity.phi if hasattr(nonlinearity, "phi") else nonlinearity
    h = 1e-6 * max(float(np.max(np.abs(x))), 1e-300)
    return (np.asarray(phi(x + h), float) - np.asarray(phi(x - h), float)) / (2 * h)


def switching_of(nonlinearity, x: np.ndarray) -> np.ndarray | None:
    """Samples of a function whose sign changes are the jumps of ``phi'(x)``: a dead
    zone's ``|x| - delta``, a saturation's ``|alpha x| - limit``; None for others."""
    from sinelab.instruments.models import DeadZone, Saturation

    if isinstance(nonlinearity, DeadZone):
        return np.abs(x) - nonlinearity.delta
    if isinstance(nonlinearity, Saturation):
        return np.abs(nonlinearity.alpha * x) - nonlinearity.limit
    return None


def _waveform(system, sol, n_t):
    """The nonlinearity's input over one period, n_t samples from the excitation's zero
    phase: harmonics 0..H as phasors of ``Im(X_k e^{j k theta})`` (the project's phasor
    convention, see sinelab.data.frf), DC real."""
    if hasattr(system, "waveform"):
        return np.asarray(system.waveform(sol.x, n_t), dtype=float)
    x = np.asarray(sol.x, dtype=complex)
    c = np.zeros(n_t // 2 + 1, dtype=complex)
    c[0] = n_t * x[0].real
    c[1:x.size] = -0.5j * n_t * x[1:]             # Im(X e^{j k theta}) = Re(-j X e^{...})
    return np.fft.irfft(c, n_t)


def _default_harmonics(system, frequency_hz, harmonics, sample_rate_hz, discrete):
    kk = int(getattr(system, "harmonics", 1)) if harmonics is None else int(harmonics)
    if kk < 1:
        raise ConfigError(f"hill_harmonics = {harmonics!r}: must be an integer >= 1")
    if discrete:    # keep the perturbation's harmonics below Nyquist
        kk = min(kk, max(int(np.floor(0.5 * sample_rate_hz / frequency_hz - 1e-9)) - 1, 1))
    return kk


def system_cut_loop(system, max_frequency_hz: float, harmonics: int | None = None) -> CutLoop:
    """The :class:`CutLoop` of an HBSystem's loop (its ``model``, default discrete) for
    Hill's truncation ``harmonics`` (default the system's H, at most up to Nyquist in the
    discrete model) at frequencies up to ``max_frequency_hz``: what every stability
    verdict of its solutions up to that frequency can share."""
    model = getattr(system, "model", "discrete")
    kk = _default_harmonics(system, max_frequency_hz, harmonics,
                            system.program.sample_rate_hz, model == "discrete")
    return cut_loop(system.loop, system.program, model=model,
                    max_frequency_hz=(kk + 1) * max_frequency_hz)


def system_nonlinearity(system):
    """The nonlinearity an HBSystem balances: its own spec, else its loop's."""
    nl = getattr(system, "nonlinearity", None)
    return nl if nl is not None else system.loop.nonlinearity.nonlinearity


def solution_exponents(system, sol, cut: CutLoop, method: str,
                       harmonics: int | None = None) -> FloquetResult:
    """The Floquet exponents of an HBSystem's solution ``sol`` on ``cut`` (from
    :func:`system_cut_loop`) by ``method`` (one of :data:`METHODS`; Hill's truncation
    ``harmonics`` as there). :func:`floquet_stability` checks the method and cuts the loop
    first."""
    nl = system_nonlinearity(system)
    if method == "monodromy":
        return monodromy_exponents(cut, lambda th: _waveform_at(sol, th), nl,
                                   sol.frequency_hz)
    kk = _default_harmonics(system, sol.frequency_hz, harmonics,
                            system.program.sample_rate_hz, cut.sample_period_s is not None)
    x = _waveform(system, sol, SLOPE_SAMPLES)
    return hill_exponents(cut, slope_of(nl, x), sol.frequency_hz, kk,
                          switching=switching_of(nl, x))


def _waveform_at(sol, theta):
    """``X_0 + sum_k Im(X_k e^{j k theta})`` at the phases ``theta``."""
    x = np.asarray(sol.x, dtype=complex)
    k = np.arange(1, x.size)
    th = np.asarray(theta, dtype=float)
    return x[0].real + np.imag(x[1:, None] * np.exp(1j * k[:, None] * th[None, :])).sum(0)


def floquet_stability(system, solution, *, method: str = "monodromy",
                      harmonics: int | None = None) -> FloquetResult:
    """Stability of an HBSystem's solution: its Floquet exponents (see the module
    docstring) from the monodromy matrix (``method = "monodromy"``) or by Hill's method
    (``"hill"``, truncation ``harmonics`` = K: default the system's H, so that the Hill
    matrix at ``lambda = 0`` is the harmonic-balance Jacobian; for the discrete model at
    most up to Nyquist)."""
    if method not in METHODS:
        raise ConfigError(f"method = {method!r}: must be 'monodromy' or 'hill'")
    cut = system_cut_loop(system, solution.frequency_hz, harmonics)
    return solution_exponents(system, solution, cut, method, harmonics)


def hill_stability(system, solution, *, harmonics: int | None = None) -> FloquetResult:
    """:func:`floquet_stability` by Hill's method."""
    return floquet_stability(system, solution, method="hill", harmonics=harmonics)
