"""A fitted model's responses at the measured points, stored like predictions.

:func:`write_fit_curves` (``sweep fit ... --curves FIT.h5``) writes, for every measured
sweep the fit used, a sweep ``NAME-fit``: the fitted model evaluated at the sweep's
frequencies and excitation amplitudes, in the layout of the measurement (group attribute
``kind = "prediction"``, ``method = "fit"``). ``sweep report IN.h5 FIT.h5`` then draws it
as a further predicted curve beside the describing-function prediction ``NAME-pred``.

- A fit of the drive's physical parameters (:class:`~sinelab.identify.fit.result.FitResult`):
  the sweep's own instrument parameters with the fitted ones replaced, predicted with
  :func:`sinelab.identify.df.predict.predict_plan` (every channel and response).
- A rational fit (:class:`~sinelab.identify.fit.rational.RationalFit`): only the fitted
  response.
"""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace
from typing import Any, Mapping, Sequence

import numpy as np
from sinelab.data.errors import ConfigError
from sinelab.data.frf import FRFDataset, FRFPoint, ResponseSpec

#: suffix of a fitted model's curve paired with a measured sweep
FIT_SUFFIX = "-fit"


def _plan_of(ds: FRFDataset) -> SimpleNamespace:
    """What the predictor needs of a plan, from the measured points themselves (so a
    partial sweep gets the fit at the points it has)."""
    return SimpleNamespace(
        name=ds.name, frequency_hz=np.asarray(ds.frequency_hz, float),
        amplitude=np.asarray(ds.amplitude, float),
        excitation_channel=str(ds.metadata.get("excitation_channel", "")),
        integration=SimpleNamespace(harmonics=max(int(np.size(ds.harmonics)) - 1, 0)))


def _specs(ds: FRFDataset, names=None) -> tuple[ResponseSpec, ...]:
    return tuple(ResponseSpec(r.name, r.expression) for r in ds.responses.values()
                 if (names is None or r.name in names) and r.expression)


def model_instrument(ds: FRFDataset, fit) -> dict[str, Any]:
    """The simulated drive of a fit for sweep ``ds``: the sweep's own parameters (its
    excitation-independent settings such as alpha and delta) with the fitted ones
    replaced; a sweep without stored drive parameters (hardware) gets all of the fit's."""
    from sinelab.identify.fit.params import sweep_parameters

    own, _ = sweep_parameters(ds)
    values = {k: v["value"] for k, v in own.items()} if own else dict(fit.fixed)
    values.update({k: e.value for k, e in fit.estimates.items()})
    table: dict[str, Any] = {"kind": "sim:cd-drive"}
    for k, v in values.items():
        if k == "delay_s":
            continue   # the plant's delay is the drive's delay_samples
        table[k] = int(round(v)) if k in ("delay_samples", "seed") else float(v)
    # a fit curve is the model's response: no sensor noise
    table["noise_rms"] = 0.0
    return table


def _nan_points(ds: FRFDataset, values: Mapping[str, np.ndarray]) -> list[FRFPoint]:
    h = max(int(np.size(ds.harmonics)) - 1, 0)
    nan = np.full(h + 1, np.nan + 0j)
    out = []
    for k in range(len(ds)):
        out.append(FRFPoint(
            index=k, frequency_hz=float(ds.frequency_hz[k]), amplitude=float(ds.amplitude[k]),
            phasor={c: nan for c in ds.channels}, uncertainty={c: nan.real for c in ds.channels},
            dc={c: np.nan for c in ds.channels}, noise_rms={c: np.nan for c in ds.channels},
            thd={c: np.nan for c in ds.channels}, snr_db={c: np.nan for c in ds.channels},
            response={n: complex(v[k]) for n, v in values.items()},
            response_uncertainty={n: 0.0 for n in values}, settled=True, transient=0.0,
            settle_s=0.0, integration_s=0.0, settle_blocks=0, flags={}))
    return out


def fit_curve(ds: FRFDataset, fit, *, response: str | None = None) -> tuple[list[FRFPoint],
                                                                          tuple[ResponseSpec, ...]]:
    """The fitted model's points at the measured points of ``ds`` and the responses they
    hold. ``fit`` is a FitResult of the drive (every response of the sweep), or a
    RationalFit of ``response``."""
    if hasattr(fit, "freqresp"):
        if response is None or response not in ds.responses:
            raise ConfigError(f"response {response!r} is not in sweep {ds.name!r}; responses: "
                              + (", ".join(ds.responses) or "none"))
        values = {response: np.asarray(fit.freqresp(ds.frequency_hz), complex)}
        return _nan_points(ds, values), _specs(ds, {response})
    from sinelab.instruments import open_instrument

    from sinelab.identify.df.predict import predict_plan

    specs = _specs(ds)
    with open_instrument(model_instrument(ds, fit)) as inst:
        points = predict_plan(inst, _plan_of(ds), specs)[0]
    return points, specs


def write_fit_curves(output, datasets: Sequence[FRFDataset], fit, *, response: str | None = None,
                     source: str = "", overwrite: bool = False) -> list[str]:
    """Write ``NAME-fit`` for every dataset into a new file ``output`` (in one piece: a
    failure leaves no file; an existing one only with ``overwrite``); returns the names
    written."""
    from dataclasses import replace

    from sinelab.data.atomic import atomic_path
    from sinelab.data.store import ChannelInfo, Store, SweepLayout

    from sinelab.identify.df.predict import PREDICTION_EXTRA

    items = []
    for ds in datasets:
        points, specs = fit_curve(ds, fit, response=response)
        units = {c.name: c.unit for c in ds.channels.values()}
        layout = SweepLayout(
            channels=tuple(ChannelInfo(n, u) for n, u in units.items()), responses=specs,
            flags=(), harmonics=max(int(np.size(ds.harmonics)) - 1, 0),
            excitation_channel=str(ds.metadata.get("excitation_channel", "")),
            excitation_unit=units.get(str(ds.metadata.get("excitation_channel", "")), ""),
            extra=())
        if points and points[0].extra:
            layout = replace(layout, extra=PREDICTION_EXTRA)
        items.append((ds, points, layout))
    out = Path(output)
    if out.exists() and not overwrite:
        raise ConfigError(f"output = {str(out)!r}: exists; use overwrite=True to replace it")
    model = getattr(fit, "model", None) or f"rational ({getattr(fit, 'domain', 's')})"
    summary = json.dumps(_fit_summary(fit), default=float)

    with atomic_path(out, parameter="output", placeholder=False) as tmp, \
            Store(tmp, "w") as store:
        for ds, points, layout in items:
            attrs = {"kind": "prediction", "method": "fit", "model": str(model),
                     "fit_json": summary, "fit_source": str(source), "fitted_sweep": ds.name,
                     "direction": str(ds.metadata.get("direction", "")),
                     "config_json": str(ds.metadata.get("config_json", "")),
                     "description": f"fitted model ({model}) at the points of {ds.name}"}
            w = store.create_sweep(ds.name + FIT_SUFFIX, layout, points_planned=len(points),
                                   attrs=attrs)
            for p in points:
                w.append(p)
            w.finish("complete")
    return [ds.name + FIT_SUFFIX for ds, _, _ in items]


def _fit_summary(fit) -> dict[str, Any]:
    if hasattr(fit, "estimates"):
        return {"model": fit.model,
                "estimates": {k: {"value": e.value, "stderr": e.stderr,
                                  "ci95": [e.ci_low, e.ci_high], "unit": e.unit}
                              for k, e in fit.estimates.items()}}
    return {"model": "rational", "domain": fit.domain,
            "numerator": list(map(float, fit.numerator)),
            "denominator": list(map(float, fit.denominator)), "delay_s": float(fit.delay_s)}
