"""Steady-state check: how much of a transient is left in a point's estimates.

After a frequency step, a linear (or linearisable) loop's block estimates of a channel's
fundamental approach their steady value as a sum of geometric sequences. A lightly damped
mode contributes two of them: its free response ``exp((-sigma ± j omega_d) t)``
demodulated at the excitation frequency ``omega`` rotates by ``(±omega_d - omega) T`` per
block of length ``T`` and decays by ``exp(-sigma T)``. So the block-to-block differences
``d_j = z_j - z_{j-1}`` follow a second-order linear recursion
``d_j = a1 d_{j-1} + a2 d_{j-2}``; ``a1, a2`` are fitted per channel by least squares over
the last differences (a two-pole Prony fit), and the sum of all future differences gives
the steady value ``z_inf = z_last + ((a1 + a2) d_last + a2 d_prev) / (1 - a1 - a2)``.
The transient left in the integrated mean is ``|mean - z_inf|``.

This is what "successive estimates agree" has to mean for lightly damped systems:
successive blocks can agree to 1e-4 while the estimate is still 1e-2 away from its steady
value.

Noise. The extrapolated value is a linear combination of the last estimates, so its noise
is the noise of one block times the norm of the weights (large when the fitted recursion
has a root near 1); the check allows ``K_NOISE`` standard deviations of that. The noise
level is the smaller of the residual-based uncertainty of a block (which a transient
ringing in the residual inflates) and the scatter the Prony fit leaves (which a transient
of one or two modes does not).

Several modes. The ringing of modes away from the excitation frequency is in the block
residual too, so with three modes both noise levels can be inflated by the transient
itself, and the two-pole fit misses part of it: a point could pass with a transient far
above the tolerance. Two rules close that gap. Once ``CONFIRM_BLOCKS`` estimates exist, a
recursion of ``ORDER_MAX`` poles over the last ``FIT_DIFFS_HIGH`` differences (three
modes) must agree as well (`extrapolate_order`; a recursion that does not converge, a
persistent oscillation of the estimates as a nonlinear loop can show, has no steady
value and does not veto); a pass that needs the noise allowance (estimated transient
above the tolerance) waits for that fit. And a pass whose residual matters (it carries
the allowance, or its noise level is above the tolerance) waits until the block residual
stops shrinking (`residual_decaying`): a residual that is still decaying is ringing, not
noise. When no more blocks can come (``final``), the check judges with what it has.
"""

from __future__ import annotations

import numpy as np

#: relative level below which differences are floating-point round-off
ROUNDOFF = 1e-11
#: most differences used in the Prony fit
FIT_DIFFS = 8
#: blocks the check needs: 6 differences give the order-2 fit two spare equations
MIN_BLOCKS = 7
#: noise allowance, in standard deviations of one block estimate
K_NOISE = 3.5
#: recursions whose slowest root is at least this are treated as not converging
RHO_MAX = 0.9999
#: highest recursion order of the confirming fit (three lightly damped modes)
ORDER_MAX = 6
#: most differences used by the confirming fit
FIT_DIFFS_HIGH = 2 * ORDER_MAX + 4
#: the most recent block estimates the check uses (besides the integration's)
HISTORY = FIT_DIFFS_HIGH + 1
#: block estimates from which the confirming fit has ``ORDER_MAX`` poles
CONFIRM_BLOCKS = 2 * ORDER_MAX + 3


def extrapolate(history: np.ndarray, u_residual: np.ndarray):
    """Fit the two-pole recursion to every channel's differences and extrapolate.

    Parameters
    ----------
    history : ndarray, complex, shape (m, C)
        Successive block estimates of each channel's fundamental, oldest first, ``m >= 4``.
    u_residual : ndarray, shape (C,)
        Standard uncertainty of one block estimate from the residual noise.

    Returns
    -------
    z_inf : ndarray, complex, shape (C,)
        Extrapolated steady value (``nan`` where the recursion does not converge).
    u_block : ndarray, shape (C,)
        Noise standard uncertainty of one block estimate used for the allowance.
    weights : ndarray, complex, shape (3, C)
        ``z_inf`` as a combination of the last three estimates (last first), which the
        noise allowance of the check needs.
    """
    d = np.diff(history, axis=0)[-FIT_DIFFS:]
    y, p1, p2 = d[2:], d[1:-1], d[:-2]
    g11 = np.sum(np.abs(p1) ** 2, axis=0)
    g22 = np.sum(np.abs(p2) ** 2, axis=0)
    g12 = np.sum(np.conj(p1) * p2, axis=0)
    b1 = np.sum(np.conj(p1) * y, axis=0)
    b2 = np.sum(np.conj(p2) * y, axis=0)
    det = g11 * g22 - np.abs(g12) ** 2
    good = det > 1e-12 * g11 * g22
    with np.errstate(divide="ignore", invalid="ignore"):
        a1 = np.where(good, (g22 * b1 - g12 * b2) / det, np.where(g11 > 0, b1 / g11, 0.0))
        a2 = np.where(good, (g11 * b2 - np.conj(g12) * b1) / det, 0.0)
    a1 = np.nan_to_num(a1)
    a2 = np.nan_to_num(a2)
    # roots of lambda^2 - a1 lambda - a2: the recursion's poles
    disc = np.sqrt(a1 * a1 + 4.0 * a2 + 0j)
    radius = np.maximum(np.abs((a1 + disc) / 2), np.abs((a1 - disc) / 2))
    with np.errstate(divide="ignore", invalid="ignore"):
        future = ((a1 + a2) * d[-1] + a2 * d[-2]) / (1.0 - a1 - a2)
    z_inf = np.where(radius < RHO_MAX, history[-1] + future, np.nan)
    u_res = np.nan_to_num(np.asarray(u_residual, dtype=float), nan=np.inf)
    spare = y.shape[0] - 2
    if spare >= 1:
        # with d_j = eps_j - eps_{j-1} (noise eps of one block, E|eps|^2 = u^2), the fit
        # residual is e_j = eps_j - (1 + a1) eps_{j-1} + (a1 - a2) eps_{j-2} + a2 eps_{j-3}
        e = y - a1 * p1 - a2 * p2
        gain = 1.0 + np.abs(1.0 + a1) ** 2 + np.abs(a1 - a2) ** 2 + np.abs(a2) ** 2
        u_prony = np.sqrt(np.sum(np.abs(e) ** 2, axis=0) / spare / gain)
        u_block = np.minimum(u_res, u_prony)
    else:
        u_block = u_res
    u_block = np.where(np.isfinite(u_block), u_block, 0.0)
    # a recursion fitted to pure noise may not converge: when the last differences are
    # all within the residual noise, there is no transient to extrapolate, and the fit's
    # scatter is no noise estimate either
    noisy = np.isnan(z_inf) & (np.max(np.abs(d[-3:]), axis=0)
                               <= K_NOISE * np.sqrt(2.0) * np.nan_to_num(u_res, posinf=0.0))
    u_block = np.where(noisy, np.nan_to_num(u_res, posinf=0.0), u_block)
    # differences at round-off level carry no transient either
    quiet = np.max(np.abs(d), axis=0) <= ROUNDOFF * np.abs(history[-1])
    z_inf = np.where(noisy, history[-1], z_inf)
    z_inf = np.where(quiet, history[-1], z_inf)
    # z_inf = z0 (1 + (a1 + a2)/D) - z1 a1/D - z2 a2/D with D = 1 - a1 - a2, z0 the last
    with np.errstate(divide="ignore", invalid="ignore"):
        den = 1.0 - a1 - a2
        weights = np.stack((1.0 + (a1 + a2) / den, -a1 / den, -a2 / den))
    plain = quiet | (np.isnan(weights).any(axis=0)) | np.isclose(z_inf, history[-1], rtol=0,
                                                                    atol=0)
    weights = np.where(plain, np.array([1.0, 0.0, 0.0])[:, None], weights)
    return z_inf, u_block, weights


def check(history: np.ndarray, n_integration: int, u_residual: np.ndarray,
          tolerance: float, final: bool = True, residual_rms: np.ndarray | None = None,
          dof: int = 0) -> tuple[bool, float]:
    """The steady-state check of a point.

    Parameters
    ----------
    history : ndarray, complex, shape (m, C)
        Every block estimate of the point (settling, then the ``n_integration`` integrated
        blocks last), ``m >= MIN_BLOCKS``.
    n_integration : int
        How many of the last blocks form the integrated estimate.
    u_residual : ndarray, shape (C,)
        Residual-noise standard uncertainty of one block estimate, per channel.
    tolerance : float
        Relative transient error allowed.
    final : bool
        No more blocks can come (fixed settling, or the longest settling used up): judge
        with the blocks there are instead of waiting for the confirming fit.
    residual_rms : ndarray, shape (m, C), optional
        Residual RMS of each block (channel units, oldest first), for `residual_decaying`.
    dof : int
        Residual degrees of freedom of one block.

    Returns
    -------
    settled : bool
        Every channel's estimated transient in the integrated mean is within
        ``tolerance * |mean|`` plus the noise allowance.
    transient : float
        Largest estimated relative transient over channels (``inf`` when not converging).
    """
    z_inf, u_block, weights = extrapolate(history, u_residual)
    left, scale, allow = _verdict(history, n_integration, z_inf, u_block, weights)
    ok = left <= tolerance * scale + allow
    floor = tolerance * scale + ROUNDOFF * scale
    waiting = np.all(ok) and not final and residual_rms is not None
    if waiting:
        # a residual still shrinking is ringing, not noise: it must not carry the
        # allowance, nor be so large that it could hide a transient the fits miss
        u_res = np.nan_to_num(np.asarray(u_residual, dtype=float), nan=0.0, posinf=0.0)
        large = K_NOISE * u_res > floor
        shrinking = residual_decaying(residual_rms, dof)
        if np.any(large & shrinking):   # not settled, whatever the fits below say
            ok &= ~(large & shrinking)
            waiting = False
    k = history.shape[0] - 1
    # the most poles (even) the last differences support with two spare equations
    order = min(ORDER_MAX, (min(k, FIT_DIFFS_HIGH) - 2) // 4 * 2)
    if np.all(ok) and order >= 4 and (order == ORDER_MAX or final):
        # enough blocks for the higher-order fit: it must agree (several modes)
        zi, ub, wt = extrapolate_order(history, u_residual, order, min(k, FIT_DIFFS_HIGH))
        left_h, _, allow_h = _verdict(history, n_integration, zi, ub, wt)
        # a recursion that does not converge (a persistent oscillation of the estimates,
        # as a nonlinear loop can show) has no steady value to compare: no veto
        fitted = np.isfinite(left_h)
        ok &= ~fitted | (left_h <= tolerance * scale + allow_h)
        left = np.where(fitted, np.maximum(left, left_h), left)
    noise_pass = ok & (left > floor)
    if np.all(ok) and not final:
        if order < ORDER_MAX:
            ok &= ~noise_pass   # a pass on the noise allowance waits for the higher order
        if waiting:
            ok &= ~(noise_pass & shrinking)
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = np.where(scale > 0, left / scale, np.where(left > allow, np.inf, 0.0))
    return bool(np.all(ok)), float(np.max(rel)) if rel.size else 0.0


def extrapolate_order(history: np.ndarray, u_residual: np.ndarray, order: int,
                      n_diffs: int):
    """`extrapolate` with a recursion of `order` poles over the last `n_diffs` differences.

    ``d_j = a_1 d_{j-1} + ... + a_p d_{j-p}`` is fitted per channel by least squares
    (the minimum-norm solution when there are fewer modes than poles); with ``A`` its
    companion matrix and ``s`` the last p differences, the future differences sum to
    ``a (I - A)^-1 s``.

    Parameters
    ----------
    history : ndarray, complex, shape (m, C)
        Block estimates, oldest first, ``m > n_diffs >= 2 * order + 1``.
    u_residual : ndarray, shape (C,)
        Standard uncertainty of one block estimate from the residual noise.
    order : int
        Poles of the recursion.
    n_diffs : int
        How many of the last differences the fit uses.

    Returns
    -------
    z_inf, u_block : as `extrapolate`
    weights : ndarray, complex, shape (order + 1, C)
        ``z_inf`` as a combination of the last ``order + 1`` estimates (last first).
    """
    d = np.diff(history, axis=0)[-n_diffs:]            # (k, C)
    k, c = d.shape
    p = order
    rows = k - p
    y = d[p:].T                                         # (C, rows)
    x = np.stack([d[p - 1 - i:k - 1 - i] for i in range(p)], axis=-1)  # (rows, C, p)
    x = x.transpose(1, 0, 2)                            # (C, rows, p)
    scale = np.sqrt(np.sum(np.abs(x) ** 2, axis=1, keepdims=True))  # column scaling
    scale = np.where(scale > 0, scale, 1.0)
    a = np.einsum("cpr,cr->cp", np.linalg.pinv(x / scale, rcond=1e-10), y) / scale[:, 0, :]
    comp = np.zeros((c, p, p), dtype=complex)
    comp[:, 0, :] = a
    if p > 1:
        comp[:, np.arange(1, p), np.arange(p - 1)] = 1.0
    radius = np.max(np.abs(np.linalg.eigvals(comp)), axis=1)
    eye = np.eye(p)[None]
    last = d[::-1][:p].T                                # (C, p): d_-1, d_-2, ...
    with np.errstate(all="ignore"):
        # z_inf = z_-1 + e1' A (I - A)^-1 s, s the last p differences
        cvec = np.linalg.solve(np.swapaxes(eye - comp, 1, 2), a[..., None])[..., 0]
    future = np.sum(cvec * last, axis=1)
    ok = (radius < RHO_MAX) & np.all(np.isfinite(cvec), axis=1)
    u_res0 = np.nan_to_num(np.asarray(u_residual, dtype=float), nan=0.0, posinf=0.0)
    # as in `extrapolate`: a recursion fitted to differences within the residual noise,
    # or at round-off level, carries no transient
    plain = ~ok & (np.max(np.abs(d[-3:]), axis=0) <= K_NOISE * np.sqrt(2.0) * u_res0)
    plain |= np.max(np.abs(d), axis=0) <= ROUNDOFF * np.abs(history[-1])
    ok &= ~plain
    z_inf = np.where(ok, history[-1] + future, np.where(plain, history[-1], np.nan))
    weights = np.zeros((p + 1, c), dtype=complex)
    weights[0] = 1.0 + cvec[:, 0]
    for i in range(1, p):
        weights[i] = cvec[:, i] - cvec[:, i - 1]
    weights[p] = -cvec[:, p - 1]
    e = y - np.einsum("crp,cp->cr", x, a)
    coef = np.zeros((c, p + 2), dtype=complex)
    poly = np.concatenate([np.ones((c, 1)), -a], axis=1)   # 1 - sum a_k L^k
    coef[:, :p + 1] += poly
    coef[:, 1:] -= poly                                      # times (1 - L)
    gain = np.sum(np.abs(coef) ** 2, axis=1)
    spare = rows - p
    u_res = np.nan_to_num(np.asarray(u_residual, dtype=float), nan=np.inf)
    if spare >= 1:  # the fit's scatter, as in `extrapolate`
        u_prony = np.sqrt(np.sum(np.abs(e) ** 2, axis=1) / spare / gain)
        u_block = np.minimum(u_res, u_prony)
    else:
        u_block = u_res
    u_block = np.where(np.isfinite(u_block), u_block, 0.0)
    u_block = np.where(plain, u_res0, u_block)
    weights = np.where(ok[None], weights, np.array([1.0] + [0.0] * p)[:, None])
    return z_inf, u_block, weights


def _verdict(history, n_integration, z_inf, u_block, weights):
    """The transient left in the integrated mean, its scale, and the noise allowance.

    ``weights`` (q, C) express ``z_inf`` in the last q estimates (last first); the noise
    gain is that of ``mean - z_inf`` as a combination of independent estimates.
    """
    mean = history[-n_integration:].mean(axis=0)
    left = np.abs(mean - z_inf)
    left = np.where(np.isfinite(left), left, np.inf)
    scale = np.abs(mean)
    q = weights.shape[0]
    m = max(n_integration, q)
    w = np.zeros((m, history.shape[1]), dtype=complex)
    w[:n_integration] = 1.0 / n_integration
    w[:q] -= weights
    gain = np.sqrt(np.sum(np.abs(w) ** 2, axis=0))
    allow = K_NOISE * u_block * gain + ROUNDOFF * scale
    return left, scale, allow


def residual_decaying(residual_rms: np.ndarray, dof: int) -> np.ndarray:
    """Whether each channel's block residual is still shrinking (ringing, not noise).

    Compares the median squared residual of the newer half of the last
    ``FIT_DIFFS_HIGH`` blocks with the older half; under stationary white noise the log
    of that ratio has a standard deviation of about ``2.51 / sqrt(dof h)`` (h blocks per
    half), and a drop of more than ``K_NOISE`` of those is taken as a transient.
    """
    r2 = np.asarray(residual_rms, dtype=float)[-FIT_DIFFS_HIGH:] ** 2
    h = r2.shape[0] // 2
    if h < 3 or dof < 4:
        return np.zeros(r2.shape[1:], dtype=bool)
    older = np.median(r2[-2 * h:-h], axis=0)
    newer = np.median(r2[-h:], axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        drop = np.log(older / newer)
    drop = np.nan_to_num(drop, nan=0.0, posinf=np.inf, neginf=0.0)
    return drop > K_NOISE * 2.5066 / np.sqrt(dof * h)
