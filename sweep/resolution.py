"""Auto resolution: where the points of a sweep go (``[frequencies] resolution = "auto"``).

The planned grid (``plan.points``) is the coarsest step. The sweep measures it and places
further points where the responses change, until between neighbouring measured points
every response (each of the config's ``[responses]``; without any, every channel's
fundamental over the excitation amplitude) changes by at most ``max_step_db`` in
magnitude and ``max_step_deg`` in phase (differences wrapped to +-180 deg); never closer
than ``min_step_ratio`` (f2 / f1), at most ``max_points`` points in all.

Two ways of placing them:

* **Inserting** (``direction = "up"`` or ``"down"``, the default): the grid first, then
  passes over the measured points sorted by frequency. A pass bisects (in log frequency)
  every interval whose change is too big, and every interval that holds the vertex of a
  local extremum beyond the limits: through an extremum of a magnitude or phase at a
  measured point (a significant change of sign on both sides) a parabola in ``log f``
  gives the vertex; the interval holding it changes by about ``|y* - y_a| + |y* - y_b|``,
  and for a magnitude the vertex must be within ``max_step_db / 4`` of the measured
  extremum (so a peak between two points is bisected onto). The midpoints of a pass are
  measured in the sweep's direction (``placement = "inserted"``), the intervals with the
  largest excess first when ``max_points`` would be exceeded. An interval is not split
  when its halves would be closer than ``min_step_ratio``.
* **Stepping** (``monotonic = true``, and always for ``direction = "up-down"``: nonlinear
  jumps depend on the history): every point in the sweep's direction, never going back.
  The next step is chosen from the trend of the last points, like the SR785's auto
  resolution: per response and quantity, the rate of change over the last step (and its
  growth over the last two steps: a curvature) predicts the change of a step ``h``,
  ``r h + k h^2 / 2`` (its variation through the vertex when there is one inside); the
  step keeps it at :data:`TARGET` of the limit. Where the rate grows towards a
  singularity (a resonance, an anti-resonance, a fold), ``1 / rate`` is extrapolated
  linearly to where it vanishes, and the step goes at most :data:`SINGULAR_SHARE` of the
  way there. Rates and their growth count only beyond :data:`K_NOISE` times their noise.
  A step grows at most :data:`GROWTH` times per point (from the step planned, when the
  last one was cut short by a grid point), is never finer than ``min_step_ratio``, and
  never passes a grid point (every grid point is measured, ``placement = "grid"``; the
  others are ``"stepped"``). A step that turned out too big makes the next one smaller
  in proportion. The first step is :data:`FIRST_STEP` of the grid's. A stepping sweep
  cannot go back: a feature that its last points do not announce (a zero and a pole
  close together, whose far fields cancel) can fall inside one step, and a jump at the
  end of a branch that nothing announces (a linear branch ending where the nonlinearity
  engages) is bracketed only by the step it falls in; a finer grid or tighter limits
  keep the steps short there. Between its points a monotonic sweep glides (the
  frequency moves along a raised cosine over :data:`GLIDE_PERIODS`, phase-continuous,
  see ``Engine.glide``): an abrupt step of a few per cent kicks a nonlinear system near
  the end of its branch onto the other one early, which a fine grid's small steps do not.

Noise and flags: a change is judged beyond its noise, ``max(0, |dy| - K sigma_dy)`` with
``K =`` :data:`K_NOISE` and ``sigma_dy`` from the two points' uncertainties (and an
unsettled point's estimated transient, added to its uncertainty); a change smaller than
the noise is not a feature, and a flagged point (``excess_scatter``: its own scatter is its
uncertainty) refines no more than its uncertainty allows. Refinement of an interval stops
at ``min_step_ratio`` in any case, so it always ends.

Use: :class:`Placement` is what the engine iterates (``for p in placement: ...;
placement.measured(p, point)``); for a fixed plan it is the plan's points and changes
nothing. Given the points a resumed sweep already has (``prior``), it replays them and
goes on where the sweep would have. ``unresolved`` lists what stayed beyond the limits
(at ``min_step_ratio``, a jump, ``max_points``). :func:`place` runs the same placement on
any function of frequency (an exact response, a prediction), for tests, benches and
predictions.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from dataclasses import replace
from typing import Callable, Iterator, Sequence

import numpy as np

from sinelab.data.errors import ConfigError
from sinelab.data.frf import FRFPoint, ResponseSpec
from sinelab.sweep.plan import PointPlan, Resolution, SweepPlan

log = logging.getLogger(__name__)

#: the per-point marker of auto sweeps (``SweepLayout.extra``): how each point was placed
PLACEMENT_EXTRA = (("placement", "str", ""),)
#: a change within K standard uncertainties of the difference is noise
K_NOISE = 2.0
#: the stepping mode keeps the predicted change of the next step at this share of the limit
TARGET = 0.75
#: the stepping mode's step grows at most this many times from one point to the next
GROWTH = 2.0
#: the stepping mode goes at most this share of the way to where 1/rate vanishes
SINGULAR_SHARE = 0.25
#: the stepping mode's first step, as a share of the grid step
FIRST_STEP = 0.25
#: a monotonic sweep glides from one point's frequency to the next over at least this
#: many periods (of the next point; whole blocks), instead of stepping abruptly
GLIDE_PERIODS = 10.0
#: a magnitude extremum's vertex must be within this share of max_step_db of the
#: measured extremum (inserting mode)
PEAK_SHARE = 0.25

_DB = 20.0 / math.log(10.0)


def check_resolution(plan: SweepPlan) -> None:
    """Refuse an auto plan whose ``max_points`` cannot hold its grid."""
    res = plan.resolution
    if res.auto and res.max_points < len(plan.points):
        raise ConfigError(f"frequencies.max_points = {res.max_points}: must be at least the "
                          f"{len(plan.points)} points of the grid (frequencies.points)")


# -- the quantities judged ------------------------------------------------------------------

def quantities(value: np.ndarray, uncertainty: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Magnitude (dB) and phase (deg, wrapped) of every response, interleaved, and their
    standard uncertainties (one component of the complex ``uncertainty`` each).

    Parameters
    ----------
    value : ndarray, complex, shape (R,)
    uncertainty : ndarray, shape (R,)
        Standard uncertainty of each complex value (both components together).

    Returns
    -------
    y, sigma : ndarray, shape (2 R,)
        ``[dB_0, deg_0, dB_1, deg_1, ...]``; NaN where a value is zero or not finite.
    """
    h = np.asarray(value, dtype=complex)
    u = np.asarray(uncertainty, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        a = np.abs(h)
        rel = u / np.sqrt(2.0) / a
        y = np.empty(2 * h.size)
        s = np.empty(2 * h.size)
        y[0::2] = _DB * np.log(a)
        y[1::2] = np.degrees(np.angle(h))
        s[0::2] = _DB * rel
        s[1::2] = np.degrees(rel)
    bad = ~(np.isfinite(h.real) & np.isfinite(h.imag) & (a > 0))
    bad = np.repeat(bad, 2)
    y[bad] = np.nan
    s[~np.isfinite(s)] = np.inf
    s[bad] = np.nan
    return y, s


def _limits(res: Resolution, n_responses: int) -> np.ndarray:
    return np.tile([res.max_step_db, res.max_step_deg], n_responses).astype(float)


def _phase_mask(n_quantities: int) -> np.ndarray:
    m = np.zeros(n_quantities, dtype=bool)
    m[1::2] = True
    return m


def _diff(y1: np.ndarray, y0: np.ndarray, phase: np.ndarray) -> np.ndarray:
    """``y1 - y0``, the phases' wrapped to [-180, 180)."""
    d = y1 - y0
    d[..., phase] = (d[..., phase] + 180.0) % 360.0 - 180.0
    return d


def _excess(d: np.ndarray, s0: np.ndarray, s1: np.ndarray) -> np.ndarray:
    """``|d|`` beyond its noise, ``max(0, |d| - K hypot(s0, s1))``; 0 where not known."""
    with np.errstate(invalid="ignore"):
        e = np.abs(d) - K_NOISE * np.hypot(s0, s1)
    e = np.where(np.isfinite(e), e, 0.0)
    return np.maximum(e, 0.0)


# -- inserting ------------------------------------------------------------------------------

class _Walker:
    """The grid (in plan order), then what the subclass places; ``next()`` gives
    ``(frequency_hz, placement, grid_index)`` (grid_index -1 for placed points) or None."""

    def __init__(self, grid_hz: Sequence[float], resolution: Resolution):
        self.grid = np.asarray(grid_hz, dtype=float)
        self.res = resolution
        self.h_min = math.log(resolution.min_step_ratio)
        self.descending = self.grid.size > 1 and self.grid[-1] < self.grid[0]
        self.x: list[float] = []
        self.y: list[np.ndarray] = []
        self.s: list[np.ndarray] = []
        self.limits: np.ndarray | None = None
        self.phase: np.ndarray | None = None

    def add(self, frequency_hz: float, value, uncertainty) -> None:
        y, s = quantities(np.atleast_1d(value), np.atleast_1d(uncertainty))
        if self.limits is None:
            self.limits = _limits(self.res, y.size // 2)
            self.phase = _phase_mask(y.size)
        self.x.append(math.log(float(frequency_hz)))
        self.y.append(y)
        self.s.append(s)

    @property
    def count(self) -> int:
        return len(self.x)


class Inserting(_Walker):
    """Bisection passes after the grid (see the module docstring)."""

    def __init__(self, grid_hz, resolution: Resolution):
        super().__init__(grid_hz, resolution)
        self.queue: deque = deque((float(f), "grid", i) for i, f in enumerate(self.grid))
        self._grid_left = len(self.queue)
        #: refinement passes planned so far (each bisects the intervals beyond the limits)
        self.passes = 0

    def replay(self, frequency_hz, value, uncertainty, placement: str) -> None:
        """Take in a point measured before (a resumed sweep), in measured order: where
        this walker would have placed it, as if it had (its passes as they were); else as
        it is."""
        item = self.next()
        if item is not None and _same(item[0], frequency_hz):
            self.add(frequency_hz, value, uncertainty)
            return
        if item is not None:
            self.queue.appendleft(item)
            self._grid_left += item[1] == "grid"
        self.add(frequency_hz, value, uncertainty)
        hit = next((it for it in self.queue if _same(it[0], frequency_hz)), None)
        if hit is not None:
            self.queue.remove(hit)
            self._grid_left -= hit[1] == "grid"

    def next(self):
        if not self.queue and self._grid_left == 0:
            self._plan_pass()
        if not self.queue:
            return None
        item = self.queue.popleft()
        if item[1] == "grid":
            self._grid_left -= 1
        return item

    def scores(self):
        """Per interval of the measured points sorted by frequency: its lower and upper
        log frequency and its score (the largest change over its limit, beyond noise;
        above 1 it should be split)."""
        x = np.asarray(self.x)
        order = np.argsort(x, kind="stable")
        x = x[order]
        y = np.asarray(self.y)[order]
        s = np.asarray(self.s)[order]
        lim = self.limits
        d = _diff(y[1:], y[:-1], self.phase)                      # (n-1, Q)
        noise = K_NOISE * np.hypot(s[1:], s[:-1])
        score = np.max(_excess(d, s[1:], s[:-1]) / lim, axis=1, initial=0.0)
        n = x.size
        if n >= 3:
            dl, dr = d[:-1], d[1:]                                # around points 1..n-2
            nl, nr = noise[:-1], noise[1:]
            with np.errstate(invalid="ignore"):
                ext = (np.sign(dl) * np.sign(dr) < 0) & (np.abs(dl) > nl) & (np.abs(dr) > nr)
            ext &= np.isfinite(dl) & np.isfinite(dr)
            if np.any(ext):
                h1 = (x[1:-1] - x[:-2])[:, None]
                h2 = (x[2:] - x[1:-1])[:, None]
                with np.errstate(divide="ignore", invalid="ignore"):
                    s1, s2 = dl / h1, dr / h2
                    c = (s2 - s1) / (0.5 * (h1 + h2))             # second derivative
                    sj = s1 + c * h1 / 2                          # slope at the point
                    off = -sj / c                                 # vertex - x_j
                    top = -sj * sj / (2 * c)                      # y* - y_j
                ok = ext & np.isfinite(off) & np.isfinite(top)
                left = off < 0
                # the interval holding the vertex varies by |y* - y_a| + |y* - y_b|
                var_l = np.abs(top) + np.abs(top + dl)            # y* - y_{j-1} = top + dl
                var_r = np.abs(top) + np.abs(top - dr)            # y* - y_{j+1} = top - dr
                var = np.where(left, var_l, var_r) / lim
                mag = ~self.phase
                peak = np.where(mag, np.abs(top) / (PEAK_SHARE * lim), 0.0)
                sc = np.where(ok, np.maximum(var, peak), 0.0)     # (n-2, Q)
                j = np.arange(1, n - 1)[:, None] * np.ones((1, sc.shape[1]), int)
                target = np.where(left, j - 1, j)                 # interval index
                for q in range(sc.shape[1]):
                    np.maximum.at(score, target[:, q], sc[:, q])
        return x[:-1], x[1:], score

    def _splittable(self, xa, xb):
        return (xb - xa) >= 2.0 * self.h_min * (1 - 1e-9)

    def _plan_pass(self) -> None:
        budget = self.res.max_points - self.count
        if budget <= 0 or self.count < 2:
            if budget <= 0:
                log.info("auto resolution: max_points = %d reached after %d refinement "
                         "pass(es)", self.res.max_points, self.passes)
            return
        xa, xb, score = self.scores()
        cand = np.flatnonzero((score > 1.0) & self._splittable(xa, xb))
        if cand.size == 0:
            log.info("auto resolution: done after %d refinement pass(es), %d points",
                     self.passes, self.count)
            return
        self.passes += 1
        log.info("auto resolution pass %d: splitting %d of %d intervals (beyond the "
                 "limits); %d points so far, at most %d", self.passes,
                 min(cand.size, budget), xa.size, self.count, self.res.max_points)
        if cand.size > budget:
            cand = cand[np.argsort(-score[cand], kind="stable")[:budget]]
        mids = np.exp(0.5 * (xa[cand] + xb[cand]))
        mids = np.sort(mids)
        if self.descending:
            mids = mids[::-1]
        self.queue.extend((float(f), "inserted", -1) for f in mids)

    @property
    def unresolved(self) -> list[tuple[float, float]]:
        """The intervals (lower, upper frequency, Hz) still changing by more than the
        limits (beyond noise): at the finest step, or ``max_points`` reached."""
        if self.count < 2:
            return []
        xa, xb, score = self.scores()
        k = np.flatnonzero(score > 1.0)
        return [(float(np.exp(xa[i])), float(np.exp(xb[i]))) for i in k]


# -- stepping -------------------------------------------------------------------------------

class Stepping(_Walker):
    """Monotonic steps from the trend of the last points (see the module docstring)."""

    def __init__(self, grid_hz, resolution: Resolution):
        super().__init__(grid_hz, resolution)
        self.gx = np.log(self.grid)
        self.sign = -1.0 if self.descending else 1.0
        self.gi = 0            # the next grid point not yet measured
        self._planned = 0.0    # the step planned when the last one was cut to a grid point
        self._unresolved: list[tuple[float, float]] = []

    def add(self, frequency_hz, value, uncertainty) -> None:
        super().add(frequency_hz, value, uncertainty)
        if self.count >= 2:
            e = self._step_excess(-1)
            if np.max(e / self.limits, initial=0.0) > 1.0:
                pair = sorted((math.exp(self.x[-2]), math.exp(self.x[-1])))
                self._unresolved.append((pair[0], pair[1]))

    def replay(self, frequency_hz, value, uncertainty, placement: str) -> None:
        """Take in a point measured before (a resumed sweep), in measured order: where
        this walker would have placed it, as if it had; else as it is."""
        state = (self.gi, self._planned)
        item = self.next()
        if item is not None and _same(item[0], frequency_hz):
            self.add(frequency_hz, value, uncertainty)
            return
        self.gi, self._planned = state
        self.add(frequency_hz, value, uncertainty)
        if placement == "grid" or self.count == 1:
            self.gi = min(self.gi + 1, self.gx.size)
        self._planned = 0.0

    def _step_excess(self, k: int) -> np.ndarray:
        """Per quantity, the change beyond noise of step k (from point k-1 to k)."""
        d = _diff(self.y[k], self.y[k - 1], self.phase)
        return _excess(d, self.s[k], self.s[k - 1])

    def _rate(self, k: int) -> tuple[np.ndarray, np.ndarray, float]:
        """Per quantity, the signed change of step k (from point k-1 to k) over its
        limit per unit log frequency travelled, the noise of that rate (one standard
        uncertainty; 0 where not known), and the step's length."""
        d = _diff(self.y[k], self.y[k - 1], self.phase)
        sd = np.hypot(self.s[k], self.s[k - 1])
        h = abs(self.x[k] - self.x[k - 1])
        ok = np.isfinite(d) & np.isfinite(sd)
        rate = np.where(ok, d, 0.0) / self.limits / h
        noise = np.where(ok, sd, 0.0) / self.limits / h
        return rate, noise, h

    def next(self):
        if self.gi >= self.gx.size:
            return None
        if self.count == 0:
            self.gi = 1
            return float(self.grid[0]), "grid", 0
        x = self.x[-1]
        xg = self.gx[self.gi]
        remaining_grid = self.gx.size - self.gi
        h = self._step(abs(xg - x))
        # every grid point is measured: never pass one, never stop just short of it, and
        # keep room in max_points for the grid points still to come
        if (h >= abs(xg - x) - self.h_min * (1 - 1e-9)
                or self.count + remaining_grid >= self.res.max_points):
            self.gi += 1
            # a step cut short by the grid point does not limit the next one's growth
            self._planned = h
            return float(self.grid[self.gi - 1]), "grid", self.gi - 1
        self._planned = 0.0
        return float(math.exp(x + self.sign * h)), "stepped", -1

    def _step(self, to_grid: float) -> float:
        """The next step (log frequency, > 0), from the trend of the last points: the
        longest (up to GROWTH times the last) over which the quadratic through the last
        three points' changes varies by at most TARGET of every limit, and not beyond
        where 1/rate, extrapolated linearly, vanishes. Rates and their growth count only
        beyond K_NOISE times their noise."""
        h_min = self.h_min
        if self.count < 2:
            return max(FIRST_STEP * to_grid, h_min)
        p1, n1, h1 = self._rate(-1)
        r1 = np.sign(p1) * np.maximum(np.abs(p1) - K_NOISE * n1, 0.0)
        cap = max(GROWTH * max(h1, self._planned), h_min)
        if self.count >= 3:
            p0, n0, h0 = self._rate(-2)
            mid = 0.5 * (h0 + h1)
            dp = p1 - p0
            n01 = np.hypot(n0, n1)
            k = np.sign(dp) * np.maximum(np.abs(dp) - K_NOISE * n01, 0.0) / mid
            rn = r1 + k * h1 / 2                        # the rate at the last point
        else:
            k = np.zeros_like(r1)
            rn = r1
        step = _longest_within(rn, k, TARGET, cap)
        if self.count >= 3:
            a0, a1 = np.abs(p0), np.abs(p1)
            grow = ((a1 - a0 > K_NOISE * n01) & (a0 > K_NOISE * n0)
                    & (np.sign(p0) == np.sign(p1)))
            if np.any(grow):
                g0, g1 = 1.0 / a0[grow], 1.0 / a1[grow]
                dist = g1 * mid / (g0 - g1) - h1 / 2
                step = min(step, max(SINGULAR_SHARE * float(dist.min()), 0.0))
        return max(min(step, cap), h_min)

    @property
    def unresolved(self) -> list[tuple[float, float]]:
        """The steps (lower, upper frequency, Hz) that changed by more than the limits
        (beyond noise): at the finest step, a jump, or a feature the trend did not
        announce (it cannot go back)."""
        return list(self._unresolved)


def _same(f0: float, f1: float) -> bool:
    return abs(f0 - f1) <= 1e-12 * abs(f1)


def _longest_within(rate: np.ndarray, curvature: np.ndarray, target: float,
                    cap: float) -> float:
    """The longest ``h <= cap`` over which every ``q(t) = rate t + curvature t^2 / 2``
    varies by at most ``target`` (through its vertex when it lies inside: the variation
    is then ``|q(t*)| + |q(h) - q(t*)|``), in closed form."""
    r = np.abs(np.asarray(rate, float))
    c = np.abs(np.asarray(curvature, float))
    same = np.sign(rate) * np.sign(curvature) >= 0          # |q| grows from the start
    h = np.full(r.shape, np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        lin = c == 0
        h = np.where(lin & (r > 0), target / r, h)
        grow = ~lin & same
        h = np.where(grow, 2 * target / (np.sqrt(r * r + 2 * c * target) + r), h)
        turn = ~lin & ~same
        top = r * r / (2 * c)                                 # |q(t*)|, t* = r / c
        before = turn & (top > target)
        h = np.where(before, 2 * target / (r + np.sqrt(np.maximum(r * r - 2 * c * target, 0.0))), h)
        after = turn & ~before
        h = np.where(after, r / c + np.sqrt(2 * np.maximum(target - top, 0.0) / c), h)
    return float(min(np.min(h, initial=np.inf), cap))


def glide_blocks(periods_per_block: int) -> int:
    """Whole blocks of a point that cover :data:`GLIDE_PERIODS`."""
    return max(1, int(math.ceil(GLIDE_PERIODS / periods_per_block - 1e-9)))


def walker_for(grid_hz, resolution: Resolution, direction: str):
    """The walker of an auto plan: :class:`Stepping` when monotonic (always for an
    up-down sweep's halves), else :class:`Inserting`."""
    monotonic = resolution.monotonic or direction == "up-down"
    return (Stepping if monotonic else Inserting)(grid_hz, resolution)


# -- the engine's iterator -----------------------------------------------------------------

class Placement:
    """The points of one plan as the engine measures them.

    Iterate it for the next :class:`PointPlan`, and hand every measured point to
    :meth:`measured` before asking for the next one. A fixed plan gives its points and
    :meth:`measured` returns the point unchanged; an auto plan decides each point from
    the ones measured before (see the module docstring), indexes the points in measured
    order and marks each point's ``extra["placement"]``.

    Parameters
    ----------
    plan : SweepPlan
    responses : sequence of ResponseSpec
        The responses judged; without any, every channel's fundamental over the
        excitation amplitude.
    prior : sequence of FRFPoint
        Points of this plan measured before, in measured order (a resumed sweep: they are
        in its file or journal); the placement goes on after them, as it would have
        (a fixed plan: from its point ``len(prior)``).
    """

    def __init__(self, plan: SweepPlan, responses: Sequence[ResponseSpec] = (),
                 prior: Sequence[FRFPoint] = ()):
        self.plan = plan
        self.auto = plan.resolution.auto
        self.names = tuple(r.name for r in responses)
        self.start = len(prior)
        self.walker = (walker_for(plan.frequency_hz, plan.resolution, plan.direction)
                       if self.auto else None)
        for point in prior if self.auto else ():
            value, u = point_values(point, self.names)
            self.walker.replay(point.frequency_hz, value, u,
                               point.extra.get("placement", "grid"))

    def __iter__(self) -> Iterator[PointPlan]:
        if not self.auto:
            yield from self.plan.points[self.start:]
            return
        k = self.start
        while True:
            nxt = self.walker.next()
            if nxt is None:
                return
            f, placement, gi = nxt
            if gi >= 0:
                p = replace(self.plan.points[gi], index=k)
            else:
                p = self.plan.point_at(f, k, placement)
            yield p
            k += 1

    def measured(self, p: PointPlan, point: FRFPoint) -> FRFPoint:
        """Take a measured point into account; the point as stored (with its placement)."""
        if not self.auto:
            return point
        value, u = point_values(point, self.names)
        self.walker.add(p.frequency_hz, value, u)
        return replace(point, extra={**point.extra, "placement": p.placement})

    @property
    def glides(self) -> bool:
        """The engine glides between this plan's points (a monotonic auto plan:
        :meth:`Engine.glide <sinelab.sweep.scheduler.Engine.glide>`)."""
        return isinstance(self.walker, Stepping)

    @property
    def unresolved(self) -> list[tuple[float, float]]:
        """The intervals (inserting) or steps (stepping), as (lower, upper) frequency in
        Hz, still changing by more than the limits: at the finest step, a jump, a feature
        a stepping sweep's trend did not announce, or ``max_points`` reached; none when
        fixed."""
        return self.walker.unresolved if self.auto else []


def point_values(point: FRFPoint, names: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
    """The complex values judged at a measured point and their standard uncertainties,
    an unsettled point's estimated transient added (relative, in quadrature)."""
    if names:
        h = np.array([point.response[n] for n in names], dtype=complex)
        u = np.array([point.response_uncertainty[n] for n in names], dtype=float)
    else:
        amp = point.amplitude if point.amplitude else 1.0
        h = np.array([z[0] for z in point.phasor.values()], dtype=complex) / amp
        u = np.array([v[0] for v in point.uncertainty.values()], dtype=float) / abs(amp)
    t = float(point.transient) if np.isfinite(point.transient) else 0.0
    u = np.hypot(u, t * np.abs(h))
    return h, u


def place(grid_hz, resolution: Resolution, evaluate: Callable[[float], tuple],
          direction: str | None = None) -> tuple[np.ndarray, list[str]]:
    """Auto resolution on any function of frequency.

    Parameters
    ----------
    grid_hz : sequence of float
        The coarse grid in the order of the sweep (descending for a down sweep).
    resolution : Resolution
    evaluate : callable
        ``evaluate(frequency_hz) -> (value, uncertainty)``: complex values of the
        responses, shape (R,), and their standard uncertainties; called in measured order.
    direction : str, optional
        ``"up-down"`` makes it monotonic (as the engine does for such sweeps).

    Returns
    -------
    frequency_hz : ndarray
        In measured order.
    placement : list of str
    """
    w = walker_for(grid_hz, resolution, direction or "up")
    freqs, marks = [], []
    while (nxt := w.next()) is not None:
        f, placement, _ = nxt
        value, u = evaluate(f)
        w.add(f, value, u)
        freqs.append(f)
        marks.append(placement)
    return np.asarray(freqs), marks
