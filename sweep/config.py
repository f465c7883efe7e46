"""Sweep configuration: TOML in, validated plans and instrument table out.

A config has these tables (every key is checked; unknown keys are errors)::

    name = "resonance"                  # sweep name: letters, digits, _ . -
    description = "..."                 # optional
    [instrument]   kind, sample_rate_hz (where the backend has no default),
                   kind-specific keys (see the backend)
    [excitation]   channel, amplitude (number or {frequency_hz=[..], value=[..]}),
                   ramp_periods (10), ramp_min_s (0)
    [frequencies]  start_hz, stop_hz, points, spacing ("log"|"lin") | list_hz,
                   direction ("up"|"down"|"up-down")
    [settling]     mode ("adaptive"|"fixed"), periods (5), min_s (0), tolerance (1e-4),
                   max_s (10), noise_floor_s (1)
    [integration]  periods (10), min_s (0), harmonics (4), blocks (10)
    [responses]    NAME = "a/b" or "-a/b"
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from sinelab.data.errors import ConfigError
from sinelab.data.frf import ResponseSpec, parse_responses
from sinelab.data.validate import Section, check_name, parse_toml, read_toml

from sinelab.sweep.plan import (Integration, Level, Ramp, Resolution, Settling, SweepPlan,
                                frequency_grid, make_plans)

TOP_LEVEL = ("name", "description", "instrument", "excitation", "frequencies", "settling",
             "integration", "responses")


@dataclass(frozen=True, eq=False)
class SweepConfig:
    """A validated sweep configuration.

    Attributes
    ----------
    name : str
    instrument : dict
        The ``[instrument]`` table, handed to :func:`sinelab.instruments.open_instrument`
        (which validates the backend's keys).
    sample_rate_hz : float
    excitation_channel : str
    amplitude : float or dict
    frequency_hz : ndarray
        Requested frequencies, ascending, Hz.
    direction : str
    settling, integration, ramp
    responses : tuple of ResponseSpec
    source : str
        The TOML text (stored in every file for provenance).
    path : Path or None
    """

    name: str
    instrument: dict
    sample_rate_hz: float
    excitation_channel: str
    amplitude: Any
    frequency_hz: np.ndarray
    direction: str
    settling: Settling
    integration: Integration
    ramp: Ramp
    responses: tuple[ResponseSpec, ...]
    description: str = ""
    resolution: Resolution = field(default_factory=Resolution)
    level: Level | None = None
    source: str = ""
    path: Path | None = None
    raw: dict = field(default_factory=dict)

    def plans(self) -> tuple[SweepPlan, ...]:
        return make_plans(
            name=self.name, sample_rate_hz=self.sample_rate_hz,
            excitation_channel=self.excitation_channel, frequency_hz=self.frequency_hz,
            amplitude=self.amplitude, direction=self.direction, settling=self.settling,
            integration=self.integration, ramp=self.ramp, resolution=self.resolution,
            level=self.level)

    def to_json(self) -> str:
        """The config as parsed (TOML tables), as JSON, for the file's provenance."""
        return json.dumps(self.raw, default=str)


def load_config(path) -> SweepConfig:
    """Read and validate a TOML sweep config.

    Raises
    ------
    ConfigError
        Missing file, TOML syntax error, or any bad key; the message names it.
    """
    table, text = read_toml(path)
    return config_from_table(table, source=text, path=Path(path))


def parse_config(text: str, *, path: Path | None = None) -> SweepConfig:
    return config_from_table(parse_toml(text, path), source=text, path=path)


def config_from_table(table: Mapping[str, Any], *, source: str = "",
                      path: Path | None = None) -> SweepConfig:
    """Validate a config given as nested mappings (as parsed from TOML)."""
    top = Section(table, "")
    name = top.string("name")
    check_name(name)
    description = top.string("description", "")
    inst = top.raw("instrument")
    if not isinstance(inst, Mapping):
        raise ConfigError(f"[instrument] must be a table, got {inst!r}")
    from sinelab.instruments.registry import sample_rate_of

    fs = sample_rate_of(inst)

    exc = Section(top.raw("excitation"), "excitation")
    channel = exc.string("channel")
    amplitude = exc.raw("amplitude")
    ramp = Ramp(periods=exc.number("ramp_periods", 10.0, unit="periods", ge=0),
                min_s=exc.number("ramp_min_s", 0.0, unit="s", ge=0))
    level = None
    if exc.has("level"):
        lv = Section(exc.raw("level"), "excitation.level")
        level = Level(channel=lv.string("channel"),
                      target=lv.number("target", gt=0),
                      tolerance=lv.number("tolerance", 0.01, gt=0, lt=1),
                      max_amplitude=lv.number("max_amplitude", math.inf, gt=0),
                      max_iterations=lv.number("max_iterations", 8, integer=True, ge=1,
                                               le=100))
        lv.finish()
    exc.finish()

    fr = Section(top.raw("frequencies"), "frequencies")
    spacing = fr.string("spacing", "log", choices=("log", "lin"))
    direction = fr.string("direction", "up", choices=("up", "down", "up-down"))
    list_hz = fr.raw("list_hz", None)
    if list_hz is not None:
        list_hz = fr.numbers("list_hz", unit="Hz", gt=0)
    freqs = frequency_grid(start_hz=fr.raw("start_hz", None), stop_hz=fr.raw("stop_hz", None),
                           points=fr.raw("points", None), spacing=spacing, list_hz=list_hz)
    resolution = Resolution(
        mode=fr.string("resolution", "fixed", choices=("fixed", "auto")),
        max_step_db=fr.number("max_step_db", 1.0, unit="dB", gt=0),
        max_step_deg=fr.number("max_step_deg", 10.0, unit="deg", gt=0),
        min_step_ratio=fr.number("min_step_ratio", 1.002, gt=1, lt=10),
        max_points=fr.number("max_points", 2000, integer=True, ge=2, le=100_000),
        monotonic=fr.boolean("monotonic", False))
    fr.finish()

    st = Section(top.raw("settling", {}), "settling")
    settling = Settling(
        mode=st.string("mode", "adaptive", choices=("adaptive", "fixed")),
        periods=st.number("periods", 5.0, unit="periods", ge=0),
        min_s=st.number("min_s", 0.0, unit="s", ge=0),
        tolerance=st.number("tolerance", 1e-4, ge=1e-9, lt=1),
        max_s=st.number("max_s", 10.0, unit="s", gt=0),
        noise_floor_s=st.number("noise_floor_s", 1.0, unit="s", ge=0))
    st.finish()

    it = Section(top.raw("integration", {}), "integration")
    integration = Integration(
        periods=it.number("periods", 10, integer=True, ge=1),
        min_s=it.number("min_s", 0.0, unit="s", ge=0),
        harmonics=it.number("harmonics", 4, integer=True, ge=0, le=50),
        blocks=it.number("blocks", 10, integer=True, ge=1, le=1000))
    it.finish()

    responses = parse_responses(top.raw("responses", {}))
    top.finish()

    cfg = SweepConfig(
        name=name, instrument=dict(inst), sample_rate_hz=float(fs), excitation_channel=channel,
        amplitude=amplitude, frequency_hz=freqs, direction=direction, settling=settling,
        integration=integration, ramp=ramp, responses=responses, description=description,
        source=source, path=path, raw=dict(table), resolution=resolution, level=level)
    cfg.plans()  # validates frequencies against the sample rate and the amplitude table
    return cfg
