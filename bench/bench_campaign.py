"""Campaign throughput: a 12-sweep campaign of the simulated CD drive, --jobs 1 against
--jobs 2, what a campaign costs per sweep over running the same sweeps directly, and what
this machine itself gives two processes.

Two campaigns of 12 variants (excitation 1, 2, 3, 4, 6, 9 mN x alpha 0, 10) of
data/examples/cd-nominal-3mN.toml (80 points, 10 Hz..5 kHz): as shipped (each sweep about
a quarter of a second here), and "long" with integration.min_s = 3 s per point (each
sweep about two seconds), where fixed costs matter less.

Each campaign measurement is a fresh process doing what ``sweep campaign -o OUT --force
--jobs N`` does (one-thread BLAS, load and validate the campaign, run it, exit as the
console script does), timed whole ("process") and inside run_campaign ("campaign").
The direct baseline measures the same 12 sweeps with sinelab.sweep.measure.run_config,
one after another in one process, each into its own file. Per-sweep overhead: (campaign
time - direct time) / 12 for --jobs 1, and (2 x campaign time - direct time) / 12 for
--jobs 2 (the time of two lanes not spent measuring, per sweep).

The machine's own ceiling: the same direct measurement split over two independent
processes started together (no campaign, nothing shared; the halves balanced on the sweep
times of the one-process run beside it), against one process doing all 12. On this 2-vCPU
virtual machine two busy processes often run well below twice the speed of one (the
host's other guests); a campaign cannot scale much better than that, so each repeat runs
all four (direct in 1 and 2 processes, --jobs 1 and 2) back to back and the campaign's
speed-up is also given as a fraction of the ceiling measured beside it.

Run by hand (CI times nothing):  python bench/bench_campaign.py [--repeats 3] [--only short]
Prints medians over the repeats, measured in one run (this machine is shared and noisy),
and the repeat in which the machine scaled best.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from sinelab.sweep.threads import one_thread_env

CAMPAIGN = """
name = "bench-{kind}"
base = "{base}"
[grid]
"excitation.amplitude" = [0.001, 0.002, 0.003, 0.004, 0.006, 0.009]
"instrument.alpha" = [0.0, 10.0]
{extra}
"""

KINDS = {"short": "", "long": '"integration.min_s" = [3.0]'}


def write_campaign(folder: Path, kind: str) -> Path:
    from sinelab.data import shipped_path

    p = folder / f"{kind}.toml"
    p.write_text(CAMPAIGN.format(kind=kind, base=shipped_path("examples/cd-nominal-3mN.toml"),
                                 extra=KINDS[kind]))
    return p


def child_campaign(camp: str, out: str, jobs: int) -> dict:
    t0 = time.perf_counter()
    from sinelab.sweep.campaign.run import run_campaign
    from sinelab.sweep.campaign.spec import load_campaign

    c = load_campaign(camp)
    t_load = time.perf_counter() - t0
    st = run_campaign(c, out, overwrite=True, jobs=jobs)
    return {"load_s": t_load, "campaign_s": st.wall_s, "rebuild_s": st.rebuild_s,
            "rebuilds": st.rebuilds, "sweep_s": sorted(st.per_sweep_s.values())}


def child_direct(camp: str, folder: str, which: str = "") -> dict:
    """The variants numbered in ``which`` ("0,3,4"; all when empty), one after another
    with run_config."""
    from sinelab.sweep.campaign.spec import load_campaign
    from sinelab.sweep.measure import run_config

    c = load_campaign(camp)
    picked = [c.variants[int(k)] for k in which.split(",")] if which else c.variants
    times = []
    for v in picked:
        out = Path(folder) / f"{v.name}.h5"
        t0 = time.perf_counter()
        run_config(v.config, out, overwrite=True)
        times.append(time.perf_counter() - t0)
    return {"direct_s": sum(times), "sweep_s": sorted(times), "each_s": times}


def balanced_halves(each_s: list[float]) -> list[list[int]]:
    """The variants split in two by their measured times, longest first onto the less
    loaded half: a static split the pool's dynamic one need not beat."""
    halves: list[list[int]] = [[], []]
    load = [0.0, 0.0]
    for k in sorted(range(len(each_s)), key=lambda k: -each_s[k]):
        h = load.index(min(load))
        halves[h].append(k)
        load[h] += each_s[k]
    return halves


def two_processes(camp: Path, folder: Path, each_s: list[float]) -> float:
    """Wall time of two independent processes started together, each measuring half the
    sweeps directly (halves balanced on the times of the one-process run)."""
    env = one_thread_env()
    t0 = time.perf_counter()
    procs = [subprocess.Popen([sys.executable, __file__, "--child", "direct", str(camp),
                               str(folder / f"half{k}"), ",".join(map(str, half))], env=env,
                              stdout=subprocess.DEVNULL)
             for k, half in enumerate(balanced_halves(each_s))]
    for p in procs:
        if p.wait() != 0:
            raise SystemExit(f"direct half-run failed with status {p.returncode}")
    return time.perf_counter() - t0


def in_child(*args) -> tuple[dict, float]:
    env = one_thread_env()
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, __file__, "--child", *map(str, args)], env=env,
                          capture_output=True, text=True, check=True)
    wall = time.perf_counter() - t0
    return json.loads(proc.stdout.strip().splitlines()[-1]), wall


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--only", choices=sorted(KINDS), default=None)
    ap.add_argument("--child", nargs="+", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        what, *rest = args.child
        res = child_campaign(rest[0], rest[1], int(rest[2])) if what == "campaign" else \
            child_direct(*rest)
        print(json.dumps(res), flush=True)
        import gc

        gc.freeze()   # as the `sweep` console script ends (sinelab.sweep.cli.app.entry)
        return
    tmp = Path(tempfile.mkdtemp(prefix="bench-campaign-"))
    for k in range(2):
        (tmp / f"half{k}").mkdir()
    print(f"{os.cpu_count()} CPUs; medians of {args.repeats} runs; one-thread BLAS everywhere; "
          f"load average {os.getloadavg()[0]:.2f} (other work on the machine skews everything)")
    for kind in [args.only] if args.only else list(KINDS):
        camp = write_campaign(tmp, kind)
        # each repeat: direct in one process, direct in two, --jobs 1, --jobs 2, back to
        # back, so that a slow spell of this shared machine falls on all four
        one, two, runs = [], [], {1: [], 2: []}
        for _ in range(args.repeats):
            one.append(in_child("direct", camp, tmp))
            two.append(two_processes(camp, tmp, one[-1][0]["each_s"]))
            for jobs in (1, 2):
                runs[jobs].append(in_child("campaign", camp, tmp / f"{kind}-{jobs}.h5", jobs))
        d = statistics.median(r["direct_s"] for r, _ in one)
        per = statistics.median(statistics.median(r["sweep_s"]) for r, _ in one)
        print(f"\n{kind}: 12 sweeps of 80 points; run_config one after another: {d:.2f} s "
              f"(a sweep {per:.2f} s)")
        print(f"{'jobs':>4} {'process_s':>9} {'load_s':>7} {'campaign_s':>10} {'rebuild_s':>9} "
              f"{'rebuilds':>8} {'overhead/sweep_s':>16}")
        walls = {}
        for jobs in (1, 2):
            rows = runs[jobs]
            pw = statistics.median(w for _, w in rows)
            cw = statistics.median(r["campaign_s"] for r, _ in rows)
            walls[jobs] = (pw, cw)
            over = (jobs * cw - d) / 12
            print(f"{jobs:4d} {pw:9.2f} {statistics.median(r['load_s'] for r, _ in rows):7.2f} "
                  f"{cw:10.2f} {statistics.median(r['rebuild_s'] for r, _ in rows):9.2f} "
                  f"{statistics.median(r['rebuilds'] for r, _ in rows):8.0f} {over:16.3f}")
        speed = [a[1] / b[1] for a, b in zip(runs[1], runs[2])]
        ceiling = [w1 / w2 for (_, w1), w2 in zip(one, two)]
        print(f"speed-up --jobs 2 over --jobs 1: {walls[1][0] / walls[2][0]:.2f}x (process), "
              f"{walls[1][1] / walls[2][1]:.2f}x (campaign), median of the paired process "
              f"ratios {statistics.median(speed):.2f}x; ideal on 2 cores 2x")
        print(f"the machine's ceiling (12 direct sweeps in one process / in two): median "
              f"{statistics.median(ceiling):.2f}x, per repeat "
              + ", ".join(f"{c:.2f}" for c in ceiling))
        print(f"speed-up as a fraction of the ceiling beside it: median "
              f"{statistics.median(a / c for a, c in zip(speed, ceiling)):.0%}; per repeat "
              + ", ".join(f"{a:.2f}/{c:.2f}" for a, c in zip(speed, ceiling)))
        best = max(range(args.repeats), key=lambda k: ceiling[k])
        print(f"when the machine scaled best (ceiling {ceiling[best]:.2f}x): --jobs 2 "
              f"{speed[best]:.2f}x (process), "
              f"{runs[1][best][0]['campaign_s'] / runs[2][best][0]['campaign_s']:.2f}x "
              f"(campaign) (load average now {os.getloadavg()[0]:.2f})")


if __name__ == "__main__":
    main()
