"""matplotlib helpers that the report's drawing modules share (a private module of the
subpackage: only :mod:`sinelab.identify.report.plots`,
:mod:`sinelab.identify.report.figures` and, for the SI prefixes of a levelled sweep's
label, :mod:`sinelab.identify.report.build` import it): the non-interactive backend, the
phase axis's ticks, SI prefixes for a channel's axis. matplotlib is imported lazily.
"""

from __future__ import annotations

import numpy as np

_PREFIXES = ((1e-12, "p"), (1e-9, "n"), (1e-6, "\N{MICRO SIGN}"), (1e-3, "m"), (1.0, ""),
             (1e3, "k"), (1e6, "M"), (1e9, "G"))


def use_agg() -> None:
    """Draw with matplotlib's non-interactive Agg backend (files, no window)."""
    import matplotlib

    matplotlib.use("Agg")


def degree_locator():
    """Ticks every 90 degrees, for a phase axis."""
    from matplotlib.ticker import MultipleLocator

    return MultipleLocator(90)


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
