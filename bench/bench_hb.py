"""Harmonic-balance prediction speed against simulating to steady state (issue 9). Run by
hand; CI times nothing.

    python bench/bench_hb.py [--repeats 3] [--sim-repeats 1] [--points 200]

The simulated CD drive (alpha = 10, delta = 20 nm), ``--points`` log-spaced frequencies
from 10 Hz to 5 kHz at the paper's three force levels 1, 3 and 9 mN (one up sweep per
level): the HB predictions (``predict_plan_hb``, continuation along each sweep, for a few
H), the DF predictions (``predict_plan``) for reference, and the simulator measuring the
same plans with ``run_config`` (noise-free; fixed settling of 100 periods and 40 of
integration, as the HB test's steady state, and the example config's adaptive settling).
Medians of the repeats; times per point and the ratio simulation / HB.

Both run on one core: the simulator is single-threaded numba, and OpenBLAS is set to one
thread here (``OPENBLAS_NUM_THREADS=1`` unless set) because its threads make the small
Newton systems (2H + 1 = 101 unknowns at H = 50) ten times slower on a busy 2-core machine.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import statistics
import tempfile
import tomllib
from pathlib import Path

from _timing import median_time

LEVELS = (0.001, 0.003, 0.009)


def config(points: int, amplitude: float, settling: str):
    from sinelab.sweep.config import config_from_table

    return config_from_table(tomllib.loads(f"""
        name = "bench-hb"
        [instrument]
        kind = "sim:cd-drive"
        alpha = 10.0
        delta = 2e-8
        [excitation]
        channel = "i"
        amplitude = {amplitude}
        [frequencies]
        start_hz = 10.0
        stop_hz = 5000.0
        points = {points}
        [settling]
        {settling}
        [integration]
        periods = {40 if "fixed" in settling else 20}
        harmonics = 4
        [responses]
        C = "o/e"
        PS = "e/i"
        """))


FIXED = 'mode = "fixed"\n        periods = 100'
ADAPTIVE = 'mode = "adaptive"\n        periods = 10\n        tolerance = 1e-4\n        max_s = 2.0'


def main():
    ap = argparse.ArgumentParser(description="HB prediction benchmark")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--sim-repeats", type=int, default=1)
    ap.add_argument("--points", type=int, default=200)
    args = ap.parse_args()
    from sinelab.identify.df.predict import predict_plan
    from sinelab.identify.hb.predict import predict_plan_hb
    from sinelab.instruments import open_instrument
    from sinelab.sweep.measure import run_config

    cfgs = [config(args.points, a, FIXED) for a in LEVELS]
    n = args.points * len(LEVELS)
    inst = open_instrument(cfgs[0].instrument)
    plans = [(c.plans()[0], c.responses) for c in cfgs]
    # warm up: numba kernels, imports
    predict_plan_hb(inst, plans[0][0], plans[0][1], harmonics=3)
    with tempfile.TemporaryDirectory() as tmp:
        run_config(config(3, 0.003, FIXED), Path(tmp) / "warm.h5")

    print(f"CD drive, {args.points} frequencies 10..5000 Hz x {len(LEVELS)} levels "
          f"({n} points); medians of {args.repeats} (simulation: {args.sim_repeats})")
    t_df, _ = median_time(lambda: [predict_plan(inst, p, r) for p, r in plans], args.repeats)
    print(f"  DF  predict_plan:          {t_df / n * 1e3:8.3f} ms per point")
    hb = {}
    for h in (5, 9, 25, 50):
        t, res = median_time(
            lambda h=h: [predict_plan_hb(inst, p, r, harmonics=h) for p, r in plans],
            args.repeats)
        iters = [s.iterations for _, sols in res for s in sols]
        ok = all(s.converged for _, sols in res for s in sols)
        hb[h] = t
        print(f"  HB  H = {h:2d}:                {t / n * 1e3:8.3f} ms per point "
              f"(Newton steps per point: median {statistics.median(iters):.0f}, "
              f"max {max(iters)}; all converged: {ok})")
    for label, settling in (("fixed 100 + 40 periods", FIXED),
                            ("adaptive, tol 1e-4    ", ADAPTIVE)):
        cs = [config(args.points, a, settling) for a in LEVELS]

        def sim(cs=cs):
            with tempfile.TemporaryDirectory() as tmp:
                total = 0.0
                for k, c in enumerate(cs):
                    stats = run_config(c, Path(tmp) / f"s{k}.h5")
                    total += getattr(stats, "signal_s", 0.0) or 0.0
                return total

        t_sim, _ = median_time(sim, args.sim_repeats)
        print(f"  sim {label}: {t_sim / n * 1e3:8.3f} ms per point; ratio sim / HB: "
              + ", ".join(f"H={h} {t_sim / t:.1f}x" for h, t in hb.items()))


if __name__ == "__main__":
    main()
