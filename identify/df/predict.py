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

from sinelab.data.frf import FRFPoint
from sinelab.instruments.base import require_loop

from sinelab.identify.df.describing import (check_linear_model, follow_branch, linearise,
                                            predict_responses, solve, zero_nonlinearity_loop)

PREDICTION_EXTRA = (("nl_amplitude", "f8", ""), ("solutions", "i8", "1"))


def _zero_df(a):
    return np.zeros(np.shape(a), dtype=complex)


def predict_plan(instrument, plan, responses, *, model: str = "discrete"):
    """FRFPoints predicted for one plan (in the plan's order), and the DF solutions.

    ``plan`` needs ``frequency_hz``, ``amplitude``, ``excitation_channel`` and
    ``integration.harmonics`` (a :class:`sinelab.sweep.plan.SweepPlan`, or the same read
    from a measured sweep); ``model`` is one of
    :data:`~sinelab.identify.df.describing.LINEAR_MODELS`."""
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
    # each point has its own amplitude: solve row by row on the diagonal
    sol = solve(lin, nl, amps, per_row=True)
    pick = follow_branch(sol)
    rows = np.arange(f.size)
    a = sol.amplitude[rows, 0, pick]
    gain = sol.gain[rows, 0, pick]
    count = sol.count[:, 0]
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
