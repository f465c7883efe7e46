"""Files written in one piece: a crash, a kill or Ctrl-C leaves the old file or the new one,
never a half-written file, and never a temporary one after a normal error.

Every file sinelab replaces goes through :func:`atomic_path`: the content is written to a
temporary file in the same folder (``.NAME.XXXXXXXX.tmp``, the pattern a campaign's
clean-up after a kill looks for), ``fsync``-ed, given the mode a plain ``open`` gives,
renamed over the target, and the folder is ``fsync``-ed so that the rename itself is on
disk. :func:`write_atomically` is the same for text or bytes in memory.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path
from typing import Iterator

from sinelab.data.errors import ConfigError


def temporary_pattern(path: str | os.PathLike) -> str:
    """The glob of the temporary files :func:`atomic_path` makes for ``path``."""
    return f".{Path(path).name}.*.tmp"


def fsync_folder(folder: str | os.PathLike) -> None:
    """``fsync`` a folder, so that a rename or a new file in it survives a power cut
    (a no-op where the platform cannot open folders)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def fsync_file(path: str | os.PathLike) -> None:
    """``fsync`` a closed file by path (what a writer such as h5py leaves closed)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, *, parameter: str = "path",
                placeholder: bool = True) -> Iterator[Path]:
    """A temporary path to write ``path``'s new content to; renamed over ``path`` when the
    block ends normally, removed when it raises.

    Parameters
    ----------
    path : path-like
        The file to replace (or create). Its folder must exist.
    parameter : str
        The name the caller's error names for ``path`` (a missing folder is a
        :class:`~sinelab.data.errors.ConfigError` ``"<parameter> = <path>: folder ... does
        not exist"``).
    placeholder : bool
        Leave the empty temporary file in place (True) or remove it before the block, for
        writers that refuse to open an existing file (h5py in ``"w-"`` mode).
    """
    out = Path(path)
    if not out.parent.is_dir():
        raise ConfigError(f"{parameter} = {str(path)!r}: folder {str(out.parent)!r} does not "
                          "exist")
    fd, name = tempfile.mkstemp(dir=out.parent, prefix=f".{out.name}.", suffix=".tmp")
    os.close(fd)
    tmp = Path(name)
    if not placeholder:
        tmp.unlink()
    try:
        yield tmp
        fsync_file(tmp)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, out)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_folder(out.parent)


def write_atomically(path: str | os.PathLike, content: str | bytes, *,
                     parameter: str = "path") -> Path:
    """Replace ``path`` with ``content`` (text is written as UTF-8) in one piece."""
    data = content.encode("utf-8") if isinstance(content, str) else bytes(content)
    with atomic_path(path, parameter=parameter) as tmp:
        tmp.write_bytes(data)
    return Path(path)
