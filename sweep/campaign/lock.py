"""One campaign run per output: an exclusive ``flock`` on ``OUT.h5.journal/lock``.

The kernel drops the lock when the process dies, however it dies, so a killed campaign's
output is free for ``resume`` at once. A pool worker forked from the run must not keep a
copy of the lock's descriptor (it would hold the lock after the run died): the lock tells
which descriptors those are (:attr:`FolderLock.fds`), and the executor drops them in its
workers.
"""

from __future__ import annotations

from pathlib import Path

from sinelab.data.errors import StoreError

#: the lock file's name in the journal folder
LOCK = "lock"


class FolderLock:
    """The lock of one journal folder, held from construction to :meth:`release`.

    Parameters
    ----------
    folder : Path
        The journal folder (it must exist).
    out : Path
        The output it belongs to (named in the error when another run holds the lock).
    """

    def __init__(self, folder: Path, out: Path):
        self.fh = open(Path(folder) / LOCK, "a")
        try:
            import fcntl

            fcntl.flock(self.fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except ImportError:  # pragma: no cover - not POSIX
            pass
        except BlockingIOError:
            self.release()
            raise StoreError(f"{out}: another campaign run is writing it (its journal "
                             f"{Path(folder).name} is locked)") from None

    @property
    def fds(self) -> tuple[int, ...]:
        """The file descriptors holding the lock (none once released): what a forked
        worker must not keep."""
        return () if self.fh.closed else (self.fh.fileno(),)

    def release(self) -> None:
        self.fh.close()

    def __enter__(self) -> "FolderLock":
        return self

    def __exit__(self, *exc) -> None:
        self.release()
