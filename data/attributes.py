"""HDF5 attributes as plain Python values: a group's metadata written and read back.

The one set of attribute helpers of the sinelab file (:mod:`sinelab.data.timeseries`,
:mod:`sinelab.data.dropout_store`). A metadata entry is stored as an attribute of its own
name when it is text, a bool or a number, and as JSON text under ``"<key>_json"`` otherwise
(lists, tables, None); keys listed in ``json_keys`` are JSON under their own name (the
simulation's ``scenario``). :func:`read_metadata` is the inverse::

    write_metadata(group.attrs, {"note": "x", "scenario": {...}, "record": ["e"]},
                   json_keys=("scenario",))
    # attrs: note = "x", scenario = '{...}', record_json = '["e"]'
    read_metadata(group.attrs, json_keys=("scenario",))
    # {"note": "x", "scenario": {...}, "record": ["e"]}

Names of groups and datasets are checked by :func:`sinelab.data.validate.check_name`.
"""

from __future__ import annotations

import json
from typing import Any, Collection, Mapping, MutableMapping

import numpy as np

#: the values an attribute holds as they are (everything else is stored as JSON)
PLAIN_TYPES = (str, bool, int, float, np.integer, np.floating, np.bool_)
#: the suffix of a key whose value is stored as JSON text
JSON_SUFFIX = "_json"


def attr_value(value: Any) -> Any:
    """An HDF5 attribute as a plain Python value (str, list, int, float, bool)."""
    if isinstance(value, bytes):
        return value.decode()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value


def write_attr(attrs: MutableMapping[str, Any], key: str, value: Any, *,
               as_json: bool = False) -> None:
    """Store one metadata entry: plain values as they are, others (or every value, with
    ``as_json``) as JSON text, under ``key + "_json"`` unless ``as_json``."""
    if as_json:
        attrs[key] = json.dumps(value, default=str)
    elif isinstance(value, PLAIN_TYPES):
        attrs[key] = value
    else:
        attrs[key + JSON_SUFFIX] = json.dumps(value, default=str)


def write_metadata(attrs: MutableMapping[str, Any], metadata: Mapping[str, Any], *,
                   skip: Collection[str] = (), json_keys: Collection[str] = ()) -> None:
    """Store every entry of ``metadata`` (in its order) but those in ``skip``, by
    :func:`write_attr`; the keys in ``json_keys`` as JSON under their own name."""
    for key, value in metadata.items():
        if key not in skip:
            write_attr(attrs, key, value, as_json=key in json_keys)


def read_metadata(attrs: Mapping[str, Any], *, json_keys: Collection[str] = ()) -> dict[str, Any]:
    """The metadata :func:`write_metadata` stored: ``"<key>_json"`` attributes (and the
    keys in ``json_keys``) parsed from JSON, the others as plain values."""
    meta: dict[str, Any] = {}
    for key, raw in attrs.items():
        value = attr_value(raw)
        if key in json_keys:
            meta[key] = json.loads(value)
        elif key.endswith(JSON_SUFFIX):
            meta[key[:-len(JSON_SUFFIX)]] = json.loads(value)
        else:
            meta[key] = value
    return meta


def json_attr(attrs: Mapping[str, Any], key: str, default: Any) -> Any:
    """The JSON attribute ``key`` parsed (``default``, a Python value, when it is absent)."""
    raw = attrs.get(key)
    return default if raw is None else json.loads(attr_value(raw))
