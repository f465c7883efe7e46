"""Choose an instrument backend by its ``kind`` string.

:data:`KINDS` is the one list of instrument kinds; :data:`SIMULATED_KINDS` are those whose
instruments simulate a loop (``kind`` starting with ``"sim:"``: ``.loop`` and ``.program``
are set, so predictions, margins and the simulated campaign executors accept them); the
others are hardware. Backends are imported only when opened, so a hardware driver that is
missing on this machine costs nothing until someone asks for it.
"""

from __future__ import annotations

from typing import Any, Callable, Mapping

from sinelab.data.errors import ConfigError

from sinelab.instruments.base import SIMULATED_PREFIX, Instrument


def _lti(config: Mapping[str, Any]) -> Instrument:
    from sinelab.instruments.lti import LTIInstrument

    return LTIInstrument.from_config(config)


def _loop(config: Mapping[str, Any]) -> Instrument:
    from sinelab.instruments.loop import loop_from_config

    return loop_from_config(config)


def _cd_drive(config: Mapping[str, Any]) -> Instrument:
    from sinelab.instruments.cddrive import CDDrive

    return CDDrive.from_config(config)


def _soundcard(config: Mapping[str, Any]) -> Instrument:
    from sinelab.instruments.soundcard import SoundCard

    return SoundCard.from_config(config)


def _daq(config: Mapping[str, Any]) -> Instrument:
    from sinelab.instruments.daq import DAQ

    return DAQ.from_config(config)


#: kind -> factory taking the ``[instrument]`` table.
KINDS: dict[str, Callable[[Mapping[str, Any]], Instrument]] = {
    "sim:lti": _lti,
    "sim:loop": _loop,
    "sim:cd-drive": _cd_drive,
    "soundcard": _soundcard,
    "daq": _daq,
}
#: the kinds that simulate a loop (every instrument of theirs has ``loop`` and ``program``)
SIMULATED_KINDS: tuple[str, ...] = tuple(k for k in KINDS if k.startswith(SIMULATED_PREFIX))


def _kind(config: Mapping[str, Any]) -> str:
    if not isinstance(config, Mapping):
        raise ConfigError(f"[instrument] must be a table, got {config!r}")
    kind = config.get("kind")
    if kind is None:
        raise ConfigError("instrument.kind is missing: one of " + ", ".join(sorted(KINDS)))
    if kind not in KINDS:
        raise ConfigError(
            f"instrument.kind = {kind!r}: must be one of " + ", ".join(repr(k) for k in sorted(KINDS))
        )
    return kind


def sample_rate_of(config: Mapping[str, Any]) -> float:
    """The sample rate an ``[instrument]`` table will run at, without opening it.

    ``sample_rate_hz`` when given; ``sim:cd-drive`` defaults to its parameter set's.
    """
    from sinelab.data.validate import check_number

    kind = _kind(config)
    if "sample_rate_hz" in config:
        return float(check_number("instrument.sample_rate_hz", config["sample_rate_hz"],
                                  unit="Hz", gt=0))
    if kind == "sim:cd-drive":
        from sinelab.instruments.cddrive import load_parameters

        path = config.get("parameters")
        return float(load_parameters(path if isinstance(path, str) else None)
                     ["sample_rate_hz"]["value"])
    raise ConfigError("instrument.sample_rate_hz is missing: it is required")


def open_instrument(config: Mapping[str, Any]) -> Instrument:
    """Open the instrument described by an ``[instrument]`` table.

    Parameters
    ----------
    config : mapping
        Must contain ``kind`` (one of :data:`KINDS`) and the keys that backend needs.

    Raises
    ------
    ConfigError
        Unknown kind or a bad backend key; the message names the key.
    """
    return KINDS[_kind(config)](config)


def check_instrument(config: Mapping[str, Any]) -> Instrument:
    """Validate an ``[instrument]`` table as :func:`open_instrument` would, opening no
    hardware (``sweep plan``, the dry run): a simulated kind is built (its model checked:
    unknown keys, wrong types, an unstable system); a sound card or DAQ table is checked
    key by key, and the result only describes its channels (``kind``, ``sample_rate_hz``,
    ``channels``, ``outputs``; it plays nothing, ``close`` does nothing). The device
    itself (is it there, has it the channels) is checked when it is opened.

    Use it as a context manager, like an opened instrument.
    """
    kind = _kind(config)
    if kind == "soundcard":
        from sinelab.instruments.soundcard import SoundCard

        return SoundCard.from_config(config, open_device=False)
    if kind == "daq":
        from sinelab.instruments.base import Channel, InstrumentBase
        from sinelab.instruments.daq_config import DAQConfig

        cfg = DAQConfig.from_table(config)
        described = InstrumentBase()
        described.kind = "daq"
        described.sample_rate_hz = float(cfg.sample_rate_hz)
        described.outputs = tuple(Channel(o.name, o.units, f"{cfg.device}/{o.channel}",
                                          o.full_scale) for o in cfg.outputs)
        described.channels = tuple(Channel(i.name, i.units, f"{cfg.device}/{i.channel}",
                                           i.full_scale) for i in cfg.inputs)
        described.reference = cfg.reference
        return described
    return open_instrument(config)

