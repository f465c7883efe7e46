"""Harmonic-balance predictions of Lur'e loops: the periodic steady state with H harmonics.

The loop is cut open at its nonlinearity ``w = phi(x)`` as in
:mod:`sinelab.identify.df.describing`: every signal is ``s = S0(f) i + Sw(f) w`` and the
nonlinearity's input ``x = T0(f) i + G(f) w``. Under the excitation ``i = A sin(theta)``,
``theta = 2 pi f t``, the steady state is periodic; written with the orders ``k = 0..H``
(DC, odd and even),

    x(theta) = X_0 + sum_k Im(X_k exp(j k theta)),     k = 1..H

(the phasor convention of :mod:`sinelab.sweep.demod`: ``X_k = a_k + j b_k`` for
``a_k sin + b_k cos``, against the excitation's phase, so ``I_1 = A`` is real and a
block's phasor is its frequency response times its input's). Harmonic balance asks

    R_k = X_k - T0(k f) I_k - G(k f) W_k(X) = 0,     I_1 = A, I_k = 0 otherwise,

with ``W_k`` the same harmonics of ``phi(x(theta))``, computed by alternating frequency
and time (AFT): ``x`` on ``N`` equally spaced phases per period (an inverse real FFT),
``phi`` sample by sample, a real FFT back. The real unknowns are packed as
``y = [X_0, Re X_1, Im X_1, ..., Re X_H, Im X_H]`` (``2H + 1``; ``X_0`` is real). The
residual is in the unit of the nonlinearity's input. Newton's method (damped by
backtracking on the residual norm) solves it, started from the describing-function
solution (with ``H = 1`` and an odd nonlinearity the HB solution is the DF solution);
every loop signal's harmonics then follow as ``S_k = S0(k f) I_k + Sw(k f) W_k``.

The nonlinearity's harmonics and their Jacobian (the AFT: a phase grid, or the relay's
exact switching phases) and the AFT's accuracy: :mod:`sinelab.identify.hb.aft`.

Harmonics at or above Nyquist in the ``"discrete"`` model. The simulated loop runs sample
by sample: ``w[n] = phi(x[n])``. If ``x[n] = x~(n/fs)`` for a ``1/f``-periodic function
``x~``, then ``w[n]`` is the sampling of the periodic ``phi(x~(t))``, and each of its
harmonics, sampled, is a sampled sinusoid of frequency ``k f``, which a discrete block
answers with its response ``H(exp(j 2 pi k f / fs))`` at ``k f`` whatever ``k``: the
aliased response, periodic in ``f`` with period ``fs``. So the HB equations with the
discrete blocks' response at every ``k f`` are exact for the sampled loop as ``H`` grows,
Nyquist or not; only their convergence in ``H`` is slower above Nyquist, where the
discrete responses stop rolling off. ``x~`` between the samples is then not what an
analogue loop would do, but it is never observed: the channels are its samples. (The
measured harmonics stop below Nyquist; :func:`predict_plan_hb` leaves those orders NaN
as the measurement does.)

``model = "continuous"`` uses the continuous transfer functions (the paper's model).

A pole of ``G`` at DC (an integrator in the loop) makes the DC balance ``W_0 = 0`` (the
integrator holds whatever DC of ``x`` that needs); that row of the residual is then
``-|G(f)| W_0``, and every signal's DC is ``(Sw / G)(0) X_0``.

Limits: a solution is a periodic steady state with finitely many harmonics; an ideal
relay in a fast loop may chatter or slide (many switches per period), which no
truncated HB represents: Newton then stalls and the solution says ``converged=False``.
Stability of a solution (Hill's method, Floquet) is :mod:`sinelab.identify.hb.floquet`'s
and continuation through folds :mod:`sinelab.identify.hb.continuation`'s, on the system's
residual and Jacobians.

Layout: the equations and Newton's method, :class:`~sinelab.identify.hb.system.HBSystem`
and :class:`~sinelab.identify.hb.system.HBSolution`, are :mod:`sinelab.identify.hb.system`'s;
the nonlinearity in the frequency domain :mod:`sinelab.identify.hb.aft`'s; this module
predicts sweep plans (:func:`predict_plan_hb`, :class:`HBPredictor`).
"""

from __future__ import annotations

import numpy as np
from sinelab.data.frf import FRFPoint

from sinelab.identify.df.describing import LinearisedLoop, check_linear_model, solve
from sinelab.identify.df.predict import (PREDICTION_EXTRA, level_cap, level_signal,
                                         levelled_amplitudes, levelled_excitation)
from sinelab.identify.hb.system import HBSolution, HBSystem, check_harmonics

#: per-point diagnostics of an HB prediction: the DF layout, the HB residual and iterations
HB_PREDICTION_EXTRA = PREDICTION_EXTRA + (("hb_residual", "f8", ""),
                                          ("hb_iterations", "i8", "1"))


# -- sweep plans ------------------------------------------------------------------------


def predict_plan_hb(instrument, plan, responses, *, harmonics: int, model="discrete",
                    samples: int | None = None):
    """HB predictions of one sweep plan, as :func:`~sinelab.identify.df.predict.predict_plan`
    gives the DF's.

    Returns ``(points, solutions)``: FRFPoints in the plan's order, every channel's phasors
    of the orders ``1 .. plan.integration.harmonics + 1`` from the HB (NaN above ``H`` and
    at or above Nyquist, as a measurement leaves them), its DC, its THD from those orders,
    the responses from the first harmonics; and the :class:`HBSolution` per point. Each
    point starts from the previous point's solution, so up and down sweeps follow their
    branch through a jump region the way a measurement does; the first point starts from
    the smallest-amplitude DF solution (a sweep starts from rest). A point whose Newton
    iteration fails from there is retried from every DF solution (the closest converged
    one to the previous point is kept). ``diagnostics``: ``nl_amplitude`` is ``|X_1|``,
    ``solutions`` the number of DF solutions there, ``hb_residual`` and ``hb_iterations``.

    A levelled plan (``plan.level`` not None, with ``channel``, ``target`` and
    ``max_amplitude``: source auto level) is solved at the excitation where the HB
    fundamental of that channel is at the target within :data:`LEVEL_TOLERANCE`: a
    secant iteration on the excitation from the DF's levelled one
    (:func:`~sinelab.identify.df.predict.levelled_excitation`), never above the cap
    (:func:`~sinelab.identify.df.predict.level_cap`); each point's ``amplitude`` is it.
    """
    system = HBSystem.from_instrument(instrument, excitation=plan.excitation_channel,
                                      harmonics=harmonics, model=model, samples=samples)
    program = system.program
    f = plan.frequency_hz
    amps = plan.amplitude
    prepared = system.prepare(f)
    lin = LinearisedLoop(frequency_hz=f, signals=prepared[0].signals,
                         s0=np.array([e.s0[1] for e in prepared]),
                         sw=np.array([e.sw[1] for e in prepared]), nl_input=system.nl_input,
                         nl_output=system.nl_output, model=model)
    level = getattr(plan, "level", None)
    if level is not None:
        # source auto level: start from the DF's levelled excitation
        signal = level_signal(program, level.channel)
        want, _ = levelled_excitation(lin, system.df_function(), signal, level.target)
        cap = level_cap(instrument, plan.excitation_channel, level)
        amps = levelled_amplitudes(want, cap, amps)
    df_count = solve(lin, system.df_function(), amps, per_row=True).count[:, 0]
    record = dict(program.record)
    fs = program.sample_rate_hz
    orders = plan.integration.harmonics + 1
    sols: list[HBSolution] = []
    points = []
    prev = None
    for k in range(f.size):
        if level is None:
            sol = _solve_point(system, f[k], amps[k], prev)
        else:
            sol = _solve_levelled(system, f[k], amps[k], prev, signal, level.target, cap)
            if sol.amplitude != amps[k]:
                df_count[k] = solve(_lin_row(lin, k), system.df_function(),
                                    [sol.amplitude], per_row=True).count[0, 0]
        prev = system.pack(sol.x)
        sols.append(sol)
        points.append(_frf_point(k, sol, df_count[k], responses, record, fs, orders))
    return points, sols


def _solve_point(system: HBSystem, f: float, amplitude: float, prev) -> HBSolution:
    """The HB solution at one point, from the previous point's (packed ``prev``; the
    smallest DF solution at the first point); retried from every DF solution when Newton
    fails from there, keeping the converged one closest to the start."""
    start = system.df_start(f, amplitude) if prev is None else prev
    sol = system.solve(f, amplitude, start=start)
    if not sol.converged:
        tried = [system.solve(f, amplitude, start=y0)
                 for y0 in system.df_solutions(f, amplitude)]
        tried = [s for s in tried if s.converged]
        if tried:
            sol = min(tried, key=lambda s: np.linalg.norm(system.pack(s.x) - start))
    return sol


#: a levelled HB prediction holds the channel within this of the target (relative)
LEVEL_TOLERANCE = 1e-9
#: most secant steps on the excitation per point
LEVEL_ITERATIONS = 50


def _solve_levelled(system: HBSystem, f: float, amplitude: float, prev, signal: str,
                    target: float, cap: float) -> HBSolution:
    """The HB solution at the excitation where ``|signal|``'s fundamental is ``target``
    within :data:`LEVEL_TOLERANCE`: a secant iteration on ``log |signal|`` against ``log
    amplitude`` from ``amplitude`` (the DF's), each solve started from the last; never
    above ``cap`` (the solution at the cap when the target is beyond it)."""
    sol = _solve_point(system, f, amplitude, prev)
    a0, m0 = amplitude, abs(sol.signals[signal][1])
    a1 = None
    for _ in range(LEVEL_ITERATIONS):
        if not (m0 > 0 and sol.converged) or abs(m0 / target - 1.0) <= LEVEL_TOLERANCE:
            break
        if a1 is None:
            slope = 1.0
        else:
            slope = (np.log(m0) - np.log(m1)) / (np.log(a0) - np.log(a1))
            if not (np.isfinite(slope) and slope > 0):
                slope = 1.0
        a_new = float(min(a0 * np.exp((np.log(target) - np.log(m0)) / slope), cap))
        if a_new == a0:         # at the cap, below the target
            break
        nxt = _solve_point(system, f, a_new, system.pack(sol.x))
        if not nxt.converged:
            break
        a1, m1 = a0, m0
        sol, a0, m0 = nxt, a_new, abs(nxt.signals[signal][1])
    return sol


def _lin_row(lin: LinearisedLoop, k: int) -> LinearisedLoop:
    """Row ``k`` (one frequency) of a linearised loop."""
    return LinearisedLoop(frequency_hz=lin.frequency_hz[k:k + 1], signals=lin.signals,
                          s0=lin.s0[k:k + 1], sw=lin.sw[k:k + 1], nl_input=lin.nl_input,
                          nl_output=lin.nl_output, model=lin.model)


def _frf_point(k, sol: HBSolution, count, responses, record, fs, orders) -> FRFPoint:
    ph, un, dc, zero, thd = {}, {}, {}, {}, {}
    order = np.arange(1, orders + 1)
    valid = (order <= sol.harmonics) & (order * sol.frequency_hz < 0.5 * fs)
    for ch, sig in record.items():
        s = sol.signals[sig]
        z = np.full(orders, np.nan + 0j)
        z[valid] = s[order[valid]]
        ph[ch], un[ch] = z, np.where(valid, 0.0, np.nan)
        dc[ch], zero[ch] = float(s[0].real), 0.0
        hz = z[1:][valid[1:]]
        with np.errstate(divide="ignore", invalid="ignore"):
            thd[ch] = (float(np.sqrt(np.sum(np.abs(hz) ** 2)) / np.abs(z[0])) if hz.size
                       else float("nan"))
    resp = {}
    for r in responses:
        num = sol.signals[record.get(r.numerator, r.numerator)][1]
        den = sol.signals[record.get(r.denominator, r.denominator)][1]
        resp[r.name] = complex(r.sign * num / den)
    return FRFPoint(
        index=k, frequency_hz=sol.frequency_hz, amplitude=sol.amplitude, phasor=ph,
        uncertainty=un, dc=dc, noise_rms=zero, thd=thd,
        snr_db={c: float("inf") for c in ph}, response=resp,
        response_uncertainty={r.name: 0.0 for r in responses},
        settled=sol.converged, transient=0.0, settle_s=0.0, integration_s=0.0,
        settle_blocks=0, flags={},
        extra={"nl_amplitude": float(abs(sol.x[1])), "solutions": int(count),
               "hb_residual": sol.residual_norm, "hb_iterations": sol.iterations})


class HBPredictor:
    """The HB prediction of one sweep plan, as campaigns store it beside each sweep (the
    interface of :class:`~sinelab.identify.df.predict.PlanPredictor`)."""

    extra = HB_PREDICTION_EXTRA

    def __init__(self, harmonics: int, model: str = "discrete"):
        self.harmonics = check_harmonics(harmonics)
        self.model = check_linear_model(model)
        self.attrs = {"kind": "prediction", "model": self.model,
                      "method": "harmonic balance", "harmonics": self.harmonics}

    def __repr__(self) -> str:
        return f"HBPredictor(harmonics={self.harmonics}, model={self.model!r})"

    def __call__(self, instrument, plan, responses) -> list[FRFPoint]:
        return predict_plan_hb(instrument, plan, responses, harmonics=self.harmonics,
                               model=self.model)[0]
