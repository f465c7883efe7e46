"""Recovery of a Lur'e loop from a disturbance: closed-loop poles of its linear limits, the
modes fitted to a simulated free response, and how linear-limit-like a nonlinear response is.

The reference paper's Fig. 16 (a black dot on a CD: the sensed error reads 0 for 0.6 ms,
then the loop recovers) compares the recovery of the two linear limits of the variable-gain
controller with their *dominant closed-loop poles*, and describes the nonlinear recovery as
following the high-gain limit while the error is large and the low-gain limit once it is
small. This module holds the pieces of that comparison that need no simulator:

* :func:`closed_loop_poles`: the poles of a loop with its nonlinearity replaced by a gain
  ``g`` (its linear limit), each with its residue in the response of the nonlinearity's
  input to the loop's excitation (``e/i`` on the CD drive), from the simulator's exact
  discrete blocks or the continuous transfer functions;
  :meth:`ClosedLoopPoles.dominant` picks the dominant pair.
* :func:`fit_free_response`: the modes (poles and amplitudes) of a sampled free response
  by the matrix-pencil method (Hua & Sarkar, IEEE Trans. ASSP 38(5), 1990), no model used;
  :meth:`FreeResponseFit.dominant` picks the dominant oscillating mode the same way.
* :class:`Likeness`, :func:`likeness`: the nonlinear loop's local dynamics against its two
  linear limits, from continuations of both limits started at the nonlinear loop's state
  (:mod:`sinelab.sweep.workflows.blackdot` runs them), and the transition between them.
* :class:`BlackDotStudy`: everything Fig. 16 shows, as drawn by
  :func:`sinelab.identify.report.recovery.recovery_figure`.

**Dominant poles.** Of the closed-loop poles, those a disturbance excites (a residue above
:data:`EXCITED_RESIDUE` of the largest: a pole cancelled by a zero, such as the additional
controller's own poles when its gain is 0, is not a pole of the response), the oscillating
pair nearest the imaginary axis: the slowest oscillation, the one that sets the damped
natural frequency and the damping seen in a step-like recovery. A fitted free response
picks its dominant mode by the same rule, among the modes carrying at least
:data:`FIT_MIN_SHARE` of the largest amplitude.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from sinelab.data.errors import ConfigError
from sinelab.data.validate import check_number

#: a pole is excited when its residue is at least this fraction of the largest one (exact
#: cancellations leave 1e-14)
EXCITED_RESIDUE = 1e-6
#: a fitted mode counts when its amplitude is at least this fraction of the largest one
FIT_MIN_SHARE = 0.01
#: singular values of the fit's Hankel matrix above this fraction of the largest set the
#: model order (a noise-free simulation in double precision)
FIT_REL_TOL = 1e-8
#: an oscillating pole has |Im s| above this, rad/s (1 Hz)
MIN_OSCILLATION_RAD_S = 2 * math.pi


@dataclass(frozen=True, eq=False)
class ClosedLoopPoles:
    """The closed-loop poles of a linear limit (see :func:`closed_loop_poles`).

    Attributes
    ----------
    poles : ndarray, complex, shape (n,)
        Poles, rad/s (the discrete model's ``z`` as ``s = f_s ln z``; its pure delays,
        ``z = 0``, left out), the slowest first.
    residues : ndarray, complex, shape (n,)
        Each pole's residue in the response of the nonlinearity's input to the excitation
        (continuous: of ``H(s)``; discrete: the coefficient of ``z_j^k`` in the impulse
        response).
    gain : float
        The gain in place of the nonlinearity.
    model : str
        ``"discrete"`` or ``"continuous"``.
    """

    poles: np.ndarray
    residues: np.ndarray
    gain: float
    model: str

    @property
    def excited(self) -> np.ndarray:
        """Mask of the poles a disturbance excites (residue >= EXCITED_RESIDUE of the
        largest)."""
        r = np.abs(self.residues)
        return r >= EXCITED_RESIDUE * np.max(r)

    def dominant(self) -> complex:
        """The dominant pole (upper half plane): the excited oscillating pole with the
        largest real part."""
        ok = self.excited & (self.poles.imag > MIN_OSCILLATION_RAD_S)
        if not ok.any():
            raise ConfigError(f"gain = {self.gain!r}: the loop has no excited oscillating "
                              "closed-loop pole")
        cand = self.poles[ok]
        return complex(cand[int(np.argmax(cand.real))])


def linear_limit_loop(loop, gain: float):
    """``loop`` with its nonlinearity replaced by the gain ``gain`` (a junction), and the
    loop's only excitation input moved into the nonlinearity's place, so that
    :func:`sinelab.identify.hb.floquet.cut_loop` gives the state space from the excitation
    to the nonlinearity's input of the closed linear loop."""
    from sinelab.instruments.loop import Junction, NonlinearElement

    nle = loop.nonlinearity
    if nle is None:
        raise ConfigError(f"loop {loop.name!r} has no nonlinearity to replace by a gain")
    if len(loop.inputs) != 1:
        raise ConfigError(f"loop {loop.name!r}: has inputs {', '.join(loop.inputs)}; the "
                          "closed-loop poles need a loop with one excitation input")
    (exc,) = loop.inputs
    return dataclasses.replace(
        loop, inputs=(),
        junctions=tuple(loop.junctions) + (Junction(nle.output, ((nle.input, float(gain)),)),),
        nonlinearity=NonlinearElement(nle.input, exc, nle.nonlinearity))


def closed_loop_poles(instrument, gain: float, *, model: str = "discrete") -> ClosedLoopPoles:
    """Closed-loop poles and residues of ``instrument``'s loop with its nonlinearity
    replaced by ``gain`` (the CD drive: ``gain = 0`` is the low-gain limit, ``gain =
    alpha`` the high-gain limit).

    Parameters
    ----------
    instrument : open instrument
        A simulated Lur'e loop with one excitation input (``sim:cd-drive``, ``sim:loop``).
    gain : float
    model : {"discrete", "continuous"}
        The simulator's exact discrete blocks (what a simulation shows), or the continuous
        transfer functions with each delay as a Padé approximant (accurate to 1e-6 up to
        Nyquist; its own poles are fast and not dominant).

    Returns
    -------
    ClosedLoopPoles
    """
    from sinelab.identify.df.describing import check_linear_model
    from sinelab.identify.hb.floquet import cut_loop
    from sinelab.instruments.base import require_loop

    check_linear_model(model)
    gain = float(check_number("gain", gain))
    loop, program = require_loop(instrument)
    cut = cut_loop(linear_limit_loop(loop, gain), program, model=model)
    lam, vec = np.linalg.eig(cut.a)
    left = np.linalg.inv(vec)
    res = (cut.c @ vec) * (left @ cut.b)
    if model == "discrete":
        keep = np.abs(lam) > 1e-9
        fs = program.sample_rate_hz
        s = np.log(lam[keep].astype(complex)) * fs
        res = res[keep]
    else:
        s = lam.astype(complex)
    order = np.argsort(-s.real, kind="stable")
    s, res = s[order], res[order]
    for a in (s, res):
        a.setflags(write=False)
    return ClosedLoopPoles(poles=s, residues=res, gain=gain, model=model)


# -- modes of a sampled free response ----------------------------------------------------


@dataclass(frozen=True, eq=False)
class FreeResponseFit:
    """Modes fitted to a free response: ``e(t0 + k T) = sum_j c_j exp(s_j k T)``.

    Attributes
    ----------
    poles : ndarray, complex, shape (M,)
        Fitted poles, rad/s (conjugate pairs for a real response).
    amplitudes : ndarray, complex, shape (M,)
        ``c_j`` (the response's unit).
    t0_s : float
        Time of the first fitted sample, s.
    window_s : (float, float)
        The fitted samples' span ``[t0, t_end]``, s.
    order : int
        Model order M (from the singular values, see :data:`FIT_REL_TOL`).
    rms_residual : float
        RMS of the fit's residual over the RMS of the data.
    """

    poles: np.ndarray
    amplitudes: np.ndarray
    t0_s: float
    window_s: tuple[float, float]
    order: int
    rms_residual: float

    def part(self, time_s, which: str = "all") -> np.ndarray:
        """The fitted response at ``time_s`` from ``which`` modes: ``"all"``, or
        ``"baseline"``: the real poles decaying less than twice as fast as the dominant
        mode, the slowly varying part its oscillation rides on (faster modes, real or
        oscillating, are the initial transient)."""
        t = np.asarray(time_s, dtype=float)[..., None] - self.t0_s
        use = np.ones(len(self.poles), bool)
        if which == "baseline":
            sigma = self.dominant().sigma
            use = (np.abs(self.poles.imag) <= MIN_OSCILLATION_RAD_S) & (self.poles.real > 2 * sigma)
        elif which != "all":
            raise ConfigError(f"which = {which!r}: must be 'all' or 'baseline'")
        return np.real(np.exp(t * self.poles[use]) @ self.amplitudes[use])

    def dominant(self) -> "DampedMode":
        """The dominant mode: of the oscillating modes with an amplitude of at least
        FIT_MIN_SHARE of the largest, the one with the largest real part."""
        share = np.abs(self.amplitudes) / np.max(np.abs(self.amplitudes))
        ok = (share >= FIT_MIN_SHARE) & (self.poles.imag > MIN_OSCILLATION_RAD_S)
        if not ok.any():
            raise ConfigError("the fitted response has no oscillating mode (window too short, "
                              "or an aperiodic response)")
        j = np.flatnonzero(ok)[int(np.argmax(self.poles[ok].real))]
        c = self.amplitudes[j]
        return DampedMode(sigma=float(self.poles[j].real), omega_d=float(self.poles[j].imag),
                          amplitude=2.0 * abs(c), phase=float(np.angle(c)), t0_s=self.t0_s)


@dataclass(frozen=True)
class DampedMode:
    """``amplitude exp(sigma (t - t0)) cos(omega_d (t - t0) + phase)``: one oscillating mode
    with its envelope ``± amplitude exp(sigma (t - t0))``.

    Attributes
    ----------
    sigma : float
        Decay rate (real part of the pole), 1/s.
    omega_d : float
        Damped natural frequency (imaginary part), rad/s.
    amplitude : float
        Envelope at ``t0_s``.
    phase : float
        rad.
    t0_s : float
        s.
    """

    sigma: float
    omega_d: float
    amplitude: float
    phase: float
    t0_s: float

    @property
    def pole(self) -> complex:
        return complex(self.sigma, self.omega_d)

    @property
    def damping(self) -> float:
        """Damping ratio ``-sigma / |s|``."""
        return -self.sigma / abs(self.pole)

    def envelope(self, time_s) -> np.ndarray:
        """``amplitude exp(sigma (t - t0))`` at ``time_s``."""
        return self.amplitude * np.exp(self.sigma * (np.asarray(time_s, float) - self.t0_s))

    def __call__(self, time_s) -> np.ndarray:
        t = np.asarray(time_s, float) - self.t0_s
        return self.amplitude * np.exp(self.sigma * t) * np.cos(self.omega_d * t + self.phase)


def fit_free_response(time_s, values, *, start_s: float, length_s: float,
                      rel_tol: float = FIT_REL_TOL, max_order: int = 40) -> FreeResponseFit:
    """Fit the modes of a uniformly sampled free response over ``[start_s, start_s +
    length_s)`` by the matrix-pencil method.

    The samples form a Hankel matrix (pencil parameter a third of the samples); its
    singular values above ``rel_tol`` of the largest give the model order M; the poles
    are the eigenvalues of the pencil of the M dominant right singular vectors, the
    amplitudes a least-squares fit. Nothing about the system is assumed but that the
    window holds a free response (no input acts in it).

    Parameters
    ----------
    time_s, values : array_like, shape (n,)
        Uniform samples.
    start_s, length_s : float
        The window, s.
    rel_tol : float
        Order selection (noise-free data: 1e-8; noisy data: above the noise's share).
    max_order : int

    Returns
    -------
    FreeResponseFit
    """
    t = np.asarray(time_s, dtype=float)
    y_all = np.asarray(values, dtype=float)
    if t.shape != y_all.shape or t.ndim != 1 or len(t) < 2:
        raise ConfigError(f"values: shape {y_all.shape} must equal time_s's {t.shape} (1-D)")
    dt = float(np.median(np.diff(t)))
    if not np.allclose(np.diff(t), dt, rtol=1e-6, atol=0):
        raise ConfigError("time_s: the samples must be uniform")
    check_number("start_s", start_s, unit="s")
    check_number("length_s", length_s, unit="s", gt=0)
    check_number("rel_tol", rel_tol, gt=0, lt=1)
    max_order = check_number("max_order", max_order, integer=True, ge=1)
    sel = (t >= start_s - 1e-9 * dt) & (t < start_s + length_s - 1e-9 * dt)
    y = y_all[sel]
    n = len(y)
    if n < 6:
        raise ConfigError(f"length_s = {length_s!r}: the window from start_s = {start_s!r} holds "
                          f"{n} samples; at least 6 are needed")
    if not np.any(y):
        raise ConfigError(f"start_s = {start_s!r}: the response is 0 over the window")
    pencil = max(2, n // 3)
    hankel = np.lib.stride_tricks.sliding_window_view(y, pencil + 1)
    _, sv, vh = np.linalg.svd(hankel, full_matrices=False)
    order = int(min(np.sum(sv > rel_tol * sv[0]), max_order, pencil))
    v = vh[:order].conj().T
    z = np.linalg.eigvals(np.linalg.pinv(v[:-1]) @ v[1:])
    vander = z[None, :] ** np.arange(n)[:, None]
    amp = np.linalg.lstsq(vander, y.astype(complex), rcond=None)[0]
    fit = np.real(vander @ amp)
    rms = float(np.sqrt(np.mean((fit - y) ** 2)) / np.sqrt(np.mean(y ** 2)))
    s = np.log(z.astype(complex)) / dt
    order_idx = np.argsort(-s.real, kind="stable")
    s, amp = s[order_idx], amp[order_idx]
    t_sel = t[sel]
    return FreeResponseFit(poles=s, amplitudes=amp, t0_s=float(t_sel[0]),
                           window_s=(float(t_sel[0]), float(t_sel[-1])), order=order,
                           rms_residual=rms)


# -- nonlinear response against its linear limits ----------------------------------------


@dataclass(frozen=True, eq=False)
class Likeness:
    """How high-gain-like the nonlinear loop's local dynamics are, over time.

    At each branch time ``t_k`` both linear limits are started from the nonlinear loop's
    state and run for ``horizon_s``; with ``d_high``, ``d_low`` the RMS differences of
    their error from the nonlinear loop's over that horizon, the likeness is
    ``d_low / (d_low + d_high)``: 1 when the nonlinear loop moves exactly as the high-gain
    limit would from where it is, 0 when it moves as the low-gain limit (NaN where both
    differences are 0). For a dead zone and a slowly varying error it is close to the
    nonlinearity's gain fraction ``1 - delta/|e|`` (0 inside the dead zone).

    Attributes
    ----------
    time_s : ndarray, shape (K,)
        Branch times, s (the record's time axis).
    value : ndarray, shape (K,)
        The likeness, in [0, 1].
    d_high, d_low : ndarray, shape (K,)
        RMS differences from the high-gain and low-gain continuations (the signal's unit).
    horizon_s : float
    """

    time_s: np.ndarray
    value: np.ndarray
    d_high: np.ndarray
    d_low: np.ndarray
    horizon_s: float

    def transition_s(self) -> float:
        """The time of the last crossing of 1/2 from above (linear interpolation): from
        then on the local dynamics are closer to the low-gain limit's. NaN when the
        likeness never exceeds 1/2, or ends above it."""
        v = self.value
        ok = np.isfinite(v)
        t, v = self.time_s[ok], v[ok]
        above = np.flatnonzero(v >= 0.5)
        if not len(above) or above[-1] == len(v) - 1:
            return math.nan
        k = int(above[-1])
        frac = (v[k] - 0.5) / (v[k] - v[k + 1])
        return float(t[k] + frac * (t[k + 1] - t[k]))


def likeness(time_s, nonlinear, high, low, horizon_samples: int) -> Likeness:
    """:class:`Likeness` from continuations.

    Parameters
    ----------
    time_s : array_like, shape (K,)
        Branch times, s.
    nonlinear : array_like, shape (K, H)
        The nonlinear loop's signal over the ``H = horizon_samples`` samples from each
        branch time.
    high, low : array_like, shape (K, H)
        The high-gain and low-gain limits' continuations from the nonlinear loop's state
        at each branch time.
    horizon_samples : int
    """
    nl, hi, lo = (np.asarray(a, dtype=float) for a in (nonlinear, high, low))
    t = np.asarray(time_s, dtype=float)
    if not (nl.shape == hi.shape == lo.shape == (len(t), int(horizon_samples))):
        raise ConfigError(f"nonlinear, high, low: shapes {nl.shape}, {hi.shape}, {lo.shape} "
                          f"must all be ({len(t)}, {horizon_samples})")
    d_hi = np.sqrt(np.mean((nl - hi) ** 2, axis=1))
    d_lo = np.sqrt(np.mean((nl - lo) ** 2, axis=1))
    tot = d_hi + d_lo
    with np.errstate(invalid="ignore", divide="ignore"):
        value = np.where(tot > 0, d_lo / np.where(tot > 0, tot, 1.0), np.nan)
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 0.0
    return Likeness(time_s=t, value=value, d_high=d_hi, d_low=d_lo,
                    horizon_s=float(horizon_samples) * dt)


# -- the whole study ------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Response:
    """One setting's recovery.

    Attributes
    ----------
    name, label : str
        The record's name and a physical label (``"α = 0"``).
    alpha, delta : float
        The variable gain's limit and dead-zone length (m).
    time_s, e : ndarray, shape (n,)
        The record (s, m).
    dot_start_s, dot_end_s : float
        The defect.
    poles : ClosedLoopPoles or None
        The closed-loop poles of a linear limit (None for the nonlinear drive).
    model_pole : complex or None
        Its dominant pole, rad/s.
    fit : FreeResponseFit or None
        The modes fitted to the recovery (linear limits).
    mode : DampedMode or None
        The fit's dominant mode, its envelope.
    """

    name: str
    label: str
    alpha: float
    delta: float
    time_s: np.ndarray
    e: np.ndarray
    dot_start_s: float
    dot_end_s: float
    poles: ClosedLoopPoles | None = None
    model_pole: complex | None = None
    fit: FreeResponseFit | None = None
    mode: DampedMode | None = None


@dataclass(frozen=True, eq=False)
class BlackDotStudy:
    """The paper's Fig. 16 reproduced: both linear limits and the nonlinear drive after the
    same black dot.

    Attributes
    ----------
    low, high, nonlinear : Response
        α = 0; α = alpha with δ = 0; α = alpha with δ = delta.
    likeness : Likeness
        The nonlinear drive against its two limits.
    transition_s : float
        :meth:`Likeness.transition_s` (NaN: none).
    transition_level_m : float
        ``|e|`` of the nonlinear drive at the transition, m (NaN: none).
    start_likeness : float
        The mean likeness over the first ``horizon_s`` after the dot.
    settings : dict
        How it was computed (window, horizon, model of the poles).
    """

    low: Response
    high: Response
    nonlinear: Response
    likeness: Likeness
    transition_s: float
    transition_level_m: float
    start_likeness: float
    settings: Mapping[str, Any] = field(default_factory=dict)

    @property
    def delta(self) -> float:
        return self.nonlinear.delta
