"""The JACK test infrastructure against independent truths, with plain sounddevice.

A duplex ``sounddevice.Stream`` on the DUT device plays white noise on both channels
and records both: channel 2 must come back as the played samples delayed by an
integer latency L, bit for bit, and channel 1 as ``scipy.signal.lfilter(b, a, .)`` of
what was played, delayed by the same L. No part of sinelab's own sound-card code runs.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from jack_server import (
    DUT_DEVICE,
    JACK_HOSTAPI,
    REGISTRY,
    SHM_DIR,
    JackServer,
    _is_zombie,
    _mapped_segments,
    _orphan_segments,
    claim_server_name,
    find_device,
    playrec,
    remove_stale_servers,
    server_files,
)
from scipy import signal as sps

SUPPORT = Path(__file__).resolve().parents[1] / "support"
EXTRA = 2048  # frames recorded after the signal: room for the round-trip latency


def _noise(rate: int, seconds: float = 1.0, seed: int = 20240611) -> np.ndarray:
    """Two independent white-noise channels, float32, std 0.25, |x| < 1."""
    x = 0.25 * np.random.default_rng(seed).standard_normal((int(rate * seconds), 2))
    return np.clip(x, -0.99, 0.99).astype(np.float32)


def _latency(recorded: np.ndarray, played: np.ndarray) -> int:
    """The lag (samples, >= 0) that maximises the cross-correlation of the two."""
    c = sps.correlate(recorded.astype(np.float64), played.astype(np.float64),
                      mode="full", method="fft")
    return int(np.argmax(c[len(played) - 1:]))


def _delayed(x: np.ndarray, lag: int, length: int) -> np.ndarray:
    """`x` delayed by `lag` samples (zeros before), zero-padded or cut to `length`."""
    out = np.zeros(length, x.dtype)
    n = max(0, min(len(x), length - lag))
    out[lag:lag + n] = x[:n]
    return out


def _expected(dut, x: np.ndarray, lag: int, total: int) -> tuple[np.ndarray, np.ndarray]:
    """The truths for `total` recorded frames at latency `lag`: channel 1 is lfilter over
    the whole played signal (zero padded: the tail rings on), channel 2 the played float32
    samples; both delayed by `lag`, zeros elsewhere."""
    x1 = np.concatenate([x[:, 0].astype(np.float64), np.zeros(total - len(x))])
    y1 = _delayed(sps.lfilter(dut.b, dut.a, x1), lag, total)
    return y1, _delayed(x[:, 1], lag, total)


def _check_round_trip(dut, x: np.ndarray, recorded: np.ndarray) -> int:
    """Check both channels against the truths; return the latency L."""
    lag = _latency(recorded[:, 1], x[:, 1])
    assert 0 < lag < EXTRA
    y1, y2 = _expected(dut, x, lag, len(recorded))
    np.testing.assert_array_equal(recorded[:, 1], y2)
    np.testing.assert_allclose(recorded[:, 0], y1, rtol=0, atol=1e-6)
    assert np.max(np.abs(y1)) > 0.5  # the check above is not about tiny numbers
    return lag


def test_dut_is_a_portaudio_device(jack, dut):
    import sounddevice as sd

    index = find_device(DUT_DEVICE)
    info = sd.query_devices(index)
    assert info["name"] == "dut" == dut.device_name
    assert sd.query_hostapis(info["hostapi"])["name"] == JACK_HOSTAPI
    assert (info["max_input_channels"], info["max_output_channels"]) == (2, 2)
    assert info["default_samplerate"] == jack.rate
    ports = dut.client.get_ports("dut:")
    assert sorted(p.shortname for p in ports) == ["in_1", "in_2", "out_1", "out_2"]
    assert all(p.is_physical and p.is_terminal for p in ports)


def test_server_reports_its_settings(jack):
    assert jack.running
    assert re.fullmatch(r"sinelab-[0-7]", jack.name)
    assert (jack.rate, jack.period) == (48000, 256)
    assert os.environ["JACK_DEFAULT_SERVER"] == jack.name
    assert (SHM_DIR / f"jack_{jack.name}_{os.getuid()}_0") in server_files(jack.name)


def test_freewheel_round_trip_matches_lfilter_and_loopback(jack, dut, record_property):
    x = _noise(jack.rate)
    with jack.freewheel():
        recorded, _, statuses = playrec(x, device=DUT_DEVICE, samplerate=jack.rate,
                                        extra_frames=EXTRA)
    lag = _check_round_trip(dut, x, recorded)
    # the feedback connection (PortAudio -> dut -> PortAudio) costs one JACK period
    assert lag == jack.period
    assert statuses == []
    record_property("latency_samples", lag)


def test_freewheel_runs_are_bit_identical_and_faster_than_real_time(jack, dut,
                                                                    record_property):
    x = _noise(jack.rate)
    runs = []
    for _ in range(2):
        dut.reset()
        with jack.freewheel():
            runs.append(playrec(x, device=DUT_DEVICE, samplerate=jack.rate,
                                extra_frames=EXTRA))
    (first, wall_1, _), (second, wall_2, _) = runs
    assert first.tobytes() == second.tobytes()
    _check_round_trip(dut, x, first)
    audio_s = len(first) / jack.rate
    speedup = audio_s / max(wall_1, wall_2)
    record_property("freewheel_speedup", round(speedup, 1))
    print(f"freewheel: {audio_s:.3f} s of audio in {wall_1:.3f} s and {wall_2:.3f} s "
          f"({speedup:.0f}x real time)")
    assert speedup > 2


#: real-time attempts before the xrun-tolerant check is used instead of bit-exactness
REAL_TIME_ATTEMPTS = 3
XRUN_FLAGS = "input overflow, output underflow"  # what PortAudio's JACK API reports


def _disturbed_periods(recorded: np.ndarray, expected: np.ndarray, period: int) -> list[int]:
    """Indices of the JACK periods (from frame 0) where `recorded` differs from `expected`."""
    bad = np.flatnonzero(recorded != expected)
    return sorted(set((bad // period).tolist()))


def _check_round_trip_with_xruns(dut, x: np.ndarray, recorded: np.ndarray,
                                 statuses: list[tuple[int, str]], period: int) -> list[int]:
    """The truths of `_check_round_trip` for a run with flagged xruns; the disturbed periods.

    A missed cycle disturbs the round trip near the callback that reports it (frame
    F): channel 2 must be exact outside whole, period-aligned blocks, at most two per
    flag, none before the first F - 2 periods; channel 1 must match `lfilter` outside
    [first F - 2 periods, last F + 12 periods]. The DUT's resonance (1 kHz, damping
    0.05) decays with a time constant of 153 samples, so 12 periods take a stale
    period's error from order 1 far below the 1e-6 tolerance.
    """
    assert statuses and all(s == XRUN_FLAGS for _, s in statuses), statuses
    total = len(recorded)
    lag = period  # the feedback connection's latency, as in freewheel
    y1, y2 = _expected(dut, x, lag, total)
    periods = _disturbed_periods(recorded[:, 1], y2, period)
    frames = [f for f, _ in statuses]
    first, last = min(frames) - 2 * period, max(frames) + 12 * period
    assert len(periods) <= 2 * len(statuses), (periods, statuses)
    assert all(p * period >= first for p in periods), (periods, statuses)
    outside = np.ones(total, bool)
    outside[max(first, 0):last] = False
    assert first > lag and outside.sum() >= 16 * period  # the check covers real signal
    np.testing.assert_allclose(recorded[outside, 0], y1[outside], rtol=0, atol=1e-6)
    return periods


def test_real_time_run_matches_too(jack, dut, record_property):
    """Clocked by the dummy driver, not freewheeling: the same truths as in freewheel.

    A real-time cycle can miss its deadline on this shared host. JACK then reports an
    xrun, which PortAudio passes to the callback as "input overflow, output
    underflow", and a period of the round trip may carry stale samples. A run with no
    flag must match bit for bit; a flagged run is repeated, and if every attempt was
    flagged the last one must pass `_check_round_trip_with_xruns`.
    """
    x = _noise(jack.rate, seconds=0.5)
    assert not jack.freewheeling
    flagged = []
    for _attempt in range(REAL_TIME_ATTEMPTS):
        dut.reset()
        recorded, wall, statuses = playrec(x, device=DUT_DEVICE, samplerate=jack.rate,
                                           extra_frames=EXTRA)
        # clocked by the dummy driver: it cannot be much faster than the audio lasts
        assert wall > 0.9 * len(recorded) / jack.rate
        if not statuses:
            assert _check_round_trip(dut, x, recorded) == jack.period
            break
        flagged.append(len(statuses))
    else:
        _check_round_trip_with_xruns(dut, x, recorded, statuses, jack.period)
    record_property("real_time_xrun_flags", flagged)
    print(f"real time: {len(recorded) / jack.rate:.3f} s of audio in {wall:.3f} s, "
          f"flagged callbacks per attempt {flagged}")


def test_a_missed_deadline_is_flagged_and_confined_to_whole_periods(jack, dut):
    """The DUT client sleeps 20 ms (four periods) in one cycle, 8000 frames in: the
    callback sees the xrun flag, and the round trip is exact away from it, which is
    what the real-time test above relies on when every attempt is flagged."""
    x = _noise(jack.rate, seconds=0.5)
    dut.reset()
    dut.stall_once(0.02, after_frames=8000)
    recorded, _, statuses = playrec(x, device=DUT_DEVICE, samplerate=jack.rate,
                                    extra_frames=EXTRA)
    _check_round_trip_with_xruns(dut, x, recorded, statuses, jack.period)
    assert dut.shutdown_reason is None


def test_blocksize_other_than_the_period_adds_its_latency(jack, dut):
    x = _noise(jack.rate, seconds=0.25)
    with jack.freewheel():
        recorded, _, _ = playrec(x, device=DUT_DEVICE, samplerate=jack.rate,
                                 extra_frames=EXTRA, blocksize=100)
    assert _check_round_trip(dut, x, recorded) == jack.period + 100


def test_gain_clip_and_delay(jack, dut):
    x = _noise(jack.rate, seconds=0.25)
    dut.configure(gain=4.0, clip=1.0, delay=7)
    with jack.freewheel():
        recorded, _, _ = playrec(x, device=DUT_DEVICE, samplerate=jack.rate,
                                 extra_frames=EXTRA)
    total = len(recorded)
    lag = _latency(recorded[:, 1], x[:, 1]) - 7
    assert lag == jack.period
    np.testing.assert_array_equal(recorded[:, 1], _delayed(x[:, 1], lag + 7, total))
    x1 = np.concatenate([x[:, 0], np.zeros(total - len(x), np.float32)])
    y1, _ = dut.expected(x1, x1)
    np.testing.assert_allclose(recorded[:, 0], _delayed(y1, lag, total), rtol=0, atol=1e-6)
    assert np.max(np.abs(recorded[:, 0])) == 1.0  # clipped at full scale
    assert np.mean(np.abs(recorded[:, 0]) == 1.0) > 0.01


def test_configure_zeroes_the_state_and_defaults_come_back(jack, dut):
    b, a = dut.b, dut.a
    dut.configure(b=[0.5], a=[1.0])
    assert dut.b.tolist() == [0.5] and dut.gain == 1.0
    dut.configure()
    np.testing.assert_array_equal(dut.b, b)
    np.testing.assert_array_equal(dut.a, a)
    assert (dut.gain, dut.clip, dut.delay) == (1.0, None, 0)
    with pytest.raises(TypeError):
        dut.configure(colour="red")


def test_stale_server_of_a_killed_run_is_removed():
    # an orphaned jackd whose test process has gone: nobody holds its name's lock
    name, lock = claim_server_name()
    lock.close()
    log = Path(tempfile.gettempdir()) / f"jackd-{name}.log"
    log.write_text("")
    process = subprocess.Popen(JackServer(name).command(), stdin=subprocess.DEVNULL,
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                               start_new_session=True)
    try:
        socket = SHM_DIR / f"jack_{name}_{os.getuid()}_0"
        deadline = time.monotonic() + 10
        while not socket.exists():
            assert process.poll() is None and time.monotonic() < deadline
            time.sleep(0.02)
        time.sleep(0.1)
        segments = _mapped_segments(process.pid)
        assert segments and server_files(name)
        assert name in remove_stale_servers()
        assert process.wait(5) == -signal.SIGKILL
        assert server_files(name) == []
        assert not set(segments) & set(_orphan_segments(min_age_s=0))  # freed, or reused
        assert not log.exists()
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()


def _run_python(script: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-c", script],
                          check=False, capture_output=True, text=True, timeout=60,
                          stdin=subprocess.DEVNULL, cwd=SUPPORT)


_START = textwrap.dedent("""
    import os, signal, sys
    import numpy as np
    from jack_server import JackServer, _mapped_segments, playrec, reinit_portaudio
    from jack_server import server_files
    from dut_client import DutClient
    server = JackServer().start()
    dut = DutClient(server)
    reinit_portaudio()
    with server.freewheel():
        rec, _, _ = playrec(np.ones((1000, 2), np.float32), samplerate=server.rate,
                            extra_frames=600)
    assert rec[256:1256, 1].tolist() == [1.0] * 1000
    print(server.name, server._process.pid, *_mapped_segments(server._process.pid),
          flush=True)
""")


def _registry_slots(name: str) -> int:
    """How many of jackd2's registry slots name server `name`."""
    return REGISTRY.read_bytes().count(f"jack-{os.getuid()}:{name}:".encode())


def test_killed_test_process_takes_its_jackd_along():
    result = _run_python(_START + "os.kill(os.getpid(), signal.SIGKILL)\n")
    assert result.returncode == -signal.SIGKILL
    name, pid, *segments = result.stdout.split()
    deadline = time.monotonic() + 5
    while not _is_zombie(int(pid)):  # setpriv --pdeathsig KILL
        assert time.monotonic() < deadline, "jackd outlived its test process"
        time.sleep(0.02)
    assert server_files(name)  # what the dead jackd left
    assert _registry_slots(name) == 1  # and its registry slot
    assert name in remove_stale_servers()
    assert server_files(name) == []
    assert {Path(s) for s in segments} <= set(_orphan_segments(min_age_s=0))
    # a server of the same name (the next run's, when no other run is going) starts,
    # in the dead server's slot, which its clean exit frees
    again = _run_python(_START.replace("JackServer()", f"JackServer({name!r})")
                        + "print('ok')\n")
    if "is held by another process" in again.stderr:
        pytest.skip(f"a concurrent test run took the name {name}")
    assert again.returncode == 0, again.stderr[-2000:]
    assert again.stdout.split()[0] == name
    assert _registry_slots(name) == 0


@pytest.mark.parametrize("explicit_stop", [True, False], ids=["stop", "atexit"])
def test_process_using_portaudio_on_jack_exits_cleanly(explicit_stop):
    """With PortAudio terminated after jackd had stopped, exit status would be 134."""
    stop = "server.stop()\nassert server_files(server.name) == []\n"
    result = _run_python(_START + (stop if explicit_stop else "") + "print('ok')\n")
    assert result.returncode == 0, result.stderr[-2000:]
    name, _, *segments, ok = result.stdout.split()
    assert ok == "ok"
    assert server_files(name) == []
    # freed (or, with other test runs going, reused by a live server)
    assert not {Path(s) for s in segments} & set(_orphan_segments(min_age_s=0))
    assert _registry_slots(name) == 0
