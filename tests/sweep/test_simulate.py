"""Time-domain scenarios (``sweep simulate``): sine, shock, black dot, and their configs.

The time-series file, its plot and the CLI are in test_simulate_files.py.

Truths, none taken from the simulator's own discretisation:

* the continuous model of the drive (``CDDriveModel``: ``P``, ``C_nom``, eqs. (1)-(2)), as
  ``PS = -P/(1 + P C_nom)`` at 40 Hz, as the response to a pulse through the FFT, and as
  its dominant closed-loop pole found by Newton's method on ``1 + P(s) C_nom(s) = 0`` with
  the exact delay (the design notes: about -7.6e3 +- 1.1e4 j rad/s for alpha = 0);
* linearity of the alpha = 0 loop (doubling the force doubles e) and causality;
* the definitions of the scenarios (the excitation formulas, e reading 0 in the window)
  and of the instrument's alarm (track loss when |e| > e_max);
* configs refused with a one-line error naming the key and the value.
"""

from __future__ import annotations

import math
import tomllib

import numpy as np
import pytest

from sinelab.data import shipped_path
from sinelab.data.errors import ConfigError
from sinelab.data.timeseries import (TimeSeries)
from sinelab.instruments import open_instrument
from sinelab.instruments.cddrive import CDDriveModel, load_parameters
from sinelab.sweep.simulate import (BlackDot, Shock, Sine, load_simulation_config,
                                    parse_simulation_config, run_scenario, simulate,
                                    simulation_config_from_table)

FS = 90_000.0
E_MAX = 4e-7
#: the paper's reconstruction: alpha = 0 dominant closed-loop poles (design notes)
PAPER_POLE = complex(-7.6e3, 1.1e4)


def cd(alpha: float = 0.0, **extra) -> dict:
    return {"kind": "sim:cd-drive", "alpha": alpha, **extra}


def run(instrument: dict, **scenario) -> TimeSeries:
    return simulate(simulation_config_from_table(
        {"name": "t", "instrument": instrument, "scenario": scenario}))


def model(alpha: float = 0.0) -> CDDriveModel:
    values = {k: v["value"] for k, v in load_parameters().items()}
    values["alpha"] = alpha
    return CDDriveModel(values)


def process_sensitivity(frequency_hz):
    """PS = -P/(1 + P C_nom) of the continuous model (alpha = 0), m/N."""
    m = model()
    p, c = m.plant().freqresp(frequency_hz), m.c_nom().freqresp(frequency_hz)
    return -p / (1 + p * c)


def sine_phasor(t, x, frequency_hz):
    """Least-squares fit x = a sin + b cos + d over the record; the phasor a + j b."""
    w = 2 * np.pi * frequency_hz * t
    a, b, _ = np.linalg.lstsq(np.column_stack([np.sin(w), np.cos(w), np.ones_like(t)]), x,
                              rcond=None)[0]
    return complex(a, b)


# --------------------------------------------------------------------------------------
# sine
# --------------------------------------------------------------------------------------

def test_sine_excitation_is_the_formula_with_phase_zero_at_t0():
    ts = run(cd(), kind="sine", amplitude=2e-3, frequency_hz=40.0, duration_s=0.01,
             settle_s=0.1, record=["i"])
    t = np.arange(900) / FS
    np.testing.assert_array_equal(ts.time_s, t)
    np.testing.assert_allclose(ts.channels["i"], 2e-3 * np.sin(2 * np.pi * 40.0 * t),
                               rtol=0, atol=1e-15)
    assert ts.metadata["settle_s"] == pytest.approx(0.1, abs=0.5 / FS)


def test_sine_ramp_is_a_raised_cosine_from_the_start_of_the_simulation():
    sc = Sine(amplitude=1.0, frequency_hz=100.0, duration_s=0.1, settle_s=0.02, ramp_s=0.01)
    t = np.array([-0.02, -0.015, -0.01, 0.0])
    x = sc.excitation(t)
    sin = np.sin(2 * np.pi * 100.0 * t)
    np.testing.assert_allclose(x, [0.0, 0.5 * sin[1], sin[2], sin[3]], atol=1e-15)


def test_sine_steady_amplitude_of_e_is_ps_times_the_force_at_alpha_0():
    amplitude, f = 3e-3, 40.0
    ts = run(cd(0.0), kind="sine", amplitude=amplitude, frequency_hz=f, duration_s=0.2,
             settle_s=0.5)
    assert not any(v.any() for v in ts.flags.values())
    e = sine_phasor(ts.time_s, ts.channels["e"], f)
    expected = process_sensitivity(f) * amplitude
    assert abs(e) == pytest.approx(abs(expected), rel=5e-3)
    assert math.degrees(abs(np.angle(e / expected))) < 0.5
    # the record is steady: the last period repeats the first to 1e-4 of the amplitude
    per = int(FS / f)
    np.testing.assert_allclose(ts.channels["e"][-per:], ts.channels["e"][:per], rtol=0,
                               atol=1e-4 * abs(expected))


def test_sine_on_any_instrument_sim_lti():
    a, f = 628.3185307179587, 50.0
    ts = run({"kind": "sim:lti", "sample_rate_hz": 8000.0, "numerator": [a],
              "denominator": [1.0, a]}, kind="sine", amplitude=1.5, frequency_hz=f,
             duration_s=0.2, settle_s=0.1)
    assert ts.metadata["channel"] == "x" and list(ts.channels) == ["x", "y"]
    assert ts.flags == {} and ts.units == {"x": "V", "y": "V"}
    expected = 1.5 * a / (2j * np.pi * f + a)  # continuous; the hold costs < 1e-3 here
    y = sine_phasor(ts.time_s, ts.channels["y"], f)
    assert abs(y) == pytest.approx(abs(expected), rel=1e-3)


# --------------------------------------------------------------------------------------
# shock
# --------------------------------------------------------------------------------------

SHOCK = dict(kind="shock", amplitude=5e-3, width_s=1e-3, start_s=2e-3, duration_s=0.03)


def test_shock_is_a_half_sine_pulse():
    ts = run(cd(), **SHOCK, record=["i"])
    t = ts.time_s
    on = (t >= 2e-3) & (t <= 3e-3)
    expected = np.where(on, 5e-3 * np.sin(np.pi * (t - 2e-3) / 1e-3), 0.0)
    np.testing.assert_allclose(ts.channels["i"], expected, rtol=0, atol=1e-15)
    assert ts.channels["i"].max() == pytest.approx(5e-3, rel=1e-3)


def test_shock_response_is_linear_and_causal_at_alpha_0():
    one = run(cd(0.0), **SHOCK)
    two = run(cd(0.0), **dict(SHOCK, amplitude=2 * SHOCK["amplitude"]))
    e1, e2 = one.channels["e"], two.channels["e"]
    before = one.time_s < SHOCK["start_s"]
    assert np.all(e1[before] == 0.0) and np.all(e2[before] == 0.0)
    np.testing.assert_allclose(e2, 2 * e1, rtol=1e-12, atol=0)
    assert np.max(np.abs(e1[~before])) > 1e-8


def test_shock_response_is_the_continuous_ps_applied_to_the_pulse():
    ts = run(cd(0.0), **SHOCK)
    i, e = ts.channels["i"], ts.channels["e"]
    n = 1 << 18  # zero padding: the response has died out long before the wrap
    f = np.fft.rfftfreq(n, 1 / FS)
    predicted = np.fft.irfft(np.fft.rfft(i, n) * process_sensitivity(f), n)[:len(e)]
    peak = np.max(np.abs(e))
    assert np.max(np.abs(e - predicted)) < 1e-3 * peak
    assert np.max(np.abs(e[-90:])) < 1e-6 * peak  # recovered by the end (30 ms)


# --------------------------------------------------------------------------------------
# black dot
# --------------------------------------------------------------------------------------

DOT = dict(start_s=5e-3, duration_s=0.02, settle_s=0.5, amplitude=1e-3, frequency_hz=40.0)


def dominant_pole() -> complex:
    """The alpha = 0 closed-loop pole near the paper's, by Newton on 1 + P C_nom = 0."""
    m = model()
    p, c = m.plant(), m.c_nom()

    def g(s):
        return 1 + (np.polyval(p.numerator, s) / np.polyval(p.denominator, s)
                    * np.exp(-s * p.delay_s) * np.polyval(c.numerator, s)
                    / np.polyval(c.denominator, s))

    s = PAPER_POLE
    for _ in range(50):
        h = 1e-4 * abs(s)
        s = s - g(s) * 2 * h / (g(s + h) - g(s - h))
    assert abs(g(s)) < 1e-9
    return s


def prony(y: np.ndarray, order: int):
    """Modes z_j and amplitudes c_j of a free response y[k] = sum_j c_j z_j^k."""
    n = len(y)
    a = np.linalg.lstsq(np.column_stack([y[order - j - 1:n - j - 1] for j in range(order)]),
                        -y[order:], rcond=None)[0]
    z = np.roots(np.r_[1.0, a])
    c = np.linalg.lstsq(np.vander(z, n, increasing=True).T, y.astype(complex), rcond=None)[0]
    return z, c


@pytest.fixture(scope="module")
def black_dot_linear():
    dot = run(cd(0.0), kind="black-dot", **DOT)
    ref = run(cd(0.0), kind="sine", **{k: v for k, v in DOT.items() if k != "start_s"})
    return dot, ref


def test_black_dot_e_reads_zero_exactly_during_the_defect(black_dot_linear):
    dot, ref = black_dot_linear
    t, e = dot.time_s, dot.channels["e"]
    window = (t >= 5e-3) & (t < 5e-3 + 6e-4)
    assert window.sum() == 54  # 0.6 ms at 90 kHz
    assert np.all(e[window] == 0.0)
    assert np.all(dot.channels["phi_in"][window] == 0.0)
    k0, k1 = np.flatnonzero(window)[[0, -1]]
    assert e[k0 - 1] != 0 and e[k1 + 1] != 0
    # causal: identical to the undisturbed run before the defect
    np.testing.assert_array_equal(e[:k0], ref.channels["e"][:k0])
    # the lens (y) keeps moving while e reads 0: the drive does not see it
    assert np.max(np.abs(dot.channels["y"][window] - ref.channels["y"][window])) > 1e-8


def test_black_dot_recovers_with_the_dominant_closed_loop_poles(black_dot_linear):
    dot, ref = black_dot_linear
    t = dot.time_s
    end = 5e-3 + 6e-4
    de = dot.channels["e"] - ref.channels["e"]  # the defect's own response (linear loop)
    after = t >= end
    peak = np.max(np.abs(de[after]))
    assert peak > 1e-8
    # back below 1 % of its peak within 2 ms, below 0.1 % within 5 ms
    assert np.max(np.abs(de[t >= end + 2e-3])) < 1e-2 * peak
    assert np.max(np.abs(de[t >= end + 5e-3])) < 1e-3 * peak
    # after the defect the difference is a free response of the closed loop: its
    # strongest oscillating mode is the dominant pole pair of the continuous model
    k = np.flatnonzero(after)[0] + 3  # skip the delay lines' dead-beat samples
    y = de[k:k + 400] / peak
    z, c = prony(y, 10)
    s = np.log(z.astype(complex)) * FS
    weight = np.abs(c) ** 2 * np.array([np.sum(np.abs(zz) ** (2 * np.arange(len(y)))) for zz in z])
    oscillating = np.abs(s.imag) > 100
    s_dom = s[oscillating][np.argmax(weight[oscillating])]
    s_dom = complex(s_dom.real, abs(s_dom.imag))
    truth = dominant_pole()
    assert abs(s_dom - truth) < 0.02 * abs(truth), (s_dom, truth)
    assert abs(truth - PAPER_POLE) < 0.05 * abs(PAPER_POLE)  # the design notes' value
    # the envelope decays at that rate within a factor 2 (the paper's -7.6e3 1/s)
    assert 0.5 * 7.6e3 < -s_dom.real < 2 * 7.6e3


def test_black_dot_flags_are_exact_per_sample():
    # 3 mN at alpha = 0: the lens leaves the track for a few samples after the defect
    ts = run(cd(0.0), kind="black-dot", **dict(DOT, amplitude=3e-3))
    e = ts.channels["e"]
    expected = np.abs(e) > E_MAX  # the alarm's definition on the recorded (sensed) e
    assert 0 < expected.sum() < 100
    np.testing.assert_array_equal(ts.flags["track_loss"], expected)
    assert not ts.flags["saturated"].any()
    assert ts.metadata["flag_resolution_samples"] == 1
    assert ts.first_flagged_s() == {"track_loss": ts.time_s[np.argmax(expected)]}


class NoReset:
    """A CD drive that cannot replay (no reset): flags stay per block."""

    def __init__(self, inst):
        self.inst = inst
        for name in ("kind", "sample_rate_hz", "channels", "outputs", "flag_names", "loop"):
            setattr(self, name, getattr(inst, name))

    def run(self, excitation, gate=None):
        return self.inst.run(excitation, gate=gate)


def test_flags_fall_back_to_blocks_without_replay():
    sc = BlackDot(**dict(DOT, amplitude=3e-3))
    t, data, flags, info = run_scenario(NoReset(open_instrument(cd(0.0))), sc,
                                        block_samples=256)
    assert info["flag_resolution_samples"] == 256
    exact = np.abs(data["e"]) > E_MAX
    blocks = np.flatnonzero(exact) // 256  # recorded samples, blocks counted from t = 0
    expected = np.isin(np.arange(len(t)) // 256, blocks)
    np.testing.assert_array_equal(flags["track_loss"], expected)


# --------------------------------------------------------------------------------------
# the shipped examples
# --------------------------------------------------------------------------------------

EXAMPLES = ("cd-40hz", "cd-shock", "cd-black-dot")


@pytest.mark.parametrize("name", EXAMPLES)
def test_example_parses_to_its_toml(name):
    path = shipped_path(f"examples/{name}.toml")
    t = tomllib.loads(path.read_text())
    cfg = load_simulation_config(path)
    assert cfg.name == name and cfg.instrument == t["instrument"]
    assert cfg.source == path.read_text() and cfg.sample_rate_hz == FS
    d = cfg.scenario.as_dict()
    for key, value in t["scenario"].items():
        assert d[key] == value, key
    assert cfg.instrument["alpha"] == 10.0 and cfg.instrument["delta"] == 2e-8


def test_example_40hz_is_steady_and_in_the_paper_regime():
    cfg = load_simulation_config(shipped_path("examples/cd-40hz.toml"))
    assert isinstance(cfg.scenario, Sine)
    assert (cfg.scenario.frequency_hz, cfg.scenario.amplitude) == (40.0, 3e-3)
    assert (cfg.scenario.duration_s, cfg.scenario.settle_s) == (0.2, 0.5)
    ts = simulate(cfg)
    e = ts.channels["e"]
    per = int(FS / 40.0)
    np.testing.assert_allclose(e[-per:], e[:per], rtol=0, atol=1e-4 * np.max(np.abs(e)))
    # the dead zone is active: e exceeds delta, phi_out is zero inside it
    assert 2e-8 < np.max(np.abs(e)) < E_MAX
    inside = np.abs(e) <= 2e-8
    assert inside.any() and np.all(ts.channels["phi_out"][inside] == 0.0)
    assert not any(v.any() for v in ts.flags.values())


def test_example_shock_recovers_without_track_loss():
    ts = simulate(load_simulation_config(shipped_path("examples/cd-shock.toml")))
    e = ts.channels["e"]
    assert 1e-7 < np.max(np.abs(e)) < E_MAX
    assert not any(v.any() for v in ts.flags.values())
    assert np.max(np.abs(e[ts.time_s > 0.025])) < 0.01 * np.max(np.abs(e))


def test_example_black_dot_recovers():
    cfg = load_simulation_config(shipped_path("examples/cd-black-dot.toml"))
    sc = cfg.scenario
    assert isinstance(sc, BlackDot) and sc.length_s == 6e-4
    dot = simulate(cfg)
    ref = run(cfg.instrument, kind="sine", amplitude=sc.amplitude, frequency_hz=sc.frequency_hz,
              ramp_s=sc.ramp_s, settle_s=sc.settle_s, duration_s=sc.duration_s)
    t, e = dot.time_s, dot.channels["e"]
    window = (t >= sc.start_s) & (t < sc.start_s + sc.length_s)
    assert np.all(e[window] == 0.0)
    assert not any(v.any() for v in dot.flags.values())  # the drive keeps the track
    de = e - ref.channels["e"]
    late = t >= sc.start_s + sc.length_s + 5e-3
    assert np.max(np.abs(de)) > 1e-7
    # e is back on its undisturbed 40 Hz course, well inside the dead zone (20 nm)
    assert np.max(np.abs(de[late])) < 0.01 * np.max(np.abs(de))
    assert np.max(np.abs(de[late])) < 1e-9


# --------------------------------------------------------------------------------------
# configs refused
# --------------------------------------------------------------------------------------

BASE = """\
name = "t"
[instrument]
kind = "sim:cd-drive"
alpha = 0.0
[scenario]
kind = "black-dot"
duration_s = 0.01
start_s = 0.002
"""

LTI = """\
name = "t"
[instrument]
kind = "sim:lti"
sample_rate_hz = 8000.0
numerator = [628.3]
denominator = [1.0, 628.3]
full_scale = 2.0
[scenario]
"""

#: (config text, words the one-line message must contain)
BAD = [
    (BASE.replace('"black-dot"', '"ramp"'), ["scenario.kind = 'ramp'", "'sine'"]),
    (BASE.replace("duration_s = 0.01\n", ""), ["scenario.duration_s is missing"]),
    (BASE.replace("duration_s = 0.01", "duration_s = -1"), ["scenario.duration_s = -1", "> 0"]),
    (BASE.replace("duration_s = 0.01", 'duration_s = "long"'), ["scenario.duration_s = 'long'"]),
    (BASE + "settle_s = -0.5\n", ["scenario.settle_s = -0.5", ">= 0"]),
    (BASE + "lenght_s = 1e-3\n", ["scenario.lenght_s: unknown key", "length_s"]),
    (BASE + "width_s = 1e-3\n", ["scenario.width_s: unknown key", "'black-dot'"]),
    (BASE.replace("start_s = 0.002", "start_s = 0.02"), ["scenario.start_s = 0.02", "< 0.01"]),
    (BASE + "length_s = 0.009\n", ["scenario.length_s = 0.009", "duration_s"]),
    (BASE + "length_s = 1e-6\n", ["scenario.length_s = 1e-06", "one sample"]),
    (BASE + "amplitude = 0.003\n", ["scenario.amplitude = 0.003", "frequency_hz"]),
    (BASE.replace("duration_s = 0.01", "duration_s = 1e4"), ["scenario.duration_s = 10000.0",
                                                              "at most 5e+07"]),
    (BASE + "frequency_hz = 40.0\n", ["scenario.frequency_hz = 40.0", "amplitude"]),
    (BASE + "amplitude = -1.0\nfrequency_hz = 40.0\n", ["scenario.amplitude = -1.0", "> 0"]),
    (BASE + "amplitude = 1e-3\nfrequency_hz = 40000.0\n",
     ["scenario.frequency_hz = 40000.0", "36000"]),
    (BASE + 'record = ["e", "zz"]\n', ["scenario.record", "'zz'", "phi_out"]),
    (BASE + 'record = "e"\n', ["scenario.record = 'e'", "list"]),
    (BASE + 'record = ["e", "e"]\n', ["scenario.record", "twice"]),
    (BASE + 'channel = "x"\n', ["scenario.channel = 'x'", "only i"]),
    (BASE + 'signal = "y"\n', ["scenario.signal = 'y'", "only e"]),
    (BASE.replace("kind = \"black-dot\"", "kind = \"shock\"") + "amplitude = 1e-3\n",
     ["scenario.width_s is missing", "'shock'"]),
    (BASE.replace("kind = \"black-dot\"", "kind = \"shock\"")
     + "amplitude = 0.0\nwidth_s = 1e-3\n", ["scenario.amplitude = 0", "direction"]),
    (BASE.replace("kind = \"black-dot\"", "kind = \"shock\"")
     + "amplitude = 1e-3\nwidth_s = 0.009\n", ["scenario.width_s = 0.009", "end within"]),
    (BASE.replace("kind = \"black-dot\"", "kind = \"shock\"")
     + "amplitude = 1e-3\nwidth_s = 1e-5\n", ["scenario.width_s = 1e-05", "two samples"]),
    (BASE.replace("kind = \"black-dot\"", "kind = \"sine\"").replace("start_s = 0.002\n", "")
     + "amplitude = 1e-3\n", ["scenario.frequency_hz is missing"]),
    (BASE.replace("alpha = 0.0", "alpha = -1.0"), ["instrument.alpha = -1.0"]),
    (BASE.replace("alpha = 0.0", "alpah = 1.0"), ["instrument.alpah: unknown key"]),
    (BASE.replace('name = "t"', 'name = "a b"'), ["name = 'a b'"]),
    (BASE.replace('name = "t"', 'name = ".."'), ["name = '..'"]),
    (BASE + "[extra]\n", ["extra: unknown key"]),
    (BASE.split("[scenario]")[0], ["scenario is missing"]),
    (BASE + "duration_s = 2\n", ["not valid TOML"]),
    (LTI + 'kind = "black-dot"\nduration_s = 0.01\nstart_s = 0.002\n',
     ["scenario.kind = 'black-dot'", "sim:lti has no gated signal"]),
    (LTI + 'kind = "sine"\nduration_s = 0.01\namplitude = 3.0\nfrequency_hz = 50.0\n',
     ["scenario.amplitude = 3.0", "exceeds the full scale 2"]),
]


@pytest.mark.parametrize("text, words", BAD, ids=[w[0] for _, w in BAD])
def test_bad_configs_are_refused_naming_key_and_value(text, words):
    with pytest.raises(ConfigError) as info:
        simulate(parse_simulation_config(text))
    message = str(info.value)
    assert "\n" not in message
    for w in words:
        assert w in message, (w, message)


def test_scenario_objects_validate_themselves():
    with pytest.raises(ConfigError, match=r"scenario\.width_s = 0"):
        Shock(amplitude=1.0, width_s=0.0, start_s=0.0, duration_s=1.0)
    with pytest.raises(ConfigError, match=r"scenario\.record"):
        Sine(amplitude=1.0, frequency_hz=1.0, duration_s=1.0, record=[])
    with pytest.raises(ValueError):  # ConfigError is a ValueError
        BlackDot(start_s=-1.0, duration_s=1.0)
