"""``sweep predict``: describing-function predictions of a sweep config.

The same config as a measurement gives predictions at the same frequencies, amplitudes
and directions, stored in the same HDF5 layout (sweep attribute ``kind = "prediction"``),
so export, plot, compare and report treat measurements and predictions alike. Per point
the file also holds ``diagnostics/nl_amplitude`` (the solved amplitude at the
nonlinearity's input, in its unit) and ``diagnostics/solutions`` (how many solutions the
amplitude balance has there: more than one marks a jump region). Where there are several,
each sweep follows its branch the way the measurement would: the first point takes the
smallest-amplitude solution, every next point the one closest to its predecessor, so an
up-down config predicts the hysteresis.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np

from sinelab.data.errors import ConfigError
from sinelab.data.frf import FRFPoint

from sinelab.identify.df.describing import follow_branch, linearise, predict_responses, solve

PREDICTION_EXTRA = (("nl_amplitude", "f8", ""), ("solutions", "i8", "1"))


def _zero_df(a):
    return np.zeros(np.shape(a), dtype=complex)


def loop_of(instrument):
    """The (loop, program) an instrument simulates; sim:lti as a one-block loop."""
    if hasattr(instrument, "loop") and hasattr(instrument, "program"):
        return instrument.loop, instrument.program
    if getattr(instrument, "kind", "") == "sim:lti":
        from sinelab.instruments.loop import Block, Loop, Program

        tf = instrument.tf
        if hasattr(tf, "transfer_function"):   # the modal form, as one polynomial ratio
            tf = tf.transfer_function()
        loop = Loop(name="sim:lti", inputs=("x",),
                    blocks=(Block("H", "x", "y", tf, "zoh"),),
                    units={"x": instrument.channels[0].unit, "y": instrument.channels[1].unit},
                    record=(("x", "x"), ("y", "y")))
        return loop, Program(loop, instrument.sample_rate_hz)
    raise ConfigError(f"instrument.kind = {instrument.kind!r}: predictions need a simulated "
                      "loop (sim:lti, sim:loop, sim:cd-drive)")


def predict_plan(instrument, plan, responses, *, model: str = "discrete"):
    """FRFPoints predicted for one plan (in the plan's order), and the DF solutions."""
    loop, program = loop_of(instrument)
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
        if model not in ("discrete", "continuous"):
            raise ConfigError(f"model = {model!r}: must be 'discrete' or 'continuous'")
        self.model = model
        self.attrs = {"kind": "prediction", "model": model, "method": "describing function"}

    def __repr__(self) -> str:
        return f"PlanPredictor(model={self.model!r})"

    def __call__(self, instrument, plan, responses) -> list[FRFPoint]:
        return predict_plan(instrument, plan, responses, model=self.model)[0]


def _linear(loop, program, f, exc, model):
    """A loop without nonlinearity: solved with a zero describing function, so the only
    solution is the linear response (``nl_amplitude`` is then the excitation's)."""
    from dataclasses import replace

    from sinelab.instruments.loop import NonlinearElement
    from sinelab.instruments.models import DeadZone

    dummy = replace(loop, nonlinearity=NonlinearElement(exc, "__w__", DeadZone(0.0, 0.0)))
    return linearise(dummy, program, f, excitation=exc, model=model)


def run_predictions(cfg, output, *, model: str = "discrete", append: bool = False,
                    overwrite: bool = False, suffix: str = "", method: str = "df",
                    harmonics: int | None = None) -> list[str]:
    """Predict every sweep of ``cfg`` into ``output``; returns the sweep names written.

    ``method = "df"``: the describing function; ``"hb"``: harmonic balance with
    ``harmonics`` harmonics (:class:`~.harmonic_balance.HBPredictor`), which also fills
    every channel's higher harmonics."""
    from pathlib import Path

    from sinelab.data.errors import StoreError
    from sinelab.data.store import Store, check_new_names
    from sinelab.instruments import open_instrument
    from sinelab.sweep.measure import layout_for
    from sinelab.sweep.scheduler import check_plans

    if model not in ("discrete", "continuous"):
        raise ConfigError(f"--model = {model!r}: must be 'discrete' or 'continuous'")
    if method == "df":
        if harmonics is not None:
            raise ConfigError(f"--harmonics {harmonics!r}: only with --method hb")
        predictor = PlanPredictor(model)
    elif method == "hb":
        from sinelab.identify.hb.predict import HBPredictor

        if harmonics is None:
            raise ConfigError("--method hb needs --harmonics H (an integer >= 1)")
        predictor = HBPredictor(harmonics=harmonics, model=model)
    else:
        raise ConfigError(f"--method {method!r}: must be 'df' or 'hb'")
    output = Path(output)
    plans = cfg.plans()
    with open_instrument(cfg.instrument) as inst:
        check_plans(inst, plans, cfg.responses)
        loop_of(inst)
        layout = layout_for(inst, cfg)
        from dataclasses import replace

        layout = replace(layout, flags=(), extra=tuple(predictor.extra))
        names = [p.name + suffix for p in plans]
        results = [predictor(inst, p, cfg.responses) for p in plans]
        if output.exists() and not (append or overwrite):
            raise StoreError(f"{output}: exists; use --append to add sweeps or --force to replace it")
        if append and output.exists():
            check_new_names(output, names)
            mode = "a"
        else:
            if output.exists():
                output.unlink()
            mode = "w"
        attrs: dict[str, Any] = {
            **predictor.attrs, "kind": "prediction", "model": model,
            "config_toml": cfg.source, "config_json": cfg.to_json(),
            "instrument_json": json.dumps(inst.describe(), default=str),
            "description": cfg.description,
            "config_path": str(cfg.path) if cfg.path else "",
        }
        with Store(output, mode) as store:
            for plan, name, points in zip(plans, names, results):
                w = store.create_sweep(name, layout, points_planned=len(points),
                                       attrs=dict(attrs, direction=plan.direction,
                                                  sample_rate_hz=plan.sample_rate_hz))
                for p in points:
                    w.append(p)
                w.finish("complete")
    return names


def margins_table(cfg, alphas, *, model: str = "continuous", response: str = "OL",
                  points: int = 4000):
    """The paper's Table I: margins of the linear high-gain limit (the nonlinearity as the
    constant gain ``alpha``) for every ``alpha``, and the circle criterion of the loop.

    Returns ``(rows, circle)``: one :class:`~sinelab.identify.stability.Margins` per alpha,
    and the :class:`~sinelab.identify.stability.CircleCriterion` from ``G = -(w -> x)``.
    """
    from sinelab.instruments import open_instrument

    from sinelab.identify.stability import circle_criterion, margins

    spec = next((r for r in cfg.responses if r.name == response), None)
    if spec is None:
        raise ConfigError(f"--response {response!r}: the config has no such response; "
                          f"responses: {', '.join(r.name for r in cfg.responses) or 'none'}")
    with open_instrument(cfg.instrument) as inst:
        loop, program = loop_of(inst)
        if loop.nonlinearity is None:
            raise ConfigError(f"instrument.kind = {inst.kind!r}: margins against a gain limit "
                              "need a loop with a nonlinearity")
        f_lo = max(float(np.min(cfg.frequency_hz)) / 10.0, 0.1)
        f = np.geomspace(f_lo, 0.45 * program.sample_rate_hz, points)
        lin = linearise(loop, program, f, excitation=cfg.excitation_channel, model=model)
        rows = []
        for a in alphas:
            ol = predict_responses(lin, np.full(f.size, float(a)), [spec])[spec.name]
            rows.append(margins(f, ol))
        return rows, circle_criterion(f, -lin.g)
