"""``kind = "sim:cd-drive"``: the CD-drive radial servo of the reference paper.

The loop (see ``data/drives/heertjes2006.toml`` for every parameter, its unit and where it
comes from)::

    e = -y (+ sensor noise)          radial error, m (track r = 0)
    w = phi(e)                       dead zone of length delta with gain limit alpha
    v = C_add[w]                     additional controller, C_add(0) = 1
    o = C_nom[e + v], |o| <= o_sat   controller output, N (saturation flagged)
    u = o + i                        process input, N; i is the injected force
    y = P[u]                         lens position, m
    track loss flagged when |e| > e_max

Discretisation (the linear limits then agree with the continuous model (1)-(4)): the
controller blocks are bilinear (Tustin), as the drive's microcontroller runs them, and
feed through within the sample (no extra delay, so the measured ``C = o/e`` is the
controller's own response). The plant is the exact zero-order-hold discretisation (the
DAC holds ``u``) with a transport delay of ``delay_samples - 1/2`` samples, exact by the
modified z-transform: the hold adds the other half sample, so the total loop delay is
``delay_samples`` (two) samples, the paper's ``exp(-2 s T_s)``. Up to 5 kHz the simulated
C, OL and PS differ from the continuous model by less than 0.1 dB and 1 deg.

Channels: ``i`` (injected force), ``e``, ``o``, ``u``, ``y``, and the nonlinearity's input
and output ``phi_in`` (= e as the dead zone sees it) and ``phi_out``.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from sinelab.data.errors import ConfigError
from sinelab.data.validate import check_number

from sinelab.instruments.loop import Alarm, Block, Junction, Limit, Loop, LoopInstrument, NonlinearElement
from sinelab.instruments.models import DeadZone, TransferFunction

#: the parameter set shipped with sinelab
DEFAULT_PARAMETERS = "drives/heertjes2006.toml"
#: parameters that must be whole numbers
_INTEGER = {"delay_samples", "seed"}


def load_parameters(path=None) -> dict[str, dict[str, Any]]:
    """A drive parameter file: ``{name: {"value", "unit", "provenance"}}``.

    ``path`` None loads the shipped ``heertjes2006`` set.
    """
    if path is None:
        from sinelab.data import shipped_path

        p = shipped_path(DEFAULT_PARAMETERS)
        text = p.read_text()
        where = f"sinelab.data/{DEFAULT_PARAMETERS}"
    else:
        p = Path(path)
        try:
            text = p.read_text(encoding="utf-8")
        except (FileNotFoundError, IsADirectoryError):
            raise ConfigError(f"instrument.parameters = {str(path)!r}: no such file") from None
        where = str(p)
    try:
        table = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{where}: not valid TOML ({exc})") from None
    params = table.get("parameters")
    if not isinstance(params, Mapping):
        raise ConfigError(f"{where}: needs a [parameters] table of name = {{value = ...}}")
    out = {}
    for name, entry in params.items():
        if not isinstance(entry, Mapping) or "value" not in entry:
            raise ConfigError(f"{where}: parameters.{name} must be {{value = ..., unit = ...}}")
        out[name] = {"value": entry["value"], "unit": str(entry.get("unit", "")),
                     "provenance": str(entry.get("provenance", ""))}
    missing = sorted(set(_required()) - set(out))
    if missing:
        raise ConfigError(f"{where}: parameters {', '.join(missing)} are missing")
    return out


def _required() -> tuple[str, ...]:
    return ("sample_rate_hz", "delay_samples", "m", "c", "k", "omega_a", "k_p", "beta",
            "omega_i", "omega_d", "omega_lp", "beta_lp", "omega_n", "beta_1", "beta_2",
            "omega_I", "alpha", "delta", "e_max", "o_sat", "noise_rms", "seed")


def _check(name: str, value) -> float | int:
    if name in _INTEGER:
        return check_number(f"instrument.{name}", value, integer=True, ge=0)
    if name in ("alpha", "delta", "noise_rms"):
        return float(check_number(f"instrument.{name}", value, ge=0))
    return float(check_number(f"instrument.{name}", value, gt=0))


class CDDriveModel:
    """The continuous model of the drive from a parameter set (values only, SI units).

    The transfer functions are those of eqs. (1)-(4): :meth:`plant` (with the loop delay),
    :meth:`c_nom`, :meth:`c_add`; :meth:`loop` builds the simulated Lur'e loop.
    """

    def __init__(self, values: Mapping[str, float]):
        self.p = dict(values)
        if self.p["delay_samples"] < 1:
            raise ConfigError("instrument.delay_samples = 0: the loop needs at least one "
                              "sample of delay (the controller computes from sampled e)")

    @property
    def sample_rate_hz(self) -> float:
        return float(self.p["sample_rate_hz"])

    def _lp(self):
        w, b = self.p["omega_lp"], self.p["beta_lp"]
        return [w * w], [1.0, 2 * b * w, w * w]

    def plant(self, delay_s: float | None = None) -> TransferFunction:
        """``P(s)`` in m/N, with the paper's total loop delay unless ``delay_s`` is given."""
        p = self.p
        if delay_s is None:
            delay_s = p["delay_samples"] / self.sample_rate_hz
        den = np.polymul([p["m"], p["c"], p["k"]], [1.0, p["omega_a"]])
        return TransferFunction((p["omega_a"],), tuple(den), float(delay_s))

    def c_nom(self) -> TransferFunction:
        p = self.p
        lpn, lpd = self._lp()
        num = p["k_p"] * np.polymul(np.polymul([1.0, p["omega_i"]], [1.0 / p["omega_d"], 1.0]), lpn)
        den = np.polymul([1.0, p["omega_i"] / p["beta"]], lpd)
        return TransferFunction(tuple(num), tuple(den))

    def c_add(self) -> TransferFunction:
        p = self.p
        lpn, lpd = self._lp()
        wn = p["omega_n"]
        notch_n = [1.0, 2 * p["beta_1"] * wn, wn * wn]
        notch_d = [1.0, 2 * p["beta_2"] * wn, wn * wn]
        num = np.polymul(np.polymul(notch_n, [p["omega_I"]]), lpn)
        den = np.polymul(np.polymul(notch_d, [1.0, p["omega_I"]]), lpd)
        return TransferFunction(tuple(num), tuple(den))

    def nonlinearity(self) -> DeadZone:
        return DeadZone(self.p["alpha"], self.p["delta"])

    def loop(self) -> Loop:
        """The simulated loop (discretisation: see the module docstring)."""
        p = self.p
        fs = self.sample_rate_hz
        plant = self.plant(delay_s=(p["delay_samples"] - 0.5) / fs)
        return Loop(
            name="cd-drive",
            inputs=("i",),
            blocks=(Block("P", "u", "y", plant, "zoh"),
                    Block("C_add", "w", "v", self.c_add(), "tustin"),
                    Block("C_nom", "ev", "o", self.c_nom(), "tustin")),
            junctions=(Junction("e", (("y", -1.0),)),
                       Junction("ev", (("e", 1.0), ("v", 1.0))),
                       Junction("u", (("o", 1.0), ("i", 1.0)))),
            nonlinearity=NonlinearElement("e", "w", self.nonlinearity()),
            noise={"e": float(p["noise_rms"])},
            limits=(Limit("o", float(p["o_sat"]), "saturated"),),
            alarms=(Alarm("track_loss", "e", float(p["e_max"])),),
            units={"i": "N", "e": "m", "w": "m", "v": "m", "ev": "m", "o": "N", "u": "N",
                   "y": "m"},
            record=(("i", "i"), ("e", "e"), ("o", "o"), ("u", "u"), ("y", "y"),
                    ("phi_in", "e"), ("phi_out", "w")),
            gates=("e",),
        )


class CDDrive(LoopInstrument):
    """The simulated drive (see the module docstring); ``kind = "sim:cd-drive"``."""

    kind = "sim:cd-drive"

    def __init__(self, model: CDDriveModel, parameters: Mapping[str, dict], source: str):
        self.model = model
        self.parameters = parameters
        super().__init__(model.loop(), model.sample_rate_hz, seed=int(model.p["seed"]),
                         description={"parameters": {k: dict(v, value=model.p[k])
                                                     for k, v in parameters.items()},
                                      "parameter_source": source})

    @classmethod
    def from_config(cls, config: Mapping[str, Any]) -> "CDDrive":
        """``[instrument]``: ``kind``, optional ``parameters`` (a parameter file; default
        the shipped heertjes2006 set), and any parameter name to override it."""
        cfg = dict(config)
        cfg.pop("kind", None)
        path = cfg.pop("parameters", None)
        if path is not None and not isinstance(path, str):
            raise ConfigError(f"instrument.parameters = {path!r}: must be a file path")
        params = load_parameters(path)
        values = {name: _check(name, e["value"]) for name, e in params.items()}
        for key, value in cfg.items():
            if key not in params:
                raise ConfigError(f"instrument.{key}: unknown key; sim:cd-drive takes "
                                  f"kind, parameters and the parameters {', '.join(params)}")
            values[key] = _check(key, value)
        return cls(CDDriveModel(values), params, path or f"sinelab.data/{DEFAULT_PARAMETERS}")
