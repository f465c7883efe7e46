"""The executors behind one interface, called from Python (as a notebook would): chosen by
name, bit-identical results, and a run pinned to one BLAS thread however it is called.

Truths: the thread count threadpoolctl reports for the loaded BLAS (inside and after a
run, in a fresh interpreter that set no thread-count variable), and the bytes of every
dataset of a serial run against a pool run of the same campaign.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import pytest

from sinelab.data.errors import ConfigError
from sinelab.sweep.campaign.executors import (DaskExecutor, PoolExecutor, SerialExecutor,
                                              make_executor)
from sinelab.sweep.campaign.run import run_campaign
from sinelab.sweep.campaign.spec import load_campaign
from sinelab.sweep.threads import BLAS_THREADS_ENV

from test_campaign import assert_identical, file_arrays, lti_campaign


def test_executors_are_chosen_by_name():
    assert isinstance(make_executor("serial"), SerialExecutor)
    pool = make_executor("pool", jobs=3)
    assert isinstance(pool, PoolExecutor) and pool.jobs == 3
    with pytest.raises(ConfigError, match=r"^executor = 'threads': must be one of serial, "
                                          r"pool, dask$"):
        make_executor("threads")
    with pytest.raises(ConfigError, match=r"^scheduler = None: executor 'dask' needs"):
        make_executor("dask")
    with pytest.raises(ConfigError, match=r"^jobs = 0: must be an integer >= 1$"):
        make_executor("pool", jobs=0)


def test_a_pool_run_from_python_equals_a_serial_one_bit_for_bit(tmp_path):
    camp = load_campaign(lti_campaign(tmp_path, {"a": 0.5, "b": 1.0, "c": 2.0}))
    events = []
    serial = run_campaign(camp, tmp_path / "serial.h5",
                          progress=lambda ev, info: events.append(ev))
    pool = run_campaign(camp, tmp_path / "pool.h5", jobs=2)
    assert serial.measured == pool.measured == 3 and serial.points == pool.points == 18
    assert events.count("sweep-start") == events.count("sweep-done") == 3
    assert events.count("point") == 18 and events[-1] == "saved"
    assert_identical(file_arrays(tmp_path / "pool.h5"), file_arrays(tmp_path / "serial.h5"))


def test_run_campaign_pins_one_blas_thread_even_from_a_notebook(tmp_path):
    """numpy imported first with the BLAS's own default thread count (no thread-count
    variable set), then run_campaign: one thread while it measures, the default after."""
    camp = lti_campaign(tmp_path, {"a": 1.0})
    code = textwrap.dedent(f"""
        import json
        import numpy as np
        from sinelab.sweep.threads import blas_threads
        from sinelab.sweep.campaign.run import run_campaign
        from sinelab.sweep.campaign.spec import load_campaign
        before = blas_threads()
        seen = set()
        run_campaign(load_campaign({str(camp)!r}), {str(tmp_path / "nb.h5")!r},
                     progress=lambda ev, info: seen.add(blas_threads()))
        print(json.dumps([before, sorted(seen), blas_threads()]))
    """)
    env = {k: v for k, v in os.environ.items() if k not in BLAS_THREADS_ENV}
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env=env, timeout=120)
    assert proc.returncode == 0, proc.stderr
    before, seen, after = json.loads(proc.stdout.strip().splitlines()[-1])
    assert seen == [1] and after == before
    if (os.cpu_count() or 1) > 1:
        assert int(before) > 1   # the pinning had something to do
