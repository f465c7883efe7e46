"""Parametric fits of the CD-drive plant to measured FRFs.

The model (``"cd-drive"``, :mod:`sinelab.instruments.cddrive`) is the plant ``P(s) =
1/(m s^2 + c s + k) * omega_a/(s + omega_a) * exp(-s delay_s)`` in the loop of the drive's
parameter set. Any of ``m, c, k, omega_a, delay_s`` (the plant's total delay, default
``delay_samples / sample_rate_hz``) can be free; the rest stay as the set has them.

**Responses.** ``"P"`` is the plant estimate ``OL/C``: with the drive's ``OL = -o/u``,
``C = o/e`` it is ``-e/u``, and as ``e = -y``, ``y/u`` (the loop's ``OL = P C``, eq. 11;
note the sign, ``P = +OL/C``). The plant is LTI, so ``y = P u`` holds at the fundamental
whatever the dead zone does to ``u``: a nonlinear drive's P fits as exactly as a linear
one's. Sensor noise ``N`` on ``e`` makes the estimate ``-E/U = P - N/U`` exactly (the
loop cancels from the ratio): good wherever ``|U|`` is well above the noise, least where
the loop gain is high (``U = S I``, below ~50 Hz). Its uncertainty is propagated from the
channels of the ratio (``e``, ``u``; ``o`` cancels) with their joint covariance, which the
sweep measures at every point from its noise floor (:mod:`sinelab.sweep.uncertainty`: the
noise enters the loop once, so the errors of ``e`` and ``u`` are correlated, and the loop
colours it). Older files without a covariance fall back to independent channels, which
overstates the scatter of P up to ~50x at low frequency (:mod:`sinelab.identify.fit.result`
does not scale them down). The output-error alternative ``u_P/|P| = u_e/|E|`` understates
the error tenfold near the lens resonance, where ``u`` is noise dominated. Any other
response of the sweeps (``"PS"``, ``"OL"``, ``"S"``, ...) is fitted through the loop:
each trial rebuilds the drive's loop and predicts the sweep with
:func:`sinelab.identify.df.predict.predict_plan` at its own frequencies, amplitudes and
measuring order; exact for ``alpha = 0``, the describing-function approximation with a
dead zone (biased where ``e`` carries harmonics: prefer ``"P"``). Points flagged ``saturated`` or
``track_loss`` are left out of these (the loop model has no saturation), not out of P.

**Models.** ``kind = "discrete"`` is the simulator's exact discrete-time system: the plant
through a zero-order hold with a block delay of ``delay_s - 1/(2 fs)`` (the hold adds the
other half sample), as its exact state space (:meth:`~sinelab.instruments.models.
TransferFunction.discretise`: the simulator's second-order sections of it differ by ~3e-9
and are not smooth in the parameters at that level, which a finite-difference Jacobian
needs). ``kind = "continuous"`` is ``P(s)`` itself (hardware); on a noise-free simulated
sweep (10 Hz-5 kHz) it is biased by 4e-5 (m), 6e-7 (c), 3e-5 (k), and a free ``omega_a``,
``delay_s`` by -5 %, -2 % (they absorb the hold).

**Weights.** Residuals ``ln|H_model/H_meas|`` and ``angle(H_model/H_meas)`` (wrapped), each
over ``sigma``: the measured ``u / (sqrt(2) |H|)`` (``u`` the complex standard
uncertainty) in quadrature with the point's estimated transient left
(``diagnostics["transient"]``, relative, the largest over channels; on a noise-free sweep
the only error there is, 1e-4 at 5 kHz after 10 settling periods, and it tracks it
closely), floored at :data:`SIGMA_FLOOR` (1e-6: 9e-6 dB, 6e-5 deg) where smaller, zero or
not finite. Points with a zero or non-finite response, and unsettled points whose transient
is not finite, are left out (``info["dropped"]``).

**Optimiser.** :func:`scipy.optimize.least_squares` (trust region reflective) in
``x = value / start``, bounds ``> 0`` for ``m, c, k, omega_a`` and ``delay_s >= 0``
(``>= 1/(2 fs)`` where the plant goes through the hold: the discrete model, loop fits);
estimates, covariance and 95 % intervals from
:func:`sinelab.identify.fit.result.estimates_from_jacobian`.

**Parameter sets.** Each sweep's is the shipped drive (``heertjes2006``) overlaid with its
own instrument parameters (``metadata["instrument"]["parameters"]`` of a ``sim:cd-drive``
sweep; hardware has none), overlaid with ``parameters``. Start values: ``start``, else the
first sweep's set. ``FitResult.fixed`` is the first sweep's set less the free parameters,
so ``result.values()`` is a complete set (with ``delay_s`` only when free).

Reading the sweeps, the parameter sets and writing the fitted set as a parameter file are
:mod:`sinelab.identify.fit.params`' (:func:`~sinelab.identify.fit.params.load_datasets`,
:func:`~sinelab.identify.fit.params.sweep_parameters`,
:func:`~sinelab.identify.fit.params.write_parameter_file`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from types import SimpleNamespace
from typing import Mapping, Sequence

import numpy as np
from sinelab.data.errors import ConfigError
from sinelab.data.frf import FRFDataset, ResponseSpec

from sinelab.identify.df.describing import check_linear_model
from sinelab.identify.fit.params import (MODEL, check_parameter_value, override_table,
                                         parameter_set)
from sinelab.identify.fit.result import FitResult, estimates_from_jacobian

#: parameters a cd-drive fit may free, and their order
FREE_NAMES = ("m", "c", "k", "omega_a", "delay_s")
#: floor of sigma (relative: ln-magnitude and radians)
SIGMA_FLOOR = 1e-6
#: flags that leave a point out of a loop fit (the loop model has no saturation)
LOOP_FLAGS = ("saturated", "track_loss")
#: the plant estimate's name
PLANT = "P"


# -- the model -----------------------------------------------------------------------------


def _loop(values):
    """The drive's loop for ``values`` (the plant's delay set to ``delay_s``)."""
    from sinelab.instruments.cddrive import CDDriveModel

    model = CDDriveModel(values)
    loop = model.loop()
    delay = values["delay_s"]
    if delay != values["delay_samples"] / values["sample_rate_hz"]:
        fs = model.sample_rate_hz
        zoh_delay = delay - 0.5 / fs
        if -1e-9 / fs < zoh_delay < 0:      # the bound, up to rounding
            zoh_delay = 0.0
        if zoh_delay < 0:
            raise ConfigError(f"delay_s = {delay!r}: below the hold's half sample "
                              f"({0.5 / fs:g} s), which a loop through the hold always has")
        tf = model.plant(delay_s=zoh_delay)
        loop = replace(loop, blocks=tuple(replace(b, tf=tf) if b.name == "P" else b
                                          for b in loop.blocks))
    return model, loop


def _plant_response(values, f, kind: str) -> np.ndarray:
    if kind == "continuous":
        from sinelab.instruments.cddrive import CDDriveModel

        return CDDriveModel(values).plant(delay_s=values["delay_s"]).freqresp(f)
    model, loop = _loop(values)      # the exact state space (see the module docstring)
    plant = next(b for b in loop.blocks if b.name == "P")
    return plant.tf.discretise(model.sample_rate_hz).freqresp(f)


@dataclass(frozen=True, eq=False)
class _Sweep:
    """One sweep prepared for fitting: its parameter set and its fitted responses."""

    ds: FRFDataset
    values: dict
    plan: SimpleNamespace
    specs: tuple            # loop responses as ResponseSpecs of loop signals
    responses: tuple        # names fitted, in order
    measured: dict          # name -> complex (n,)
    sigma: dict             # name -> float (n,)
    mask: dict              # name -> bool (n,)
    cache: dict = field(default_factory=dict)   # fixed blocks' discretisations

    def _discrete(self, block, fs):
        """Discretised blocks: the plant as its exact state space (module docstring), the
        others as the simulator's Program has them, once per sweep (no free parameter
        changes them)."""
        if block.name == "P":
            return block.tf.discretise(fs)
        if block.name not in self.cache:
            self.cache[block.name] = block.discretise(fs)
        return self.cache[block.name]

    def model(self, free: Mapping[str, float], kind: str) -> dict[str, np.ndarray]:
        """The model's response of every fitted response at every point of the sweep."""
        values = dict(self.values, **free)
        out = {}
        if PLANT in self.responses:
            out[PLANT] = _plant_response(values, self.ds.frequency_hz, kind)
        if self.specs:
            from sinelab.identify.df.predict import predict_plan

            _, loop = _loop(values)
            fs = values["sample_rate_hz"]
            program = SimpleNamespace(
                discrete={b.name: self._discrete(b, fs) for b in loop.blocks},
                record=tuple(loop.record or ((s, s) for s in loop.signals)),
                sample_rate_hz=fs)
            inst = SimpleNamespace(loop=loop, program=program, kind="sim:cd-drive")
            points, _ = predict_plan(inst, self.plan, self.specs, model=kind)
            for s in self.specs:
                out[s.name] = np.array([p.response[s.name] for p in points], dtype=complex)
        return out


def _available(ds: FRFDataset) -> list[str]:
    names = list(ds.responses)
    if PLANT not in names and "C" in ds.responses and "OL" in ds.responses:
        names.insert(0, PLANT)
    return names


def _plant_measured(ds: FRFDataset) -> tuple[np.ndarray, np.ndarray]:
    """``P = OL / C`` and its relative standard uncertainty (complex, both components):
    from the channels left in the ratio once the common one cancels (``-e/u``), with their
    joint covariance where the file has it (:meth:`FRFDataset.ratio`), else from the two
    responses', all as independent."""
    def rel(z, u):
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.asarray(u) / np.abs(z)

    if PLANT in ds.responses:
        r = ds.responses[PLANT]
        return r.value, rel(r.value, r.uncertainty)
    ol, c = ds.responses["OL"], ds.responses["C"]
    with np.errstate(divide="ignore", invalid="ignore"):
        value = ol.value / c.value
    try:
        s_ol, s_c = ResponseSpec("OL", ol.expression), ResponseSpec("C", c.expression)
        chans = [s_ol.numerator, s_c.denominator, s_ol.denominator, s_c.numerator]
    except ConfigError:
        chans = []
    if len(set(chans)) == 3 and all(ch in ds.channels for ch in chans):
        common = next(ch for ch in chans if chans.count(ch) == 2)
        if chans[:2].count(common) == 1:        # one above and one below the line
            above = next(ch for ch in chans[:2] if ch != common)
            below = next(ch for ch in chans[2:] if ch != common)
            _, u = ds.ratio(above, below, s_ol.sign * s_c.sign)
            return value, rel(value, u)
    return value, np.hypot(rel(ol.value, ol.uncertainty), rel(c.value, c.uncertainty))


def _loop_spec(ds: FRFDataset, name: str, record: Mapping[str, str]) -> ResponseSpec:
    r = ds.responses[name]
    spec = ResponseSpec(name, r.expression)
    num, den = record.get(spec.numerator), record.get(spec.denominator)
    if num is None or den is None:
        raise ConfigError(f"responses = {name!r} ({r.expression!r}) of sweep {ds.name!r}: "
                          f"its channels are not signals of the cd-drive loop "
                          f"({', '.join(record)})")
    return ResponseSpec(name, f"{'-' if spec.sign < 0 else ''}{num}/{den}")


def _prepare(ds: FRFDataset, names: Sequence[str], values: dict, frange) -> _Sweep:
    from sinelab.instruments.cddrive import CDDriveModel

    f = np.asarray(ds.frequency_hz, dtype=float)
    n = f.size
    diag = ds.diagnostics
    settled = np.asarray(diag.get("settled", np.ones(n, bool)), dtype=bool)
    transient = np.asarray(diag.get("transient", np.zeros(n)), dtype=float)
    keep = np.ones(n, dtype=bool)
    if frange is not None:
        keep &= (f >= frange[0]) & (f <= frange[1])
    keep &= settled | np.isfinite(transient)
    t = np.where(np.isfinite(transient), transient, 0.0)
    flagged = np.zeros(n, dtype=bool)
    for fl in LOOP_FLAGS:
        if fl in diag:
            flagged |= np.asarray(diag[fl], dtype=bool)
    record = dict(CDDriveModel(values).loop().record)
    measured, sigma, mask, specs = {}, {}, {}, []
    for name in names:
        if name == PLANT:
            h, rel = _plant_measured(ds)
            ok = keep.copy()
        else:
            r = ds.responses[name]
            h = r.value
            with np.errstate(divide="ignore", invalid="ignore"):
                rel = r.uncertainty / np.abs(h)
            specs.append(_loop_spec(ds, name, record))
            ok = keep & ~flagged
        h = np.asarray(h, dtype=complex)
        ok &= np.isfinite(h) & (h != 0)
        s_noise = np.where(np.isfinite(rel) & (rel > 0), rel / np.sqrt(2.0), 0.0)
        s = np.maximum(np.hypot(s_noise, t), SIGMA_FLOOR)
        measured[name], sigma[name], mask[name] = h, s, ok
    exc = str(ds.metadata.get("excitation_channel", "") or "i")
    plan = SimpleNamespace(frequency_hz=f, amplitude=np.asarray(ds.amplitude, dtype=float),
                           excitation_channel=exc, integration=SimpleNamespace(harmonics=0))
    return _Sweep(ds=ds, values=values, plan=plan, specs=tuple(specs), responses=tuple(names),
                  measured=measured, sigma=sigma, mask=mask)


# -- validation of the arguments -------------------------------------------------------------


def _names(where: str, value, allowed=None) -> list[str]:
    """A name or a list of names: not empty, no name twice, each in ``allowed``."""
    try:
        names = [value] if isinstance(value, str) else [str(v) for v in value]
    except TypeError:
        raise ConfigError(f"{where} = {value!r}: must be a name or a list of names") from None
    bad = [n for n in names if allowed is not None and n not in allowed]
    if bad:
        raise ConfigError(f"{where} = {bad[0]!r}: not a parameter a cd-drive fit can free; "
                          f"allowed: {', '.join(allowed)}")
    if not names or len(set(names)) != len(names):
        raise ConfigError(f"{where} = {names!r}: name each of "
                          f"{', '.join(allowed or ('P', 'PS', 'OL', '...'))} at most once, "
                          "at least one")
    return names


def _check_datasets(datasets) -> list[FRFDataset]:
    if isinstance(datasets, FRFDataset):
        return [datasets]
    try:
        out = list(datasets)
    except TypeError:
        raise ConfigError(f"datasets = {type(datasets).__name__}: must be an FRFDataset or "
                          "a list of them") from None
    if not out:
        raise ConfigError("datasets = []: no sweeps given; fit_model needs at least one "
                          "measured sweep (FRFDataset)")
    for d in out:
        if not isinstance(d, FRFDataset):
            raise ConfigError(f"datasets: a {type(d).__name__} is not an FRFDataset (read "
                              "sweeps with sinelab.identify.fit.params.load_datasets)")
    return out


def _check_range(frange):
    if frange is None:
        return None
    try:     # None for an open end
        lo, hi = (float(d if v is None else v) for v, d in zip(frange, (0.0, math.inf),
                                                                strict=True))
    except (TypeError, ValueError):
        raise ConfigError(f"frequency_range_hz = {frange!r}: must be (low, high) in Hz") from None
    if not (0 <= lo < hi):
        raise ConfigError(f"frequency_range_hz = {frange!r}: must be (low, high) with "
                          "0 <= low < high (Hz)")
    return lo, hi


def _check_responses(datasets, responses) -> list[str]:
    if responses is None:
        common = [n for n in _available(datasets[0])
                  if all(n in _available(d) for d in datasets[1:])]
        if PLANT in common:
            return [PLANT]
        pick = [n for n in ("PS", "OL", "S") if n in common]
        if not pick:
            raise ConfigError(f"responses: none given and sweep {datasets[0].name!r} has no "
                              f"response to fit (P from C and OL, PS, OL or S); it has "
                              f"{', '.join(datasets[0].responses) or 'none'}")
        return pick
    names = _names("responses", responses)
    for d in datasets:
        have = _available(d)
        for n in names:
            if n not in have:
                hint = " (P needs C and OL)" if n == PLANT else ""
                raise ConfigError(f"responses = {n!r}: sweep {d.name!r} has no such "
                                  f"response{hint}; it has {', '.join(have) or 'none'}")
    return names


# -- the fit ---------------------------------------------------------------------------------


def fit_model(datasets, *, model: str = MODEL, free=("m", "c", "k"), responses=None,
              parameters=None, kind: str = "discrete", frequency_range_hz=None,
              start: Mapping[str, float] | None = None) -> FitResult:
    """Fit the drive's plant parameters to measured sweeps.

    Parameters
    ----------
    datasets : FRFDataset or sequence of FRFDataset
        Measured (or simulated) sweeps of the drive
        (:func:`~sinelab.identify.fit.params.load_datasets`).
    model : {"cd-drive"}
    free : sequence of str
        Free parameters, any of ``m, c, k, omega_a, delay_s`` (see the module docstring).
    responses : str or sequence of str, optional
        ``"P"`` (the plant estimate ``OL/C``) and/or responses of the sweeps fitted through
        the loop (``"PS"``, ``"OL"``, ...). Default ``"P"`` when every sweep has ``C`` and
        ``OL``, else those of ``PS``, ``OL``, ``S`` that they have.
    parameters : mapping or path, optional
        Parameter values overriding every sweep's own set (fixed values and start values).
    kind : {"discrete", "continuous"}
        The simulator's exact discrete-time model, or the continuous ``P(s)``.
    frequency_range_hz : (float or None, float or None), optional
        Fit only the points in this closed range (None: open at that end).
    start : mapping, optional
        Start values of free parameters (default: the first sweep's parameter set).

    Returns
    -------
    FitResult
        ``info`` holds ``kind``, ``start``, ``nfev``, ``status``, ``message``,
        ``optimality``, ``dropped`` (points left out per sweep and response),
        ``parameter_sources``, ``parameters`` (the override), ``parameter_table`` (unit
        and provenance of every parameter) and ``frequency_range_hz``.
    """
    from scipy.optimize import least_squares

    if model != MODEL:
        raise ConfigError(f"model = {model!r}: must be {MODEL!r}")
    check_linear_model(kind, "kind")
    names = _names("free", free, FREE_NAMES)
    dsets = _check_datasets(datasets)
    frange = _check_range(frequency_range_hz)
    resp = _check_responses(dsets, responses)
    override = override_table(parameters)
    sets = [parameter_set(d, override) for d in dsets]
    values0, table0, _ = sets[0]

    x_start = {n: values0[n] for n in names}
    for k, v in dict(start or {}).items():
        if k not in names:
            raise ConfigError(f"start.{k}: not a free parameter; free: {', '.join(names)}")
        x_start[k] = check_parameter_value(f"start.{k}", v, positive=(k != "delay_s"))
    loop_fit = any(r != PLANT for r in resp)
    fs_min = min(v["sample_rate_hz"] for v, _, _ in sets)
    delay_min = 0.5 / fs_min if (kind == "discrete" or loop_fit) else 0.0
    if "delay_s" in x_start and x_start["delay_s"] < delay_min:
        raise ConfigError(f"start.delay_s = {x_start['delay_s']!r}: must be >= {delay_min:g} s "
                          "(the hold's half sample)")
    scale = np.array([x_start[n] if x_start[n] > 0 else 1.0 / fs_min for n in names])
    lower = np.array([delay_min if n == "delay_s" else 0.0 for n in names]) / scale
    lower = np.where(lower > 0, lower, 1e-9)
    x0 = np.maximum(np.array([x_start[n] for n in names]) / scale, lower)

    sweeps = [_prepare(d, resp, v, frange) for d, (v, _, _) in zip(dsets, sets)]
    n_points = sum(int(s.mask[r].sum()) for s in sweeps for r in resp)
    if n_points == 0:
        raise ConfigError(f"frequency_range_hz = {frequency_range_hz!r}: no usable point of "
                          f"{', '.join(d.name for d in dsets)} is left to fit")
    if 2 * n_points <= len(names):
        raise ConfigError(f"free = {names!r}: {len(names)} parameters need more than "
                          f"{n_points} usable point(s)")

    def ratios(x):
        trial = dict(zip(names, np.asarray(x, float) * scale))
        out = []
        for s in sweeps:
            h = s.model(trial, kind)
            for r in resp:
                m = s.mask[r]
                with np.errstate(divide="ignore", invalid="ignore"):
                    out.append((h[r][m] / s.measured[r][m], s.sigma[r][m]))
        return out

    def residuals(x):
        parts = []
        for q, sig in ratios(x):
            with np.errstate(divide="ignore", invalid="ignore"):
                lq = np.log(q)           # ln|q| + j angle(q), the angle wrapped
            lq = np.where(np.isfinite(lq), lq, 1e3 + 1e3j)   # a model without solution
            parts += [lq.real / sig, lq.imag / sig]
        return np.concatenate(parts)

    res = least_squares(residuals, x0, bounds=(lower, np.inf), method="trf",
                        ftol=1e-12, xtol=1e-12, gtol=1e-12, max_nfev=200 * (len(names) + 1))
    r = residuals(res.x)
    cost = float(np.sum(r * r))
    units = {n: table0.get(n, {}).get("unit", "") for n in names}
    estimates, cov, dof = estimates_from_jacobian(names, units, res.x, res.jac, cost, r.size,
                                                  scale=scale)
    q = np.concatenate([a for a, _ in ratios(res.x)])
    with np.errstate(divide="ignore", invalid="ignore"):
        db = 20.0 * np.log10(np.abs(q))
    fixed = {k: v for k, v in values0.items() if k not in names and k != "delay_s"}
    dropped = {f"{s.ds.name}/{rn}": int((~s.mask[rn]).sum()) for s in sweeps for rn in resp}
    info = {
        "kind": kind, "start": dict(x_start), "nfev": int(res.nfev), "status": int(res.status),
        "message": str(res.message), "optimality": float(res.optimality),
        "dropped": dropped, "parameter_sources": {d.name: src for d, (_, _, src)
                                                   in zip(dsets, sets)},
        "parameters": dict(override),
        "parameter_table": {k: {"unit": e.get("unit", ""),
                                "provenance": e.get("provenance", "")}
                            for k, e in table0.items()},
        "frequency_range_hz": frange,
    }
    return FitResult(model=MODEL, estimates=estimates, fixed=fixed, covariance=cov, cost=cost,
                     n_residuals=int(r.size), dof=int(dof),
                     residual_rms_db=float(np.sqrt(np.mean(db ** 2))),
                     residual_rms_deg=float(np.degrees(np.sqrt(np.mean(np.angle(q) ** 2)))),
                     responses=tuple(resp), sweeps=tuple(d.name for d in dsets), info=info)


def fitted_responses(result: FitResult, dataset: FRFDataset) -> dict[str, np.ndarray]:
    """The fitted model's complex response at every point of ``dataset``, per fitted
    response (``result.responses``): the sweep's own parameter set (with the fit's
    ``parameters`` override) and the fitted values, evaluated as the fit was
    (``result.info["kind"]``)."""
    if result.model != MODEL:
        raise ConfigError(f"result.model = {result.model!r}: fitted_responses draws "
                          f"{MODEL!r} fits")
    kind = str(result.info.get("kind", "discrete"))
    resp = _check_responses([dataset], list(result.responses))
    values, _, _ = parameter_set(dataset, dict(result.info.get("parameters") or {}))
    sweep = _prepare(dataset, resp, values, None)
    return sweep.model({k: e.value for k, e in result.estimates.items()}, kind)
