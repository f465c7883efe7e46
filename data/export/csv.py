"""One sweep as a CSV file: a header row, then a row per point in frequency order.

Columns: ``frequency_hz`` [Hz], then per response ``R``: ``R_re``, ``R_im`` (the complex
response, in the response's unit), ``R_mag_db`` [dB], ``R_phase_deg`` [deg, wrapped to
(-180, 180]]; with ``uncertainty=True`` also ``R_u`` (standard uncertainty of the complex
value, both components together, the response's unit), ``R_mag_db_u`` [dB] and
``R_phase_deg_u`` [deg] (one component, see :class:`sinelab.data.frf.ResponseData`).
Numbers carry 10 significant digits.
"""

from __future__ import annotations

import os

__all__ = ["write_csv"]


def write_csv(dataset, path: str | os.PathLike, *, uncertainty: bool = False) -> None:
    """Write one :class:`~sinelab.data.frf.FRFDataset` to ``path`` (replaced in one piece,
    :func:`sinelab.data.atomic.atomic_path`)."""
    import pandas as pd

    from sinelab.data.atomic import atomic_path

    ds = dataset.by_frequency()   # auto resolution: stored as measured
    cols = {"frequency_hz": ds.frequency_hz}
    for r in ds.responses.values():
        cols[f"{r.name}_re"] = r.value.real
        cols[f"{r.name}_im"] = r.value.imag
        cols[f"{r.name}_mag_db"] = r.mag_db
        cols[f"{r.name}_phase_deg"] = r.phase_deg
        if uncertainty:
            cols[f"{r.name}_u"] = r.uncertainty
            cols[f"{r.name}_mag_db_u"] = r.mag_db_uncertainty
            cols[f"{r.name}_phase_deg_u"] = r.phase_deg_uncertainty
    frame = pd.DataFrame(cols)
    with atomic_path(path, parameter="path") as tmp:
        frame.to_csv(tmp, index=False, float_format="%.10g")
