"""Continuation of harmonic-balance solutions through folds, and Hill's stability check.

Truths: the closed-form fold locations and frequency-response equation of the
one-harmonic Duffing oscillator; Liouville's formula (the Floquet exponents of a
two-state system sum to the trace of A); the exact monodromy matrices of the linearised
dead-zone loop (a product of matrix exponentials over the segments of constant slope, in
continuous time, or of the sampled step matrices, in discrete time, with scipy's expm);
the loop's transfer functions (scipy's cont2discrete, the analytic P(s) e^{-sT/2}); and
simulated up- and down-sweeps of a hardening loop built as a real sim:loop instrument.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from sinelab.data.errors import ConfigError
from sinelab.data.store import read_sweeps
from sinelab.identify.hb.floquet import (
    CutLoop,
    cut_loop,
    floquet_stability,
    hill_exponents,
    hill_stability,
    monodromy_exponents,
)
from sinelab.identify.hb.continuation import continue_branch, solutions_at
from sinelab.identify.hb.system import HBSolution, HBSystem
from sinelab.instruments.loop import loop_from_config
from sinelab.sweep.config import config_from_table
from sinelab.sweep.measure import run_config

# -- the algebraic test system: the one-harmonic Duffing oscillator ----------------------


class Duffing:
    """``x'' + 2 zeta w0 x' + w0^2 x + gamma x^3 = F sin(w t)`` balanced with one
    harmonic, ``x = Im(X e^{j w t})``: ``(w0^2 - w^2 + 2 j zeta w0 w + 3/4 gamma |X|^2) X
    = F``; the HBSystem protocol with ``y = (Re X, Im X)``, frequency in Hz."""

    harmonics = 1
    n_unknowns = 2

    def __init__(self, w0=2 * np.pi, zeta=0.05, gamma=4 * np.pi ** 2):
        self.w0, self.zeta, self.gamma = w0, zeta, gamma

    def pack(self, x):
        return np.array([x[1].real, x[1].imag])

    def _lin(self, f):
        w = 2 * np.pi * f
        return self.w0 ** 2 - w ** 2 + 2j * self.zeta * self.w0 * w

    def residual(self, y, f, a):
        x = y[0] + 1j * y[1]
        r = (self._lin(f) + 0.75 * self.gamma * abs(x) ** 2) * x - a
        return np.array([r.real, r.imag])

    def jacobian(self, y, f, a):
        x = y[0] + 1j * y[1]
        lin = self._lin(f) + 0.75 * self.gamma * abs(x) ** 2
        c0 = lin + 1.5 * self.gamma * y[0] * x
        c1 = 1j * lin + 1.5 * self.gamma * y[1] * x
        return np.array([[c0.real, c1.real], [c0.imag, c1.imag]])

    def dresidual_dparameter(self, y, f, a, which):
        x = y[0] + 1j * y[1]
        if which == "amplitude":
            return np.array([-1.0, 0.0])
        d = (-2 * 2 * np.pi * f + 2j * self.zeta * self.w0) * 2 * np.pi * x
        return np.array([d.real, d.imag])

    def solve(self, f, a, start=None):
        x = a / self._lin(f)
        y = np.array([x.real, x.imag]) if start is None else np.asarray(start, float)
        for _ in range(50):
            y = y - np.linalg.solve(self.jacobian(y, f, a), self.residual(y, f, a))
        return self.solution(y, f, a)

    def solution(self, y, f, a):
        x = np.array([0.0, y[0] + 1j * y[1]])
        return HBSolution(frequency_hz=f, amplitude=a, harmonics=1, x=x,
                          signals={"x": x, "i": np.array([0.0, a + 0j])},
                          residual_norm=float(np.linalg.norm(self.residual(y, f, a))),
                          iterations=0, converged=True)

    def hill(self, harmonics=1, samples=256):
        """Stability callable: Hill's method on the linearised oscillator about
        ``x*(t)``, slope ``3 gamma x*^2`` (the force ``-gamma x^3`` fed back)."""
        cut = CutLoop(a=np.array([[0.0, 1.0], [-self.w0 ** 2, -2 * self.zeta * self.w0]]),
                      b=np.array([0.0, -1.0]), c=np.array([1.0, 0.0]), d=0.0,
                      sample_period_s=None)
        theta = 2 * np.pi * np.arange(samples) / samples

        def stability(system, sol):
            x = np.imag(sol.x[1] * np.exp(1j * theta))
            return hill_exponents(cut, 3 * self.gamma * x ** 2, sol.frequency_hz, harmonics)

        return stability


def duffing_frequency_folds(d: Duffing, force):
    """Folds in frequency of ``((k - w^2)^2 + 4 zeta^2 w0^2 w^2) u = F^2``,
    ``k = w0^2 + 3 gamma u / 4``, ``u = |X|^2``: dH/du = 0 gives ``k - w^2 =
    -2 F^2 / (3 gamma u^2)`` and a quintic in u."""
    g, z, w0 = d.gamma, d.zeta, d.w0
    c = 2 * force ** 2 / (3 * g)
    u = np.roots([3 * g * z * z * w0 * w0, 4 * z * z * w0 ** 4, -1.5 * g * c,
                  4 * z * z * w0 * w0 * c, 0.0, c * c])
    u = u[(abs(u.imag) < 1e-9 * abs(u)) & (u.real > 0)].real
    w2 = w0 ** 2 + 0.75 * g * u + c / u ** 2
    return np.sort(np.sqrt(w2[w2 > 0]) / (2 * np.pi))


def duffing_amplitude_folds(d: Duffing, f):
    """Folds in the force at frequency f: dH/du = 0 is a quadratic in u."""
    g, w = d.gamma, 2 * np.pi * f
    beta, e = d.w0 ** 2 - w ** 2, 4 * d.zeta ** 2 * d.w0 ** 2 * w ** 2
    aa, bb, cc = 27 * g * g / 16, 3 * g * beta, beta * beta + e
    u = (-bb + np.array([-1.0, 1.0]) * np.sqrt(bb * bb - 4 * aa * cc)) / (2 * aa)
    return np.sort(np.sqrt(((beta + 0.75 * g * u) ** 2 + e) * u))


def _switches(stable):
    return np.flatnonzero(np.diff(stable.astype(int)))


def test_duffing_frequency_branch_turns_at_the_closed_form_folds():
    d = Duffing()
    force = 0.2 * d.w0 ** 2
    b = continue_branch(d, parameter="frequency", start_value=0.5, stop_value=3.0,
                        fixed_value=force, stability=d.hill())
    assert b.complete and b.values[0] == 0.5 and b.values[-1] == 3.0
    truth = duffing_frequency_folds(d, force)                  # 1.2516, 1.5184 Hz
    assert truth.size == 2
    np.testing.assert_allclose(np.sort(b.fold_values), truth, rtol=1e-9)
    # every branch point solves the closed-form frequency-response equation
    u, w = b.nl_amplitude ** 2, 2 * np.pi * b.values
    fre = ((d.w0 ** 2 - w ** 2 + 0.75 * d.gamma * u) ** 2 + (2 * d.zeta * d.w0 * w) ** 2) * u
    np.testing.assert_allclose(fre, force ** 2, rtol=1e-10)
    # the branch turns back: upper fold first, then the lower one
    hi, lo = b.folds
    assert hi.value > lo.value and hi.index < lo.index
    assert np.all(np.diff(b.values[:hi.index + 1]) > 0)
    assert np.all(np.diff(b.values[hi.index:lo.index + 1]) < 0)
    assert np.all(np.diff(b.values[lo.index:]) > 0)
    # Hill with K = H = 1 (its matrix at lambda = 0 is the HB Jacobian): the verdict
    # changes at the folds' extremal points, the middle branch is unstable
    for k, fold in zip(_switches(b.stable), b.folds):
        assert k in (fold.index - 1, fold.index)
    mid = np.arange(hi.index + 1, lo.index)
    assert not b.stable[mid].any() and b.stable[:hi.index].all() and b.stable[lo.index + 1:].all()
    # Liouville: the two exponents sum to trace(A) = -2 zeta w0
    hill = d.hill()
    sums = np.array([hill(d, s).exponents.real.sum() for s in b.solutions])
    np.testing.assert_allclose(sums, -2 * d.zeta * d.w0, rtol=1e-9)


def test_duffing_amplitude_branch_folds_and_agrees_with_the_frequency_branch():
    d = Duffing()
    f, force = 1.4, 0.2 * d.w0 ** 2
    b = continue_branch(d, parameter="amplitude", start_value=0.05 * d.w0 ** 2,
                        stop_value=d.w0 ** 2, fixed_value=f, stability=d.hill())
    np.testing.assert_allclose(np.sort(b.fold_values), duffing_amplitude_folds(d, f),
                               rtol=1e-9)
    bf = continue_branch(d, parameter="frequency", start_value=0.5, stop_value=3.0,
                         fixed_value=force, stability=d.hill())
    on_a = solutions_at(d, b, force)
    on_f = solutions_at(d, bf, f)
    assert len(on_a) == len(on_f) == 3
    xa = sorted(abs(s.x[1]) for s, _ in on_a)
    xf = sorted(abs(s.x[1]) for s, _ in on_f)
    np.testing.assert_allclose(xa, xf, rtol=1e-9)
    def by_size(pts):
        return [st for _, st in sorted(pts, key=lambda p: abs(p[0].x[1]))]

    assert by_size(on_a) == by_size(on_f) == [True, False, True]


# -- a Duffing-like sim:loop: a mass-spring with a dead-zone spring in feedback -----------

M, ZETA, FN = 1.0, 0.05, 40.0                # kg, 1, Hz
K = M * (2 * np.pi * FN) ** 2                # N/m
C = 2 * ZETA * np.sqrt(K * M)                # N s/m
ALPHA, DELTA = 3 * K, 1e-3                   # the spring stiffens 4x beyond |y| > 1 mm
FORCE = 0.5 * K * DELTA                      # N peak
FS = 10_000.0


def instrument_table():
    return {"kind": "sim:loop", "sample_rate_hz": FS, "inputs": ["i"],
            "record": ["i", "y", "u", "w"], "units": {"i": "N", "y": "m", "u": "N", "w": "N"},
            "blocks": [{"name": "P", "input": "u", "output": "y", "numerator": [1.0],
                        "denominator": [M, C, K], "discretisation": "zoh"}],
            "junctions": [{"output": "u", "terms": {"i": 1.0, "w": -1.0}}],
            "nonlinearity": {"kind": "deadzone", "input": "y", "output": "w",
                             "alpha": ALPHA, "delta": DELTA}}


@pytest.fixture(scope="module")
def hardening():
    inst = loop_from_config(instrument_table())
    system = HBSystem.from_instrument(inst, excitation="i", harmonics=9)
    branch = continue_branch(system, parameter="frequency", start_value=35.0,
                             stop_value=85.0, fixed_value=FORCE)
    return system, branch


def test_loop_branch_turns_back_with_an_unstable_middle(hardening):
    system, b = hardening
    assert b.complete and len(b.folds) == 2
    hi, lo = b.folds
    assert hi.value == pytest.approx(69.66, abs=0.02) and lo.value == pytest.approx(48.72, abs=0.02)
    # the fold is an extremum of the branch and a zero of det(R_y): the Jacobian's
    # determinant changes sign near each fold's extremal point (within a few points: the
    # AFT grid's Jacobian jumps as grid samples cross the dead zone's corners)
    det = np.array([np.linalg.slogdet(system.jacobian(y, f, FORCE))[0]
                    for y, f in zip(b.y, b.values)])
    for fold in b.folds:
        k = fold.index
        assert b.values[k] == (max if fold is hi else min)(b.values[k - 1:k + 2])
        assert det[k - 3] != det[k + 1]
    # three solutions at 60 Hz: stable, unstable, stable in branch order
    at60 = solutions_at(system, b, 60.0)
    assert [st for _, st in at60] == [True, False, True]
    amps = [abs(s.x[1]) for s, _ in at60]
    assert amps[0] > amps[1] > amps[2]
    # the verdict changes only at the folds
    for k, fold in zip(_switches(b.stable), b.folds):
        assert k in (fold.index - 1, fold.index)
    assert not b.stable[hi.index + 1:lo.index].any()
    # the same branch in the response: magnitude of y/i rises to the upper fold
    mag = np.abs(b.response("y", "i"))
    assert np.argmax(mag) in range(hi.index - 3, hi.index + 1)


def _exact_discrete_exponent(sol, f):
    """Largest Floquet exponent of the sampled loop: the monodromy over one period of
    N = fs/f samples of xi[n+1] = (Phi + Gamma q[n] C) xi[n] (exact zoh matrices)."""
    from scipy.linalg import expm

    t = 1.0 / FS
    n = round(FS / f)
    a = np.array([[0.0, 1.0], [-K / M, -C / M]])
    aug = np.zeros((3, 3))
    aug[:2, :2], aug[:2, 2] = a * t, np.array([0.0, -1.0 / M]) * t
    e = expm(aug)
    phi, gam = e[:2, :2], e[:2, 2]
    k = np.arange(1, sol.x.size)
    theta = 2 * np.pi * f * np.arange(n) * t
    x = sol.x[0].real + np.imag(sol.x[1:, None] * np.exp(1j * k[:, None] * theta)).sum(0)
    q = np.where(np.abs(x) > DELTA, ALPHA, 0.0)
    mono = np.eye(2)
    for qn in q:
        mono = (phi + np.outer(gam, [1.0, 0.0]) * qn) @ mono
    return float(np.log(np.abs(np.linalg.eigvals(mono))).max() * f)


def test_floquet_exponents_match_the_exact_discrete_monodromy(hardening):
    system, b = hardening
    f = 62.5                                  # 160 samples per period: a whole monodromy
    pts = solutions_at(system, b, f)
    assert len(pts) == 3
    for sol, stable in pts:
        exact = _exact_discrete_exponent(sol, f)
        mono = floquet_stability(system, sol)
        assert mono.method == "monodromy"
        assert mono.max_real == pytest.approx(exact, rel=1e-6)
        # Hill, truncated at K = H = 9 below Nyquist: ~0.1 % here
        hill = hill_stability(system, sol)
        assert hill.max_real == pytest.approx(exact, rel=5e-3)
        assert hill.stable == mono.stable == stable == (exact < 0)


@pytest.mark.parametrize("model", ["discrete", "continuous"])
def test_hill_and_monodromy_agree_along_the_branch(hardening, model):
    """The same verdict at every point and, continuous (Padé states), the same largest
    exponent within 2 % (0.2 /s where it is near 0). Discrete, off the whole-sample
    frequencies, the monodromy runs over a rational number of periods, whose sampling
    pattern locks to the dead zone's switching (the simulator's drifts): within 5 %
    more than 1 % from the folds only."""
    system, _ = hardening
    sysm = HBSystem(system.loop, system.program, excitation="i", harmonics=9, model=model)
    bm = continue_branch(sysm, parameter="frequency", start_value=35.0, stop_value=85.0,
                         fixed_value=FORCE, stability="monodromy")
    bh = continue_branch(sysm, parameter="frequency", start_value=35.0, stop_value=85.0,
                         fixed_value=FORCE, stability="hill")
    np.testing.assert_array_equal(bm.values, bh.values)
    np.testing.assert_array_equal(bm.stable, bh.stable)
    for k, fold in zip(_switches(bm.stable), bm.folds):
        assert k in (fold.index - 1, fold.index)
    if model == "continuous":
        np.testing.assert_allclose(bh.max_floquet_real, bm.max_floquet_real, rtol=0.02,
                                   atol=0.2)
    else:
        away = np.min(np.abs(bm.values[:, None] / bm.fold_values - 1), axis=1) > 0.01
        assert away.sum() > 50
        np.testing.assert_allclose(bh.max_floquet_real[away], bm.max_floquet_real[away],
                                   rtol=0.05, atol=0.3)


def test_hill_exponents_match_the_exact_continuous_monodromy(hardening):
    """Hill's method and the module's monodromy on the delay-free mass-spring with the
    slope of a branch solution's waveform, against the product of matrix exponentials
    between the switching times found by bisection."""
    from scipy.linalg import expm

    system, b = hardening
    f = 62.5
    a = np.array([[0.0, 1.0], [-K / M, -C / M]])
    bw, cx = np.array([0.0, -1.0 / M]), np.array([1.0, 0.0])
    cut = CutLoop(a=a, b=bw, c=cx, d=0.0, sample_period_s=None)
    for sol, _ in solutions_at(system, b, f):
        k = np.arange(1, sol.x.size)

        def x_at(t, sol=sol, k=k):
            th = 2 * np.pi * f * np.atleast_1d(t)
            return sol.x[0].real + np.imag(sol.x[1:, None] * np.exp(1j * k[:, None] * th)).sum(0)

        # switching times |x| = delta by bisection on a fine grid's sign changes
        tg = np.linspace(0.0, 1.0 / f, 8001)
        g = np.abs(x_at(tg)) - DELTA
        edges = [0.0]
        for i in np.flatnonzero(np.sign(g[:-1]) != np.sign(g[1:])):
            lo, hi = tg[i], tg[i + 1]
            for _ in range(60):
                mid = 0.5 * (lo + hi)
                if np.sign(abs(x_at(mid)[0]) - DELTA) == np.sign(g[i]):
                    lo = mid
                else:
                    hi = mid
            edges.append(0.5 * (lo + hi))
        edges.append(1.0 / f)
        mono = np.eye(2)
        for t0, t1 in itertools.pairwise(edges):
            q = ALPHA if abs(x_at(0.5 * (t0 + t1))[0]) > DELTA else 0.0
            mono = expm((a + np.outer(bw, cx) * q) * (t1 - t0)) @ mono
        exact = np.log(np.abs(np.linalg.eigvals(mono))).max() * f
        n = 4096
        x = x_at(np.arange(n) / (n * f))
        hill = hill_exponents(cut, np.where(np.abs(x) > DELTA, ALPHA, 0.0), f, 36,
                              switching=np.abs(x) - DELTA)
        assert hill.max_real == pytest.approx(exact, rel=1e-4)
        mono = monodromy_exponents(cut, lambda th, sol=sol, k=k: x_at(th / (2 * np.pi * f)),
                                   system.nonlinearity, f)
        assert mono.max_real == pytest.approx(exact, rel=1e-5)


def test_cut_loop_is_the_loop_transfer_function_at_complex_s(hardening):
    import scipy.signal

    system, _ = hardening
    t = 1.0 / FS
    s = np.array([-50.0 + 2j * np.pi * 60, -5.0 + 2j * np.pi * 600, -200 + 2j * np.pi * 2000])
    # discrete: -P(z), P the zoh discretisation (scipy)
    cut = cut_loop(system.loop, system.program, model="discrete")
    num, den, _ = scipy.signal.cont2discrete(([1.0], [M, C, K]), t, method="zoh")
    z = np.exp(s * t)
    truth = -np.polyval(num[0], z) / np.polyval(den, z)
    got = [cut.c @ np.linalg.solve(zi * np.eye(cut.a.shape[0]) - cut.a, cut.b) + cut.d for zi in z]
    np.testing.assert_allclose(got, truth, rtol=1e-9)
    # continuous: -P(s) exp(-s T/2) (the hold's half sample, as a Padé approximant)
    cut = cut_loop(system.loop, system.program, model="continuous", max_frequency_hz=3000.0)
    truth = -np.exp(-s * t / 2) / np.polyval([M, C, K], s)
    got = [cut.c @ np.linalg.solve(si * np.eye(cut.a.shape[0]) - cut.a, cut.b) + cut.d for si in s]
    np.testing.assert_allclose(got, truth, rtol=1e-6)


def test_amplitude_branch_folds_through_the_frequency_branch_solutions(hardening):
    system, bf = hardening
    f = 60.0
    ba = continue_branch(system, parameter="amplitude", start_value=0.2 * FORCE,
                         stop_value=3 * FORCE, fixed_value=f)
    assert ba.complete and len(ba.folds) == 2
    lo, hi = sorted(ba.fold_values)
    assert lo < FORCE < hi                     # the jump region in amplitude holds FORCE
    on_a = sorted(solutions_at(system, ba, FORCE), key=lambda p: -abs(p[0].x[1]))
    on_f = solutions_at(system, bf, f)
    assert len(on_a) == len(on_f) == 3
    for (sa, st_a), (sf, st_f) in zip(on_a, on_f):
        np.testing.assert_allclose(sa.x, sf.x, rtol=0, atol=1e-8 * abs(sf.x[1]))
        assert st_a == st_f


def test_simulated_up_and_down_sweeps_land_on_the_stable_branches(hardening, tmp_path):
    system, b = hardening
    hi, lo = sorted(b.fold_values, reverse=True)
    # approach each fold in steps of well under 1 %: a large frequency step close to a
    # fold kicks the state out of its shrinking basin, and the sweep jumps early
    near = np.array([-0.024, -0.016, -0.01, -0.006, -0.002, 0.002, 0.006, 0.01, 0.016, 0.024])
    grid = np.geomspace(40.0, 80.0, 25)
    grid = grid[np.min(np.abs(grid[:, None] / np.array([lo, hi]) - 1), axis=1) > 0.03]
    freqs = np.unique(np.round(np.concatenate((grid, lo * (1 + near), hi * (1 + near))), 4))
    table = {"name": "hardening", "instrument": instrument_table(),
             "excitation": {"channel": "i", "amplitude": FORCE},
             "frequencies": {"list_hz": freqs.tolist(), "direction": "up-down"},
             "settling": {"mode": "fixed", "periods": 1, "min_s": 3.0},
             "integration": {"periods": 20, "harmonics": 4},
             "responses": {"Y": "y/i"}}
    run_config(config_from_table(table), tmp_path / "sweeps.h5")
    sweeps = {d.name: d for d in read_sweeps(tmp_path / "sweeps.h5")}
    checked = {"up": 0, "down": 0}
    for direction in ("up", "down"):
        d = sweeps[f"hardening-{direction}"]
        for f, meas in zip(d.frequency_hz, d.responses["Y"].value):
            stable = [s for s, st in solutions_at(system, b, f) if st]
            resp = np.array([s.signals["y"][1] / s.signals["i"][1] for s in stable])
            amps = np.abs(resp)
            # the branch a sweep rides: up, the upper one until the upper fold; down, the
            # lower one until the lower fold (one stable solution elsewhere)
            if direction == "up":
                want = np.argmax(amps) if f < hi else np.argmin(amps)
            else:
                want = np.argmin(amps) if f > lo else np.argmax(amps)
            err_db = 20 * np.log10(abs(meas) / amps[want])
            err_deg = np.degrees(np.angle(meas / resp[want]))
            assert abs(err_db) < 0.01, (direction, f, err_db)
            assert abs(err_deg) < 0.2, (direction, f, err_deg)
            if len(stable) == 2:               # the other branch is far: a real choice
                assert abs(20 * np.log10(amps[0] / amps[1])) > 1.0
                checked[direction] += 1
    # both sweeps crossed the hysteresis region, each jumping within 0.2 % of its fold
    assert checked["up"] >= 8 and checked["down"] >= 8


def test_errors_name_the_parameter(hardening):
    system, _ = hardening
    with pytest.raises(ConfigError, match="parameter = 'phase'"):
        continue_branch(system, parameter="phase", start_value=40.0, stop_value=50.0,
                        fixed_value=FORCE)
    with pytest.raises(ConfigError, match="stop_value"):
        continue_branch(system, start_value=40.0, stop_value=40.0, fixed_value=FORCE)
    from sinelab.instruments.models import Relay

    relay = HBSystem(system.loop, system.program, excitation="i", harmonics=3,
                     nonlinearity=Relay(1.0))
    sol = relay.solve(40.0, FORCE)
    with pytest.raises(ConfigError, match="relay"):
        hill_stability(relay, sol)
    with pytest.raises(ConfigError, match="relay"):         # before any continuation
        continue_branch(relay, start_value=40.0, stop_value=50.0, fixed_value=FORCE)
    with pytest.raises(ConfigError, match="stability = True"):
        continue_branch(Duffing(), start_value=0.5, stop_value=3.0, fixed_value=1.0)
    with pytest.raises(ConfigError, match="stability = 'floquet'"):
        continue_branch(system, start_value=40.0, stop_value=50.0, fixed_value=FORCE,
                        stability="floquet")


def test_monodromy_on_the_cd_drive_agrees_between_models():
    """A 13-16 state loop whose modes lie far above the excitation (Hill's selection fails
    there below ~100 Hz): the discrete and continuous models' monodromies agree within
    1 % at 20 Hz and 150 Hz (the loop is stable), and Hill agrees at 150 Hz."""
    from sinelab.instruments import open_instrument

    cd = open_instrument({"kind": "sim:cd-drive"})
    got = {}
    for model in ("discrete", "continuous"):
        s = HBSystem.from_instrument(cd, excitation="i", harmonics=9, model=model)
        for f in (20.0, 150.0):
            sol = s.solve(f, 3e-3)
            got[model, f] = floquet_stability(s, sol).max_real
            if f == 150.0:
                assert hill_stability(s, sol).max_real == pytest.approx(got[model, f], rel=1e-2)
    for f in (20.0, 150.0):
        assert got["discrete", f] < -100
        assert got["discrete", f] == pytest.approx(got["continuous", f], rel=1e-2)


def test_continuous_model_branch_is_the_discrete_one_within_the_sampling(hardening):
    """The continuous model (blocks' transfer functions, the hold's half-sample delay as
    a Padé approximant in Hill's state space): the same folds within 0.01 %, the same
    verdicts, changing at its folds."""
    system, b = hardening
    cont = HBSystem(system.loop, system.program, excitation="i", harmonics=9,
                    model="continuous")
    bc = continue_branch(cont, parameter="frequency", start_value=35.0, stop_value=85.0,
                         fixed_value=FORCE)
    np.testing.assert_allclose(bc.fold_values, b.fold_values, rtol=1e-4)
    for k, fold in zip(_switches(bc.stable), bc.folds):
        assert k in (fold.index - 1, fold.index)
    assert [st for _, st in solutions_at(cont, bc, 60.0)] == [True, False, True]
