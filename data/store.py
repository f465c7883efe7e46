"""The HDF5 store of sweeps: a documented, versioned layout readable with plain h5py.

Layout, format version 1 (every quantity carries a ``units`` attribute)::

    /                               format = "sinelab", format_version = 1, created_utc;
                                    NX_class = "NXroot", default = "sweeps/<first sweep>"
    /sweeps/<name>/                 one group per sweep (an up-down run writes two)
    /simulations/<name>/            time series: see sinelab.data.timeseries
        attrs: kind ("measurement" | "prediction"), status ("partial" | "complete"),
               direction, points_planned, points_written, sample_rate_hz,
               excitation_channel, harmonic_orders, software_version, host, started_utc,
               finished_utc, config_toml, config_json, instrument_json;
               NX_class = "NXentry", default = "responses/<first response>"
        frequency_hz                (n,)        float64   Hz; dimension scale of every
                                                          per-point dataset (dimension 0)
        harmonic                    (H+1,)      int64     axis: the orders 1 .. H+1
        channel_a, channel_b        (C,)        string    axes of covariance (channel names)
        amplitude                   (n,)        float64   unit of the excitation channel
        channels/<ch>/phasor        (n, H+1)    complex128  order 1 (fundamental) first
        channels/<ch>/uncertainty   (n, H+1)    float64   standard uncertainty
        channels/<ch>/dc, noise_rms (n,)        float64   channel unit
        channels/<ch>/thd           (n,)        float64   ratio
        channels/<ch>/snr_db        (n,)        float64   dB
        responses/<r>/value         (n,)        complex128  attrs: expression, units
        responses/<r>/uncertainty   (n,)        float64
        responses/<r>/frequency_hz  hard link to frequency_hz; the group is a NeXus NXdata:
                                    signal = "value", axes = ["frequency_hz"]
        diagnostics/settled         (n,)        bool
        diagnostics/transient       (n,)        float64   relative transient left (estimate)
        diagnostics/settle_s, integration_s (n,) float64  s
        diagnostics/settle_blocks   (n,)        int64
        diagnostics/flags/<flag>    (n,)        bool      instrument events, excess_scatter
        covariance                  (n, C, C)   complex128
        noise_floor/                attrs: duration_s, samples, channels
            rms, psd                (C,), (C, m) float64  axes channel (C,), frequency_hz (m,)
    /campaign/                      a campaign's file (sinelab.sweep.campaign): attrs name,
                                    campaign_toml, campaign_path, description, predict,
                                    software_version, updated_utc
        index/<column>              one row per sweep: variant, sweep, status, params (JSON
                                    of the variant's overrides), started_utc, finished_utc
                                    (strings); points, planned (int64)

Points are appended as they are measured: rows are written, then ``points_written`` is
raised and the file flushed, at once for the first point and then whenever
``flush_interval_s`` (0.25 s) of wall time has passed since the last write, and always when
the sweep ends or is interrupted (a slow hardware point is written the moment it is done;
a fast simulation is written in batches, since each HDF5 write costs ~0.1 ms). Datasets are created at the planned length (unwritten rows
hold the fill value: NaN, false or 0) and cut to ``points_written`` when the sweep ends.
A reader trusts only the first ``points_written`` rows, so a sweep cut short by Ctrl-C or a
crash keeps every completed point, and its ``status`` stays ``partial``. Complex values are stored as h5py's native
compound ``(r, i)`` type, which h5py reads back as complex.

Generic readers (no sinelab needed): the axes are HDF5 dimension scales (h5py
``ds.dims[0][0]`` is the sweep's ``frequency_hz``; ``harmonic`` is dimension 1 of the
``(n, H+1)`` datasets, ``channel_a`` / ``channel_b`` dimensions 1 and 2 of ``covariance``),
so netCDF readers see named dimensions, one group at a time, without ``phony_dims``::

    xr.open_dataset(path, group="sweeps/<name>/responses/<r>", engine="h5netcdf")
    # value (complex128), uncertainty against the coordinate frequency_hz
    xr.open_dataset(path, group="sweeps/<name>", engine="h5netcdf")
    # amplitude, covariance; coordinates frequency_hz, harmonic, channel_a, channel_b

Channel and diagnostics groups get the dimensions but not the coordinates (take them from
the sweep group); ``xr.open_datatree`` of a whole file fails (``noise_floor/frequency_hz``
is another axis of the same name). NeXus viewers (h5web, silx) follow the ``default``
attributes from the root to the first sweep's first response and plot it against
frequency. Files written before the scales (also format version 1; the version did not
change, since the reader uses nothing new) lack them and read the same. An HDF5 object
copy between files (:meth:`Store.copy_sweep`) would leave the scales' references pointing
into the source file: the copy attaches them anew (:func:`attach_axes`).

What the module holds: :class:`Store` (open a file; read sweeps; create, copy and delete
them; the campaign group), :class:`SweepWriter` and :class:`StoreSink` (the engine's sinks),
:class:`SweepLayout` with :func:`layout_to_dict` / :func:`layout_from_dict` (as plain data,
what a campaign journal stores), the readers :func:`read_sweep`, :func:`read_sweeps`,
:func:`read_dataframe`, and :func:`write_store_atomically`, a sinelab file written in one piece
(through :mod:`sinelab.data.atomic`).
"""

from __future__ import annotations

import datetime as _dt
import json
import socket
import time
from dataclasses import dataclass
from importlib import metadata as _metadata
from pathlib import Path
from typing import Any, Iterable, Mapping

import numpy as np

from sinelab.data.atomic import atomic_path
from sinelab.data.attributes import attr_value
from sinelab.data.errors import StoreError
from sinelab.data.frf import ChannelData, FRFDataset, FRFPoint, ResponseData, ResponseSpec

FORMAT = "sinelab"
FORMAT_VERSION = 1
#: a sweep's prediction is stored beside it as NAME + this (campaigns with predict = true)
PREDICTION_SUFFIX = "-pred"
#: datasets of a sweep group that are axes only (HDF5 dimension scales beside
#: ``frequency_hz``), no measured values
AXIS_DATASETS = ("harmonic", "channel_a", "channel_b", "noise_floor/channel")


def software_version() -> str:
    try:
        return _metadata.version("sinelab")
    except _metadata.PackageNotFoundError:  # pragma: no cover - running from a bare checkout
        return "unknown"


def utc_now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


def _h5py():
    import h5py

    return h5py


@dataclass(frozen=True)
class ChannelInfo:
    name: str
    unit: str


@dataclass(frozen=True)
class SweepLayout:
    """What a sweep group holds, fixed when it is created.

    Parameters
    ----------
    channels : sequence of ChannelInfo
    responses : sequence of ResponseSpec
    flags : sequence of str
        Per-point boolean flags.
    harmonics : int
        Orders above the fundamental; arrays have ``harmonics + 1`` columns.
    excitation_channel, excitation_unit : str
    """

    channels: tuple[ChannelInfo, ...]
    responses: tuple[ResponseSpec, ...]
    flags: tuple[str, ...]
    harmonics: int
    excitation_channel: str
    excitation_unit: str
    #: further per-point diagnostics: (name, dtype, unit), stored as diagnostics/<name>
    extra: tuple[tuple[str, str, str], ...] = ()

    @property
    def units(self) -> dict[str, str]:
        return {c.name: c.unit for c in self.channels}


def layout_to_dict(layout: SweepLayout) -> dict[str, Any]:
    """The layout as plain data (JSON types only); :func:`layout_from_dict` inverts it."""
    return {"channels": [{"name": c.name, "unit": c.unit} for c in layout.channels],
            "responses": [{"name": r.name, "expression": r.expression}
                          for r in layout.responses],
            "flags": list(layout.flags), "harmonics": int(layout.harmonics),
            "excitation_channel": layout.excitation_channel,
            "excitation_unit": layout.excitation_unit,
            "extra": [list(e) for e in layout.extra]}


def layout_from_dict(data: Mapping[str, Any]) -> SweepLayout:
    """The SweepLayout of :func:`layout_to_dict`'s dict (``extra`` optional)."""
    try:
        return SweepLayout(
            channels=tuple(ChannelInfo(str(c["name"]), str(c["unit"]))
                           for c in data["channels"]),
            responses=tuple(ResponseSpec(str(r["name"]), str(r["expression"]))
                            for r in data["responses"]),
            flags=tuple(data["flags"]), harmonics=int(data["harmonics"]),
            excitation_channel=str(data["excitation_channel"]),
            excitation_unit=str(data["excitation_unit"]),
            extra=tuple(tuple(e) for e in data.get("extra", ())))
    except (KeyError, TypeError) as exc:
        raise StoreError(f"sweep layout {dict(data)!r}: not a layout ({exc!r} missing or "
                         "malformed)") from None


#: columns of a campaign's /campaign/index: strings, then counts
CAMPAIGN_TEXT_COLUMNS = ("variant", "sweep", "status", "params", "started_utc", "finished_utc")
CAMPAIGN_COUNT_COLUMNS = ("points", "planned")


@dataclass(frozen=True)
class CampaignRecord:
    """What a file's /campaign group holds: its attributes and its index, a list per
    column of :data:`CAMPAIGN_TEXT_COLUMNS` and :data:`CAMPAIGN_COUNT_COLUMNS`."""

    attrs: dict[str, Any]
    index: dict[str, list]


class Store:
    """An open sinelab HDF5 file.

    Parameters
    ----------
    path : str or Path
    mode : {"r", "w", "a"}
        ``"w"`` creates a new file (refusing to overwrite one), ``"a"`` adds sweeps to an
        existing sinelab file, ``"r"`` reads.
    """

    def __init__(self, path, mode: str = "r"):
        h5py = _h5py()
        self.path = Path(path)
        if mode not in ("r", "w", "a"):
            raise StoreError(f"mode = {mode!r}: must be 'r', 'w' or 'a'")
        if mode in ("r", "a"):
            if not self.path.exists():
                raise StoreError(f"{self.path}: no such file")
            if not self.path.is_file():
                raise StoreError(f"{self.path}: not a file")
            if not h5py.is_hdf5(self.path):
                raise StoreError(f"{self.path}: not an HDF5 file")
        if mode == "w":
            if self.path.exists():
                raise StoreError(f"{self.path}: exists; choose another name or remove it first")
            if not self.path.parent.is_dir():
                raise StoreError(f"{self.path}: folder {self.path.parent} does not exist")
        try:
            self.file = h5py.File(self.path, {"r": "r", "w": "w-", "a": "r+"}[mode])
        except OSError as exc:
            raise StoreError(f"{self.path}: cannot open as HDF5 ({exc})") from None
        if mode == "w":
            self.file.attrs["format"] = FORMAT
            self.file.attrs["format_version"] = FORMAT_VERSION
            self.file.attrs["created_utc"] = utc_now()
            self.file.attrs["software_version"] = software_version()
            self.file.create_group("sweeps")
            self.file.flush()
        else:
            fmt = self.file.attrs.get("format")
            # a file holds sweeps, simulations (sinelab.data.timeseries), dropout studies
            # (sinelab.data.dropout_store) or any mix
            if fmt != FORMAT or not any(g in self.file
                                        for g in ("sweeps", "simulations", "dropout")):
                self.file.close()
                raise StoreError(f"{self.path}: not a sinelab file (no format = 'sinelab')")
            version = int(self.file.attrs.get("format_version", 0))
            if version > FORMAT_VERSION:
                self.file.close()
                raise StoreError(
                    f"{self.path}: format_version {version} is newer than this sinelab "
                    f"reads ({FORMAT_VERSION}); upgrade sinelab"
                )

    # -- context manager ---------------------------------------------------------------
    def close(self) -> None:
        if self.file.id.valid:
            self.file.close()

    def __enter__(self) -> "Store":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- reading -----------------------------------------------------------------------
    def names(self) -> list[str]:
        """Sweep names in creation order."""
        if "sweeps" not in self.file:
            return []
        g = self.file["sweeps"]
        return sorted(g, key=lambda n: g[n].attrs.get("created_index", 0))

    def read(self, name: str | None = None) -> FRFDataset:
        """One sweep; ``name`` may be omitted when the file holds exactly one."""
        names = self.names()
        if not names:
            raise StoreError(f"{self.path}: holds no sweeps (only simulations?); "
                             "`sweep show` lists what it holds")
        if name is None:
            if len(names) != 1:
                raise StoreError(
                    f"{self.path}: holds {len(names)} sweeps ({', '.join(names) or 'none'}); "
                    "name one"
                )
            name = names[0]
        if name not in names:
            raise StoreError(
                f"sweep {name!r} is not in {self.path}; sweeps: {', '.join(names) or 'none'}"
            )
        return _read_group(self.file["sweeps"][name], name)

    def read_all(self) -> list[FRFDataset]:
        return [self.read(n) for n in self.names()]

    def summaries(self) -> list[dict[str, Any]]:
        """One dict per sweep: name, kind, status, points, frequency range, start time."""
        out = []
        for n in self.names():
            g = self.file["sweeps"][n]
            k = int(g.attrs["points_written"])
            f = g["frequency_hz"][:k]
            out.append({
                "name": n,
                "kind": str(g.attrs.get("kind", "measurement")),
                "status": str(g.attrs["status"]),
                "direction": str(g.attrs.get("direction", "")),
                "points": k,
                "points_planned": int(g.attrs.get("points_planned", k)),
                "f_min_hz": float(f.min()) if k else float("nan"),
                "f_max_hz": float(f.max()) if k else float("nan"),
                "responses": list(g["responses"]) if "responses" in g else [],
                "unsettled": int(k - np.count_nonzero(g["diagnostics/settled"][:k])),
                "started_utc": str(g.attrs.get("started_utc", "")),
            })
        return out

    def has_sweep(self, name: str) -> bool:
        return "sweeps" in self.file and name in self.file["sweeps"]

    def sweep_attrs(self, name: str, keys: Iterable[str] | None = None) -> dict[str, Any] | None:
        """A sweep group's attributes as plain values (only ``keys``, those present, when
        given); None when the file holds no sweep ``name``."""
        if not self.has_sweep(name):
            return None
        a = self.file["sweeps"][name].attrs
        return {k: attr_value(a[k]) for k in (a.keys() if keys is None else keys) if k in a}

    def read_campaign(self) -> CampaignRecord | None:
        """The file's campaign group (see the layout), None when it holds none."""
        if "campaign" not in self.file or "index" not in self.file["campaign"]:
            return None
        g = self.file["campaign"]
        idx = g["index"]
        cols = {k: [attr_value(x) for x in idx[k][()]] for k in idx}
        return CampaignRecord(attrs={k: attr_value(v) for k, v in g.attrs.items()},
                              index=cols)

    # -- writing -----------------------------------------------------------------------
    def copy_sweep(self, source: "Store", name: str) -> None:
        """Copy sweep ``name`` from another open store, as it is there (HDF5 object copy,
        no data rewritten), as this file's newest sweep."""
        sweeps = self.file.require_group("sweeps")
        if name in sweeps:
            raise StoreError(f"{self.path}: a sweep named {name!r} exists already")
        self.file.copy(source.file["sweeps"][name], sweeps, name=name)
        sweeps[name].attrs["created_index"] = len(sweeps) - 1
        if sweeps[name]["frequency_hz"].attrs.get("CLASS") == b"DIMENSION_SCALE":
            # an HDF5 object copy between files keeps the dimension scales' object
            # references pointing into the source file: attach them anew
            attach_axes(sweeps[name])
        _point_root_default(self.file)

    def delete_sweep(self, name: str) -> None:
        """Remove sweep ``name`` (absent: nothing to do)."""
        if self.has_sweep(name):
            del self.file["sweeps"][name]
            _point_root_default(self.file)

    def write_campaign(self, attrs: Mapping[str, Any], rows: Iterable[Mapping[str, Any]]) -> None:
        """Create the file's campaign group: ``attrs`` and the index, one row per sweep,
        each with every column of :data:`CAMPAIGN_TEXT_COLUMNS` and
        :data:`CAMPAIGN_COUNT_COLUMNS`."""
        h5py = _h5py()
        rows = list(rows)
        g = self.file.create_group("campaign")
        g.attrs.update(dict(attrs))
        idx = g.create_group("index")
        for col in CAMPAIGN_TEXT_COLUMNS:
            idx.create_dataset(col, data=np.array([r[col] for r in rows], dtype=object),
                               dtype=h5py.string_dtype())
        for col in CAMPAIGN_COUNT_COLUMNS:
            idx.create_dataset(col, data=np.array([r[col] for r in rows], dtype=np.int64))

    def resume_sweep(self, name: str, layout: SweepLayout) -> "SweepWriter":
        """The writer of a partial sweep, going on after its stored points (``sweep run
        --resume``); its status stays ``partial`` until the writer finishes it."""
        g = self.file.get(f"sweeps/{name}")
        if g is None:
            raise StoreError(f"{self.path}: no sweep named {name!r} to resume")
        if str(g.attrs.get("status")) != "partial":
            raise StoreError(f"{self.path}: sweep {name!r} is {g.attrs.get('status')}, "
                             "not partial: nothing to resume")
        return SweepWriter(self, g, layout, resume=True)

    def create_sweep(self, name: str, layout: SweepLayout, *, points_planned: int,
                     attrs: Mapping[str, Any]) -> "SweepWriter":
        """Create an empty sweep group (status ``partial``) and return its writer."""
        sweeps = self.file.require_group("sweeps")
        if name in sweeps:
            raise StoreError(f"{self.path}: a sweep named {name!r} exists already")
        g = sweeps.create_group(name)
        g.attrs["created_index"] = len(sweeps) - 1
        g.attrs["kind"] = "measurement"
        g.attrs["status"] = "partial"
        g.attrs["points_planned"] = int(points_planned)
        g.attrs["points_written"] = 0
        g.attrs["excitation_channel"] = layout.excitation_channel
        g.attrs["harmonic_orders"] = np.arange(1, layout.harmonics + 2)
        g.attrs["software_version"] = software_version()
        g.attrs["host"] = socket.gethostname()
        g.attrs["started_utc"] = utc_now()
        for k, v in attrs.items():
            g.attrs[k] = v
        writer = SweepWriter(self, g, layout, rows=int(points_planned))
        _point_root_default(self.file)
        return writer


def stored_points(ds: FRFDataset) -> list[FRFPoint]:
    """The points of a stored sweep as the engine measured them, in stored (measured)
    order: what a resumed run hands the engine as ``prior`` (its placement goes on after
    them). The per-point noise floors and covariances are left out (the placement does
    not use them)."""
    flags_known = {"settled", "reason", "transient", "settle_s", "integration_s",
                   "settle_blocks"}
    extras = {k: v for k, v in ds.diagnostics.items() if k not in flags_known
              and v.dtype.kind != "b"}
    flags = {k: v for k, v in ds.diagnostics.items() if k not in flags_known
             and v.dtype.kind == "b"}
    d = ds.diagnostics
    out = []
    for k in range(len(ds.frequency_hz)):
        def row(name, default):
            return d[name][k] if name in d else default
        out.append(FRFPoint(
            index=k, frequency_hz=float(ds.frequency_hz[k]), amplitude=float(ds.amplitude[k]),
            phasor={c: ch.phasor[k] for c, ch in ds.channels.items()},
            uncertainty={c: ch.uncertainty[k] for c, ch in ds.channels.items()},
            dc={c: float(ch.dc[k]) for c, ch in ds.channels.items()},
            noise_rms={c: float(ch.noise_rms[k]) for c, ch in ds.channels.items()},
            thd={c: float(ch.thd[k]) for c, ch in ds.channels.items()},
            snr_db={c: float(ch.snr_db[k]) for c, ch in ds.channels.items()},
            response={r: complex(rd.value[k]) for r, rd in ds.responses.items()},
            response_uncertainty={r: float(rd.uncertainty[k]) for r, rd in ds.responses.items()},
            settled=bool(row("settled", True)), transient=float(row("transient", np.nan)),
            settle_s=float(row("settle_s", np.nan)),
            integration_s=float(row("integration_s", np.nan)),
            settle_blocks=int(row("settle_blocks", 0)),
            flags={f: bool(v[k]) for f, v in flags.items()},
            extra={e: (v[k].item() if hasattr(v[k], "item") else v[k])
                   for e, v in extras.items()},
            reason=str(row("reason", ""))))
    return out


def _grow(g, name: str, dtype, rows: int, cols=None, units: str | None = None):
    """A dataset of ``rows`` rows (growable) and ``cols`` columns (an int or a shape)."""
    inner = () if cols is None else ((cols,) if isinstance(cols, int) else tuple(cols))
    if dtype == "str":
        dtype = _h5py().string_dtype()
    fill = {"f8": np.nan, "c16": complex(np.nan, np.nan)}.get(dtype) if isinstance(
        dtype, str) else None
    ds = g.create_dataset(name, shape=(rows, *inner), maxshape=(None, *inner), dtype=dtype,
                          chunks=(256, *inner) if not inner or np.prod(inner) < 64 else
                          (16, *inner), fillvalue=fill)
    if units is not None:
        ds.attrs["units"] = units
    return ds


def _create_axes(g, layout: SweepLayout) -> None:
    """The sweep group's axes beside ``frequency_hz`` (:data:`AXIS_DATASETS`) and the NeXus
    attributes: the sweep an NXentry whose default is its first response, each
    ``responses/<R>`` an NXdata plotting ``value`` against a hard link ``frequency_hz``."""
    h5py = _h5py()
    h = g.create_dataset("harmonic", data=np.arange(1, layout.harmonics + 2, dtype=np.int64))
    h.attrs["units"] = "1"
    h.attrs["long_name"] = "harmonic order (1 = fundamental)"
    names = np.array([c.name for c in layout.channels], dtype=object)
    for axis, role in (("channel_a", "row"), ("channel_b", "column")):
        d = g.create_dataset(axis, data=names, dtype=h5py.string_dtype())
        d.attrs["description"] = f"channel of the covariance's {role} (dZ_{axis[-1]})"
    g.attrs["NX_class"] = "NXentry"
    for r in layout.responses:
        rg = g[f"responses/{r.name}"]
        rg["frequency_hz"] = g["frequency_hz"]  # a hard link: the same dataset
        rg.attrs["NX_class"] = "NXdata"
        rg.attrs["signal"] = "value"
        rg.attrs["axes"] = ["frequency_hz"]
        rg.attrs["frequency_hz_indices"] = 0
    if layout.responses:
        g.attrs["default"] = f"responses/{layout.responses[0].name}"


def attach_axes(g) -> None:
    """Attach a sweep group's axes as HDF5 dimension scales: ``frequency_hz`` as dimension 0
    of every per-point dataset (everything but the axes and ``noise_floor/``), ``harmonic``
    as dimension 1 of the ``(n, H+1)`` datasets, ``channel_a`` / ``channel_b`` as dimensions
    1 and 2 of ``covariance``; in ``noise_floor/`` (its own frequency axis) ``channel`` and
    ``frequency_hz`` as the dimensions of ``rms`` and ``psd``. Idempotent: existing
    attachments are dropped first (an HDF5 object copy between files leaves them pointing
    into the source file)."""
    h5o = _h5py().h5o
    names = []
    # the low-level walk (object types without opening every object): a rebuilt campaign
    # file repairs every sweep it copies
    h5o.visit(g.id, lambda name, info: names.append(name.decode())
              if info.type == h5o.TYPE_DATASET else None, info=True)
    found = [(name, g[name]) for name in names]
    for _, ds in found:
        for key in ("DIMENSION_LIST", "REFERENCE_LIST"):
            if key in ds.attrs:
                del ds.attrs[key]
    _attach_point_axes(g, [ds for name, ds in found if not name.startswith("noise_floor/")])
    if "noise_floor" in g:
        _attach_floor_axes(g["noise_floor"])


def _attach_point_axes(g, datasets) -> None:
    """Attach the sweep group's axes to ``datasets`` (the axes among them are skipped)."""
    axes = {name: _scale(g[name], name) for name in (
        "frequency_hz", "harmonic", "channel_a", "channel_b") if name in g}
    freq, harmonic = axes["frequency_hz"], axes.get("harmonic")
    cov_axes = [axes[a] for a in ("channel_a", "channel_b") if a in axes]
    for ds in datasets:
        if ds.ndim == 0 or any(ds == a for a in axes.values()):
            continue
        ds.dims[0].attach_scale(freq)
        if ds.ndim == 2 and harmonic is not None and ds.shape[1] == harmonic.shape[0]:
            ds.dims[1].attach_scale(harmonic)
        elif ds.ndim == 3 and len(cov_axes) == 2 and ds.shape[1:] == (
                cov_axes[0].shape[0], cov_axes[1].shape[0]):
            ds.dims[1].attach_scale(cov_axes[0])
            ds.dims[2].attach_scale(cov_axes[1])


def _scale(ds, name: str):
    """``ds`` made a dimension scale named ``name`` (if it is not one already)."""
    if not ds.is_scale:
        ds.make_scale(name)
    return ds


def _attach_floor_axes(fg) -> None:
    """The noise floor group's axes: ``channel`` as dimension 0 of ``rms`` and ``psd``,
    ``frequency_hz`` as dimension 1 of ``psd`` (every dimension labelled, or a netCDF reader
    refuses the dataset)."""
    if not all(k in fg for k in ("channel", "rms", "psd", "frequency_hz")):
        return
    ch, fr = _scale(fg["channel"], "channel"), _scale(fg["frequency_hz"], "frequency_hz")
    rms, psd = fg["rms"], fg["psd"]
    if rms.shape == ch.shape and psd.shape == (ch.shape[0], fr.shape[0]):
        rms.dims[0].attach_scale(ch)
        psd.dims[0].attach_scale(ch)
        psd.dims[1].attach_scale(fr)


def _point_root_default(f) -> None:
    """Keep the file root's NeXus ``default`` on a sweep (the first with a default plot),
    so that a NeXus viewer opening the file plots that sweep's first response."""
    current = f.attrs.get("default")
    if isinstance(current, bytes):
        current = current.decode()
    if current is not None and current in f and "default" in f[current].attrs:
        return
    sweeps = f.get("sweeps")
    names = sorted(sweeps, key=lambda n: sweeps[n].attrs.get("created_index", 0)) if (
        sweeps is not None) else []
    target = next((f"sweeps/{n}" for n in names if "default" in sweeps[n].attrs), None)
    if target is None:
        if current is not None:
            del f.attrs["default"]
        return
    f.attrs["NX_class"] = "NXroot"
    f.attrs["default"] = target


class SweepWriter:
    """Appends points to one sweep group; implements the engine's ``Sink`` for one sweep."""

    def __init__(self, store: Store, group, layout: SweepLayout, rows: int = 0,
                 flush_interval_s: float = 0.25, resume: bool = False):
        """``resume``: the group holds a partial sweep of this layout (its datasets
        exist); the writer goes on after its ``points_written`` rows."""
        self.store = store
        self.flush_interval_s = float(flush_interval_s)
        self._pending: list[FRFPoint] = []
        self._last_write = -float("inf")
        self._capacity = int(rows)
        self.group = group
        self.layout = layout
        cols = layout.harmonics + 1
        self._ds: list[tuple[Any, Any]] = []  # (dataset, getter(point))
        units = layout.units

        def add(path, dtype, getter, cols=None, unit=None):
            parent, _, leaf = path.rpartition("/")
            if resume:
                if path not in group:
                    raise StoreError(f"{store.path}: sweep {group.name.split('/')[-1]!r} "
                                     f"has no {path}: it was measured with another layout")
                self._ds.append((group[path], getter))
                return
            pg = group.require_group(parent) if parent else group
            self._ds.append((_grow(pg, leaf, dtype, rows, cols, unit), getter))

        add("frequency_hz", "f8", lambda p: p.frequency_hz, unit="Hz")
        add("amplitude", "f8", lambda p: p.amplitude, unit=layout.excitation_unit)
        for ch in layout.channels:
            c = ch.name
            base = f"channels/{c}/"
            add(base + "phasor", "c16", lambda p, c=c: p.phasor[c], cols, ch.unit)
            add(base + "uncertainty", "f8", lambda p, c=c: p.uncertainty[c], cols, ch.unit)
            add(base + "dc", "f8", lambda p, c=c: p.dc[c], unit=ch.unit)
            add(base + "noise_rms", "f8", lambda p, c=c: p.noise_rms[c], unit=ch.unit)
            add(base + "thd", "f8", lambda p, c=c: p.thd[c], unit="1")
            add(base + "snr_db", "f8", lambda p, c=c: p.snr_db[c], unit="dB")
            add(base + "noise_floor", "f8", lambda p, c=c: p.noise_floor.get(c, np.nan),
                unit=ch.unit)
        for r in layout.responses:
            n = r.name
            unit = r.unit(units)
            add(f"responses/{n}/value", "c16", lambda p, n=n: p.response[n], unit=unit)
            add(f"responses/{n}/uncertainty", "f8", lambda p, n=n: p.response_uncertainty[n],
                unit=unit)
            group[f"responses/{n}"].attrs["expression"] = r.expression
            group[f"responses/{n}"].attrs["units"] = unit
        n_ch = len(layout.channels)
        nan_cov = np.full((n_ch, n_ch), complex(np.nan, np.nan))
        add("covariance", "c16", lambda p: nan_cov if p.covariance is None else p.covariance,
            (n_ch, n_ch))
        group["covariance"].attrs["channels"] = [c.name for c in layout.channels]
        group["covariance"].attrs["units"] = "row channel's unit x column channel's unit"
        group["covariance"].attrs["description"] = (
            "E[dZ_a conj(dZ_b)] of the fundamentals' errors, channels in the order of the "
            "'channels' attribute")
        add("diagnostics/settled", "?", lambda p: p.settled)
        add("diagnostics/reason", "str", lambda p: p.reason)
        add("diagnostics/transient", "f8", lambda p: p.transient, unit="1")
        add("diagnostics/settle_s", "f8", lambda p: p.settle_s, unit="s")
        add("diagnostics/integration_s", "f8", lambda p: p.integration_s, unit="s")
        add("diagnostics/settle_blocks", "i8", lambda p: p.settle_blocks, unit="1")
        for name, dtype, unit in layout.extra:
            add(f"diagnostics/{name}", dtype, lambda p, name=name: p.extra[name], unit=unit)
        group.require_group("diagnostics/flags")
        for fl in layout.flags:
            add(f"diagnostics/flags/{fl}", "?", lambda p, fl=fl: bool(p.flags.get(fl, False)))
        for ch in layout.channels:
            group[f"channels/{ch.name}"].attrs["units"] = ch.unit
        if resume:
            self.n = int(group.attrs["points_written"])
            self._capacity = int(group["frequency_hz"].shape[0])
            return
        _create_axes(group, layout)
        _attach_point_axes(group, [ds for ds, _ in self._ds])
        self.n = 0
        store.file.flush()

    def append(self, point: FRFPoint) -> None:
        """Queue one point; write the queue when the flush interval has passed."""
        self._pending.append(point)
        if time.monotonic() - self._last_write >= self.flush_interval_s:
            self.write_pending()

    def extend(self, points) -> None:
        """Queue many points at once (a sweep written whole, from a journal); they are
        written together by the next :meth:`write_pending` or :meth:`finish`."""
        self._pending.extend(points)

    def write_pending(self) -> None:
        """Write the queued points, then raise ``points_written`` and flush."""
        if not self._pending:
            return
        k0, k1 = self.n, self.n + len(self._pending)
        if k1 > self._capacity:
            self._capacity = max(2 * self._capacity, k1, 16)
            for ds, _ in self._ds:
                ds.resize(self._capacity, axis=0)
        for ds, get in self._ds:
            values = [get(p) for p in self._pending]
            ds[k0:k1] = (np.array(values, dtype=object) if ds.dtype.kind == "O"
                         else np.array(values, dtype=ds.dtype))
        self.n = k1
        self._pending.clear()
        self.group.attrs["points_written"] = self.n
        self.store.file.flush()
        self._last_write = time.monotonic()

    def write_floor(self, summary: Mapping[str, Any]) -> None:
        """The run's noise floor (:meth:`sinelab.sweep.noise_floor.NoiseFloor.summary`) as
        group ``noise_floor``: its length, every channel's RMS and PSD."""
        if "noise_floor" in self.group:
            del self.group["noise_floor"]
        g = self.group.create_group("noise_floor")
        g.attrs["duration_s"] = float(summary["duration_s"])
        g.attrs["samples"] = int(summary["samples"])
        g.attrs["description"] = ("every channel recorded with the excitation at zero "
                                  "before the run's first sweep")
        names = list(summary["channels"])
        units = self.layout.units
        g.attrs["channels"] = names
        rms = g.create_dataset("rms", data=np.asarray(summary["rms"], dtype=float))
        rms.attrs["units"] = [units.get(c, "") for c in names]
        fr = g.create_dataset("frequency_hz", data=np.asarray(summary["frequency_hz"], float))
        fr.attrs["units"] = "Hz"
        psd = g.create_dataset("psd", data=np.asarray(summary["psd"], dtype=float).reshape(
            len(names), -1))
        psd.attrs["units"] = [f"{units.get(c, '')}^2/Hz" for c in names]
        psd.attrs["description"] = "one-sided power spectral density (Welch, Hann, 50 % overlap)"
        ch = g.create_dataset("channel", data=np.array(names, dtype=object),
                              dtype=_h5py().string_dtype())
        ch.attrs["description"] = "channel of each row of rms and psd"
        _attach_floor_axes(g)
        self.store.file.flush()

    def finish(self, status: str) -> None:
        """Write what is queued, cut the datasets to the points written, set the status."""
        self.write_pending()
        if self._capacity != self.n:
            for ds, _ in self._ds:
                ds.resize(self.n, axis=0)
            self._capacity = self.n
        self.group.attrs["status"] = status
        self.group.attrs["finished_utc"] = utc_now()
        self.store.file.flush()


def _read_group(g, name: str) -> FRFDataset:
    k = int(g.attrs["points_written"])

    def arr(path):
        return np.asarray(g[path][:k])

    def arr_or_nan(path):
        return arr(path) if path in g else np.full(k, np.nan)

    channels = {}
    for c in g["channels"]:
        base = f"channels/{c}/"
        channels[c] = ChannelData(
            name=c, unit=str(g[f"channels/{c}"].attrs.get("units", "")),
            phasor=arr(base + "phasor"), uncertainty=arr(base + "uncertainty"),
            dc=arr(base + "dc"), noise_rms=arr(base + "noise_rms"), thd=arr(base + "thd"),
            snr_db=arr(base + "snr_db"), noise_floor=arr_or_nan(base + "noise_floor"))
    responses = {}
    for r in g["responses"] if "responses" in g else []:
        rg = g[f"responses/{r}"]
        responses[r] = ResponseData(
            name=r, expression=str(rg.attrs.get("expression", "")),
            unit=str(rg.attrs.get("units", "")), value=arr(f"responses/{r}/value"),
            uncertainty=arr(f"responses/{r}/uncertainty"))
    diagnostics = {}
    for d in g["diagnostics"]:
        if d == "flags":
            for fl in g["diagnostics/flags"]:
                diagnostics[fl] = arr(f"diagnostics/flags/{fl}")
        elif g[f"diagnostics/{d}"].dtype.kind == "O":
            diagnostics[d] = np.asarray(g[f"diagnostics/{d}"].asstr()[:k], dtype=object)
        else:
            diagnostics[d] = arr(f"diagnostics/{d}")
    metadata = {key: attr_value(value) for key, value in g.attrs.items()}
    for key in ("config_json", "instrument_json"):
        if key in metadata:
            try:
                metadata[key[:-5]] = json.loads(metadata[key])
            except ValueError:
                pass
    orders = np.asarray(g.attrs.get("harmonic_orders", np.arange(1, 2)))
    cov = None
    if "covariance" in g:
        order = [attr_value(x) for x in g["covariance"].attrs.get("channels", [])]
        cov = arr("covariance")
        if order and order != list(channels):
            # keep the covariance in the order of `channels`
            idx = [order.index(c) for c in channels]
            cov = cov[:, idx][:, :, idx]
    floor = None
    if "noise_floor" in g:
        fg = g["noise_floor"]
        floor = {"duration_s": float(fg.attrs["duration_s"]),
                 "samples": int(fg.attrs["samples"]),
                 "channels": [attr_value(x) for x in fg.attrs["channels"]],
                 "rms": fg["rms"][()], "frequency_hz": fg["frequency_hz"][()],
                 "psd": fg["psd"][()]}
    return FRFDataset(
        name=name, status=str(g.attrs["status"]), frequency_hz=arr("frequency_hz"),
        amplitude=arr("amplitude"), harmonics=orders, channels=channels,
        responses=responses, diagnostics=diagnostics, metadata=metadata, covariance=cov,
        noise_floor=floor)


def read_sweep(path, name: str | None = None) -> FRFDataset:
    """Read one sweep from a sinelab HDF5 file (see :class:`Store`)."""
    with Store(path, "r") as s:
        return s.read(name)


def read_sweeps(path) -> list[FRFDataset]:
    """Read every sweep of a sinelab HDF5 file, in the order they were measured."""
    with Store(path, "r") as s:
        return s.read_all()


def read_campaign_xarray(path, *, kind: str = "measurement"):
    """The sweeps of a campaign file as one ``xarray.Dataset``, stacked along the varied
    parameters, so that ``read_campaign_xarray("c.h5").PS.sel(alpha=10.0)`` works where
    the grid allows it (:func:`sinelab.data.labelled.campaign_to_xarray`; ``kind =
    "prediction"`` stacks the predictions). Needs the ``netcdf`` extra (xarray)."""
    from sinelab.data.labelled import campaign_to_xarray

    with Store(path, "r") as s:
        return campaign_to_xarray(s, kind=kind)


def read_dataframe(path, name: str | None = None):
    """One sweep as a pandas DataFrame (see :meth:`FRFDataset.to_dataframe`)."""
    return read_sweep(path, name).to_dataframe()


class StoreSink:
    """The engine's sink writing every sweep of a run into one :class:`Store`.

    Parameters
    ----------
    store : Store
        Open for writing.
    layout : SweepLayout
    attrs : mapping
        Attributes for every sweep group (config, instrument description).
    """

    def __init__(self, store: Store, layout: SweepLayout, attrs: Mapping[str, Any],
                 resuming: Iterable[str] = ()):
        self.store = store
        self.layout = layout
        self.attrs = dict(attrs)
        self.resuming = set(resuming)   # partial sweeps of the file that go on
        self.writers: dict[str, SweepWriter] = {}

    def begin(self, plan) -> None:
        if plan.name in self.resuming:
            self.writers[plan.name] = self.store.resume_sweep(plan.name, self.layout)
            return
        attrs = dict(self.attrs, direction=plan.direction, sample_rate_hz=plan.sample_rate_hz)
        self.writers[plan.name] = self.store.create_sweep(
            plan.name, self.layout, points_planned=len(plan.points), attrs=attrs)

    def noise_floor(self, plan, summary) -> None:
        self.writers[plan.name].write_floor(summary)

    def point(self, plan, point: FRFPoint) -> None:
        self.writers[plan.name].append(point)

    def end(self, plan, status: str) -> None:
        self.writers[plan.name].finish(status)


def check_new_names(path, names: Iterable[str]) -> None:
    """Refuse, before a run starts, sweep names an existing file already holds."""
    with Store(path, "r") as s:
        clash = sorted(set(names) & set(s.names()))
    if clash:
        raise StoreError(
            f"{path}: already holds sweep {clash[0]!r}; give the config another name or "
            "write to another file"
        )


def write_store_atomically(path, write, *, append: bool = False, parameter: str = "path") -> None:
    """Write a sinelab file in one piece: into a temporary file in the same folder (a copy
    of the existing file when ``append``), then renamed over ``path``
    (:func:`sinelab.data.atomic.atomic_path`). ``write(store)`` gets the open
    :class:`Store`. A crash or Ctrl-C leaves the old file (or none) untouched; a missing
    folder is a ConfigError naming ``parameter``."""
    import shutil

    out = Path(path)
    with atomic_path(out, parameter=parameter, placeholder=append) as tmp:
        if append:
            shutil.copyfile(out, tmp)
        with Store(tmp, "a" if append else "w") as store:
            write(store)


def check_target(path, name: str, names, what: str, *, append: bool = False,
                 overwrite: bool = False) -> None:
    """Refuse, before any work, an output that :func:`write_store_atomically` should not write:
    a missing folder, a folder as the file, an existing file without ``append`` or
    ``overwrite``, or (appending) a ``name`` that ``names(h5file)`` already lists."""
    out = Path(path)
    if append and overwrite:
        raise StoreError(f"{out}: append and overwrite exclude each other")
    if not out.parent.is_dir():
        raise StoreError(f"{out}: folder {out.parent} does not exist")
    if append:
        with Store(out, "r") as s:
            if name in names(s.file):
                raise StoreError(f"{out}: already holds {what} {name!r}; give the config "
                                 "another name or write to another file")
    elif out.is_dir():
        raise StoreError(f"{out}: is a folder")
    elif out.exists() and not overwrite:
        raise StoreError(f"{out}: exists; choose another name, --append or --force")
