"""The least the engine's data path can cost: the matrix products and bases of a 200-point
fixed sweep of the nominal drive, with no Python around them, against the raw simulator.

Run by hand:  python bench/bench_datapath.py

Every product is timed on contiguous synthetic arrays of the sweep's own shapes (7
channels; 4 distinct floor channels, single precision, at least 64 floor blocks per point,
as :mod:`sinelab.sweep.noise_floor` uses). The products are memory-bound: each reads the
record once, and the record is as large as what the simulator writes, so their sum bounds
from below what any engine that receives samples as arrays costs (issue 15's speed part).
"""

from __future__ import annotations

import time

import numpy as np

from bench_engine import CASES, Recorder, NullSink, plans
from sinelab.instruments import open_instrument
from sinelab.sweep.demod import Demodulator
from sinelab.sweep.scheduler import Engine

C, D = 7, 4


def datapath(plan, fs: float) -> dict[str, float]:
    tot = dict.fromkeys(("basis", "excitation", "check filters", "integration fit",
                         "floor blocks", "floor harmonics"), 0.0)
    rng = np.random.default_rng(0)
    for p in plan.points:
        n, nb = p.block_samples, p.integration_blocks
        chunk = p.settle_blocks_min + nb
        kf = max(64, 6 * nb + 8)
        data = rng.standard_normal((C, chunk * n))
        fit = np.ascontiguousarray(data[:, :nb * n])
        floor = [rng.standard_normal(kf * n).astype(np.float32) for _ in range(D)]
        harm = np.ascontiguousarray(data[:D, :8 * n])
        t = time.perf_counter()
        dem = Demodulator(p.frequency_hz, fs, n, p.harmonics_valid)
        filt = dem.check_filter()
        tot["basis"] += time.perf_counter() - t
        t = time.perf_counter()
        dem.excitation_blocks(1.0, np.arange(chunk) * 0.1)
        tot["excitation"] += time.perf_counter() - t
        t = time.perf_counter()
        data.reshape(C * chunk, n) @ filt
        tot["check filters"] += time.perf_counter() - t
        t = time.perf_counter()
        fit.reshape(C * nb, n) @ dem.basis.T
        tot["integration fit"] += time.perf_counter() - t
        f32 = filt.astype(np.float32)
        t = time.perf_counter()
        for x in floor:
            x.reshape(kf, n) @ f32
        tot["floor blocks"] += time.perf_counter() - t
        t = time.perf_counter()
        harm.reshape(D * 8, n) @ dem.basis.T
        tot["floor harmonics"] += time.perf_counter() - t
    return tot


def main() -> None:
    case = CASES["cd-drive"]
    plan = plans("cd-drive", "fixed")[0]
    rec = Recorder(open_instrument(case["instrument"]))
    Engine(rec, case["responses"]).run([plan], NullSink())
    sim = open_instrument(case["instrument"])
    t = time.perf_counter()
    for b in rec.blocks:
        sim.run(b)
    sim_s = time.perf_counter() - t
    datapath(plan, case["fs"])          # warm-up
    tot = datapath(plan, case["fs"])
    print("200-point fixed sweep of the nominal drive (10 settling + 20 integration periods)")
    print(f"{'raw simulator':<20} {sim_s:8.3f} s")
    for k, v in tot.items():
        print(f"{k:<20} {v:8.3f} s")
    s = sum(tot.values())
    print(f"{'sum':<20} {s:8.3f} s   ({s / sim_s:.1f}x the simulator)")


if __name__ == "__main__":
    main()
