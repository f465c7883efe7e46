"""The device under test for the sound-card tests: a JACK client with a known response.

`DutClient` is a JACK client in this process (its process callback runs in JACK's
thread) with two input ports ``in_1``, ``in_2`` and two output ports ``out_1``,
``out_2``, registered as physical terminal ports like a sound card's. PortAudio's JACK
host API lists it as the device "dut" with 2 inputs and 2 outputs; a PortAudio stream
on it plays into ``dut:in_*`` and records from ``dut:out_*``. Each block:

* ``out_1 = clip(gain * lfilter(b, a, in_1))``: an IIR filter run in float64 with its
  state carried from block to block, so that over a whole run ``out_1`` is
  ``scipy.signal.lfilter(b, a, in_1)`` (times `gain`) up to float32 rounding;
  `clip`, when set, saturates ``out_1`` at +-clip like an ADC at full scale.
* ``out_2 = in_2`` delayed by `delay` samples (0: a plain loopback, the reference).

`configure` changes the parameters and zeroes the filter state and delay line; the
change takes effect at the start of a process cycle, and `configure` waits for it.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass
from typing import Self

import numpy as np
from scipy import signal as sps


def resonance_ba(fn_hz: float, zeta: float, rate: float) -> tuple[np.ndarray, np.ndarray]:
    """Discrete resonance wn^2 / (s^2 + 2 zeta wn s + wn^2): bilinear, prewarped at fn.

    Parameters
    ----------
    fn_hz : float
        Natural frequency in Hz.
    zeta : float
        Damping ratio.
    rate : float
        Sample rate in Hz.

    Returns
    -------
    b, a : numpy.ndarray
        Numerator and denominator coefficients in z^-1 (a[0] == 1).
    """
    # prewarped: the analogue natural frequency that the bilinear map sends to fn
    warped = 2 * rate * math.tan(math.pi * fn_hz / rate)
    b, a = sps.bilinear([warped**2], [1.0, 2 * zeta * warped, warped**2], fs=rate)
    return np.asarray(b, float), np.asarray(a, float)


DEFAULT_FN_HZ = 1000.0
DEFAULT_ZETA = 0.05


@dataclass
class _State:
    """What the process callback uses; replaced whole, never changed in place."""

    b: np.ndarray
    a: np.ndarray
    zi: np.ndarray
    gain: float
    clip: float | None
    delay: int
    line: np.ndarray  # the last `delay` samples of in_2, float32


class DutClient:
    """The DUT JACK client: ch1 through a known IIR filter, ch2 looped back.

    Parameters
    ----------
    server : JackServer or str
        The server (a `jack_server.JackServer`, which then closes the client if it
        is still open when the server stops) or a server name.
    b, a : array_like, optional
        The filter of channel 1; a resonance at 1 kHz with damping 0.05
        (`resonance_ba`) at the server's rate by default.
    gain : float
        Factor on the filter's output (above 1 it drives channel 1 past full scale).
    clip : float or None
        Saturate channel 1 at +-clip (after `gain`); None: no saturation.
    delay : int
        Extra delay of channel 2, in samples.
    name : str
        The JACK client name, which is PortAudio's device name.

    Attributes
    ----------
    device_name : str
        The PortAudio device name ("dut").
    frames : int
        Frames processed since the client was activated.
    """

    def __init__(self, server, *, b=None, a=None, gain: float = 1.0,
                 clip: float | None = None, delay: int = 0, name: str = "dut") -> None:
        import jack

        self._server = server if not isinstance(server, str) else None
        if self._server is not None:
            self._client = self._server.client(name)
        else:
            self._client = jack.Client(name, use_exact_name=True, no_start_server=True,
                                       servername=server)
        self.rate = self._client.samplerate
        if b is None and a is None:
            b, a = resonance_ba(DEFAULT_FN_HZ, DEFAULT_ZETA, self.rate)
        elif b is None or a is None:
            raise ValueError("give both b and a, or neither")
        self._defaults = {"b": b, "a": a, "gain": gain, "clip": clip, "delay": delay}
        self._inputs = [self._client.inports.register(f"in_{i}", is_physical=True,
                                                      is_terminal=True) for i in (1, 2)]
        self._outputs = [self._client.outports.register(f"out_{i}", is_physical=True,
                                                        is_terminal=True) for i in (1, 2)]
        self._state = self._make_state(**self._defaults)
        self._pending: _State | None = None
        self._stall: tuple[int, float] | None = None  # (at frame, seconds)
        self._applied = threading.Event()
        self._configure_lock = threading.Lock()
        self.frames = 0
        self.shutdown_reason: str | None = None
        self._client.set_process_callback(self._process)
        self._client.set_shutdown_callback(self._on_shutdown)
        self._client.activate()

    # ----------------------------------------------------------------- parameters

    @staticmethod
    def _make_state(*, b, a, gain, clip, delay) -> _State:
        b = np.atleast_1d(np.asarray(b, float))
        a = np.atleast_1d(np.asarray(a, float))
        if a[0] == 0:
            raise ValueError("a[0] must not be 0")
        b, a = b / a[0], a / a[0]
        order = max(len(a), len(b)) - 1
        delay = int(delay)
        if delay < 0:
            raise ValueError("delay must be >= 0")
        return _State(b=b, a=a, zi=np.zeros(order), gain=float(gain),
                      clip=None if clip is None else float(clip), delay=delay,
                      line=np.zeros(delay, np.float32))

    def configure(self, *, timeout: float = 2.0, **changes) -> None:
        """Set parameters (the defaults for those not given) and zero the state.

        Parameters
        ----------
        timeout : float
            Seconds to wait for the process callback to take the change.
        **changes
            Any of b, a, gain, clip, delay.

        Raises
        ------
        TimeoutError
            If no process cycle ran within `timeout` (the client is not running).
        """
        unknown = set(changes) - set(self._defaults)
        if unknown:
            raise TypeError(f"unknown parameters: {sorted(unknown)}")
        state = self._make_state(**{**self._defaults, **changes})
        with self._configure_lock:
            self._applied.clear()
            self._pending = state
            if not self._applied.wait(timeout):
                self._pending = None
                raise TimeoutError(f"the DUT client ran no process cycle in {timeout} s")

    def reset(self, timeout: float = 2.0) -> None:
        """Zero the filter state and the delay line, keeping the parameters."""
        st = self._state
        self.configure(timeout=timeout, b=st.b, a=st.a, gain=st.gain, clip=st.clip,
                       delay=st.delay)

    def stall_once(self, seconds: float, *, after_frames: int = 0) -> None:
        """Sleep `seconds` in one process cycle, the first once `after_frames` more
        frames have run: in real time a cycle that misses its deadline, an xrun."""
        self._stall = (self.frames + int(after_frames), float(seconds))

    @property
    def b(self) -> np.ndarray:
        """The numerator of channel 1's filter in use (normalised: a[0] == 1)."""
        return self._state.b.copy()

    @property
    def a(self) -> np.ndarray:
        """The denominator of channel 1's filter in use (a[0] == 1)."""
        return self._state.a.copy()

    @property
    def gain(self) -> float:
        return self._state.gain

    @property
    def clip(self) -> float | None:
        return self._state.clip

    @property
    def delay(self) -> int:
        return self._state.delay

    @property
    def device_name(self) -> str:
        return self._client.name

    @property
    def client(self):
        """The underlying `jack.Client`."""
        return self._client

    def expected(self, x1: np.ndarray, x2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """What the DUT outputs for inputs `x1`, `x2` from zero state (float64).

        Independent of the process callback: one ``scipy.signal.lfilter`` call over
        the whole input, the gain and clipping, and the delay of channel 2.
        """
        st = self._state
        y1 = st.gain * sps.lfilter(st.b, st.a, np.asarray(x1, np.float64))
        if st.clip is not None:
            y1 = np.clip(y1, -st.clip, st.clip)
        x2 = np.asarray(x2, np.float64)
        y2 = np.concatenate([np.zeros(st.delay), x2])[: len(x2)]
        return y1, y2

    # ----------------------------------------------------------------- JACK thread

    def _process(self, frames: int) -> None:
        pending = self._pending
        if pending is not None:
            self._state = pending
            self._pending = None
            self._applied.set()
        st = self._state
        x1 = self._inputs[0].get_array()
        x2 = self._inputs[1].get_array()
        y1, st.zi = sps.lfilter(st.b, st.a, x1, zi=st.zi)  # float64 (b, a, zi are)
        if st.gain != 1.0:
            y1 *= st.gain
        if st.clip is not None:
            np.clip(y1, -st.clip, st.clip, out=y1)
        self._outputs[0].get_array()[:] = y1
        out2 = self._outputs[1].get_array()
        if st.delay == 0:
            out2[:] = x2
        else:
            both = np.concatenate([st.line, x2])
            out2[:] = both[:frames]
            st.line = both[frames:]
        self.frames += frames
        stall = self._stall
        if stall is not None and self.frames >= stall[0]:
            self._stall = None
            time.sleep(stall[1])

    def _on_shutdown(self, status, reason) -> None:
        self.shutdown_reason = str(reason)

    # ----------------------------------------------------------------- lifecycle

    def close(self) -> None:
        """Deactivate and close the client (PortAudio keeps listing it until re-init)."""
        self._client.deactivate()
        self._client.close()
        if self._server is not None:
            self._server.forget(self._client)

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
