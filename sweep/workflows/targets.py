"""The quantities Heertjes et al. (2006) report, read back from reproduced files.

Used by :mod:`sinelab.sweep.workflows.reproduce`: every :class:`Target` row compares one number
the paper gives (or one property it states, such as "roughly unchanged") with the value
computed from the files just written, with the agreement rule stated in the row:

* bandwidth within ±50 Hz of 1.4 kHz (the paper gives two digits); phase margins within
  ±1° of 35° and 23° (whole degrees); gain margins "roughly unchanged": the two linear
  limits' gain margins within 1 dB of each other;
* extra low-frequency control effort within ±0.5 dB of 20 log10(1 + α);
* dropout improvements within 10 % of the paper's 6× and 11× (read from a figure);
* circle criterion: it must hold for α = 10 (min Re G > -1/10);
* Fig. 16 (:func:`black_dot_targets`): the dominant closed-loop poles of both linear limits
  (the simulator's discrete model) within 5 % of the paper's; the decay rate and damped
  frequency fitted to each simulated recovery within 5 % of the model's poles; the
  nonlinear drive high-gain-like right after the dot (likeness >= 0.8), its transition to
  low-gain-like dynamics at an error between delta and 3 delta, and low-gain-like after it
  (mean likeness <= 0.2).

:func:`model_targets` also gives Table I from the continuous model, and
:func:`df_error_phasor` the describing-function radial error of Fig. 9.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from sinelab.data.errors import ConfigError

__all__ = ["PAPER_DOMINANT_POLES", "TABLE_I_ALPHAS", "TableIRow", "Target",
           "black_dot_targets", "campaign_targets", "df_error_phasor", "dropout_targets",
           "model_targets"]

NOMINAL = "examples/cd-nominal-3mN.toml"
LOW, HIGH = "linear-low-3mN", "linear-high-3mN"
TABLE_I_ALPHAS = (0.0, 1.0, 2.0, 5.0, 10.0, 20.0)
#: the paper's phase margins (text of Sec. III; Table I's own values were lost), deg
PAPER_PHASE_MARGIN_DEG = {0.0: 35.0, 10.0: 23.0}
#: the reconstruction's values (design note cd-drive-model.md, continuous model)
RECONSTRUCTION_PHASE_MARGIN_DEG = {0.0: 34.8, 1.0: 33.7, 2.0: 32.5, 5.0: 29.0, 10.0: 22.9,
                                   20.0: 11.1}
RECONSTRUCTION_GAIN_MARGIN_DB = {0.0: 7.2, 10.0: 7.0}
#: the paper's dominant closed-loop poles (Sec. IV, Fig. 16; exponents read from context),
#: rad/s, by alpha of the linear limit
PAPER_DOMINANT_POLES = {0.0: complex(-7.7e3, 1.1e4), 10.0: complex(-1.4e3, 4.0e3)}
#: Fig. 16 agreement: poles and fitted rates within this fraction
POLE_REL_TOL = 0.05
SOURCES = ("measured", "predicted", "model")


@dataclass(frozen=True)
class Target:
    """One quantity the paper reports, and its reproduction.

    Attributes
    ----------
    key : str
        Stable identifier, e.g. ``"phase-margin-high-measured"``.
    quantity : str
        What it is, in words.
    paper : str
        The paper's value as text (``"≈ 1.4 kHz"``).
    paper_value : float
        The paper's value as a number (NaN where it gives none).
    reproduced : float
        The value computed from the files, in ``unit``.
    unit : str
    source : {"measured", "predicted", "model"}
        Simulated measurement (sweep or time-domain search), describing-function
        prediction, or the continuous model (Table I, circle criterion).
    figure : str
        Where the paper shows it ("Fig. 11", "Table I").
    agrees : bool
        Whether ``reproduced`` is within ``tolerance`` of the paper.
    tolerance : str
        The agreement rule of this row.
    """

    key: str
    quantity: str
    paper: str
    paper_value: float
    reproduced: float
    unit: str
    source: str
    figure: str
    agrees: bool
    tolerance: str

    def __post_init__(self) -> None:
        if self.source not in SOURCES:
            raise ConfigError(f"source = {self.source!r}: must be one of "
                              + ", ".join(repr(s) for s in SOURCES))
        object.__setattr__(self, "paper_value", float(self.paper_value))
        object.__setattr__(self, "reproduced", float(self.reproduced))
        object.__setattr__(self, "agrees", bool(self.agrees))


@dataclass(frozen=True)
class TableIRow:
    """One row of the paper's Table I: margins of the linear high-gain limit with gain
    ``alpha`` (continuous model), and the values to compare them with.

    Attributes
    ----------
    alpha : float
    crossover_hz, phase_margin_deg, gain_margin_db, modulus_margin : float
        As computed (:func:`sinelab.sweep.workflows.predictions.margins_table`).
    paper_phase_margin_deg : float
        The paper's (35 and 23 deg for alpha = 0 and 10; NaN: lost in the extraction).
    reconstruction_phase_margin_deg, reconstruction_gain_margin_db : float
        The design note's values for the reconstructed model (NaN where it gives none).
    """

    alpha: float
    crossover_hz: float
    phase_margin_deg: float
    gain_margin_db: float
    modulus_margin: float
    paper_phase_margin_deg: float
    reconstruction_phase_margin_deg: float
    reconstruction_gain_margin_db: float


def df_error_phasor(instrument: Mapping[str, Any], amplitude_n: float, frequency_hz: float,
                    *, model: str = "discrete") -> complex:
    """Describing-function phasor of the radial error under ``i = î sin(2 pi f t)``.

    Parameters
    ----------
    instrument : mapping
        A ``sim:cd-drive`` ``[instrument]`` table (any loop driven at ``i`` with a
        nonlinearity and a signal ``e`` will do).
    amplitude_n : float
        Force amplitude î, N.
    frequency_hz : float
    model : {"discrete", "continuous"}
        The simulator's exact blocks (default) or the continuous transfer functions.

    Returns
    -------
    complex
        ``Z`` (m) with ``e(t) = Im(Z exp(j 2 pi f t))``, the phase relative to the
        excitation's sine, as :mod:`sinelab.sweep.simulate` builds it (``t = 0`` at the
        first recorded sample). Where the amplitude balance has several solutions the
        smallest is taken (the drive starts from rest).
    """
    from sinelab.instruments import open_instrument

    from sinelab.identify.df.describing import follow_branch, linearise, solve
    from sinelab.instruments.base import require_loop

    with open_instrument(dict(instrument)) as inst:
        loop, program = require_loop(inst)
        lin = linearise(loop, program, [float(frequency_hz)], excitation="i", model=model)
        sol = solve(lin, loop.nonlinearity.nonlinearity, [float(amplitude_n)])
    gain = sol.gain[:, 0, follow_branch(sol)]          # (1, 1)
    return complex(lin.signal_phasors(gain)[0, 0, lin.index("e")] * amplitude_n)


def _within(value, ref, *, abs_tol=None, rel_tol=None) -> bool:
    if not (math.isfinite(value) and math.isfinite(ref)):
        return False
    tol = abs_tol if abs_tol is not None else rel_tol * abs(ref)
    return abs(value - ref) <= tol


def _margin_rows(source: str, lo, hi) -> list[Target]:
    """Bandwidth, phase and gain margins of both linear limits (Margins ``lo``, ``hi``)."""
    rows = []
    gm_same = _within(hi.gain_margin_db, lo.gain_margin_db, abs_tol=1.0)
    for tag, m, alpha, pm in (("low", lo, 0, 35.0), ("high", hi, 10, 23.0)):
        limit = f"{'low' if tag == 'low' else 'high'}-gain limit (alpha = {alpha})"
        rows += [
            Target(f"bandwidth-{tag}-{source}", f"open-loop bandwidth (gain crossover), "
                   f"{limit}", "≈ 1.4 kHz", 1400.0, m.crossover_hz, "Hz", source, "Fig. 11",
                   _within(m.crossover_hz, 1400.0, abs_tol=50.0),
                   "±50 Hz (the paper gives 1.4 kHz to two digits)"),
            Target(f"phase-margin-{tag}-{source}", f"phase margin, {limit}", f"{pm:g}°", pm,
                   m.phase_margin_deg, "deg", source, "Fig. 11, Table I",
                   _within(m.phase_margin_deg, pm, abs_tol=1.0),
                   "±1° (the paper gives whole degrees)"),
            Target(f"gain-margin-{tag}-{source}", f"gain margin, {limit}",
                   "roughly unchanged (α = 0 → 10)", math.nan, m.gain_margin_db, "dB", source,
                   "Table I, Fig. 15", gm_same,
                   "the paper gives no number: agrees when the two limits' gain margins "
                   "differ by <= 1 dB"),
        ]
    return rows


def _effort_row(source: str, f_hz: float, ratio: complex, alpha: float) -> Target:
    ref = 20 * math.log10(1 + alpha)
    value = 20 * math.log10(abs(ratio))
    return Target(f"extra-effort-{source}", "extra low-frequency control effort of the "
                  f"high-gain limit, 20 log10|C(alpha={alpha:g}) / C(alpha=0)| at "
                  f"{f_hz:.3g} Hz", "≈ 21 dB = 20 log10(1 + α)", ref, value, "dB", source,
                  "Fig. 10", _within(value, ref, abs_tol=0.5), "±0.5 dB of 20 log10(1 + α)")


def campaign_targets(path: Path, alpha: float) -> list[Target]:
    """Rows from the campaign file: margins, bandwidth and control effort of both linear
    limits (measured and predicted), the circle criterion from the measured limits."""
    from sinelab.data.store import read_sweep

    from sinelab.identify.stability import dataset_margins, measured_circle_criterion

    rows = []
    for source, suffix in (("measured", ""), ("predicted", "-pred")):
        lo, hi = read_sweep(path, LOW + suffix), read_sweep(path, HIGH + suffix)
        rows += _margin_rows(source, dataset_margins(lo), dataset_margins(hi))
        k = int(np.argmin(lo.frequency_hz))
        ratio = hi.response("C").value[k] / lo.response("C").value[k]
        rows.append(_effort_row(source, float(lo.frequency_hz[k]), ratio, alpha))
        if source == "measured":
            circle = measured_circle_criterion(lo, hi, alpha)
    return rows + _circle_rows("measured", circle)


def _circle_rows(source: str, circle) -> list[Target]:
    how = ("from the measured linear limits" if source == "measured"
           else "of the continuous model")
    return [
        Target(f"circle-min-re-g-{source}", f"circle criterion: min Re G {how} (at "
               f"{circle.frequency_hz:.0f} Hz)", "holds for α = 10", math.nan,
               circle.min_re_g, "1", source, "Fig. 6", circle.min_re_g > -0.1,
               "agrees when min Re G > -1/10 (the criterion holds for alpha = 10)"),
        Target(f"circle-alpha-max-{source}", "largest gain limit the circle criterion "
               f"guarantees, {how}", "holds for α = 10", math.nan, circle.alpha_max, "1",
               source, "Fig. 6", circle.holds_for(10.0), "agrees when alpha_max > 10"),
    ]


def dropout_targets(path: Path) -> list[Target]:
    """Rows from the dropout file: improvement ratios near 50 Hz and at low frequency."""
    from sinelab.data.dropout_store import read_dropout

    ds = read_dropout(path)
    f = ds.frequency_hz
    k = int(np.argmin(np.abs(np.log(f / 50.0))))
    rule = "within 10 % of 6 (read from the paper's Fig. 13)"
    rows = []
    for source, measured, of, what in (
            ("measured", True, "nominal", "nominal drive"),
            ("predicted", False, "nominal", "nominal drive"),
            ("predicted", False, "high_gain", "high-gain linear limit")):
        r = float(ds.improvement(measured=measured, of=of)[k])
        key = f"dropout-improvement-50hz{'-linear' if of == 'high_gain' else ''}-{source}"
        rows.append(Target(key, f"dropout improvement over alpha = 0, {what}, at "
                           f"{f[k]:.3g} Hz", "≤ 6× near 50 Hz (saturation)", 6.0, r, "1",
                           source, "Fig. 13", _within(r, 6.0, rel_tol=0.1), rule))
    r = ds.improvement(measured=True)
    j = int(np.nanargmax(r))
    near = 1 / math.sqrt(2) - 1e-9 <= f[j] / 50.0 <= math.sqrt(2) + 1e-9
    rows.append(Target("dropout-improvement-max-measured", "largest measured dropout "
                       f"improvement over alpha = 0 (at {f[j]:.3g} Hz)", "≈ 6× near 50 Hz",
                       6.0, float(r[j]), "1", "measured", "Fig. 13",
                       near and _within(float(r[j]), 6.0, rel_tol=0.1),
                       rule + ", at 50 Hz within a half octave"))
    lin = ds.levels["high_gain"].i_track_predicted / ds.levels["low_gain"].i_track_predicted
    rows.append(Target("dropout-expected-lowfreq-predicted", "improvement of the high-gain "
                       f"limit without saturation, eq. (14) ratio at {f[0]:.3g} Hz",
                       "11× expected at low frequency (1 + α)", 11.0, float(lin[0]), "1",
                       "predicted", "Fig. 13", _within(float(lin[0]), 11.0, rel_tol=0.1),
                       "within 10 % of 11"))
    return rows


def model_targets() -> tuple[tuple[TableIRow, ...], list[Target]]:
    """Table I (continuous model, nominal sweep config) and the model's rows."""
    from sinelab.data import shipped_path
    from sinelab.instruments import open_instrument
    from sinelab.sweep.config import load_config
    from sinelab.sweep.workflows.predictions import margins_table

    cfg = load_config(shipped_path(NOMINAL))
    margins, circle = margins_table(cfg, TABLE_I_ALPHAS, model="continuous")
    table = tuple(TableIRow(a, m.crossover_hz, m.phase_margin_deg, m.gain_margin_db,
                            m.modulus_margin, PAPER_PHASE_MARGIN_DEG.get(a, math.nan),
                            RECONSTRUCTION_PHASE_MARGIN_DEG.get(a, math.nan),
                            RECONSTRUCTION_GAIN_MARGIN_DB.get(a, math.nan))
                  for a, m in zip(TABLE_I_ALPHAS, margins))
    by_alpha = dict(zip(TABLE_I_ALPHAS, margins))
    alpha = float(cfg.instrument["alpha"])
    f_lo = float(np.min(cfg.frequency_hz))
    with open_instrument(cfg.instrument) as inst:
        c_add = complex(inst.model.c_add().freqresp(np.array([f_lo]))[0])
    rows = (_margin_rows("model", by_alpha[0.0], by_alpha[alpha])
            + [_effort_row("model", f_lo, 1 + alpha * c_add, alpha)]
            + _circle_rows("model", circle))
    return table, rows


def _sci(x: float, digits: int = 3) -> str:
    from sinelab.identify.report.recovery import number_text

    return number_text(x, digits)


def black_dot_targets(study) -> list[Target]:
    """Rows of the paper's Fig. 16 from a :class:`~sinelab.identify.recovery.BlackDotStudy`
    (:func:`sinelab.sweep.workflows.blackdot.black_dot_study`)."""
    rows = []
    model = study.settings.get("model", "discrete")
    for tag, resp in (("low", study.low), ("high", study.high)):
        alpha = 0.0 if tag == "low" else resp.alpha
        paper = PAPER_DOMINANT_POLES.get(alpha, complex(math.nan, math.nan))
        limit = (f"{tag}-gain limit (alpha = {alpha:g}"
                 + (", delta = 0)" if tag == "high" else ")"))
        pole, mode = resp.model_pole, resp.mode
        for what, sym, unit, pv, mv, fv in (
                ("decay rate", "σ", "1/s", paper.real, pole.real, mode.sigma),
                ("damped natural frequency", "ω_d", "rad/s", paper.imag, pole.imag,
                 mode.omega_d)):
            short = "sigma" if sym == "σ" else "omega"
            ptext = f"{sym} = {_sci(pv, 2)} {unit}"
            rows.append(Target(
                f"fig16-{short}-{tag}-model", f"{what} {sym} of the dominant closed-loop poles, "
                f"{limit}, {model} model as simulated", ptext, pv, mv, unit, "model",
                "Fig. 16", _within(mv, pv, rel_tol=POLE_REL_TOL),
                "within 5 % (the paper gives two digits; the model's parameters are a fit)"))
            rows.append(Target(
                f"fig16-{short}-{tag}-measured", f"{what} {sym} fitted to the simulated "
                f"recovery from the black dot (matrix pencil), {limit}",
                f"{ptext} (the model's pole: {_sci(mv)})", pv, fv, unit, "measured",
                "Fig. 16", _within(fv, mv, rel_tol=POLE_REL_TOL),
                f"within 5 % of the model's dominant pole ({_sci(mv)} {unit}), which the fit "
                "does not use"))
    nl = study.nonlinear
    delta = nl.delta
    lk = study.likeness
    t_end = nl.dot_end_s
    first = lk.time_s < t_end + lk.horizon_s - 1e-12
    with np.errstate(divide="ignore"):
        frac = np.clip(1 - delta / np.abs(np.interp(lk.time_s[first], nl.time_s, nl.e)), 0, 1)
    rows.append(Target(
        "fig16-start-likeness-measured", "nonlinear drive right after the dot: likeness of its "
        "local dynamics to the high-gain limit's (1: high-gain, 0: low-gain), mean over the "
        f"first {lk.horizon_s * 1e3:g} ms", "tends to the α = 10 response for large errors, "
        "right after the dot", math.nan, study.start_likeness, "1", "measured", "Fig. 16",
        study.start_likeness >= 0.8,
        f"agrees when >= 0.8 (the dead zone's gain fraction 1 - delta/|e| there: "
        f"{float(np.mean(frac)):.2f})"))
    t_tr, level = study.transition_s, study.transition_level_m
    when = (f", at {(t_tr - t_end) * 1e3:.2f} ms after the dot, {level / delta:.2f} delta"
            if math.isfinite(t_tr) else " (none found)")
    rows.append(Target(
        "fig16-transition-level-measured", "error |e| of the nonlinear drive where its local "
        f"dynamics turn from high-gain-like to low-gain-like (likeness falls through 1/2 for "
        f"the last time{when})", f"a transition toward the low-gain limit as soon as the "
        f"error is small enough (delta = {delta * 1e9:g} nm)", math.nan, level * 1e9, "nm",
        "measured", "Fig. 16", math.isfinite(level) and delta <= level <= 3 * delta,
        f"agrees between delta and 3 delta ({delta * 1e9:g}-{3 * delta * 1e9:g} nm): the dead "
        "zone's gain alpha (1 - delta/|e|) is half of alpha at |e| = 2 delta"))
    after = lk.time_s >= t_tr if math.isfinite(t_tr) else np.zeros(len(lk.time_s), bool)
    late = float(np.nanmean(lk.value[after])) if after.any() else math.nan
    rows.append(Target(
        "fig16-late-likeness-measured", "nonlinear drive after the transition: mean likeness "
        "of its local dynamics to the high-gain limit's (to the end of the record)",
        "tends to the low-gain limit response once the error is small", math.nan, late, "1",
        "measured", "Fig. 16", math.isfinite(late) and late <= 0.2, "agrees when <= 0.2"))
    return rows
