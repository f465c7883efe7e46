"""FRF comparison reports: measured against predicted, per level and setting.

:func:`build_report` reads one or more sinelab HDF5 files (campaign files, sweeps with
their predictions, dropout studies, simulations) and computes everything a report shows,
as plain objects: the measured/predicted pairs and their
:class:`~sinelab.identify.compare.Comparison`, the margins of every open loop, the circle
criterion from the two linear limits, the measured describing function against the
closed form, dropout studies and time series, and tables. Drawing is elsewhere (:mod:`sinelab.identify.report.figures`, one function
per figure taking these objects and an optional matplotlib axes) and so is writing
(:mod:`sinelab.identify.report.html`: HTML with inline SVG, PDF, one file per figure).

**Pairing.** A measured sweep ``NAME`` is compared with the prediction ``NAME-pred``
(what a ``predict = true`` campaign stores, and ``sweep predict --suffix -pred`` writes),
looked up in every input file. A measured sweep without one is shown on its own.

**Verdicts.** A curve agrees with its prediction when, over the points that enter the
comparison (settled, unflagged, predicted), the worst magnitude difference is at most
``tolerance_db`` and the worst phase difference at most ``tolerance_deg``; otherwise it
differs, and the verdict names the worst band. Points where the describing function is
not valid (the nonlinearity's input THD above ``thd_max``) are counted and listed, so a
difference there reads as method error rather than model error.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from sinelab.data.errors import ConfigError, StoreError
from sinelab.data.store import PREDICTION_SUFFIX

from sinelab.identify.compare import DF_THD_MAX, Comparison, compare
from sinelab.identify.report._drawing import si_scale
from sinelab.identify.df.measured import MeasuredDF, measured_df
from sinelab.identify.fit.curves import FIT_SUFFIX
from sinelab.identify.stability import (CircleCriterion, Margins, circle_criterion,
                                        dataset_margins, g_from_linear_limits)

#: further predictions paired with a measured sweep NAME, by suffix: a fitted model's curve
#: (``sweep fit --curves``) and the harmonic-balance prediction (``sweep predict --method hb
#: --suffix -hb``); their kinds name them in figures ("fitted|LABEL|R", "hb|LABEL|R") and tables
OTHER_SUFFIXES = {FIT_SUFFIX: "fitted", "-hb": "hb"}


@dataclass(frozen=True, eq=False)
class OtherPrediction:
    """A further predicted curve of a measured sweep and its comparison with it."""

    kind: str            # "fitted" or "hb" (see OTHER_SUFFIXES)
    dataset: Any
    comparison: Comparison
#: default verdict tolerances: worst magnitude (dB) and phase (deg) difference
TOLERANCE_DB = 1.0
TOLERANCE_DEG = 10.0


@dataclass(frozen=True)
class Table:
    """A table of the report: ``rows`` are tuples in the order of ``columns``."""

    id: str
    title: str
    columns: tuple[str, ...]
    rows: tuple[tuple, ...]
    note: str = ""


@dataclass(frozen=True, eq=False)
class Curve:
    """One measured sweep, its prediction and what was computed from the two.

    Attributes
    ----------
    label : str
        The variant (campaign sweeps) or the sweep name: the curve's id in tables and in
        the figures' element ids.
    measured, predicted : FRFDataset, FRFDataset or None
    comparison : Comparison or None
        ``measured`` against ``predicted`` (None without a prediction).
    margins_measured, margins_predicted : Margins or None
        Of the ``OL`` response, where it crosses 0 dB.
    measured_df : MeasuredDF or None
        When the sweep records the nonlinearity's input and output (``phi_in``, ``phi_out``).
    nonlinearity : object or None
        The instrument's nonlinearity (closed-form ``describing_function(a)``), if any.
    source : str
        The file it was read from.
    others : tuple of OtherPrediction
        Further predicted curves: a fitted model's responses at the measured points
        (``NAME-fit``, from ``sweep fit --curves``) and the harmonic-balance prediction
        (``NAME-hb``), each with its comparison against ``measured``.
    legend : str
        The curve's name in the figures' legends: the parameters that vary between the
        report's curves, with their units (``1 mN, α = 0``; :func:`curve_labels`), else
        ``label``.
    """

    label: str
    measured: Any
    predicted: Any = None
    comparison: Comparison | None = None
    margins_measured: Margins | None = None
    margins_predicted: Margins | None = None
    measured_df: MeasuredDF | None = None
    nonlinearity: Any = None
    source: str = ""
    others: tuple[OtherPrediction, ...] = ()
    legend: str = ""

    def __post_init__(self) -> None:
        if not self.legend:
            object.__setattr__(self, "legend", self.label)

    def other(self, kind: str) -> OtherPrediction | None:
        return next((o for o in self.others if o.kind == kind), None)

    def verdict(self, tolerance_db: float, tolerance_deg: float) -> dict[str, str]:
        """``{response: "agrees" | "differs: ..." | "no prediction" | "no points"}``."""
        if self.comparison is None:
            return {r: "no prediction" for r in self.measured.responses}
        return _verdicts(self.comparison, tolerance_db, tolerance_deg)


def _verdicts(comparison: Comparison, tolerance_db: float, tolerance_deg: float) -> dict[str, str]:
    out = {}
    for name, rc in comparison.responses.items():
        s = rc.summary
        if s.n_used == 0:
            out[name] = "no points"
        elif s.max_abs_mag_db <= tolerance_db and s.max_abs_phase_deg <= tolerance_deg:
            out[name] = "agrees"
        else:
            worst = max(rc.bands, key=lambda b: (np.nan_to_num(b.max_abs_mag_db) / tolerance_db)
                        + (np.nan_to_num(b.max_abs_phase_deg) / tolerance_deg))
            out[name] = (f"differs: {s.max_abs_mag_db:.3g} dB, {s.max_abs_phase_deg:.3g} deg "
                         f"worst, in {worst.f_lo_hz:g}-{worst.f_hi_hz:g} Hz")
    return out


@dataclass(frozen=True, eq=False)
class LinearLimits:
    """The two linear limits of a dead-zone loop, measured (and predicted) at the same
    frequencies, and the circle criterion they give (``G`` from
    :func:`~sinelab.identify.stability.g_from_linear_limits`)."""

    low: Curve
    high: Curve
    alpha: float
    frequency_hz: np.ndarray
    g_measured: np.ndarray
    circle_measured: CircleCriterion
    g_predicted: np.ndarray | None = None
    circle_predicted: CircleCriterion | None = None


@dataclass(frozen=True, eq=False)
class Report:
    """Everything a report shows (see the module docstring); built by :func:`build_report`.

    ``texts`` maps a section or figure id to a paragraph shown with it; ``tables`` are
    extra tables (``sweep reproduce`` adds the paper's targets and Table I);
    ``overlays`` maps a simulation name to extra traces ``(label, channel, time_s, values)``
    drawn over it (the describing-function response of the paper's Fig. 9).
    """

    title: str
    sources: tuple[str, ...]
    curves: tuple[Curve, ...]
    responses: tuple[str, ...]
    limits: LinearLimits | None
    dropout: tuple = ()
    simulations: tuple = ()
    campaigns: tuple[Mapping[str, Any], ...] = ()
    tolerance_db: float = TOLERANCE_DB
    tolerance_deg: float = TOLERANCE_DEG
    thd_max: float = DF_THD_MAX
    created_utc: str = ""
    software_version: str = ""
    texts: Mapping[str, str] = field(default_factory=dict)
    tables: tuple[Table, ...] = ()
    overlays: Mapping[str, tuple] = field(default_factory=dict)

    # -- tables computed from the curves ------------------------------------------------

    def margins_table(self) -> Table:
        """Margins of every curve's open loop, measured against predicted (Table I)."""
        rows = []
        for c in self.curves:
            for kind, m in (("measured", c.margins_measured), ("predicted", c.margins_predicted)):
                if m is None:
                    continue
                rows.append((c.label, kind, m.crossover_hz, m.phase_margin_deg,
                             m.phase_margin_u_deg, m.gain_margin_db, m.phase_crossover_hz,
                             m.modulus_margin))
        return Table("margins", "Stability margins of the open loop OL, measured against "
                     "predicted", ("curve", "source", "crossover [Hz]", "phase margin [deg]",
                                   "u(PM) [deg]", "gain margin [dB]", "phase crossover [Hz]",
                                   "modulus margin [1]"), tuple(rows),
                     "Crossover: first downward 0 dB crossing; u: standard uncertainty from "
                     "the measured response.")

    def summary_table(self) -> Table:
        """Worst and median differences per curve, response and band, with the counts of
        flagged points and points where the describing function is not valid."""
        rows = []
        for c in self.curves:
            for label, comp in ((c.label, c.comparison),
                                *((f"{c.label} ({o.kind})", o.comparison) for o in c.others)):
                if comp is None:
                    continue
                verdict = _verdicts(comp, self.tolerance_db, self.tolerance_deg)
                for name, rc in comp.responses.items():
                    for band, s in (("all", rc.summary), *((f"{b.f_lo_hz:g}-{b.f_hi_hz:g}", b)
                                                          for b in rc.bands)):
                        rows.append((label, name, band, s.n_points, s.n_used, s.max_abs_mag_db,
                                     s.median_abs_mag_db, s.max_abs_phase_deg,
                                     s.median_abs_phase_deg, s.n_flagged, s.n_invalid_df,
                                     verdict[name] if band == "all" else ""))
        return Table("summary", "Measured minus predicted, per curve and band",
                     ("curve", "response", "band [Hz]", "points", "used", "worst |dB|",
                      "median |dB|", "worst |deg|", "median |deg|", "flagged", "DF invalid",
                      "verdict"), tuple(rows),
                     f"Verdict: agrees when the worst differences are within "
                     f"{self.tolerance_db:g} dB and {self.tolerance_deg:g} deg over the used "
                     f"points (settled, unflagged, predicted). DF invalid: THD of the "
                     f"nonlinearity's input above {self.thd_max:g}.")

    def flagged_table(self) -> Table:
        """The flagged points of every curve: which flag, how many, where."""
        rows = []
        for c in self.curves:
            ds = c.measured
            f = np.asarray(ds.frequency_hz, float)
            kinds = {}
            settled = ds.diagnostics.get("settled")
            if settled is not None:
                kinds["unsettled"] = ~np.asarray(settled, bool)
            for k, v in ds.diagnostics.items():
                if k != "settled" and np.asarray(v).dtype == bool:
                    kinds[k] = np.asarray(v, bool)
            if c.comparison is not None:
                kinds["DF invalid"] = ~c.comparison.df.valid
            for k, mask in kinds.items():
                if mask.any():
                    rows.append((c.label, k, int(mask.sum()), _hz_list(f[mask])))
        return Table("flagged", "Flagged points", ("curve", "flag", "points", "frequencies [Hz]"),
                     tuple(rows), "unsettled: the steady-state check failed; track_loss, "
                     "saturated: instrument events during the point; DF invalid: the "
                     "describing function's premise (a sinusoidal input) fails there.")

    def provenance_table(self) -> Table:
        rows = []
        for c in self.curves:
            for ds in (c.measured, c.predicted, *(o.dataset for o in c.others)):
                if ds is None:
                    continue
                m = ds.metadata
                rows.append((ds.name, str(m.get("kind", "")), ds.status,
                             str(m.get("started_utc", m.get("created_utc", ""))),
                             str(m.get("finished_utc", "")), str(m.get("software_version", "")),
                             str(m.get("host", "")), c.source))
        return Table("provenance", "Provenance of every sweep",
                     ("sweep", "kind", "status", "started (UTC)", "finished (UTC)",
                      "software", "host", "file"), tuple(rows))


def _hz_list(f, limit: int = 12) -> str:
    text = ", ".join(f"{x:.4g}" for x in f[:limit])
    return text + (f", ... ({f.size - limit} more)" if f.size > limit else "")


# -- building -------------------------------------------------------------------------------


def _nonlinearity(ds):
    """The instrument's closed-form nonlinearity, from the sweep's stored config."""
    cfg = ds.metadata.get("config")
    if not isinstance(cfg, Mapping) or "instrument" not in cfg:
        return None
    try:
        from sinelab.instruments import open_instrument
        from sinelab.instruments.base import require_loop

        with open_instrument(dict(cfg["instrument"])) as inst:
            loop, _ = require_loop(inst)
    except (ConfigError, OSError, KeyError, TypeError):
        return None
    return None if loop.nonlinearity is None else loop.nonlinearity.nonlinearity


def _margins(ds) -> Margins | None:
    if ds is None or "OL" not in ds.responses:
        return None
    try:
        return dataset_margins(ds, "OL")
    except ConfigError:
        return None   # no 0 dB crossing in the measured range


def _label(ds) -> str:
    v = ds.metadata.get("variant")
    if not v:
        return ds.name + _level_label(ds)
    direction = ds.metadata.get("direction", "")
    label = f"{v}-{direction}" if ds.name.endswith(("-up", "-down")) and direction else str(v)
    return label + _level_label(ds)


def _level_label(ds) -> str:
    """`` (|e| = 40 nm)`` for a levelled sweep (``[excitation.level]`` in its config: source
    auto level), else ``""``."""
    try:
        level = json.loads(ds.metadata.get("config_json") or "{}")["excitation"]["level"]
        channel, target = str(level["channel"]), float(level["target"])
    except (KeyError, TypeError, ValueError):
        return ""
    unit = ds.channels[channel].unit if channel in ds.channels else ""
    factor, unit = si_scale(unit, target)
    return f" (|{channel}| = {target * factor:.3g} {unit})".replace(" )", ")")


def _config(ds) -> Mapping[str, Any]:
    cfg = ds.metadata.get("config")
    if isinstance(cfg, Mapping):
        return cfg
    try:
        cfg = json.loads(ds.metadata.get("config_json") or "{}")
    except (TypeError, ValueError):
        return {}
    return cfg if isinstance(cfg, Mapping) else {}


#: tables of a sweep config whose scalar values name a curve when they vary
_LABEL_TABLES = ("excitation", "instrument")
#: keys that never name a curve (the sweep's own name, free text, the signal routing)
_UNLABELLED = {"name", "description", "excitation.channel", "instrument.kind"}


def _flat_parameters(ds) -> dict[str, Any]:
    """``{"excitation.amplitude": 0.003, "instrument.alpha": 10.0, ...}``: the scalar
    values of the sweep config's excitation and instrument tables."""
    cfg = _config(ds)
    out: dict[str, Any] = {}
    for table in _LABEL_TABLES:
        values = cfg.get(table)
        if not isinstance(values, Mapping):
            continue
        for k, v in values.items():
            key = f"{table}.{k}"
            if key not in _UNLABELLED and isinstance(v, (bool, int, float, str)):
                out[key] = v
    return out


def _parameter_units(ds) -> dict[str, str]:
    """Units of the sweep's parameters: the excitation amplitude's is its channel's; an
    instrument's parameters' from its parameter file where it has one (the simulated CD
    drive's)."""
    cfg = _config(ds)
    exc = cfg.get("excitation") if isinstance(cfg.get("excitation"), Mapping) else {}
    channel = str(exc.get("channel", ds.metadata.get("excitation_channel", "")))
    units = {"excitation.amplitude": ds.channels[channel].unit if channel in ds.channels
             else ""}
    inst = cfg.get("instrument") if isinstance(cfg.get("instrument"), Mapping) else {}
    if inst.get("kind") == "sim:cd-drive":
        try:
            from sinelab.instruments.cddrive import load_parameters

            params = load_parameters(inst.get("parameters"))
        except (ConfigError, OSError, TypeError, ValueError):
            params = {}
        units.update({f"instrument.{k}": str(v.get("unit", "")) for k, v in params.items()})
    return units


def _parameter_text(key: str, value, unit: str) -> str:
    from sinelab.identify.report._drawing import greek, quantity

    text = quantity(value, unit if unit not in ("1", "-") else "")
    if key == "excitation.amplitude":
        return text
    return f"{greek(key.split('.')[-1])} = {text}"


def curve_labels(datasets: Sequence) -> list[str]:
    """A legend label per sweep from the parameters that vary between them, with their
    units: ``["1 mN, α = 0", "3 mN, α = 0", ...]`` for a campaign over the excitation
    amplitude and the instrument's ``alpha`` (the excitation amplitude first, then the
    instrument's parameters in their config's order). A sweep measured up and down adds
    its direction, a levelled sweep its level. Where no parameter varies (one sweep, or
    sweeps without a stored config), or two sweeps would get the same label, the sweep's
    own label (its campaign variant or name; its name where those repeat too) is used."""
    datasets = list(datasets)
    params = [_flat_parameters(ds) for ds in datasets]
    keys = list(dict.fromkeys(k for p in params for k in p))
    missing = object()
    varied = [k for k in keys if len({repr(p.get(k, missing)) for p in params}) > 1]
    varied.sort(key=lambda k: (k != "excitation.amplitude", not k.startswith("excitation."),
                               keys.index(k)))
    labels = []
    for ds, p in zip(datasets, params):
        if not varied or not p:
            labels.append(_label(ds))
            continue
        units = _parameter_units(ds)
        text = ", ".join(_parameter_text(k, p[k], units.get(k, "")) for k in varied if k in p)
        direction = ds.metadata.get("direction", "")
        if ds.name.endswith(("-up", "-down")) and direction:
            text += f" ({direction})"
        labels.append(text + _level_label(ds))
    for fallback in (_label, lambda ds: ds.name):
        dup = {x for x in labels if labels.count(x) > 1}
        labels = [fallback(ds) if x in dup else x for ds, x in zip(datasets, labels)]
    return labels


def _curve(ds, predicted, source: str, *, thd_max: float, bands_hz, others=()) -> Curve:
    comparison = None
    if predicted is not None:
        comparison = compare(ds, predicted, bands_hz=bands_hz, thd_max=thd_max)
    others = tuple(OtherPrediction(kind, o, compare(ds, o, bands_hz=bands_hz, thd_max=thd_max))
                   for kind, o in others)
    mdf = None
    if "phi_in" in ds.channels and "phi_out" in ds.channels:
        mdf = measured_df(ds, thd_max=thd_max)
    return Curve(label=_label(ds), measured=ds, predicted=predicted, comparison=comparison,
                 margins_measured=_margins(ds), margins_predicted=_margins(predicted),
                 measured_df=mdf, nonlinearity=_nonlinearity(ds), source=source,
                 others=others)


def _linear_limits(curves: Sequence[Curve]) -> LinearLimits | None:
    """The low-gain (alpha = 0) and high-gain (delta = 0) limits of a dead-zone loop, when
    both were measured with PS and C at the same frequencies."""
    from sinelab.instruments.models import DeadZone

    def ok(c):
        return (isinstance(c.nonlinearity, DeadZone) and {"PS", "C"} <= set(c.measured.responses))

    low = next((c for c in curves if ok(c) and c.nonlinearity.alpha == 0.0), None)
    high = next((c for c in curves if ok(c) and c.nonlinearity.delta == 0.0
                 and c.nonlinearity.alpha > 0.0), None)
    if low is None or high is None:
        return None
    fl, fh = low.measured.frequency_hz, high.measured.frequency_hz
    if fl.shape != fh.shape or not np.allclose(fl, fh, rtol=1e-12):
        return None
    alpha = float(high.nonlinearity.alpha)
    g = g_from_linear_limits(low.measured.response("PS").value, low.measured.response("C").value,
                             high.measured.response("C").value, alpha)
    gp = cp = None
    if low.predicted is not None and high.predicted is not None:
        gp = g_from_linear_limits(low.predicted.response("PS").value,
                                  low.predicted.response("C").value,
                                  high.predicted.response("C").value, alpha)
        cp = circle_criterion(low.predicted.frequency_hz, gp)
    return LinearLimits(low=low, high=high, alpha=alpha, frequency_hz=np.asarray(fl, float),
                        g_measured=g, circle_measured=circle_criterion(fl, g), g_predicted=gp,
                        circle_predicted=cp)


def _campaign_info(f, source: str) -> dict[str, Any] | None:
    if "campaign" not in f:
        return None
    from sinelab.data.attributes import attr_value

    info = {k: attr_value(v) for k, v in f["campaign"].attrs.items()}
    info["file"] = source
    return info


def build_report(paths: str | Path | Sequence[str | Path], *, title: str | None = None,
                 thd_max: float = DF_THD_MAX, bands_hz=None,
                 tolerance_db: float = TOLERANCE_DB,
                 tolerance_deg: float = TOLERANCE_DEG) -> Report:
    """Read the files and compute the report's content (see the module docstring).

    Parameters
    ----------
    paths : path or sequence of paths
        sinelab HDF5 files: campaigns, sweeps and predictions, dropout studies, simulations.
    title : str, optional
        Default: the campaign's name, else the first file's name.
    thd_max : float
        Describing-function validity limit (THD of the nonlinearity's input).
    bands_hz : sequence of float, optional
        Band edges of the summaries (default decades).
    tolerance_db, tolerance_deg : float
        Verdict tolerances (worst magnitude and phase differences).

    Raises
    ------
    StoreError
        A file that is missing, not a sinelab file, or holds nothing to report.
    ConfigError
        Bad tolerances.
    """
    from sinelab.data.dropout_store import dropout_names, read_dropout
    from sinelab.data.store import Store, software_version, utc_now
    from sinelab.data.timeseries import read_simulation, simulation_names

    for name, v in (("tolerance_db", tolerance_db), ("tolerance_deg", tolerance_deg)):
        if not (isinstance(v, (int, float)) and not isinstance(v, bool) and v > 0
                and np.isfinite(v)):
            raise ConfigError(f"{name} = {v!r}: must be a number > 0")
    paths = [paths] if isinstance(paths, (str, Path)) else list(paths)
    if not paths:
        raise ConfigError("report: give at least one input file")
    sweeps: dict[str, tuple[Any, str]] = {}
    dropouts, sims, camps = [], [], []
    for p in paths:
        p = Path(p)
        if not p.is_file():
            raise StoreError(f"{p}: no such file")
        with Store(p, "r") as s:
            for ds in s.read_all():
                if ds.name in sweeps:
                    raise StoreError(f"{p}: sweep {ds.name!r} is also in {sweeps[ds.name][1]}; "
                                     "sweep names must be unique across the inputs")
                # in frequency order (an auto-resolution sweep is stored as measured)
                sweeps[ds.name] = (ds.by_frequency(), str(p))
            names_d = dropout_names(s.file)
            names_s = simulation_names(s.file)
            info = _campaign_info(s.file, str(p))
        dropouts += [read_dropout(p, n) for n in names_d]
        sims += [read_simulation(p, n) for n in names_s]
        if info is not None:
            camps.append(info)
    curves = []
    for name, (ds, src) in sweeps.items():
        if ds.metadata.get("kind") == "prediction":
            continue
        pred = sweeps.get(name + PREDICTION_SUFFIX, (None, ""))[0]
        others = [(kind, sweeps[name + sfx][0]) for sfx, kind in OTHER_SUFFIXES.items()
                  if name + sfx in sweeps]
        curves.append(_curve(ds, pred, src, thd_max=thd_max, bands_hz=bands_hz, others=others))
    curves = [replace(c, legend=text)
              for c, text in zip(curves, curve_labels([c.measured for c in curves]))]
    if not curves and not dropouts and not sims:
        raise StoreError(f"{', '.join(map(str, paths))}: no measured sweeps, dropout studies "
                         "or simulations to report")
    responses = tuple(dict.fromkeys(r for c in curves for r in c.measured.responses))
    if title is None:
        title = camps[0].get("name") if camps else Path(paths[0]).stem
    return Report(title=str(title), sources=tuple(map(str, paths)), curves=tuple(curves),
                  responses=responses, limits=_linear_limits(curves), dropout=tuple(dropouts),
                  simulations=tuple(sims), campaigns=tuple(camps), tolerance_db=tolerance_db,
                  tolerance_deg=tolerance_deg, thd_max=thd_max, created_utc=utc_now(),
                  software_version=software_version())


def config_text(ds) -> str:
    """The sweep's config as stored (TOML if there, else JSON)."""
    m = ds.metadata
    if m.get("config_toml"):
        return str(m["config_toml"])
    cfg = m.get("config")
    return json.dumps(cfg, indent=1, default=str) if cfg is not None else ""
