"""General rational transfer-function fits to a measured FRF (vector fitting).

The model is ``H(x) = B(x) / A(x) * exp(-j w delay_s)`` with ``x = s = j w`` (domain
``"s"``) or ``x = z = exp(j w T)``, ``T = 1 / sample_rate_hz`` (domain ``"z"``). ``A`` is monic
of degree ``den_order``, ``B`` of degree ``num_order``; both are given in **descending powers
of s or z**. In ``z`` a numerator of lower degree is a causal filter with a built-in delay of
``den_order - num_order`` samples: ``B(z)/A(z) = z^-(n-m) (b0 + b1 z^-1 + ...) / (1 + a1 z^-1
+ ...)``, so the same coefficient arrays read as polynomials in ``z^-1``.

Method: relaxed vector fitting (Gustavsen & Semlyen 1999, Gustavsen 2006). The response is
written in partial fractions ``sum_k r_k / (x - a_k)`` (plus a polynomial part when
``num_order >= den_order``), a basis that stays well conditioned for lightly damped poles
spread over decades, where monomial (Sanathanan-Koerner) bases do not. Each iteration
solves one linear least-squares problem for a weighting function ``sigma(x)`` with the
current poles and moves the poles to the zeros of ``sigma``; the residues are then fitted
with the poles fixed. In ``s`` the frequency is scaled, ``x = s / w0`` with ``w0`` the
geometric mean of the band edges. A numerator of degree ``m < den_order - 1`` is imposed as
the linear constraints ``sum_k r_k a_k^j = 0``, ``j < den_order - 1 - m``. Zeros are the
finite generalised eigenvalues of the Rosenbrock pencil of the fitted state space.

Weights: ``1 / uncertainty`` when the complex standard uncertainty is given (every value must
be finite and > 0, else :class:`ConfigError`); otherwise ``1 / |response|`` (relative error,
about equal weight in dB and degrees; ``|response|`` floored at ``1e-12`` of its largest).

This module holds the result, input validation, the public fits (delay handling included) and
order selection; the vector-fitting core in the scaled variable is in the private module
:mod:`sinelab.identify.fit._vector_fit`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from sinelab.data.errors import ConfigError

from sinelab.identify.fit._vector_fit import Core, initial_poles, vector_fit

DOMAINS = ("s", "z")
#: in ``s`` the numerator may exceed the denominator degree by this much (a lead, a PID)
MAX_EXCESS_S = 2


# -- the result ------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class RationalFit:
    """A fitted ``H(x) = gain * prod(x - zeros) / prod(x - poles) * exp(-j w delay_s)``.

    Attributes
    ----------
    numerator, denominator : ndarray
        Coefficients in descending powers of ``s`` (domain ``"s"``, unscaled, rad/s) or of
        ``z`` (domain ``"z"``); ``denominator[0] == 1``.
    delay_s : float
        Pure delay, s (known, or fitted when ``fit_delay``).
    domain : str
        ``"s"`` or ``"z"``.
    sample_rate_hz : float or None
        Required for ``"z"``; kept for :meth:`as_instrument_table` in ``"s"``.
    poles, zeros : ndarray of complex
        In rad/s (``"s"``) or in the z-plane (``"z"``), sorted by natural frequency.
    gain : float
        Leading coefficient of ``numerator`` (the high-frequency gain factor).
    residual_rms_db, residual_rms_deg : float
        RMS of ``20 log10 |fit / data|`` and of ``angle(fit / data)`` over the points.
    relative_rms : float
        RMS of ``|fit - data| / |data|``.
    chi2 : float
        ``sum 2 |fit - data|^2 / u^2`` (each complex point has two components of variance
        ``u^2 / 2``); ``nan`` without uncertainties.
    dof : int
        ``2 n_points - (den_order + num_order + 1) - fit_delay``.
    iterations : int
        Pole relocations done; ``converged`` when the last moved every pole by less than
        ``tol`` (relative in ``s``, absolute in the z-plane).
    """

    numerator: np.ndarray
    denominator: np.ndarray
    delay_s: float
    domain: str
    sample_rate_hz: float | None
    poles: np.ndarray
    zeros: np.ndarray
    gain: float
    residual_rms_db: float
    residual_rms_deg: float
    relative_rms: float
    iterations: int
    converged: bool
    num_order: int
    den_order: int
    chi2: float
    dof: int
    n_points: int
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def reduced_chi2(self) -> float:
        return self.chi2 / self.dof if self.dof > 0 else float("nan")

    def is_stable(self) -> bool:
        if self.domain == "s":
            return bool(np.all(self.poles.real < 0))
        return bool(np.all(np.abs(self.poles) < 1))

    def freqresp(self, frequency_hz) -> np.ndarray:
        """Complex response at ``frequency_hz`` (array, Hz), delay included; same shape."""
        f = np.asarray(frequency_hz, dtype=float)
        if not np.all(np.isfinite(f)):
            raise ConfigError("frequency_hz: must be finite")
        return _zpk_response(f, self.zeros, self.poles, self.gain, self.delay_s,
                             self.domain, self.sample_rate_hz)

    def as_instrument_table(self, sample_rate_hz: float | None = None) -> dict[str, Any]:
        """The ``[instrument]`` table of a ``sim:lti`` sweep config simulating this fit.

        Needs domain ``"s"``, a proper fit (``num_order <= den_order``), poles in the open
        left half-plane and a sample rate (the argument, or the fit's ``sample_rate_hz``).
        """
        if self.domain != "s":
            raise ConfigError(f"domain = {self.domain!r}: sim:lti takes a continuous (\"s\") fit")
        if self.num_order > self.den_order:
            raise ConfigError(f"num_order = {self.num_order}: sim:lti needs a proper transfer "
                              f"function, num_order <= den_order = {self.den_order}")
        if not self.is_stable():
            raise ConfigError("poles: sim:lti simulates stable systems only; fit with stable=True")
        fs = self.sample_rate_hz if sample_rate_hz is None else sample_rate_hz
        if fs is None or not (isinstance(fs, (int, float)) and math.isfinite(fs) and fs > 0):
            raise ConfigError(f"sample_rate_hz = {fs!r}: must be a number > 0 (Hz)")
        return {"kind": "sim:lti", "sample_rate_hz": float(fs),
                "numerator": [float(v) for v in self.numerator],
                "denominator": [float(v) for v in self.denominator],
                "delay_s": float(self.delay_s)}


# -- validation -----------------------------------------------------------------------------

def _integer(name: str, value: Any, lo: int, hi: int | None = None, why: str = "") -> int:
    ok = isinstance(value, (int, np.integer)) and not isinstance(value, bool)
    if ok and value >= lo and (hi is None or value <= hi):
        return int(value)
    allowed = f"an integer >= {lo}" if hi is None else f"an integer in {lo} .. {hi}"
    raise ConfigError(f"{name} = {value!r}: must be {allowed}{why}")


def _number(name: str, value: Any, *, gt: float | None = None, ge: float | None = None) -> float:
    ok = isinstance(value, (int, float, np.floating, np.integer)) and not isinstance(value, bool)
    v = float(value) if ok else math.nan
    if ok and math.isfinite(v) and (gt is None or v > gt) and (ge is None or v >= ge):
        return v
    bound = f" > {gt}" if gt is not None else f" >= {ge}" if ge is not None else ""
    raise ConfigError(f"{name} = {value!r}: must be a finite number{bound}")


def _check_data(frequency_hz, response, uncertainty, domain, sample_rate_hz):
    if domain not in DOMAINS:
        raise ConfigError(f"domain = {domain!r}: must be one of {', '.join(DOMAINS)}")
    f = np.asarray(frequency_hz, dtype=float)
    if f.ndim != 1 or f.size == 0:
        raise ConfigError(f"frequency_hz: must be a non-empty 1-D array, got shape {f.shape}")
    if not np.all(np.isfinite(f) & (f > 0)):
        i = int(np.flatnonzero(~(np.isfinite(f) & (f > 0)))[0])
        raise ConfigError(f"frequency_hz[{i}] = {f[i]!r}: must be finite and > 0 (Hz)")
    h = np.asarray(response, dtype=complex)
    if h.shape != f.shape:
        raise ConfigError(f"response: shape {h.shape} differs from frequency_hz {f.shape}")
    if not np.all(np.isfinite(h)):
        i = int(np.flatnonzero(~np.isfinite(h))[0])
        raise ConfigError(f"response[{i}] = {h[i]!r}: must be finite")
    fs = None
    if domain == "z" or sample_rate_hz is not None:
        if domain == "z" and sample_rate_hz is None:
            raise ConfigError("sample_rate_hz is missing: domain 'z' needs it (Hz)")
        fs = _number("sample_rate_hz", sample_rate_hz, gt=0)
    if domain == "z" and f.max() > fs / 2:
        raise ConfigError(f"frequency_hz = {f.max():g}: above the Nyquist frequency "
                          f"{fs / 2:g} Hz of sample_rate_hz = {fs:g}")
    if uncertainty is None:
        mag = np.abs(h)
        w = 1.0 / np.maximum(mag, 1e-12 * max(mag.max(), 1e-300))
    else:
        u = np.asarray(uncertainty, dtype=float)
        if u.shape != f.shape:
            raise ConfigError(f"uncertainty: shape {u.shape} differs from frequency_hz {f.shape}")
        bad = ~(np.isfinite(u) & (u > 0))
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise ConfigError(f"uncertainty[{i}] = {u[i]!r}: must be finite and > 0 "
                              "(drop the point, or fit without uncertainty)")
        w = 1.0 / u
    return f, h, w, fs


def _check_orders(num_order, den_order, domain, n_points, fit_delay):
    n = _integer("den_order", den_order, 0)
    hi = n + (MAX_EXCESS_S if domain == "s" else 0)
    why = (f" (den_order + {MAX_EXCESS_S})" if domain == "s"
           else " (den_order: a causal filter in z)")
    m = _integer("num_order", num_order, 0, hi, why)
    need = n + m + 2 + int(fit_delay)
    if 2 * n_points < need:
        raise ConfigError(f"frequency_hz: {n_points} points are too few for num_order = {m}, "
                          f"den_order = {n}; need 2 x points >= {need}")
    return m, n


# -- public fits ---------------------------------------------------------------------------

def _sort_roots(r: np.ndarray, domain: str) -> np.ndarray:
    r = np.asarray(r, dtype=complex)
    if domain == "s":
        key = np.abs(r)
    else:
        with np.errstate(divide="ignore"):
            key = np.abs(np.log(np.where(r == 0, 1e-300, r)))
    return r[np.lexsort((r.imag, key))]


def _variable(f, domain, fs):
    w = 2 * np.pi * f
    return 1j * w if domain == "s" else np.exp(1j * w / fs)


def _zpk_response(f, zeros, poles, gain, delay_s, domain, fs):
    x = _variable(f, domain, fs)
    h = gain * np.exp(-2j * np.pi * f * delay_s)
    for zk in zeros:
        h = h * (x - zk)
    for pk in poles:
        h = h / (x - pk)
    return h


def _fit_at_delay(f, h, w, n, m, domain, fs, stable, iterations, tol, tau) -> Core:
    """Vector fit of ``h exp(j w tau)`` in the scaled variable; poles/zeros unscaled."""
    om = 2 * np.pi * f
    hd = h * np.exp(1j * om * tau)
    if domain == "s":
        w0 = math.sqrt(om.min() * om.max())
        x = 1j * om / w0
        start = initial_poles(n, om.min() / w0, om.max() / w0, "s", 1.0)
    else:
        w0 = 1.0
        x = np.exp(1j * om / fs)
        wmax = min(om.max(), 0.95 * math.pi * fs)
        start = initial_poles(n, min(om.min(), wmax / 10), wmax, "z", 1.0 / fs)
    core = vector_fit(x, hd, w, n, m, domain, stable, iterations, tol, start)
    if domain == "s":
        core = core._replace(poles=core.poles * w0, zeros=core.zeros * w0,
                             gain=core.gain * w0 ** (n - m))
    return core


def _top_octave(f, h):
    """The points of the top octave (at least the top 3), ascending in frequency."""
    order = np.argsort(f)
    f, h = f[order], h[order]
    top = max(int(np.sum(f >= f[-1] / 2)), min(3, f.size))
    return f[-top:], h[-top:]


def _delay_guess(f, h) -> float:
    """Phase slope over the top octave, as a delay >= 0."""
    f, h = _top_octave(f, h)
    if f.size < 2:
        return 0.0
    slope = np.polyfit(2 * np.pi * f, np.unwrap(np.angle(h)), 1)[0]
    return max(-float(slope), 0.0)


def fit_rational(frequency_hz, response, *, num_order: int, den_order: int,
                 uncertainty=None, domain: str = "s", sample_rate_hz: float | None = None,
                 delay_s: float = 0.0, fit_delay: bool = False, stable: bool = False,
                 iterations: int = 30, tol: float = 1e-12) -> RationalFit:
    """Fit ``B(x)/A(x) exp(-j w delay)`` to a measured FRF by vector fitting.

    Parameters
    ----------
    frequency_hz : array, shape (n,)
        Hz, finite, > 0 (and <= sample_rate_hz / 2 in ``"z"``).
    response : complex array, shape (n,)
    num_order, den_order : int
        Degrees of ``B`` and ``A``: ``0 <= num_order <= den_order + 2`` in ``"s"``,
        ``<= den_order`` in ``"z"``; ``2 n >= num_order + den_order + 2 (+1 with fit_delay)``.
    uncertainty : array, shape (n,), optional
        Complex standard uncertainty per point (finite, > 0): weights ``1/u``. Without it the
        weights are ``1/|response|`` (relative error).
    domain : {"s", "z"}
        Continuous (``x = j w``) or discrete (``x = exp(j w / sample_rate_hz)``).
    sample_rate_hz : float, optional
        Required for ``"z"``.
    delay_s : float
        A known delay, s (>= 0), removed before fitting; with ``fit_delay`` the first guess.
    fit_delay : bool
        Also estimate the delay: a grid of 21 delays over +-1/f_max around the first guess
        (``delay_s`` if > 0, else the phase slope of the top octave), each a full fit, then
        a bounded Brent search of the weighted residual between the grid neighbours of the
        best. Delays are kept >= 0. In ``"z"`` whole-sample delays trade off against
        ``num_order``.
    stable : bool
        Reflect unstable poles (``Re p > 0`` -> ``-Re p``; ``|z| > 1`` -> ``1/conj(z)``) at
        every iteration, so the fit is stable.
    iterations : int
        Most pole relocations (>= 1); the iterate with the smallest residual is kept.
    tol : float
        Converged when a relocation moves every pole by less than ``tol`` (relative in
        ``"s"``, absolute in the z-plane).

    Returns
    -------
    RationalFit
    """
    f, h, w, fs = _check_data(frequency_hz, response, uncertainty, domain, sample_rate_hz)
    m, n = _check_orders(num_order, den_order, domain, f.size, bool(fit_delay))
    iterations = _integer("iterations", iterations, 1)
    tol = _number("tol", tol, gt=0)
    tau = _number("delay_s", delay_s, ge=0)
    args = (f, h, w, n, m, domain, fs, bool(stable), iterations, tol)
    info: dict[str, Any] = {}
    if fit_delay:
        core, tau, info = _search_delay(args, tau if tau > 0 else _delay_guess(f, h), f.max())
    else:
        core = _fit_at_delay(*args, tau)
    return _finish(core, f, h, uncertainty, n, m, domain, fs, tau, bool(fit_delay), info)


def _search_delay(args, tau0, f_max):
    from scipy.optimize import minimize_scalar

    cache: dict[float, Core] = {}

    def run(tau):
        tau = max(float(tau), 0.0)
        if tau not in cache:
            cache[tau] = _fit_at_delay(*args, tau)
        return cache[tau]

    span = 1.0 / f_max
    grid = np.linspace(max(tau0 - span, 0.0), tau0 + span, 21)
    costs = np.array([run(t).cost for t in grid])
    i = int(np.argmin(costs))
    lo, hi = grid[max(i - 1, 0)], grid[min(i + 1, grid.size - 1)]
    res = minimize_scalar(lambda t: run(t).cost, bounds=(lo, hi), method="bounded",
                          options={"xatol": 1e-9 * span, "maxiter": 100})
    best = min(cache, key=lambda t: cache[t].cost)
    info = {"delay_guess_s": tau0, "delay_fits": len(cache), "delay_search": str(res.message)}
    return cache[best], best, info


def _finish(core, f, h, uncertainty, n, m, domain, fs, tau, fit_delay, info) -> RationalFit:
    poles = _sort_roots(core.poles, domain)
    zeros = _sort_roots(core.zeros, domain)
    den = np.real(np.atleast_1d(np.poly(poles))) if n else np.ones(1)
    num = core.gain * (np.real(np.atleast_1d(np.poly(zeros))) if m else np.ones(1))
    fit = _zpk_response(f, zeros, poles, core.gain, tau, domain, fs)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = fit / h
        db = 20 * np.log10(np.abs(ratio))
        rel = np.abs(fit - h) / np.abs(h)
    chi2 = math.nan
    if uncertainty is not None:
        chi2 = float(np.sum(2 * np.abs(fit - h) ** 2 / np.asarray(uncertainty, float) ** 2))
    for a in (num, den, poles, zeros):
        a.setflags(write=False)
    return RationalFit(
        numerator=num, denominator=den, delay_s=float(tau), domain=domain,
        sample_rate_hz=fs, poles=poles, zeros=zeros, gain=float(core.gain),
        residual_rms_db=float(np.sqrt(np.mean(db ** 2))),
        residual_rms_deg=float(np.degrees(np.sqrt(np.mean(np.angle(ratio) ** 2)))),
        relative_rms=float(np.sqrt(np.mean(rel ** 2))),
        iterations=core.iterations, converged=core.converged, num_order=m, den_order=n,
        chi2=chi2, dof=2 * f.size - (n + m + 1) - int(fit_delay), n_points=int(f.size),
        info=info)


def fit_rational_dataset(dataset, response_name: str, *, use_uncertainty: bool = True,
                         settled_only: bool = True, **kw) -> RationalFit:
    """:func:`fit_rational` of one response of an :class:`~sinelab.data.frf.FRFDataset`.

    ``use_uncertainty`` weights by the stored uncertainty; ``settled_only`` drops points
    whose ``diagnostics["settled"]`` is false. In domain ``"z"`` the sample rate defaults
    to the sweep's ``sample_rate_hz``. Other keywords go to :func:`fit_rational`.
    """
    if response_name not in dataset.responses:
        raise ConfigError(f"response_name = {response_name!r}: not in sweep {dataset.name!r}; "
                          f"responses: {', '.join(dataset.responses) or 'none'}")
    r = dataset.responses[response_name]
    keep = np.ones(len(dataset), dtype=bool)
    if settled_only and "settled" in dataset.diagnostics:
        keep = np.asarray(dataset.diagnostics["settled"], dtype=bool)
    if kw.get("domain", "s") == "z" and kw.get("sample_rate_hz") is None:
        kw["sample_rate_hz"] = dataset.metadata.get("sample_rate_hz")
    u = np.asarray(r.uncertainty)[keep] if use_uncertainty else None
    return fit_rational(np.asarray(dataset.frequency_hz)[keep], np.asarray(r.value)[keep],
                        uncertainty=u, **kw)


# -- order selection ---------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class OrderSuggestion:
    """Fits of increasing order and the suggested one (see :func:`suggest_order`)."""

    den_orders: tuple[int, ...]
    num_orders: tuple[int, ...]
    fits: tuple[RationalFit | None, ...]
    residual_rms_db: np.ndarray
    residual_rms_deg: np.ndarray
    relative_rms: np.ndarray
    reduced_chi2: np.ndarray
    relative_degree: int
    suggested: int
    rule: str

    @property
    def best(self) -> RationalFit:
        """The fit at the suggested denominator order."""
        return self.fits[self.den_orders.index(self.suggested)]

    def table(self) -> str:
        head = (f"{'den':>4} {'num':>4} {'rms dB':>10} {'rms deg':>10} {'rel rms':>10} "
                f"{'chi2/dof':>10}  stable")
        lines = [head]
        for i, (n, m, fit) in enumerate(zip(self.den_orders, self.num_orders, self.fits)):
            mark = "  <- suggested" if n == self.suggested else ""
            stab = "-" if fit is None else ("yes" if fit.is_stable() else "no")
            chi = self.reduced_chi2[i]
            lines.append(f"{n:>4} {m:>4} {self.residual_rms_db[i]:>10.3g} "
                         f"{self.residual_rms_deg[i]:>10.3g} {self.relative_rms[i]:>10.3g} "
                         f"{'-' if math.isnan(chi) else format(chi, '.3g'):>10}  {stab}{mark}")
        lines.append(f"relative degree {self.relative_degree}; {self.rule}")
        return "\n".join(lines)


def relative_degree_guess(f, h) -> int:
    """Magnitude slope over the top octave in units of -20 dB/decade."""
    f, h = _top_octave(f, np.abs(h))
    if f.size < 2 or np.any(h == 0) or f[0] == f[-1]:
        return 0
    slope = np.polyfit(np.log10(f), 20 * np.log10(h), 1)[0]
    return int(np.clip(round(-slope / 20), -MAX_EXCESS_S, 10 ** 6))


def suggest_order(frequency_hz, response, *, uncertainty=None, max_order: int = 12,
                  min_order: int = 1, domain: str = "s", sample_rate_hz: float | None = None,
                  relative_degree: int | None = None, improvement: float = 10.0,
                  **fit_kw) -> OrderSuggestion:
    """Fit denominator orders ``min_order .. max_order`` and suggest one.

    The numerator order is ``max(den - relative_degree, 0)``; ``relative_degree`` defaults
    to the high-frequency magnitude slope (``"s"``: round(-slope / 20 dB/decade) over the top
    octave) or to 1 (``"z"``: a sampled continuous system without delay). Orders the number
    of points cannot support are skipped; a fit that fails is listed with ``nan``.

    Rule: with ``uncertainty``, the smallest order with ``chi2/dof <= 1 + 3 sqrt(2/dof)`` (at
    the noise level: within 3 standard deviations of the chi-square mean). Otherwise (or when
    no order reaches the noise level) the smallest order that no higher order tried beats by
    more than ``improvement`` (10x) in relative RMS residual -- "beats" over any higher order,
    not just the next one, since resonances add poles two at a time.
    """
    f, h, _, fs = _check_data(frequency_hz, response, uncertainty, domain, sample_rate_hz)
    hi = _integer("max_order", max_order, 1)
    lo = _integer("min_order", min_order, 0, hi, f" (max_order = {hi})")
    factor = _number("improvement", improvement, gt=1)
    if relative_degree is None:
        rdeg = relative_degree_guess(f, h) if domain == "s" else 1
    else:
        rdeg = _integer("relative_degree", relative_degree,
                        -MAX_EXCESS_S if domain == "s" else 0)
    fit_delay = bool(fit_kw.get("fit_delay", False))
    dens, nums, fits = [], [], []
    for n in range(lo, hi + 1):
        m = max(n - rdeg, 0)
        if 2 * f.size < n + m + 2 + int(fit_delay):
            break
        dens.append(n)
        nums.append(m)
        try:
            fits.append(fit_rational(f, h, num_order=m, den_order=n, uncertainty=uncertainty,
                                     domain=domain, sample_rate_hz=fs, **fit_kw))
        except np.linalg.LinAlgError:
            fits.append(None)
    if not dens:
        raise ConfigError(f"min_order = {lo}: too few points ({f.size}) to fit it")

    def col(attr):
        return np.array([math.nan if x is None else getattr(x, attr) for x in fits])

    rel, chi = col("relative_rms"), col("reduced_chi2")
    dof = np.array([2 * f.size - (n + m + 1) - int(fit_delay) for n, m in zip(dens, nums)])
    suggested, rule = None, ""
    if uncertainty is not None:
        limit = 1 + 3 * np.sqrt(2.0 / np.maximum(dof, 1))
        ok = np.flatnonzero(chi <= limit)
        if ok.size:
            suggested = dens[int(ok[0])]
            rule = "smallest order with chi2/dof <= 1 + 3 sqrt(2/dof) (at the noise level)"
    if suggested is None:
        finite = np.where(np.isfinite(rel), rel, np.inf)
        for i in range(len(dens)):
            rest = finite[i + 1:]
            if np.isfinite(finite[i]) and (rest.size == 0 or finite[i] <= factor * rest.min()):
                suggested = dens[i]
                break
        suggested = dens[-1] if suggested is None else suggested
        rule = (("no order reached chi2/dof at the noise level; " if uncertainty is not None
                 else "") + f"smallest order no higher order beats by more than {factor:g}x "
                "in relative RMS")
    return OrderSuggestion(tuple(dens), tuple(nums), tuple(fits), col("residual_rms_db"),
                           col("residual_rms_deg"), rel, chi, rdeg, suggested, rule)


def write_rational_file(fit: "RationalFit", path, *, source: str, response: str, sweeps,
                        sample_rate_hz: float) -> None:
    """Write a rational fit as TOML (``tomli_w``, in one piece): a ``sim:lti``
    ``[instrument]`` table (domain s, stable), which ``sweep run`` simulates, or else the
    discrete coefficients in ``[fit]``; the poles, zeros and residuals as comments.

    Parameters
    ----------
    fit : RationalFit
    path : path-like
        The ``.toml`` file written.
    source : str
        The measured file the fit came from; ``response``: the fitted response's name;
        ``sweeps``: the sweeps fitted (comments and description).
    sample_rate_hz : float
        The instrument's sample rate where the fit has none, Hz.
    """
    import tomli_w

    from sinelab.data.atomic import write_atomically

    comments = [f"# rational fit of {response} from {source} (sweeps: {', '.join(sweeps)})",
                f"# orders {fit.num_order}/{fit.den_order}, domain {fit.domain}; residuals "
                f"{fit.residual_rms_db:.3g} dB / {fit.residual_rms_deg:.3g} deg rms",
                "# poles:  " + ", ".join(f"{p:.6g}" for p in fit.poles),
                "# zeros:  " + ", ".join(f"{z:.6g}" for z in fit.zeros)]
    doc: dict[str, Any] = {
        "name": f"{response}-rational",
        "description": f"rational fit of {response}, orders {fit.num_order}/{fit.den_order}"}
    if fit.domain == "s" and fit.is_stable():
        doc["instrument"] = fit.as_instrument_table(fit.sample_rate_hz or sample_rate_hz)
    else:
        doc["fit"] = {"domain": fit.domain,
                      "sample_rate_hz": float(fit.sample_rate_hz or 0.0),
                      "numerator": [float(x) for x in fit.numerator],
                      "denominator": [float(x) for x in fit.denominator],
                      "delay_s": float(fit.delay_s)}
    write_atomically(path, "\n".join(comments) + "\n" + tomli_w.dumps(doc),
                     parameter="path")
