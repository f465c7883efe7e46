"""A sound card (any PortAudio device, JACK included) as a streaming instrument.

``kind = "soundcard"`` (the ``soundcard`` extra: sounddevice, JACK-Client)::

    [instrument]
    kind = "soundcard"
    device = "dut"              # name (a unique substring) or PortAudio index
    sample_rate_hz = 48000.0
    output = 1                  # 1-based output channel carrying the excitation
    loopback_output = 2         # optional: also drive this output (cable it to the reference)
    reference = "ref"           # optional: the input the excitation is looped back into
    blocksize = 256             # optional: frames per callback (0: the host's choice)
    freewheel = false           # JACK only: run the JACK server in freewheel mode
    lead_s = 0.1                # optional: output queued ahead of the recording, s
    [instrument.inputs]
    y = 1                       # name = 1-based input channel ...
    ref = { channel = 2, units = "V", full_scale = 1.0 }   # ... or a table

**One stream.** A single duplex stream runs from open to close; every :meth:`run` block
is appended to the output queue, so the excitation is phase-continuous across points, as
with the simulators. The stream's callback takes output from the queue and appends what
it records to the input buffer.

**Latency and alignment.** At open, a short noise burst is played and recorded: the lag
of its cross-correlation peak on the reference input (else the first input) is the
round-trip latency L in samples. The record :meth:`run` returns for a block starts
``lead`` samples before the block's first sample was played (``lead`` = ``lead_s``, at
least two callbacks): it answers the excitation ``record_delay_samples = L + lead``
samples earlier, and it is complete while ``lead`` samples of output are still queued, so
the output never runs dry between blocks. The engine delays its demodulation reference by the same amount
(:mod:`sinelab.sweep.scheduler`), so the response is the device's, the converters'
latency removed. With a reference channel the ratio cancels the converters' latency and
filters anyway.

**Overload and stream faults.** A block whose input peaks within 1 % of a channel's full
scale raises ``clipped``. An output block beyond the output's full scale is refused
before anything is queued. Input overflow and output underflow (the callback found the
queue empty) raise ``input_overflow`` / ``output_underflow``: they invalidate the point,
which the engine measures again (``repeat_flags``); their counts are in :meth:`describe`.

**Freewheel.** With ``freewheel = true`` (JACK), the server runs its cycles as fast as
its clients allow and the callback waits for output instead of underflowing: runs are
deterministic and faster than real time (for tests); the server is set back to real time
at close.
"""

from __future__ import annotations

import logging
import math
import os
import threading
from typing import Any, Mapping

import numpy as np

from sinelab.data.errors import ConfigError
from sinelab.data.validate import Section, check_name

from sinelab.instruments.base import Channel, InstrumentBase, InstrumentError, InstrumentUnavailable, Record

log = logging.getLogger(__name__)

#: the digital full scale of a sound card's samples
FULL_SCALE = 1.0
#: a block peaking at or above this fraction of full scale is flagged clipped
CLIP_FRACTION = 0.99
#: samples of the latency burst, and the longest latency looked for
BURST_SAMPLES = 4096
MAX_LATENCY_S = 0.5
#: seconds a freewheel callback waits for output before it underflows
FREEWHEEL_WAIT_S = 10.0


def _sounddevice():
    try:
        import sounddevice as sd
    except ImportError:
        raise InstrumentUnavailable("instrument.kind = 'soundcard' needs the soundcard extra: "
                                    "pip install 'sinelab[soundcard]'") from None
    except OSError as exc:   # sounddevice present, PortAudio library missing
        raise InstrumentUnavailable(
            f"instrument.kind = 'soundcard': the PortAudio library is missing ({exc}); "
            "install it (Debian: apt install libportaudio2)") from None
    return sd


def list_devices() -> list[dict[str, Any]]:
    """PortAudio's devices: ``index``, ``name``, ``host_api``, ``inputs``, ``outputs``,
    ``default_hz``. Raises InstrumentUnavailable without sounddevice or PortAudio."""
    sd = _sounddevice()
    try:
        devs = list(sd.query_devices())
        apis = list(sd.query_hostapis())
    except sd.PortAudioError as exc:
        raise InstrumentUnavailable(f"PortAudio cannot list the devices ({exc})") from None
    return [{"index": d.get("index", i), "name": d["name"],
             "host_api": apis[d["hostapi"]]["name"] if 0 <= d["hostapi"] < len(apis) else "?",
             "inputs": d["max_input_channels"], "outputs": d["max_output_channels"],
             "default_hz": d["default_samplerate"]} for i, d in enumerate(devs)]


def _input_spec(name: str, value) -> tuple[int, str, float]:
    check_name(name, f"instrument.inputs.{name}")
    if isinstance(value, Mapping):
        sec = Section(value, f"instrument.inputs.{name}")
        ch = int(sec.number("channel", ge=1, integer=True))
        units = sec.string("units", "FS")
        fs = sec.number("full_scale", FULL_SCALE, gt=0)
        sec.finish()
        return ch, units, fs
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ConfigError(f"instrument.inputs.{name} = {value!r}: must be a 1-based input "
                          "channel number or a table {channel, units, full_scale}")
    return value, "FS", FULL_SCALE


class SoundCard(InstrumentBase):
    """See the module docstring. Open with :meth:`from_config`; close when done."""

    kind = "soundcard"
    flag_names = ("clipped", "input_overflow", "output_underflow")
    repeat_flags = ("input_overflow", "output_underflow")

    def __init__(self, *, device, sample_rate_hz: float, output: int, inputs, reference=None,
                 loopback_output: int | None = None, blocksize: int = 0,
                 freewheel: bool = False, lead_s: float = 0.1, jack_server: str | None = None,
                 open_device: bool = True):
        self.sample_rate_hz = float(sample_rate_hz)
        self.device = device
        self.output_channel = int(output)
        self.loopback_output = loopback_output
        self.reference = reference
        self.blocksize = int(blocksize)
        self.freewheel = bool(freewheel)
        self.jack_server = jack_server
        self._inputs = dict(inputs)          # name -> (channel, units, full_scale)
        self.channels = tuple(Channel(n, u, f"input {c}", fs * 1.0)
                              for n, (c, u, fs) in self._inputs.items())
        self.outputs = (Channel("out", "FS", f"output {output}", FULL_SCALE),)
        self.counts = {"input_overflow": 0, "output_underflow": 0, "clipped_blocks": 0}
        self._cond = threading.Condition()
        self._out: list[np.ndarray] = []     # queued output chunks (float32, mono)
        self._out_off = 0                    # read offset into _out[0]
        self._out_frames = 0                 # frames played so far (silence included)
        self._in: list[np.ndarray] = []      # recorded chunks (frames, n_in)
        self._in_start = 0                   # stream index of _in[0][0]
        self._in_frames = 0                  # frames recorded so far
        self._next = None                    # stream index of the next queued sample
        self._want = -1                      # input frame count a reader waits for
        self._pending = dict.fromkeys(self.flag_names, False)
        self._closing = False
        self._freewheeling = False
        self._jack = None
        self._stream = None
        self.latency_samples = 0
        self.record_delay_samples = 0
        self._lead = max(int(round(lead_s * self.sample_rate_hz)), 2 * max(self.blocksize, 256))
        if not open_device:   # a description of the config (sweep plan): no stream
            return
        try:
            self._open()
        except BaseException:
            self.close()
            raise

    # -- configuration --------------------------------------------------------------------
    @classmethod
    def from_config(cls, config: Mapping[str, Any], *, open_device: bool = True) -> "SoundCard":
        """Validate the ``[instrument]`` table and open the device; with ``open_device``
        False only validate it: the result describes the channels and opens nothing (its
        ``close`` does nothing), as ``sweep plan`` needs."""
        sec = Section(config, "instrument")
        sec.string("kind")
        device = sec.raw("device")
        if isinstance(device, bool) or not isinstance(device, (str, int)) or device == "":
            raise ConfigError(f"instrument.device = {device!r}: must be a device name or a "
                              "PortAudio index (see `sweep devices`)")
        rate = sec.number("sample_rate_hz", gt=0, unit="Hz")
        output = int(sec.number("output", ge=1, integer=True))
        loop = sec.number("loopback_output", None, ge=1, integer=True)
        if loop is not None and loop == output:
            raise ConfigError(f"instrument.loopback_output = {loop}: must differ from "
                              f"instrument.output = {output}")
        raw_inputs = sec.raw("inputs")
        if not isinstance(raw_inputs, Mapping) or not raw_inputs:
            raise ConfigError("[instrument.inputs]: must map channel names to 1-based input "
                              "channels, e.g. y = 1, ref = 2")
        inputs = {n: _input_spec(n, v) for n, v in raw_inputs.items()}
        used = [c for c, _, _ in inputs.values()]
        if len(set(used)) != len(used):
            dup = next(c for c in used if used.count(c) > 1)
            raise ConfigError(f"[instrument.inputs]: input channel {dup} is used twice")
        reference = sec.string("reference", None)
        if reference is not None and reference not in inputs:
            raise ConfigError(f"instrument.reference = {reference!r}: must be one of the "
                              f"inputs ({', '.join(inputs)})")
        blocksize = int(sec.number("blocksize", 0, ge=0, integer=True))
        freewheel = sec.boolean("freewheel", False)
        lead_s = sec.number("lead_s", 0.1, gt=0, unit="s")
        server = sec.string("jack_server", None)
        sec.finish()
        return cls(device=device, sample_rate_hz=rate, output=output, inputs=inputs,
                   reference=reference, loopback_output=loop, blocksize=blocksize,
                   freewheel=freewheel, lead_s=lead_s, jack_server=server,
                   open_device=open_device)

    # -- the stream ----------------------------------------------------------------------------
    def _find_device(self, sd):
        n_in = max(c for c, _, _ in self._inputs.values())
        n_out = max(self.output_channel, self.loopback_output or 0)
        devices = sd.query_devices()
        if isinstance(self.device, int):
            if not 0 <= self.device < len(devices):
                raise ConfigError(f"instrument.device = {self.device}: no such PortAudio device "
                                  f"(0..{len(devices) - 1}; see `sweep devices`)")
            idx = self.device
        else:
            hits = [i for i, d in enumerate(devices) if self.device in d["name"]]
            exact = [i for i in hits if devices[i]["name"] == self.device]
            hits = exact or hits
            if len(hits) != 1:
                names = ", ".join(repr(d["name"]) for d in devices) or "none"
                what = "no device" if not hits else f"{len(hits)} devices"
                raise ConfigError(f"instrument.device = {self.device!r}: {what} of that name; "
                                  f"devices: {names}")
            idx = hits[0]
        d = devices[idx]
        if d["max_input_channels"] < n_in or d["max_output_channels"] < n_out:
            raise ConfigError(
                f"instrument.device = {self.device!r}: {d['name']!r} has "
                f"{d['max_input_channels']} inputs and {d['max_output_channels']} outputs; "
                f"the config needs input {n_in} and output {n_out}")
        return idx, d, n_in, n_out

    def _open(self) -> None:
        sd = _sounddevice()
        idx, d, n_in, n_out = self._find_device(sd)
        self._device_name = d["name"]
        self._hostapi = sd.query_hostapis(d["hostapi"])["name"]
        self._n_out = n_out
        self._in_cols = [c - 1 for c, _, _ in self._inputs.values()]
        try:
            self._stream = sd.Stream(device=(idx, idx), samplerate=self.sample_rate_hz,
                                     channels=(n_in, n_out), dtype="float32",
                                     blocksize=self.blocksize, callback=self._callback)
            self._stream.start()
        except sd.PortAudioError as exc:
            raise InstrumentError(f"instrument.device = {self.device!r}: cannot open a "
                                  f"{self.sample_rate_hz:g} Hz duplex stream on "
                                  f"{d['name']!r} ({exc})") from None
        if self.freewheel:
            self._set_freewheel(True)
            with self._cond:
                self._freewheeling = True
        self.latency_samples = self._measure_latency()
        self.record_delay_samples = self.latency_samples + self._lead
        log.info("sound card %r (%s): round-trip latency %d samples (%.4g ms at %g Hz); "
                 "records answer the excitation %d samples earlier (latency + lead)",
                 self._device_name, self._hostapi, self.latency_samples,
                 1e3 * self.latency_samples / self.sample_rate_hz, self.sample_rate_hz,
                 self.record_delay_samples)

    def _set_freewheel(self, on: bool) -> None:
        try:
            import jack
        except ImportError:
            raise InstrumentUnavailable("instrument.freewheel = true needs JACK-Client: pip "
                                        "install 'sinelab[soundcard]'") from None
        if self._jack is None:
            server = self.jack_server or os.environ.get("JACK_DEFAULT_SERVER")
            try:
                self._jack = jack.Client("sinelab-freewheel", no_start_server=True,
                                         servername=server)
            except jack.JackError as exc:
                raise InstrumentError(f"instrument.freewheel = true: no JACK server "
                                      f"{server or '(default)'} to switch ({exc})") from None
        self._jack.set_freewheel(on)

    def _callback(self, indata, outdata, frames, time_info, status) -> None:
        with self._cond:
            if status.input_overflow:
                self._pending["input_overflow"] = True
                self.counts["input_overflow"] += 1
            if status.output_underflow:
                self._pending["output_underflow"] = True
                self.counts["output_underflow"] += 1
            if self.freewheel and self._freewheeling and not self._closing:
                # deterministic: the server waits for the output the next run() queues;
                # a reader waiting for input gets it at once (what it waits for is
                # queued already, but for the tail of the latency burst)
                self._cond.wait_for(lambda: self._available() >= frames or self._closing
                                    or self._want > self._in_frames,
                                    timeout=FREEWHEEL_WAIT_S)
            chunk = self._take(frames)
            outdata.fill(0.0)
            outdata[:, self.output_channel - 1] = chunk
            if self.loopback_output:
                outdata[:, self.loopback_output - 1] = chunk
            self._in.append(indata[:, self._in_cols].copy())
            self._in_frames += frames
            self._cond.notify_all()

    def _available(self) -> int:
        return sum(c.shape[0] for c in self._out) - self._out_off

    def _expecting(self) -> bool:
        """Whether output is due: between the first queued block and close (before it,
        silence is the plan, not an underflow)."""
        return self._next is not None

    def _take(self, frames: int) -> np.ndarray:
        out = np.zeros(frames, dtype=np.float32)
        k = 0
        while k < frames and self._out:
            c = self._out[0]
            m = min(frames - k, c.shape[0] - self._out_off)
            out[k:k + m] = c[self._out_off:self._out_off + m]
            k += m
            self._out_off += m
            if self._out_off == c.shape[0]:
                self._out.pop(0)
                self._out_off = 0
        if k < frames and self._expecting() and not self._closing:
            self._pending["output_underflow"] = True
            self.counts["output_underflow"] += 1
            # the gap delays everything queued after it: keep the bookkeeping exact
            self._next += frames - k
        self._out_frames += frames
        return out

    def _queue(self, block: np.ndarray) -> int:
        """Append ``block`` to the output; return the stream index of its first sample."""
        with self._cond:
            if self._next is None or self._available() == 0:
                # nothing queued: the block starts at the next callback
                self._next = max(self._next or 0, self._out_frames)
            start = self._next
            self._out.append(np.asarray(block, dtype=np.float32))
            self._next = start + block.shape[0]
            self._cond.notify_all()
            return start

    def _read(self, start: int, n: int, timeout_s: float) -> np.ndarray:
        """Input frames ``[start, start + n)`` of the stream, (n, n_in) float64."""
        with self._cond:
            self._want = start + n
            self._cond.notify_all()
            try:
                ok = self._cond.wait_for(lambda: self._in_frames >= start + n,
                                         timeout=timeout_s)
            finally:
                self._want = -1
            if not ok:
                raise InstrumentError(f"instrument.device = {self.device!r}: the stream stopped "
                                      f"delivering input ({self._in_frames} frames, waited "
                                      f"{timeout_s:g} s for {start + n})")
            data = np.concatenate(self._in, axis=0) if len(self._in) > 1 else self._in[0]
            lo = start - self._in_start
            if lo < 0:
                raise InstrumentError("input requested that was already dropped")
            out = np.array(data[lo:lo + n], dtype=np.float64)
            # keep only what a later read can still ask for
            self._in = [data[lo:]]
            self._in_start = start
            return out

    def _measure_latency(self) -> int:
        """Round-trip latency in samples: a noise burst played and found again by its
        cross-correlation peak on the reference input (else the first input)."""
        rng = np.random.default_rng(20061)
        burst = 0.25 * rng.standard_normal(BURST_SAMPLES).clip(-3.5, 3.5) / 3.5
        longest = int(MAX_LATENCY_S * self.sample_rate_hz)
        signal = np.concatenate((burst, np.zeros(longest)))
        start = self._queue(signal)
        col = list(self._inputs).index(self.reference) if self.reference else 0
        rec = self._read(start, signal.size, timeout_s=MAX_LATENCY_S * 4 + 10.0)[:, col]
        # correlation by FFT over the lags 0..longest
        nfft = 1 << int(math.ceil(math.log2(signal.size + BURST_SAMPLES)))
        xc = np.fft.irfft(np.fft.rfft(rec, nfft) * np.conj(np.fft.rfft(burst, nfft)), nfft)
        lag = int(np.argmax(np.abs(xc[:longest])))
        peak = abs(xc[lag]) / float(burst @ burst)
        log.debug("latency burst: correlation peak %.3g of the played level at lag %d",
                  peak, lag)
        if peak < 0.05:
            raise InstrumentError(
                f"instrument.device = {self.device!r}: the latency burst on output "
                f"{self.output_channel} was not found on input "
                f"{self._inputs[self.reference][0] if self.reference else self._in_cols[0] + 1}"
                f" (peak {peak:.3g} of the played level): is the loopback connected?")
        # until the first run(), silence is the plan, not an underflow
        with self._cond:
            self._next = None
            for k in self._pending:
                self._pending[k] = False
        return lag

    # -- the protocol --------------------------------------------------------------------------
    def run(self, excitation: Mapping[str, np.ndarray]) -> Record:
        n = self._check_block(excitation)
        block = np.asarray(excitation.get("out", np.zeros(n)), dtype=float)
        peak = float(np.max(np.abs(block))) if n else 0.0
        if peak > FULL_SCALE:
            raise InstrumentError(f"excitation peak {peak:.4g} FS exceeds the full scale "
                                  f"{FULL_SCALE:g} FS of output {self.output_channel}: refused "
                                  "before playing")
        start = self._queue(block)
        # the record starts `lead` samples before the block: it answers the excitation
        # L + lead samples earlier (record_delay_samples), and is in while the rest of
        # the block still plays
        timeout = n / self.sample_rate_hz * 4 + 10.0
        raw = self._read(max(start - self._lead, 0), n, timeout)
        with self._cond:
            flags = dict(self._pending)
            for k in self._pending:
                self._pending[k] = False
        data = {}
        clipped = False
        for j, (name, (_, _, fs)) in enumerate(self._inputs.items()):
            x = raw[:, j]
            clipped |= bool(n and np.max(np.abs(x)) >= CLIP_FRACTION * FULL_SCALE)
            data[name] = x * fs
        if clipped:
            self.counts["clipped_blocks"] += 1
        flags["clipped"] = clipped
        return Record(data=data, flags=flags)

    def describe(self) -> dict[str, Any]:
        return {"kind": self.kind, "device": getattr(self, "_device_name", str(self.device)),
                "host_api": getattr(self, "_hostapi", ""), "sample_rate_hz": self.sample_rate_hz,
                "output": self.output_channel, "loopback_output": self.loopback_output,
                "inputs": {n: {"channel": c, "units": u, "full_scale": fs}
                           for n, (c, u, fs) in self._inputs.items()},
                "reference": self.reference, "blocksize": self.blocksize,
                "freewheel": self.freewheel, "latency_samples": self.latency_samples,
                "record_delay_samples": self.record_delay_samples,
                "counts": dict(self.counts)}

    def close(self) -> None:
        if self._stream is not None and any(self.counts.values()):   # once, at the first close
            log.warning("sound card %r: %d input overflows, %d output underflows, %d clipped "
                        "blocks while open", getattr(self, "_device_name", self.device),
                        self.counts["input_overflow"], self.counts["output_underflow"],
                        self.counts["clipped_blocks"])
        with self._cond:
            self._closing = True
            self._freewheeling = False
            self._cond.notify_all()
        # back to real time while the stream still runs (the server then leaves
        # freewheel with every client responsive), then the stream
        if self._jack is not None:
            try:
                self._jack.set_freewheel(False)
            except Exception:   # best effort: the server may be gone
                pass
        if self._stream is not None:
            try:
                self._stream.stop()
                self._stream.close()
            except Exception:   # best effort: the device may be gone
                pass
            self._stream = None
        if self._jack is not None:
            try:
                self._jack.close()
            except Exception:
                pass
            self._jack = None
