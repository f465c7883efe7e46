"""Figures of measured and predicted responses, and of simulated time series.

Each function takes computed objects (``FRFDataset``, ``TimeSeries``) and optional
matplotlib axes, and returns what it drew, so users can build their own figures;
:func:`save_bode` and :func:`save_time_series` draw one into a file. matplotlib is
imported lazily, only by the drawing modules of :mod:`sinelab.identify.report`.
"""

from __future__ import annotations

from typing import Callable, Sequence

import numpy as np

from sinelab.identify.report._drawing import (coincident_groups, colours, draw_measured,
                                             flag_masks, frequency_axis, group_masks,
                                             key_handles, merged_label, outside_legend,
                                             phase_axis, si_scale, use_agg)

#: line styles of predictions by the suffix that pairs them with their measurement
#: ``NAME``: the describing-function prediction ``NAME-pred`` dashed, a fitted model's
#: curve ``NAME-fit`` dash-dot, the harmonic-balance prediction ``NAME-hb`` dotted
PREDICTION_STYLES = {"-pred": ("--", "predicted (dashed)"),
                     "-fit": ("-.", "fitted model (dash-dot)"),
                     "-hb": (":", "harmonic balance (dotted)")}


def _default_title(measured, predictions) -> str:
    every = list(measured) + list(predictions)
    names = [ds.name for ds in (measured or predictions)]
    camps = {str(ds.metadata.get("campaign", "")) for ds in every}
    if len(names) > 1 and len(camps) == 1 and "" not in camps:
        return f"campaign {camps.pop()}"
    if len(names) <= 3:
        return ", ".join(names)
    return f"{len(names)} sweeps: {names[0]} ... {names[-1]}"


def _pair_axes(n: int):
    """A new constrained-layout figure with ``n`` (magnitude, phase) pairs, sharing the
    frequency axis: one column for one pair, two up to four, then three."""
    import matplotlib.pyplot as plt

    ncols = 1 if n == 1 else 2 if n <= 4 else 3
    nrows = -(-n // ncols)
    fig = plt.figure(figsize=(6.2 * ncols + 2.6, 4.4 * nrows + 0.6), layout="constrained")
    gs = fig.add_gridspec(2 * nrows, ncols, height_ratios=[3, 2] * nrows)
    pairs, first = [], None
    for k in range(n):
        r, c = divmod(k, ncols)
        ax_m = fig.add_subplot(gs[2 * r, c], sharex=first)
        first = first or ax_m
        ax_p = fig.add_subplot(gs[2 * r + 1, c], sharex=first)
        pairs.append((ax_m, ax_p))
    return fig, pairs


def _as_pairs(axes, n: int):
    from sinelab.data.errors import ConfigError

    if len(axes) == 2 and not isinstance(axes[0], (list, tuple)):
        axes = [tuple(axes)]
    axes = [tuple(a) for a in axes]
    if len(axes) != n or any(len(a) != 2 for a in axes):
        raise ConfigError(f"axes: {len(axes)} (magnitude, phase) pairs given for {n} "
                          "responses (one pair per response and unit)")
    return axes


def bode(datasets: Sequence, responses: Sequence[str] | None = None, axes=None,
         title: str | None = None):
    """Bode magnitude (dB) and phase (deg) of the responses of every dataset: one
    (magnitude, phase) pair of axes per response (and unit), so no axis holds two units.

    Every measured sweep has its own colour, in every pair; a prediction paired with it
    (``NAME-pred``, ``NAME-fit``, ``NAME-hb`` beside ``NAME``; :data:`PREDICTION_STYLES`)
    is drawn in its colour, dashed (dash-dot, dotted); a prediction alone gets its own
    colour. Measured points carry markers (hollow: unsettled or excess scatter; ``x``:
    an instrument event such as track loss) and a band of two standard uncertainties of
    |H| and arg H. Sweeps that coincide within a line's width are drawn in one colour
    with one legend entry that says so. Curves are named by the parameters that vary
    between them (:func:`sinelab.identify.report.build.curve_labels`); the legend is
    outside the axes.

    Parameters
    ----------
    datasets : sequence of FRFDataset
    responses : sequence of str, optional
        Response names to draw (default: every response of each dataset); each dataset
        must hold them.
    axes : pair of Axes, or sequence of pairs, optional
        A (magnitude, phase) pair per response drawn; a new figure is made when omitted.
    title : str, optional
        The figure's title (default: the campaign's name, else the sweeps' names).

    Returns
    -------
    axes : list of (Axes, Axes)
        One (magnitude, phase) pair per response, in the order drawn.
    curves : int
        Number of curves drawn (one per dataset and response).
    """
    from sinelab.data.store import PREDICTION_SUFFIX
    from sinelab.identify.report.build import curve_labels

    datasets = [ds.by_frequency() for ds in datasets]   # auto resolution: stored as measured
    names = list(responses) if responses else None
    if names:
        for ds in datasets:
            for name in names:
                ds.response(name)   # a clear error for a response a sweep does not hold
    keys: list[tuple[str, str]] = []   # (response, unit), one pair of axes each
    for ds in datasets:
        for name in (names or list(ds.responses)):
            key = (name, ds.responses[name].unit)
            if key not in keys:
                keys.append(key)
    by_name = {ds.name: ds for ds in datasets}
    styles = {**PREDICTION_STYLES, PREDICTION_SUFFIX: PREDICTION_STYLES["-pred"]}

    def owner(ds):
        """The measured sweep a prediction belongs to, and the prediction's suffix."""
        for sfx in styles:
            if ds.name.endswith(sfx) and ds.name[:-len(sfx)] in by_name and \
                    by_name[ds.name[:-len(sfx)]].metadata.get("kind") != "prediction":
                return by_name[ds.name[:-len(sfx)]], sfx
        return None, ""

    measured = [ds for ds in datasets if ds.metadata.get("kind") != "prediction"]
    paired = [(ds, *owner(ds)) for ds in datasets if ds.metadata.get("kind") == "prediction"]
    alone = [ds for ds, m, _ in paired if m is None]
    drawn_names = [k[0] for k in keys]
    groups = coincident_groups(measured, drawn_names)
    labels = curve_labels(measured) if measured else []
    palette = colours(len(groups) + len(alone))
    colour_of = {}
    entries = []   # (colour, label, solid)
    for g, c in zip(groups, palette):
        for i in g:
            colour_of[measured[i].name] = c
        text = merged_label([labels[i] for i in g])
        if any(measured[i].status != "complete" for i in g):
            text += " (partial)"
        entries.append((c, text, True))
    for ds, c in zip(alone, palette[len(groups):]):
        colour_of[ds.name] = c
        entries.append((c, ds.name + " (prediction)", False))

    made = axes is None
    if made:
        fig, pairs = _pair_axes(max(len(keys), 1))
    else:
        pairs = _as_pairs(axes, len(keys))
        fig = pairs[0][0].figure
    curves = 0
    used_styles, hollow_any, events = {}, False, []
    for (name, unit), (ax_mag, ax_ph) in zip(keys, pairs):
        expr = ""
        for g in groups:
            members = [measured[i] for i in g if name in measured[i].responses
                       and measured[i].responses[name].unit == unit]
            masks = group_masks(members) if len(members) > 1 else None
            for k, ds in enumerate(members):
                r = ds.responses[name]
                expr = expr or r.expression
                ph = unwrapped_phase_deg(r.value)
                # coinciding sweeps: one set of markers, by the flags of all of them
                draw_measured(ax_mag, ax_ph, ds.frequency_hz, r.value, r.uncertainty, ph, ds,
                              colour=colour_of[ds.name], gid=f"measured|{ds.name}|{name}",
                              markers=k == 0, masks=masks)
                hollow, ev, ev_names = flag_masks(ds)
                hollow_any |= bool(hollow.any())
                events += [e for e in ev_names if e not in events]
                curves += 1
        for ds, m, sfx in paired:
            if name not in ds.responses or ds.responses[name].unit != unit:
                continue
            r = ds.responses[name]
            expr = expr or r.expression
            ls = styles[sfx][0] if m is not None else "--"
            used_styles[ls] = styles[sfx][1] if m is not None else "predicted (dashed)"
            ph = unwrapped_phase_deg(r.value)
            if m is not None and name in m.responses and len(ph) and len(m):
                # the branch of the measured curve's phase at the first point
                ref = unwrapped_phase_deg(m.responses[name].value)
                ph = ph + 360.0 * np.round((ref[0] - ph[0]) / 360.0)
            colour = colour_of[m.name if m is not None else ds.name]
            ax_mag.semilogx(ds.frequency_hz, r.mag_db, ls, color=colour, lw=1.1,
                            gid=f"predicted|{ds.name}|{name}")
            ax_ph.semilogx(ds.frequency_hz, ph, ls, color=colour, lw=1.1,
                           gid=f"predicted|{ds.name}|{name}-phase")
            curves += 1
        ref = f" re 1 {unit}" if unit not in ("", "1") else ""
        ax_mag.set_title(f"{name} = {expr}" if expr else name, fontsize="medium")
        ax_mag.set_ylabel(f"|{name}| [dB{ref}]")
        ax_ph.set_ylabel(f"arg {name} [deg]")
        ax_ph.set_xlabel("frequency [Hz]")
        ax_mag.tick_params(labelbottom=False)
        for ax in (ax_mag, ax_ph):
            ax.grid(True, which="major", alpha=0.35)
            ax.grid(True, which="minor", alpha=0.12)
            ax.margins(x=0.02)
        phase_axis(ax_ph)
    for ax_mag, ax_ph in pairs:
        frequency_axis(ax_ph)
    if title is not None or made:
        fig.suptitle(title if title is not None else _default_title(measured, alone),
                     fontsize="large")
    if curves:
        from matplotlib.lines import Line2D

        handles = [Line2D([], [], color=c, ls="-" if solid else "--",
                          marker="o" if solid else None, ms=3.0, lw=1.2)
                   for c, _, solid in entries]
        kh, kt = key_handles(measured=bool(measured),
                             styles=[(ls, t) for ls, t in used_styles.items()],
                             hollow=hollow_any, events=events)
        outside_legend(fig, handles + kh, [t for _, t, _ in entries] + kt, ax=pairs[0][0])
    return pairs, curves


def unwrapped_phase_deg(value) -> np.ndarray:
    """Phase in degrees, unwrapped along frequency, its first point in (-180, 180]."""
    ph = np.degrees(np.unwrap(np.angle(np.asarray(value))))
    return ph


#: image formats the savers accept
FORMATS = ("png", "svg", "pdf")


def save_bode(datasets: Sequence, output, responses=None,
              write: Callable | None = None, title: str | None = None) -> int:
    """Draw :func:`bode` into a new figure and save it; returns the number of curves.
    ``title`` is the figure's (default: the campaign's name, else the sweeps')."""
    fmt = image_format(output)
    use_agg()
    pairs, curves = bode(datasets, responses, title=title)
    _save(pairs[0][0].figure, output, fmt, write)
    return curves


def image_format(output, parameter: str = "output") -> str:
    """The image format of a file name (``"png"``, ``"svg"``, ``"pdf"``), or a ConfigError
    naming ``parameter`` (the caller's name for ``output``)."""
    from sinelab.data.errors import ConfigError

    fmt = str(output).rsplit(".", 1)[-1].lower() if "." in str(output) else ""
    if fmt not in FORMATS:
        raise ConfigError(f"{parameter} = {str(output)!r}: the image format must be one of "
                          + ", ".join("." + f for f in FORMATS))
    return fmt


def _save(fig, output, fmt: str, write: Callable | None) -> None:
    import matplotlib.pyplot as plt

    try:
        if write is None:
            fig.savefig(output, format=fmt, dpi=120)
        else:
            write(output, lambda path: fig.savefig(path, format=fmt, dpi=120))
    finally:
        plt.close(fig)


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Start and end (exclusive) indices of the runs of True in ``mask``."""
    m = np.concatenate(([False], np.asarray(mask, bool), [False]))
    d = np.flatnonzero(np.diff(m.astype(np.int8)))
    return list(zip(d[::2], d[1::2]))


def time_series(ts, channels: Sequence[str] | None = None, axes=None):
    """One panel per channel of a simulation against time, sharing the time axis.

    Time is in ms when the record is at most 0.5 s long; each channel is scaled by an SI
    prefix (``e [nm]``). The scenario's window (the black dot's defect, the shock's pulse)
    is shaded grey, samples where an instrument flag fired in colour.

    Parameters
    ----------
    ts : TimeSeries
    channels : sequence of str, optional
        Channels to draw, in this order (default: every recorded channel).
    axes : sequence of matplotlib Axes, optional
        One per channel; a new figure is made when omitted.

    Returns
    -------
    axes : list of Axes
    """
    import matplotlib.pyplot as plt

    names = list(channels) if channels else list(ts.channels)
    for name in names:
        ts.channel(name)  # a clear error for a name the simulation does not hold
    if axes is None:
        _, axes = plt.subplots(len(names), 1, sharex=True, squeeze=False,
                               figsize=(8, 1.2 + 1.5 * len(names)), constrained_layout=True)
        axes = list(axes[:, 0])
    axes = list(np.atleast_1d(axes))
    if len(axes) != len(names):
        from sinelab.data.errors import ConfigError

        raise ConfigError(f"axes: {len(axes)} given for {len(names)} channels")
    t = ts.time_s
    span = float(t[-1] - t[0]) if len(t) > 1 else 0.0
    t_scale, t_unit = (1e3, "ms") if span <= 0.5 else (1.0, "s")
    sc = ts.scenario
    window = None
    if sc.get("kind") == "black-dot":
        window = (sc["start_s"], sc["start_s"] + sc["length_s"], "defect (e reads 0)")
    elif sc.get("kind") == "shock":
        window = (sc["start_s"], sc["start_s"] + sc["width_s"], "pulse")
    colours = ("tab:red", "tab:orange", "tab:purple", "tab:brown")
    for ax, name in zip(axes, names):
        y = ts.channels[name]
        factor, unit = si_scale(ts.units.get(name, ""), float(np.max(np.abs(y))))
        ax.plot(t * t_scale, y * factor, lw=0.9)
        ax.set_ylabel(f"{name} [{unit}]" if unit else name)
        ax.grid(True, alpha=0.3)
        if window is not None:
            ax.axvspan(window[0] * t_scale, window[1] * t_scale, color="0.6", alpha=0.3,
                       lw=0, label=window[2])
        dt = 1.0 / ts.sample_rate_hz
        for (flag, mask), colour in zip(ts.flags.items(), colours):
            for i, (k0, k1) in enumerate(_runs(mask)):
                ax.axvspan(t[k0] * t_scale, (t[k1 - 1] + dt) * t_scale, color=colour,
                           alpha=0.25, lw=0, label=flag if i == 0 else None)
    axes[-1].set_xlabel(f"time [{t_unit}]")
    legend_outside_axes(axes)
    kind = sc.get("kind", "")
    axes[0].set_title(f"{ts.name}: {kind}" if kind else ts.name, fontsize="medium")
    return axes


def legend_outside_axes(axes) -> None:
    """One legend for the labelled artists of every axes in ``axes`` (each label once),
    outside the data (:func:`~sinelab.identify.report._drawing.outside_legend`); an
    earlier one is replaced."""
    handles, labels = [], []
    for ax in axes:
        for h, t in zip(*ax.get_legend_handles_labels()):
            if t not in labels and not t.startswith("_"):
                handles.append(h)
                labels.append(t)
    fig = axes[0].figure
    for leg in list(fig.legends):
        leg.remove()
    for ax in axes:
        if ax.get_legend() is not None:
            ax.get_legend().remove()
    outside_legend(fig, handles, labels, ax=axes[0])


def save_time_series(ts, output, channels: Sequence[str] | None = None,
                     write: Callable | None = None) -> int:
    """Draw :func:`time_series` into a new figure and save it; returns the number of panels."""
    fmt = image_format(output)
    use_agg()
    axes = time_series(ts, channels)
    _save(axes[0].figure, output, fmt, write)
    return len(axes)
