"""A campaign journal of the previous release (format 1, pickled records, sinelab 0.1.x)
read and resumed by this one.

The fixture ``data/journal_format1/`` was written by sinelab 0.1.x itself (its README
says how): variant ``half`` complete, ``full`` cut after 3 of its 6 points with a torn
tail. Truths: the records as the old release wrote them (read back before anything
changes them, and compared bit for bit afterwards), and an uninterrupted campaign of the
same file measured afresh by this release (the engine is deterministic: a sweep measured
from its first point in one go is the same bit for bit, whichever release journaled it).
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from sinelab.data.errors import StoreError
from sinelab.data.journal import Journal, journal_format, read_journal, read_records, valid_length
from sinelab.sweep.campaign.journal import journal_dir
from sinelab.sweep.campaign.output import read_campaign_index, rebuild
from sinelab.sweep.campaign.run import run_campaign
from sinelab.sweep.campaign.spec import load_campaign

from test_campaign import file_arrays, per_point, rows_bytes

FIXTURE = Path(__file__).parent / "data" / "journal_format1"

#: a restarted sweep (ramp-in, 20 periods of fixed settling) of the first-order low-pass
#: (tau = 1.6 ms) agrees with an uninterrupted one to exp(-20 periods / tau) at the
#: restart's 158 Hz and above, far below this bound (the torn-record test's argument)
RESTART_RTOL = 4e-6


@pytest.fixture
def old(tmp_path) -> Path:
    """A copy of the fixture: the old release's campaign folder, its journal folder (kept
    as ``journal/``: git ignores ``*.h5.journal/``) beside ``old.h5`` again."""
    d = tmp_path / "old"
    d.mkdir()
    for name in ("camp.toml", "lowpass.toml"):
        shutil.copyfile(FIXTURE / name, d / name)
    shutil.copytree(FIXTURE / "journal", journal_dir(d / "old.h5"))
    return d


@pytest.fixture
def fresh(tmp_path) -> dict:
    """The same campaign measured by this release in one go."""
    d = tmp_path / "fresh"
    d.mkdir()
    for name in ("camp.toml", "lowpass.toml"):
        shutil.copyfile(FIXTURE / name, d / name)
    run_campaign(load_campaign(d / "camp.toml"), d / "new.h5")
    return file_arrays(d / "new.h5")


def test_the_old_journals_read_as_they_were_written(old):
    folder = journal_dir(old / "old.h5")
    assert journal_format(folder / "half.rec") == journal_format(folder / "full.rec") == 1
    half = read_records(folder / "half.rec")
    full = read_records(folder / "full.rec")
    assert [r["record"] for r in half] == ["begin", "floor"] + ["point"] * 6 + ["end"]
    assert [r["record"] for r in full] == ["begin", "floor"] + ["point"] * 3
    p = folder / "full.rec"
    assert valid_length(p) < p.stat().st_size   # the torn tail, ignored
    assert half[0]["layout"]["channels"] == [{"name": "x", "unit": "V"},
                                             {"name": "y", "unit": "V"}]
    pt = half[2]["point"]
    assert pt["frequency_hz"] == 10.0 and pt["amplitude"] == 0.5
    assert pt["phasor"]["y"].dtype == np.complex128 and pt["phasor"]["y"].shape == (3,)
    with pytest.raises(StoreError, match="format 1"):
        Journal(p)   # never appended to as it is


def test_a_rebuild_reads_the_old_journals_without_touching_them(old):
    out = old / "old.h5"
    before = {p.name: p.read_bytes() for p in journal_dir(out).glob("*.rec")}
    assert rebuild(load_campaign(old / "camp.toml"), out) == 9
    idx = read_campaign_index(out).set_index("sweep")
    assert dict(idx["status"]) == {"half": "complete", "full": "partial"}
    assert dict(idx["points"]) == {"half": 6, "full": 3}
    assert {p.name: p.read_bytes() for p in journal_dir(out).glob("*.rec")} == before


def test_a_campaign_of_the_previous_release_resumes(old, fresh):
    out = old / "old.h5"
    folder = journal_dir(out)
    before = {s: read_records(folder / f"{s}.rec") for s in ("half", "full")}
    stats = run_campaign(load_campaign(old / "camp.toml"), out, resume=True)
    assert (stats.measured, stats.skipped, stats.points) == (1, 1, 12)

    # the journal that was appended to is in format 2 now; its old records unchanged
    for s, recs in before.items():
        head, after = read_journal(folder / f"{s}.rec")
        if s == "half":   # complete: nothing appended, left as it was
            assert head["journal_format"] == 1
        else:
            assert head["journal_format"] == 2
            assert head["upgraded_from"] == {"journal_format": 1, "sinelab": "0.1.x"}
            assert [r["record"] for r in after[len(recs):]] == \
                ["floor"] + ["point"] * 3 + ["end"]
        assert_records_equal(after[:len(recs)], recs)

    got = file_arrays(out)
    idx = read_campaign_index(out)
    assert set(idx["status"]) == {"complete"} and list(idx["points"]) == [6, 6]
    assert sorted(got) == sorted(fresh) == ["full", "half"]
    # half: journaled whole by the old release, the same as measured now, bit for bit
    for path, a in fresh["half"]["arrays"].items():
        assert got["half"]["arrays"][path].tobytes() == a.tobytes(), path
    # full: its first 3 points likewise; the rest restarted
    for path, a in per_point(fresh["full"]["arrays"]).items():
        assert rows_bytes(got["full"]["arrays"][path], 3) == rows_bytes(a, 3), path
    np.testing.assert_allclose(got["full"]["arrays"]["responses/H/value"],
                               fresh["full"]["arrays"]["responses/H/value"],
                               rtol=RESTART_RTOL, atol=0)


def assert_records_equal(a: list, b: list) -> None:
    """Records equal value for value, arrays by dtype and bytes."""
    assert len(a) == len(b)

    def same(x, y, where):
        assert type(x) is type(y), where
        if isinstance(x, np.ndarray):
            assert x.dtype == y.dtype and x.tobytes() == y.tobytes(), where
        elif isinstance(x, dict):
            assert list(x) == list(y), where
            for k in x:
                same(x[k], y[k], f"{where}.{k}")
        elif isinstance(x, (list, tuple)):
            assert len(x) == len(y), where
            for k, (u, v) in enumerate(zip(x, y)):
                same(u, v, f"{where}[{k}]")
        elif isinstance(x, float) and np.isnan(x):
            assert np.isnan(y), where
        else:
            assert x == y, where

    for k, (x, y) in enumerate(zip(a, b)):
        same(x, y, f"record {k}")
