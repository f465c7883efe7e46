"""``kind = "sim:lti"``: a continuous transfer function, simulated exactly at the sample rate.

Config keys (in ``[instrument]``):

==================  ==========================================================  =========
key                 meaning                                                     default
==================  ==========================================================  =========
``sample_rate_hz``  sample rate, Hz                                             required
``numerator``       coefficients of ``s`` in descending powers                  required
``denominator``     coefficients of ``s`` in descending powers                  required
``modes``           instead of numerator/denominator: a list of modes           none
                    ``{frequency_hz, damping, gain = 1, velocity_gain = 0}``
``lags``            with ``modes``: first-order lags ``{corner_hz, gain}``        none
``direct``          with ``modes``: the feedthrough                              0
``delay_s``         pure delay, s (fractions of a sample are exact too)          0
``noise_rms``       white Gaussian noise added to the recorded ``y``, in units   0
``seed``            seed of the noise generator (an integer)                    0
``input_unit``      unit of ``x``                                               ``"V"``
``output_unit``     unit of ``y``                                               ``"V"``
``full_scale``      largest excitation amplitude the simulated output accepts   ``inf``
==================  ==========================================================  =========

Channels: ``x`` (the excitation, recorded as played) and ``y`` (the response). The
system is the exact zero-order-hold discretisation of the transfer function
(:meth:`sinelab.instruments.models.TransferFunction.discretise`). The modal form
(:class:`sinelab.instruments.models.ModalSystem`: ``sum gain wn^2/(s^2 + 2 zeta wn s +
wn^2)`` plus lags and a feedthrough) is simulated from its block-diagonal state space, for
systems of many modes over decades that a single polynomial cannot represent.
"""

from __future__ import annotations

import functools
import math
from typing import Any, Mapping

import numpy as np

from sinelab.data.errors import ConfigError
from sinelab.data.validate import Section

from sinelab.instruments.base import Channel, InstrumentBase, Record
from sinelab.instruments.models import ModalSystem, Mode, TransferFunction


class LTIInstrument(InstrumentBase):
    """Streaming simulation of a stable continuous LTI system (see module docstring)."""

    kind = "sim:lti"
    flag_names = ()
    #: an LTI system: its noise under the excitation is its noise floor's
    linear = True

    def __init__(self, tf: TransferFunction | ModalSystem, sample_rate_hz: float, *,
                 noise_rms: float = 0.0,
                 seed: int = 0, input_unit: str = "V", output_unit: str = "V",
                 full_scale: float = math.inf):
        if not tf.is_stable():
            poles = ", ".join(f"{p:.4g}" for p in tf.poles() if p.real >= 0)
            raise ConfigError(
                f"instrument.denominator: poles {poles} are not in the open left half-plane; "
                f"{self.kind} simulates stable systems only"
            )
        self.tf = tf
        self.sample_rate_hz = float(sample_rate_hz)
        self.noise_rms = float(noise_rms)
        self.seed = int(seed)
        self.model = tf.discretise(self.sample_rate_hz)
        self.outputs = (Channel("x", input_unit, "excitation", full_scale),)
        self.channels = (
            Channel("x", input_unit, "excitation, as played"),
            Channel("y", output_unit, "response" + (" with output noise" if noise_rms else "")),
        )
        self._rng = np.random.default_rng(self.seed)
        self.reset()

    @classmethod
    def from_config(cls, config: Mapping[str, Any]) -> "LTIInstrument":
        sec = Section(config, "instrument")
        sec.string("kind")
        fs = sec.number("sample_rate_hz", unit="Hz", gt=0)
        delay = sec.number("delay_s", 0.0, unit="s", ge=0)
        if sec.has("modes") or not (sec.has("numerator") or sec.has("denominator")):
            tf = _modal_from(sec, float(delay))
        else:
            num = sec.numbers("numerator")
            den = sec.numbers("denominator")
            try:
                tf = TransferFunction(tuple(num), tuple(den), float(delay))
            except ConfigError as exc:
                raise ConfigError(f"instrument.{exc}") from None
        noise = sec.number("noise_rms", 0.0, ge=0)
        seed = sec.number("seed", 0, integer=True, ge=0)
        in_unit = sec.string("input_unit", "V")
        out_unit = sec.string("output_unit", "V")
        fsc = sec.number("full_scale", math.inf, gt=0)
        sec.finish()
        return cls(tf, fs, noise_rms=noise, seed=seed, input_unit=in_unit,
                   output_unit=out_unit, full_scale=fsc)

    def reset(self) -> None:
        """Return to rest (zero state, empty delay line) and restart the noise sequence."""
        m = self.model
        self._x = np.zeros(m.order)
        self._history = np.zeros(m.delay_samples + 1)  # u[k-d-1], ..., u[k-1]
        self._rng = np.random.default_rng(self.seed)

    def run(self, excitation: Mapping[str, np.ndarray]) -> Record:
        from sinelab.instruments.simulator import ss_siso_run

        n = self._check_block(excitation)
        u = np.ascontiguousarray(excitation["x"], dtype=float)
        m = self.model
        d = m.delay_samples
        full = np.concatenate((self._history, u))  # full[j] = u[j - d - 1] relative to block
        u0 = full[1:1 + n]          # u[k-d]
        u1 = full[:n]               # u[k-d-1]
        y = np.empty(n)
        ss_siso_run(m.phi, m.g0, m.g1, m.c, m.d0, m.d1, self._x, u0, u1, y)
        self._history = full[-(d + 1):].copy()
        if self.noise_rms:
            y += self.noise_rms * self._rng.standard_normal(n)
        return Record({"x": u.copy(), "y": y})

    @functools.cached_property
    def loop(self):
        """The system as a one-block loop ``x -> H -> y`` (the modal form as one
        polynomial ratio), for predictions; the simulation itself runs :attr:`model`."""
        from sinelab.instruments.loop import Block, Loop

        tf = self.tf
        if isinstance(tf, ModalSystem):
            tf = tf.transfer_function()
        return Loop(name=self.kind, inputs=("x",), blocks=(Block("H", "x", "y", tf, "zoh"),),
                    units={"x": self.channels[0].unit, "y": self.channels[1].unit},
                    record=(("x", "x"), ("y", "y")))

    @functools.cached_property
    def program(self):
        """:attr:`loop` compiled at the sample rate."""
        from sinelab.instruments.loop import Program

        return Program(self.loop, self.sample_rate_hz)

    def describe(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "sample_rate_hz": self.sample_rate_hz,
            **(self.tf.describe() if isinstance(self.tf, ModalSystem) else {
                "numerator": list(self.tf.numerator),
                "denominator": list(self.tf.denominator),
                "delay_s": self.tf.delay_s}),
            "noise_rms": self.noise_rms,
            "seed": self.seed,
            "discretisation": "exact zero-order hold, fractional delay by modified z-transform",
            "channels": [c.as_dict() for c in self.channels],
            "outputs": [c.as_dict() for c in self.outputs],
        }


def _modal_from(sec: Section, delay_s: float) -> ModalSystem:
    """The modal form of ``[instrument]``: ``modes``, ``lags``, ``direct``."""
    if sec.has("numerator") or sec.has("denominator"):
        raise ConfigError("instrument.modes: give either modes (with lags, direct) or "
                          "numerator and denominator, not both")
    if not sec.has("modes"):
        raise ConfigError("instrument.numerator is missing: give numerator and denominator, "
                          "or modes")
    raw = sec.raw("modes")
    if not isinstance(raw, list) or not raw:
        raise ConfigError(f"instrument.modes = {raw!r}: must be a list of tables "
                          "{frequency_hz = ..., damping = ..., gain = ...}")
    modes = []
    for i, entry in enumerate(raw):
        m = Section(entry, f"instrument.modes[{i}]")
        modes.append(Mode(m.number("frequency_hz", unit="Hz", gt=0),
                          m.number("damping", gt=0, lt=1),
                          float(m.number("gain", 1.0)),
                          float(m.number("velocity_gain", 0.0))))
        m.finish()
    raw_lags = sec.raw("lags", [])
    if not isinstance(raw_lags, list):
        raise ConfigError(f"instrument.lags = {raw_lags!r}: must be a list of tables "
                          "{corner_hz = ..., gain = ...}")
    lags = []
    for i, entry in enumerate(raw_lags):
        g = Section(entry, f"instrument.lags[{i}]")
        lags.append((float(g.number("corner_hz", unit="Hz", gt=0)), float(g.number("gain"))))
        g.finish()
    direct = float(sec.number("direct", 0.0))
    return ModalSystem(tuple(modes), tuple(lags), direct, delay_s)
