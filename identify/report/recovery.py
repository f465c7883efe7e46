"""The paper's Fig. 16 drawn: recoveries from a black dot with the exponential envelopes of
their dominant closed-loop poles (:class:`~sinelab.identify.recovery.BlackDotStudy`).

:func:`recovery_figure` draws four panels over the time after the dot (ms; the dot shaded):

1. the low-gain limit's error with the envelope ``a(t) ± A exp(sigma t)`` of its dominant
   poles (``sigma`` the model's, ``A`` the fitted dominant mode's amplitude at the dot's
   end, ``a`` the fit's baseline: its real modes decaying less than twice as fast, the
   slowly varying part the oscillation rides on);
2. the high-gain limit's, the same;
3. the nonlinear drive's error with the high-gain envelope up to the transition, the two
   limits' responses thin behind it, the dead zone ``|e| <= delta`` shaded and the
   transition marked;
4. the nonlinear drive's local dynamics against its limits (the likeness: 1 high-gain, 0
   low-gain), with the dead zone's gain fraction ``1 - delta/|e|`` for comparison.

It follows the report's conventions (:mod:`sinelab.identify.report.figures`): a prediction
(the envelope, from the model's poles) dashed in its measurement's colour, reference lines
grey, physical labels with units, the legend right of the axes, and every line's ``gid``
``measured|NAME|e`` or ``predicted|NAME|envelope``. It draws on a
:class:`matplotlib.figure.Figure` of its own (no pyplot state) unless axes are given.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from sinelab.data.errors import ConfigError

#: colours of the low-gain limit, the high-gain limit and the nonlinear drive (the default
#: cycle's first three); reference lines are grey
COLOURS = {"low": "C0", "high": "C1", "nonlinear": "C2"}
#: time shown after the dot, s
SHOW_S = 3e-3
#: the time axis' unit
_MS = 1e3
_NM = 1e9


def _fmt(x: float, digits: int = 3) -> str:
    """``-7.62·10³`` (``digits`` significant digits)."""
    if x == 0 or not math.isfinite(x):
        return f"{x:g}"
    exp = int(math.floor(math.log10(abs(x))))
    mant = round(x / 10 ** exp, digits - 1)
    if abs(mant) >= 10:
        mant, exp = mant / 10, exp + 1
    sup = str(exp).translate(str.maketrans("-0123456789", "⁻⁰¹²³⁴⁵⁶⁷⁸⁹"))
    return f"{mant:.{digits - 1}f}·10{sup}"


def number_text(x: float, digits: int = 3) -> str:
    """``x`` as ``-7.62·10³`` (``digits`` significant digits)."""
    return _fmt(x, digits)


def pole_text(pole: complex, digits: int = 3) -> str:
    """``-7.62·10³ ± 1.10·10⁴ j rad/s``."""
    return f"{_fmt(pole.real, digits)} ± {_fmt(abs(pole.imag), digits)} j rad/s"


def _legend(ax) -> None:
    ax.legend(fontsize="small", loc="upper left", bbox_to_anchor=(1.01, 1.0),
              borderaxespad=0.0, frameon=False)


def envelope_curve(limit, t_to: float, *, reach: float = 1.1, points: int = 300):
    """The envelope of a linear limit's dominant poles, ``a(t) ± env(t)``: ``env = A
    exp(sigma (t - t_end))`` with ``sigma`` of the model's dominant pole and ``A`` the fitted
    dominant mode's envelope at the dot's end ``t_end``, ``a`` the fit's baseline (its slow
    real modes). Drawn from where ``|a| + env`` falls under ``reach`` times the largest
    ``|e|`` after the dot (earlier, faster modes make up the response) to ``t_to``.

    Returns
    -------
    time_s, baseline, envelope : ndarray, shape (points,)
    """
    t_end = limit.dot_end_s
    amp = float(limit.mode.envelope(t_end))
    sigma = limit.model_pole.real
    peak = float(np.max(np.abs(limit.e[limit.time_s >= t_end])))
    t = np.linspace(t_end, t_to, 4 * points)
    over = np.abs(limit.fit.part(t, "baseline")) + amp * np.exp(sigma * (t - t_end)) > reach * peak
    t_from = float(t[np.flatnonzero(over)[-1] + 1]) if over.any() and not over[-1] else t_end
    t = np.linspace(t_from, t_to, points)
    return t, limit.fit.part(t, "baseline"), amp * np.exp(sigma * (t - t_end))


def _envelope(ax, name: str, limit, t_to: float, colour: str, label: str,
              t_end: float) -> int:
    """``a(t) ± A exp(sigma (t - t_end))`` of a linear limit ``limit`` (a Response with its
    fit): ``sigma`` of its dominant poles, ``A`` the fitted dominant mode's envelope at the
    dot's end, ``a`` the fit's baseline (its slow real modes)."""
    t, mid, env = envelope_curve(limit, t_to)
    x = (t - t_end) * _MS
    ax.plot(x, (mid + env) * _NM, "--", color=colour, lw=1.1, label=label,
            gid=f"predicted|{name}|envelope")
    ax.plot(x, (mid - env) * _NM, "--", color=colour, lw=1.1, gid=f"predicted|{name}|envelope")
    return 2


def _window(resp, show_s: float):
    t = resp.time_s
    keep = (t >= resp.dot_start_s - 0.2e-3) & (t <= resp.dot_end_s + show_s)
    return (t[keep] - resp.dot_end_s) * _MS, resp.e[keep] * _NM


def recovery_figure(study, axes: Sequence | None = None, *, show_s: float = SHOW_S):
    """Draw ``study`` (a BlackDotStudy) into four axes (a new figure when omitted).

    Returns
    -------
    axes : list of Axes
    drawn : dict
        ``{"measured": responses drawn, "predicted": envelope lines drawn}``.
    """
    if not (isinstance(show_s, (int, float)) and math.isfinite(show_s) and show_s > 0):
        raise ConfigError(f"show_s = {show_s!r}: must be a time > 0 s")
    if axes is None:
        from matplotlib.figure import Figure

        fig = Figure(figsize=(10.0, 10.5), layout="constrained")
        axes = list(fig.subplots(4, 1, sharex=True, squeeze=False,
                                 gridspec_kw={"height_ratios": (1, 1, 1.3, 0.8)})[:, 0])
    axes = list(axes)
    if len(axes) != 4:
        raise ConfigError(f"axes: {len(axes)} given; the figure has 4 panels")
    drawn = {"measured": 0, "predicted": 0}
    lo, hi, nl = study.low, study.high, study.nonlinear
    t_end = nl.dot_end_s
    span = (-(nl.dot_end_s - nl.dot_start_s) - 0.2e-3) * _MS, show_s * _MS
    peak = max(float(np.max(np.abs(_window(r, show_s)[1]))) for r in (lo, hi, nl))
    ylim = (-1.15 * peak, 1.15 * peak)
    for ax, resp, key in ((axes[0], lo, "low"), (axes[1], hi, "high")):
        x, y = _window(resp, show_s)
        ax.plot(x, y, "-", color=COLOURS[key], lw=1.4, label=f"e, {resp.label}",
                gid=f"measured|{resp.name}|e")
        drawn["measured"] += 1
        mode = resp.mode
        drawn["predicted"] += _envelope(
            ax, resp.name, resp, resp.dot_end_s + show_s, COLOURS[key],
            f"a(t) ± A exp(σ t): dominant poles {pole_text(resp.model_pole)}", t_end)
        ax.plot([], [], " ", label=f"fitted to e: σ = {_fmt(mode.sigma)} 1/s, "
                                   f"ω_d = {_fmt(mode.omega_d)} rad/s")
    # the nonlinear drive
    ax = axes[2]
    for resp, key in ((lo, "low"), (hi, "high")):
        x, y = _window(resp, show_s)
        ax.plot(x, y, "-", color=COLOURS[key], lw=0.8, alpha=0.45, label=f"e, {resp.label}")
    x, y = _window(nl, show_s)
    ax.plot(x, y, "-", color=COLOURS["nonlinear"], lw=1.6, label=f"e, {nl.label}",
            gid=f"measured|{nl.name}|e")
    drawn["measured"] += 1
    d = nl.delta * _NM
    ax.axhspan(-d, d, color="0.5", alpha=0.18, lw=0, label=f"dead zone |e| ≤ δ = {d:g} nm")
    t_tr = study.transition_s
    if math.isfinite(t_tr):
        drawn["predicted"] += _envelope(ax, nl.name, hi, t_tr, COLOURS["high"],
                                        "high-gain limit's envelope, up to the transition",
                                        t_end)
        for a in axes[2:]:
            a.axvline((t_tr - t_end) * _MS, color="0.3", lw=0.9, ls=":")
        ax.plot([(t_tr - t_end) * _MS], [math.copysign(study.transition_level_m,
                                                       np.interp(t_tr, nl.time_s, nl.e)) * _NM],
                "o", color="0.2", ms=4.5,
                label=f"transition: |e| = {study.transition_level_m * _NM:.1f} nm = "
                      f"{study.transition_level_m / nl.delta:.2f} δ")
    for a in axes[:3]:
        a.set_ylim(*ylim)
        a.set_ylabel("radial error e [nm]")
    # likeness
    ax = axes[3]
    lk = study.likeness
    ax.plot((lk.time_s - t_end) * _MS, lk.value, "-", color=COLOURS["nonlinear"], lw=1.4,
            label=f"likeness to the high-gain limit ({lk.horizon_s * 1e3:g} ms "
                  "continuations)", gid=f"measured|{nl.name}|likeness")
    t = nl.time_s[nl.time_s >= t_end]
    with np.errstate(divide="ignore"):
        frac = np.clip(1.0 - nl.delta / np.abs(np.interp(t, nl.time_s, nl.e)), 0.0, 1.0)
    ax.plot((t - t_end) * _MS, frac, "--", color="0.45", lw=1.0,
            label="dead zone's gain fraction 1 − δ/|e|")
    ax.axhline(0.5, color="0.6", lw=0.8)
    ax.set_ylim(-0.05, 1.05)
    ax.set_yticks([0.0, 0.5, 1.0])
    ax.set_yticklabels(["0 low-gain", "0.5", "1 high-gain"])
    ax.set_ylabel("local dynamics [1]")
    ax.set_xlabel("time after the black dot [ms]")
    for a in axes:
        a.axvspan((nl.dot_start_s - t_end) * _MS, 0.0, color="0.6", alpha=0.3, lw=0,
                  label="black dot (e reads 0)" if a is axes[0] else None)
        a.set_xlim(*span)
        a.grid(True, alpha=0.3)
        _legend(a)
    axes[0].set_title("Recovery from a black dot, every setting from the same state",
                      fontsize="medium")
    return axes, drawn


def save_recovery_figure(study, path, *, show_s: float = SHOW_S, dpi: int = 120) -> dict:
    """Draw :func:`recovery_figure` into a new figure and save it (format from the
    suffix); returns ``drawn``."""
    axes, drawn = recovery_figure(study, show_s=show_s)
    axes[0].figure.savefig(path, dpi=dpi)
    return drawn


def envelope_traces(study) -> dict[str, tuple]:
    """The envelopes of :func:`recovery_figure` as overlays of the records' ``e`` panels
    (:attr:`sinelab.identify.report.build.Report.overlays`): record name -> ``((label,
    "e", time_s, values),)``, in the record's time and SI units, the upper and the lower
    branch in one trace separated by a NaN."""
    out = {}
    t_tr = study.transition_s
    for resp, limit, t_to, what in (
            (study.low, study.low, study.low.dot_end_s + SHOW_S, "dominant poles"),
            (study.high, study.high, study.high.dot_end_s + SHOW_S, "dominant poles"),
            (study.nonlinear, study.high, t_tr if math.isfinite(t_tr) else None,
             "high-gain poles, to the transition")):
        if t_to is None or limit.mode is None:
            continue
        t, mid, env = envelope_curve(limit, t_to)
        # both branches in one trace, apart by a NaN (one line, one legend entry)
        tt = np.concatenate((t, [np.nan], t))
        yy = np.concatenate((mid + env, [np.nan], mid - env))
        out[resp.name] = ((f"envelope of the {what}", "e", tt, yy),)
    return out
