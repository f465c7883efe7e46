"""The report's figures, one function each, drawing computed objects into matplotlib axes.

Every function takes what :mod:`sinelab.identify.report.build` computed (curves, linear limits,
dropout studies, time series) and an optional ``ax``/``axes`` (a new figure when omitted),
and returns the axes and the number of curves it drew, so users can build their own
figures. The conventions are those of :mod:`sinelab.identify.report._drawing`: measured
curves solid through their points (markers, hollow where unsettled or in excess scatter,
``x`` where an instrument event fired) with a ±2u band, predicted dashed in the
measurement's colour, one colour per curve (its index among the curves passed, so a
curve keeps its colour from figure to figure), reference lines black or grey, legends
outside the axes. Curves that coincide within a line's width share one colour and one
legend entry that says so. Each line carries a ``gid`` (``measured|LABEL|WHAT``,
``predicted|LABEL|WHAT``), which SVG output keeps as the element id.
:func:`build_figures` makes every figure a report holds, with its title and caption.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from sinelab.identify.report._drawing import (BAND_K, coincident_groups, colours, draw_measured,
                                             flag_masks, frequency_axis, group_masks,
                                             key_handles, merged_label, outside_legend,
                                             phase_axis, si_scale, use_agg)
from sinelab.identify.report.plots import legend_outside_axes, time_series, unwrapped_phase_deg

__all__ = ["BAND_K", "ReportFigure", "bode_comparison", "build_figures", "close_figures",
           "describing_function", "df_validity", "dropout_levels", "nyquist_circle",
           "nyquist_open_loop", "time_series_overlay"]


def _palette(curves: Sequence) -> dict:
    """A colour per curve label, by the curve's index among ``curves``."""
    return {c.label: col for c, col in zip(curves, colours(len(curves)))}


def _new(rows: int, figsize, sharex=True, height_ratios=None):
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(rows, 1, sharex=sharex, squeeze=False, figsize=figsize,
                             layout="constrained",
                             gridspec_kw={"height_ratios": height_ratios} if height_ratios
                             else None)
    return list(axes[:, 0])


def _grid(*axes) -> None:
    for ax in axes:
        ax.grid(True, which="major", alpha=0.35)
        ax.grid(True, which="minor", alpha=0.12)


def _entries(handles: list, labels: list, colour, label: str, *, marker: bool = True,
             ls: str = "-") -> None:
    from matplotlib.lines import Line2D

    handles.append(Line2D([], [], color=colour, ls=ls, lw=1.2, marker="o" if marker else None,
                          ms=2.6))
    labels.append(label)


#: line styles and legend texts of the further predictions
#: (:data:`sinelab.identify.report.build.OTHER_SUFFIXES`)
_OTHER_STYLE = {"fitted": ("-.", "fitted model (dash-dot)"), "hb": (":", "harmonic balance (dotted)")}


def _groups(users: Sequence, responses: Sequence[str]) -> list[list]:
    """The curves of ``users`` grouped where their measurements coincide."""
    return [[users[i] for i in g]
            for g in coincident_groups([c.measured for c in users], responses)]


def coinciding(curves: Sequence, response: str) -> list[list[str]]:
    """Legend names of the curves whose measured ``response`` coincide (groups of two or
    more), as :func:`bode_comparison` draws them."""
    users = [c for c in curves if response in c.measured.responses]
    return [[c.legend for c in g] for g in _groups(users, [response]) if len(g) > 1]


def bode_comparison(curves: Sequence, response: str, axes=None, unit: str | None = None):
    """Bode magnitude and phase of one response: measured (solid, markers, a
    ``BAND_K``-sigma band) against predicted (dashed), a fitted model (dash-dot) and the
    harmonic-balance prediction (dotted) when the curve has them, all in the curve's
    colour; hollow markers: unsettled or excess scatter; ``x``: an instrument event
    (track loss, saturation). Curves whose measurements coincide are drawn in one colour
    with one legend entry; their markers show every flag any of them raised.

    ``unit`` (default: the first curve's) selects the curves whose response has it, so
    the magnitude axis has one unit.

    Returns
    -------
    axes : (Axes, Axes)
    drawn : dict
        ``{"measured": n, "predicted": m, "fitted": k, "hb": l}`` curves drawn.
    """
    ax_mag, ax_ph = axes if axes is not None else _new(2, (9.5, 6.5), height_ratios=(3, 2))
    drawn = {"measured": 0, "predicted": 0, "fitted": 0, "hb": 0}
    users = [c for c in curves if response in c.measured.responses]
    if unit is None and users:
        unit = users[0].measured.response(response).unit
    users = [c for c in users if c.measured.response(response).unit == unit]
    palette = _palette(curves)
    handles, labels = [], []
    hollow_any, events, styles = False, [], {}
    for group in _groups(users, [response]):
        colour = palette[group[0].label]
        masks = group_masks([c.measured for c in group]) if len(group) > 1 else None
        _entries(handles, labels, colour, merged_label([c.legend for c in group]))
        for k, c in enumerate(group):
            ds = c.measured
            r = ds.response(response)
            f = ds.frequency_hz
            ph = unwrapped_phase_deg(r.value)
            draw_measured(ax_mag, ax_ph, f, r.value, r.uncertainty, ph, ds, colour=colour,
                          gid=f"measured|{c.label}|{response}", markers=k == 0, masks=masks,
                          lw=1.3)
            hollow, _, ev = flag_masks(ds)
            hollow_any |= bool(hollow.any())
            events += [e for e in ev if e not in events]
            drawn["measured"] += 1
            predictions = []
            if c.predicted is not None and response in c.predicted.responses:
                predictions.append(("predicted", "--", c.predicted))
            predictions += [(o.kind, _OTHER_STYLE.get(o.kind, (":", o.kind))[0], o.dataset)
                            for o in c.others if response in o.dataset.responses]
            for kind, ls, pds in predictions:
                q = pds.response(response)
                phq = unwrapped_phase_deg(q.value)
                # the same branch of the phase as the measured curve at the first point
                if len(phq) and len(ph):
                    phq = phq + 360.0 * np.round((ph[0] - phq[0]) / 360.0)
                ax_mag.semilogx(pds.frequency_hz, q.mag_db, ls, color=colour, lw=1.1,
                                gid=f"{kind}|{c.label}|{response}")
                ax_ph.semilogx(pds.frequency_hz, phq, ls, color=colour, lw=1.1,
                               gid=f"{kind}|{c.label}|{response}-phase")
                drawn[kind] = drawn.get(kind, 0) + 1
                styles[ls] = ("predicted (dashed)" if kind == "predicted"
                              else _OTHER_STYLE.get(kind, (ls, kind))[1])
    ref = f" re 1 {unit}" if unit not in (None, "", "1") else ""
    ax_mag.set_ylabel(f"|{response}| [dB{ref}]")
    ax_ph.set_ylabel(f"arg {response} [deg]")
    ax_ph.set_xlabel("frequency [Hz]")
    ax_mag.tick_params(labelbottom=False)
    phase_axis(ax_ph)
    for ax in (ax_mag, ax_ph):
        ax.margins(x=0.02)
    frequency_axis(ax_ph)
    _grid(ax_mag, ax_ph)
    if users:
        order = [s for s in ("--", "-.", ":") if s in styles]
        kh, kt = key_handles(styles=[(s, styles[s]) for s in order], hollow=hollow_any,
                             events=events)
        outside_legend(ax_mag.figure, handles + kh, labels + kt, ax=ax_mag)
    return (ax_mag, ax_ph), drawn


#: the open loop's Nyquist view: Re from -NYQUIST_SPAN to NYQUIST_SPAN / 3, Im within
#: +-2/3 NYQUIST_SPAN (the loop's behaviour near -1 is what the margins measure)
NYQUIST_SPAN = 3.0


def nyquist_open_loop(curves: Sequence, ax=None, response: str = "OL",
                      span: float = NYQUIST_SPAN):
    """Nyquist plot of the open loop, measured (solid) against predicted (dashed, the
    same colour), with the critical point -1 and the modulus-margin circle; the view is
    ``span`` around the origin (the loop's behaviour near -1 is what the margins
    measure; the low-frequency part of the curves, far from -1, lies outside it)."""
    from matplotlib.lines import Line2D

    # wide enough that the equal-aspect box is limited by its height (constrained layout
    # then keeps the axis labels inside the figure)
    ax = ax if ax is not None else _new(1, (10.5, 6.0))[0]
    drawn = {"measured": 0, "predicted": 0}
    users = [c for c in curves if response in c.measured.responses]
    palette = _palette(curves)
    handles, labels = [], []
    any_pred = False
    for group in _groups(users, [response]):
        colour = palette[group[0].label]
        _entries(handles, labels, colour, merged_label([c.legend for c in group]), marker=False)
        for c in group:
            v = c.measured.response(response).value
            ax.plot(v.real, v.imag, "-", color=colour, lw=1.2,
                    gid=f"measured|{c.label}|nyquist")
            drawn["measured"] += 1
            if c.predicted is not None and response in c.predicted.responses:
                p = c.predicted.response(response).value
                ax.plot(p.real, p.imag, "--", color=colour, lw=1.0,
                        gid=f"predicted|{c.label}|nyquist")
                drawn["predicted"] += 1
                any_pred = True
    ax.plot([-1.0], [0.0], "k+", ms=12, mew=2)
    t = np.linspace(0, 2 * np.pi, 200)
    ax.plot(-1 + 0.5 * np.cos(t), 0.5 * np.sin(t), ":", color="0.4", lw=0.9)
    ax.set_xlim(-span, span / 3)
    ax.set_ylim(-span * 2 / 3, span * 2 / 3)
    ax.set_aspect("equal", adjustable="box")
    ax.axhline(0, color="0.7", lw=0.6)
    ax.axvline(0, color="0.7", lw=0.6)
    ax.set_xlabel(f"Re {response} [1]")
    ax.set_ylabel(f"Im {response} [1]")
    _grid(ax)
    if users:
        handles += [Line2D([], [], color="k", ls="-", lw=1.2)]
        labels += ["measured"]
        if any_pred:
            handles += [Line2D([], [], color="k", ls="--", lw=1.0)]
            labels += ["predicted (dashed)"]
        handles += [Line2D([], [], color="k", ls="", marker="+", ms=10, mew=2),
                    Line2D([], [], color="0.4", ls=":", lw=0.9)]
        labels += ["critical point \N{MINUS SIGN}1", "modulus margin 0.5"]
        outside_legend(ax.figure, handles, labels, ax=ax)
    return ax, drawn


def nyquist_circle(limits, ax=None, margin: float = 0.06):
    """The circle criterion: Nyquist curve of ``G`` (from the two linear limits), measured
    (solid, markers) and predicted (dashed, the same colour), and the vertical line
    through ``-1/alpha`` it must stay right of; the minimum of Re G is marked. The view
    holds the whole curve, the line and the origin, with ``margin`` (a fraction of each
    span) around them."""
    from matplotlib.lines import Line2D

    ax = ax if ax is not None else _new(1, (8.5, 5.5))[0]
    drawn = {"measured": 0, "predicted": 0}
    g = np.asarray(limits.g_measured)
    colour = colours(1)[0]
    ax.plot(g.real, g.imag, "-", color=colour, lw=1.2, marker="o", ms=2.6,
            gid="measured|G|circle")
    handles = [Line2D([], [], color=colour, ls="-", lw=1.2, marker="o", ms=2.6)]
    labels = ["G measured"]
    drawn["measured"] += 1
    pts = [g]
    if limits.g_predicted is not None:
        gp = np.asarray(limits.g_predicted)
        ax.plot(gp.real, gp.imag, "--", color=colour, lw=1.0, gid="predicted|G|circle")
        handles.append(Line2D([], [], color=colour, ls="--", lw=1.0))
        labels.append("G predicted (dashed)")
        drawn["predicted"] += 1
        pts.append(gp)
    x = -1.0 / limits.alpha
    ax.axvline(x, color="k", lw=1.3)
    handles.append(Line2D([], [], color="k", lw=1.3))
    labels.append(f"Re G = \N{MINUS SIGN}1/\N{GREEK SMALL LETTER ALPHA} = "
                  + f"{x:.3g}".replace("-", "\N{MINUS SIGN}")
                  + f" (\N{GREEK SMALL LETTER ALPHA} = {limits.alpha:g})")
    cm = limits.circle_measured
    ax.plot([cm.min_re_g], [float(np.interp(cm.frequency_hz, limits.frequency_hz, g.imag))],
            "kv", ms=7)
    handles.append(Line2D([], [], color="k", ls="", marker="v", ms=7))
    labels.append(f"min Re G = {cm.min_re_g:.4f}".replace("-", "\N{MINUS SIGN}")
                  + f" at {cm.frequency_hz:.4g} Hz")
    allp = np.concatenate([p[np.isfinite(p)] for p in pts])
    re = np.concatenate([allp.real, [x, 0.0]])
    im = np.concatenate([allp.imag, [0.0]])
    for lo, hi, setter in ((re.min(), re.max(), ax.set_xlim), (im.min(), im.max(), ax.set_ylim)):
        pad = margin * max(hi - lo, 1e-12)
        setter(lo - pad, hi + pad)
    ax.axhline(0, color="0.7", lw=0.6)
    ax.axvline(0, color="0.7", lw=0.6)
    ax.set_xlabel("Re G [1]")
    ax.set_ylabel("Im G [1]")
    _grid(ax)
    outside_legend(ax.figure, handles, labels, ax=ax)
    return ax, drawn


_VARIANT_LABELS = {"nominal": "nominal",
                   "low_gain": "low gain (α = 0)",
                   "high_gain": "high gain (δ = 0)"}


def dropout_levels(ds, axes=None):
    """Dropout levels per frequency: time-domain search (solid, markers, with its
    bracket) against the describing-function prediction (dashed, the same colour), per
    gain setting; below, the predicted controller output at e_max against o_sat (the
    saturation limit, the paper's Fig. 14; black).
    """
    from matplotlib.lines import Line2D

    ax, ax_o = axes if axes is not None else _new(2, (9.5, 6.5))
    f = ds.frequency_hz
    drawn = {"measured": 0, "predicted": 0}
    handles, labels = [], []
    any_measured = False
    for (key, lv), colour in zip(ds.levels.items(), colours(len(ds.levels))):
        name = _VARIANT_LABELS.get(key, key)
        ax.loglog(f, lv.i_drop_predicted * 1e3, "--", color=colour, lw=1.1,
                  gid=f"predicted|{key}|dropout")
        drawn["predicted"] += 1
        if lv.measured:
            ax.loglog(f, lv.i_drop_measured * 1e3, "-o", color=colour, ms=3, lw=1.2,
                      gid=f"measured|{key}|dropout")
            ax.fill_between(f, lv.i_drop_measured_lo * 1e3, lv.i_drop_measured_hi * 1e3,
                            color=colour, alpha=0.2, lw=0)
            drawn["measured"] += 1
            any_measured = True
        _entries(handles, labels, colour, name, marker=bool(lv.measured))
        ax_o.loglog(f, lv.o_hat_predicted * 1e3, "--", color=colour, lw=1.1)
    o_sat = ds.metadata.get("o_sat_n")
    if o_sat:
        ax_o.axhline(float(o_sat) * 1e3, color="k", lw=1.2, ls="-.")
        handles.append(Line2D([], [], color="k", lw=1.2, ls="-."))
        labels.append(f"o_sat = {float(o_sat) * 1e3:g} mN")
    if any_measured:
        handles.append(Line2D([], [], color="k", ls="-", marker="o", ms=3))
        labels.append("time-domain search (band: its bracket)")
    handles.append(Line2D([], [], color="k", ls="--"))
    labels.append("predicted (dashed)")
    ax.set_ylabel("dropout level i_drop [mN]")
    ax_o.set_ylabel("predicted |o| at e_max [mN]")
    ax_o.set_xlabel("frequency [Hz]")
    ax.tick_params(labelbottom=False)
    for a in (ax, ax_o):
        a.margins(x=0.02)
    frequency_axis(ax_o)
    _grid(ax, ax_o)
    outside_legend(ax.figure, handles, labels, ax=ax)
    return (ax, ax_o), drawn


#: below this |N| / alpha the measured describing function has no phase (the dead zone
#: passes nothing: its output is zero to round-off)
DF_PHASE_FLOOR = 1e-9


def describing_function(curves: Sequence, axes=None):
    """The describing function measured from the nonlinearity's input and output
    (``N = phi_out/phi_in`` per point) against the closed form ``N(a)`` (black dashed),
    as ``|N|/alpha`` and ``arg N`` over ``a/delta``; points where the DF is not valid
    (the input's THD above the limit) are drawn hollow. The phase is left out where it
    means nothing: where ``|N|`` is below ``DF_PHASE_FLOOR alpha`` (inside the dead zone)
    or below two standard uncertainties."""
    from matplotlib.lines import Line2D

    ax, ax_ph = axes if axes is not None else _new(2, (9.5, 6.0), height_ratios=(3, 2))
    drawn = {"measured": 0, "predicted": 0}
    users = [c for c in curves if c.measured_df is not None and c.nonlinearity is not None
             and getattr(c.nonlinearity, "delta", 0) > 0 and getattr(c.nonlinearity, "alpha", 0) > 0]
    palette = _palette(curves)
    lo, hi = np.inf, 0.0
    handles, labels = [], []
    any_invalid = False
    for c in users:
        colour = palette[c.label]
        m, nl = c.measured_df, c.nonlinearity
        x = m.amplitude / nl.delta
        y = np.abs(m.value) / nl.alpha
        ph = np.degrees(np.angle(m.value))
        u = np.asarray(m.uncertainty, float)
        has_phase = (np.abs(m.value) >= DF_PHASE_FLOOR * nl.alpha) & \
            ~(np.abs(m.value) <= 2 * np.nan_to_num(u, nan=0.0))
        ok = np.asarray(m.valid, bool)
        any_invalid |= bool((~ok).any())
        ax.semilogx(x[ok], y[ok], "o", color=colour, ms=4, gid=f"measured|{c.label}|df")
        ax.semilogx(x[~ok], y[~ok], "o", mfc="none", color=colour, ms=4)
        ax_ph.semilogx(x[ok & has_phase], ph[ok & has_phase], "o", color=colour, ms=4,
                       gid=f"measured|{c.label}|df-phase")
        ax_ph.semilogx(x[~ok & has_phase], ph[~ok & has_phase], "o", mfc="none", color=colour,
                       ms=4)
        handles.append(Line2D([], [], color=colour, ls="", marker="o", ms=4))
        labels.append(c.legend)
        finite = x[np.isfinite(x) & (x > 0)]
        if finite.size:
            lo, hi = min(lo, finite.min()), max(hi, finite.max())
        drawn["measured"] += 1
    if users:
        nl = users[0].nonlinearity
        a = np.geomspace(max(lo * 0.8, 1.0001), max(hi * 1.2, 2.0), 400)
        nc = np.asarray(nl.describing_function(a * nl.delta), dtype=complex)
        ax.semilogx(a, np.abs(nc) / nl.alpha, "k--", lw=1.2, gid="predicted|N|df")
        ax_ph.semilogx(a, np.degrees(np.angle(nc)), "k--", lw=1.2, gid="predicted|N|df-phase")
        drawn["predicted"] += 1
        handles.append(Line2D([], [], color="k", ls="--", lw=1.2))
        labels.append("closed form N(a)/α")
        if any_invalid:
            handles.append(Line2D([], [], color="k", ls="", marker="o", mfc="none", ms=4))
            labels.append("DF not valid (THD of the input above the limit)")
        outside_legend(ax.figure, handles, labels, ax=ax)
    ax.set_ylabel("|N| / α [1]")
    ax_ph.set_ylabel("arg N [deg]")
    ax_ph.set_xlabel("input amplitude a / δ [1]")
    ax.tick_params(labelbottom=False)
    phase_axis(ax_ph)
    frequency_axis(ax_ph)
    _grid(ax, ax_ph)
    return (ax, ax_ph), drawn


def df_validity(curves: Sequence, thd_max: float, ax=None):
    """The per-point validity indicator of the describing function: THD of the
    nonlinearity's input over frequency, per curve, with the limit ``thd_max`` (black
    dashed)."""
    from matplotlib.lines import Line2D

    ax = ax if ax is not None else _new(1, (9.5, 4.2))[0]
    drawn = {"measured": 0, "predicted": 0}
    users = [c for c in curves if c.measured_df is not None]
    palette = _palette(curves)
    handles, labels = [], []
    for c in users:
        m = c.measured_df
        colour = palette[c.label]
        thd = np.where(np.isfinite(m.input_thd), m.input_thd, np.nan)
        ax.semilogx(m.frequency_hz, thd, "-", color=colour, lw=1.2, marker="o", ms=2.6,
                    gid=f"measured|{c.label}|thd")
        _entries(handles, labels, colour, c.legend)
        drawn["measured"] += 1
    ax.axhline(thd_max, color="k", lw=1.2, ls="--")
    handles.append(Line2D([], [], color="k", lw=1.2, ls="--"))
    labels.append(f"validity limit THD = {thd_max:g}")
    ax.set_xlabel("frequency [Hz]")
    ax.set_ylabel("THD of phi_in [1]")
    ax.margins(x=0.02)
    frequency_axis(ax)
    _grid(ax)
    outside_legend(ax.figure, handles, labels, ax=ax)
    return ax, drawn


def time_series_overlay(ts, overlays: Sequence[tuple] = (), channels=None, axes=None):
    """:func:`sinelab.identify.report.plots.time_series` with extra dashed traces ``(label,
    channel, time_s, values)`` drawn over their channel's panel in the channel's colour
    (the DF response: a prediction of the channel)."""
    axes = time_series(ts, channels, axes)
    names = list(channels) if channels else list(ts.channels)
    span = float(ts.time_s[-1] - ts.time_s[0]) if len(ts) > 1 else 0.0
    t_scale = 1e3 if span <= 0.5 else 1.0
    drawn = {"measured": len(names), "predicted": 0}
    for label, channel, t, y in overlays:
        if channel not in names:
            continue
        ax = axes[names.index(channel)]
        factor, _ = si_scale(ts.units.get(channel, ""),
                             float(np.max(np.abs(ts.channels[channel]))))
        colour = ax.get_lines()[0].get_color() if ax.get_lines() else "k"
        ax.plot(np.asarray(t) * t_scale, np.asarray(y) * factor, "--", color=colour, lw=1.1,
                label=f"{channel}: {label} (dashed)", gid=f"predicted|{ts.name}|{channel}")
        drawn["predicted"] += 1
    if drawn["predicted"]:
        legend_outside_axes(axes)
    return axes, drawn


# -- every figure of a report ----------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class ReportFigure:
    """One figure of a report: its id, section, title (drawn in the figure), the
    matplotlib Figure, the curves drawn (``{"measured": n, "predicted": m}``) and its
    caption (how to read it: the conventions, what coincides, what is clipped; not the
    title again)."""

    id: str
    section: str
    title: str
    figure: Any
    drawn: dict
    caption: str = ""


def _flags_text(curves) -> str:
    hollow, events = False, []
    for c in curves:
        h, _, ev = flag_masks(c.measured)
        hollow |= bool(h.any())
        events += [e for e in ev if e not in events]
    parts = []
    if hollow:
        parts.append("Hollow markers: points unsettled or with scatter in excess of the "
                     "noise floor")
    if events:
        parts.append("\N{MULTIPLICATION SIGN}: " + ", ".join(e.replace("_", " ") for e in events)
                     + " during the point")
    return ("; ".join(parts) + ". ") if parts else ""


def _bode_texts(report, response: str, unit: str, drawn: dict) -> tuple[str, str]:
    from sinelab.identify.report._drawing import COINCIDE_DB, COINCIDE_DEG

    users = [c for c in report.curves if response in c.measured.responses
             and c.measured.response(response).unit == unit]
    expr = users[0].measured.response(response).expression if users else ""
    name = f"{response} = {expr}" if expr else response
    kinds = [k for k, text in (("predicted", "predicted"), ("fitted", "a fitted model"),
                               ("hb", "harmonic balance")) if drawn.get(k)]
    title = (f"{name}: measured against " + " and ".join(
        ["predicted" if k == "predicted" else dict(fitted="a fitted model",
                                                   hb="harmonic balance")[k] for k in kinds])
             if kinds else f"{name}: measured")
    styles = []
    if drawn.get("predicted"):
        styles.append("the describing-function predictions dashed")
    if drawn.get("fitted"):
        styles.append("fitted models dash-dot")
    if drawn.get("hb"):
        styles.append("harmonic-balance predictions dotted")
    cap = (f"Magnitude and phase of {response} per curve: measured points (markers) with a "
           f"band of \N{PLUS-MINUS SIGN}{BAND_K:g} standard uncertainties of |{response}| and "
           f"arg {response}")
    cap += (", " + ", ".join(styles) + ", each in its measurement's colour. ") if styles \
        else " (no predictions in the inputs). "
    cap += _flags_text(users)
    for g in coinciding(users, response):
        cap += (f"{merged_label(g)}: the measurements agree within {COINCIDE_DB:g} dB and "
                f"{COINCIDE_DEG:g}\N{DEGREE SIGN} at every point and are drawn as one curve; its "
                "markers show the flags of all of them. ")
    return title, cap.strip()


def build_figures(report) -> list[ReportFigure]:
    """Every figure ``report`` holds, in the report's order, each with its title and
    caption (the caller closes them: :func:`close_figures`)."""
    use_agg()
    out: list[ReportFigure] = []

    def add(id_, section, title, axes_drawn, caption=""):
        axes, drawn = axes_drawn
        ax0 = axes[0] if isinstance(axes, (list, tuple)) else axes
        ax0.set_title(title, fontsize="medium")
        out.append(ReportFigure(id_, section, title, ax0.figure, drawn, caption))

    for r in report.responses:
        units = list(dict.fromkeys(c.measured.response(r).unit for c in report.curves
                                   if r in c.measured.responses))
        for k, unit in enumerate(units):
            axes_drawn = bode_comparison(report.curves, r, unit=unit)
            title, caption = _bode_texts(report, r, unit, axes_drawn[1])
            add(f"bode-{r}" if k == 0 else f"bode-{r}-{k + 1}", "bode", title, axes_drawn,
                caption)
    if any("OL" in c.measured.responses for c in report.curves):
        s = NYQUIST_SPAN
        axes_drawn = nyquist_open_loop(report.curves)
        pred = axes_drawn[1]["predicted"] > 0
        add("nyquist-OL", "nyquist",
            "Open loop OL near the critical point" + (": measured against predicted"
                                                      if pred else ""),
            axes_drawn,
            "Nyquist curves of OL per curve, measured solid" +
            (", predicted dashed in the same colour" if pred else "") +
            "; + the critical point -1, dotted the circle of radius 0.5 around it (a "
            f"modulus margin of 0.5). The view is Re {-s:g} to {s / 3:g}, Im "
            f"\N{PLUS-MINUS SIGN}{2 * s / 3:g}: the curves' low-frequency part, far from "
            "-1, lies outside it.")
    if report.limits is not None:
        lim = report.limits
        axes_drawn = nyquist_circle(lim)
        cm = lim.circle_measured
        holds = "holds" if cm.holds_for(lim.alpha) else "fails"
        add("circle", "nyquist", "Circle criterion: G from the two linear limits", axes_drawn,
            f"G from the low-gain ({lim.low.legend}) and high-gain ({lim.high.legend}) "
            "limits, measured (solid, markers)" +
            (" and predicted (dashed)" if lim.g_predicted is not None else "") +
            f": absolute stability for every dead zone in the sector [0, {lim.alpha:g}] "
            f"needs Re G > -1/\N{GREEK SMALL LETTER ALPHA} = {-1 / lim.alpha:.3g} at all "
            f"frequencies; measured min Re G = {cm.min_re_g:.4g} at {cm.frequency_hz:.4g} Hz "
            f"(\N{BLACK DOWN-POINTING TRIANGLE}), so the criterion {holds}. The view holds "
            "the whole curve.")
    for ds in report.dropout:
        add(f"dropout-{ds.name}", "dropout", f"Dropout levels: {ds.name}", dropout_levels(ds),
            "Above: the force amplitude at which the drive loses track or saturates, per "
            "gain setting: the time-domain search (markers, its final bracket as a band) "
            "against the describing-function prediction (dashed, the same colour). Below: "
            "the predicted controller output at the tracking limit e_max against the "
            "saturation limit o_sat.")
    if any(c.measured_df is not None for c in report.curves):
        if any(c.measured_df is not None and getattr(c.nonlinearity, "delta", 0) > 0
               and getattr(c.nonlinearity, "alpha", 0) > 0 for c in report.curves):
            add("df", "df", "Describing function: measured against the closed form",
                describing_function(report.curves),
                "N = phi_out/phi_in at the fundamental, per measured point, normalised by "
                "the gain limit \N{GREEK SMALL LETTER ALPHA} and plotted over the input "
                "amplitude relative to the dead zone \N{GREEK SMALL LETTER DELTA}; hollow "
                f"where the input's THD exceeds {report.thd_max:g} (the describing function's "
                "premise, a sinusoidal input, fails there). Inside the dead zone "
                "(a/\N{GREEK SMALL LETTER DELTA} < 1) N is zero and has no phase: no "
                "phase is drawn there.")
        add("df-validity", "df", "Describing-function validity per point (THD of phi_in)",
            df_validity(report.curves, report.thd_max),
            "THD of the nonlinearity's input per point and curve; above the dashed limit "
            f"({report.thd_max:g}) the describing function is not valid, and differences "
            "from the prediction there are the method's error rather than the model's.")
    for ts in report.simulations:
        axes, drawn = time_series_overlay(ts, report.overlays.get(ts.name, ()))
        kind = ts.scenario.get("kind", "")
        cap = "Simulated channels against time"
        if kind == "black-dot":
            cap += "; grey: the defect, during which e reads 0"
        elif kind == "shock":
            cap += "; grey: the shock's pulse"
        fired = [k.replace("_", " ") for k, v in ts.flags.items() if np.asarray(v).any()]
        if fired:
            cap += "; coloured spans: instrument flags (" + ", ".join(fired) + ")"
        over = [f"{label} ({channel})" for label, channel, *_ in report.overlays.get(ts.name, ())
                if channel in ts.channels]
        if over:
            cap += "; dashed, in its channel's colour: " + ", ".join(over)
        out.append(ReportFigure(f"time-{ts.name}", "time", f"Time series: {ts.name}",
                                axes[0].figure, drawn, cap + "."))
    return out


def close_figures(figures: Sequence[ReportFigure]) -> None:
    import matplotlib.pyplot as plt

    for f in figures:
        plt.close(f.figure)
