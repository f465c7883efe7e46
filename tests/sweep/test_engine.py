"""The stepped-sine engine against exact references.

Truths: scipy's zero-order-hold discretisation (``cont2discrete`` + ``freqz``), closed-form
harmonics of a polynomial nonlinearity, and the statistics of Gaussian noise.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import signal

from sinelab.data.frf import COVERAGE_95, ResponseSpec
from sinelab.instruments import open_instrument
from sinelab.instruments.base import Channel, InstrumentBase, Record
from sinelab.sweep.demod import Demodulator
from sinelab.sweep.plan import Integration, Settling, frequency_grid, make_plans
from sinelab.sweep.scheduler import Engine

from conftest import resonance_tf
from sinks import ListSink

FS = 10_000.0
DELAY_SAMPLES = 3


def zoh_reference(num, den, fs, delay_samples, f):
    """scipy: ZOH discretisation, times z^-d, evaluated on the unit circle."""
    bd, ad, _ = signal.cont2discrete((num, den), 1.0 / fs, method="zoh")
    w = 2 * np.pi * np.asarray(f) / fs
    _, h = signal.freqz(np.ravel(bd), ad, worN=w)
    return h * np.exp(-1j * w * delay_samples)


def run(instrument, plans, responses=(ResponseSpec("H", "y/x"),)):
    sink = ListSink()
    stats = Engine(instrument, responses).run(plans, sink)
    return sink, stats


def resonance_instrument(noise_rms=0.0, seed=0, zeta=0.01):
    num, den = resonance_tf(100.0, zeta)
    return open_instrument({"kind": "sim:lti", "sample_rate_hz": FS, "numerator": num,
                            "denominator": den, "delay_s": DELAY_SAMPLES / FS,
                            "noise_rms": noise_rms, "seed": seed}), num, den


def errors(points, num, den):
    f = np.array([p.frequency_hz for p in points])
    h = np.array([p.response["H"] for p in points])
    ref = zoh_reference(num, den, FS, DELAY_SAMPLES, f)
    return (f, np.abs(20 * np.log10(np.abs(h / ref))), np.abs(np.degrees(np.angle(h / ref))),
            np.array([p.settled for p in points]))


def test_adaptive_settling_meets_1e3_db_on_light_resonance():
    """Acceptance: zeta = 0.01 with a 3-sample delay, 10 Hz..1 kHz, adaptive settling:
    every point within 1e-3 dB and 0.01 deg of scipy's ZOH model."""
    inst, num, den = resonance_instrument()
    plans = make_plans(name="res", sample_rate_hz=FS, excitation_channel="x",
                       frequency_hz=frequency_grid(start_hz=10, stop_hz=1000, points=60),
                       amplitude=1.0, settling=Settling(mode="adaptive", tolerance=3e-5),
                       integration=Integration(periods=10, harmonics=2))
    sink, stats = run(inst, plans)
    f, err_db, err_deg, settled = errors(sink.points["res"], num, den)
    assert len(f) == 60 and sink.status["res"] == "complete"
    assert err_db.max() < 1e-3, f"worst {err_db.max():.2e} dB at {f[err_db.argmax()]:.1f} Hz"
    assert err_deg.max() < 0.01, f"worst {err_deg.max():.2e} deg at {f[err_deg.argmax()]:.1f} Hz"
    assert settled.all()
    assert stats.noise_limited == 0  # noise-free: every point met the tolerance itself
    # the resonance needs far longer settling than the 5-period minimum
    sb = {round(p.frequency_hz): p.settle_s for p in sink.points["res"]}
    assert max(sb.values()) > 20 * 5 / 100.0


def three_mode_tf():
    """Lightly damped modes at 50, 300 and 1200 Hz (zeta 0.02, 0.05, 0.1), zeros at 120
    and 700 Hz, unit DC gain: (numerator, denominator) in s."""
    def pair(f_hz, zeta):
        w = 2 * np.pi * f_hz
        return [1.0, 2 * zeta * w, w * w]

    den = np.polymul(np.polymul(pair(50, 0.02), pair(300, 0.05)), pair(1200, 0.1))
    num = np.polymul(pair(120, 0.04), pair(700, 0.08))
    return num * den[-1] / num[-1], den


def three_mode_run(points, tolerance, noise_rms=0.0, seed=0):
    """Adaptive sweep of the `three_mode_tf` plant at 20 kHz, 5 Hz..8 kHz; the points,
    the stats and the relative errors against scipy's ZOH model."""
    num, den = three_mode_tf()
    inst = open_instrument({"kind": "sim:lti", "sample_rate_hz": 20_000.0,
                            "numerator": num.tolist(), "denominator": den.tolist(),
                            "noise_rms": noise_rms, "seed": seed})
    plans = make_plans(name="modes", sample_rate_hz=20_000.0, excitation_channel="x",
                       frequency_hz=frequency_grid(start_hz=5, stop_hz=8000, points=points),
                       amplitude=1.0, settling=Settling(mode="adaptive", tolerance=tolerance,
                                                        max_s=5.0),
                       integration=Integration(periods=10, harmonics=2))
    sink, stats = run(inst, plans)
    pts = sink.points["modes"]
    f = np.array([p.frequency_hz for p in pts])
    ref = zoh_reference(num, den, 20_000.0, 0, f)
    h = np.array([p.response["H"] for p in pts])
    u = np.array([p.response_uncertainty["H"] for p in pts]) / np.abs(ref)
    return pts, stats, np.abs(h / ref - 1), u


@pytest.mark.parametrize("points, tolerance", [(40, 1e-4), (20, 1e-5)])
def test_three_lightly_damped_modes_meet_the_tolerance(points, tolerance):
    """Noise-free, three modes: after a step the ringing of the modes away from the
    excitation sits in the block residual and the two-pole fit misses part of it. The
    check must still hold every point to the tolerance against scipy's ZOH model
    (measured: worst 0.998 and 0.985 of it, for 27 % and 46 % more excitation time;
    before the higher-order fit and the residual rule, 20 of the 40 points and 10 of
    the 20 were off by more than 3x the tolerance, by up to 21 % and 12 %)."""
    pts, stats, err, _ = three_mode_run(points, tolerance)
    assert stats.unsettled == 0
    assert err.max() < 1.1 * tolerance, f"worst {err.max():.2e} at {err.argmax()}"


def test_three_modes_with_noise_are_accurate_and_covered():
    """The same plant with white noise of 1e-6 on the response, two seeds, 40 points at
    1e-4: the error is within 1.73 standard uncertainties plus the tolerance at >= 90 %
    of the points (measured over six seeds: 95.8 %; the old check: 97.9 %, its
    uncertainties inflated by the ringing), and the median error is below 2x the
    tolerance (measured 9.4e-5; the old check: 6.9e-4)."""
    tol = 1e-4
    errs, covered = [], []
    for seed in (0, 1):
        _, _, err, u = three_mode_run(40, tol, noise_rms=1e-6, seed=seed)
        errs.append(err)
        covered.append(err <= 1.73 * u + tol)
    assert np.mean(np.concatenate(covered)) >= 0.9
    assert np.median(np.concatenate(errs)) < 2 * tol


def test_short_fixed_settling_is_flagged():
    """Fixed settling of 2 periods is far too short near a zeta = 0.01 resonance: every
    point whose error exceeds 1e-3 dB or 0.01 deg must be flagged unsettled."""
    inst, num, den = resonance_instrument()
    plans = make_plans(name="res", sample_rate_hz=FS, excitation_channel="x",
                       frequency_hz=frequency_grid(start_hz=10, stop_hz=1000, points=60),
                       amplitude=1.0, settling=Settling(mode="fixed", periods=2),
                       integration=Integration(periods=10, harmonics=2))
    sink, _ = run(inst, plans)
    f, err_db, err_deg, settled = errors(sink.points["res"], num, den)
    wrong = (err_db > 1e-3) | (err_deg > 0.01)
    assert wrong.sum() >= 20  # the test is about real transients
    missed = f[wrong & settled]
    assert missed.size == 0, f"wrong but flagged settled at {missed} Hz"
    # and the transient estimate is of the size of the error actually made
    tr = np.array([p.transient for p in sink.points["res"]])
    rel_err = np.abs(np.array([p.response["H"] for p in sink.points["res"]])
                     / zoh_reference(num, den, FS, DELAY_SAMPLES, f) - 1)
    big = rel_err > 1e-2
    assert np.all(tr[big] > 0.2 * rel_err[big])


def test_uncertainty_covers_truth_at_stated_confidence():
    """With output noise, |H - H_true| <= 1.73 u for about 95 % of 300 points."""
    inst, num, den = resonance_instrument(noise_rms=0.02, seed=7, zeta=0.05)
    plans = make_plans(name="noisy", sample_rate_hz=FS, excitation_channel="x",
                       frequency_hz=frequency_grid(start_hz=20, stop_hz=1500, points=300),
                       amplitude=1.0, settling=Settling(mode="adaptive", periods=10),
                       integration=Integration(periods=20, harmonics=1))
    sink, _ = run(inst, plans)
    pts = sink.points["noisy"]
    f = np.array([p.frequency_hz for p in pts])
    h = np.array([p.response["H"] for p in pts])
    u = np.array([p.response_uncertainty["H"] for p in pts])
    ref = zoh_reference(num, den, FS, DELAY_SAMPLES, f)
    r = np.abs(h - ref) / u
    inside = np.mean(r <= COVERAGE_95)
    assert 0.91 <= inside <= 0.985, inside
    # E|dH|^2 / u^2 = 1 for a correct standard uncertainty
    assert 0.75 < np.mean(r ** 2) < 1.3
    # noise does not make the steady-state check cry wolf
    assert np.mean([not p.settled for p in pts]) < 0.03


class Polynomial(InstrumentBase):
    """A memoryless instrument y = x + c2 x^2 + c3 x^3, with exactly known harmonics."""

    kind = "test:polynomial"

    def __init__(self, c2, c3, fs=FS):
        self.c2, self.c3, self.sample_rate_hz = c2, c3, fs
        self.outputs = (Channel("x", "V"),)
        self.channels = (Channel("x", "V"), Channel("y", "V"))
        self.blocks = []

    def run(self, excitation):
        self._check_block(excitation)
        x = excitation["x"]
        self.blocks.append(x.copy())
        return Record({"x": x.copy(), "y": x + self.c2 * x ** 2 + self.c3 * x ** 3})

    def describe(self):
        return {"kind": self.kind}


def test_harmonics_of_a_polynomial_through_the_engine():
    a, c2, c3 = 0.8, 0.1, 0.05
    inst = Polynomial(c2, c3)
    plans = make_plans(name="poly", sample_rate_hz=FS, excitation_channel="x",
                       frequency_hz=np.array([37.3, 123.4, 777.7]), amplitude=a,
                       settling=Settling(mode="fixed", periods=1),
                       integration=Integration(periods=10, harmonics=3))
    sink, _ = run(inst, plans)
    # x = a sin t: x^2 = a^2/2 (1 - cos 2t), x^3 = a^3 (3 sin t - sin 3t) / 4;
    # Im(Z e^{jkt}) = Re Z sin kt + Im Z cos kt
    z1 = a + c3 * 3 * a ** 3 / 4
    z2 = -1j * c2 * a ** 2 / 2
    z3 = -c3 * a ** 3 / 4
    for p in sink.points["poly"]:
        zy = p.phasor["y"]
        np.testing.assert_allclose(zy[:3], [z1, z2, z3], rtol=0, atol=1e-12)
        assert abs(zy[3]) < 1e-12
        assert p.dc["y"] == pytest.approx(c2 * a ** 2 / 2, abs=1e-12)
        assert p.thd["y"] == pytest.approx(math.hypot(abs(z2), abs(z3)) / abs(z1), rel=1e-9)
        assert p.phasor["x"][0] == pytest.approx(a, abs=1e-12)
        assert p.settled


def test_excitation_is_phase_continuous_and_ramped():
    inst = Polynomial(0.0, 0.0)
    freqs = np.array([50.0, 61.7, 200.0, 1234.5])
    plans = make_plans(name="p", sample_rate_hz=FS, excitation_channel="x",
                       frequency_hz=freqs, amplitude=1.0, direction="up-down",
                       settling=Settling(mode="fixed", periods=3),
                       integration=Integration(periods=6, harmonics=1))
    sink, _ = run(inst, plans)
    assert list(sink.points) == ["p-up", "p-down"]
    assert [p.frequency_hz for p in sink.points["p-down"]] == list(freqs[::-1])
    played = np.concatenate(inst.blocks)
    # the noise floor first, with the excitation at zero
    n_floor = plans[0].floor_samples
    assert n_floor > 0 and not np.any(played[:n_floor])
    played = played[n_floor:]
    # cut what was played into blocks: the ramp-in (blocks of the first point), every
    # point's settling and integration blocks, then the ramp-out (of the last point)
    first, last = plans[0].points[0], plans[-1].points[-1]
    cuts = [(first, "ramp")] * plans[0].ramp_blocks
    for plan in plans:
        for p, measured in zip(plan.points, sink.points[plan.name]):
            cuts += [(p, "point")] * (measured.settle_blocks + p.integration_blocks)
    n_cut = sum(p.block_samples for p, _ in cuts)
    n_out = (played.size - n_cut) // last.block_samples
    assert n_out * last.block_samples == played.size - n_cut and n_out > 0
    cuts += [(last, "ramp")] * n_out
    expected, pos = 0.0, 0
    for p, what in cuts:
        x = played[pos:pos + p.block_samples]
        pos += p.block_samples
        dem = Demodulator(p.frequency_hz, FS, x.size, 1)
        # local fit: x = Im(Z exp(j w n)); starting phase = arg Z
        w = x @ dem.basis.T @ dem.ginv
        zloc = w[1] + 1j * w[2]
        if what == "point":
            assert abs(zloc) == pytest.approx(1.0, abs=1e-9)
            d = (np.angle(zloc) - expected + np.pi) % (2 * np.pi) - np.pi
            assert abs(d) < 1e-6, f"phase jump of {d:.3g} rad at {p.frequency_hz} Hz"
        expected = (expected + dem.step) % (2 * np.pi)
    # ramp: starts from zero, ends at zero
    assert abs(played[0]) < 1e-12 and abs(played[1]) < 1e-3
    assert np.max(np.abs(played[-5:])) < 1e-2


def test_signed_response_and_units():
    inst, num, den = resonance_instrument(zeta=0.2)
    plans = make_plans(name="s", sample_rate_hz=FS, excitation_channel="x",
                       frequency_hz=np.array([30.0, 300.0]), amplitude=1.0,
                       settling=Settling(mode="fixed", periods=40),
                       integration=Integration(periods=10, harmonics=0))
    sink, _ = run(inst, plans, (ResponseSpec("H", "y/x"), ResponseSpec("N", "-y/x")))
    for p in sink.points["s"]:
        assert p.response["N"] == -p.response["H"]
        assert np.isnan(p.phasor["y"][1:]).all() if p.phasor["y"].size > 1 else True


def test_rerun_is_bit_identical_with_seeded_noise():
    """Same config, same seed: identical results, bit for bit (campaigns rely on it)."""
    f = np.array([80.0, 100.0, 120.0])
    kw = dict(sample_rate_hz=FS, excitation_channel="x", amplitude=1.0, frequency_hz=f,
              direction="up-down", settling=Settling(mode="adaptive"),
              integration=Integration(periods=10))
    out = []
    for _ in range(2):
        inst, _, _ = resonance_instrument(noise_rms=1e-3, seed=5, zeta=0.05)
        sink, _ = run(inst, make_plans(name="a", **kw))
        out.append([(p.response["H"], p.response_uncertainty["H"], p.settle_blocks)
                    for n in ("a-up", "a-down") for p in sink.points[n]])
    assert out[0] == out[1]
    inst, _, _ = resonance_instrument(noise_rms=1e-3, seed=6, zeta=0.05)
    sink, _ = run(inst, make_plans(name="a", **kw))
    assert sink.points["a-up"][0].response["H"] != out[0][0][0]
