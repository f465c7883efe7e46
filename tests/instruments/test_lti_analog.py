"""``sim:lti`` with ``measurement = "analog"``: the device as an analog analyser measures it.

Truths: ``scipy.signal.freqs`` (the continuous ``H(jw)``, times ``exp(-jw delay)``) for the
analog measurement, ``scipy.signal.cont2discrete(..., "zoh")`` + ``freqz`` for the default
(sampled) one; scipy's ``cont2discrete(..., "foh")``, ``firwin`` and ``kaiser_beta`` for the
numpy routines of the chain; an explicit multirate simulation built from scipy (``lfilter``
of the zero-stuffed input, ``dlsim`` of scipy's first-order-hold system at ``M fs``,
``lfilter`` and every ``M``-th sample) for the lifted single-rate recursion; the configured
delay for a rational fit of a measured sweep.

Stated accuracy (module docstring of :mod:`sinelab.instruments.lti`), up to 0.4 fs:
``|H_measured / H(jw) - 1| <= (pi f / (M fs))^2 / 3 * (1 + rho) + 5e-5``; the sweeps add
the engine's own error (noise-free, settled to 1e-6: below 1e-5 relative).
"""

from __future__ import annotations

import math
import subprocess
import sys
import tomllib

import numpy as np
import pytest
from scipy import signal

from sinelab.data import shipped_path
from sinelab.data.errors import ConfigError
from sinelab.data.store import read_sweep
from sinelab.instruments import open_instrument
from sinelab.instruments import signal_np as sn
from sinelab.instruments.lti import (ANALOG_ATTENUATION_DB, ANALOG_HALF_WIDTH, ANALOG_LATENCY,
                                     ANALOG_OVERSAMPLING, AnalogChain)
from sinelab.instruments.models import TransferFunction
from sinelab.sweep.config import config_from_table, load_config
from sinelab.sweep.measure import run_config

FS = 50_000.0
WC = 2 * math.pi * 1000.0
LOWPASS = ([WC], [1.0, WC])                                  # 1 kHz first order
WN = 2 * math.pi * 2000.0
RESONANCE = ([WN * WN], [1.0, 2 * 0.01 * WN, WN * WN])      # 2 kHz, zeta = 0.01
LEAD_LAG = ([2.0, 2.0 * 2 * math.pi * 300.0], [1.0, 2 * math.pi * 4000.0])   # feedthrough
#: a delay of 1.865 samples: whole samples, whole fast samples and a fraction of one
DELAY = 37.3e-6
#: the engine's error on a noise-free sweep settled to 1e-6 (relative)
ENGINE = 1e-5


def bound(f, m=ANALOG_OVERSAMPLING, rho=1.0, fs=FS):
    """The stated accuracy of the analog measurement, relative."""
    return (math.pi * np.asarray(f) / (m * fs)) ** 2 / 3.0 * (1.0 + rho) + 5e-5


def rho(num, den, f, m=ANALOG_OVERSAMPLING, fs=FS):
    """The stated bound's rho: the largest |H| from M fs - f up (the hold's images at
    n M fs -+ f, n = 1..4), relative to |H(f)|."""
    f = np.atleast_1d(np.asarray(f, dtype=float))
    img = np.concatenate([n * m * fs + s * f for n in range(1, 5) for s in (-1, 1)])
    h_img = np.abs(signal.freqs(num, den, worN=2 * np.pi * img)[1]).reshape(8, f.size)
    return np.max(h_img, axis=0) / np.abs(signal.freqs(num, den, worN=2 * np.pi * f)[1])


def truth(num, den, f, delay=0.0):
    return signal.freqs(num, den, worN=2 * np.pi * f)[1] * np.exp(-2j * np.pi * f * delay)


def zoh_truth(num, den, f, fs=FS, delay_samples=0):
    bd, ad, _ = signal.cont2discrete((num, den), 1.0 / fs, method="zoh")
    w = 2 * np.pi * f / fs
    return signal.freqz(np.ravel(bd), ad, worN=w)[1] * np.exp(-1j * w * delay_samples)


def instrument(num, den, fs=FS, **extra):
    return open_instrument({"kind": "sim:lti", "sample_rate_hz": fs, "numerator": list(num),
                            "denominator": list(den), **extra})


# -- the numpy routines against scipy -------------------------------------------------------

@pytest.mark.parametrize("system", [LOWPASS, RESONANCE, LEAD_LAG])
def test_foh_discretisation_matches_scipy(system):
    num, den = system
    dt = 1.0 / (16 * FS)
    a, b, c, d = signal.tf2ss(num, den)
    ref = signal.cont2discrete((a, b, c, d), dt, method="foh")
    got = sn.cont2discrete_foh(a, b[:, 0], c[0], float(d[0, 0]), dt)
    np.testing.assert_allclose(got[0], ref[0], rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(got[1], ref[1][:, 0], rtol=1e-10, atol=1e-18)
    np.testing.assert_allclose(got[3], ref[3][0, 0], rtol=1e-12, atol=1e-15)


def test_the_filters_are_scipys_kaiser_windowed_sinc():
    """The interpolator is firwin's Kaiser low-pass at fs/2 (gain M); the decimator the
    same delayed by M - 1 fast samples (gain 1) when the delay has no fraction."""
    m = 16
    chain = AnalogChain(TransferFunction(*LOWPASS), FS, m)
    beta = signal.kaiser_beta(ANALOG_ATTENUATION_DB)
    assert sn.kaiser_beta(ANALOG_ATTENUATION_DB) == pytest.approx(beta, rel=1e-15)
    n = 2 * ANALOG_HALF_WIDTH * m + 1
    ref = signal.firwin(n, 1.0 / m, window=("kaiser", beta), scale=False)
    np.testing.assert_allclose(chain.interpolator[:n], m * ref, rtol=1e-12, atol=1e-15)
    assert np.all(chain.interpolator[n:] == 0)
    np.testing.assert_allclose(chain.decimator[m - 1:m - 1 + n], ref, rtol=1e-12, atol=1e-15)
    # the interpolator passes through the samples: zero at every other multiple of M
    assert np.all(np.abs(chain.interpolator[::m][np.arange(2 * ANALOG_HALF_WIDTH + 1)
                                                != ANALOG_HALF_WIDTH]) < 1e-16)


def test_the_filters_are_flat_to_0p4_fs_and_stop_from_0p6_fs():
    chain = AnalogChain(TransferFunction(*LOWPASS), FS, 16)
    f_pass = np.linspace(0.0, 0.4 * FS, 400)
    f_stop = np.linspace(0.6 * FS, 8 * FS, 2000)
    for taps, gain in ((chain.interpolator, 16.0), (chain.decimator, 1.0)):
        _, hp = signal.freqz(taps / gain, worN=f_pass, fs=16 * FS)
        _, hs = signal.freqz(taps / gain, worN=f_stop, fs=16 * FS)
        assert np.max(np.abs(np.abs(hp) - 1)) < 1.3e-5
        assert 20 * np.log10(np.max(np.abs(hs))) < -97.0


# -- the lifted recursion against the explicit multirate chain ------------------------------

def multirate(num, den, delay, m, u, chain):
    """The chain at M fs, from scipy: interpolate, delay, scipy's FOH system, filter,
    keep the last fast sample of each group; x as played, ANALOG_LATENCY late."""
    s = np.zeros(u.size * m)
    s[::m] = u
    v = signal.lfilter(chain.interpolator, [1.0], s)
    d = chain.delay_samples * m + chain.delay_rest
    v = np.concatenate((np.zeros(d), v))[:v.size]
    a, b, c, dd = signal.tf2ss(num, den)
    sysd = signal.cont2discrete((a, b, c, dd), 1.0 / (m * FS), method="foh")
    _, w, _ = signal.dlsim(sysd, v)
    z = signal.lfilter(chain.decimator, [1.0], w[:, 0])
    x = np.concatenate((np.zeros(ANALOG_LATENCY), u))[:u.size]
    return x, z[m - 1::m]


@pytest.mark.parametrize("system,delay", [(LOWPASS, 0.0), (RESONANCE, DELAY),
                                          (LEAD_LAG, 3e-4 + 0.41e-6)])
def test_lifted_recursion_is_the_multirate_chain(system, delay):
    num, den = system
    m = 8
    rng = np.random.default_rng(3)
    u = rng.standard_normal(1500)
    inst = instrument(num, den, measurement="analog", oversampling=m, delay_s=delay)
    rec = inst.run({"x": u})
    x_ref, y_ref = multirate(num, den, delay, m, u, inst.chain)
    assert np.array_equal(rec.data["x"], x_ref)
    scale = np.max(np.abs(y_ref))
    assert np.max(np.abs(rec.data["y"] - y_ref)) < 1e-11 * scale


def test_blocks_continue_exactly_and_reset_restarts():
    inst = instrument(*RESONANCE, measurement="analog", delay_s=DELAY)
    u = np.random.default_rng(1).standard_normal(5000)
    whole = inst.run({"x": u})
    inst.reset()
    parts = [inst.run({"x": u[a:b]}) for a, b in ((0, 1), (1, 40), (40, 777), (777, 5000))]
    for ch in ("x", "y"):
        assert np.array_equal(np.concatenate([p.data[ch] for p in parts]), whole.data[ch])


def test_sinusoid_steady_state_is_h_of_jw_within_the_stated_bound():
    """Time domain, no engine: the fundamental of y over x at 0.02 .. 0.4 fs, for the
    low-pass and the resonance (rho small) and the lead-lag (flat at high frequency: rho
    near 1), with a fractional delay."""
    k = np.arange(40_000)
    for num, den in (LOWPASS, RESONANCE, LEAD_LAG):
        inst = instrument(num, den, measurement="analog", delay_s=DELAY)
        for f in (1000.0, 5000.0, 10_000.0, 20_000.0):
            inst.reset()
            rec = inst.run({"x": np.sin(2 * np.pi * f / FS * k)})
            keep = slice(20_000, None)             # the resonance decays in 16 ms
            e = np.exp(-2j * np.pi * f / FS * k[keep])
            h = (rec.data["y"][keep] @ e) / (rec.data["x"][keep] @ e)
            err = abs(h / truth(num, den, f, DELAY) - 1)
            assert err < bound(f, rho=rho(num, den, f)[0]), (num, f, err)
            # and the chain's own prediction of it
            assert abs(h / inst.chain.freqresp(f) - 1) < 1e-8


def test_modal_form_is_measured_as_h_of_jw():
    """``modes``/``lags``/``direct`` (the block-diagonal state space): the fundamental at
    five frequencies against the modal sum written out (rho from the feedthrough: 1)."""
    modes = [{"frequency_hz": 800.0, "damping": 0.02, "gain": 1.0},
             {"frequency_hz": 6000.0, "damping": 0.05, "gain": -0.3, "velocity_gain": 0.1}]
    inst = open_instrument({"kind": "sim:lti", "sample_rate_hz": FS, "modes": modes,
                            "lags": [{"corner_hz": 3000.0, "gain": 0.2}], "direct": 0.05,
                            "delay_s": DELAY, "measurement": "analog"})

    def h(f):
        s = 2j * np.pi * f
        out = 0.05 + 0.2 * (2 * np.pi * 3000.0) / (s + 2 * np.pi * 3000.0)
        for m in modes:
            w = 2 * np.pi * m["frequency_hz"]
            out += ((m["gain"] * w * w + m.get("velocity_gain", 0.0) * w * s)
                    / (s * s + 2 * m["damping"] * w * s + w * w))
        return out * np.exp(-s * DELAY)

    k = np.arange(30_000)
    for f in (200.0, 800.0, 3000.0, 6000.0, 18_000.0):
        inst.reset()
        rec = inst.run({"x": np.cos(2 * np.pi * f / FS * k)})
        keep = slice(15_000, None)
        e = np.exp(-2j * np.pi * f / FS * k[keep])
        got = (rec.data["y"][keep] @ e) / (rec.data["x"][keep] @ e)
        assert abs(got / h(f) - 1) < bound(f, rho=1.0), f


# -- sweeps through the engine --------------------------------------------------------------

def sweep(tmp_path, num, den, list_hz, fs=FS, delay=0.0, **instrument_keys):
    table = {
        "name": "analog" if instrument_keys else "sampled",
        "instrument": {"kind": "sim:lti", "sample_rate_hz": fs, "numerator": list(num),
                       "denominator": list(den), "delay_s": delay, **instrument_keys},
        "excitation": {"channel": "x", "amplitude": 1.0},
        "frequencies": {"list_hz": list(list_hz)},
        "settling": {"mode": "adaptive", "tolerance": 1e-6, "max_s": 2.0},
        "integration": {"periods": 10, "harmonics": 1},
        "responses": {"H": "y/x"},
    }
    out = tmp_path / f"{table['name']}-{len(list(tmp_path.iterdir()))}.h5"
    run_config(config_from_table(table), out)
    ds = read_sweep(out)
    assert np.all(ds.diagnostics["settled"])
    sweep.channels = {c: np.asarray(ds.channels[c].fundamental) for c in ("x", "y")}
    return np.asarray(ds.frequency_hz), np.asarray(ds.responses["H"].value)


LIST_HZ = np.concatenate((np.geomspace(100.0, 20_000.0, 15), [10_000.0]))
LIST_HZ = np.unique(LIST_HZ)


def test_lowpass_sweep_analog_is_h_and_sampled_is_the_zoh_system(tmp_path):
    """The issue's case: a 1 kHz low-pass sampled at 50 kHz. The default measures the ZOH
    system (+0.58 dB, -36.8 deg from H(jw) at 10 kHz = 0.2 fs); the analog option
    measures H(jw) to the stated bound up to 0.4 fs."""
    f, h_s = sweep(tmp_path, *LOWPASS, LIST_HZ)
    x_s = sweep.channels["x"]
    f_a, h_a = sweep(tmp_path, *LOWPASS, LIST_HZ, measurement="analog")
    assert np.array_equal(f, f_a) and f.max() <= 0.4 * FS
    h_true = truth(*LOWPASS, f)
    # the engine takes the record lag out: the phasors are against the excitation, x is
    # the excitation's (as in the sampled measurement) and y is x H(jw)
    x_a, y_a = sweep.channels["x"], sweep.channels["y"]
    assert np.max(np.abs(x_a / x_s - 1)) < 1e-9
    assert np.all(np.abs(y_a / (x_s * h_true) - 1) < bound(f, rho=rho(*LOWPASS, f)) + ENGINE)
    # default: the sampled-data system, to the engine's accuracy
    assert np.max(np.abs(h_s / zoh_truth(*LOWPASS, f) - 1)) < ENGINE
    # analog: H(jw)
    err = np.abs(h_a / h_true - 1)
    assert np.all(err < bound(f, rho=rho(*LOWPASS, f)) + ENGINE), err
    # the difference at 10 kHz, reproduced for the default and gone for the analog option
    i = int(np.flatnonzero(f == 10_000.0)[0])
    r_s, r_a = h_s[i] / h_true[i], h_a[i] / h_true[i]
    assert 20 * np.log10(abs(r_s)) == pytest.approx(0.5787, abs=2e-4)
    assert np.degrees(np.angle(r_s)) == pytest.approx(-36.774, abs=2e-3)
    assert abs(20 * np.log10(abs(r_a))) < 1e-3 and abs(np.degrees(np.angle(r_a))) < 1e-3


def test_resonance_and_fractional_delay_sweep_is_h_of_jw(tmp_path):
    """A lightly damped 2 kHz resonance with a delay of 1.865 samples."""
    list_hz = np.unique(np.concatenate((np.geomspace(200.0, 20_000.0, 14),
                                        [1900.0, 1980.0, 2000.0, 2020.0, 2100.0])))
    f, h = sweep(tmp_path, *RESONANCE, list_hz, delay=DELAY, measurement="analog")
    err = np.abs(h / truth(*RESONANCE, f, DELAY) - 1)
    assert np.all(err < bound(f, rho=rho(*RESONANCE, f)) + ENGINE), err
    # the sampled measurement misses the same truth by degrees (the half sample alone
    # is 7 deg at 4 kHz)
    f_s, h_s = sweep(tmp_path, *RESONANCE, list_hz, delay=DELAY)
    assert np.max(np.abs(np.angle(h_s / truth(*RESONANCE, f_s, DELAY), deg=True))) > 30


def test_pure_delay_is_exact(tmp_path):
    """A pure delay (numerator = denominator = 1) of 3.3 samples: exp(-jw delay) to the
    filters' flatness."""
    delay = 3.3 / FS
    f, h = sweep(tmp_path, [1.0], [1.0], np.geomspace(100.0, 20_000.0, 8), delay=delay,
                 measurement="analog")
    assert np.max(np.abs(h / np.exp(-2j * np.pi * f * delay) - 1)) < 5e-5 + ENGINE


def test_oversampling_sets_the_hold_error(tmp_path):
    """With M = 4 the hold's droop is visible at 0.4 fs, (pi f / (M fs))^2 / 3 within 5 %
    and within its bound; M = 64 is 256 times closer (1/M^2)."""
    f = np.array([5_000.0, 20_000.0])
    errs = {}
    for m in (4, 64):
        inst = instrument(*LOWPASS, measurement="analog", oversampling=m)
        errs[m] = np.abs(inst.chain.freqresp(f) / truth(*LOWPASS, f) - 1)
        assert np.all(errs[m] < bound(f, m=m, rho=rho(*LOWPASS, f, m=m)))
    droop = (math.pi * 0.4 / 4) ** 2 / 3
    assert errs[4][1] == pytest.approx(droop, rel=0.05)
    # 1/M^2, up to the filters' own 2.2e-5 at 0.4 fs
    assert errs[64][1] == pytest.approx(droop / 256, abs=3e-5)


def test_rational_fit_of_resonance_analog_finds_the_configured_delay(tmp_path):
    """The shipped resonance-analog.toml (resonance.toml, measured as H(jw)): an s-domain
    fit of orders 0/2 with the delay fitted finds 300 us and the configured poles; the
    same sweep measured sampled finds 350 us (the hold's half sample of 50 us)."""
    from sinelab.identify.fit.rational import fit_rational_dataset

    cfg = load_config(shipped_path("examples/resonance-analog.toml"))
    assert cfg.instrument["measurement"] == "analog"
    base = tomllib.loads(shipped_path("examples/resonance.toml").read_text())
    assert {k: v for k, v in cfg.instrument.items() if k != "measurement"} == base["instrument"]
    num, den = base["instrument"]["numerator"], base["instrument"]["denominator"]
    poles = np.sort_complex(np.roots(den))
    fits = {}
    for name, c in (("analog", cfg), ("sampled", config_from_table(base))):
        run_config(c, tmp_path / f"{name}.h5")
        ds = read_sweep(tmp_path / f"{name}.h5")
        fits[name] = fit_rational_dataset(ds, "H", num_order=0, den_order=2, fit_delay=True)
    fit = fits["analog"]
    assert fit.delay_s == pytest.approx(300e-6, abs=0.01e-6)
    np.testing.assert_allclose(np.sort_complex(fit.poles), poles, rtol=1e-5)
    assert fit.gain == pytest.approx(num[0], rel=1e-5)
    assert fits["sampled"].delay_s == pytest.approx(350e-6, abs=0.1e-6)


# -- noise, provenance, defaults ----------------------------------------------------------

def test_noise_is_added_to_the_recorded_response():
    """noise_rms is the ADC's: y minus the noise-free y has that RMS (chi-square, 5 sigma)."""
    u = np.sin(2 * np.pi * 0.05 * np.arange(20_000))
    clean = instrument(*LOWPASS, measurement="analog").run({"x": u}).data["y"]
    noisy = instrument(*LOWPASS, measurement="analog", noise_rms=1e-3, seed=4).run(
        {"x": u}).data["y"]
    n = u.size
    ratio = np.sum((noisy - clean) ** 2) / (n * 1e-6)
    assert abs(ratio - 1) < 5 * math.sqrt(2 / n)


def test_describe_and_record_delay():
    a = instrument(*LOWPASS, measurement="analog", oversampling=32)
    d = a.describe()
    assert (d["measurement"], d["oversampling"], d["record_delay_samples"]) == (
        "analog", 32, ANALOG_LATENCY)
    assert a.record_delay_samples == ANALOG_LATENCY
    s = instrument(*LOWPASS)
    assert s.record_delay_samples == 0 and s.chain is None
    assert "measurement" not in s.describe()
    assert s.describe()["discretisation"].startswith("exact zero-order hold")
    assert s.describe() == instrument(*LOWPASS, measurement="sampled").describe()


def test_the_default_runs_the_zoh_model_unchanged():
    """measurement = "sampled" (given or not) records x as played and y of the ZOH model,
    sample for sample (scipy's dlsim of cont2discrete zoh)."""
    u = np.random.default_rng(2).standard_normal(2000)
    ad, bd, cd, dd, _ = signal.cont2discrete(signal.tf2ss(*LOWPASS), 1 / FS, method="zoh")
    _, y_ref, _ = signal.dlsim((ad, bd, cd, dd, 1 / FS), u)
    for extra in ({}, {"measurement": "sampled"}):
        rec = instrument(*LOWPASS, **extra).run({"x": u})
        assert np.array_equal(rec.data["x"], u)
        np.testing.assert_allclose(rec.data["y"], y_ref[:, 0], rtol=1e-10, atol=1e-13)


def test_opening_an_analog_instrument_stays_clear_of_scipy():
    """Building the chain (filters, FOH, lifting) uses numpy only, as the sampled model
    does (running any numba kernel loads scipy.linalg through numba itself)."""
    code = ("import sys\nfrom sinelab.instruments import open_instrument\n"
            "open_instrument({'kind': 'sim:lti', 'sample_rate_hz': 1000.0, 'numerator': [1.0],"
            " 'denominator': [1.0, 1.0], 'delay_s': 0.0123, 'measurement': 'analog'})\n"
            "print(any(m in sys.modules for m in ('scipy.signal', 'scipy.linalg')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


# -- config validation ----------------------------------------------------------------------

@pytest.mark.parametrize("extra,message", [
    ({"measurement": "Analog"},
     "instrument.measurement = 'Analog': must be 'sampled' (the zero-order-hold "
     "sampled-data system) or 'analog' (H(jw), as an analog analyser measures it)"),
    ({"measurement": True}, "instrument.measurement = True: must be 'sampled'"),
    ({"measurement": "continuous"}, "instrument.measurement = 'continuous': must be"),
    ({"measurement": "analog", "oversampling": 3},
     "instrument.oversampling = 3: must be an integer >= 4 and <= 256"),
    ({"measurement": "analog", "oversampling": 300},
     "instrument.oversampling = 300: must be an integer >= 4 and <= 256"),
    ({"measurement": "analog", "oversampling": 16.5},
     "instrument.oversampling = 16.5: must be an integer >= 4 and <= 256"),
    ({"measurement": "analog", "oversampling": "16"},
     "instrument.oversampling = '16': must be an integer"),
    ({"oversampling": 16},
     "instrument.oversampling = 16: only with measurement = 'analog' (measurement is "
     "'sampled')"),
    ({"measurement": "analog", "oversample": 16}, "instrument.oversample: unknown key"),
])
def test_bad_values_are_one_line_config_errors(extra, message):
    with pytest.raises(ConfigError) as info:
        instrument(*LOWPASS, **extra)
    text = str(info.value)
    assert text.startswith(message) and "\n" not in text


def test_python_callers_get_the_same_errors():
    from sinelab.instruments.lti import LTIInstrument

    with pytest.raises(ConfigError, match=r"^instrument.measurement = 'hold': must be one of"):
        LTIInstrument(TransferFunction(*LOWPASS), FS, measurement="hold")
    with pytest.raises(ConfigError, match=r"^instrument.oversampling = 2: must be an integer"):
        LTIInstrument(TransferFunction(*LOWPASS), FS, measurement="analog", oversampling=2)


def test_a_sweep_config_with_a_bad_measurement_is_refused_before_measuring(tmp_path):
    table = tomllib.loads(shipped_path("examples/resonance-analog.toml").read_text())
    table["instrument"]["measurement"] = "analogue"
    with pytest.raises(ConfigError, match=r"^instrument.measurement = 'analogue': must be"):
        run_config(config_from_table(table), tmp_path / "bad.h5")
    assert list(tmp_path.iterdir()) == []
