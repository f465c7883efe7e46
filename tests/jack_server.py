"""A JACK audio server with the dummy driver, for testing sound-card code without hardware.

CI machines have no sound card, so the tests run the sound-card instrument against
JACK: ``jackd`` with the dummy driver clocks the audio graph, a device under test (a
JACK client in this process, `dut_client.DutClient`) filters what it is sent, and
PortAudio's JACK host API lists that client as a duplex device, which `sounddevice`
opens like any sound card. Debian's ``jackd2`` and ``libportaudio2`` are installed
through `system_packages.ensure_debian_packages` the first time they are needed.

Order matters, and this module keeps it:

* PortAudio's JACK host API opens its own JACK client on the *default* server, whose
  name libjack reads from ``JACK_DEFAULT_SERVER`` each time a client opens; and it
  lists JACK clients as devices only when PortAudio initialises. So the server starts
  and ``JACK_DEFAULT_SERVER`` is set first, the DUT client is activated next, and
  only then is PortAudio (re)initialised (`reinit_portaudio`).
* PortAudio must be terminated *before* jackd stops: PortAudio's JACK host API
  asserts that closing its client succeeds, so terminating it (at the latest in
  sounddevice's exit handler) after the server has gone aborts the interpreter with
  exit status 134. `JackServer.stop` therefore terminates PortAudio and closes the
  JACK clients it knows of before it sends SIGTERM to jackd.

* Server names are claimed, not made up: ``sinelab-K`` with the lowest K whose lock
  file no live process holds (`claim_server_name`). jackd2 keeps each server in one
  of 8 slots of a registry shared by the whole machine and frees the slot only on a
  clean exit or when a server of the same name starts; unique names per run would
  fill the registry after 8 killed runs. jackd is started through ``setpriv
  --pdeathsig KILL``, so it dies with its test process; what it leaves (sockets,
  semaphores, shared memory, its log) is removed by the next run
  (`remove_stale_servers`).

Fixtures (made available to every test module by ``tests/conftest.py``):

``jack`` (session scope)
    The running `JackServer`: ``jack.name``, ``jack.rate``, ``jack.period``,
    ``jack.set_freewheel(on)``, ``jack.freewheel()``.
``dut_client`` (module scope)
    Starts the DUT client ("dut") on the server, then re-initialises PortAudio, so
    that the PortAudio device ``DUT_DEVICE`` ("dut", JACK host API, 2 in, 2 out) is
    there; closes the client at the end of the module.
``dut`` (function scope)
    The module's `DutClient`, put back to its default filter, gain, clipping and
    delay, with its filter state and delay line zeroed, before each test; freewheel
    mode is off after each test.

No stream may be open when PortAudio is re-initialised or terminated, that is when a
module's ``dut_client`` starts and when the session ends.
"""

from __future__ import annotations

import atexit
import contextlib
import ctypes.util
import fcntl
import glob
import itertools
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Self

import numpy as np
import pytest
from system_packages import ensure_debian_packages

SHM_DIR = Path("/dev/shm")
SERVER_PREFIX = "sinelab-"
DUT_DEVICE = "dut"
JACK_HOSTAPI = "JACK Audio Connection Kit"
DEFAULT_RATE = 48000
DEFAULT_PERIOD = 256
PORT_MAX = 64  # jackd's --port-max: sizes its shared memory (the default 2048 takes ~100 MB)
MAX_SERVERS = 8  # jackd2's registry has room for 8 servers
REGISTRY = SHM_DIR / "jack-shm-registry"

_running: list[JackServer] = []


# --------------------------------------------------------------------------- packages


def _portaudio_present() -> bool:
    """Return True when the PortAudio shared library can be found."""
    return ctypes.util.find_library("portaudio") is not None or bool(
        glob.glob("/usr/lib/*/libportaudio.so.2") or glob.glob("/usr/lib/libportaudio.so.2")
    )


def _jack_present() -> bool:
    """Return True when jackd and the JACK client library are installed."""
    return shutil.which("jackd") is not None and (
        ctypes.util.find_library("jack") is not None
        or bool(glob.glob("/usr/lib/*/libjack.so.0"))
    )


def ensure_jack_packages() -> None:
    """Install Debian's ``jackd2`` and ``libportaudio2`` unless they are there.

    jackd2's debconf question (real-time priority for the audio group) is answered
    with its default, no, since the install runs with DEBIAN_FRONTEND=noninteractive;
    the server here runs with ``--no-realtime`` anyway.

    Raises
    ------
    RuntimeError
        If the packages cannot be installed.
    """
    ensure_debian_packages(
        ["jackd2", "libportaudio2"], check=lambda: _jack_present() and _portaudio_present()
    )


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


# --------------------------------------------------------------------------- PortAudio


def portaudio_initialized() -> bool:
    """Return True when sounddevice is imported and PortAudio is initialised."""
    sd = sys.modules.get("sounddevice")
    return sd is not None and sd._initialized > 0


def terminate_portaudio(*, server_alive: bool = True) -> None:
    """Terminate PortAudio completely (all of sounddevice's initialisations).

    Stops and closes the stream of ``sounddevice.play``/``rec``/``playrec`` if one
    is left, since sounddevice's exit handler would otherwise stop it on a terminated
    PortAudio. Does nothing when sounddevice has not been imported.

    Parameters
    ----------
    server_alive : bool
        False when the JACK server PortAudio is connected to has already died: then
        PortAudio is *not* terminated (its JACK host API would abort the process,
        exit status 134) but only marked as terminated for sounddevice, so that its
        exit handler leaves it alone.
    """
    sd = sys.modules.get("sounddevice")
    if sd is None:
        return
    last = sd._last_callback
    if last is not None and server_alive:
        with contextlib.suppress(Exception):
            last.stream.stop()
            last.stream.close()
    sd._last_callback = None
    if not server_alive:
        sd._initialized = 0
        return
    while sd._initialized > 0:
        sd._terminate()


def reinit_portaudio():
    """Terminate and initialise PortAudio again, so that it lists the JACK clients now up.

    PortAudio enumerates the JACK clients (as devices) only when it initialises, and
    sounddevice initialises it when imported. Call this after the server has started
    (``JACK_DEFAULT_SERVER`` set) and the DUT client is active. No stream may be open.

    Returns
    -------
    sounddevice.DeviceList
        ``sounddevice.query_devices()`` after the new initialisation.
    """
    import sounddevice as sd

    terminate_portaudio()
    sd._initialize()
    return sd.query_devices()


def find_device(name: str = DUT_DEVICE) -> int:
    """Return the index of the JACK host API's PortAudio device called `name`.

    Raises
    ------
    LookupError
        If PortAudio lists no such device (it may need `reinit_portaudio`).
    """
    import sounddevice as sd

    hostapis = sd.query_hostapis()
    for index, device in enumerate(sd.query_devices()):
        if device["name"] == name and hostapis[device["hostapi"]]["name"] == JACK_HOSTAPI:
            return index
    raise LookupError(f"PortAudio lists no JACK device {name!r}")


# --------------------------------------------------------------------------- server


class RegistryFull(RuntimeError):
    """jackd found no free slot in the shared registry."""


class NameBusy(RuntimeError):
    """jackd found a server of its name registered (a zombie, if we hold the name)."""


class JackServer:
    """``jackd --no-realtime`` with the dummy driver, under a name this process holds.

    Use as a context manager or call `start` and `stop`. Starting claims a server name
    (`claim_server_name`), removes what stale servers of killed earlier runs left
    (`remove_stale_servers`), launches jackd (with
    ``setpriv --pdeathsig KILL`` where available, so that jackd dies with this process
    rather than hang: jackd, on SIGTERM after its clients died, may hang and cleans up
    nothing), waits until it accepts clients (removing the shared registry and trying
    once more if jackd finds it full, see `reset_registry_if_unused`), and sets
    ``JACK_DEFAULT_SERVER`` (and ``JACK_NO_START_SERVER``) in ``os.environ`` for
    PortAudio. Stopping terminates
    PortAudio, closes the clients this object knows of, sends SIGTERM to jackd (SIGKILL
    after `stop_timeout`), removes its files under /dev/shm, restores the environment
    and releases the name.

    Parameters
    ----------
    name : str, optional
        The server name. By default `start` claims ``sinelab-K``, K the lowest number
        that no other live process holds; a name ``sinelab-K`` given here is claimed
        the same way (`start` fails if another process holds it); any other name is
        used as it is.
    rate : int
        Sample rate in Hz (dummy driver ``-r``).
    period : int
        Frames per period (dummy driver ``-p``); the dummy driver sleeps
        ``period / rate`` seconds per cycle (its ``-w`` option, when given, would
        override the period, so it is not passed).
    channels : int
        Capture and playback ports of the dummy driver's ``system`` client.
    start_timeout, stop_timeout : float
        Seconds to wait for the server to accept clients, and to exit after SIGTERM.

    Attributes
    ----------
    name, rate, period : str, int, int
        As above (`name` is None until `start` claims one); `rate` and `period` are
        those the server reports.
    log_path : pathlib.Path
        jackd's standard output and error.
    """

    def __init__(self, name: str | None = None, *, rate: int = DEFAULT_RATE,
                 period: int = DEFAULT_PERIOD, channels: int = 2,
                 start_timeout: float = 10.0, stop_timeout: float = 5.0) -> None:
        self.name = name
        self._auto_name = name is None
        self._name_lock = None
        self.rate = int(rate)
        self.period = int(period)
        self.channels = int(channels)
        self.start_timeout = start_timeout
        self.stop_timeout = stop_timeout
        self._process: subprocess.Popen | None = None
        self._control = None
        self._clients: list = []
        self._saved_env: dict[str, str | None] = {}
        self._freewheel = False
        self._lock = threading.Lock()

    # ----------------------------------------------------------------- lifecycle

    def command(self) -> list[str]:
        """Return the jackd command line."""
        return [
            "jackd", "--no-realtime", "--port-max", str(PORT_MAX),
            "--name", self.name,
            "-d", "dummy", "-r", str(self.rate), "-p", str(self.period),
            "-C", str(self.channels), "-P", str(self.channels),
        ]

    @property
    def log_path(self) -> Path:
        """jackd's standard output and error."""
        return Path(tempfile.gettempdir()) / f"jackd-{self.name}.log"

    @property
    def running(self) -> bool:
        """True while jackd runs."""
        return self._process is not None and self._process.poll() is None

    def start(self) -> JackServer:
        """Start jackd and wait until it accepts clients.

        Returns
        -------
        JackServer
            self.

        Raises
        ------
        RuntimeError
            If jackd exits or does not accept clients within `start_timeout`; the
            message ends with jackd's log.
        """
        if self._process is not None:
            raise RuntimeError(f"JACK server {self.name} already started")
        ensure_jack_packages()
        import jack

        if self._auto_name:
            self.name, self._name_lock = claim_server_name()
        elif _SERVER_NAME.fullmatch(self.name):
            self._name_lock = _try_lock(self.name)
            if self._name_lock is None:
                raise RuntimeError(f"JACK server name {self.name} is held by another process")
        if self._name_lock is not None:
            # we hold the name: whatever a server of this name left is stale
            _clean_server(self.name, _jackd_pids_by_server())
        remove_stale_servers()
        _remove(server_files(self.name))
        _running.append(self)
        try:
            self._launch_retrying(jack)
        except BaseException:
            self.stop()
            raise
        self.rate = self._control.samplerate
        self.period = self._control.blocksize
        for var, value in (("JACK_DEFAULT_SERVER", self.name), ("JACK_NO_START_SERVER", "1")):
            self._saved_env[var] = os.environ.get(var)
            os.environ[var] = value
        return self

    def _launch_retrying(self, jack) -> None:
        """`_launch`, again after clearing a full registry or while a dead twin lingers.

        A jackd of the same name that was killed (by an earlier run's death) keeps its
        registry slot while it is a zombie not yet reaped by init, and jackd takes a
        zombie for a live server ("server already active"); it goes within seconds.
        """
        deadline = time.monotonic() + self.start_timeout
        registry_reset = False
        while True:
            try:
                return self._launch(jack)
            except RegistryFull:
                if registry_reset or not reset_registry_if_unused():
                    raise
                registry_reset = True
            except NameBusy:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.1)

    def _launch(self, jack) -> None:
        """Start jackd and open the control client once it accepts clients."""
        if self._process is not None:  # a failed first try
            self._process.wait()
        command = self.command()
        if shutil.which("setpriv"):
            command = ["setpriv", "--pdeathsig", "KILL", "--", *command]
        with self.log_path.open("wb") as log:
            self._process = subprocess.Popen(
                command, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                start_new_session=True,
            )
        self._control = self._wait_ready(jack)

    def _wait_ready(self, jack):
        socket = SHM_DIR / f"jack_{self.name}_{_uid()}_0"
        deadline = time.monotonic() + self.start_timeout
        jack.set_error_function(lambda message: None)  # "Cannot connect to server socket"
        try:
            while True:
                if self._process.poll() is not None:
                    if "Too many servers already active" in self.log():
                        raise RegistryFull(f"jackd: {self.log()}")
                    if "server already active" in self.log() and self._name_lock:
                        raise NameBusy(f"jackd: {self.log()}")
                    raise RuntimeError(
                        f"jackd exited with status {self._process.returncode}: {self.log()}"
                    )
                if socket.exists():
                    try:
                        return jack.Client("sinelab-control", no_start_server=True,
                                           servername=self.name)
                    except jack.JackOpenError:
                        pass
                if time.monotonic() > deadline:
                    raise RuntimeError(
                        f"JACK server {self.name} accepted no client within "
                        f"{self.start_timeout} s: {self.log()}"
                    )
                time.sleep(0.02)
        finally:
            jack.set_error_function(None)

    def log(self) -> str:
        """Return jackd's output so far."""
        try:
            return self.log_path.read_text(errors="replace").strip()
        except OSError:
            return ""

    def stop(self) -> None:
        """Terminate PortAudio and the clients, then jackd; remove its files.

        Safe to call more than once.
        """
        with self._lock:
            process, self._process = self._process, None
            if process is not None:
                self._stop(process)
            for var, value in self._saved_env.items():
                if value is None:
                    os.environ.pop(var, None)
                else:
                    os.environ[var] = value
            self._saved_env.clear()
            with contextlib.suppress(ValueError):
                _running.remove(self)
            if self._name_lock is not None:
                self._name_lock.close()
                self._name_lock = None

    def _stop(self, process: subprocess.Popen) -> None:
        alive = process.poll() is None
        # 1. PortAudio's JACK client first (else: abort, exit status 134)
        terminate_portaudio(server_alive=alive)
        # 2. the clients this object knows of
        for client in reversed(self._clients):
            with contextlib.suppress(Exception):
                client.close()
        self._clients.clear()
        if self._control is not None:
            with contextlib.suppress(Exception):
                if self._freewheel:
                    self._control.set_freewheel(False)
                self._control.close()
            self._control = None
        self._freewheel = False
        # 3. jackd
        segments = _mapped_segments(process.pid)
        if process.poll() is None:
            process.send_signal(signal.SIGTERM)
            try:
                process.wait(self.stop_timeout)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
        if process.returncode != 0:
            # jackd frees its shared-memory segments only when it exits cleanly
            _remove(sorted(segments))
        _remove(server_files(self.name))
        with contextlib.suppress(OSError):
            self.log_path.unlink()

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # ----------------------------------------------------------------- clients

    def client(self, name: str, *, exact: bool = True):
        """Open a `jack.Client` on this server, closed by `stop` if still open.

        Parameters
        ----------
        name : str
            The client name.
        exact : bool
            Fail rather than let JACK rename the client when the name is taken.

        Returns
        -------
        jack.Client
            The (inactive) client.
        """
        import jack

        client = jack.Client(name, use_exact_name=exact, no_start_server=True,
                             servername=self.name)
        self._clients.append(client)
        return client

    def forget(self, client) -> None:
        """Stop tracking a client that its owner has closed."""
        with contextlib.suppress(ValueError):
            self._clients.remove(client)

    # ----------------------------------------------------------------- freewheel

    def set_freewheel(self, on: bool) -> None:
        """Start (True) or stop (False) JACK's freewheel mode; no-op if already so.

        In freewheel mode the server runs process cycles one after the other as fast
        as the clients finish them instead of once per period of the dummy clock; a
        client with no data yet must block in its callback to stay deterministic.
        Any client may switch the mode (the sound-card instrument does, through a
        client of its own); jackd refuses to set the mode it is already in, and that
        refusal is taken as success here.
        """
        import jack

        if self._control is None or not self.running:
            raise RuntimeError(f"JACK server {self.name} is not running")
        with contextlib.suppress(jack.JackErrorCode):  # already in that mode
            self._control.set_freewheel(bool(on))
        self._freewheel = bool(on)

    @property
    def freewheeling(self) -> bool:
        """True while freewheel mode is on, as last set through this object."""
        return self._freewheel

    @contextlib.contextmanager
    def freewheel(self) -> Iterator[JackServer]:
        """Context manager: freewheel mode on inside the ``with`` block, off after it."""
        self.set_freewheel(True)
        try:
            yield self
        finally:
            self.set_freewheel(False)

    def __repr__(self) -> str:
        return (f"JackServer(name={self.name!r}, rate={self.rate}, period={self.period}, "
                f"running={self.running})")


def _stop_all() -> None:
    """Stop the servers still running when the interpreter exits."""
    for server in list(reversed(_running)):
        server.stop()


atexit.register(_stop_all)


# --------------------------------------------------------------------------- playrec


def playrec(signal_out: np.ndarray, *, device: int | str = DUT_DEVICE, samplerate: int,
            extra_frames: int = 0, blocksize: int = 0, timeout: float = 30.0):
    """Play `signal_out` and record as many channels, with plain ``sounddevice``.

    One duplex ``sounddevice.Stream`` (float32, callback mode) on `device`; the
    callback copies from and into arrays prepared in advance, so it never waits for
    data, as freewheel mode requires.

    Parameters
    ----------
    signal_out : numpy.ndarray, shape (frames, channels)
        What to play; zeros follow it for `extra_frames` frames.
    device : int or str
        The PortAudio device (index or name).
    samplerate : int
        Must be the JACK server's rate.
    extra_frames : int
        Frames recorded after the end of `signal_out` (round-trip latency).
    blocksize : int
        Frames per callback; 0 lets PortAudio use JACK's period.
    timeout : float
        Seconds to wait for the stream to finish.

    Returns
    -------
    recorded : numpy.ndarray, shape (frames + extra_frames, channels), float32
    wall_s : float
        Seconds from starting the stream until its callback finished.
    statuses : list of (int, str)
        The non-empty callback status flags seen, e.g. "input overflow", each with
        the frame of `recorded` at which that callback started.
    """
    import sounddevice as sd

    played = np.zeros((len(signal_out) + extra_frames, signal_out.shape[1]), np.float32)
    played[: len(signal_out)] = signal_out
    recorded = np.zeros_like(played)
    total = len(played)
    position = 0
    statuses: list[tuple[int, str]] = []
    done = threading.Event()

    def callback(indata, outdata, frames, time_info, status):
        nonlocal position
        if status:
            statuses.append((position, str(status)))
        n = min(frames, total - position)
        outdata[:n] = played[position:position + n]
        outdata[n:] = 0
        recorded[position:position + n] = indata[:n]
        position += n
        if position >= total:
            raise sd.CallbackStop

    stream = sd.Stream(device=device, channels=played.shape[1], dtype="float32",
                       samplerate=samplerate, blocksize=blocksize, callback=callback,
                       finished_callback=done.set)
    with stream:
        start = time.perf_counter()
        if not done.wait(timeout):
            raise TimeoutError(f"the stream on {device!r} did not finish in {timeout} s")
        wall = time.perf_counter() - start
    return recorded, wall, statuses


# --------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="session", name="jack")
def jack_fixture() -> Iterator[JackServer]:
    """The session's JACK server (dummy driver, 48 kHz, 256 frames per period)."""
    server = JackServer().start()
    try:
        yield server
    finally:
        server.stop()  # terminates PortAudio first, then the clients, then jackd


@pytest.fixture(scope="module", name="dut_client")
def dut_client_fixture(jack: JackServer):
    """Start the DUT client on the server, then re-initialise PortAudio; per module."""
    from dut_client import DutClient

    client = DutClient(jack)
    try:
        reinit_portaudio()
        find_device(client.device_name)  # fails here, clearly, if PortAudio missed it
        yield client
    finally:
        client.close()


@pytest.fixture(name="dut")
def dut_fixture(dut_client, jack: JackServer):
    """The module's DUT, restored to its defaults with zeroed state, for one test.

    Freewheel mode, if the test (or the code it tested) left it on, is turned off
    afterwards.
    """
    dut_client.configure()
    try:
        yield dut_client
    finally:
        if jack.running:
            jack.set_freewheel(False)
