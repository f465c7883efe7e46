"""Hand sinelab responses to python-control and back.

python-control's :class:`control.FrequencyResponseData` holds a response on a grid of
angular frequencies ``omega`` in rad/s (``FrequencyResponseData(response, omega)``, omega
strictly increasing); sinelab keeps ``frequency_hz``. :func:`to_frd` converts one response of
an :class:`~sinelab.data.frf.FRFDataset` (measured or predicted), so python-control's
margins, Nyquist plots and describing-function analysis can run on measured data;
:func:`from_frd` converts back. python-control is optional and imported only inside these
functions (sinelab's ``control`` extra: ``pip install -e ".[control]"``).

**Uncertainty.** An FRD has no place for it, and an attribute set on one would not
survive python-control's arithmetic (``frd * 2`` is a new FRD). So it travels beside the
FRD: ``to_frd(ds, with_uncertainty=True)`` returns ``(frd, u)``, ``u`` the standard
uncertainty of each point in the FRD's order (increasing ``omega``, the points dropped by
``dropna`` left out), in the response's unit; ``from_frd(frd, uncertainty=u)`` puts it
back into the :class:`~sinelab.data.frf.ResponseData`.
"""

from __future__ import annotations

import numpy as np

from sinelab.data.errors import ConfigError, MissingDependencyError, require
from sinelab.data.frf import FRFDataset, ResponseData, ResponseSpec

__all__ = ["MissingDependencyError", "from_frd", "to_frd"]


def _labels(resp: ResponseData) -> dict:
    """``inputs``/``outputs`` keywords from a response expression ``[-]num/den``."""
    try:
        spec = ResponseSpec(resp.name, resp.expression)
    except ConfigError:
        return {}  # no (or no parseable) expression: python-control's default labels
    return {"inputs": [spec.denominator], "outputs": [spec.numerator]}


def to_frd(dataset: FRFDataset, response: str | None = None, *, name: str | None = None,
           dropna: bool = False, with_uncertainty: bool = False):
    """One response of a dataset as a python-control ``FrequencyResponseData``.

    Parameters
    ----------
    dataset : FRFDataset
        A measured sweep (read from a store) or a predicted one.
    response : str, optional
        Response name; may be omitted when the dataset has exactly one.
    name : str, optional
        System name; default the response's name. Input and output labels are the
        denominator and numerator channels of the response's expression (``"-o/u"``:
        input ``u``, output ``o``; the sign is in the data).
    dropna : bool
        Leave out points whose frequency or response is not finite (a partial sweep);
        by default they are an error.
    with_uncertainty : bool
        Also return the response's standard uncertainty (an FRD has no place for it).

    Returns
    -------
    control.FrequencyResponseData
        SISO, continuous time, ``omega = 2 pi frequency_hz`` (rad/s) in increasing order,
        the complex response unchanged. An auto-resolution sweep (stored in measured
        order) comes out sorted too.
    ndarray, shape (n,)
        With ``with_uncertainty``: the standard uncertainty ``sqrt(E|H_est - H|^2)`` of
        each point of the FRD (same order), in the response's unit; NaN where the sweep
        has none (a prediction).

    Raises
    ------
    MissingDependencyError
        python-control is not installed.
    ConfigError
        Unknown or ambiguous response, non-finite points (without ``dropna``), repeated
        frequencies (e.g. a sweep over amplitude at one frequency), or no points.
    """
    control = require("control", "control", "to_frd")
    if not isinstance(dataset, FRFDataset):
        raise ConfigError(f"dataset = {type(dataset).__name__}: must be an FRFDataset")
    if response is None:
        if len(dataset.responses) != 1:
            raise ConfigError(
                f"response: sweep {dataset.name!r} has {len(dataset.responses)} responses ("
                + (", ".join(dataset.responses) or "none") + "); name the one to convert")
        response = next(iter(dataset.responses))
    resp = dataset.response(response)
    f = np.asarray(dataset.frequency_hz, dtype=float)
    h = np.asarray(resp.value, dtype=complex)
    u = (np.full(f.shape, np.nan) if resp.uncertainty is None
         else np.asarray(resp.uncertainty, dtype=float))
    finite = np.isfinite(f) & np.isfinite(h)
    if not finite.all():
        if not dropna:
            raise ConfigError(
                f"response {resp.name!r}: {int((~finite).sum())} of {f.size} points are not "
                "finite (unmeasured?); pass dropna=True to leave them out")
        f, h, u = f[finite], h[finite], u[finite]
    if f.size == 0:
        raise ConfigError(f"response {resp.name!r}: no points to convert")
    order = np.argsort(f, kind="stable")
    f, h, u = f[order], h[order], u[order]
    if np.any(np.diff(f) <= 0):
        i = int(np.flatnonzero(np.diff(f) <= 0)[0])
        raise ConfigError(
            f"frequency_hz = {f[i]!r} occurs more than once in sweep {dataset.name!r}: an "
            "FRD needs one response per frequency")
    frd = control.FrequencyResponseData(h, 2.0 * np.pi * f, name=name or resp.name,
                                        **_labels(resp))
    return (frd, u) if with_uncertainty else frd


def from_frd(frd, *, uncertainty=None, name: str | None = None, unit: str = "1"):
    """Frequencies and a sinelab response from a SISO python-control FRD.

    Parameters
    ----------
    frd : control.FrequencyResponseData
        Single input, single output.
    uncertainty : array_like, shape (n,), optional
        Standard uncertainty of each point of the FRD (in its order, the response's unit):
        the second value of ``to_frd(..., with_uncertainty=True)``. Default NaN (an FRD
        carries none).
    name : str, optional
        Response name; default the FRD's system name.
    unit : str
        Unit of the response (an FRD carries none).

    Returns
    -------
    frequency_hz : ndarray, shape (n,)
        ``omega / (2 pi)``, Hz.
    response : ResponseData
        ``value`` the complex response, shape (n,); ``expression`` ``"output/input"`` from
        the FRD's signal labels; ``uncertainty`` the one given, else NaN.

    Raises
    ------
    MissingDependencyError
        python-control is not installed.
    ConfigError
        ``frd`` is not an FRD, or not SISO; ``uncertainty`` not of the FRD's length or
        negative.
    """
    control = require("control", "control", "from_frd")
    if not isinstance(frd, control.FrequencyResponseData):
        raise ConfigError(f"frd = {type(frd).__name__}: must be a "
                          "control.FrequencyResponseData")
    if (frd.noutputs, frd.ninputs) != (1, 1):
        raise ConfigError(f"frd: must be SISO; it has {frd.noutputs} outputs and "
                          f"{frd.ninputs} inputs (select one with frd[i, j])")
    omega = np.array(frd.omega, dtype=float)
    value = np.array(frd.frdata[0, 0, :], dtype=complex)
    if uncertainty is None:
        u = np.full(value.shape, np.nan)
    else:
        u = np.array(uncertainty, dtype=float)
        if u.shape != value.shape:
            raise ConfigError(f"uncertainty: shape {u.shape} must be the FRD's {value.shape} "
                              "(one standard uncertainty per frequency, in its order)")
        if np.any(u < 0):
            raise ConfigError(f"uncertainty = {u[u < 0][0]!r}: a standard uncertainty must "
                              "be >= 0 (or NaN)")
    resp = ResponseData(name=name or frd.name,
                        expression=f"{frd.output_labels[0]}/{frd.input_labels[0]}",
                        unit=unit, value=value, uncertainty=u)
    return omega / (2.0 * np.pi), resp
