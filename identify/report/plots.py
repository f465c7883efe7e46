"""Figures of measured and predicted responses, and of simulated time series.

Each function takes computed objects (``FRFDataset``, ``TimeSeries``) and optional
matplotlib axes, and returns what it drew, so users can build their own figures;
:func:`save_bode` and :func:`save_time_series` draw one into a file. matplotlib is
imported lazily, only by the drawing modules of :mod:`sinelab.identify.report`.
"""

from __future__ import annotations

from typing import Callable, Sequence

import numpy as np

from sinelab.identify.report._drawing import degree_locator, si_scale, use_agg


def bode(datasets: Sequence, responses: Sequence[str] | None = None, axes=None):
    """Bode magnitude (dB) and phase (deg) of the responses of every dataset.

    Parameters
    ----------
    datasets : sequence of FRFDataset
    responses : sequence of str, optional
        Response names to draw (default: every response of each dataset).
    axes : pair of matplotlib Axes, optional
        Magnitude and phase axes; a new figure is made when omitted.

    Returns
    -------
    axes : (Axes, Axes)
    curves : int
        Number of curves drawn.
    """
    import matplotlib.pyplot as plt

    if axes is None:
        fig, axes = plt.subplots(2, 1, sharex=True, figsize=(8, 6), constrained_layout=True)
    ax_mag, ax_ph = axes
    curves = 0
    units = set()
    for ds in datasets:
        ds = ds.by_frequency()     # an auto-resolution sweep is stored as measured
        names = list(responses) if responses else list(ds.responses)
        for name in names:
            r = ds.response(name)
            label = f"{ds.name}: {name} = {r.expression}" + (" (partial)" if ds.status != "complete" else "")
            style = "--" if ds.metadata.get("kind") == "prediction" else "-"
            (line,) = ax_mag.semilogx(ds.frequency_hz, r.mag_db, style, label=label)
            ax_ph.semilogx(ds.frequency_hz, unwrapped_phase_deg(r.value), style,
                           color=line.get_color())
            units.add(r.unit)
            unsettled = ~np.asarray(ds.diagnostics.get("settled", np.ones(len(ds), bool)), bool)
            if unsettled.any():
                ax_mag.semilogx(ds.frequency_hz[unsettled], r.mag_db[unsettled], "x",
                                color=line.get_color())
            curves += 1
    # one reference unit for the magnitude axis when every curve shares it
    unit = units.pop() if len(units) == 1 else ""
    ref = f" re 1 {unit}" if unit not in ("", "1") else ""
    ax_mag.set_ylabel(f"magnitude [dB{ref}]")
    ax_ph.set_ylabel("phase [deg]")
    ax_ph.set_xlabel("frequency [Hz]")
    ax_ph.yaxis.set_major_locator(degree_locator())
    for ax in axes:
        ax.grid(True, which="both", alpha=0.3)
    if curves:
        ax_mag.legend(fontsize="small")
    return axes, curves


def unwrapped_phase_deg(value) -> np.ndarray:
    """Phase in degrees, unwrapped along frequency, its first point in (-180, 180]."""
    ph = np.degrees(np.unwrap(np.angle(np.asarray(value))))
    return ph


#: image formats the savers accept
FORMATS = ("png", "svg", "pdf")


def save_bode(datasets: Sequence, output, responses=None,
              write: Callable | None = None) -> int:
    """Draw :func:`bode` into a new figure and save it; returns the number of curves."""
    fmt = image_format(output)
    use_agg()
    axes, curves = bode(datasets, responses)
    _save(axes[0].figure, output, fmt, write)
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
    _, labels = axes[0].get_legend_handles_labels()
    if labels:
        axes[0].legend(fontsize="small", loc="upper right")
    kind = sc.get("kind", "")
    axes[0].set_title(f"{ts.name}: {kind}" if kind else ts.name, fontsize="medium")
    return axes


def save_time_series(ts, output, channels: Sequence[str] | None = None,
                     write: Callable | None = None) -> int:
    """Draw :func:`time_series` into a new figure and save it; returns the number of panels."""
    fmt = image_format(output)
    use_agg()
    axes = time_series(ts, channels)
    _save(axes[0].figure, output, fmt, write)
    return len(axes)
