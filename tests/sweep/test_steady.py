"""The steady-state check on synthetic block histories with a known transient and noise.

Truth: block estimates built as ``z_inf + sum c_i rho_i^j + noise`` with chosen values, so
the transient left in any window, and the steady value, are known exactly; noise of a
known per-block standard uncertainty (circular complex Gaussian).
"""

from __future__ import annotations

import numpy as np
import pytest

from sinelab.sweep import steady

Z_INF = 0.3 - 0.4j
TWO = dict(rho=(0.97 * np.exp(0.3j), 0.97 * np.exp(-2.1j)), c=(0.05, 0.02j))
THREE = dict(rho=(0.97 * np.exp(0.3j), 0.95 * np.exp(-1.1j), 0.9 * np.exp(2.0j)),
             c=(0.05, 0.03j, 0.04))


def history(m, rho=(), c=(), noise=0.0, rng=None, channels=1, start=0):
    j = np.arange(start, start + m)[:, None]
    z = Z_INF + sum((ci * ri ** j for ci, ri in zip(c, rho)), np.zeros((m, 1), complex))
    z = np.repeat(z, channels, axis=1)
    if noise:
        z = z + noise / np.sqrt(2) * (rng.standard_normal(z.shape)
                                      + 1j * rng.standard_normal(z.shape))
    return z


def true_left(h, nb, rho, c, start):
    """|mean of the last nb blocks - z_inf| / |z_inf| of the noise-free history."""
    m = h.shape[0]
    j = np.arange(start + m - nb, start + m)
    t = sum(ci * np.mean(ri ** j) for ci, ri in zip(c, rho))
    return abs(t) / abs(Z_INF + t)


# -- the fits ----------------------------------------------------------------------------


@pytest.mark.parametrize("m", [8, 12, 17, 33])
def test_two_poles_find_the_steady_value_and_the_transient_exactly(m):
    h = history(m, **TWO)[:, 0]
    f = steady.fit(h, 5, 2)
    assert abs(f.z_inf - Z_INF) < 1e-12
    j = np.arange(m - 5, m)
    t = sum(ci * np.mean(ri ** j) for ci, ri in zip(TWO["c"], TWO["rho"]))
    assert abs(f.transient - t) < 1e-12
    assert f.rss < 1e-24 and f.rho == pytest.approx(0.97, abs=1e-9)


@pytest.mark.parametrize("order", [4, 6])
def test_more_poles_find_three_modes_that_two_miss(order):
    h = history(20, **THREE)[:, 0]
    assert abs(steady.fit(h, 5, 2).z_inf - Z_INF) > 1e-3
    f = steady.fit(h, 5, order)
    assert abs(f.z_inf - Z_INF) < 1e-10 and f.rss < 1e-20


def test_a_window_too_short_for_the_order_is_no_fit():
    assert steady.fit(history(10, **THREE)[:, 0], 5, 4) is None   # needs 11 blocks
    assert steady.fit(history(11, **THREE)[:, 0], 5, 4) is not None


# -- the verdict on noise-free histories ---------------------------------------------------


def test_check_reports_the_transient_left_and_passes_once_it_is_gone():
    m, nb = 20, 10
    h = history(m, **TWO)
    v = steady.check(h, nb, np.zeros(1), 1e-4)
    assert not v.settled and v.reason == "transient"
    assert v.transient == pytest.approx(true_left(h, nb, TWO["rho"], TWO["c"], 0), rel=1e-6)
    late = history(33, **TWO, start=400)
    v = steady.check(late, nb, np.zeros(1), 1e-4)
    assert v.settled and v.reason == "" and v.transient < 1e-4


def test_agreeing_successive_estimates_are_not_enough():
    """A slowly decaying, non-rotating transient: successive blocks differ by 1e-4 of the
    value while the estimate is still ~1e-2 away; the check must see that."""
    h = history(12, rho=(0.99,), c=(0.005,))
    d = np.abs(np.diff(h[:, 0]))
    assert d[-1] / abs(h[-1, 0]) < 1.1e-4
    v = steady.check(h, 5, np.zeros(1), 1e-3)
    assert not v.settled and v.transient > 5e-3


@pytest.mark.parametrize("m", [17, 25, 33])
def test_three_modes_are_judged_by_the_fit_that_explains_them(m):
    """Three geometric sequences: the two-pole fit does not explain them, more poles do;
    the verdict is the transient actually left (within 1 %), not a pass on the misfit."""
    h = history(m, **THREE)
    v = steady.check(h, 5, np.zeros(1), 1e-4)
    truth = true_left(h, 5, THREE["rho"], THREE["c"], 0)
    assert truth > 1e-3
    assert not v.settled and v.transient == pytest.approx(truth, rel=0.01)


def test_round_off_differences_are_settled():
    h = np.full((12, 2), Z_INF) + 1e-17 * np.arange(12)[:, None] * (-1) ** np.arange(12)[:, None]
    v = steady.check(h, 5, np.zeros(2), 1e-9)
    assert v.settled and v.transient < 1e-12


def test_every_channel_must_pass_and_the_first_failing_is_named():
    h = np.concatenate((np.full((20, 1), Z_INF), history(20, **TWO)), axis=1)
    v = steady.check(h, 10, np.zeros(2), 1e-4)
    assert not v.settled and v.failing == 1
    # stopping at the first failure (while blocks can come) gives the same verdict
    quick = steady.check(h, 10, np.zeros(2), 1e-4, first=1, full=False)
    assert not quick.settled and quick.failing == 1


def test_a_decaying_transient_far_above_the_threshold_says_how_long_to_wait():
    """rho = 0.97 at 5e-2: it needs about log(1e-4 / 5e-2) / log 0.97 = 204 blocks to
    reach the threshold; the check asks for half of that before it looks again."""
    h = history(20, rho=(0.97,), c=(0.05,))
    v = steady.check(h, 5, np.zeros(1), 1e-4)
    need = np.log(1e-4 * abs(Z_INF) / (0.05 * 0.97 ** 17)) / np.log(0.97)
    assert not v.settled and 0.4 * need < v.wait < 0.6 * need


# -- noise ------------------------------------------------------------------------------


@pytest.mark.parametrize("m", [8, 17, 33])
def test_pure_noise_of_the_stated_level_passes(rng, m):
    """No transient, noise of known per-block uncertainty u far above the tolerance: at
    least 99.5 % of 2000 histories pass (a recording has several channels, so false alarms
    per channel must be rare)."""
    u = 1e-3
    fails = sum(not steady.check(history(m, noise=u, rng=rng), min(m, 10), np.array([u]),
                                 1e-6).settled for _ in range(2000))
    assert fails / 2000 < 0.005


def test_a_transient_far_above_the_noise_is_caught(rng):
    h = history(12, rho=(0.9 * np.exp(0.4j), 0.9 * np.exp(-2.0j)), c=(0.05, 0.03),
                noise=1e-5, rng=rng)
    v = steady.check(h, 6, np.array([1e-5]), 1e-4)
    assert not v.settled and v.transient > 1e-2


@pytest.mark.parametrize("m", [17, 33])
def test_a_slow_turn_at_the_noise_level_is_not_taken_for_noise(rng, m):
    """A component turning 1/9 of a cycle per block, four times the noise per block and
    decaying slowly (the leak of a lightly damped mode into a noisy point), in 300
    histories each with a transient left above 3x the tolerance plus 3.5 sigma of the
    integrated mean: the check never passes one. The same histories with the component
    at a tenth of the noise (what is left is within the noise) pass at least 95 % of the
    time: the check is not merely failing everything."""
    u, nb, tol = 1e-3, 5, 1e-4
    rho = (0.999 * np.exp(2j * np.pi / 9),)
    limit = 3 * tol * abs(Z_INF) + 3.5 * u / np.sqrt(nb)
    wrong = passed_small = 0
    for _ in range(300):
        phase = np.exp(2j * np.pi * rng.random())
        h = history(m, rho=rho, c=(4 * u * phase,), noise=u, rng=rng)
        assert true_left(h, nb, rho, (4 * u * phase,), 0) * abs(Z_INF) > limit
        wrong += steady.check(h, nb, np.array([u]), tol).settled
        small = history(m, rho=rho, c=(0.1 * u * phase,), noise=u, rng=rng)
        passed_small += steady.check(small, nb, np.array([u]), tol).settled
    assert wrong == 0
    assert passed_small >= 0.95 * 300


def test_a_moving_mean_is_not_settled():
    """The integrated mean differs from the mean of the blocks before it by 10x its
    noise: whatever a model says, not settled ('moving')."""
    rng = np.random.default_rng(4)
    u, nb = 1e-4, 5
    h = history(12, noise=u, rng=rng)
    h[-nb:] += 10 * u / np.sqrt(nb) * 2
    v = steady.check(h, nb, np.array([u]), 1e-6)
    assert not v.settled


def test_grown_noise_is_taken_for_noise_only_where_the_instrument_may_be_nonlinear(rng):
    """White noise three times the floor's (a dead zone the excitation opens): with
    noise_grows (a nonlinear instrument) the check takes the white residual for noise and
    passes; a linear instrument's floor is its noise, so the same residual is unexplained."""
    u = 1e-4
    grown = sum(steady.check(history(33, noise=3 * u, rng=rng), 10, np.array([u]), 1e-6,
                             noise_grows=True).settled for _ in range(200))
    linear = [steady.check(history(33, noise=3 * u, rng=rng), 10, np.array([u]), 1e-6,
                           linear=True) for _ in range(200)]
    assert grown >= 195
    assert sum(v.settled for v in linear) <= 2
    assert {v.reason for v in linear if not v.settled} <= {"unexplained", "uncertain",
                                                          "transient"}


# -- drift ------------------------------------------------------------------------------------


def test_drift_leaks_measure_a_slow_ramp_through_the_blocks():
    """A ramp of slope a1 per block through every block's DC: each block's leak is
    a1 Z(t) rotated by its phase, exactly (central and one-sided differences are exact
    for a quadratic DC sequence)."""
    zt = np.array([0.3 + 0.1j, -0.02j])
    phases = np.linspace(0, 3, 9)
    b = np.arange(9.0)
    dc = (0.5 + 0.01 * b + 0.002 * b ** 2)[:, None]
    lk = steady.drift_leaks(dc, zt, phases)
    a1 = 0.01 + 0.004 * b          # d/db of the DC, per block
    a2 = 0.002
    expect = (a1 * zt[0] + a2 * zt[1]) * np.exp(-1j * phases)
    np.testing.assert_allclose(lk[:, 0], expect, rtol=1e-12)
    # a DC that does not move (distortion, periodic in the excitation) leaks nothing
    assert np.all(steady.drift_leaks(np.full((9, 1), 0.5), zt, phases) == 0)


def test_drift_above_the_tolerance_is_caught_below_it_passes():
    leak = np.full((20, 1), 3e-4 + 0j)
    assert steady.drifting(leak, 10, np.zeros(1), np.array([1.0]), 1e-4)[0]
    assert not steady.drifting(leak / 10, 10, np.zeros(1), np.array([1.0]), 1e-4)[0]
    # noise: the same leak within 3 sigma of the floor's is not a drift
    assert not steady.drifting(leak, 10, np.array([(1.1e-4) ** 2]), np.array([1.0]), 1e-6)[0]
