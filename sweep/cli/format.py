"""What the ``sweep`` commands print: durations, the progress line of a measurement, the
one-line summaries of stored sweeps and simulations, notes on unsettled points, channel
ranges.

Every command module formats through these; none of them imports anything heavy (the
objects they format come from the library at run time).
"""

from __future__ import annotations

import logging
import re
import sys
import time

import click

__all__ = ["Progress", "channel_span", "count", "fmt_s", "noise_limited_note",
           "simulation_line", "summary_line"]


def count(n: int, noun: str, plural: str | None = None) -> str:
    """``1 curve``, ``2 curves`` (``plural`` for nouns that do not take an s)."""
    return f"{n} {noun if n == 1 else (plural or noun + 's')}"


def fmt_s(seconds: float) -> str:
    """A duration that cannot be read as a clock time: ``12.3 s`` below a minute, else
    ``4 min 05 s`` or ``1 h 02 min``."""
    seconds = max(0.0, float(seconds))
    if seconds < 60:
        return f"{seconds:.1f} s"
    m, s = divmod(int(round(seconds)), 60)
    h, m = divmod(m, 60)
    return f"{h:d} h {m:02d} min" if h else f"{m:d} min {s:02d} s"


class Progress:
    """Point k of n, frequency, ETA; a rewritten line on a terminal, sparse lines otherwise.

    Called as the ``progress`` of :func:`sinelab.sweep.measure.run_config`
    (``progress(plan, point, k, signal_s)``), on stderr; ``quiet`` counts without printing.
    Call :meth:`finish` when the run is over (it ends the line). ``on_line(line, eta)``,
    if given, gets every point's line and its ETA text (the live view shows them; also
    when ``quiet``); :attr:`line` and :attr:`eta` keep the last.

    The ETA is the planned excitation still to come at the pace measured since the first
    point (:meth:`remaining_s`): "estimating" until a second point is measured.

    Under auto resolution (:mod:`sinelab.sweep.resolution`) the count of points is
    decided while measuring: the line reads ``point k (n planned, up to max_points)`` and
    says how the point was placed. Its ETA is that of the planned points still to come,
    at the rate so far: for a stepped (monotonic) sweep scaled by the points measured per
    planned point passed (``~``); for an inserting sweep the grid's, ``+ refinement``
    while the grid lasts, then ``refining`` (the passes end when every interval is
    within the limits).
    """

    def __init__(self, plans, quiet: bool = False, clock=time.perf_counter, on_line=None):
        self.quiet = quiet
        self.on_line = on_line
        self.eta = ""
        self.clock = clock
        self.total = sum(len(p.points) for p in plans)
        self.auto = any(p.resolution.auto for p in plans)
        # the noise floor recorded before the first point counts in the time
        self.floor_s = sum(p.floor_samples / p.sample_rate_hz for p in plans)
        self.est_total = sum(p.point_time_s(q) for p in plans for q in p.points) + self.floor_s
        self.done = 0
        self.est_done = self.floor_s
        # auto resolution: the planned points passed, and their estimated time
        self.grid_done = 0
        self.est_grid = self.floor_s
        self.t0 = clock()
        # the pace is measured from the first point on: opening the instrument, compiling
        # and the first point's start-up say nothing of the points to come
        self.first: tuple[float, float, float] | None = None   # (wall, signal_s, est_done)
        self.last = 0.0
        self.line = ""
        self.shown = True
        self.tty = sys.stderr.isatty()

    def remaining_s(self, now: float, signal_s: float, est_left: float) -> float | None:
        """Wall time for ``est_left`` seconds of planned excitation still to come, at the
        pace measured since the first point: wall seconds per excitation second, times
        the excitation measured per excitation planned (adaptive settling and levelling
        take more than planned); None before a second point has been measured."""
        if self.first is None or self.done < 2:
            return None
        wall0, sig0, est0 = self.first
        played = signal_s - sig0
        planned = self.est_done - est0
        if played <= 0 or planned <= 0:
            return None
        return est_left * (played / planned) * ((now - wall0) / played)

    def __call__(self, plan, point, k, signal_s) -> None:
        self.done += 1
        t = plan.point_time_s(point)
        self.est_done += t
        auto = plan.resolution.auto
        if not auto or point.placement == "grid":
            self.grid_done += 1
            self.est_grid += t
        now = self.clock()
        if self.first is None:
            self.first = (now, float(signal_s), self.est_done)
        if self.quiet and self.on_line is None:
            return
        elapsed = now - self.t0

        def left(est_left):
            r = self.remaining_s(now, float(signal_s), est_left)
            return "estimating" if r is None else fmt_s(r)

        if not self.auto:
            eta = left(self.est_total - self.est_done)
        else:
            rest = max(self.est_total - self.est_grid, 0.0)
            if auto and plan.resolution.monotonic:
                density = ((self.est_done - self.floor_s) / (self.est_grid - self.floor_s)
                           if self.est_grid > self.floor_s else 1.0)
                eta = "~" + left(rest * density)
            elif self.grid_done < self.total:
                eta = left(rest) + " + refinement"
            else:
                eta = "refining"
        if auto:
            count = (f"point {k} ({len(plan.points)} planned, up to "
                     f"{plan.resolution.max_points}, {point.placement})")
        else:
            count = f"point {k}/{len(plan.points)} ({self.done}/{self.total})"
        line = (f"{plan.name}: {count}  {point.frequency_hz:10.4g} Hz  elapsed "
                f"{fmt_s(elapsed)}  ETA {eta}")
        final = not self.auto and self.done == self.total
        if final:
            line = (f"{plan.name}: {count}  {point.frequency_hz:10.4g} Hz  done in "
                    f"{fmt_s(elapsed)}")
            eta = ""
        self.line, self.eta = line, eta
        if self.on_line is not None:
            try:
                self.on_line(line, eta)
            except Exception:   # the live view's business, never the measurement's
                logging.getLogger(__name__).debug("progress: on_line failed", exc_info=True)
        if self.quiet:
            return
        if self.tty:
            click.echo("\r" + line.ljust(100), nl=final, err=True)
            self.shown = final
        elif final or now - self.last >= 2.0 or self.done == 1:
            click.echo(line, err=True)
            self.last = now
            self.shown = True
        else:
            self.shown = False

    def finish(self) -> None:
        """End the progress line (auto resolution decides the last point while
        measuring); nothing when it is ended already."""
        if self.quiet or self.shown or not self.line:
            return
        if self.tty:
            click.echo("", err=True)
        else:
            click.echo(self.line, err=True)
        self.shown = True


def noise_limited_note(stats) -> str | None:
    """Lines on the unsettled points (by reason), the points flagged excess_scatter, and
    the settled points whose estimated transient exceeds the tolerance (within their own
    noise), from the stats of :func:`sinelab.sweep.measure.run_config`; None when there is
    nothing to say."""
    lines = []
    if stats.unsettled:
        why = ", ".join(f"{n} {r or 'unknown'}" for r, n in sorted(
            stats.reasons.items(), key=lambda kv: (-kv[1], kv[0])))
        lines.append(f"note: {stats.unsettled} point(s) not settled within settling.max_s "
                     f"({why}); diagnostics/reason in the file has it per point")
    if stats.excess:
        lines.append(f"note: {stats.excess} point(s) scatter more than the noise floor "
                     "explains (flag excess_scatter): their uncertainty is their own scatter")
    if getattr(stats, "unresolved", 0):
        where = getattr(stats, "unresolved_hz", [])
        shown = ", ".join(f"{a:.6g}-{b:.6g} Hz" + (f" ({n})" if len(stats.sweeps) > 1 else "")
                          for n, a, b in where[:6])
        more = f" and {len(where) - 6} more" if len(where) > 6 else ""
        lines.append(f"note: auto resolution left {stats.unresolved} interval(s) changing by "
                     "more than max_step_db / max_step_deg (at min_step_ratio, a jump, a "
                     "feature a monotonic sweep's trend did not announce, or max_points "
                     f"reached): {shown}{more}; a finer grid or tighter limits resolve them")
    if stats.noise_limited:
        lines.append(f"note: {stats.noise_limited} settled point(s) are noise-limited: "
                     f"the transient left in them is below their noise, but the noise is "
                     f"above settling.tolerance (transient estimated up to "
                     f"{stats.noise_limited_max:.2g}, relative), so their uncertainty, not "
                     f"the tolerance, says how good they are; for less, raise the "
                     f"excitation amplitude or integration.periods (diagnostics/transient "
                     f"in the file has it per point)")
    return "\n".join(lines) or None


def summary_line(d: dict, width: int = 24) -> str:
    """One stored sweep, from its summary (:meth:`sinelab.data.store.Store.summaries`);
    the name in a column ``width`` wide (the longest name of a listing)."""
    flagged = f", {d['unsettled']} unsettled" if d["unsettled"] else ""
    return (f"{d['name']:<{width}} {d['kind']:<11} {d['status']:<8} {d['points']:>4}/"
            f"{d['points_planned']:<4} points  {d['f_min_hz']:.4g}..{d['f_max_hz']:.4g} Hz  "
            f"responses: {', '.join(d['responses']) or '-'}{flagged}  {d['started_utc']}")


def simulation_line(d: dict, width: int = 24) -> str:
    """One stored simulation, from its summary
    (:func:`sinelab.data.timeseries.simulation_summaries`); the name ``width`` wide."""
    fired = ", ".join(f"{k} (from {v * 1e3:.4g} ms)" for k, v in d["flags_fired"].items())
    return (f"{d['name']:<{width}} {d['kind']:<11} {d['scenario_kind']:<9} {d['duration_s']:.4g} s "
            f"({d['samples']} samples at {d['sample_rate_hz']:g} Hz)  channels: "
            f"{', '.join(d['channels']) or '-'}  flags: {fired or 'none'}  {d['created_utc']}")


def channel_span(names) -> str:
    """``ai0..ai15`` for a contiguous run of more than two channels, else the names."""
    parts = [re.fullmatch(r"([a-z]+)(\d+)", n) for n in names]
    if names and all(parts) and len({m.group(1) for m in parts}) == 1:
        nums = [int(m.group(2)) for m in parts]
        if nums == list(range(nums[0], nums[0] + len(nums))) and len(nums) > 2:
            return f"{names[0]}..{names[-1]}"
    return ", ".join(names) or "-"
