"""The ``sim:lti`` instrument and the exact ZOH discretisation behind it.

Truths: scipy's ``cont2discrete(..., method="zoh")`` + ``freqz`` / ``dlsim`` (an independent
implementation of the zero-order-hold discretisation), a fine-grid construction for
fractional delays (the same continuous system simulated at ``M`` times the sample rate,
where the delay is a whole number of fine samples), and the statistics of Gaussian noise.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import signal

from sinelab.data.errors import ConfigError
from sinelab.instruments import KINDS, open_instrument
from sinelab.instruments.lti import LTIInstrument
from sinelab.instruments.models import TransferFunction

from conftest import resonance_tf


def _fourth_order():
    """Two resonances (50 Hz, 300 Hz) and a lightly damped notch at 120 Hz: biproper."""
    w1, w2, w3 = 2 * math.pi * 50.0, 2 * math.pi * 300.0, 2 * math.pi * 120.0
    den = np.polymul([1.0, 2 * 0.02 * w1, w1 * w1], [1.0, 2 * 0.1 * w2, w2 * w2])
    num = np.polymul([1.0, 2 * 0.05 * w3, w3 * w3], [0.5, 2 * 0.3 * w2, w2 * w2])
    num = num * (w1 * w1) / (w3 * w3)   # unit-order DC gain
    return list(num), list(den)


def _lead_lag():
    """(s + 2 pi 30) / (s + 2 pi 400) * 2: first order with feedthrough."""
    return [2.0, 2.0 * 2 * math.pi * 30.0], [1.0, 2 * math.pi * 400.0]


SYSTEMS = {
    "resonance-2nd": (*resonance_tf(100.0, 0.01), 8000.0),
    "biproper-4th": (*_fourth_order(), 2000.0),
}


def lti(num, den, fs, **extra):
    cfg = {"kind": "sim:lti", "sample_rate_hz": fs, "numerator": list(num),
           "denominator": list(den)}
    cfg.update(extra)
    return open_instrument(cfg)


def zoh_ss(num, den, dt):
    """scipy's ZOH discretisation of the controllable realisation, as (A, B, C, D)."""
    a, b, c, d = signal.tf2ss(num, den)
    ad, bd, cd, dd, _ = signal.cont2discrete((a, b, c, d), dt, method="zoh")
    return ad, bd, cd, dd


def dlsim_ref(num, den, dt, u, delay_samples=0):
    """Output of scipy's ZOH system driven by ``u`` delayed by whole samples."""
    ad, bd, cd, dd = zoh_ss(num, den, dt)
    ud = np.concatenate((np.zeros(delay_samples), u))[:u.size]
    _, y, _ = signal.dlsim((ad, bd, cd, dd, dt), ud)
    return y[:, 0]


# -- discretisation vs scipy ---------------------------------------------------------------

@pytest.mark.parametrize("name", sorted(SYSTEMS))
@pytest.mark.parametrize("delay_samples", [0, 1, 3])
def test_integer_delay_matches_scipy_zoh_freqz(name, delay_samples):
    num, den, fs = SYSTEMS[name]
    model = TransferFunction(tuple(num), tuple(den), delay_samples / fs).discretise(fs)
    assert model.delay_samples == delay_samples
    assert model.d1 == 0.0 and np.all(model.g1 == 0.0)
    f = np.concatenate((np.geomspace(1.0, 0.45 * fs, 300), [100.0, 50.0, 120.0, 300.0]))
    bd, ad, _ = signal.cont2discrete((num, den), 1.0 / fs, method="zoh")
    w = 2 * np.pi * f / fs
    _, h_ref = signal.freqz(np.ravel(bd), ad, worN=w)
    h_ref = h_ref * np.exp(-1j * w * delay_samples)
    h = model.freqresp(f)
    assert h.shape == f.shape
    np.testing.assert_allclose(h, h_ref, rtol=1e-9, atol=1e-12 * np.max(np.abs(h_ref)))


def test_delay_given_in_decimal_is_rounded_to_whole_samples():
    num, den = resonance_tf(100.0, 0.05)
    fs = 3000.0
    model = TransferFunction(tuple(num), tuple(den), 7 * (1.0 / fs) * (1 + 1e-12)).discretise(fs)
    assert model.delay_samples == 7
    assert np.all(model.g1 == 0.0) and model.d1 == 0.0
    model = TransferFunction(tuple(num), tuple(den), 7 * (1.0 / fs) * (1 - 1e-12)).discretise(fs)
    assert model.delay_samples == 7
    assert np.all(model.g1 == 0.0) and model.d1 == 0.0


def test_discrete_freqresp_approaches_continuous_at_low_frequency():
    # ZOH + sampling adds a half-sample delay and a sinc droop: at f << fs the discrete
    # response is H(j w) exp(-j w T / 2) to second order in w T.
    num, den, fs = SYSTEMS["resonance-2nd"]
    tf = TransferFunction(tuple(num), tuple(den), 2.5 / fs)
    f = np.array([0.5, 1.0, 2.0, 5.0])
    h_d = tf.discretise(fs).freqresp(f)
    h_c = tf.freqresp(f) * np.exp(-1j * np.pi * f / fs)
    np.testing.assert_allclose(h_d, h_c, rtol=1e-5)


# -- fractional delay vs the fine-grid construction ----------------------------------------

FRACTIONAL = [
    # (system, fs, fine factor M, delay in fine samples D): delay = D / (M fs)
    ("resonance-2nd", *resonance_tf(100.0, 0.01), 8000.0, 10, 23),     # 2.3 samples
    ("lead-lag", *_lead_lag(), 4000.0, 8, 5),                          # 0.625 samples
    ("biproper-4th", *_fourth_order(), 2000.0, 4, 13),                 # 3.25 samples
]


@pytest.mark.parametrize("name,num,den,fs,m,d_fine", FRACTIONAL, ids=[c[0] for c in FRACTIONAL])
def test_fractional_delay_matches_fine_grid_simulation(name, num, den, fs, m, d_fine):
    rng = np.random.default_rng(2024)
    n = 1500
    u = rng.standard_normal(n)
    delay_s = d_fine / (m * fs)
    inst = lti(num, den, fs, delay_s=delay_s)
    y = inst.run({"x": u}).data["y"]
    # independent: the held input is constant over M fine samples; the delay is D of them
    y_fine = dlsim_ref(num, den, 1.0 / (m * fs), np.repeat(u, m), delay_samples=d_fine)
    y_ref = y_fine[::m]
    scale = np.max(np.abs(y_ref))
    assert scale > 0.1
    np.testing.assert_allclose(y, y_ref, rtol=0, atol=1e-9 * scale)


def test_fractional_delay_freqresp_matches_simulated_steady_state():
    # a cosine through the simulated instrument settles to Re(H(e^{jw}) e^{jwn})
    num, den = resonance_tf(200.0, 0.2)
    fs, f = 5000.0, 173.0
    tf = TransferFunction(tuple(num), tuple(den), 1.37 / fs)
    model = tf.discretise(fs)
    assert model.delay_samples == 1 and model.g1.any()
    h = complex(model.freqresp(f))
    inst = LTIInstrument(tf, fs)
    n = np.arange(20000)
    w = 2 * np.pi * f / fs
    y = inst.run({"x": np.cos(w * n)}).data["y"]
    tail = slice(15000, None)
    np.testing.assert_allclose(y[tail], np.real(h * np.exp(1j * w * n[tail])),
                               rtol=0, atol=1e-9 * abs(h))


# -- streaming -------------------------------------------------------------------------------

@pytest.mark.parametrize("delay_s", [0.0, 4 / 4000.0, 5.6 / 4000.0])
def test_run_matches_dlsim_for_random_input(delay_s):
    num, den = resonance_tf(300.0, 0.05)
    fs = 4000.0
    rng = np.random.default_rng(7)
    u = rng.standard_normal(3000)
    y = lti(num, den, fs, delay_s=delay_s).run({"x": u}).data["y"]
    if delay_s * fs == round(delay_s * fs):
        y_ref = dlsim_ref(num, den, 1.0 / fs, u, delay_samples=int(round(delay_s * fs)))
    else:  # 5.6 samples = 28 samples of a 5x finer grid
        y_ref = dlsim_ref(num, den, 1.0 / (5 * fs), np.repeat(u, 5), delay_samples=28)[::5]
    np.testing.assert_allclose(y, y_ref, rtol=0, atol=1e-10 * np.max(np.abs(y_ref)))


@pytest.mark.parametrize("delay_s", [0.0, 6.4 / 2000.0])
@pytest.mark.parametrize("noise_rms", [0.0, 0.3])
def test_streaming_in_small_blocks_equals_one_long_block(delay_s, noise_rms):
    num, den, fs = SYSTEMS["biproper-4th"]
    rng = np.random.default_rng(99)
    u = rng.standard_normal(4000)
    whole = lti(num, den, fs, delay_s=delay_s, noise_rms=noise_rms, seed=3)
    y_whole = whole.run({"x": u}).data["y"]

    pieces = lti(num, den, fs, delay_s=delay_s, noise_rms=noise_rms, seed=3)
    # block sizes from 0 to 37, several shorter than the 6-sample delay line
    sizes = []
    while sum(sizes) < u.size:
        sizes.append(int(rng.integers(0, 38)))
    edges = np.minimum(np.cumsum([0] + sizes), u.size)
    y_pieces = np.concatenate([pieces.run({"x": u[a:b]}).data["y"]
                               for a, b in zip(edges[:-1], edges[1:])])
    assert y_pieces.shape == y_whole.shape
    np.testing.assert_array_equal(y_pieces, y_whole)
    # the state carried over: this is not what a freshly started system would do
    fresh = lti(num, den, fs, delay_s=delay_s).run({"x": u[2000:2100]}).data["y"]
    assert np.max(np.abs(fresh - y_whole[2000:2100])) > 1e-3


def test_reset_restarts_identically():
    num, den = resonance_tf(100.0, 0.01)
    inst = lti(num, den, 8000.0, delay_s=2.5 / 8000.0, noise_rms=0.1, seed=11)
    rng = np.random.default_rng(5)
    u = rng.standard_normal(2000)
    first = inst.run({"x": u}).data["y"]
    second = inst.run({"x": u}).data["y"]
    assert not np.array_equal(first, second)  # state and noise moved on
    inst.reset()
    again = inst.run({"x": u}).data["y"]
    np.testing.assert_array_equal(again, first)


def test_noise_is_seeded_and_has_the_configured_rms():
    num, den = resonance_tf(100.0, 0.05)
    zeros = np.zeros(100_000)
    a = lti(num, den, 8000.0, noise_rms=0.25, seed=42).run({"x": zeros}).data["y"]
    b = lti(num, den, 8000.0, noise_rms=0.25, seed=42).run({"x": zeros}).data["y"]
    c = lti(num, den, 8000.0, noise_rms=0.25, seed=43).run({"x": zeros}).data["y"]
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    # default seed is 0, and is reproducible too
    d0 = lti(num, den, 8000.0, noise_rms=0.25).run({"x": zeros[:100]}).data["y"]
    d1 = lti(num, den, 8000.0, noise_rms=0.25, seed=0).run({"x": zeros[:100]}).data["y"]
    np.testing.assert_array_equal(d0, d1)
    # rms: relative standard error 1/sqrt(2 N) = 0.22 %
    rms = np.sqrt(np.mean(a ** 2))
    assert abs(rms / 0.25 - 1) < 0.02
    assert abs(np.mean(a)) < 5 * 0.25 / math.sqrt(a.size)
    # white: lag-1 correlation is within 5 standard errors of zero
    r1 = np.dot(a[1:], a[:-1]) / np.dot(a, a)
    assert abs(r1) < 5 / math.sqrt(a.size)
    # no noise configured: output is exactly zero at rest
    quiet = lti(num, den, 8000.0).run({"x": zeros[:1000]}).data["y"]
    assert np.all(quiet == 0.0)


def test_noise_is_added_to_the_response_only():
    num, den = resonance_tf(100.0, 0.05)
    rng = np.random.default_rng(1)
    u = rng.standard_normal(5000)
    clean = lti(num, den, 8000.0).run({"x": u}).data["y"]
    noisy = lti(num, den, 8000.0, noise_rms=0.5, seed=9).run({"x": u})
    noise = np.random.default_rng(9).standard_normal(u.size) * 0.5
    np.testing.assert_allclose(noisy.data["y"], clean + noise, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(noisy.data["x"], u)


def test_x_channel_is_the_excitation_exactly():
    num, den = _lead_lag()
    inst = lti(num, den, 4000.0, delay_s=0.3 / 4000.0, noise_rms=0.2)
    assert [c.name for c in inst.channels] == ["x", "y"]
    assert [c.name for c in inst.outputs] == ["x"]
    rng = np.random.default_rng(3)
    u = rng.standard_normal(777) * 1e3
    rec = inst.run({"x": u})
    assert set(rec.data) == {"x", "y"}
    np.testing.assert_array_equal(rec.data["x"], u)
    assert rec.data["y"].shape == u.shape
    assert rec.data["x"] is not u  # a copy: the caller may reuse its buffer
    u[:] = 0.0
    assert np.any(rec.data["x"] != 0.0)


def test_describe_round_trips_through_open_instrument():
    num, den = _lead_lag()
    inst = lti(num, den, 4000.0, delay_s=0.001, noise_rms=0.01, seed=4)
    desc = inst.describe()
    assert desc["kind"] == "sim:lti"
    again = open_instrument({k: desc[k] for k in ("kind", "sample_rate_hz", "numerator",
                                                  "denominator", "delay_s", "noise_rms",
                                                  "seed")})
    u = np.random.default_rng(0).standard_normal(500)
    np.testing.assert_array_equal(again.run({"x": u}).data["y"], inst.run({"x": u}).data["y"])


# -- bad input -------------------------------------------------------------------------------

GOOD = {"kind": "sim:lti", "sample_rate_hz": 1000.0, "numerator": [1.0],
        "denominator": [1.0, 10.0]}


@pytest.mark.parametrize("change,key", [
    ({"denominator": [1.0, -10.0]}, "instrument.denominator"),           # pole at +10
    ({"denominator": [1.0, 0.0, 100.0]}, "instrument.denominator"),      # on the axis
    ({"denominator": [1.0, 0.0]}, "instrument.denominator"),             # integrator
    ({"numerator": [1.0, 2.0, 3.0]}, "instrument.numerator"),            # improper
    ({"numerator": [0.0]}, "instrument.numerator"),
    ({"denominator": [0.0, 0.0]}, "instrument.denominator"),
    ({"numeratr": [1.0]}, "instrument.numeratr"),                        # unknown key
    ({"delay_s": -0.001}, "instrument.delay_s"),
    ({"delay_s": float("nan")}, "instrument.delay_s"),
    ({"sample_rate_hz": 0.0}, "instrument.sample_rate_hz"),
    ({"noise_rms": -1.0}, "instrument.noise_rms"),
    ({"seed": 1.5}, "instrument.seed"),
    ({"numerator": "1"}, "instrument.numerator"),
    ({"numerator": None}, "instrument.numerator"),                       # missing
    ({"denominator": None}, "instrument.denominator"),                   # missing
    ({"sample_rate_hz": None}, "instrument.sample_rate_hz"),             # missing
])
def test_bad_config_names_the_key(change, key):
    cfg = dict(GOOD)
    cfg.update(change)
    cfg = {k: v for k, v in cfg.items() if v is not None}
    with pytest.raises(ConfigError) as info:
        open_instrument(cfg)
    assert key in str(info.value)
    assert isinstance(info.value, ValueError)


def test_good_config_opens():
    inst = open_instrument(GOOD)
    assert isinstance(inst, LTIInstrument)
    assert inst.sample_rate_hz == 1000.0
    # y follows the DC gain 0.1 of 1/(s+10) for a constant input
    y = inst.run({"x": np.ones(3000)}).data["y"]
    assert abs(y[-1] - 0.1) < 1e-12


def test_unknown_kind_lists_the_kinds():
    with pytest.raises(ConfigError) as info:
        open_instrument({**GOOD, "kind": "sim:nonesuch"})
    msg = str(info.value)
    assert "instrument.kind" in msg and "sim:nonesuch" in msg
    assert KINDS and all(k in msg for k in KINDS)
    with pytest.raises(ConfigError, match="instrument.kind"):
        open_instrument({k: v for k, v in GOOD.items() if k != "kind"})
    with pytest.raises(ConfigError, match=r"\[instrument\]"):
        open_instrument([("kind", "sim:lti")])


def test_transfer_function_validates_directly():
    with pytest.raises(ConfigError, match="delay_s"):
        TransferFunction((1.0,), (1.0, 1.0), -1e-3)
    with pytest.raises(ConfigError, match="proper"):
        TransferFunction((1.0, 0.0), (1.0,))
    # leading zeros are trimmed before the degree check
    tf = TransferFunction((0.0, 0.0, 2.0), (0.0, 1.0, 3.0))
    assert tf.numerator == (2.0,) and tf.denominator == (1.0, 3.0)
    with pytest.raises(ConfigError, match="instrument.denominator"):
        LTIInstrument(TransferFunction((1.0,), (1.0, -1.0)), 1000.0)


# -- the modal form ------------------------------------------------------------------------

MODAL = {"kind": "sim:lti", "sample_rate_hz": 20000.0,
         "modes": [{"frequency_hz": 12.0, "damping": 0.003, "gain": 1.0},
                   {"frequency_hz": 260.0, "damping": 0.01, "gain": -0.4,
                    "velocity_gain": 0.1},
                   {"frequency_hz": 3400.0, "damping": 0.03, "gain": 0.2}],
         "lags": [{"corner_hz": 0.5, "gain": 0.3}], "direct": 0.01, "delay_s": 1.3e-4}


def test_modal_form_simulates_its_state_space_exactly():
    """The modal form against scipy: the same block-diagonal state space discretised by
    ``cont2discrete`` (ZOH) and run by ``dlsim``, with the delay on a grid 10 times finer
    (1.3e-4 s = 2.6 samples at 20 kHz: whole fine samples); and its frequency response
    against the continuous formula within the ZOH's own error at low frequency."""
    inst = open_instrument(MODAL)
    a, b, c, d = inst.tf.state_space()
    rng = np.random.default_rng(3)
    u = rng.standard_normal(400)
    y = np.concatenate([inst.run({"x": u[:150]}).data["y"], inst.run({"x": u[150:]}).data["y"]])
    m = 10
    ad, bd, cd, dd, _ = signal.cont2discrete((a, b[:, None], c[None, :], np.array([[d]])),
                                             1 / (m * 20000.0), method="zoh")
    fine = np.concatenate((np.zeros(26), np.repeat(u, m)))[:400 * m]
    _, yf, _ = signal.dlsim((ad, bd, cd, dd, 1 / (m * 20000.0)), fine)
    np.testing.assert_allclose(y, yf[::m, 0], rtol=0, atol=1e-9 * np.max(np.abs(y)))
    # against the continuous formula: the hold lags half a sample, and its error beyond
    # that grows as (f / fs)^2 (measured 1.6 (f / fs)^2 at 260 Hz, 6e-7 at 12 Hz)
    f = np.array([1.0, 12.0, 100.0, 260.0])
    ratio = inst.model.freqresp(f) / inst.tf.freqresp(f) * np.exp(1j * np.pi * f / 20000.0)
    assert np.all(np.abs(ratio - 1) < 3 * (f / 20000.0) ** 2 + 1e-6)


def test_modal_form_equals_its_polynomial_form():
    """Same system as one ratio of polynomials (scipy's ss2tf): the two discretisations
    agree to 1e-10 relative over the band."""
    sys_m = open_instrument({k: v for k, v in MODAL.items() if k != "delay_s"})
    a, b, c, d = sys_m.tf.state_space()
    num, den = signal.ss2tf(a, b[:, None], c[None, :], np.array([[d]]))
    sys_p = lti(num[0], den, 20000.0)
    f = np.geomspace(0.2, 7000, 40)
    np.testing.assert_allclose(sys_m.model.freqresp(f), sys_p.model.freqresp(f), rtol=1e-10)


@pytest.mark.parametrize("change, message", [
    ({"modes": []}, "instrument.modes = []: must be a list of tables"),
    ({"modes": [{"frequency_hz": 10.0, "damping": 1.5}]},
     "instrument.modes[0].damping = 1.5: must be a number > 0 and < 1"),
    ({"modes": [{"frequency_hz": 10.0, "damping": 0.1, "q": 3}]},
     "instrument.modes[0].q: unknown key"),
    ({"numerator": [1.0]}, "give either modes (with lags, direct) or numerator"),
    ({"lags": 3}, "instrument.lags = 3: must be a list of tables"),
    ({"lags": [{"corner_hz": -1.0, "gain": 1.0}]}, "instrument.lags[0].corner_hz = -1.0"),
])
def test_modal_form_refuses_bad_keys(change, message):
    with pytest.raises(ConfigError) as info:
        open_instrument({**MODAL, **change})
    assert message in str(info.value)
