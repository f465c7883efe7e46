"""Running a campaign: one sweep config, many variants, nothing lost.

:func:`run_campaign` measures a :class:`~sinelab.sweep.campaign.spec.Campaign` into one
HDF5 file with an executor (:mod:`sinelab.sweep.campaign.executors`), rebuilding the file
from the journals at checkpoints while it runs (:class:`CampaignRun`, the checkpoint loop).

Crash safety (the design). Every point is appended to a per-sweep **journal**
(:mod:`sinelab.sweep.campaign.journal` over :mod:`sinelab.data.journal`: records with
checksums, fsync-ed about every ``SYNC_INTERVAL_S`` and when a sweep ends) before it
counts as done; a kill at any moment leaves at most a torn last record, which is ignored.
The HDF5 output is never written in place: it is rebuilt from the journals into a
temporary file and renamed over the old one (atomic; :mod:`sinelab.sweep.campaign.output`),
every ``checkpoint_s`` seconds while sweeps run (a finished sweep reaches it within that
time; finished sweeps are copied over from the old file; sweeps still running are written
afresh every ``PARTIAL_EVERY`` checkpoints' time and copied as they were in between) and
at the end, so the file always opens and holds a prefix of every journal, all of it after
the last rebuild; ``resume`` rebuilds it with every journaled point and measures only what
is missing (a partial sweep restarts at its first missing point, with a ramp-in and a
fresh settling stage). The journals live beside the output in ``OUT.h5.journal/``; they
are plain data (no pickles), so a campaign killed before an upgrade of sinelab resumes
after it (journals of sinelab 0.1.x are read, and rewritten in the current format before
anything is appended to them).

Resume refuses when the campaign changed in a way that makes the stored data inconsistent:
a variant whose resolved sweep config differs from the one its journal was measured with,
or a measured variant that is no longer in the campaign. Adding variants is fine.

One writer per journal (an exclusive ``flock``) and one campaign run per output (a lock in
its journal folder, :mod:`sinelab.sweep.campaign.lock`); pool workers whose campaign was
killed exit at once.

Parallel runs (``jobs > 1``, simulated instruments only) measure whole variants in ``jobs``
processes, each writing its own journals; on a Dask cluster the workers return their points
and this process journals them. Each sweep opens its own instrument from its resolved
config (seeded noise included), so results are identical, bit for bit, whatever the
executor, given one BLAS thread in every process that measures: the thread count changes
the last bit of a demodulated result. :func:`run_campaign` runs inside
:func:`sinelab.sweep.threads.one_blas_thread` (from a notebook too), pool workers and Dask
workers run one thread.
"""

from __future__ import annotations

import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from sinelab.data.errors import ConfigError, StoreError

from sinelab.sweep.campaign.executors import Executor, make_executor
from sinelab.sweep.campaign.journal import MANIFEST, JournalFolder, journal_dir
from sinelab.sweep.campaign.lock import FolderLock
from sinelab.sweep.campaign.output import CampaignOutput
from sinelab.sweep.campaign.spec import Campaign, Variant
from sinelab.sweep.threads import one_blas_thread

__all__ = ["CHECKPOINT_S", "PARTIAL_EVERY", "CampaignRun", "CampaignStats", "run_campaign"]

#: most seconds between two rebuilds of the output while sweeps run (a finished sweep
#: reaches the file within this time)
CHECKPOINT_S = 1.0

#: a sweep still being measured is written into the rebuilt output from its journal this
#: many times less often (in between, the previous output's copy of it is kept)
PARTIAL_EVERY = 5


@dataclass
class CampaignStats:
    """What a run did: sweeps in the campaign, variants measured and already complete,
    points in the output, wall time, rebuilds and their time."""

    sweeps: int = 0
    measured: int = 0
    skipped: int = 0
    points: int = 0
    wall_s: float = 0.0
    rebuilds: int = 0
    rebuild_s: float = 0.0
    #: seconds each variant measured (its worker's own time in a pool or on Dask)
    per_sweep_s: dict[str, float] = field(default_factory=dict)


class CampaignRun:
    """One run of a campaign into its output, under the journal folder's lock: the
    checkpoint loop. It is the :class:`~sinelab.sweep.campaign.executors.Run` its
    executor reports to, and it rebuilds the output when a checkpoint is due.

    Parameters
    ----------
    campaign : Campaign
    output : Path
    lock : FolderLock
        The journal folder's lock, held by this process for the run.
    predictor : callable or None
        See :class:`~sinelab.sweep.campaign.output.CampaignOutput`.
    progress : callable, optional
        See :func:`run_campaign`.
    checkpoint_s : float
    observers : sequence, optional
        See :func:`run_campaign`.
    """

    def __init__(self, campaign: Campaign, output: Path, lock: FolderLock, predictor=None,
                 progress: Callable[[str, Any], None] | None = None,
                 checkpoint_s: float = CHECKPOINT_S, observers=()):
        self.campaign = campaign
        self.campaign_name = campaign.name
        self.output = Path(output)
        self.folder = journal_dir(output)
        self.lock = lock
        self.progress = progress
        self.checkpoint_s = float(checkpoint_s)
        self.out = CampaignOutput(campaign, output, predictor, observers)
        self.stats = CampaignStats(sweeps=sum(len(v.sweep_names()) for v in campaign.variants))
        self._last = -float("inf")          # time of the last rebuild
        self._last_s = 0.0                  # its duration
        self._last_partial = -float("inf")  # time of the last refresh of running sweeps

    # -- what the executor is given ----------------------------------------------------
    @property
    def held_fds(self) -> tuple[int, ...]:
        return self.lock.fds

    def _emit(self, event: str, info) -> None:
        if self.progress is not None:
            self.progress(event, info)

    def started(self, variant: Variant) -> None:
        self._emit("sweep-start", variant.name)

    def point(self, plan, point) -> None:
        self._emit("point", (plan.name, point.index + 1, plan.points[-1].index + 1,
                             point.frequency_hz))

    def finished(self, variant: Variant, seconds: float) -> None:
        self.stats.per_sweep_s[variant.name] = seconds
        self.stats.measured += 1
        self._emit("sweep-done", variant.name)

    def interval(self) -> float:
        """Seconds between rebuilds: checkpoint_s, but no more than about 5 % of the time
        in rebuilds (they grow with the campaign)."""
        return max(self.checkpoint_s, 20.0 * self._last_s)

    def due_in(self) -> float:
        return self.interval() - (time.perf_counter() - self._last)

    def checkpoint(self, force: bool = False) -> None:
        if not (force or self.due_in() <= 0):
            return
        ts = time.perf_counter()
        # running sweeps are refreshed every PARTIAL_EVERY checkpoints' time, and by the
        # first and last rebuilds; at every checkpoint when someone watches (the live
        # view learns of a running sweep's points only from a refresh)
        partial = (force or bool(self.out.observers)
                   or ts - self._last_partial >= PARTIAL_EVERY * self.interval())
        n = self.out.rebuild(refresh_partial=partial)
        self.stats.rebuilds += 1
        self._last = time.perf_counter()
        self._last_s = self._last - ts
        if partial:
            self._last_partial = ts
        self.stats.rebuild_s += self._last_s
        self._emit("saved", n)

    # -- the run -----------------------------------------------------------------------
    def run(self, executor: Executor) -> CampaignStats:
        """Measure what the journals lack with ``executor``, rebuilding the output at the
        start, at checkpoints and at the end (also on Ctrl-C or an error)."""
        stats = self.stats
        t0 = time.perf_counter()
        journals = self.out.journals
        todo = [v for v in self.campaign.variants
                if not all(journals.summary(s).complete for s in v.sweep_names())]
        stats.skipped = len(self.campaign.variants) - len(todo)
        self.checkpoint(force=True)   # the file opens from the start
        try:
            executor.measure(todo, self)
        finally:
            self.checkpoint(force=True)
            stats.wall_s = time.perf_counter() - t0
            stats.points = sum(journals.summary(s).n for v in self.campaign.variants
                               for s in v.sweep_names())
        return stats


def _remove_stale_temporaries(out: Path) -> None:
    """Temporary files of rebuilds and manifests that a kill interrupted (under the folder
    lock, so no rebuild of this output is running)."""
    import glob

    folder = journal_dir(out)
    # sinelab.data.atomic's temporary names, .NAME.XXXXXXXX.tmp (the name glob-escaped)
    for p in (*out.parent.glob(glob.escape(f".{out.name}.") + "*.tmp"),
              *folder.glob(glob.escape(f".{MANIFEST}.") + "*.tmp")):
        try:
            p.unlink()
        except OSError:
            pass


def run_campaign(campaign: Campaign, output, *, resume: bool = False, overwrite: bool = False,
                 jobs: int = 1, executor: str = "local", scheduler: str | None = None,
                 progress: Callable[[str, Any], None] | None = None,
                 checkpoint_s: float = CHECKPOINT_S, predictor=None,
                 observers=()) -> CampaignStats:
    """Measure every variant of ``campaign`` into ``output`` (see the module docstring).

    Parameters
    ----------
    campaign : Campaign
    output : path
        The HDF5 file; its journals go to ``OUT.journal/`` beside it.
    resume : bool
        Continue an interrupted run: measure only what the journals lack.
    overwrite : bool
        Start over: replace an existing output and its journals.
    jobs : int
        Local worker processes (simulated instruments only; hardware runs serially).
    executor : {"local", "dask"}
        ``"local"``: this process (``jobs`` = 1) or a pool of ``jobs`` processes;
        ``"dask"``: the cluster of the scheduler at address ``scheduler``.
    progress : callable, optional
        Called with ``("sweep-start", name)``, ``("point", (sweep, k, n, frequency_hz))``,
        ``("sweep-done", name)`` and ``("saved", points_in_file)``. With ``jobs > 1``,
        "sweep-start" means handed to the pool (a worker takes it when free), and points
        are reported only for what this process measures itself.
    checkpoint_s : float
        Most seconds between two rebuilds of the output while sweeps run.
    predictor : callable, optional
        Computes the predictions of a ``predict = true`` campaign (needed then;
        :class:`sinelab.identify.df.predict.PlanPredictor`: this package does not import
        ``identify``).
    observers : sequence, optional
        Objects that watch the run (the live view, :class:`sinelab.sweep.live.LiveFeed`;
        :mod:`sinelab.sweep.observe`), told after each rebuild of the output what the
        journals hold, whatever the executor
        (:class:`~sinelab.sweep.campaign.output.CampaignOutput`): every sweep of the
        campaign first (``planned(plans, groups)``), then each sweep's ``describe``,
        ``begin``, new points and ``end``. What an observer raises is logged, never
        raised into the campaign. A live server's thread makes a pool spawn its
        workers instead of forking them (see
        :class:`~sinelab.sweep.campaign.executors.PoolExecutor`); the results are the
        same.

    Returns
    -------
    CampaignStats
    """
    out = Path(output)
    folder = journal_dir(out)
    if campaign.predict and predictor is None:
        raise ConfigError(f"campaign {campaign.name!r}: predict = true needs a predictor "
                          "(from Python: predictor=sinelab.identify.df.predict.PlanPredictor())")
    if jobs < 1:
        raise ConfigError(f"jobs = {jobs!r}: must be an integer >= 1")
    if executor not in ("local", "dask"):
        raise ConfigError(f"executor = {executor!r}: must be 'local' or 'dask'")
    if executor == "dask" and not scheduler:
        raise ConfigError(f"scheduler = {scheduler!r}: executor 'dask' needs the address of "
                          "a running Dask scheduler")
    if (jobs > 1 or executor == "dask") and not campaign.simulated:
        jobs, executor = 1, "local"   # hardware instruments always run serially
    if not out.parent.is_dir():
        raise StoreError(f"{out}: folder {out.parent} does not exist")
    journals = JournalFolder(folder)
    if resume:
        journals.check_resume(campaign)
    elif (out.exists() or folder.exists()) and not overwrite:
        raise StoreError(f"{out}: exists (or its journal {folder.name}); use resume=True to "
                         "continue the campaign or overwrite=True to start over")
    name = "dask" if executor == "dask" else ("pool" if jobs > 1 else "serial")
    with one_blas_thread():
        ex = make_executor(name, jobs=jobs, scheduler=scheduler)
        try:
            if not resume and (out.exists() or folder.exists()):
                if folder.exists():
                    FolderLock(folder, out).release()   # never delete a running campaign's journal
                    shutil.rmtree(folder)
                if out.exists():
                    out.unlink()
            folder.mkdir(exist_ok=True)
            with FolderLock(folder, out) as lock:
                _remove_stale_temporaries(out)
                journals.write_manifest(campaign)
                return CampaignRun(campaign, out, lock, predictor, progress,
                                   checkpoint_s, observers).run(ex)
        finally:
            ex.close()
