"""Sweeps as a netCDF-4 file (through xarray and h5netcdf; the ``netcdf`` extra).

What the file holds, read back with xarray (``engine="h5netcdf"``)::

    xr.open_dataset("res.nc", engine="h5netcdf")                       # one sweep
    xr.open_dataset("camp.nc", engine="h5netcdf", group="sweeps/NAME")  # one of several
    xr.open_dataset("camp.nc", engine="h5netcdf", group="campaign")     # the stack
    xr.open_datatree("camp.nc", engine="h5netcdf")                     # all of them

* **One sweep** (and no ``campaign``): its :func:`sinelab.data.labelled.dataset_to_xarray`
  dataset at the root of the file.
* **Several sweeps**: one group per sweep, ``/sweeps/<name>`` (the layout of the HDF5
  file), each holding that sweep's dataset as above (its own frequencies, in its own
  order, and its attributes); the root holds only attributes: ``format``,
  ``format_version``, ``sinelab_version``, ``layout = "groups"`` and ``sweeps`` (the
  names in the order given, separated by spaces: ``.attrs["sweeps"].split()``).
* With ``campaign`` (the campaign record of the file the sweeps come from) the group
  ``/campaign`` also holds the campaign's stacked dataset,
  :func:`sinelab.data.labelled.campaign_to_xarray` (``ds.PS.sel(alpha=10.0)`` on a full
  grid): ``xr.open_dataset(path, engine="h5netcdf", group="campaign")``; the root then
  also has the ``campaign`` attribute (its name). The stack is a group beside the sweeps,
  not the root, so that ``open_datatree`` does not have to align the sweeps' own
  frequency axes (a ``down`` sweep's frequencies descend) with the stack's. A stack indexed by a
  ``sweep`` MultiIndex (layouts ``sweep`` and ``sweep-point``) is stored with the
  index's levels as plain coordinates along ``sweep``:
  :func:`sinelab.data.labelled.restore_index` makes it again.

Complex values (responses, phasors, covariances) are stored as the netCDF-4 compound type
``{r, i}`` of doubles that h5netcdf writes for complex128 (the nc-complex convention,
``_PFNC_DOUBLE_COMPLEX_TYPE``; a valid netCDF-4 file, no ``invalid_netcdf``); xarray with
h5netcdf reads them back as complex128, bit for bit. Bools are stored as int8 with
xarray's ``dtype = "bool"`` attribute and read back as bool. Every quantity keeps its
``units`` attribute; each response ``R`` has its standard uncertainty ``R_u`` beside it.
The file is written in one piece (:func:`sinelab.data.atomic.atomic_path`): a failure
leaves the old file (or none) and no temporary file.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

from sinelab.data.atomic import atomic_path
from sinelab.data.errors import ConfigError, require
from sinelab.data.labelled import (FORMAT, FORMAT_VERSION, campaign_to_xarray,
                                   dataset_to_xarray, netcdf_ready)
from sinelab.data.store import Store, software_version
from sinelab.data.validate import check_name

__all__ = ["CAMPAIGN_GROUP", "ENGINE", "SWEEPS_GROUP", "write_netcdf"]

#: the xarray engine the files are written (and are meant to be read) with
ENGINE = "h5netcdf"
#: the group that holds one subgroup per sweep in a file of several sweeps
SWEEPS_GROUP = "sweeps"
#: the group that holds the stacked campaign dataset (``campaign`` given)
CAMPAIGN_GROUP = "campaign"


def write_netcdf(datasets: Sequence, path: str | os.PathLike, *, campaign=None) -> Path:
    """Write sweeps to a netCDF-4 file (the layout is in the module docstring).

    Parameters
    ----------
    datasets : sequence of FRFDataset
        The sweeps, distinct names.
    path : path-like
        The ``.nc`` file to write (replaced in one piece); its folder must exist.
    campaign : CampaignRecord or path-like, optional
        The campaign the sweeps belong to (:meth:`sinelab.data.store.Store.read_campaign`,
        or the path of the campaign's HDF5 file to read it from): the root then holds
        the sweeps stacked along the campaign's parameters, in group ``/campaign``.

    Returns
    -------
    Path
        ``path``.

    Raises
    ------
    ConfigError
        No sweeps, a sweep given twice, a sweep name that is not one path component
        (:func:`sinelab.data.validate.check_name`), a missing folder, a ``campaign`` file
        without a campaign.
    MissingDependencyError
        xarray or h5netcdf is not installed (the ``netcdf`` extra).
    """
    datasets = list(datasets)
    if not datasets:
        raise ConfigError("datasets = []: give at least one sweep to write")
    names = [ds.name for ds in datasets]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise ConfigError(f"datasets: sweep {twice[0]!r} given twice; give each sweep once")
    for n in names:   # each a group name: no "/", not "." or ".."
        check_name(n, "sweep name")
    xr = require("xarray", "netcdf", "netCDF export")
    require("h5netcdf", "netcdf", "netCDF export")
    if isinstance(campaign, (str, os.PathLike)):
        with Store(campaign, "r") as s:
            record = s.read_campaign()
        if record is None:
            raise ConfigError(f"campaign = {str(campaign)!r}: holds no campaign; pass the "
                              "campaign's HDF5 file, or no campaign")
        campaign = record
    sweeps = [dataset_to_xarray(ds) for ds in datasets]
    stack = None if campaign is None else netcdf_ready(
        campaign_to_xarray(datasets, campaign=campaign))
    if stack is None and len(sweeps) == 1:
        root, groups = sweeps[0], {}
    else:
        attrs = {"format": FORMAT, "format_version": FORMAT_VERSION,
                 "sinelab_version": software_version(), "layout": "groups",
                 "sweeps": " ".join(names)}
        if stack is not None:
            attrs["campaign"] = stack.attrs["campaign"]
        root = xr.Dataset(attrs=attrs)
        groups = {f"{SWEEPS_GROUP}/{n}": ds for n, ds in zip(names, sweeps)}
        if stack is not None:
            groups[CAMPAIGN_GROUP] = stack
    with atomic_path(path, parameter="path") as tmp:
        root.to_netcdf(tmp, mode="w", engine=ENGINE)
        for group, ds in groups.items():
            ds.to_netcdf(tmp, mode="a", engine=ENGINE, group=group)
    return Path(path)
