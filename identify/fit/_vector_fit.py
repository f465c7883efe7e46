"""Vector-fitting numerical core of :mod:`sinelab.identify.fit.rational` (a private module
of that subpackage: only :mod:`sinelab.identify.fit` imports it).

Relaxed vector fitting (Gustavsen & Semlyen 1999, Gustavsen 2006) in the working variable
``x`` (``s / w0`` or ``z``): the partial-fraction basis and its real state-space form, the
numerator-degree constraint, one pole relocation (zeros of the weighting function
``sigma``), the residue fit with the poles fixed, stability reflection, Gustavsen's starting
poles (:func:`initial_poles`), zeros and gain from the Rosenbrock pencil, and the iteration
loop (:func:`vector_fit`, returning a :class:`Core`).

Nothing here knows about Hz, delays, validation or the
:class:`~sinelab.identify.fit.rational.RationalFit` result:
:func:`~sinelab.identify.fit.rational.fit_rational` scales the frequency, removes the
delay, calls :func:`vector_fit` and unscales the poles and zeros.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

_DT_LOW, _DT_HIGH = 1e-8, 1e8   # relaxed-VF limits of sigma's constant term


def _realify(a: np.ndarray) -> np.ndarray:
    return np.concatenate((a.real, a.imag), axis=0)


def _lstsq(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Least squares with unit-norm columns (the scaling is undone in the result)."""
    s = np.linalg.norm(a, axis=0)
    s[s == 0] = 1.0
    return np.linalg.lstsq(a / s, b, rcond=None)[0] / s


def _split(poles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Real poles and one of each complex pair (imag > 0), from conjugate-closed ``poles``."""
    return poles[poles.imag == 0].real, poles[poles.imag > 0]


def _basis(x, pr, pc) -> np.ndarray:
    """(N, n) columns: 1/(x-a) per real pole; 1/(x-a)+1/(x-a*), j/(x-a)-j/(x-a*) per pair."""
    cols = [1.0 / (x[:, None] - pr[None, :])]
    if pc.size:
        p1 = 1.0 / (x[:, None] - pc[None, :])
        p2 = 1.0 / (x[:, None] - np.conj(pc)[None, :])
        pair = np.empty((x.size, 2 * pc.size), dtype=complex)
        pair[:, 0::2] = p1 + p2
        pair[:, 1::2] = 1j * (p1 - p2)
        cols.append(pair)
    return np.concatenate(cols, axis=1)


def _state_space(pr, pc) -> tuple[np.ndarray, np.ndarray]:
    """Real (A, B) whose C (xI - A)^-1 B equals ``_basis @ C`` (same column order)."""
    n = pr.size + 2 * pc.size
    a = np.zeros((n, n))
    b = np.zeros(n)
    k = pr.size
    a[np.arange(k), np.arange(k)] = pr
    b[:k] = 1.0
    for i, p in enumerate(pc):
        j = k + 2 * i
        a[j:j + 2, j:j + 2] = [[p.real, p.imag], [-p.imag, p.real]]
        b[j] = 2.0
    return a, b


def _numerator_space(pr, pc, m: int) -> np.ndarray:
    """Basis of residue vectors whose partial fractions have a numerator of degree <= m."""
    n = pr.size + 2 * pc.size
    k = n - 1 - m
    if k <= 0:
        return np.eye(n)
    rows = np.empty((k, n))
    for j in range(k):
        rows[j, :pr.size] = pr ** j
        pj = pc ** j
        rows[j, pr.size::2] = 2 * pj.real
        rows[j, pr.size + 1::2] = -2 * pj.imag
    rows /= np.linalg.norm(rows, axis=1, keepdims=True)
    return np.linalg.svd(rows)[2][k:].T


def _design(x, pr, pc, m):
    n = pr.size + 2 * pc.size
    phi = _basis(x, pr, pc)
    space = _numerator_space(pr, pc, m)
    poly = x[:, None] ** np.arange(max(m - n + 1, 0))[None, :]
    return phi, space, poly


def _relocate(x, h, w, pr, pc, m):
    """One relaxed-VF pole relocation: the zeros of the fitted weighting function sigma."""
    phi, space, poly = _design(x, pr, pc, m)
    npts, n = phi.shape
    wh = w * h
    a_num = w[:, None] * np.concatenate((phi @ space, poly), axis=1)
    a_sig = -wh[:, None] * np.concatenate((phi, np.ones((npts, 1))), axis=1)
    a = _realify(np.concatenate((a_num, a_sig), axis=1))
    scale = np.linalg.norm(wh) / npts
    norm_row = np.zeros(a.shape[1])
    norm_row[-(n + 1):] = scale * np.real(np.concatenate((phi.sum(axis=0), [npts])))
    b = np.zeros(a.shape[0] + 1)
    b[-1] = npts * scale
    sol = _lstsq(np.vstack((a, norm_row)), b)
    dt, ct = sol[-1], sol[-(n + 1):-1]
    if not _DT_LOW <= abs(dt) <= _DT_HIGH:   # sigma's constant pinned: non-relaxed solve
        sign = 1.0 if dt >= 0 else -1.0
        dt = sign * (_DT_LOW if abs(dt) < _DT_LOW else _DT_HIGH)
        ct = _lstsq(_realify(np.concatenate((a_num, a_sig[:, :-1]), axis=1)),
                    _realify(wh * dt))[-n:]
    a_ss, b_ss = _state_space(pr, pc)
    return np.linalg.eigvals(a_ss - np.outer(b_ss, ct) / dt)


def _residues(x, h, w, pr, pc, m):
    """Residues (real-form coefficients) and polynomial part with the poles fixed."""
    phi, space, poly = _design(x, pr, pc, m)
    a = w[:, None] * np.concatenate((phi @ space, poly), axis=1)
    y = _lstsq(_realify(a), _realify(w * h))
    c = space @ y[:space.shape[1]]
    e = y[space.shape[1]:]
    model = phi @ c + poly @ e
    cost = float(np.sum((w * np.abs(model - h)) ** 2))
    return c, e, cost


def _reflect(poles, domain):
    if domain == "s":
        return np.where(poles.real > 0, -poles.real + 1j * poles.imag, poles)
    big = np.abs(poles) > 1
    return np.where(big, 1.0 / np.conj(np.where(big, poles, 1.0)), poles)


def _pole_change(old, new, domain) -> float:
    if old.size != new.size or (old.imag == 0).sum() != (new.imag == 0).sum():
        return math.inf
    d = np.abs(new[:, None] - old[None, :])
    if domain == "s":
        d = d / np.maximum(np.abs(old)[None, :], 1e-300)
    return float(d.min(axis=1).max())


def initial_poles(n, wmin, wmax, domain, t):
    """Gustavsen's start: pairs -b/100 +- j b, b log-spaced over the band; one real pole."""
    k = n // 2
    beta = np.geomspace(wmin, wmax, k) if k > 1 else np.full(k, math.sqrt(wmin * wmax))
    p = np.concatenate((-0.01 * beta + 1j * beta, -0.01 * beta - 1j * beta))
    if n % 2:
        p = np.concatenate(([-math.sqrt(wmin * wmax)], p))
    return np.exp(p * t) if domain == "z" else p


def _zeros_gain(pr, pc, c, e, m):
    """Zeros and leading numerator coefficient of ``C (xI-A)^-1 B + sum e_j x^j``."""
    from scipy.linalg import eigvals

    a, b = _state_space(pr, pc)
    n = b.size
    if m > n:   # improper: build the numerator polynomial (short excess, small degrees)
        poles = np.concatenate((pr, pc, np.conj(pc)))
        res = np.concatenate((c[:pr.size], c[pr.size::2] + 1j * c[pr.size + 1::2],
                              c[pr.size::2] - 1j * c[pr.size + 1::2]))
        num = (np.polymul(e[::-1], np.poly(poles)) if n else e[::-1]).astype(complex)
        for k in range(n):
            part = res[k] * np.atleast_1d(np.poly(np.delete(poles, k)))
            num[-part.size:] += part
        return np.roots(num.real), float(e[-1])
    d = float(e[0]) if m == n else 0.0
    if n == 0:
        return np.zeros(0, complex), d
    pencil = np.block([[a, b[:, None]], [c[None, :], np.array([[d]])]])
    lhs = np.zeros((n + 1, n + 1))
    lhs[np.arange(n), np.arange(n)] = 1.0
    ev = eigvals(pencil, lhs)
    ev = ev[np.isfinite(ev)]
    zeros = ev[np.argsort(np.abs(ev), kind="stable")][:m]
    r = n - m
    gain = d if r == 0 else float(c @ np.linalg.matrix_power(a, r - 1) @ b)
    return zeros, gain


class Core(NamedTuple):
    poles: np.ndarray
    zeros: np.ndarray
    gain: float
    cost: float
    iterations: int
    converged: bool


def vector_fit(x, h, w, n, m, domain, stable, iterations, tol, start) -> Core:
    """Relocate poles up to ``iterations`` times; keep the iterate of least residual."""
    pr, pc = _split(start)
    c, e, cost = _residues(x, h, w, pr, pc, m)
    best, poles, it, converged = (cost, pr, pc, c, e), start, 0, n == 0
    while n and it < iterations and not converged:
        it += 1
        new = _relocate(x, h, w, pr, pc, m)
        if stable:
            new = _reflect(new, domain)
        converged = _pole_change(poles, new, domain) < tol
        poles = new
        pr, pc = _split(poles)     # eigenvalues of a real matrix: conjugate-closed
        c, e, cost = _residues(x, h, w, pr, pc, m)
        if cost <= best[0] or it == 1:
            best = (cost, pr, pc, c, e)
    cost, pr, pc, c, e = best
    zeros, gain = _zeros_gain(pr, pc, c, e, m)
    return Core(np.concatenate((pr, pc, np.conj(pc))), zeros, gain, cost, it, converged)
