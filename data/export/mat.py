"""Sweeps as a MATLAB file (MATLAB 5 format, compressed, scipy.io.savemat), laid out so
that the Control System Toolbox takes a response as it is::

    load('res.mat')                         % one sweep: its variables at top level
    G = frd(H, frequency_hz, 'FrequencyUnit', 'Hz');

    load('campaign.mat')                    % several sweeps: one struct per sweep
    s = sweeps.amplitude_0_5_periods_20;    % fieldnames(sweeps) lists them, sweep_names
    G = frd(s.H, s.frequency_hz, 'FrequencyUnit', 'Hz');

**One sweep** exported: the variables below at the top level of the file. **Several
sweeps**: a struct ``sweeps`` with one field per sweep (its name made a MATLAB identifier)
holding the variables below, ``sweep_names`` (1 x S cell of the sweeps' own names, in the
order given) and ``names`` (the sweep names' table, see below).

Variables of a sweep (n points, in frequency order, :meth:`FRFDataset.by_frequency`;
column vectors are n x 1):

==================  ===================  ===================================================
variable            class, size          content
==================  ===================  ===================================================
``sweep_name``      char                 the sweep's name in the HDF5 file
``status``          char                 ``complete`` or ``partial``
``frequency_hz``    double, n x 1        frequency of each point [Hz]
``amplitude``       double, n x 1        excitation amplitude [the excitation channel's unit]
``<R>``             complex, n x 1       each response (``H``, ``C``...) [its unit]
``<R>_u``           double, n x 1        its standard uncertainty, both components together
                                         [the response's unit] (the response's MATLAB name
                                         then ``_u``; ``end_`` gives ``end_u``)
``settled``         logical, n x 1       the point met the settling tolerance
``flags``           struct of logical    one n x 1 field per flag (``excess_scatter``,
                                         instrument events)
``diagnostics``     struct               the other per-point diagnostics, n x 1 each:
                                         ``transient`` [1], ``settle_s`` [s],
                                         ``integration_s`` [s], ``settle_blocks`` [1],
                                         ``reason`` (cell of char, "" when settled)
``<ch>_phasor``     complex, n x K       each channel's phasors [the channel's unit],
                                         column j is harmonic order ``harmonic_orders(j)``
                                         (1, the fundamental, then 2, 3...; the phasors
                                         have no DC column, the DC level is not exported)
``<ch>_phasor_u``   double, n x K        their standard uncertainties
``harmonic_orders`` double, 1 x K        the harmonic order of each phasor column
``units``           struct of char       variable name -> unit (``units.H = 'V/V'``)
``responses``       struct of char       response -> its expression (``'y/x'``)
``names``           cell, m x 3          {kind, name in sinelab, MATLAB name} for every
                                         response, channel and flag
``config``          char                 the sweep's config (TOML text)
``metadata``        struct               the sweep's scalar attributes (times, versions,
                                         instrument JSON, campaign variant)
==================  ===================  ===================================================

Names: a response, channel, flag or sweep name that is not a MATLAB identifier (a letter,
then letters, digits and ``_``, at most 63 characters, no keyword), or that would clash
with another variable, is made one: other characters become ``_``, an ``x`` is put before
a leading digit or ``_``, a keyword gets a trailing ``_``, a clash a ``_2``, ``_3``...
The ``names`` table says which name became which. Sweep names of a campaign
(``amplitude-0.5_periods-20``) always need this.
"""

from __future__ import annotations

import os
import re
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

__all__ = ["MATLAB_KEYWORDS", "NAMELENGTHMAX", "matlab_name", "sweep_variables",
           "write_mat"]

#: MATLAB's longest identifier (``namelengthmax``)
NAMELENGTHMAX = 63

#: MATLAB's keywords (``iskeyword``): not allowed as variable or field names
MATLAB_KEYWORDS = frozenset({
    "break", "case", "catch", "classdef", "continue", "else", "elseif", "end", "for",
    "function", "global", "if", "otherwise", "parfor", "persistent", "return", "spmd",
    "switch", "try", "while"})

#: the variables every sweep has: names that responses and channels must not take
SWEEP_VARIABLES = ("sweep_name", "status", "frequency_hz", "amplitude", "settled", "flags",
                   "diagnostics", "harmonic_orders", "units", "responses", "names",
                   "config", "metadata")

_IDENT = re.compile(r"[A-Za-z][A-Za-z0-9_]*\Z")

# metadata attributes that are in the file as other variables already
_METADATA_SKIP = {"config_toml", "config_json", "config", "instrument", "harmonic_orders"}


def matlab_name(name: str, taken: set[str] | None = None) -> str:
    """``name`` as a valid MATLAB identifier not in ``taken`` (then added to it): the rules
    of the module docstring. A valid name not taken is returned as it is."""
    taken = set() if taken is None else taken
    s = re.sub(r"[^A-Za-z0-9_]", "_", str(name))
    if not s or not s[0].isalpha() or not s[0].isascii():
        s = "x" + s
    s = s[:NAMELENGTHMAX]
    if s in MATLAB_KEYWORDS:
        s += "_"
    out, k = s, 1
    while out in taken:
        k += 1
        tail = f"_{k}"
        out = s[:NAMELENGTHMAX - len(tail)] + tail
    assert _IDENT.match(out) and len(out) <= NAMELENGTHMAX
    taken.add(out)
    return out


def _column(a) -> np.ndarray:
    return np.asarray(a).reshape(-1, 1)


def _cell(rows: Iterable[Sequence[str]], width: int) -> np.ndarray:
    rows = list(rows)
    out = np.empty((len(rows), width), dtype=object)
    for i, row in enumerate(rows):
        for j, v in enumerate(row):
            out[i, j] = str(v)
    return out


def _scalar_metadata(metadata: Mapping[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    taken: set[str] = set()
    for key, value in metadata.items():
        if key in _METADATA_SKIP:
            continue
        if isinstance(value, (str, bool, np.bool_)):
            v: Any = value if isinstance(value, str) else bool(value)
        elif isinstance(value, (int, float, np.integer, np.floating)):
            v = float(value)
        else:
            continue
        out[matlab_name(key, taken)] = v
    return out


def sweep_variables(dataset, config_text: str | None = None) -> dict[str, Any]:
    """The variables of one sweep (the table of the module docstring) as a dict that
    :func:`scipy.io.savemat` writes: arrays, strings, dicts (structs) and object arrays
    (cells). ``config_text`` replaces the dataset's ``metadata["config_toml"]``."""
    ds = dataset.by_frequency()
    taken = set(SWEEP_VARIABLES)
    rows: list[tuple[str, str, str]] = []
    out: dict[str, Any] = {
        "sweep_name": str(ds.name),
        "status": str(ds.status),
        "frequency_hz": _column(np.asarray(ds.frequency_hz, dtype=float)),
        "amplitude": _column(np.asarray(ds.amplitude, dtype=float)),
    }
    excitation = ds.metadata.get("excitation_channel")
    units: dict[str, str] = {"frequency_hz": "Hz"}
    if excitation in ds.channels:
        units["amplitude"] = ds.channels[excitation].unit
    expressions: dict[str, str] = {}
    response_names = {r: matlab_name(r, taken) for r in ds.responses}
    for r, m in response_names.items():
        resp = ds.responses[r]
        out[m] = _column(np.asarray(resp.value, dtype=complex))
        units[m] = resp.unit
        expressions[m] = resp.expression
        rows.append(("response", r, m))
    for r, m in response_names.items():
        keyword = m.endswith("_") and m[:-1] in MATLAB_KEYWORDS
        mu = matlab_name(f"{m[:-1] if keyword else m}_u", taken)   # end_ -> end_u
        out[mu] = _column(np.asarray(ds.responses[r].uncertainty, dtype=float))
        units[mu] = ds.responses[r].unit
    for c, ch in ds.channels.items():
        mp = matlab_name(f"{c}_phasor", taken)
        mu = matlab_name(f"{mp}_u", taken)
        out[mp] = np.asarray(ch.phasor, dtype=complex).reshape(len(ds), -1)
        out[mu] = np.asarray(ch.uncertainty, dtype=float).reshape(len(ds), -1)
        units[mp] = units[mu] = ch.unit
        rows.append(("channel", c, mp))
    out["harmonic_orders"] = np.asarray(ds.harmonics, dtype=float).reshape(1, -1)
    diag = ds.diagnostics
    out["settled"] = _column(np.asarray(diag.get("settled", np.ones(len(ds))), dtype=bool))
    flags: dict[str, np.ndarray] = {}
    others: dict[str, Any] = {}
    flag_taken: set[str] = set()
    other_taken: set[str] = set()
    for k, v in diag.items():
        v = np.asarray(v)
        if k == "settled":
            continue
        if v.dtype.kind == "b":
            m = matlab_name(k, flag_taken)
            flags[m] = _column(v)
            rows.append(("flag", k, m))
        elif v.dtype.kind == "O":
            others[matlab_name(k, other_taken)] = _cell(([str(x)] for x in v), 1)
        else:
            others[matlab_name(k, other_taken)] = _column(v.astype(float))
    out["flags"] = flags
    out["diagnostics"] = others
    out["units"] = units
    out["responses"] = expressions
    out["names"] = _cell(rows, 3)
    text = ds.metadata.get("config_toml", "") if config_text is None else config_text
    out["config"] = str(text)
    out["metadata"] = _scalar_metadata(ds.metadata)
    return out


def write_mat(datasets: Sequence, path: str | os.PathLike, *,
              config_text: Mapping[str, str] | None = None) -> None:
    """Write the sweeps ``datasets`` (:class:`~sinelab.data.frf.FRFDataset`) to ``path``
    as a MATLAB 5 file (replaced in one piece, :func:`sinelab.data.atomic.atomic_path`):
    one sweep at the top level, several in a struct ``sweeps`` (module docstring).

    ``config_text`` maps a sweep's name to the config text its ``config`` holds (default:
    its ``metadata["config_toml"]``).
    """
    import scipy.io

    from sinelab.data.atomic import atomic_path
    from sinelab.data.errors import ConfigError

    datasets = list(datasets)
    if not datasets:
        raise ConfigError("datasets = []: give at least one sweep to export")
    texts = dict(config_text or {})
    if len(datasets) == 1:
        ds = datasets[0]
        content = sweep_variables(ds, texts.get(ds.name))
    else:
        taken: set[str] = set()
        sweeps: dict[str, Any] = {}
        rows = []
        for ds in datasets:
            m = matlab_name(ds.name, taken)
            sweeps[m] = sweep_variables(ds, texts.get(ds.name))
            rows.append(("sweep", ds.name, m))
        names = np.empty((1, len(datasets)), dtype=object)
        names[0, :] = [str(ds.name) for ds in datasets]
        content = {"sweeps": sweeps, "sweep_names": names, "names": _cell(rows, 3)}
    with atomic_path(path, parameter="path") as tmp:
        with open(tmp, "wb") as fh:
            scipy.io.savemat(fh, content, format="5", do_compression=True,
                             long_field_names=True, oned_as="column")
