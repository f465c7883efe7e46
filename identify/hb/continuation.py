"""Continuation of harmonic-balance solutions through folds, and their stability.

A harmonic-balance system (:class:`sinelab.identify.hb.system.HBSystem`) gives the
residual ``R(y; f, a)`` of the periodic steady state (``y``: the real-packed harmonics of
the nonlinearity's input) at excitation frequency ``f`` and amplitude ``a``.
:func:`continue_branch` follows the solution curve ``R(y, p) = 0`` in ``(y, p)`` with
``p`` the frequency or the amplitude (the other held fixed) by **pseudo-arclength
continuation**: a tangent predictor, then Newton's method on ``R = 0`` together with the
arclength hyperplane ``t . (z - z_pred) = 0`` (``z = (y / |y|, p / span)``, so a step is a
relative change), with an adaptive step. The extended Jacobian ``[R_y R_p; t]`` stays
regular at a **fold** (``R_y`` singular), so the branch is followed around turning points
where a sweep would jump. Folds are where the parameter turns (its increments along the
branch change sign; the sign of the tangent's parameter component, or of ``det R_y``, is
not reliable there: the AFT grid's Jacobian jumps whenever a grid sample crosses a dead
zone's or a saturation's corner, and near a fold such a jump can flip it); each fold is
refined by a golden-section search for the parameter's extremum along the arclength.

Stability of each point: :mod:`sinelab.identify.hb.floquet` (Floquet exponents by the
monodromy matrix, the default, or Hill's method).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from sinelab.data.errors import ConfigError

from sinelab.identify.hb.floquet import (METHODS, slope_of, solution_exponents, system_cut_loop,
                                         system_nonlinearity)

PARAMETERS = ("frequency", "amplitude")
#: steps (scaled arclength) at or below which a large turn of the tangent is taken as a
#: kink of the residual rather than a jump to another branch
KINK_STEP = 1e-4


@dataclass(frozen=True, eq=False)
class Fold:
    """A turning point of a branch in its parameter.

    Attributes
    ----------
    index : int
        The branch point where the parameter is extremal (the fold lies between
        ``index - 1`` and ``index + 1``).
    value : float
        The parameter at the fold (Hz or excitation unit), refined.
    nl_amplitude : float
        First-harmonic amplitude at the nonlinearity's input there.
    solution : HBSolution
    """

    index: int
    value: float
    nl_amplitude: float
    solution: object


@dataclass(frozen=True, eq=False)
class Branch:
    """A solution branch, in continuation order.

    Attributes
    ----------
    parameter : str
        ``"frequency"`` or ``"amplitude"``.
    values : ndarray, shape (K,)
        The parameter along the branch (Hz, or excitation unit).
    frequency_hz, amplitude : ndarray, shape (K,)
        Excitation frequency and amplitude (one of them constant).
    arclength : ndarray, shape (K,)
        Cumulative scaled arclength (dimensionless).
    y : ndarray, shape (K, n)
        The packed unknowns.
    solutions : tuple of HBSolution
    first_harmonic : dict of str to ndarray, complex, shape (K,)
        First-harmonic phasor of every loop signal.
    nl_amplitude : ndarray, shape (K,)
        First-harmonic amplitude at the nonlinearity's input.
    stable : ndarray of bool, shape (K,), or None
        The Floquet verdict per point (None: not computed).
    max_floquet_real : ndarray, shape (K,)
        Largest real part of the Floquet exponents, 1/s (NaN: not computed).
    folds : tuple of Fold
    complete : bool
        Whether the branch reached ``stop_value``.
    """

    parameter: str
    values: np.ndarray
    frequency_hz: np.ndarray
    amplitude: np.ndarray
    arclength: np.ndarray
    y: np.ndarray
    solutions: tuple
    first_harmonic: dict
    nl_amplitude: np.ndarray
    stable: np.ndarray | None
    max_floquet_real: np.ndarray
    folds: tuple
    complete: bool

    def __post_init__(self) -> None:
        k = self.values.shape[0]
        for name in ("frequency_hz", "amplitude", "arclength", "nl_amplitude",
                     "max_floquet_real"):
            if getattr(self, name).shape != (k,):
                raise ConfigError(f"Branch.{name}: shape {getattr(self, name).shape}, "
                                  f"expected ({k},)")
        if len(self.solutions) != k:
            raise ConfigError(f"Branch.solutions: {len(self.solutions)} for {k} points")

    @property
    def fold_values(self) -> np.ndarray:
        return np.array([f.value for f in self.folds])

    def response(self, num: str, den: str) -> np.ndarray:
        """First-harmonic ratio ``num / den`` of two signals along the branch, (K,)."""
        for s in (num, den):
            if s not in self.first_harmonic:
                raise ConfigError(f"signal {s!r} is not in the branch; signals: "
                                  + ", ".join(self.first_harmonic))
        return self.first_harmonic[num] / self.first_harmonic[den]

    def crossings(self, value: float) -> list[tuple[int, float]]:
        """Segments where the branch passes ``value``: ``(k, t)`` with the crossing at
        ``values[k] + t (values[k+1] - values[k])``, ``0 <= t < 1`` (or the last point)."""
        v = self.values - value
        out = []
        for k in range(v.size - 1):
            if v[k] == 0:
                out.append((k, 0.0))
            elif v[k] * v[k + 1] < 0:
                out.append((k, float(v[k] / (v[k] - v[k + 1]))))
        if v.size and v[-1] == 0:
            out.append((v.size - 1, 0.0))
        return out


class _Problem:
    """``R(y, p)`` of a system with one parameter free."""

    def __init__(self, system, parameter: str, fixed: float):
        self.system, self.parameter, self.fixed = system, parameter, float(fixed)

    def fa(self, p: float) -> tuple[float, float]:
        return (p, self.fixed) if self.parameter == "frequency" else (self.fixed, p)

    def r(self, y, p):
        return np.asarray(self.system.residual(y, *self.fa(p)), dtype=float)

    def jac(self, y, p):
        f, a = self.fa(p)
        jy = np.asarray(self.system.jacobian(y, f, a), dtype=float)
        jp = np.asarray(self.system.dresidual_dparameter(y, f, a, which=self.parameter),
                        dtype=float)
        return jy, jp

    def solution(self, y, p):
        return self.system.solution(y, *self.fa(p))


def _unit(v):
    return v / np.linalg.norm(v)


def _scaled(d, sy, sp):
    n = d.size - 1
    return _unit(np.concatenate((d[:n] / sy, [d[n] / sp])))


def _tangent(jy, jp, sy, sp, prev=None, sign=1.0):
    """Unscaled tangent direction ``(dy, dp)`` of the branch, oriented along ``prev``
    (unscaled) or, without it, with ``sign(dp) = sign``."""
    n = jy.shape[0]
    js = np.hstack((jy * sy, jp[:, None] * sp))
    if prev is None:
        v = np.linalg.solve(jy, -jp)                 # dy/dp
        t = _unit(np.concatenate((v * sp / sy, [1.0]))) * np.sign(sign)
    else:
        m = np.vstack((js, _scaled(prev, sy, sp)[None, :]))
        rhs = np.zeros(n + 1)
        rhs[n] = 1.0
        t = _unit(np.linalg.solve(m, rhs))
    return np.concatenate((t[:n] * sy, [t[n] * sp]))


def _correct(prob, y0, p0, d, h, sy, sp, tol, max_newton):
    """Predict ``h`` along ``d`` from ``(y0, p0)``, then Newton on R = 0 and the arclength
    hyperplane. Returns (ok, y, p, iterations)."""
    n = y0.size
    t = _scaled(d, sy, sp)
    z_pred = np.concatenate((y0 / sy, [p0 / sp])) + h * t
    z = z_pred.copy()
    r0 = None
    for it in range(max_newton + 1):
        y, p = z[:n] * sy, z[n] * sp
        r = prob.r(y, p)
        rn = np.linalg.norm(r) / max(np.linalg.norm(y), 1e-300)
        if not np.isfinite(rn):
            return False, y, p, it
        if it > 0 and rn <= tol:
            return True, y, p, it
        r0 = rn if r0 is None else r0
        if it == max_newton or rn > 1e3 * max(r0, tol):
            return False, y, p, it
        jy, jp = prob.jac(y, p)
        m = np.vstack((np.hstack((jy * sy, jp[:, None] * sp)), t[None, :]))
        rhs = -np.concatenate((r, [t @ (z - z_pred)]))
        try:
            z = z + np.linalg.solve(m, rhs)
        except np.linalg.LinAlgError:
            return False, y, p, it
    return False, y, p, max_newton


def _newton_fixed(prob, y, p, tol, max_newton):
    """Newton's method at a fixed parameter, halving a step that does not lower |R|."""
    r = prob.r(y, p)
    rn = np.linalg.norm(r)
    for it in range(max_newton + 1):
        if it > 0 and rn <= tol * max(np.linalg.norm(y), 1e-300):
            return True, y
        if it == max_newton:
            return False, y
        jy, _ = prob.jac(y, p)
        try:
            dy = np.linalg.solve(jy, -r)
        except np.linalg.LinAlgError:
            return False, y
        lam = 1.0
        while True:
            y_new = y + lam * dy
            r_new = prob.r(y_new, p)
            rn_new = np.linalg.norm(r_new)
            if rn_new < rn or lam < 1.0 / 64:
                break
            lam /= 2
        y, r, rn = y_new, r_new, rn_new
    return False, y


def _refine_fold(prob, ya, pa, da, s_end, sp, tol, max_newton, sense, iterations=30):
    """The extremum of the parameter along the branch, by golden-section search over the
    arclength ``(0, s_end)`` from ``(ya, pa)`` along ``da`` (each trial point corrected onto
    the branch); ``sense`` +1 for a maximum, -1 for a minimum. Returns (y, p) or None."""
    sy = max(np.linalg.norm(ya), 1e-300)
    g = (np.sqrt(5.0) - 1.0) / 2.0
    memo = {}

    def at(s):
        if s not in memo:
            ok, y, p, _ = _correct(prob, ya, pa, da, s, sy, sp, tol, max_newton)
            memo[s] = (y, p) if ok else None
        return memo[s]

    lo, hi = 0.0, float(s_end)
    c, d = hi - g * (hi - lo), lo + g * (hi - lo)
    for _ in range(iterations):
        pc, pd = at(c), at(d)
        if pc is None or pd is None:
            return None
        if sense * pc[1] >= sense * pd[1]:
            hi, d = d, c
            c = hi - g * (hi - lo)
        else:
            lo, c = c, d
            d = lo + g * (hi - lo)
    best = [v for v in memo.values() if v is not None]
    return max(best, key=lambda v: sense * v[1]) if best else None


def continue_branch(system, *, parameter: str = "frequency", start_value: float,
                    stop_value: float, fixed_value: float, start=None, step: float = 0.02,
                    min_step: float = 1e-6, max_step: float = 0.1, max_steps: int = 2000,
                    tol: float = 1e-10, max_newton: int = 8, max_turn_deg: float = 15.0,
                    stability: bool | str | Callable = True,
                    hill_harmonics: int | None = None,
                    refine_folds: bool = True) -> Branch:
    """Follow the branch of harmonic-balance solutions from ``start_value`` to
    ``stop_value`` of the parameter, around every fold.

    Parameters
    ----------
    system : HBSystem
        Or anything with ``residual``, ``jacobian``, ``dresidual_dparameter``, ``solve``
        and ``solution`` of the same signatures.
    parameter : {"frequency", "amplitude"}
    start_value, stop_value : float
        Where the branch starts (solved by ``system.solve``, from the describing-function
        solution unless ``start`` is given) and where it ends (Hz or excitation unit).
    fixed_value : float
        The other parameter (excitation amplitude, or frequency in Hz).
    start : array or HBSolution, optional
        Initial guess (packed ``y``) for the first solution.
    step, min_step, max_step : float
        Scaled arclength steps: first, smallest (below it the branch ends incomplete) and
        largest; a step is a relative change of ``|y|`` combined with the parameter change
        as a fraction of ``|stop_value - start_value|``.
    max_steps : int
        Most branch points.
    tol : float
        Newton tolerance on ``|R| / |y|``.
    max_turn_deg : float
        A step whose tangent turns by more than this is retried with half the step.
    stability : bool, str or callable
        The Floquet exponents at every point (:func:`~sinelab.identify.hb.floquet.floquet_stability`): True or
        ``"monodromy"``, from the monodromy matrix; ``"hill"``, by Hill's method; False,
        none; or a callable ``(system, solution) -> FloquetResult``.
    hill_harmonics : int, optional
        Hill's truncation K (default: see :func:`~sinelab.identify.hb.floquet.floquet_stability`).
    refine_folds : bool
        Locate each fold by a golden-section search along the arclength (else: the
        extremal branch point).
    """
    if parameter not in PARAMETERS:
        raise ConfigError(f"parameter = {parameter!r}: must be 'frequency' or 'amplitude'")
    for name, v in (("start_value", start_value), ("stop_value", stop_value),
                    ("fixed_value", fixed_value)):
        if not (np.isfinite(v) and v > 0):
            raise ConfigError(f"{name} = {v!r}: must be a number > 0")
    if stop_value == start_value:
        raise ConfigError(f"stop_value = {stop_value!r}: must differ from start_value")
    if not 0 < min_step <= step <= max_step:
        raise ConfigError(f"step = {step!r}: need 0 < min_step ({min_step!r}) <= step <= "
                          f"max_step ({max_step!r})")
    if isinstance(max_steps, bool) or int(max_steps) < 2:
        raise ConfigError(f"max_steps = {max_steps!r}: must be an integer >= 2")
    method = "monodromy" if stability is True else stability
    if isinstance(method, str):
        if method not in METHODS:
            raise ConfigError(f"stability = {stability!r}: must be True, False, "
                              "'monodromy', 'hill' or a callable")
        if not (hasattr(system, "loop") and hasattr(system, "program")):
            raise ConfigError(f"stability = {stability!r}: the Floquet exponents need an "
                              f"HBSystem (a loop), not {type(system).__name__}; pass "
                              "stability=False or a callable (system, solution) -> "
                              "FloquetResult")
        slope_of(system_nonlinearity(system), np.zeros(1))      # refuses a relay up front
    prob = _Problem(system, parameter, fixed_value)
    direction = float(np.sign(stop_value - start_value))
    sp = abs(stop_value - start_value)
    p = float(start_value)
    if start is not None and hasattr(start, "x"):
        start = system.pack(start.x)
    sol0 = system.solve(*prob.fa(p), start=start)
    if not getattr(sol0, "converged", True):
        raise ConfigError(f"{parameter} = {p!r}: the harmonic balance did not converge at "
                          "the branch's start; give a start or another start_value")
    ok, y = _newton_fixed(prob, np.asarray(system.pack(sol0.x), float), p, tol, max_newton)
    if not ok:
        raise ConfigError(f"{parameter} = {p!r}: no solution to tolerance {tol:g} at the "
                          "branch's start")
    jy, jp = prob.jac(y, p)
    d = _tangent(jy, jp, max(np.linalg.norm(y), 1e-300), sp, sign=direction)
    ys, ps, ds, arc = [y], [p], [d], [0.0]
    h = float(step)
    cos_max = np.cos(np.radians(max_turn_deg))
    complete = False
    while len(ys) < max_steps:
        sy = max(np.linalg.norm(y), 1e-300)
        ok, y1, p1, iters = _correct(prob, y, p, d, h, sy, sp, tol, max_newton)
        if ok:
            jy, jp = prob.jac(y1, p1)
            try:
                d1 = _tangent(jy, jp, sy, sp, prev=d)
            except np.linalg.LinAlgError:
                ok = False
            else:
                # a turn that does not shrink with the step is a kink of the residual (a
                # grid sample crossing a dead zone's or saturation's corner): accept it
                ok = (_scaled(d, sy, sp) @ _scaled(d1, sy, sp) >= cos_max
                      or h <= KINK_STEP)
        if not ok:
            h /= 2
            if h < min_step:
                break
            continue
        if (p1 - stop_value) * direction >= 0:                 # passed the end
            y_end = y + (stop_value - p) / (p1 - p) * (y1 - y)
            fin, y_end = _newton_fixed(prob, y_end, float(stop_value), tol, max_newton)
            if fin:
                y1, p1 = y_end, float(stop_value)
                jy, jp = prob.jac(y1, p1)
                d1 = _tangent(jy, jp, sy, sp, prev=d)
                complete = True
        arc.append(arc[-1] + float(np.linalg.norm(
            np.concatenate(((y1 - y) / sy, [(p1 - p) / sp])))))
        ys.append(y1)
        ps.append(p1)
        ds.append(d1)
        y, p, d = y1, p1, d1
        if complete or (p - start_value) * direction < 0:     # the end, or back out
            break
        h = min(max_step, h * (2.0 if iters <= 2 else 1.3 if iters <= 3 else
                               1.0 if iters <= 5 else 0.6))
    solutions = tuple(prob.solution(yk, pk) for yk, pk in zip(ys, ps))
    folds = []
    pv = np.array(ps)
    dp = np.diff(pv)
    for k in np.flatnonzero(dp[:-1] * dp[1:] < 0) + 1:        # p extremal at point k
        sense = 1.0 if dp[k - 1] > 0 else -1.0
        found = None
        if refine_folds:
            sy = max(np.linalg.norm(ys[k - 1]), 1e-300)
            s_end = float(_scaled(ds[k - 1], sy, sp) @ np.concatenate(
                ((ys[k + 1] - ys[k - 1]) / sy, [(ps[k + 1] - ps[k - 1]) / sp])))
            found = _refine_fold(prob, ys[k - 1], ps[k - 1], ds[k - 1], s_end, sp, tol,
                                 max_newton, sense)
        yf, pf = found if found is not None and sense * found[1] >= sense * ps[k] \
            else (ys[k], ps[k])
        sf = prob.solution(yf, pf)
        folds.append(Fold(index=int(k), value=float(pf), nl_amplitude=float(abs(sf.x[1])),
                          solution=sf))
    stable, max_re = None, np.full(len(ys), np.nan)
    if stability is not False and stability is not None:
        if isinstance(method, str):
            ss = system_cut_loop(system, max(ps) if parameter == "frequency" else fixed_value,
                                 hill_harmonics)
            results = [solution_exponents(system, s, ss, method, hill_harmonics)
                       for s in solutions]
        else:
            results = [stability(system, s) for s in solutions]
        max_re = np.array([r.max_real for r in results], dtype=float)
        stable = max_re < 0
    values = np.array(ps, dtype=float)
    const = np.full(values.shape, float(fixed_value))
    f_hz, amp = (values, const) if parameter == "frequency" else (const, values)
    names = list(solutions[0].signals)
    first = {s: np.array([sol.signals[s][1] for sol in solutions]) for s in names}
    return Branch(parameter=parameter, values=values, frequency_hz=f_hz, amplitude=amp,
                  arclength=np.array(arc), y=np.array(ys), solutions=solutions,
                  first_harmonic=first,
                  nl_amplitude=np.array([abs(s.x[1]) for s in solutions]),
                  stable=stable, max_floquet_real=max_re, folds=tuple(folds),
                  complete=complete)


def solutions_at(system, branch: Branch, value: float, *, tol: float = 1e-10,
                 max_newton: int = 20) -> list[tuple[object, bool | None]]:
    """Every solution of ``branch`` at the parameter ``value``, solved exactly there
    (Newton from the interpolated branch), with the stability of the nearer branch point.

    Returns a list of ``(HBSolution, stable)`` in branch order."""
    fixed = branch.amplitude[0] if branch.parameter == "frequency" else branch.frequency_hz[0]
    prob = _Problem(system, branch.parameter, fixed)
    out = []
    for k, t in branch.crossings(value):
        k1 = min(k + 1, branch.values.size - 1)
        y0 = branch.y[k] + t * (branch.y[k1] - branch.y[k])
        ok, y = _newton_fixed(prob, y0, float(value), tol, max_newton)
        if not ok:
            raise ConfigError(f"{branch.parameter} = {value!r}: Newton did not converge on "
                              f"the branch segment {k}")
        st = None if branch.stable is None else bool(branch.stable[k if t < 0.5 else k1])
        out.append((prob.solution(y, float(value)), st))
    return out


# -- Hill's method ---------------------------------------------------------------------
