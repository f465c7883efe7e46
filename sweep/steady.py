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
has a root near 1); the check allows ``K_NOISE`` standard deviations of that. The noise level is the smaller of the
residual-based uncertainty of a block (which a transient ringing in the residual inflates)
and the scatter the Prony fit leaves (which a transient of one or two modes does not).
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
          tolerance: float) -> tuple[bool, float]:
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

    Returns
    -------
    settled : bool
        Every channel's estimated transient in the integrated mean is within
        ``tolerance * |mean|`` plus the noise allowance.
    transient : float
        Largest estimated relative transient over channels (``inf`` when not converging).
    """
    mean = history[-n_integration:].mean(axis=0)
    z_inf, u_block, weights = extrapolate(history, u_residual)
    left = np.abs(mean - z_inf)
    left = np.where(np.isfinite(left), left, np.inf)
    scale = np.abs(mean)
    # noise gain of mean - z_inf as a linear combination of the (independent) estimates
    m = max(n_integration, 3)
    w = np.zeros((m, history.shape[1]), dtype=complex)
    w[:n_integration] = 1.0 / n_integration
    w[:3] -= weights
    gain = np.sqrt(np.sum(np.abs(w) ** 2, axis=0))
    allow = K_NOISE * u_block * gain + ROUNDOFF * scale
    ok = left <= tolerance * scale + allow
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = np.where(scale > 0, left / scale, np.where(left > allow, np.inf, 0.0))
    return bool(np.all(ok)), float(np.max(rel)) if rel.size else 0.0
