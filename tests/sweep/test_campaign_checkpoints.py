"""Campaign checkpoints: how often journals reach the disk and how often the rebuilt output
refreshes the sweeps still being measured.

Truths: the number of ``fsync`` calls the operating system is asked for (counted on the
real call), the records of a journal read back by an independent reader (and, after a
SIGKILL, by another process), and the journal's points against the rows of the rebuilt
HDF5 file read with plain h5py.
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import h5py
import pytest

from sinelab.data.journal import Journal, read_records
from sinelab.sweep.campaign.journal import journal_dir, measure_variant
from sinelab.sweep.campaign.output import read_campaign_index, rebuild
from sinelab.sweep.campaign.spec import load_campaign

import test_campaign as campaign_tests

# -- journal syncing -------------------------------------------------------------------


@pytest.fixture
def fsyncs(monkeypatch):
    """The file descriptors passed to os.fsync, in order (the real fsync still runs)."""
    calls: list[int] = []
    real = os.fsync

    def counting(fd):
        calls.append(fd)
        real(fd)

    monkeypatch.setattr(os, "fsync", counting)
    return calls


def test_every_append_is_synced_by_default(tmp_path, fsyncs):
    with Journal(tmp_path / "j.rec") as j:
        for k in range(25):
            j.append({"k": k})
        assert len(fsyncs) == 25
    assert len(fsyncs) == 25   # nothing left to sync at close
    assert [r["k"] for r in read_records(tmp_path / "j.rec")] == list(range(25))


def test_a_sync_interval_syncs_at_most_that_often_and_always_at_close(tmp_path, fsyncs):
    with Journal(tmp_path / "j.rec", sync_interval_s=3600.0) as j:
        for k in range(200):
            j.append({"k": k})
        assert fsyncs == []          # within the interval: in the OS's hands only
        j.fsync()
        assert len(fsyncs) == 1
        j.append({"k": 200})
        assert len(fsyncs) == 1
    assert len(fsyncs) == 2          # close syncs what is left
    assert [r["k"] for r in read_records(tmp_path / "j.rec")] == list(range(201))


def test_an_elapsed_interval_syncs_the_next_append(tmp_path, fsyncs, monkeypatch):
    import sinelab.data.journal as jmod

    now = [100.0]
    monkeypatch.setattr(jmod.time, "monotonic", lambda: now[0])
    with Journal(tmp_path / "j.rec", sync_interval_s=0.5) as j:
        j.append(1)
        now[0] += 0.4
        j.append(2)
        assert fsyncs == []
        now[0] += 0.2                # 0.6 s since the journal was opened
        j.append(3)
        assert len(fsyncs) == 1
        now[0] += 0.1
        j.append(4)
        assert len(fsyncs) == 1


def test_unsynced_appends_survive_a_sigkill(tmp_path):
    """A record is written to the operating system before append returns: killing the
    process before any fsync loses nothing."""
    path = tmp_path / "j.rec"
    code = textwrap.dedent(f"""
        import os, signal, sys
        from sinelab.data.journal import Journal
        j = Journal({str(path)!r}, sync_interval_s=3600.0)
        for k in range(50):
            j.append({{"k": k, "pad": "x" * 1000}})
        os.kill(os.getpid(), signal.SIGKILL)
    """)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == -9, proc.stderr
    assert [r["k"] for r in read_records(path)] == list(range(50))


@pytest.mark.parametrize("bad", [-1.0, float("nan")])
def test_a_bad_sync_interval_is_refused(tmp_path, bad):
    with pytest.raises(ValueError, match="sync_interval_s"):
        Journal(tmp_path / "j.rec", sync_interval_s=bad)


# -- refreshing running sweeps in the rebuilt output -----------------------------------

#: the campaign tests' linear sweep, 12 points instead of 6
LTI_SWEEP = campaign_tests.LTI_SWEEP.replace("points = 6\n", "points = 12\n")
assert "points = 12" in LTI_SWEEP


def measure_partly(campaign, folder: Path, name: str, stop_after: int | None) -> None:
    """Measure variant ``name`` into its journal, stopping (as Ctrl-C does) once the
    journal holds ``stop_after`` points; None: to the end."""
    v = next(v for v in campaign.variants if v.name == name)

    def progress(plan, point, *_):
        if stop_after is not None and point.index + 1 >= stop_after:
            raise KeyboardInterrupt

    with contextlib.suppress(KeyboardInterrupt):   # the stop: the sweep is left partial
        measure_variant(v.table, str(folder), progress=progress)


def file_points(path: Path) -> dict[str, tuple[str, list[float]]]:
    with h5py.File(path, "r") as f:
        return {n: (str(g.attrs["status"]), list(g["frequency_hz"][()]))
                for n, g in f.get("sweeps", {}).items()}


def journal_frequencies(folder: Path, sweep: str) -> list[float]:
    return [r["point"]["frequency_hz"] for r in read_records(folder / f"{sweep}.rec")
            if r["record"] == "point"]


def test_rebuild_without_refresh_keeps_running_sweeps_as_the_last_output_had_them(tmp_path):
    (tmp_path / "lowpass.toml").write_text(textwrap.dedent(LTI_SWEEP))
    (tmp_path / "c.toml").write_text('name = "c"\nbase = "lowpass.toml"\n[grid]\n'
                                     '"excitation.amplitude" = [0.5, 1.0, 2.0]\n')
    camp = load_campaign(tmp_path / "c.toml")
    a, b, c = (v.name for v in camp.variants)
    out = tmp_path / "c.h5"
    folder = journal_dir(out)
    folder.mkdir()

    measure_partly(camp, folder, a, 4)
    rebuild(camp, out)                             # a: 4 of 12, from its journal
    assert file_points(out)[a] == ("partial", journal_frequencies(folder, a))

    measure_partly(camp, folder, a, 9)             # a grows to 9 points
    measure_partly(camp, folder, b, 3)             # b starts: not in the last output
    measure_partly(camp, folder, c, None)          # c completes
    n = rebuild(camp, out, refresh_partial=False)
    pts = file_points(out)
    assert pts[a] == ("partial", journal_frequencies(folder, a)[:4])   # kept as it was
    assert b not in pts
    assert pts[c] == ("complete", journal_frequencies(folder, c))      # finished: saved
    idx = read_campaign_index(out).set_index("sweep")
    assert dict(idx["points"]) == {a: 4, b: 0, c: 12}   # what the file holds
    assert dict(idx["status"]) == {a: "partial", b: "partial", c: "complete"}
    assert n == 16

    n = rebuild(camp, out)                         # refreshed: every journaled point
    pts = file_points(out)
    assert pts[a] == ("partial", journal_frequencies(folder, a)) and len(pts[a][1]) == 9
    assert pts[b] == ("partial", journal_frequencies(folder, b)) and len(pts[b][1]) == 3
    assert n == 24
    assert dict(read_campaign_index(out).set_index("sweep")["points"]) == {a: 9, b: 3, c: 12}
