"""sinelab.instruments: everything that turns an excitation into recorded signals.

Backends obey one small streaming protocol (:class:`~sinelab.instruments.base.Instrument`)
and are chosen by a ``kind`` string through :func:`open_instrument`.
"""

from sinelab.instruments.base import Channel, Instrument, InstrumentError, Record
from sinelab.instruments.registry import KINDS, open_instrument

__all__ = ["Channel", "Instrument", "InstrumentError", "KINDS", "Record", "open_instrument"]
