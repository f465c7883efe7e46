"""The Lur'e-loop simulator: structure checks, exactness against scipy, streaming, and the
general sim:loop reproducing sim:cd-drive sample for sample.

Truths: scipy.signal (bilinear, dlsim), closed-form describing functions checked against
numerical Fourier integrals, the shipped loop description of the CD drive.
"""

from __future__ import annotations

import tomllib

import numpy as np
import pytest
from scipy import signal

from sinelab.data import shipped_path
from sinelab.data.errors import ConfigError
from sinelab.instruments import open_instrument
from sinelab.instruments.loop import Block, Junction, Loop, LoopInstrument, loop_config
from sinelab.instruments.models import (DeadZone, Relay, Saturation, TransferFunction,
                                        discretise_tustin, discretise_zoh)

FS = 10_000.0


def numeric_df(phi, a, n=20000):
    """First-harmonic gain of phi(a sin t) by numerical Fourier integration (complex)."""
    t = (np.arange(n) + 0.5) * 2 * np.pi / n
    y = phi(a * np.sin(t))
    b1 = 2 * np.mean(y * np.sin(t))
    a1 = 2 * np.mean(y * np.cos(t))
    return (b1 + 1j * a1) / a


@pytest.mark.parametrize("a", [0.5e-8, 2e-8, 2.1e-8, 5e-8, 1e-6])
def test_dead_zone_df_matches_numerical_fourier(a):
    dz = DeadZone(10.0, 2e-8)
    assert dz.describing_function(a) == pytest.approx(numeric_df(dz.phi, a), abs=1e-6)


@pytest.mark.parametrize("a", [0.1, 0.5, 0.51, 2.0, 50.0])
def test_saturation_df_matches_numerical_fourier(a):
    sat = Saturation(2.0, 1.0)
    assert sat.describing_function(a) == pytest.approx(numeric_df(sat.phi, a), abs=1e-6)


@pytest.mark.parametrize("a", [0.3, 1.0, 4.0])
def test_relay_df_with_hysteresis_matches_numerical_fourier(a):
    rel = Relay(1.5, 0.2)
    n = 20000
    t = (np.arange(2 * n) + 0.5) * 2 * np.pi / n
    y = rel.phi(a * np.sin(t), state=-1.0)[n:]  # second period: the hysteresis loop
    tt = t[n:]
    num = (2 * np.mean(y * np.sin(tt)) + 2j * np.mean(y * np.cos(tt))) / a
    assert rel.describing_function(a) == pytest.approx(num, abs=2e-3 / a)
    assert rel.describing_function(a).imag < 0  # hysteresis lags


def test_df_closed_forms_at_limits():
    dz = DeadZone(10.0, 2e-8)
    assert dz.describing_function(1e-9) == 0  # inside the dead zone
    assert abs(dz.describing_function(1e-3) - 10.0) < 1e-3  # far outside: the full gain
    assert DeadZone(10.0, 0.0).describing_function(1e-9) == pytest.approx(10.0)


def test_tustin_block_matches_scipy_bilinear():
    tf = TransferFunction((1.0, 30.0), (1.0, 20.0, 4e4))
    d = discretise_tustin(tf, FS)
    b, a = signal.bilinear(tf.numerator, tf.denominator, FS)
    f = np.geomspace(1, 4000, 30)
    _, h = signal.freqz(b, a, worN=2 * np.pi * f / FS)
    np.testing.assert_allclose(d.freqresp(f), h, rtol=1e-10)
    # prewarping makes it exact at the prewarp frequency
    dp = discretise_tustin(tf, FS, prewarp_hz=1000.0)
    assert dp.freqresp(1000.0) == pytest.approx(tf.freqresp(1000.0), rel=1e-10)


def test_zoh_block_matches_the_exact_state_space_model():
    tf = TransferFunction((1e5,), (7e-4, 70.04, 4056.0, 5.6e6), 1.5 / 90000)
    f = np.geomspace(1, 40000, 40)
    d = discretise_zoh(tf, 90000.0)
    np.testing.assert_allclose(d.freqresp(f), tf.discretise(90000.0).freqresp(f), rtol=1e-6)
    assert d.delay_samples == 2  # one whole sample + the ZOH's leading z^-1


def simple_loop(**kw):
    """Unity feedback around a ZOH plant and a Tustin PI controller (linear)."""
    plant = TransferFunction((1.0,), (1e-4, 0.01, 1.0), 1.0 / FS)
    ctrl = TransferFunction((2.0, 400.0), (1.0, 0.0 + 1e-3))
    base = dict(name="simple", inputs=("r",),
                blocks=(Block("P", "u", "y", plant, "zoh"), Block("C", "e", "u", ctrl, "tustin")),
                junctions=(Junction("e", (("r", 1.0), ("y", -1.0))),),
                units={"r": "V", "y": "V", "e": "V", "u": "V"})
    base.update(kw)
    return Loop(**base)


def test_linear_loop_equals_scipy_dlsim_of_the_closed_loop(rng):
    inst = LoopInstrument(simple_loop(), FS)
    prog = inst.program
    # independent closed loop from scipy: e = r - P C e  ->  y/r = PC/(1+PC)
    pd, cd = prog.discrete["P"], prog.discrete["C"]

    def ba(d):
        b, a = signal.sos2tf(d.sos)
        return np.concatenate((np.zeros(d.delay_samples), b)), np.concatenate(
            (a, np.zeros(d.delay_samples)))

    bp, ap = ba(pd)
    bc, ac = ba(cd)
    num = np.polymul(bp, bc)
    den = np.polyadd(np.polymul(ap, ac), np.polymul(bp, bc))
    r = rng.standard_normal(3000)
    _, yref = signal.dlsim((num, den, 1.0 / FS), r)
    y = inst.run({"r": r}).data["y"]
    np.testing.assert_allclose(y, yref[:, 0], rtol=0, atol=1e-9 * np.max(np.abs(yref)))


def test_streaming_in_blocks_equals_one_run(rng):
    cd = open_instrument({"kind": "sim:cd-drive", "noise_rms": 1e-9, "seed": 4})
    x = 3e-3 * np.sin(2 * np.pi * 40 * np.arange(9000) / 90000) + 1e-3 * rng.standard_normal(9000)
    whole = cd.run({"i": x})
    cd.reset()
    parts, pos = [], 0
    for n in [1, 2, 3, 500, 17, 4000, 4477]:
        parts.append(cd.run({"i": x[pos:pos + n]}))
        pos += n
    assert pos == x.size
    for ch in whole.data:
        np.testing.assert_array_equal(np.concatenate([p.data[ch] for p in parts]), whole.data[ch])


def test_sim_loop_reproduces_sim_cd_drive_exactly():
    """The shipped sim:loop description of the drive runs the same samples, bit for bit,
    and so does a loop written from the drive with loop_config (noise included)."""
    cd = open_instrument({"kind": "sim:cd-drive"})
    shipped = tomllib.loads(shipped_path("examples/loop-cd-drive.toml").read_text())
    loop = open_instrument(shipped["instrument"])
    x = 9e-3 * np.sin(2 * np.pi * 40 * np.arange(20000) / 90000)
    a, b = cd.run({"i": x}), loop.run({"i": x})
    assert list(a.data) == list(b.data)
    for ch in a.data:
        np.testing.assert_array_equal(a.data[ch], b.data[ch])
    assert a.flags == b.flags
    noisy = open_instrument({"kind": "sim:cd-drive", "noise_rms": 2e-9, "seed": 9, "delta": 5e-8})
    copy = open_instrument(loop_config(noisy.loop, noisy.sample_rate_hz, seed=9))
    a, b = noisy.run({"i": x}), copy.run({"i": x})
    for ch in a.data:
        np.testing.assert_array_equal(a.data[ch], b.data[ch])


def test_nonlinearity_inside_the_loop_is_applied_sample_by_sample():
    cd = open_instrument({"kind": "sim:cd-drive", "alpha": 10.0, "delta": 2e-8})
    x = 3e-3 * np.sin(2 * np.pi * 40 * np.arange(9000) / 90000)
    rec = cd.run({"i": x})
    np.testing.assert_array_equal(rec.data["phi_in"], rec.data["e"])
    np.testing.assert_allclose(rec.data["phi_out"], DeadZone(10.0, 2e-8).phi(rec.data["e"]),
                               rtol=0, atol=1e-22)


def test_limit_and_alarm_raise_flags_without_stopping():
    cd = open_instrument({"kind": "sim:cd-drive"})
    small = cd.run({"i": 1e-3 * np.sin(2 * np.pi * 40 * np.arange(9000) / 90000)})
    assert small.flags == {"saturated": False, "track_loss": False}
    big = cd.run({"i": 0.2 * np.sin(2 * np.pi * 40 * np.arange(9000) / 90000)})
    assert big.flags == {"saturated": True, "track_loss": True}
    assert np.max(np.abs(big.data["o"])) == pytest.approx(0.09)


@pytest.mark.parametrize("change, words", [
    (dict(junctions=(Junction("e", (("r", 1.0), ("y", -1.0))), Junction("e", (("r", 1.0),)))),
     ["'e'", "produced twice"]),
    (dict(junctions=(Junction("e", (("r", 1.0), ("q", -1.0))),)), ["'q'", "nothing produces"]),
])
def test_loop_structure_errors_name_the_signal(change, words):
    with pytest.raises(ConfigError) as info:
        LoopInstrument(simple_loop(**change), FS)
    for w in words:
        assert w in str(info.value)


def test_algebraic_loop_is_refused():
    # both blocks feed through (Tustin, no delay): e -> u -> y -> e in the same sample
    fast_plant = TransferFunction((1.0,), (1e-3, 1.0))
    loop = simple_loop(blocks=(Block("P", "u", "y", fast_plant, "tustin"),
                               Block("C", "e", "u", TransferFunction((2.0,), (1.0,)), "tustin")))
    with pytest.raises(ConfigError, match="algebraic loop"):
        LoopInstrument(loop, FS)


def test_sim_loop_config_errors_are_one_line():
    base = tomllib.loads(shipped_path("examples/loop-cd-drive.toml").read_text())["instrument"]
    bad = dict(base, blocks=[dict(base["blocks"][0], discretisation="euler")] + base["blocks"][1:])
    with pytest.raises(ConfigError, match="discretisation"):
        open_instrument(bad)
    with pytest.raises(ConfigError, match="instrument.colour"):
        open_instrument(dict(base, colour="red"))
    with pytest.raises(ConfigError, match="instrument.nonlinearity.kind"):
        open_instrument(dict(base, nonlinearity=dict(base["nonlinearity"], kind="cubic")))


@pytest.mark.parametrize("cfg, gated", [
    ({"kind": "sim:cd-drive", "noise_rms": 1e-9, "seed": 2}, False),
    ({"kind": "sim:cd-drive", "delta": 5e-8, "o_sat": 0.01}, True),
])
def test_generated_kernel_equals_the_generic_kernel(cfg, gated, rng):
    """The loop-specific generated kernel computes the generic kernel's samples, bit for
    bit, flags and the state carried into the next block included."""
    fast, slow = open_instrument(cfg), open_instrument(cfg)
    slow.program.generated = False
    x = 0.05 * np.sin(2 * np.pi * 60 * np.arange(6000) / 90000) + 1e-3 * rng.standard_normal(6000)
    gate = np.ones((1, 3000))
    gate[0, 1000:1050] = 0.0
    for part in (x[:3000], x[3000:]):
        kw = {"gate": gate} if gated else {}
        a, b = fast.run({"i": part}, **kw), slow.run({"i": part}, **kw)
        for ch in a.data:
            np.testing.assert_array_equal(a.data[ch], b.data[ch])
        assert a.flags == b.flags
    assert fast.program.generated and not slow.program.generated
