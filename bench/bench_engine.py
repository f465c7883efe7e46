"""Engine overhead: a 200-point stepped-sine sweep of sim:lti, wall time against the time
spent inside the instrument, and the start-up time of `sweep --help`.

Run by hand (CI times nothing):  python bench/bench_engine.py [--repeats 5]
Prints medians over the repeats, measured in one run (this machine is shared and noisy).
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from sinelab.data.frf import ResponseSpec
from sinelab.instruments import open_instrument
from sinelab.sweep.plan import Integration, Settling, frequency_grid, make_plans
from sinelab.sweep.scheduler import Engine


class NullSink:
    def begin(self, plan):
        pass

    def point(self, plan, point):
        pass

    def end(self, plan, status):
        pass


def instrument():
    wn, zeta = 2 * np.pi * 100.0, 0.05
    return open_instrument({"kind": "sim:lti", "sample_rate_hz": 48000.0,
                            "numerator": [wn * wn], "denominator": [1, 2 * zeta * wn, wn * wn],
                            "delay_s": 2 / 48000.0, "noise_rms": 1e-4, "seed": 1})


def plans(mode):
    return make_plans(name="bench", sample_rate_hz=48000.0, excitation_channel="x",
                      frequency_hz=frequency_grid(start_hz=10, stop_hz=10_000, points=200),
                      amplitude=1.0, settling=Settling(mode=mode, periods=10),
                      integration=Integration(periods=20, harmonics=4))


def one_run(mode, to_file: Path | None):
    inst = instrument()
    ps = plans(mode)
    if to_file is None:
        sink = NullSink()
        t0 = time.perf_counter()
        stats = Engine(inst, [ResponseSpec("H", "y/x")]).run(ps, sink)
        return stats, time.perf_counter() - t0
    from sinelab.data.store import ChannelInfo, Store, StoreSink, SweepLayout

    layout = SweepLayout(channels=(ChannelInfo("x", "V"), ChannelInfo("y", "V")),
                         responses=(ResponseSpec("H", "y/x"),), flags=("excess_scatter",),
                         harmonics=4, excitation_channel="x", excitation_unit="V")
    if to_file.exists():
        to_file.unlink()
    t0 = time.perf_counter()
    with Store(to_file, "w") as store:
        stats = Engine(inst, [ResponseSpec("H", "y/x")]).run(ps, StoreSink(store, layout, {}))
    return stats, time.perf_counter() - t0


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    one_run("fixed", None)  # compile and warm caches
    tmp = Path(tempfile.mkdtemp()) / "bench.h5"
    print(f"200-point sweep of sim:lti at 48 kHz, 10 Hz..10 kHz, 10 settle + 20 integration "
          f"periods, 4 harmonics; medians of {args.repeats} runs")
    print(f"{'mode':<10} {'sink':<6} {'signal_s':>9} {'wall_s':>8} {'instr_s':>8} "
          f"{'overhead_s':>10} {'wall/instr':>10} {'x realtime':>10} {'blocks':>7}")
    for mode in ("fixed", "adaptive"):
        for sink in ("null", "hdf5"):
            rows = [one_run(mode, tmp if sink == "hdf5" else None) for _ in range(args.repeats)]
            wall = statistics.median(r[1] for r in rows)
            inst_s = statistics.median(r[0].instrument_s for r in rows)
            sig = rows[0][0].signal_s
            print(f"{mode:<10} {sink:<6} {sig:9.2f} {wall:8.3f} {inst_s:8.3f} "
                  f"{wall - inst_s:10.3f} {wall / inst_s:10.2f} {sig / wall:10.0f} "
                  f"{rows[0][0].blocks:7d}")
    exe = Path(sys.executable).with_name("sweep")
    times = []
    for _ in range(max(5, args.repeats)):
        t0 = time.perf_counter()
        subprocess.run([str(exe), "--help"], check=True, capture_output=True)
        times.append(time.perf_counter() - t0)
    print(f"sweep --help: median {statistics.median(times) * 1e3:.0f} ms over {len(times)} runs")


if __name__ == "__main__":
    main()
