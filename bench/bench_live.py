"""What the live view costs a measurement with no browser connected (issue 20: within 5 %).

Run by hand (CI times nothing):  python bench/bench_live.py [--repeats 5] [--points 80]

The same sweep, the simulated CD drive at 1 mN (data/examples/cd-nominal-1mN.toml, 10 Hz to
5 kHz, adaptive settling), measured with and without the live view, the two interleaved
in one run (this machine is shared and noisy; interleaving spreads its moods over both):

* in this process: ``run_config`` with the command's progress line, against the same
  plus a :class:`~sinelab.sweep.live.LiveFeed` observer and its running
  :class:`~sinelab.sweep.live.LiveServer` (feed and server made and closed inside the
  timed call, as the command does);
* the command: ``sweep run CFG -o OUT --force -q`` against the same with
  ``--live --port 0``, each in a fresh process (Python's start-up included).

Prints the medians and their ratios, and, as a bound that the machine's noise does not
blur, what the live view adds by itself: the feed's time per point (each stored point
made plain data and appended, as the observer does) and the server's start and close,
against the sweep's time per point.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from sinelab.data import shipped_path
from sinelab.sweep.cli.format import Progress
from sinelab.sweep.config import load_config
from sinelab.sweep.live import LiveFeed, LiveServer
from sinelab.sweep.measure import run_config


def config(folder: Path, points: int) -> Path:
    text = Path(shipped_path("examples/cd-nominal-1mN.toml")).read_text()
    text = text.replace("points = 80", f"points = {points}")
    p = folder / "drive.toml"
    p.write_text(text)
    return p


def in_process(cfg, out: Path, live: bool) -> float:
    t0 = time.perf_counter()
    feed = server = None
    if live:
        feed = LiveFeed(cfg.name)
        server = LiveServer(feed)
    try:
        progress = Progress(cfg.plans(), quiet=True,
                            on_line=feed.progress if feed is not None else None)
        run_config(cfg, out, overwrite=True, progress=progress,
                   observers=[feed] if feed is not None else ())
        if feed is not None:
            feed.finish("finished")
    finally:
        if server is not None:
            server.close()
    return time.perf_counter() - t0


def command(path: Path, out: Path, live: bool) -> float:
    args = [sys.executable, "-m", "sinelab.sweep.cli", "run", str(path), "-o", str(out),
            "--force", "-q"] + (["--live", "--port", "0"] if live else [])
    t0 = time.perf_counter()
    subprocess.run(args, check=True, capture_output=True)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--points", type=int, default=80)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        path = config(folder, args.points)
        cfg = load_config(path)
        out = folder / "out.h5"
        in_process(cfg, out, live=False)   # warm: numba caches, imports
        rows = {}
        for name, fn in (("in process (run_config)", lambda live: in_process(cfg, out, live)),
                         ("command (sweep run)", lambda live: command(path, out, live))):
            times = {False: [], True: []}
            for k in range(args.repeats):
                # alternate which goes first, so neither always follows the other
                for live in ((False, True) if k % 2 == 0 else (True, False)):
                    times[live].append(fn(live))
            rows[name] = times
        # what the live view adds by itself, timed alone
        from types import SimpleNamespace

        from sinelab.data.store import Store, stored_points

        with Store(out, "r") as store:
            points = stored_points(store.read())
        plan = SimpleNamespace(name=cfg.name, points=points, direction="up")
        feed = LiveFeed(cfg.name)
        t0 = time.perf_counter()
        for p in points:
            feed.point(plan, p)
            feed.progress("line", eta="1 s")
        per_point = (time.perf_counter() - t0) / len(points)
        t0 = time.perf_counter()
        for _ in range(5):
            LiveServer(LiveFeed()).close()
        server_s = (time.perf_counter() - t0) / 5
        sweep_s = statistics.median(rows["in process (run_config)"][False])
        print(f"{cfg.name}: {args.points} points, {args.repeats} repeats each, interleaved")
        for name, times in rows.items():
            off, on = statistics.median(times[False]), statistics.median(times[True])
            print(f"  {name:<26} without --live {off:7.3f} s   with --live {on:7.3f} s   "
                  f"ratio {on / off:.3f}")
            print(f"  {'':<26} all without: {', '.join(f'{t:.2f}' for t in times[False])}")
            print(f"  {'':<26} all with:    {', '.join(f'{t:.2f}' for t in times[True])}")
        print(f"  the live view alone: {per_point * 1e6:.1f} us per point (feed and progress "
              f"line), {server_s * 1e3:.1f} ms to start and close the server: "
              f"{(per_point * len(points) + server_s) / sweep_s * 100:.3f} % of the sweep's "
              f"{sweep_s:.3f} s")


if __name__ == "__main__":
    main()
