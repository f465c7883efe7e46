"""``kind = "daq"``: an NI-DAQmx device (the ``daq`` extra: nidaqmx) as a streaming instrument.

Config (``[instrument]``; every key is checked before the driver is loaded)::

    [instrument]
    kind = "daq"
    device = "Dev1"             # NI-DAQmx device name (see `sweep devices`)
    sample_rate_hz = 50000.0    # one sample clock for every input and output
    reference = "u_mon"         # optional: the input the excitation is looped back into
    lead_s = 0.1                # optional: output queued ahead of the recording, s

    [instrument.outputs.u]      # one table per analog output (at least one)
    channel = "ao0"             # physical channel of the device
    range_v = 10.0              # optional: symmetric range +-range_v, V (default 10)
    units = "V"                 # optional: unit of the excitation (default "V")
    scale = 1.0                 # optional: units per volt at the connector (default 1)

    [instrument.inputs.y]       # one table per analog input (at least one)
    channel = "ai1"
    range_v = 1.0               # symmetric range +-range_v, V (required)
    terminal = "diff"           # "rse", "nrse", "diff" or "pseudodiff" (required)
    units = "m"                 # optional: unit of the samples (default "V") ...
    scale = 2.5e-4              # ... and units per volt (required when units is not "V")

Channel and output names are identifiers (they appear in ``[responses]``); a physical
channel is used once. An output's full scale is ``range_v * |scale|`` in its units, so the
engine refuses a plan beyond it before anything is played.

**Streaming.** Two tasks run on one sample clock: the analog-input task is the master,
the analog-output task is clocked by ``/DEV/ai/SampleClock`` and is started first, so
both begin on the input task's start. Output is continuous and regeneration-free
(``RegenerationMode.DONT_ALLOW_REGENERATION``): every sample played was written by
:meth:`DAQ.run`, which writes its block through an ``AnalogMultiChannelWriter`` and
reads as many samples through an ``AnalogMultiChannelReader``, in pieces of ``lead``
samples (``lead = round(lead_s * sample_rate_hz)``). The output stream starts with
``lead`` zeros, so input sample ``j`` answers output sample ``j - lead``: the record of a
block lags its excitation by ``record_delay_samples = lead`` samples, and ``lead``
samples of output are still queued whenever :meth:`DAQ.run` returns, so the output does
not run dry between blocks. The engine delays its demodulation reference by the same
amount (:mod:`sinelab.sweep.scheduler`). Converter delays (the filters of
delta-sigma devices) remain in the response unless a ``reference`` input records the
excitation: a ratio to it cancels them.

**Flags.** ``clipped``: an input peaked within 1 % of its ``range_v``.
``input_overflow`` / ``output_underflow``: DAQmx reported that the input buffer was
overwritten or the output ran out of samples; the stream is restarted (``lead`` zeros
again, the alignment kept) and the point is measured again (``repeat_flags``, as for the
sound card). Counts are in :meth:`DAQ.describe`.

**Without the driver** opening raises :class:`~sinelab.instruments.base.InstrumentUnavailable`
in one line (the config is validated first, so config errors are reported anyway). This
module is the only one that imports ``nidaqmx``, and only when an instrument is opened.

**Layout.** The config dataclasses and their checks (:class:`AnalogOutput`,
:class:`AnalogInput`, :class:`DAQConfig`, ``TERMINALS``, the ``MAX_*`` bounds) live in
:mod:`sinelab.instruments.daq_config` (import them from there); this module holds the
driver loading, :func:`list_devices` and the :class:`DAQ` instrument.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from sinelab.data.errors import ConfigError

from sinelab.instruments.base import Channel, InstrumentBase, InstrumentError, InstrumentUnavailable, Record
from sinelab.instruments.daq_config import TERMINALS, DAQConfig

#: a block whose input peaks at or above this fraction of range_v is flagged clipped
CLIP_FRACTION = 0.99
#: stream restarts allowed within one run() before it gives up
MAX_RESTARTS = 3
#: DAQmx errors that mean a gap in the record (looked up by name in nidaqmx.error_codes)
OVERFLOW_ERRORS = ("SAMPLES_NO_LONGER_AVAILABLE", "INPUT_FIFO_OVERFLOW", "INPUT_FIFO_OVERFLOW_2",
                   "INPUT_FIFO_OVERFLOW_3", "ACQ_STOPPED_TO_PREVENT_INTERMEDIATE_BUFFER_OVERFLOW")
UNDERFLOW_ERRORS = ("GEN_STOPPED_TO_PREVENT_REGEN_OF_OLD_SAMPLES",
                    "GEN_STOPPED_TO_PREVENT_INTERMEDIATE_BUFFER_REGEN_OF_OLD_SAMPLES",
                    "OUTPUT_FIFO_UNDERFLOW", "OUTPUT_FIFO_UNDERFLOW_2", "DAC_UNDERFLOW",
                    "SAMPLES_NO_LONGER_WRITEABLE")


# -- the driver ---------------------------------------------------------------------------------
class DriverNotFound(InstrumentUnavailable):
    """The nidaqmx package is installed but the NI-DAQmx driver (its C library) is not."""


def _first_line(exc: BaseException) -> str:
    lines = [s.strip() for s in str(exc).splitlines() if s.strip()]
    return lines[0] if lines else type(exc).__name__


def load_nidaqmx():
    """Import ``nidaqmx`` and the submodules used here; one-line error when missing."""
    try:
        import nidaqmx
        import nidaqmx.constants
        import nidaqmx.error_codes
        import nidaqmx.errors
        import nidaqmx.stream_readers
        import nidaqmx.stream_writers
        import nidaqmx.system
    except ImportError as exc:
        raise InstrumentUnavailable(
            f'instrument.kind = "daq" needs the daq extra (the nidaqmx package: '
            f"{_first_line(exc)}): pip install 'sinelab[daq]'") from None
    return nidaqmx


def _nidaqmx_error_types(nidaqmx) -> tuple[type, ...]:
    """nidaqmx's exception roots: ``DaqNotFoundError`` derives from ``errors.Error``, not
    from ``DaqError``."""
    errors = nidaqmx.errors
    return tuple(t for t in (getattr(errors, "Error", None), errors.DaqError) if t is not None)


def local_system(nidaqmx):
    """The local NI-DAQmx system, the driver loaded; :class:`DriverNotFound` without it."""
    errors = nidaqmx.errors
    try:
        system = nidaqmx.system.System.local()
        system.driver_version  # noqa: B018 -- loads the C library
    except (OSError, *_nidaqmx_error_types(nidaqmx)) as exc:
        text = _first_line(exc)
        if isinstance(exc, OSError):   # the library is there but cannot be loaded
            why, fix = "the NI-DAQmx driver cannot be loaded", "reinstall NI-DAQmx from ni.com"
        elif isinstance(exc, getattr(errors, "DaqNotSupportedError", ())):
            why, fix = "NI-DAQmx does not run on this platform", "NI-DAQmx needs Windows or Linux"
        elif (isinstance(exc, getattr(errors, "DaqNotFoundError", ()))
              or "could not find an installation of ni-daqmx" in text.lower()):
            why, fix = "the NI-DAQmx driver is not installed", "install NI-DAQmx from ni.com"
        else:
            raise InstrumentError(f'instrument.kind = "daq": NI-DAQmx failed to start '
                                  f"({text})") from None
        raise DriverNotFound(f'instrument.kind = "daq": {why} (nidaqmx: {text}); {fix}, or use '
                             "a simulated instrument") from None
    return system


@dataclass(frozen=True)
class DeviceInfo:
    """One NI-DAQmx device as :func:`list_devices` reports it."""

    name: str
    product_type: str
    ai_channels: tuple[str, ...]
    ao_channels: tuple[str, ...]
    simulated: bool = False


def _short(names) -> tuple[str, ...]:
    return tuple(str(n).rsplit("/", 1)[-1] for n in names)


def list_devices() -> tuple[str, tuple[DeviceInfo, ...]]:
    """The driver version and the devices NI-DAQmx knows.

    Raises
    ------
    DriverNotFound
        nidaqmx is installed, the NI-DAQmx driver is not.
    InstrumentUnavailable
        The nidaqmx package is not installed.
    """
    nidaqmx = load_nidaqmx()
    system = local_system(nidaqmx)
    try:
        v = system.driver_version
        version = f"{v.major_version}.{v.minor_version}.{v.update_version}"
        out = []
        for name in system.devices.device_names:
            d = system.devices[name]
            out.append(DeviceInfo(name=name, product_type=str(d.product_type),
                                  ai_channels=_short(d.ai_physical_chans.channel_names),
                                  ao_channels=_short(d.ao_physical_chans.channel_names),
                                  simulated=bool(d.is_simulated)))
    except _nidaqmx_error_types(nidaqmx) as exc:
        raise InstrumentError(f"NI-DAQmx: cannot list the devices ({_first_line(exc)})") from None
    return version, tuple(out)


# -- the instrument -------------------------------------------------------------------------------
class DAQ(InstrumentBase):
    """See the module docstring. Open with :meth:`from_config`; close when done."""

    kind = "daq"
    flag_names = ("clipped", "input_overflow", "output_underflow")
    repeat_flags = ("input_overflow", "output_underflow")

    def __init__(self, config: DAQConfig):
        if not isinstance(config, DAQConfig):
            raise ConfigError(f"DAQ(config = {config!r}): must be a DAQConfig")
        self.config = config
        dev = config.device
        self.sample_rate_hz = float(config.sample_rate_hz)
        self.outputs = tuple(Channel(o.name, o.units, f"{dev}/{o.channel}, +-{o.range_v:g} V",
                                     o.full_scale) for o in config.outputs)
        self.channels = tuple(
            Channel(i.name, i.units, f"{dev}/{i.channel} ({i.terminal}, +-{i.range_v:g} V)"
                    + (", reference" if i.name == config.reference else ""), i.full_scale)
            for i in config.inputs)
        self.reference = config.reference
        self._lead = config.lead_samples
        self.record_delay_samples = self._lead
        self._ao_buf = 4 * self._lead
        self._ai_buf = max(8 * self._lead, int(math.ceil(self.sample_rate_hz)))
        self.counts = {"input_overflow": 0, "output_underflow": 0, "clipped_blocks": 0,
                       "restarts": 0}
        self._ai = self._ao = None
        self._running = False
        self._unread = 0         # samples written by an interrupted run() and not read
        self._played = False     # the output has been driven since the last zeroing
        self._product = ""
        self._driver = ""
        self._nx = load_nidaqmx()
        system = local_system(self._nx)
        try:
            self._open(system)
        except BaseException:
            self.close()
            raise

    @classmethod
    def from_config(cls, config: Mapping[str, Any]) -> "DAQ":
        """Validate the ``[instrument]`` table (no driver needed), then open the device."""
        return cls(DAQConfig.from_table(config))

    # -- opening --------------------------------------------------------------------------------
    def _fail(self, what: str, exc: BaseException) -> InstrumentError:
        code = getattr(exc, "error_code", None)
        return InstrumentError(f"instrument.device = {self.config.device!r}: {what} "
                               f"({_first_line(exc)}" + (f"; status {code})" if code else ")"))

    def _check_device(self, system) -> None:
        """Refuse, with the config key, what the device plainly cannot do."""
        cfg, nx = self.config, self._nx
        errors = _nidaqmx_error_types(nx)
        names = list(system.devices.device_names)
        if cfg.device not in names:
            raise InstrumentUnavailable(
                f"instrument.device = {cfg.device!r}: no such NI-DAQmx device (devices: "
                f"{', '.join(names) or 'none'}; see `sweep devices`)")
        d = system.devices[cfg.device]
        self._product = str(d.product_type)
        v = system.driver_version
        self._driver = f"{v.major_version}.{v.minor_version}.{v.update_version}"
        what = f"{cfg.device} ({self._product})"
        for table, specs, chans, rngs in (
                ("outputs", cfg.outputs, "ao_physical_chans", "ao_voltage_rngs"),
                ("inputs", cfg.inputs, "ai_physical_chans", "ai_voltage_rngs")):
            have = _short(getattr(d, chans).channel_names)
            try:
                top = max((abs(r) for r in getattr(d, rngs)), default=math.inf)
            except errors:
                top = math.inf
            for s in specs:
                if s.channel not in {h.lower() for h in have}:
                    raise ConfigError(f"instrument.{table}.{s.name}.channel = {s.channel!r}: "
                                      f"{what} has {', '.join(have) or 'none'}")
                if s.range_v > top:
                    raise ConfigError(f"instrument.{table}.{s.name}.range_v = {s.range_v!r}: "
                                      f"{what} reaches at most +-{top:g} V")
        for s in cfg.inputs:
            try:
                ok = [t.name for t in d.ai_physical_chans[f"{cfg.device}/{s.channel}"].ai_term_cfgs]
            except errors:
                continue
            if TERMINALS[s.terminal] not in ok:
                allowed = [k for k, v in TERMINALS.items() if v in ok]
                raise ConfigError(f"instrument.inputs.{s.name}.terminal = {s.terminal!r}: "
                                  f"{what} {s.channel} supports {', '.join(allowed) or 'none'}")
        for attr, label in (("ai_max_multi_chan_rate" if len(cfg.inputs) > 1
                             else "ai_max_single_chan_rate", "inputs"), ("ao_max_rate", "outputs")):
            try:
                top = float(getattr(d, attr))
            except errors:
                continue
            if top > 0 and cfg.sample_rate_hz > top:
                raise ConfigError(f"instrument.sample_rate_hz = {cfg.sample_rate_hz!r}: {what} "
                                  f"clocks its {label} at most at {top:g} Hz")

    def _open(self, system) -> None:
        nx, cfg = self._nx, self.config
        c = nx.constants
        errors = _nidaqmx_error_types(nx)
        try:
            self._check_device(system)
        except errors as exc:
            raise self._fail("cannot query the device", exc) from None
        try:
            self._ai = nx.Task()
            for i in cfg.inputs:
                self._ai.ai_channels.add_ai_voltage_chan(
                    f"{cfg.device}/{i.channel}", name_to_assign_to_channel=i.name,
                    terminal_config=getattr(c.TerminalConfiguration, TERMINALS[i.terminal]),
                    min_val=-float(i.range_v), max_val=float(i.range_v),
                    units=c.VoltageUnits.VOLTS)
            self._ai.timing.cfg_samp_clk_timing(
                self.sample_rate_hz, sample_mode=c.AcquisitionType.CONTINUOUS,
                samps_per_chan=self._ai_buf)
            self._ai.in_stream.input_buf_size = self._ai_buf
            actual = float(self._ai.timing.samp_clk_rate)
            self._ao = nx.Task()
            for o in cfg.outputs:
                self._ao.ao_channels.add_ao_voltage_chan(
                    f"{cfg.device}/{o.channel}", name_to_assign_to_channel=o.name,
                    min_val=-float(o.range_v), max_val=float(o.range_v),
                    units=c.VoltageUnits.VOLTS)
            # the output runs on the input's sample clock: one clock, one start
            self._ao.timing.cfg_samp_clk_timing(
                self.sample_rate_hz, source=f"/{cfg.device}/ai/SampleClock",
                sample_mode=c.AcquisitionType.CONTINUOUS, samps_per_chan=self._ao_buf)
            self._ao.out_stream.regen_mode = c.RegenerationMode.DONT_ALLOW_REGENERATION
            self._ao.out_stream.output_buf_size = self._ao_buf
            self._ai.control(c.TaskMode.TASK_VERIFY)
            self._ao.control(c.TaskMode.TASK_VERIFY)
        except errors as exc:
            raise self._fail("NI-DAQmx refused the task configuration", exc) from None
        if abs(actual - self.sample_rate_hz) > 1e-6 * self.sample_rate_hz:
            raise ConfigError(
                f"instrument.sample_rate_hz = {cfg.sample_rate_hz!r}: {cfg.device} "
                f"({self._product}) can only clock {actual:.10g} Hz near it; use a rate its "
                "timebase divides into exactly")
        self._writer = nx.stream_writers.AnalogMultiChannelWriter(self._ao.out_stream,
                                                                  auto_start=False)
        self._reader = nx.stream_readers.AnalogMultiChannelReader(self._ai.in_stream)
        codes = nx.error_codes.DAQmxErrors
        self._overflow = {getattr(codes, n).value for n in OVERFLOW_ERRORS if hasattr(codes, n)}
        self._underflow = {getattr(codes, n).value for n in UNDERFLOW_ERRORS if hasattr(codes, n)}

    # -- streaming ---------------------------------------------------------------------------------
    def _timeout(self, m: int) -> float:
        return 2.0 * (m + 2 * self._lead) / self.sample_rate_hz + 5.0

    def _start(self, first: np.ndarray) -> None:
        """Queue ``lead`` zeros and the first piece, start the output (waiting for the input's
        sample clock), then the input: both run from the same clock edge."""
        data = np.zeros((first.shape[0], self._lead + first.shape[1]))
        data[:, self._lead:] = first
        try:
            self._writer.write_many_sample(data, timeout=self._timeout(data.shape[1]))
            self._played = True
            self._ao.start()
            self._ai.start()
        except BaseException:
            self._halt()   # nothing half-started stays behind (Ctrl-C included)
            raise
        self._running = True

    def _halt(self) -> None:
        """Stop both tasks and release their buffers (a later start is a fresh one)."""
        unreserve = self._nx.constants.TaskMode.TASK_UNRESERVE
        for task in (self._ai, self._ao):   # the clock master first
            if task is None:
                continue
            for step in (task.stop, lambda t=task: t.control(unreserve)):
                try:
                    step()
                except _nidaqmx_error_types(self._nx):
                    pass   # the error that stopped the stream is already reported
        self._running = False
        self._unread = 0

    def _fault(self, exc) -> str | None:
        code = getattr(exc, "error_code", None)
        if code in self._overflow:
            return "input_overflow"
        if code in self._underflow:
            return "output_underflow"
        return None

    def _read(self, into: np.ndarray) -> None:
        m = into.shape[1]
        self._reader.read_many_sample(into, number_of_samples_per_channel=m,
                                      timeout=self._timeout(m))

    def _piece(self, volts: np.ndarray, into: np.ndarray) -> None:
        """Write one piece, read as many samples. A run interrupted (Ctrl-C) between the
        two leaves samples unread: they are read and dropped first, so the record keeps
        lagging the excitation by exactly ``lead`` and the output stream is not broken."""
        if self._unread:
            self._read(np.empty((into.shape[0], self._unread)))
            self._unread = 0
        if not self._running:
            self._start(volts)
        else:
            self._writer.write_many_sample(volts, timeout=self._timeout(volts.shape[1]))
        self._unread = volts.shape[1]
        self._read(into)
        self._unread = 0
        self._ao.is_task_done()   # raises the error that stopped the output, if any

    def run(self, excitation: Mapping[str, np.ndarray]) -> Record:
        """Play one block on the outputs, return the record (lagging by ``lead`` samples)."""
        n = self._check_block(excitation)
        if self._ai is None:
            raise InstrumentError(f"instrument.device = {self.config.device!r}: closed")
        volts = np.zeros((len(self.outputs), n))
        for k, o in enumerate(self.config.outputs):
            if o.name not in excitation:
                continue
            block = np.asarray(excitation[o.name], dtype=float)
            peak = float(np.max(np.abs(block))) if n else 0.0
            if not peak <= o.full_scale:
                raise InstrumentError(f"excitation peak {peak:.4g} {o.units} exceeds the full "
                                      f"scale {o.full_scale:g} {o.units} of output {o.name!r}: "
                                      "refused before playing")
            volts[k] = block / o.scale
        raw = np.empty((len(self.channels), n))
        flags = dict.fromkeys(self.flag_names, False)
        errors = _nidaqmx_error_types(self._nx)
        pos = restarts = 0
        while pos < n:
            m = min(self._lead, n - pos)
            piece = np.empty((raw.shape[0], m))
            try:
                self._piece(np.ascontiguousarray(volts[:, pos:pos + m]), piece)
            except errors as exc:
                fault = self._fault(exc)
                if fault is None:
                    self._halt()
                    raise self._fail("the stream failed", exc) from None
                flags[fault] = True
                self.counts[fault] += 1
                restarts += 1
                self.counts["restarts"] += 1
                self._halt()
                if restarts > MAX_RESTARTS:
                    raise InstrumentError(
                        f"instrument.device = {self.config.device!r}: the stream broke "
                        f"{restarts} times in one block ({fault}); the computer does not keep "
                        f"up at {self.sample_rate_hz:g} Hz: raise instrument.lead_s "
                        f"(now {self.config.lead_s:g}) or lower the rate") from None
                continue   # play the piece again on a fresh stream (alignment kept)
            raw[:, pos:pos + m] = piece
            pos += m
        data: dict[str, np.ndarray] = {}
        matrix = np.empty_like(raw)
        for j, i in enumerate(self.config.inputs):
            if n and np.max(np.abs(raw[j])) >= CLIP_FRACTION * i.range_v:
                flags["clipped"] = True
            np.multiply(raw[j], i.scale, out=matrix[j])
            data[i.name] = matrix[j]
        self.counts["clipped_blocks"] += flags["clipped"]
        return Record(data=data, flags=flags, matrix=matrix)

    def describe(self) -> dict[str, Any]:
        cfg = self.config
        return {
            "kind": self.kind, "device": cfg.device, "product_type": self._product,
            "driver_version": self._driver, "sample_rate_hz": self.sample_rate_hz,
            "clock": f"AI sample clock; AO clocked by /{cfg.device}/ai/SampleClock, started "
                     "first; regeneration off",
            "lead_s": cfg.lead_s, "record_delay_samples": self.record_delay_samples,
            "reference": cfg.reference,
            "outputs": {o.name: {"channel": o.channel, "range_v": o.range_v, "units": o.units,
                                 "scale": o.scale} for o in cfg.outputs},
            "inputs": {i.name: {"channel": i.channel, "range_v": i.range_v,
                                "terminal": i.terminal, "units": i.units, "scale": i.scale}
                       for i in cfg.inputs},
            "counts": dict(self.counts),
        }

    # -- closing ---------------------------------------------------------------------------------
    def _drain(self) -> bool:
        """Play ``lead`` zeros and wait until the output is in them, so it stops at 0 V."""
        if not self._running:
            return False
        try:
            zeros = np.zeros((len(self.outputs), self._lead))
            self._writer.write_many_sample(zeros, timeout=self._timeout(self._lead))
            self._read(np.empty((len(self.channels),
                                 self._unread + self._lead + max(1, self._lead // 2))))
            return True
        except _nidaqmx_error_types(self._nx):
            return False

    def _zero_outputs(self) -> None:
        """Best effort: set every output to 0 V with an on-demand task."""
        nx, cfg = self._nx, self.config
        try:
            with nx.Task() as task:
                for o in cfg.outputs:
                    task.ao_channels.add_ao_voltage_chan(
                        f"{cfg.device}/{o.channel}", min_val=-float(o.range_v),
                        max_val=float(o.range_v))
                task.write([0.0] * len(cfg.outputs) if len(cfg.outputs) > 1 else 0.0,
                           auto_start=True)
        except _nidaqmx_error_types(nx):
            pass   # the device may be gone

    def close(self) -> None:
        """Bring the outputs to 0 V, stop and release the tasks. Idempotent."""
        if self._ai is None and self._ao is None:
            return
        drained = self._drain()
        self._halt()
        for task in (self._ai, self._ao):
            if task is not None:
                try:
                    task.close()
                except _nidaqmx_error_types(self._nx):
                    pass
        self._ai = self._ao = None
        if self._played and not drained:
            self._zero_outputs()
        self._played = False
