"""Campaign journals: each sweep's points appended, as they are measured, to its own
journal in the output's journal folder, and what the journals hold read back.

The folder ``OUT.h5.journal/`` (:func:`journal_dir`) holds one journal per sweep,
``SWEEP.rec`` (a :class:`sinelab.data.journal.Journal` of plain-data records), the
run's manifest ``campaign.json`` (:func:`sinelab.sweep.campaign.spec.manifest`), the
run's lock (:mod:`sinelab.sweep.campaign.lock`) and the fragments pool workers write
(:mod:`sinelab.sweep.campaign.output`). A sweep's journal records, in order::

    {"record": "begin", "sweep", "variant", "key", "direction", "points_planned",
     "started_utc", "layout": layout_to_dict(...), "attrs": {...}}   # config, instrument
    {"record": "floor", "summary": {...}}                 # the run's noise floor
    {"record": "point", "point": point_to_dict(...)}      # one per measured point
    {"record": "end", "status": "complete", "finished_utc"}

A resumed sweep appends a new floor record and its missing points after the last intact
one. The begin record carries everything the output needs to write the sweep (its layout
and group attributes, the instrument's description among them), so the output is rebuilt
from the journals alone, without opening an instrument.

:class:`JournalFolder` reads and appends (and checks a resume against the manifest);
:class:`JournalSink` is the engine's sink writing the journals; a variant is measured into
its journals by :func:`measure_variant` (in this process or a pool worker), or collected
by :func:`collect_variant` on a Dask worker, both measuring what :func:`remaining_plans`
says is missing. The crash-safety design: :mod:`sinelab.sweep.campaign.run`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Callable, Mapping

from sinelab.data.atomic import write_atomically
from sinelab.data.errors import ConfigError, StoreError
from sinelab.data.frf import FRFPoint, point_from_dict, point_to_dict
from sinelab.data.journal import Journal, holds_records, journal_format, read_records, upgrade
from sinelab.data.store import SweepLayout, layout_from_dict, layout_to_dict, utc_now

from sinelab.sweep.campaign.spec import Campaign, Variant, manifest, variant_from_table

__all__ = ["MANIFEST", "SYNC_INTERVAL_S", "JournalFolder", "JournalSink", "SweepState",
           "collect_variant", "end_full_sweeps", "journal_collected", "journal_dir",
           "measure_variant",
           "remaining_plans", "resumed_points", "variant_layout_and_attrs"]

#: a campaign journal fsync-s its appends at most this often (and when closed); a kill
#: loses nothing appended, a power cut at most the last half second of simulated points
#: (see :mod:`sinelab.data.journal`; fsync-ing each 3 ms point cost a fifth of a sweep in
#: two workers)
SYNC_INTERVAL_S = 0.5

#: the manifest's name in the journal folder
MANIFEST = "campaign.json"


def journal_dir(output) -> Path:
    """The journal folder of a campaign output: ``OUT.h5.journal`` beside it."""
    out = Path(output)
    return out.with_name(out.name + ".journal")


@dataclass
class SweepState:
    """What a sweep's journal holds.

    Attributes
    ----------
    begin : dict or None
        The begin record (None: nothing measured yet, or a kill tore it).
    points : list of FRFPoint, or None
        The points in order; None in a summary of a complete journal
        (:meth:`JournalFolder.summary`), which leaves them out.
    n : int
        Number of points.
    complete : bool
        The journal holds an end record.
    finished_utc : str
    floor : dict or None
        The noise floor of the sweep's last run.
    """

    begin: dict[str, Any] | None = None
    points: list[FRFPoint] | None = None
    n: int = 0
    complete: bool = False
    finished_utc: str = ""
    floor: dict[str, Any] | None = None

    @property
    def layout(self) -> SweepLayout | None:
        """The sweep's layout, from its begin record (None without one)."""
        if self.begin is None or self.begin.get("layout") is None:
            return None
        return layout_from_dict(self.begin["layout"])


def _state_of(records) -> SweepState:
    st = SweepState(points=[])
    for r in records:
        kind = r["record"]
        if kind == "begin":
            st.begin = r
        elif kind == "floor":
            st.floor = r["summary"]   # a resumed sweep: the floor of its last run
        elif kind == "point":
            st.points.append(point_from_dict(r["point"]))
        elif kind == "end":
            st.complete = True
            st.finished_utc = r.get("finished_utc", "")
    st.n = len(st.points)
    return st


class JournalFolder:
    """The journal folder of one campaign output (see the module docstring).

    One object lives for one run or one rebuild: :meth:`summary` keeps what it read of
    complete journals (which never change) for its lifetime.
    """

    def __init__(self, folder):
        self.path = Path(folder)
        #: summaries of complete journals by sweep: ((size, mtime_ns, inode), state)
        self._summaries: dict[str, tuple[tuple[int, int, int], SweepState]] = {}

    def journal_path(self, sweep: str) -> Path:
        return self.path / f"{sweep}.rec"

    def open(self, sweep: str) -> Journal:
        """The sweep's journal opened for appending (and so locked); a format-1 journal
        (sinelab 0.1.x) is first rewritten in format 2 (:func:`sinelab.data.journal.upgrade`)."""
        p = self.journal_path(sweep)
        if p.exists() and journal_format(p) == 1:
            upgrade(p)
        return Journal(p, sync_interval_s=SYNC_INTERVAL_S)

    def append(self, sweep: str, record: Mapping[str, Any]) -> None:
        """Append one record to a sweep's journal (opened and closed for it)."""
        with self.open(sweep) as j:
            j.append(dict(record))

    def measured(self, sweep: str) -> bool:
        """True when the sweep's journal holds at least one intact record."""
        return holds_records(self.journal_path(sweep))

    def state(self, sweep: str) -> SweepState:
        """What the sweep's journal holds now, points included."""
        return _state_of(read_records(self.journal_path(sweep)))

    def summary(self, sweep: str) -> SweepState:
        """:meth:`state`, except that a complete journal, read once by this object, is
        then given without its points (``points`` None; ``n`` counts them)."""
        path = self.journal_path(sweep)
        try:
            s = path.stat()
            stamp = (s.st_size, s.st_mtime_ns, s.st_ino)
        except OSError:
            stamp = None
        hit = self._summaries.get(sweep)
        if stamp is not None and hit is not None and hit[0] == stamp:
            return hit[1]
        st = self.state(sweep)
        if st.complete and stamp is not None:
            self._summaries[sweep] = (stamp, replace(st, points=None))
        return st

    # -- the manifest and the resume rules ---------------------------------------------
    def write_manifest(self, campaign: Campaign) -> None:
        write_atomically(self.path / MANIFEST, json.dumps(manifest(campaign), indent=1))

    def check_resume(self, campaign: Campaign) -> None:
        """Refuse to resume into this folder when the campaign changed in a way that makes
        the stored data inconsistent: another campaign, a measured variant whose resolved
        config changed, or a measured variant no longer in the campaign (added variants
        are fine)."""
        path = self.path / MANIFEST
        if not path.exists():
            if self.path.is_dir() and not any(self.path.glob("*.rec")):
                return  # killed before the manifest was written: nothing measured
            raise StoreError(f"{self.path}: no campaign journal to resume (start without "
                             "resume=True)")
        try:
            old = json.loads(path.read_text())
        except ValueError:
            raise StoreError(f"{path}: unreadable campaign manifest; start over with "
                             "overwrite=True") from None
        new = manifest(campaign)
        if old["name"] != new["name"]:
            raise ConfigError(f"resume = True: the journal is of campaign {old['name']!r}, this "
                              f"file is {new['name']!r}")
        for name, meta in old["variants"].items():
            measured = any(self.measured(s) for s in meta["sweeps"])
            if name not in new["variants"]:
                if measured:
                    raise ConfigError(
                        f"resume = True: variant {name!r} was measured but is no longer in the "
                        "campaign; the stored data would not match it (use a new output)")
                continue
            if measured and new["variants"][name]["key"] != meta["key"]:
                raise ConfigError(
                    f"resume = True: variant {name!r} changed since it was measured (its "
                    f"resolved sweep config differs: overrides {meta['overrides']} -> "
                    f"{new['variants'][name]['overrides']} or the base changed); the "
                    "stored data would be inconsistent (use a new output)")


class JournalSink:
    """The engine's sink writing each sweep's points to its own journal.

    Parameters
    ----------
    folder : JournalFolder
    variant : Variant
    layout : SweepLayout
    attrs : mapping
        The sweep groups' attributes (config, instrument description).
    journals : mapping of str to Journal, optional
        Journals opened (and so locked) beforehand, by sweep name.
    """

    def __init__(self, folder: JournalFolder, variant: Variant, layout: SweepLayout,
                 attrs: Mapping[str, Any], journals: Mapping[str, Journal] | None = None):
        self.folder = folder
        self.variant = variant
        self.layout = layout
        self.attrs = dict(attrs)
        self.opened: dict[str, Journal] = dict(journals or {})
        self.journals: dict[str, Journal] = {}

    def begin(self, plan) -> None:
        j = self.opened.pop(plan.name, None) or self.folder.open(plan.name)
        if j.empty:   # new, or a kill tore its begin record (then nothing else is in it)
            j.append({"record": "begin", "sweep": plan.name, "variant": self.variant.name,
                      "key": self.variant.key, "direction": plan.direction,
                      "points_planned": len(plan.points), "started_utc": utc_now(),
                      "layout": layout_to_dict(self.layout),
                      "attrs": dict(self.attrs, direction=plan.direction,
                                    sample_rate_hz=plan.sample_rate_hz)})
        self.journals[plan.name] = j

    def noise_floor(self, plan, summary) -> None:
        self.journals[plan.name].append({"record": "floor", "summary": summary})

    def point(self, plan, point: FRFPoint) -> None:
        self.journals[plan.name].append({"record": "point", "point": point_to_dict(point)})

    def end(self, plan, status: str) -> None:
        j = self.journals.pop(plan.name)
        if status == "complete":
            j.append({"record": "end", "status": status, "finished_utc": utc_now()})
        j.close()

    def close(self) -> None:
        for j in (*self.opened.values(), *self.journals.values()):
            j.close()
        self.opened.clear()
        self.journals.clear()


# -- measuring --------------------------------------------------------------------------

def remaining_plans(plans, states: Mapping[str, Any]) -> list:
    """The plans (or their tails) a variant still has to measure. ``states`` maps sweep
    names to a :class:`SweepState` or to ``{"complete": bool, "points": count}`` (what a
    Dask worker is sent); complete sweeps are skipped, a partial one restarts at its first
    missing point (with a ramp-in and fresh settling there)."""
    todo = []
    for plan in plans:
        st = states.get(plan.name)
        if st is None:
            todo.append(plan)
            continue
        complete, done = ((st.complete, st.n) if isinstance(st, SweepState)
                          else (st["complete"], int(st["points"])))
        if not complete:
            # an auto-resolution sweep places its points from those it has: it resumes
            # whole, with its journaled points as the engine's prior (resumed_points)
            keep = plan if plan.resolution.auto else replace(plan, points=plan.points[done:])
            todo.append(keep if done else plan)
    return todo


def resumed_points(plans, states: Mapping[str, Any]) -> dict[str, list]:
    """The journaled points of the partial auto-resolution sweeps among ``plans``, by name:
    the ``prior`` of :meth:`sinelab.sweep.scheduler.Engine.run`, which replays their
    placement and carries on as the uninterrupted run would have. ``states`` as for
    :func:`remaining_plans` (a Dask worker's dicts carry ``"prior"``, the points)."""
    out = {}
    for plan in plans:
        st = states.get(plan.name)
        if st is None or not plan.resolution.auto:
            continue
        if isinstance(st, SweepState):
            if not st.complete and st.n:
                out[plan.name] = list(st.points or ())
        elif not st["complete"] and st.get("prior"):
            out[plan.name] = list(st["prior"])
    return out


def end_full_sweeps(plans, states: Mapping[str, SweepState],
                    append: Callable[[str, Mapping[str, Any]], None]) -> None:
    """A sweep whose journal holds every planned point but no end record (a kill between
    the last two appends) is complete: write its end record with ``append(name, record)``
    (and mark its state complete) instead of leaving it partial for ever."""
    for plan in plans:
        st = states.get(plan.name)
        # (an auto-resolution sweep's count is decided while measuring: its resumed
        # engine finds out, replaying its placement, and ends it)
        if (st is not None and st.begin is not None and not st.complete
                and not plan.resolution.auto and st.n >= len(plan.points)):
            append(plan.name, {"record": "end", "status": "complete", "finished_utc": utc_now()})
            st.complete = True


def variant_layout_and_attrs(inst, variant: Variant) -> tuple[SweepLayout, dict[str, Any]]:
    """A variant's sweep layout and group attributes on its open instrument (what its
    journals' begin records hold)."""
    from sinelab.sweep.measure import layout_for, sweep_attrs

    cfg = variant.config
    attrs = {**sweep_attrs(inst, cfg), "variant": variant.name,
             "variant_overrides_json": json.dumps(dict(variant.overrides), default=str)}
    return layout_for(inst, cfg), attrs


def measure_variant(table: Mapping[str, Any], folder, progress=None,
                    overrides: Mapping[str, Any] | None = None) -> list[str]:
    """Measure what one variant's journals in ``folder`` lack (in this process or a pool
    worker); returns the names of the sweeps completed here (none when it had nothing
    to measure). ``table`` is the variant's resolved config and ``overrides`` its
    campaign overrides (stored with its sweeps); ``progress`` is the engine's
    (:data:`sinelab.sweep.scheduler.ProgressFn`)."""
    from sinelab.instruments import open_instrument

    from sinelab.sweep.scheduler import Engine

    variant = variant_from_table(table, overrides)
    plans = variant.plans
    fold = JournalFolder(folder)
    journals: dict[str, Journal] = {}
    try:
        states = {}
        for plan in plans:
            # lock the journal first, then read it: nobody can append in between
            journals[plan.name] = fold.open(plan.name)
            states[plan.name] = fold.state(plan.name)
        end_full_sweeps(plans, states, lambda name, r: journals[name].append(r))
        todo = remaining_plans(plans, states)
        if not todo:
            return []
        with open_instrument(variant.config.instrument) as inst:
            layout, attrs = variant_layout_and_attrs(inst, variant)
            Engine(inst, variant.config.responses, progress).run(
                todo, JournalSink(fold, variant, layout, attrs,
                                  journals={p.name: journals[p.name] for p in todo}),
                prior=resumed_points(plans, states))
    finally:
        for j in journals.values():
            j.close()
    return [p.name for p in todo]


class _Collect:
    """The engine's sink keeping a variant's points in memory (a Dask worker's)."""

    def __init__(self):
        self.points: dict[str, list[FRFPoint]] = {}
        self.floors: dict[str, Any] = {}

    def begin(self, plan):
        self.points[plan.name] = []

    def noise_floor(self, plan, summary):
        self.floors[plan.name] = summary

    def point(self, plan, point):
        self.points[plan.name].append(point)

    def end(self, plan, status):
        pass


def collect_variant(table: Mapping[str, Any],
                    states: Mapping[str, Mapping[str, Any]] | None = None,
                    overrides: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Measure what a variant lacks and return its points per sweep (for Dask workers,
    which need not share a file system with the client). ``states`` maps sweep names to
    ``{"complete": bool, "points": count}`` of what the client's journals hold; the same
    rule as :func:`measure_variant` decides what is measured, so the points are the same.

    Returns ``{"points": {sweep: [FRFPoint]}, "floors": {sweep: summary}, "layout":
    SweepLayout, "attrs": dict}``.
    """
    from sinelab.instruments import open_instrument

    from sinelab.sweep.scheduler import Engine

    variant = variant_from_table(table, overrides)
    sink = _Collect()
    todo = remaining_plans(variant.plans, states or {})
    with open_instrument(variant.config.instrument) as inst:
        layout, attrs = variant_layout_and_attrs(inst, variant)
        if todo:
            Engine(inst, variant.config.responses).run(
                todo, sink, prior=resumed_points(variant.plans, states or {}))
    return {"points": sink.points, "layout": layout, "attrs": attrs, "floors": sink.floors}


def journal_collected(folder: JournalFolder, variant: Variant, result: Mapping[str, Any]) -> None:
    """Write what :func:`collect_variant` returned into the variant's journals, each sweep
    it measured from its first missing point to its end."""
    points = result["points"]
    sink = JournalSink(folder, variant, result["layout"], result["attrs"])
    try:
        for plan in variant.plans:
            if plan.name not in points:
                continue   # complete already
            sink.begin(plan)
            if plan.name in result.get("floors", {}):
                sink.noise_floor(plan, result["floors"][plan.name])
            for p in points[plan.name]:
                sink.point(plan, p)
            sink.end(plan, "complete")
    finally:
        sink.close()
