"""Time-domain scenarios on a simulated instrument: a sine, a shock, a black dot.

A simulation config is a TOML file (every key is checked; unknown keys are errors)::

    name = "cd-40hz"                    # letters, digits, _ . -
    description = "..."                 # optional
    [instrument]                        # any instrument (sim:cd-drive, sim:loop, sim:lti)
    kind = "sim:cd-drive"
    [scenario]
    kind = "sine"                       # "sine" | "shock" | "black-dot"
    duration_s = 0.2                    # recorded length, s
    settle_s = 0.5                      # simulated before t = 0 and discarded (default 0)
    record = ["i", "e", "o"]            # channels to keep (default: all)
    channel = "i"                       # output to drive (default: the only one)
    # sine:      amplitude, frequency_hz, ramp_s (0)
    # shock:     amplitude, width_s, start_s
    # black-dot: start_s, length_s (6e-4), amplitude + frequency_hz (optional sine),
    #            ramp_s (0), drift_force (optional force while the defect lasts),
    #            signal (the gated signal; default: the only one)

The excitation is a function of the time ``t`` (s), with ``t = 0`` at the first recorded
sample and the simulation starting at ``t = -settle_s`` from rest:

* **sine**: ``A w(t) sin(2 pi f t)``; ``w`` is a raised-cosine ramp from 0 to 1 over
  ``ramp_s`` from the start of the simulation (1 when ``ramp_s = 0``).
* **shock**: the half-sine pulse ``A sin(pi (t - start_s) / width_s)`` for
  ``start_s <= t <= start_s + width_s``, zero otherwise.
* **black-dot**: the disc defect of the CD drive: the gated signal (the sensed radial error
  ``e``) reads 0 for ``start_s <= t < start_s + length_s``, then the loop recovers. The
  defect changes nothing on a loop at rest (``e`` is 0 anyway): give a sine
  (``amplitude``, ``frequency_hz``), a ``drift_force`` or sensor noise to see it. The
  ``drift_force`` is a constant excitation for exactly the defect's samples (a force on the
  lens while the loop is blind, zero otherwise): on a loop at rest the blind controller's
  input stays 0, so its output does too whatever the controller, and every controller
  finds the same state when the defect ends (the comparable start of the paper's Fig. 16).
  Only instruments with a gated signal (a loop declaring ``gates``) can simulate it.

:func:`simulate` runs a config and returns a :class:`~sinelab.data.timeseries.TimeSeries`
with per-sample flags (exact per sample when the instrument can replay a run after
``reset()``, else per block of :data:`BLOCK_SAMPLES`).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from sinelab.data.errors import ConfigError
from sinelab.data.validate import Section, check_name, parse_toml, read_toml, check_number
from sinelab.instruments.base import MAX_FREQUENCY_RATIO

KINDS = ("sine", "shock", "black-dot")
#: samples per run() call; flags are refined to single samples where one fired
BLOCK_SAMPLES = 1024
#: most samples (settling and record) one simulation runs; they are held in memory
MAX_SAMPLES = 50_000_000
#: highest excitation frequency as a fraction of the sample rate (as for sweeps)


def _num(key: str, value, **bounds):
    return float(check_number(f"scenario.{key}", value, **bounds))


def _raised_cosine(t: np.ndarray, t0: float, ramp_s: float) -> np.ndarray:
    if ramp_s <= 0:
        return np.ones_like(t)
    x = np.clip((t - t0) / ramp_s, 0.0, 1.0)
    return 0.5 * (1.0 - np.cos(np.pi * x))


@dataclass(frozen=True, kw_only=True)
class Scenario:
    """Keys every scenario has (see the module docstring); subclasses add their own.

    Parameters
    ----------
    duration_s : float
        Recorded length, s (> 0).
    settle_s : float
        Simulated before ``t = 0`` with the excitation and discarded, s (>= 0).
    record : tuple of str or None
        Channels to keep (None: every channel of the instrument).
    channel : str or None
        Instrument output to drive (None: its only output).
    """

    kind = ""
    duration_s: float
    settle_s: float = 0.0
    record: tuple[str, ...] | None = None
    channel: str | None = None

    def __post_init__(self) -> None:
        _num("duration_s", self.duration_s, unit="s", gt=0)
        _num("settle_s", self.settle_s, unit="s", ge=0)
        if self.record is not None:
            if not (isinstance(self.record, (list, tuple)) and self.record
                    and all(isinstance(c, str) for c in self.record)):
                raise ConfigError(f"scenario.record = {self.record!r}: must be a non-empty "
                                  "list of channel names")
            if len(set(self.record)) != len(self.record):
                raise ConfigError(f"scenario.record = {list(self.record)!r}: names a channel "
                                  "twice")
            object.__setattr__(self, "record", tuple(self.record))
        if self.channel is not None and not isinstance(self.channel, str):
            raise ConfigError(f"scenario.channel = {self.channel!r}: must be a string")

    def check_rate(self, sample_rate_hz: float) -> None:
        """Checks that need the sample rate (whole samples, Nyquist, memory)."""
        if self.duration_s * sample_rate_hz < 2:
            raise ConfigError(f"scenario.duration_s = {self.duration_s!r}: shorter than two "
                              f"samples at {sample_rate_hz:g} Hz")
        total = (self.duration_s + self.settle_s) * sample_rate_hz
        if total > MAX_SAMPLES:
            raise ConfigError(f"scenario.duration_s = {self.duration_s!r}: with settle_s = "
                              f"{self.settle_s!r} that is {total:.3g} samples at "
                              f"{sample_rate_hz:g} Hz; at most {MAX_SAMPLES:.3g} are simulated "
                              "in one run")

    def _check_sine(self, sample_rate_hz: float, frequency_hz: float) -> None:
        top = MAX_FREQUENCY_RATIO * sample_rate_hz
        if frequency_hz > top:
            raise ConfigError(f"scenario.frequency_hz = {frequency_hz!r}: must be <= {top:g} Hz "
                              f"({MAX_FREQUENCY_RATIO:g} x the sample rate {sample_rate_hz:g} "
                              "Hz)")

    def excitation(self, time_s: np.ndarray) -> np.ndarray:
        """The excitation at ``time_s`` (s, from ``-settle_s``), in the output's unit.
        Every scenario kind (Sine, Shock, BlackDot) defines it."""
        raise TypeError(f"{type(self).__name__} is not a scenario kind: use Sine, Shock or BlackDot")

    def gate(self, time_s: np.ndarray) -> np.ndarray | None:
        """Mask of the gated signal at ``time_s`` (1 passes, 0 reads 0); None: no gate."""
        return None

    def peak(self) -> float:
        """Largest absolute excitation, for the output's full-scale check."""
        return 0.0

    def as_dict(self) -> dict[str, Any]:
        d = {"kind": self.kind, **asdict(self)}
        if d["record"] is not None:
            d["record"] = list(d["record"])
        return d


@dataclass(frozen=True, kw_only=True)
class Sine(Scenario):
    """``i = amplitude sin(2 pi frequency_hz t)`` with an optional raised-cosine ramp-in."""

    kind = "sine"
    amplitude: float
    frequency_hz: float
    ramp_s: float = 0.0

    def __post_init__(self) -> None:
        super().__post_init__()
        _num("amplitude", self.amplitude, gt=0)
        _num("frequency_hz", self.frequency_hz, unit="Hz", gt=0)
        _num("ramp_s", self.ramp_s, unit="s", ge=0)

    def check_rate(self, sample_rate_hz: float) -> None:
        super().check_rate(sample_rate_hz)
        self._check_sine(sample_rate_hz, self.frequency_hz)

    def excitation(self, time_s):
        t = np.asarray(time_s, dtype=float)
        w = _raised_cosine(t, -self.settle_s, self.ramp_s)
        return self.amplitude * w * np.sin(2 * np.pi * self.frequency_hz * t)

    def peak(self) -> float:
        return abs(self.amplitude)


@dataclass(frozen=True, kw_only=True)
class Shock(Scenario):
    """A half-sine pulse of ``amplitude`` (sign: direction) and ``width_s`` at ``start_s``."""

    kind = "shock"
    amplitude: float
    width_s: float
    start_s: float

    def __post_init__(self) -> None:
        super().__post_init__()
        a = _num("amplitude", self.amplitude)
        if a == 0:
            raise ConfigError("scenario.amplitude = 0: must be a number != 0 (its sign is the "
                              "direction of the pulse)")
        _num("width_s", self.width_s, unit="s", gt=0)
        _num("start_s", self.start_s, unit="s", ge=0, lt=self.duration_s)
        if self.start_s + self.width_s > self.duration_s:
            raise ConfigError(f"scenario.width_s = {self.width_s!r}: the pulse from start_s = "
                              f"{self.start_s!r} must end within duration_s = "
                              f"{self.duration_s!r}")

    def check_rate(self, sample_rate_hz: float) -> None:
        super().check_rate(sample_rate_hz)
        if self.width_s * sample_rate_hz < 2:
            raise ConfigError(f"scenario.width_s = {self.width_s!r}: shorter than two samples "
                              f"at {sample_rate_hz:g} Hz")

    def excitation(self, time_s):
        t = np.asarray(time_s, dtype=float)
        x = (t - self.start_s) / self.width_s
        on = (x >= 0) & (x <= 1)
        return np.where(on, self.amplitude * np.sin(np.pi * np.clip(x, 0, 1)), 0.0)

    def peak(self) -> float:
        return abs(self.amplitude)


@dataclass(frozen=True, kw_only=True)
class BlackDot(Scenario):
    """The gated signal reads 0 for ``length_s`` from ``start_s``; optional sine, optional
    constant ``drift_force`` during the defect (see the module docstring)."""

    kind = "black-dot"
    start_s: float
    length_s: float = 6e-4
    amplitude: float | None = None
    frequency_hz: float | None = None
    ramp_s: float = 0.0
    drift_force: float | None = None
    signal: str | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        _num("start_s", self.start_s, unit="s", ge=0, lt=self.duration_s)
        _num("length_s", self.length_s, unit="s", gt=0)
        if self.start_s + self.length_s > self.duration_s:
            raise ConfigError(f"scenario.length_s = {self.length_s!r}: the defect from start_s "
                              f"= {self.start_s!r} must end within duration_s = "
                              f"{self.duration_s!r}")
        if (self.amplitude is None) != (self.frequency_hz is None):
            given, other = (("amplitude", "frequency_hz") if self.frequency_hz is None
                            else ("frequency_hz", "amplitude"))
            raise ConfigError(f"scenario.{given} = {getattr(self, given)!r}: a sine during the "
                              f"defect needs scenario.{other} too")
        if self.amplitude is not None:
            _num("amplitude", self.amplitude, gt=0)
            _num("frequency_hz", self.frequency_hz, unit="Hz", gt=0)
        _num("ramp_s", self.ramp_s, unit="s", ge=0)
        if self.drift_force is not None and _num("drift_force", self.drift_force) == 0:
            raise ConfigError("scenario.drift_force = 0: must be a number != 0 (its sign is "
                              "the direction; leave it out for no force)")
        if self.signal is not None and not isinstance(self.signal, str):
            raise ConfigError(f"scenario.signal = {self.signal!r}: must be a signal name")

    def check_rate(self, sample_rate_hz: float) -> None:
        super().check_rate(sample_rate_hz)
        if self.length_s * sample_rate_hz < 1:
            raise ConfigError(f"scenario.length_s = {self.length_s!r}: shorter than one sample "
                              f"at {sample_rate_hz:g} Hz")
        if self.frequency_hz is not None:
            self._check_sine(sample_rate_hz, self.frequency_hz)

    def excitation(self, time_s):
        t = np.asarray(time_s, dtype=float)
        x = np.zeros_like(t)
        if self.amplitude is not None:
            w = _raised_cosine(t, -self.settle_s, self.ramp_s)
            x = self.amplitude * w * np.sin(2 * np.pi * self.frequency_hz * t)
        if self.drift_force is not None:
            x = x + self.drift_force * (1.0 - self.gate(t))
        return x

    def gate(self, time_s):
        t = np.asarray(time_s, dtype=float)
        return np.where((t >= self.start_s) & (t < self.start_s + self.length_s), 0.0, 1.0)

    @property
    def end_s(self) -> float:
        """End of the defect, s (the first sample at or after it reads ``e`` again)."""
        return self.start_s + self.length_s

    def peak(self) -> float:
        return abs(self.amplitude or 0.0) + abs(self.drift_force or 0.0)


_CLASSES: dict[str, type[Scenario]] = {"sine": Sine, "shock": Shock, "black-dot": BlackDot}


def scenario_from_table(table: Any) -> Scenario:
    """A :class:`Scenario` from the ``[scenario]`` table (every key checked)."""
    sec = Section(table, "scenario")
    kind = sec.string("kind", choices=KINDS)
    cls = _CLASSES[kind]
    keys = [f.name for f in dataclasses.fields(cls)]
    kwargs = {key: sec.raw(key) for key in keys if sec.has(key)}
    try:
        sec.finish(also_allowed=keys)
    except ConfigError as exc:
        raise ConfigError(f"{exc} (for kind = {kind!r})") from None
    required = [f.name for f in dataclasses.fields(cls)
                if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]
    for key in required:
        if key not in kwargs:
            raise ConfigError(f"scenario.{key} is missing: kind = {kind!r} requires it")
    for key in ("channel", "signal"):
        if key in kwargs and not isinstance(kwargs[key], str):
            raise ConfigError(f"scenario.{key} = {kwargs[key]!r}: must be a string")
    return cls(**kwargs)


@dataclass(frozen=True, eq=False)
class SimulationConfig:
    """A validated simulation config (see the module docstring).

    Attributes
    ----------
    name, description : str
    instrument : dict
        The ``[instrument]`` table for :func:`sinelab.instruments.open_instrument`.
    sample_rate_hz : float
    scenario : Scenario
    source : str
        The TOML text (stored with the result).
    """

    name: str
    instrument: dict
    sample_rate_hz: float
    scenario: Scenario
    description: str = ""
    source: str = ""
    path: Path | None = None
    raw: dict = field(default_factory=dict)

    def to_json(self) -> str:
        return json.dumps(self.raw, default=str)


def load_simulation_config(path) -> SimulationConfig:
    """Read and validate a TOML simulation config (errors name the key and value)."""
    table, text = read_toml(path)
    return simulation_config_from_table(table, source=text, path=Path(path))


def parse_simulation_config(text: str, *, path: Path | None = None) -> SimulationConfig:
    return simulation_config_from_table(parse_toml(text, path), source=text, path=path)


def simulation_config_from_table(table: Mapping[str, Any], *, source: str = "",
                                 path: Path | None = None) -> SimulationConfig:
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
    scenario = scenario_from_table(top.raw("scenario"))
    top.finish()
    scenario.check_rate(fs)
    return SimulationConfig(name=name, instrument=dict(inst), sample_rate_hz=float(fs),
                            scenario=scenario, description=description, source=source,
                            path=path, raw=dict(table))


# -- running ---------------------------------------------------------------------------

def _gated_signals(inst) -> tuple[str, ...]:
    """The signals a gate mask can act on (a loop's ``gates``); () for other instruments."""
    return tuple(getattr(getattr(inst, "loop", None), "gates", ()) or ())


def _resolve(inst, scenario: Scenario):
    """Excitation output, recorded channels and the gate row, checked against ``inst``."""
    outputs = [c.name for c in inst.outputs]
    if scenario.channel is None:
        if len(outputs) != 1:
            raise ConfigError(f"scenario.channel is missing: {inst.kind} has outputs "
                              f"{', '.join(outputs)}; name the one to drive")
        out = outputs[0]
    elif scenario.channel not in outputs:
        raise ConfigError(f"scenario.channel = {scenario.channel!r}: {inst.kind} can drive only "
                          + ", ".join(outputs))
    else:
        out = scenario.channel
    full = next(c for c in inst.outputs if c.name == out)
    if scenario.peak() > full.full_scale:
        key = "amplitude"
        if isinstance(scenario, BlackDot) and scenario.drift_force is not None:
            key = "drift_force" if scenario.amplitude is None else "amplitude + |drift_force|"
        raise ConfigError(f"scenario.{key} = {scenario.peak()!r}: exceeds the full scale "
                          f"{full.full_scale:g} {full.unit} of output {out!r}")
    names = [c.name for c in inst.channels]
    record = list(scenario.record) if scenario.record is not None else names
    for ch in record:
        if ch not in names:
            raise ConfigError(f"scenario.record: channel {ch!r} is not recorded by {inst.kind}; "
                              f"channels: {', '.join(names)}")
    gate_row = None
    if isinstance(scenario, BlackDot):
        gates = _gated_signals(inst)
        if not gates:
            raise ConfigError(f"scenario.kind = 'black-dot': {inst.kind} has no gated signal "
                              "(a black dot makes a sensed signal read 0); use an instrument "
                              "whose loop declares gates, such as sim:cd-drive")
        if scenario.signal is None:
            if len(gates) != 1:
                raise ConfigError(f"scenario.signal is missing: {inst.kind} gates "
                                  f"{', '.join(gates)}; name the one the defect blanks")
            gate_row = 0
        elif scenario.signal not in gates:
            raise ConfigError(f"scenario.signal = {scenario.signal!r}: {inst.kind} can gate "
                              f"only {', '.join(gates)}")
        else:
            gate_row = gates.index(scenario.signal)
    return out, record, gate_row


def _stream(inst, out: str, x: np.ndarray, gate: np.ndarray | None, segments, keep_from: int):
    """Run the segments ``[(k0, k1), ...]`` in order: the data of the segments from sample
    ``keep_from`` on (every channel), and the flags raised in each segment."""
    parts: dict[str, list[np.ndarray]] = {c.name: [] for c in inst.channels}
    fired = []
    for k0, k1 in segments:
        if gate is None:
            rec = inst.run({out: x[k0:k1]})
        else:
            rec = inst.run({out: x[k0:k1]}, gate=gate[:, k0:k1])
        if k0 >= keep_from:
            for ch, a in rec.data.items():
                parts.setdefault(ch, []).append(np.asarray(a, dtype=float))
        fired.append({k for k, v in rec.flags.items() if v})
    return {ch: np.concatenate(v) if v else np.zeros(0) for ch, v in parts.items()}, fired


def _blocks(k0: int, k1: int, block: int) -> list[tuple[int, int]]:
    return [(k, min(k + block, k1)) for k in range(k0, k1, block)]


def _refined(segments, fired, first_recorded: int):
    """The segments with every flagged recorded block split into single samples, and the
    rest merged into as few calls as possible (never across ``first_recorded``)."""
    out: list[tuple[int, int]] = []
    single = False
    for (k0, k1), f in zip(segments, fired):
        if f and k0 >= first_recorded:
            out.extend((k, k + 1) for k in range(k0, k1))
            single = True
        elif out and not single and out[-1][1] == k0 and k0 != first_recorded:
            out[-1] = (out[-1][0], k1)
        else:
            out.append((k0, k1))
            single = False
    return out


@dataclass(frozen=True, eq=False)
class ScenarioInputs:
    """What :func:`run_scenario` feeds an instrument, sample by sample.

    Attributes
    ----------
    channel : str
        The driven output.
    record : list of str
        The channels to keep.
    settle_samples, samples : int
        Samples simulated before ``t = 0`` (discarded) and recorded.
    time_s : ndarray, shape (settle_samples + samples,)
        Time of every simulated sample, s (``t = 0`` at the first recorded one).
    excitation : ndarray, shape (settle_samples + samples,)
        The driven output's samples.
    gate : ndarray, shape (n_gated_signals, settle_samples + samples) or None
        The gate masks (1 passes, 0 reads 0); None without a gated signal.
    """

    channel: str
    record: list
    settle_samples: int
    samples: int
    time_s: np.ndarray
    excitation: np.ndarray
    gate: np.ndarray | None


def scenario_inputs(inst, scenario: Scenario) -> ScenarioInputs:
    """The inputs of ``scenario`` on the open instrument ``inst``, checked against it."""
    fs = float(inst.sample_rate_hz)
    scenario.check_rate(fs)
    out, record, gate_row = _resolve(inst, scenario)
    n0 = int(round(scenario.settle_s * fs))
    n = int(round(scenario.duration_s * fs))
    t_all = (np.arange(n0 + n) - n0) / fs
    x = np.ascontiguousarray(scenario.excitation(t_all), dtype=float)
    gate = None
    if gate_row is not None:
        gate = np.ones((len(_gated_signals(inst)), n0 + n))
        gate[gate_row] = scenario.gate(t_all)
    return ScenarioInputs(out, record, n0, n, t_all, x, gate)


def run_scenario(inst, scenario: Scenario, *, block_samples: int = BLOCK_SAMPLES):
    """Run ``scenario`` on an open instrument at rest.

    Returns
    -------
    time_s : ndarray, shape (n,)
        Recorded sample times, s (0 at the first recorded sample).
    data : dict of str to ndarray, shape (n,)
        Every recorded channel (not only ``scenario.record``).
    flags : dict of str to ndarray of bool, shape (n,)
        One array per flag of ``inst.flag_names``.
    info : dict
        ``channel`` (the driven output), ``record`` (channels asked for),
        ``flag_resolution_samples`` (1: exact), ``settle_flags`` (flags raised while
        settling), ``settle_s`` (as simulated: whole samples).
    """
    fs = float(inst.sample_rate_hz)
    inputs = scenario_inputs(inst, scenario)
    out, record, x, gate = inputs.channel, inputs.record, inputs.excitation, inputs.gate
    n0, n = inputs.settle_samples, inputs.samples
    block = max(1, int(block_samples))
    # blocks never straddle t = 0, so flags raised while settling stay there
    segments = _blocks(0, n0, block) + _blocks(n0, n0 + n, block)
    data, fired = _stream(inst, out, x, gate, segments, n0)
    resolution = 1  # no recorded block raised a flag: "never" is exact
    if any(f and k0 >= n0 for (k0, _), f in zip(segments, fired)):
        resolution = block
        if hasattr(inst, "reset"):
            # replay from rest with the flagged blocks one sample at a time; keep it when it
            # reproduces the first run exactly (a deterministic simulator), else the blocks
            fine = _refined(segments, fired, n0)
            inst.reset()
            data2, fired2 = _stream(inst, out, x, gate, fine, n0)
            if all(np.array_equal(data[ch], data2[ch]) for ch in data):
                segments, fired, resolution = fine, fired2, 1
    flags = {name: np.zeros(n, dtype=bool) for name in inst.flag_names}
    settle_flags: set[str] = set()
    for (k0, k1), f in zip(segments, fired):
        if k0 < n0:
            settle_flags |= f
            continue
        for name in f:
            flags.setdefault(name, np.zeros(n, dtype=bool))[k0 - n0:k1 - n0] = True
    info = {"channel": out, "record": record, "flag_resolution_samples": int(resolution),
            "settle_flags": sorted(settle_flags), "settle_s": n0 / fs}
    return np.arange(n) / fs, data, flags, info


def simulate(config: SimulationConfig, *, block_samples: int = BLOCK_SAMPLES):
    """Open the config's instrument, run its scenario, return a :class:`TimeSeries`.

    The instrument starts at rest; ``settle_s`` of the excitation is simulated before
    ``t = 0`` and discarded. Nothing is written (see
    :func:`sinelab.data.timeseries.write_simulation`).
    """
    from sinelab.data.store import software_version, utc_now
    from sinelab.data.timeseries import TimeSeries
    from sinelab.instruments import open_instrument

    inst = open_instrument(config.instrument)
    try:
        time_s, data, flags, info = run_scenario(inst, config.scenario,
                                                 block_samples=block_samples)
        units = {c.name: c.unit for c in inst.channels}
        fs = float(inst.sample_rate_hz)
        description = inst.describe()
    finally:
        inst.close()
    record = info.pop("record")
    metadata = {
        "description": config.description,
        "scenario": config.scenario.as_dict(),
        "config_toml": config.source,
        "config": config.raw,
        "instrument": description,
        "sample_rate_hz": fs,
        "software_version": software_version(),
        "created_utc": utc_now(),
        **info,
    }
    return TimeSeries(name=config.name, time_s=time_s,
                      channels={ch: data[ch] for ch in record},
                      units={ch: units[ch] for ch in record}, flags=flags, metadata=metadata)
