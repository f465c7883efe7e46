"""Export sweeps read from a sinelab HDF5 file to the formats other tools read.

The format follows the output file's suffix (:data:`FORMATS`), or is named outright:

====================  =========  ==========================================================
suffix                format     writer
====================  =========  ==========================================================
``.csv``              csv        :func:`sinelab.data.export.csv.write_csv`: one sweep, a
                                 row per point (frequency_hz, R_re, R_im, R_mag_db,
                                 R_phase_deg; with ``uncertainty`` R_u, R_mag_db_u,
                                 R_phase_deg_u)
``.mat``              mat        :func:`sinelab.data.export.mat.write_mat`: MATLAB 5 file,
                                 laid out for ``frd(H, frequency_hz, 'FrequencyUnit',
                                 'Hz')``; every sweep given
``.uff``, ``.unv``    uff        :func:`sinelab.data.export.uff.write_uff`: universal file,
                                 a dataset 58 (binary 58b, double precision) per response
                                 of every sweep given (needs the ``uff`` extra, pyuff)
``.nc``               netcdf     :func:`sinelab.data.export.netcdf.write_netcdf` (needs the
                                 ``netcdf`` extra)
====================  =========  ==========================================================

Every writer replaces its file in one piece (:mod:`sinelab.data.atomic`): a refusal or a
failure leaves no file and no half-written one. The writers are imported when used, so
``import sinelab.data.export`` imports neither scipy.io nor pyuff.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Mapping, Sequence

from sinelab.data.errors import ConfigError

__all__ = ["FORMATS", "FORMAT_NAMES", "format_for", "export"]

#: output suffix (lower case) -> format name
FORMATS: dict[str, str] = {".csv": "csv", ".mat": "mat", ".uff": "uff", ".unv": "uff",
                           ".nc": "netcdf"}

#: the format names, in the order messages list them
FORMAT_NAMES: tuple[str, ...] = ("csv", "mat", "uff", "netcdf")


def format_for(path: str | os.PathLike, fmt: str | None = None) -> str:
    """The format to write ``path`` in: ``fmt`` when given (one of :data:`FORMAT_NAMES`),
    else the one of its suffix (:data:`FORMATS`, case ignored).

    Raises
    ------
    ConfigError
        ``fmt`` is not a format name, or (without ``fmt``) the suffix names none; the
        message starts ``fmt = ...`` or ``path = ...`` (the CLI shows its flags there).
    """
    names = ", ".join(FORMAT_NAMES)
    if fmt is not None:
        if fmt not in FORMAT_NAMES:
            raise ConfigError(f"fmt = {fmt!r}: not an export format; formats: {names}")
        return fmt
    suffix = Path(path).suffix
    found = FORMATS.get(suffix.lower())
    if found is None:
        said = f"suffix {suffix!r} names no export format" if suffix else (
            "no suffix to tell the export format")
        raise ConfigError(
            f"path = {str(path)!r}: {said}; suffixes: "
            + ", ".join(f"{s} ({n})" for s, n in FORMATS.items())
            + f", or name the format ({names})")
    return found


def export(datasets: Sequence, path: str | os.PathLike, fmt: str, *,
           uncertainty: bool = False,
           config_text: Mapping[str, str] | None = None, campaign=None) -> Path:
    """Write ``datasets`` (:class:`~sinelab.data.frf.FRFDataset`, each sorted by frequency
    first, :meth:`~sinelab.data.frf.FRFDataset.by_frequency`) to ``path`` as ``fmt``.

    Parameters
    ----------
    datasets : sequence of FRFDataset
        The sweeps, distinct names; exactly one for ``"csv"``.
    path : path-like
        The file to write (replaced in one piece); its folder must exist.
    fmt : str
        One of :data:`FORMAT_NAMES` (:func:`format_for` picks it from a suffix).
    uncertainty : bool
        csv: add the uncertainty columns; uff: add a real record of each response's
        standard uncertainty. The .mat and netCDF files always hold the uncertainties.
    config_text : mapping of str to str, optional
        The config TOML of each sweep by name, for the .mat file's ``config``; default
        each dataset's ``metadata["config_toml"]``.
    campaign : CampaignRecord or path-like, optional
        netcdf: the campaign the sweeps belong to; the file then also holds them stacked
        along its parameters (group ``/campaign``,
        :func:`sinelab.data.export.netcdf.write_netcdf`).

    Returns
    -------
    Path
        ``path``.
    """
    fmt = format_for(path, fmt)
    datasets = list(datasets)
    if not datasets:
        raise ConfigError("datasets = []: give at least one sweep to export")
    names = [ds.name for ds in datasets]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise ConfigError(f"datasets: sweep {twice[0]!r} given twice; give each sweep once")
    datasets = [ds.by_frequency() for ds in datasets]
    if fmt == "csv":
        if len(datasets) != 1:
            raise ConfigError(f"datasets: a CSV file holds one sweep, got {len(datasets)} "
                              f"({', '.join(names)}); export one, or use .mat, .uff or .nc")
        from sinelab.data.export.csv import write_csv

        write_csv(datasets[0], path, uncertainty=uncertainty)
    elif fmt == "mat":
        from sinelab.data.export.mat import write_mat

        write_mat(datasets, path, config_text=config_text)
    elif fmt == "uff":
        from sinelab.data.export.uff import write_uff

        write_uff(datasets, path, uncertainty=uncertainty)
    else:
        from sinelab.data.export.netcdf import write_netcdf

        write_netcdf(datasets, path, campaign=campaign)
    return Path(path)
