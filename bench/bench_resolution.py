"""Auto resolution (issue 17) on systems nobody tuned for. Run by hand; CI times nothing.

    python bench/bench_resolution.py [--systems 16] [--seed 2027] [--parts family,mode47,measured,jumps]

Limits 1 dB / 10 deg, min_step_ratio 1.0001, the truth the exact ZOH response through
scipy.signal on a dense log grid (``tests/support/resolution_family.py``).

* family: random modal systems of ``settling_family`` (2 to 6 modes over three decades,
  damping 0.002..0.05, zeros near modes, slow lags), a coarse grid of 80 log points from
  5 Hz to 7 kHz, each placed inserting and stepping, noise-free and with output noise of
  1e-3 of the median |H| (told to the placement as the points' uncertainty). Per mode:
  the intervals whose true variation exceeds 2 x the limits (with noise, plus 5 standard
  uncertainties of the difference) among those that could still be split, the peaks
  (prominence 3 dB) measured more than 0.25 dB low, the count against the oracle (a
  greedy walk knowing the response), and against the fixed log grid of equal worst
  step: the fewest log points over the same range whose worst interval varies no more
  than the placement's worst, in points and in excitation time (each point timed as a
  plan times it: 20 periods of fixed settling and 10 of integration, at least 8 blocks).
* mode47: the issue's case, one mode at 47 Hz with zeta = 0.003 (10 Hz to 10 kHz, 60
  coarse points, min_step_ratio 1.0002): the log points needed for 1 dB and 10 deg
  everywhere, against the oracle and the placement.
* measured: the same mode measured by the engine (sim:lti at 48 kHz, adaptive settling at
  1e-4): points, excitation time, worst interval, peak.
* jumps: the hardening loop of ``tests/identify/test_hb_continuation.py`` swept up and down,
  a fixed log grid of ratio 1.002 against auto resolution (15 coarse points, monotonic,
  min_step_ratio 1.002) at 1 dB and at 0.15 dB: where each sweep jumps, points and
  excitation time; then a family of 18 loops (damping 0.03/0.05/0.08, force 0.3/0.5/0.7
  K delta, stiffening 1/3 K) at 1 dB, gliding between points and stepping abruptly:
  how many jump steps hold the fine grid's jump, and how wide they are.
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "support"))

import resolution_family as rf  # noqa: E402
from sinelab.sweep.plan import (Integration, Resolution, Settling, frequency_grid,  # noqa: E402
                                make_plans)
from sinelab.sweep.resolution import place  # noqa: E402

LIMITS = (1.0, 10.0)
MIN_RATIO = 1.0001


def resolution(monotonic, min_ratio=MIN_RATIO):
    return Resolution(mode="auto", max_step_db=LIMITS[0], max_step_deg=LIMITS[1],
                      min_step_ratio=min_ratio, max_points=100_000, monotonic=monotonic)


def grid_worst(d: rf.Dense, f_sorted) -> float:
    """The worst interval of a set of points: its true variation over the limits."""
    vdb, vdeg = d.interval_variation(f_sorted)
    return float(max(np.max(vdb) / LIMITS[0], np.max(vdeg) / LIMITS[1]))


def fixed_equal_worst(d: rf.Dense, f_lo, f_hi, worst: float) -> int:
    """The fewest log points from f_lo to f_hi whose worst interval is within ``worst``."""
    lo, hi = 2, 4
    while grid_worst(d, np.geomspace(f_lo, f_hi, hi)) > worst:
        lo, hi = hi, hi * 2
        if hi > 4_000_000:
            return hi
    while hi - lo > max(1, lo // 200):
        mid = (lo + hi) // 2
        if grid_worst(d, np.geomspace(f_lo, f_hi, mid)) > worst:
            lo = mid
        else:
            hi = mid
    return hi


def excitation_s(frequency_hz, fs, periods=20.0) -> float:
    """Excitation time of points timed as a plan times them (fixed settling of
    ``periods``, 10 periods of integration), s."""
    f = np.sort(np.asarray(frequency_hz, float))
    (plan,) = make_plans(name="t", sample_rate_hz=fs, excitation_channel="x", frequency_hz=f,
                         amplitude=1.0, settling=Settling(mode="fixed", periods=periods),
                         integration=Integration(periods=10, harmonics=1))
    return float(sum(plan.point_time_s(p) for p in plan.points))


def judge(d, f, grid, u=0.0, min_ratio=MIN_RATIO):
    return rf.judge(d, f, grid, LIMITS, min_ratio, u)


def part_family(n, seed):
    systems = rf.family(n, seed)
    grid = np.geomspace(*rf.F_SWEEP, 80)
    rng = np.random.default_rng(seed + 1)
    t0 = time.time()
    dens = [rf.Dense(s, rf.FS, *rf.F_SWEEP, ratio=1 + 2e-5) for s in systems]
    print(f"family: {n} systems (seed {seed}), dense truth in {time.time() - t0:.1f} s")
    for level in (0.0, 1e-3):
        for monotonic in (False, True):
            t0 = time.time()
            tot = dict(bad=0, n=0, peaks=0, low=0, pts=0, orc=0, fixed=0, t_auto=0.0,
                       t_fixed=0.0)
            ratios, fixed_ratios, worsts = [], [], []
            for d in dens:
                u = level * float(np.median(np.abs(d.h)))

                def evaluate(f, d=d, u=u):
                    h = d.at(f)
                    if u:
                        h = h + u * (rng.standard_normal(h.shape)
                                     + 1j * rng.standard_normal(h.shape)) / math.sqrt(2)
                    return h, np.full(h.shape, u)

                f, _ = place(grid, resolution(monotonic), evaluate)
                bad, nint, peaks, oracle, worst = judge(d, f, grid, u)
                n_fixed = fixed_equal_worst(d, *rf.F_SWEEP, worst)
                tot["bad"] += bad
                tot["n"] += nint
                tot["peaks"] += len(peaks)
                tot["low"] += sum(p > 0.25 for p in peaks)
                tot["pts"] += f.size
                tot["orc"] += oracle
                tot["fixed"] += n_fixed
                ta = excitation_s(f, rf.FS)
                tf = excitation_s(np.geomspace(*rf.F_SWEEP, n_fixed), rf.FS)
                tot["t_auto"] += ta
                tot["t_fixed"] += tf
                ratios.append(f.size / oracle)
                fixed_ratios.append(n_fixed / f.size)
                worsts.append(worst)
            mode = "stepping " if monotonic else "inserting"
            print(f"  noise {level:g} {mode}: intervals beyond 2 x limits {tot['bad']}/"
                  f"{tot['n']} ({100 * tot['bad'] / tot['n']:.3f} %), peaks > 0.25 dB low "
                  f"{tot['low']}/{tot['peaks']}, points {tot['pts']} = "
                  f"{tot['pts'] / tot['orc']:.2f} x oracle (per system "
                  f"{min(ratios):.2f}..{max(ratios):.2f}); worst step "
                  f"{np.median(worsts):.2f} x limit (median); fixed log grid of equal "
                  f"worst step: {tot['fixed']} points ({np.median(fixed_ratios):.1f} x, "
                  f"median per system), excitation {tot['t_fixed']:.0f} s against "
                  f"{tot['t_auto']:.0f} s ({tot['t_fixed'] / tot['t_auto']:.1f} x) "
                  f"[{time.time() - t0:.1f} s]")


def part_mode47():
    fs = 48_000.0
    system = rf.modal([(47.0, 0.003, 1.0)])
    f_lo, f_hi = 10.0, 10_000.0
    d = rf.Dense(system, fs, f_lo, f_hi, ratio=1 + 1e-5)
    grid = np.geomspace(f_lo, f_hi, 60)
    n_log = fixed_equal_worst(d, f_lo, f_hi, 1.0)
    oracle = d.oracle_count(grid, *LIMITS, 1.0002)
    wide = rf.Dense(system, fs, 1.0, 20_000.0, ratio=1 + 1e-5)
    n_wide = fixed_equal_worst(wide, 1.0, 20_000.0, 1.0)
    print(f"mode47: zeta 0.003 at 47 Hz, {f_lo:g} Hz..{f_hi:g} Hz: a log grid needs {n_log} "
          f"points for 1 dB / 10 deg everywhere ({n_wide} from 1 Hz to 20 kHz); the oracle "
          f"{oracle} (60-point coarse grid)")
    for monotonic in (False, True):
        f, _ = place(grid, resolution(monotonic, 1.0002), lambda x: (d.at(x), np.zeros(1)))
        bad, nint, peaks, _, worst = judge(d, f, grid, min_ratio=1.0002)
        n_fixed = fixed_equal_worst(d, f_lo, f_hi, worst)
        print(f"  {'stepping ' if monotonic else 'inserting'}: {f.size} points "
              f"({f.size / oracle:.2f} x oracle), worst step {worst:.2f} x limit, peak "
              f"{max(peaks):.3f} dB low, intervals beyond 2 x limits {bad}; a log grid of "
              f"that worst step: {n_fixed} points; excitation (20 + 10 periods a point) "
              f"{excitation_s(f, fs):.0f} s against {excitation_s(np.geomspace(f_lo, f_hi, n_fixed), fs):.0f} s")


def part_measured():
    from sinelab.data.frf import ResponseSpec
    from sinelab.instruments.lti import LTIInstrument
    from sinelab.sweep.scheduler import Engine
    from sinks import ListSink

    fs = 48_000.0
    system = rf.modal([(47.0, 0.003, 1.0)])
    f_lo, f_hi = 10.0, 10_000.0
    d = rf.Dense(system, fs, f_lo, f_hi, ratio=1 + 1e-5)
    grid = frequency_grid(start_hz=f_lo, stop_hz=f_hi, points=60)
    for monotonic in (False, True):
        plans = make_plans(name="m", sample_rate_hz=fs, excitation_channel="x",
                           frequency_hz=grid, amplitude=1.0,
                           settling=Settling(mode="adaptive", tolerance=1e-4, max_s=20.0),
                           integration=Integration(periods=10, harmonics=1),
                           resolution=resolution(monotonic, 1.0002))
        sink = ListSink()
        t0 = time.time()
        stats = Engine(LTIInstrument(system, fs), (ResponseSpec("H", "y/x"),)).run(plans, sink)
        pts = sink.only()
        f = np.array([p.frequency_hz for p in pts])
        h = np.array([p.response["H"] for p in pts])
        bad, nint, _, oracle, worst = judge(d, f, grid, min_ratio=1.0002)
        peak = d.peak_errors(f, h)
        err = np.max(np.abs(h / d.at(f) - 1))
        n_fixed = fixed_equal_worst(d, f_lo, f_hi, worst)
        print(f"measured ({'stepping' if monotonic else 'inserting'}, adaptive 1e-4): "
              f"{len(pts)} points, {stats.unsettled} unsettled, excitation "
              f"{stats.signal_s:.0f} s in {time.time() - t0:.1f} s wall; worst step "
              f"{worst:.2f} x limit, peak {max(peak):.3f} dB low, largest error {err:.1e}; "
              f"a log grid of that worst step: {n_fixed} points, at least "
              f"{excitation_s(np.geomspace(f_lo, f_hi, n_fixed), fs, periods=5):.0f} s "
              f"(5 + 10 periods a point, the shortest adaptive settling)")


def part_jumps():
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "sweep"))
    from test_resolution import AUTO_1DB, FINE, brackets, hardening_table, jumps, loop_table

    from sinelab.sweep.config import config_from_table
    from sinelab.sweep.measure import run_config

    folder = Path(tempfile.mkdtemp())
    runs = [("fixed 1.002", FINE)]
    for db in (1.0, 0.15):
        runs.append((f"auto {db:g} dB", {**AUTO_1DB, "max_step_db": db}))
    print("jumps: hardening loop (folds 69.66 Hz up, 48.72 Hz down), up-down, fixed settling "
          "0.5 s")
    for name, freq in runs:
        out = folder / f"{name.replace(' ', '_')}.h5"
        stats = run_config(config_from_table(hardening_table("h", freq)), out)
        j = jumps(out)
        print(f"  {name:<12}: up jumps after {j['up'][0]:.3f} Hz ({j['up'][1]} points), down "
              f"after {j['down'][0]:.3f} Hz ({j['down'][1]} points); excitation "
              f"{stats.signal_s:.0f} s")
    print("jumps over a family of loops (damping x force x stiffening), 1 dB / 10 deg: does "
          "the auto sweep's jump step hold the fine grid's, and how wide is it")
    from sinelab.sweep import resolution as res_mod

    gliding = res_mod.Placement.glides
    for glide in (True, False):
        if not glide:
            res_mod.Placement.glides = property(lambda self: False)
        held = n = 0
        widths = {"up": [], "down": []}
        points = {"fine": 0, "auto": 0}
        times = {"fine": 0.0, "auto": 0.0}
        for zeta in (0.03, 0.05, 0.08):
            for force in (0.3, 0.5, 0.7):
                for alpha in (1.0, 3.0):
                    got = {}
                    for name, freq in (("fine", FINE), ("auto", AUTO_1DB)):
                        out = folder / f"{name}.h5"
                        out.unlink(missing_ok=True)
                        st = run_config(config_from_table(
                            loop_table(name, freq, zeta, force, alpha)), out)
                        got[name] = (brackets(out), st.signal_s)
                    if got["fine"][0] is None or got["auto"][0] is None:
                        continue
                    for d in ("up", "down"):
                        a0, a1, na = got["auto"][0][d]
                        f0, f1, nf = got["fine"][0][d]
                        lo_a, hi_a = sorted((a0, a1))
                        lo_f, hi_f = sorted((f0, f1))
                        held += lo_a <= hi_f and lo_f <= hi_a
                        n += 1
                        widths[d].append(100 * math.log(hi_a / lo_a))
                        points["fine"] += nf
                        points["auto"] += na
                    times["fine"] += got["fine"][1]
                    times["auto"] += got["auto"][1]
        print(f"  {'gliding' if glide else 'abrupt '}: {held}/{n} jump steps hold the fine "
              f"grid's jump; step width up median {np.median(widths['up']):.2f} % (max "
              f"{max(widths['up']):.2f}), down median {np.median(widths['down']):.2f} % (max "
              f"{max(widths['down']):.2f}); points {points['auto']} against "
              f"{points['fine']}, excitation {times['auto']:.0f} s against "
              f"{times['fine']:.0f} s")
    res_mod.Placement.glides = gliding

def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--systems", type=int, default=16)
    ap.add_argument("--seed", type=int, default=2027)
    ap.add_argument("--parts", default="family,mode47,measured,jumps")
    a = ap.parse_args()
    parts = a.parts.split(",")
    if "family" in parts:
        part_family(a.systems, a.seed)
    if "mode47" in parts:
        part_mode47()
    if "measured" in parts:
        part_measured()
    if "jumps" in parts:
        part_jumps()


if __name__ == "__main__":
    main()
