"""Campaigns: crash safety under real kills, Ctrl-C, refused files, resume rules, executors.

Truths: an uninterrupted run of the same campaign (the engine is deterministic, so a sweep
measured from its first point in one go is the same bit for bit whoever measures it), the
bytes already in a journal and the arrays already in the HDF5 file before a kill (they may
only grow, never change), the HDF5 file read with plain h5py, and the CLI contract (a
refused campaign is one line ``error: ...``, exit status 2, and nothing written).

The SIGKILL torture test is SLOW (about 30-40 s on a 2-core machine): it runs the campaign
in a subprocess and kills it 24 times at random moments (seeded), resuming in between.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from sinelab.data.journal import read_records, valid_length
from sinelab.data.store import Store
from sinelab.data.frf import point_from_dict
from sinelab.sweep.campaign.journal import journal_dir
from sinelab.sweep.campaign.output import read_campaign_index
from sinelab.sweep.campaign.spec import load_campaign
from sinelab.sweep.cli.app import main

# --------------------------------------------------------------------------------------
# configs
# --------------------------------------------------------------------------------------

#: a short, noise-free sweep of the simulated drive; integration.min_s makes each point
#: about 30 ms of compute so that a kill can land anywhere in a run of a few seconds
DRIVE_SWEEP = """
name = "drive"
[instrument]
kind = "sim:cd-drive"
alpha = 10.0
delta = 2e-8
[excitation]
channel = "i"
amplitude = 0.003
[frequencies]
start_hz = 20.0
stop_hz = 2000.0
points = 20
[settling]
mode = "adaptive"
periods = 10
tolerance = 1e-4
max_s = 2.0
[integration]
periods = 20
min_s = 5.0
harmonics = 2
[responses]
PS = "e/i"
S = "u/i"
"""

#: the two linear limits and the nonlinear drive at two levels
DRIVE_CAMPAIGN = """
name = "torture"
base = "drive.toml"
[[variant]]
name = "low"
"instrument.alpha" = 0.0
[[variant]]
name = "high"
"instrument.delta" = 0.0
[[variant]]
name = "nom3"
[[variant]]
name = "nom1"
"excitation.amplitude" = 0.001
"""

SETTLING_TOLERANCE = 1e-4
#: a sweep restarted mid-way (ramp-in, fresh settling) agrees with an uninterrupted one
#: to the settling tolerance; this bound leaves a factor 10 for the transient estimate
RESTART_RTOL = 1e-3

#: a fast linear sweep for the CLI tests (sim:lti first-order low-pass, 6 points)
LTI_SWEEP = """
name = "lowpass"
[instrument]
kind = "sim:lti"
sample_rate_hz = 8000.0
numerator = [628.3185307179587]
denominator = [1.0, 628.3185307179587]
[excitation]
channel = "x"
amplitude = 1.0
[frequencies]
start_hz = 10.0
stop_hz = 1000.0
points = 6
[settling]
mode = "fixed"
periods = 20
[integration]
periods = 10
harmonics = 2
[responses]
H = "y/x"
"""


def lti_campaign(folder: Path, variants: dict[str, float]) -> Path:
    write(folder, "lowpass.toml", LTI_SWEEP)
    body = "".join(f'[[variant]]\nname = "{n}"\n"excitation.amplitude" = {a}\n'
                   for n, a in variants.items())
    return write(folder, "camp.toml", f'name = "levels"\nbase = "lowpass.toml"\n{body}')


def write(folder: Path, name: str, text: str) -> Path:
    p = folder / name
    p.write_text(textwrap.dedent(text))
    return p


def drive_campaign(folder: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    write(folder, "drive.toml", DRIVE_SWEEP)
    return write(folder, "camp.toml", DRIVE_CAMPAIGN)


def cli(*args) -> list[str]:
    """The ``sweep`` command in a fresh interpreter."""
    return [sys.executable, "-m", "sinelab.sweep.cli.app", *map(str, args)]


def run_cli(*args, timeout: float = 120.0) -> subprocess.CompletedProcess:
    return subprocess.run(cli(*args), capture_output=True, text=True, timeout=timeout)


# --------------------------------------------------------------------------------------
# reading what a campaign left behind
# --------------------------------------------------------------------------------------

def file_arrays(path: Path) -> dict[str, dict]:
    """Every dataset of every sweep, with status and points, read with plain h5py; the
    file must also open and read with sinelab's Store."""
    out = {}
    with h5py.File(path, "r") as f:
        for name, g in f["sweeps"].items():
            arrays = {}

            def keep(p, obj):
                if isinstance(obj, h5py.Dataset):
                    v = obj[()]
                    # strings (diagnostics/reason) as fixed-width bytes, compared by value
                    arrays[p] = v.astype("S16") if v.dtype.kind == "O" else v

            g.visititems(keep)
            out[name] = {"n": int(g.attrs["points_written"]), "status": str(g.attrs["status"]),
                         "arrays": arrays}
    with Store(path, "r") as s:
        assert [d.name for d in s.read_all()] == list(s.names())
    return out


def rows_bytes(a: np.ndarray, k: int) -> bytes:
    return np.ascontiguousarray(a[:k]).tobytes()


def per_point(arrays: dict) -> dict:
    """The per-point datasets (the noise floor is the run's: a resumed sweep has its own)."""
    return {p: a for p, a in arrays.items() if not p.startswith("noise_floor/")}


def journal_bytes(folder: Path) -> dict[str, bytes]:
    """Each journal's intact records, as bytes."""
    if not folder.is_dir():
        return {}
    return {p.name: p.read_bytes()[:valid_length(p)] for p in sorted(folder.glob("*.rec"))}


def journal_points(folder: Path) -> dict[str, list]:
    return {p.stem: [point_from_dict(r["point"]) for r in read_records(p)
                     if r["record"] == "point"]
            for p in sorted(folder.glob("*.rec"))}


def assert_prefix_kept(before: dict, after: dict) -> None:
    """Every sweep of ``before`` is in ``after`` and its rows are unchanged, bit for bit."""
    for name, old in before.items():
        assert name in after, f"sweep {name} vanished from the file"
        new = after[name]
        assert new["n"] >= old["n"], (name, old["n"], new["n"])
        if old["status"] == "complete":
            assert new["status"] == "complete", name
        for path, a in per_point(old["arrays"]).items():
            assert rows_bytes(new["arrays"][path], old["n"]) == rows_bytes(a, old["n"]), \
                f"{name}/{path}: rows measured before the kill changed"


def assert_file_matches_journals(path: Path, folder: Path, *, everything: bool = False) -> None:
    """The file's rows are the first journaled points (the rebuild is faithful); with
    ``everything``, all of them (after a run that ended normally)."""
    arrays = file_arrays(path)
    for name, pts in journal_points(folder).items():
        if name not in arrays:   # measured after the last rebuild
            assert not (everything and pts), name
            continue
        a = arrays[name]["arrays"]
        n = arrays[name]["n"]
        assert n == len(pts) if everything else n <= len(pts), (name, n, len(pts))
        for k, p in enumerate(pts[:n]):
            assert a["frequency_hz"][k] == p.frequency_hz
            for r, v in p.response.items():
                assert a[f"responses/{r}/value"][k] == v, (name, k, r)
            for c, z in p.phasor.items():
                assert rows_bytes(a[f"channels/{c}/phasor"][k:k + 1], 1) == \
                    np.ascontiguousarray(z).tobytes()


def children_of(pid: int) -> list[int]:
    kids = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                stat = Path(f"/proc/{d}/stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                kids.append(int(d))
    return kids


def alive(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def wait_gone(pids, timeout_s: float = 5.0) -> list[int]:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        left = [p for p in pids if alive(p)]
        if not left:
            return []
        time.sleep(0.02)
    return [p for p in pids if alive(p)]


def temporaries(out: Path) -> list[str]:
    return sorted(p.name for p in out.parent.glob(f".{out.name}.*.tmp"))


# --------------------------------------------------------------------------------------
# the uninterrupted reference (module scope: the torture, jobs and Dask tests share it)
# --------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    folder = tmp_path_factory.mktemp("reference")
    # warm the compiled kernels' cache first, with 2 points per sweep: on a fresh clone
    # the first run also compiles them, which would inflate the campaign time that the
    # torture's kill windows are drawn from (and the campaign would finish within the
    # first few kills)
    warm = folder / "warm"
    warm.mkdir()
    write(warm, "drive.toml", DRIVE_SWEEP.replace("points = 20", "points = 2"))
    proc = run_cli("campaign", write(warm, "camp.toml", DRIVE_CAMPAIGN), "-o",
                   warm / "warm.h5", "-q")
    assert proc.returncode == 0, proc.stderr
    camp = drive_campaign(folder)
    out = folder / "ref.h5"
    t0 = time.perf_counter()
    proc = run_cli("campaign", camp, "-o", out, "-q")
    wall = time.perf_counter() - t0
    assert proc.returncode == 0, proc.stderr
    m = re.search(r"points, ([0-9.]+) s", proc.stdout)
    return {"camp": camp, "out": out, "arrays": file_arrays(out), "process_s": wall,
            "campaign_s": float(m.group(1))}


def assert_identical(a: dict, b: dict) -> None:
    assert sorted(a) == sorted(b)
    for name in a:
        assert a[name]["n"] == b[name]["n"] and a[name]["status"] == b[name]["status"]
        assert sorted(a[name]["arrays"]) == sorted(b[name]["arrays"])
        for path, x in a[name]["arrays"].items():
            assert x.dtype == b[name]["arrays"][path].dtype
            assert x.tobytes() == b[name]["arrays"][path].tobytes(), f"{name}/{path}"


# --------------------------------------------------------------------------------------
# (a) SIGKILL at random moments
# --------------------------------------------------------------------------------------

N_KILLS = 24
#: of which at least this many while measuring
MIN_MEASURE_KILLS = 8


def test_sigkill_torture_resumes_exactly_slow(reference, tmp_path):
    """SLOW. Kill the campaign (SIGKILL, no chance to clean up) 24 times at random moments
    and resume it each time: while starting up, while measuring (in a journal append or
    between), and while the output is being rebuilt; some runs with --jobs 2, whose
    workers must not outlive their campaign. After every kill the file opens (it is absent
    only before the first rebuild ever), and nothing that was in the file or in a journal
    changes afterwards; the finished campaign equals the uninterrupted one, bit for bit
    for sweeps that never restarted mid-way, within the settling tolerance for those
    that did."""
    rng = np.random.default_rng(20060301)
    camp = drive_campaign(tmp_path)
    out = tmp_path / "camp.h5"
    folder = journal_dir(out)
    planned = {s: 20 for v in load_campaign(camp).variants for s in v.sweep_names()}
    # measuring kills land at up to 10 % of a whole run after the first new record
    measure_window_s = 0.1 * reference["campaign_s"]

    prev_file: dict = {}
    prev_journal: dict[str, bytes] = {}
    restarted_at: dict[str, int] = {}
    stats = {"kills": 0, "startup": 0, "measure": 0, "rebuild": 0, "jobs2": 0,
             "in_rebuild_write": 0, "torn_journal": 0, "no_file": 0, "finished_early": 0}
    ever_file = False

    def journal_size() -> int:
        return sum(p.stat().st_size for p in folder.glob("*.rec")) if folder.is_dir() else 0

    while stats["kills"] < N_KILLS:
        jobs = 2 if rng.random() < 0.3 else 1
        # measuring kills first: once a run has finished the campaign, nothing is left
        # to measure, and only start-up and rebuild kills can land
        weights = [0.1, 0.8, 0.1] if stats["measure"] < MIN_MEASURE_KILLS else [0.15, 0.6, 0.25]
        mode = rng.choice(["startup", "measure", "rebuild"], p=weights)
        args = ["campaign", camp, "-o", out, "-q", "--jobs", jobs]
        if folder.exists():
            args.append("--resume")
        size0 = journal_size()
        proc = subprocess.Popen(cli(*args), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        t0 = time.monotonic()
        fired = False
        if mode == "startup":
            time.sleep(rng.uniform(0.0, 1.2))
            fired = proc.poll() is None
        else:
            seen = set(temporaries(out))
            delay = rng.uniform(0.0, measure_window_s) if mode == "measure" else \
                rng.uniform(0.0, 0.01)
            while proc.poll() is None and time.monotonic() - t0 < 60:
                if mode == "measure":   # the first record this run journals
                    grown = journal_size() > size0
                else:   # a rebuild's temporary file
                    grown = bool(set(temporaries(out)) - seen)
                if grown:
                    time.sleep(delay)
                    fired = proc.poll() is None
                    break
                time.sleep(0.001)
        kids = children_of(proc.pid) if fired else []
        if fired:
            proc.kill()
        _, err = proc.communicate(timeout=60)
        if fired and proc.returncode == 0:
            # it exited between the poll and the kill: it finished before the kill
            fired = False
        if not fired:
            # it finished before the kill: fine, the next run resumes a complete campaign
            assert proc.returncode == 0, err.decode()
            stats["finished_early"] += 1
        else:
            assert proc.returncode == -signal.SIGKILL
            stats["kills"] += 1
            stats[str(mode)] += 1
            stats["jobs2"] += jobs == 2
        assert wait_gone(kids) == [], "worker processes outlived their killed campaign"

        # what the kill left: a torn journal tail, a half-written rebuild
        stats["in_rebuild_write"] += bool(temporaries(out))
        stats["torn_journal"] += any(p.stat().st_size != valid_length(p)
                                     for p in folder.glob("*.rec")) if folder.is_dir() else 0
        if out.exists():
            now_file = file_arrays(out)
            read_campaign_index(out)
            ever_file = True
        else:
            assert not ever_file, "the output vanished after a kill"
            stats["no_file"] += 1
            now_file = {}
        now_journal = journal_bytes(folder)
        # nothing measured before this run changed: file rows, journal records
        assert_prefix_kept(prev_file, now_file)
        for name, b in prev_journal.items():
            assert now_journal[name][:len(b)] == b, f"journal {name}: records changed"
        if out.exists():
            assert_file_matches_journals(out, folder)
        for name, pts in journal_points(folder).items() if folder.is_dir() else ():
            complete = any(r["record"] == "end" for r in read_records(folder / f"{name}.rec"))
            if 0 < len(pts) < planned[name] and not complete:
                restarted_at[name] = min(restarted_at.get(name, len(pts)), len(pts))
        prev_file, prev_journal = now_file, now_journal

    proc = run_cli("campaign", camp, "-o", out, "-q", "--resume")
    assert proc.returncode == 0, proc.stderr
    final = file_arrays(out)
    assert_prefix_kept(prev_file, final)
    assert_file_matches_journals(out, folder, everything=True)
    assert temporaries(out) == [], "a kill's temporary rebuild file was left behind"
    idx = read_campaign_index(out)
    assert set(idx["status"]) == {"complete"} and list(idx["points"]) == [20] * 4

    ref = reference["arrays"]
    assert sorted(final) == sorted(ref)
    max_rel = 0.0
    for name, r in ref.items():
        got = final[name]
        assert got["n"] == r["n"] == 20 and got["status"] == "complete"
        k = restarted_at.get(name, r["n"])
        for path, a in r["arrays"].items():
            # points before the first restart: measured in one go from the first point
            assert rows_bytes(got["arrays"][path], k) == rows_bytes(a, k), (name, path, k)
        for path in ("frequency_hz", "amplitude"):
            assert got["arrays"][path].tobytes() == r["arrays"][path].tobytes()
        for resp in ("PS", "S"):
            x = got["arrays"][f"responses/{resp}/value"][k:]
            y = r["arrays"][f"responses/{resp}/value"][k:]
            if x.size:
                rel = np.max(np.abs(x - y) / np.abs(y))
                max_rel = max(max_rel, rel)
                assert rel <= RESTART_RTOL, (name, resp, rel)
    print(f"\ntorture: {stats}; sweeps restarted mid-way at point {restarted_at}; "
          f"largest relative deviation of a restarted sweep's responses {max_rel:.3g} "
          f"(settling tolerance {SETTLING_TOLERANCE:g}, bound {RESTART_RTOL:g})")
    assert stats["kills"] == N_KILLS and stats["measure"] >= MIN_MEASURE_KILLS, stats
    assert stats["rebuild"] >= 2   # kills aimed at a rebuild in flight
    assert stats["in_rebuild_write"] >= 1   # ... and at least one did cut one short


def record_offsets(data: bytes) -> list[int]:
    """Start of each record of a journal (format: 8-byte length, 4-byte crc32, payload)."""
    import struct

    offsets, pos = [], 0
    while pos + 12 <= len(data):
        n, _ = struct.unpack_from("<QI", data, pos)
        offsets.append(pos)
        pos += 12 + n
    assert pos == len(data)
    return offsets


@pytest.mark.parametrize("where", ["format header", "begin header", "begin payload",
                                   "empty file", "floor record", "point header",
                                   "point payload", "end record"])
def test_a_torn_journal_record_is_cut_and_remeasured(tmp_path, where):
    """What a kill in the middle of a journal append leaves (a record cut anywhere), made
    exactly: the torn record is dropped, its sweep resumes there (from scratch if the cut
    is in the journal's format header or the begin record, which are written again, or in
    the noise floor's) and nothing before it changes."""
    runner = CliRunner()
    camp = lti_campaign(tmp_path, {"full": 1.0})
    out = tmp_path / "levels.h5"
    assert runner.invoke(main, ["campaign", str(camp), "-o", str(out), "-q"]).exit_code == 0
    whole = file_arrays(out)["full"]
    rec = journal_dir(out) / "full.rec"
    data = rec.read_bytes()
    offs = record_offsets(data)   # format header, begin, noise floor, 6 points, end
    assert len(offs) == 10
    cut = {"format header": 5, "begin header": offs[1] + 5, "begin payload": offs[2] - 7,
           "empty file": 0, "floor record": offs[3] - 5, "point header": offs[6] + 3,
           "point payload": offs[7] - 1, "end record": offs[9] + 20}[where]
    kept = sum(1 for o in offs[3:9] if o + 12 <= cut and
               (offs[offs.index(o) + 1] <= cut))   # whole point records before the cut
    rec.write_bytes(data[:cut])
    out.unlink()
    r = runner.invoke(main, ["campaign", str(camp), "-o", str(out), "-q", "--resume"])
    assert r.exit_code == 0, r.output
    assert r.stdout.startswith("wrote campaign levels")
    got = file_arrays(out)["full"]
    assert got["status"] == "complete" and got["n"] == 6
    assert len(journal_points(journal_dir(out))["full"]) == 6
    for path, a in per_point(whole["arrays"]).items():
        assert rows_bytes(got["arrays"][path], kept) == rows_bytes(a, kept), (path, kept)
    # the rest restarted with a ramp-in and fixed settling of 20 periods: of a first-order
    # low-pass (tau = 1.6 ms) whose state differs at the restart, at most exp(-20 periods /
    # tau) = exp(-12.5) = 4e-6 is left at the highest frequency (1 kHz); measured 9e-8
    np.testing.assert_allclose(got["arrays"]["responses/H/value"],
                               whole["arrays"]["responses/H/value"], rtol=4e-6, atol=0)
    with h5py.File(out, "r") as f:
        assert f["sweeps/full"].attrs["variant"] == "full"   # the begin record's attributes


# --------------------------------------------------------------------------------------
# (b) Ctrl-C
# --------------------------------------------------------------------------------------

def wait_for_points(folder: Path, proc, n_points: int = 1, timeout_s: float = 60.0) -> None:
    """Until the journals hold ``n_points`` points (of all sweeps together)."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s and proc.poll() is None:
        if folder.is_dir() and sum(map(len, journal_points(folder).values())) >= n_points:
            return
        time.sleep(0.005)
    raise AssertionError("the campaign did not measure that far")


def statuses(path: Path) -> dict[str, str]:
    with h5py.File(path, "r") as f:
        return {n: str(g.attrs["status"]) for n, g in f["sweeps"].items()}


def test_sigint_stops_cleanly_marks_partial_and_resumes(reference, tmp_path):
    camp = drive_campaign(tmp_path)
    out = tmp_path / "camp.h5"
    proc = subprocess.Popen(cli("campaign", camp, "-o", out), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    wait_for_points(journal_dir(out), proc, n_points=28)   # well into the second variant
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=30)
    assert proc.returncode == 130, stderr
    assert "interrupted: every finished point is kept" in stderr
    assert "Traceback" not in stderr and stdout == ""
    st = statuses(out)
    assert list(st.values()).count("partial") == 1, st
    partial = next(n for n, s in st.items() if s == "partial")
    with h5py.File(out, "r") as f:
        n = int(f["sweeps"][partial].attrs["points_written"])
    assert 0 < n < 20
    idx = read_campaign_index(out).set_index("sweep")
    assert idx.loc[partial, "status"] == "partial" and idx.loc[partial, "points"] == n
    saved = int(re.search(r"\((\d+) in ", stderr).group(1))
    assert saved == idx["points"].sum()   # the message counts what the file holds
    assert temporaries(out) == []
    before = file_arrays(out)

    proc = run_cli("campaign", camp, "-o", out, "-q", "--resume")
    assert proc.returncode == 0, proc.stderr
    assert set(statuses(out).values()) == {"complete"}
    after = file_arrays(out)
    assert_prefix_kept(before, after)
    for name, r in reference["arrays"].items():
        if name != partial and name in before and before[name]["status"] == "complete":
            assert_identical({name: after[name]}, {name: r})


def test_sigint_to_the_process_group_with_jobs_2(tmp_path):
    """Ctrl-C on a terminal reaches the workers too: they leave it to the campaign, which
    stops them at their next point; no worker survives; --resume completes the campaign."""
    camp = drive_campaign(tmp_path)
    out = tmp_path / "camp.h5"
    proc = subprocess.Popen(cli("campaign", camp, "-o", out, "-q", "--jobs", "2"),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    wait_for_points(journal_dir(out), proc, n_points=30)
    kids = children_of(proc.pid)
    t0 = time.monotonic()
    os.killpg(proc.pid, signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=30)
    assert proc.returncode == 130, stderr
    assert time.monotonic() - t0 < 5.0
    assert "Traceback" not in stderr, stderr
    assert wait_gone(kids) == []
    st = statuses(out)
    assert 1 <= list(st.values()).count("partial") <= 2, st
    assert run_cli("campaign", camp, "-o", out, "-q", "--resume").returncode == 0
    assert set(statuses(out).values()) == {"complete"} and len(statuses(out)) == 4


def test_a_second_run_on_the_same_output_is_refused_while_one_runs(reference, tmp_path):
    camp = drive_campaign(tmp_path)
    out = tmp_path / "camp.h5"
    proc = subprocess.Popen(cli("campaign", camp, "-o", out, "-q"), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        wait_for_points(journal_dir(out), proc)
        second = run_cli("campaign", camp, "-o", out, "-q", "--resume")
        assert second.returncode == 2
        assert second.stderr.startswith("error: ") and "another campaign run" in second.stderr
    finally:
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=30)


# --------------------------------------------------------------------------------------
# (e) the index and `sweep show`
# --------------------------------------------------------------------------------------

# --------------------------------------------------------------------------------------
# (f) and (g): the executors give the same sweeps, bit for bit
# --------------------------------------------------------------------------------------

def test_jobs_2_is_bit_identical_to_jobs_1(reference, tmp_path):
    camp = drive_campaign(tmp_path)
    out = tmp_path / "jobs2.h5"
    proc = run_cli("campaign", camp, "-o", out, "-q", "--jobs", "2")
    assert proc.returncode == 0, proc.stderr
    assert "4 variants measured" in proc.stdout
    assert_identical(file_arrays(out), reference["arrays"])


@pytest.fixture
def dask_cluster():
    import distributed

    cluster = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                       dashboard_address=":0")  # any free port (None means 8787)
    try:
        yield cluster
    finally:
        cluster.close()


def test_dask_executor_is_bit_identical_and_resumes_like_local(reference, dask_cluster,
                                                               tmp_path):
    camp = drive_campaign(tmp_path)
    addr = dask_cluster.scheduler_address
    out = tmp_path / "dask.h5"
    proc = run_cli("campaign", camp, "-o", out, "-q", "--executor", "dask", "--scheduler", addr)
    assert proc.returncode == 0, proc.stderr
    assert_identical(file_arrays(out), reference["arrays"])

    # a campaign interrupted mid-sweep resumes on Dask exactly as it does locally
    part = tmp_path / "part"
    part.mkdir()
    camp = drive_campaign(part)
    cut = part / "cut.h5"
    p = subprocess.Popen(cli("campaign", camp, "-o", cut, "-q"), stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    wait_for_points(journal_dir(cut), p, n_points=28)
    p.send_signal(signal.SIGINT)
    assert p.communicate(timeout=30) and p.returncode == 130
    assert "partial" in statuses(cut).values()
    copies = {}
    for kind in ("local", "dask"):
        d = tmp_path / kind
        d.mkdir()
        (d / "drive.toml").write_text((part / "drive.toml").read_text())
        (d / "camp.toml").write_text((part / "camp.toml").read_text())
        (d / "cut.h5").write_bytes(cut.read_bytes())
        jd = journal_dir(d / "cut.h5")
        jd.mkdir()
        for f in journal_dir(cut).iterdir():
            (jd / f.name).write_bytes(f.read_bytes())
        extra = ["--executor", "dask", "--scheduler", addr] if kind == "dask" else []
        proc = run_cli("campaign", d / "camp.toml", "-o", d / "cut.h5", "-q", "--resume", *extra)
        assert proc.returncode == 0, proc.stderr
        copies[kind] = file_arrays(d / "cut.h5")
    assert_identical(copies["dask"], copies["local"])
    assert_prefix_kept(file_arrays(cut), copies["dask"])
