"""The FRF dataset: what a stepped-sine sweep (or a prediction) produces.

Conventions, used everywhere in sinelab:

* A **phasor** ``Z_k`` of channel signal ``s(n)`` at harmonic ``k`` is defined against the
  excitation phase ``theta(n)`` (the excitation is ``A sin theta(n)``) by
  ``s(n) = dc + sum_k Im(Z_k exp(j k theta(n)))`` = ``dc + sum_k |Z_k| sin(k theta + arg Z_k)``:
  ``|Z_k|`` is the peak amplitude in the channel's unit, ``arg Z_k`` its phase lead over
  the excitation's ``k``-th harmonic. The excitation channel's fundamental is ``A`` (real).
* **Uncertainty** ``u`` of a complex estimate is the standard uncertainty
  ``sqrt(E|Z_est - Z|^2)`` (both components together). For circular Gaussian errors,
  ``|Z_est - Z| <= k u`` with probability ``1 - exp(-k^2)``: ``k = 1.73`` for 95 %.
* A **response** is a signed ratio of two channels' fundamentals, ``"y/x"`` or ``"-o/u"``;
  its unit is ``"<num unit>/<den unit>"``.

What the module holds: :class:`ResponseSpec` (a named channel ratio), :class:`FRFPoint`
(one measured or predicted frequency point) with :func:`point_to_dict` and
:func:`point_from_dict` (the point as plain data, what a campaign journal stores), and the
sweep read back, :class:`FRFDataset` with its :class:`ChannelData` and :class:`ResponseData`.
"""

from __future__ import annotations

import html
import re
from dataclasses import dataclass, field, fields, replace
from typing import Any, Mapping

import numpy as np

from sinelab.data.errors import ConfigError

#: coverage factor of a 95 % radius for a circular complex Gaussian error
COVERAGE_95 = float(np.sqrt(np.log(20.0)))

_RATIO = re.compile(r"^\s*([+-]?)\s*([A-Za-z_]\w*)\s*/\s*([A-Za-z_]\w*)\s*$")


@dataclass(frozen=True)
class ResponseSpec:
    """A named response ``sign * numerator / denominator`` of channel fundamentals.

    Parameters
    ----------
    name : str
        Response name (``"H"``, ``"OL"``).
    expression : str
        ``"y/x"`` or ``"-o/u"``: optional sign, channel name, ``/``, channel name.
    """

    name: str
    expression: str
    numerator: str = field(init=False)
    denominator: str = field(init=False)
    sign: float = field(init=False)

    def __post_init__(self) -> None:
        if not self.name.isidentifier():
            raise ConfigError(f"responses.{self.name}: a response name must be an identifier")
        m = _RATIO.match(self.expression) if isinstance(self.expression, str) else None
        if m is None:
            raise ConfigError(
                f"responses.{self.name} = {self.expression!r}: must be a ratio of two "
                'channels such as "y/x" or "-o/u"'
            )
        object.__setattr__(self, "sign", -1.0 if m.group(1) == "-" else 1.0)
        object.__setattr__(self, "numerator", m.group(2))
        object.__setattr__(self, "denominator", m.group(3))

    def check_channels(self, channels) -> None:
        names = list(channels)
        for ch in (self.numerator, self.denominator):
            if ch not in names:
                raise ConfigError(
                    f"responses.{self.name} = {self.expression!r}: channel {ch!r} is not "
                    f"recorded; channels: {', '.join(names)}"
                )

    def unit(self, units: Mapping[str, str]) -> str:
        num, den = units.get(self.numerator, ""), units.get(self.denominator, "")
        return f"{num}/{den}" if (num or den) else "1"

    def evaluate(self, z: Mapping[str, np.ndarray], u: Mapping[str, np.ndarray]):
        """Response and its standard uncertainty from fundamentals ``z`` and their ``u``.

        First-order propagation assuming independent channel errors:
        ``u_H^2 = |H|^2 (u_num^2/|num|^2 + u_den^2/|den|^2)``.
        """
        num, den = np.asarray(z[self.numerator]), np.asarray(z[self.denominator])
        with np.errstate(divide="ignore", invalid="ignore"):
            h = self.sign * num / den
            rel = np.sqrt((np.asarray(u[self.numerator]) / np.abs(num)) ** 2
                          + (np.asarray(u[self.denominator]) / np.abs(den)) ** 2)
            uh = np.abs(h) * rel
        return h, uh


    def evaluate_joint(self, z: Mapping[str, complex], cov: np.ndarray, index: Mapping[str, int]):
        """Response and its standard uncertainty from fundamentals ``z`` and their joint
        covariance ``cov[a, b] = E[dz_a conj(dz_b)]`` (``index`` maps channel names to rows).

        First order: ``dH = sign (dn - H' dd) / d`` with ``H' = n / d``, so
        ``u_H^2 = |1/d|^2 (C_nn + |H'|^2 C_dd - 2 Re(conj(H') C_nd))``. Errors that the two
        channels share (noise entering a loop once) cancel as they do in the ratio.
        """
        num, den = complex(z[self.numerator]), complex(z[self.denominator])
        i, j = index[self.numerator], index[self.denominator]
        with np.errstate(divide="ignore", invalid="ignore"):
            r = num / den
            var = (cov[i, i].real + abs(r) ** 2 * cov[j, j].real
                   - 2.0 * (np.conj(r) * cov[i, j]).real) / abs(den) ** 2
        return self.sign * r, float(np.sqrt(max(var, 0.0)))


def _listing(items: list[str], limit: int = 6) -> str:
    """``a, b, c`` for a repr: at most ``limit`` items, then how many more."""
    if not items:
        return "none"
    more = f", ... ({len(items) - limit} more)" if len(items) > limit else ""
    return ", ".join(items[:limit]) + more


def parse_responses(table: Mapping[str, Any]) -> tuple[ResponseSpec, ...]:
    if not isinstance(table, Mapping):
        raise ConfigError(f"[responses] must be a table of NAME = \"a/b\", got {table!r}")
    return tuple(ResponseSpec(str(k), v) for k, v in table.items())


@dataclass(frozen=True, eq=False)
class FRFPoint:
    """Everything measured at one frequency point (one row of a sweep).

    Arrays indexed by harmonic have shape ``(harmonics + 1,)``, order 1 first; orders at or
    above Nyquist are NaN.
    """

    index: int
    frequency_hz: float
    amplitude: float
    phasor: Mapping[str, np.ndarray]       # channel -> complex (H+1,), channel unit
    uncertainty: Mapping[str, np.ndarray]  # channel -> float (H+1,), channel unit
    dc: Mapping[str, float]
    noise_rms: Mapping[str, float]         # residual (noise + unmodelled harmonics) RMS
    thd: Mapping[str, float]               # ratio, sqrt(sum_k>=2 |Z_k|^2) / |Z_1|
    snr_db: Mapping[str, float]            # fundamental RMS over residual RMS, dB
    response: Mapping[str, complex]
    response_uncertainty: Mapping[str, float]
    settled: bool
    transient: float                       # estimated relative transient error left
    settle_s: float
    integration_s: float
    settle_blocks: int
    flags: Mapping[str, bool]
    #: further per-point values named in the sweep layout's ``extra`` (predictions: the
    #: solved amplitude at the nonlinearity and the number of solutions)
    extra: Mapping[str, Any] = field(default_factory=dict)
    #: joint covariance ``E[dZ_a conj(dZ_b)]`` of the channels' fundamentals (C, C), in the
    #: order of ``phasor``; None when not known (predictions)
    covariance: np.ndarray | None = None
    #: the noise floor's standard uncertainty of each channel's integrated fundamental
    noise_floor: Mapping[str, float] = field(default_factory=dict)
    #: why the point is not settled ("" when it is): see sinelab.sweep.steady.Verdict
    reason: str = ""


#: the fields of an FRFPoint that map a channel, response or flag name to a value
POINT_MAPPINGS = ("phasor", "uncertainty", "dc", "noise_rms", "thd", "snr_db", "response",
                  "response_uncertainty", "flags", "extra", "noise_floor")


def point_to_dict(point: FRFPoint) -> dict[str, Any]:
    """The point as plain data: a dict of its fields by name, each mapping field a plain
    ``dict`` and every value as it is (Python or numpy numbers, numpy arrays, None).

    Nothing is converted, so :func:`point_from_dict` gives the point back exactly, NaN
    payloads and numpy types included; :mod:`sinelab.data.journal` writes the dict as JSON.
    """
    out: dict[str, Any] = {}
    for f in fields(FRFPoint):
        v = getattr(point, f.name)
        out[f.name] = dict(v) if f.name in POINT_MAPPINGS else v
    return out


def point_from_dict(data: Mapping[str, Any]) -> FRFPoint:
    """The FRFPoint of :func:`point_to_dict`'s dict. Fields added after the dict was
    written (an older journal) take their defaults; a field this sinelab does not know (a
    journal of a newer one) is refused with a ConfigError naming it."""
    known = {f.name for f in fields(FRFPoint)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ConfigError(f"point fields {unknown}: not fields of FRFPoint (written by a newer "
                          "sinelab?)")
    kwargs: dict[str, Any] = {}
    for name, v in data.items():
        if name in POINT_MAPPINGS:
            v = dict(v)
        elif name == "covariance" and v is not None:
            v = np.asarray(v)
        kwargs[name] = v
    try:
        return FRFPoint(**kwargs)
    except TypeError as exc:   # a required field missing
        raise ConfigError(f"point {dict(data).get('index', '?')}: {exc}") from None


@dataclass(frozen=True, eq=False)
class ChannelData:
    """One channel across a sweep: ``phasor`` and ``uncertainty`` are ``(n, H+1)``."""

    name: str
    unit: str
    phasor: np.ndarray
    uncertainty: np.ndarray
    dc: np.ndarray
    noise_rms: np.ndarray
    thd: np.ndarray
    snr_db: np.ndarray
    #: the noise floor's standard uncertainty of the integrated fundamental, (n,)
    noise_floor: np.ndarray | None = None

    @property
    def fundamental(self) -> np.ndarray:
        return self.phasor[:, 0]

    def __repr__(self) -> str:
        return (f"<ChannelData {self.name!r} ({self.unit or '-'}): {self.phasor.shape[0]} "
                f"points, {self.phasor.shape[1] if self.phasor.ndim == 2 else 1} harmonic "
                "orders>")


@dataclass(frozen=True, eq=False)
class ResponseData:
    """One response across a sweep: complex ``value`` and standard ``uncertainty``, ``(n,)``."""

    name: str
    expression: str
    unit: str
    value: np.ndarray
    uncertainty: np.ndarray

    @property
    def mag_db(self) -> np.ndarray:
        return 20.0 * np.log10(np.abs(self.value))

    @property
    def phase_deg(self) -> np.ndarray:
        """Wrapped phase in degrees, (-180, 180]."""
        return np.degrees(np.angle(self.value))

    @property
    def mag_db_uncertainty(self) -> np.ndarray:
        """Standard uncertainty of the magnitude in dB (one component of ``u``)."""
        return 20.0 / np.log(10.0) * self.uncertainty / np.sqrt(2.0) / np.abs(self.value)

    @property
    def phase_deg_uncertainty(self) -> np.ndarray:
        return np.degrees(self.uncertainty / np.sqrt(2.0) / np.abs(self.value))

    def __repr__(self) -> str:
        value = np.asarray(self.value)
        with np.errstate(divide="ignore", invalid="ignore"):
            db = 20.0 * np.log10(np.abs(value))
        db = db[np.isfinite(db)]
        span = f", |{self.name}| {db.min():.4g}..{db.max():.4g} dB" if db.size else ""
        return (f"<ResponseData {self.name} = {self.expression or '?'} ({self.unit or '-'}): "
                f"{value.shape[0]} points{span}>")


@dataclass(frozen=True, eq=False)
class FRFDataset:
    """A sweep read back from a store (or built by a prediction).

    Attributes
    ----------
    name : str
        Sweep name (group name in the file).
    status : str
        ``"complete"`` or ``"partial"``.
    frequency_hz, amplitude : ndarray, shape (n,)
    channels : dict of str to ChannelData
    responses : dict of str to ResponseData
    diagnostics : dict of str to ndarray, shape (n,)
        ``settled``, ``transient``, ``settle_s``, ``integration_s``, ``settle_blocks`` and
        one boolean array per instrument flag.
    metadata : dict
        Attributes of the sweep group: config, instrument description, versions, times.
    """

    name: str
    status: str
    frequency_hz: np.ndarray
    amplitude: np.ndarray
    harmonics: np.ndarray
    channels: dict[str, ChannelData]
    responses: dict[str, ResponseData]
    diagnostics: dict[str, np.ndarray]
    metadata: dict[str, Any]
    #: joint covariance of the channels' fundamentals, (n, C, C) in the order of
    #: ``channels``; None in files without it (predictions, older files)
    covariance: np.ndarray | None = None
    #: the run's noise floor: duration_s, samples, channels, rms, frequency_hz, psd
    noise_floor: dict[str, Any] | None = None

    def __len__(self) -> int:
        return int(self.frequency_hz.shape[0])

    # -- how it shows (a terminal, a notebook) ------------------------------------------
    def _summary(self) -> dict[str, Any]:
        """What the reprs show: counts computed from the arrays (flags: the boolean
        diagnostics but ``settled``; only flags that fired)."""
        f = np.asarray(self.frequency_hz, dtype=float)
        finite = f[np.isfinite(f)]
        d = self.diagnostics
        flags = {k: int(np.count_nonzero(v)) for k, v in d.items()
                 if k != "settled" and np.asarray(v).dtype == bool}
        cfg = self.metadata.get("config")
        freq = cfg.get("frequencies", {}) if isinstance(cfg, Mapping) else {}
        auto = "placement" in d or (isinstance(freq, Mapping)
                                    and freq.get("resolution") == "auto")
        return {
            "name": self.name, "kind": str(self.metadata.get("kind", "")),
            "status": self.status, "points": len(self),
            "range_hz": (float(finite.min()), float(finite.max())) if finite.size else None,
            "responses": [(r.name, r.expression, r.unit) for r in self.responses.values()],
            "channels": [(c.name, c.unit) for c in self.channels.values()],
            "flags": {k: n for k, n in flags.items() if n},
            "unsettled": (int(np.count_nonzero(~np.asarray(d["settled"], dtype=bool)))
                          if "settled" in d else None),
            "measured_order": bool(auto),
        }

    def __repr__(self) -> str:
        s = self._summary()
        span = (f"{s['range_hz'][0]:.6g}..{s['range_hz'][1]:.6g} Hz" if s["range_hz"]
                else "no frequencies")
        kind = f"{s['kind']}, " if s["kind"] and s["kind"] != "measurement" else ""
        lines = [f"<FRFDataset {s['name']!r} ({kind}{s['status']}): {s['points']} points, "
                 f"{span}"]
        lines.append("  responses: " + _listing(
            [f"{n} = {e or '?'} ({u or '-'})" for n, e, u in s["responses"]]))
        lines.append("  channels: " + _listing([f"{n} ({u or '-'})" for n, u in s["channels"]]))
        state = [] if s["unsettled"] is None else [f"{s['unsettled']} unsettled"]
        state.append("flags: " + (", ".join(f"{k} {n}" for k, n in s["flags"].items())
                                  or "none"))
        if s["measured_order"]:
            state.append("auto resolution: stored in measured order (by_frequency() sorts)")
        lines.append("  " + "; ".join(state) + ">")
        return "\n".join(lines)

    def _repr_html_(self) -> str:
        """A small table for Jupyter (every name escaped)."""
        s = self._summary()
        e = html.escape
        span = (f"{s['range_hz'][0]:.6g} to {s['range_hz'][1]:.6g} Hz" if s["range_hz"]
                else "none")
        rows = [("points", str(s["points"])), ("frequency", span),
                ("status", e(s["status"]) + (f" ({e(s['kind'])})" if s["kind"] else "")),
                ("responses", "<br>".join(f"{e(n)} = {e(x or '?')} ({e(u or '-')})"
                                          for n, x, u in s["responses"]) or "none"),
                ("channels", ", ".join(f"{e(n)} ({e(u or '-')})" for n, u in s["channels"])
                 or "none")]
        if s["unsettled"] is not None:
            rows.append(("unsettled", str(s["unsettled"])))
        rows.append(("flags", ", ".join(f"{e(k)}: {n}" for k, n in s["flags"].items())
                     or "none"))
        if s["measured_order"]:
            rows.append(("order", "measured order (auto resolution); by_frequency() sorts"))
        body = "".join(f"<tr><th style=\"text-align:left\">{k}</th><td style=\"text-align:"
                       f"left\">{v}</td></tr>" for k, v in rows)
        return (f"<table><caption style=\"text-align:left\">FRFDataset <b>{e(s['name'])}"
                f"</b></caption>{body}</table>")

    def response(self, name: str) -> ResponseData:
        try:
            return self.responses[name]
        except KeyError:
            raise ConfigError(
                f"response {name!r} is not in sweep {self.name!r}; responses: "
                + (", ".join(self.responses) or "none")
            ) from None

    def ratio(self, numerator: str, denominator: str, sign: float = 1.0):
        """``sign * numerator / denominator`` of two channels' fundamentals per point, and
        its standard uncertainty: from the joint covariance where the file has it (errors
        the two channels share cancel, see :meth:`ResponseSpec.evaluate_joint`), else
        with the channels' errors taken as independent.

        Returns
        -------
        value : ndarray, complex, shape (n,)
        uncertainty : ndarray, shape (n,)
        """
        for ch in (numerator, denominator):
            if ch not in self.channels:
                raise ConfigError(f"channel {ch!r} is not in sweep {self.name!r}; channels: "
                                  + ", ".join(self.channels))
        num = self.channels[numerator].fundamental
        den = self.channels[denominator].fundamental
        with np.errstate(divide="ignore", invalid="ignore"):
            r = num / den
            if self.covariance is not None and np.all(np.isfinite(self.covariance)):
                names = list(self.channels)
                i, j = names.index(numerator), names.index(denominator)
                c = self.covariance
                var = (c[:, i, i].real + np.abs(r) ** 2 * c[:, j, j].real
                       - 2.0 * (np.conj(r) * c[:, i, j]).real) / np.abs(den) ** 2
                u = np.sqrt(np.maximum(var, 0.0))
            else:
                un = self.channels[numerator].uncertainty[:, 0]
                ud = self.channels[denominator].uncertainty[:, 0]
                u = np.abs(r) * np.sqrt((un / np.abs(num)) ** 2 + (ud / np.abs(den)) ** 2)
        return sign * r, u

    def by_frequency(self) -> "FRFDataset":
        """The points sorted by frequency in the sweep's direction: descending when
        ``metadata["direction"]`` is ``"down"``, else ascending (stable), the order a fixed
        grid is measured in. An auto-resolution sweep is stored in measured order (its
        inserted points after the grid); readers that need ordered frequencies
        (interpolation, crossings, unwrapped phase, plots) read it through this. Returns
        the dataset itself when its points are in that order already (every fixed-grid
        sweep).
        """
        f = np.asarray(self.frequency_hz, dtype=float)
        down = self.metadata.get("direction") == "down"
        d = np.diff(f)
        if f.size < 2 or (np.all(d <= 0) if down else np.all(d >= 0)):
            return self
        order = np.argsort(-f if down else f, kind="stable")
        channels = {k: replace(c, phasor=c.phasor[order], uncertainty=c.uncertainty[order],
                               dc=c.dc[order], noise_rms=c.noise_rms[order],
                               thd=c.thd[order], snr_db=c.snr_db[order],
                               noise_floor=None if c.noise_floor is None
                               else c.noise_floor[order])
                    for k, c in self.channels.items()}
        responses = {k: replace(r, value=r.value[order], uncertainty=r.uncertainty[order])
                     for k, r in self.responses.items()}
        return replace(self, frequency_hz=f[order], amplitude=self.amplitude[order],
                       channels=channels, responses=responses,
                       diagnostics={k: np.asarray(v)[order]
                                    for k, v in self.diagnostics.items()},
                       covariance=None if self.covariance is None else self.covariance[order])

    def to_xarray(self):
        """The sweep as an ``xarray.Dataset`` on dimensions ``frequency_hz`` (Hz) and
        ``harmonic``: complex responses and phasors with their standard uncertainties
        (``H``, ``H_u``), diagnostics, flags, the sweep's attributes, every variable with
        its ``units`` (:func:`sinelab.data.labelled.dataset_to_xarray`; needs the
        ``netcdf`` extra)."""
        from sinelab.data.labelled import dataset_to_xarray

        return dataset_to_xarray(self)

    def to_dataframe(self):
        """One row per point: frequency, amplitude, every response (re, im, dB, deg, u),
        the diagnostics, and per channel the fundamental magnitude, THD and SNR."""
        import pandas as pd

        cols: dict[str, Any] = {
            "frequency_hz": self.frequency_hz,
            "amplitude": self.amplitude,
        }
        for r in self.responses.values():
            cols[f"{r.name}_re"] = r.value.real
            cols[f"{r.name}_im"] = r.value.imag
            cols[f"{r.name}_mag_db"] = r.mag_db
            cols[f"{r.name}_phase_deg"] = r.phase_deg
            cols[f"{r.name}_u"] = r.uncertainty
        for c in self.channels.values():
            cols[f"{c.name}_abs"] = np.abs(c.fundamental)
            cols[f"{c.name}_thd"] = c.thd
            cols[f"{c.name}_snr_db"] = c.snr_db
        for k, v in self.diagnostics.items():
            cols[k] = v
        return pd.DataFrame(cols)
