"""Measurement campaigns: one sweep config, many variants, nothing lost.

A campaign file (TOML)::

    name = "levels"
    base = "cd-nominal-3mN.toml"        # a sweep config, relative to this file, or a table
    predict = false                     # also store each sweep's DF prediction
    [grid]                              # cartesian product of dotted overrides ...
    "excitation.amplitude" = [1e-3, 3e-3, 9e-3]
    "instrument.alpha" = [0.0, 10.0]
    # ... or an explicit list:
    # [[variant]]
    # name = "low-gain"
    # "instrument.alpha" = 0.0

Crash safety (the design). Every point is appended to a per-sweep **journal**
(:mod:`sinelab.data.journal`, fsync-ed records with checksums) before it counts as done;
a kill at any moment leaves at most a torn last record, which is ignored. The HDF5 output
is never written in place: it is rebuilt from the journals into a temporary file and
renamed over the old one (atomic), after every finished sweep and at most every
``checkpoint_s`` seconds, so the file always opens and holds every point up to its last
rebuild; ``--resume`` rebuilds it with every journaled point and measures only what is
missing (a partial sweep restarts at its first missing point, with a ramp-in and a fresh
settling stage). The journals live beside the output in ``OUT.h5.journal/``.

Resume refuses when the campaign changed in a way that makes the stored data inconsistent:
a variant whose resolved sweep config differs from the one its journal was measured with,
or a measured variant that is no longer in the campaign. Adding variants is fine.

Parallel runs (``jobs > 1``, simulated instruments only) measure whole sweeps in worker
processes, each writing its own journal; on a Dask cluster the workers return their points
and the client journals them. Each sweep opens its own instrument from its resolved config
(seeded noise included), so results are identical, bit for bit, whatever the executor.
"""

from __future__ import annotations

import copy
import hashlib
import itertools
import json
import shutil
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

from sinelab.data.errors import ConfigError, StoreError
from sinelab.data.journal import Journal, read_records
from sinelab.data.validate import Section, check_name, read_toml

from .config import SweepConfig, config_from_table

#: most seconds between two rebuilds of the output while sweeps run
CHECKPOINT_S = 1.0


@dataclass(frozen=True, eq=False)
class Variant:
    """One sweep config of a campaign: its name, overrides and resolved table."""

    name: str
    overrides: Mapping[str, Any]
    table: Mapping[str, Any]
    config: SweepConfig

    @property
    def key(self) -> str:
        """Hash of the resolved config: equal keys mean the same measurement."""
        text = json.dumps(self.table, sort_keys=True, default=str)
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def sweep_names(self) -> list[str]:
        return [p.name for p in self.config.plans()]


@dataclass(frozen=True, eq=False)
class Campaign:
    name: str
    variants: tuple[Variant, ...]
    predict: bool
    source: str
    path: Path | None = None
    description: str = ""

    @property
    def simulated(self) -> bool:
        return all(str(v.config.instrument.get("kind", "")).startswith("sim:")
                   for v in self.variants)


def _set_dotted(table: dict, key: str, value) -> None:
    parts = key.split(".")
    if not all(parts) or len(parts) < 2:
        raise ConfigError(f"override {key!r}: must be a dotted key such as "
                          "'excitation.amplitude' or 'instrument.alpha'")
    node = table
    for p in parts[:-1]:
        nxt = node.setdefault(p, {})
        if not isinstance(nxt, dict):
            raise ConfigError(f"override {key!r}: {p!r} is not a table in the base config")
        node = nxt
    node[parts[-1]] = value


def _label(key: str, value) -> str:
    v = f"{value:g}" if isinstance(value, float) else str(value)
    text = f"{key.split('.')[-1]}-{v}"
    return "".join(c if c.isalnum() or c in "_.-" else "-" for c in text)


def load_campaign(path) -> Campaign:
    table, text = read_toml(path)
    return campaign_from_table(table, source=text, path=Path(path))


def campaign_from_table(table: Mapping[str, Any], *, source: str = "",
                        path: Path | None = None) -> Campaign:
    """Validate a campaign and every variant's sweep config (instrument keys included)."""
    top = Section(table, "")
    name = check_name(top.string("name"))
    description = top.string("description", "")
    predict = top.boolean("predict", False)
    base = top.raw("base")
    if isinstance(base, str):
        base_path = Path(base) if path is None else (path.parent / base)
        base_table, _ = read_toml(base_path)
    elif isinstance(base, Mapping):
        base_table = dict(base)
    else:
        raise ConfigError(f"base = {base!r}: must be a sweep config path or an inline table")
    grid = top.raw("grid", None)
    variants_raw = top.raw("variant", None)
    top.finish()
    if (grid is None) == (variants_raw is None):
        raise ConfigError("campaign: give either [grid] or [[variant]] tables (one of them)")
    specs: list[tuple[str, dict]] = []
    if grid is not None:
        if not isinstance(grid, Mapping) or not grid:
            raise ConfigError(f"[grid] = {grid!r}: must hold at least one dotted key = [values]")
        keys = list(grid)
        for k in keys:
            vals = grid[k]
            if not isinstance(vals, list) or not vals:
                raise ConfigError(f"grid.{k!r} = {vals!r}: must be a non-empty list of values")
        for combo in itertools.product(*(grid[k] for k in keys)):
            ov = dict(zip(keys, combo))
            specs.append(("_".join(_label(k, v) for k, v in ov.items()), ov))
    else:
        if not isinstance(variants_raw, list) or not variants_raw:
            raise ConfigError("[[variant]]: must be a non-empty list of tables")
        for i, v in enumerate(variants_raw):
            if not isinstance(v, Mapping) or "name" not in v:
                raise ConfigError(f"variant[{i}]: must be a table with a name")
            ov = {k: val for k, val in v.items() if k != "name"}
            specs.append((check_name(str(v["name"]), f"variant[{i}].name"), ov))
    names = [n for n, _ in specs]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ConfigError(f"campaign: variant name {dup[0]!r} occurs twice")
    variants = []
    for vname, ov in specs:
        t = copy.deepcopy(base_table)
        for k, val in ov.items():
            _set_dotted(t, k, val)
        t["name"] = vname
        try:
            cfg = config_from_table(t, source=json.dumps(t, default=str))
        except ConfigError as exc:
            raise ConfigError(f"variant {vname!r}: {exc}") from None
        variants.append(Variant(vname, ov, t, cfg))
    _check_instruments(variants)
    sweeps = [s for v in variants for s in v.sweep_names()]
    if len(set(sweeps)) != len(sweeps):
        raise ConfigError("campaign: two variants produce the same sweep name")
    return Campaign(name=name, variants=tuple(variants), predict=predict, source=source,
                    path=path, description=description)


def _check_instruments(variants: Sequence[Variant]) -> None:
    """Open every variant's instrument once (cheap for simulators) so a bad override
    fails before anything is measured."""
    from sinelab.instruments import open_instrument

    from .scheduler import check_plans

    for v in variants:
        kind = str(v.config.instrument.get("kind", ""))
        if not kind.startswith("sim:"):
            continue  # hardware is opened when its sweep runs
        try:
            with open_instrument(v.config.instrument) as inst:
                check_plans(inst, v.config.plans(), v.config.responses)
        except ConfigError as exc:
            raise ConfigError(f"variant {v.name!r}: {exc}") from None


# -- journals ---------------------------------------------------------------------------


def journal_dir(output) -> Path:
    out = Path(output)
    return out.with_name(out.name + ".journal")


class JournalSink:
    """The engine's sink writing each sweep's points to its own journal."""

    def __init__(self, folder: Path, variant: Variant, on_point: Callable | None = None,
                 layout=None, attrs: Mapping[str, Any] | None = None):
        self.folder = folder
        self.variant = variant
        self.on_point = on_point
        self.layout = layout
        self.attrs = dict(attrs or {})
        self.journals: dict[str, Journal] = {}

    def begin(self, plan) -> None:
        path = self.folder / f"{plan.name}.rec"
        fresh = not path.exists()
        j = Journal(path)
        if fresh:
            j.append({"record": "begin", "sweep": plan.name, "variant": self.variant.name,
                      "key": self.variant.key, "direction": plan.direction,
                      "points_planned": len(plan.points), "started_utc": _utc(),
                      "layout": self.layout,
                      "attrs": dict(self.attrs, direction=plan.direction,
                                    sample_rate_hz=plan.sample_rate_hz)})
        self.journals[plan.name] = j

    def point(self, plan, point) -> None:
        self.journals[plan.name].append({"record": "point", "point": point})
        if self.on_point is not None:
            self.on_point(plan, point)

    def end(self, plan, status: str) -> None:
        j = self.journals.pop(plan.name)
        if status == "complete":
            j.append({"record": "end", "status": status, "finished_utc": _utc()})
        j.close()


def _utc() -> str:
    from sinelab.data.store import utc_now

    return utc_now()


def sweep_state(folder: Path, sweep: str) -> dict[str, Any]:
    """What a sweep's journal holds: begin record, points (by index), completion."""
    recs = read_records(folder / f"{sweep}.rec")
    state = {"begin": None, "points": [], "complete": False, "finished_utc": ""}
    for r in recs:
        if r["record"] == "begin":
            state["begin"] = r
        elif r["record"] == "point":
            state["points"].append(r["point"])
        elif r["record"] == "end":
            state["complete"] = True
            state["finished_utc"] = r.get("finished_utc", "")
    return state


# -- running ----------------------------------------------------------------------------


def measure_variant(table: Mapping[str, Any], folder: str, progress=None) -> str:
    """Measure what one variant's journals lack (run in-process or in a worker)."""
    from sinelab.instruments import open_instrument

    from .scheduler import Engine

    cfg = config_from_table(table, source=json.dumps(table, default=str))
    variant = Variant(cfg.name, {}, table, cfg)
    fold = Path(folder)
    todo = []
    for plan in cfg.plans():
        st = sweep_state(fold, plan.name)
        if st["complete"]:
            continue
        done = len(st["points"])
        # restart at the first missing point: a ramp-in and fresh settling there
        todo.append(replace(plan, points=plan.points[done:]) if done else plan)
    if not todo:
        return cfg.name
    with open_instrument(cfg.instrument) as inst:
        layout, attrs = sweep_layout_and_attrs(inst, cfg, variant)
        Engine(inst, cfg.responses, progress).run(
            todo, JournalSink(fold, variant, layout=layout, attrs=attrs))
    return cfg.name


def sweep_layout_and_attrs(inst, cfg: SweepConfig, variant: Variant):
    from .measure import layout_for

    attrs = {"config_toml": cfg.source, "config_json": cfg.to_json(),
             "instrument_json": json.dumps(inst.describe(), default=str),
             "description": cfg.description, "variant": variant.name,
             "variant_overrides_json": json.dumps(dict(variant.overrides), default=str)}
    return layout_for(inst, cfg), attrs


def collect_variant(table: Mapping[str, Any]) -> dict[str, list]:
    """Measure a whole variant and return its points per sweep (for Dask workers, which
    need not share a file system with the client)."""
    from sinelab.instruments import open_instrument

    from .scheduler import Engine

    cfg = config_from_table(table, source=json.dumps(table, default=str))

    class Collect:
        def __init__(self):
            self.points: dict[str, list] = {}

        def begin(self, plan):
            self.points[plan.name] = []

        def point(self, plan, point):
            self.points[plan.name].append(point)

        def end(self, plan, status):
            pass

    sink = Collect()
    with open_instrument(cfg.instrument) as inst:
        layout, attrs = sweep_layout_and_attrs(inst, cfg, Variant(cfg.name, {}, table, cfg))
        Engine(inst, cfg.responses).run(cfg.plans(), sink)
    return {"points": sink.points, "layout": layout, "attrs": attrs}


MANIFEST = "campaign.json"


def _manifest(campaign: Campaign) -> dict[str, Any]:
    return {"name": campaign.name, "predict": campaign.predict,
            "variants": {v.name: {"key": v.key, "overrides": dict(v.overrides),
                                  "sweeps": v.sweep_names()} for v in campaign.variants}}


def _check_resume(campaign: Campaign, folder: Path) -> None:
    path = folder / MANIFEST
    if not path.exists():
        raise StoreError(f"{folder}: no campaign journal to resume (start without --resume)")
    old = json.loads(path.read_text())
    new = _manifest(campaign)
    if old["name"] != new["name"]:
        raise ConfigError(f"--resume: the journal is of campaign {old['name']!r}, this file "
                          f"is {new['name']!r}")
    for name, meta in old["variants"].items():
        measured = any((folder / f"{s}.rec").exists() for s in meta["sweeps"])
        if name not in new["variants"]:
            if measured:
                raise ConfigError(
                    f"--resume: variant {name!r} was measured but is no longer in the "
                    "campaign; the stored data would not match it (use a new output)")
            continue
        if measured and new["variants"][name]["key"] != meta["key"]:
            raise ConfigError(
                f"--resume: variant {name!r} changed since it was measured (its resolved "
                f"sweep config differs: overrides {meta['overrides']} -> "
                f"{new['variants'][name]['overrides']} or the base changed); the stored "
                "data would be inconsistent (use a new output)")


@dataclass
class CampaignStats:
    sweeps: int = 0
    measured: int = 0
    skipped: int = 0
    points: int = 0
    wall_s: float = 0.0
    rebuilds: int = 0
    per_sweep_s: dict[str, float] = field(default_factory=dict)


def run_campaign(campaign: Campaign, output, *, resume: bool = False, overwrite: bool = False,
                 jobs: int = 1, executor: str = "local", scheduler: str | None = None,
                 progress: Callable[[str, Any], None] | None = None,
                 checkpoint_s: float = CHECKPOINT_S) -> CampaignStats:
    """Measure every variant of ``campaign`` into ``output`` (see the module docstring).

    ``progress(event, info)`` is called with ``("sweep-start", name)``,
    ``("point", (sweep, k, n, frequency_hz))``, ``("sweep-done", name)`` and
    ``("saved", points_in_file)``.
    """
    out = Path(output)
    folder = journal_dir(out)
    if jobs < 1:
        raise ConfigError(f"--jobs = {jobs!r}: must be an integer >= 1")
    if executor not in ("local", "dask"):
        raise ConfigError(f"--executor = {executor!r}: must be 'local' or 'dask'")
    if executor == "dask" and not scheduler:
        raise ConfigError("--executor dask needs --scheduler ADDRESS (a running Dask scheduler)")
    if (jobs > 1 or executor == "dask") and not campaign.simulated:
        jobs, executor = 1, "local"   # hardware instruments always run serially
    if not out.parent.is_dir():
        raise StoreError(f"{out}: folder {out.parent} does not exist")
    if resume:
        _check_resume(campaign, folder)
    elif out.exists() or folder.exists():
        if not overwrite:
            raise StoreError(f"{out}: exists (or its journal {folder.name}); use --resume to "
                             "continue the campaign or --force to start over")
        if folder.exists():
            shutil.rmtree(folder)
        if out.exists():
            out.unlink()
    folder.mkdir(exist_ok=True)
    (folder / MANIFEST).write_text(json.dumps(_manifest(campaign), indent=1))
    stats = CampaignStats(sweeps=sum(len(v.sweep_names()) for v in campaign.variants))
    t0 = time.perf_counter()
    last = [time.perf_counter()]

    def checkpoint(force: bool = False) -> None:
        if force or time.perf_counter() - last[0] >= checkpoint_s:
            n = rebuild(campaign, out)
            stats.rebuilds += 1
            last[0] = time.perf_counter()
            if progress:
                progress("saved", n)

    todo = [v for v in campaign.variants
            if not all(sweep_state(folder, s)["complete"] for s in v.sweep_names())]
    stats.skipped = len(campaign.variants) - len(todo)
    checkpoint(force=True)   # the file opens from the start
    try:
        if executor == "dask":
            _run_dask(todo, folder, scheduler, progress, checkpoint, stats)
        elif jobs > 1:
            _run_pool(todo, folder, jobs, progress, checkpoint, stats)
        else:
            for v in todo:
                ts = time.perf_counter()
                if progress:
                    progress("sweep-start", v.name)

                def on_point(plan, p, *_):
                    if progress:
                        progress("point", (plan.name, p.index + 1, plan.points[-1].index + 1,
                                           p.frequency_hz))
                    checkpoint()

                measure_variant(v.table, str(folder), progress=on_point)
                stats.per_sweep_s[v.name] = time.perf_counter() - ts
                stats.measured += 1
                if progress:
                    progress("sweep-done", v.name)
                checkpoint(force=True)
    finally:
        checkpoint(force=True)
        stats.wall_s = time.perf_counter() - t0
        stats.points = sum(len(sweep_state(folder, s)["points"])
                           for v in campaign.variants for s in v.sweep_names())
    return stats


def _run_pool(todo, folder, jobs, progress, checkpoint, stats) -> None:
    import concurrent.futures as cf
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    with cf.ProcessPoolExecutor(max_workers=jobs, mp_context=ctx) as pool:
        started = {pool.submit(measure_variant, v.table, str(folder)): (v, time.perf_counter())
                   for v in todo}
        for v, _ in started.values():
            if progress:
                progress("sweep-start", v.name)
        pending = set(started)
        while pending:
            done, pending = cf.wait(pending, timeout=CHECKPOINT_S,
                                    return_when=cf.FIRST_COMPLETED)
            for fut in done:
                v, ts = started[fut]
                fut.result()
                stats.per_sweep_s[v.name] = time.perf_counter() - ts
                stats.measured += 1
                if progress:
                    progress("sweep-done", v.name)
            checkpoint(force=bool(done))


def _run_dask(todo, folder, scheduler, progress, checkpoint, stats) -> None:
    try:
        from distributed import Client, as_completed
    except ImportError:
        raise ConfigError("--executor dask needs the dask extra: pip install 'sinelab[dask]'") from None
    client = Client(scheduler)
    try:
        futs = {}
        for v in todo:
            # a partially journaled sweep restarts whole on a worker: simplest exact rule
            for s in v.sweep_names():
                p = folder / f"{s}.rec"
                if p.exists() and not sweep_state(folder, s)["complete"]:
                    p.unlink()
            futs[client.submit(collect_variant, v.table, pure=False)] = (v, time.perf_counter())
            if progress:
                progress("sweep-start", v.name)
        for fut in as_completed(list(futs)):
            v, ts = futs[fut]
            result = fut.result()
            points = result["points"]
            sink = JournalSink(folder, v, layout=result["layout"], attrs=result["attrs"])
            for plan in v.config.plans():
                sink.begin(plan)
                for p in points[plan.name]:
                    sink.point(plan, p)
                sink.end(plan, "complete")
            stats.per_sweep_s[v.name] = time.perf_counter() - ts
            stats.measured += 1
            if progress:
                progress("sweep-done", v.name)
            checkpoint(force=True)
    finally:
        client.close()


# -- the output file ------------------------------------------------------------------

_PREDICTIONS: dict[str, list] = {}


def _predictions(v: Variant):
    """DF predictions of a variant's sweeps (cached: they are deterministic)."""
    if v.key not in _PREDICTIONS:
        from sinelab.identify.predict import predict_plan
        from sinelab.instruments import open_instrument

        with open_instrument(v.config.instrument) as inst:
            _PREDICTIONS[v.key] = [(plan, predict_plan(inst, plan, v.config.responses)[0])
                                   for plan in v.config.plans()]
    return _PREDICTIONS[v.key]


def rebuild(campaign: Campaign, output) -> int:
    """Write ``output`` from the journals, whole, atomically; returns the points in it."""
    import numpy as np

    from sinelab.data.store import software_version, utc_now, write_atomically

    folder = journal_dir(output)
    rows = []
    total = [0]

    def write(store):
        f = store.file
        g = f.create_group("campaign")
        g.attrs.update({"name": campaign.name, "campaign_toml": campaign.source,
                        "campaign_path": str(campaign.path or ""),
                        "description": campaign.description, "predict": campaign.predict,
                        "software_version": software_version(), "updated_utc": utc_now()})
        for v in campaign.variants:
            for s in v.sweep_names():
                st = sweep_state(folder, s)
                begin = st["begin"]
                status = "complete" if st["complete"] else ("partial" if begin else "pending")
                rows.append({"variant": v.name, "sweep": s, "status": status,
                             "points": len(st["points"]),
                             "planned": begin["points_planned"] if begin else
                             len(next(p for p in v.config.plans() if p.name == s).points),
                             "started_utc": begin["started_utc"] if begin else "",
                             "finished_utc": st["finished_utc"],
                             "params": json.dumps(dict(v.overrides), default=str)})
                if begin is None or begin.get("layout") is None:
                    continue
                w = store.create_sweep(s, begin["layout"], points_planned=begin["points_planned"],
                                       attrs=dict(begin["attrs"], campaign=campaign.name,
                                                  started_utc=begin["started_utc"]))
                for p in st["points"]:
                    w.append(p)
                w.finish("complete" if st["complete"] else "partial")
                total[0] += len(st["points"])
            if campaign.predict and all(sweep_state(folder, s)["complete"]
                                        for s in v.sweep_names()):
                from dataclasses import replace as _replace

                from sinelab.identify.predict import PREDICTION_EXTRA
                from sinelab.instruments import open_instrument

                from .measure import layout_for

                with open_instrument(v.config.instrument) as inst:
                    layout = _replace(layout_for(inst, v.config), flags=(), extra=PREDICTION_EXTRA)
                for plan, points in _predictions(v):
                    w = store.create_sweep(f"{plan.name}-pred", layout, points_planned=len(points),
                                           attrs={"kind": "prediction", "model": "discrete",
                                                  "method": "describing function",
                                                  "variant": v.name, "campaign": campaign.name,
                                                  "direction": plan.direction,
                                                  "config_json": v.config.to_json()})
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
