"""Rational transfer-function fits (:mod:`sinelab.identify.fit.rational`).

Truths: the known continuous system's poles and zeros (numpy roots of its factors), its
analytic response (``scipy.signal.freqs``), scipy's exact zero-order-hold discretisation
(``cont2discrete(..., method="zoh")``) for the simulated ``sim:lti`` sweep, ``exp(p T)`` for
the discrete poles, the chi-square law of Gaussian noise of known sigma, and the true delay.

The 6th-order system: resonances 50 Hz / 0.02, 300 Hz / 0.05, 1.2 kHz / 0.1; antiresonances
(four zeros) 120 Hz / 0.04 and 700 Hz / 0.08; unit DC gain; 80 points 5 Hz .. 8 kHz.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import signal
from sinelab.data.errors import ConfigError
from sinelab.identify.fit.rational import (
    OrderSuggestion,
    RationalFit,
    fit_rational,
    fit_rational_dataset,
    suggest_order,
)

FS = 20_000.0
T = 1.0 / FS
F = np.geomspace(5.0, 8000.0, 80)


def _pair(f_hz, zeta):
    w = 2 * math.pi * f_hz
    return [1.0, 2 * zeta * w, w * w]


DEN = np.polymul(np.polymul(_pair(50, 0.02), _pair(300, 0.05)), _pair(1200, 0.1))
NUM = np.polymul(_pair(120, 0.04), _pair(700, 0.08))
NUM = NUM * DEN[-1] / NUM[-1]
POLES = np.roots(DEN)
ZEROS = np.roots(NUM)


def analytic(f=F, delay_s=0.0):
    return signal.freqs(NUM, DEN, worN=2 * np.pi * f)[1] * np.exp(-2j * np.pi * f * delay_s)


def rel_err(true, fitted, *, same_size=True):
    """Per true root: distance to the nearest fitted root over |true root|."""
    true, fitted = np.asarray(true, complex), np.asarray(fitted, complex)
    assert true.size == fitted.size or not same_size
    return np.min(np.abs(true[:, None] - fitted[None, :]), axis=1) / np.abs(true)


def noisy(h, sigma, seed):
    rng = np.random.default_rng(seed)
    return h + sigma / math.sqrt(2) * (rng.standard_normal(h.size)
                                       + 1j * rng.standard_normal(h.size))


@pytest.fixture(scope="module")
def six_sweep(tmp_path_factory):
    """A real stepped-sine sweep of the system through sim:lti at 20 kHz (about 1 s).

    Fixed settling of 2.5 s per point (16 time constants of the 50 Hz mode): the measured
    FRF is within 7e-8 (relative) of scipy's ZOH response."""
    from sinelab.data.store import read_sweep
    from sinelab.sweep.config import config_from_table
    from sinelab.sweep.measure import run_config

    table = {
        "name": "six",
        "instrument": {"kind": "sim:lti", "sample_rate_hz": FS, "numerator": list(NUM),
                       "denominator": list(DEN)},
        "excitation": {"channel": "x", "amplitude": 1.0},
        "frequencies": {"start_hz": 5.0, "stop_hz": 8000.0, "points": 80},
        "settling": {"mode": "fixed", "periods": 10, "min_s": 2.5},
        "integration": {"periods": 10, "harmonics": 2},
        "responses": {"H": "y/x"},
    }
    out = tmp_path_factory.mktemp("rational") / "six.h5"
    run_config(config_from_table(table), out)
    return read_sweep(out)


# -- acceptance --------------------------------------------------------------------------

@pytest.mark.parametrize("use_uncertainty", [True, False])
def test_z_fit_of_simulated_sweep_recovers_the_zoh_poles_and_zeros(six_sweep, use_uncertainty):
    """Measured: discrete poles within 1.2e-10 of exp(p T), continuous log(z)/T within
    2.4e-9 of p; discrete zeros within 1.3e-9 of the ZOH zeros, the four mapped back within
    4e-9. Bound 1e-3 (relative) everywhere.

    The ZOH of a 6-pole, 4-zero system has 5 zeros: four that tend to exp(z_c T) and one
    sampling zero (here -0.984). All five are compared in the z-plane; the sampling zero is
    left out of the log(z)/T comparison, since a negative real z has no continuous image."""
    fit = fit_rational_dataset(six_sweep, "H", num_order=5, den_order=6, domain="z",
                               use_uncertainty=use_uncertainty)
    assert isinstance(fit, RationalFit)
    assert fit.domain == "z" and fit.sample_rate_hz == FS  # taken from the sweep
    assert fit.converged and fit.is_stable()
    assert fit.poles.shape == (6,) and fit.zeros.shape == (5,)
    # poles: z = exp(p T) and back
    assert rel_err(np.exp(POLES * T), fit.poles).max() < 1e-3
    assert rel_err(POLES, np.log(fit.poles) / T).max() < 1e-3
    # zeros: scipy's ZOH of the same continuous system
    bd, ad, _ = signal.cont2discrete((NUM, DEN), T, method="zoh")
    zoh_zeros = np.roots(np.ravel(bd)).astype(complex)
    assert rel_err(zoh_zeros, fit.zeros).max() < 1e-3
    sampling = np.abs(np.angle(zoh_zeros)) > math.pi / 2
    assert sampling.sum() == 1 and -1.0 < zoh_zeros[sampling].real[0] < -0.9
    mapped = np.log(zoh_zeros[~sampling]) / T
    fitted = np.log(fit.zeros[np.abs(np.angle(fit.zeros)) <= math.pi / 2]) / T
    assert rel_err(mapped, fitted).max() < 1e-3
    # the polynomials and the gain: against scipy's (normalised) ZOH coefficients
    np.testing.assert_allclose(fit.denominator, ad / ad[0], rtol=0, atol=1e-6)
    np.testing.assert_allclose(fit.numerator, np.trim_zeros(np.ravel(bd), "f") / ad[0],
                               rtol=1e-5)
    # the fit reproduces the exact discrete response, not just the data
    href = signal.freqz(np.ravel(bd), ad, worN=2 * np.pi * F / FS)[1]
    assert np.max(np.abs(fit.freqresp(F) - href) / np.abs(href)) < 1e-6
    assert fit.relative_rms < 1e-6 and fit.residual_rms_db < 1e-5 and fit.residual_rms_deg < 1e-4


def test_s_fit_of_the_analytic_response_recovers_poles_zeros_and_gain():
    """Measured: poles 1.3e-15, zeros 9e-16, gain 3e-16 (relative). Bound 1e-6."""
    fit = fit_rational(F, analytic(), num_order=4, den_order=6)
    assert fit.converged and fit.domain == "s"
    assert rel_err(POLES, fit.poles).max() < 1e-6
    assert rel_err(ZEROS, fit.zeros).max() < 1e-6
    assert abs(fit.gain / NUM[0] - 1) < 1e-6
    np.testing.assert_allclose(fit.denominator, DEN, rtol=1e-6)
    np.testing.assert_allclose(fit.numerator, NUM, rtol=1e-6)
    # poles are sorted by natural frequency, conjugates adjacent
    np.testing.assert_allclose(np.abs(fit.poles), np.sort(np.abs(POLES)), rtol=1e-6)
    f_new = np.geomspace(1.0, 20_000.0, 50)   # beyond the fitted band too
    np.testing.assert_allclose(fit.freqresp(f_new), analytic(f_new), rtol=1e-6)


def test_stable_changes_nothing_when_the_system_is_stable(six_sweep):
    a = fit_rational_dataset(six_sweep, "H", num_order=5, den_order=6, domain="z")
    b = fit_rational_dataset(six_sweep, "H", num_order=5, den_order=6, domain="z", stable=True)
    np.testing.assert_allclose(b.poles, a.poles, rtol=1e-12)
    assert rel_err(np.exp(POLES * T), b.poles).max() < 1e-3


def test_instrument_table_simulates_the_fitted_system():
    """as_instrument_table -> open_instrument: the sim:lti model equals the ZOH of the
    true system with the true delay (1e-6 relative)."""
    from sinelab.instruments import open_instrument
    from sinelab.instruments.models import TransferFunction

    tau = 0.25e-3
    fit = fit_rational(F, analytic(delay_s=tau), num_order=4, den_order=6, delay_s=tau,
                       sample_rate_hz=FS)
    table = fit.as_instrument_table()
    assert table["kind"] == "sim:lti" and table["delay_s"] == tau
    assert table["sample_rate_hz"] == FS
    inst = open_instrument(table)
    truth = TransferFunction(tuple(NUM), tuple(DEN), tau).discretise(FS)
    h_ref = truth.freqresp(F)
    np.testing.assert_allclose(inst.model.freqresp(F), h_ref, rtol=1e-6,
                               atol=1e-9 * np.max(np.abs(h_ref)))
    assert fit_rational(F, analytic(), num_order=4, den_order=6).as_instrument_table(
        sample_rate_hz=8000.0)["sample_rate_hz"] == 8000.0


# -- delay ---------------------------------------------------------------------------------

@pytest.mark.parametrize("tau", [0.0, 0.37e-3])
def test_fit_delay_recovers_the_delay(tau):
    """Start from the top-octave phase slope. Measured |error| 1.4e-13 s at 0.37 ms and
    exactly 0 at 0 (the bound); poles 2e-10. Bounds: 1e-9 s, poles 1e-6."""
    fit = fit_rational(F, analytic(delay_s=tau), num_order=4, den_order=6, fit_delay=True)
    assert abs(fit.delay_s - tau) < 1e-9
    assert fit.delay_s >= 0
    assert rel_err(POLES, fit.poles).max() < 1e-6
    assert rel_err(ZEROS, fit.zeros).max() < 1e-6
    assert fit.dof == 2 * F.size - 11 - 1


def test_fit_delay_starts_from_a_given_delay():
    """1.3 ms is too long for the phase slope at this point spacing (> pi per step at the
    top); a first guess within 1/f_max finds it (to 1e-9 s)."""
    tau = 1.3e-3
    data = analytic(delay_s=tau)
    fit = fit_rational(F, data, num_order=4, den_order=6, fit_delay=True, delay_s=1.25e-3)
    assert abs(fit.delay_s - tau) < 1e-9
    assert fit.info["delay_guess_s"] == 1.25e-3


def test_fit_delay_in_z_recovers_whole_samples():
    """scipy's ZOH response times z^-3: the fitted delay is 3 samples (measured error
    1.3e-8 samples; bound 1e-6), discrete poles within 1e-6 of exp(p T)."""
    bd, ad, _ = signal.cont2discrete((NUM, DEN), T, method="zoh")
    data = signal.freqz(np.ravel(bd), ad, worN=2 * np.pi * F / FS)[1] * np.exp(
        -2j * np.pi * F * 3 * T)
    fit = fit_rational(F, data, num_order=5, den_order=6, domain="z", sample_rate_hz=FS,
                       fit_delay=True)
    assert abs(fit.delay_s / T - 3) < 1e-6
    assert rel_err(np.exp(POLES * T), fit.poles).max() < 1e-6


def test_a_known_delay_is_removed_before_fitting():
    tau = 0.37e-3
    data = analytic(delay_s=tau)
    good = fit_rational(F, data, num_order=4, den_order=6, delay_s=tau)
    assert good.delay_s == tau
    assert rel_err(POLES, good.poles).max() < 1e-6
    np.testing.assert_allclose(good.freqresp(F), data, rtol=1e-8)
    ignored = fit_rational(F, data, num_order=4, den_order=6)  # delay not removed: no fit
    assert ignored.relative_rms > 1e3 * good.relative_rms + 1e-3


# -- stability -----------------------------------------------------------------------------

def test_stable_reflects_an_unstable_pole_in_s():
    """Data of an 80 Hz resonance times 1/(s/a - 1), a = 2 pi 200: a free fit finds the
    unstable pole at +a (1e-9); stable=True returns only left half-plane poles."""
    a = 2 * math.pi * 200
    num = [-_pair(80, 0.05)[2]]
    den = np.polymul(_pair(80, 0.05), [1.0 / a, -1.0])
    data = signal.freqs(num, den, worN=2 * np.pi * F)[1]
    free = fit_rational(F, data, num_order=0, den_order=3)
    assert not free.is_stable()
    assert rel_err([a], free.poles[free.poles.real > 0]).max() < 1e-9
    held = fit_rational(F, data, num_order=0, den_order=3, stable=True)
    assert held.is_stable() and np.all(held.poles.real < 0)
    assert held.relative_rms > 0.1  # a stable model cannot match the phase


def test_stable_reflects_an_unstable_pole_in_z():
    """Poles 1.01 and 0.99 exp(+-0.1 j): the free fit has |z| = 1.01 (1e-9); stable=True
    reflects it to 1/1.01 and keeps the pair."""
    zp = np.array([1.01, 0.99 * np.exp(0.1j), 0.99 * np.exp(-0.1j)])
    b, a = [0.0, 0.0, 0.1, 0.05], np.real(np.poly(zp))   # in z^-1: num degree 1 in z
    data = signal.freqz(b, a, worN=2 * np.pi * F / FS)[1]
    free = fit_rational(F, data, num_order=1, den_order=3, domain="z", sample_rate_hz=FS)
    assert rel_err(zp, free.poles).max() < 1e-9 and not free.is_stable()
    held = fit_rational(F, data, num_order=1, den_order=3, domain="z", sample_rate_hz=FS,
                        stable=True)
    assert held.is_stable() and np.all(np.abs(held.poles) < 1)
    assert rel_err([1 / 1.01], held.poles, same_size=False).max() < 1e-9
    assert rel_err(zp[1:], held.poles[np.abs(held.poles.imag) > 0]).max() < 1e-9


def test_stable_keeps_an_overfit_of_noisy_data_stable():
    """Order 10 on the 6th-order data with 0.1 % noise (seed 3): the free fit puts a spurious
    pole pair in the right half-plane; stable=True does not, at the same chi2/dof
    (both 1.05-1.07; bound: below the noise-level limit 1 + 3 sqrt(2/dof))."""
    h = analytic()
    u = 1e-3 * np.abs(h)
    data = noisy(h, u, 3)
    free = fit_rational(F, data, num_order=8, den_order=10, uncertainty=u)
    assert not free.is_stable()   # the premise: this overfit goes unstable
    held = fit_rational(F, data, num_order=8, den_order=10, uncertainty=u, stable=True)
    assert held.is_stable()
    assert held.reduced_chi2 < 1 + 3 * math.sqrt(2 / held.dof)


# -- order selection and the chi-square --------------------------------------------------

def test_reduced_chi2_follows_the_noise_at_the_true_order():
    """Over 10 seeds of noise with known sigma (0.1 % of |H| plus 1e-5), the mean chi2/dof
    at the true order is 1 within 3 standard errors (sqrt(2/dof)/sqrt(10)); measured 0.96.
    Poles stay within 1e-3 (measured 8e-5)."""
    h = analytic()
    u = 1e-3 * np.abs(h) + 1e-5
    chis = []
    for seed in range(10):
        fit = fit_rational(F, noisy(h, u, seed), num_order=4, den_order=6, uncertainty=u)
        chis.append(fit.reduced_chi2)
        assert rel_err(POLES, fit.poles).max() < 1e-3
    assert abs(np.mean(chis) - 1) < 3 * math.sqrt(2 / fit.dof) / math.sqrt(10)


@pytest.mark.parametrize("seed", [0, 1])
def test_suggest_order_picks_six_for_noisy_sixth_order_data(seed):
    h = analytic()
    u = 1e-3 * np.abs(h)
    data = noisy(h, u, seed)
    s = suggest_order(F, data, uncertainty=u)
    assert isinstance(s, OrderSuggestion)
    assert s.relative_degree == 2      # from the -40 dB/decade top octave
    assert s.den_orders == tuple(range(1, 13))
    assert s.suggested == 6 and s.best.den_order == 6 and s.best.num_order == 4
    i = s.den_orders.index(6)
    assert s.reduced_chi2[i - 1] > 100 and s.reduced_chi2[i] < 1.5
    assert rel_err(POLES, s.best.poles).max() < 1e-3
    text = s.table()
    row = [line for line in text.splitlines() if "<- suggested" in line]
    assert len(row) == 1 and row[0].split()[:2] == ["6", "4"]
    assert "chi2/dof" in text
    # without uncertainties: the 10x improvement rule
    s2 = suggest_order(F, data)
    assert s2.suggested == 6 and "10x" in s2.rule
    assert np.all(np.isnan(s2.reduced_chi2))


def test_suggest_order_in_z_on_the_simulated_sweep_with_noise(six_sweep):
    """The sweep's FRF plus complex noise of sigma = 1e-3 |H| + 1e-6 (relative degree 1 in z
    by default, so the numerator order is den - 1)."""
    h = six_sweep.responses["H"].value
    u = 1e-3 * np.abs(h) + 1e-6
    s = suggest_order(six_sweep.frequency_hz, noisy(h, u, 7), uncertainty=u, max_order=9,
                      domain="z", sample_rate_hz=FS)
    assert s.relative_degree == 1
    assert s.suggested == 6 and s.best.num_order == 5
    assert rel_err(np.exp(POLES * T), s.best.poles).max() < 1e-4


def test_polynomial_and_improper_fits():
    a = 2 * np.pi * 100
    pd = 3 * (1 + 2j * np.pi * F / a)
    fit = fit_rational(F, pd, num_order=1, den_order=0)
    np.testing.assert_allclose(fit.numerator, [3 / a, 3], rtol=1e-9)
    assert fit.poles.size == 0 and rel_err([-a], fit.zeros).max() < 1e-9
    num, den = [2 / a ** 2, 1 / a, 5.0], [1.0, 2 * np.pi * 2000]
    lead = signal.freqs(num, den, worN=2 * np.pi * F)[1]
    fit = fit_rational(F, lead, num_order=2, den_order=1)
    np.testing.assert_allclose(fit.numerator, num, rtol=1e-8)
    np.testing.assert_allclose(fit.denominator, den, rtol=1e-8)
    with pytest.raises(ConfigError, match="num_order"):
        fit.as_instrument_table(sample_rate_hz=FS)


# -- bad input -----------------------------------------------------------------------------

GOOD = {"num_order": 4, "den_order": 6}


@pytest.mark.parametrize("change,key", [
    ({"num_order": -1}, "num_order"),
    ({"num_order": 1.5}, "num_order"),
    ({"num_order": True}, "num_order"),
    ({"num_order": 9}, "num_order"),                          # > den_order + 2 in s
    ({"num_order": 7, "domain": "z", "sample_rate_hz": FS}, "num_order"),  # > den in z
    ({"den_order": "6"}, "den_order"),
    ({"den_order": -2}, "den_order"),
    ({"domain": "w"}, "domain"),
    ({"domain": "z"}, "sample_rate_hz"),                      # z needs the sample rate
    ({"domain": "z", "sample_rate_hz": 10_000.0}, "frequency_hz"),   # above Nyquist
    ({"sample_rate_hz": -1.0}, "sample_rate_hz"),
    ({"uncertainty": np.full(F.size, np.nan)}, "uncertainty"),
    ({"uncertainty": np.zeros(F.size)}, "uncertainty"),
    ({"uncertainty": np.ones(3)}, "uncertainty"),
    ({"iterations": 0}, "iterations"),
    ({"tol": 0.0}, "tol"),
    ({"delay_s": -1e-3}, "delay_s"),
    ({"delay_s": math.inf}, "delay_s"),
])
def test_bad_arguments_name_the_parameter(change, key):
    kw = {**GOOD, **change}
    with pytest.raises(ConfigError) as info:
        fit_rational(F, analytic(), **kw)
    msg = str(info.value)
    assert key in msg and "\n" not in msg
    assert isinstance(info.value, ValueError)


def test_bad_data_names_the_parameter():
    h = analytic()
    with pytest.raises(ConfigError, match="response"):
        fit_rational(F, h[:-1], **GOOD)
    bad = h.copy()
    bad[4] = np.nan
    with pytest.raises(ConfigError, match=r"response\[4\]"):
        fit_rational(F, bad, **GOOD)
    f = F.copy()
    f[2] = -1.0
    with pytest.raises(ConfigError, match=r"frequency_hz\[2\]"):
        fit_rational(f, h, **GOOD)
    # 5 points: 2 x 5 = 10 < 4 + 6 + 2
    with pytest.raises(ConfigError, match="frequency_hz: 5 points are too few"):
        fit_rational(F[:5], h[:5], **GOOD)
    fit_rational(F[:6], h[:6], **GOOD)   # 12 >= 12: allowed
    with pytest.raises(ConfigError, match="max_order"):
        suggest_order(F, h, max_order=0)
    with pytest.raises(ConfigError, match="relative_degree"):
        suggest_order(F, h, relative_degree=-3)
    with pytest.raises(ConfigError, match="improvement"):
        suggest_order(F, h, improvement=1.0)


def test_instrument_table_refuses_what_sim_lti_cannot_run():
    zfit = fit_rational(F, analytic(), num_order=5, den_order=6, domain="z", sample_rate_hz=FS)
    with pytest.raises(ConfigError, match="domain"):
        zfit.as_instrument_table()
    sfit = fit_rational(F, analytic(), **GOOD)
    with pytest.raises(ConfigError, match="sample_rate_hz"):
        sfit.as_instrument_table()
    a = 2 * math.pi * 200
    unstable = fit_rational(F, signal.freqs([a], [1.0, -a], worN=2 * np.pi * F)[1],
                            num_order=0, den_order=1, sample_rate_hz=FS)
    with pytest.raises(ConfigError, match="poles"):
        unstable.as_instrument_table()


def test_dataset_response_must_exist(six_sweep):
    with pytest.raises(ConfigError) as info:
        fit_rational_dataset(six_sweep, "G", **GOOD)
    msg = str(info.value)
    assert "response_name" in msg and "'G'" in msg and "H" in msg
