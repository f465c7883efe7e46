"""Least-squares demodulation: exact recovery, the phasor convention, linearity, and the
statistics of its uncertainty, distortion and excess-scatter outputs.

Truths: synthetic signals built from known dc, amplitudes and phases; the closed forms of
THD and SNR; the distribution of a circular complex Gaussian error (``|dz|^2 / u^2`` is
exponential with mean 1, so ``P(|dz| <= k u) = 1 - exp(-k^2)``, 0.950 for ``k = 1.73``).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from sinelab.sweep.demod import Demodulator as _Demodulator
from sinelab.sweep.demod import combine

FS = 10_000.0


class Demodulator(_Demodulator):
    """Remembers its frequency, so the helpers below can synthesise matching blocks."""

    def __init__(self, frequency_hz, sample_rate_hz, block_samples, harmonics):
        super().__init__(frequency_hz, sample_rate_hz, block_samples, harmonics)
        self.frequency_hz = frequency_hz


def synth(dem_or_n, frequency_hz, phase, dc, phasors, fs=FS):
    """dc + sum_k Im(Z_k exp(j k theta)), theta = phase + 2 pi f n / fs."""
    n = np.arange(dem_or_n)
    theta = phase + 2 * np.pi * frequency_hz * n / fs
    out = np.full(n.shape, float(dc))
    for k, zk in enumerate(phasors, start=1):
        out += np.imag(zk * np.exp(1j * k * theta))
    return out


# -- exact recovery and convention ---------------------------------------------------------

def test_known_dc_fundamental_and_harmonics_recovered_exactly():
    f, n = 123.456, 1000                 # 12.3456 periods: not whole
    assert abs(f * n / FS - round(f * n / FS)) > 0.1
    z_true = np.array([1.5 * np.exp(0.7j), 0.2 * np.exp(-2.1j), 0.05 * np.exp(3.0j),
                       0.01 * np.exp(-0.4j)])
    dc = -0.37
    phase = 1.234
    x = synth(n, f, phase, dc, z_true)
    y = synth(n, f, phase, 2.0, -3.0 * z_true)
    dem = Demodulator(f, FS, n, 4)
    est = dem.block(np.vstack((x, y)), phase)
    assert est.z.shape == (2, 4) and est.dc.shape == (2,)
    np.testing.assert_allclose(est.z[0], z_true, rtol=0, atol=1e-10)
    np.testing.assert_allclose(est.z[1], -3.0 * z_true, rtol=0, atol=1e-10)
    np.testing.assert_allclose(est.dc, [dc, 2.0], rtol=0, atol=1e-10)
    assert est.dof == n - 1 - 2 * 4
    # the residual energy comes from the normal equations (sum s^2 - c.w): its floor is
    # round-off of sum s^2, so a clean signal leaves a residual RMS of ~sqrt(eps) x RMS
    energy = np.sum(np.vstack((x, y)) ** 2, axis=1)
    assert np.all(est.residual_ss <= 1e-13 * energy)
    # fitting more orders than present: the extra ones come out zero
    est6 = Demodulator(f, FS, n, 6).block(x[None, :], phase)
    np.testing.assert_allclose(est6.z[0, :4], z_true, rtol=0, atol=1e-10)
    np.testing.assert_allclose(est6.z[0, 4:], 0.0, rtol=0, atol=1e-10)


@pytest.mark.parametrize("phi", [0.0, 0.3, -1.2, 2.9, math.pi / 2])
def test_phase_convention_sine_with_phase_gives_a_exp_j_phi(phi):
    f, n, a = 87.3, 733, 2.5
    t = np.arange(n) / FS
    x = a * np.sin(2 * np.pi * f * t + phi)      # written out directly, no helper
    est = Demodulator(f, FS, n, 1).block(x[None, :], 0.0)
    np.testing.assert_allclose(est.z[0, 0], a * np.exp(1j * phi), rtol=0, atol=1e-12)
    # a cosine is a sine advanced by 90 degrees: Z = j A
    c = a * np.cos(2 * np.pi * f * t)
    est = Demodulator(f, FS, n, 1).block(c[None, :], 0.0)
    np.testing.assert_allclose(est.z[0, 0], 1j * a, rtol=0, atol=1e-12)


def test_block_phase_rotates_order_k_by_exp_minus_j_k_phase():
    f, n = 311.1, 512
    z_true = np.array([1.0 * np.exp(0.2j), 0.3 * np.exp(1.1j), 0.1 * np.exp(-0.5j)])
    phase = 0.9
    x = synth(n, f, phase, 0.1, z_true)
    dem = Demodulator(f, FS, n, 3)
    local = dem.block(x[None, :], 0.0).z[0]
    k = np.arange(1, 4)
    np.testing.assert_allclose(local, z_true * np.exp(1j * k * phase), rtol=0, atol=1e-11)
    rotated = dem.block(x[None, :], phase).z[0]
    np.testing.assert_allclose(rotated, local * np.exp(-1j * k * phase), rtol=0, atol=1e-12)
    np.testing.assert_allclose(rotated, z_true, rtol=0, atol=1e-11)


def test_consecutive_blocks_of_a_continuous_sine_agree():
    # blocks cut from one long record, each given its starting phase, give the same Z
    f, n = 55.5, 400
    dem = Demodulator(f, FS, n, 2)
    z_true = np.array([0.8 * np.exp(-0.3j), 0.08 * np.exp(1.7j)])
    x = synth(5 * n, f, 0.0, 0.0, z_true)
    for b in range(5):
        phase = (b * dem.step) % (2 * np.pi)
        z = dem.block(x[None, b * n:(b + 1) * n], phase).z[0]
        np.testing.assert_allclose(z, z_true, rtol=0, atol=1e-11)


def test_excitation_helper_follows_the_convention():
    f, n = 140.0, 300
    dem = Demodulator(f, FS, n, 1)
    t = np.arange(n) / FS
    np.testing.assert_allclose(dem.excitation(1.7, 0.4), 1.7 * np.sin(0.4 + 2 * np.pi * f * t),
                               rtol=0, atol=1e-12)
    assert dem.step == pytest.approx(2 * np.pi * f * n / FS, rel=1e-15)


def test_unit_uncertainty_closed_form_for_whole_periods():
    # whole periods: sin and cos orthogonal with energy N/2, so u = sigma * 2 / sqrt(N)
    f, n = 100.0, 1000
    dem = Demodulator(f, FS, n, 3)
    np.testing.assert_allclose(dem.unit_u, 2 / math.sqrt(n), rtol=1e-12)


# -- linearity -------------------------------------------------------------------------------

@settings(max_examples=60, deadline=None)
@given(
    a=st.floats(-1e3, 1e3, allow_nan=False),
    b=st.floats(-1e3, 1e3, allow_nan=False),
    periods=st.floats(1.0, 40.0),
    n=st.integers(64, 400),
    h=st.integers(1, 4),
    phase=st.floats(-10.0, 10.0),
    seed=st.integers(0, 2**32 - 1),
)
def test_demodulation_is_linear(a, b, periods, n, h, phase, seed):
    f = periods * FS / n
    if h * f >= 0.45 * FS:           # keep every fitted order below Nyquist
        f = 0.45 * FS / h
    rng = np.random.default_rng(seed)
    x, y = rng.standard_normal((2, n))
    dem = Demodulator(f, FS, n, h)
    ex, ey = dem.block(x[None], phase), dem.block(y[None], phase)
    exy = dem.block((a * x + b * y)[None], phase)
    scale = (abs(a) + abs(b) + 1e-300) * max(1.0, np.max(np.abs(ex.z)), np.max(np.abs(ey.z)))
    np.testing.assert_allclose(exy.z, a * ex.z + b * ey.z, rtol=0, atol=1e-9 * scale)
    np.testing.assert_allclose(exy.dc, a * ex.dc + b * ey.dc, rtol=0, atol=1e-9 * scale)


# -- uncertainty ---------------------------------------------------------------------------

def noisy_blocks(dem, n_blocks, trials, z_true, sigma, rng, dc=0.0, drift=0.0):
    """Estimates of consecutive blocks of one continuous record, one trial per channel;
    the phasors grow by ``drift`` (relative) per block."""
    ests = []
    for b in range(n_blocks):
        phase = (b * dem.step) % (2 * np.pi)
        clean = synth(dem.n, dem.frequency_hz, phase, dc,
                      [zk * (1 + drift * b) for zk in z_true])
        data = clean[None, :] + sigma * rng.standard_normal((trials, dem.n))
        ests.append(dem.block(data, phase))
    return ests


def test_residual_sigma_estimate_is_unbiased():
    # few samples per block and many orders: the dof correction N - 1 - 2H matters (~11 %)
    rng = np.random.default_rng(1)
    sigma = 0.05
    dem = Demodulator(437.0, FS, 80, 4)
    ests = noisy_blocks(dem, 3, 3000, [1.0, 0.1j], sigma, rng)
    assert ests[0].dof == 80 - 9
    s2 = np.concatenate([e.sigma ** 2 for e in ests]) / sigma ** 2
    # mean of chi2(dof)/dof over 9000 blocks: standard error sqrt(2/71/9000) = 0.18 %
    assert abs(s2.mean() - 1) < 0.01
    pe = combine(ests)
    assert abs(np.mean(pe.sigma ** 2) / sigma ** 2 - 1) < 0.01
    # one long block: within a few percent of the truth
    dem_long = Demodulator(437.0, FS, 20_000, 2)
    one = dem_long.block(synth(20_000, 437.0, 0.0, 0.3, [1.0])[None] +
                         sigma * rng.standard_normal((1, 20_000)), 0.0)
    assert abs(one.sigma[0] / sigma - 1) < 0.03


def test_combined_uncertainty_covers_the_true_phasor_at_95_percent():
    rng = np.random.default_rng(20240601)
    f, n, n_blocks, trials = 97.3, 500, 4, 2000    # 4.865 periods per block
    sigma = 0.1
    z_true = np.array([1.0 * np.exp(0.6j), 0.05 * np.exp(-1.0j)])
    dem = Demodulator(f, FS, n, 2)
    pe = combine(noisy_blocks(dem, n_blocks, trials, z_true, sigma, rng, dc=0.2))
    assert pe.z.shape == (trials, 2) and pe.u.shape == (trials, 2)
    # the noise value, close to the closed form 2 sigma / sqrt(N B)
    np.testing.assert_allclose(np.median(pe.u_noise[:, 0]), 2 * sigma / math.sqrt(n * n_blocks),
                               rtol=0.01)
    assert np.mean(pe.excess) < 0.01
    for k in range(2):
        ratio2 = np.abs(pe.z[:, k] - z_true[k]) ** 2 / pe.u[:, k] ** 2
        coverage = np.mean(ratio2 <= 1.73 ** 2)
        # binomial standard error at 0.95 over 2000 trials: 0.0049
        assert 0.93 <= coverage <= 0.97, (k, coverage)
        # exponential with mean 1: standard error of the mean 0.022
        assert 0.9 <= ratio2.mean() <= 1.1, (k, ratio2.mean())
    np.testing.assert_allclose(pe.dc.mean(), 0.2, atol=5 * sigma / math.sqrt(n * n_blocks * trials))


def test_uncertainty_is_not_a_constant():
    # the same data at 4x the noise reports 4x the uncertainty
    f, n = 210.0, 300
    dem = Demodulator(f, FS, n, 1)
    base = np.random.default_rng(8).standard_normal((1, n))
    sig = synth(n, f, 0.0, 0.0, [1.0])[None]
    u1 = combine([dem.block(sig + 0.01 * base, 0.0)]).u[0, 0]
    u4 = combine([dem.block(sig + 0.04 * base, 0.0)]).u[0, 0]
    assert u4 == pytest.approx(4 * u1, rel=1e-9)


# -- distortion and SNR ----------------------------------------------------------------------

def test_thd_equals_closed_form():
    f, n = 77.7, 2000
    amps = [2.0, 0.2, 0.05, 0.1]
    z_true = [a * np.exp(1j * p) for a, p in zip(amps, [0.3, -1.0, 2.0, 0.1])]
    dem = Demodulator(f, FS, n, 4)
    pe = combine([dem.block(synth(n, f, 0.0, 0.5, z_true)[None], 0.0)])
    expected = math.sqrt(0.2 ** 2 + 0.05 ** 2 + 0.1 ** 2) / 2.0
    assert pe.thd[0] == pytest.approx(expected, rel=1e-9)
    # a pure sine has none; a single order has no THD to report
    pure = combine([dem.block(synth(n, f, 0.0, 0.5, [2.0])[None], 0.0)])
    assert pure.thd[0] < 1e-10
    single = combine([Demodulator(f, FS, n, 1).block(synth(n, f, 0.0, 0.0, [2.0])[None], 0.0)])
    assert np.isnan(single.thd[0])


def test_snr_db_equals_closed_form():
    rng = np.random.default_rng(3)
    f, n = 1234.5, 1000
    dem = Demodulator(f, FS, n, 3)
    for amp, sigma in [(1.0, 0.01), (0.3, 0.1), (2.0, 1.0)]:
        ests = noisy_blocks(dem, 10, 1, [amp, 0.02 * amp], sigma, rng)
        pe = combine(ests)
        expected = 20 * math.log10(amp / math.sqrt(2) / sigma)
        assert abs(pe.snr_db[0] - expected) < 0.2, (amp, sigma, pe.snr_db[0], expected)


# -- excess scatter ------------------------------------------------------------------------

def test_excess_flag_stays_off_for_white_noise():
    rng = np.random.default_rng(77)
    dem = Demodulator(333.3, FS, 250, 2)
    pe = combine(noisy_blocks(dem, 10, 3000, [0.5, 0.01], 0.05, rng))
    # false-alarm rate by design 0.1 %
    assert np.mean(pe.excess) < 0.01
    np.testing.assert_array_equal(pe.u[~pe.excess], pe.u_noise[~pe.excess])
    # noise-free and stationary: nothing to report, and the u is tiny
    clean = combine(noisy_blocks(dem, 10, 1, [0.5, 0.01], 0.0, rng))
    assert not clean.excess[0]
    assert clean.u[0, 0] < 1e-7 * abs(clean.z[0, 0])


def test_excess_flag_turns_on_for_a_drifting_amplitude():
    rng = np.random.default_rng(78)
    dem = Demodulator(333.3, FS, 250, 2)
    # 0.5 % amplitude drift per block against u_block = 2 sigma / sqrt(N) = 1.3e-4
    pe = combine(noisy_blocks(dem, 10, 200, [1.0, 0.01], 1e-3, rng, drift=0.005))
    assert np.all(pe.excess)
    # the reported uncertainty is then the block scatter, larger than the noise value
    np.testing.assert_array_equal(pe.u, pe.u_scatter)
    assert np.all(pe.u[:, 0] > 10 * pe.u_noise[:, 0])
    # and it is the scatter of the mean of amplitudes 1 .. 1.045: std / sqrt(B)
    amps = 1 + 0.005 * np.arange(10)
    expected = np.std(amps, ddof=1) / math.sqrt(10)
    np.testing.assert_allclose(np.median(pe.u_scatter[:, 0]), expected, rtol=0.05)


def test_single_block_has_no_scatter_and_no_excess():
    rng = np.random.default_rng(5)
    dem = Demodulator(150.0, FS, 400, 1)
    pe = combine(noisy_blocks(dem, 1, 5, [1.0], 0.1, rng))
    assert not pe.excess.any()
    assert np.all(np.isnan(pe.u_scatter))
    np.testing.assert_array_equal(pe.u, pe.u_noise)


@pytest.mark.parametrize("p", [0.5, 0.9, 0.99, 0.999])
def test_chi2_quantile_equals_scipy(p):
    """The numpy/math chi-square quantile against scipy.stats.chi2.ppf, rel 1e-12."""
    from scipy.stats import chi2
    from sinelab.sweep.quantiles import chi2_quantile

    for dof in (1, 2, 3, 4, 5, 7, 10, 17, 40, 100, 399, 1000, 5000):
        assert chi2_quantile(p, dof) == pytest.approx(chi2.ppf(p, dof), rel=1e-12), dof


def test_chi2_quantile_refuses_bad_arguments():
    from sinelab.sweep.quantiles import chi2_quantile

    with pytest.raises(ValueError, match="p = 1.5"):
        chi2_quantile(1.5, 3)
    with pytest.raises(ValueError, match="dof = 0"):
        chi2_quantile(0.5, 0)
