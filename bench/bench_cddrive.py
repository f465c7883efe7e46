"""Benchmarks of the simulated CD drive (issue 3). Run by hand; CI times nothing.

    python bench/bench_cddrive.py [--repeats 5] [--skip-equal-accuracy]

1. Simulator throughput, samples/s, of the full nonlinear drive (alpha = 10, delta = 20 nm)
   with all seven channels recorded, single core, in 1 s blocks; with and without sensor
   noise; against scipy.signal.dlsim of the same loop's linear limit (alpha = 10,
   delta = 0) as one closed-loop state space with the same seven outputs, in the same run.
2. A 200-point sweep 10 Hz..20 kHz, 10 settle + 20 integration periods per point (fixed),
   of the nonlinear drive at 90 kHz, written to HDF5: signal seconds per wall second, and
   the peak resident memory of the process that ran it.
3. Measurement time at equal accuracy: adaptive settling against the shortest fixed
   settling schedule that reaches the same worst-point error, on the nominal drive and on
   its linear limits (noise-free; each point's reference is its own steady state: the
   simulation continued 500 periods from the point's final state, see equal_accuracy).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

FS = 90_000.0


def throughput(repeats: int):
    from sinelab.instruments import open_instrument

    n = int(FS)
    t = np.arange(n) / FS
    x = 3e-3 * np.sin(2 * np.pi * 40 * t) + 1e-3 * np.sin(2 * np.pi * 1234.5 * t)
    out = {}
    for label, cfg in (("nonlinear, noise-free", {}), ("nonlinear, sensor noise 1 nm", {"noise_rms": 1e-9})):
        inst = open_instrument({"kind": "sim:cd-drive", "alpha": 10.0, "delta": 2e-8, **cfg})
        inst.run({"i": x})  # compile / load the kernel
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            inst.run({"i": x})
            times.append(time.perf_counter() - t0)
        out[label] = n / statistics.median(times)
    # scipy.signal.dlsim on the linear limit, same loop, same 7 outputs
    from scipy import signal

    lin = open_instrument({"kind": "sim:cd-drive", "alpha": 10.0, "delta": 0.0})
    a, b, c, d = closed_loop_ss(lin)
    nd = 20_000
    ref = lin.run({"i": x[:nd]})
    times = []
    for _ in range(max(1, repeats // 2)):
        t0 = time.perf_counter()
        _, yd, _ = signal.dlsim((a, b, c, d, 1.0 / FS), x[:nd])
        times.append(time.perf_counter() - t0)
    out["scipy dlsim, linear limit"] = nd / statistics.median(times)
    # and the simulator on the same linear loop (same run)
    lin.reset()
    lin.run({"i": x})
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        lin.run({"i": x})
        times.append(time.perf_counter() - t0)
    out["sinelab, linear limit"] = n / statistics.median(times)
    err = np.max(np.abs(yd[:, 2] - ref.data["o"])) / np.max(np.abs(ref.data["o"]))
    return out, err


def closed_loop_ss(inst):
    """The drive's linear limit as one discrete state space, input i, outputs
    i, e, o, u, y, phi_in, phi_out (built from the discretised blocks with scipy)."""
    from scipy import signal

    prog = inst.program
    alpha = inst.model.p["alpha"]

    def ss(name):
        d = prog.discrete[name]
        bz, az = signal.sos2tf(d.sos)
        bz = np.concatenate((np.zeros(d.delay_samples), bz))
        az = np.concatenate((az, np.zeros(d.delay_samples)))
        return signal.tf2ss(bz, az)

    (ap, bp, cp, dp), (aa, ba, ca, da), (an, bn, cn, dn) = ss("P"), ss("C_add"), ss("C_nom")
    assert abs(dp[0, 0]) == 0.0
    np_, na, nn = ap.shape[0], aa.shape[0], an.shape[0]
    # y = cp xp; e = -y; w = alpha e; v = ca xa + da w; ev = e + v; o = cn xn + dn ev; u = o + i
    n = np_ + na + nn
    sp, sa, sn = slice(0, np_), slice(np_, np_ + na), slice(np_ + na, n)
    e_x = np.zeros((1, n)); e_x[0, sp] = -cp[0]
    w_x = alpha * e_x
    v_x = da[0, 0] * w_x.copy(); v_x[0, sa] += ca[0]
    ev_x = e_x + v_x
    o_x = dn[0, 0] * ev_x.copy(); o_x[0, sn] += cn[0]
    u_x, u_i = o_x, 1.0
    A = np.zeros((n, n))
    B = np.zeros((n, 1))
    A[sp, sp] = ap
    A[sp] += bp @ u_x
    B[sp, 0] = bp[:, 0] * u_i
    A[sa, sa] = aa
    A[sa] += ba @ w_x
    A[sn, sn] = an
    A[sn] += bn @ ev_x
    y_x = np.zeros((1, n)); y_x[0, sp] = cp[0]
    C = np.vstack((np.zeros((1, n)), e_x, o_x, u_x, y_x, e_x, w_x))
    D = np.array([[1.0], [0.0], [0.0], [1.0], [0.0], [0.0], [0.0]])
    return A, B, C, D


SWEEP_SCRIPT = r'''
import json, resource, sys, time, tomllib
from pathlib import Path
from sinelab.sweep.config import config_from_table
from sinelab.sweep.measure import run_config
noise = float(sys.argv[2])
table = {"name": "bench", "instrument": {"kind": "sim:cd-drive", "alpha": 10.0, "delta": 2e-8,
         "noise_rms": noise},
         "excitation": {"channel": "i", "amplitude": 3e-3},
         "frequencies": {"start_hz": 10.0, "stop_hz": 20000.0, "points": 200},
         "settling": {"mode": "fixed", "periods": 10},
         "integration": {"periods": 20, "harmonics": 4},
         "responses": {"C": "o/e", "OL": "-o/u", "PS": "e/i", "S": "u/i"}}
cfg = config_from_table(table)
out = Path(sys.argv[1])
run_config(cfg, out.with_suffix(".warm.h5"), overwrite=True)   # compile, warm caches
t0 = time.perf_counter()
stats = run_config(cfg, out, overwrite=True)
wall = time.perf_counter() - t0
print(json.dumps({"signal_s": stats.signal_s, "wall_s": wall, "instrument_s": stats.instrument_s,
                  "maxrss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
'''


def sweep_speed(repeats: int):
    rows = {}
    tmp = Path(tempfile.mkdtemp())
    for noise in (0.0, 1e-9):
        runs = []
        for _ in range(repeats):
            r = subprocess.run([sys.executable, "-c", SWEEP_SCRIPT, str(tmp / "s.h5"), str(noise)],
                               check=True, capture_output=True, text=True)
            runs.append(json.loads(r.stdout.strip().splitlines()[-1]))
        rows[noise] = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
    return rows


def equal_accuracy(integration_periods=20, adaptive_min_periods=5.0, tolerance=1e-4,
                   cases=None, judged=("C", "OL", "PS")):
    """Worst-point settling error and excitation time: adaptive vs the shortest fixed
    schedule that reaches the same worst-point error (noise-free).

    The error of a point is measured against its own steady state: when the point is
    done, a copy of the simulated drive (state and excitation phase included) keeps
    running at that frequency for 500 more periods and is measured again. That is the
    noise-free reference of the point given its history, which matters for the nonlinear
    drive, whose steady state depends on where the sweep came from.
    """
    import copy

    from sinelab.data.frf import ResponseSpec
    from sinelab.instruments import open_instrument
    from sinelab.sweep.plan import Integration, Settling, frequency_grid, make_plans
    from sinelab.sweep.scheduler import Engine

    resp = (ResponseSpec("C", "o/e"), ResponseSpec("OL", "-o/u"), ResponseSpec("PS", "e/i"))
    freqs = frequency_grid(start_hz=10, stop_hz=5000, points=50)
    integ = Integration(periods=integration_periods, harmonics=2)

    class ReferenceSink:
        def __init__(self, engine):
            self.engine = engine
            self.errors = []

        def begin(self, plan):
            pass

        def point(self, plan, point):
            twin = Engine(copy.deepcopy(self.engine.instrument), resp)
            twin.theta = self.engine.theta
            (ref_plan,) = make_plans(name="ref", sample_rate_hz=FS, excitation_channel="i",
                                     frequency_hz=np.array([point.frequency_hz]),
                                     amplitude=point.amplitude, integration=integ,
                                     settling=Settling(mode="fixed", periods=500))
            ref = twin.measure_point(ref_plan, ref_plan.points[0])
            self.errors.append(max(abs(point.response[r] / ref.response[r] - 1)
                                   for r in judged))

        def end(self, plan, status):
            pass

    def run(cfg, settling, amplitude=3e-3):
        inst = open_instrument({"kind": "sim:cd-drive", **cfg})
        plans = make_plans(name="a", sample_rate_hz=FS, excitation_channel="i",
                           frequency_hz=freqs, amplitude=amplitude, settling=settling,
                           integration=integ)
        engine = Engine(inst, resp)
        sink = ReferenceSink(engine)
        stats = engine.run(plans, sink)
        return max(sink.errors), stats.signal_s

    out = []
    cases = cases or (("linear low (alpha 0)", {"alpha": 0.0}),
                      ("linear high (alpha 10, delta 0)", {"alpha": 10.0, "delta": 0.0}),
                      ("nominal (alpha 10, delta 20 nm)", {"alpha": 10.0, "delta": 2e-8}))
    for label, cfg in cases:
        err_a, t_a = run(cfg, Settling(mode="adaptive", periods=adaptive_min_periods,
                                       tolerance=tolerance, max_s=5.0))
        best = None
        for periods in (1, 2, 3, 5, 7, 10, 15, 20, 30, 50, 70, 100, 150, 200, 300, 500):
            err_f, t_f = run(cfg, Settling(mode="fixed", periods=periods))
            if err_f <= err_a:
                best = (periods, t_f, err_f)
                break
        out.append((label, t_a, err_a, best))
    return out


def main():
    ap = argparse.ArgumentParser(description="CD-drive simulator benchmarks")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--skip-equal-accuracy", action="store_true")
    args = ap.parse_args()
    rates, err = throughput(args.repeats)
    print(f"1. simulator throughput, 1 s blocks, all 7 channels recorded, medians of {args.repeats}")
    for k, v in rates.items():
        print(f"   {k:<32} {v / 1e6:8.2f} M samples/s")
    print(f"   sinelab / dlsim on the linear limit: {rates['sinelab, linear limit'] / rates['scipy dlsim, linear limit']:.0f}x"
          f"   (the two agree to {err:.1e} relative on o)")
    rows = sweep_speed(args.repeats)
    print(f"2. 200-point sweep 10 Hz..20 kHz, 10 + 20 periods, nonlinear drive, to HDF5, medians of {args.repeats}")
    for noise, r in rows.items():
        print(f"   noise_rms {noise:g} m: {r['signal_s']:.1f} s of signal in {r['wall_s']:.3f} s wall "
              f"({r['signal_s'] / r['wall_s']:.0f}x real time; instrument {r['instrument_s']:.3f} s), "
              f"peak RSS {r['maxrss_mb']:.0f} MB")
    if not args.skip_equal_accuracy:
        print("3. equal accuracy: adaptive vs the shortest fixed schedule with the same worst error")
        print("   (integration 10 periods for both; adaptive with tolerance 1e-4 and no minimum "
              "settling beyond the first block; fixed schedules of 1..500 settle periods)")
        rows = list(equal_accuracy(10, 0.0, 1e-4))
        print("   judged on C, PS (OL = -o/u divides by u = o + i, which nearly cancels where the "
              "loop gain is high: it amplifies the drive's tiny quasi-periodic wandering)")
        rows += [(label + ", C and PS only", *rest) for label, *rest in equal_accuracy(
            10, 0.0, 1e-4, judged=("C", "PS"),
            cases=(("nominal (alpha 10, delta 20 nm)", {"alpha": 10.0, "delta": 2e-8}),))]
        for label, t_a, err_a, best in rows:
            if best is None:
                print(f"   {label}: adaptive {t_a:.2f} s, worst error {err_a:.1e}; no fixed schedule up to 500 periods reaches it")
            else:
                p, t_f, err_f = best
                print(f"   {label}: adaptive {t_a:.2f} s (worst error {err_a:.1e}); fixed {p} periods "
                      f"{t_f:.2f} s (worst error {err_f:.1e}); fixed/adaptive = {t_f / t_a:.1f}")


if __name__ == "__main__":
    main()
