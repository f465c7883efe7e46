"""Dropout studies of the CD drive: a config, and its run (predicted and searched levels).

The **dropout level** at a frequency is the largest sinusoidal force amplitude ``î`` (N) at
the process input at which the drive keeps track (until ``|e| > e_max`` or the controller
output saturates). A study (:func:`load_dropout_config`, every key checked) predicts it by
eqs. (14)-(15) (:func:`sinelab.identify.df.dropout_prediction.predicted_dropout`: the
nominal drive and its two linear limits) and searches it in the time domain
(:func:`sinelab.identify.df.dropout_search.search_dropout`: a bisection on ``î`` per
frequency, each trial simulated from rest); :func:`run_dropout` returns both as a
:class:`sinelab.data.dropout_store.DropoutDataset`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

from sinelab.data.dropout_store import DropoutDataset, DropoutLevels
from sinelab.data.errors import ConfigError
from sinelab.data.validate import Section, check_name, parse_toml, read_toml

from sinelab.instruments.base import MAX_FREQUENCY_RATIO

from sinelab.identify.df.describing import LINEAR_MODELS
from sinelab.identify.df.dropout_prediction import SATURATION, PredictedLevels, predicted_dropout
from sinelab.identify.df.dropout_search import DropoutSearch, TrialEvent, search_dropout

# -- configuration ---------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class DropoutConfig:
    """A validated dropout config (see :func:`dropout_config_from_table`)."""

    name: str
    instrument: dict
    frequency_hz: np.ndarray
    periods: int = 20
    ramp_periods: float = 10.0
    rtol: float = 1e-2
    model_kind: str = "continuous"
    saturation: str = "balance"
    compare_linear: bool = False
    description: str = ""
    source: str = ""
    path: Path | None = None
    raw: dict = field(default_factory=dict)

    def variant_instrument(self, variant: str) -> dict:
        """The ``[instrument]`` table of a gain setting: ``low_gain`` sets alpha = 0,
        ``high_gain`` delta = 0 (gain alpha everywhere)."""
        inst = dict(self.instrument)
        if variant == "low_gain":
            inst["alpha"] = 0.0
        elif variant == "high_gain":
            inst["delta"] = 0.0
        return inst


def _grid(sec: Section) -> np.ndarray:
    keys = ("start_hz", "stop_hz", "points")
    if sec.has("list_hz"):
        given = [k for k in keys if sec.has(k)]
        if given:
            raise ConfigError(f"dropout.{given[0]} = {sec.raw(given[0])!r}: give either list_hz "
                              "or start_hz/stop_hz/points, not both")
        f = np.array(sec.numbers("list_hz", unit="Hz", gt=0))
        if f.size > 1 and not np.all(np.diff(f) > 0):
            raise ConfigError(f"dropout.list_hz = {f.tolist()!r}: must be strictly increasing "
                              "(Hz)")
        return f
    for k in keys:
        if not sec.has(k):
            raise ConfigError(f"dropout.{k} is missing: give start_hz, stop_hz and points, or "
                              "list_hz")
    start = sec.number("start_hz", unit="Hz", gt=0)
    stop = sec.number("stop_hz", unit="Hz", gt=start)
    points = sec.number("points", integer=True, ge=2, le=10_000)
    return np.geomspace(start, stop, points)


def dropout_config_from_table(table: Mapping[str, Any], *, source: str = "",
                              path: Path | None = None) -> DropoutConfig:
    """Validate a dropout config given as nested mappings (as parsed from TOML)::

        name = "cd-dropout"                 # letters, digits, _ . -
        description = "..."                 # optional
        [instrument]                        # kind = "sim:cd-drive" and its overrides
        [dropout]
        start_hz, stop_hz, points           # log-spaced, Hz | list_hz = [...]
        periods = 20                        # steady periods per trial (integer >= 1)
        ramp_periods = 10                   # raised-cosine ramp-in (>= 0)
        rtol = 0.01                         # relative bracket width (1e-6 .. 0.5)
        model = "continuous"                # prediction: "continuous" | "discrete"
        saturation = "balance"              # "balance" | "simple"
        compare_linear = false              # also search alpha = 0 and delta = 0
    """
    top = Section(table, "")
    name = top.string("name")
    check_name(name)
    description = top.string("description", "")
    inst = top.raw("instrument")
    if not isinstance(inst, Mapping):
        raise ConfigError(f"[instrument] must be a table, got {inst!r}")
    if inst.get("kind") != "sim:cd-drive":
        raise ConfigError(f"instrument.kind = {inst.get('kind')!r}: a dropout study needs "
                          "'sim:cd-drive' (its model gives the predictions)")
    sec = Section(top.raw("dropout"), "dropout")
    freqs = _grid(sec)
    periods = sec.number("periods", 20, integer=True, ge=1, le=100_000)
    ramp = float(sec.number("ramp_periods", 10.0, unit="periods", ge=0, le=100_000))
    rtol = float(sec.number("rtol", 1e-2, ge=1e-6, le=0.5))
    model_kind = sec.string("model", "continuous", choices=LINEAR_MODELS)
    saturation = sec.string("saturation", "balance", choices=SATURATION)
    compare = sec.boolean("compare_linear", False)
    sec.finish()
    top.finish()
    from sinelab.instruments.registry import open_instrument

    with open_instrument(dict(inst)) as opened:  # checks every instrument key
        fs = float(opened.sample_rate_hz)
    top_f = MAX_FREQUENCY_RATIO * fs
    if freqs.max() > top_f:
        what = ("dropout.list_hz contains" if sec.has("list_hz") else "dropout.stop_hz =")
        raise ConfigError(f"{what} {float(freqs.max())!r}: must be <= {top_f:g} Hz "
                          f"({MAX_FREQUENCY_RATIO:g} x the sample rate {fs:g} Hz)")
    return DropoutConfig(name=name, instrument=dict(inst), frequency_hz=freqs,
                         periods=int(periods), ramp_periods=ramp, rtol=rtol,
                         model_kind=model_kind, saturation=saturation,
                         compare_linear=compare, description=description, source=source,
                         path=path, raw=dict(table))


def load_dropout_config(path) -> DropoutConfig:
    """Read and validate a TOML dropout config (errors name the key and value)."""
    table, text = read_toml(path)
    return dropout_config_from_table(table, source=text, path=Path(path))


def parse_dropout_config(text: str, *, path: Path | None = None) -> DropoutConfig:
    return dropout_config_from_table(parse_toml(text, path), source=text, path=path)


# -- running a study -------------------------------------------------------------------

def _as_levels(pred: PredictedLevels, found: DropoutSearch | None) -> DropoutLevels:
    kw = dict(i_drop_predicted=pred.i_drop, i_track_predicted=pred.i_track,
              i_sat_predicted=pred.i_sat, o_hat_predicted=pred.o_hat,
              gain_predicted=pred.gain, limit_predicted=pred.limit)
    if found is not None:
        kw.update(i_drop_measured=found.i_drop, i_drop_measured_lo=found.i_lo,
                  i_drop_measured_hi=found.i_hi, limit_measured=found.limit,
                  trials=found.trials)
    return DropoutLevels(**kw)


def run_dropout(config: DropoutConfig, *,
                progress: Callable[[TrialEvent], None] | None = None) -> DropoutDataset:
    """Predict and search the dropout levels of a config; the linear limits are always
    predicted, and searched too when ``compare_linear``.

    Returns
    -------
    DropoutDataset
        Ready for :func:`sinelab.data.dropout_store.write_dropout`.
    """
    from sinelab.data.store import software_version, utc_now
    from sinelab.instruments.registry import open_instrument

    f = config.frequency_hz
    variants = ("nominal", "low_gain", "high_gain") if config.compare_linear else ("nominal",)
    found: dict[str, DropoutSearch] = {}
    description = None
    pred = None
    for variant in variants:
        with open_instrument(config.variant_instrument(variant)) as inst:
            if variant == "nominal":
                description = inst.describe()
                pred = predicted_dropout(inst.model, f, model_kind=config.model_kind,
                                         instrument=inst, saturation=config.saturation)

            def tagged(ev, variant=variant):
                if progress is not None:
                    progress(TrialEvent(ev.index, ev.frequency_hz, ev.amplitude, ev.fired,
                                        ev.trials, ev.finished, variant))

            found[variant] = search_dropout(inst, f, periods=config.periods,
                                            ramp_periods=config.ramp_periods,
                                            rtol=config.rtol, progress=tagged)
    levels = {v: _as_levels(getattr(pred, v), found.get(v))
              for v in ("nominal", "low_gain", "high_gain")}
    metadata = {
        "description": config.description,
        "config_toml": config.source,
        "config": config.raw,
        "instrument": description,
        "model_kind": config.model_kind,
        "saturation": config.saturation,
        "e_max_m": pred.e_max_m,
        "o_sat_n": pred.o_sat_n,
        "periods": config.periods,
        "ramp_periods": config.ramp_periods,
        "rtol": config.rtol,
        "compare_linear": config.compare_linear,
        "software_version": software_version(),
        "created_utc": utc_now(),
    }
    json.dumps(metadata, default=str)  # provenance must serialise
    return DropoutDataset(name=config.name, frequency_hz=f, levels=levels, metadata=metadata)
