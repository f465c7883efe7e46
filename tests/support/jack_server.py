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

The server's files and the clean-up after killed runs are in `jack_files`; PortAudio's
side and `playrec` in `jack_portaudio`. Both are re-exported here.
"""

from __future__ import annotations

import atexit
import contextlib
import ctypes.util
import glob
import os
import shutil
import signal
import subprocess
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Self

import pytest
from jack_files import (  # re-exported: the tests import them from here
    _SERVER_NAME,
    MAX_SERVERS,
    REGISTRY,
    SERVER_PREFIX,
    SHM_DIR,
    _clean_server,
    _is_zombie,
    _jackd_pids_by_server,
    _mapped_segments,
    _orphan_segments,
    _remove,
    _try_lock,
    _uid,
    claim_server_name,
    remove_stale_servers,
    reset_registry_if_unused,
    server_files,
)
from jack_portaudio import (  # re-exported: the tests import them from here
    DUT_DEVICE,
    JACK_HOSTAPI,
    find_device,
    playrec,
    portaudio_initialized,
    reinit_portaudio,
    terminate_portaudio,
)
from system_packages import ensure_debian_packages

__all__ = [
    "DEFAULT_PERIOD", "DEFAULT_RATE", "DUT_DEVICE", "JACK_HOSTAPI", "MAX_SERVERS",
    "PORT_MAX", "REGISTRY", "SERVER_PREFIX", "SHM_DIR", "JackServer", "NameBusy",
    "RegistryFull", "_is_zombie", "_mapped_segments", "_orphan_segments",
    "claim_server_name", "dut_client_fixture", "dut_fixture", "ensure_jack_packages",
    "find_device", "jack_fixture", "playrec", "portaudio_initialized", "reinit_portaudio",
    "remove_stale_servers", "reset_registry_if_unused", "server_files",
    "terminate_portaudio",
]

DEFAULT_RATE = 48000
DEFAULT_PERIOD = 256
PORT_MAX = 64  # jackd's --port-max: sizes its shared memory (the default 2048 takes ~100 MB)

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
