"""Parallel campaign executors: local worker processes (``--jobs N``) and a Dask cluster
(``--executor dask``). Both measure whole variants; results are the serial run's, bit for
bit (see :mod:`sinelab.sweep.campaign.run`)."""

from __future__ import annotations

import os
import time
from typing import Any, Mapping

from sinelab.data.errors import ConfigError

from sinelab.sweep.campaign.run import _BLAS_SINGLE, BLAS_THREADS_ENV, CHECKPOINT_S, Variant
from sinelab.sweep.campaign.journal import (
    JournalSink,
    _append_to,
    _end_full_sweeps,
    collect_variant,
    measure_variant,
    sweep_state,
)

_STOP = None   # in a pool worker: the parent's stop event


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
    global _STOP
    _STOP = stop
    signal.signal(signal.SIGINT, signal.SIG_IGN)

    def watch():
        while True:
            if os.getppid() != parent_pid:
                os._exit(1)
            time.sleep(0.1)

    threading.Thread(target=watch, daemon=True, name="sinelab-parent-watch").start()


def _warm(todo) -> None:
    """Before forking: import and load what a worker's first sweep would (h5py, numba,
    the compiled loop kernels), about 0.4 s, so that the N workers do not each pay it. A
    throwaway instrument per distinct instrument table plays one short block of zeros."""
    import h5py  # noqa: F401  (the fragments and journals)
    import numpy as np
    from sinelab.instruments import open_instrument

    from sinelab.sweep import measure, scheduler  # noqa: F401
    from sinelab.sweep.campaign.output import write_fragment  # noqa: F401

    seen = set()
    for v in todo:
        key = repr(sorted(v.config.instrument.items()))
        if key in seen or not str(v.config.instrument.get("kind", "")).startswith("sim:"):
            continue
        seen.add(key)
        with open_instrument(v.config.instrument) as inst:
            inst.run({inst.outputs[0].name: np.zeros(16)})


def _check_stop(*_) -> None:
    if _STOP is not None and _STOP.is_set():
        raise KeyboardInterrupt


def _pool_measure(table: Mapping[str, Any], folder: str, campaign_name: str) -> float:
    ts = time.perf_counter()
    _check_stop()
    measure_variant(table, folder, progress=_check_stop, campaign_name=campaign_name)
    return time.perf_counter() - ts


def _run_pool(todo, folder, jobs, progress, checkpoint, due_in, stats, campaign_name) -> None:
    """Worker processes measure the variants, each taking the next one when free.

    The workers run a one-thread BLAS (numpy's multi-threaded BLAS in N processes on N
    cores spins for cores that are busy and made sweeps 2.5x slower). When this process
    runs a one-thread BLAS too and no other thread, the ``jobs`` workers are forked from
    it, warm, and write each finished sweep as a fragment; this process only rebuilds the
    output (copying the fragments) and reports. When workers must be spawned instead
    (they take about a second to start, a whole simulated sweep), this process measures
    as one of the ``jobs``, between rebuilds."""
    import collections
    import concurrent.futures as cf
    import multiprocessing as mp

    queue = collections.deque(todo)
    inflight: dict[Any, Variant] = {}
    # A forked worker starts in milliseconds, warm (modules imported, kernels loaded); a
    # spawned one imports scipy and loads the kernels again, about a second, a whole short
    # sweep. Fork only from a one-thread BLAS process (the workers inherit its BLAS) that
    # runs no other threads (a fork copies their locks in whatever state they are).
    import threading

    from sinelab.sweep.campaign.run import HELD_LOCK_FDS

    fork = (_BLAS_SINGLE and threading.active_count() == 1
            and "fork" in mp.get_all_start_methods())
    participate = _BLAS_SINGLE and not fork
    ctx = mp.get_context("fork" if fork else "spawn")
    drop = tuple(HELD_LOCK_FDS) if fork else ()
    if fork:
        _warm(todo)
    stop = ctx.Event()
    workers = min(jobs - 1, len(todo) - 1) if participate else min(jobs, len(todo))
    saved_env = {k: os.environ.get(k) for k in BLAS_THREADS_ENV}
    for k in BLAS_THREADS_ENV:   # inherited by the workers spawned while the pool runs
        os.environ.setdefault(k, "1")
    pool = (cf.ProcessPoolExecutor(max_workers=workers, mp_context=ctx,
                                   initializer=_worker_init, initargs=(os.getpid(), stop, drop))
            if workers > 0 else None)

    def refill() -> None:
        # one variant queued behind each running one: a worker that finishes while this
        # process is busy rebuilding the output starts the next sweep at once
        while queue and len(inflight) < 2 * workers:
            v = queue.popleft()
            inflight[pool.submit(_pool_measure, v.table, str(folder), campaign_name)] = v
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
                # no fragment: the rebuild, in this process too, writes the sweep as fast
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
                if plan.name in result.get("floors", {}):
                    sink.noise_floor(plan, result["floors"][plan.name])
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
