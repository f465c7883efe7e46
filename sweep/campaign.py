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
renamed over the old one (atomic), every ``checkpoint_s`` seconds while sweeps run (a
finished sweep reaches it within that time; finished sweeps are copied over from the old
file, so a rebuild costs about the sweeps still running) and at the end, so the file always
opens and holds every point up to its last rebuild; ``--resume`` rebuilds it with every
journaled point and measures only what is missing (a partial sweep restarts at its first
missing point, with a ramp-in and a fresh settling stage). The journals live beside the
output in ``OUT.h5.journal/``.

Resume refuses when the campaign changed in a way that makes the stored data inconsistent:
a variant whose resolved sweep config differs from the one its journal was measured with,
or a measured variant that is no longer in the campaign. Adding variants is fine.

One writer per journal (an exclusive ``flock``) and one campaign run per output (a lock in
its journal folder); pool workers whose campaign was killed exit at once.

Parallel runs (``jobs > 1``, simulated instruments only) measure whole variants in ``jobs``
processes (see :func:`_run_pool`), each writing its own journals; on a Dask cluster the
workers return their points and the client journals them (what a worker measures follows
the same resume rule). Each
sweep opens its own instrument from its resolved config (seeded noise included), so results
are identical, bit for bit, whatever the executor, given the same BLAS thread count in every
process: the count changes the last bit of a demodulated result, so pool workers run one
thread, as Dask's workers do by default and as ``sweep campaign`` sets for itself.
"""

from __future__ import annotations

import copy
import functools
import hashlib
import itertools
import json
import os
import shutil
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

from sinelab.data.errors import ConfigError, StoreError
from sinelab.data.journal import Journal, read_records, valid_length
from sinelab.data.validate import Section, check_name, read_toml

from .config import SweepConfig, config_from_table

#: thread-count variables of the BLAS libraries numpy may use
BLAS_THREADS_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def blas_single_threaded() -> bool:
    """True when the environment asks for a one-thread BLAS (``OPENBLAS_NUM_THREADS`` or,
    failing that, ``OMP_NUM_THREADS`` = 1, as ``sweep campaign`` sets)."""
    for k in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS"):
        if os.environ.get(k):
            return os.environ[k].strip() == "1"
    return False


#: whether this process's BLAS is single-threaded, as far as the environment tells when
#: this module is first imported (numpy reads it once, at its own import: by the imports
#: above at the latest); it decides whether this process measures beside its pool workers
_BLAS_SINGLE = blas_single_threaded()

#: most seconds between two rebuilds of the output while sweeps run
CHECKPOINT_S = 1.0


@dataclass(frozen=True, eq=False)
class Variant:
    """One sweep config of a campaign: its name, overrides and resolved table."""

    name: str
    overrides: Mapping[str, Any]
    table: Mapping[str, Any]
    config: SweepConfig

    @functools.cached_property
    def key(self) -> str:
        """Hash of the resolved config: equal keys mean the same measurement."""
        text = json.dumps(self.table, sort_keys=True, default=str)
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    @functools.cached_property
    def plans(self) -> tuple:
        """The config's plans (built once: every rebuild asks for them)."""
        return self.config.plans()

    def sweep_names(self) -> list[str]:
        return [p.name for p in self.plans]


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
        j = self.opened.pop(plan.name, None) or Journal(self.folder / f"{plan.name}.rec")
        if j.empty:   # new, or a kill tore its begin record (then nothing else is in it)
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


def measure_variant(table: Mapping[str, Any], folder: str, progress=None) -> str:
    """Measure what one variant's journals lack (run in-process or in a worker)."""
    from sinelab.instruments import open_instrument

    from .scheduler import Engine

    cfg = config_from_table(table, source=json.dumps(table, default=str))
    variant = Variant(cfg.name, {}, table, cfg)
    fold = Path(folder)
    journals: dict[str, Journal] = {}
    try:
        states = {}
        for plan in cfg.plans():
            # lock the journal first, then read it: nobody can append in between
            journals[plan.name] = Journal(fold / f"{plan.name}.rec")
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
    return cfg.name


def sweep_layout_and_attrs(inst, cfg: SweepConfig, variant: Variant):
    from .measure import layout_for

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
    todo = _remaining(cfg.plans(), states or {})
    with open_instrument(cfg.instrument) as inst:
        layout, attrs = sweep_layout_and_attrs(inst, cfg, Variant(cfg.name, {}, table, cfg))
        if todo:
            Engine(inst, cfg.responses).run(todo, sink)
    return {"points": sink.points, "layout": layout, "attrs": attrs}


MANIFEST = "campaign.json"
LOCK = "lock"


def _manifest(campaign: Campaign) -> dict[str, Any]:
    return {"name": campaign.name, "predict": campaign.predict,
            "variants": {v.name: {"key": v.key, "overrides": dict(v.overrides),
                                  "sweeps": v.sweep_names()} for v in campaign.variants}}


def _write_text_atomically(path: Path, text: str) -> None:
    """A small file replaced whole: a kill leaves the old text or the new one."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "w") as fh:
        fh.write(text)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def _measured(folder: Path, sweep: str) -> bool:
    """True when the sweep's journal holds at least one intact record."""
    p = folder / f"{sweep}.rec"
    return p.exists() and valid_length(p) > 0


def _check_resume(campaign: Campaign, folder: Path) -> None:
    path = folder / MANIFEST
    if not path.exists():
        if folder.is_dir() and not any(folder.glob("*.rec")):
            return  # killed before the manifest was written: nothing measured, start afresh
        raise StoreError(f"{folder}: no campaign journal to resume (start without --resume)")
    try:
        old = json.loads(path.read_text())
    except ValueError:
        raise StoreError(f"{path}: unreadable campaign manifest; start over with --force") from None
    new = _manifest(campaign)
    if old["name"] != new["name"]:
        raise ConfigError(f"--resume: the journal is of campaign {old['name']!r}, this file "
                          f"is {new['name']!r}")
    for name, meta in old["variants"].items():
        measured = any(_measured(folder, s) for s in meta["sweeps"])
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


class _FolderLock:
    """An exclusive ``flock`` on ``OUT.h5.journal/lock``: one campaign run per output.
    The kernel drops it when the process dies, however it dies."""

    def __init__(self, folder: Path, out: Path):
        self.fh = open(folder / LOCK, "a")
        try:
            import fcntl

            fcntl.flock(self.fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except ImportError:  # pragma: no cover - not POSIX
            pass
        except BlockingIOError:
            self.fh.close()
            raise StoreError(f"{out}: another campaign run is writing it (its journal "
                             f"{folder.name} is locked)") from None

    def release(self) -> None:
        self.fh.close()


def _remove_stale_temporaries(out: Path) -> None:
    """Temporary files of rebuilds that a kill interrupted (under the folder lock, so no
    rebuild of this output is running)."""
    import glob

    folder = journal_dir(out)
    for p in (*out.parent.glob(f".{glob.escape(out.name)}.*.tmp"),
              *folder.glob(f".{MANIFEST}.*.tmp")):
        try:
            p.unlink()
        except OSError:
            pass


@dataclass
class CampaignStats:
    sweeps: int = 0
    measured: int = 0
    skipped: int = 0
    points: int = 0
    wall_s: float = 0.0
    rebuilds: int = 0
    rebuild_s: float = 0.0
    #: seconds each variant measured (its worker's own time in a pool or on Dask)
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
    elif (out.exists() or folder.exists()) and not overwrite:
        raise StoreError(f"{out}: exists (or its journal {folder.name}); use --resume to "
                         "continue the campaign or --force to start over")
    client = _dask_client(scheduler) if executor == "dask" else None
    try:
        if not resume and (out.exists() or folder.exists()):
            if folder.exists():
                _FolderLock(folder, out).release()   # never delete a running campaign's journal
                shutil.rmtree(folder)
            if out.exists():
                out.unlink()
        folder.mkdir(exist_ok=True)
        lock = _FolderLock(folder, out)
        try:
            _remove_stale_temporaries(out)
            _write_text_atomically(folder / MANIFEST, json.dumps(_manifest(campaign), indent=1))
            return _run_locked(campaign, out, folder, jobs, client, progress, checkpoint_s)
        finally:
            lock.release()
    finally:
        if client is not None:
            client.close()


def _run_locked(campaign, out, folder, jobs, client, progress, checkpoint_s) -> CampaignStats:
    stats = CampaignStats(sweeps=sum(len(v.sweep_names()) for v in campaign.variants))
    t0 = time.perf_counter()
    last = [-float("inf"), 0.0]   # time of the last rebuild, its duration

    def due_in() -> float:
        """Seconds until the next rebuild is due: every checkpoint_s, but no more than
        about 5 % of the time in rebuilds (they grow with the campaign)."""
        return max(checkpoint_s, 20.0 * last[1]) - (time.perf_counter() - last[0])

    def checkpoint(force: bool = False) -> None:
        if force or due_in() <= 0:
            ts = time.perf_counter()
            n = rebuild(campaign, out)
            stats.rebuilds += 1
            last[0] = time.perf_counter()
            last[1] = last[0] - ts
            stats.rebuild_s += last[1]
            if progress:
                progress("saved", n)

    todo = [v for v in campaign.variants
            if not all(sweep_state(folder, s)["complete"] for s in v.sweep_names())]
    stats.skipped = len(campaign.variants) - len(todo)
    checkpoint(force=True)   # the file opens from the start
    try:
        if client is not None:
            _run_dask(todo, folder, client, progress, checkpoint, stats)
        elif jobs > 1:
            _run_pool(todo, folder, jobs, progress, checkpoint, due_in, stats)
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
                checkpoint()   # a finished sweep reaches the file within checkpoint_s
    finally:
        checkpoint(force=True)
        stats.wall_s = time.perf_counter() - t0
        stats.points = sum(len(sweep_state(folder, s)["points"])
                           for v in campaign.variants for s in v.sweep_names())
    return stats


# -- worker processes -------------------------------------------------------------------

_STOP = None   # in a pool worker: the parent's stop event


def _worker_init(parent_pid: int, stop) -> None:
    """Pool worker set-up: Ctrl-C is the parent's business (it sets ``stop``, and the
    worker ends its sweep as partial at the next point); a worker whose parent died (a
    killed campaign) exits at once instead of measuring on beside a resumed run."""
    import signal
    import threading

    global _STOP
    _STOP = stop
    signal.signal(signal.SIGINT, signal.SIG_IGN)

    def watch():
        while True:
            if os.getppid() != parent_pid:
                os._exit(1)
            time.sleep(0.1)

    threading.Thread(target=watch, daemon=True, name="sinelab-parent-watch").start()


def _check_stop(*_) -> None:
    if _STOP is not None and _STOP.is_set():
        raise KeyboardInterrupt


def _pool_measure(table: Mapping[str, Any], folder: str) -> float:
    ts = time.perf_counter()
    _check_stop()
    measure_variant(table, folder, progress=_check_stop)
    return time.perf_counter() - ts


def _run_pool(todo, folder, jobs, progress, checkpoint, due_in, stats) -> None:
    """Worker processes measure the variants, each taking the next one when free.

    The workers run a one-thread BLAS (numpy's multi-threaded BLAS in N processes on N
    cores spins for cores that are busy and made sweeps 2.5x slower). When this process
    runs a one-thread BLAS too, it measures as one of the ``jobs``, between rebuilds: it
    is warm (modules imported, kernels loaded) while a fresh worker takes about a second
    to start, which is a whole simulated sweep."""
    import collections
    import concurrent.futures as cf
    import multiprocessing as mp

    participate = _BLAS_SINGLE
    queue = collections.deque(todo)
    inflight: dict[Any, Variant] = {}
    ctx = mp.get_context("spawn")
    stop = ctx.Event()
    workers = min(jobs - 1, len(todo) - 1) if participate else min(jobs, len(todo))
    saved_env = {k: os.environ.get(k) for k in BLAS_THREADS_ENV}
    for k in BLAS_THREADS_ENV:   # inherited by the workers spawned while the pool runs
        os.environ.setdefault(k, "1")
    pool = (cf.ProcessPoolExecutor(max_workers=workers, mp_context=ctx,
                                   initializer=_worker_init, initargs=(os.getpid(), stop))
            if workers > 0 else None)

    def refill() -> None:
        while queue and len(inflight) < workers:
            v = queue.popleft()
            inflight[pool.submit(_pool_measure, v.table, str(folder))] = v
            if progress:
                progress("sweep-start", v.name)

    def harvest(timeout: float) -> None:
        if inflight:
            done, _ = cf.wait(inflight, timeout=timeout, return_when=cf.FIRST_COMPLETED)
            for fut in done:
                v = inflight.pop(fut)
                stats.per_sweep_s[v.name] = fut.result()
                stats.measured += 1
                if progress:
                    progress("sweep-done", v.name)
        refill()

    def on_point(plan, p, *_):
        if progress:
            progress("point", (plan.name, p.index + 1, plan.points[-1].index + 1,
                               p.frequency_hz))
        harvest(0)
        checkpoint()

    try:
        refill()
        while queue or inflight:
            if queue and participate:   # this process measures the next variant itself
                v = queue.popleft()
                ts = time.perf_counter()
                if progress:
                    progress("sweep-start", v.name)
                measure_variant(v.table, str(folder), progress=on_point)
                stats.per_sweep_s[v.name] = time.perf_counter() - ts
                stats.measured += 1
                if progress:
                    progress("sweep-done", v.name)
            else:
                harvest(min(max(due_in(), 0.05), CHECKPOINT_S))
            checkpoint()
    except BaseException:
        # Ctrl-C or a failed sweep: start nothing more; running sweeps stop at their next
        # point (partial), and the pool is waited for
        stop.set()
        for fut in inflight:
            fut.cancel()
        raise
    finally:
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
        for k, val in saved_env.items():
            if val is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = val


def _append_to(folder: Path):
    def append(name: str, record) -> None:
        with Journal(folder / f"{name}.rec") as j:
            j.append(record)
    return append


def _dask_client(scheduler: str):
    """A client of the Dask scheduler at ``scheduler`` (connected before anything is
    written, so a wrong address is a one-line error)."""
    try:
        from distributed import Client
    except ImportError:
        raise ConfigError("--executor dask needs the dask extra: pip install 'sinelab[dask]'") from None
    try:
        return Client(scheduler, timeout="10s")
    except (OSError, TimeoutError, ValueError) as exc:
        raise ConfigError(f"--scheduler {scheduler!r}: cannot connect to a Dask scheduler "
                          f"({str(exc).splitlines()[0] if str(exc) else type(exc).__name__})") from None


def _run_dask(todo, folder, client, progress, checkpoint, stats) -> None:
    from distributed import as_completed

    futs = {}
    for v in todo:
        # what the journals hold decides what the worker measures (as measure_variant)
        full = {s: sweep_state(folder, s) for s in v.sweep_names()}
        _end_full_sweeps(v.config.plans(), full, _append_to(folder))
        states = {s: {"complete": st["complete"], "points": len(st["points"])}
                  for s, st in full.items() if st["begin"] is not None}
        futs[client.submit(collect_variant, v.table, states, pure=False)] = \
            (v, time.perf_counter())
        if progress:
            progress("sweep-start", v.name)
    try:
        done = as_completed(list(futs))
    except BaseException:
        client.cancel(list(futs))
        raise
    for fut in done:
        v, ts = futs[fut]
        try:
            result = fut.result()
        except BaseException:   # Ctrl-C or a failed sweep: the cluster stops the rest
            client.cancel(list(futs))
            raise
        points = result["points"]
        sink = JournalSink(folder, v, layout=result["layout"], attrs=result["attrs"])
        try:
            for plan in v.config.plans():
                if plan.name not in points:
                    continue   # complete already
                sink.begin(plan)
                for p in points[plan.name]:
                    sink.point(plan, p)
                sink.end(plan, "complete")
        finally:
            sink.close()
        stats.per_sweep_s[v.name] = time.perf_counter() - ts
        stats.measured += 1
        if progress:
            progress("sweep-done", v.name)
        checkpoint()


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
    """Write ``output`` from the journals, whole, atomically; returns the points in it.

    Sweeps whose journal is complete and which the previous output already holds, complete
    and of the same variant key, are copied from it as they are (HDF5 object copy) instead
    of being written again point by point: a complete journal never changes, so the copy
    is what a fresh write would give, and a rebuild costs about the sweeps still running.
    """
    import numpy as np

    from sinelab.data.store import software_version, utc_now, write_atomically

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

    def copied(f, old, name: str, key: str, n: int | None) -> bool:
        """Copy sweep ``name`` from the previous output if it is there complete, of the same
        variant key (and with ``n`` points when given)."""
        if old is None or name not in old.get("sweeps", {}):
            return False
        og = old["sweeps"][name]
        if (og.attrs.get("status") != "complete" or og.attrs.get("variant_key") != key
                or (n is not None and int(og.attrs.get("points_written", -1)) != n)):
            return False
        sweeps = f.require_group("sweeps")
        f.copy(og, sweeps, name=name)
        sweeps[name].attrs["created_index"] = len(sweeps) - 1
        return True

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
                rows.append({"variant": v.name, "sweep": s, "status": status,
                             "points": n,
                             "planned": begin["points_planned"] if begin else
                             len(next(p for p in v.plans if p.name == s).points),
                             "started_utc": begin["started_utc"] if begin else "",
                             "finished_utc": st["finished_utc"],
                             "params": json.dumps(dict(v.overrides), default=str)})
                if begin is None or begin.get("layout") is None:
                    continue
                total[0] += n
                if st["complete"] and copied(f, old, s, v.key, n):
                    continue
                points = st["points"] if st["points"] is not None else \
                    sweep_state(folder, s)["points"][:n]
                w = store.create_sweep(s, begin["layout"], points_planned=begin["points_planned"],
                                       attrs=dict(begin["attrs"], campaign=campaign.name,
                                                  started_utc=begin["started_utc"],
                                                  variant_key=v.key))
                for p in points:
                    w.append(p)
                w.finish("complete" if st["complete"] else "partial")
            if campaign.predict and all_complete:
                names = [f"{s}-pred" for s in v.sweep_names()]
                if all(copied(f, old, name, v.key, None) for name in names):
                    continue
                for name in names:   # some copied, some not: write them all afresh
                    if name in f["sweeps"]:
                        del f["sweeps"][name]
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
