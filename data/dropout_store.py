"""Dropout levels (predicted and measured) in the sinelab HDF5 file: write once, read back.

A dropout study is one group under ``/dropout`` of the same file format as the sweeps and
simulations (:mod:`sinelab.data.store`, format version 1; a file may hold any mix)::

    /dropout/<name>/
        attrs: kind = "dropout", created_index, variants_json (["nominal", "low_gain",
               "high_gain"], those present), limit_codes_json ({"none": 0, "track": 1,
               "saturation": 2}), and every metadata entry of the DropoutDataset: text and
               numbers as they are, other values as JSON in "<key>_json" (from
               sweep dropout: config_toml, config_json, instrument_json, description,
               model_kind, saturation, e_max_m, o_sat_n, periods, ramp_periods, rtol,
               software_version, created_utc)
        frequency_hz              (n,)  float64  Hz
        <levels of the nominal drive, below>
        low_gain/                 the same levels for the linear low-gain limit (alpha = 0)
        high_gain/                ... and for the high-gain limit (gain alpha, no dead zone)

    levels (every dataset has a units attribute; the limit codes also carry codes_json):
        i_drop_predicted          (n,)  float64  N    achievable force amplitude (eqs. 14-15)
        i_track_predicted         (n,)  float64  N    e_max / |PS(D(e_max))| (eq. 14)
        i_sat_predicted           (n,)  float64  N    force amplitude at which |o| = o_sat
        o_hat_predicted           (n,)  float64  N    |C(D(e_max))| e_max (eq. 15)
        gain_predicted            (n,)  float64  1    describing-function gain D used
        limit_predicted           (n,)  int8          code: track | saturation
        -- only when the time-domain search ran for this variant --
        i_drop_measured           (n,)  float64  N    geometric mean of the final bracket
        i_drop_measured_lo, _hi   (n,)  float64  N    largest amplitude that kept track,
                                                      smallest that did not (NaN: none)
        limit_measured            (n,)  int8          code of the limit that fired first
        trials                    (n,)  int64   1     simulations run

The file is written atomically like :mod:`sinelab.data.timeseries`: into a temporary file in
the same folder, renamed over the target when complete (appending copies the file first).
Metadata attributes are written and read by :mod:`sinelab.data.attributes`; the study's name
follows :func:`sinelab.data.validate.check_name`.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from sinelab.data.attributes import attr_value, json_attr, read_metadata, write_metadata
from sinelab.data.errors import ConfigError, StoreError
from sinelab.data.validate import check_name

GROUP = "dropout"
#: the gain settings a study may hold, in order
VARIANTS = ("nominal", "low_gain", "high_gain")
#: limit names and their integer codes in the file
LIMIT_CODES = {"none": 0, "track": 1, "saturation": 2}
_PREDICTED = ("i_drop_predicted", "i_track_predicted", "i_sat_predicted", "o_hat_predicted",
              "gain_predicted")
_MEASURED = ("i_drop_measured", "i_drop_measured_lo", "i_drop_measured_hi")
_UNITS = {"i_drop_predicted": "N", "i_track_predicted": "N", "i_sat_predicted": "N",
          "o_hat_predicted": "N", "gain_predicted": "1", "i_drop_measured": "N",
          "i_drop_measured_lo": "N", "i_drop_measured_hi": "N", "trials": "1",
          "limit_predicted": "1", "limit_measured": "1"}


def _readonly(a, dtype=float) -> np.ndarray:
    a = np.array(a, dtype=dtype, copy=True)
    a.setflags(write=False)
    return a


def _limits(what: str, values, n: int) -> tuple[str, ...]:
    out = tuple(str(v) for v in values)
    if len(out) != n:
        raise ConfigError(f"{what}: {len(out)} entries, expected {n} (one per frequency)")
    bad = [v for v in out if v not in LIMIT_CODES]
    if bad:
        raise ConfigError(f"{what} contains {bad[0]!r}: must be one of "
                          + ", ".join(repr(k) for k in LIMIT_CODES))
    return out


@dataclass(frozen=True, eq=False)
class DropoutLevels:
    """Dropout levels of one gain setting, one entry per frequency (arrays shape (n,)).

    Parameters
    ----------
    i_drop_predicted, i_track_predicted, i_sat_predicted, o_hat_predicted : ndarray
        Forces in N (see the module docstring).
    gain_predicted : ndarray
        Describing-function gain ``D`` the prediction used (1).
    limit_predicted : tuple of str
        ``"track"`` or ``"saturation"`` per frequency.
    i_drop_measured, i_drop_measured_lo, i_drop_measured_hi : ndarray or None
        Time-domain dropout level and its final bracket, N (None: not searched; NaN: the
        search found no bracket there).
    limit_measured : tuple of str or None
        The limit that fired first at ``i_drop_measured_hi`` (``"none"``: none fired).
    trials : ndarray of int or None
        Simulations the search ran per frequency.
    """

    i_drop_predicted: np.ndarray
    i_track_predicted: np.ndarray
    i_sat_predicted: np.ndarray
    o_hat_predicted: np.ndarray
    gain_predicted: np.ndarray
    limit_predicted: tuple[str, ...]
    i_drop_measured: np.ndarray | None = None
    i_drop_measured_lo: np.ndarray | None = None
    i_drop_measured_hi: np.ndarray | None = None
    limit_measured: tuple[str, ...] | None = None
    trials: np.ndarray | None = None

    def __post_init__(self) -> None:
        n = np.asarray(self.i_drop_predicted).shape[0] if np.ndim(self.i_drop_predicted) else -1
        for key in _PREDICTED:
            a = np.asarray(getattr(self, key), dtype=float)
            if a.ndim != 1 or a.shape[0] != n:
                raise ConfigError(f"{key}: shape {a.shape}, expected ({n},)")
            object.__setattr__(self, key, _readonly(a))
        object.__setattr__(self, "limit_predicted",
                           _limits("limit_predicted", self.limit_predicted, n))
        given = [k for k in (*_MEASURED, "limit_measured", "trials")
                 if getattr(self, k) is not None]
        if given and len(given) != len(_MEASURED) + 2:
            missing = sorted(set((*_MEASURED, "limit_measured", "trials")) - set(given))
            raise ConfigError(f"{missing[0]}: measured levels need all of i_drop_measured, "
                              "its bracket, limit_measured and trials")
        if given:
            for key in _MEASURED:
                a = np.asarray(getattr(self, key), dtype=float)
                if a.shape != (n,):
                    raise ConfigError(f"{key}: shape {a.shape}, expected ({n},)")
                object.__setattr__(self, key, _readonly(a))
            object.__setattr__(self, "limit_measured",
                               _limits("limit_measured", self.limit_measured, n))
            t = np.asarray(self.trials)
            if t.shape != (n,) or not np.issubdtype(t.dtype, np.integer):
                raise ConfigError(f"trials: must be an integer array of shape ({n},)")
            object.__setattr__(self, "trials", _readonly(t, np.int64))

    @property
    def measured(self) -> bool:
        """Whether the time-domain search ran for this gain setting."""
        return self.i_drop_measured is not None

    def __len__(self) -> int:
        return self.i_drop_predicted.shape[0]


@dataclass(frozen=True, eq=False)
class DropoutDataset:
    """A dropout study: predicted and measured dropout levels per frequency.

    Parameters
    ----------
    name : str
    frequency_hz : ndarray, shape (n,)
        Excitation frequencies, Hz, ascending.
    levels : dict of str to DropoutLevels
        ``"nominal"`` (required), optionally ``"low_gain"`` and ``"high_gain"``.
    metadata : dict
        Provenance (``config_toml``, ``instrument``, ``model_kind``, ``e_max_m``,
        ``o_sat_n``, ``software_version``, ``created_utc``, ...).
    """

    name: str
    frequency_hz: np.ndarray
    levels: Mapping[str, DropoutLevels]
    metadata: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        check_name(self.name)
        f = np.asarray(self.frequency_hz, dtype=float)
        if f.ndim != 1 or f.size == 0 or not np.all(np.isfinite(f)) or not np.all(f > 0):
            raise ConfigError("frequency_hz: must be a non-empty 1-D array of frequencies > 0 "
                              "(Hz)")
        if "nominal" not in self.levels:
            raise ConfigError("levels: needs 'nominal'")
        levels = {}
        for key in VARIANTS:
            if key in self.levels:
                lv = self.levels[key]
                if len(lv) != f.size:
                    raise ConfigError(f"levels[{key!r}]: {len(lv)} frequencies, expected "
                                      f"{f.size}")
                levels[key] = lv
        extra = sorted(set(self.levels) - set(VARIANTS))
        if extra:
            raise ConfigError(f"levels[{extra[0]!r}]: unknown variant; allowed: "
                              + ", ".join(VARIANTS))
        object.__setattr__(self, "frequency_hz", _readonly(f))
        object.__setattr__(self, "levels", levels)
        object.__setattr__(self, "metadata", dict(self.metadata))

    def __len__(self) -> int:
        return self.frequency_hz.size

    @property
    def nominal(self) -> DropoutLevels:
        return self.levels["nominal"]

    def improvement(self, *, measured: bool = True, over: str = "low_gain",
                    of: str = "nominal") -> np.ndarray:
        """Dropout improvement ratio per frequency: ``i_drop(of) / i_drop(over)``.

        ``measured`` False uses the predicted levels.
        """
        for key in (of, over):
            if key not in self.levels:
                raise ConfigError(f"variant {key!r} is not in dropout study {self.name!r}; "
                                  "present: " + ", ".join(self.levels))
        a, b = self.levels[of], self.levels[over]
        if measured:
            if not (a.measured and b.measured):
                raise ConfigError(f"dropout study {self.name!r}: {of if not a.measured else over}"
                                  " has no measured levels (compare_linear = true searches "
                                  "the linear limits)")
            return a.i_drop_measured / b.i_drop_measured
        return a.i_drop_predicted / b.i_drop_predicted


# -- writing ---------------------------------------------------------------------------

def _write_levels(g, lv: DropoutLevels) -> None:
    def put(key, data, dtype):
        d = g.create_dataset(key, data=data, dtype=dtype)
        d.attrs["units"] = _UNITS[key]
        return d

    for key in _PREDICTED:
        put(key, getattr(lv, key), "f8")
    d = put("limit_predicted", [LIMIT_CODES[v] for v in lv.limit_predicted], "i1")
    d.attrs["codes_json"] = json.dumps(LIMIT_CODES)
    if lv.measured:
        for key in _MEASURED:
            put(key, getattr(lv, key), "f8")
        d = put("limit_measured", [LIMIT_CODES[v] for v in lv.limit_measured], "i1")
        d.attrs["codes_json"] = json.dumps(LIMIT_CODES)
        put("trials", lv.trials, "i8")


def _write_group(h5, ds: DropoutDataset, created_utc: str, software: str, where) -> None:
    root = h5.require_group(GROUP)
    if ds.name in root:
        raise StoreError(f"{where}: already holds dropout study {ds.name!r}; give the config "
                         "another name or write to another file")
    g = root.create_group(ds.name)
    meta = dict(ds.metadata)
    meta.setdefault("created_utc", created_utc)
    meta.setdefault("software_version", software)
    write_metadata(g.attrs, meta, skip=("kind", "created_index", "variants", "limit_codes"))
    g.attrs["kind"] = "dropout"
    g.attrs["created_index"] = len(root) - 1
    g.attrs["variants_json"] = json.dumps(list(ds.levels))
    g.attrs["limit_codes_json"] = json.dumps(LIMIT_CODES)
    d = g.create_dataset("frequency_hz", data=ds.frequency_hz, dtype="f8")
    d.attrs["units"] = "Hz"
    for key, lv in ds.levels.items():
        _write_levels(g if key == "nominal" else g.create_group(key), lv)


def write_dropout(path, ds: DropoutDataset, *, append: bool = False,
                  overwrite: bool = False) -> None:
    """Write ``ds`` as ``/dropout/<ds.name>`` of a sinelab HDF5 file, atomically.

    Parameters
    ----------
    path : str or Path
    ds : DropoutDataset
    append : bool
        Add to an existing sinelab file (what it holds is kept; the name must be new).
    overwrite : bool
        Replace an existing file. Without ``append`` or ``overwrite`` an existing file is
        refused.

    Raises
    ------
    StoreError
        The file exists (and neither flag), is not a sinelab file, the folder is missing,
        or the name is taken.
    """
    from sinelab.data.store import software_version, utc_now, write_store_atomically

    out = Path(path)
    check_dropout_target(out, ds.name, append=append, overwrite=overwrite)
    write_store_atomically(out, lambda store: _write_group(store.file, ds, utc_now(),
                                                     software_version(), out), append=append)


def check_dropout_target(path, name: str, *, append: bool = False,
                         overwrite: bool = False) -> None:
    """Refuse, before anything is simulated, a target :func:`write_dropout` would refuse."""
    from sinelab.data.store import check_target

    check_target(path, name, dropout_names, "dropout study", append=append, overwrite=overwrite)


# -- reading ---------------------------------------------------------------------------

def dropout_names(h5) -> list[str]:
    """Dropout study names of an open h5py file, in the order they were written."""
    if GROUP not in h5:
        return []
    g = h5[GROUP]
    return sorted(g, key=lambda n: g[n].attrs.get("created_index", 0))


def _codes_to_names(d) -> tuple[str, ...]:
    codes = json_attr(d.attrs, "codes_json", LIMIT_CODES)
    names = {int(v): k for k, v in codes.items()}
    return tuple(names.get(int(c), "none") for c in d[()])


def _read_levels(g) -> DropoutLevels:
    kw: dict[str, Any] = {k: np.asarray(g[k][()], dtype=float) for k in _PREDICTED}
    kw["limit_predicted"] = _codes_to_names(g["limit_predicted"])
    if "i_drop_measured" in g:
        for k in _MEASURED:
            kw[k] = np.asarray(g[k][()], dtype=float)
        kw["limit_measured"] = _codes_to_names(g["limit_measured"])
        kw["trials"] = np.asarray(g["trials"][()], dtype=np.int64)
    return DropoutLevels(**kw)


def _read(g, name: str) -> DropoutDataset:
    meta = read_metadata(g.attrs)
    variants = meta.pop("variants", None) or ["nominal"]
    meta.pop("limit_codes", None)
    levels = {v: _read_levels(g if v == "nominal" else g[v]) for v in variants}
    return DropoutDataset(name=name, frequency_hz=np.asarray(g["frequency_hz"][()]),
                          levels=levels, metadata=meta)


def read_dropout(path, name: str | None = None) -> DropoutDataset:
    """One dropout study of a sinelab HDF5 file; ``name`` may be omitted when there is one."""
    from sinelab.data.store import Store

    with Store(path, "r") as s:
        names = dropout_names(s.file)
        if name is None:
            if len(names) != 1:
                raise StoreError(f"{path}: holds {len(names)} dropout studies "
                                 f"({', '.join(names) or 'none'}); name one")
            name = names[0]
        if name not in names:
            raise StoreError(f"dropout study {name!r} is not in {path}; dropout studies: "
                             + (", ".join(names) or "none"))
        return _read(s.file[GROUP][name], name)


def dropout_summaries(h5) -> list[dict[str, Any]]:
    """One dict per dropout study of an open h5py file (for ``sweep show``): name,
    frequencies, their range, the variants and which of them were measured."""
    out = []
    for n in dropout_names(h5):
        g = h5[GROUP][n]
        f = np.asarray(g["frequency_hz"][()])
        variants = json_attr(g.attrs, "variants_json", ["nominal"])
        measured = [v for v in variants
                    if "i_drop_measured" in (g if v == "nominal" else g[v])]
        out.append({
            "name": n,
            "kind": "dropout",
            "points": int(f.size),
            "start_hz": float(f.min()) if f.size else math.nan,
            "stop_hz": float(f.max()) if f.size else math.nan,
            "variants": variants,
            "measured": measured,
            "model_kind": str(attr_value(g.attrs.get("model_kind", ""))),
            "created_utc": str(attr_value(g.attrs.get("created_utc", ""))),
        })
    return out
