"""Measured versus predicted frequency responses, and where the describing function holds.

:func:`compare` sets a measured sweep against a prediction (any two
:class:`~sinelab.data.frf.FRFDataset`, usually ``kind = "measurement"`` and
``kind = "prediction"``) response by response:

* per point, the magnitude difference ``measured - predicted`` in dB and the phase
  difference in degrees wrapped to (-180, 180], with their standard uncertainties from the
  *measured* uncertainty (:attr:`ResponseData.mag_db_uncertainty` and
  :attr:`ResponseData.phase_deg_uncertainty`; the prediction is taken as exact, its own
  uncertainty, if any, is not used);
* summaries per curve and per frequency band (decades by default): worst and median
  ``|dB|`` and ``|deg|``, how many points entered them, and how many were flagged, outside
  the describing function's validity, or had no prediction.

**Frequencies.** When every measured frequency has a predicted one within 1e-9 relative
(the prediction of the same config, or on a finer grid holding the measured one), the
comparison is point by point (``method = "pointwise"``). Otherwise the prediction is
interpolated (``method = "interpolated"``), linearly in log-frequency, on its magnitude
in dB and on its *unwrapped* phase: exact for a response ``(f/f0)^(a + jb)``, a fair
model of a Bode plot between two points, and free of the cancellation that interpolating
real and imaginary parts suffers near a resonance. Unwrapping assumes the predicted phase
moves less than 180 deg between neighbouring predicted points (predict densely enough).
Measured points outside the predicted range, or next to a predicted point that is not
finite, get no prediction (NaN): the prediction is never extrapolated.

**Flagged points.** A measured point is flagged when it is unsettled
(``diagnostics["settled"]`` false) or any boolean instrument or engine flag is set
(``track_loss``, ``saturated``, ``excess_scatter``, ...). By default flagged points are
left out of the worst and median values and counted (``n_flagged``);
``exclude_flagged=False`` keeps them in, ``ignore_flags`` names flags that do not count.

**Describing-function validity.** The describing function is the gain of the *first
harmonic* for a *sinusoidal* input. Where the nonlinearity's measured input carries
harmonics, the prediction's premise fails, so each point is marked valid when the THD of
the nonlinearity's input channel (``"phi_in"`` if recorded, else ``"e"``, or
``df_channel``) is below ``thd_max`` (default 0.1). Why 0.1: on the simulated CD drive
(dead zone, alpha = 10, delta = 20 nm, 3 mN) the measured ``N = W1/E1`` differs from
``N(|E1|)`` by 0.6 % at THD 0.03, 2 % at 0.055, 4 % at 0.08 and 7 % at 0.11, growing
roughly as THD squared; 0.1 keeps the describing function's own error at a few percent,
below which the comparison is about the loop model, not about the approximation. A point
whose THD is not known (NaN: harmonics not recorded or above Nyquist) is not valid.
Invalid points are counted (``n_invalid_df``) and, with ``exclude_invalid_df=True``, left
out of the summaries.

:func:`sinelab.identify.df.measured.measured_df` gives the describing function measured
from the nonlinearity's input and output channels,
:func:`~sinelab.identify.df.measured.df_error` its difference from the closed form ``N(a)``
of a :class:`~sinelab.instruments.models.Nonlinearity` (that module uses the checks
:func:`check_thd_max` and :func:`dataset_channel` of this one).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Collection, Sequence

import numpy as np

from sinelab.data.errors import ConfigError
from sinelab.data.frf import FRFDataset

#: default THD limit of the nonlinearity's input below which the DF is trusted (see above)
DF_THD_MAX = 0.1
#: relative tolerance for two frequencies to be the same point
FREQUENCY_RTOL = 1e-9
#: default coverage factor for "significant" differences (one component, ~95 %)
COVERAGE = 2.0


def wrap_deg(angle_deg):
    """Angles in degrees wrapped to (-180, 180]."""
    return 180.0 - np.mod(180.0 - np.asarray(angle_deg, dtype=float), 360.0)


# -- quality flags and describing-function validity ---------------------------------------


def quality_flags(dataset: FRFDataset, ignore: Collection[str] = ()) -> dict[str, np.ndarray]:
    """Per-point quality flags of a measured sweep, ``{name: bool (n,)}``.

    ``"unsettled"`` (not ``diagnostics["settled"]``) and every boolean diagnostic (the
    instrument's flags such as ``track_loss``, ``saturated``, the engine's
    ``excess_scatter``), except those named in ``ignore``.
    """
    n = len(dataset)
    out: dict[str, np.ndarray] = {}
    diag = dataset.diagnostics
    if "settled" in diag:
        out["unsettled"] = ~np.asarray(diag["settled"], dtype=bool)
    for name, value in diag.items():
        v = np.asarray(value)
        if name != "settled" and v.dtype == bool and v.shape == (n,):
            out[name] = v.copy()
    return {k: v for k, v in out.items() if k not in set(ignore)}


@dataclass(frozen=True, eq=False)
class DFValidity:
    """Describing-function validity per measured point.

    Attributes
    ----------
    channel : str or None
        The nonlinearity's input channel whose THD decides; None when the sweep records
        neither ``phi_in`` nor ``e`` and none was named (then every point counts as valid:
        there is no nonlinearity to doubt).
    thd : ndarray, shape (n,)
        Its THD, ratio ``sqrt(sum_k>=2 |Z_k|^2) / |Z_1|`` (NaN without a channel).
    thd_max : float
    valid : ndarray of bool, shape (n,)
        ``thd < thd_max`` (NaN THD is not valid).
    """

    channel: str | None
    thd: np.ndarray
    thd_max: float
    valid: np.ndarray

    @property
    def n_invalid(self) -> int:
        return int(np.count_nonzero(~self.valid))


def check_thd_max(thd_max) -> float:
    """``thd_max`` as a float if it is a number > 0, else a ConfigError naming it."""
    if isinstance(thd_max, bool) or not isinstance(thd_max, (int, float)) \
            or not (np.isfinite(thd_max) and thd_max > 0):
        raise ConfigError(f"thd_max = {thd_max!r}: must be a number > 0 (ratio, e.g. 0.1)")
    return float(thd_max)


def dataset_channel(dataset: FRFDataset, name: str, what: str):
    """``dataset.channels[name]``, or a ConfigError naming the parameter ``what`` that gave
    ``name`` and listing the sweep's channels."""
    try:
        return dataset.channels[name]
    except KeyError:
        raise ConfigError(f"{what} = {name!r}: sweep {dataset.name!r} has no such channel; "
                          f"channels: {', '.join(dataset.channels) or 'none'}") from None


def df_validity(dataset: FRFDataset, channel: str | None = None, *,
                thd_max: float = DF_THD_MAX) -> DFValidity:
    """Where the describing function can be trusted: THD of the nonlinearity's input.

    Parameters
    ----------
    dataset : FRFDataset
        A measured sweep.
    channel : str, optional
        The nonlinearity's input channel; default ``"phi_in"`` if recorded, else ``"e"``,
        else none (every point valid).
    thd_max : float
        Points with ``thd < thd_max`` are valid (default :data:`DF_THD_MAX`).
    """
    thd_max = check_thd_max(thd_max)
    n = len(dataset)
    if channel is None:
        channel = next((c for c in ("phi_in", "e") if c in dataset.channels), None)
        if channel is None:
            return DFValidity(None, np.full(n, np.nan), thd_max, np.ones(n, dtype=bool))
    thd = np.asarray(dataset_channel(dataset, channel, "df_channel").thd, dtype=float)
    with np.errstate(invalid="ignore"):
        valid = thd < thd_max
    return DFValidity(channel, thd.copy(), thd_max, valid)


# -- interpolation --------------------------------------------------------------------------


def _sorted_grid(frequency_hz, what: str) -> tuple[np.ndarray, np.ndarray]:
    f = np.asarray(frequency_hz, dtype=float)
    if f.ndim != 1 or f.size == 0:
        raise ConfigError(f"{what}: needs at least one frequency")
    if not np.all(np.isfinite(f) & (f > 0)):
        raise ConfigError(f"{what}: frequencies must be finite and > 0 Hz")
    order = np.argsort(f, kind="stable")
    fs = f[order]
    if fs.size > 1 and np.any(np.diff(fs) <= FREQUENCY_RTOL * fs[1:]):
        k = int(np.flatnonzero(np.diff(fs) <= FREQUENCY_RTOL * fs[1:])[0])
        raise ConfigError(
            f"{what}: frequency {fs[k]:g} Hz appears twice; compare one branch (one sweep "
            "direction) of a prediction at a time")
    return order, fs


def _nearest_node(fs: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index of the nearest node of the sorted grid ``fs`` and whether it is within tolerance."""
    j = np.clip(np.searchsorted(fs, f), 1, max(fs.size - 1, 1)) if fs.size > 1 \
        else np.zeros(f.shape, dtype=int)
    if fs.size > 1:
        lo = j - 1
        j = np.where(np.abs(f - fs[lo]) <= np.abs(f - fs[j]), lo, j)
    same = np.abs(f - fs[j]) <= FREQUENCY_RTOL * f
    return j, same


def interpolate_response(frequency_hz, value, at_hz) -> np.ndarray:
    """A complex response interpolated in log-frequency on dB and unwrapped phase.

    Parameters
    ----------
    frequency_hz : ndarray, shape (m,)
        Frequencies of ``value`` (any order, no repeats), Hz.
    value : ndarray, complex, shape (m,)
    at_hz : ndarray, shape (n,)
        Where to evaluate, Hz.

    Returns
    -------
    ndarray, complex, shape (n,)
        At a node (within 1e-9 relative) the node's value itself; between nodes
        ``10^(dB/20) exp(j phase)`` from the linear interpolation of both in ``log f``;
        NaN outside ``[min f, max f]`` and next to a non-finite (or zero) node.
    """
    order, fp = _sorted_grid(frequency_hz, "prediction")
    hp = np.asarray(value, dtype=complex)
    if hp.shape != np.shape(frequency_hz):
        raise ConfigError("interpolate_response: frequency_hz and value differ in shape")
    hp = hp[order]
    f = np.asarray(at_hz, dtype=float)
    out = np.full(f.shape, np.nan + 0j)
    with np.errstate(divide="ignore", invalid="ignore"):
        mag = 20.0 * np.log10(np.abs(hp))
    ok = np.isfinite(mag) & np.isfinite(hp.real) & np.isfinite(hp.imag)
    node, same = _nearest_node(fp, f)
    out[same] = np.where(ok[node[same]], hp[node[same]], np.nan)
    if fp.size < 2:
        return out
    phase = np.full(fp.shape, np.nan)
    phase[ok] = np.unwrap(np.angle(hp[ok]))
    lp = np.log(fp)
    x = np.log(f)
    between = ~same & (f > fp[0]) & (f < fp[-1])
    j = np.clip(np.searchsorted(lp, x, side="right"), 1, fp.size - 1)
    i = j - 1
    t = (x - lp[i]) / (lp[j] - lp[i])
    m = mag[i] + t * (mag[j] - mag[i])
    p = phase[i] + t * (phase[j] - phase[i])
    use = between & ok[i] & ok[j]
    out[use] = 10.0 ** (m[use] / 20.0) * np.exp(1j * p[use])
    return out


# -- summaries ------------------------------------------------------------------------------


@dataclass(frozen=True)
class Summary:
    """Worst and median differences over a curve or one frequency band.

    Attributes
    ----------
    f_lo_hz, f_hi_hz : float
        The band, ``f_lo_hz <= f < f_hi_hz`` (the last band includes ``f_hi_hz``); for the
        curve, the lowest and highest measured frequency.
    n_points, n_used : int
        Measured points in the band; those in the worst and median values (finite
        difference, a prediction, not excluded).
    n_flagged, n_invalid_df, n_unpredicted : int
        Points flagged, outside the DF's validity, without a prediction (excluded or not).
    max_abs_mag_db, median_abs_mag_db, worst_mag_frequency_hz : float
        Worst and median ``|dB difference|`` (NaN when ``n_used == 0``), and where the worst is.
    max_abs_phase_deg, median_abs_phase_deg, worst_phase_frequency_hz : float
        The same for ``|phase difference|``, deg.
    n_mag_significant, n_phase_significant : int
        Used points whose difference exceeds ``coverage`` times its standard uncertainty:
        disagreement the measurement noise does not explain.
    """

    f_lo_hz: float
    f_hi_hz: float
    n_points: int
    n_used: int
    n_flagged: int
    n_invalid_df: int
    n_unpredicted: int
    max_abs_mag_db: float
    median_abs_mag_db: float
    worst_mag_frequency_hz: float
    max_abs_phase_deg: float
    median_abs_phase_deg: float
    worst_phase_frequency_hz: float
    n_mag_significant: int
    n_phase_significant: int


def _summary(f_lo, f_hi, members, used, f, dmag, dph, umag, uph, flagged, invalid,
             unpredicted, coverage) -> Summary:
    u = members & used

    def worst(d):
        if not u.any():
            return float("nan"), float("nan"), float("nan")
        a = np.abs(d[u])
        k = int(np.argmax(a))
        return float(a[k]), float(np.median(a)), float(f[u][k])

    mm, md, mf = worst(dmag)
    pm, pd, pf = worst(dph)
    with np.errstate(invalid="ignore"):
        sig_m = int(np.count_nonzero(np.abs(dmag[u]) > coverage * umag[u]))
        sig_p = int(np.count_nonzero(np.abs(dph[u]) > coverage * uph[u]))
    return Summary(
        f_lo_hz=float(f_lo), f_hi_hz=float(f_hi), n_points=int(np.count_nonzero(members)),
        n_used=int(np.count_nonzero(u)), n_flagged=int(np.count_nonzero(members & flagged)),
        n_invalid_df=int(np.count_nonzero(members & invalid)),
        n_unpredicted=int(np.count_nonzero(members & unpredicted)),
        max_abs_mag_db=mm, median_abs_mag_db=md, worst_mag_frequency_hz=mf,
        max_abs_phase_deg=pm, median_abs_phase_deg=pd, worst_phase_frequency_hz=pf,
        n_mag_significant=sig_m, n_phase_significant=sig_p)


def decade_edges(frequency_hz) -> np.ndarray:
    """Decade band edges ``10^k`` covering ``frequency_hz`` (the default bands)."""
    f = np.asarray(frequency_hz, dtype=float)
    k0 = int(np.floor(np.log10(f.min()) + 1e-9))
    k1 = int(np.ceil(np.log10(f.max()) - 1e-9))
    k1 = max(k1, k0 + 1)
    return 10.0 ** np.arange(k0, k1 + 1, dtype=float)


def _band_edges(bands_hz, f) -> np.ndarray:
    if bands_hz is None:
        return decade_edges(f)
    e = np.asarray(bands_hz, dtype=float)
    if e.ndim != 1 or e.size < 2 or not np.all(np.isfinite(e) & (e > 0)) \
            or np.any(np.diff(e) <= 0):
        raise ConfigError(f"bands_hz = {list(np.atleast_1d(bands_hz))!r}: must be at least two "
                          "increasing band edges > 0 Hz")
    return e


def _band_members(f, edges) -> list[np.ndarray]:
    out = []
    for b in range(edges.size - 1):
        lo, hi = edges[b], edges[b + 1]
        last = b == edges.size - 2
        out.append((f >= lo) & ((f <= hi) if last else (f < hi)))
    return out


# -- the comparison --------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class ResponseComparison:
    """One response, measured against predicted, at the measured points.

    Attributes
    ----------
    name, expression, unit : str
        Of the measured response.
    measured, predicted : ndarray, complex, shape (n,)
        ``predicted`` at the measured frequencies (NaN where there is no prediction).
    mag_db_diff, phase_deg_diff : ndarray, shape (n,)
        ``20 log10 |measured / predicted|`` in dB; ``arg measured - arg predicted`` wrapped
        to (-180, 180] in deg.
    mag_db_uncertainty, phase_deg_uncertainty : ndarray, shape (n,)
        Their standard uncertainties (from the measurement), dB and deg.
    unpredicted, used : ndarray of bool, shape (n,)
        No finite prediction at the point; the point entered the summaries.
    summary : Summary
        Over the whole curve.
    bands : tuple of Summary
        One per band of :attr:`Comparison.bands_hz`.
    """

    name: str
    expression: str
    unit: str
    measured: np.ndarray
    predicted: np.ndarray
    mag_db_diff: np.ndarray
    phase_deg_diff: np.ndarray
    mag_db_uncertainty: np.ndarray
    phase_deg_uncertainty: np.ndarray
    unpredicted: np.ndarray
    used: np.ndarray
    summary: Summary
    bands: tuple[Summary, ...]


@dataclass(frozen=True, eq=False)
class Comparison:
    """A measured sweep against a prediction (see the module docstring).

    Attributes
    ----------
    measured_name, predicted_name : str
    method : str
        ``"pointwise"`` or ``"interpolated"``.
    frequency_hz : ndarray, shape (n,)
        The measured frequencies, in the measured order.
    bands_hz : ndarray, shape (m + 1,)
        Band edges, Hz.
    flags : dict of str to ndarray of bool, shape (n,)
        The quality flags considered (:func:`quality_flags`); ``flagged`` is any of them.
    flagged : ndarray of bool, shape (n,)
    df : DFValidity
    responses : dict of str to ResponseComparison
    exclude_flagged, exclude_invalid_df : bool
    coverage : float
    """

    measured_name: str
    predicted_name: str
    method: str
    frequency_hz: np.ndarray
    bands_hz: np.ndarray
    flags: dict[str, np.ndarray]
    flagged: np.ndarray
    df: DFValidity
    responses: dict[str, ResponseComparison]
    exclude_flagged: bool
    exclude_invalid_df: bool
    coverage: float

    def __getitem__(self, name: str) -> ResponseComparison:
        try:
            return self.responses[name]
        except KeyError:
            raise ConfigError(f"response {name!r} was not compared; compared: "
                              + ", ".join(self.responses)) from None

    def table(self) -> list[dict[str, Any]]:
        """The summaries as rows (response, band or ``"all"``, and the Summary fields)."""
        from dataclasses import asdict

        rows = []
        for r in self.responses.values():
            rows.append({"response": r.name, "band": "all", **asdict(r.summary)})
            for s in r.bands:
                rows.append({"response": r.name, "band": f"{s.f_lo_hz:g}-{s.f_hi_hz:g} Hz",
                             **asdict(s)})
        return rows


def _response_names(measured: FRFDataset, predicted: FRFDataset, responses) -> list[str]:
    if responses is None:
        names = [n for n in measured.responses if n in predicted.responses]
        if not names:
            raise ConfigError(
                f"sweeps {measured.name!r} and {predicted.name!r} share no response; "
                f"measured: {', '.join(measured.responses) or 'none'}, predicted: "
                f"{', '.join(predicted.responses) or 'none'}")
        return names
    if isinstance(responses, str):
        responses = [responses]
    names = list(responses)
    for n in names:
        measured.response(n)
        predicted.response(n)
    return names


def compare(measured: FRFDataset, predicted: FRFDataset,
            responses: str | Sequence[str] | None = None, *, bands_hz=None,
            df_channel: str | None = None, thd_max: float = DF_THD_MAX,
            exclude_flagged: bool = True, exclude_invalid_df: bool = False,
            ignore_flags: Collection[str] = (), coverage: float = COVERAGE) -> Comparison:
    """Measured responses against predicted ones, per point and summarised.

    Parameters
    ----------
    measured, predicted : FRFDataset
        The prediction may be at the measured frequencies (point by point) or on any
        other grid (interpolated in log-frequency on dB and unwrapped phase); see the
        module docstring.
    responses : str or sequence of str, optional
        Names to compare; default every response the two have in common.
    bands_hz : sequence of float, optional
        Band edges in Hz (increasing, at least two); default decades covering the
        measured frequencies (:func:`decade_edges`).
    df_channel : str, optional
        The nonlinearity's input channel of ``measured`` for the validity indicator
        (default ``"phi_in"``, else ``"e"``).
    thd_max : float
        THD limit of that channel for the describing function to be valid (0.1).
    exclude_flagged : bool
        Leave flagged points (unsettled, any flag) out of the summaries (default True).
    exclude_invalid_df : bool
        Leave points outside the describing function's validity out (default False:
        counted only).
    ignore_flags : collection of str
        Flag names not to count as flags (for example ``("excess_scatter",)``).
    coverage : float
        Coverage factor for the "significant difference" counts (default 2).

    Returns
    -------
    Comparison

    Raises
    ------
    ConfigError
        A named response missing from either sweep, no common response, bad band edges,
        a prediction with repeated frequencies (several branches in one sweep).
    """
    if not (isinstance(coverage, (int, float)) and not isinstance(coverage, bool)
            and coverage > 0 and np.isfinite(coverage)):
        raise ConfigError(f"coverage = {coverage!r}: must be a number > 0")
    names = _response_names(measured, predicted, responses)
    f = np.asarray(measured.frequency_hz, dtype=float)
    if f.size == 0:
        raise ConfigError(f"sweep {measured.name!r} has no points to compare")
    _, fp_sorted = _sorted_grid(predicted.frequency_hz, f"prediction {predicted.name!r}")
    _, same = _nearest_node(fp_sorted, f)
    method = "pointwise" if bool(np.all(same)) else "interpolated"
    edges = _band_edges(bands_hz, f)
    members = _band_members(f, edges)
    flags = quality_flags(measured, ignore_flags)
    flagged = np.zeros(f.size, dtype=bool)
    for v in flags.values():
        flagged |= v
    df = df_validity(measured, df_channel, thd_max=thd_max)
    invalid = ~df.valid
    excluded = (flagged if exclude_flagged else np.zeros(f.size, bool)) \
        | (invalid if exclude_invalid_df else np.zeros(f.size, bool))
    everything = np.ones(f.size, dtype=bool)
    out: dict[str, ResponseComparison] = {}
    for name in names:
        rm, rp = measured.response(name), predicted.response(name)
        hm = np.asarray(rm.value, dtype=complex)
        hp = interpolate_response(predicted.frequency_hz, rp.value, f)
        with np.errstate(divide="ignore", invalid="ignore"):
            dmag = 20.0 * np.log10(np.abs(hm)) - 20.0 * np.log10(np.abs(hp))
            dph = wrap_deg(np.degrees(np.angle(hm) - np.angle(hp)))
            umag = np.asarray(rm.mag_db_uncertainty, dtype=float)
            uph = np.asarray(rm.phase_deg_uncertainty, dtype=float)
        unpredicted = ~np.isfinite(hp)
        dph = np.where(unpredicted | ~np.isfinite(hm), np.nan, dph)
        used = np.isfinite(dmag) & np.isfinite(dph) & ~excluded
        args = (used, f, dmag, dph, umag, uph, flagged, invalid, unpredicted, coverage)
        whole = _summary(f.min(), f.max(), everything, *args)
        bands = tuple(_summary(edges[b], edges[b + 1], members[b], *args)
                      for b in range(edges.size - 1))
        out[name] = ResponseComparison(
            name=name, expression=rm.expression, unit=rm.unit, measured=hm, predicted=hp,
            mag_db_diff=dmag, phase_deg_diff=dph, mag_db_uncertainty=umag,
            phase_deg_uncertainty=uph, unpredicted=unpredicted, used=used, summary=whole,
            bands=bands)
    return Comparison(
        measured_name=measured.name, predicted_name=predicted.name, method=method,
        frequency_hz=f.copy(), bands_hz=edges, flags=flags, flagged=flagged, df=df,
        responses=out, exclude_flagged=bool(exclude_flagged),
        exclude_invalid_df=bool(exclude_invalid_df), coverage=float(coverage))
