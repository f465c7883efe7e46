"""Engine cost against the simulation it drives, and the start-up time of `sweep --help`.

Run by hand (CI times nothing):  python bench/bench_engine.py [--repeats 5]

For each case, a 200-point sweep in both settling modes, measured in-process after a
warm-up: the sweep's wall time (the engine's own: null sink), and the raw simulator's
time for the same samples (the sweep's blocks recorded once, then played again through a
fresh instrument in the same process, no engine). The ratio is what the engine costs on
top of the physics. Cases: the nominal CD drive (alpha 10, delta 20 nm, 3 mN, 10 Hz-20 kHz,
10 settling + 20 integration periods, 4 harmonics, 90 kHz, seven channels), the issue's
case; and a sim:lti resonance with output noise (48 kHz, 10 Hz-10 kHz, two channels).
Prints medians over the repeats, measured in one run (this machine is shared and noisy).
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from sinelab.data.frf import ResponseSpec
from sinelab.instruments import open_instrument
from sinelab.sweep.plan import Integration, Settling, frequency_grid, make_plans
from sinelab.sweep.scheduler import Engine

CASES = {
    "cd-drive": dict(
        instrument={"kind": "sim:cd-drive", "alpha": 10.0, "delta": 2e-8},
        fs=90_000.0, channel="i", amplitude=3e-3, stop_hz=20_000.0,
        responses=(ResponseSpec("C", "o/e"), ResponseSpec("OL", "-o/u"),
                   ResponseSpec("PS", "e/i"), ResponseSpec("S", "u/i")), max_s=2.0),
    "sim:lti": dict(
        instrument={"kind": "sim:lti", "sample_rate_hz": 48000.0,
                    "numerator": [(2 * np.pi * 100.0) ** 2],
                    "denominator": [1, 2 * 0.05 * 2 * np.pi * 100.0, (2 * np.pi * 100.0) ** 2],
                    "delay_s": 2 / 48000.0, "noise_rms": 1e-4, "seed": 1},
        fs=48_000.0, channel="x", amplitude=1.0, stop_hz=10_000.0,
        responses=(ResponseSpec("H", "y/x"),), max_s=10.0),
}


class NullSink:
    def begin(self, plan):
        pass

    def point(self, plan, point):
        pass

    def end(self, plan, status):
        pass


class Recorder:
    """An instrument that keeps every block it is asked to play."""

    def __init__(self, inner):
        self.inner = inner
        self.blocks = []

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def run(self, excitation):
        self.blocks.append({k: v.copy() for k, v in excitation.items()})
        return self.inner.run(excitation)


def plans(case, mode):
    c = CASES[case]
    return make_plans(name="bench", sample_rate_hz=c["fs"], excitation_channel=c["channel"],
                      frequency_hz=frequency_grid(start_hz=10, stop_hz=c["stop_hz"], points=200),
                      amplitude=c["amplitude"],
                      settling=Settling(mode=mode, periods=10, max_s=c["max_s"]),
                      integration=Integration(periods=20, harmonics=4))


def sweep(case, mode):
    """Wall time of the sweep and its stats."""
    eng = Engine(open_instrument(CASES[case]["instrument"]), CASES[case]["responses"])
    t0 = time.perf_counter()
    stats = eng.run(plans(case, mode), NullSink())
    return time.perf_counter() - t0, stats


def played(case, mode):
    """The blocks the same sweep plays (deterministic: the simulators are seeded)."""
    rec = Recorder(open_instrument(CASES[case]["instrument"]))
    Engine(rec, CASES[case]["responses"]).run(plans(case, mode), NullSink())
    return rec.blocks


def replay(case, blocks):
    inst = open_instrument(CASES[case]["instrument"])
    t0 = time.perf_counter()
    for b in blocks:
        inst.run(b)
    return time.perf_counter() - t0


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    print(f"200-point sweeps, 10 settle + 20 integration periods, 4 harmonics; medians of "
          f"{args.repeats} runs")
    print(f"{'case':<10} {'mode':<9} {'signal_s':>9} {'blocks':>7} {'wall_s':>8} "
          f"{'simulator_s':>11} {'wall/sim':>9} {'x realtime':>10}")
    for case in CASES:
        sweep(case, "fixed")   # compile and warm caches
        for mode in ("fixed", "adaptive"):
            walls, sims = [], []
            stats = None
            blocks = played(case, mode)
            for _ in range(args.repeats):
                w, stats = sweep(case, mode)
                walls.append(w)
                sims.append(replay(case, blocks))
            w, s = statistics.median(walls), statistics.median(sims)
            ratios = statistics.median(a / b for a, b in zip(walls, sims))
            print(f"{case:<10} {mode:<9} {stats.signal_s:9.1f} {stats.blocks:7d} {w:8.3f} "
                  f"{s:11.3f} {ratios:9.2f} {stats.signal_s / w:10.0f}")
    exe = Path(sys.executable).with_name("sweep")
    times = []
    for _ in range(max(5, args.repeats)):
        t0 = time.perf_counter()
        subprocess.run([str(exe), "--help"], check=True, capture_output=True)
        times.append(time.perf_counter() - t0)
    print(f"sweep --help: median {statistics.median(times) * 1e3:.0f} ms over {len(times)} runs")


if __name__ == "__main__":
    main()
