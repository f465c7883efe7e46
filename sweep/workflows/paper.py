"""The report of ``sweep reproduce heertjes2006``: the paper's figures and tables from a
:class:`~sinelab.sweep.workflows.reproduce.Reproduction`, each with a short text on what it shows
and how it compares with what the paper reports (the targets of the design note
``cd-drive-model.md``).

:func:`heertjes2006_report` builds the ordinary :class:`~sinelab.identify.report.build.Report` of
the three files the reproduction wrote and adds to it: a text per figure (keyed by figure
id), the table of reproduced quantities against the paper's, the paper's Table I from the
model, the describing-function response of Fig. 9 drawn over the simulated 40 Hz
records, and the envelopes of the dominant closed-loop poles drawn over the black-dot
records of Fig. 16 (:func:`sinelab.identify.report.recovery.envelope_traces`; the whole
figure, :func:`sinelab.identify.report.recovery.recovery_figure`, from
``rep.black_dot``).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from sinelab.identify.report.build import Report, Table, build_report

TITLE = "Heertjes et al. (2006), reproduced on the simulated CD drive"


def _n(rep, key: str) -> float:
    return float(rep.number(key).reproduced)


def _worst(report: Report, label: str, response: str, below_hz: float | None = None):
    """Worst |dB| and |deg| of a curve's response (over the used points, optionally only
    below ``below_hz``); NaN when absent."""
    c = next((c for c in report.curves if c.label == label and c.comparison is not None), None)
    if c is None or response not in c.comparison.responses:
        return float("nan"), float("nan")
    rc = c.comparison.responses[response]
    use = rc.used.copy()
    if below_hz is not None:
        use &= c.comparison.frequency_hz < below_hz
    if not use.any():
        return float("nan"), float("nan")
    return float(np.max(np.abs(rc.mag_db_diff[use]))), float(np.max(np.abs(rc.phase_deg_diff[use])))


def _texts(rep, report: Report) -> dict[str, str]:
    pm_lo, pm_hi = _n(rep, "phase-margin-low-measured"), _n(rep, "phase-margin-high-measured")
    bw_lo, bw_hi = _n(rep, "bandwidth-low-measured"), _n(rep, "bandwidth-high-measured")
    gm_lo, gm_hi = _n(rep, "gain-margin-low-measured"), _n(rep, "gain-margin-high-measured")
    effort = _n(rep, "extra-effort-measured")
    drop_m = _n(rep, "dropout-improvement-50hz-measured")
    drop_p = _n(rep, "dropout-improvement-50hz-predicted")
    low11 = _n(rep, "dropout-expected-lowfreq-predicted")
    mrg, amax = _n(rep, "circle-min-re-g-measured"), _n(rep, "circle-alpha-max-measured")
    ps3 = _worst(report, "nominal-3mN", "PS", 100.0)
    ps9 = _worst(report, "nominal-9mN", "PS", 100.0)
    ps1 = _worst(report, "nominal-1mN", "PS", 100.0)
    lin = max(_worst(report, "linear-low-3mN", "PS")[0], _worst(report, "linear-high-3mN", "PS")[0])
    agree = sum(t.agrees for t in rep.numbers)
    t = {
        "overview": (
            f"The paper's measurement set (its Figs. 6, 7, 9-16 and Table I) on the simulated "
            f"drive: the campaign of data/campaigns/heertjes2006.toml (the two linear limits, "
            f"the nominal drive at 1, 3 and 9 mN, dead zones of 10, 50 and 100 nm), each sweep "
            f"with its describing-function prediction; the dropout study of "
            f"data/examples/cd-dropout.toml; time series under a 40 Hz force and a black dot. "
            f"{agree} of the {len(rep.numbers)} reproduced quantities agree with the paper's "
            f"within the stated tolerances (table below). Here the simulator stands in for the "
            f"measured drive, so 'measured' means a stepped-sine sweep of the simulated loop; "
            f"'predicted' the describing-function prediction on the simulator's exact discrete "
            f"model; 'model' the continuous model of the paper's equations."),
        "bode-C": (
            f"Paper Fig. 10: the controller C = o/e. At low frequency the high-gain limit "
            f"(alpha = 10) asks {effort:.1f} dB more control effort than the low-gain limit at "
            f"10 Hz; the paper reports about 21 dB = 20 log10(1 + alpha) = 20.8 dB, the value at "
            f"0 Hz (C_add's 200 rad/s corner already takes 0.4 dB at 10 Hz). The nonlinear "
            f"drive's C moves between the two limits with the excitation level, as in the paper."),
        "bode-OL": (
            f"Paper Fig. 11: the open loop OL = -o/u. The bandwidth (gain crossover) is "
            f"{bw_lo:.0f} Hz for alpha = 0 and {bw_hi:.0f} Hz for alpha = 10 (paper: about "
            f"1.4 kHz for both); the nonlinearity changes the loop below a few hundred Hz and "
            f"leaves the crossover region alone."),
        "bode-PS": (
            f"Paper Fig. 12: the process sensitivity PS = e/i at alpha = 10. The linear limits "
            f"agree with their predictions to {lin:.2g} dB (the prediction is exact there); the "
            f"describing function predicts the nonlinear drive below 100 Hz within "
            f"{ps1[0]:.2f} dB / {ps1[1]:.1f} deg at 1 mN, {ps3[0]:.2f} dB / {ps3[1]:.1f} deg at "
            f"3 mN and {ps9[0]:.2f} dB / {ps9[1]:.1f} deg at 9 mN, where the radial error carries "
            f"10-20 % harmonics: the paper's 'good correspondence' in amplitude, with the "
            f"phase gap of the single-harmonic approximation."),
        "bode-S": "The sensitivity S = u/i, for completeness (not in the paper).",
        "nyquist-OL": (
            f"Paper Fig. 15: the open loop near -1. From the low-gain to the high-gain limit "
            f"the phase margin falls from {pm_lo:.1f} to {pm_hi:.1f} deg (paper: 35 -> 23 deg) "
            f"while the gain margin stays {gm_lo:.1f} -> {gm_hi:.1f} dB (paper: largely "
            f"unaffected); the nonlinear drive's curves lie between the limits, nearer the "
            f"high-gain one at higher excitation."),
        "circle": (
            f"Paper Fig. 6: the circle criterion. G, computed from the measured linear limits, "
            f"stays right of the line through -1/alpha = -0.1: min Re G = {mrg:.4f}, so "
            f"absolute stability is guaranteed for every alpha < {amax:.1f} (the design note's "
            f"model: -0.0345, alpha < 29); the paper: holds for alpha = 10."),
        "dropout-cd-dropout": (
            f"Paper Figs. 13-14: dropout levels. The time-domain search (solid) and the "
            f"describing-function prediction (dashed) agree; near 50 Hz the nominal drive keeps "
            f"track up to {drop_m:.2f}x the force of the low-gain drive (predicted "
            f"{drop_p:.2f}x; paper: up to 6x there, limited by output saturation, lower "
            f"panel), and the improvement expected without saturation at 12.5 Hz is "
            f"{low11:.1f}x (paper: 11x = 1 + alpha)."),
        "df": ("The describing function measured from phi_in and phi_out at every point against "
               "the closed form of eq. (10): it holds where the dead zone's input is close to a "
               "sine (filled points) and departs where the THD is large (hollow)."),
        "df-validity": ("The per-point validity indicator: THD of the dead zone's input. Above "
                        "the limit the single-harmonic premise fails, and differences between "
                        "measured and predicted responses there are method error."),
    }
    for name in rep.records:
        if name.startswith("40hz-"):
            z = rep.df_40hz_phasor_m.get(name)
            amp = f" (DF amplitude of e: {abs(z) * 1e9:.1f} nm)" if z is not None else ""
            t[f"time-{name}"] = (
                f"Paper Figs. 7 and 9: the drive under a 40 Hz force at {name[5:]}; the dashed "
                f"line on e is the describing-function response{amp}. The simulated error is "
                f"flattened where the dead zone passes it, which the single sinusoid of the "
                f"describing function cannot follow; its fundamental agrees.")
        elif name.startswith("black-dot"):
            t[f"time-{name}"] = _black_dot_text(rep, name)
    return t


def _black_dot_text(rep, name: str) -> str:
    from sinelab.identify.report.recovery import pole_text
    from sinelab.sweep.workflows.targets import PAPER_DOMINANT_POLES

    study = rep.black_dot
    head = ("Paper Fig. 16: a black dot (e reads 0 for 0.6 ms) on the drive at rest, with a "
            "constant force on the lens while it lasts. The blind controller's input is 0, so "
            "its output stays 0 whatever alpha and delta: every setting finds the lens at the "
            "same place and speed when the dot ends")
    if study is None:
        return head + "."
    lo, hi, nl = study.low, study.high, study.nonlinear
    k = int(np.searchsorted(nl.time_s, nl.dot_end_s - 1e-12))
    after = nl.time_s >= nl.dot_end_s
    head += (f" (e = {nl.e[k] * 1e9:.0f} nm), and its recovery is the step-like response of "
             f"its own loop from that state. ")
    if name in (lo.name, hi.name):
        r = lo if name == lo.name else hi
        paper = PAPER_DOMINANT_POLES.get(r.alpha if r is hi else 0.0)
        ptext = f"; the paper: {pole_text(paper, 2)}" if paper is not None else ""
        more = ("" if r is lo else
                " In the first millisecond a faster pair (the low-gain limit's dominant pair, "
                "moved by the extra gain) and fast real modes add to it, so the envelope "
                "bounds the ringing only from about 1 ms on.")
        return head + (
            f"{r.label}: the dashed lines are the envelope of its dominant closed-loop poles "
            f"{pole_text(r.model_pole)} (the simulator's discrete model{ptext}), around the "
            f"slow real modes the oscillation rides on. Fitted to the simulated error (matrix "
            f"pencil, from 3 samples to 4 ms after the dot): sigma = {r.mode.sigma:.4g} 1/s, "
            f"omega_d = {r.mode.omega_d:.4g} rad/s, damping ratio {r.mode.damping:.2f}.{more}")
    if not np.isfinite(study.transition_s):
        return head + f"{nl.label}: no transition from high- to low-gain-like dynamics found."
    frac = study.transition_level_m / nl.delta
    return head + (
        f"{nl.label}: right after the dot (|e| up to {np.max(np.abs(nl.e[after])) * 1e9:.0f} "
        f"nm, far above delta) it follows the high-gain limit (the dashed envelope is the "
        f"high-gain limit's): started from its state, the high-gain limit reproduces its "
        f"next {study.likeness.horizon_s * 1e3:g} ms far better than the low-gain limit "
        f"(likeness {study.start_likeness:.2f}, 1 = high-gain). At "
        f"{(study.transition_s - nl.dot_end_s) * 1e3:.2f} ms after the dot, with |e| = "
        f"{study.transition_level_m * 1e9:.1f} nm = {frac:.2f} delta, its local dynamics turn "
        f"low-gain-like for good (the dead zone's gain alpha (1 - delta/|e|) is half of alpha "
        f"at 2 delta): the paper's 'transition toward the low-gain limit response as soon as "
        f"the radial error signal becomes small enough'. What remains is driven by the "
        f"additional controller's state, charged while |e| > delta and no longer fed inside "
        f"the dead zone: a residual error of a few nm that decays slowly (through that "
        f"controller's lag and the low-gain loop's slow real modes), without ringing.")


def _targets_table(rep) -> Table:
    rows = tuple((t.figure, t.quantity, t.source, t.paper, t.reproduced, t.unit,
                  "yes" if t.agrees else "no", t.tolerance) for t in rep.numbers)
    return Table("targets", "The paper's results, reproduced",
                 ("paper figure", "quantity", "source", "paper", "reproduced", "unit",
                  "agrees", "tolerance"), rows,
                 "measured: a stepped-sine sweep or time-domain search of the simulated drive; "
                 "predicted: describing-function prediction on the simulator's discrete model; "
                 "model: the paper's continuous model.")


def _table_i(rep) -> Table:
    rows = tuple((r.alpha, r.crossover_hz, r.phase_margin_deg, r.paper_phase_margin_deg,
                  r.reconstruction_phase_margin_deg, r.gain_margin_db, r.modulus_margin)
                 for r in rep.table_i)
    return Table("table-i", "Paper Table I: margins of the high-gain limit for each alpha "
                 "(continuous model)", ("alpha", "crossover [Hz]", "phase margin [deg]",
                                        "paper PM [deg]", "design note PM [deg]",
                                        "gain margin [dB]", "modulus margin [1]"), rows,
                 "The paper's values for alpha = 1, 2, 5, 20 were lost in its text extraction; "
                 "the design note gives those of the reconstructed model.")


def heertjes2006_report(rep, **options) -> Report:
    """The report of a reproduction (``options`` go to :func:`build_report`)."""
    files = [rep.files[k] for k in ("campaign", "dropout", "timeseries")]
    report = build_report(files, title=TITLE, **options)
    overlays = {name: (("describing function", "e", t, e),)
                for name, (t, e) in rep.df_40hz.items()}
    if rep.black_dot is not None:
        from sinelab.identify.report.recovery import envelope_traces

        overlays.update(envelope_traces(rep.black_dot))
    return replace(report, texts=_texts(rep, report),
                   tables=(_targets_table(rep), _table_i(rep)), overlays=overlays)
