"""Time series (simulations) in the sinelab HDF5 file: write once, read back.

A simulation is one group under ``/simulations`` of the same file format as the sweeps
(:mod:`sinelab.data.store`, format version 1; a file may hold sweeps, simulations or both)::

    /simulations/<name>/
        attrs: kind = "simulation", created_index, scenario (JSON), scenario_kind,
               channel_order_json, and every metadata entry of the TimeSeries: text and
               numbers as they are, other values as JSON in "<key>_json"
               (sinelab.data.attributes; from sweep simulate: config_toml, config_json,
               instrument_json, description, software_version, created_utc,
               sample_rate_hz, settle_s, channel, settle_flags_json,
               flag_resolution_samples)
        time_s                  (n,)  float64  s         t = 0 at the first recorded sample
        channels/<ch>           (n,)  float64  attrs: units
        flags/<flag>            (n,)  bool     attrs: first_s (NaN: never), units = "1"
        flags                   attrs: resolution_samples (1: exact per sample; B: the
                                flag was raised somewhere in a block of B samples)

The file is written once, atomically: into a temporary file in the same folder that is
renamed over the target when complete (appending copies the existing file first), so no
half-written file is ever visible. Names (of the simulation, its channels and flags) follow
:func:`sinelab.data.validate.check_name`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from sinelab.data.attributes import attr_value, json_attr, read_metadata, write_metadata
from sinelab.data.errors import ConfigError, StoreError
from sinelab.data.validate import check_name

GROUP = "simulations"
#: metadata stored as JSON under its own name (not "<key>_json")
_JSON_KEYS = ("scenario",)


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.array(a, copy=True)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class TimeSeries:
    """Sampled signals of one simulation run.

    Parameters
    ----------
    name : str
    time_s : ndarray, shape (n,)
        Sample times in s, increasing; 0 at the first recorded sample.
    channels : dict of str to ndarray, shape (n,)
        One float64 array per recorded channel, in the channel's unit (insertion order is
        the recording order).
    units : dict of str to str
        Unit of every channel.
    flags : dict of str to ndarray of bool, shape (n,)
        Instrument events per sample (``"saturated"``, ``"track_loss"``); at the resolution
        ``metadata["flag_resolution_samples"]``.
    metadata : dict
        Provenance: ``scenario`` (dict, with ``kind``), ``instrument`` (the instrument's
        description), ``config_toml``, ``sample_rate_hz``, ``software_version``, ...
    """

    name: str
    time_s: np.ndarray
    channels: Mapping[str, np.ndarray]
    units: Mapping[str, str]
    flags: Mapping[str, np.ndarray] = field(default_factory=dict)
    metadata: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        check_name(self.name)
        t = np.asarray(self.time_s, dtype=float)
        if t.ndim != 1 or t.size == 0 or not np.all(np.isfinite(t)):
            raise ConfigError(f"time_s: must be a non-empty 1-D array of finite times (s), "
                              f"got shape {t.shape}")
        if t.size > 1 and not np.all(np.diff(t) > 0):
            raise ConfigError("time_s: must be strictly increasing")
        n = t.size
        channels = {}
        for name, a in self.channels.items():
            check_name(name, "channel")
            a = np.asarray(a, dtype=float)
            if a.shape != (n,):
                raise ConfigError(f"channel {name!r}: shape {a.shape}, expected ({n},) like "
                                  "time_s")
            if name not in self.units:
                raise ConfigError(f"channel {name!r}: has no entry in units")
            channels[str(name)] = _readonly(a)
        for name, unit in self.units.items():
            if not isinstance(unit, str) or "\x00" in unit:
                raise ConfigError(f"units[{name!r}] = {unit!r}: must be text without NUL")
        flags = {}
        for name, a in self.flags.items():
            check_name(name, "flag")
            a = np.asarray(a)
            if a.shape != (n,) or a.dtype != bool:
                raise ConfigError(f"flag {name!r}: must be a bool array of shape ({n},), got "
                                  f"{a.dtype} {a.shape}")
            flags[str(name)] = _readonly(a)
        object.__setattr__(self, "time_s", _readonly(t))
        object.__setattr__(self, "channels", channels)
        object.__setattr__(self, "units", {k: str(self.units[k]) for k in channels})
        object.__setattr__(self, "flags", flags)
        object.__setattr__(self, "metadata", dict(self.metadata))

    def __len__(self) -> int:
        return self.time_s.size

    @property
    def sample_rate_hz(self) -> float:
        if "sample_rate_hz" in self.metadata:
            return float(self.metadata["sample_rate_hz"])
        return float((len(self) - 1) / (self.time_s[-1] - self.time_s[0])) if len(self) > 1 \
            else math.nan

    @property
    def duration_s(self) -> float:
        """Recorded length: samples / sample rate."""
        return len(self) / self.sample_rate_hz

    @property
    def scenario(self) -> dict:
        return dict(self.metadata.get("scenario", {}))

    def channel(self, name: str) -> np.ndarray:
        if name not in self.channels:
            raise ConfigError(f"channel {name!r} is not in simulation {self.name!r}; channels: "
                              + ", ".join(self.channels))
        return self.channels[name]

    def first_flagged_s(self) -> dict[str, float]:
        """For each flag that fired: the time of its first flagged sample (s)."""
        return {k: float(self.time_s[np.argmax(v)]) for k, v in self.flags.items() if v.any()}


# -- writing ---------------------------------------------------------------------------

def _write_group(h5, ts: TimeSeries, created_utc: str, software: str, where) -> None:
    sims = h5.require_group(GROUP)
    if ts.name in sims:
        raise StoreError(f"{where}: already holds simulation {ts.name!r}; give the config "
                         "another name or write to another file")
    g = sims.create_group(ts.name)
    meta = dict(ts.metadata)
    meta.setdefault("created_utc", created_utc)
    meta.setdefault("software_version", software)
    meta["channel_order"] = list(ts.channels)
    write_metadata(g.attrs, meta, skip=("kind", "created_index"), json_keys=_JSON_KEYS)
    g.attrs["kind"] = "simulation"
    g.attrs["created_index"] = len(sims) - 1
    if isinstance(meta.get("scenario"), Mapping) and "kind" in meta["scenario"]:
        g.attrs["scenario_kind"] = str(meta["scenario"]["kind"])
    d = g.create_dataset("time_s", data=ts.time_s, dtype="f8")
    d.attrs["units"] = "s"
    cg = g.create_group("channels")
    for name, a in ts.channels.items():
        d = cg.create_dataset(name, data=a, dtype="f8")
        d.attrs["units"] = ts.units[name]
    fg = g.create_group("flags")
    fg.attrs["resolution_samples"] = int(meta.get("flag_resolution_samples", 1))
    first = ts.first_flagged_s()
    for name, a in ts.flags.items():
        d = fg.create_dataset(name, data=a, dtype="?")
        d.attrs["units"] = "1"
        d.attrs["first_s"] = first.get(name, math.nan)


def write_simulation(path, ts: TimeSeries, *, append: bool = False,
                     overwrite: bool = False) -> None:
    """Write ``ts`` as ``/simulations/<ts.name>`` of a sinelab HDF5 file, atomically.

    Parameters
    ----------
    path : str or Path
    ts : TimeSeries
    append : bool
        Add to an existing sinelab file (its sweeps and simulations are kept; the name must
        be new there).
    overwrite : bool
        Replace an existing file. Without ``append`` or ``overwrite`` an existing file is
        refused.

    Raises
    ------
    StoreError
        The file exists (and neither flag), is not a sinelab file, the folder is missing, or
        the name is taken.
    """
    from sinelab.data.store import software_version, utc_now, write_store_atomically

    out = Path(path)
    check_simulation_target(out, ts.name, append=append, overwrite=overwrite)
    write_store_atomically(out, lambda store: _write_group(store.file, ts, utc_now(),
                                                     software_version(), out), append=append)


def check_simulation_target(path, name: str, *, append: bool = False,
                            overwrite: bool = False) -> None:
    """Refuse, before anything is simulated, a target :func:`write_simulation` would refuse."""
    from sinelab.data.store import check_target

    check_target(path, name, simulation_names, "simulation", append=append, overwrite=overwrite)


# -- reading ---------------------------------------------------------------------------

def simulation_names(h5) -> list[str]:
    """Simulation names of an open h5py file, in the order they were written."""
    if GROUP not in h5:
        return []
    g = h5[GROUP]
    return sorted(g, key=lambda n: g[n].attrs.get("created_index", 0))


def _read(g, name: str) -> TimeSeries:
    meta = read_metadata(g.attrs, json_keys=_JSON_KEYS)
    order = meta.pop("channel_order", None) or list(g["channels"])
    channels = {c: np.asarray(g["channels"][c][()]) for c in order}
    units = {c: attr_value(g["channels"][c].attrs.get("units", "")) for c in order}
    flags = {f: np.asarray(g["flags"][f][()], dtype=bool) for f in g["flags"]} \
        if "flags" in g else {}
    if "flags" in g:
        meta["flag_resolution_samples"] = int(g["flags"].attrs.get("resolution_samples", 1))
    return TimeSeries(name=name, time_s=np.asarray(g["time_s"][()]), channels=channels,
                      units=units, flags=flags, metadata=meta)


def read_simulation(path, name: str | None = None) -> TimeSeries:
    """One simulation of a sinelab HDF5 file; ``name`` may be omitted when there is one."""
    from sinelab.data.store import Store

    with Store(path, "r") as s:
        names = simulation_names(s.file)
        if name is None:
            if len(names) != 1:
                raise StoreError(f"{path}: holds {len(names)} simulations "
                                 f"({', '.join(names) or 'none'}); name one")
            name = names[0]
        if name not in names:
            raise StoreError(f"simulation {name!r} is not in {path}; simulations: "
                             + (", ".join(names) or "none"))
        return _read(s.file[GROUP][name], name)


def simulation_summaries(h5) -> list[dict[str, Any]]:
    """One dict per simulation of an open h5py file: name, scenario kind, duration,
    sample rate, channels, and the flags that fired (flag -> first time, s)."""
    out = []
    for n in simulation_names(h5):
        g = h5[GROUP][n]
        t = g["time_s"]
        fs = float(attr_value(g.attrs.get("sample_rate_hz", math.nan)))
        channels = json_attr(g.attrs, "channel_order_json", list(g["channels"]))
        fired = {}
        for f in g["flags"] if "flags" in g else []:
            first = float(g["flags"][f].attrs.get("first_s", math.nan))
            if math.isfinite(first):
                fired[f] = first
        out.append({
            "name": n,
            "kind": "simulation",
            "scenario_kind": str(attr_value(g.attrs.get("scenario_kind", "?"))),
            "samples": int(t.shape[0]),
            "duration_s": t.shape[0] / fs if fs > 0 else math.nan,
            "sample_rate_hz": fs,
            "channels": channels,
            "flags_fired": fired,
            "created_utc": str(attr_value(g.attrs.get("created_utc", ""))),
        })
    return out
