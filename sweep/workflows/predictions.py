"""Predictions of a whole sweep config into a file, and the margins table of its loop.

:func:`run_predictions` predicts every sweep of a :class:`~sinelab.sweep.config.SweepConfig`
(the describing function, :class:`~sinelab.identify.df.predict.PlanPredictor`, or harmonic
balance, :class:`~sinelab.identify.hb.predict.HBPredictor`) at the frequencies, amplitudes
and directions a measurement of it would have, and stores them in the measurement's HDF5
layout (sweep attribute ``kind = "prediction"``), so that export, plot, compare and report
treat measurements and predictions alike. :func:`margins_table` gives the paper's Table I:
the stability margins of the loop's linear high-gain limits and its circle criterion.

Both are what ``sweep predict`` and ``sweep margins`` run; they join the measuring core
(configs, plans, the file layout) with ``identify``, hence a workflow. Their errors name
the Python parameters.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np

from sinelab.data.errors import ConfigError

__all__ = ["margins_table", "placed_plan", "run_predictions"]


def run_predictions(cfg, output, *, model: str = "discrete", append: bool = False,
                    overwrite: bool = False, suffix: str = "", method: str = "df",
                    harmonics: int | None = None) -> list[str]:
    """Predict every sweep of ``cfg`` into ``output``; returns the sweep names written.

    Parameters
    ----------
    cfg : sinelab.sweep.config.SweepConfig
        The sweep config; its instrument must simulate a loop (sim:lti, sim:loop,
        sim:cd-drive).
    output : str or Path
        The HDF5 file to write.
    model : {"discrete", "continuous"}
        The simulator's exact blocks, or the continuous transfer functions.
    append, overwrite : bool
        Add the sweeps to an existing sinelab file, or replace an existing file (not both).
    suffix : str
        Appended to every sweep name (``"-pred"``, ``"-hb"``).
    method : {"df", "hb"}
        The describing function, or harmonic balance with ``harmonics`` harmonics (which
        also fills every channel's higher harmonics).
    harmonics : int, optional
        The harmonics of the harmonic balance (``method = "hb"`` only).

    Returns
    -------
    list of str

    Raises
    ------
    ConfigError
        A bad ``model``, ``method`` or ``harmonics``; an instrument without a simulated
        loop; plans the instrument cannot run.
    StoreError
        ``output`` exists (without ``append`` or ``overwrite``), or already holds one of
        the names (``append``).
    """
    from dataclasses import replace
    from pathlib import Path

    from sinelab.data.errors import StoreError
    from sinelab.data.store import Store, check_new_names
    from sinelab.identify.df.predict import PlanPredictor
    from sinelab.instruments import open_instrument
    from sinelab.instruments.base import require_loop
    from sinelab.sweep.measure import layout_for
    from sinelab.sweep.scheduler import check_plans

    from sinelab.identify.df.describing import check_linear_model

    check_linear_model(model)
    if method == "df":
        if harmonics is not None:
            raise ConfigError(f"harmonics = {harmonics!r}: only with method 'hb'")
        predictor = PlanPredictor(model)
    elif method == "hb":
        from sinelab.identify.hb.predict import HBPredictor

        if harmonics is None:
            raise ConfigError("harmonics = None: method 'hb' needs harmonics (an integer >= 1)")
        predictor = HBPredictor(harmonics=harmonics, model=model)
    else:
        raise ConfigError(f"method = {method!r}: must be 'df' or 'hb'")
    if append and overwrite:
        raise ConfigError("append = True: excludes overwrite=True")
    output = Path(output)
    plans = cfg.plans()
    with open_instrument(cfg.instrument) as inst:
        check_plans(inst, plans, cfg.responses)
        require_loop(inst)
        layout = layout_for(inst, cfg)
        layout = replace(layout, flags=(), extra=tuple(predictor.extra))
        names = [p.name + suffix for p in plans]
        plans = [placed_plan(inst, p, cfg.responses, predictor) for p in plans]
        results = [predictor(inst, p, cfg.responses) for p in plans]
        if output.exists() and not (append or overwrite):
            raise StoreError(f"output = {str(output)!r}: exists; use append=True to add sweeps "
                             "or overwrite=True to replace it")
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

    Parameters
    ----------
    cfg : sinelab.sweep.config.SweepConfig
        A config whose instrument simulates a loop with a nonlinearity.
    alphas : sequence of float
        The gain limits.
    model : {"continuous", "discrete"}
        The continuous transfer functions (the paper's model), or the simulator's blocks.
    response : str
        The name of the config's open-loop response.
    points : int
        Frequencies of the grid the margins are found on.

    Returns
    -------
    rows : list of sinelab.identify.stability.Margins
        One per alpha.
    circle : sinelab.identify.stability.CircleCriterion
        From ``G = -(w -> x)``.
    """
    from sinelab.identify.df.describing import linearise, predict_responses
    from sinelab.identify.stability import circle_criterion, margins
    from sinelab.instruments import open_instrument
    from sinelab.instruments.base import require_loop

    spec = next((r for r in cfg.responses if r.name == response), None)
    if spec is None:
        raise ConfigError(f"response = {response!r}: the config has no such response; "
                          f"responses: {', '.join(r.name for r in cfg.responses) or 'none'}")
    with open_instrument(cfg.instrument) as inst:
        loop, program = require_loop(inst)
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


def placed_plan(instrument, plan, responses, predictor):
    """An auto-resolution plan with its points placed on the prediction itself, as a
    measurement would place them on what it measures (:func:`sinelab.sweep.resolution.place`
    with each response predicted point by point), then in the sweep's direction so that
    the prediction follows its branch from point to point; any other plan unchanged.
    Without this an auto plan would be predicted on its coarse grid only, which a report
    interpolates across the peaks the measurement resolved."""
    from dataclasses import replace

    from sinelab.sweep.resolution import place

    if not plan.resolution.auto or not plan.points:
        return plan

    def evaluate(frequency_hz):
        one = replace(plan, points=(plan.point_at(frequency_hz, 0, "grid"),))
        point = predictor(instrument, one, responses)[0]
        value = np.array([point.response[r.name] for r in responses], dtype=complex)
        return value, np.zeros(len(responses))

    grid = [p.frequency_hz for p in plan.points]
    freqs, marks = place(grid, plan.resolution, evaluate, plan.direction)
    order = np.argsort(freqs)
    if plan.direction == "down":
        order = order[::-1]
    points = tuple(plan.point_at(float(freqs[i]), k, marks[i]) for k, i in enumerate(order))
    return replace(plan, points=points)
