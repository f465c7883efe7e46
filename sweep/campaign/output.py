"""The campaign's HDF5 output: rebuilt whole from the journals and renamed into place
(atomic; see :mod:`sinelab.sweep.campaign.run`), and its index read back as a DataFrame."""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

from sinelab.data.errors import ConfigError, StoreError
from sinelab.data.store import PREDICTION_SUFFIX

from sinelab.sweep.campaign.journal import _sweep_summary, journal_dir, sweep_state

if TYPE_CHECKING:
    from sinelab.sweep.campaign.run import Campaign, Variant

_PREDICTIONS: dict[tuple[str, str], list] = {}


def _predictions(v: Variant, predictor):
    """``predictor``'s predictions of a variant's sweeps (cached: they are deterministic)."""
    key = (v.key, repr(predictor))
    if key not in _PREDICTIONS:
        from sinelab.instruments import open_instrument

        with open_instrument(v.config.instrument) as inst:
            _PREDICTIONS[key] = [(plan, predictor(inst, plan, v.config.responses))
                                 for plan in v.config.plans()]
    return _PREDICTIONS[key]


def rebuild(campaign: Campaign, output, predictor=None, *, refresh_partial: bool = True) -> int:
    """Write ``output`` from the journals, whole, atomically; returns the points in it.

    With ``refresh_partial`` false, a sweep still being measured is not written from its
    journal again: it is copied from the previous output as it was there (a shorter prefix
    of its journal; absent, if it was not there yet). Writing a sweep point by point costs
    about 40 ms of HDF5 object creation, which, while workers measure on every core, is
    taken from them; the campaign refreshes running sweeps less often than it saves
    finished ones.

    With ``campaign.predict``, every complete variant's sweeps also get ``predictor``'s
    prediction stored beside them as ``SWEEP-pred`` (see
    :class:`sinelab.identify.df.predict.PlanPredictor`).

    Sweeps whose journal is complete and which the previous output already holds, complete
    and of the same variant key, are copied from it as they are (HDF5 object copy) instead
    of being written again point by point: a complete journal never changes, so the copy
    is what a fresh write would give, and a rebuild costs about the sweeps still running.
    """
    import numpy as np

    from sinelab.data.store import software_version, utc_now, write_atomically

    if campaign.predict and predictor is None:
        raise ConfigError(f"campaign {campaign.name!r}: predict = true needs a predictor "
                          "(from Python: predictor=sinelab.identify.df.predict.PlanPredictor())")
    folder = journal_dir(output)
    rows = []
    total = [0]

    def write(store):
        old = _previous_output(output)
        try:
            _write_campaign(store, old)
        finally:
            if old is not None:
                old.close()

    def copied(f, old, name: str, key: str, n: int | None, status: str = "complete") -> int:
        """Copy sweep ``name`` from the previous output if it is there with ``status``, of
        the same variant key and with ``n`` points (complete, when given) or at most ``n``
        (partial); returns the points copied, or -1 for not copied."""
        if old is None or name not in old.get("sweeps", {}):
            return -1
        og = old["sweeps"][name]
        k = int(og.attrs.get("points_written", -1))
        if og.attrs.get("status") != status or og.attrs.get("variant_key") != key:
            return -1
        if n is not None and (k != n if status == "complete" else not 0 <= k <= n):
            return -1
        sweeps = f.require_group("sweeps")
        f.copy(og, sweeps, name=name)
        sweeps[name].attrs["created_index"] = len(sweeps) - 1
        return k

    def _write_campaign(store, old):
        f = store.file
        g = f.create_group("campaign")
        g.attrs.update({"name": campaign.name, "campaign_toml": campaign.source,
                        "campaign_path": str(campaign.path or ""),
                        "description": campaign.description, "predict": campaign.predict,
                        "software_version": software_version(), "updated_utc": utc_now()})
        for v in campaign.variants:
            all_complete = True
            for s in v.sweep_names():
                st = _sweep_summary(folder, s)
                begin = st["begin"]
                n = st["n"]
                all_complete &= st["complete"]
                status = "complete" if st["complete"] else ("partial" if begin else "pending")
                row = {"variant": v.name, "sweep": s, "status": status, "points": 0,
                       "planned": begin["points_planned"] if begin else
                       len(next(p for p in v.plans if p.name == s).points),
                       "started_utc": begin["started_utc"] if begin else "",
                       "finished_utc": st["finished_utc"],
                       "params": json.dumps(dict(v.overrides), default=str)}
                rows.append(row)
                if begin is None or begin.get("layout") is None:
                    continue
                if st["complete"]:   # as it was in the last output or its fragment
                    kept = copied(f, old, s, v.key, n) >= 0 or _copy_fragment(f, folder, s,
                                                                             v.key, n)
                elif not refresh_partial:   # running: as it was in the last output
                    n = max(copied(f, old, s, v.key, n, status="partial"), 0)
                    kept = True
                else:
                    kept = False
                if not kept:
                    points = st["points"] if st["points"] is not None else \
                        sweep_state(folder, s)["points"][:n]
                    write_sweep(store, s, begin, points, st["complete"], campaign.name, v.key,
                                floor=st.get("floor"))
                row["points"] = n   # what the file holds
                total[0] += n
            if campaign.predict and all_complete:
                names = [s + PREDICTION_SUFFIX for s in v.sweep_names()]
                if all(copied(f, old, name, v.key, None) >= 0 for name in names):
                    continue
                for name in names:   # some copied, some not: write them all afresh
                    if name in f["sweeps"]:
                        del f["sweeps"][name]
                from dataclasses import replace as _replace

                from sinelab.instruments import open_instrument

                from sinelab.sweep.measure import layout_for

                with open_instrument(v.config.instrument) as inst:
                    layout = _replace(layout_for(inst, v.config), flags=(), extra=predictor.extra)
                for plan, points in _predictions(v, predictor):
                    w = store.create_sweep(plan.name + PREDICTION_SUFFIX, layout,
                                           points_planned=len(points),
                                           attrs={**predictor.attrs,
                                                  "variant": v.name, "campaign": campaign.name,
                                                  "direction": plan.direction,
                                                  "config_json": v.config.to_json(),
                                                  "variant_key": v.key})
                    for p in points:
                        w.append(p)
                    w.finish("complete")
        idx = g.create_group("index")
        for col in ("variant", "sweep", "status", "params", "started_utc", "finished_utc"):
            idx.create_dataset(col, data=np.array([r[col] for r in rows], dtype=object),
                               dtype=__import__("h5py").string_dtype())
        for col in ("points", "planned"):
            idx.create_dataset(col, data=np.array([r[col] for r in rows], dtype=np.int64))

    write_atomically(output, write)
    return total[0]


def write_sweep(store, name: str, begin, points, complete: bool, campaign_name: str,
                key: str, floor=None) -> None:
    """One sweep of the output, from its journal's begin record, points and noise floor."""
    w = store.create_sweep(name, begin["layout"], points_planned=begin["points_planned"],
                           attrs=dict(begin["attrs"], campaign=campaign_name,
                                      started_utc=begin["started_utc"], variant_key=key))
    if floor is not None:
        w.write_floor(floor)
    w.extend(points)
    w.finish("complete" if complete else "partial")


def fragment_path(folder: Path, sweep: str) -> Path:
    return Path(folder) / f"{sweep}.h5"


def write_fragment(folder, sweep: str, campaign_name: str, key: str) -> None:
    """The sweep of a complete journal, written (atomically) into its own small file in
    the journal folder, where it was measured: a pool worker does this beside the other
    workers, and the rebuild then copies the group instead of writing it point by point.
    A fragment is only ever a copy of its journal; a missing or unreadable one is simply
    written from the journal."""
    from sinelab.data.store import write_atomically

    st = sweep_state(Path(folder), sweep)
    begin = st["begin"]
    if not st["complete"] or begin is None or begin.get("layout") is None:
        return
    write_atomically(fragment_path(folder, sweep), lambda store: write_sweep(
        store, sweep, begin, st["points"], True, campaign_name, key, floor=st.get("floor")))


def _copy_fragment(f, folder: Path, sweep: str, key: str, n: int) -> bool:
    import h5py

    p = fragment_path(folder, sweep)
    try:
        if not p.is_file():
            return False
        with h5py.File(p, "r") as frag:
            g = frag.get(f"sweeps/{sweep}")
            if (g is None or g.attrs.get("status") != "complete"
                    or g.attrs.get("variant_key") != key
                    or int(g.attrs.get("points_written", -1)) != n):
                return False
            sweeps = f.require_group("sweeps")
            f.copy(g, sweeps, name=sweep)
            sweeps[sweep].attrs["created_index"] = len(sweeps) - 1
            return True
    except OSError:
        return False


def _previous_output(output):
    """The current output, open read-only, to copy finished sweeps from (None if absent or
    unreadable: then everything is written from the journals)."""
    import h5py

    from sinelab.data.store import FORMAT

    out = Path(output)
    try:
        if not out.is_file() or not h5py.is_hdf5(out):
            return None
        f = h5py.File(out, "r")
    except OSError:
        return None
    if f.attrs.get("format") != FORMAT or "sweeps" not in f:
        f.close()
        return None
    return f


def read_campaign_index(path):
    """The campaign's index as a pandas DataFrame: one row per sweep, the variant's
    overrides as columns, then group name, status, points."""
    import pandas as pd

    from sinelab.data.store import Store

    with Store(path, "r") as s:
        if "campaign" not in s.file:
            raise StoreError(f"{path}: holds no campaign")
        idx = s.file["campaign/index"]
        cols = {k: [x.decode() if isinstance(x, bytes) else x for x in idx[k][()]]
                for k in idx}
    params = [json.loads(p) for p in cols.pop("params")]
    df = pd.DataFrame(cols)
    keys = sorted({k for p in params for k in p})
    for k in keys:
        df[k] = [p.get(k) for p in params]
    return df[keys + ["variant", "sweep", "status", "points", "planned", "started_utc",
                      "finished_utc"]]


def campaign_summary(f) -> dict | None:
    """What ``sweep show`` says about a campaign file (an open h5py File): name, counts of
    variants, sweeps by status and points, the varied parameters; None if not a campaign."""
    if "campaign" not in f or "index" not in f["campaign"]:
        return None
    g = f["campaign"]
    idx = g["index"]

    def col(k):
        return [x.decode() if isinstance(x, bytes) else x for x in idx[k][()]]

    status = col("status")
    params = [json.loads(p) for p in col("params")]
    return {"name": str(g.attrs.get("name", "")), "variants": len(set(col("variant"))),
            "sweeps": len(status),
            "by_status": {k: status.count(k) for k in ("complete", "partial", "pending")},
            "points": int(sum(idx["points"][()])), "planned": int(sum(idx["planned"][()])),
            "varied": sorted({k for p in params for k in p}),
            "predict": bool(g.attrs.get("predict", False)),
            "updated_utc": str(g.attrs.get("updated_utc", ""))}

