"""The cd-drive's parameter sets, for its fits: the measured sweeps read from a sinelab
file (:func:`load_datasets`), each sweep's drive parameter set (the shipped drive < the
sweep's own instrument parameters < the caller's override; :func:`sweep_parameters`,
:func:`override_table`, :func:`parameter_set`) and a fitted set written as a drive
parameter file (:func:`write_parameter_file`).

The fit itself (model, weights, optimiser) is :mod:`sinelab.identify.fit.plant`, whose
module docstring describes the parameter sets.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import tomli_w
from sinelab.data.atomic import write_atomically
from sinelab.data.errors import ConfigError
from sinelab.data.frf import FRFDataset
from sinelab.data.store import PREDICTION_SUFFIX

from sinelab.identify.fit.result import FitResult

#: the model whose parameter sets these are (:mod:`sinelab.instruments.cddrive`)
MODEL = "cd-drive"
#: parameters that are whole numbers
INTEGER_PARAMETERS = ("delay_samples", "seed")


# -- reading ---------------------------------------------------------------------------


def load_datasets(path, names: Sequence[str] | None = None) -> list[FRFDataset]:
    """The measured sweeps of a sinelab file (predictions and ``NAME-pred`` left out).

    ``names`` picks sweeps by name (a ConfigError names one the file does not hold).
    """
    from sinelab.data.store import Store

    with Store(path, "r") as store:
        measured = [x["name"] for x in store.summaries()
                    if x["kind"] != "prediction" and not x["name"].endswith(PREDICTION_SUFFIX)]
        pick = measured if names is None else [str(n) for n in (
            [names] if isinstance(names, str) else names)]
        for n in pick:
            if n not in measured:
                raise ConfigError(f"sweep {n!r} is not a measured sweep of {path}; "
                                  f"measured sweeps: {', '.join(measured) or 'none'}")
        # in frequency order (an auto-resolution sweep is stored as measured)
        return [store.read(n).by_frequency() for n in pick]


# -- parameter sets ----------------------------------------------------------------------


def sweep_parameters(ds: FRFDataset) -> tuple[dict, str]:
    """The sweep's own drive parameters ``{name: {"value", "unit", "provenance"}}``."""
    desc = ds.metadata.get("instrument")
    if not isinstance(desc, Mapping) and isinstance(ds.metadata.get("instrument_json"), str):
        import json

        try:
            desc = json.loads(ds.metadata["instrument_json"])
        except ValueError:
            desc = None
    own = desc.get("parameters") if isinstance(desc, Mapping) else None
    if desc and desc.get("kind") == "sim:cd-drive" and isinstance(own, Mapping):
        out = {k: dict(v) if isinstance(v, Mapping) else {"value": v} for k, v in own.items()}
        return out, f"sweep {ds.name!r} ({desc.get('parameter_source', 'instrument')})"
    return {}, "shipped heertjes2006 (the sweep has no drive parameters)"


def override_table(parameters) -> dict[str, Any]:
    """``{name: value}`` of a caller's override: None (none), a mapping of name to value
    (or to ``{"value": ...}``), or a drive parameter file's path."""
    from sinelab.instruments.cddrive import load_parameters

    if parameters is None:
        return {}
    if isinstance(parameters, (str, os.PathLike)):
        return {k: e["value"] for k, e in load_parameters(parameters).items()}
    if not isinstance(parameters, Mapping):
        raise ConfigError(f"parameters = {parameters!r}: must be a mapping of name to value "
                          "or a parameter file path")
    return {str(k): v.get("value") if isinstance(v, Mapping) else v
            for k, v in parameters.items()}


def check_parameter_value(where: str, value, *, positive: bool = True,
                          integer: bool = False):
    """A parameter's value as a float (an int when ``integer``): a finite number, > 0 (or
    >= 0 unless ``positive``), whole when ``integer``; else a ConfigError naming ``where``."""
    ok = (not isinstance(value, bool) and isinstance(value, (int, float, np.integer,
                                                              np.floating))
          and math.isfinite(float(value)))
    ok = ok and (not integer or float(value) == round(float(value)))
    ok = ok and (float(value) > 0 if positive else float(value) >= 0)
    if not ok:
        what = "a whole number" if integer else "a finite number"
        raise ConfigError(f"{where} = {value!r}: must be {what} {'> 0' if positive else '>= 0'}")
    return int(round(float(value))) if integer else float(value)


def parameter_set(ds: FRFDataset, override: Mapping[str, Any]) -> tuple[dict, dict, str]:
    """``(values, table, source)`` of one sweep: shipped < sweep's own < ``override``;
    ``values`` has every parameter and ``delay_s``, ``table`` their units and provenance."""
    from sinelab.instruments.cddrive import load_parameters

    table = {k: dict(e) for k, e in load_parameters().items()}
    own, source = sweep_parameters(ds)
    for k, e in own.items():
        table[k] = {"value": e.get("value"), "unit": str(e.get("unit", "")),
                    "provenance": str(e.get("provenance", ""))}
    values = {k: e["value"] for k, e in table.items()}
    allowed = list(table) + ["delay_s"]
    for k, v in override.items():
        if k not in allowed:
            raise ConfigError(f"parameters.{k}: unknown parameter; the cd-drive has "
                              f"{', '.join(allowed)}")
        values[k] = v
    source += " with the given parameters" if override else ""
    for k in values:
        values[k] = check_parameter_value(
            f"parameters.{k}", values[k],
            positive=k not in ("alpha", "delta", "noise_rms", "delay_s", "seed"),
            integer=k in INTEGER_PARAMETERS)
    values.setdefault("delay_s", values["delay_samples"] / values["sample_rate_hz"])
    table["delay_s"] = {"value": values["delay_s"], "unit": "s",
                        "provenance": "the plant's total delay, delay_samples / sample_rate_hz"}
    return values, table, source


# -- parameter files -----------------------------------------------------------------------


def _fit_provenance(e, sweeps: str, how: str, what: str = "") -> str:
    return (f"fit: {what}{e.value:.6g} ± {(e.ci_high - e.ci_low) / 2:.2g} {e.unit} (95 %: "
            f"[{e.ci_low:.6g}, {e.ci_high:.6g}]) from sweeps {sweeps}{how}")


def write_parameter_file(result: FitResult, path, *, base=None, name: str | None = None,
                         description: str | None = None) -> Path:
    """Write the fitted parameter set as a drive parameter file (TOML).

    The content is that of ``data/drives/heertjes2006.toml`` (``name``, ``description``,
    ``[parameters]`` of ``{value, unit, provenance}``, here written as the tables
    ``[parameters.NAME]`` by :func:`tomli_w.dumps`, after comment lines with the fit's
    table), so ``[instrument] kind = "sim:cd-drive"`` with ``parameters = "FIT.toml"`` (a
    path as the process sees it) simulates the fitted drive. Values are
    ``result.values()`` exactly (floats in their shortest round-trip form), also the fixed
    ones the sweeps had (``alpha``, ``noise_rms``, ...; where they differ from the reference
    file, the provenance says so).
    Units, order and the fixed parameters' provenance come from ``base`` (a parameter
    file; default: the table the fit used); fitted ones get ``"fit: value ± U95 unit (95
    %: [lo, hi]) from sweeps ..."``. A fitted ``delay_s`` is not a parameter of the file
    (the simulator's delay is whole samples): ``delay_samples`` becomes ``round(delay_s
    fs)`` (at least 1), the fitted ``delay_s`` is in its provenance. Written in one piece
    (:func:`sinelab.data.atomic.write_atomically`).
    """
    from sinelab.instruments.cddrive import load_parameters

    reference = load_parameters(base)
    if base is not None:
        import tomllib

        table = {k: dict(e) for k, e in reference.items()}
        base_name = str(tomllib.loads(Path(base).read_text(encoding="utf-8")).get("name", ""))
    else:
        table = {k: dict(e) for k, e in (result.info.get("parameter_table") or reference).items()}
        base_name = "cd-drive"
    table.pop("delay_s", None)
    values = result.values()
    for k, e in table.items():          # a value the sweeps had other than the file's
        ref = reference.get(k)
        if ref is not None and k in values and values[k] != ref["value"]:
            e["provenance"] = (f"as the fitted sweeps had it ({base or 'the shipped set'} has "
                               f"{ref['value']!r}: {ref['provenance']})")
    sweeps = ", ".join(result.sweeps)
    how = f" ({result.info.get('kind', 'discrete')} model, {', '.join(result.responses)})"
    entries = {}
    for k in list(table) + [k for k in values if k not in table]:
        if k in values and k != "delay_s":
            e, est = table.get(k, {}), result.estimates.get(k)
            entries[k] = {"value": _file_value(k, values[k]),
                          "unit": (est.unit if est else "") or str(e.get("unit", "")),
                          "provenance": _fit_provenance(est, sweeps, how) if est
                          else str(e.get("provenance", ""))}
    if "delay_s" in result.estimates:
        est = result.estimates["delay_s"]
        samples = est.value * float(values["sample_rate_hz"])
        whole = max(int(round(samples)), 1)
        entries["delay_samples"]["value"] = whole
        entries["delay_samples"]["provenance"] = _fit_provenance(
            est, sweeps, how, "delay_s = ") + (
            f": {samples:.4g} samples, kept whole for the simulator: {whole}")
    document = {"name": str(name or base_name + "-fit"),
                "description": str(description or f"{MODEL} parameters fitted to {sweeps}"),
                "parameters": entries}
    header = ["# Drive parameters fitted by sinelab.identify.fit.plant.fit_model"]
    header += [f"# {line}" for line in result.table().splitlines()]
    text = "\n".join(header) + "\n" + tomli_w.dumps(document)
    return write_atomically(path, text, parameter="path")


def _file_value(name: str, value) -> int | float:
    """A parameter's value as the file holds it: whole parameters as int, others float."""
    if name in INTEGER_PARAMETERS:
        return int(round(float(value)))
    return float(value)
