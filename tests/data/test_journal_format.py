"""Journal format 2: records as plain data (JSON), exact round trips, the format header,
and format 1 (the pickles of sinelab 0.1.x) read through a restricted unpickler.

Truths: the IEEE bits of every float (NaN payloads and signs included) and the dtype and
bytes of every array, compared with what went in; the file's bytes (JSON, no pickle
opcode); and for format 1, records pickled as sinelab 0.1.x pickled them (protocol 5 of
the same classes) and a pickle that names a function outside the allowed classes.
"""

from __future__ import annotations

import json
import math
import pickle
import struct
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sinelab.data.errors import ConfigError, StoreError
from sinelab.data.frf import FRFPoint, ResponseSpec, point_from_dict, point_to_dict
from sinelab.data.journal import (JOURNAL_FORMAT, Journal, decode, dumps, encode, holds_records,
                                  journal_format, loads, read_journal, read_records, upgrade,
                                  valid_length)
from sinelab.data.store import (ChannelInfo, SweepLayout, layout_from_dict, layout_to_dict,
                                software_version)

# -- exact comparison ------------------------------------------------------------------


def float_bits(x: float) -> bytes:
    return struct.pack("<d", x)


def assert_same(a, b, where="value") -> None:
    """``a`` and ``b`` equal in type and in every bit (NaN payloads, signed zeros)."""
    assert type(a) is type(b), (where, type(a), type(b))
    if isinstance(a, np.ndarray):
        assert a.dtype == b.dtype and a.shape == b.shape, (where, a.dtype, b.dtype)
        assert a.tobytes() == b.tobytes(), where
    elif isinstance(a, np.generic):
        assert a.dtype == b.dtype and a.tobytes() == b.tobytes(), where
    elif isinstance(a, float):
        assert float_bits(a) == float_bits(b), (where, a, b)
    elif isinstance(a, complex):
        assert float_bits(a.real) + float_bits(a.imag) == \
            float_bits(b.real) + float_bits(b.imag), (where, a, b)
    elif isinstance(a, dict):
        assert list(a) == list(b), where
        for k in a:
            assert_same(a[k], b[k], f"{where}[{k!r}]")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for k, (x, y) in enumerate(zip(a, b)):
            assert_same(x, y, f"{where}[{k}]")
    else:
        assert a == b, (where, a, b)


def assert_same_point(p: FRFPoint, q: FRFPoint) -> None:
    assert_same(vars(p), vars(q), "point")


# -- strategies ------------------------------------------------------------------------

#: every kind of float: finite, signed zeros, infinities, quiet and signalling NaNs of
#: both signs with payloads
nan_bits = st.one_of(st.integers(0x7FF0000000000001, 0x7FFFFFFFFFFFFFFF),
                     st.integers(0xFFF0000000000001, 0xFFFFFFFFFFFFFFFF))
floats = st.one_of(st.floats(allow_nan=False), st.sampled_from([0.0, -0.0, math.inf, -math.inf]),
                   nan_bits.map(lambda b: struct.unpack("<d", struct.pack("<Q", b))[0]))
complexes = st.builds(complex, floats, floats)
names = st.text(st.characters(codec="utf-8", exclude_characters="\x00"), min_size=1,
                max_size=8)


def float_arrays(n: int, dtype) -> st.SearchStrategy:
    size = np.dtype(dtype).itemsize * n
    return st.binary(min_size=size, max_size=size).map(
        lambda b: np.frombuffer(b, dtype=dtype).copy())


@st.composite
def points(draw):
    harmonics = draw(st.integers(0, 4))
    channels = draw(st.lists(names, min_size=1, max_size=3, unique=True))
    responses = draw(st.lists(names, max_size=2, unique=True))
    flags = draw(st.lists(names, max_size=3, unique=True))
    per_channel = lambda s: {c: draw(s) for c in channels}  # noqa: E731
    n = len(channels)
    covariance = draw(st.one_of(st.none(), float_arrays(n * n, np.complex128).map(
        lambda a: a.reshape(n, n))))
    extra = draw(st.dictionaries(names, st.one_of(
        floats, st.integers(-2**62, 2**62), st.booleans(), names,
        st.integers(-2**62, 2**62).map(np.int64), floats.map(np.float64),
        st.booleans().map(np.bool_)), max_size=3))
    return FRFPoint(
        index=draw(st.integers(0, 10_000)), frequency_hz=draw(floats), amplitude=draw(floats),
        phasor=per_channel(float_arrays(harmonics + 1, np.complex128)),
        uncertainty=per_channel(float_arrays(harmonics + 1, np.float64)),
        dc=per_channel(floats), noise_rms=per_channel(floats), thd=per_channel(floats),
        snr_db=per_channel(floats), response={r: draw(complexes) for r in responses},
        response_uncertainty={r: draw(floats) for r in responses},
        settled=draw(st.booleans()), transient=draw(floats), settle_s=draw(floats),
        integration_s=draw(floats), settle_blocks=draw(st.integers(0, 10**6)),
        flags={f: draw(st.booleans()) for f in flags}, extra=extra, covariance=covariance,
        noise_floor=per_channel(floats), reason=draw(st.sampled_from(["", "timeout", "drift"])))


# -- round trips -----------------------------------------------------------------------


@settings(max_examples=300, deadline=None)
@given(points())
def test_a_point_survives_plain_data_and_json_bit_for_bit(p):
    d = point_to_dict(p)
    assert_same_point(point_from_dict(d), p)
    payload = dumps({"record": "point", "point": d})
    def bare(constant):
        raise AssertionError(f"a bare {constant} in the JSON (tags are written instead)")

    json.loads(payload.decode(), parse_constant=bare)   # strict JSON
    back = loads(payload)
    assert back["record"] == "point"
    assert_same_point(point_from_dict(back["point"]), p)


@settings(max_examples=200, deadline=None)
@given(st.recursive(
    st.one_of(st.none(), st.booleans(), floats, complexes, st.integers(-2**70, 2**70), names,
              float_arrays(3, np.float32), float_arrays(2, np.complex64),
              st.integers(-5, 5).map(np.int32), floats.map(np.float64)),
    lambda inner: st.one_of(st.lists(inner, max_size=3), st.tuples(inner, inner),
                            st.dictionaries(st.one_of(names, st.integers(0, 9)), inner,
                                            max_size=3)),
    max_leaves=12))
def test_plain_data_round_trips_exactly(value):
    assert_same(loads(dumps(value)), value)


def test_tagged_shapes_and_dict_keys_that_look_like_tags():
    a = np.array([[1.5, np.nan], [-np.inf, -0.0]])
    enc = encode(a)
    assert enc == {"$array": "<f8", "shape": [2, 2], "data": [[1.5, "nan"], ["-inf", -0.0]],
                   "nonfinite": True}
    assert encode(complex(1, -2)) == {"$complex": [1.0, -2.0]}
    assert encode(float("nan")) == {"$float": "nan"}
    assert encode(-float("nan"))["$float"] == "nan:fff8000000000000"
    tricky = {"$float": "nan", "$array": 1, 3: "int key"}
    assert decode(json.loads(json.dumps(encode(tricky)))) == tricky
    for empty in (np.zeros((0,)), np.zeros((2, 0), complex), np.zeros((), complex)):
        assert_same(loads(dumps(empty)), empty)


@pytest.mark.parametrize("bad", [object(), {1, 2}, np.array([object()]), b"bytes"])
def test_what_is_not_plain_data_is_refused(bad):
    with pytest.raises(TypeError, match="not plain data"):
        encode(bad)


def test_layout_round_trip_and_point_fields():
    layout = SweepLayout(channels=(ChannelInfo("x", "V"), ChannelInfo("y", "m")),
                         responses=(ResponseSpec("H", "-y/x"),), flags=("clip",),
                         harmonics=3, excitation_channel="x", excitation_unit="V",
                         extra=(("repeats", "i8", "1"),))
    d = layout_to_dict(layout)
    assert json.loads(json.dumps(d)) == d   # JSON types only
    assert layout_from_dict(d) == layout
    with pytest.raises(ConfigError, match="newer sinelab"):
        point_from_dict({**point_to_dict(_small_point()), "colour": "red"})
    old = point_to_dict(_small_point())
    for later in ("extra", "covariance", "noise_floor", "reason"):   # fields with defaults
        del old[later]
    assert point_from_dict(old).reason == "" and point_from_dict(old).covariance is None


def _small_point(k: int = 0) -> FRFPoint:
    return FRFPoint(index=k, frequency_hz=10.0 * (k + 1), amplitude=1.0,
                    phasor={"x": np.array([1 + 0j, np.nan + 0j])},
                    uncertainty={"x": np.array([1e-9, np.nan])}, dc={"x": 0.0},
                    noise_rms={"x": 1e-9}, thd={"x": float("nan")}, snr_db={"x": float("inf")},
                    response={"H": complex(0.5, -0.5)}, response_uncertainty={"H": 1e-9},
                    settled=True, transient=0.0, settle_s=0.1, integration_s=0.2,
                    settle_blocks=3, flags={"clip": False}, extra={"repeats": np.int64(1)},
                    covariance=np.eye(1, dtype=complex), noise_floor={"x": 1e-10})


# -- the journal file ------------------------------------------------------------------


def records_bytes(path) -> list[bytes]:
    data = path.read_bytes()
    out, pos = [], 0
    while pos + 12 <= len(data):
        n, _ = struct.unpack_from("<QI", data, pos)
        out.append(data[pos + 12:pos + 12 + n])
        pos += 12 + n
    return out


def test_a_journal_starts_with_its_format_header_and_holds_json(tmp_path):
    path = tmp_path / "j.rec"
    with Journal(path) as j:
        assert j.empty
        assert not path.read_bytes()   # the header comes with the first record
        j.append({"record": "point", "point": point_to_dict(_small_point())})
        assert not j.empty
    payloads = records_bytes(path)
    assert json.loads(payloads[0]) == {"journal_format": JOURNAL_FORMAT,
                                       "sinelab": software_version()}
    assert all(p[:1] == b"{" for p in payloads)   # JSON, not a pickle (b"\x80")
    head, records = read_journal(path)
    assert head["journal_format"] == 2 and len(records) == 1
    assert_same_point(point_from_dict(records[0]["point"]), _small_point())
    assert journal_format(path) == 2 and holds_records(path)
    with Journal(path) as j:   # reopened: no second header
        assert not j.empty
        j.append({"k": 1})
    assert len(records_bytes(path)) == 3 and read_records(path)[1] == {"k": 1}


def test_a_header_without_records_is_an_empty_journal(tmp_path):
    path = tmp_path / "j.rec"
    with Journal(path) as j:
        j.append({"k": 0})
    first = records_bytes(path)[0]
    path.write_bytes(path.read_bytes()[:12 + len(first)])   # killed after the header
    assert not holds_records(path) and read_records(path) == []
    with Journal(path) as j:
        assert j.empty
        j.append({"k": 1})
    assert read_records(path) == [{"k": 1}]


def frame(payload: bytes) -> bytes:
    """One record as the journal frames it: length, crc32, payload."""
    import zlib

    return struct.pack("<QI", len(payload), zlib.crc32(payload)) + payload


def test_a_newer_format_or_a_foreign_file_is_refused_in_one_line(tmp_path):
    newer = tmp_path / "newer.rec"
    newer.write_bytes(frame(json.dumps({"journal_format": 3, "sinelab": "9.0"}).encode()))
    for call in (read_records, lambda p: Journal(p)):
        with pytest.raises(StoreError, match=r"format 3 \(sinelab 9.0\); this sinelab reads "
                                             r"formats 1, 2: upgrade sinelab"):
            call(newer)
    foreign = tmp_path / "foreign.rec"
    foreign.write_bytes(frame(b'{"hello": 1}'))
    with pytest.raises(StoreError, match="not a sinelab journal"):
        read_records(foreign)


# -- format 1 --------------------------------------------------------------------------


def legacy_journal(path, records) -> None:
    """A journal as sinelab 0.1.x wrote it: no header, each payload a protocol-5 pickle."""
    with open(path, "wb") as fh:
        for r in records:
            fh.write(frame(pickle.dumps(r, protocol=pickle.HIGHEST_PROTOCOL)))


def legacy_records():
    layout = SweepLayout(channels=(ChannelInfo("x", "V"),), responses=(ResponseSpec("H", "x/x"),),
                         flags=("excess_scatter",), harmonics=1, excitation_channel="x",
                         excitation_unit="V")
    return [{"record": "begin", "sweep": "s", "layout": layout, "attrs": {"a": "b"}},
            {"record": "floor", "summary": {"rms": [1.0, float("nan")]}},
            *({"record": "point", "point": _small_point(k)} for k in range(3))], layout


def test_format_1_reads_as_plain_data_and_upgrades_in_one_piece(tmp_path):
    path = tmp_path / "old.rec"
    recs, layout = legacy_records()
    legacy_journal(path, recs)
    with open(path, "ab") as fh:
        fh.write(b"\x99" * 30)   # a torn tail
    assert journal_format(path) == 1 and holds_records(path)
    head, got = read_journal(path)
    assert head == {"journal_format": 1, "sinelab": "0.1.x"}
    assert layout_from_dict(got[0]["layout"]) == layout
    assert got[1] == {"record": "floor", "summary": {"rms": [1.0, got[1]["summary"]["rms"][1]]}}
    for k in range(3):
        assert_same_point(point_from_dict(got[2 + k]["point"]), _small_point(k))
    with pytest.raises(StoreError, match=r"format 1 \(pickled, sinelab 0.1.x\).*upgrade"):
        Journal(path)

    assert upgrade(path) is True
    assert upgrade(path) is False   # format 2 already
    head, again = read_journal(path)
    assert head["journal_format"] == 2
    assert head["upgraded_from"] == {"journal_format": 1, "sinelab": "0.1.x"}
    assert_same(again, got)
    assert valid_length(path) == path.stat().st_size   # the torn tail is gone
    assert not list(tmp_path.glob(".old.rec.*.tmp"))
    with Journal(path) as j:
        j.append({"record": "end"})
    assert read_records(path)[-1] == {"record": "end"}


def test_format_1_refuses_every_class_it_never_held(tmp_path):
    """A pickle that would run a command: refused before anything is built."""
    marker = tmp_path / "ran"

    class Evil:
        def __reduce__(self):
            import os

            return (os.system, (f"touch {marker}",))

    path = tmp_path / "evil.rec"
    legacy_journal(path, [{"record": "begin"}, {"record": "point", "point": Evil()}])
    with pytest.raises(StoreError, match=r"refers to (posix|os|nt)\.system, which no sinelab "
                                         r"journal holds"):
        read_records(path)
    assert not marker.exists()


def test_unsynced_appends_of_plain_records_survive_a_sigkill(tmp_path):
    path = tmp_path / "j.rec"
    code = textwrap.dedent(f"""
        import os, signal
        import numpy as np
        from sinelab.data.journal import Journal
        j = Journal({str(path)!r}, sync_interval_s=3600.0)
        for k in range(20):
            j.append({{"k": k, "a": np.full(3, np.nan), "z": complex(k, -k)}})
        os.kill(os.getpid(), signal.SIGKILL)
    """)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == -9, proc.stderr
    recs = read_records(path)
    assert [r["k"] for r in recs] == list(range(20))
    assert all(np.isnan(r["a"]).all() and r["z"] == complex(r["k"], -r["k"]) for r in recs)
