"""matplotlib helpers that the report's drawing modules share (a private module of the
subpackage: only :mod:`sinelab.identify.report.plots`,
:mod:`sinelab.identify.report.figures` and, for the SI prefixes of a curve's label,
:mod:`sinelab.identify.report.build` import it): the non-interactive backend, the
phase and frequency axes' ticks, distinct colours, a measured response's markers and
uncertainty band, legends outside the data, SI prefixes for a channel's axis.
matplotlib is imported lazily.

The conventions every figure follows:

* a measured response is a line through its points (markers), with a band of
  ``BAND_K`` standard uncertainties of its magnitude and phase; a point that is
  unsettled or whose scatter is in excess of the noise floor is drawn hollow, a point
  during which an instrument event fired (track loss, saturation) is marked ``x``;
* a prediction is dashed in its measurement's colour (a fitted model dash-dot, the
  harmonic-balance prediction dotted);
* reference lines (limits, closed forms) are black or grey, a colour no curve uses;
* the frequency axis has decade ticks, a phase axis ticks at multiples of 90 or 45
  degrees (finer only for a phase range under about 135 degrees);
* the legend is outside the axes (right of them in the figures made here).
"""

from __future__ import annotations

import unicodedata

import numpy as np

_PREFIXES = ((1e-12, "p"), (1e-9, "n"), (1e-6, "\N{MICRO SIGN}"), (1e-3, "m"), (1.0, ""),
             (1e3, "k"), (1e6, "M"), (1e9, "G"))

#: coverage factor of the uncertainty bands: 2 standard uncertainties of |H| and of arg H
#: (about 95 % of the errors of one component)
BAND_K = 2.0
#: the lower edge of a magnitude band where ``BAND_K`` uncertainties exceed |H|: this far
#: below |H| (the band would reach 0, minus infinity in dB)
BAND_FLOOR_DB = 40.0
#: engine flags that make a point hollow (not instrument events)
ENGINE_FLAGS = ("excess_scatter",)
#: marker sizes (points) of measured responses
MARKER = 2.6
#: the steps a phase axis may tick at (degrees), in order of preference, each with the
#: least number of ticks it must give: multiples of 90, then 45, coarser, then finer
_PHASE_STEPS = ((90.0, 4), (45.0, 3), (180.0, 3), (360.0, 3), (720.0, 3), (1440.0, 3),
                (30.0, 3), (15.0, 3), (10.0, 3), (5.0, 3), (2.0, 3), (1.0, 3), (0.5, 3),
                (0.2, 3), (0.1, 3), (0.05, 3), (0.02, 3), (0.01, 3))


def use_agg() -> None:
    """Draw with matplotlib's non-interactive Agg backend (files, no window)."""
    import matplotlib

    matplotlib.use("Agg")


def _phase_ticks(vmin: float, vmax: float) -> np.ndarray:
    """Ticks at the first step of :data:`_PHASE_STEPS` that puts its least number (and at
    most 10) of ticks in [vmin, vmax]: 90 degrees with 4, else 45 with 3, else coarser,
    else finer."""
    lo, hi = min(vmin, vmax), max(vmin, vmax)
    ticks = np.array([])
    for step, least in _PHASE_STEPS:
        ticks = np.arange(np.ceil(lo / step - 1e-9), np.floor(hi / step + 1e-9) + 1) * step
        if least <= ticks.size <= 10:
            return ticks
    from matplotlib.ticker import MaxNLocator   # a range under a few hundredths of a degree

    ticks = MaxNLocator(5).tick_values(lo, hi)
    return ticks[(ticks >= lo) & (ticks <= hi)]


def degree_locator():
    """Ticks at multiples of 90 degrees (of 45 on a narrower phase range, of 180, 360 on
    a wide one, finer only under about 90-135 degrees): at least three within the view,
    at most ten."""
    from matplotlib.ticker import Locator

    class PhaseLocator(Locator):
        def __call__(self):
            vmin, vmax = self.axis.get_view_interval()
            return self.tick_values(vmin, vmax)

        def tick_values(self, vmin, vmax):
            return _phase_ticks(vmin, vmax)

        def view_limits(self, vmin, vmax):
            return vmin, vmax

    return PhaseLocator()


def phase_axis(ax) -> None:
    """Degree ticks (:func:`degree_locator`) with plain labels on ``ax``'s y axis."""
    from matplotlib.ticker import FuncFormatter

    ax.yaxis.set_major_locator(degree_locator())
    ax.yaxis.set_major_formatter(
        FuncFormatter(lambda v, _: f"{v + 0.0:g}".replace("-", "\N{MINUS SIGN}")))


def _hz(v: float) -> str:
    return f"{v:g}" if v < 1e5 else f"{v:.0e}"


def frequency_axis(ax, axis: str = "x") -> None:
    """Decade ticks labelled plainly (``10``, ``100``, ``1000``) on a logarithmic axis,
    minor ticks at 2..9 of each decade; 2 and 5 labelled too when the view holds fewer
    than two decade ticks."""
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    a = ax.xaxis if axis == "x" else ax.yaxis
    a.set_major_locator(LogLocator(base=10.0, numticks=30))
    a.set_minor_locator(LogLocator(base=10.0, subs=tuple(range(2, 10)), numticks=30))
    a.set_major_formatter(FuncFormatter(lambda v, _: _hz(v)))
    lo, hi = (ax.get_xlim() if axis == "x" else ax.get_ylim())
    lo, hi = min(lo, hi), max(lo, hi)
    decades = 0
    if lo > 0:
        decades = int(np.floor(np.log10(hi) + 1e-9) - np.ceil(np.log10(lo) - 1e-9) + 1)
    if decades < 2:
        def minor(v, _):
            m = v / 10 ** np.floor(np.log10(v) + 1e-9)
            return _hz(v) if round(m) in (2, 5) and abs(m - round(m)) < 1e-6 else ""
        a.set_minor_formatter(FuncFormatter(minor))
    else:
        a.set_minor_formatter(NullFormatter())


def colours(n: int) -> list:
    """``n`` distinct colours: tab10 up to 10, then tab20 (its dark shades first), then
    evenly spaced along the turbo colormap."""
    import matplotlib

    if n <= 10:
        return list(matplotlib.colormaps["tab10"].colors[:n])
    if n <= 20:
        c = matplotlib.colormaps["tab20"].colors
        return list(c[0::2] + c[1::2])[:n]
    cmap = matplotlib.colormaps["turbo"]
    return [cmap(0.05 + 0.9 * i / (n - 1)) for i in range(n)]


def flag_masks(ds) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """``(hollow, events, event_names)`` of a measured sweep: points unsettled or flagged
    by the engine (``excess_scatter``), points during which an instrument event fired,
    and the names of the events that did."""
    n = len(ds)
    d = ds.diagnostics
    hollow = ~np.asarray(d.get("settled", np.ones(n, bool)), bool)
    events = np.zeros(n, bool)
    names = []
    for k, v in d.items():
        v = np.asarray(v)
        if k == "settled" or v.dtype != bool or v.shape != (n,):
            continue
        if k in ENGINE_FLAGS:
            hollow = hollow | v
        elif v.any():
            events = events | v
            names.append(k)
    return hollow, events, names


def band_db(value, u, k: float = BAND_K) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper edge in dB of ``|H| -+ k u_c``, ``u_c = u / sqrt 2`` the standard
    uncertainty of one component of ``H`` (of its magnitude); the lower edge no further
    than :data:`BAND_FLOOR_DB` below |H|."""
    mag = np.abs(np.asarray(value))
    du = k * np.asarray(u, float) / np.sqrt(2.0)
    floor = mag * 10.0 ** (-BAND_FLOOR_DB / 20.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        return 20 * np.log10(np.maximum(mag - du, floor)), 20 * np.log10(mag + du)


def band_deg(value, u, k: float = BAND_K) -> np.ndarray:
    """Half-width in degrees of the phase band, ``degrees(k u_c / |H|)``, at most 180."""
    with np.errstate(divide="ignore", invalid="ignore"):
        w = np.degrees(k * np.asarray(u, float) / np.sqrt(2.0) / np.abs(np.asarray(value)))
    return np.minimum(w, 180.0)


def draw_measured(ax_mag, ax_ph, f, value, u, phase_deg, ds, *, colour, label=None,
                  gid: str = "", band: bool = True, markers: bool = True,
                  lw: float = 1.2, masks=None) -> None:
    """One measured response on a magnitude (dB) and a phase (deg) axes: a line through
    its points, each point a filled marker, hollow where the point is unsettled or in
    excess scatter, ``x`` where an instrument event fired; its ``BAND_K``-uncertainty
    band. ``phase_deg`` is the (unwrapped) phase to draw; ``masks`` ``(hollow, events)``
    replaces the sweep's own (coinciding curves are marked once, by all their flags)."""
    f = np.asarray(f, float)
    mag = 20 * np.log10(np.abs(np.asarray(value)))
    ph = np.asarray(phase_deg, float)
    if masks is not None:
        hollow, events = (np.asarray(m, bool) for m in masks)
    elif ds is not None:
        hollow, events, _ = flag_masks(ds)
    else:
        hollow = events = np.zeros(f.size, bool)
    hollow = hollow & ~events
    clean = ~(hollow | events)
    style = dict(color=colour, lw=lw)
    mk = dict(marker="o", ms=MARKER, mfc=colour, mec=colour, mew=0.6,
              markevery=clean.nonzero()[0].tolist()) if markers else {}
    ax_mag.semilogx(f, mag, "-", label=label, gid=gid or None, **style, **mk)
    ax_ph.semilogx(f, ph, "-", gid=f"{gid}-phase" if gid else None, **style, **mk)
    if markers:
        for ax, y in ((ax_mag, mag), (ax_ph, ph)):
            if hollow.any():
                ax.plot(f[hollow], y[hollow], "o", color=colour, ms=MARKER + 0.4, mfc="white",
                        mec=colour, mew=0.8, zorder=3)
            if events.any():
                ax.plot(f[events], y[events], "x", ms=MARKER + 1.2, color=colour, mew=1.0,
                        zorder=3)
    if band and u is not None:
        u = np.asarray(u, float)
        if np.any(np.isfinite(u) & (u > 0)):
            lo, hi = band_db(value, u)
            w = band_deg(value, u)
            ax_mag.fill_between(f, lo, hi, color=colour, alpha=0.2, lw=0)
            ax_ph.fill_between(f, ph - w, ph + w, color=colour, alpha=0.2, lw=0)


def key_handles(measured: bool = True, styles=(), hollow: bool = False,
                events=()) -> tuple[list, list]:
    """Legend entries (black) that explain the line styles and markers drawn:
    ``styles`` are ``(linestyle, text)``; ``events`` the instrument events marked."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    h, t = [], []
    if measured:
        h.append(Line2D([], [], color="k", ls="-", marker="o", ms=MARKER, lw=1.2))
        t.append("measured")
        h.append(Patch(color="k", alpha=0.2, lw=0))
        t.append(f"\N{PLUS-MINUS SIGN}{BAND_K:g}u band")
    for ls, text in styles:
        h.append(Line2D([], [], color="k", ls=ls, lw=1.1))
        t.append(text)
    if hollow:
        h.append(Line2D([], [], ls="", marker="o", ms=MARKER + 0.4, mfc="white", mec="k"))
        t.append("unsettled or excess scatter")
    if events:
        h.append(Line2D([], [], ls="", marker="x", ms=MARKER + 1.2, color="k", mew=1.0))
        t.append(", ".join(e.replace("_", " ") for e in events))
    return h, t


#: legend labels longer than this are wrapped onto further lines
LEGEND_WRAP = 44
#: the widest share of its figure a legend right of the axes may take; a wider one widens
#: the figure
LEGEND_SHARE = 0.38


def outside_legend(fig, handles, labels, *, ax=None, title: str | None = None):
    """A legend outside the data: right of the axes (``fig.legend(loc="outside right
    upper")``) in a constrained-layout figure, else right of ``ax`` (anchored outside
    it). Long labels are wrapped; long legends get more columns, so none runs off the
    figure; a legend wider than :data:`LEGEND_SHARE` of a constrained-layout figure widens
    it, so the axes keep their width."""
    import textwrap

    if not handles:
        return None
    labels = [textwrap.fill(t, LEGEND_WRAP, subsequent_indent="  ") for t in labels]
    lines = sum(t.count("\n") + 1 for t in labels)
    height_pt = fig.get_figheight() * 72.0
    rows = max(4, int(height_pt / 13.5) - 3)   # "small" entries, about 13.5 pt each
    ncol = int(np.ceil(lines / rows))
    kw = dict(fontsize="small", ncol=ncol, frameon=False, title=title,
              title_fontsize="small", handlelength=2.4)
    from matplotlib.layout_engine import ConstrainedLayoutEngine

    if not isinstance(fig.get_layout_engine(), ConstrainedLayoutEngine):
        target = ax if ax is not None else fig.axes[0]
        return target.legend(handles, labels, loc="upper left", bbox_to_anchor=(1.02, 1.0),
                             borderaxespad=0.0, **kw)
    leg = fig.legend(handles, labels, loc="outside right upper", **kw)
    try:
        width_in = leg.get_window_extent(fig.canvas.get_renderer()).width / fig.dpi
    except (AttributeError, TypeError):   # a canvas without a renderer of its own
        return leg
    if width_in > LEGEND_SHARE * fig.get_figwidth():
        fig.set_figwidth(fig.get_figwidth() + width_in - LEGEND_SHARE * fig.get_figwidth()
                         + 0.6)
    return leg


def greek(name: str) -> str:
    """``alpha`` -> ``α`` (any Greek letter's name); other names unchanged."""
    try:
        return unicodedata.lookup(f"GREEK SMALL LETTER {name.upper()}")
    except KeyError:
        return name


def si_scale(unit: str, peak: float) -> tuple[float, str]:
    """Factor and prefixed unit that put ``peak`` (in ``unit``) in [1, 1000)."""
    simple = unit.isalpha() and unit not in ("dB",)
    if not simple or not (peak > 0 and np.isfinite(peak)):
        return 1.0, unit
    scale, prefix = _PREFIXES[0]
    for s, p in _PREFIXES:
        if peak >= s * (1 - 1e-12):
            scale, prefix = s, p
    return 1.0 / scale, prefix + unit


def quantity(value, unit: str = "") -> str:
    """A number with its SI-prefixed unit, three significant digits: ``0.003, "N"`` ->
    ``3 mN``; ``0`` -> ``0``."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.number)):
        return str(value)
    v = float(value)
    if v == 0 or not np.isfinite(v):
        return f"{v:g}"
    factor, u = si_scale(unit, abs(v))
    return f"{v * factor:.3g} {u}".strip()


#: two measured curves coincide (are drawn as one, with one legend entry) when their
#: magnitudes differ by at most this many dB and their phases by this many degrees at
#: every frequency: less than a line's width in a figure
COINCIDE_DB = 0.05
COINCIDE_DEG = 0.5


def coincide(a, b, names) -> bool:
    """True when sweeps ``a`` and ``b`` were measured at the same frequencies and every
    response of ``names`` that both hold agrees within :data:`COINCIDE_DB` and
    :data:`COINCIDE_DEG` (at least one response is compared)."""
    fa, fb = np.asarray(a.frequency_hz, float), np.asarray(b.frequency_hz, float)
    if fa.shape != fb.shape or fa.size == 0:
        return False
    ia, ib = np.argsort(fa, kind="stable"), np.argsort(fb, kind="stable")
    if not np.allclose(fa[ia], fb[ib], rtol=1e-9, atol=0.0):
        return False
    compared = 0
    for name in names:
        if name not in a.responses or name not in b.responses:
            continue
        va, vb = a.responses[name].value[ia], b.responses[name].value[ib]
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = va / vb
            ddb = np.abs(20 * np.log10(np.abs(ratio)))
            ddeg = np.abs(np.degrees(np.angle(ratio)))
        ok = np.isfinite(ddb) & np.isfinite(ddeg)
        if not ok.any() or np.max(ddb[ok]) > COINCIDE_DB or np.max(ddeg[ok]) > COINCIDE_DEG:
            return False
        compared += 1
    return compared > 0


def group_masks(datasets) -> tuple[np.ndarray, np.ndarray]:
    """``(hollow, events)`` of coinciding sweeps, point by point over all of them (the
    sweeps share their frequencies, :func:`coincide`): a point is marked by every flag
    any of them raised there."""
    order = [np.argsort(np.asarray(ds.frequency_hz, float), kind="stable") for ds in datasets]
    base = order[0]
    hollow = np.zeros(len(datasets[0]), bool)
    events = np.zeros(len(datasets[0]), bool)
    for ds, o in zip(datasets, order):
        h, e, _ = flag_masks(ds)
        # the point of ds at sorted position j is the first sweep's point base[j]
        hollow[base] |= h[o]
        events[base] |= e[o]
    return hollow, events


def coincident_groups(datasets, names) -> list[list[int]]:
    """Indices of ``datasets`` grouped by :func:`coincide` (with each group's first
    member), in order of first appearance."""
    groups: list[list[int]] = []
    for i, ds in enumerate(datasets):
        for g in groups:
            if coincide(datasets[g[0]], ds, names):
                g.append(i)
                break
        else:
            groups.append([i])
    return groups


def merged_label(labels) -> str:
    """One legend entry for coinciding curves: ``1 mN, α = 0`` and ``3 mN, α = 0`` ->
    ``1 mN / 3 mN, α = 0 (coincide)``; a label alone is returned as it is."""
    labels = list(labels)
    if len(labels) == 1:
        return labels[0]
    parts = [x.split(", ") for x in labels]
    if len({len(p) for p in parts}) == 1:
        cols = list(zip(*parts))
        text = ", ".join(" / ".join(dict.fromkeys(c)) for c in cols)
    else:
        text = " / ".join(labels)
    return f"{text} ({len(labels)}\N{NO-BREAK SPACE}coincide)"   # kept on one line
