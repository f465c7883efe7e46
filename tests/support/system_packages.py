"""Install the Debian packages that some tests need, once per machine.

CI starts on a fresh Debian machine, so a test that needs a system program
(Chromium, later jackd2 or libportaudio2) installs it through apt the first time
it runs. An exclusive lock keeps concurrent test processes from running apt at
the same time.
"""

from __future__ import annotations

import fcntl
import os
import shutil
import subprocess
from collections.abc import Callable
from pathlib import Path

LOCK_PATH = Path("/tmp/sinelab-apt.lock")
CHROMIUM = Path("/usr/bin/chromium")
APT_TIMEOUT_S = 1200


def _as_root(command: list[str]) -> list[str]:
    """Prefix `command` so that it runs as root, with apt's prompts turned off.

    Parameters
    ----------
    command : list of str
        The command line to run.

    Returns
    -------
    list of str
        `command` run through ``env`` (and ``sudo -n`` when not root).

    Raises
    ------
    RuntimeError
        If this process is not root and ``sudo`` is not installed.
    """
    prefix = ["env", "DEBIAN_FRONTEND=noninteractive"]
    if os.geteuid() == 0:
        return prefix + command
    if shutil.which("sudo") is None:
        raise RuntimeError("not root and sudo is not installed")
    return ["sudo", "-n", *prefix, *command]


def _apt(args: list[str]) -> subprocess.CompletedProcess[str]:
    """Run ``apt-get ARGS`` as root, waiting for dpkg's own lock if it is held.

    Parameters
    ----------
    args : list of str
        The arguments after ``apt-get``.

    Returns
    -------
    subprocess.CompletedProcess
        The finished process, with its output captured as text.
    """
    command = _as_root(["apt-get", "-o", "DPkg::Lock::Timeout=300", *args])
    try:
        return subprocess.run(
            command, capture_output=True, text=True, stdin=subprocess.DEVNULL,
            timeout=APT_TIMEOUT_S, check=False,
        )
    except subprocess.TimeoutExpired:
        return subprocess.CompletedProcess(
            command, 1, "", f"E: apt-get {args[0]} took more than {APT_TIMEOUT_S} s"
        )


def _open_lock():
    """Open the lock file, which another user may own, creating it if missing."""
    try:
        return LOCK_PATH.open("r")
    except FileNotFoundError:
        return LOCK_PATH.open("a")


def _last_error_line(result: subprocess.CompletedProcess[str]) -> str:
    """Return apt's last ``E:`` line, or else its last line of output."""
    lines = [line.strip() for line in (result.stdout + "\n" + result.stderr).splitlines()]
    lines = [line for line in lines if line]
    errors = [line for line in lines if line.startswith("E:")]
    return (errors or lines or [f"exit status {result.returncode}"])[-1]


def ensure_debian_packages(packages: list[str], *, check: Callable[[], bool]) -> None:
    """Install Debian packages unless `check` says they are already there.

    The install runs ``apt-get install -y --no-install-recommends`` as root (through
    ``sudo -n`` when not root) holding an exclusive lock on a file under /tmp; `check`
    is asked again once the lock is held, since another process may have installed the
    packages meanwhile. If the install fails, as it does when the package lists are
    missing or stale, ``apt-get update`` runs and the install is tried once more.

    Parameters
    ----------
    packages : list of str
        Debian package names.
    check : callable
        Returns True when what the packages provide is present.

    Raises
    ------
    RuntimeError
        If the packages cannot be installed, or `check` still fails after the install.
        The one-line message names the packages and ends with apt's last error line.
    """
    if check():
        return
    names = " ".join(packages)
    try:
        with _open_lock() as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            if check():
                return
            install = ["install", "-y", "--no-install-recommends", *packages]
            result = _apt(install)
            if result.returncode != 0:
                # a failed update may still have refreshed Debian's own lists
                _apt(["update"])
                result = _apt(install)
    except (RuntimeError, OSError) as exc:
        raise RuntimeError(f"cannot install Debian packages {names}: {exc}") from None
    if result.returncode != 0:
        raise RuntimeError(
            f"cannot install Debian packages {names}: {_last_error_line(result)}"
        )
    if not check():
        raise RuntimeError(f"installed Debian packages {names}, but the check still fails")


def chromium_path() -> str:
    """Return the path of Debian's Chromium, installing the package if needed.

    Returns
    -------
    str
        ``/usr/bin/chromium``.

    Raises
    ------
    RuntimeError
        If the ``chromium`` package cannot be installed.
    """
    ensure_debian_packages(["chromium"], check=lambda: os.access(CHROMIUM, os.X_OK))
    return str(CHROMIUM)
