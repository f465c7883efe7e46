"""What the live view shows, as it is measured: a thread-safe record of sweeps and points.

A :class:`LiveFeed` is an observer of a run (:mod:`sinelab.sweep.observe`): pass it to
:func:`sinelab.sweep.measure.run_config` (``observers=[feed]``) or to a campaign
(:func:`sinelab.sweep.campaign.run.run_campaign`), and serve it with
:class:`sinelab.sweep.live.server.LiveServer`. It holds:

* the sweeps: name, kind (measurement or prediction), status (``pending``, ``running``,
  ``complete``, ``partial``), planned points (and the most an auto-resolution sweep may
  take), responses with their expressions and units, the variant of a campaign;
* their points, in measured order: frequency, per response the value (real and
  imaginary parts), its standard uncertainty ``u``, |R| in dB and the wrapped phase in
  degrees; settled (and why not), the flags that fired, the placement of an
  auto-resolution point;
* the progress: k of n points, and the text of the command's progress line with its
  ETA (:meth:`progress`);
* the run's state: ``waiting``, ``running``, ``finished``, ``interrupted``, ``failed``
  or ``view`` (finished files, ``sweep view``), and a message.

The measuring thread only appends: each point is turned into plain data (a dict of
Python floats) before the lock is taken, then appended in O(1) under it; nothing here
waits for the server or a browser. Every change bumps a sequence number; the page polls
:meth:`snapshot` with the last number it saw and gets only what changed after it (each
sweep's new points as a range of indices). The rows are never changed once appended, so
the server serialises them outside the lock.

:func:`feed_from_files` fills a feed from sinelab HDF5 files for ``sweep view``.
"""

from __future__ import annotations

import bisect
import cmath
import math
import secrets
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

from sinelab.sweep.measure import ENGINE_FLAGS

__all__ = ["HOLLOW_FLAGS", "LiveFeed", "feed_from_files", "is_open_loop", "point_row"]

#: flags the page draws hollow, as unsettled points are (the engine's own,
#: :data:`sinelab.sweep.measure.ENGINE_FLAGS`); any other flag that fired (an instrument
#: event: track loss, an overflow; the level not reached) is drawn as a cross
HOLLOW_FLAGS = tuple(ENGINE_FLAGS)

#: the states of a run
STATES = ("waiting", "running", "finished", "interrupted", "failed", "view")


def _num(x) -> float | None:
    """A finite float, or None (JSON has no NaN or infinity)."""
    try:
        v = float(x)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def _response_values(z: complex, u) -> list:
    """``[re, im, u, |R| dB, phase deg]`` of one response at one point (None where not
    finite): |R| in dB is ``20 log10 |R|``, the phase the wrapped ``angle`` in degrees,
    as :class:`sinelab.data.frf.ResponseData` gives them."""
    z = complex(z)
    mag = abs(z)
    db = 20.0 * math.log10(mag) if mag > 0 and math.isfinite(mag) else None
    deg = math.degrees(cmath.phase(z)) if math.isfinite(mag) else None
    return [_num(z.real), _num(z.imag), _num(u), _num(db), _num(deg)]


def point_row(point, responses: Sequence[str] | None = None) -> dict[str, Any]:
    """One stored :class:`~sinelab.data.frf.FRFPoint` as the page's plain data: ``i``
    (its index), ``f`` (Hz), ``r`` (per response ``[re, im, u, dB, deg]``), ``s``
    (settled), ``why`` (why not), ``fl`` (the flags that fired), ``pl`` (the placement of
    an auto-resolution point, else ``""``)."""
    names = list(responses) if responses is not None else list(point.response)
    unc = point.response_uncertainty
    return {"i": int(point.index), "f": _num(point.frequency_hz),
            "r": {n: _response_values(point.response[n], unc.get(n, math.nan))
                  for n in names if n in point.response},
            "s": bool(point.settled), "why": str(point.reason or ""),
            "fl": [k for k, v in point.flags.items() if v],
            "pl": str(point.extra.get("placement", "") or "")}


def is_open_loop(name: str, expression: str = "") -> bool:
    """Whether a response is an open loop (the page offers its Nyquist view): named
    ``OL`` or ``L`` (any case, or starting with ``OL``), or the loop's
    ``-o/u`` of the paper's convention (:mod:`sinelab.identify.stability`)."""
    n = name.upper()
    expr = "".join(str(expression).split())
    return n in ("OL", "L") or n.startswith("OL") or expr == "-o/u"


@dataclass
class _Sweep:
    """One sweep of the feed (its rows and the sequence number of each)."""

    name: str
    kind: str = "measurement"
    status: str = "pending"
    planned: int = 0
    max_points: int = 0
    direction: str = ""
    group: str = ""
    source: str = ""
    responses: list[dict[str, Any]] = field(default_factory=list)
    rows: list[dict[str, Any]] = field(default_factory=list)
    seqs: list[int] = field(default_factory=list)
    seq: int = 0   # last change (meta or a point)

    def meta(self) -> dict[str, Any]:
        return {"name": self.name, "kind": self.kind, "status": self.status,
                "planned": self.planned, "max_points": self.max_points,
                "direction": self.direction, "group": self.group, "source": self.source,
                "responses": [dict(r) for r in self.responses], "n": len(self.rows)}


class LiveFeed:
    """A thread-safe record of what is measured (see the module docstring).

    Parameters
    ----------
    title : str
        The page's title (the config's or campaign's name, or the files').
    mode : str
        ``"live"`` (a measurement) or ``"view"`` (finished files).
    """

    def __init__(self, title: str = "", mode: str = "live"):
        self._lock = threading.Lock()
        self._seq = 0
        #: changes with every feed: a page that polled another feed starts over
        self.epoch = secrets.token_hex(6)
        self.title = str(title)
        self.mode = mode
        self._sweeps: dict[str, _Sweep] = {}
        self._state = "view" if mode == "view" else "waiting"
        self._message = ""
        self._text = ""
        self._eta = ""
        self._head_seq = 0   # last change of the state, message or progress
        self._t0 = time.time()
        self._t_end: float | None = None

    # -- the sequence ----------------------------------------------------------------
    @property
    def seq(self) -> int:
        """The number of the last change."""
        with self._lock:
            return self._seq

    @property
    def state(self) -> str:
        with self._lock:
            return self._state

    def _bump(self) -> int:   # under the lock
        self._seq += 1
        return self._seq

    def _sweep(self, name: str) -> _Sweep:   # under the lock
        sw = self._sweeps.get(name)
        if sw is None:
            sw = self._sweeps[name] = _Sweep(name)
        return sw

    # -- declaring sweeps ----------------------------------------------------------------
    def add_sweep(self, name: str, *, planned: int | None = None, kind: str | None = None,
                  status: str | None = None, responses: Iterable[Mapping[str, Any]] | None = None,
                  group: str | None = None, direction: str | None = None,
                  max_points: int | None = None, source: str | None = None) -> None:
        """Declare a sweep or change what is known of it (the arguments given)."""
        with self._lock:
            sw = self._sweep(name)
            if planned is not None:
                sw.planned = int(planned)
            if kind is not None:
                sw.kind = str(kind)
            if status is not None:
                sw.status = str(status)
            if responses is not None:
                sw.responses = [{"name": str(r["name"]), "expression": str(r.get("expression", "")),
                                 "unit": str(r.get("unit", "")),
                                 "open_loop": is_open_loop(str(r["name"]),
                                                           str(r.get("expression", "")))}
                                for r in responses]
            if group is not None:
                sw.group = str(group)
            if direction is not None:
                sw.direction = str(direction)
            if max_points is not None:
                sw.max_points = int(max_points)
            if source is not None:
                sw.source = str(source)
            sw.seq = self._bump()

    def add_rows(self, name: str, rows: Sequence[Mapping[str, Any]]) -> None:
        """Append points already in the page's plain data (:func:`point_row`)."""
        rows = list(rows)
        with self._lock:
            sw = self._sweep(name)
            s = self._bump()
            sw.rows.extend(rows)
            sw.seqs.extend([s] * len(rows))
            sw.seq = s

    # -- the observer (sinelab.sweep.observe) --------------------------------------------
    def planned(self, plans, groups: Mapping[str, str] | None = None) -> None:
        """Every sweep of the run, pending until it begins; ``groups`` the variant of
        each sweep of a campaign, by name."""
        groups = groups or {}
        with self._lock:
            known = set(self._sweeps)
        for plan in plans:
            res = getattr(plan, "resolution", None)
            self.add_sweep(plan.name, planned=len(plan.points), direction=plan.direction,
                           max_points=res.max_points if res is not None and res.auto else 0,
                           status=None if plan.name in known else "pending",
                           group=groups.get(plan.name))
        with self._lock:
            if self._state == "waiting":
                self._state = "running"
                self._head_seq = self._bump()

    def describe(self, plan, layout) -> None:
        """The sweep's responses, their expressions and units, from its layout."""
        units = layout.units
        self.add_sweep(plan.name, responses=[{"name": r.name, "expression": r.expression,
                                              "unit": r.unit(units)}
                                             for r in layout.responses])

    def begin(self, plan) -> None:
        res = getattr(plan, "resolution", None)
        self.add_sweep(plan.name, planned=len(plan.points), status="running",
                       direction=plan.direction,
                       max_points=res.max_points if res is not None and res.auto else 0)
        with self._lock:
            if self._state == "waiting":
                self._state = "running"
                self._head_seq = self._bump()

    def point(self, plan, point) -> None:
        """One stored point: made plain data here, appended under the lock."""
        name = plan.name
        with self._lock:
            sw = self._sweeps.get(name)
            names = [r["name"] for r in sw.responses] if sw is not None and sw.responses \
                else None
        row = point_row(point, names)
        with self._lock:
            sw = self._sweep(name)
            if not sw.responses:   # no layout was described: the point's responses
                sw.responses = [{"name": n, "expression": "", "unit": "",
                                 "open_loop": is_open_loop(n)} for n in row["r"]]
            s = self._bump()
            sw.rows.append(row)
            sw.seqs.append(s)
            sw.seq = s

    def end(self, plan, status: str) -> None:
        self.add_sweep(plan.name, status=status)

    def noise_floor(self, plan, summary) -> None:
        self.progress(f"{plan.name}: noise floor recorded "
                      f"({float(summary.get('duration_s', 0.0)):.3g} s)")

    # -- the run ---------------------------------------------------------------------
    def progress(self, text: str, eta: str | None = None) -> None:
        """The command's progress line (and its ETA) as the page shows it."""
        with self._lock:
            self._text = str(text)
            if eta is not None:
                self._eta = str(eta)
            self._head_seq = self._bump()

    def finish(self, state: str = "finished", message: str = "") -> None:
        """The run is over (``finished``, ``interrupted`` or ``failed``): sweeps still
        running are partial, and the page says so."""
        if state not in STATES:
            raise ValueError(f"state {state!r}: one of {', '.join(STATES)}")
        with self._lock:
            s = self._bump()
            for sw in self._sweeps.values():
                if sw.status == "running":
                    sw.status = "partial"
                    sw.seq = s
            self._state = state
            self._message = str(message)
            if self._t_end is None:
                self._t_end = time.time()
            self._head_seq = s

    def catch_up(self, path) -> int:
        """Add the points that the file ``path`` holds beyond this feed's, sweep by sweep
        (those the feed knows): a Ctrl-C can land after the store took a point and before
        the observers were told. Returns the points added."""
        from sinelab.data.store import Store

        with self._lock:
            have = {name: len(sw.rows) for name, sw in self._sweeps.items()
                    if sw.kind == "measurement"}
        added = 0
        with Store(path, "r") as store:
            for name, n in have.items():
                attrs = store.sweep_attrs(name, ("points_written",))
                if attrs is None or int(attrs.get("points_written", 0)) <= n:
                    continue
                rows = _dataset_rows(store.read(name))[n:]
                self.add_rows(name, rows)
                added += len(rows)
        return added

    @property
    def finished(self) -> bool:
        """The run is over (or the feed is of finished files)."""
        with self._lock:
            return self._state not in ("waiting", "running")

    def counts(self) -> tuple[int, int]:
        """(points measured, points planned) of the measured sweeps."""
        with self._lock:
            return self._counts()

    def _counts(self) -> tuple[int, int]:   # under the lock
        done = total = 0
        for sw in self._sweeps.values():
            if sw.kind == "measurement":
                done += len(sw.rows)
                total += sw.planned
        return done, total

    # -- the page ----------------------------------------------------------------------
    def snapshot(self, since: int = -1, epoch: str | None = None) -> dict[str, Any]:
        """What changed after change number ``since`` (everything when ``since`` is
        negative, newer than this feed, or ``epoch`` is another feed's), as plain data
        for JSON: the head (epoch, seq, title, mode, state, message, progress, the
        running sweeps), the sweeps that changed (their meta data) and their new points,
        ``points[name] = {"start": k, "rows": [...]}`` (rows ``k..`` in measured order).
        The lock is held only to copy references; the caller serialises outside it."""
        with self._lock:
            full = since < 0 or since > self._seq or (epoch is not None and
                                                       epoch != self.epoch)
            if full:
                since = -1
            done, total = self._counts()
            auto = any(sw.max_points for sw in self._sweeps.values())
            head = {"epoch": self.epoch, "seq": self._seq, "full": full,
                    "title": self.title, "mode": self.mode, "state": self._state,
                    "message": self._message,
                    "progress": {"done": done, "total": total, "text": self._text,
                                 "eta": self._eta, "auto": auto,
                                 "max": sum(sw.max_points for sw in self._sweeps.values())},
                    "running": [n for n, sw in self._sweeps.items() if sw.status == "running"],
                    "elapsed_s": (self._t_end or time.time()) - self._t0,
                    "hollow_flags": list(HOLLOW_FLAGS)}
            sweeps, points = [], {}
            for name, sw in self._sweeps.items():
                if sw.seq <= since:
                    continue
                sweeps.append(sw.meta())
                k = bisect.bisect_right(sw.seqs, since)
                if k < len(sw.rows):
                    points[name] = {"start": k, "rows": sw.rows[k:]}
        head["sweeps"] = sweeps
        head["points"] = points
        return head


# -- finished files (sweep view) --------------------------------------------------------

def _dataset_rows(ds) -> list[dict[str, Any]]:
    """The rows of a stored sweep (:class:`~sinelab.data.frf.FRFDataset`), in stored
    order, as :func:`point_row` makes them of the points."""
    import numpy as np

    n = len(ds)
    d = ds.diagnostics
    settled = np.asarray(d.get("settled", np.ones(n, bool)), bool)
    reason = d.get("reason")
    placement = d.get("placement")
    flags = {k: np.asarray(v, bool) for k, v in d.items()
             if k != "settled" and np.asarray(v).dtype == bool and np.asarray(v).shape == (n,)}
    resp = {name: (np.asarray(r.value), np.asarray(r.uncertainty, float))
            for name, r in ds.responses.items()}
    rows = []
    for i in range(n):
        rows.append({"i": i, "f": _num(ds.frequency_hz[i]),
                     "r": {name: _response_values(v[i], u[i]) for name, (v, u) in resp.items()},
                     "s": bool(settled[i]),
                     "why": str(reason[i]) if reason is not None else "",
                     "fl": [k for k, v in flags.items() if v[i]],
                     "pl": str(placement[i]) if placement is not None else ""})
    return rows


def feed_from_files(paths: Sequence[str | Path]) -> LiveFeed:
    """A feed (mode ``view``) of every sweep in the sinelab HDF5 files ``paths``: their
    measurements and predictions (``NAME-pred``, ``NAME-hb``, ``NAME-fit`` are drawn
    with ``NAME``). A name two files share is prefixed with the file's name
    (``FILE:NAME``, the predictions of that file too). Refuses (StoreError) a file that
    is missing, not sinelab's, or holds no sweeps."""
    from sinelab.data.errors import StoreError
    from sinelab.data.store import Store

    paths = [Path(p) for p in paths]
    loaded = []
    for p in paths:
        if not p.is_file():
            raise StoreError(f"FILE {p}: does not exist")
        with Store(p, "r") as s:
            names = s.names()
            if not names:
                s.read()   # raises: holds no sweeps (only simulations?)
            camp = s.read_campaign()
            variant_of = {}
            if camp is not None:
                variant_of = dict(zip(camp.index.get("sweep", []),
                                      camp.index.get("variant", [])))
            loaded.append((p, [s.read(n) for n in names], variant_of))
    seen: dict[str, int] = {}
    for _, dss, _ in loaded:
        for ds in dss:
            seen[ds.name] = seen.get(ds.name, 0) + 1
    title = ", ".join(p.name for p in paths)
    feed = LiveFeed(title=title, mode="view")
    for p, dss, variant_of in loaded:
        clash = any(seen[ds.name] > 1 for ds in dss)
        for ds in dss:
            name = f"{p.name}:{ds.name}" if clash else ds.name
            kind = str(ds.metadata.get("kind", "measurement")) or "measurement"
            feed.add_sweep(name, planned=int(ds.metadata.get("points_planned", len(ds))),
                           kind=kind, status=ds.status,
                           direction=str(ds.metadata.get("direction", "")),
                           group=str(variant_of.get(ds.name, ds.metadata.get("variant", ""))),
                           source=str(p),
                           responses=[{"name": r.name, "expression": r.expression,
                                       "unit": r.unit} for r in ds.responses.values()])
            feed.add_rows(name, _dataset_rows(ds))
    return feed
