"""Figures of measured and predicted responses.

Each function takes computed objects (``FRFDataset``) and optional matplotlib axes, and
returns what it drew, so users can build their own figures. matplotlib is imported here
and in the report module only, lazily.
"""

from __future__ import annotations

from typing import Callable, Sequence

import numpy as np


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
    for ds in datasets:
        names = list(responses) if responses else list(ds.responses)
        for name in names:
            r = ds.response(name)
            label = f"{ds.name}: {name} = {r.expression}" + (" (partial)" if ds.status != "complete" else "")
            style = "--" if ds.metadata.get("kind") == "prediction" else "-"
            (line,) = ax_mag.semilogx(ds.frequency_hz, r.mag_db, style, label=label)
            ax_ph.semilogx(ds.frequency_hz, r.phase_deg, style, color=line.get_color())
            unsettled = ~np.asarray(ds.diagnostics.get("settled", np.ones(len(ds), bool)), bool)
            if unsettled.any():
                ax_mag.semilogx(ds.frequency_hz[unsettled], r.mag_db[unsettled], "x",
                                color=line.get_color())
            curves += 1
    unit = ""
    if datasets and datasets[0].responses:
        first = next(iter(datasets[0].responses.values()))
        unit = f" re 1 {first.unit}" if first.unit not in ("", "1") else ""
    ax_mag.set_ylabel(f"magnitude [dB{unit}]")
    ax_ph.set_ylabel("phase [deg]")
    ax_ph.set_xlabel("frequency [Hz]")
    ax_ph.set_yticks(np.arange(-180, 181, 90))
    for ax in axes:
        ax.grid(True, which="both", alpha=0.3)
    if curves:
        ax_mag.legend(fontsize="small")
    return axes, curves


#: image formats the savers accept
FORMATS = ("png", "svg", "pdf")


def save_bode(datasets: Sequence, output, responses=None,
              write: Callable | None = None) -> int:
    """Draw :func:`bode` into a new figure and save it; returns the number of curves."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from sinelab.data.errors import ConfigError

    fmt = str(output).rsplit(".", 1)[-1].lower() if "." in str(output) else ""
    if fmt not in FORMATS:
        raise ConfigError(f"--output {output}: the image format must be one of "
                          + ", ".join("." + f for f in FORMATS))
    axes, curves = bode(datasets, responses)
    fig = axes[0].figure
    try:
        if write is None:
            fig.savefig(output, format=fmt, dpi=120)
        else:
            write(output, lambda path: fig.savefig(path, format=fmt, dpi=120))
    finally:
        plt.close(fig)
    return curves
