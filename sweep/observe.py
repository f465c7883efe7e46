"""Observers of a measurement: objects that watch the points as they are stored (the live
view, :mod:`sinelab.sweep.live`, is one) without any say in the measurement.

An observer has the engine sink's methods (:class:`sinelab.sweep.scheduler.Sink`):

* ``begin(plan)``, ``point(plan, point)``, ``end(plan, status)``;

and may have these, called when present:

* ``noise_floor(plan, summary)``: the run's noise floor, before the first point;
* ``describe(plan, layout)``: the sweep's :class:`~sinelab.data.store.SweepLayout`
  (responses, channels and their units), just before ``begin(plan)``;
* ``planned(plans)``: every sweep the run will measure, once, before the first.

The points an observer gets are the stored :class:`~sinelab.data.frf.FRFPoint` objects
(the sink's), after the sink has taken them. :class:`ObservedSink` is the tee that
:func:`sinelab.sweep.measure.run_config` puts in front of its store; campaigns tell their
observers from the journals as the output is rebuilt
(:class:`sinelab.sweep.campaign.output.CampaignOutput`).

An observer never stops or slows the measurement on purpose: each call is made inside a
``try`` (:class:`Observers`); an exception is logged (the first of each observer with
its traceback, later ones at DEBUG) and the measurement goes on. Ctrl-C (``KeyboardInterrupt``) is not
caught: it is the operator's.
"""

from __future__ import annotations

import logging
from typing import Any, Mapping, Sequence

log = logging.getLogger(__name__)

__all__ = ["ObservedSink", "Observers"]


class Observers:
    """Observers told together, each call guarded (see the module docstring); what each
    observer raised is remembered here, for the run (its first failure is logged with the
    traceback, later ones at DEBUG)."""

    def __init__(self, observers: Sequence[Any] = ()):
        self.observers = tuple(observers)
        self.failed: set[int] = set()   # indices of the observers that raised

    def __bool__(self) -> bool:
        return bool(self.observers)

    def tell(self, method: str, *args) -> None:
        """``observer.method(*args)`` for every observer that has ``method``; an
        exception is logged, never raised (except ``KeyboardInterrupt`` and
        ``SystemExit``)."""
        for k, o in enumerate(self.observers):
            fn = getattr(o, method, None)
            if fn is None:
                continue
            try:
                fn(*args)
            except Exception:   # an observer's fault is never the measurement's
                if k in self.failed:
                    log.debug("observer %r: %s failed again", o, method, exc_info=True)
                else:
                    self.failed.add(k)
                    log.warning("observer %r: %s failed; the measurement goes on without "
                                "it noticing", o, method, exc_info=True)


class ObservedSink:
    """The engine's sink ``sink`` (the store), then each observer: every call reaches
    the sink first, unguarded (a store that fails stops the measurement, as it must),
    then every observer (:class:`Observers`).

    Parameters
    ----------
    sink : Sink
    observers : sequence
        See the module docstring.
    layout : SweepLayout, optional
        Given to the observers' ``describe(plan, layout)`` before each sweep.
    prior : mapping of str to sequence of FRFPoint, optional
        The stored points of sweeps being resumed (the engine's ``prior``): given to the
        observers' ``point`` right after their ``begin``, so they see the whole sweep.
    """

    def __init__(self, sink, observers: Sequence[Any] = (), layout=None,
                 prior: Mapping[str, Sequence[Any]] | None = None):
        self.sink = sink
        self.observers = Observers(observers)
        self.layout = layout
        self.prior = dict(prior or {})
        if hasattr(sink, "noise_floor"):
            self.noise_floor = self._noise_floor

    def planned(self, plans) -> None:
        self.observers.tell("planned", list(plans))

    def begin(self, plan) -> None:
        self.sink.begin(plan)
        if self.layout is not None:
            self.observers.tell("describe", plan, self.layout)
        self.observers.tell("begin", plan)
        for p in self.prior.get(plan.name, ()):
            self.observers.tell("point", plan, p)

    def _noise_floor(self, plan, summary) -> None:
        self.sink.noise_floor(plan, summary)
        self.observers.tell("noise_floor", plan, summary)

    def point(self, plan, point) -> None:
        self.sink.point(plan, point)
        self.observers.tell("point", plan, point)

    def end(self, plan, status: str) -> None:
        self.sink.end(plan, status)
        self.observers.tell("end", plan, status)
