"""Dropout levels of the CD drive: predictions (eqs. 14-15), the time-domain search, storage.

Truths, none taken from the code under test:

* exact linear theory for the low-gain drive (alpha = 0): the steady error amplitude is
  ``i |PS|`` with ``PS = -P / (1 + P C_nom)`` of the simulator's own discrete blocks, so
  the largest force that keeps ``|e| <= e_max`` is ``e_max / |PS|`` (sampling the peak at
  90 kHz loses less than 0.1 % below 1 kHz);
* the saturation limit: where ``|C| e_max > o_sat`` the output saturates before the error
  reaches ``e_max``, so the search must report saturation below the track-loss level;
* the sector of the dead zone, ``0 <= D <= alpha``: the nominal drive's levels lie between
  the two linear limits (where neither saturates), and the describing function predicts
  them to within what the search measures (about 1.2 %; the tolerance is 2.5 %);
* the paper's table: dropout improvement <= 6x near 50 Hz (saturation), 5.9x at 50 Hz in
  the linear limit, 11x (= 1 + alpha) expected at low frequency from eq. (14) alone;
* an HDF5 round trip is exact; the layout is readable with plain h5py; configs name the
  bad key.
"""

from __future__ import annotations

import textwrap
import tomllib

import h5py
import numpy as np
import pytest

from sinelab.data import shipped_path
from sinelab.data.dropout_store import (LIMIT_CODES, DropoutDataset, DropoutLevels,
                                        dropout_summaries, read_dropout, write_dropout)
from sinelab.data.errors import ConfigError, StoreError
from sinelab.data.store import Store
from sinelab.identify.df.dropout import load_dropout_config, parse_dropout_config, run_dropout
from sinelab.identify.df.dropout_prediction import predicted_dropout
from sinelab.identify.df.dropout_search import TrialEvent, search_dropout
from sinelab.instruments import open_instrument

DRIVE = {"kind": "sim:cd-drive"}
LOW = {"kind": "sim:cd-drive", "alpha": 0.0}
HIGH = {"kind": "sim:cd-drive", "delta": 0.0}
#: frequencies of the searches (Hz): saturation-limited, near the paper's 50 Hz, and above
FREQS = np.array([20.0, 50.0, 100.0, 300.0, 1000.0])
RTOL = 5e-3
#: an initial bracket that knows nothing of the predictions (N)
BRACKET = {"lo": 1e-3, "hi": 1.0}


@pytest.fixture(scope="module")
def drives():
    insts = {k: open_instrument(c) for k, c in (("low", LOW), ("nominal", DRIVE),
                                                 ("high", HIGH))}
    yield insts
    for inst in insts.values():
        inst.close()


@pytest.fixture(scope="module")
def searched(drives):
    return {k: search_dropout(inst, FREQS, rtol=RTOL, **BRACKET) for k, inst in drives.items()}


def ps_discrete(inst, f, gain=0.0):
    """``PS`` and ``C`` of the simulated loop from its discrete blocks, gain ``D`` on C_add."""
    d = inst.program.discrete
    P, cn, ca = (d[k].freqresp(f) for k in ("P", "C_nom", "C_add"))
    C = cn * (1 + gain * ca)
    return -P / (1 + P * C), C


# --------------------------------------------------------------------------------------
# (a) the linear low-gain limit is exact linear theory
# --------------------------------------------------------------------------------------

def test_low_gain_search_equals_exact_linear_theory(drives, searched):
    inst = drives["low"]
    p = inst.model.p
    PS, C = ps_discrete(inst, FREQS)
    theory = p["e_max"] / np.abs(PS)
    assert np.all(np.abs(C) * p["e_max"] < p["o_sat"])  # saturation does not limit here
    s = searched["low"]
    assert s.limit == ("track",) * FREQS.size
    # bracket half-width (rtol/2) + 0.1 % for the sampled peak and the ramp's transient
    np.testing.assert_allclose(s.i_drop, theory, rtol=RTOL / 2 + 1e-3)
    assert np.all(s.i_lo <= theory * 1.001) and np.all(s.i_hi >= theory * 0.999)
    assert np.all(s.i_hi / s.i_lo - 1 < RTOL)
    # and the prediction of the discrete model is the same closed form
    pred = predicted_dropout(inst.model, FREQS, model_kind="discrete", instrument=inst)
    np.testing.assert_allclose(pred.low_gain.i_track, theory, rtol=1e-12)
    assert pred.low_gain.limit == ("track",) * FREQS.size


def test_continuous_and_discrete_predictions_agree_in_the_linear_limits(drives):
    inst = drives["nominal"]
    f = np.geomspace(10, 1000, 7)
    c = predicted_dropout(inst.model, f)
    d = predicted_dropout(inst.model, f, model_kind="discrete")  # compiled from the model
    for key in ("low_gain", "high_gain"):
        np.testing.assert_allclose(getattr(d, key).i_track, getattr(c, key).i_track, rtol=2e-3)
        np.testing.assert_allclose(getattr(d, key).o_hat, getattr(c, key).o_hat, rtol=2e-3)
    assert np.all(c.low_gain.gain == 0) and np.all(c.high_gain.gain == inst.model.p["alpha"])
    assert c.model_kind == "continuous" and d.model_kind == "discrete"


# --------------------------------------------------------------------------------------
# (b) saturation limits the high-gain drive at low frequency
# --------------------------------------------------------------------------------------

def test_high_gain_saturates_before_it_loses_track(drives, searched):
    inst = drives["high"]
    p = inst.model.p
    PS, C = ps_discrete(inst, FREQS[:1], gain=p["alpha"])
    assert abs(C[0]) * p["e_max"] > 3 * p["o_sat"]  # |C| e_max = 289 mN > 90 mN at 20 Hz
    i_track = p["e_max"] / abs(PS[0])
    i_sat = p["o_sat"] / abs(C[0] * PS[0])  # the output amplitude reaches o_sat
    s = searched["high"]
    assert s.limit[0] == "saturation"
    assert s.i_drop[0] < i_track / 3
    assert s.i_drop[0] == pytest.approx(i_sat, rel=RTOL / 2 + 1e-3)
    pred = predicted_dropout(inst.model, FREQS[:1], model_kind="discrete", instrument=inst)
    assert pred.high_gain.limit == ("saturation",)
    assert pred.high_gain.i_sat[0] == pytest.approx(i_sat, rel=1e-12)


def test_saturation_is_reported_first_when_both_limits_fire(drives):
    # at 3x the saturation level both flags fire in the first block; saturation came first
    inst = drives["high"]
    s = search_dropout(inst, 20.0, rtol=0.2, lo=0.05, hi=0.27)
    assert s.limit == ("saturation",)
    inst.reset()
    fs = inst.sample_rate_hz
    t = np.arange(int(0.5 * fs)) / fs
    w = np.clip(t / 0.25, 0, 1)
    rec = inst.run({"i": 0.27 * 0.5 * (1 - np.cos(np.pi * w)) * np.sin(2 * np.pi * 20 * t)})
    assert rec.flags["saturated"] and rec.flags["track_loss"]
    e, o = rec.data["e"], rec.data["o"]
    p = inst.model.p
    assert np.argmax(np.abs(o) >= p["o_sat"]) < np.argmax(np.abs(e) > p["e_max"])


# --------------------------------------------------------------------------------------
# (c) the nominal nonlinear drive: between the linear limits; eq. (14) vs the search
# --------------------------------------------------------------------------------------

def test_nominal_drive_lies_between_the_linear_limits(drives, searched):
    inst = drives["nominal"]
    pred = predicted_dropout(inst.model, FREQS, model_kind="discrete", instrument=inst)
    lo = np.minimum(pred.low_gain.i_drop, pred.high_gain.i_drop)
    hi = np.maximum(pred.low_gain.i_drop, pred.high_gain.i_drop)
    m = searched["nominal"].i_drop
    tol = RTOL / 2 + 1e-3
    assert np.all(m >= lo * (1 - tol)) and np.all(m <= hi * (1 + tol))
    # and between the two measured linear limits
    a, b = searched["low"].i_drop, searched["high"].i_drop
    assert np.all(m >= np.minimum(a, b) * (1 - 2 * tol))
    assert np.all(m <= np.maximum(a, b) * (1 + 2 * tol))


@pytest.mark.parametrize("model_kind", ["discrete", "continuous"])
def test_describing_function_predicts_the_nominal_search(drives, searched, model_kind):
    # measured here: -0.2 % (20 Hz, saturation), +1.2 % (50 Hz), +0.9 % (100 Hz),
    # +0.3 % (300 Hz), 0.0 % (1 kHz), the search's own rtol/2 = 0.25 % included
    inst = drives["nominal"]
    pred = predicted_dropout(inst.model, FREQS, model_kind=model_kind, instrument=inst)
    s = searched["nominal"]
    np.testing.assert_allclose(s.i_drop, pred.i_drop, rtol=0.025)
    assert s.limit == pred.limit == ("saturation", "track", "track", "track", "track")
    assert np.all(pred.nominal.gain == pytest.approx(
        float(inst.model.nonlinearity().describing_function(inst.model.p["e_max"]).real)))
    assert np.all(pred.o_hat[1:] <= inst.model.p["o_sat"])


def test_saturation_balance_and_simple(drives):
    inst = drives["nominal"]
    f = np.array([10.0, 30.0, 100.0])
    b = predicted_dropout(inst.model, f, saturation="balance")
    s = predicted_dropout(inst.model, f, saturation="simple")
    for key in ("low_gain", "high_gain"):  # a constant gain: the same
        np.testing.assert_allclose(getattr(b, key).i_sat, getattr(s, key).i_sat, rtol=1e-9)
    np.testing.assert_allclose(b.i_track, s.i_track, rtol=0)
    assert b.limit[:2] == ("saturation", "saturation") and b.limit[2] == "track"
    # at the balanced amplitude the output amplitude is o_sat
    p = inst.model.p
    P, cn, ca = (inst.model.plant().freqresp(f), inst.model.c_nom().freqresp(f),
                 inst.model.c_add().freqresp(f))
    dz = inst.model.nonlinearity()
    for k in range(2):
        i = b.i_sat[k]
        # solve e = i |PS(D(e))| by fixed point, then |C(D(e))| e must be o_sat
        e = p["e_max"]
        for _ in range(200):
            d = float(dz.describing_function(e).real)
            e = i * abs(P[k] / (1 + P[k] * cn[k] * (1 + d * ca[k])))
        d = float(dz.describing_function(e).real)
        assert abs(cn[k] * (1 + d * ca[k])) * e == pytest.approx(p["o_sat"], rel=1e-6)


# --------------------------------------------------------------------------------------
# (d) the improvement ratio against the paper's table
# --------------------------------------------------------------------------------------

def test_improvement_ratio_near_50_hz_is_at_most_6(searched, drives):
    k = int(np.nonzero(FREQS == 50.0)[0][0])
    nominal = searched["nominal"].i_drop[k] / searched["low"].i_drop[k]
    high = searched["high"].i_drop[k] / searched["low"].i_drop[k]
    assert 5.4 < nominal <= 6.0  # measured 5.67 (nominal drive, track loss)
    assert 5.4 < high <= 6.0  # measured 5.82 (high-gain limit, saturated)
    assert searched["high"].limit[k] == "saturation"
    pred = predicted_dropout(drives["nominal"].model, 50.0)
    # the paper's 5.9x at 50 Hz: the linear limits by eq. (14) alone
    assert pred.improvement("high_gain", track_only=True)[0] == pytest.approx(5.9, abs=0.05)


def test_low_frequency_ratio_is_11x_by_eq14_but_saturation_caps_it(drives, searched):
    model = drives["nominal"].model
    pred = predicted_dropout(model, [0.1, 1.0, 10.0])
    ratio = pred.improvement("high_gain", track_only=True)
    assert ratio[0] == pytest.approx(1 + model.p["alpha"], rel=0.01)  # 11x towards DC
    assert ratio[2] == pytest.approx(10.5, abs=0.1)
    # with the output limit the drive gains far less: the force must stay under ~o_sat
    k = 0  # 20 Hz
    measured = searched["high"].i_drop[k] / searched["low"].i_drop[k]
    assert measured == pytest.approx(model.p["o_sat"] / searched["low"].i_drop[k], rel=0.01)
    assert measured < 3.0


# --------------------------------------------------------------------------------------
# the search itself
# --------------------------------------------------------------------------------------

def test_search_widens_a_wrong_bracket_and_reports_progress(drives):
    inst = drives["low"]
    events: list[TrialEvent] = []
    s = search_dropout(inst, [100.0, 300.0], rtol=0.02, lo=1e-6, hi=2e-6,
                       progress=events.append)
    theory = inst.model.p["e_max"] / np.abs(ps_discrete(inst, s.frequency_hz)[0])
    np.testing.assert_allclose(s.i_drop, theory, rtol=0.011)
    assert [e.finished for e in events].count(True) == 2
    assert len(events) == int(s.trials.sum()) + 2
    assert all(e.fired in (None, "track", "saturation") for e in events)
    s2 = search_dropout(inst, 100.0, rtol=0.02, lo=1.0, hi=2.0)  # both ends lose track
    assert s2.i_drop[0] == pytest.approx(theory[0], rel=0.011)


def test_search_refuses_bad_arguments(drives):
    inst = drives["low"]
    with pytest.raises(ConfigError, match="rtol = 0"):
        search_dropout(inst, 100.0, rtol=0)
    with pytest.raises(ConfigError, match="periods = 0"):
        search_dropout(inst, 100.0, periods=0)
    with pytest.raises(ConfigError, match="frequency_hz = 40000"):
        search_dropout(inst, 40000.0)
    with pytest.raises(ConfigError, match="lo = 2"):
        search_dropout(inst, 100.0, lo=2.0, hi=1.0)
    with pytest.raises(ConfigError, match="model_kind = 'exact'"):
        predicted_dropout(inst.model, 100.0, model_kind="exact")


# --------------------------------------------------------------------------------------
# (e) configs, run and storage
# --------------------------------------------------------------------------------------

SMALL = """
    name = "dropout-small"
    [instrument]
    kind = "sim:cd-drive"
    delta = 5e-8
    [dropout]
    list_hz = [30.0, 100.0, 500.0]
    periods = 10
    ramp_periods = 5
    rtol = 0.05
    model = "discrete"
    compare_linear = true
"""


@pytest.fixture(scope="module")
def small_study():
    return run_dropout(parse_dropout_config(textwrap.dedent(SMALL)))


def test_shipped_example_parses_to_its_toml():
    path = shipped_path("examples/cd-dropout.toml")
    t = tomllib.loads(path.read_text())
    cfg = load_dropout_config(path)
    assert cfg.name == t["name"] and cfg.instrument == t["instrument"]
    d = t["dropout"]
    np.testing.assert_allclose(cfg.frequency_hz,
                               np.geomspace(d["start_hz"], d["stop_hz"], d["points"]))
    assert (cfg.periods, cfg.ramp_periods, cfg.rtol) == (d["periods"], d["ramp_periods"],
                                                         d["rtol"])
    assert cfg.model_kind == d["model"] and cfg.compare_linear is d["compare_linear"]
    assert cfg.source == path.read_text()


def test_run_dropout_fills_every_variant(small_study):
    ds = small_study
    assert list(ds.levels) == ["nominal", "low_gain", "high_gain"]
    assert all(lv.measured for lv in ds.levels.values())
    np.testing.assert_allclose(ds.nominal.i_drop_measured, ds.nominal.i_drop_predicted,
                               rtol=0.05)
    assert ds.metadata["instrument"]["parameters"]["delta"]["value"] == 5e-8
    assert ds.metadata["model_kind"] == "discrete"
    r = ds.improvement()
    assert r.shape == (3,) and np.all(r > 0)


def test_dropout_round_trip(tmp_path, small_study):
    ds = small_study
    path = tmp_path / "d.h5"
    write_dropout(path, ds)
    back = read_dropout(path)
    assert back.name == ds.name
    np.testing.assert_array_equal(back.frequency_hz, ds.frequency_hz)
    for key, lv in ds.levels.items():
        b = back.levels[key]
        for attr in ("i_drop_predicted", "i_track_predicted", "i_sat_predicted",
                     "o_hat_predicted", "gain_predicted", "i_drop_measured",
                     "i_drop_measured_lo", "i_drop_measured_hi", "trials"):
            np.testing.assert_array_equal(getattr(b, attr), getattr(lv, attr))
        assert b.limit_predicted == lv.limit_predicted
        assert b.limit_measured == lv.limit_measured
    assert back.metadata["config_toml"] == ds.metadata["config_toml"]
    assert back.metadata["instrument"] == ds.metadata["instrument"]
    assert back.metadata["rtol"] == ds.metadata["rtol"]
    # the layout, read with plain h5py
    with h5py.File(path, "r") as h:
        assert h.attrs["format"] == "sinelab"
        g = h["dropout"][ds.name]
        assert g.attrs["kind"] == "dropout"
        assert g["frequency_hz"].attrs["units"] == "Hz"
        assert g["i_drop_measured"].attrs["units"] == "N"
        assert g["low_gain/o_hat_predicted"].attrs["units"] == "N"
        codes = {v: k for k, v in LIMIT_CODES.items()}
        assert tuple(codes[int(c)] for c in g["limit_measured"][()]) == ds.nominal.limit_measured
    with Store(path, "r") as s:
        assert s.names() == []
        (summary,) = dropout_summaries(s.file)
    assert summary["measured"] == ["nominal", "low_gain", "high_gain"]
    # append a second study, refuse the same name, refuse an existing file
    other = DropoutDataset(name="again", frequency_hz=ds.frequency_hz,
                           levels={"nominal": ds.nominal}, metadata={"note": [1, 2]})
    write_dropout(path, other, append=True)
    with pytest.raises(StoreError, match="already holds dropout study 'again'"):
        write_dropout(path, other, append=True)
    with pytest.raises(StoreError, match="exists"):
        write_dropout(path, other)
    with pytest.raises(StoreError, match="name one"):
        read_dropout(path)
    assert read_dropout(path, "again").metadata["note"] == [1, 2]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.h5"]  # no temporary left


def test_a_file_with_only_dropout_opens(tmp_path, small_study):
    path = tmp_path / "only.h5"
    write_dropout(path, small_study)
    with h5py.File(path, "a") as h:
        del h["sweeps"]
        assert list(h) == ["dropout"]
    with Store(path, "r") as s:
        assert s.names() == []
    assert read_dropout(path).name == small_study.name


def test_predicted_only_levels_round_trip(tmp_path, drives):
    pred = predicted_dropout(drives["nominal"].model, [50.0, 500.0])
    lv = DropoutLevels(i_drop_predicted=pred.i_drop, i_track_predicted=pred.i_track,
                       i_sat_predicted=pred.i_sat, o_hat_predicted=pred.o_hat,
                       gain_predicted=pred.nominal.gain, limit_predicted=pred.limit)
    ds = DropoutDataset(name="pred", frequency_hz=pred.frequency_hz, levels={"nominal": lv})
    write_dropout(tmp_path / "p.h5", ds)
    back = read_dropout(tmp_path / "p.h5")
    assert not back.nominal.measured
    np.testing.assert_array_equal(back.nominal.i_drop_predicted, pred.i_drop)
    with pytest.raises(ConfigError, match="variant 'low_gain' is not in dropout study 'pred'"):
        back.improvement(measured=False)
    two = DropoutDataset(name="pred", frequency_hz=pred.frequency_hz,
                         levels={"nominal": lv, "low_gain": lv})
    assert np.all(two.improvement(measured=False) == 1.0)
    with pytest.raises(ConfigError, match="nominal has no measured levels"):
        two.improvement()


@pytest.mark.parametrize("edit, key", [
    (("dropout", "rtol", 0.0), "dropout.rtol = 0.0"),
    (("dropout", "periods", 0), "dropout.periods = 0"),
    (("dropout", "periods", 2.5), "dropout.periods = 2.5"),
    (("dropout", "ramp_periods", -1), "dropout.ramp_periods = -1"),
    (("dropout", "model", "exact"), "dropout.model = 'exact'"),
    (("dropout", "saturation", "never"), "dropout.saturation = 'never'"),
    (("dropout", "compare_linear", "yes"), "dropout.compare_linear = 'yes'"),
    (("dropout", "perods", 3), "dropout.perods: unknown key"),
    (("dropout", "start_hz", 10.0), "dropout.start_hz = 10.0: give either list_hz"),
    (("dropout", "list_hz", [100.0, 50.0]),
     r"dropout.list_hz = \[100.0, 50.0\]: must be strictly increasing"),
    (("dropout", "list_hz", [100.0, 40000.0]), "dropout.list_hz contains 40000.0: must be <="),
    (("dropout", "list_hz", [-1.0]), r"dropout.list_hz\[0\] = -1.0"),
    (("instrument", "kind", "sim:lti"), "instrument.kind = 'sim:lti'"),
    (("instrument", "alpha", -1.0), "instrument.alpha = -1.0"),
    (("instrument", "gain", 3.0), "instrument.gain: unknown key"),
    ((None, "name", "a b"), "name = 'a b'"),
    ((None, "extra", 1), "extra: unknown key"),
])
def test_bad_config_names_the_key(edit, key):
    table = tomllib.loads(textwrap.dedent(SMALL))
    section, k, v = edit
    (table if section is None else table[section])[k] = v
    from sinelab.identify.df.dropout import dropout_config_from_table

    with pytest.raises(ConfigError, match=key) as info:
        dropout_config_from_table(table)
    assert "\n" not in str(info.value)


def test_missing_grid_and_table_are_named():
    table = tomllib.loads(textwrap.dedent(SMALL))
    from sinelab.identify.df.dropout import dropout_config_from_table

    del table["dropout"]["list_hz"]
    table["dropout"].update(start_hz=10.0, stop_hz=40000.0, points=5)
    with pytest.raises(ConfigError, match="dropout.stop_hz = 40000.0: must be <= 36000 Hz"):
        dropout_config_from_table(table)
    table["dropout"]["stop_hz"] = 5.0
    with pytest.raises(ConfigError, match="dropout.stop_hz = 5.0: must be a number > 10"):
        dropout_config_from_table(table)
    table["dropout"]["stop_hz"] = 100.0
    assert dropout_config_from_table(table).frequency_hz.tolist() == pytest.approx(
        np.geomspace(10, 100, 5).tolist())
    table = tomllib.loads(textwrap.dedent(SMALL))
    del table["dropout"]["list_hz"]
    with pytest.raises(ConfigError, match="dropout.start_hz is missing"):
        dropout_config_from_table(table)
    del table["dropout"]
    with pytest.raises(ConfigError, match="dropout is missing"):
        dropout_config_from_table(table)


def test_sweep_dropout_cli_writes_and_lists_the_study(tmp_path):
    from click.testing import CliRunner

    from sinelab.data import shipped_path
    from sinelab.data.dropout_store import read_dropout
    from sinelab.sweep.cli.app import main

    text = shipped_path("examples/cd-dropout.toml").read_text()
    cfg = tmp_path / "d.toml"
    cfg.write_text(text)
    runner = CliRunner()
    out = tmp_path / "d.h5"
    res = runner.invoke(main, ["dropout", str(cfg), "-o", str(out), "-q"])
    assert res.exit_code == 0, res.output
    ds = read_dropout(out)
    k = int(np.argmin(np.abs(ds.frequency_hz - 50.0)))
    assert ds.nominal.i_drop_measured[k] == pytest.approx(ds.nominal.i_drop_predicted[k], rel=0.025)
    assert "dropout" in runner.invoke(main, ["show", str(out)]).stdout
    again = runner.invoke(main, ["dropout", str(cfg), "-o", str(out)])
    assert again.exit_code == 2 and again.stderr.startswith("error:")
