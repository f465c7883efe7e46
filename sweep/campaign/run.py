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
(:mod:`sinelab.data.journal`, records with checksums, fsync-ed about every
``SYNC_INTERVAL_S`` and when a sweep ends) before it counts as done; a kill at any moment
leaves at most a torn last record, which is ignored. The HDF5 output is never written in
place: it is rebuilt from the journals into a temporary file and renamed over the old one
(atomic), every ``checkpoint_s`` seconds while sweeps run (a finished sweep reaches it
within that time; finished sweeps are copied over from the old file; sweeps still running
are written afresh every ``PARTIAL_EVERY`` checkpoints' time and copied as they were in
between) and at the end, so the file always opens and holds a prefix of every journal,
all of it after the last rebuild; ``--resume`` rebuilds it with every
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
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

from sinelab.data.errors import ConfigError, StoreError
from sinelab.data.journal import valid_length
from sinelab.data.validate import Section, check_name, read_toml

from sinelab.sweep.campaign.journal import journal_dir, measure_variant, sweep_state
from sinelab.sweep.campaign.output import read_campaign_index, rebuild
from sinelab.sweep.config import SweepConfig, config_from_table

__all__ = ["Campaign", "CampaignStats", "Variant", "campaign_from_table", "journal_dir",
           "load_campaign", "read_campaign_index", "rebuild", "run_campaign"]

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

#: most seconds between two rebuilds of the output while sweeps run (a finished sweep
#: reaches the file within this time)
CHECKPOINT_S = 1.0

#: a sweep still being measured is written into the rebuilt output from its journal this
#: many times less often (in between, the previous output's copy of it is kept)
PARTIAL_EVERY = 5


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

    from sinelab.sweep.scheduler import check_plans

    for v in variants:
        kind = str(v.config.instrument.get("kind", ""))
        if not kind.startswith("sim:"):
            continue  # hardware is opened when its sweep runs
        try:
            with open_instrument(v.config.instrument) as inst:
                check_plans(inst, v.config.plans(), v.config.responses)
        except ConfigError as exc:
            raise ConfigError(f"variant {v.name!r}: {exc}") from None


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


#: file descriptors of the folder locks this process holds (forked pool workers drop
#: their copies, so a killed campaign's lock is free for --resume at once)
HELD_LOCK_FDS: set[int] = set()


class _FolderLock:
    """An exclusive ``flock`` on ``OUT.h5.journal/lock``: one campaign run per output.
    The kernel drops it when the process dies, however it dies."""

    def __init__(self, folder: Path, out: Path):
        self.fh = open(folder / LOCK, "a")
        HELD_LOCK_FDS.add(self.fh.fileno())
        try:
            import fcntl

            fcntl.flock(self.fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except ImportError:  # pragma: no cover - not POSIX
            pass
        except BlockingIOError:
            self.release()
            raise StoreError(f"{out}: another campaign run is writing it (its journal "
                             f"{folder.name} is locked)") from None

    def release(self) -> None:
        HELD_LOCK_FDS.discard(self.fh.fileno())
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
                 checkpoint_s: float = CHECKPOINT_S, predictor=None) -> CampaignStats:
    """Measure every variant of ``campaign`` into ``output`` (see the module docstring).

    ``predictor`` computes the predictions of a ``predict = true`` campaign (needed then;
    :class:`sinelab.identify.df.predict.PlanPredictor`: this package does not import
    ``identify``).

    ``progress(event, info)`` is called with ``("sweep-start", name)``,
    ``("point", (sweep, k, n, frequency_hz))``, ``("sweep-done", name)`` and
    ``("saved", points_in_file)``. With ``jobs > 1``, "sweep-start" means handed to the
    pool (a worker takes it when free).
    """
    out = Path(output)
    folder = journal_dir(out)
    if campaign.predict and predictor is None:
        raise ConfigError(f"campaign {campaign.name!r}: predict = true needs a predictor "
                          "(from Python: predictor=sinelab.identify.df.predict.PlanPredictor())")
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
    if executor == "dask":
        from sinelab.sweep.campaign.executors import _dask_client

        client = _dask_client(scheduler)
    else:
        client = None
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
            return _run_locked(campaign, out, folder, jobs, client, progress, checkpoint_s,
                               predictor)
        finally:
            lock.release()
    finally:
        if client is not None:
            client.close()


def _run_locked(campaign, out, folder, jobs, client, progress, checkpoint_s,
                predictor) -> CampaignStats:
    stats = CampaignStats(sweeps=sum(len(v.sweep_names()) for v in campaign.variants))
    t0 = time.perf_counter()
    # time of the last rebuild, its duration, time of the last refresh of running sweeps
    last = [-float("inf"), 0.0, -float("inf")]

    def interval() -> float:
        """Seconds between rebuilds: checkpoint_s, but no more than about 5 % of the time
        in rebuilds (they grow with the campaign)."""
        return max(checkpoint_s, 20.0 * last[1])

    def due_in() -> float:
        """Seconds until the next rebuild is due."""
        return interval() - (time.perf_counter() - last[0])

    def checkpoint(force: bool = False) -> None:
        if force or due_in() <= 0:
            ts = time.perf_counter()
            # running sweeps are refreshed every PARTIAL_EVERY checkpoints' time, and by
            # the first and last rebuilds
            partial = force or ts - last[2] >= PARTIAL_EVERY * interval()
            n = rebuild(campaign, out, predictor, refresh_partial=partial)
            stats.rebuilds += 1
            last[0] = time.perf_counter()
            last[1] = last[0] - ts
            if partial:
                last[2] = ts
            stats.rebuild_s += last[1]
            if progress:
                progress("saved", n)

    todo = [v for v in campaign.variants
            if not all(sweep_state(folder, s)["complete"] for s in v.sweep_names())]
    stats.skipped = len(campaign.variants) - len(todo)
    checkpoint(force=True)   # the file opens from the start
    try:
        if client is not None:
            from sinelab.sweep.campaign.executors import _run_dask

            _run_dask(todo, folder, client, progress, checkpoint, stats)
        elif jobs > 1:
            from sinelab.sweep.campaign.executors import _run_pool

            _run_pool(todo, folder, jobs, progress, checkpoint, due_in, stats, campaign.name)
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
