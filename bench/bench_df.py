"""Numerical describing functions: sinelab.identify.df.numerical against python-control.

The same user function, a dead zone written as a plain lambda (``alpha = 2, delta = 0.5``),
for 10, 100 and 1000 amplitudes from just above delta (0.51) to 10 delta: wall time of
``sinelab.identify.df.numerical.describing_function`` (default, ``odd=True``, and with the kinks
passed as ``breakpoints``) and of ``control.describing_function`` (a 100-point rectangle
rule, one Python call per sample), the worst relative error of each against the closed
form, and the speed ratio. Also the ideal relay ``sign(x)`` and a saturation.

Run by hand (CI times nothing):  python bench/bench_df.py [--repeats 5]
Prints medians over the repeats, measured in one run (this machine is shared and noisy).
"""

from __future__ import annotations

import argparse

import numpy as np

from _timing import median_time

from sinelab.identify.df.numerical import describing_function
from sinelab.instruments.models import DeadZone, Saturation


def worst_rel(got, truth):
    got, truth = np.asarray(got), np.asarray(truth)
    return float(np.max(np.abs(got - truth) / np.abs(truth)))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)
    import control

    alpha, delta = 2.0, 0.5
    cases = {
        "deadzone": (lambda x: alpha * np.sign(x) * np.maximum(np.abs(x) - delta, 0.0),
                     DeadZone(alpha, delta).describing_function, [-delta, delta]),
        "saturation": (lambda x: np.clip(alpha * x, -1.0, 1.0),
                       Saturation(alpha, 1.0).describing_function, [-0.5, 0.5]),
        "relay": (lambda x: np.sign(x), lambda a: 4.0 / (np.pi * np.asarray(a)), None),
    }
    print(f"median of {args.repeats} repeats; error = max |N - N_exact| / |N_exact|")
    head = (f"{'function':<11}{'n':>5}  {'method':<24}{'time':>10}  {'per amp':>9}"
            f"  {'samples/amp':>11}  {'error':>8}  {'vs control':>10}")
    print(head)
    print("-" * len(head))
    for fname, (phi, exact, bp) in cases.items():
        for n in (10, 100, 1000):
            a = np.linspace(1.02 * delta, 10 * delta, n)
            truth = exact(a)
            t_pc, v_pc = median_time(lambda: control.describing_function(phi, a), args.repeats)
            rows = [("python-control (100 pts)", t_pc, None, worst_rel(v_pc, truth))]
            variants = {"sinelab": {}, "sinelab odd=True": {"odd": True}}
            if bp is not None:
                variants["sinelab breakpoints"] = {"breakpoints": bp, "odd": True}
            for label, kw in variants.items():
                t, r = median_time(lambda: describing_function(phi, a, full_output=True, **kw),
                                   args.repeats)
                rows.append((label, t, r.evaluations / n, worst_rel(r.value, truth)))
            for label, t, samples, err in rows:
                ratio = "" if samples is None else f"{t_pc / t:9.1f}x"
                sm = "100" if samples is None else f"{samples:.0f}"
                print(f"{fname:<11}{n:>5}  {label:<24}{t * 1e3:8.2f}ms  {t / n * 1e6:7.1f}us"
                      f"  {sm:>11}  {err:8.1e}  {ratio:>10}")
        print()


if __name__ == "__main__":
    main()
