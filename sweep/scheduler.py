"""The stepped-sine engine: executes plans on a running instrument.

Per sweep: a raised-cosine amplitude ramp-in before the first point, then per point a
settling stage and an integration stage in blocks of whole periods (see
:mod:`sinelab.sweep.plan`), and a ramp to zero after the last point of the last sweep
(also after an interruption, so hardware is never left driven). The excitation is
``A sin theta(n)`` with one phase accumulator for the whole run, so the phase is
continuous when the frequency steps. Each block is demodulated as it arrives and dropped:
memory does not grow with the record length.

Every point carries a steady-state check (:func:`sinelab.sweep.steady.integration_check`),
whatever the settling mode; points that fail it are flagged ``settled = False``.

Two instrument attributes serve hardware that streams through buffers (both optional,
absent on the simulators):

* ``record_delay_samples`` (D): the record returned by ``run`` lags the excitation block
  by D samples (a sound card returns what it recorded D samples after it played the
  block's first sample, so the next block is queued before the output runs dry). The
  demodulation reference is delayed by D too, so the phasors are the response to the
  excitation, and the settling stage is lengthened by D so no integration block holds
  the previous point's response.
* ``repeat_flags``: flags that invalidate a point (a sound card's ``input_overflow`` and
  ``output_underflow``: the record has a gap); such a point is measured again, with a
  fresh settling stage, up to :data:`MAX_REPEATS` times, and the number of repeats is
  stored with it (``diagnostics/repeats``).
"""

from __future__ import annotations

import logging
import math
import time
from collections import deque
from dataclasses import dataclass, field, replace
from typing import Callable, Mapping, Protocol, Sequence

import numpy as np

from sinelab.data.errors import ConfigError
from sinelab.data.frf import FRFPoint, ResponseSpec
from sinelab.instruments.base import Instrument

from sinelab.sweep import steady
from sinelab.sweep.demod import Demodulator, combine
from sinelab.sweep.level import (LEVEL_FLAG, LevelController, amplitude_cap,
                                 transition_blocks, transition_envelope)
from sinelab.sweep.noise_floor import NoiseFloor
from sinelab.sweep.plan import PointPlan, SweepPlan, floor_samples, ramp_blocks_for
from sinelab.sweep.resolution import Placement, check_resolution, glide_blocks
from sinelab.sweep.uncertainty import point_uncertainty, residual_uncertainty


log = logging.getLogger(__name__)

#: most repetitions of a point whose record a repeat flag invalidated
MAX_REPEATS = 3
#: a point failing its check is checked again after at most 1/BACKOFF of its blocks
BACKOFF = 16


class Sink(Protocol):
    """Receives the results as they are measured (the HDF5 writer is one)."""

    def begin(self, plan: SweepPlan) -> None: ...

    def point(self, plan: SweepPlan, point: FRFPoint) -> None: ...

    def end(self, plan: SweepPlan, status: str) -> None: ...


@dataclass
class RunStats:
    """Where the time went: wall clock, inside the instrument, and signal (excitation) time."""

    wall_s: float = 0.0
    instrument_s: float = 0.0
    signal_s: float = 0.0
    blocks: int = 0
    points: int = 0
    unsettled: int = 0
    #: settled points whose estimated transient exceeds the tolerance: they passed within
    #: the noise of their own integrated estimate (see sinelab.sweep.steady, KAPPA)
    noise_limited: int = 0
    #: the largest estimated relative transient among those points
    noise_limited_max: float = 0.0
    #: unsettled points by reason (see sinelab.sweep.steady.Verdict.reason)
    reasons: dict[str, int] = field(default_factory=dict)
    #: points flagged excess_scatter
    excess: int = 0
    repeats: int = 0
    #: noise floors recorded again after a stream fault
    floor_repeats: int = 0
    #: auto resolution: intervals (or steps) still changing by more than the limits (at
    #: min_step_ratio, a jump, or max_points reached; see sinelab.sweep.resolution)
    unresolved: int = 0
    #: where: (sweep name, lower Hz, upper Hz) of each
    unresolved_hz: list[tuple[str, float, float]] = field(default_factory=list)
    sweeps: list[str] = field(default_factory=list)

    @property
    def overhead_s(self) -> float:
        return self.wall_s - self.instrument_s


#: progress(plan, point, points_done_in_plan, signal_s_done) after each point
ProgressFn = Callable[[SweepPlan, PointPlan, int, float], None]


def check_plans(instrument: Instrument, plans: Sequence[SweepPlan],
                responses: Sequence[ResponseSpec]) -> None:
    """Refuse, before anything is played, what the instrument cannot do."""
    names = [c.name for c in instrument.channels]
    for plan in plans:
        if abs(plan.sample_rate_hz - instrument.sample_rate_hz) > 1e-9 * plan.sample_rate_hz:
            raise ConfigError(
                f"plan sample rate {plan.sample_rate_hz:g} Hz differs from the instrument's "
                f"{instrument.sample_rate_hz:g} Hz"
            )
        out = next((o for o in instrument.outputs if o.name == plan.excitation_channel), None)
        if out is None:
            raise ConfigError(
                f"excitation.channel = {plan.excitation_channel!r}: {instrument.kind} can drive "
                + ", ".join(repr(o.name) for o in instrument.outputs)
            )
        amp = max(p.amplitude for p in plan.points)
        if amp > out.full_scale:
            raise ConfigError(
                f"excitation.amplitude = {amp:g} {out.unit}: exceeds the full scale "
                f"{out.full_scale:g} {out.unit} of output {out.name!r}"
            )
        if plan.level is not None:
            _check_level(plan, out, names, instrument.kind)
        check_resolution(plan)
    for r in responses:
        r.check_channels(names)


def _check_level(plan: SweepPlan, out, names, kind: str) -> None:
    """A levelled plan's channel, cap and starting amplitude against the instrument."""
    level = plan.level
    if level.channel not in names:
        raise ConfigError(
            f"excitation.level.channel = {level.channel!r}: not a recorded channel of "
            f"{kind}; channels: " + ", ".join(repr(n) for n in names))
    if math.isfinite(level.max_amplitude) and level.max_amplitude > out.full_scale:
        raise ConfigError(
            f"excitation.level.max_amplitude = {level.max_amplitude:g} {out.unit}: exceeds "
            f"the full scale {out.full_scale:g} {out.unit} of output {out.name!r}")
    amp = max(p.amplitude for p in plan.points)
    if amp > level.max_amplitude:
        raise ConfigError(
            f"excitation.amplitude = {amp:g} {out.unit}: exceeds excitation.level."
            f"max_amplitude = {level.max_amplitude:g} {out.unit} (a levelled sweep starts "
            "from the amplitude and never drives above max_amplitude)")


class Engine:
    """Runs plans on one instrument, keeping the excitation phase between them.

    Parameters
    ----------
    instrument : Instrument
        An open instrument; its state carries over between sweeps.
    responses : sequence of ResponseSpec
    progress : callable, optional
        See :data:`ProgressFn`.
    """

    def __init__(self, instrument: Instrument, responses: Sequence[ResponseSpec] = (),
                 progress: ProgressFn | None = None):
        self.instrument = instrument
        self.responses = tuple(responses)
        self.progress = progress
        self.channels = tuple(c.name for c in instrument.channels)
        self.flag_names = tuple(instrument.flag_names)
        self.record_delay = int(getattr(instrument, "record_delay_samples", 0) or 0)
        self.repeat_flags = tuple(getattr(instrument, "repeat_flags", ()) or ())
        self.index = {c: i for i, c in enumerate(self.channels)}
        self.theta = 0.0
        self.stats = RunStats()
        #: the run's noise floor (recorded by :meth:`run` before its first sweep)
        self.floor: NoiseFloor | None = None
        #: the floor's record still had a stream fault after MAX_REPEATS attempts
        self.floor_faulty = False
        #: a nonlinear instrument's noise under the excitation may exceed its floor (a
        #: linear one's is its floor's: ``instrument.linear``, absent on hardware)
        self.noise_grows = not bool(getattr(instrument, "linear", False))
        #: source auto level: the amplitudes of levelled sweeps (created at their first
        #: point); and the amplitude the excitation is at, set by the point measured or
        #: being measured (None before the first; a ramp-out must start from it)
        self.level: LevelController | None = None
        self.held_amplitude: float | None = None

    # -- instrument access -------------------------------------------------------------
    def _play(self, output: str, block: np.ndarray):
        t0 = time.perf_counter()
        rec = self.instrument.run({output: block})
        self.stats.instrument_s += time.perf_counter() - t0
        self.stats.blocks += 1
        self.stats.signal_s += block.shape[0] / self.instrument.sample_rate_hz
        return rec

    def _ramp(self, plan: SweepPlan, p: PointPlan, rising: bool) -> None:
        blocks = ramp_blocks_for(plan.ramp, p)
        if blocks == 0:
            return
        dem = Demodulator(p.frequency_hz, self.instrument.sample_rate_hz, p.block_samples, 1)
        n = p.block_samples
        x = np.arange(blocks * n) / (blocks * n)
        env = 0.5 - 0.5 * np.cos(np.pi * x)
        if not rising:
            env = env[::-1]
        for j in range(blocks):
            exc = dem.excitation(p.amplitude, self.theta) * env[j * n:(j + 1) * n]
            self._play(plan.excitation_channel, exc)
            self.theta = (self.theta + dem.step) % (2.0 * np.pi)

    # -- one point -----------------------------------------------------------------------
    def measure_point(self, plan: SweepPlan, p: PointPlan) -> FRFPoint:
        """Settle and integrate one point; return everything measured there.

        Fixed settling plays ``settle_blocks_min`` blocks, then the integration. Adaptive
        settling keeps playing blocks; after each, the last ``integration_blocks`` are the
        candidate integration, and it stops as soon as the steady-state check passes (or
        the longest settling is used up). Either way the check's verdict is recorded.
        """
        fs = self.instrument.sample_rate_hz
        dem = Demodulator(p.frequency_hz, fs, p.block_samples, p.harmonics_valid)
        flags = dict.fromkeys(self.flag_names, False)
        tol = plan.settling.tolerance
        nb = p.integration_blocks
        # blocks whose record still holds the previous point's response (record delay)
        lag = -(-self.record_delay // p.block_samples)
        first_check = p.settle_blocks_min + lag + nb
        last = (p.settle_blocks_max if plan.settling.mode == "adaptive"
                else p.settle_blocks_min) + lag + nb
        # the record's first sample answers the excitation D samples earlier
        lag_phase = 2.0 * np.pi * p.frequency_hz / fs * self.record_delay
        floor = self.floor.at(dem, nb) if self.floor is not None else None
        zeros = np.zeros(len(self.channels))
        c = len(self.channels)
        filt = dem.check_filter()
        z_rows: list[np.ndarray] = []      # per block (C,): the fundamental, for the check
        dc_rows: list[np.ndarray] = []     # per block (C,): the DC, for the drift rule
        phase_rows: list[float] = []       # per block: the excitation phase it starts at
        tail: deque = deque(maxlen=max(nb, 2))   # the last blocks' records (integration)
        if lag:
            # the blocks whose record answers the previous point: played on their own,
            # their flags (a clipped tail of the previous point) are not this point's, but
            # for a stream fault (repeat flags), which may have cost this point samples
            phases = (self.theta + dem.step * np.arange(lag)) % (2.0 * np.pi)
            rec = self._play(plan.excitation_channel, dem.excitation_blocks(p.amplitude, phases))
            self.theta = (self.theta + dem.step * lag) % (2.0 * np.pi)
            for k in self.repeat_flags:
                if rec.flags.get(k):
                    flags[k] = True
        chunk = first_check - lag
        verdict = None
        failing = 0
        while True:
            # play `chunk` blocks in one call; the check needs only each block's
            # fundamental and DC (three filters), the integrated blocks are kept whole
            phases = (self.theta + dem.step * np.arange(chunk)) % (2.0 * np.pi)
            rec = self._play(plan.excitation_channel, dem.excitation_blocks(p.amplitude, phases))
            self.theta = (self.theta + dem.step * chunk) % (2.0 * np.pi)
            for k, v in rec.flags.items():
                if v:
                    flags[k] = True
            data = rec.matrix if rec.matrix is not None else np.stack(
                [rec.data[ch] for ch in self.channels])
            data = data.reshape(c, chunk, p.block_samples)
            ref = phases - lag_phase if self.record_delay else phases
            proj = (data.reshape(c * chunk, p.block_samples) @ filt).reshape(c, chunk, 3)
            z_rows.extend(((proj[..., 0] + 1j * proj[..., 1]) * np.exp(-1j * ref)).T)
            dc_rows.extend(proj[..., 2].T)
            phase_rows.extend(ref)
            for b in range(max(0, chunk - tail.maxlen), chunk):
                tail.append((data[:, b], ref[b]))
            m = len(z_rows)
            # no floor: no noise is known, and the check takes a white residual for noise
            u_block = floor.u_block[:, 0] if floor is not None else zeros
            # the first block of a point also holds the non-modal part of the step
            # (delay lines, feedthrough): leave it out of the transient fit; the check
            # looks at the last `steady.HISTORY` blocks at most
            first = max(1, m - max(nb, steady.HISTORY))
            history = np.stack(z_rows[first:])
            final = m + lag >= last
            leak = steady.drift_leaks(np.stack(dc_rows[first:]), dem.drift_leak(),
                                      np.asarray(phase_rows[first:]))
            if floor is not None:
                leak_var = floor.leak_var
                if self.noise_grows and floor.noisy:
                    # a nonlinear loop's noise under the excitation can exceed the floor
                    # (a dead zone's output is silent at rest): the leak's own scatter
                    leak_var = np.maximum(leak_var, np.var(leak, axis=0) / nb)
                ring = dict(leak=leak, leak_var=leak_var, u_mean=floor.u_mean[:, 0],
                            noise_grows=self.noise_grows, linear=not self.noise_grows)
            else:
                ring = dict(leak=leak, leak_var=zeros, u_mean=zeros, noise_grows=True)
            # while blocks can come, the check stops at the first channel that fails
            # (starting with the one that failed last); the stored verdict judges all
            verdict = steady.check(history, nb, u_block, tol, first=failing, full=final,
                                   **ring)
            if verdict.settled and p.harmonics_valid > 1:
                verdict = self._harmonics_still(
                    verdict, dem, tail, floor, tol,
                    grown=self.noise_grows and (floor is None or floor.noisy))
            if verdict.settled or final:
                break
            failing = verdict.failing
            # a point that keeps failing is checked less often: at most every 1/16 of
            # the blocks it has had (so it settles at most 6 % later than it could)
            chunk = max(1, min(max(verdict.wait, m // BACKOFF), last - (m + lag)))
        settle = m + lag - nb
        # the integrated blocks through the whole fit: harmonics, DC, residual
        kept = list(tail)[-nb:]
        ests = dem.blocks(np.stack([d for d, _ in kept], axis=1),
                          np.array([r for _, r in kept]))
        pe = combine(ests)
        if floor is not None:
            unc = point_uncertainty(ests.z, pe.z, floor, verdict.residual, verdict.dof, tol)
        else:
            unc = residual_uncertainty(ests.z, pe.z, verdict.residual, verdict.dof)
        u_all, cov, excess, u_floor = unc.u, unc.cov, unc.excess, unc.u_floor

        n_orders = plan.integration.harmonics + 1
        pad = n_orders - p.harmonics_valid

        def padded(a, fill):
            return np.concatenate((a, np.full(pad, fill, dtype=a.dtype)))

        phasor = {c: padded(pe.z[i], np.nan + 0j) for i, c in enumerate(self.channels)}
        unc_d = {c: padded(u_all[i], np.nan) for i, c in enumerate(self.channels)}
        z1 = {c: pe.z[i, 0] for i, c in enumerate(self.channels)}
        resp, resp_u = {}, {}
        for r in self.responses:
            resp[r.name], resp_u[r.name] = r.evaluate_joint(z1, cov, self.index)
        thd, snr = pe.thd, pe.snr_db
        flags["excess_scatter"] = bool(np.any(excess))
        return FRFPoint(
            index=p.index, frequency_hz=p.frequency_hz, amplitude=p.amplitude, phasor=phasor,
            uncertainty=unc_d,
            dc={c: float(pe.dc[i]) for i, c in enumerate(self.channels)},
            noise_rms={c: float(pe.sigma[i]) for i, c in enumerate(self.channels)},
            thd={c: float(thd[i]) for i, c in enumerate(self.channels)},
            snr_db={c: float(snr[i]) for i, c in enumerate(self.channels)},
            response={k: complex(v) for k, v in resp.items()},
            response_uncertainty={k: float(v) for k, v in resp_u.items()},
            settled=verdict.settled, transient=verdict.transient,
            settle_s=settle * p.block_samples / fs,
            integration_s=p.integration_blocks * p.block_samples / fs,
            settle_blocks=settle, flags=flags, covariance=cov,
            noise_floor={c: float(u_floor[i]) for i, c in enumerate(self.channels)},
            reason=verdict.reason)

    @staticmethod
    def _harmonics_still(verdict, dem, tail, floor, tol, grown=False):
        """The verdict, unsettled (``"harmonics"``) when the harmonics still move.

        A mode ringing near a harmonic of the excitation (a lightly damped mode at twice
        the frequency) goes into that harmonic's coefficient and barely shows in the
        fundamental's estimates, into which it still leaks: about as much, per block, as
        it turns or decays the harmonic's estimate. So the harmonics' change per block,
        summed over orders, between the oldest and the newest integrated block must stay
        within the tolerance of the fundamental plus ``K_CONFIRM`` times its noise (the
        floor's). Distortion, periodic in the excitation, does not move them. Where the
        noise may have grown under the excitation (``grown``: a nonlinear loop), the change
        is that between the means of the older and newer halves of the integrated blocks,
        and its noise their own scatter.
        """
        if len(tail) < 2:
            return verdict
        if grown and len(tail) >= 4:
            z = dem.blocks(np.stack([d for d, _ in tail], axis=1),
                           np.array([r for _, r in tail])).z                # (B, C, H)
            b = z.shape[0]
            h = b // 2
            older, newer = z[:h, :, 1:], z[b - h:, :, 1:]
            gap = b - h
            motion = np.sum(np.abs(newer.mean(axis=0) - older.mean(axis=0)), axis=1) / gap
            var = (np.var(older, axis=0) + np.var(newer, axis=0)) / (h - 1 if h > 1 else 1)
            noise = steady.K_CONFIRM * np.sqrt(np.sum(var, axis=1)) / gap
            scale = np.abs(z[:, :, 0].mean(axis=0))
        else:
            (d0, r0), (d1, r1) = tail[0], tail[-1]
            z = dem.blocks(np.stack((d0, d1), axis=1), np.array([r0, r1])).z  # (2, C, H)
            gap = len(tail) - 1
            motion = np.sum(np.abs(z[1, :, 1:] - z[0, :, 1:]), axis=1) / gap
            noise = (steady.K_CONFIRM * np.sqrt(2.0 * np.sum(floor.u_block[:, 1:] ** 2,
                                                              axis=1)) / gap
                     if floor is not None else 0.0)
            scale = np.abs(np.mean([z[1, :, 0], z[0, :, 0]], axis=0))
        bad = motion > tol * scale + noise + steady.ROUNDOFF * scale
        if not np.any(bad):
            return verdict
        return replace(verdict, settled=False, reason="harmonics",
                       failing=int(np.flatnonzero(bad)[0]))

    def _measure_valid(self, plan: SweepPlan, p: PointPlan) -> FRFPoint:
        """:meth:`measure_point`, again while a repeat flag invalidates the record; a
        levelled plan's point through :meth:`measure_levelled`."""
        if plan.level is not None:
            return self.measure_levelled(plan, p)
        self.held_amplitude = p.amplitude
        point, repeats = self._measure_repeating(plan, p)
        if not self.repeat_flags:
            return point
        return replace(point, extra={**point.extra, "repeats": repeats})

    def _measure_repeating(self, plan: SweepPlan, p: PointPlan) -> tuple[FRFPoint, int]:
        """:meth:`measure_point`, again while a repeat flag invalidates the record (up to
        :data:`MAX_REPEATS` times); the point and the number of repeats."""
        point = self.measure_point(plan, p)
        repeats = 0
        if not self.repeat_flags:
            return point, repeats
        while repeats < MAX_REPEATS and any(point.flags.get(f) for f in self.repeat_flags):
            repeats += 1
            self.stats.repeats += 1
            log.warning("%s: point %d at %.6g Hz: stream fault (%s), measuring it again "
                        "(repeat %d of at most %d)", plan.name, p.index + 1, p.frequency_hz,
                        ", ".join(f for f in self.repeat_flags if point.flags.get(f)),
                        repeats, MAX_REPEATS)
            point = self.measure_point(plan, p)
        if repeats and any(point.flags.get(f) for f in self.repeat_flags):
            log.warning("%s: point %d at %.6g Hz: still a stream fault after %d repeats; "
                        "stored flagged", plan.name, p.index + 1, p.frequency_hz, repeats)
        return point, repeats

    def measure_levelled(self, plan: SweepPlan, p: PointPlan) -> FRFPoint:
        """One point of a levelled plan (source auto level, :mod:`sinelab.sweep.level`).

        The point is measured (settled and checked as :meth:`measure_point` does) at the
        amplitude the controller starts from; while ``plan.level.channel``'s fundamental
        misses the target by more than the tolerance, the amplitude changes smoothly
        (:meth:`transition`) to the controller's next one and the point is measured again,
        with fresh settling. The last measurement is returned, at the amplitude it used,
        flagged ``level_unreached`` when the target was out of reach under the cap or not
        reached in ``max_iterations`` adjustments; ``extra`` holds the adjustments
        (``level_iterations``) and the excitation time before that measurement
        (``level_s``).
        """
        level = plan.level
        if self.level is None or self.level.level != level:
            out = next(o for o in self.instrument.outputs if o.name == plan.excitation_channel)
            self.level = LevelController(level, amplitude_cap(level, out.full_scale))
        ctl = self.level
        start_s = self.stats.signal_s
        a = ctl.start(p.amplitude, p.frequency_hz)
        self.transition(plan, p, a if self.held_amplitude is None else self.held_amplitude, a)
        tried: list[tuple[float, float]] = []
        repeats = 0
        while True:
            final_s = self.stats.signal_s
            point, r = self._measure_repeating(plan, replace(p, amplitude=a))
            repeats += r
            m = float(abs(point.phasor[level.channel][0]))
            tried.append((a, m))
            if ctl.reached(m):
                unreached = False
                break
            nxt = ctl.next(tried) if len(tried) <= level.max_iterations else None
            if nxt is None:
                unreached = True
                break
            log.debug("%s: point %d at %.6g Hz: level |%s| = %.4g (target %.4g) at amplitude "
                      "%.4g, adjusting to %.4g", plan.name, p.index + 1, p.frequency_hz,
                      level.channel, m, level.target, a, nxt)
            self.transition(plan, p, a, nxt)
            a = nxt
        if unreached:
            why = (f"at the cap {ctl.cap:.4g}" if a >= ctl.cap * (1.0 - 1e-12)
                   else f"after {len(tried) - 1} adjustments (level.max_iterations)")
            log.warning("%s: point %d at %.6g Hz: level not reached (%s): |%s| = %.4g, target "
                        "%.4g +- %.2g%%, amplitude %.4g; flagged %s", plan.name, p.index + 1,
                        p.frequency_hz, why, level.channel, m, level.target,
                        100.0 * level.tolerance, a, LEVEL_FLAG)
        elif len(tried) > 1:
            log.debug("%s: point %d at %.6g Hz: level reached after %d adjustment(s), amplitude "
                      "%.4g", plan.name, p.index + 1, p.frequency_hz, len(tried) - 1, a)
        ctl.learn(a, m, p.frequency_hz)
        extra = {**point.extra, "level_iterations": len(tried) - 1,
                 "level_s": final_s - start_s}
        if self.repeat_flags:
            extra["repeats"] = repeats
        return replace(point, flags={**point.flags, LEVEL_FLAG: unreached}, extra=extra)

    def transition(self, plan: SweepPlan, p: PointPlan, a_from: float, a_to: float) -> None:
        """Change the excitation amplitude from ``a_from`` to ``a_to`` at ``p``'s
        frequency: a raised cosine over whole blocks covering
        :data:`~sinelab.sweep.level.TRANSITION_PERIODS`, phase-continuous (nothing when
        the two agree to 1e-12)."""
        if abs(a_to - a_from) <= 1e-12 * max(abs(a_from), abs(a_to)):
            self.held_amplitude = a_to
            return
        dem = Demodulator(p.frequency_hz, self.instrument.sample_rate_hz, p.block_samples, 1)
        blocks = transition_blocks(p.periods_per_block)
        phases = (self.theta + dem.step * np.arange(blocks)) % (2.0 * np.pi)
        env = transition_envelope(a_from, a_to, blocks * p.block_samples)
        self._play(plan.excitation_channel, dem.excitation_blocks(1.0, phases) * env)
        self.theta = (self.theta + dem.step * blocks) % (2.0 * np.pi)
        self.held_amplitude = a_to

    def glide(self, plan: SweepPlan, f_from_hz: float, p: PointPlan) -> None:
        """Move the excitation from ``f_from_hz`` to ``p``'s frequency smoothly: the
        instantaneous frequency follows a raised cosine over whole blocks of ``p``
        covering :data:`~sinelab.sweep.resolution.GLIDE_PERIODS`, phase-continuous, at
        the amplitude playing (changed to ``p``'s on the way, but for a levelled plan,
        whose controller changes it at the new frequency). A monotonic auto sweep glides
        between its points: its steps are longer than a fine grid's, and an abrupt step
        kicks a nonlinear system near a fold onto the other branch early."""
        fs = self.instrument.sample_rate_hz
        a_from = p.amplitude if self.held_amplitude is None else self.held_amplitude
        a_to = a_from if plan.level is not None else p.amplitude
        n = glide_blocks(p.periods_per_block) * p.block_samples
        s = 0.5 - 0.5 * np.cos(np.pi * np.arange(n) / n)
        omega = 2.0 * np.pi * (f_from_hz + (p.frequency_hz - f_from_hz) * s) / fs
        phase = self.theta + np.concatenate(([0.0], np.cumsum(omega)))
        self._play(plan.excitation_channel,
                   (a_from + (a_to - a_from) * s) * np.sin(phase[:-1]))
        self.theta = float(phase[-1] % (2.0 * np.pi))
        self.held_amplitude = a_to

    def record_floor(self, plan: SweepPlan, samples: int) -> NoiseFloor | None:
        """Record every channel with the excitation at zero for ``samples`` samples (in
        chunks of at most a quarter of a second), before anything is played. A stream
        fault (a repeat flag: the record has a gap) records it again, up to
        :data:`MAX_REPEATS` times (counted in ``stats.floor_repeats``); a record still
        faulty then is not used (None: the run goes without a floor, as with
        ``noise_floor_s = 0``, and ``floor_faulty`` says why)."""
        fs = self.instrument.sample_rate_hz
        chunk = max(1, int(fs // 4))
        for attempt in range(MAX_REPEATS + 1):
            parts = []
            faulty = False
            done = 0
            while done < samples:
                n = min(chunk, samples - done)
                rec = self._play(plan.excitation_channel, np.zeros(n))
                parts.append(rec.matrix if rec.matrix is not None else np.stack(
                    [rec.data[c] for c in self.channels]))
                faulty |= any(bool(rec.flags.get(k)) for k in self.repeat_flags)
                done += n
            if not faulty or attempt == MAX_REPEATS:
                break
            self.stats.floor_repeats += 1
            log.warning("noise floor: stream fault, recording it again (repeat %d of at most "
                        "%d)", attempt + 1, MAX_REPEATS)
        self.floor_faulty = faulty
        if faulty:
            log.warning("noise floor: still a stream fault after %d repeats: the run goes "
                        "without a noise floor", MAX_REPEATS)
            return None
        record = np.concatenate(parts, axis=1)
        if log.isEnabledFor(logging.INFO):
            rms = np.sqrt(np.mean(record ** 2, axis=1))
            log.info("noise floor recorded: %.4g s (%d samples at %g Hz) with the excitation "
                     "at zero; rms %s", samples / fs, samples, fs,
                     ", ".join(f"{c} {r:.3g}" for c, r in zip(self.channels, rms)))
        return NoiseFloor(record, fs, self.channels)

    # -- whole runs ----------------------------------------------------------------------
    def run(self, plans: Sequence[SweepPlan], sink: Sink,
            prior: Mapping[str, Sequence[FRFPoint]] | None = None) -> RunStats:
        """Measure every plan in order on the running instrument, feeding ``sink``.

        The first plan's first point is preceded by the ramp-in, the last plan's last point
        followed by the ramp-out. On any exception (Ctrl-C included) the current sweep is
        ended with status ``"partial"``, the excitation ramped to zero, and the exception
        re-raised; every completed point has already reached the sink.

        ``prior`` maps a plan's name to the points measured before in a sweep being
        resumed (in measured order): its placement goes on after them
        (:class:`sinelab.sweep.resolution.Placement`; an auto-resolution plan needs
        them to place its next points, a fixed one starts at its point ``len``).
        """
        t_start = time.perf_counter()
        plans = [p for p in plans if p.points]
        last_point: tuple[SweepPlan, PointPlan] | None = None
        floor_n = floor_samples(plans) if plans else 0
        try:
            for i, plan in enumerate(plans):
                sink.begin(plan)
                self.stats.sweeps.append(plan.name)
                status = "partial"
                start = (self.stats.points, self.stats.unsettled)
                log.info("%s: sweep %s, %d planned points, %.6g..%.6g Hz%s", plan.name,
                         plan.direction, len(plan.points),
                         min(q.frequency_hz for q in plan.points),
                         max(q.frequency_hz for q in plan.points),
                         ", auto resolution" if plan.resolution.auto else "")
                try:
                    if i == 0 and floor_n:
                        self.floor = self.record_floor(plan, floor_n)
                    if self.floor is not None and hasattr(sink, "noise_floor"):
                        sink.noise_floor(plan, self.floor.summary())
                    # the plan's points; under auto resolution each decided from the
                    # points measured before it (sinelab.sweep.resolution)
                    placement = Placement(plan, self.responses,
                                          (prior or {}).get(plan.name, ()))
                    for k, p in enumerate(placement):
                        last_point = (plan, p)  # before the ramp-in: a failure there ramps out too
                        if i == 0 and k == 0:
                            self._ramp(plan, p, rising=True)
                        elif k > 0 and placement.glides:
                            self.glide(plan, f_last, p)
                        f_last = p.frequency_hz
                        point = placement.measured(p, self._measure_valid(plan, p))
                        _log_point(plan, p, point)
                        sink.point(plan, point)
                        self.stats.points += 1
                        self.stats.unsettled += not point.settled
                        if not point.settled:
                            self.stats.reasons[point.reason] = \
                                self.stats.reasons.get(point.reason, 0) + 1
                        self.stats.excess += bool(point.flags.get("excess_scatter"))
                        if point.settled and point.transient > plan.settling.tolerance:
                            self.stats.noise_limited += 1
                            self.stats.noise_limited_max = max(self.stats.noise_limited_max,
                                                               point.transient)
                        if self.progress is not None:
                            self.progress(plan, p, k + 1, self.stats.signal_s)
                    gaps = placement.unresolved
                    self.stats.unresolved += len(gaps)
                    self.stats.unresolved_hz.extend((plan.name, a, b) for a, b in gaps)
                    if gaps:
                        log.warning("%s: auto resolution left %d interval(s) changing by more "
                                    "than the limits: %s%s", plan.name, len(gaps),
                                    ", ".join(f"{a:.6g}-{b:.6g} Hz" for a, b in gaps[:10]),
                                    f" and {len(gaps) - 10} more" if len(gaps) > 10 else "")
                    status = "complete"
                    log.info("%s: sweep complete, %d points, %d unsettled", plan.name,
                             self.stats.points - start[0], self.stats.unsettled - start[1])
                finally:
                    sink.end(plan, status)
        finally:
            if last_point is not None:
                try:
                    plan_, p_ = last_point
                    if self.held_amplitude is not None and self.held_amplitude != p_.amplitude:
                        # a levelled point ends at the amplitude it found: ramp from there
                        p_ = replace(p_, amplitude=self.held_amplitude)
                    self._ramp(plan_, p_, rising=False)
                except BaseException:  # never mask the original error by a failed ramp
                    pass
            self.stats.wall_s += time.perf_counter() - t_start
        return self.stats


def _log_point(plan: SweepPlan, p: PointPlan, point: FRFPoint) -> None:
    """One measured point on the ``sinelab.sweep.scheduler`` logger: its line at DEBUG; an
    unsettled point and an instrument's flags at WARNING, ``excess_scatter`` at INFO (the
    level flag is logged where the level is decided)."""
    if log.isEnabledFor(logging.DEBUG):
        placed = point.extra.get("placement")
        log.debug("%s: point %d at %.6g Hz%s: settled %s, transient %.2g, settle %.4g s, "
                  "integration %.4g s", plan.name, p.index + 1, p.frequency_hz,
                  f" ({placed})" if placed else "", point.settled, point.transient,
                  point.settle_s, point.integration_s)
    if not point.settled:
        log.warning("%s: point %d at %.6g Hz not settled within settling.max_s (%s): "
                    "estimated transient %.2g", plan.name, p.index + 1, p.frequency_hz,
                    point.reason or "unknown", point.transient)
    fired = [k for k, v in point.flags.items() if v and k not in ("excess_scatter", LEVEL_FLAG)]
    if fired:
        log.warning("%s: point %d at %.6g Hz flagged %s", plan.name, p.index + 1,
                    p.frequency_hz, ", ".join(fired))
    if point.flags.get("excess_scatter"):
        log.info("%s: point %d at %.6g Hz scatters more than the noise floor explains "
                 "(excess_scatter)", plan.name, p.index + 1, p.frequency_hz)
