"""The sound-card instrument for real: PortAudio on a JACK server with the dummy driver,
and a device under test (a JACK client filtering channel 1 with a known IIR filter and
looping channel 2 back as the reference; see jack_server.py and dut_client.py).

Truth: the DUT's filter, ``scipy.signal.freqz(b, a)``; the loopback is exact, so the
reference phasor is the excitation itself once the measured latency is compensated."""

from __future__ import annotations

import textwrap
import time

import numpy as np
import pytest
from click.testing import CliRunner
from scipy import signal

from sinelab.data.errors import ConfigError
from sinelab.data.frf import ResponseSpec
from sinelab.sweep.plan import Integration, Settling, frequency_grid, make_plans
from sinelab.sweep.scheduler import Engine

from sinks import ListSink

RATE = 48000.0


def instrument_table(**changes):
    t = {"kind": "soundcard", "device": "dut", "sample_rate_hz": RATE, "output": 1,
         "loopback_output": 2, "reference": "ref", "freewheel": True,
         "inputs": {"y": 1, "ref": {"channel": 2, "units": "FS", "full_scale": 1.0}}}
    t.update(changes)
    return {k: v for k, v in t.items() if v is not None}


def open_card(**changes):
    from sinelab.instruments import open_instrument

    return open_instrument(instrument_table(**changes))


def sweep(inst, *, points=30, amplitude=0.05, start=50.0, stop=12000.0, progress=None,
          mode="adaptive", settle_min_s=0.0):
    plans = make_plans(name="dut", sample_rate_hz=RATE, excitation_channel="out",
                       frequency_hz=frequency_grid(start_hz=start, stop_hz=stop, points=points),
                       amplitude=amplitude,
                       settling=Settling(mode=mode, periods=10, min_s=settle_min_s,
                                         tolerance=1e-5, max_s=1.0),
                       integration=Integration(periods=20, min_s=0.02, harmonics=3))
    sink = ListSink()
    stats = Engine(inst, (ResponseSpec("H", "y/ref"),), progress).run(plans, sink)
    return sink.points["dut"], stats


def truth(dut, f):
    _, h = signal.freqz(dut.b, dut.a, worN=2 * np.pi * np.asarray(f) / RATE)
    return h


def test_sweep_through_the_filter_matches_freqz(dut):
    """Acceptance: 1e-4 dB and 0.01 deg against freqz, 30 points 50 Hz..12 kHz across the
    DUT's 1 kHz resonance, in freewheel mode; the latency is found exactly and the
    reference channel, compensated for it, is the excitation."""
    with open_card() as inst:
        assert inst.latency_samples == 256           # one JACK period, as measured by playrec
        assert inst.describe()["device"] == "dut"
        pts, stats = sweep(inst)
    f = np.array([p.frequency_hz for p in pts])
    h = np.array([p.response["H"] for p in pts])
    r = h / truth(dut, f)
    assert np.abs(20 * np.log10(np.abs(r))).max() < 1e-4
    assert np.abs(np.degrees(np.angle(r))).max() < 0.01
    assert all(p.settled for p in pts)
    ref = np.array([p.phasor["ref"][0] / p.amplitude for p in pts])
    np.testing.assert_allclose(ref, 1.0, atol=1e-5)
    bad = [(p.index, k) for p in pts for k in ("clipped", "input_overflow", "output_underflow")
           if p.flags[k]]
    assert bad == []
    assert [p.extra["repeats"] for p in pts] == [0] * len(pts)


def test_100_points_across_the_audio_band_match_freqz(dut):
    """100 points 20 Hz..19 kHz in freewheel, settling at least 30 ms (ten time constants
    of the DUT's resonance): every point within 1e-4 dB and 0.01 deg. (With only the
    10-period minimum, the 1 kHz ringing left by a step to 9.5 kHz, off the excitation's
    frequency, passes the steady-state check as noise at one point: 3e-3 dB.)"""
    with open_card() as inst:
        pts, _ = sweep(inst, points=100, start=20.0, stop=19000.0, settle_min_s=0.03)
    f = np.array([p.frequency_hz for p in pts])
    r = np.array([p.response["H"] for p in pts]) / truth(dut, f)
    assert len(pts) == 100
    assert np.abs(20 * np.log10(np.abs(r))).max() < 1e-4
    assert np.abs(np.degrees(np.angle(r))).max() < 0.01


def test_freewheel_runs_are_identical(dut):
    results = []
    for _ in range(2):
        dut.reset()
        with open_card() as inst:
            pts, _ = sweep(inst, points=8)
        results.append(np.array([p.response["H"] for p in pts]))
    np.testing.assert_array_equal(results[0], results[1])


def test_a_clipping_input_is_flagged(dut):
    """The DUT amplifies channel 1 by 10 and clips it at full scale: the points near the
    resonance peak at 1.0 and are flagged clipped; the rest are not."""
    dut.configure(gain=10.0, clip=1.0)
    with open_card() as inst:
        pts, _ = sweep(inst, points=12, amplitude=0.3)
    f = np.array([p.frequency_hz for p in pts])
    peak = 10 * 0.3 * np.abs(truth(dut, f))
    clipped = np.array([p.flags["clipped"] for p in pts])
    assert clipped.any() and not clipped.all()
    # steady peaks above full scale are flagged; well below it they are not, unless the
    # point follows a clipping one (whose ringing clips again while this one settles)
    quiet = (peak < 0.5) & (np.concatenate(([0.0], peak[:-1])) < 0.5)
    assert clipped[peak > 1.05].all() and not clipped[quiet].any()
    assert (peak > 1.05).sum() >= 3 and quiet.sum() >= 2


def write_card_config(path, *, amplitude: float, stop_hz: float, points: int):
    """A `sweep run` config of the DUT through the sound card, reference looped back."""
    path.write_text(textwrap.dedent(f"""
        name = "card"
        [instrument]
        kind = "soundcard"
        device = "dut"
        sample_rate_hz = {RATE}
        output = 1
        loopback_output = 2
        reference = "ref"
        freewheel = true
        [instrument.inputs]
        y = 1
        ref = 2
        [excitation]
        channel = "out"
        amplitude = {amplitude}
        [frequencies]
        start_hz = 100.0
        stop_hz = {stop_hz}
        points = {points}
        [integration]
        periods = 10
        [responses]
        H = "y/ref"
        """))
    return path


def test_an_output_beyond_full_scale_is_refused_before_playing(dut, tmp_path):
    from sinelab.sweep.cli.app import main

    cfg = write_card_config(tmp_path / "card.toml", amplitude=1.5, stop_hz=1000.0, points=3)
    res = CliRunner().invoke(main, ["run", str(cfg), "-o", str(tmp_path / "o.h5")])
    assert res.exit_code == 2
    assert res.stderr.strip().splitlines() == [
        "error: excitation.amplitude = 1.5 FS: exceeds the full scale 1 FS of output 'out'"]
    assert not (tmp_path / "o.h5").exists()


def test_real_time_stall_underflows_and_the_point_is_repeated(dut):
    """Real time (no freewheel): the engine stalls for 0.4 s after the 3rd point, longer
    than the 0.1 s of output queued ahead, so the output runs dry; the next point is
    flagged output_underflow, measured again, and still meets the tolerance."""
    stalls = []

    def progress(plan, p, k, signal_s):
        if k == 3:
            stalls.append(k)
            time.sleep(0.4)

    with open_card(freewheel=False) as inst:
        pts, stats = sweep(inst, points=6, start=200.0, stop=4000.0, progress=progress)
        counts = inst.describe()["counts"]
    assert stalls == [3]
    repeats = [p.extra["repeats"] for p in pts]
    assert repeats[3] >= 1 and stats.repeats == sum(repeats)
    assert counts["output_underflow"] >= 1
    f = np.array([p.frequency_hz for p in pts])
    r = np.array([p.response["H"] for p in pts]) / truth(dut, f)
    ok = np.array([not (p.flags["output_underflow"] or p.flags["input_overflow"]) for p in pts])
    assert ok[3]
    assert np.abs(20 * np.log10(np.abs(r[ok]))).max() < 1e-3


def test_sweep_run_through_the_cli_stores_the_repeats(dut, tmp_path):
    import h5py

    from sinelab.sweep.cli.app import main

    cfg = write_card_config(tmp_path / "card.toml", amplitude=0.2, stop_hz=5000.0, points=5)
    res = CliRunner().invoke(main, ["run", str(cfg), "-o", str(tmp_path / "o.h5"), "-q"])
    assert res.exit_code == 0, (res.output, res.exception)
    with h5py.File(tmp_path / "o.h5", "r") as fh:
        g = fh["sweeps/card"]
        assert list(g["diagnostics/repeats"][()]) == [0] * 5
        assert "latency_samples" in g.attrs["instrument_json"]


@pytest.mark.parametrize("changes, words", [
    ({"device": "nosuch"}, ["instrument.device = 'nosuch'", "no device", "dut"]),
    ({"output": 3}, ["'dut' has 2 inputs and 2 outputs", "output 3"]),
    ({"inputs": {"y": 1, "ref": 1}}, ["input channel 1 is used twice"]),
    ({"reference": "z"}, ["instrument.reference = 'z'"]),
    ({"loopback_output": 1}, ["instrument.loopback_output = 1"]),
    ({"colour": "red"}, ["colour"]),
])
def test_bad_config_is_one_line(dut, changes, words):
    with pytest.raises(ConfigError) as info:
        open_card(**changes)
    msg = str(info.value)
    assert "\n" not in msg
    for w in words:
        assert w in msg, (w, msg)


def test_a_rate_the_server_does_not_run_is_refused(dut):
    from sinelab.instruments.base import InstrumentError

    with pytest.raises(InstrumentError, match="44100 Hz duplex stream"):
        open_card(sample_rate_hz=44100.0)


def test_auto_resolution_and_auto_level_on_the_card(dut):
    """Both self-steering features through the real sound card (the engine is the same):
    a coarse grid of 8 points 100 Hz..8 kHz across the DUT's 1 kHz resonance, auto
    resolution at 1 dB / 10 deg, and the DUT's output y held at 0.05 FS (a device kept at
    a set level), the source capped at 0.5 FS. Truth: freqz of the DUT's filter.
    Every point: H within 1e-3 dB / 0.01 deg, |y| within the 1 % tolerance or flagged
    level_unreached at the cap; between neighbouring points the true response changes by
    at most 2x the limits; the resonance's peak within 0.25 dB of freqz's."""
    from sinelab.sweep.plan import Level, Resolution

    plans = make_plans(name="dut", sample_rate_hz=RATE, excitation_channel="out",
                       frequency_hz=frequency_grid(start_hz=100.0, stop_hz=8000.0, points=8),
                       amplitude=0.05,
                       settling=Settling(mode="adaptive", periods=10, min_s=0.03,
                                         tolerance=1e-5, max_s=1.0),
                       integration=Integration(periods=20, min_s=0.02, harmonics=3),
                       resolution=Resolution(mode="auto", max_step_db=1.0, max_step_deg=10.0,
                                             max_points=200),
                       level=Level(channel="y", target=0.05, tolerance=0.01,
                                   max_amplitude=0.5))
    sink = ListSink()
    with open_card() as inst:
        Engine(inst, (ResponseSpec("H", "y/ref"),)).run(plans, sink)
    pts = sink.points["dut"]
    assert len(pts) > 8 and any(p.extra.get("placement") == "inserted" for p in pts)
    amps = np.array([p.amplitude for p in pts])
    assert amps.max() / amps.min() > 2          # the source did follow the device's gain
    print(f"\ncard: {len(pts)} points, source {amps.min():.4g}..{amps.max():.4g} FS, "
          f"{sum(bool(p.flags.get('level_unreached')) for p in pts)} at the cap")
    f = np.array([p.frequency_hz for p in pts])
    h = np.array([p.response["H"] for p in pts])
    r = h / truth(dut, f)
    assert np.abs(20 * np.log10(np.abs(r))).max() < 1e-3
    assert np.abs(np.degrees(np.angle(r))).max() < 0.01
    for p in pts:
        assert p.amplitude <= 0.5 + 1e-12
        level = abs(p.phasor["y"][0])
        if p.flags.get("level_unreached"):
            assert p.amplitude == pytest.approx(0.5) and level < 0.05
        else:
            assert abs(level / 0.05 - 1) <= 0.01
    dense = np.geomspace(100.0, 8000.0, 20_000)
    t = truth(dut, dense)
    db, deg = 20 * np.log10(np.abs(t)), np.degrees(np.unwrap(np.angle(t)))
    fs = np.sort(f)
    for lo, hi in zip(fs[:-1], fs[1:]):
        sel = (dense >= lo) & (dense <= hi)
        if sel.sum() > 1:
            assert np.ptp(db[sel]) <= 2.0 + 1e-9 and np.ptp(deg[sel]) <= 20.0 + 1e-9
    assert 20 * np.log10(np.abs(h).max()) >= db.max() - 0.25
