"""The instrument protocol every backend implements.

An instrument has named input channels (what it records, with units), named outputs (what
it can drive), a sample rate, and a **stateful streaming** call :meth:`Instrument.run` that
takes a block of excitation samples per output and returns the recorded block of every
channel. The state of the system carries over from one call to the next, so a sweep steps
frequency on a running system, as on hardware. Simulators obey the same limits as hardware:
an output has a full-scale range that the scheduler checks before it plays anything.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping, Protocol, runtime_checkable

import numpy as np

from sinelab.data.errors import ConfigError, SinelabError


class InstrumentError(SinelabError, RuntimeError):
    """An instrument cannot be opened or failed while streaming."""


class InstrumentUnavailable(InstrumentError):
    """The hardware or driver an instrument needs is not present on this machine."""


@dataclass(frozen=True)
class Channel:
    """A named signal of an instrument.

    Parameters
    ----------
    name : str
        Channel name used in configs and response expressions (``"y"``).
    unit : str
        Physical unit of the samples (``"V"``, ``"m"``, ``"N"``).
    description : str
        One line for humans.
    full_scale : float
        Largest absolute value the channel can carry, in ``unit`` (``inf`` for none).
    """

    name: str
    unit: str
    description: str = ""
    full_scale: float = math.inf

    def __post_init__(self) -> None:
        if not self.name or not self.name.isidentifier():
            raise ConfigError(f"channel name {self.name!r}: must be a non-empty identifier")
        if not (self.full_scale > 0):
            raise ConfigError(
                f"channel {self.name!r} full_scale = {self.full_scale!r}: must be > 0"
            )

    def as_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "unit": self.unit,
            "description": self.description,
            "full_scale": self.full_scale,
        }


@dataclass(frozen=True)
class Record:
    """What one :meth:`Instrument.run` call returns.

    Parameters
    ----------
    data : mapping of str to ndarray
        One array per recorded channel, shape ``(n,)``, in the channel's unit; ``n`` is the
        length of the excitation block.
    flags : mapping of str to bool
        Events during the block that make a measurement point suspect (``"track_loss"``,
        ``"saturated"``, ``"clipped"``, ``"overflow"``). A flag raised in any block of a
        point is recorded for that point.
    matrix : ndarray, shape (len(channels), n), optional
        The same samples as one array in the order of the instrument's ``channels``
        (``data`` holds its rows), so consumers can skip stacking them.
    """

    data: Mapping[str, np.ndarray]
    flags: Mapping[str, bool] = field(default_factory=dict)
    matrix: np.ndarray | None = None


@runtime_checkable
class Instrument(Protocol):
    """Streaming instrument protocol.

    Attributes
    ----------
    kind : str
        The registry string that selected the backend (``"sim:lti"``).
    sample_rate_hz : float
        Sample rate of every channel and output, in Hz.
    channels : tuple of Channel
        The recorded channels, in the order of :attr:`Record.data`.
    outputs : tuple of Channel
        The signals the instrument can drive (excitation points).
    flag_names : tuple of str
        The flags :meth:`run` may raise, so stores can lay out one column per flag.
    """

    kind: str
    sample_rate_hz: float
    channels: tuple[Channel, ...]
    outputs: tuple[Channel, ...]
    flag_names: tuple[str, ...]

    def run(self, excitation: Mapping[str, np.ndarray]) -> Record:
        """Play one block on the outputs, return the recorded block of every channel.

        ``excitation`` maps output names to 1-D float arrays of equal length; outputs not
        named are driven with zeros. The system state carries over to the next call.
        """
        ...

    def describe(self) -> dict[str, Any]:
        """JSON-serialisable description (kind, parameters, channels) for provenance."""
        ...

    def close(self) -> None:
        """Release the device or the simulator. Idempotent."""
        ...

    def __enter__(self) -> "Instrument": ...

    def __exit__(self, *exc: object) -> None: ...


#: the highest excitation frequency of a sweep, a simulation or a dropout search, as a
#: fraction of the sample rate (the one source of this limit)
MAX_FREQUENCY_RATIO = 0.4
#: how the kind of a simulated instrument begins (``"sim:lti"``); the list of kinds is
#: :data:`sinelab.instruments.registry.KINDS`, those simulating a loop ``SIMULATED_KINDS``
SIMULATED_PREFIX = "sim:"


class InstrumentBase:
    """Shared helpers for backends: channel lookup, block checks, context manager.

    A simulated instrument owns its loop: ``loop`` (a
    :class:`~sinelab.instruments.loop.Loop`) and ``program`` (its compiled
    :class:`~sinelab.instruments.loop.Program` at the sample rate) are set; hardware
    leaves both None. :func:`require_loop` is what predictions call."""

    kind: str = ""
    sample_rate_hz: float
    channels: tuple[Channel, ...] = ()
    outputs: tuple[Channel, ...] = ()
    flag_names: tuple[str, ...] = ()
    loop: Any = None
    program: Any = None

    def output(self, name: str) -> Channel:
        for ch in self.outputs:
            if ch.name == name:
                return ch
        raise ConfigError(
            f"excitation.channel = {name!r}: {self.kind} can drive only "
            f"{', '.join(c.name for c in self.outputs)}"
        )

    def _check_block(self, excitation: Mapping[str, np.ndarray]) -> int:
        """Validate an excitation mapping; return the block length."""
        n = None
        for name, block in excitation.items():
            self.output(name)
            if block.ndim != 1:
                raise InstrumentError(f"excitation block for {name!r} must be 1-D")
            if n is None:
                n = block.shape[0]
            elif block.shape[0] != n:
                raise InstrumentError("excitation blocks of all outputs must have equal length")
        if n is None:
            raise InstrumentError("run() needs at least one excitation block")
        return n

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def require_loop(instrument) -> tuple[Any, Any]:
    """The ``(loop, program)`` a simulated instrument runs.

    Parameters
    ----------
    instrument : Instrument
        An open instrument; a simulated one (a ``"sim:..."`` kind) has ``loop`` and
        ``program`` set, hardware leaves them None.

    Returns
    -------
    loop : Loop
    program : Program
        ``loop`` compiled at the instrument's sample rate.

    Raises
    ------
    ConfigError
        The instrument simulates no loop (hardware: predictions and margins need a model);
        the message names its kind.
    """
    loop = getattr(instrument, "loop", None)
    program = getattr(instrument, "program", None)
    if loop is None or program is None:
        raise ConfigError(f"instrument.kind = {getattr(instrument, 'kind', '')!r}: simulates "
                          f"no loop; predictions and margins need a simulated instrument "
                          f"(a {SIMULATED_PREFIX!r} kind)")
    return loop, program
