"""One BLAS thread for the measurements that must agree bit for bit.

The thread count of numpy's BLAS changes the last bit of a demodulated result (a matrix
product is summed in another order). Pool and Dask workers run one thread each, so a
campaign is bit-identical across executors only when every process that measures runs one
thread too; and N worker processes on N cores must not each start N BLAS threads.

:func:`one_blas_thread` pins this process through ``threadpoolctl`` (it works after numpy
is imported, so ``run_campaign`` from a notebook is pinned as ``sweep campaign`` is) and
sets the thread-count variables of :data:`BLAS_THREADS_ENV` for the processes started
meanwhile (a spawned worker reads them when it imports numpy). Both are restored after.
"""

from __future__ import annotations

import contextlib
import os
from typing import Iterator

#: thread-count variables of the BLAS libraries numpy may use (read by a new process when
#: it imports numpy)
BLAS_THREADS_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def blas_threads() -> int:
    """The most threads any BLAS loaded in this process uses now (1 when none is)."""
    from threadpoolctl import threadpool_info

    counts = [p["num_threads"] for p in threadpool_info() if p.get("user_api") == "blas"]
    return max(counts, default=1)


@contextlib.contextmanager
def one_blas_thread() -> Iterator[None]:
    """This process's BLAS limited to one thread, and :data:`BLAS_THREADS_ENV` set to 1
    (where not set) for processes started inside the block; both restored after."""
    from threadpoolctl import threadpool_limits

    saved = {k: os.environ.get(k) for k in BLAS_THREADS_ENV}
    for k in BLAS_THREADS_ENV:
        os.environ.setdefault(k, "1")
    try:
        with threadpool_limits(limits=1, user_api="blas"):
            yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def one_thread_env(base: dict[str, str] | None = None) -> dict[str, str]:
    """An environment for a child process with one BLAS thread (``base``: os.environ)."""
    env = dict(os.environ if base is None else base)
    env.update({k: "1" for k in BLAS_THREADS_ENV})
    return env
