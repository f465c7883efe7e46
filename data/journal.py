"""Append-only journal files: the crash-safe record of a campaign's measured points.

A journal is a file of records, each ``length (8 bytes) | crc32 (4 bytes) | payload``
(the payload a pickle), appended one at a time. A kill at any moment can leave at most a
torn last record, which :func:`read_records` detects (short read or bad checksum) and
ignores; every record written before it reads back exactly.

Two kinds of crash, two guarantees. Each append is handed to the operating system before
it returns, so a killed process (SIGKILL, a crash of Python) loses nothing it appended.
A power cut or a crash of the operating system loses what is still only in its page
cache: ``fsync`` closes that gap, but costs 0.3-0.6 ms here, a fifth of a simulated
point and a serial cost when several workers sync at once. So a journal ``fsync``-s an
append when ``sync_interval_s`` has passed since its last ``fsync`` (0: every append),
and always when it is closed. A power cut can then lose the records of about the last
``sync_interval_s`` (up to the next append after it), a kill none. A hardware point
takes longer than any sensible interval, so each of its appends is synced. HDF5 files, which
a kill in the middle of a write can corrupt, are only ever produced from journals and
renamed into place whole (:func:`sinelab.data.store.write_atomically`).

One writer at a time: an open :class:`Journal` holds an exclusive ``flock`` on its file, so a
second writer (for example a worker left running by a killed campaign while the campaign is
resumed) cannot interleave records or cut off a record that is being written.
"""

from __future__ import annotations

import os
import pickle
import struct
import time
import zlib
from pathlib import Path
from typing import Any, Iterator

from sinelab.data.errors import StoreError

_HEADER = struct.Struct("<QI")

#: seconds a new writer waits for another process to release a journal
LOCK_WAIT_S = 10.0


def _lock(fh, path: Path, wait_s: float) -> None:
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX: no locking
        return
    deadline = time.monotonic() + wait_s
    while True:
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
            return
        except BlockingIOError:
            if time.monotonic() >= deadline:
                fh.close()
                raise StoreError(f"{path}: journal is being written by another process "
                                 f"(waited {wait_s:g} s); is the campaign running twice?") from None
            time.sleep(0.05)


class Journal:
    """One append-only journal file, opened for appending (created when missing)."""

    def __init__(self, path, *, sync: bool = True, sync_interval_s: float = 0.0,
                 lock_wait_s: float = LOCK_WAIT_S):
        if not sync_interval_s >= 0:
            raise ValueError(f"sync_interval_s = {sync_interval_s!r}: must be >= 0 seconds")
        self.path = Path(path)
        self.sync = sync
        self.sync_interval_s = float(sync_interval_s)
        self._synced = time.monotonic()
        self._unsynced = False
        self._fh = open(self.path, "ab")
        _lock(self._fh, self.path, lock_wait_s)   # before looking at the tail
        good = valid_length(self.path)
        if self._fh.tell() != good:          # a torn tail from a kill: cut it off
            self._fh.truncate(good)
            self._fh.seek(good)

    @property
    def empty(self) -> bool:
        """True when the journal holds no intact record."""
        return self._fh.tell() == 0

    def append(self, obj: Any) -> None:
        payload = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
        self._fh.write(_HEADER.pack(len(payload), zlib.crc32(payload)) + payload)
        self._fh.flush()   # in the operating system's hands: a kill cannot lose it
        self._unsynced = True
        if self.sync and time.monotonic() - self._synced >= self.sync_interval_s:
            self.fsync()

    def fsync(self) -> None:
        """Put every appended record on the disk (survives a power cut)."""
        if self._unsynced and not self._fh.closed:
            os.fsync(self._fh.fileno())
            self._unsynced = False
        self._synced = time.monotonic()

    def close(self) -> None:
        if not self._fh.closed:
            if self.sync:
                self.fsync()
            self._fh.close()

    def __enter__(self) -> "Journal":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _scan(path) -> Iterator[tuple[int, bytes]]:
    with open(path, "rb") as fh:
        pos = 0
        while True:
            head = fh.read(_HEADER.size)
            if len(head) < _HEADER.size:
                return
            n, crc = _HEADER.unpack(head)
            payload = fh.read(n)
            if len(payload) < n or zlib.crc32(payload) != crc:
                return
            pos += _HEADER.size + n
            yield pos, payload


def valid_length(path) -> int:
    """Bytes of ``path`` made of whole, intact records."""
    end = 0
    for pos, _ in _scan(path):
        end = pos
    return end


def read_records(path) -> list[Any]:
    """Every intact record of a journal, in order (a torn tail is ignored)."""
    if not Path(path).exists():
        return []
    return [pickle.loads(payload) for _, payload in _scan(path)]
