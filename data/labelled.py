"""Sweeps as labelled arrays: an :class:`~sinelab.data.frf.FRFDataset` as an
``xarray.Dataset``, and the sweeps of a campaign stacked along its varied parameters.

Needs the ``netcdf`` extra (xarray); it is imported only when a function here is called.

One sweep, :func:`dataset_to_xarray` (also :meth:`FRFDataset.to_xarray`)::

    ds = read_sweep("demo.h5").to_xarray()
    ds.H.sel(frequency_hz=450.0, method="nearest")      # complex, V/V
    abs(ds.H) / ds.H_u                                  # signal over standard uncertainty
    ds.y.sel(harmonic=2)                                # second harmonic of channel y

Dimensions ``frequency_hz`` (points in :meth:`FRFDataset.by_frequency` order: ascending,
descending for a ``down`` sweep; attrs units "Hz") and ``harmonic`` (the stored harmonic
orders, 1 = the fundamental, as in the HDF5 file's ``harmonic_orders``). Variables, each
with a ``units`` attribute where it has one:

======================  ============================  ======================================
name                    dims                          what
======================  ============================  ======================================
``<R>``                 frequency_hz                  response R, complex; attrs units,
                                                      expression, long_name
``<R>_u``               frequency_hz                  its standard uncertainty
                                                      ``sqrt(E|R_est - R|^2)``, R's units
``<ch>``                frequency_hz, harmonic        channel phasor, complex, channel unit
``<ch>_u``              frequency_hz, harmonic        its standard uncertainty
``<ch>_dc``,            frequency_hz                  DC level, residual RMS (channel
``<ch>_noise_rms``                                    unit), THD (ratio), SNR (dB) and the
``<ch>_thd``,                                         noise floor's uncertainty of the
``<ch>_snr_db``,                                      fundamental (channel unit)
``<ch>_noise_floor``
``amplitude``           frequency_hz                  excitation amplitude (peak), units of
                                                      the excitation channel
``settled``             frequency_hz                  bool
``transient``           frequency_hz                  relative transient error left (1)
``settle_s``,           frequency_hz                  s
``integration_s``
``settle_blocks``       frequency_hz                  int
``reason``              frequency_hz                  why a point is not settled ("" if it is)
``flags``               frequency_hz, flag            bool, one column per instrument flag:
                                                      ``ds.flags.sel(flag="excess_scatter")``,
                                                      ``ds.flags.any("flag")``
``covariance``          frequency_hz, cov_row,        ``E[dZ_a conj(dZ_b)]`` of the channels'
                        cov_column                    fundamentals (where the file has it)
======================  ============================  ======================================

Further per-point diagnostics (a prediction's ``nl_amplitude``, ``solutions``) keep their
names. Attributes: ``name``, ``status``, ``direction``, ``excitation_channel``,
``sample_rate_hz``, ``config_toml`` and the sweep group's other plain attributes as the
HDF5 file has them (``software_version`` is the sinelab that measured), plus ``format =
"sinelab-xarray"``, ``format_version`` and ``sinelab_version`` (the sinelab that converted).
Bool attributes are stored as 0/1 (netCDF has no bool attribute).

A campaign, :func:`campaign_to_xarray`: the sweeps are stacked along the campaign's
varied parameters (its ``[grid]`` or ``[[variant]]`` overrides, as each sweep group
records them in ``variant_overrides_json``; a parameter a variant does not override
takes the value of its resolved config). Which layout the result has:

1. ``layout = "grid"``: the parameter values form a full grid (every combination once)
   and every sweep has the same frequencies. Dimensions ``(<param>..., frequency_hz,
   harmonic)``: ``ds.PS.sel(alpha=10.0, excitation_amplitude=0.003)`` is that sweep.
2. ``layout = "sweep"``: the same frequencies, but not a full grid (a ``[[variant]]``
   list). Dimension ``sweep`` indexed by a pandas MultiIndex of the parameters, so
   ``ds.PS.sel(alpha=0.0)`` still selects the sweeps with that value, and
   ``ds.unstack("sweep")`` gives the grid padded with NaN.
3. ``layout = "sweep-point"``: the sweeps do not share one frequency grid (auto
   resolution, different grids, a partial sweep). Dimensions ``(sweep, point,
   harmonic)``, the same MultiIndex on ``sweep``, and ``frequency_hz`` a 2-D coordinate
   ``(sweep, point)``; a shorter sweep is padded with NaN (False for bools, "" for text).

In a campaign dataset every sweep's points are in ascending frequency. Parameter names:
the last part of the dotted key (``instrument.alpha`` -> ``alpha``), unless two
parameters share it or it is the name of a variable or dimension, then the whole key with
``_`` for ``.`` (``excitation.amplitude`` -> ``excitation_amplitude``, since
``amplitude`` is the per-point variable); each parameter coordinate's ``parameter``
attribute is its dotted key. When two sweeps have the same parameters (an ``up-down``
config), ``direction`` is a parameter too. Per sweep there are also the coordinates
``sweep_name``, ``status`` and ``direction`` and the variable ``config_toml``.

This module reads no file itself (the store imports :mod:`sinelab.data.frf`, whose
``to_xarray`` imports this module): give :func:`campaign_to_xarray` the open
:class:`~sinelab.data.store.Store` of a campaign file, or its sweeps::

    with Store("grid.h5") as s:
        ds = campaign_to_xarray(s)
"""

from __future__ import annotations

import json
from importlib import metadata as _metadata
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from sinelab.data.errors import ConfigError, require

__all__ = ["FORMAT", "FORMAT_VERSION", "campaign_to_xarray", "dataset_to_xarray",
           "netcdf_ready", "restore_index"]

#: the ``format`` attribute of every dataset made here (and of the netCDF files written
#: from them, :mod:`sinelab.data.export.netcdf`)
FORMAT = "sinelab-xarray"
FORMAT_VERSION = 1

#: the per-point diagnostics of every sweep (every other bool diagnostic is a flag)
_DIAGNOSTICS = {"settled": ("", "point settled before integration"),
                "transient": ("1", "relative transient error left (estimate)"),
                "settle_s": ("s", "settling time"),
                "integration_s": ("s", "integration time"),
                "settle_blocks": ("1", "settling blocks played"),
                "reason": ("", "why the point is not settled (empty when it is)")}
#: metadata the reader derives from the JSON attributes (kept as the JSON text only)
_DERIVED = ("config", "instrument")


def _xr(what: str):
    return require("xarray", "netcdf", what)


def _version() -> str:
    try:
        return _metadata.version("sinelab")
    except _metadata.PackageNotFoundError:  # pragma: no cover - a bare checkout
        return "unknown"


def _attr(value: Any) -> Any:
    """A metadata value as a netCDF attribute (None when it has no such form)."""
    if isinstance(value, (bool, np.bool_)):
        return int(value)
    if isinstance(value, (str, int, float, np.integer, np.floating)):
        return value.item() if isinstance(value, np.generic) else value
    if isinstance(value, (list, tuple, np.ndarray)):
        a = np.asarray(value)
        if a.ndim == 1 and a.dtype.kind in "iuf":
            return a
        if a.ndim == 1 and a.dtype.kind == "b":
            return a.astype(np.int8)
        if a.ndim == 1 and all(isinstance(x, str) for x in value):
            return [str(x) for x in value]
    if isinstance(value, Mapping) or isinstance(value, (list, tuple)):
        return json.dumps(value, default=str)
    return None


def _attrs(metadata: Mapping[str, Any]) -> dict[str, Any]:
    out = {}
    for k, v in metadata.items():
        if k in _DERIVED:
            continue
        a = _attr(v)
        if a is not None:
            out[k] = a
    return out


def _is_flag(name: str, values: np.ndarray) -> bool:
    return name not in _DIAGNOSTICS and np.asarray(values).dtype.kind == "b"


def _names(ds) -> list[str]:
    """Every variable, coordinate and dimension name :func:`dataset_to_xarray` makes."""
    names = ["frequency_hz", "harmonic", "flag", "flags", "amplitude", "covariance",
             "cov_row", "cov_column"]
    names += [k for k in ds.diagnostics if not _is_flag(k, ds.diagnostics[k])]
    for r in ds.responses:
        names += [r, f"{r}_u"]
    for c in ds.channels:
        names += [c] + [f"{c}_{s}" for s in ("u", "dc", "noise_rms", "thd", "snr_db",
                                             "noise_floor")]
    return names


def dataset_to_xarray(ds):
    """One sweep as an ``xarray.Dataset`` (the layout is in the module docstring).

    Parameters
    ----------
    ds : FRFDataset
        A sweep (:func:`sinelab.data.store.read_sweep`) or a prediction.

    Returns
    -------
    xarray.Dataset
        Dimensions ``frequency_hz`` (Hz, in :meth:`FRFDataset.by_frequency` order) and
        ``harmonic``; complex responses and channel phasors with their standard
        uncertainties, the excitation amplitude, the diagnostics and flags; the sweep's
        attributes.

    Raises
    ------
    MissingDependencyError
        xarray is not installed (the ``netcdf`` extra).
    ConfigError
        Two of the sweep's names would make the same variable (a channel ``x`` and a
        response ``x``).
    """
    xr = _xr("FRFDataset.to_xarray")
    names = _names(ds)
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ConfigError(f"sweep {ds.name!r}: {dup[0]!r} names two things (a channel, a "
                          "response or a diagnostic); rename one in the config to convert it")
    ds = ds.by_frequency()
    f = "frequency_hz"
    units = {c: ch.unit for c, ch in ds.channels.items()}
    exc = str(ds.metadata.get("excitation_channel", ""))
    data: dict[str, Any] = {
        "amplitude": (f, np.asarray(ds.amplitude, float),
                      {"units": units.get(exc, ""),
                       "long_name": f"excitation amplitude (peak) of channel {exc}"})}
    for r in ds.responses.values():
        data[r.name] = (f, np.asarray(r.value, complex),
                        {"units": r.unit, "expression": r.expression,
                         "long_name": f"response {r.name} = {r.expression}"})
        data[f"{r.name}_u"] = (f, np.asarray(r.uncertainty, float),
                               {"units": r.unit, "long_name": f"standard uncertainty of "
                                f"{r.name}, sqrt(E|{r.name}_est - {r.name}|^2)"})
    for c in ds.channels.values():
        hu = {"units": c.unit}
        data[c.name] = ((f, "harmonic"), np.asarray(c.phasor, complex),
                        dict(hu, long_name=f"phasor of channel {c.name} (peak amplitude, "
                             "phase lead over the excitation's harmonic)"))
        data[f"{c.name}_u"] = ((f, "harmonic"), np.asarray(c.uncertainty, float),
                               dict(hu, long_name=f"standard uncertainty of {c.name}"))
        data[f"{c.name}_dc"] = (f, np.asarray(c.dc, float), dict(hu, long_name="DC level"))
        data[f"{c.name}_noise_rms"] = (f, np.asarray(c.noise_rms, float),
                                       dict(hu, long_name="residual RMS (noise and "
                                            "unmodelled harmonics)"))
        data[f"{c.name}_thd"] = (f, np.asarray(c.thd, float),
                                 {"units": "1", "long_name": "total harmonic distortion"})
        data[f"{c.name}_snr_db"] = (f, np.asarray(c.snr_db, float),
                                    {"units": "dB", "long_name": "fundamental RMS over "
                                     "residual RMS"})
        if c.noise_floor is not None:
            data[f"{c.name}_noise_floor"] = (
                f, np.asarray(c.noise_floor, float),
                dict(hu, long_name="standard uncertainty of the fundamental from the noise "
                     "floor"))
    flags = [k for k, v in ds.diagnostics.items() if _is_flag(k, v)]
    for k, v in ds.diagnostics.items():
        if k in flags:
            continue
        unit, text = _DIAGNOSTICS.get(k, (None, k))
        v = np.asarray(v)
        if v.dtype.kind == "O":
            v = v.astype(str)
        data[k] = (f, v, {"long_name": text} if unit in (None, "")
                   else {"units": unit, "long_name": text})
    n = len(ds)
    data["flags"] = ((f, "flag"),
                     np.stack([np.asarray(ds.diagnostics[k], bool) for k in flags], axis=1)
                     if flags else np.zeros((n, 0), bool),
                     {"long_name": "instrument events and checks, one column per flag"})
    coords: dict[str, Any] = {
        f: (f, np.asarray(ds.frequency_hz, float), {"units": "Hz",
                                                    "long_name": "excitation frequency"}),
        "harmonic": ("harmonic", np.asarray(ds.harmonics, np.int64),
                     {"long_name": "harmonic order (1 = the fundamental)"}),
        "flag": ("flag", np.asarray(flags, dtype=str)),
    }
    if ds.covariance is not None:
        ch = list(ds.channels)
        data["covariance"] = ((f, "cov_row", "cov_column"), np.asarray(ds.covariance, complex),
                              {"units": "row channel's unit x column channel's unit",
                               "long_name": "E[dZ_row conj(dZ_column)] of the channels' "
                               "fundamentals' errors"})
        coords["cov_row"] = ("cov_row", np.asarray(ch, dtype=str))
        coords["cov_column"] = ("cov_column", np.asarray(ch, dtype=str))
    attrs = _attrs(ds.metadata)
    attrs.update(name=ds.name, status=ds.status, excitation_channel=exc,
                 format=FORMAT, format_version=FORMAT_VERSION, sinelab_version=_version())
    attrs.setdefault("direction", "up")
    return xr.Dataset(data, coords=coords, attrs=attrs)


# --------------------------------------------------------------------------------------
# campaigns
# --------------------------------------------------------------------------------------

def _dotted(table: Any, key: str) -> Any:
    node = table
    for part in key.split("."):
        if not isinstance(node, Mapping) or part not in node:
            return None
        node = node[part]
    return node


def _overrides(ds) -> dict[str, Any] | None:
    text = ds.metadata.get("variant_overrides_json")
    if text is None:
        return None
    try:
        value = json.loads(text)
    except ValueError:
        return None
    return value if isinstance(value, dict) else None


def _column(values: list) -> tuple[np.ndarray, bool]:
    """A parameter's values as one array, and whether every value is known."""
    known = all(v is not None for v in values)
    if all(isinstance(v, bool) for v in values):
        return np.asarray(values, bool), True
    if all(isinstance(v, (int, float)) and not isinstance(v, bool)
           for v in values if v is not None):
        if known and all(isinstance(v, int) for v in values):
            return np.asarray(values, np.int64), True
        return np.asarray([np.nan if v is None else v for v in values], float), known
    if all(isinstance(v, str) for v in values if v is not None):
        return np.asarray(["" if v is None else v for v in values], dtype=str), known
    return np.asarray([json.dumps(v, default=str) for v in values], dtype=str), known


def _parameter_names(keys: list[str], taken: set[str]) -> list[str]:
    short = [k.split(".")[-1] for k in keys]
    out = []
    for k, s in zip(keys, short):
        clash = short.count(s) > 1 or s in taken or not s.isidentifier()
        out.append(k.replace(".", "_") if clash else s)
    return out


def _layout_key(ds) -> tuple:
    return (tuple((c, ch.unit) for c, ch in ds.channels.items()),
            tuple((r, x.expression, x.unit) for r, x in ds.responses.items()))


def campaign_to_xarray(source, *, campaign=None, kind: str = "measurement"):
    """The sweeps of a campaign stacked along its varied parameters (layouts ``grid``,
    ``sweep`` and ``sweep-point``: see the module docstring).

    Parameters
    ----------
    source : Store or sequence of FRFDataset
        An open :class:`~sinelab.data.store.Store` of a campaign file (its sweeps and its
        campaign record are read), or the sweeps themselves (what
        :func:`sinelab.data.store.read_sweeps` gives for a campaign file). Sweeps of
        other kinds than ``kind`` are left out.
    campaign : CampaignRecord, optional
        The file's ``/campaign`` group (:meth:`Store.read_campaign`): its name,
        description and campaign TOML become attributes; read from ``source`` when it is
        a Store.
    kind : {"measurement", "prediction"}
        Stack the measured sweeps, or the predictions stored beside them
        (``predict = true``: ``SWEEP-pred``, whose parameters are their variant's).

    Returns
    -------
    xarray.Dataset
        Attribute ``layout`` says which of the three layouts it has; ``parameters`` lists
        the dotted keys, ``parameter_names`` the coordinates they became (each a string,
        the names separated by spaces, since a netCDF attribute of one string in a list
        reads back as that string: ``ds.attrs["parameter_names"].split()``).

    Raises
    ------
    ConfigError
        No sweep of that kind; sweeps of different channels or responses (convert each
        with :func:`dataset_to_xarray`); a bad ``kind``.
    MissingDependencyError
        xarray is not installed (the ``netcdf`` extra).
    """
    xr = _xr("campaign_to_xarray")
    import pandas as pd

    if kind not in ("measurement", "prediction"):
        raise ConfigError(f"kind = {kind!r}: must be 'measurement' or 'prediction'")
    if hasattr(source, "read_all") and hasattr(source, "read_campaign"):
        if campaign is None:
            campaign = source.read_campaign()
        datasets = list(source.read_all())
    else:
        datasets = list(source)
    by_variant = {ds.metadata.get("variant"): _overrides(ds) for ds in datasets
                  if _overrides(ds) is not None}
    sweeps = [ds for ds in datasets if ds.metadata.get("kind", "measurement") == kind]
    if not sweeps:
        raise ConfigError(f"campaign_to_xarray: no {kind} sweeps to stack (got "
                          f"{len(datasets)} sweeps of other kinds)")
    first = _layout_key(sweeps[0])
    for ds in sweeps[1:]:
        if _layout_key(ds) != first:
            raise ConfigError(
                f"sweeps {sweeps[0].name!r} and {ds.name!r} record different channels or "
                "responses: campaign_to_xarray stacks sweeps of one layout; convert them one "
                "by one with dataset_to_xarray")

    # the parameters of every sweep: its variant's overrides, the rest from its config
    overrides = [_overrides(ds) or by_variant.get(ds.metadata.get("variant")) or {}
                 for ds in sweeps]
    keys = list(dict.fromkeys(k for o in overrides for k in o))
    table = {k: [o[k] if k in o else _dotted(ds.metadata.get("config"), k)
                 for o, ds in zip(overrides, sweeps)] for k in keys}
    directions = [str(ds.metadata.get("direction", "up")) for ds in sweeps]
    combos = list(zip(*(map(json.dumps, table[k]) for k in keys))) if keys else \
        [()] * len(sweeps)
    if len(set(combos)) < len(combos) and len(set(directions)) > 1:
        keys.append("direction")
        table["direction"] = directions
    columns = {k: _column(table[k]) for k in keys}
    parts = [dataset_to_xarray(ds).sortby("frequency_hz") for ds in sweeps]
    taken = set(parts[0].variables) | {"sweep", "point", "sweep_name", "status",
                                       "config_toml", "direction"}
    pnames = _parameter_names(keys, taken)
    if "direction" in keys:   # the sweeps' own direction, not an override
        pnames[keys.index("direction")] = "direction"

    freqs = [p["frequency_hz"].values for p in parts]
    shared = all(f.shape == freqs[0].shape and np.array_equal(f, freqs[0]) for f in freqs)
    if not shared:
        parts = [p.rename({"frequency_hz": "point"}).assign_coords(
            point=np.arange(p.sizes["frequency_hz"]),
            frequency_hz=("point", p["frequency_hz"].values,
                          dict(p["frequency_hz"].attrs))) for p in parts]
    per_sweep = {"sweep_name": [ds.name for ds in sweeps],
                 "status": [ds.status for ds in sweeps]}
    if "direction" not in keys:
        per_sweep["direction"] = directions
    parts = [p.drop_attrs(deep=False).assign_coords(
        {k: v[i] for k, v in per_sweep.items()}).assign(
        config_toml=str(ds.metadata.get("config_toml", ""))) for i, (p, ds) in
        enumerate(zip(parts, sweeps))]
    fill = {k: (False if v.dtype.kind == "b" else "" if v.dtype.kind in "OUS" else np.nan)
            for k, v in parts[0].variables.items()}
    stacked = xr.concat(parts, dim="sweep", join="outer", fill_value=fill, data_vars="all",
                        coords=list(per_sweep) + ([] if shared else ["frequency_hz"]),
                        compat="equals")
    # restore what the outer join made of the padded bools, ints and texts
    for k, v in parts[0].data_vars.items():
        if v.dtype.kind in "bOUS" and stacked[k].dtype != v.dtype:
            stacked[k] = stacked[k].astype(bool if v.dtype.kind == "b" else str)

    known = all(ok for _, ok in columns.values())
    if keys:
        index = pd.MultiIndex.from_arrays([columns[k][0] for k in keys], names=pnames)
        full = (known and index.is_unique
                and len(index) == int(np.prod([len(lv) for lv in index.levels])))
        stacked = stacked.assign_coords(xr.Coordinates.from_pandas_multiindex(index, "sweep"))
    else:
        full = False
        stacked = stacked.assign_coords(sweep=stacked["sweep_name"].values)
    if shared and full:
        stacked = stacked.unstack("sweep")
        order = [*pnames, "frequency_hz"]
        stacked = stacked.transpose(*order, ...)
        layout = "grid"
    else:
        layout = "sweep" if shared else "sweep-point"
    for k, name in zip(keys, pnames):
        stacked[name].attrs["parameter"] = k
    if "excitation.amplitude" in keys:
        stacked[pnames[keys.index("excitation.amplitude")]].attrs["units"] = \
            parts[0]["amplitude"].attrs.get("units", "")
    attrs = {"format": FORMAT, "format_version": FORMAT_VERSION, "sinelab_version": _version(),
             "layout": layout, "kind": kind, "parameters": " ".join(keys),
             "parameter_names": " ".join(pnames),
             "excitation_channel": str(sweeps[0].metadata.get("excitation_channel", ""))}
    camp_name = sweeps[0].metadata.get("campaign")
    if campaign is not None:
        a = dict(campaign.attrs)
        camp_name = a.get("name", camp_name)
        for k in ("campaign_toml", "campaign_path", "description", "predict", "updated_utc"):
            if k in a and _attr(a[k]) is not None:
                attrs[k] = _attr(a[k])
    attrs["campaign"] = str(camp_name or "")
    stacked.attrs = attrs
    return stacked


def netcdf_ready(ds):
    """``ds`` as netCDF can hold it: a MultiIndex (the ``sweep`` dimension of a campaign
    dataset) reset to plain coordinates along its dimension; :func:`restore_index` is the
    inverse."""
    import pandas as pd

    multi = [k for k, idx in ds.xindexes.to_pandas_indexes().items()
             if isinstance(idx, pd.MultiIndex) and k in ds.dims]
    return ds.reset_index(multi) if multi else ds


def restore_index(ds):
    """A campaign dataset read back from a netCDF file (:func:`netcdf_ready`) with its
    ``sweep`` MultiIndex of the parameters (layouts ``sweep`` and ``sweep-point``) made
    again, so that ``ds.sel(alpha=10.0)`` works as before; any other dataset as it is::

        ds = restore_index(xr.open_dataset(path, engine="h5netcdf", group="campaign"))
    """
    xr = _xr("restore_index")
    import pandas as pd

    names = str(ds.attrs.get("parameter_names", "")).split()
    if ("sweep" not in ds.dims or "sweep" in ds.xindexes or not names
            or not all(n in ds.coords and ds[n].dims == ("sweep",) for n in names)):
        return ds
    attrs = {n: dict(ds[n].attrs) for n in names}
    index = pd.MultiIndex.from_arrays([ds[n].values for n in names], names=names)
    out = ds.drop_vars(names).assign_coords(
        xr.Coordinates.from_pandas_multiindex(index, "sweep"))
    for n in names:
        out[n].attrs.update(attrs[n])
    return out
