"""Frozen, validated stepped-sine plans: which frequencies, amplitudes and timings.

A plan is data: it can be printed, its measurement time estimated and tested without an
instrument. The engine (:mod:`sinelab.sweep.scheduler`) executes it.

Blocks
------
Every point is measured in *blocks* of a whole number ``P`` of periods, rounded to the
nearest whole number of samples ``N``. The frequency is exactly the one asked for: the
demodulator (:mod:`sinelab.sweep.demod`) fits the fundamental, the harmonics and a constant
by least squares, which is exact for any block length. One phase accumulator runs through
the whole sweep, so the excitation is phase-continuous when the frequency steps.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from sinelab.data.errors import ConfigError
from sinelab.instruments.base import MAX_FREQUENCY_RATIO


def _ceil(x: float) -> int:
    """Ceiling that forgives floating-point fuzz (10.000000001 -> 10)."""
    return int(math.ceil(x - 1e-9))


@dataclass(frozen=True)
class Settling:
    """Settling stage before each point's integration.

    Parameters
    ----------
    mode : {"adaptive", "fixed"}
        ``fixed``: settle ``periods`` periods (at least ``min_s``). ``adaptive``: settle at
        least that, then repeat blocks until the estimated transient left in every channel
        is below ``tolerance`` (relative), up to ``max_s``.
    periods : float
        Minimum settling, in periods of the point's frequency.
    min_s : float
        Minimum settling time, s.
    tolerance : float
        Relative error allowed for the transient left in a channel's fundamental. Also the
        threshold of the steady-state check that flags unsettled points in both modes.
    max_s : float
        Longest adaptive settling per point, s.
    noise_floor_s : float
        Noise floor recorded with the excitation at zero before the run (at least 8 blocks
        of the slowest point; see :mod:`sinelab.sweep.noise_floor`), s; 0 for none (the
        check then knows no noise level and takes a white residual of its model of the
        estimates for noise; the uncertainty comes from that residual alone).
    """

    mode: str = "adaptive"
    periods: float = 5.0
    min_s: float = 0.0
    tolerance: float = 1e-4
    max_s: float = 10.0
    noise_floor_s: float = 1.0

    def __post_init__(self) -> None:
        if self.mode not in ("adaptive", "fixed"):
            raise ConfigError(f"settling.mode = {self.mode!r}: must be 'adaptive' or 'fixed'")
        _nonneg("settling.periods", self.periods, "periods")
        _nonneg("settling.min_s", self.min_s, "s")
        if not (1e-9 <= self.tolerance < 1):
            raise ConfigError(
                f"settling.tolerance = {self.tolerance!r}: must be a number >= 1e-9 and < 1 "
                "(relative error)"
            )
        if not (self.max_s > 0 and math.isfinite(self.max_s)):
            raise ConfigError(f"settling.max_s = {self.max_s!r}: must be a number > 0 (s)")
        _nonneg("settling.noise_floor_s", self.noise_floor_s, "s")


@dataclass(frozen=True)
class Integration:
    """Integration stage of each point.

    Parameters
    ----------
    periods : int
        Minimum number of periods integrated.
    min_s : float
        Minimum integration time, s.
    harmonics : int
        Number of harmonics demodulated above the fundamental (orders 2 .. harmonics+1).
    blocks : int
        The integration is split into about this many blocks of whole periods (fewer when
        a period is too short in samples to demodulate on its own); their scatter checks
        the noise model and their trend the steady state.
    """

    periods: int = 10
    min_s: float = 0.0
    harmonics: int = 4
    blocks: int = 10

    def __post_init__(self) -> None:
        if not (isinstance(self.periods, int) and self.periods >= 1):
            raise ConfigError(f"integration.periods = {self.periods!r}: must be an integer >= 1")
        _nonneg("integration.min_s", self.min_s, "s")
        if not (isinstance(self.harmonics, int) and 0 <= self.harmonics <= 50):
            raise ConfigError(
                f"integration.harmonics = {self.harmonics!r}: must be an integer from 0 to 50"
            )
        if not (isinstance(self.blocks, int) and 1 <= self.blocks <= 1000):
            raise ConfigError(f"integration.blocks = {self.blocks!r}: must be an integer from 1 to 1000")


@dataclass(frozen=True)
class Ramp:
    """Raised-cosine amplitude ramp before the first point (and to zero after the last)."""

    periods: float = 10.0
    min_s: float = 0.0

    def __post_init__(self) -> None:
        _nonneg("excitation.ramp_periods", self.periods, "periods")
        _nonneg("excitation.ramp_min_s", self.min_s, "s")


@dataclass(frozen=True)
class Resolution:
    """Where the points go (``[frequencies] resolution``).

    Parameters
    ----------
    mode : {"fixed", "auto"}
        ``fixed``: the planned grid. ``auto``: the grid is the coarsest step, and the
        sweep places further points where its responses change (see
        :mod:`sinelab.sweep.resolution`).
    max_step_db, max_step_deg : float
        Largest change of every response's magnitude (dB) and phase (degrees) allowed
        between neighbouring points.
    min_step_ratio : float
        Finest spacing: neighbouring frequencies differ by at least this ratio (> 1).
    max_points : int
        Most points of the sweep.
    monotonic : bool
        Every point in the sweep's direction, the next step chosen from the trend of the
        last points, never going back (always so for ``direction = "up-down"``: nonlinear
        jumps depend on the history).
    """

    mode: str = "fixed"
    max_step_db: float = 1.0
    max_step_deg: float = 10.0
    min_step_ratio: float = 1.002
    max_points: int = 2000
    monotonic: bool = False

    def __post_init__(self) -> None:
        if self.mode not in ("fixed", "auto"):
            raise ConfigError(f"frequencies.resolution = {self.mode!r}: must be 'fixed' or "
                              "'auto'")
        for key, unit in (("max_step_db", "dB"), ("max_step_deg", "deg")):
            v = getattr(self, key)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (
                    v > 0 and math.isfinite(v)):
                raise ConfigError(f"frequencies.{key} = {v!r}: must be a number > 0 ({unit})")
        r = self.min_step_ratio
        if isinstance(r, bool) or not isinstance(r, (int, float)) or not (
                1 < r < 10 and math.isfinite(r)):
            raise ConfigError(f"frequencies.min_step_ratio = {r!r}: must be a number > 1 "
                              "and < 10 (ratio of neighbouring frequencies)")
        if not (isinstance(self.max_points, int) and not isinstance(self.max_points, bool)
                and 2 <= self.max_points <= 100_000):
            raise ConfigError(f"frequencies.max_points = {self.max_points!r}: must be an "
                              "integer from 2 to 100000")
        if not isinstance(self.monotonic, bool):
            raise ConfigError(f"frequencies.monotonic = {self.monotonic!r}: must be true or "
                              "false")

    @property
    def auto(self) -> bool:
        return self.mode == "auto"


@dataclass(frozen=True)
class Level:
    """Source auto level (``[excitation.level]``): at each point the excitation amplitude
    is adjusted until ``channel``'s fundamental has the peak amplitude ``target`` within
    ``tolerance`` (see :mod:`sinelab.sweep.level`).

    Parameters
    ----------
    channel : str
        Any recorded channel (checked against the instrument before the run).
    target : float
        Peak amplitude of that channel's fundamental, in its unit (> 0).
    tolerance : float
        Relative (0 < tolerance < 1).
    max_amplitude : float
        Never drive above this (excitation unit; inf: the output's full scale).
    max_iterations : int
        Most amplitude adjustments at one point.
    """

    channel: str
    target: float
    tolerance: float = 0.01
    max_amplitude: float = math.inf
    max_iterations: int = 8

    def __post_init__(self) -> None:
        if not isinstance(self.channel, str) or not self.channel:
            raise ConfigError(f"excitation.level.channel = {self.channel!r}: must be the "
                              "name of a recorded channel")
        t = self.target
        if isinstance(t, bool) or not isinstance(t, (int, float)) or not (
                t > 0 and math.isfinite(t)):
            raise ConfigError(f"excitation.level.target = {t!r}: must be a number > 0 (peak "
                              "amplitude, the channel's unit)")
        tol = self.tolerance
        if isinstance(tol, bool) or not isinstance(tol, (int, float)) or not (0 < tol < 1):
            raise ConfigError(f"excitation.level.tolerance = {tol!r}: must be a number > 0 "
                              "and < 1 (relative)")
        m = self.max_amplitude
        if isinstance(m, bool) or not isinstance(m, (int, float)) or not m > 0:
            raise ConfigError(f"excitation.level.max_amplitude = {m!r}: must be a number > 0 "
                              "(excitation unit)")
        if not (isinstance(self.max_iterations, int) and 1 <= self.max_iterations <= 100):
            raise ConfigError(f"excitation.level.max_iterations = {self.max_iterations!r}: "
                              "must be an integer from 1 to 100")


def _nonneg(name: str, value, unit: str) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (
            value >= 0 and math.isfinite(value)):
        raise ConfigError(f"{name} = {value!r}: must be a number >= 0 ({unit})")


@dataclass(frozen=True)
class PointPlan:
    """Timing of one point, all in whole coherent blocks.

    Attributes
    ----------
    frequency_hz : float
        Excitation frequency, Hz.
    amplitude : float
        Excitation amplitude (peak), unit of the excitation channel.
    periods_per_block, block_samples : int
    integration_blocks : int
    settle_blocks_min, settle_blocks_max : int
        Fixed mode: both equal. Adaptive: the range the engine may use.
    harmonics_valid : int
        How many of the requested harmonic orders 1..H+1 lie below Nyquist.
    """

    index: int
    frequency_hz: float
    amplitude: float
    periods_per_block: int
    block_samples: int
    integration_blocks: int
    settle_blocks_min: int
    settle_blocks_max: int
    harmonics_valid: int
    #: how the point was placed: "grid" (planned), "inserted" (auto resolution, between
    #: two measured points), "stepped" (auto resolution, monotonic: from the trend)
    placement: str = "grid"


@dataclass(frozen=True, eq=False)
class SweepPlan:
    """One sweep in one direction: the points in measurement order and their timing.

    Build with :func:`make_plans`; every field is validated there.
    """

    name: str
    direction: str
    sample_rate_hz: float
    excitation_channel: str
    points: tuple[PointPlan, ...]
    settling: Settling
    integration: Integration
    ramp: Ramp
    ramp_blocks: int = field(default=0)
    #: whether this sweep starts the run (ramp-in) and ends it (ramp-out): an up-down run
    #: ramps in before its up sweep and out after its down sweep only
    ramp_in: bool = True
    ramp_out: bool = True
    #: samples of noise floor recorded before this sweep (the run's first; see
    #: :func:`floor_samples`)
    floor_samples: int = 0
    #: where the points go (auto resolution places points beyond ``points``, the coarse grid)
    resolution: Resolution = field(default_factory=Resolution)
    #: source auto level, or None (the planned amplitudes)
    level: Level | None = None
    #: the excitation amplitude as configured (number or table), for points placed later
    amplitude_spec: object = None

    @property
    def frequency_hz(self) -> np.ndarray:
        return np.array([p.frequency_hz for p in self.points])

    @property
    def amplitude(self) -> np.ndarray:
        return np.array([p.amplitude for p in self.points])

    def point_at(self, frequency_hz: float, index: int, placement: str) -> PointPlan:
        """A point of this plan at another frequency (auto resolution), timed as the
        planned points are, with the configured amplitude there."""
        spec = self.amplitude_spec if self.amplitude_spec is not None else (
            self.points[0].amplitude if self.points else 1.0)
        amp = float(amplitude_at(spec, np.array([float(frequency_hz)]))[0])
        p = _point(index, float(frequency_hz), amp, self.sample_rate_hz, self.settling,
                   self.integration)
        return dataclasses.replace(p, placement=placement)

    def point_time_s(self, p: PointPlan, which: str = "min") -> float:
        settle = p.settle_blocks_min if which == "min" else p.settle_blocks_max
        return (settle + p.integration_blocks) * p.block_samples / self.sample_rate_hz

    def estimate_s(self) -> tuple[float, float]:
        """Excitation (signal) time of the sweep, s: (shortest, longest) under adaptive
        settling; both equal for fixed settling. Includes the ramps and the noise floor
        recorded before it."""
        ramp = self.floor_samples / self.sample_rate_hz
        if self.points:
            first, last = self.points[0], self.points[-1]
            # ramp-in in blocks of the first point, ramp-out in blocks of the last (as the
            # scheduler plays them: ramp_blocks_for(ramp, point) each)
            ramp += (self.ramp_in * self.ramp_blocks * first.block_samples
                    + self.ramp_out * ramp_blocks_for(self.ramp, last) * last.block_samples
                    ) / self.sample_rate_hz
        lo = sum(self.point_time_s(p, "min") for p in self.points)
        hi = sum(self.point_time_s(p, "max") for p in self.points)
        return lo + ramp, hi + ramp


def frequency_grid(*, start_hz=None, stop_hz=None, points=None, spacing="log",
                   list_hz=None) -> np.ndarray:
    """Requested frequencies, ascending, Hz. Either ``list_hz`` or start/stop/points."""
    if list_hz is not None:
        if any(v is not None for v in (start_hz, stop_hz, points)):
            raise ConfigError(
                "frequencies.list_hz: give either list_hz or start_hz/stop_hz/points, not both"
            )
        f = np.asarray(list_hz, dtype=float)
        if f.ndim != 1 or f.size == 0:
            raise ConfigError(f"frequencies.list_hz = {list_hz!r}: must be a non-empty list (Hz)")
        if np.any(~np.isfinite(f)) or np.any(f <= 0):
            bad = f[~(np.isfinite(f) & (f > 0))][0]
            raise ConfigError(f"frequencies.list_hz contains {bad!r}: every frequency must be > 0 (Hz)")
        if np.any(np.diff(f) <= 0):
            i = int(np.flatnonzero(np.diff(f) <= 0)[0])
            raise ConfigError(
                f"frequencies.list_hz = {f.tolist()!r}: must be strictly increasing "
                f"({f[i]:g} then {f[i + 1]:g}); use direction = \"down\" to sweep downwards"
            )
        return f
    for key, value in (("start_hz", start_hz), ("stop_hz", stop_hz), ("points", points)):
        if value is None:
            raise ConfigError(f"frequencies.{key} is missing: give start_hz, stop_hz and points, or list_hz")
    for key, value in (("start_hz", start_hz), ("stop_hz", stop_hz)):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not (
                math.isfinite(value) and value > 0):
            raise ConfigError(f"frequencies.{key} = {value!r}: must be a number > 0 (Hz)")
    if not stop_hz > start_hz:
        raise ConfigError(
            f"frequencies.stop_hz = {stop_hz!r}: must be > start_hz = {start_hz!r}; "
            "use direction = \"down\" to sweep downwards"
        )
    if isinstance(points, bool) or not isinstance(points, int) or points < 2:
        raise ConfigError(f"frequencies.points = {points!r}: must be an integer >= 2")
    if spacing == "log":
        return np.geomspace(start_hz, stop_hz, points)
    if spacing == "lin":
        return np.linspace(start_hz, stop_hz, points)
    raise ConfigError(f"frequencies.spacing = {spacing!r}: must be 'log' or 'lin'")


def amplitude_at(amplitude, frequency_hz: np.ndarray) -> np.ndarray:
    """Excitation amplitude per point from a scalar or a table.

    A table is ``{frequency_hz = [...], value = [...]}``, interpolated linearly in
    log-frequency; it must cover every planned frequency.
    """
    f = np.asarray(frequency_hz, dtype=float)
    if isinstance(amplitude, (int, float)) and not isinstance(amplitude, bool):
        if not (math.isfinite(amplitude) and amplitude > 0):
            raise ConfigError(f"excitation.amplitude = {amplitude!r}: must be a number > 0")
        return np.full(f.shape, float(amplitude))
    if isinstance(amplitude, dict):
        unknown = set(amplitude) - {"frequency_hz", "value"}
        if unknown:
            raise ConfigError(
                f"excitation.amplitude.{sorted(unknown)[0]}: unknown key; a table has "
                "frequency_hz and value"
            )
        tf, tv = amplitude.get("frequency_hz"), amplitude.get("value")
        try:
            tf = np.asarray(tf, dtype=float)
            tv = np.asarray(tv, dtype=float)
        except (TypeError, ValueError):
            raise ConfigError(
                f"excitation.amplitude = {amplitude!r}: frequency_hz and value must be lists "
                "of numbers"
            ) from None
        if tf.ndim != 1 or tf.shape != tv.shape or tf.size < 1:
            raise ConfigError(
                "excitation.amplitude: frequency_hz and value must be lists of equal, "
                f"non-zero length (got {tf.size} and {tv.size})"
            )
        if np.any(~np.isfinite(tf)) or np.any(tf <= 0) or np.any(np.diff(tf) <= 0):
            raise ConfigError(
                f"excitation.amplitude.frequency_hz = {tf.tolist()!r}: must be positive and "
                "strictly increasing (Hz)"
            )
        if np.any(~np.isfinite(tv)) or np.any(tv <= 0):
            raise ConfigError(f"excitation.amplitude.value = {tv.tolist()!r}: every value must be > 0")
        lo, hi = f.min(), f.max()
        if lo < tf[0] * (1 - 1e-12) or hi > tf[-1] * (1 + 1e-12):
            raise ConfigError(
                f"excitation.amplitude.frequency_hz covers {tf[0]:g}..{tf[-1]:g} Hz: must "
                f"cover the planned {lo:g}..{hi:g} Hz"
            )
        if tf.size == 1:
            return np.full(f.shape, tv[0])
        return np.interp(np.log(f), np.log(tf), tv)
    raise ConfigError(
        f"excitation.amplitude = {amplitude!r}: must be a number > 0 or a table "
        "{frequency_hz = [...], value = [...]}"
    )


#: fewest samples in a block: enough for the fit to have spare degrees of freedom
MIN_BLOCK_SAMPLES = 16
#: block estimates the steady-state check needs (see sinelab.sweep.steady)
CHECK_BLOCKS = 8


def _point(index, f, amp, fs, settling: Settling, integration: Integration) -> PointPlan:
    if f > MAX_FREQUENCY_RATIO * fs:
        raise ConfigError(
            f"frequencies: {f:g} Hz is too high: must be <= {MAX_FREQUENCY_RATIO:g} x "
            f"instrument.sample_rate_hz = {MAX_FREQUENCY_RATIO * fs:g} Hz "
            f"(at least {1 / MAX_FREQUENCY_RATIO:g} samples per period)"
        )
    h_valid = max(k for k in range(1, integration.harmonics + 2) if k * f < 0.5 * fs)
    total_periods = max(integration.periods, _ceil(integration.min_s * f))
    min_samples = max(MIN_BLOCK_SAMPLES, 4 * (2 * h_valid + 1))
    ppb = max(total_periods // integration.blocks, _ceil(min_samples * f / fs), 1)
    blocks = _ceil(total_periods / ppb)
    n = int(round(ppb * fs / f))
    settle_min = _ceil(max(settling.periods, settling.min_s * f) / ppb)
    # the steady-state check needs CHECK_BLOCKS block estimates in all, and the first
    # block after a frequency step (which holds the step's non-modal part, see
    # sinelab.sweep.steady) is never integrated
    settle_min = max(settle_min, CHECK_BLOCKS - blocks, 1)
    if settling.mode == "fixed":
        settle_max = settle_min
    else:
        settle_max = max(settle_min, int(math.floor(settling.max_s * fs / n)))
    return PointPlan(index, float(f), float(amp), ppb, n, blocks, settle_min, settle_max,
                     h_valid)


def ramp_blocks_for(ramp: Ramp, point: PointPlan) -> int:
    """Whole blocks of ``point`` that cover the ramp (at least ``ramp.periods``, ``ramp.min_s``)."""
    return _ceil(max(ramp.periods, ramp.min_s * point.frequency_hz) / point.periods_per_block)


def make_plans(*, name: str, sample_rate_hz: float, excitation_channel: str,
               frequency_hz: np.ndarray, amplitude, direction: str = "up",
               settling: Settling = Settling(), integration: Integration = Integration(),
               ramp: Ramp = Ramp(), resolution: Resolution = Resolution(),
               level: Level | None = None) -> tuple[SweepPlan, ...]:
    """Validated plans, one per direction (``"up-down"`` gives two: ``NAME-up``, ``NAME-down``).

    Parameters
    ----------
    frequency_hz : ndarray
        Requested frequencies, strictly increasing, Hz (see :func:`frequency_grid`).
    amplitude : float or dict
        Excitation amplitude, scalar or table (see :func:`amplitude_at`); with ``level``,
        the first point's starting amplitude.
    resolution : Resolution
        ``frequency_hz`` is the coarse grid under auto resolution; an up-down sweep is then
        always monotonic.
    level : Level or None
    """
    if direction not in ("up", "down", "up-down"):
        raise ConfigError(f"frequencies.direction = {direction!r}: must be 'up', 'down' or 'up-down'")
    if resolution.auto and direction == "up-down" and not resolution.monotonic:
        resolution = dataclasses.replace(resolution, monotonic=True)
    if not (isinstance(sample_rate_hz, (int, float)) and math.isfinite(sample_rate_hz)
            and sample_rate_hz > 0):
        raise ConfigError(f"instrument.sample_rate_hz = {sample_rate_hz!r}: must be a number > 0 (Hz)")
    f = np.asarray(frequency_hz, dtype=float)
    amps = amplitude_at(amplitude, f)
    pts = [_point(i, fi, ai, float(sample_rate_hz), settling, integration)
           for i, (fi, ai) in enumerate(zip(f, amps))]
    directions = ["up", "down"] if direction == "up-down" else [direction]
    plans = []
    for i, d in enumerate(directions):
        ordered = pts if d == "up" else pts[::-1]
        ordered = tuple(dataclasses.replace(p, index=k) for k, p in enumerate(ordered))
        ramp_blocks = ramp_blocks_for(ramp, ordered[0])
        plans.append(SweepPlan(
            name=f"{name}-{d}" if direction == "up-down" else name, direction=d,
            sample_rate_hz=float(sample_rate_hz), excitation_channel=excitation_channel,
            points=ordered, settling=settling, integration=integration, ramp=ramp,
            ramp_blocks=ramp_blocks, ramp_in=i == 0, ramp_out=i == len(directions) - 1,
            resolution=resolution, level=level, amplitude_spec=amplitude))
    n = floor_samples(plans)
    if n:
        plans[0] = dataclasses.replace(plans[0], floor_samples=n)
    return tuple(plans)


#: the noise floor holds at least this many integrations (plus 8 blocks) of every point
FLOOR_WINDOWS = 6


def floor_samples(plans) -> int:
    """Samples of noise floor a run records before its first sweep: the longest
    ``settling.noise_floor_s`` of its plans, and at least :data:`FLOOR_WINDOWS`
    integrations plus 8 blocks of every point (see :mod:`sinelab.sweep.noise_floor`); 0
    when every plan sets ``noise_floor_s = 0``."""
    seconds = max((p.settling.noise_floor_s for p in plans), default=0.0)
    if seconds <= 0 or not plans:
        return 0
    fs = plans[0].sample_rate_hz
    longest = max(((FLOOR_WINDOWS * q.integration_blocks + 8) * q.block_samples
                   for p in plans for q in p.points), default=0)
    return int(max(math.ceil(seconds * fs - 1e-9), longest))
