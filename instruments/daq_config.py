"""Configuration of the ``daq`` instrument: the ``[instrument]`` table checked in pure Python.

Holds :class:`AnalogOutput`, :class:`AnalogInput` and :class:`DAQConfig` (with
:meth:`DAQConfig.from_table`), the terminal names and the sanity bounds. Nothing here needs
the NI-DAQmx driver or the ``nidaqmx`` package, so a config is validated (and its errors
reported) before the driver is loaded. The config format, the streaming and the driver are
described in :mod:`sinelab.instruments.daq`, which uses these names.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Any, Mapping

from sinelab.data.errors import ConfigError
from sinelab.data.validate import Section, check_number

#: terminal configurations accepted in configs -> nidaqmx.constants.TerminalConfiguration
TERMINALS = {"rse": "RSE", "nrse": "NRSE", "diff": "DIFF", "pseudodiff": "PSEUDO_DIFF"}
#: sanity bounds; the device checks its own limits when the tasks are created
MAX_RANGE_V = 1000.0
MAX_SAMPLE_RATE_HZ = 10e6
MAX_LEAD_S = 10.0

_DEVICE = re.compile(r"[A-Za-z][A-Za-z0-9_]*\Z")
_PHYS = {"ao": re.compile(r"ao(\d+)\Z", re.IGNORECASE), "ai": re.compile(r"ai(\d+)\Z", re.IGNORECASE)}


def _check_channel_name(table: str, name: Any) -> None:
    if not isinstance(name, str) or not name.isidentifier():
        raise ConfigError(f"[instrument.{table}] name {name!r}: must be an identifier (letters, "
                          "digits and '_', not starting with a digit)")


def _check_physical(path: str, value: Any, kind: str) -> str:
    if not isinstance(value, str) or not _PHYS[kind].match(value):
        what = "an analog output" if kind == "ao" else "an analog input"
        if isinstance(value, str) and "/" in value:
            raise ConfigError(f"{path}.channel = {value!r}: give the channel without the device "
                              f"(instrument.device names it): {value.rsplit('/', 1)[1]!r}")
        raise ConfigError(f"{path}.channel = {value!r}: must be {what} channel such as "
                          f"'{kind}0'")
    return value.lower()


def _resolve_scale(path: str, units: Any, scale: Any) -> float:
    """``scale`` (units per volt) checked; 1 when absent and the units are volts."""
    if not isinstance(units, str) or not units.strip():
        raise ConfigError(f"{path}.units = {units!r}: must be a non-empty string")
    if scale is None:
        if units != "V":
            raise ConfigError(f"{path}.units = {units!r}: needs scale ({units} per V)")
        return 1.0
    if (isinstance(scale, bool) or not isinstance(scale, (int, float))
            or not math.isfinite(scale) or scale == 0):
        raise ConfigError(f"{path}.scale = {scale!r}: must be a finite nonzero number "
                          f"({units} per V)")
    return float(scale)


@dataclass(frozen=True)
class AnalogOutput:
    """One analog output: ``name`` drives physical ``channel`` within ``+-range_v`` volts;
    the excitation is in ``units``, ``scale`` units per volt."""

    name: str
    channel: str
    range_v: float = 10.0
    units: str = "V"
    scale: float | None = None

    def __post_init__(self) -> None:
        _check_channel_name("outputs", self.name)
        path = f"instrument.outputs.{self.name}"
        object.__setattr__(self, "channel", _check_physical(path, self.channel, "ao"))
        check_number(f"{path}.range_v", self.range_v, unit="V", gt=0, le=MAX_RANGE_V)
        object.__setattr__(self, "scale", _resolve_scale(path, self.units, self.scale))

    @property
    def full_scale(self) -> float:
        """Largest excitation amplitude, in :attr:`units`."""
        return float(self.range_v) * abs(float(self.scale))


@dataclass(frozen=True)
class AnalogInput:
    """One analog input: physical ``channel`` measured within ``+-range_v`` volts with the
    ``terminal`` configuration; samples in ``units``, ``scale`` units per volt."""

    name: str
    channel: str
    range_v: float
    terminal: str
    units: str = "V"
    scale: float | None = None

    def __post_init__(self) -> None:
        _check_channel_name("inputs", self.name)
        path = f"instrument.inputs.{self.name}"
        object.__setattr__(self, "channel", _check_physical(path, self.channel, "ai"))
        check_number(f"{path}.range_v", self.range_v, unit="V", gt=0, le=MAX_RANGE_V)
        if self.terminal not in TERMINALS:
            raise ConfigError(f"{path}.terminal = {self.terminal!r}: must be one of "
                              + ", ".join(repr(t) for t in TERMINALS))
        object.__setattr__(self, "scale", _resolve_scale(path, self.units, self.scale))

    @property
    def full_scale(self) -> float:
        return float(self.range_v) * abs(float(self.scale))


def _check_unique(table: str, specs) -> None:
    seen_names: set[str] = set()
    seen: dict[str, str] = {}
    for s in specs:
        if s.name in seen_names:
            raise ConfigError(f"[instrument.{table}] name {s.name!r}: used twice")
        seen_names.add(s.name)
        if s.channel in seen:
            raise ConfigError(f"instrument.{table}.{s.name}.channel = {s.channel!r}: already "
                              f"used by {table[:-1]} {seen[s.channel]!r}")
        seen[s.channel] = s.name


@dataclass(frozen=True)
class DAQConfig:
    """A validated ``[instrument]`` table of ``kind = "daq"`` (the format is in the docstring
    of :mod:`sinelab.instruments.daq`)."""

    device: str
    sample_rate_hz: float
    outputs: tuple[AnalogOutput, ...]
    inputs: tuple[AnalogInput, ...]
    reference: str | None = None
    lead_s: float = 0.1

    def __post_init__(self) -> None:
        if not isinstance(self.device, str) or not _DEVICE.match(self.device):
            raise ConfigError(f"instrument.device = {self.device!r}: must be an NI-DAQmx device "
                              "name such as 'Dev1' (letters, digits, '_'; see `sweep devices`)")
        check_number("instrument.sample_rate_hz", self.sample_rate_hz, unit="Hz", gt=0,
                     le=MAX_SAMPLE_RATE_HZ)
        check_number("instrument.lead_s", self.lead_s, unit="s", gt=0, le=MAX_LEAD_S)
        if self.lead_s * self.sample_rate_hz < 1:
            raise ConfigError(f"instrument.lead_s = {self.lead_s!r}: must be at least one sample "
                              f"(>= {1 / self.sample_rate_hz:g} s at {self.sample_rate_hz:g} Hz)")
        for table, specs, cls in (("outputs", self.outputs, AnalogOutput),
                                  ("inputs", self.inputs, AnalogInput)):
            if not isinstance(specs, tuple) or not specs or not all(isinstance(s, cls)
                                                                     for s in specs):
                raise ConfigError(f"[instrument.{table}]: needs at least one "
                                  f"[instrument.{table}.NAME] table")
            _check_unique(table, specs)
        names = [i.name for i in self.inputs]
        if self.reference is not None and self.reference not in names:
            raise ConfigError(f"instrument.reference = {self.reference!r}: must be one of the "
                              f"inputs ({', '.join(names)})")

    @property
    def lead_samples(self) -> int:
        return max(1, int(round(self.lead_s * self.sample_rate_hz)))

    @classmethod
    def from_table(cls, config: Mapping[str, Any]) -> "DAQConfig":
        """Validate an ``[instrument]`` table; every key is checked, unknown keys refused."""
        sec = Section(config, "instrument")
        sec.string("kind")
        device = sec.raw("device")
        fs = sec.raw("sample_rate_hz")
        reference = sec.string("reference", None)
        lead_s = sec.raw("lead_s", 0.1)
        outputs = tuple(AnalogOutput(**_sub(sec, "outputs", name, ("channel",),
                                            ("range_v", "units", "scale")))
                        for name in _names(sec, "outputs"))
        inputs = tuple(AnalogInput(**_sub(sec, "inputs", name, ("channel", "range_v", "terminal"),
                                          ("units", "scale")))
                       for name in _names(sec, "inputs"))
        sec.finish()
        return cls(device=device, sample_rate_hz=fs, outputs=outputs, inputs=inputs,
                   reference=reference, lead_s=lead_s)


def _names(sec: Section, table: str) -> list[str]:
    raw = sec.raw(table)
    example = ('channel = "ao0"' if table == "outputs"
               else 'channel = "ai0", range_v = 10.0, terminal = "diff"')
    if not isinstance(raw, Mapping) or not raw:
        raise ConfigError(f"instrument.{table} = {raw!r}: must hold one table per channel, "
                          f"e.g. [instrument.{table}.NAME] with {example}")
    for name, value in raw.items():
        _check_channel_name(table, name)
        if not isinstance(value, Mapping):
            raise ConfigError(f"instrument.{table}.{name} = {value!r}: must be a table, e.g. "
                              f"[instrument.{table}.{name}] with {example}")
    return list(raw)


def _sub(sec: Section, table: str, name: str, required, optional) -> dict[str, Any]:
    sub = Section(sec.table[table][name], f"instrument.{table}.{name}")
    kw: dict[str, Any] = {"name": name}
    for key in required:
        kw[key] = sub.raw(key)
    for key in optional:
        if sub.has(key):
            kw[key] = sub.raw(key)
    sub.finish(also_allowed=optional)
    return kw
