"""The files a JACK server leaves on this machine, and cleaning up after killed runs.

jackd2 keeps its servers in one registry shared by the whole machine (8 slots), and a
killed server leaves sockets, semaphores, shared memory and its log behind. This module
claims server names with lock files (`claim_server_name`) and removes what stale servers
left (`remove_stale_servers`, `reset_registry_if_unused`, `_orphan_segments`). Part of
`jack_server`, which re-exports these names; see its docstring for the whole picture.
"""

from __future__ import annotations

import contextlib
import fcntl
import glob
import itertools
import os
import re
import signal
import tempfile
import time
from pathlib import Path

SHM_DIR = Path("/dev/shm")
SERVER_PREFIX = "sinelab-"
MAX_SERVERS = 8  # jackd2's registry has room for 8 servers
REGISTRY = SHM_DIR / "jack-shm-registry"


# --------------------------------------------------------------------------- files


def _uid() -> int:
    return os.getuid()  # what jackd2 puts in its file names


def server_files(name: str) -> list[Path]:
    """Return the files under /dev/shm that belong to the jackd2 server `name`.

    jackd2 (1.9.21) makes, for server NAME of user UID: the request socket
    ``jack_NAME_UID_0`` (and more ``jack_NAME_UID_*`` sockets), and one semaphore
    file ``jack_sem.UID_NAME_CLIENT`` per client (the server's own ``system`` and
    ``freewheel`` included); client semaphores are left behind when the server stops
    while clients are still open. Its shared-memory segments ``jack-UID-N`` and the
    registry ``jack-shm-registry`` are shared by all servers of the machine, so they
    are not listed here (see `JackServer.stop`).

    Parameters
    ----------
    name : str
        The server name.

    Returns
    -------
    list of pathlib.Path
        The files that exist now.
    """
    uid = _uid()
    patterns = [f"jack_{glob.escape(name)}_{uid}_*", f"jack_sem.{uid}_{glob.escape(name)}_*"]
    return sorted({p for pattern in patterns for p in SHM_DIR.glob(pattern)})


def _remove(paths: list[Path]) -> None:
    for path in paths:
        with contextlib.suppress(FileNotFoundError):
            path.unlink()


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _jackd_pids_by_server() -> dict[str, list[int]]:
    """Map the server name of every running jackd process of ours to its pids."""
    found: dict[str, list[int]] = {}
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            args = (proc / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        args = [a.decode(errors="replace") for a in args if a]
        if not args or not os.path.basename(args[0]).startswith("jackd"):
            continue
        for flag, value in itertools.pairwise(args):
            if flag in ("-n", "--name") and _SERVER_NAME.fullmatch(value):
                found.setdefault(value, []).append(int(proc.name))
    return found


_SERVER_NAME = re.compile(rf"{SERVER_PREFIX}[0-9]+")


def _lock_path(name: str) -> Path:
    return Path(tempfile.gettempdir()) / f"{name}-jack-{_uid()}.lock"


def _try_lock(name: str):
    """Return the open lock file of server name `name` if this process got its lock."""
    lock = _lock_path(name).open("a")
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        lock.close()
        return None
    return lock


def claim_server_name():
    """Claim the lowest free server name ``sinelab-K`` for this process.

    A name is taken while a process holds the exclusive lock on
    ``/tmp/sinelab-K-jack-UID.lock``; the kernel drops the lock when that process
    dies, however it dies. Names are reused on purpose: jackd2 gives every server a
    slot in the machine's shared registry (``/dev/shm/jack-shm-registry``, 8 slots)
    and frees it only on a clean exit, or when a server *of the same name* starts
    again. With a fresh name each run, 8 killed runs would fill the registry and every
    later jackd would fail with "Too many servers already active".

    Returns
    -------
    name : str
    lock : file
        Keep it open while the server runs; close it to release the name.
    """
    for k in range(MAX_SERVERS):
        name = f"{SERVER_PREFIX}{k}"
        lock = _try_lock(name)
        if lock is not None:
            return name, lock
    raise RuntimeError(f"all {MAX_SERVERS} JACK server names are in use")


def _clean_server(name: str, running: dict[str, list[int]]) -> None:
    """Kill the jackd of server `name` (whose name we hold) and remove its files."""
    for pid in running.get(name, []):
        _kill(pid)
    _remove(server_files(name))
    _remove([Path(tempfile.gettempdir()) / f"jackd-{name}.log"])


def remove_stale_servers() -> list[str]:
    """Stop and clean up the servers of earlier test runs whose process has gone.

    A server ``sinelab-K`` whose name no process holds (`claim_server_name`) is stale.
    Its jackd, if still running (its test process was killed where ``setpriv`` is
    missing), is killed with SIGKILL: once its clients have died, jackd cleans up
    nothing on SIGTERM anyway, and it may hang. Then its socket and semaphore files
    and the shared-memory segments it had mapped are removed, and so are jackd's log
    and the segments of any dead server (`_orphan_segments`).

    Returns
    -------
    list of str
        The names of the stale servers cleaned up.
    """
    uid = _uid()
    names = set()
    for pattern in (f"jack_{SERVER_PREFIX}*_{uid}_*", f"jack_sem.{uid}_{SERVER_PREFIX}*"):
        for path in SHM_DIR.glob(pattern):
            names.update(re.findall(rf"(?<=_)({SERVER_PREFIX}[0-9]+)(?=_)", path.name)[:1])
    for path in Path(tempfile.gettempdir()).glob(f"jackd-{SERVER_PREFIX}*.log"):
        names.add(path.name[len("jackd-"):-len(".log")])
    running = _jackd_pids_by_server()
    names = {n for n in names | set(running) if _SERVER_NAME.fullmatch(n)}
    stale = []
    for name in sorted(names):
        lock = _try_lock(name)
        if lock is None:
            continue  # a live process owns it
        with lock:
            _clean_server(name, running)
        stale.append(name)
    _remove(_orphan_segments())
    return stale


def _registry_in_use() -> bool:
    """True when some process has the shared JACK registry mapped."""
    for proc in Path("/proc").iterdir():
        if proc.name.isdigit():
            with contextlib.suppress(OSError):
                if str(REGISTRY) in (proc / "maps").read_text():
                    return True
    return False


def reset_registry_if_unused() -> bool:
    """Remove jackd2's shared registry if no process uses it; jackd makes a new one.

    The way out of "Too many servers already active" (all 8 registry slots held by
    servers that died, see `claim_server_name`), which no waiting cures.

    Returns
    -------
    bool
        True if it was removed.
    """
    if not REGISTRY.exists() or _registry_in_use():
        return False
    _remove([REGISTRY])
    _remove(_orphan_segments(min_age_s=0.0))
    return True


def _orphan_segments(min_age_s: float = 5.0) -> list[Path]:
    """Return the jack-UID-N segments that no process maps, older than `min_age_s`.

    A jackd that dies without cleaning up (SIGKILL, or SIGTERM after its clients
    died) leaves its segments (some 40 MB) in /dev/shm, and later servers do not
    remove them. Every live server and client keeps its segments mapped, so one that
    no process maps, and that no server is just creating, is garbage.
    """
    prefix = f"jack-{_uid()}-"
    candidates = {p for p in SHM_DIR.glob(f"{prefix}*") if p.name[len(prefix):].isdigit()}
    if not candidates:
        return []
    now = time.time()
    with contextlib.suppress(OSError):
        candidates = {p for p in candidates if now - p.stat().st_mtime > min_age_s}
    for proc in Path("/proc").iterdir():
        if not candidates:
            break
        if proc.name.isdigit():
            candidates -= _mapped_segments(int(proc.name))
    return sorted(candidates)


def _kill(pid: int, timeout: float = 5.0) -> None:
    """SIGKILL a jackd that is not our child; remove the segments it had mapped."""
    segments = _mapped_segments(pid)
    with contextlib.suppress(ProcessLookupError):
        os.kill(pid, signal.SIGKILL)
    deadline = time.monotonic() + timeout
    while _pid_alive(pid) and not _is_zombie(pid) and time.monotonic() < deadline:
        time.sleep(0.01)
    _remove(sorted(segments))


def _is_zombie(pid: int) -> bool:
    """True when `pid` has exited (all its threads) but is not reaped yet, or is gone."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return True
    return stat.rsplit(")", 1)[-1].split()[0] in ("Z", "X")


def _mapped_segments(pid: int) -> set[Path]:
    """Return the /dev/shm/jack-UID-N segments that process `pid` has mapped."""
    prefix = f"{SHM_DIR}/jack-{_uid()}-"
    try:
        maps = Path(f"/proc/{pid}/maps").read_text()
    except OSError:
        return set()
    return {Path(line.split()[-1]) for line in maps.splitlines()
            if line.split() and line.split()[-1].startswith(prefix)}


