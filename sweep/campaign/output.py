"""The campaign's HDF5 output: rebuilt whole from the journals and renamed into place
(atomic; see :mod:`sinelab.sweep.campaign.run`), and read back.

:class:`CampaignOutput` is the output of one run: it rebuilds the file from the journals
through :class:`sinelab.data.store.Store` (sweeps written from their journals' begin
records and points, or copied from the previous output or a fragment; the campaign group
and its index), keeping for its lifetime what it read of complete journals and the
predictions it computed. :func:`rebuild` is one rebuild. A pool worker writes each sweep
it completes as a fragment (:func:`write_fragment`) that the rebuild copies.
:func:`read_campaign_index` and :func:`campaign_summary` read a campaign file.

Nothing here opens an instrument to write measured sweeps: the journals' begin records
hold their layouts and attributes.

The run's observers (the live view; :mod:`sinelab.sweep.observe`) are told here, after
each rebuild, what the journals held for it: every sweep that began, its new points and
its end. The rebuild reads the journals of all sweeps whatever the executor (this
process, pool workers, Dask), so every executor's points reach them, about every
checkpoint (:data:`sinelab.sweep.campaign.run.CHECKPOINT_S`). Predictions (``predict = true``) are computed by the
run's predictor, which takes the variant's open (simulated) instrument.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Any

from sinelab.data.errors import ConfigError, StoreError
from sinelab.data.store import (PREDICTION_SUFFIX, Store, software_version, utc_now,
                                write_store_atomically)

from sinelab.sweep.campaign.journal import JournalFolder, SweepState, journal_dir
from sinelab.sweep.campaign.spec import Campaign, Variant
from sinelab.sweep.observe import Observers

__all__ = ["CampaignOutput", "campaign_summary", "fragment_path", "read_campaign_index",
           "rebuild", "write_fragment", "write_sweep"]

#: the attributes a copy from an older file is checked on
_CHECKED = ("status", "variant_key", "points_written")


def write_sweep(store: Store, name: str, state: SweepState, points, complete: bool,
                campaign_name: str, key: str) -> None:
    """One sweep of the output, from its journal's begin record, points and noise floor."""
    begin = state.begin
    w = store.create_sweep(name, state.layout, points_planned=begin["points_planned"],
                           attrs=dict(begin["attrs"], campaign=campaign_name,
                                      started_utc=begin["started_utc"], variant_key=key))
    if state.floor is not None:
        w.write_floor(state.floor)
    w.extend(points)
    w.finish("complete" if complete else "partial")


def fragment_path(folder, sweep: str) -> Path:
    """Where a sweep's fragment lives in the journal folder."""
    return Path(folder) / f"{sweep}.h5"


def write_fragment(folder, sweep: str, campaign_name: str, key: str) -> None:
    """The sweep of a complete journal, written (atomically) into its own small file in
    the journal folder, where it was measured: a pool worker does this beside the other
    workers, and the rebuild then copies the group instead of writing it point by point.
    A fragment is only ever a copy of its journal; a missing or unreadable one is simply
    written from the journal."""
    st = JournalFolder(folder).state(sweep)
    if not st.complete or st.layout is None:
        return
    write_store_atomically(fragment_path(folder, sweep), lambda store: write_sweep(
        store, sweep, st, st.points, True, campaign_name, key), parameter="folder")


def _copyable(source: Store, name: str, key: str, n: int | None, status: str) -> int:
    """The points of sweep ``name`` in ``source`` if it is there with ``status``, of the
    variant ``key`` and with ``n`` points (complete, when given) or at most ``n``
    (partial); -1 when it is not to be copied."""
    a = source.sweep_attrs(name, _CHECKED)
    if a is None or a.get("status") != status or a.get("variant_key") != key:
        return -1
    k = int(a.get("points_written", -1))
    if n is not None and (k != n if status == "complete" else not 0 <= k <= n):
        return -1
    return k


class CampaignOutput:
    """The HDF5 output of one campaign run (or one rebuild).

    Parameters
    ----------
    campaign : Campaign
    output : path
        The HDF5 file; its journals are in :func:`journal_dir` of it.
    predictor : callable, optional
        Computes the predictions of a ``predict = true`` campaign (needed then), called
        ``predictor(instrument, plan, responses)`` with the variant's open instrument;
        ``predictor.extra`` is their diagnostics layout and ``predictor.attrs`` their
        groups' attributes (:class:`sinelab.identify.df.predict.PlanPredictor`).
    observers : sequence, optional
        Told after each rebuild what the journals held (see the module docstring):
        ``planned(plans, groups)`` once (every sweep of the campaign, ``groups`` its
        variant by sweep name), then per sweep ``describe(plan, layout)`` and
        ``begin(plan)`` when it began, ``point(plan, point)`` for each new point,
        ``end(plan, "complete")`` when it is complete.
    """

    def __init__(self, campaign: Campaign, output, predictor=None, observers=()):
        if campaign.predict and predictor is None:
            raise ConfigError(f"campaign {campaign.name!r}: predict = true needs a predictor "
                              "(from Python: predictor=sinelab.identify.df.predict.PlanPredictor())")
        self.campaign = campaign
        self.output = Path(output)
        self.predictor = predictor
        self.journals = JournalFolder(journal_dir(output))
        #: the predictions of each variant (by key), computed once: they are deterministic
        self._predictions: dict[str, list] = {}
        self.observers = Observers(observers)
        self._seen: list[tuple[Variant, str, SweepState]] = []   # by the last rebuild
        self._told: dict[str, int] | None = None   # points told per sweep that began
        self._ended: set[str] = set()

    def predictions(self, v: Variant) -> list:
        """The predictor's ``(plan, points)`` of each of the variant's sweeps."""
        if v.key not in self._predictions:
            from sinelab.instruments import open_instrument

            with open_instrument(v.config.instrument) as inst:
                self._predictions[v.key] = [(plan, self.predictor(inst, plan, v.config.responses))
                                            for plan in v.plans]
        return self._predictions[v.key]

    def _previous(self) -> Store | None:
        """The current output, open read-only, to copy finished sweeps from (None if
        absent or unreadable: then everything is written from the journals)."""
        if not self.output.is_file():
            return None
        try:
            return Store(self.output, "r")
        except OSError:   # StoreError included: not HDF5, not sinelab, newer format
            return None

    def rebuild(self, *, refresh_partial: bool = True) -> int:
        """Write the output from the journals, whole, atomically; returns the points in it.

        With ``refresh_partial`` false, a sweep still being measured is not written from
        its journal again: it is copied from the previous output as it was there (a
        shorter prefix of its journal; absent, if it was not there yet). Writing a sweep
        point by point costs about 40 ms of HDF5 object creation, which, while workers
        measure on every core, is taken from them; the campaign refreshes running sweeps
        less often than it saves finished ones.

        With ``campaign.predict``, every complete variant's sweeps also get the
        predictor's prediction stored beside them as ``SWEEP-pred``.

        Sweeps whose journal is complete and which the previous output already holds,
        complete and of the same variant key, are copied from it as they are (HDF5 object
        copy) instead of being written again point by point: a complete journal never
        changes, so the copy is what a fresh write would give, and a rebuild costs about
        the sweeps still running.
        """
        total = [0]

        def write(store: Store) -> None:
            old = self._previous()
            try:
                total[0] = self._write(store, old, refresh_partial)
            finally:
                if old is not None:
                    old.close()

        self._seen = []
        write_store_atomically(self.output, write, parameter="output")
        self._tell()
        return total[0]

    def _tell(self) -> None:
        """Tell the observers what the journals held for the last rebuild."""
        tell = self.observers.tell
        if not self.observers:
            return
        if self._told is None:
            self._told = {}
            plans = [plan for v in self.campaign.variants for plan in v.plans]
            groups = {plan.name: v.name for v in self.campaign.variants for plan in v.plans}
            tell("planned", plans, groups)
        for v, s, st in self._seen:
            if st.begin is None or s in self._ended:
                continue
            plan = next(p for p in v.plans if p.name == s)
            if s not in self._told:
                if st.layout is not None:
                    tell("describe", plan, st.layout)
                tell("begin", plan)
                self._told[s] = 0
            k = self._told[s]
            if st.n > k:
                points = st.points if st.points is not None else self.journals.state(s).points
                for point in points[k:st.n]:
                    tell("point", plan, point)
                    self._told[s] += 1   # counted one by one: a Ctrl-C here repeats none
            if st.complete:
                tell("end", plan, "complete")
                self._ended.add(s)
        self._seen = []

    def _write(self, store: Store, old: Store | None, refresh_partial: bool) -> int:
        campaign = self.campaign
        rows = []
        total = 0

        def copied(name: str, key: str, n: int | None, status: str = "complete") -> int:
            k = -1 if old is None else _copyable(old, name, key, n, status)
            if k >= 0:
                store.copy_sweep(old, name)
            return k

        for v in campaign.variants:
            all_complete = True
            for s in v.sweep_names():
                st = self.journals.summary(s)
                if self.observers:
                    self._seen.append((v, s, st))
                begin = st.begin
                n = st.n
                all_complete &= st.complete
                status = "complete" if st.complete else ("partial" if begin else "pending")
                rows.append({
                    "variant": v.name, "sweep": s, "status": status, "points": 0,
                    "planned": begin["points_planned"] if begin else
                    len(next(p for p in v.plans if p.name == s).points),
                    "started_utc": begin["started_utc"] if begin else "",
                    "finished_utc": st.finished_utc,
                    "params": json.dumps(dict(v.overrides), default=str)})
                if st.layout is None:
                    continue
                if st.complete:   # as it was in the last output or its fragment
                    kept = copied(s, v.key, n) >= 0 or self._copy_fragment(store, s, v.key, n)
                elif not refresh_partial:   # running: as it was in the last output
                    n = max(copied(s, v.key, n, status="partial"), 0)
                    kept = True
                else:
                    kept = False
                if not kept:
                    points = st.points if st.points is not None else \
                        self.journals.state(s).points[:n]
                    write_sweep(store, s, st, points, st.complete, campaign.name, v.key)
                rows[-1]["points"] = n   # what the file holds
                total += n
            if campaign.predict and all_complete:
                self._write_predictions(store, v, copied)
        store.write_campaign({"name": campaign.name, "campaign_toml": campaign.source,
                              "campaign_path": str(campaign.path or ""),
                              "description": campaign.description,
                              "predict": campaign.predict,
                              "software_version": software_version(),
                              "updated_utc": utc_now()}, rows)
        return total

    def _write_predictions(self, store: Store, v: Variant, copied) -> None:
        names = [s + PREDICTION_SUFFIX for s in v.sweep_names()]
        if all(copied(name, v.key, None) >= 0 for name in names):
            return
        for name in names:   # some copied, some not: write them all afresh
            store.delete_sweep(name)
        # the measured sweeps' layout (from their journals), without the instrument's
        # flags and with the prediction's diagnostics
        layout = replace(self.journals.summary(v.sweep_names()[0]).layout, flags=(),
                         extra=self.predictor.extra)
        for plan, points in self.predictions(v):
            w = store.create_sweep(plan.name + PREDICTION_SUFFIX, layout,
                                   points_planned=len(points),
                                   attrs={**self.predictor.attrs,
                                          "variant": v.name, "campaign": self.campaign.name,
                                          "direction": plan.direction,
                                          "config_json": v.config.to_json(),
                                          "variant_key": v.key})
            for p in points:
                w.append(p)
            w.finish("complete")

    def _copy_fragment(self, store: Store, sweep: str, key: str, n: int) -> bool:
        p = fragment_path(self.journals.path, sweep)
        if not p.is_file():
            return False
        try:
            with Store(p, "r") as frag:
                if _copyable(frag, sweep, key, n, "complete") < 0:
                    return False
                store.copy_sweep(frag, sweep)
                return True
        except OSError:   # StoreError included: a fragment cut short is written afresh
            return False


def rebuild(campaign: Campaign, output, predictor=None, *, refresh_partial: bool = True) -> int:
    """One rebuild of ``output`` from its journals (:meth:`CampaignOutput.rebuild`);
    returns the points in it."""
    return CampaignOutput(campaign, output, predictor).rebuild(refresh_partial=refresh_partial)


def read_campaign_index(path):
    """The campaign's index as a pandas DataFrame: one row per sweep, the variant's
    overrides as columns, then group name, status, points."""
    import pandas as pd

    with Store(path, "r") as s:
        record = s.read_campaign()
    if record is None:
        raise StoreError(f"{path}: holds no campaign")
    cols = dict(record.index)
    params = [json.loads(p) for p in cols.pop("params")]
    df = pd.DataFrame(cols)
    keys = sorted({k for p in params for k in p})
    for k in keys:
        df[k] = [p.get(k) for p in params]
    return df[keys + ["variant", "sweep", "status", "points", "planned", "started_utc",
                      "finished_utc"]]


def campaign_summary(store: Store) -> dict[str, Any] | None:
    """What ``sweep show`` says about a campaign file (an open Store): name, counts of
    variants, sweeps by status and points, the varied parameters; None if not a campaign."""
    record = store.read_campaign()
    if record is None:
        return None
    idx, attrs = record.index, record.attrs
    status = idx["status"]
    params = [json.loads(p) for p in idx["params"]]
    return {"name": str(attrs.get("name", "")), "variants": len(set(idx["variant"])),
            "sweeps": len(status),
            "by_status": {k: status.count(k) for k in ("complete", "partial", "pending")},
            "points": int(sum(idx["points"])), "planned": int(sum(idx["planned"])),
            "varied": sorted({k for p in params for k in p}),
            "predict": bool(attrs.get("predict", False)),
            "updated_utc": str(attrs.get("updated_utc", ""))}
