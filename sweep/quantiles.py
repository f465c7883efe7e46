"""Quantiles of the chi-square and F distributions, without scipy.

``import scipy.stats`` costs about 0.3 s a process (more than a short simulated sweep), and
the engine needs only the quantiles of its noise tests: chi-square by Newton's method on
the regularised incomplete gamma function, F by bisection on the regularised incomplete
beta function (Numerical Recipes, 3rd ed., sections 6.2 and 6.4). ``tests/sweep/test_demod.py``
checks both against ``scipy.stats``.
"""

from __future__ import annotations

import math
from functools import lru_cache


def _gamma_p(a: float, x: float) -> float:
    """Regularised lower incomplete gamma function P(a, x): the series below a + 1, the
    continued fraction of Q = 1 - P above (Numerical Recipes, 3rd ed., section 6.2)."""
    if x <= 0.0:
        return 0.0
    log_front = -x + a * math.log(x) - math.lgamma(a)
    if x < a + 1.0:
        term = total = 1.0 / a
        n = a
        while abs(term) > abs(total) * 1e-17:
            n += 1.0
            term *= x / n
            total += term
        return total * math.exp(log_front)
    tiny = 1e-300
    b = x + 1.0 - a
    c, d = 1.0 / tiny, 1.0 / b
    h = d
    i = 0
    while True:
        i += 1
        an = -i * (i - a)
        b += 2.0
        d = an * d + b
        d = tiny if abs(d) < tiny else d
        c = b + an / c
        c = tiny if abs(c) < tiny else c
        d = 1.0 / d
        step = d * c
        h *= step
        if abs(step - 1.0) < 1e-16 or i > 10_000:
            break
    return 1.0 - math.exp(log_front) * h


@lru_cache(maxsize=None)
def chi2_quantile(p: float, dof: int) -> float:
    """The ``p`` quantile of the chi-square distribution with ``dof`` degrees of freedom
    (scipy's ``chi2.ppf``, without importing scipy: about 0.3 s a process). Newton's
    method on P(dof/2, x/2) from the Wilson-Hilferty approximation, safeguarded by
    bisection; relative accuracy about 1e-12 for p up to 0.999, the one this module
    uses (tests/sweep/test_demod.py checks it against scipy; nearer 1, 1 - P loses digits)."""
    if not (0.0 < p < 1.0) or dof < 1:
        raise ValueError(f"chi2_quantile: p = {p!r} must be in (0, 1), dof = {dof!r} >= 1")
    a = dof / 2.0
    z = math.sqrt(2.0) * _erfinv(2.0 * p - 1.0)
    k = 2.0 / (9.0 * dof)
    x = max(dof * (1.0 - k + z * math.sqrt(k)) ** 3, 1e-3) / 2.0   # in units of P(a, .)
    lo, hi = 0.0, math.inf
    for _ in range(200):
        f = _gamma_p(a, x) - p
        if f > 0:
            hi = x
        else:
            lo = x
        dens = math.exp(-x + (a - 1.0) * math.log(x) - math.lgamma(a))
        nxt = x - f / dens if dens > 0 else math.nan
        if not (lo < nxt < hi) or not math.isfinite(nxt):
            nxt = (lo + hi) / 2.0 if math.isfinite(hi) else 2.0 * x
        if abs(nxt - x) <= 1e-15 * x:
            x = nxt
            break
        x = nxt
    return 2.0 * x


def _erfinv(y: float) -> float:
    """Inverse error function: M. Giles' approximation (2010) refined by two Newton
    steps on math.erf (only the starting point of the chi-square Newton iteration)."""
    w = -math.log((1.0 - y) * (1.0 + y))
    if w < 5.0:
        w -= 2.5
        x = 2.81022636e-08
        for c in (3.43273939e-07, -3.5233877e-06, -4.39150654e-06, 0.00021858087,
                  -0.00125372503, -0.00417768164, 0.246640727, 1.50140941):
            x = c + x * w
    else:
        w = math.sqrt(w) - 3.0
        x = -0.000200214257
        for c in (0.000100950558, 0.00134934322, -0.00367342844, 0.00573950773,
                  -0.0076224613, 0.00943887047, 1.00167406, 2.83297682):
            x = c + x * w
    x *= y
    for _ in range(2):
        x -= (math.erf(x) - y) / (2.0 / math.sqrt(math.pi) * math.exp(-x * x))
    return x



def _beta_cf(a: float, b: float, x: float) -> float:
    """Continued fraction of the incomplete beta function (modified Lentz)."""
    tiny = 1e-300
    qab, qap, qam = a + b, a + 1.0, a - 1.0
    c, d = 1.0, 1.0 - qab * x / qap
    d = tiny if abs(d) < tiny else d
    d = 1.0 / d
    h = d
    for m in range(1, 10_000):
        m2 = 2 * m
        aa = m * (b - m) * x / ((qam + m2) * (a + m2))
        d = 1.0 + aa * d
        d = tiny if abs(d) < tiny else d
        c = 1.0 + aa / c
        c = tiny if abs(c) < tiny else c
        d = 1.0 / d
        h *= d * c
        aa = -(a + m) * (qab + m) * x / ((a + m2) * (qap + m2))
        d = 1.0 + aa * d
        d = tiny if abs(d) < tiny else d
        c = 1.0 + aa / c
        c = tiny if abs(c) < tiny else c
        d = 1.0 / d
        step = d * c
        h *= step
        if abs(step - 1.0) < 1e-16:
            break
    return h


def beta_inc(a: float, b: float, x: float) -> float:
    """Regularised incomplete beta function ``I_x(a, b)``."""
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    front = math.exp(math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b)
                     + a * math.log(x) + b * math.log1p(-x))
    if x < (a + 1.0) / (a + b + 2.0):
        return front * _beta_cf(a, b, x) / a
    return 1.0 - front * _beta_cf(b, a, 1.0 - x) / b


@lru_cache(maxsize=None)
def f_quantile(p: float, dfn: float, dfd: float) -> float:
    """The ``p`` quantile of the F distribution with ``dfn``, ``dfd`` degrees of freedom
    (scipy's ``f.ppf``): bisection on ``I_x(dfn/2, dfd/2)``, ``F = dfd x / (dfn (1 - x))``;
    relative accuracy about 1e-12."""
    if not (0.0 < p < 1.0) or not (dfn > 0 and dfd > 0):
        raise ValueError(f"f_quantile: p = {p!r} must be in (0, 1), dfn = {dfn!r} and "
                         f"dfd = {dfd!r} > 0")
    a, b = dfn / 2.0, dfd / 2.0
    lo, hi = 0.0, 1.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if beta_inc(a, b, mid) < p:
            lo = mid
        else:
            hi = mid
        if hi - lo <= 1e-15 * hi:
            break
    x = 0.5 * (lo + hi)
    return dfd * x / (dfn * (1.0 - x))
