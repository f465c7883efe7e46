"""Per-point verdicts on systems nobody tuned for (issue 15). Run by hand; CI times nothing.

    python bench/bench_settling.py [--systems 16] [--seed 2026] [--parts family,fixed,linear,coverage,drive]

* family: the torture family of ``tests/support/settling_family.py`` (random modal systems, 2..6
  modes over three decades, slow real poles, zeros near modes), noise-free and with output
  noise of 1e-5 and 1e-3 of the median response, adaptive settling at tolerance 1e-4,
  max_s 20: the false-claim rate (settled, yet off by more than 3 x tolerance + 3.5 u), the
  share of points settled, the share of good noise-free points (within 3 x tolerance)
  carrying a flag or an unsettled verdict, the coverage of 1.73 u (against the same point
  replayed noise-free from the same state), and the excitation time against the oracle
  (per point, the shortest settling after which it stays within the tolerance, found with
  the simulator's twin).
* fixed: noise-free, each system's adaptive sweep against the shortest fixed schedule
  (settling periods 5, 10, 20, ...) with the same worst error.
* linear: flags on good points of the noise-free shipped linear sweeps (demo without its
  noise, resonance.toml, both linear limits of the drive).
* coverage: |H - H_noise-free| <= 1.73 u on sim:lti with output noise, and on C, PS, OL, S
  of both linear limits of the drive with 1 nm sensor noise (fixed settling, 200 points).
* drive: adaptive settling on the drive against the oracle (its own steady state: the twin
  continued 500 periods).
"""

from __future__ import annotations

import argparse
import copy
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "support"))

import settling_family as sf  # noqa: E402
from sinks import ListSink  # noqa: E402

TOL = 1e-4
LEVELS = (0.0, 1e-5, 1e-3)


def part_family(n_systems: int, seed: int):
    systems = sf.family(n_systems, seed)
    tot = dict(points=0, false=0, settled=0)
    by_level = {lvl: dict(points=0, false=0, settled=0, worst=0.0) for lvl in LEVELS}
    good = good_flagged = good_unsettled = 0
    cov_n = cov_in = 0
    t_meas = {lvl: 0.0 for lvl in LEVELS}
    t_orc = {lvl: 0.0 for lvl in LEVELS}
    t0 = time.time()
    examples = []
    for i, s in enumerate(systems):
        for lvl in LEVELS:
            r = sf.sweep(s, noise_level=lvl, seed=i)
            fc = r.false_claims(TOL)
            b = by_level[lvl]
            b["points"] += len(r.h)
            b["false"] += int(fc.sum())
            b["settled"] += int(r.settled.sum())
            if fc.any():
                b["worst"] = max(b["worst"], float(np.max(r.error[fc])))
                k = int(np.flatnonzero(fc)[np.argmax(r.error[fc])])
                examples.append(f"system {i} noise {lvl:g}: {r.frequency_hz[k]:.1f} Hz off by "
                                f"{r.error[k]:.1e} (u/|H| {r.u[k] / abs(r.truth[k]):.1e}, "
                                f"estimated transient {r.transient[k]:.1e})")
            if lvl == 0.0:
                g = r.error <= 3 * TOL
                good += int(g.sum())
                good_flagged += int((g & r.flagged).sum())
                good_unsettled += int((g & ~r.settled).sum())
            else:
                h0 = sf.replay(r)
                inside = np.abs(r.h - h0) <= 1.73 * r.u
                cov_n += inside.size
                cov_in += int(inside.sum())
            orc = sf.oracle(r, TOL)
            t_meas[lvl] += sf.block_seconds(r.plan, r.settle_blocks)
            t_orc[lvl] += sf.block_seconds(r.plan, np.minimum(orc, [p.settle_blocks_max for p
                                                                     in r.plan.points]))
        print(f"   system {i + 1}/{n_systems}: {len(s.modes)} modes, {len(s.lags)} lags "
              f"({time.time() - t0:.0f} s)", flush=True)
    for k in tot:
        tot[k] = sum(b[k] for b in by_level.values())
    print(f"   {tot['points']} points over {n_systems} systems x {len(LEVELS)} noise levels")
    for lvl, b in by_level.items():
        print(f"   noise {lvl:g}: false claims {b['false']}/{b['points']} "
              f"({b['false'] / b['points']:.2%}; worst {b['worst']:.1e}), settled "
              f"{b['settled'] / b['points']:.1%}, excitation {t_meas[lvl]:.1f} s vs oracle "
              f"{t_orc[lvl]:.1f} s ({t_meas[lvl] / t_orc[lvl]:.2f}x)")
    print(f"   all: false-claim rate {tot['false'] / tot['points']:.2%}, settled "
          f"{tot['settled'] / tot['points']:.1%}")
    print(f"   good noise-free points (within 3 x tol) with a flag: {good_flagged}/{good} "
          f"({good_flagged / max(good, 1):.1%}); unsettled: {good_unsettled}/{good}")
    print(f"   coverage of 1.73 u (noisy runs vs their noise-free replay): "
          f"{cov_in / max(cov_n, 1):.3f} over {cov_n} points")
    for e in examples[:8]:
        print("     " + e)


def part_fixed(n_systems: int, seed: int):
    systems = sf.family(n_systems, seed)
    ratios = []
    for i, s in enumerate(systems):
        r = sf.sweep(s)
        worst = float(r.error.max())
        t_a = sf.block_seconds(r.plan, r.settle_blocks)
        found = None
        for periods in (5, 10, 20, 40, 80, 160, 320, 640, 1280, 2560):
            rf = sf.sweep(s, plans=sf.fixed_plans(periods))
            if rf.error.max() <= worst:
                found = (periods, sf.block_seconds(rf.plan, rf.settle_blocks))
                break
        if found is None:
            print(f"   system {i}: adaptive {t_a:.1f} s, worst {worst:.1e}: no fixed schedule "
                  "up to 2560 periods reaches it")
            continue
        ratios.append(found[1] / t_a)
        print(f"   system {i}: adaptive {t_a:.1f} s, worst {worst:.1e}; fixed {found[0]} "
              f"periods {found[1]:.1f} s: fixed/adaptive {found[1] / t_a:.1f}", flush=True)
    if ratios:
        print(f"   fixed/adaptive at equal worst error: median {np.median(ratios):.1f}, "
              f"least {min(ratios):.1f} over {len(ratios)} systems")


def part_linear():
    from sinelab.data import shipped_path
    from sinelab.instruments import open_instrument
    from sinelab.sweep.config import load_config

    for name, overrides in (("demo.toml", {"noise_rms": 0.0}), ("resonance.toml", {}),
                            ("cd-linear-low.toml", {}), ("cd-linear-high.toml", {})):
        cfg = load_config(shipped_path(f"examples/{name}"))
        inst_cfg = dict(cfg.instrument, **overrides)
        (plan,) = cfg.plans()
        inst = open_instrument(inst_cfg)
        eng = sf.TwinEngine(inst, cfg.responses)
        sink = ListSink()
        eng.run([plan], sink)
        pts = sink.only()
        flagged = np.array([any(p.flags.values()) for p in pts])
        settled = np.array([p.settled for p in pts])
        for r, ref in sf.shipped_truth(cfg, inst_cfg, plan).items():
            h = np.array([p.response[r] for p in pts])
            good = np.abs(h / ref - 1) <= 3 * cfg.settling.tolerance
            print(f"   {name} {r}: {int(good.sum())}/{len(pts)} within 3 x tol; of those "
                  f"flagged {int((good & flagged).sum())}, unsettled "
                  f"{int((good & ~settled).sum())}")


def part_coverage():
    from sinelab.data import shipped_path
    from sinelab.sweep.config import config_from_table, load_config
    from sinelab.sweep.scheduler import Engine
    from sinelab.instruments import open_instrument

    def fixed_run(cfg, inst_cfg):
        (plan,) = cfg.plans()
        sink = ListSink()
        with open_instrument(inst_cfg) as inst:
            Engine(inst, cfg.responses).run([plan], sink)
        return sink.only()

    cases = []
    lti = {"name": "noisy", "instrument": {"kind": "sim:lti", "sample_rate_hz": 10000.0,
                                           "numerator": [394784.176], "denominator": [1.0, 62.83, 394784.176],
                                           "delay_s": 3e-4, "noise_rms": 0.02, "seed": 7},
           "excitation": {"channel": "x", "amplitude": 1.0},
           "frequencies": {"start_hz": 20.0, "stop_hz": 1500.0, "points": 200},
           "settling": {"mode": "fixed", "periods": 200},
           "integration": {"periods": 20, "harmonics": 1}, "responses": {"H": "y/x"}}
    cases.append(("sim:lti, output noise 0.02", config_from_table(lti), lti["instrument"]))
    for name in ("cd-linear-low.toml", "cd-linear-high.toml"):
        base = load_config(shipped_path(f"examples/{name}"))
        t = dict(base.raw)
        t["frequencies"] = {"start_hz": 10.0, "stop_hz": 5000.0, "points": 200}
        t["settling"] = {"mode": "fixed", "periods": 20}
        t["responses"] = {"C": "o/e", "PS": "e/i", "OL": "-o/u", "S": "u/i"}
        t["instrument"] = dict(t["instrument"], noise_rms=1e-9)
        cases.append((f"{name}, sensor noise 1 nm", config_from_table(t), t["instrument"]))
    for label, cfg, inst_cfg in cases:
        noisy = fixed_run(cfg, inst_cfg)
        clean = fixed_run(cfg, dict(inst_cfg, noise_rms=0.0))
        for r in cfg.responses:
            h = np.array([p.response[r.name] for p in noisy])
            h0 = np.array([p.response[r.name] for p in clean])
            u = np.array([p.response_uncertainty[r.name] for p in noisy])
            ratio = np.abs(h - h0) / u
            print(f"   {label} {r.name}: coverage {np.mean(ratio <= 1.73):.3f}, "
                  f"mean |dH|^2/u^2 {np.mean(ratio ** 2):.2f} ({len(h)} points)")


def part_drive():
    from sinelab.data.frf import ResponseSpec
    from sinelab.instruments import open_instrument
    from sinelab.sweep.plan import Integration, Settling, frequency_grid, make_plans

    resp = (ResponseSpec("C", "o/e"), ResponseSpec("PS", "e/i"))
    for label, cfg in (("linear low", {"alpha": 0.0}),
                       ("linear high", {"alpha": 10.0, "delta": 0.0}),
                       ("nominal 3 mN", {"alpha": 10.0, "delta": 2e-8})):
        plans = make_plans(name="d", sample_rate_hz=90000.0, excitation_channel="i",
                           frequency_hz=frequency_grid(start_hz=10, stop_hz=5000, points=50),
                           amplitude=3e-3, settling=Settling(mode="adaptive", periods=5,
                                                             tolerance=TOL, max_s=2.0),
                           integration=Integration(periods=20, harmonics=4))
        inst = open_instrument({"kind": "sim:cd-drive", **cfg})
        eng = sf.TwinEngine(inst, resp)
        sink = ListSink()
        eng.run(plans, sink)
        pts = sink.only()
        run = sf.Run(system=None, plan=plans[0], noise_rms=0.0, frequency_hz=None, h=None,
                     u=None, truth=None, settled=None, transient=None, flagged=None,
                     settle_blocks=np.array([p.settle_blocks for p in pts]),
                     signal_s=0.0, starts=eng.starts, points=pts)
        orc = []
        worst = 0.0
        for k, p in enumerate(plans[0].points):
            # the point's own steady state: the twin continued 500 periods
            n_ref = int(np.ceil(500 / p.periods_per_block))
            ref = sf.twin_responses(run, k, n_ref, resp)[-p.integration_blocks:].mean(axis=0)
            z = sf.twin_responses(run, k, p.settle_blocks_max + p.integration_blocks, resp)
            orc.append(max(sf.first_staying_within(z[:, j], ref[j], p, TOL)
                           for j in range(len(resp))))
            worst = max(worst, max(abs(pts[k].response[r.name] / ref[j] - 1)
                                   for j, r in enumerate(resp)))
        orc = np.minimum(orc, [p.settle_blocks_max for p in plans[0].points])
        t_a = sf.block_seconds(plans[0], run.settle_blocks)
        t_o = sf.block_seconds(plans[0], orc)
        print(f"   {label}: adaptive {t_a:.2f} s vs oracle {t_o:.2f} s ({t_a / t_o:.2f}x); "
              f"worst error of C, PS against the point's steady state {worst:.1e}")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--systems", type=int, default=16)
    ap.add_argument("--seed", type=int, default=2026)
    ap.add_argument("--parts", default="family,fixed,linear,coverage,drive")
    args = ap.parse_args()
    parts = args.parts.split(",")
    if "family" in parts:
        print(f"1. torture family, seed {args.seed}, tolerance {TOL:g}")
        part_family(args.systems, args.seed)
    if "fixed" in parts:
        print("2. adaptive against the shortest fixed schedule at equal worst error (noise-free)")
        part_fixed(min(args.systems, 8), args.seed)
    if "linear" in parts:
        print("3. flags on good points of noise-free shipped linear sweeps")
        part_linear()
    if "coverage" in parts:
        print("4. coverage of 1.73 u against the noise-free twin")
        part_coverage()
    if "drive" in parts:
        print("5. the drive: adaptive settling against the oracle")
        part_drive()


if __name__ == "__main__":
    main()
