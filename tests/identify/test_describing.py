"""Describing-function predictions of Lur'e loops.

Truths: the linear transfer functions of the model file (the linear limits must come out
exactly), simulated sweeps of the same loops, the residual of the amplitude balance, and a
hardening loop whose three solutions and up/down hysteresis the simulator shows.
"""

from __future__ import annotations

import numpy as np
import pytest
from click.testing import CliRunner

from sinelab.data import shipped_path
from sinelab.data.frf import ResponseSpec
from sinelab.data.store import read_sweep
from sinelab.identify.df.describing import follow_branch, linearise, predict_responses, solve
from sinelab.instruments import open_instrument
from sinelab.instruments.loop import Block, Junction, Loop, LoopInstrument, NonlinearElement
from sinelab.instruments.models import DeadZone, TransferFunction
from sinelab.sweep.cli.app import main
from sinelab.sweep.config import config_from_table
from sinelab.sweep.measure import run_config
from sinelab.sweep.plan import Integration, Settling, make_plans
from sinelab.sweep.scheduler import Engine
from sinelab.sweep.workflows.predictions import run_predictions
from sinks import ListSink

R = (ResponseSpec("C", "o/e"), ResponseSpec("OL", "-o/u"), ResponseSpec("PS", "e/i"),
     ResponseSpec("S", "u/i"))


def drive_table(name, instrument, points=25, amplitude=3e-3, stop=5000.0):
    return {"name": name, "instrument": {"kind": "sim:cd-drive", **instrument},
            "excitation": {"channel": "i", "amplitude": amplitude},
            "frequencies": {"start_hz": 10.0, "stop_hz": stop, "points": points},
            "settling": {"mode": "adaptive", "periods": 10, "max_s": 2.0},
            "integration": {"periods": 20, "harmonics": 4},
            "responses": {r.name: r.expression for r in R}}


@pytest.mark.parametrize("gain", [0.0, 10.0])
def test_linear_limits_equal_the_model_transfer_functions(gain):
    cd = open_instrument({"kind": "sim:cd-drive"})
    m = cd.model
    f = np.geomspace(1, 40_000, 300)
    lin = linearise(cd.loop, cd.program, f, excitation="i", model="continuous")
    pred = predict_responses(lin, np.full(f.size, gain), R)
    p, cn, ca = m.plant().freqresp(f), m.c_nom().freqresp(f), m.c_add().freqresp(f)
    c = cn * (1 + gain * ca)
    np.testing.assert_allclose(pred["C"], c, rtol=1e-12)
    np.testing.assert_allclose(pred["OL"], p * c, rtol=1e-12)
    np.testing.assert_allclose(pred["PS"], -p / (1 + p * c), rtol=1e-12)
    np.testing.assert_allclose(pred["S"], 1 / (1 + p * c), rtol=1e-12)


@pytest.mark.parametrize("instrument", [{"alpha": 0.0}, {"alpha": 10.0, "delta": 0.0}])
def test_discrete_predictions_match_simulated_linear_limits_to_001_db(tmp_path, instrument):
    cfg = config_from_table(drive_table("lin", instrument))
    run_config(cfg, tmp_path / "m.h5")
    run_predictions(cfg, tmp_path / "p.h5", model="discrete")
    meas, pred = read_sweep(tmp_path / "m.h5"), read_sweep(tmp_path / "p.h5")
    assert pred.metadata["kind"] == "prediction" and pred.metadata["model"] == "discrete"
    np.testing.assert_array_equal(pred.frequency_hz, meas.frequency_hz)
    assert np.all(pred.diagnostics["solutions"] == 1)
    for r in R:
        ratio = meas.responses[r.name].value / pred.responses[r.name].value
        assert np.max(np.abs(20 * np.log10(np.abs(ratio)))) < 0.01, r.name
        assert np.max(np.abs(np.degrees(np.angle(ratio)))) < 0.05, r.name


def test_df_prediction_of_the_nominal_drive_agrees_as_measured(tmp_path):
    """Nominal drive (alpha 10, delta 20 nm) at 3 mN. Measured in the note: worst 0.54 dB
    and 8.4 deg below 100 Hz, 0.16 dB and 3.0 deg 100 Hz-1 kHz, 0.01 dB and 0.05 deg
    above 1 kHz (discrete model). The test holds the prediction to those, with margin."""
    cfg = config_from_table(drive_table("nom", {"alpha": 10.0, "delta": 2e-8}, points=30))
    run_config(cfg, tmp_path / "m.h5")
    run_predictions(cfg, tmp_path / "p.h5", model="discrete")
    meas, pred = read_sweep(tmp_path / "m.h5"), read_sweep(tmp_path / "p.h5")
    f = meas.frequency_hz
    limits = [((10, 100), 0.7, 10.0), ((100, 1000), 0.3, 4.0), ((1000, 5001), 0.05, 0.2)]
    for name in ("C", "PS"):
        r = meas.responses[name].value / pred.responses[name].value
        db, deg = np.abs(20 * np.log10(np.abs(r))), np.abs(np.degrees(np.angle(r)))
        for (lo, hi), max_db, max_deg in limits:
            band = (f >= lo) & (f < hi)
            assert db[band].max() < max_db, (name, lo, hi, db[band].max())
            assert deg[band].max() < max_deg, (name, lo, hi, deg[band].max())
    # the DF is far from trivial there: the linear limits are several dB away
    cd = open_instrument(cfg.instrument)
    low = predict_responses(linearise(cd.loop, cd.program, f[:5], excitation="i"),
                            np.zeros(5), R)
    assert np.min(np.abs(20 * np.log10(np.abs(meas.responses["PS"].value[:5] / low["PS"])))) > 1.0


def test_amplitude_balance_is_solved_to_round_off():
    cd = open_instrument({"kind": "sim:cd-drive"})
    f = np.geomspace(10, 5000, 200)
    lin = linearise(cd.loop, cd.program, f, excitation="i")
    amps = np.geomspace(1e-4, 3e-2, 7)
    sol = solve(lin, DeadZone(10.0, 2e-8), amps)
    a, n = sol.amplitude[..., 0], sol.gain[..., 0]
    drive = np.abs(lin.t0)[:, None] * amps[None, :]
    resid = np.abs(a * np.abs(1 - n * lin.g[:, None]) - drive) / drive
    assert np.all(sol.count == 1)
    assert resid.max() < 1e-12
    # inside the dead zone the low-gain limit holds exactly: a = i |T0|
    inside = drive < 2e-8
    assert inside.any()
    np.testing.assert_allclose(a[inside], drive[inside], rtol=1e-13)


def hardening_loop():
    """A lightly damped resonance (100 Hz, zeta 0.05) with a dead-zone spring engaging
    at |x| > 0.1: the resonance bends to the right, with a jump between ~122 and 131 Hz."""
    wn = 2 * np.pi * 100
    plant = TransferFunction((wn * wn,), (1.0, 2 * 0.05 * wn, wn * wn))
    return Loop(name="hardening", inputs=("i",), blocks=(Block("P", "u", "x", plant, "zoh"),),
                junctions=(Junction("u", (("i", 1.0), ("w", -1.0))),),
                nonlinearity=NonlinearElement("x", "w", DeadZone(1.0, 0.1)),
                units={"i": "N", "x": "m", "u": "N", "w": "N"})


def test_jump_region_has_three_solutions_and_sweeps_land_on_them():
    fs = 20_000.0
    inst = LoopInstrument(hardening_loop(), fs)
    f = np.linspace(80, 200, 31)
    lin = linearise(inst.loop, inst.program, f, excitation="i")
    sol = solve(lin, inst.loop.nonlinearity.nonlinearity, np.array([0.05]))
    multi = f[sol.count[:, 0] > 1]
    assert sol.count.max() == 3
    assert multi.min() == pytest.approx(124, abs=4.1) and multi.max() == pytest.approx(128, abs=4.1)
    # up-down simulated sweep: the up sweep rides the upper branch, the down sweep the lower
    plans = make_plans(name="j", sample_rate_hz=fs, excitation_channel="i", frequency_hz=f,
                       amplitude=0.05, direction="up-down",
                       settling=Settling(mode="adaptive", max_s=3.0),
                       integration=Integration(periods=10))

    sink = ListSink()
    Engine(inst, [ResponseSpec("H", "x/i")]).run(plans, sink)
    up = np.array([abs(p.phasor["x"][0]) for p in sink.points["j-up"]])
    down = np.array([abs(p.phasor["x"][0]) for p in sink.points["j-down"]])[::-1]
    jump = sol.count[:, 0] == 3
    np.testing.assert_allclose(up[jump], sol.amplitude[jump, 0, 2], rtol=0.01)
    np.testing.assert_allclose(down[jump], sol.amplitude[jump, 0, 0], rtol=0.01)
    assert np.all(up[jump] > 2 * down[jump])          # hysteresis
    # and follow_branch predicts the same: smallest first, then the nearest
    up_pick = follow_branch(sol)
    down_pick = follow_branch(sol, order=range(f.size - 1, -1, -1))
    assert np.all(up_pick[jump] == 2) and np.all(down_pick[jump] == 0)


def test_sweep_predict_cli_writes_predictions_in_the_measurement_layout(tmp_path):
    runner = CliRunner()
    cfg = str(shipped_path("examples/cd-nominal-3mN.toml"))
    out = tmp_path / "pred.h5"
    res = runner.invoke(main, ["predict", cfg, "-o", str(out)])
    assert res.exit_code == 0, res.output
    assert "predicted cd-nominal-3mN (discrete model): 80 points" in res.stdout
    res = runner.invoke(main, ["predict", cfg, "-o", str(out), "--append", "--model",
                               "continuous", "--suffix", "-cont"])
    assert res.exit_code == 0, res.output
    shown = runner.invoke(main, ["show", str(out)]).stdout
    assert "cd-nominal-3mN " in shown and "cd-nominal-3mN-cont" in shown and "prediction" in shown
    csv = tmp_path / "p.csv"
    assert runner.invoke(main, ["export", str(out), "--sweep", "cd-nominal-3mN", "-o",
                                str(csv)]).exit_code == 0
    ds = read_sweep(out, "cd-nominal-3mN-cont")
    assert ds.metadata["model"] == "continuous"
    assert np.all(ds.diagnostics["nl_amplitude"] > 0)
    bad = runner.invoke(main, ["predict", cfg, "-o", str(out)])
    assert bad.exit_code == 2 and "exists" in bad.stderr
