"""The benches' shared timer: the median wall time of repeated calls."""

from __future__ import annotations

import statistics
import time


def median_time(fn, repeats: int, *, warm: bool = False):
    """Median seconds of `repeats` calls of `fn` (after one untimed call if `warm`), and
    the last call's result."""
    if warm:
        fn()
    times = []
    out = None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out
