"""Describing-function prediction speed (issue 4). Run by hand; CI times nothing.

    python bench/bench_predict.py [--repeats 7]

Predictions with all solutions for 1000 frequencies x 10 excitation amplitudes: the CD
drive (nominal dead zone; unique solutions) and a hardening loop with a jump band (three
solutions), with the closed-form describing function and, where available, the numerical
one of sinelab.identify.df.numerical for the same nonlinearity given as a plain function.
Medians of the repeats, measured in one run.
"""

from __future__ import annotations

import argparse

import numpy as np
from _timing import median_time


def main():
    ap = argparse.ArgumentParser(description="DF prediction benchmark")
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args()
    from sinelab.identify.df.describing import linearise, predict_responses, solve
    from sinelab.data.frf import ResponseSpec
    from sinelab.instruments import open_instrument
    from sinelab.instruments.loop import LoopInstrument

    import sys
    from pathlib import Path

    tests = Path(__file__).resolve().parents[1] / "tests"
    sys.path[:0] = [str(tests / "identify"), str(tests / "support")]   # test_describing, sinks
    from test_describing import hardening_loop

    cd = open_instrument({"kind": "sim:cd-drive"})
    hard = LoopInstrument(hardening_loop(), 20_000.0)
    cases = [("CD drive, 10..5000 Hz, 0.3..30 mN", cd, np.geomspace(10, 5000, 1000),
              np.geomspace(3e-4, 3e-2, 10), "i", [ResponseSpec("PS", "e/i"), ResponseSpec("C", "o/e")]),
             ("hardening loop, 80..200 Hz, 0.01..0.1 N", hard, np.linspace(80, 200, 1000),
              np.geomspace(0.01, 0.1, 10), "i", [ResponseSpec("H", "x/i")])]
    print(f"1000 frequencies x 10 amplitudes, all solutions; medians of {args.repeats}")
    for label, inst, f, amps, exc, resp in cases:
        nl = inst.loop.nonlinearity.nonlinearity

        def run(nonlin=nl):
            lin = linearise(inst.loop, inst.program, f, excitation=exc)
            sol = solve(lin, nonlin, amps)
            predict_responses(lin, sol.gain, resp)
            return sol

        t, sol = median_time(run, args.repeats, warm=True)
        print(f"  {label}: closed-form DF {t * 1e3:7.1f} ms "
              f"({t / (f.size * amps.size) * 1e6:.2f} us per point); solutions per point: "
              f"max {sol.count.max()}, {int((sol.count > 1).sum())} points with several")
        try:
            from sinelab.identify.df.numerical import describing_function
        except ImportError:
            continue
        user = lambda x, nl=nl: nl.phi(x)  # the same nonlinearity as a plain function
        num = lambda a, user=user: describing_function(user, a)
        t_num, sol_n = median_time(lambda: run(num), max(1, args.repeats // 2), warm=True)
        same = np.nanmax(np.abs(sol_n.amplitude - sol.amplitude) / sol.amplitude)
        print(f"  {label}: numerical DF   {t_num * 1e3:7.1f} ms; solutions differ by "
              f"{same:.1e} relative")


if __name__ == "__main__":
    main()
