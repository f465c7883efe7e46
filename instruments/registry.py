"""Choose an instrument backend by its ``kind`` string.

Backends are imported only when opened, so a hardware driver that is missing on this
machine costs nothing until someone asks for it.
"""

from __future__ import annotations

from typing import Any, Callable, Mapping

from sinelab.data.errors import ConfigError

from .base import Instrument


def _lti(config: Mapping[str, Any]) -> Instrument:
    from .lti import LTIInstrument

    return LTIInstrument.from_config(config)


#: kind -> factory taking the ``[instrument]`` table.
KINDS: dict[str, Callable[[Mapping[str, Any]], Instrument]] = {
    "sim:lti": _lti,
}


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
    if not isinstance(config, Mapping):
        raise ConfigError(f"[instrument] must be a table, got {config!r}")
    kind = config.get("kind")
    if kind is None:
        raise ConfigError("instrument.kind is missing: one of " + ", ".join(sorted(KINDS)))
    if kind not in KINDS:
        raise ConfigError(
            f"instrument.kind = {kind!r}: must be one of " + ", ".join(repr(k) for k in sorted(KINDS))
        )
    return KINDS[kind](config)
