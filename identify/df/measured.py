"""The measured describing function of a loop's nonlinearity, from its input and output
channels, against the theoretical one.

Where the nonlinearity's input is nearly sinusoidal the describing function is exact for
the fundamental, so the two agree (on the simulated CD drive within 0.6 % below an input
THD of 0.05); the further the input is from a sine, the more they differ (about 6 THD^2:
7 % at THD 0.11), which is why :func:`sinelab.identify.compare.df_validity` marks points
above a THD of 0.1.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sinelab.data.errors import ConfigError
from sinelab.data.frf import FRFDataset

from sinelab.identify.compare import DF_THD_MAX, check_thd_max, dataset_channel, quality_flags


@dataclass(frozen=True, eq=False)
class DFError:
    """A measured describing function against the closed form ``N(a)``.

    Attributes
    ----------
    amplitude : ndarray, shape (n,)
        Amplitude of the nonlinearity's input, its unit.
    measured, predicted : ndarray, complex, shape (n,)
        Measured ``N`` and the nonlinearity's ``describing_function(amplitude)``.
    error : ndarray, complex, shape (n,)
        ``measured - predicted``.
    abs_error : ndarray, shape (n,)
        ``|error|``.
    relative_error : ndarray, shape (n,)
        ``|error| / |predicted|`` (NaN where ``predicted`` is 0, e.g. inside a dead zone).
    uncertainty : ndarray, shape (n,)
        Standard uncertainty of ``error`` (complex, both components): the measured
        ``N``'s and the amplitude's through ``dN/da``, as given (NaN when neither was).
    """

    amplitude: np.ndarray
    measured: np.ndarray
    predicted: np.ndarray
    error: np.ndarray
    abs_error: np.ndarray
    relative_error: np.ndarray
    uncertainty: np.ndarray


def df_error(amplitude, N_measured, nonlinearity, *, uncertainty=None,
             amplitude_uncertainty=None) -> DFError:
    """Compare a measured describing function with the nonlinearity's closed form.

    Parameters
    ----------
    amplitude : array_like, shape (n,)
        Amplitude ``a`` of the nonlinearity's (fundamental) input.
    N_measured : array_like, complex, shape (n,)
        Measured describing function at those amplitudes (:func:`measured_df`).
    nonlinearity : Nonlinearity
        Anything with ``describing_function(a)`` (``sinelab.instruments.models``).
    uncertainty : array_like, shape (n,), optional
        Standard uncertainty of ``N_measured``.
    amplitude_uncertainty : array_like, shape (n,), optional
        Standard uncertainty of ``amplitude``; propagated through ``dN/da`` (central
        difference, step ``1e-6 a``), taken as independent of ``uncertainty``.
    """
    a = np.asarray(amplitude, dtype=float)
    nm = np.asarray(N_measured, dtype=complex)
    if a.shape != nm.shape:
        raise ConfigError(f"df_error: amplitude has shape {a.shape}, N_measured {nm.shape}; "
                          "they must be equal")
    if not hasattr(nonlinearity, "describing_function"):
        raise ConfigError(f"df_error: nonlinearity = {nonlinearity!r} has no "
                          "describing_function(a)")
    pred = np.asarray(nonlinearity.describing_function(a), dtype=complex)
    err = nm - pred
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = np.where(np.abs(pred) > 0, np.abs(err) / np.abs(pred), np.nan)
    var = np.zeros(a.shape)
    given = False
    if uncertainty is not None:
        var = var + np.broadcast_to(np.asarray(uncertainty, dtype=float), a.shape) ** 2
        given = True
    if amplitude_uncertainty is not None:
        h = 1e-6 * a
        with np.errstate(divide="ignore", invalid="ignore"):
            slope = (np.asarray(nonlinearity.describing_function(a + h), dtype=complex)
                     - np.asarray(nonlinearity.describing_function(a - h), dtype=complex)) / (2 * h)
        ua = np.broadcast_to(np.asarray(amplitude_uncertainty, dtype=float), a.shape)
        var = var + np.abs(slope) ** 2 * ua ** 2
        given = True
    u = np.sqrt(var) if given else np.full(a.shape, np.nan)
    return DFError(amplitude=a.copy(), measured=nm.copy(), predicted=pred, error=err,
                   abs_error=np.abs(err), relative_error=rel, uncertainty=u)


@dataclass(frozen=True, eq=False)
class MeasuredDF:
    """The describing function measured at each point of a sweep.

    Attributes
    ----------
    input, output : str
        The nonlinearity's input and output channels.
    frequency_hz : ndarray, shape (n,)
    amplitude : ndarray, shape (n,)
        ``|Z_in,1|``, peak amplitude of the input's fundamental, input unit.
    amplitude_uncertainty : ndarray, shape (n,)
        Its standard uncertainty (one component of the phasor's, ``u / sqrt 2``).
    value : ndarray, complex, shape (n,)
        ``N = Z_out,1 / Z_in,1``, output unit per input unit.
    uncertainty : ndarray, shape (n,)
        Standard uncertainty of ``N``, first order from the two channels' joint covariance
        where the file has it (they share the noise of the input), else with their errors
        taken as independent (:meth:`sinelab.data.frf.FRFDataset.ratio`).
    input_thd : ndarray, shape (n,)
        THD of the input channel.
    thd_max : float
    valid : ndarray of bool, shape (n,)
        ``input_thd < thd_max``: the input is close enough to a sine for ``N(a)`` to hold.
    flagged : ndarray of bool, shape (n,)
        Unsettled or any flag (:func:`quality_flags`).
    """

    input: str
    output: str
    frequency_hz: np.ndarray
    amplitude: np.ndarray
    amplitude_uncertainty: np.ndarray
    value: np.ndarray
    uncertainty: np.ndarray
    input_thd: np.ndarray
    thd_max: float
    valid: np.ndarray
    flagged: np.ndarray

    def error(self, nonlinearity) -> DFError:
        """:func:`df_error` with this measurement's uncertainties."""
        return df_error(self.amplitude, self.value, nonlinearity, uncertainty=self.uncertainty,
                        amplitude_uncertainty=self.amplitude_uncertainty)


def measured_df(dataset: FRFDataset, input: str = "phi_in", output: str = "phi_out", *,
                thd_max: float = DF_THD_MAX) -> MeasuredDF:
    """The describing function measured from the nonlinearity's input and output channels.

    Parameters
    ----------
    dataset : FRFDataset
        A measured sweep recording both channels (the simulated loops record ``phi_in``
        and ``phi_out``).
    input, output : str
        Channel names.
    thd_max : float
        THD limit of the input for :attr:`MeasuredDF.valid` (default 0.1).
    """
    thd_max = check_thd_max(thd_max)
    cin = dataset_channel(dataset, input, "input")
    cout = dataset_channel(dataset, output, "output")
    n, un = dataset.ratio(output, input)
    thd = np.asarray(cin.thd, dtype=float).copy()
    with np.errstate(invalid="ignore"):
        valid = thd < thd_max
    flagged = np.zeros(len(dataset), dtype=bool)
    for v in quality_flags(dataset).values():
        flagged |= v
    return MeasuredDF(
        input=input, output=output, frequency_hz=np.asarray(dataset.frequency_hz, float).copy(),
        amplitude=np.abs(cin.phasor[:, 0]),
        amplitude_uncertainty=np.asarray(cin.uncertainty[:, 0], float) / np.sqrt(2.0),
        value=np.asarray(n, dtype=complex), uncertainty=np.asarray(un, dtype=float),
        input_thd=thd, thd_max=thd_max, valid=valid, flagged=flagged)
