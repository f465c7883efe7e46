"""Sound-card sweeps through JACK: a 100-point sweep of the device under test, in
freewheel mode and in real time, and the wall time of the sound-card test suite.

Uses the test infrastructure (tests/support/jack_server.py: jackd with the dummy driver, and the
DUT client filtering channel 1, looping channel 2 back): 48 kHz, period 256, 100 log
points 20 Hz .. 19 kHz, adaptive settling (tolerance 1e-5, at least 30 ms: ten time
constants of the DUT's 1 kHz resonance), integration 20 periods and at least 20 ms. Reports the wall time, the excitation time and the worst error against
freqz. The suite time is one `python -m pytest tests/instruments/test_jack.py tests/instruments/test_soundcard.py`.

Run by hand (CI times nothing):  python bench/bench_soundcard.py [--repeats 3] [--no-suite]
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tests" / "support"))


def sweep_once(freewheel: bool, points: int = 100, settle_min_s: float = 0.03):

    from sinelab.data.frf import ResponseSpec
    from sinelab.instruments import open_instrument
    from sinelab.sweep.plan import Integration, Settling, frequency_grid, make_plans
    from sinelab.sweep.scheduler import Engine

    table = {"kind": "soundcard", "device": "dut", "sample_rate_hz": 48000.0, "output": 1,
             "loopback_output": 2, "reference": "ref", "freewheel": freewheel,
             "inputs": {"y": 1, "ref": 2}}
    plans = make_plans(name="dut", sample_rate_hz=48000.0, excitation_channel="out",
                       frequency_hz=frequency_grid(start_hz=20, stop_hz=19000, points=points),
                       amplitude=0.05,
                       settling=Settling(mode="adaptive", periods=10, min_s=settle_min_s,
                                         tolerance=1e-5, max_s=1.0),
                       integration=Integration(periods=20, min_s=0.02, harmonics=3))

    from sinks import ListSink

    sink = ListSink()
    t0 = time.perf_counter()
    with open_instrument(table) as inst:
        stats = Engine(inst, (ResponseSpec("H", "y/ref"),)).run(plans, sink)
    wall = time.perf_counter() - t0
    return wall, stats, sink.points["dut"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--no-suite", action="store_true")
    args = ap.parse_args()

    import jack_server as js
    from dut_client import DutClient
    from scipy import signal

    js.ensure_jack_packages()
    srv = js.JackServer().start()
    dut = DutClient(srv)
    try:
        js.reinit_portaudio()
        rows = {}
        for freewheel in (True, False):
            walls = []
            for _ in range(args.repeats):
                dut.reset()
                wall, stats, pts = sweep_once(freewheel)
                walls.append(wall)
            f = np.array([p.frequency_hz for p in pts])
            h = np.array([p.response["H"] for p in pts])
            _, ref = signal.freqz(dut.b, dut.a, worN=2 * np.pi * f / 48000.0)
            r = h / ref
            rows[freewheel] = (statistics.median(walls), stats.signal_s,
                               np.abs(20 * np.log10(np.abs(r))).max(),
                               np.abs(np.degrees(np.angle(r))).max(), stats.repeats)
    finally:
        dut.close()
        srv.stop()
    print(f"100-point sweep 20 Hz..19 kHz through the JACK DUT, medians of {args.repeats}:")
    print(f"{'mode':<11} {'wall_s':>8} {'signal_s':>9} {'x real time':>11} {'worst dB':>9} "
          f"{'worst deg':>9} {'repeats':>7}")
    for freewheel, (wall, sig, db, deg, rep) in rows.items():
        print(f"{'freewheel' if freewheel else 'real time':<11} {wall:8.2f} {sig:9.2f} "
              f"{sig / wall:11.1f} {db:9.2e} {deg:9.2e} {rep:7d}")
    print(f"freewheel over real time: {rows[False][0] / rows[True][0]:.1f}x faster")
    if not args.no_suite:
        t0 = time.perf_counter()
        proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                               str(HERE.parent / "tests/instruments/test_jack.py"),
                               str(HERE.parent / "tests/instruments/test_soundcard.py")],
                              capture_output=True, text=True, cwd=HERE.parent)
        tail = proc.stdout.strip().splitlines()[-1] if proc.stdout.strip() else proc.stderr
        print(f"sound-card test suite: {time.perf_counter() - t0:.1f} s wall ({tail}), "
              f"exit {proc.returncode}")


if __name__ == "__main__":
    main()
