"""The noise floor: its length, its per-point statistics, what the file keeps of it.

Truths: the statistics of white Gaussian noise (a block's fundamental has
``E|Z|^2 = sigma^2 unit_u^2``; the one-sided PSD is ``2 sigma^2 / fs``), a Monte-Carlo
over independent records of the same coloured noise (the variance of the integrated mean
the floor must predict), and the plan's own arithmetic.
"""

from __future__ import annotations

import numpy as np
import pytest

from sinelab.sweep.demod import Demodulator
from sinelab.sweep.noise_floor import NoiseFloor
from sinelab.sweep.plan import (FLOOR_WINDOWS, Integration, Settling, floor_samples,
                                frequency_grid, make_plans)

FS = 10_000.0


def plans(noise_floor_s=1.0, start=10.0):
    return make_plans(name="p", sample_rate_hz=FS, excitation_channel="x",
                      frequency_hz=frequency_grid(start_hz=start, stop_hz=1000, points=8),
                      amplitude=1.0, settling=Settling(noise_floor_s=noise_floor_s),
                      integration=Integration(periods=10, harmonics=2))


def test_the_floor_holds_six_integrations_of_every_point_or_noise_floor_s():
    ps = plans()
    longest = max((FLOOR_WINDOWS * q.integration_blocks + 8) * q.block_samples
                  for q in ps[0].points)
    assert floor_samples(ps) == ps[0].floor_samples == longest   # 10 Hz: 6.8 s > 1 s
    assert floor_samples(plans(noise_floor_s=20.0)) == 200_000
    assert floor_samples(plans(noise_floor_s=0.0)) == 0 and plans(0.0)[0].floor_samples == 0
    # the estimate of the run's time includes it
    lo, _ = ps[0].estimate_s()
    lo0, _ = plans(0.0)[0].estimate_s()
    assert lo - lo0 == pytest.approx(longest / FS, rel=1e-12)
    # an up-down run records one floor, before its first sweep
    ud = make_plans(name="p", sample_rate_hz=FS, excitation_channel="x",
                    frequency_hz=np.array([100.0, 200.0]), amplitude=1.0, direction="up-down")
    assert ud[0].floor_samples > 0 and ud[1].floor_samples == 0


def white_floor(sigma, n, channels=2, seed=0):
    rng = np.random.default_rng(seed)
    return NoiseFloor(sigma * rng.standard_normal((channels, n)), FS, ["a", "b"][:channels])


def test_white_noise_gives_the_fits_own_uncertainty():
    """sigma = 1e-3 white: per block E|Z|^2 = (sigma unit_u)^2 within its sampling error
    (64 blocks: 3.5 sigma of a chi-square with 128 dof is 31 %), independent channels,
    and the integrated mean's variance one block's over n."""
    dem = Demodulator(123.4, FS, 405, 3)
    fl = white_floor(1e-3, 200_000).at(dem, 10)
    expect = 1e-3 * dem.unit_u[0]
    np.testing.assert_allclose(fl.u_block[:, 0], expect, rtol=0.31)
    assert abs(fl.cov_block[0, 1]) < 0.31 * expect ** 2
    np.testing.assert_allclose(fl.cov_mean, fl.cov_block / 10)   # agreed: independent
    assert fl.windows == 0 and fl.dof == fl.blocks   # the windows agreed: blocks used


def test_coloured_noise_cancels_between_blocks_as_the_floor_says():
    """Noise dominated by frequencies far above the point (a first difference of white
    noise: its power rises as f^2), seen at 20 Hz through one-period blocks: the
    integrated mean's variance is far below one block's over n (sidelobe leakage at
    the blocks' edges cancels between successive blocks). The floor's estimate agrees with
    a Monte-Carlo of 400 independent integrations within 35 % (its sampling error), where
    the independent-block rule is off 5x."""
    dem = Demodulator(20.0, FS, 500, 2)
    nb = 10
    rng = np.random.default_rng(5)

    def noise(n):
        return np.diff(rng.standard_normal((1, n + 1)), axis=1)

    fl = NoiseFloor(noise(80 * 500), FS, ["a"]).at(dem, nb)
    mc = []
    for _ in range(400):
        x = noise(nb * 500).reshape(1, nb, 500)
        est = dem.blocks(x, (dem.step * np.arange(nb)) % (2 * np.pi))
        mc.append(est.z[:, 0, 0].mean())
    truth = np.mean(np.abs(mc) ** 2)
    independent = np.real(fl.cov_block[0, 0]) / nb
    assert independent > 5 * truth
    assert np.real(fl.cov_mean[0, 0]) == pytest.approx(truth, rel=0.35)


def test_zero_and_aliased_channels_are_analysed_once():
    rng = np.random.default_rng(1)
    e = 1e-3 * rng.standard_normal(50_000)
    record = np.stack([np.zeros_like(e), e, e, 2 * e])    # i (silent), e, phi_in = e, o
    fl = NoiseFloor(record, FS, ["i", "e", "phi_in", "o"])
    assert list(fl.source) == [-1, 0, 0, 1]
    at = fl.at(Demodulator(250.0, FS, 120, 2), 5)
    assert at.cov_block[0].tolist() == [0, 0, 0, 0]
    assert at.cov_block[1, 1] == at.cov_block[2, 2] == at.cov_block[1, 2]
    # o = 2 e exactly: their covariance is 2 var(e), o's variance 4 var(e) (single
    # precision, the floor's own)
    assert at.cov_block[1, 3] == pytest.approx(2 * at.cov_block[1, 1], rel=1e-5)
    assert at.cov_block[3, 3] == pytest.approx(4 * at.cov_block[1, 1], rel=1e-5)


def test_summary_rms_and_psd_of_white_noise():
    sigma = 2e-3
    s = white_floor(sigma, 100_000).summary()
    assert s["samples"] == 100_000 and s["duration_s"] == 10.0
    np.testing.assert_allclose(s["rms"], sigma, rtol=0.01)
    psd = np.asarray(s["psd"])
    f = np.asarray(s["frequency_hz"])
    band = (f > 50) & (f < 4900)
    # one-sided white PSD 2 sigma^2 / fs; the mean over the band within 2 %
    np.testing.assert_allclose(psd[:, band].mean(axis=1), 2 * sigma ** 2 / FS, rtol=0.02)
    assert f[0] == 0 and f[-1] == FS / 2


def test_a_record_shorter_than_two_blocks_gives_nothing():
    assert white_floor(1e-3, 500).at(Demodulator(10.0, FS, 1000, 2), 4) is None
