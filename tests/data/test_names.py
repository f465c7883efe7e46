"""The one name rule (sinelab.data.validate.check_name) and the HDF5 attribute helpers
(sinelab.data.attributes) that the simulation and dropout stores share."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sinelab.data.attributes import (attr_value, json_attr, read_metadata, write_attr,
                                     write_metadata)
from sinelab.data.errors import ConfigError
from sinelab.data.validate import check_name

GOOD = ["a", "cd-40hz", "sweep_1.up", "A.B-c_9", "...x", "-", "_"]
BAD = ["", ".", "..", "...", "a/b", "/a", "a b", "a\x00", "ü", "a:b", "tab\t", None, 5, b"a"]


@pytest.mark.parametrize("name", GOOD)
def test_names_of_letters_digits_and_underscore_dot_dash_pass(name):
    assert check_name(name) == name


@pytest.mark.parametrize("name", BAD)
def test_other_names_are_refused_in_one_line_naming_the_key(name):
    with pytest.raises(ConfigError) as info:
        check_name(name, "variant[2].name")
    msg = str(info.value)
    assert msg.startswith(f"variant[2].name = {name!r}: ") and "\n" not in msg
    assert "letters, digits" in msg


@settings(max_examples=200, deadline=None)
@given(st.text(max_size=8))
def test_every_accepted_name_is_one_hdf5_path_component(tmp_path_factory, name):
    """An accepted name is a group name h5py stores and gives back unchanged; the rule is
    the character set, not only dots, not empty."""
    allowed = set("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_.-")
    expected = bool(name) and set(name) <= allowed and set(name) != {"."}
    try:
        check_name(name)
        ok = True
    except ConfigError:
        ok = False
    assert ok == expected
    if ok:
        path = tmp_path_factory.mktemp("n") / "n.h5"
        with h5py.File(path, "w") as f:
            f.create_group(name)
        with h5py.File(path, "r") as f:
            assert list(f) == [name]


def test_metadata_round_trip_through_hdf5(tmp_path):
    meta = {"note": "ü", "count": 3, "ratio": 0.25, "on": True, "np_int": np.int64(7),
            "record": ["e", "o"], "nested": {"a": None, "b": [1, 2]}, "nothing": None,
            "scenario": {"kind": "sine", "f_hz": 40.0}, "kind": "skipped"}
    path = tmp_path / "m.h5"
    with h5py.File(path, "w") as f:
        g = f.create_group("g")
        write_metadata(g.attrs, meta, skip=("kind",), json_keys=("scenario",))
    with h5py.File(path, "r") as f:
        attrs = f["g"].attrs
        # plain values as they are, others as JSON under <key>_json, json_keys under their name
        assert set(attrs) == {"note", "count", "ratio", "on", "np_int", "record_json",
                              "nested_json", "nothing_json", "scenario"}
        assert json.loads(attr_value(attrs["scenario"])) == meta["scenario"]
        back = read_metadata(attrs, json_keys=("scenario",))
        assert json_attr(attrs, "record_json", None) == ["e", "o"]
        assert json_attr(attrs, "absent_json", ["default"]) == ["default"]
    expected = {k: v for k, v in meta.items() if k != "kind"}
    expected["np_int"] = 7
    assert back == expected
    assert type(back["count"]) is int and type(back["on"]) is bool


def test_attr_value_gives_plain_python_values():
    assert attr_value(b"text") == "text"
    assert attr_value(np.float64(1.5)) == 1.5 and type(attr_value(np.float64(1.5))) is float
    assert attr_value(np.array([1, 2])) == [1, 2]
    assert attr_value("x") == "x"


def test_write_attr_as_json_keeps_the_key():
    attrs: dict = {}
    write_attr(attrs, "scenario", {"kind": "shock"}, as_json=True)
    write_attr(attrs, "table", {"kind": "shock"})
    write_attr(attrs, "text", "plain")
    assert attrs == {"scenario": '{"kind": "shock"}', "table_json": '{"kind": "shock"}',
                     "text": "plain"}
