"""Append-only journal files: the crash-safe record of a campaign's measured points.

A journal is a file of records, each ``length (8 bytes) | crc32 (4 bytes) | payload``,
appended one at a time. A kill at any moment can leave at most a torn last record, which
:func:`read_records` detects (short read or bad checksum) and ignores; every record
written before it reads back exactly.

Format (:data:`JOURNAL_FORMAT` = 2). The first record is the header
``{"journal_format": 2, "sinelab": "<version that wrote it>"}``, written with the first
record appended; every payload is UTF-8 JSON of plain data (:func:`encode`): dicts, lists,
strings, integers, booleans, None, and tagged objects for what JSON lacks: floats are
written with ``repr`` (they read back bit for bit), a non-finite float as
``{"$float": "nan" | "inf" | "-inf" | "nan:<hex bits>"}``, a complex number as
``{"$complex": [re, im]}``, a numpy array as ``{"$array": dtype, "shape": [...], "data":
nested lists}`` (complex arrays with ``[re, im]`` innermost; non-finite entries as the
strings above), a numpy scalar as ``{"$scalar": dtype, "value": ...}``, a tuple as
``{"$tuple": [...]}`` and a dict whose keys are not all plain strings as ``{"$dict":
[[key, value], ...]}``. No pickle: a journal written by one sinelab reads in another, so a
campaign killed before an upgrade resumes after it.

Format 1 (sinelab 0.1.x): no header, every payload a pickle. :func:`read_records` still
reads it, through an unpickler that builds only the classes such a journal holds (numpy
arrays, complex, and the FRFPoint, SweepLayout, ChannelInfo and ResponseSpec of
:mod:`sinelab.data.frf` and :mod:`sinelab.data.store`, as plain data: the records read as
a format-2 journal's would) and refuses every other; :func:`upgrade` rewrites such a
journal in format 2 (atomically), which a :class:`Journal` needs before it appends.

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
renamed into place whole (:func:`sinelab.data.store.write_store_atomically`).

One writer at a time: an open :class:`Journal` holds an exclusive ``flock`` on its file, so a
second writer (for example a worker left running by a killed campaign while the campaign is
resumed) cannot interleave records or cut off a record that is being written.
"""

from __future__ import annotations

import io
import json
import math
import os
import pickle
import struct
import time
import zlib
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from sinelab.data.atomic import atomic_path
from sinelab.data.errors import StoreError

_HEADER = struct.Struct("<QI")

#: the format this sinelab writes (see the module docstring)
JOURNAL_FORMAT = 2

#: the formats it reads
READABLE_FORMATS = (1, 2)

#: seconds a new writer waits for another process to release a journal
LOCK_WAIT_S = 10.0


def _flock(fh, path: Path, wait_s: float) -> None:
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


def _open_locked(path: Path, wait_s: float):
    """``path`` opened for appending and locked; reopened if :func:`upgrade` replaced the
    file while this process waited for the lock (the lock was then on the old file)."""
    while True:
        fh = open(path, "ab")
        _flock(fh, path, wait_s)
        try:
            same = os.fstat(fh.fileno()).st_ino == os.stat(path).st_ino
        except FileNotFoundError:
            same = False
        if same:
            return fh
        fh.close()


# -- plain data <-> JSON ----------------------------------------------------------------

def _nonfinite(x) -> str:
    """A non-finite float (Python or numpy) as its tag string, NaN payload kept."""
    if math.isinf(x):
        return "inf" if x > 0 else "-inf"
    a = np.asarray(x)
    if a.dtype.kind != "f":
        a = a.astype(np.float64)
    bits = int(a.view(f"u{a.dtype.itemsize}"))
    canonical = int(np.asarray(np.nan, a.dtype).view(f"u{a.dtype.itemsize}"))
    return "nan" if bits == canonical else f"nan:{bits:x}"


def _float_of(tag: str, dtype=np.float64):
    """The float of a tag string of :func:`_nonfinite`, as numpy ``dtype``."""
    dt = np.dtype(dtype)
    if tag == "inf":
        return dt.type(np.inf)
    if tag == "-inf":
        return dt.type(-np.inf)
    if tag == "nan":
        return dt.type(np.nan)
    if tag.startswith("nan:"):
        return np.asarray(int(tag[4:], 16), f"u{dt.itemsize}").view(dt)[()]
    raise StoreError(f"journal value {tag!r}: not a float tag ('nan', 'inf', '-inf', "
                     "'nan:<hex>')")


def _encode_array(a: np.ndarray) -> dict[str, Any]:
    dt = a.dtype
    if dt.kind == "c":   # [re, im] innermost: the same bits, viewed as floats
        flat = np.ascontiguousarray(a).reshape(-1).view(a.real.dtype).reshape(a.shape + (2,))
    elif dt.kind in "fbiuU":
        flat = a
    else:
        raise TypeError(f"journal: numpy arrays of dtype {dt} are not plain data")
    out: dict[str, Any] = {"$array": dt.str, "shape": list(a.shape)}
    if dt.kind in "fc" and not np.isfinite(flat).all():
        obj = flat.astype(object)
        bad = ~np.isfinite(flat)
        obj[bad] = [_nonfinite(x) for x in flat[bad]]
        out["data"] = obj.tolist()
        out["nonfinite"] = True
    else:
        out["data"] = flat.tolist()
    return out


def _decode_array(d: dict) -> np.ndarray:
    dt = np.dtype(d["$array"])
    shape = tuple(d["shape"])
    if dt.kind not in "fc":
        return np.array(d["data"], dtype=dt).reshape(shape)
    real = np.empty(0, dt).real.dtype
    inner = shape + ((2,) if dt.kind == "c" else ())
    if d.get("nonfinite"):
        obj = np.empty(inner, dtype=object)
        obj[...] = d["data"]
        flat = obj.reshape(-1)
        out = np.empty(flat.shape, dtype=real)
        for k, x in enumerate(flat):
            out[k] = _float_of(x, real) if isinstance(x, str) else x
    else:
        out = np.array(d["data"], dtype=real)
    if dt.kind == "c":
        return out.reshape(-1).view(dt).reshape(shape)
    return out.reshape(shape)


def _plain_key(k) -> bool:
    return type(k) is str and not k.startswith("$")


def encode(obj: Any) -> Any:
    """Plain data as JSON-able values (see the module docstring for the tags).

    Raises TypeError for anything else (an object that is not plain data)."""
    t = type(obj)
    # the exact builtin types first (the common case, and fast)
    if t is float:
        return obj if obj - obj == 0.0 else {"$float": _nonfinite(obj)}   # 0 iff finite
    if t is str or t is int or t is bool or obj is None:
        return obj
    if t is dict:
        if all(map(_plain_key, obj)):
            return {k: encode(v) for k, v in obj.items()}
        return {"$dict": [[encode(k), encode(v)] for k, v in obj.items()]}
    if t is list:
        if all(type(x) is float and x - x == 0.0 for x in obj):
            return obj   # a list of finite floats (a noise floor's spectrum) as it is
        return [encode(x) for x in obj]
    if t is np.ndarray:
        return _encode_array(obj)
    if isinstance(obj, np.generic):   # before float: numpy's float64 is a float
        if obj.dtype.kind not in "fcbiu":
            raise TypeError(f"journal: numpy scalars of dtype {obj.dtype} are not plain data")
        return {"$scalar": _encode_array(np.asarray(obj))}
    if t is complex:
        return {"$complex": [encode(obj.real), encode(obj.imag)]}
    if t is tuple:
        return {"$tuple": [encode(x) for x in obj]}
    raise TypeError(f"journal: a {t.__module__}.{t.__qualname__} is not plain data (dict, "
                    "list, tuple, str, int, float, complex, bool, None, numpy array or "
                    "scalar)")


def decode(obj: Any) -> Any:
    """The plain data of :func:`encode`'s JSON values."""
    t = type(obj)
    if t is list:
        if all(type(x) is float or type(x) is int for x in obj):
            return obj
        return [decode(x) for x in obj]
    if t is not dict:
        return obj
    if len(obj) == 1:
        (tag, v), = obj.items()
        if tag == "$float":
            return float(_float_of(v))
        if tag == "$complex":
            re_, im_ = (decode(x) for x in v)
            return complex(re_, im_)
        if tag == "$tuple":
            return tuple(decode(x) for x in v)
        if tag == "$dict":
            return {decode(k): decode(x) for k, x in v}
        if tag == "$scalar":
            return _decode_array(v)[()]
    if "$array" in obj:
        return _decode_array(obj)
    return {k: decode(v) for k, v in obj.items()}


def dumps(record: Any) -> bytes:
    """A record as a format-2 payload."""
    return json.dumps(encode(record), separators=(",", ":"), allow_nan=False).encode()


def loads(payload: bytes) -> Any:
    """The record of a format-2 payload."""
    return decode(json.loads(payload))


def _frame(payload: bytes) -> bytes:
    return _HEADER.pack(len(payload), zlib.crc32(payload)) + payload


def header_record(**extra: Any) -> dict[str, Any]:
    """The first record of a journal this sinelab writes (``extra`` added to it)."""
    from sinelab.data.store import software_version

    return {"journal_format": JOURNAL_FORMAT, "sinelab": software_version(), **extra}


# -- format 1: the pickles of sinelab 0.1.x -------------------------------------------

class _Pickled:
    """What a format-1 record's sinelab object unpickles to: its class's old name and its
    state (the dataclass fields), made plain data by :func:`_plain`."""

    legacy: tuple[str, str] = ("", "")


#: sinelab classes a format-1 journal holds, by (module, name) in sinelab 0.1.x
_LEGACY_SINELAB = {("sinelab.data.frf", "FRFPoint"), ("sinelab.data.frf", "ResponseSpec"),
                   ("sinelab.data.store", "SweepLayout"), ("sinelab.data.store", "ChannelInfo")}

#: numpy's pickle helpers (numpy 1 spells numpy._core as numpy.core)
_LEGACY_NUMPY = {("numeric", "_frombuffer"), ("multiarray", "_reconstruct"),
                 ("multiarray", "scalar")}


class _LegacyUnpickler(pickle.Unpickler):
    def __init__(self, payload: bytes, path: Path):
        super().__init__(io.BytesIO(payload))
        self.path = path

    def find_class(self, module: str, name: str):
        if (module, name) in _LEGACY_SINELAB:
            return type(name, (_Pickled,), {"legacy": (module, name)})
        if (module, name) == ("builtins", "complex"):
            return complex
        if (module, name) in (("numpy", "ndarray"), ("numpy", "dtype")):
            return getattr(np, name)
        for prefix in ("numpy._core.", "numpy.core."):
            if module.startswith(prefix) and (module[len(prefix):], name) in _LEGACY_NUMPY:
                import importlib

                try:
                    mod = importlib.import_module("numpy._core." + module[len(prefix):])
                except ImportError:   # numpy 1
                    mod = importlib.import_module("numpy.core." + module[len(prefix):])
                return getattr(mod, name)
        raise StoreError(f"journal {self.path}: a format-1 record refers to {module}.{name}, "
                         "which no sinelab journal holds; refusing to unpickle it")


def _plain(obj: Any) -> Any:
    """A format-1 record's value as the plain data a format-2 journal holds."""
    if isinstance(obj, _Pickled):
        state = {k: _plain(v) for k, v in vars(obj).items()}
        module, name = obj.legacy
        if name == "FRFPoint":
            from sinelab.data.frf import point_from_dict, point_to_dict

            return point_to_dict(point_from_dict(state))
        if name == "ResponseSpec":
            return {"name": state["name"], "expression": state["expression"]}
        if name == "ChannelInfo":
            return {"name": state["name"], "unit": state["unit"]}
        from sinelab.data.store import layout_from_dict, layout_to_dict

        return layout_to_dict(layout_from_dict(state))
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_plain(x) for x in obj)
    return obj


def _load_legacy(payload: bytes, path: Path) -> Any:
    try:
        return _plain(_LegacyUnpickler(payload, path).load())
    except StoreError:
        raise
    except Exception as exc:   # a pickle this reader cannot rebuild
        raise StoreError(f"journal {path}: format 1 (pickled, sinelab 0.1.x) record "
                         f"unreadable ({type(exc).__name__}: {exc})") from None


# -- reading ----------------------------------------------------------------------------

def _scan(path) -> Iterator[tuple[int, bytes]]:
    """(end offset, payload) of each intact record, up to the first torn or corrupt one."""
    with open(path, "rb") as fh:
        size = os.fstat(fh.fileno()).st_size
        pos = 0
        while True:
            head = fh.read(_HEADER.size)
            if len(head) < _HEADER.size:
                return
            n, crc = _HEADER.unpack(head)
            if pos + _HEADER.size + n > size:   # cut short (or a length torn to garbage)
                return
            payload = fh.read(n)
            if len(payload) < n or zlib.crc32(payload) != crc:
                return
            pos += _HEADER.size + n
            yield pos, payload


def _header_of(payload: bytes, path) -> dict[str, Any]:
    """The header a journal's first payload makes: format 1 for a pickle, else the
    format-2 header record (StoreError for a format this sinelab does not read)."""
    if payload[:1] == b"\x80":   # a pickle's PROTO opcode: sinelab 0.1.x
        return {"journal_format": 1, "sinelab": "0.1.x"}
    try:
        head = loads(payload)
    except ValueError:
        head = None
    if not isinstance(head, dict) or "journal_format" not in head:
        raise StoreError(f"journal {path}: not a sinelab journal (its first record is no "
                         "journal header)")
    if head["journal_format"] not in READABLE_FORMATS:
        raise StoreError(f"journal {path}: format {head['journal_format']} (sinelab "
                         f"{head.get('sinelab', '?')}); this sinelab reads formats "
                         f"{', '.join(map(str, READABLE_FORMATS))}: upgrade sinelab")
    return head


def read_journal(path) -> tuple[dict[str, Any] | None, list[Any]]:
    """A journal's header (None when it holds no intact record) and its records, in order
    (the header excluded, a torn tail ignored); format-1 records read as format 2's."""
    p = Path(path)
    if not p.exists():
        return None, []
    head = None
    records = []
    for _, payload in _scan(p):
        if head is None:
            head = _header_of(payload, p)
            if head["journal_format"] == 1:
                records.append(_load_legacy(payload, p))
            continue
        records.append(_load_legacy(payload, p) if head["journal_format"] == 1
                       else loads(payload))
    return head, records


def read_records(path) -> list[Any]:
    """Every intact record of a journal, in order, as plain data (the header and a torn
    tail left out; format 1 read as format 2)."""
    return read_journal(path)[1]


def journal_format(path) -> int | None:
    """The format of a journal (None when it holds no intact record)."""
    for _, payload in _scan(path):
        return int(_header_of(payload, path)["journal_format"])
    return None


def holds_records(path) -> bool:
    """True when the journal holds at least one intact record besides its header."""
    if not Path(path).exists():
        return False
    for k, (_, payload) in enumerate(_scan(path)):
        if k > 0 or payload[:1] == b"\x80":
            return True
    return False


def valid_length(path) -> int:
    """Bytes of ``path`` made of whole, intact records (the header included)."""
    end = 0
    for pos, _ in _scan(path):
        end = pos
    return end


def upgrade(path, *, lock_wait_s: float = LOCK_WAIT_S) -> bool:
    """Rewrite a format-1 journal in format 2, in one piece (same records, as plain data;
    a torn tail is dropped); returns whether it was format 1. Holds the journal's lock
    meanwhile, so no writer appends to the old file."""
    p = Path(path)
    if not p.exists():
        return False
    fh = _open_locked(p, lock_wait_s)
    try:
        if journal_format(p) != 1:
            return False
        old, records = read_journal(p)
        head = header_record(upgraded_from=old)
        with atomic_path(p) as tmp, open(tmp, "wb") as out:
            out.write(b"".join(_frame(dumps(r)) for r in [head, *records]))
        return True
    finally:
        fh.close()


# -- writing ----------------------------------------------------------------------------

class Journal:
    """One append-only journal file, opened for appending (created when missing).

    The header record is written with the first record. A format-1 journal is refused
    (:func:`upgrade` it first)."""

    def __init__(self, path, *, sync: bool = True, sync_interval_s: float = 0.0,
                 lock_wait_s: float = LOCK_WAIT_S):
        if not sync_interval_s >= 0:
            raise ValueError(f"sync_interval_s = {sync_interval_s!r}: must be >= 0 seconds")
        self.path = Path(path)
        self.sync = sync
        self.sync_interval_s = float(sync_interval_s)
        self._synced = time.monotonic()
        self._unsynced = False
        self._fh = _open_locked(self.path, lock_wait_s)   # before looking at the tail
        good = 0
        self._start = 0   # end of the header record (0: none yet)
        try:
            for pos, payload in _scan(self.path):
                if not good:
                    head = _header_of(payload, self.path)
                    if head["journal_format"] != JOURNAL_FORMAT:
                        raise StoreError(
                            f"journal {self.path}: format {head['journal_format']} (pickled, "
                            f"sinelab 0.1.x); convert it with sinelab.data.journal.upgrade "
                            "before appending (a campaign's resume does)")
                    self._start = pos
                good = pos
        except BaseException:
            self._fh.close()
            raise
        if self._fh.tell() != good:          # a torn tail from a kill: cut it off
            self._fh.truncate(good)
            self._fh.seek(good)

    @property
    def empty(self) -> bool:
        """True when the journal holds no intact record (besides its header)."""
        return self._fh.tell() <= self._start

    def append(self, obj: Any) -> None:
        """Append one record of plain data (see :func:`encode`)."""
        data = _frame(dumps(obj))
        if self._fh.tell() == 0:   # a new journal: its header goes first, in one write
            head = _frame(dumps(header_record()))
            self._start = len(head)
            data = head + data
        self._fh.write(data)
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
