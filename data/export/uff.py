"""Sweeps as a universal file (UFF, ``.uff`` / ``.unv``): one dataset 58 ("function at
nodal DOF") per response of every sweep given, in sweep order, written with pyuff (the
``uff`` extra).

Each record is written **binary (58b)**, IEEE doubles: the ASCII form of dataset 58 keeps
six significant digits of an uneven abscissa (``E13.5``) and twelve of the ordinate, too
few to give the measured frequencies back; 58b (the binary form SDRC adopted into the
format) gives both back exactly.

Fields of a response record (``R = "y/x"`` of sweep ``S``):

* record 1-5, ID lines: ``id1`` ``S/R``; ``id2`` ``R = y/x [unit]``; ``id3`` the sweep's
  start (``DD-MMM-YY HH:MM:SS``, UTC); ``id4`` ``sweep S: status, direction``; ``id5``
  ``sinelab <version>``. Non-ASCII characters become ``?``; lines are cut at 80.
* record 6: function type 4 (frequency response function), function id the record's
  number from 1, load case 0; response entity ``y`` (first 10 characters), node its
  channel's number in the sweep (from 1), direction 0 (scalar); reference entity ``x``, its
  node, direction 0. The sign of a response such as ``"-o/u"`` is in the values.
* record 7: ordinate type 6 (complex double), uneven abscissa (the frequencies stored).
* record 8, abscissa: specific type 18 (frequency), label ``Frequency``, units ``Hz``.
* record 9, ordinate numerator: type 0, label the numerator channel, units its unit;
  record 10, ordinate denominator: type 0, the denominator channel and its unit (labels
  cut at 20 characters).
* data: frequency [Hz] and complex response [its unit], in frequency order.

Uncertainty: dataset 58 has no field for it. With ``uncertainty=True`` each response
record is followed by a real one of its standard uncertainty (both components together,
the response's unit): function type 0 (general), ordinate type 4 (real double), ``id1``
``S/R_u``, ``id2`` ``standard uncertainty of R = y/x [unit]``, the other fields as the
response's. Without it, no uncertainty is written.

pyuff writes a non-finite value as a finite one (:func:`numpy.nan_to_num`: NaN as 0). A record needs at least two points.
"""

from __future__ import annotations

import gc
import os
import warnings
from datetime import datetime
from pathlib import Path
from typing import Any, Sequence

import numpy as np

__all__ = ["uff_records", "write_uff"]

#: UFF 58 codes used here
FUNC_FRF = 4          # record 6 field 1: frequency response function
FUNC_GENERAL = 0      # general or unknown
SPEC_FREQUENCY = 18   # record 8 field 1: frequency
SPEC_UNKNOWN = 0


def _ascii(text: str, width: int) -> str:
    s = str(text).encode("ascii", "replace").decode("ascii").replace("\n", " ")
    return s[:width] if s else "NONE"


def _date(stamp: str) -> str:
    """``2026-12-20T05:31:33+00:00`` as ``20-Dec-26 05:31:33`` (UFF's ID line 3)."""
    try:
        t = datetime.fromisoformat(str(stamp))
    except ValueError:
        return "NONE"
    return t.strftime("%d-%b-%y %H:%M:%S")


def _channel_unit(ds, channel: str, unit: str, part: int) -> str:
    if channel in ds.channels:
        return ds.channels[channel].unit
    pieces = unit.split("/", 1)
    return pieces[part] if len(pieces) == 2 else ""


def uff_records(datasets: Sequence, *, uncertainty: bool = False) -> list[dict[str, Any]]:
    """The dataset-58 dicts (``pyuff.prepare_58`` plus the axis labels) of every response
    of ``datasets``, in the module docstring's layout; ``uncertainty`` adds the
    uncertainty records."""
    from sinelab.data.errors import ConfigError, require
    from sinelab.data.frf import ResponseSpec

    pyuff = require("pyuff", "uff", "UFF export")

    records: list[dict[str, Any]] = []
    for dataset in datasets:
        ds = dataset.by_frequency()
        if ds.responses and len(ds) < 2:
            raise ConfigError(f"sweep {ds.name!r}: {len(ds)} point(s); a UFF 58 record "
                              "needs at least 2")
        f = np.asarray(ds.frequency_hz, dtype=np.float64)
        channels = list(ds.channels)
        md = ds.metadata
        for r in ds.responses.values():
            spec = ResponseSpec(r.name, r.expression)
            num, den = spec.numerator, spec.denominator
            head = dict(
                binary=1, id3=_date(md.get("started_utc", "")),
                id4=_ascii(f"sweep {ds.name}: {ds.status}, {md.get('direction', '')}", 80),
                id5=_ascii(f"sinelab {md.get('software_version', '')}", 80),
                ver_num=0, load_case_id=0,
                rsp_ent_name=_ascii(num, 10),
                rsp_node=channels.index(num) + 1 if num in channels else 0, rsp_dir=0,
                ref_ent_name=_ascii(den, 10),
                ref_node=channels.index(den) + 1 if den in channels else 0, ref_dir=0,
                abscissa_spacing=0, abscissa_spec_data_type=SPEC_FREQUENCY,
                abscissa_axis_units_lab="Hz",
                ordinate_spec_data_type=SPEC_UNKNOWN,
                ordinate_axis_units_lab=_ascii(_channel_unit(ds, num, r.unit, 0), 20),
                orddenom_spec_data_type=SPEC_UNKNOWN,
                orddenom_axis_units_lab=_ascii(_channel_unit(ds, den, r.unit, 1), 20),
                x=f)
            labels = dict(abscissa_axis_lab="Frequency", ordinate_axis_lab=_ascii(num, 20),
                          orddenom_axis_lab=_ascii(den, 20))
            described = f"{r.name} = {r.expression} [{r.unit}]"
            rec = pyuff.prepare_58(
                func_type=FUNC_FRF, ord_data_type=6, id1=_ascii(f"{ds.name}/{r.name}", 80),
                id2=_ascii(described, 80), data=np.asarray(r.value, dtype=np.complex128),
                **head)
            records.append({**rec, **labels, "func_id": len(records) + 1})
            if uncertainty:
                rec = pyuff.prepare_58(
                    func_type=FUNC_GENERAL, ord_data_type=4,
                    id1=_ascii(f"{ds.name}/{r.name}_u", 80),
                    id2=_ascii(f"standard uncertainty of {described}", 80),
                    data=np.asarray(r.uncertainty, dtype=np.float64), **head)
                records.append({**rec, **labels, "func_id": len(records) + 1})
    return records


def write_uff(datasets: Sequence, path: str | os.PathLike, *,
              uncertainty: bool = False) -> None:
    """Write every response of ``datasets`` (:class:`~sinelab.data.frf.FRFDataset`) to
    ``path`` as UFF dataset 58b records (module docstring), replaced in one piece
    (:func:`sinelab.data.atomic.atomic_path`). Needs pyuff (the ``uff`` extra)."""
    from sinelab.data.atomic import atomic_path
    from sinelab.data.errors import ConfigError, require

    pyuff = require("pyuff", "uff", "UFF export")
    records = uff_records(datasets, uncertainty=uncertainty)
    if not records:
        raise ConfigError("datasets: the sweeps hold no responses; a UFF file holds "
                          "responses (dataset 58)")
    with atomic_path(path, parameter="path") as tmp:
        # "add" to the empty temporary file: pyuff's "overwrite" reopens the file for the
        # binary data with "wb" and so loses the first record's header. For each record
        # pyuff reopens the file and leaves the last handle to CPython's reference
        # counting, which closes (and flushes) it as the write returns, with a
        # ResourceWarning that says nothing to sinelab's user.
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ResourceWarning)
            pyuff.UFF(str(tmp)).write_sets(records, mode="add")
            gc.collect()
        _fix_byte_counts(tmp, records)


def _fix_byte_counts(path, records: Sequence[dict[str, Any]]) -> None:
    """Put the true number of binary bytes into each 58b ID line (field 6, columns
    32-43) of the file pyuff wrote: pyuff writes ``8 * points``, the count of the ordinate
    values alone, where a record of uneven abscissa holds ``8 * points`` times 2 (real)
    or 3 (complex) bytes; readers that take the count from the header read too little.
    The file's layout is checked record by record on the way."""
    data = bytearray(Path(path).read_bytes())
    pos = 0
    for rec in records:
        per_point = 3 if np.iscomplexobj(rec["data"]) else 2
        n_bytes = 8 * per_point * len(rec["x"])
        start = pos + len(b"    -1\n")
        if data[pos:start + 7] != b"    -1\n    58b":
            raise RuntimeError(f"{path}: pyuff wrote no 58b record at byte {pos}")
        data[start + 31:start + 43] = b"%12i" % n_bytes
        cursor = data.index(b"\n", start) + 1
        for _ in range(11):                       # the 11 ASCII lines of the header
            cursor = data.index(b"\n", cursor) + 1
        cursor += n_bytes
        if data[cursor:cursor + 7] != b"    -1\n":
            raise RuntimeError(f"{path}: the 58b record at byte {pos} does not end after "
                               f"{n_bytes} bytes of data")
        pos = cursor + 7
    if pos != len(data):
        raise RuntimeError(f"{path}: {len(data) - pos} bytes after the last record")
    Path(path).write_bytes(bytes(data))
