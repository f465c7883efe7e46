"""Campaign journals: each sweep's points appended, fsync-ed, to its own journal as they
are measured, and what a journal holds read back (see :mod:`sinelab.sweep.campaign.run` for the
crash-safety design). A variant is measured into its journals by :func:`measure_variant`,
in this process or a pool worker, or collected by :func:`collect_variant` on a Dask worker.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Mapping

from sinelab.data.journal import Journal, read_records

from sinelab.sweep.config import SweepConfig, config_from_table

if TYPE_CHECKING:
    from sinelab.sweep.campaign.run import Variant


#: a campaign journal fsync-s its appends at most this often (and when closed); a kill
#: loses nothing appended, a power cut at most the last half second of simulated points
#: (see :mod:`sinelab.data.journal`; fsync-ing each 3 ms point cost a fifth of a sweep in
#: two workers)
SYNC_INTERVAL_S = 0.5


def _journal(path) -> Journal:
    return Journal(path, sync_interval_s=SYNC_INTERVAL_S)


def _variant(table, cfg):
    from sinelab.sweep.campaign.run import Variant

    return Variant(cfg.name, {}, table, cfg)


def journal_dir(output) -> Path:
    out = Path(output)
    return out.with_name(out.name + ".journal")


class JournalSink:
    """The engine's sink writing each sweep's points to its own journal.

    ``journals`` may hold journals opened (and so locked) beforehand, by sweep name."""

    def __init__(self, folder: Path, variant: Variant, on_point: Callable | None = None,
                 layout=None, attrs: Mapping[str, Any] | None = None,
                 journals: Mapping[str, Journal] | None = None):
        self.folder = folder
        self.variant = variant
        self.on_point = on_point
        self.layout = layout
        self.attrs = dict(attrs or {})
        self.opened: dict[str, Journal] = dict(journals or {})
        self.journals: dict[str, Journal] = {}

    def begin(self, plan) -> None:
        j = self.opened.pop(plan.name, None) or _journal(self.folder / f"{plan.name}.rec")
        if j.empty:   # new, or a kill tore its begin record (then nothing else is in it)
            j.append({"record": "begin", "sweep": plan.name, "variant": self.variant.name,
                      "key": self.variant.key, "direction": plan.direction,
                      "points_planned": len(plan.points), "started_utc": _utc(),
                      "layout": self.layout,
                      "attrs": dict(self.attrs, direction=plan.direction,
                                    sample_rate_hz=plan.sample_rate_hz)})
        self.journals[plan.name] = j

    def noise_floor(self, plan, summary) -> None:
        self.journals[plan.name].append({"record": "floor", "summary": summary})

    def point(self, plan, point) -> None:
        self.journals[plan.name].append({"record": "point", "point": point})
        if self.on_point is not None:
            self.on_point(plan, point)

    def end(self, plan, status: str) -> None:
        j = self.journals.pop(plan.name)
        if status == "complete":
            j.append({"record": "end", "status": status, "finished_utc": _utc()})
        j.close()

    def close(self) -> None:
        for j in (*self.opened.values(), *self.journals.values()):
            j.close()
        self.opened.clear()
        self.journals.clear()


def _utc() -> str:
    from sinelab.data.store import utc_now

    return utc_now()


def sweep_state(folder: Path, sweep: str) -> dict[str, Any]:
    """What a sweep's journal holds: begin record, points (by index), completion."""
    recs = read_records(folder / f"{sweep}.rec")
    state = {"begin": None, "points": [], "complete": False, "finished_utc": "",
             "floor": None}
    for r in recs:
        if r["record"] == "begin":
            state["begin"] = r
        elif r["record"] == "floor":
            state["floor"] = r["summary"]   # a resumed sweep: the floor of its last run
        elif r["record"] == "point":
            state["points"].append(r["point"])
        elif r["record"] == "end":
            state["complete"] = True
            state["finished_utc"] = r.get("finished_utc", "")
    return state


# -- running ----------------------------------------------------------------------------


def _remaining(plans, states: Mapping[str, Mapping[str, Any]]):
    """The plans (or their tails) a variant still has to measure, given its sweeps' states:
    complete sweeps are skipped, a partial one restarts at its first missing point (with a
    ramp-in and fresh settling there)."""
    todo = []
    for plan in plans:
        st = states.get(plan.name)
        if st is None:
            todo.append(plan)
        elif not st["complete"]:
            done = st["points"] if isinstance(st["points"], int) else len(st["points"])
            todo.append(replace(plan, points=plan.points[done:]) if done else plan)
    return todo


def _end_full_sweeps(plans, states, append) -> None:
    """A sweep whose journal holds every planned point but no end record (a kill between
    the last two appends) is complete: write its end record with ``append(name, record)``
    instead of leaving it partial for ever."""
    for plan in plans:
        st = states.get(plan.name)
        if (st is not None and st["begin"] is not None and not st["complete"]
                and len(st["points"]) >= len(plan.points)):
            append(plan.name, {"record": "end", "status": "complete", "finished_utc": _utc()})
            st["complete"] = True


def measure_variant(table: Mapping[str, Any], folder: str, progress=None,
                    campaign_name: str | None = None) -> str:
    """Measure what one variant's journals lack (run in-process or in a worker); with
    ``campaign_name``, each sweep completed here is also written as a fragment for the
    output's rebuild (:func:`~sinelab.sweep.campaign.output.write_fragment`)."""
    from sinelab.instruments import open_instrument

    from sinelab.sweep.scheduler import Engine

    cfg = config_from_table(table, source=json.dumps(table, default=str))
    variant = _variant(table, cfg)
    fold = Path(folder)
    journals: dict[str, Journal] = {}
    try:
        states = {}
        for plan in cfg.plans():
            # lock the journal first, then read it: nobody can append in between
            journals[plan.name] = _journal(fold / f"{plan.name}.rec")
            states[plan.name] = sweep_state(fold, plan.name)
        _end_full_sweeps(cfg.plans(), states, lambda name, r: journals[name].append(r))
        todo = _remaining(cfg.plans(), states)
        if not todo:
            return cfg.name
        with open_instrument(cfg.instrument) as inst:
            layout, attrs = sweep_layout_and_attrs(inst, cfg, variant)
            Engine(inst, cfg.responses, progress).run(
                todo, JournalSink(fold, variant, layout=layout, attrs=attrs,
                                  journals={p.name: journals[p.name] for p in todo}))
    finally:
        for j in journals.values():
            j.close()
    if campaign_name is not None:
        from sinelab.sweep.campaign.output import write_fragment

        for plan in todo:
            write_fragment(fold, plan.name, campaign_name, variant.key)
    return cfg.name


def sweep_layout_and_attrs(inst, cfg: SweepConfig, variant: Variant):
    from sinelab.sweep.measure import layout_for

    attrs = {"config_toml": cfg.source, "config_json": cfg.to_json(),
             "instrument_json": json.dumps(inst.describe(), default=str),
             "description": cfg.description, "variant": variant.name,
             "variant_overrides_json": json.dumps(dict(variant.overrides), default=str)}
    return layout_for(inst, cfg), attrs


def collect_variant(table: Mapping[str, Any],
                    states: Mapping[str, Mapping[str, Any]] | None = None) -> dict[str, Any]:
    """Measure what a variant lacks and return its points per sweep (for Dask workers,
    which need not share a file system with the client). ``states`` maps sweep names to
    ``{"complete": bool, "points": count}`` of what the client's journals hold; the same
    rule as :func:`measure_variant` decides what is measured, so the points are the same."""
    from sinelab.instruments import open_instrument

    from sinelab.sweep.scheduler import Engine

    cfg = config_from_table(table, source=json.dumps(table, default=str))

    class Collect:
        def __init__(self):
            self.points: dict[str, list] = {}
            self.floors: dict[str, Any] = {}

        def begin(self, plan):
            self.points[plan.name] = []

        def noise_floor(self, plan, summary):
            self.floors[plan.name] = summary

        def point(self, plan, point):
            self.points[plan.name].append(point)

        def end(self, plan, status):
            pass

    sink = Collect()
    todo = _remaining(cfg.plans(), states or {})
    with open_instrument(cfg.instrument) as inst:
        layout, attrs = sweep_layout_and_attrs(inst, cfg, _variant(table, cfg))
        if todo:
            Engine(inst, cfg.responses).run(todo, sink)
    return {"points": sink.points, "layout": layout, "attrs": attrs, "floors": sink.floors}



def _append_to(folder: Path):
    def append(name: str, record) -> None:
        with Journal(folder / f"{name}.rec") as j:
            j.append(record)
    return append



#: summaries of complete journals by path: (size, mtime_ns, inode) -> summary
_SUMMARIES: dict[str, tuple[tuple[int, int, int], dict[str, Any]]] = {}


def _sweep_summary(folder: Path, sweep: str) -> dict[str, Any]:
    """:func:`sweep_state` plus ``n`` (the point count); a complete journal, which never
    changes, is read once per process and then summarised without its points
    (``points`` None)."""
    path = folder / f"{sweep}.rec"
    try:
        s = path.stat()
        stamp = (s.st_size, s.st_mtime_ns, s.st_ino)
    except OSError:
        stamp = None
    hit = _SUMMARIES.get(str(path))
    if stamp is not None and hit is not None and hit[0] == stamp:
        return hit[1]
    st = sweep_state(folder, sweep)
    st["n"] = len(st["points"])
    if st["complete"] and stamp is not None:
        _SUMMARIES[str(path)] = (stamp, dict(st, points=None))
    return st


