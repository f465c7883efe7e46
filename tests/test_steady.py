"""The steady-state check on synthetic block histories with a known transient and noise.

Truth: block estimates built as ``z_inf + c1 rho1^j + c2 rho2^j + noise`` with chosen
values, so the transient left in any window is known exactly.
"""

from __future__ import annotations

import numpy as np
import pytest

from sinelab.sweep import steady

Z_INF = 0.3 - 0.4j


def history(m, rho=(0.97 * np.exp(0.3j), 0.97 * np.exp(-2.1j)), c=(0.05, 0.02j),
            noise=0.0, rng=None, channels=1):
    j = np.arange(m)[:, None]
    z = Z_INF + sum((ci * ri ** j for ci, ri in zip(c, rho)), np.zeros((m, 1), complex))
    z = np.repeat(z, channels, axis=1)
    if noise:
        z = z + noise / np.sqrt(2) * (rng.standard_normal(z.shape)
                                      + 1j * rng.standard_normal(z.shape))
    return z


@pytest.mark.parametrize("m", [8, 12, 30])
def test_two_mode_transient_is_extrapolated_exactly(m):
    h = history(m)
    z_inf, u_block, _ = steady.extrapolate(h, np.array([1e-3]))
    assert abs(z_inf[0] - Z_INF) < 1e-12
    assert u_block[0] < 1e-12  # the fit leaves no scatter: no noise allowance


def test_check_reports_the_transient_left_in_the_integrated_mean():
    m, nb = 20, 10
    h = history(m)
    settled, transient = steady.check(h, nb, np.array([0.0]), tolerance=1e-4)
    true_left = abs(h[-nb:, 0].mean() - Z_INF) / abs(h[-nb:, 0].mean())
    assert not settled
    assert transient == pytest.approx(true_left, rel=1e-6)
    # once the transient has decayed below the tolerance, the same check passes
    h = history(400)
    settled, transient = steady.check(h, nb, np.array([0.0]), tolerance=1e-4)
    assert settled and transient < 1e-4


def test_agreeing_successive_estimates_are_not_enough():
    """A slowly decaying, non-rotating transient: successive blocks differ by 1e-4 of the
    value while the estimate is still ~1e-2 away; the check must see that."""
    h = history(10, rho=(0.99,), c=(0.005,))
    d = np.abs(np.diff(h[:, 0]))
    assert d[-1] / abs(h[-1, 0]) < 1.1e-4
    settled, transient = steady.check(h, 5, np.array([0.0]), tolerance=1e-3)
    assert not settled and transient > 5e-3


@pytest.mark.parametrize("m", [8, 10, 16])
def test_pure_noise_passes_and_does_not_fake_a_transient(rng, m):
    """White noise of known per-block uncertainty u and no transient: the check passes in
    at least 99.5 % of 2000 histories, whatever the recursion fitted to the noise does
    (a recording has several channels, so false alarms per channel must be rare)."""
    u = 1e-3
    fails = 0
    for _ in range(2000):
        h = history(m, c=(), noise=u, rng=rng)
        ok, _ = steady.check(h, min(m, 10), np.array([u]), tolerance=1e-6)
        fails += not ok
    assert fails / 2000 < 0.005


def test_transient_far_above_noise_is_caught_despite_noise(rng):
    h = history(12, rho=(0.9 * np.exp(0.4j), 0.9 * np.exp(-2.0j)), c=(0.05, 0.03), noise=1e-5,
                rng=rng)
    settled, transient = steady.check(h, 6, np.array([1e-5]), tolerance=1e-4)
    assert not settled and transient > 1e-2


def test_round_off_differences_are_settled():
    h = np.full((10, 2), Z_INF) + 1e-17 * np.arange(10)[:, None] * (-1) ** np.arange(10)[:, None]
    settled, transient = steady.check(h, 5, np.array([0.0, 0.0]), tolerance=1e-9)
    assert settled and transient < 1e-12


def test_every_channel_must_pass():
    h = np.concatenate((np.full((20, 1), Z_INF), history(20)), axis=1)
    settled, _ = steady.check(h, 10, np.zeros(2), tolerance=1e-4)
    assert not settled


# -- three modes: the higher-order fit and the residual rule -------------------------------

THREE = dict(rho=(0.97 * np.exp(0.3j), 0.95 * np.exp(-1.1j), 0.9 * np.exp(2.0j)),
             c=(0.05, 0.03j, 0.04))


@pytest.mark.parametrize("order", [4, 6])
def test_higher_order_fit_extrapolates_three_modes_exactly(order):
    """Three geometric sequences: the two-pole fit misses the steady value by more than
    1e-3, a fit of 4 or 6 poles finds it to round-off, and its weights give the same
    value from the last estimates."""
    h = history(20, **THREE)
    z2, _, _ = steady.extrapolate(h, np.zeros(1))
    assert abs(z2[0] - Z_INF) > 1e-3
    z, u, w = steady.extrapolate_order(h, np.zeros(1), order, steady.FIT_DIFFS_HIGH)
    assert abs(z[0] - Z_INF) < 1e-12 and u[0] == 0.0
    assert w.shape == (order + 1, 1)
    assert abs(np.sum(w[:, 0] * h[::-1, 0][:order + 1]) - z[0]) < 1e-12


@pytest.mark.parametrize("m", [17, 30])
def test_three_modes_are_not_passed_on_a_residual_they_inflate(m):
    """The ringing inflates the residual noise (u = 1e-2 here) so that the two-pole fit
    alone would pass; once the higher-order fit has its blocks it vetoes, and reports
    the transient left in the mean within 5 %."""
    h = history(m, **THREE)
    u = np.array([1e-2])
    true = abs(h[-5:].mean() - Z_INF) / abs(Z_INF)
    assert true > 1e-2
    for final in (False, True):
        settled, transient = steady.check(h, 5, u, tolerance=1e-4, final=final)
        assert not settled and transient == pytest.approx(true, rel=0.05)


def test_a_pass_on_the_noise_allowance_waits_for_the_higher_order_fit():
    """With 7 blocks the two-pole fit passes the three-mode history on the allowance:
    the check waits (not settled) while blocks can still come, and judges with what it
    has when none can (fixed settling: the documented limit of a short check)."""
    h = history(7, **THREE)
    u = np.array([1e-2])
    assert not steady.check(h, 5, u, tolerance=1e-4, final=False)[0]
    assert steady.check(h, 5, u, tolerance=1e-4, final=True)[0]
    # and a settled history (the modes decayed below 1e-9) passes without waiting
    late = history(1000, **THREE)[-30:]
    assert steady.check(late, 5, u, tolerance=1e-4, final=False)[0]


def test_residual_decaying_alarms_rarely_on_noise_and_sees_ringing(rng):
    """Stationary white noise (block residual sums of squares ~ chi2(dof)): false
    alarms in under 0.1 % of 20000 windows of 16 blocks, at dof 4, 15 and 60; a residual
    power shrinking by 30 % per block is seen in at least 98 % of them (measured 99.4 %
    at dof 4, all at 15 and 60); with fewer than 6 blocks, never."""
    for dof in (4, 15, 60):
        r2 = rng.chisquare(dof, size=(16, 20000)) / dof
        assert np.mean(steady.residual_decaying(np.sqrt(r2), dof)) < 1e-3
        shrinking = np.sqrt(r2 * (0.7 ** np.arange(16))[:, None])
        assert np.mean(steady.residual_decaying(shrinking, dof)) > 0.98
    assert not steady.residual_decaying(np.geomspace(1, 1e-6, 5)[:, None], 15).any()


def test_pure_noise_passes_while_blocks_can_still_come(rng):
    """As `test_pure_noise_passes_and_does_not_fake_a_transient`, through the rules that
    only apply while more blocks can come: 20 blocks, a stationary residual (chi2 with
    15 degrees of freedom), tolerance far below the noise: at least 99.5 % of 2000 pass."""
    u, dof = 1e-3, 15
    fails = 0
    for _ in range(2000):
        h = history(20, c=(), noise=u, rng=rng)
        rms = np.sqrt(rng.chisquare(dof, size=(20, 1)) / dof)
        ok, _ = steady.check(h, 10, np.array([u]), tolerance=1e-6, final=False,
                             residual_rms=rms, dof=dof)
        fails += not ok
    assert fails / 2000 < 0.005
