"""Source auto level: the excitation amplitude that holds one channel at a target.

With ``[excitation.level]`` (a :class:`~sinelab.sweep.plan.Level`), the engine
(:meth:`sinelab.sweep.scheduler.Engine.measure_levelled`) measures each point at an
amplitude, and while ``channel``'s fundamental is not within ``tolerance`` (relative) of
``target`` it changes the amplitude smoothly (:func:`transition_envelope`), settles afresh
and measures the point again, with the full steady-state check. This module decides the
amplitudes (:class:`LevelController`):

* a point starts from the previous point's ratio ``amplitude / |channel|`` times the
  target (the first point from the planned amplitude), carried on along the trend of the
  last two points in log-log (the ratio changes smoothly with frequency);
* each adjustment is a secant step on ``log |channel|`` against ``log amplitude`` through
  the last two measurements (the first adjustment takes the ratio, slope 1); once two
  measurements bracket the target, a step that would leave the bracket, or a bracket that
  has not halved (in log) in two steps, halves it instead. A loop with a dead zone makes ``|channel|(amplitude)`` nonlinear but
  monotonic, so this converges in a few steps; a slope that is not positive (noise, a
  non-monotonic response) falls back to the ratio. No step changes the amplitude by more
  than :data:`MAX_STEP_RATIO`;
* the amplitude never exceeds the cap, ``max_amplitude`` or the output's full scale
  (:func:`amplitude_cap`); a point that is below the target at the cap is stored there
  and flagged :data:`LEVEL_FLAG` (``level_unreached``), as is a point that used up
  ``max_iterations`` adjustments (stored at its last amplitude).

Per point, levelled sweeps store :data:`LEVEL_EXTRA`: how many adjustments were made
(``level_iterations``) and the excitation time spent before the stored measurement
(``level_s``: the earlier measurements and the transitions). Sweeps without a level have
neither, nor the flag.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from sinelab.sweep.plan import Level

#: the flag of a levelled point whose target was not reached
LEVEL_FLAG = "level_unreached"
#: per-point diagnostics of a levelled sweep: (name, dtype, unit)
LEVEL_EXTRA = (("level_iterations", "i8", "1"), ("level_s", "f8", "s"))
#: shortest smooth transition between two amplitudes, in periods (whole blocks cover it)
TRANSITION_PERIODS = 2.0
#: most one adjustment multiplies or divides the amplitude by
MAX_STEP_RATIO = 10.0
#: the trend of the last two points changes the starting ratio by at most this factor
TREND_RATIO = 2.0
#: secant slopes (d log|channel| / d log amplitude) are kept within these
SLOPE_RANGE = (0.05, 20.0)


def amplitude_cap(level: Level, full_scale: float) -> float:
    """The largest amplitude a levelled sweep may play: ``max_amplitude`` or the output's
    ``full_scale``, whichever is smaller."""
    return float(min(level.max_amplitude, full_scale))


def transition_envelope(a_from: float, a_to: float, samples: int) -> np.ndarray:
    """Amplitude over a smooth change from ``a_from`` to ``a_to``: a raised cosine of
    ``samples`` samples, reaching ``a_to`` on the sample after the last."""
    x = np.arange(samples) / samples
    return a_from + (a_to - a_from) * (0.5 - 0.5 * np.cos(np.pi * x))


def transition_blocks(periods_per_block: int) -> int:
    """Whole blocks of a point that cover :data:`TRANSITION_PERIODS`."""
    return max(1, int(math.ceil(TRANSITION_PERIODS / periods_per_block - 1e-9)))


class LevelController:
    """The amplitudes of a levelled sweep, point by point.

    Parameters
    ----------
    level : Level
    cap : float
        The largest amplitude allowed (:func:`amplitude_cap`).

    Attributes
    ----------
    ratio : float or None
        ``amplitude / |channel|`` of the last point, where the next point starts.
    """

    def __init__(self, level: Level, cap: float):
        if not cap > 0:
            raise ValueError(f"cap = {cap!r}: must be > 0")
        self.level = level
        self.cap = float(cap)
        self.ratio: float | None = None
        self._history: deque = deque(maxlen=2)   # (frequency_hz, ratio) of the last points

    def start(self, planned: float, frequency_hz: float | None = None) -> float:
        """The first amplitude of a point: the previous point's ratio times the target,
        or ``planned`` at the first point; never above the cap.

        With ``frequency_hz`` and two points before, the ratio is carried on along the
        trend of the last two in log-log (times at most :data:`TREND_RATIO` either way):
        a loop's responses change smoothly between neighbouring points."""
        if self.ratio is None:
            return float(min(planned, self.cap))
        ratio = self.ratio
        if frequency_hz is not None and len(self._history) == 2:
            (f0, r0), (f1, r1) = self._history
            if f0 > 0 and f1 > 0 and f0 != f1 and frequency_hz > 0:
                k = math.log(frequency_hz / f1) / math.log(f1 / f0)
                factor = math.exp(k * math.log(r1 / r0))
                ratio *= min(max(factor, 1.0 / TREND_RATIO), TREND_RATIO)
        return float(min(ratio * self.level.target, self.cap))

    def reached(self, measured: float) -> bool:
        """Whether ``measured`` (``|channel|``) is within the tolerance of the target."""
        return abs(measured / self.level.target - 1.0) <= self.level.tolerance

    def next(self, tried) -> float | None:
        """The next amplitude after the measurements ``tried`` (``(amplitude,
        |channel|)`` pairs of this point, in order), or None when the target is out of
        reach (below it at the cap)."""
        target = self.level.target
        a_last, m_last = tried[-1]
        at_cap = [m for a, m in tried if a >= self.cap * (1.0 - 1e-12)]
        if at_cap and max(at_cap) < target:
            return None
        below = [(a, m) for a, m in tried if m < target]
        above = [(a, m) for a, m in tried if m >= target]
        slope = 1.0
        if len(tried) >= 2:
            (a0, m0), (a1, m1) = tried[-2], tried[-1]
            if a0 > 0 and a1 > 0 and m0 > 0 and m1 > 0 and a0 != a1:
                s = (math.log(m1) - math.log(m0)) / (math.log(a1) - math.log(a0))
                if math.isfinite(s) and s > 0:
                    slope = min(max(s, SLOPE_RANGE[0]), SLOPE_RANGE[1])
        if m_last > 0 and math.isfinite(m_last):
            step = (math.log(target) - math.log(m_last)) / slope
        else:
            step = math.inf     # a silent channel: up by the largest step
        step = min(max(step, -math.log(MAX_STEP_RATIO)), math.log(MAX_STEP_RATIO))
        a = a_last * math.exp(step)
        if below and above:
            # a bracket: the secant's step must land inside it, and the bracket must halve
            # (in log) every two steps; else the step halves it
            lo, hi = _bracket(tried, target)
            widths = [w for w in (_width(tried[:k], target) for k in range(1, len(tried) + 1))
                      if w is not None]
            slow = len(widths) >= 3 and widths[-1] > 0.5 * widths[-3]
            if slow or not (min(lo, hi) < a < max(lo, hi)):
                a = math.sqrt(lo * hi)
        return float(min(a, self.cap))

    def learn(self, amplitude: float, measured: float,
              frequency_hz: float | None = None) -> None:
        """Keep the ratio of a point's stored measurement (at ``frequency_hz``) for the
        next point."""
        if measured > 0 and math.isfinite(measured) and amplitude > 0:
            self.ratio = amplitude / measured
            if frequency_hz is None:
                self._history.clear()
            else:
                self._history.append((float(frequency_hz), self.ratio))


def _bracket(tried, target):
    """The amplitudes of the measurements nearest the target below and above it."""
    below = [(a, m) for a, m in tried if m < target]
    above = [(a, m) for a, m in tried if m >= target]
    return max(below, key=lambda t: t[1])[0], min(above, key=lambda t: t[1])[0]


def _width(tried, target) -> float | None:
    """The bracket's width in log amplitude after ``tried`` (None before there is one)."""
    if not (any(m < target for _, m in tried) and any(m >= target for _, m in tried)):
        return None
    lo, hi = _bracket(tried, target)
    return abs(math.log(hi / lo))
