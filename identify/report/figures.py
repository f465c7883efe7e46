"""The report's figures, one function each, drawing computed objects into matplotlib axes.

Every function takes what :mod:`sinelab.identify.report.build` computed (curves, linear limits,
dropout studies, time series) and an optional ``ax``/``axes`` (a new figure when omitted),
and returns the axes and the number of curves it drew, so users can build their own
figures. Measured curves are solid, predicted dashed, one colour per curve (level or
setting) throughout; each line carries a ``gid`` (``measured|LABEL|WHAT``,
``predicted|LABEL|WHAT``), which SVG output keeps as the element id.
:func:`build_figures` makes every figure a report holds.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from sinelab.identify.report._drawing import degree_locator, si_scale, use_agg
from sinelab.identify.report.plots import time_series, unwrapped_phase_deg

#: coverage factor of the uncertainty bands (about 95 % for one component)
BAND_K = 2.0


def _colours(n: int):
    import matplotlib.pyplot as plt

    cycle = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    if n <= len(cycle):
        return cycle[:n]
    cmap = plt.get_cmap("viridis")
    return [cmap(i / max(n - 1, 1)) for i in range(n)]


def _new(rows: int, figsize, sharex=True):
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(rows, 1, sharex=sharex, squeeze=False, figsize=figsize,
                             constrained_layout=True)
    return list(axes[:, 0])


#: line styles of the further predictions (:data:`sinelab.identify.report.build.OTHER_SUFFIXES`)
_OTHER_STYLE = {"fitted": "-.", "hb": ":"}


def bode_comparison(curves: Sequence, response: str, axes=None):
    """Bode magnitude and phase of one response: measured (solid, with a ``BAND_K``-sigma
    band) against predicted (dashed), a fitted model (dash-dot) and the harmonic-balance
    prediction (dotted) when the curve has them, a colour per curve; unsettled or flagged
    measured points marked ``x``.

    Returns
    -------
    axes : (Axes, Axes)
    drawn : dict
        ``{"measured": n, "predicted": m, "fitted": k, "hb": l}`` curves drawn.
    """
    ax_mag, ax_ph = axes if axes is not None else _new(2, (8.5, 6.5))
    drawn = {"measured": 0, "predicted": 0, "fitted": 0, "hb": 0}
    unit = ""
    users = [c for c in curves if response in c.measured.responses]
    for c, colour in zip(users, _colours(len(users))):
        ds = c.measured
        r = ds.response(response)
        unit = r.unit
        f = ds.frequency_hz
        mag, ph = r.mag_db, unwrapped_phase_deg(r.value)
        (line,) = ax_mag.semilogx(f, mag, "-", color=colour, lw=1.3, label=c.label,
                                  gid=f"measured|{c.label}|{response}")
        ax_ph.semilogx(f, ph, "-", color=colour, lw=1.3, gid=f"measured|{c.label}|{response}-phase")
        um, up = BAND_K * r.mag_db_uncertainty, BAND_K * r.phase_deg_uncertainty
        if np.any(np.isfinite(um) & (um > 0)):
            ax_mag.fill_between(f, mag - um, mag + um, color=colour, alpha=0.25, lw=0)
            ax_ph.fill_between(f, ph - up, ph + up, color=colour, alpha=0.25, lw=0)
        bad = _flagged(c)
        if bad.any():
            ax_mag.semilogx(f[bad], mag[bad], "x", color=colour, ms=5)
        drawn["measured"] += 1
        if c.predicted is not None and response in c.predicted.responses:
            p = c.predicted.response(response)
            ax_mag.semilogx(c.predicted.frequency_hz, p.mag_db, "--", color=colour, lw=1.1,
                            gid=f"predicted|{c.label}|{response}")
            php = unwrapped_phase_deg(p.value)
            # the same branch of the phase as the measured curve at the first point
            php += 360.0 * np.round((ph[0] - php[0]) / 360.0) if len(php) and len(ph) else 0.0
            ax_ph.semilogx(c.predicted.frequency_hz, php, "--", color=colour, lw=1.1,
                           gid=f"predicted|{c.label}|{response}-phase")
            drawn["predicted"] += 1
        for o in c.others:
            if response not in o.dataset.responses:
                continue
            q = o.dataset.response(response)
            style = _OTHER_STYLE.get(o.kind, ":")
            ax_mag.semilogx(o.dataset.frequency_hz, q.mag_db, style, color=colour, lw=1.1,
                            gid=f"{o.kind}|{c.label}|{response}")
            phq = unwrapped_phase_deg(q.value)
            phq += 360.0 * np.round((ph[0] - phq[0]) / 360.0) if len(phq) and len(ph) else 0.0
            ax_ph.semilogx(o.dataset.frequency_hz, phq, style, color=colour, lw=1.1,
                           gid=f"{o.kind}|{c.label}|{response}-phase")
            drawn[o.kind] = drawn.get(o.kind, 0) + 1
    ref = f" re 1 {unit}" if unit not in ("", "1") else ""
    ax_mag.set_ylabel(f"|{response}| [dB{ref}]")
    ax_ph.set_ylabel(f"arg {response} [deg]")
    ax_ph.set_xlabel("frequency [Hz]")
    ax_ph.yaxis.set_major_locator(degree_locator())
    for ax in (ax_mag, ax_ph):
        ax.grid(True, which="both", alpha=0.3)
    if users:
        _style_legend(ax_mag)
    return (ax_mag, ax_ph), drawn


def _flagged(c) -> np.ndarray:
    ds = c.measured
    n = len(ds)
    bad = ~np.asarray(ds.diagnostics.get("settled", np.ones(n, bool)), bool)
    for k, v in ds.diagnostics.items():
        if k != "settled" and np.asarray(v).dtype == bool:
            bad = bad | np.asarray(v, bool)
    return bad


def _style_legend(ax) -> None:
    from matplotlib.lines import Line2D

    handles, labels = ax.get_legend_handles_labels()
    handles += [Line2D([], [], color="k", ls="-"), Line2D([], [], color="k", ls="--")]
    labels += ["measured", "predicted"]
    ax.legend(handles, labels, fontsize="small", ncol=2)


def nyquist_open_loop(curves: Sequence, ax=None, response: str = "OL", span: float = 3.0):
    """Nyquist plot of the open loop, measured (solid) against predicted (dashed), with the
    critical point -1; the view is ``span`` around the origin (the loop's behaviour near
    -1 is what the margins measure)."""
    ax = ax if ax is not None else _new(1, (6.5, 6.0))[0]
    drawn = {"measured": 0, "predicted": 0}
    users = [c for c in curves if response in c.measured.responses]
    for c, colour in zip(users, _colours(len(users))):
        v = c.measured.response(response).value
        ax.plot(v.real, v.imag, "-", color=colour, lw=1.2, label=c.label,
                gid=f"measured|{c.label}|nyquist")
        drawn["measured"] += 1
        if c.predicted is not None and response in c.predicted.responses:
            p = c.predicted.response(response).value
            ax.plot(p.real, p.imag, "--", color=colour, lw=1.0, gid=f"predicted|{c.label}|nyquist")
            drawn["predicted"] += 1
    ax.plot([-1.0], [0.0], "r+", ms=12, mew=2, label="critical point -1")
    t = np.linspace(0, 2 * np.pi, 200)
    ax.plot(-1 + 0.5 * np.cos(t), 0.5 * np.sin(t), ":", color="0.5", lw=0.8,
            label="modulus margin 0.5")
    ax.set_xlim(-span, span / 3)
    ax.set_ylim(-span * 2 / 3, span * 2 / 3)
    ax.set_aspect("equal", adjustable="box")
    ax.axhline(0, color="0.7", lw=0.6)
    ax.axvline(0, color="0.7", lw=0.6)
    ax.set_xlabel(f"Re {response}")
    ax.set_ylabel(f"Im {response}")
    ax.grid(True, alpha=0.3)
    if users:
        _style_legend(ax)
    return ax, drawn


def nyquist_circle(limits, ax=None):
    """The circle criterion: Nyquist curve of ``G`` (from the two linear limits), measured
    (solid) and predicted (dashed), and the vertical line through ``-1/alpha`` it must stay
    right of; the minimum of Re G is marked."""
    ax = ax if ax is not None else _new(1, (6.5, 5.0))[0]
    drawn = {"measured": 0, "predicted": 0}
    g = limits.g_measured
    ax.plot(g.real, g.imag, "-", color="C0", lw=1.2, label="G measured", gid="measured|G|circle")
    drawn["measured"] += 1
    if limits.g_predicted is not None:
        gp = limits.g_predicted
        ax.plot(gp.real, gp.imag, "--", color="C1", lw=1.0, label="G predicted",
                gid="predicted|G|circle")
        drawn["predicted"] += 1
    x = -1.0 / limits.alpha
    ax.axvline(x, color="r", lw=1.2, label=f"-1/alpha = {x:.3g} (alpha = {limits.alpha:g})")
    cm = limits.circle_measured
    ax.plot([cm.min_re_g], [0.0], "kv", ms=7,
            label=f"min Re G = {cm.min_re_g:.4f} at {cm.frequency_hz:.4g} Hz")
    lo = min(x, float(np.nanmin(g.real))) * 1.3
    ax.set_xlim(lo, max(0.05, float(np.nanpercentile(g.real, 90))))
    ax.set_xlabel("Re G")
    ax.set_ylabel("Im G")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize="small")
    return ax, drawn


_VARIANT_LABELS = {"nominal": "nominal", "low_gain": "low gain (alpha = 0)",
                   "high_gain": "high gain (delta = 0)"}


def dropout_levels(ds, axes=None):
    """Dropout levels per frequency: time-domain search (solid, with its bracket) against
    the describing-function prediction (dashed), per gain setting; below, the predicted
    controller output at e_max against o_sat (the saturation limit, the paper's Fig. 14).
    """
    ax, ax_o = axes if axes is not None else _new(2, (8.5, 6.5))
    f = ds.frequency_hz
    drawn = {"measured": 0, "predicted": 0}
    for (key, lv), colour in zip(ds.levels.items(), _colours(len(ds.levels))):
        name = _VARIANT_LABELS.get(key, key)
        ax.loglog(f, lv.i_drop_predicted * 1e3, "--", color=colour, gid=f"predicted|{key}|dropout")
        drawn["predicted"] += 1
        if lv.measured:
            ax.loglog(f, lv.i_drop_measured * 1e3, "-o", color=colour, ms=3, label=name,
                      gid=f"measured|{key}|dropout")
            ax.fill_between(f, lv.i_drop_measured_lo * 1e3, lv.i_drop_measured_hi * 1e3,
                            color=colour, alpha=0.25, lw=0)
            drawn["measured"] += 1
        else:
            ax.plot([], [], "--", color=colour, label=name)
        ax_o.loglog(f, lv.o_hat_predicted * 1e3, "--", color=colour)
    o_sat = ds.metadata.get("o_sat_n")
    if o_sat:
        ax_o.axhline(float(o_sat) * 1e3, color="r", lw=1, label=f"o_sat = {float(o_sat) * 1e3:g} mN")
        ax_o.legend(fontsize="small")
    ax.set_ylabel("dropout level i_drop [mN]")
    ax_o.set_ylabel("predicted |o| at e_max [mN]")
    ax_o.set_xlabel("frequency [Hz]")
    for a in (ax, ax_o):
        a.grid(True, which="both", alpha=0.3)
    _style_legend(ax)
    return (ax, ax_o), drawn


def describing_function(curves: Sequence, axes=None):
    """The describing function measured from the nonlinearity's input and output
    (``N = phi_out/phi_in`` per point) against the closed form ``N(a)``, as
    ``|N|/alpha`` and ``arg N`` over ``a/delta``; points where the DF is not valid (the
    input's THD above the limit) are drawn hollow."""
    ax, ax_ph = axes if axes is not None else _new(2, (8.5, 6.0))
    drawn = {"measured": 0, "predicted": 0}
    users = [c for c in curves if c.measured_df is not None and c.nonlinearity is not None
             and getattr(c.nonlinearity, "delta", 0) > 0 and getattr(c.nonlinearity, "alpha", 0) > 0]
    lo, hi = np.inf, 0.0
    for c, colour in zip(users, _colours(len(users))):
        m, nl = c.measured_df, c.nonlinearity
        x = m.amplitude / nl.delta
        y = np.abs(m.value) / nl.alpha
        ph = np.degrees(np.angle(m.value))
        ok = m.valid
        ax.semilogx(x[ok], y[ok], "o", color=colour, ms=4, label=c.label,
                    gid=f"measured|{c.label}|df")
        ax.semilogx(x[~ok], y[~ok], "o", mfc="none", color=colour, ms=4)
        ax_ph.semilogx(x[ok], ph[ok], "o", color=colour, ms=4)
        ax_ph.semilogx(x[~ok], ph[~ok], "o", mfc="none", color=colour, ms=4)
        finite = x[np.isfinite(x) & (x > 0)]
        if finite.size:
            lo, hi = min(lo, finite.min()), max(hi, finite.max())
        drawn["measured"] += 1
    if users:
        nl = users[0].nonlinearity
        a = np.geomspace(max(lo * 0.8, 1.0001), max(hi * 1.2, 2.0), 400)
        n = np.real(nl.describing_function(a * nl.delta)) / nl.alpha
        ax.semilogx(a, n, "k--", lw=1.2, label="closed form N(a)/alpha", gid="predicted|N|df")
        drawn["predicted"] += 1
        ax.legend(fontsize="small")
    ax.set_ylabel("|N| / alpha [1]")
    ax_ph.set_ylabel("arg N [deg]")
    ax_ph.set_xlabel("input amplitude a / delta [1] (hollow: DF not valid, THD above limit)")
    for a_ in (ax, ax_ph):
        a_.grid(True, which="both", alpha=0.3)
    return (ax, ax_ph), drawn


def df_validity(curves: Sequence, thd_max: float, ax=None):
    """The per-point validity indicator of the describing function: THD of the
    nonlinearity's input over frequency, per curve, with the limit ``thd_max``."""
    ax = ax if ax is not None else _new(1, (8.5, 3.8))[0]
    drawn = {"measured": 0, "predicted": 0}
    users = [c for c in curves if c.measured_df is not None]
    for c, colour in zip(users, _colours(len(users))):
        m = c.measured_df
        thd = np.where(np.isfinite(m.input_thd), m.input_thd, np.nan)
        ax.semilogx(m.frequency_hz, thd, "-", color=colour, lw=1.1, label=c.label,
                    gid=f"measured|{c.label}|thd")
        drawn["measured"] += 1
    ax.axhline(thd_max, color="r", lw=1, label=f"validity limit THD = {thd_max:g}")
    ax.set_xlabel("frequency [Hz]")
    ax.set_ylabel("THD of phi_in [1]")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize="small", ncol=2)
    return ax, drawn


def time_series_overlay(ts, overlays: Sequence[tuple] = (), channels=None, axes=None):
    """:func:`sinelab.identify.report.plots.time_series` with extra dashed traces ``(label,
    channel, time_s, values)`` drawn over their channel's panel (the DF response)."""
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
        ax.plot(np.asarray(t) * t_scale, np.asarray(y) * factor, "--", color="C1", lw=1.1,
                label=label, gid=f"predicted|{ts.name}|{channel}")
        ax.legend(fontsize="small", loc="upper right")
        drawn["predicted"] += 1
    return axes, drawn


# -- every figure of a report ----------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class ReportFigure:
    """One figure of a report: its id, section, title, the matplotlib Figure and the
    curves drawn (``{"measured": n, "predicted": m}``)."""

    id: str
    section: str
    title: str
    figure: Any
    drawn: dict


def build_figures(report) -> list[ReportFigure]:
    """Every figure ``report`` holds, in the report's order (the caller closes them:
    :func:`close_figures`)."""
    use_agg()
    out: list[ReportFigure] = []

    def add(id_, section, title, axes_drawn):
        axes, drawn = axes_drawn
        ax0 = axes[0] if isinstance(axes, (list, tuple)) else axes
        ax0.set_title(title, fontsize="medium")
        out.append(ReportFigure(id_, section, title, ax0.figure, drawn))

    for r in report.responses:
        add(f"bode-{r}", "bode", f"{r}: measured (solid) against predicted (dashed)",
            bode_comparison(report.curves, r))
    if any("OL" in c.measured.responses for c in report.curves):
        add("nyquist-OL", "nyquist", "Open loop OL near the critical point",
            nyquist_open_loop(report.curves))
    if report.limits is not None:
        add("circle", "nyquist", "Circle criterion: G from the two linear limits",
            nyquist_circle(report.limits))
    for ds in report.dropout:
        add(f"dropout-{ds.name}", "dropout", f"Dropout levels: {ds.name}", dropout_levels(ds))
    if any(c.measured_df is not None for c in report.curves):
        if any(c.measured_df is not None and getattr(c.nonlinearity, "delta", 0) > 0
               and getattr(c.nonlinearity, "alpha", 0) > 0 for c in report.curves):
            add("df", "df", "Describing function: measured against the closed form",
                describing_function(report.curves))
        add("df-validity", "df", "Describing-function validity per point (THD of phi_in)",
            df_validity(report.curves, report.thd_max))
    for ts in report.simulations:
        axes, drawn = time_series_overlay(ts, report.overlays.get(ts.name, ()))
        out.append(ReportFigure(f"time-{ts.name}", "time", f"Time series: {ts.name}",
                                axes[0].figure, drawn))
    return out


def close_figures(figures: Sequence[ReportFigure]) -> None:
    import matplotlib.pyplot as plt

    for f in figures:
        plt.close(f.figure)
