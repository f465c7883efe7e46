"""The simulated CD drive against the paper's continuous model (eqs. 1-4) and figures.

Truths: the continuous transfer functions of the model file evaluated directly, the
paper's phase margins (35 deg at alpha = 0, 23 deg at alpha = 10) and bandwidth (1.4 kHz),
and the linear limits as bounds of the nonlinear drive.
"""

from __future__ import annotations

import numpy as np
import pytest

from sinelab.data.errors import ConfigError
from sinelab.data.frf import ResponseSpec
from sinelab.identify.stability import crossover
from sinelab.instruments import open_instrument
from sinelab.instruments.cddrive import CDDriveModel, load_parameters
from sinelab.sweep.config import load_config
from sinelab.sweep.plan import Integration, Settling, frequency_grid, make_plans
from sinelab.sweep.scheduler import Engine
from sinelab.data import shipped_path
from sinks import ListSink

RESPONSES = (ResponseSpec("C", "o/e"), ResponseSpec("OL", "-o/u"), ResponseSpec("PS", "e/i"),
             ResponseSpec("S", "u/i"))


def sweep(instrument_cfg, freqs, amplitude=3e-3, settling=Settling(mode="adaptive", periods=10)):
    inst = open_instrument(instrument_cfg)
    plans = make_plans(name="cd", sample_rate_hz=inst.sample_rate_hz, excitation_channel="i",
                       frequency_hz=freqs, amplitude=amplitude, settling=settling,
                       integration=Integration(periods=20, harmonics=2))
    sink = ListSink()
    Engine(inst, RESPONSES).run(plans, sink)
    return inst, sink.only()


def continuous(model: CDDriveModel, f, gain):
    p = model.plant().freqresp(f)
    c = model.c_nom().freqresp(f) * (1 + gain * model.c_add().freqresp(f))
    ol = p * c
    return {"C": c, "OL": ol, "PS": -p / (1 + ol), "S": 1 / (1 + ol)}


@pytest.mark.parametrize("alpha, delta, pm_paper", [(0.0, 2e-8, 35.0), (10.0, 0.0, 23.0)])
def test_linear_limits_agree_with_the_continuous_model(alpha, delta, pm_paper):
    """alpha = 0 (low-gain limit) and alpha = 10 with delta = 0 (high-gain limit): C, OL and
    PS within 0.3 dB and 3 deg of eqs. (1)-(4) from 10 Hz to 5 kHz; phase margin read from
    the measured OL within 2 deg of the paper's, crossover within 5 % of 1.4 kHz."""
    f = frequency_grid(start_hz=10, stop_hz=5000, points=50)
    inst, pts = sweep({"kind": "sim:cd-drive", "alpha": alpha, "delta": delta}, f)
    settled = np.array([p.settled for p in pts])
    assert settled.mean() > 0.9
    ref = continuous(inst.model, f, alpha)
    for name in ("C", "OL", "PS"):
        h = np.array([p.response[name] for p in pts])[settled]
        r = h / ref[name][settled]
        assert np.max(np.abs(20 * np.log10(np.abs(r)))) < 0.3, name
        assert np.max(np.abs(np.degrees(np.angle(r)))) < 3.0, name
    ol = np.array([p.response["OL"] for p in pts])
    xo = crossover(f, ol)
    assert xo.phase_margin_deg == pytest.approx(pm_paper, abs=2.0)
    assert xo.frequency_hz == pytest.approx(1400.0, rel=0.05)
    assert not any(p.flags["track_loss"] or p.flags["saturated"] for p in pts)


def test_low_frequency_control_effort_rises_by_20log_1_plus_alpha():
    """The paper's 21 dB: |C| of the high-gain limit over the low-gain one at low frequency."""
    f = np.array([10.0, 20.0])
    _, lo = sweep({"kind": "sim:cd-drive", "alpha": 0.0}, f)
    _, hi = sweep({"kind": "sim:cd-drive", "alpha": 10.0, "delta": 0.0}, f)
    ratio_db = 20 * np.log10(abs(hi[0].response["C"] / lo[0].response["C"]))
    assert ratio_db == pytest.approx(20 * np.log10(11), abs=0.5)


def test_dead_zone_effect_grows_as_delta_shrinks_within_the_linear_limits():
    """40 Hz force of 3 mN: the radial error amplitude falls monotonically from the
    low-gain limit towards the high-gain limit as the dead zone shrinks."""
    f = np.array([40.0])

    def e_amp(cfg):
        _, pts = sweep(dict(kind="sim:cd-drive", **cfg), f)
        assert pts[0].settled
        return abs(pts[0].phasor["e"][0])

    upper = e_amp({"alpha": 0.0})
    lower = e_amp({"alpha": 10.0, "delta": 0.0})
    assert upper > 5 * lower  # the bounds are far apart at 40 Hz
    deltas = [1e-7, 5e-8, 2e-8, 1e-8, 5e-9, 1e-9]
    amps = [e_amp({"alpha": 10.0, "delta": d}) for d in deltas]
    # a dead zone larger than the error (65 nm here) is never entered: the low-gain limit
    assert deltas[0] > upper and amps[0] == pytest.approx(upper, rel=1e-9)
    # below that, each smaller dead zone lowers the error
    assert all(a > b for a, b in zip(amps, amps[1:]))
    assert all(lower < a <= upper * (1 + 1e-6) for a in amps)
    # the smallest dead zone is close to the high-gain limit
    assert amps[-1] < 1.5 * lower


def test_parameters_can_be_overridden_and_loaded_from_a_file(tmp_path):
    shipped = load_parameters()
    assert shipped["alpha"]["value"] == 10.0 and shipped["o_sat"]["unit"] == "N"
    inst = open_instrument({"kind": "sim:cd-drive", "alpha": 2.5, "o_sat": 0.05})
    assert inst.model.p["alpha"] == 2.5 and inst.model.p["o_sat"] == 0.05
    desc = inst.describe()
    assert desc["parameters"]["alpha"]["value"] == 2.5
    assert "provenance" in desc["parameters"]["m"]
    text = shipped_path("drives/heertjes2006.toml").read_text().replace(
        'm = { value = 7.0e-4', 'm = { value = 1.4e-3')
    own = tmp_path / "mydrive.toml"
    own.write_text(text)
    mine = open_instrument({"kind": "sim:cd-drive", "parameters": str(own)})
    assert mine.model.p["m"] == 1.4e-3
    f = np.array([10.0, 1000.0])
    np.testing.assert_allclose(mine.model.plant().freqresp(f),
                               CDDriveModel(dict(inst.model.p, m=1.4e-3)).plant().freqresp(f))


@pytest.mark.parametrize("cfg, words", [
    ({"alpha": -1.0}, ["instrument.alpha", "-1.0"]),
    ({"mass": 1.0}, ["instrument.mass", "unknown key"]),
    ({"delay_samples": 1.5}, ["instrument.delay_samples", "integer"]),
    ({"parameters": "/nonexistent/drive.toml"}, ["instrument.parameters", "no such file"]),
    ({"o_sat": 0.0}, ["instrument.o_sat", "0.0"]),
])
def test_bad_drive_config_is_refused_naming_the_key(cfg, words):
    with pytest.raises(ConfigError) as info:
        open_instrument({"kind": "sim:cd-drive", **cfg})
    for w in words:
        assert w in str(info.value)


def test_shipped_cd_examples_load_with_the_drive_sample_rate():
    for name in ("cd-linear-low", "cd-linear-high", "cd-nominal-1mN", "cd-nominal-3mN",
                 "cd-nominal-9mN", "loop-cd-drive"):
        cfg = load_config(shipped_path(f"examples/{name}.toml"))
        assert cfg.sample_rate_hz == 90_000.0
        assert [r.expression for r in cfg.responses] == ["o/e", "-o/u", "e/i", "u/i"]


def test_track_loss_is_flagged_per_point_and_never_crashes_a_sweep():
    f = np.array([20.0, 40.0, 80.0])
    _, pts = sweep({"kind": "sim:cd-drive"}, f, amplitude=0.2,
                   settling=Settling(mode="fixed", periods=5))
    assert len(pts) == 3
    assert all(p.flags["track_loss"] for p in pts)
    assert any(p.flags["saturated"] for p in pts)
