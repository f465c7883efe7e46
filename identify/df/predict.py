"""Describing-function predictions of sweep plans: :func:`predict_plan` and the
campaign predictor :class:`PlanPredictor`.

A plan's prediction has the measurement's frequencies, amplitudes and order, as FRFPoints
of the measurement's layout, so a stored prediction (sweep attribute ``kind =
"prediction"``) is exported, plotted, compared and reported like a measurement. Per point
it also holds the diagnostics :data:`PREDICTION_EXTRA`: ``nl_amplitude`` (the solved
amplitude at the nonlinearity's input, in its unit) and ``solutions`` (how many solutions
the amplitude balance has there: more than one marks a jump region). Where there are
several, each sweep follows its branch the way the measurement would: the first point
takes the smallest-amplitude solution, every next point the one closest to its
predecessor, so an up-down config predicts the hysteresis. The instrument gives the loop
(:func:`sinelab.instruments.base.require_loop`: a simulated one). Predicting a whole
sweep config into a file is a workflow (:mod:`sinelab.sweep.workflows.predictions`).
"""

from __future__ import annotations

import numpy as np

from sinelab.data.errors import ConfigError
from sinelab.data.frf import FRFPoint
from sinelab.instruments.base import require_loop

from sinelab.identify.df.describing import (GRID_PER_DECADE, LinearisedLoop,
                                            check_linear_model, follow_branch, linearise,
                                            predict_responses, solve, zero_nonlinearity_loop)

PREDICTION_EXTRA = (("nl_amplitude", "f8", ""), ("solutions", "i8", "1"))
#: the roots of a levelled prediction are searched this many decades either side of the
#: target (see :func:`levelled_excitation`)
LEVEL_DECADES = 12.0


def _zero_df(a):
    return np.zeros(np.shape(a), dtype=complex)


def predict_plan(instrument, plan, responses, *, model: str = "discrete"):
    """FRFPoints predicted for one plan (in the plan's order), and the DF solutions.

    ``plan`` needs ``frequency_hz``, ``amplitude``, ``excitation_channel`` and
    ``integration.harmonics`` (a :class:`sinelab.sweep.plan.SweepPlan`, or the same read
    from a measured sweep); ``model`` is one of
    :data:`~sinelab.identify.df.describing.LINEAR_MODELS`. A levelled plan (``plan.level``
    not None, with ``channel`` and ``target``, ``max_amplitude``: source auto level) is
    predicted at the excitation that holds that channel's fundamental at the target
    (:func:`levelled_excitation`), capped as the measurement caps it (:func:`level_cap`);
    its points' ``amplitude`` is that excitation."""
    loop, program = require_loop(instrument)
    f = plan.frequency_hz
    amps = plan.amplitude
    exc = plan.excitation_channel
    if loop.nonlinearity is None:
        lin = _linear(loop, program, f, exc, model)
        nl = _zero_df
    else:
        lin = linearise(loop, program, f, excitation=exc, model=model)
        nl = loop.nonlinearity.nonlinearity
    level = getattr(plan, "level", None)
    if level is not None:
        # source auto level: the excitation that holds the channel at the target
        signal = level_signal(program, level.channel)
        want, nl_want = levelled_excitation(lin, nl, signal, level.target)
        amps = levelled_amplitudes(want, level_cap(instrument, exc, level), amps)
    # each point has its own amplitude: solve row by row on the diagonal
    sol = solve(lin, nl, amps, per_row=True)
    pick = (follow_branch(sol) if level is None
            else _follow_level(sol, nl_want, ~(amps == want)))
    rows = np.arange(f.size)
    a = sol.amplitude[rows, 0, pick]
    gain = sol.gain[rows, 0, pick]
    # a linear loop has one response (the zero DF balances at every amplitude)
    count = sol.count[:, 0] if loop.nonlinearity is not None else np.ones(f.size, int)
    phasors = lin.signal_phasors(gain) * amps[:, None]            # (F, S)
    resp = predict_responses(lin, gain, responses)
    h = plan.integration.harmonics
    points = []
    for k in range(f.size):
        ph, un, dc, zero = {}, {}, {}, {}
        for ch, sig in program.record:
            z = np.full(h + 1, np.nan + 0j)
            z[0] = phasors[k, lin.index(sig)]
            ph[ch], un[ch] = z, np.where(np.isnan(z.real), np.nan, 0.0)
            dc[ch], zero[ch] = 0.0, 0.0
        points.append(FRFPoint(
            index=k, frequency_hz=float(f[k]), amplitude=float(amps[k]), phasor=ph,
            uncertainty=un, dc=dc, noise_rms=zero, thd={c: float("nan") for c in ph},
            snr_db={c: float("inf") for c in ph},
            response={r.name: complex(resp[r.name][k]) for r in responses},
            response_uncertainty={r.name: 0.0 for r in responses},
            settled=True, transient=0.0, settle_s=0.0, integration_s=0.0, settle_blocks=0,
            flags={}, extra={"nl_amplitude": float(a[k]), "solutions": int(count[k])}))
    return points, sol


def level_signal(program, channel: str) -> str:
    """The loop signal a recorded ``channel`` is (a levelled plan's
    ``plan.level.channel``); a ConfigError naming ``excitation.level.channel`` when the
    instrument does not record it."""
    record = dict(program.record)
    if channel not in record:
        raise ConfigError(f"excitation.level.channel = {channel!r}: not a recorded channel; "
                          "channels: " + ", ".join(repr(c) for c in record))
    return record[channel]


def level_cap(instrument, excitation: str, level) -> float:
    """The largest excitation a levelled plan may play: ``level.max_amplitude`` or the
    full scale of the instrument's output ``excitation``, whichever is smaller."""
    out = next((o for o in instrument.outputs if o.name == excitation), None)
    full = out.full_scale if out is not None else np.inf
    return float(min(level.max_amplitude, full))


def levelled_excitation(lin: LinearisedLoop, nonlinearity, signal: str, target: float, *,
                        decades: float = LEVEL_DECADES, grid_per_decade: int = GRID_PER_DECADE):
    """Per frequency, the excitation amplitude whose DF solution has ``|signal| =
    target``, following one branch.

    With the nonlinearity's input amplitude ``a`` as the unknown, the DF solution has
    ``N = N(a)``, the excitation ``A = a / |X(N)|`` (``X``: the input's phasor per unit
    excitation) and ``|signal| = a |P(N)| / |X(N)|`` (``P``: the signal's phasor per unit
    excitation), so ``a |P| / |X| = target`` is one equation in ``a``: its roots are
    bracketed on a logarithmic grid (``decades`` either side of ``target``,
    ``grid_per_decade``) and refined by bisection in ``log a`` to the last bit. When ``signal`` is
    the nonlinearity's input, ``a = target`` directly. Where there are several roots, the
    first frequency takes the smallest ``a`` and every next one the root closest in
    ``log a`` to its predecessor's (as :func:`~sinelab.identify.df.describing.follow_branch`
    does).

    Parameters
    ----------
    lin : LinearisedLoop
    nonlinearity : Nonlinearity or callable
        As :func:`~sinelab.identify.df.describing.solve` takes it.
    signal : str
        A loop signal (see :func:`level_signal`).
    target : float
        The peak amplitude of ``signal``'s fundamental, its unit (> 0).

    Returns
    -------
    excitation : ndarray, shape (F,)
        The excitation amplitude per frequency (NaN where no root was found).
    nl_amplitude : ndarray, shape (F,)
        The nonlinearity input's amplitude there.
    """
    if not (np.isfinite(target) and target > 0):
        raise ConfigError(f"target = {target!r}: must be a number > 0")
    df = (nonlinearity if callable(nonlinearity) and not hasattr(
        nonlinearity, "describing_function") else nonlinearity.describing_function)
    j = lin.index(signal)
    t0, g = lin.t0, lin.g
    s0j, swj = lin.s0[:, j], lin.sw[:, j]
    n_f = t0.size

    def ratios(a, rows):
        """|X| and |P| / |X| per unit excitation at input amplitudes ``a`` (rows, E)."""
        n = np.asarray(df(a), dtype=complex)
        with np.errstate(divide="ignore", invalid="ignore"):
            x = t0[rows][:, None] / (1.0 - n * g[rows][:, None])
            p = s0j[rows][:, None] + swj[rows][:, None] * n * x
            return np.abs(x), np.abs(p) / np.abs(x)

    if signal == lin.nl_input:
        a_pick = np.full(n_f, float(target))
    else:
        grid = target * np.logspace(-decades, decades, int(2 * decades * grid_per_decade) + 1)
        rows = np.arange(n_f)
        _, r = ratios(np.broadcast_to(grid, (n_f, grid.size)), rows)
        fval = grid[None, :] * r - target
        sign = np.signbit(fval)
        cross = (sign[:, :-1] != sign[:, 1:]) & np.isfinite(fval[:, :-1]) & np.isfinite(
            fval[:, 1:])
        # bisection in log a, vectorised over the brackets: 60 halvings of a grid step
        # reach the last bit
        ks, es = np.nonzero(cross)
        u_lo, u_hi = np.log(grid[es]), np.log(grid[es + 1])
        neg_lo = sign[ks, es]
        for _ in range(60):
            u_mid = 0.5 * (u_lo + u_hi)
            a_mid = np.exp(u_mid)
            f_mid = a_mid * ratios(a_mid[:, None], ks)[1][:, 0] - target
            same = np.signbit(f_mid) == neg_lo
            u_lo, u_hi = np.where(same, u_mid, u_lo), np.where(same, u_hi, u_mid)
        roots: list[list[float]] = [[] for _ in range(n_f)]
        for k, u in zip(ks, 0.5 * (u_lo + u_hi)):
            roots[k].append(float(np.exp(u)))
        a_pick = np.full(n_f, np.nan)
        prev = None
        for k in range(n_f):
            if not roots[k]:
                continue
            cand = np.array(roots[k])
            a_pick[k] = cand.min() if prev is None else cand[
                np.argmin(np.abs(np.log(cand) - np.log(prev)))]
            prev = a_pick[k]
    x_abs = ratios(np.nan_to_num(a_pick, nan=1.0)[:, None] * np.ones((n_f, 1)),
                   np.arange(n_f))[0][:, 0]
    excitation = np.where(np.isfinite(a_pick), a_pick / x_abs, np.nan)
    return excitation, a_pick


def levelled_amplitudes(want, cap: float, planned) -> np.ndarray:
    """The excitation a levelled prediction uses per point: the solved ``want``, but never
    above ``cap``; where no excitation reaches the target (NaN), the cap, or the
    ``planned`` amplitude when there is no cap (as the measurement: stored at the largest
    amplitude allowed)."""
    want = np.asarray(want, dtype=float)
    fallback = np.full(want.shape, cap) if np.isfinite(cap) else np.asarray(planned, float)
    return np.where(np.isfinite(want), np.minimum(want, cap), fallback)


def _follow_level(sol, nl_want, capped) -> np.ndarray:
    """The DF solution per point of a levelled plan: the one at the levelled input
    amplitude ``nl_want`` (closest in log), or, where the excitation was capped
    (``capped``), the one closest to the previous point's."""
    f = sol.frequency_hz.size
    pick = np.zeros(f, dtype=np.int64)
    prev = None
    for k in range(f):
        a = sol.amplitude[k, 0]
        valid = np.flatnonzero(np.isfinite(a))
        if valid.size == 0:
            pick[k] = -1
            continue
        ref = prev if capped[k] or not np.isfinite(nl_want[k]) else nl_want[k]
        j = valid[0] if ref is None else valid[np.argmin(np.abs(np.log(a[valid])
                                                              - np.log(ref)))]
        pick[k] = j
        prev = a[j]
    return pick


class PlanPredictor:
    """The DF prediction of one sweep plan, as campaigns store it beside each sweep.

    ``sinelab.sweep`` never imports ``identify`` (the dependency runs the other way), so a
    campaign with ``predict = true`` is given its predictor: ``sweep campaign`` passes
    ``PlanPredictor()``; from Python, ``run_campaign(..., predictor=PlanPredictor())``.
    Calling it gives the FRFPoints of :func:`predict_plan`; ``extra`` is their
    diagnostics layout and ``attrs`` what the stored prediction sweep is labelled with.
    """

    extra = PREDICTION_EXTRA

    def __init__(self, model: str = "discrete"):
        self.model = check_linear_model(model)
        self.attrs = {"kind": "prediction", "model": model, "method": "describing function"}

    def __repr__(self) -> str:
        return f"PlanPredictor(model={self.model!r})"

    def __call__(self, instrument, plan, responses) -> list[FRFPoint]:
        return predict_plan(instrument, plan, responses, model=self.model)[0]


def _linear(loop, program, f, exc, model):
    """A loop without nonlinearity: solved with a zero describing function, so the only
    solution is the linear response (``nl_amplitude`` is then the excitation's)."""
    return linearise(zero_nonlinearity_loop(loop, exc), program, f, excitation=exc,
                     model=model)
