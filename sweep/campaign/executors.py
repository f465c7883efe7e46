"""Who measures a campaign's variants: this process (``serial``), local worker processes
(``pool``, ``jobs > 1``) or a Dask cluster (``dask``), behind one interface.

An :class:`Executor` has one method, :meth:`~Executor.measure`, which measures a list of
variants into the run's journals and tells the run (a :class:`Run`) as it goes: a variant
started, a point measured in this process, a variant finished (with the seconds it took),
and when the run may rebuild its output (:meth:`Run.checkpoint`). :func:`make_executor`
chooses one by name. All measure whole variants, each sweep on its own instrument opened
from its resolved config, so results are the serial run's, bit for bit, given one BLAS
thread in every process that measures (:mod:`sinelab.sweep.threads`; see
:mod:`sinelab.sweep.campaign.run`).
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any, Mapping, Protocol, Sequence

from sinelab.data.errors import ConfigError

from sinelab.sweep.campaign.journal import (JournalFolder, collect_variant, end_full_sweeps,
                                            journal_collected, measure_variant)
from sinelab.sweep.campaign.output import write_fragment
from sinelab.sweep.campaign.spec import Variant
from sinelab.sweep.threads import blas_threads, one_blas_thread

__all__ = ["EXECUTORS", "DaskExecutor", "Executor", "PoolExecutor", "Run", "SerialExecutor",
           "make_executor"]

#: most seconds a pool run waits for a worker before it looks at the checkpoints again
WAIT_S = 1.0


class Run(Protocol):
    """What an executor is given of the campaign run it measures for."""

    #: the journal folder
    folder: Path
    #: the campaign's name (fragments are labelled with it)
    campaign_name: str
    #: file descriptors a forked worker must not keep (the run's lock)
    held_fds: tuple[int, ...]

    def started(self, variant: Variant) -> None:
        """The variant is being measured (handed to a worker, for a pool or Dask)."""

    def point(self, plan, point) -> None:
        """This process measured one point of ``plan``."""

    def finished(self, variant: Variant, seconds: float) -> None:
        """The variant is measured; ``seconds`` its measuring took (its worker's own)."""

    def checkpoint(self) -> None:
        """Rebuild the output if one is due (call it often)."""

    def due_in(self) -> float:
        """Seconds until the next rebuild is due."""


class Executor(Protocol):
    """Measures variants into a run's journals (see the module docstring)."""

    def measure(self, variants: Sequence[Variant], run: Run) -> None:
        """Measure every variant of ``variants`` (what their journals lack), telling
        ``run``; on Ctrl-C or a failed sweep, stops the rest and raises."""

    def close(self) -> None:
        """Let go of what the executor holds (a cluster connection)."""


def _measure_here(v: Variant, run: Run, between=None) -> None:
    """Measure a variant in this process, reporting every point and giving the run a
    checkpoint after each (``between()`` too, if given)."""
    ts = time.perf_counter()
    run.started(v)

    def on_point(plan, p, *_):
        run.point(plan, p)
        if between is not None:
            between()
        run.checkpoint()

    measure_variant(v.table, run.folder, progress=on_point, overrides=v.overrides)
    run.finished(v, time.perf_counter() - ts)


class SerialExecutor:
    """Every variant in this process, one after another."""

    def measure(self, variants: Sequence[Variant], run: Run) -> None:
        for v in variants:
            _measure_here(v, run)
            run.checkpoint()   # a finished sweep reaches the file within checkpoint_s

    def close(self) -> None:
        pass


# -- local worker processes -------------------------------------------------------------

#: in a pool worker process only (set by its initializer; the process lives for one run):
#: the run's stop event
_worker_stop = None


def _worker_init(parent_pid: int, stop, drop_fds=()) -> None:
    """Pool worker set-up: Ctrl-C is the parent's business (it sets ``stop``, and the
    worker ends its sweep as partial at the next point); a worker whose parent died (a
    killed campaign) exits at once instead of measuring on beside a resumed run. A forked
    worker points its copies of the parent's lock descriptors ``drop_fds`` at /dev/null
    (the lock is the parent's alone; the Python file objects stay valid to close)."""
    import signal
    import threading

    if drop_fds:
        null = os.open(os.devnull, os.O_RDONLY)
        for fd in drop_fds:
            os.dup2(null, fd)
        os.close(null)
    global _worker_stop
    _worker_stop = stop
    signal.signal(signal.SIGINT, signal.SIG_IGN)

    def watch():
        while True:
            if os.getppid() != parent_pid:
                os._exit(1)
            time.sleep(0.1)

    threading.Thread(target=watch, daemon=True, name="sinelab-parent-watch").start()


def _check_stop(*_) -> None:
    if _worker_stop is not None and _worker_stop.is_set():
        raise KeyboardInterrupt


def _pool_measure(table: Mapping[str, Any], overrides: Mapping[str, Any], folder: str,
                  campaign_name: str, key: str) -> float:
    """A pool worker's task: measure one variant, write each sweep it completed as a
    fragment for the output's rebuild; returns the seconds it took."""
    ts = time.perf_counter()
    _check_stop()
    for sweep in measure_variant(table, folder, progress=_check_stop, overrides=overrides):
        write_fragment(folder, sweep, campaign_name, key)
    return time.perf_counter() - ts


def _warm(todo: Sequence[Variant]) -> None:
    """Before forking: import and load what a worker's first sweep would (h5py, numba,
    the compiled loop kernels), about 0.4 s, so that the N workers do not each pay it. A
    throwaway instrument per distinct instrument table plays one short block of zeros."""
    import h5py  # noqa: F401  (the fragments)
    import numpy as np
    from sinelab.instruments import open_instrument

    from sinelab.sweep import measure, scheduler  # noqa: F401

    seen = set()
    for v in todo:
        key = repr(sorted(v.config.instrument.items()))
        if key in seen or not str(v.config.instrument.get("kind", "")).startswith("sim:"):
            continue
        seen.add(key)
        with open_instrument(v.config.instrument) as inst:
            inst.run({inst.outputs[0].name: np.zeros(16)})


class PoolExecutor:
    """``jobs`` local worker processes measure the variants, each taking the next one
    when free (simulated instruments only).

    The workers run a one-thread BLAS (numpy's multi-threaded BLAS in N processes on N
    cores spins for cores that are busy and made sweeps 2.5x slower). When this process
    runs a one-thread BLAS too (:func:`~sinelab.sweep.threads.blas_threads`, at call
    time) and no other thread, the ``jobs`` workers are forked from it, warm, and write
    each finished sweep as a fragment; this process only rebuilds the output (copying the
    fragments) and reports. When workers must be spawned instead (they take about a
    second to start, a whole simulated sweep), this process measures as one of the
    ``jobs``, between rebuilds, if its BLAS is one-thread (else its results could differ
    from the workers' in the last bits).
    """

    def __init__(self, jobs: int):
        if jobs < 1:
            raise ConfigError(f"jobs = {jobs!r}: must be an integer >= 1")
        self.jobs = int(jobs)

    def close(self) -> None:
        pass

    def measure(self, variants: Sequence[Variant], run: Run) -> None:
        import collections
        import concurrent.futures as cf
        import multiprocessing as mp
        import threading

        queue = collections.deque(variants)
        inflight: dict[Any, Variant] = {}
        # A forked worker starts in milliseconds, warm (modules imported, kernels loaded);
        # a spawned one imports scipy and loads the kernels again, about a second, a whole
        # short sweep. Fork only from a one-thread BLAS process (the workers inherit its
        # BLAS) that runs no other threads (a fork copies their locks in whatever state).
        single = blas_threads() == 1
        fork = (single and threading.active_count() == 1
                and "fork" in mp.get_all_start_methods())
        participate = single and not fork
        ctx = mp.get_context("fork" if fork else "spawn")
        drop = tuple(run.held_fds) if fork else ()
        if fork:
            _warm(variants)
        stop = ctx.Event()
        workers = (min(self.jobs - 1, len(variants) - 1) if participate
                   else min(self.jobs, len(variants)))
        folder = str(run.folder)

        def refill() -> None:
            # one variant queued behind each running one: a worker that finishes while
            # this process is busy rebuilding the output starts the next sweep at once
            while queue and len(inflight) < 2 * workers:
                v = queue.popleft()
                inflight[pool.submit(_pool_measure, v.table, dict(v.overrides), folder,
                                     run.campaign_name, v.key)] = v
                run.started(v)

        def harvest(timeout: float) -> None:
            if inflight:
                done, _ = cf.wait(inflight, timeout=timeout, return_when=cf.FIRST_COMPLETED)
                for fut in done:
                    v = inflight.pop(fut)
                    run.finished(v, fut.result())
            refill()

        # the workers (spawned ones read the thread-count variables) run one BLAS thread
        with one_blas_thread():
            pool = (cf.ProcessPoolExecutor(max_workers=workers, mp_context=ctx,
                                           initializer=_worker_init,
                                           initargs=(os.getpid(), stop, drop))
                    if workers > 0 else None)
            try:
                refill()
                while queue or inflight:
                    if queue and participate:   # this process measures the next variant
                        # no fragment: the rebuild, in this process too, writes it as fast
                        _measure_here(queue.popleft(), run, between=lambda: harvest(0))
                    else:
                        harvest(min(max(run.due_in(), 0.05), WAIT_S))
                    run.checkpoint()
            except BaseException:
                # Ctrl-C or a failed sweep: start nothing more; running sweeps stop at
                # their next point (partial), and the pool is waited for
                stop.set()
                for fut in inflight:
                    fut.cancel()
                raise
            finally:
                if pool is not None:
                    pool.shutdown(wait=True, cancel_futures=True)


# -- Dask -------------------------------------------------------------------------------

class DaskExecutor:
    """The variants measured on a Dask cluster: each worker returns its variant's points
    (:func:`~sinelab.sweep.campaign.journal.collect_variant`) and this process journals
    them; what a worker measures follows the same resume rule as a local run.

    Connects on construction (before anything is written, so a wrong address is a
    one-line error).
    """

    def __init__(self, scheduler: str):
        try:
            from distributed import Client
        except ImportError:
            raise ConfigError("executor = 'dask' needs the dask extra: pip install "
                              "'sinelab[dask]'") from None
        try:
            self.client = Client(scheduler, timeout="10s")
        except (OSError, TimeoutError, ValueError) as exc:
            first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            raise ConfigError(f"scheduler = {scheduler!r}: cannot connect to a Dask "
                              f"scheduler ({first})") from None

    def close(self) -> None:
        self.client.close()

    def measure(self, variants: Sequence[Variant], run: Run) -> None:
        from distributed import as_completed

        folder = JournalFolder(run.folder)
        futs = {}
        for v in variants:
            # what the journals hold decides what the worker measures (as measure_variant)
            full = {s: folder.state(s) for s in v.sweep_names()}
            end_full_sweeps(v.plans, full, folder.append)
            auto = {pl.name for pl in v.plans if pl.resolution.auto}
            states = {s: {"complete": st.complete, "points": st.n,
                          # an auto sweep resumes from its points (resumed_points)
                          **({"prior": st.points} if s in auto and not st.complete else {})}
                      for s, st in full.items() if st.begin is not None}
            futs[self.client.submit(collect_variant, v.table, states, dict(v.overrides),
                                    pure=False)] = \
                (v, time.perf_counter())
            run.started(v)
        try:
            done = as_completed(list(futs))
        except BaseException:
            self.client.cancel(list(futs))
            raise
        for fut in done:
            v, ts = futs[fut]
            try:
                result = fut.result()
            except BaseException:   # Ctrl-C or a failed sweep: the cluster stops the rest
                self.client.cancel(list(futs))
                raise
            journal_collected(folder, v, result)
            run.finished(v, time.perf_counter() - ts)
            run.checkpoint()


#: the executors by name (:func:`make_executor`)
EXECUTORS = ("serial", "pool", "dask")


def make_executor(name: str, *, jobs: int = 1, scheduler: str | None = None) -> Executor:
    """The executor ``name``: ``"serial"``, ``"pool"`` (``jobs`` processes) or ``"dask"``
    (connected to the scheduler at address ``scheduler``)."""
    if name == "serial":
        return SerialExecutor()
    if name == "pool":
        return PoolExecutor(jobs)
    if name == "dask":
        if not scheduler:
            raise ConfigError(f"scheduler = {scheduler!r}: executor 'dask' needs the address "
                              "of a running Dask scheduler")
        return DaskExecutor(scheduler)
    raise ConfigError(f"executor = {name!r}: must be one of {', '.join(EXECUTORS)}")
