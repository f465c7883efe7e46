"""An instrument wrapper for tests that keeps what the engine played."""

from __future__ import annotations

import numpy as np


class Spy:
    """An instrument that passes everything to another and keeps what was played; a
    repeat flag can be raised on chosen calls (a stream fault, as a sound card's),
    counting those that play something (not the noise floor's)."""

    def __init__(self, inner, fault_calls=()):
        self.inner = inner
        self.played: list[np.ndarray] = []
        self.fault_calls = set(fault_calls)
        self.kind, self.sample_rate_hz = inner.kind, inner.sample_rate_hz
        self.channels, self.outputs = inner.channels, inner.outputs
        self.flag_names = tuple(inner.flag_names) + (("input_overflow",) if fault_calls else ())
        if fault_calls:
            self.repeat_flags = ("input_overflow",)
        self.linear = True

    def run(self, excitation):
        from sinelab.instruments.base import Record

        self.played.append(np.array(excitation["x"]))
        rec = self.inner.run(excitation)
        flags = dict(rec.flags)
        if sum(bool(np.any(x)) for x in self.played) in self.fault_calls and np.any(
                self.played[-1]):
            flags["input_overflow"] = True
        return Record(rec.data, flags, rec.matrix)
