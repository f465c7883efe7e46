"""PortAudio's side of the JACK test set-up: (re)initialising it, finding the DUT
device, and a plain-sounddevice play-and-record (`playrec`) that no sinelab code is in.

Part of `jack_server`, which re-exports these names; see its docstring for the order
in which PortAudio and the server must start and stop.
"""

from __future__ import annotations

import contextlib
import sys
import threading
import time

import numpy as np

DUT_DEVICE = "dut"
JACK_HOSTAPI = "JACK Audio Connection Kit"


# --------------------------------------------------------------------------- PortAudio


def portaudio_initialized() -> bool:
    """Return True when sounddevice is imported and PortAudio is initialised."""
    sd = sys.modules.get("sounddevice")
    return sd is not None and sd._initialized > 0


def terminate_portaudio(*, server_alive: bool = True) -> None:
    """Terminate PortAudio completely (all of sounddevice's initialisations).

    Stops and closes the stream of ``sounddevice.play``/``rec``/``playrec`` if one
    is left, since sounddevice's exit handler would otherwise stop it on a terminated
    PortAudio. Does nothing when sounddevice has not been imported.

    Parameters
    ----------
    server_alive : bool
        False when the JACK server PortAudio is connected to has already died: then
        PortAudio is *not* terminated (its JACK host API would abort the process,
        exit status 134) but only marked as terminated for sounddevice, so that its
        exit handler leaves it alone.
    """
    sd = sys.modules.get("sounddevice")
    if sd is None:
        return
    last = sd._last_callback
    if last is not None and server_alive:
        with contextlib.suppress(Exception):
            last.stream.stop()
            last.stream.close()
    sd._last_callback = None
    if not server_alive:
        sd._initialized = 0
        return
    while sd._initialized > 0:
        sd._terminate()


def reinit_portaudio():
    """Terminate and initialise PortAudio again, so that it lists the JACK clients now up.

    PortAudio enumerates the JACK clients (as devices) only when it initialises, and
    sounddevice initialises it when imported. Call this after the server has started
    (``JACK_DEFAULT_SERVER`` set) and the DUT client is active. No stream may be open.

    Returns
    -------
    sounddevice.DeviceList
        ``sounddevice.query_devices()`` after the new initialisation.
    """
    import sounddevice as sd

    terminate_portaudio()
    sd._initialize()
    return sd.query_devices()


def find_device(name: str = DUT_DEVICE) -> int:
    """Return the index of the JACK host API's PortAudio device called `name`.

    Raises
    ------
    LookupError
        If PortAudio lists no such device (it may need `reinit_portaudio`).
    """
    import sounddevice as sd

    hostapis = sd.query_hostapis()
    for index, device in enumerate(sd.query_devices()):
        if device["name"] == name and hostapis[device["hostapi"]]["name"] == JACK_HOSTAPI:
            return index
    raise LookupError(f"PortAudio lists no JACK device {name!r}")


# --------------------------------------------------------------------------- playrec


def playrec(signal_out: np.ndarray, *, device: int | str = DUT_DEVICE, samplerate: int,
            extra_frames: int = 0, blocksize: int = 0, timeout: float = 30.0):
    """Play `signal_out` and record as many channels, with plain ``sounddevice``.

    One duplex ``sounddevice.Stream`` (float32, callback mode) on `device`; the
    callback copies from and into arrays prepared in advance, so it never waits for
    data, as freewheel mode requires.

    Parameters
    ----------
    signal_out : numpy.ndarray, shape (frames, channels)
        What to play; zeros follow it for `extra_frames` frames.
    device : int or str
        The PortAudio device (index or name).
    samplerate : int
        Must be the JACK server's rate.
    extra_frames : int
        Frames recorded after the end of `signal_out` (round-trip latency).
    blocksize : int
        Frames per callback; 0 lets PortAudio use JACK's period.
    timeout : float
        Seconds to wait for the stream to finish.

    Returns
    -------
    recorded : numpy.ndarray, shape (frames + extra_frames, channels), float32
    wall_s : float
        Seconds from starting the stream until its callback finished.
    statuses : list of (int, str)
        The non-empty callback status flags seen, e.g. "input overflow", each with
        the frame of `recorded` at which that callback started.
    """
    import sounddevice as sd

    played = np.zeros((len(signal_out) + extra_frames, signal_out.shape[1]), np.float32)
    played[: len(signal_out)] = signal_out
    recorded = np.zeros_like(played)
    total = len(played)
    position = 0
    statuses: list[tuple[int, str]] = []
    done = threading.Event()

    def callback(indata, outdata, frames, time_info, status):
        nonlocal position
        if status:
            statuses.append((position, str(status)))
        n = min(frames, total - position)
        outdata[:n] = played[position:position + n]
        outdata[n:] = 0
        recorded[position:position + n] = indata[:n]
        position += n
        if position >= total:
            raise sd.CallbackStop

    stream = sd.Stream(device=device, channels=played.shape[1], dtype="float32",
                       samplerate=samplerate, blocksize=blocksize, callback=callback,
                       finished_callback=done.set)
    with stream:
        start = time.perf_counter()
        if not done.wait(timeout):
            raise TimeoutError(f"the stream on {device!r} did not finish in {timeout} s")
        wall = time.perf_counter() - start
    return recorded, wall, statuses
