"""Steady-state check: how much of a transient is left in a point's integrated estimate.

After a frequency step, a linear (or linearisable) loop's block estimates of a channel's
fundamental approach their steady value as a sum of geometric sequences: a mode with
pole ``p`` rings as ``exp(p t)``, and demodulated at the excitation frequency over blocks
of length ``T`` it contributes ``c lambda^j`` with ``lambda = exp((p - j omega) T)``. Modes
far from the excitation frequency leak into the estimate too, attenuated by the
demodulator, still as geometric sequences. So the last ``W`` block estimates ``z_j`` are
fitted, per channel, by

    z_j = z_inf + sum_i c_i lambda_i^j + noise,

in two stages (Prony's method): the ``lambda_i`` from a linear recursion fitted to the
values with a constant (``p`` = 0, 2, 4 or 6 poles, least squares, minimum norm; on the
values a slow component keeps the weight differences would take from it), then ``z_inf``
and the ``c_i`` by linear least squares over the window. The transient left in the
integrated mean (the last ``n_integration`` blocks) is ``T = mean_j sum_i c_i lambda_i^j``;
its noise ``sigma_T`` follows from the least-squares weights and the noise of one block
estimate. A pole on or outside the unit circle (a persistent oscillation of the estimates,
as a nonlinear loop can show) counts in ``T`` with what the integration leaves of it; for
a nonlinear instrument its oscillation is scatter too (it stays in the residual).

Two windows: the last 33 estimates first (they resolve a slow component that a shorter
window trades for its steady value, and average the noise), then the last 17 (fewer poles
for the transients they hold), but only where what the 33 leave unexplained lies before
the 17: where it reaches into them, a short model that calls itself adequate has only
absorbed a slow component.

Noise from the floor, not from the residual. The noise of one block estimate comes from
the run's noise floor at the point's frequency (:mod:`sinelab.sweep.noise_floor`), not
from the block's residual: the residual also holds the ringing of modes away from the
excitation, and a check that took it for noise allowed the ringing for itself (points
passed 25x the tolerance off while a 35 Hz mode rang). A model whose residual over the
window is significantly larger than the floor explains (chi-square, 99.9 %) has not found
everything that moves the estimates: it is *inadequate*, and the check then takes the
residual itself as the noise of ``T``'s estimate, which makes it wait rather than pass.

The verdict. The lowest order whose model is adequate is used (order 0, a constant, when
nothing but noise moves the estimates); when none is, the one that gives the smallest
bound. A channel is settled when that bound, ``|T| + K_CONFIRM sigma_T``, is within
``tolerance |mean| + KAPPA u_mean`` (``u_mean`` the floor's noise of the integrated mean:
a transient below the point's own noise is covered by its uncertainty). So a point is
settled only when its transient is *shown* to be small, not merely not shown to be large;
where the estimates are too noisy or too slow to show it, the point keeps settling, and is
unsettled when ``max_s`` is used up. This is what "successive estimates agree" has to mean
for lightly damped systems: successive blocks can agree to 1e-4 while the estimate is
still 1e-2 away from its steady value.

More tests guard what a model of the estimates cannot see: the integrated mean must not
differ from the mean of the blocks before it (`_mean_moves`: where the noise hides a
model's poles, the mean of the next window moves anyway); no slow drift through the blocks
may leak into them by more than the tolerance (`drifting`: a mode far below the excitation
frequency ringing, or a lag decaying, is a slope through a short block that the fit turns
partly into the fundamental, nearly the same in every block, so a model absorbs it into
the steady value; `drift_leaks` measures that leak in every block from how the blocks'
constants move); and the engine holds a point whose harmonics still move (a mode ringing
near a harmonic).

Grown noise. A nonlinear instrument's noise under the excitation can exceed its floor at
rest (a dead zone the excitation opens passes it). With ``noise_grows``, a model whose
residual is above the floor but white (Ljung-Box) and without drift is adequate at that
residual's level, and the thresholds grow with it.

The check runs after every block of a point, so it is compiled (numba): tens of
microseconds a channel, against milliseconds in numpy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from sinelab.sweep.quantiles import chi2_quantile

#: relative level below which differences are floating-point round-off
ROUNDOFF = 1e-11
#: blocks the check needs: 6 differences give the order-2 fit two spare equations
MIN_BLOCKS = 7
#: the most recent block estimates the check fits
WINDOW = 17
#: the most recent block estimates in which a constant must explain everything (order 0)
WINDOW0 = 33
#: poles of the fitted models
ORDERS = (0, 2, 4, 6)
#: confirmation: the transient's bound is the estimate plus this many sigma
K_CONFIRM = 3.0
#: a transient below this many standard uncertainties of the integrated mean is noise
KAPPA = 1.0
#: recursions whose root is at least this are persistent, not decaying
RHO_MAX = 0.9999
#: a model is adequate when its residual is within this chi-square quantile of the noise
P_ADEQUATE = 0.999
#: the blocks the engine keeps per point for the check
HISTORY = WINDOW0
#: why a point is not settled, by the kernel's code (0: settled)
REASONS = ("", "transient", "unexplained", "uncertain", "moving", "drift")

_DRIFT = float(-np.log1p(-P_ADEQUATE))   # |b|^2 / var(b) of a significant slope
#: lags of the whiteness test of a residual (a nonlinear loop's grown noise)
WHITE_LAGS = 4
_WHITE = float(chi2_quantile(P_ADEQUATE, 2 * WHITE_LAGS))


def _crit_table(n: int) -> np.ndarray:
    """The P_ADEQUATE quantile of sum |r|^2 / u^2 over d complex residuals, d = 0..n."""
    out = np.zeros(n + 1)
    for d in range(1, n + 1):
        out[d] = chi2_quantile(P_ADEQUATE, 2 * d) / 2.0
    return out


_CRIT = _crit_table(WINDOW0)


@dataclass(frozen=True, eq=False)
class Fit:
    """One model of one channel's window of block estimates."""

    order: int
    z_inf: complex
    transient: complex      # T, the transient left in the integrated mean
    gain: float             # sigma_T / u for the noise of one block estimate u
    rss: float              # residual sum of squares over the window
    dof: int                # complex degrees of freedom of the residual
    residual: np.ndarray    # (W,) complex: estimates minus the fitted model
    rho: float              # the largest decaying pole's magnitude (0 for order 0)


@dataclass(frozen=True, eq=False)
class Verdict:
    """The check's verdict on a point.

    Attributes
    ----------
    settled : bool
    transient : float
        Largest estimated relative transient left in the integrated mean over channels
        (``|T| / |mean|``).
    reason : str
        ``""`` when settled; else why not: ``"transient"`` (a transient above the
        threshold is estimated), ``"unexplained"`` (the estimates move more than a
        transient model and the noise floor explain), ``"uncertain"`` (the transient
        cannot be shown to be below the threshold through the noise), ``"moving"`` (the
        integrated mean differs from the one before it), ``"drift"`` (a slow drift
        through the blocks leaks into them by more than the tolerance, see `drifting`) or
        ``"harmonics"`` (the harmonics' estimates still move: a mode ringing near a
        harmonic, see the engine's ``_harmonics_still``).
    residual : ndarray, complex, shape (W, C)
        Every channel's estimates minus its chosen model's steady value and decaying
        transient (noise, and any persistent oscillation).
    dof : ndarray of int, shape (C,)
        Complex degrees of freedom of each channel's residual.
    orders : ndarray of int, shape (C,)
        Poles of each channel's chosen model.
    wait : int
        Blocks worth playing before the next check (1 unless a decaying transient is
        estimated far above the threshold: then half the blocks it needs to decay).
    failing : int
        The first channel found unsettled (0 when settled).
    """

    settled: bool
    transient: float
    reason: str
    residual: np.ndarray
    dof: np.ndarray
    orders: np.ndarray
    wait: int = 1
    failing: int = 0


# -- the compiled kernels -------------------------------------------------------------------


@njit(cache=True)
def _pinv(a, rcond):  # pragma: no cover - compiled
    """Minimum-norm pseudo-inverse of ``a`` and its rank (singular values above
    ``rcond`` times the largest)."""
    u, sv, vh = np.linalg.svd(a, full_matrices=False)
    cut = rcond * sv[0] if sv.size else 0.0
    k = sv.size
    out = np.zeros((a.shape[1], a.shape[0]), dtype=np.complex128)
    rank = 0
    for i in range(k):
        if sv[i] > cut:
            rank += 1
            for r in range(a.shape[1]):
                vr = np.conj(vh[i, r]) / sv[i]
                for c in range(a.shape[0]):
                    out[r, c] += vr * np.conj(u[c, i])
    return out, rank


@njit(cache=True)
def _fit(y, nb, order, out_resid, persist_scatters):  # pragma: no cover - compiled
    """Fit ``order`` poles to the window ``y``; writes the residual into ``out_resid``,
    with any persistent component added back when ``persist_scatters`` (a nonlinear
    instrument's steady oscillation is scatter; a linear one's poles all decay, and one
    the window cannot see decay is transient, not noise). Returns (ok, z_inf, T, gain,
    rss, dof, rho)."""
    w = y.shape[0]
    nbw = min(nb, w)
    mean = 0j
    for j in range(w):
        mean += y[j]
    mean /= w
    if order == 0:
        rss = 0.0
        for j in range(w):
            out_resid[j] = y[j] - mean
            rss += out_resid[j].real ** 2 + out_resid[j].imag ** 2
        return True, mean, 0j, 0.0, rss, w - 1, 0.0
    rows = w - order
    if rows < order + 3:
        return False, 0j, 0j, 0.0, 0.0, 0, 0.0
    # stage 1: y_j - z = sum_i a_i (y_{j-i} - z) on the values with a constant
    x = np.empty((rows, order + 1), dtype=np.complex128)
    rhs = np.empty(rows, dtype=np.complex128)
    for r in range(rows):
        for i in range(order):
            x[r, i] = y[order - 1 - i + r] - mean
        x[r, order] = 1.0
        rhs[r] = y[order + r] - mean
    scale = np.empty(order + 1)
    for i in range(order + 1):
        acc = 0.0
        for r in range(rows):
            acc += x[r, i].real ** 2 + x[r, i].imag ** 2
        if acc <= 0.0:
            return False, 0j, 0j, 0.0, 0.0, 0, 0.0
        scale[i] = math.sqrt(acc)
        for r in range(rows):
            x[r, i] /= scale[i]
    pi1, _ = _pinv(x, 1e-10)
    comp = np.zeros((order, order), dtype=np.complex128)
    for i in range(order):
        acc = 0j
        for r in range(rows):
            acc += pi1[i, r] * rhs[r]
        comp[0, i] = acc / scale[i]
    for i in range(1, order):
        comp[i, i - 1] = 1.0
    lam = np.linalg.eigvals(comp)
    # stage 2: steady value and amplitudes, columns scaled to unit norm
    xs = np.empty((w, order + 1), dtype=np.complex128)
    cn = np.empty(order + 1)
    rho = 0.0
    for i in range(order + 1):
        acc = 0.0
        for j in range(w):
            if i == 0:
                v = 1.0 + 0j
            else:
                v = lam[i - 1] ** j
                if not (math.isfinite(v.real) and math.isfinite(v.imag)):
                    v = 0j
            xs[j, i] = v
            acc += v.real ** 2 + v.imag ** 2
        cn[i] = math.sqrt(acc) if acc > 0 else 1.0
        if i > 0:
            a = abs(lam[i - 1])
            if a < RHO_MAX and a > rho:
                rho = a
    xn = np.empty_like(xs)
    for j in range(w):
        for i in range(order + 1):
            xn[j, i] = xs[j, i] / cn[i]
    pi2, rank = _pinv(xn, 1e-12)
    theta = np.zeros(order + 1, dtype=np.complex128)
    for i in range(order + 1):
        acc = 0j
        for j in range(w):
            acc += pi2[i, j] * y[j]
        theta[i] = acc / cn[i]
    g = np.zeros(order + 1, dtype=np.complex128)
    for i in range(1, order + 1):
        acc = 0j
        for j in range(w - nbw, w):
            acc += xs[j, i]
        g[i] = acc / nbw
    trans = 0j
    for i in range(order + 1):
        trans += g[i] * theta[i]
    gain2 = 0.0
    for j in range(w):
        acc = 0j
        for i in range(order + 1):
            acc += g[i] / cn[i] * pi2[i, j]
        gain2 += acc.real ** 2 + acc.imag ** 2
    rss = 0.0
    for j in range(w):
        fitted = 0j
        persist = 0j
        for i in range(order + 1):
            term = xs[j, i] * theta[i]
            fitted += term
            if i > 0 and abs(lam[i - 1]) >= RHO_MAX:
                persist += term
        r = y[j] - fitted
        rss += r.real ** 2 + r.imag ** 2
        out_resid[j] = r + persist if persist_scatters else r
    return True, theta[0], trans, math.sqrt(gain2), rss, max(w - rank, 1), rho


@njit(cache=True)
def _drifts(y, noise2):  # pragma: no cover - compiled
    """Whether the least-squares slope of ``y`` is significant (99.9 %) for estimates of
    noise variance ``noise2`` (``|b|^2 / var(b)`` is exponential)."""
    w = y.shape[0]
    if w < 3:
        return False
    c = (w - 1) / 2.0
    mean = 0j
    for j in range(w):
        mean += y[j]
    mean /= w
    b = 0j
    stt = 0.0
    for j in range(w):
        t = j - c
        b += t * (y[j] - mean)
        stt += t * t
    b /= stt
    if noise2 <= 0.0:
        return b.real != 0.0 or b.imag != 0.0
    return (b.real ** 2 + b.imag ** 2) * stt / noise2 > _DRIFT


@njit(cache=True)
def _white(r):  # pragma: no cover - compiled
    """Ljung-Box: whether the complex residual ``r`` is white over lags 1..WHITE_LAGS
    (99.9 %, chi-square with 2 WHITE_LAGS degrees of freedom)."""
    w = r.shape[0]
    if w < 2 * WHITE_LAGS + 2:
        return False
    mean = 0j
    for j in range(w):
        mean += r[j]
    mean /= w
    c0 = 0.0
    for j in range(w):
        d = r[j] - mean
        c0 += d.real ** 2 + d.imag ** 2
    if c0 <= 0.0:
        return True
    q = 0.0
    for k in range(1, WHITE_LAGS + 1):
        ck = 0j
        for j in range(k, w):
            ck += (r[j] - mean) * np.conj(r[j - k] - mean)
        q += (ck.real ** 2 + ck.imag ** 2) / (c0 * c0) / (w - k)
    return w * (w + 2) * q <= _WHITE


@njit(cache=True)
def _choose(y, nb, floor2, w0, w, crit, tol_abs, grow, linear,
            resid_out):  # pragma: no cover - compiled
    """The model of one channel's estimates ``y`` (see `check`): over the longest window
    first, the lowest adequate order (residual within the noise, no drift); when none is,
    the one with the smallest bound. A shorter window is tried only when what the longest
    leaves unexplained lies before it (an early, fast transient that more poles would
    need): where it reaches into the short window too, a short window's model that calls
    itself adequate has only traded a slow component for its steady value (unless that
    part is below a tenth of the tolerance ``tol_abs`` a block). Writes the
    chosen residual's last ``w`` rows into ``resid_out``. With ``grow`` (a nonlinear
    instrument's noise may exceed its floor under the excitation), a model whose residual
    is above the floor but white and without drift is adequate at that residual's noise.
    Returns (bound, T, adequate, order, dof, rho, noise variance used)."""
    best_bound = np.inf
    best_t = 0j
    best_order = -1
    best_dof = 1
    best_rho = 0.0
    best_noise2 = floor2
    tmp = np.empty(w0, dtype=np.complex128)
    nwin = 2 if w < w0 else 1
    for iw in range(nwin):
        ww = w0 if iw == 0 else w
        yw = y[y.shape[0] - ww:]
        least_rss = np.inf
        tail_rss = 0.0
        tail_dof = 1.0
        for p in (0, 2, 4, 6):
            if p == 0 and iw > 0:
                continue
            ok, z_inf, trans, gain, rss, dof, rho = _fit(yw, nb, p, tmp, not linear)
            if not ok:
                continue
            res = tmp[:ww]
            noise2 = floor2
            adequate = rss <= crit[min(dof, crit.size - 1)] * floor2 and not _drifts(res, floor2)
            if not adequate and grow and _white(res) and not _drifts(res, rss / dof):
                adequate, noise2 = True, rss / dof
            if adequate:
                bound = abs(trans) + K_CONFIRM * math.sqrt(noise2) * gain
            elif p == 0:
                bound = np.inf
            else:
                var = rss / dof
                u_mis = math.sqrt(max(var - floor2, 0.0))
                bound = abs(trans) + K_CONFIRM * (math.sqrt(max(var, floor2)) * gain + u_mis)
            if adequate or bound < best_bound or best_order < 0:
                best_bound, best_t, best_order, best_rho = bound, trans, p, rho
                best_dof = max(1, int(round(dof * w / ww)))
                best_noise2 = noise2
                for j in range(w):
                    resid_out[j] = res[ww - w + j]
            if adequate:
                return best_bound, best_t, True, best_order, best_dof, best_rho, best_noise2
            if iw == 0 and rss < least_rss:
                least_rss = rss
                tail_rss = 0.0
                for j in range(ww - w, ww):
                    tail_rss += res[j].real ** 2 + res[j].imag ** 2
                tail_dof = dof * w / ww
        if iw == 0 and nwin == 2:
            td = max(1, int(round(tail_dof)))
            if tail_rss > crit[min(td, crit.size - 1)] * floor2 + td * (0.1 * tol_abs) ** 2:
                break     # the unexplained part reaches into the short window
    return best_bound, best_t, False, best_order, best_dof, best_rho, best_noise2


@njit(cache=True)
def _mean_moves(history, nb, um, tol):  # pragma: no cover - compiled
    """Channels whose integrated mean differs from the mean of the blocks before it by
    more than K_CONFIRM sigma and twice the tolerance (needs 3 blocks before it)."""
    m, c = history.shape
    k = min(nb, m - nb)
    out = np.zeros(c, dtype=np.bool_)
    if k < 3:
        return out
    for ch in range(c):
        now = 0j
        for j in range(m - nb, m):
            now += history[j, ch]
        now /= nb
        before = 0j
        for j in range(m - nb - k, m - nb):
            before += history[j, ch]
        before /= k
        sigma = um[ch] * math.sqrt(1.0 + nb / k)
        scale = abs(now)
        out[ch] = abs(now - before) > (K_CONFIRM * sigma + 2.0 * tol * scale
                                       + ROUNDOFF * scale)
    return out


@njit(cache=True)
def _drifting(leak, nb, leak_var, growth, scale, tol):  # pragma: no cover - compiled
    """See `drifting`; ``growth`` per channel the factor by which the check found the
    noise grown over the floor's (1 for a linear instrument)."""
    m, c = leak.shape
    out = np.zeros(c, dtype=np.bool_)
    n = min(nb, m)
    for ch in range(c):
        d = 0j
        for j in range(m - n, m):
            d += leak[j, ch]
        d /= n
        ref = leak_var[ch] * growth[ch] if math.isfinite(leak_var[ch]) else 0.0
        sigma = math.sqrt(ref)
        out[ch] = abs(d) > tol * scale[ch] + K_CONFIRM * sigma + ROUNDOFF * scale[ch]
    return out


@njit(cache=True)
def _check(history, nb, u, um, tol, crit, first, full, leak, leak_var,
           grow, linear):  # pragma: no cover - compiled
    """The check over every channel, starting with channel ``first``; unless ``full``,
    it stops at the first channel that fails. Returns (settled, transient, reason code,
    residual (W, C), dof (C,), orders (C,), failing channel, wait)."""
    m, c = history.shape
    w = min(m, WINDOW)
    w0 = min(m, WINDOW0)
    nbw = min(nb, w)
    resid = np.zeros((w, c), dtype=np.complex128)
    dofs = np.ones(c, dtype=np.int64)
    orders = np.zeros(c, dtype=np.int64)
    scale = np.empty(c)
    for ch in range(c):
        acc = 0j
        for j in range(m - nb, m):
            acc += history[j, ch]
        scale[ch] = abs(acc / nb)
    ok = True
    worst = 0.0
    reason = 0
    failing = -1
    wait = 1
    col = np.empty(w, dtype=np.complex128)
    done = np.full(c, -1, dtype=np.int64)     # a channel judged already (an alias)
    um_eff = um.copy()
    growth = np.ones(c)
    for k in range(c):
        ch = (first + k) % c
        for o in range(c):
            if done[o] >= 0 and u[o] == u[ch] and np.array_equal(history[:, o],
                                                                   history[:, ch]):
                done[ch] = o
                break
        if done[ch] >= 0:            # the same estimates as a channel judged: its verdict
            o = done[ch]
            resid[:, ch] = resid[:, o]
            dofs[ch] = dofs[o]
            orders[ch] = orders[o]
            um_eff[ch] = um_eff[o]
            growth[ch] = growth[o]
            continue
        done[ch] = ch
        floor2 = u[ch] ** 2 + (ROUNDOFF * scale[ch]) ** 2
        bound, trans, adequate, order, d, rho, noise2 = _choose(
            history[:, ch].copy(), nbw, floor2, w0, w, crit, tol * scale[ch], grow, linear,
            col)
        # the integrated mean's noise, grown with the block's where the residual says so
        um_ch = um[ch] * math.sqrt(noise2 / floor2) if um[ch] > 0 else \
            math.sqrt(max(noise2 - floor2, 0.0) / nb)
        um_eff[ch] = um_ch
        growth[ch] = noise2 / floor2 if floor2 > 0 else 1.0
        threshold = tol * scale[ch] + KAPPA * um_ch + ROUNDOFF * scale[ch]
        resid[:, ch] = col
        dofs[ch] = d
        orders[ch] = order
        at = abs(trans)
        rel = at / scale[ch] if scale[ch] > 0 else (0.0 if at == 0 else np.inf)
        worst = max(worst, rel)
        if bound > threshold:
            if ok:
                failing = ch
                if at > threshold and 0.0 < rho < 1.0:
                    # a decaying transient far above the threshold: half the blocks it
                    # needs to decay to it
                    wait = max(1, int(0.5 * math.log(threshold / at) / math.log(rho)))
            ok = False
            if reason == 0 or reason == 3:
                reason = 1 if at > threshold else (2 if not adequate else 3)
            if not full:
                break
    if ok:
        moved = _mean_moves(history, nb, um_eff, tol)
        for ch in range(c):
            if moved[ch]:
                ok, reason, failing = False, 4, ch
                break
    if ok and leak.shape[0] > 0:
        drifts = _drifting(leak, nb, leak_var, growth, scale, tol)
        for ch in range(c):
            if drifts[ch]:
                ok, reason, failing = False, 5, ch
                break
    return ok, worst, reason, resid, dofs, orders, failing, wait


# -- Python entry points --------------------------------------------------------------------


def fit(y: np.ndarray, n_integration: int, order: int) -> Fit | None:
    """Fit ``order`` poles to the window ``y`` (W,) and estimate the transient left in the
    mean of its last ``n_integration`` values; None when the window is too short."""
    y = np.ascontiguousarray(y, dtype=np.complex128)
    r = np.empty(y.shape[0], dtype=np.complex128)
    ok, z_inf, trans, gain, rss, dof, rho = _fit(y, int(n_integration), int(order), r, True)
    if not ok:
        return None
    return Fit(int(order), complex(z_inf), complex(trans), float(gain), float(rss),
               int(dof), r, float(rho))


def drift_leaks(dc: np.ndarray, leak: np.ndarray, phases: np.ndarray) -> np.ndarray:
    """Each block's estimate of what a slow drift put into its fundamental, from the
    blocks' constants: a drift moves the DC from block to block, and its slope ``a1`` and
    curvature ``a2`` there (central differences of the DC sequence, one-sided at its ends)
    leak as ``a1 Z(t) + a2 Z(t^2)`` (:meth:`~sinelab.sweep.demod.Demodulator.drift_leak`).
    Distortion above the fitted harmonics, periodic in the excitation, leaves the DC of
    every block the same, and so is not taken for a drift.

    Parameters
    ----------
    dc : ndarray, shape (m, C)
        Successive blocks' fitted constants.
    leak : ndarray, complex, shape (2,)
        ``[Z(t), Z(t^2)]`` of the point's blocks.
    phases : ndarray, shape (m,)
        Each block's excitation phase at its first sample, rad (the leak is rotated as
        the block's phasor is).

    Returns
    -------
    ndarray, complex, shape (m, C)
    """
    d = np.asarray(dc, dtype=float)
    m = d.shape[0]
    if m < 3:
        return np.zeros(d.shape, dtype=complex)
    a1 = np.empty_like(d)
    a2 = np.empty_like(d)
    a1[1:-1] = (d[2:] - d[:-2]) / 2.0
    a2[1:-1] = (d[2:] - 2.0 * d[1:-1] + d[:-2]) / 2.0
    a1[0] = (-3.0 * d[0] + 4.0 * d[1] - d[2]) / 2.0
    a2[0] = (d[0] - 2.0 * d[1] + d[2]) / 2.0
    a1[-1] = (3.0 * d[-1] - 4.0 * d[-2] + d[-3]) / 2.0
    a2[-1] = (d[-1] - 2.0 * d[-2] + d[-3]) / 2.0
    rot = np.exp(-1j * np.asarray(phases, dtype=float))[:, None]
    return (a1 * leak[0] + a2 * leak[1]) * rot


def drifting(leak: np.ndarray, n_integration: int, leak_var: np.ndarray,
             scale: np.ndarray, tolerance: float,
             growth: np.ndarray | None = None) -> np.ndarray:
    """Whether a slow drift through the blocks puts more than the tolerance into each
    channel's integrated estimate.

    ``leak`` is `drift_leaks`: per block, the part of the block's fundamental that a slow
    drift through it put there (a mode far below the excitation frequency ringing, a lag
    decaying, a drifting offset). It changes little from block to block, so a model of
    the estimates takes it for part of the steady value. Its mean over the integrated
    blocks is in the integrated estimate: a channel drifts when that exceeds the
    tolerance plus ``K_CONFIRM`` times its noise (the floor's, through the same
    estimate).

    Parameters
    ----------
    leak : ndarray, complex, shape (m, C)
    n_integration : int
    leak_var : ndarray, shape (C,)
        The floor's mean square of the leak's mean over an integration (noise alone; 0
        where silent).
    scale : ndarray, shape (C,)
        ``|mean|`` of each channel's fundamental.
    tolerance : float
    growth : ndarray, shape (C,), optional
        How much the noise has grown over the floor's (a nonlinear loop; default 1).
    """
    leak = np.ascontiguousarray(leak, dtype=np.complex128)
    g = np.ones(leak.shape[1]) if growth is None else np.asarray(growth, dtype=float)
    return _drifting(leak, int(n_integration), np.asarray(leak_var, dtype=float), g,
                     np.asarray(scale, dtype=float), float(tolerance))


def check(history: np.ndarray, n_integration: int, u_block: np.ndarray,
          tolerance: float, leak: np.ndarray | None = None,
          leak_var: np.ndarray | None = None, u_mean: np.ndarray | None = None, *,
          first: int = 0, full: bool = True, noise_grows: bool = False,
          linear: bool = False) -> Verdict:
    """The steady-state check of a point.

    Parameters
    ----------
    history : ndarray, complex, shape (m, C)
        The point's block estimates of each channel's fundamental, oldest first, the
        ``n_integration`` integrated blocks last, ``m >= MIN_BLOCKS``.
    n_integration : int
        How many of the last blocks form the integrated estimate.
    u_block : ndarray, shape (C,)
        Noise standard uncertainty of one block estimate per channel (the floor's).
    tolerance : float
        Relative transient allowed.
    leak, leak_var : ndarray, optional
        Each block's drift leak (m, C, `drift_leaks`) and the floor's mean square of its
        mean over an integration (C,), for :func:`drifting`.
    u_mean : ndarray, shape (C,), optional
        Noise standard uncertainty of the integrated mean (default ``u_block / sqrt(n)``;
        the floor's is smaller where coloured noise cancels between blocks).
    first : int
        The channel to check first (the one that failed last time: a check that fails
        stops there unless ``full``).
    full : bool
        Judge every channel even after one fails (for the verdict that is stored).
    noise_grows : bool
        The instrument may be nonlinear, so that its noise under the excitation exceeds
        its floor: a residual above the floor that is white and does not drift is then
        taken for noise (its level the block's noise), not for a transient.
    linear : bool
        The instrument is LTI: every pole decays, so a fitted component that does not
        decay within the window is transient, not the steady scatter a nonlinear loop's
        oscillation is (it is not returned in the residual).
    """
    h = np.ascontiguousarray(history, dtype=np.complex128)
    m, c = h.shape
    nb = int(n_integration)
    u = np.nan_to_num(np.asarray(u_block, dtype=float), nan=0.0, posinf=0.0)
    um = (u / math.sqrt(nb) if u_mean is None else
          np.nan_to_num(np.asarray(u_mean, dtype=float), nan=0.0, posinf=0.0))
    if leak is not None and leak_var is not None:
        lk = np.ascontiguousarray(leak, dtype=np.complex128)
        lv = np.nan_to_num(np.asarray(leak_var, dtype=float), nan=0.0)
    else:
        lk, lv = np.zeros((0, c), dtype=np.complex128), np.zeros(c)
    ok, worst, code, resid, dofs, orders, failing, wait = _check(
        h, nb, u, um, float(tolerance), _CRIT, int(first) % c, bool(full), lk, lv,
        bool(noise_grows) and bool(np.any(u > 0)), bool(linear))
    return Verdict(settled=bool(ok), transient=float(worst), reason=REASONS[code],
                   residual=resid, dof=dofs, orders=orders, wait=int(wait),
                   failing=max(int(failing), 0))
