"""Parametric fits of the CD-drive plant (sinelab.identify.fit.plant).

Truths: the true parameters of the simulated drive (the shipped heertjes2006 set: m = 7e-4 kg,
c = 0.04 N s/m, k = 56 N/m, omega_a = 1e5 rad/s, delay 2 samples at 90 kHz) and its exact
discrete-time plant (TransferFunction.discretise), the values a parameter file was written
with (a round trip must be exact). Sweeps: 35 points, 10 Hz-5 kHz, 3 mN, 10 settling and 10
integration periods; sensor noise on e of 1e-10 m RMS (seed 0) where noisy. At 1e-9 m the
low-frequency plant estimate is noise dominated (|U| = |S I| is small) and k is off by up to
1.6 % (inside its 95 % interval of +-17 %), so the 1 % acceptance is tested at 1e-10 m.
"""

from __future__ import annotations

import math
import tomllib

import numpy as np
import pytest

from sinelab.data.errors import ConfigError
from sinelab.data.frf import COVERAGE_95
from sinelab.identify.fit.params import load_datasets, write_parameter_file
from sinelab.identify.fit.plant import FREE_NAMES, fit_model, fitted_responses
from sinelab.instruments import open_instrument
from sinelab.instruments.cddrive import CDDriveModel, load_parameters
from sinelab.sweep.config import config_from_table
from sinelab.sweep.measure import run_config

TRUE = {"m": 7.0e-4, "c": 0.04, "k": 56.0, "omega_a": 1.0e5, "delay_s": 2 / 90_000.0}
MCK = ("m", "c", "k")
OFF = {"m": TRUE["m"] * 1.3, "c": TRUE["c"] * 0.7, "k": TRUE["k"] * 1.3}
NOISE = 1e-10


def sweep_table(name, alpha, noise):
    return {
        "name": name,
        "instrument": {"kind": "sim:cd-drive", "alpha": alpha, "noise_rms": noise, "seed": 0},
        "excitation": {"channel": "i", "amplitude": 0.003},
        "frequencies": {"start_hz": 10.0, "stop_hz": 5000.0, "points": 35},
        "settling": {"mode": "adaptive", "periods": 10, "tolerance": 1e-4, "max_s": 0.5},
        "integration": {"periods": 10, "harmonics": 2},
        "responses": {"C": "o/e", "OL": "-o/u", "PS": "e/i", "S": "u/i"},
    }


@pytest.fixture(scope="module")
def h5(tmp_path_factory):
    """One file: linear noise-free, linear noisy, nonlinear noisy, and a prediction."""
    from sinelab.sweep.workflows.predictions import run_predictions

    path = tmp_path_factory.mktemp("fit") / "sweeps.h5"
    for name, alpha, noise in (("lin-clean", 0.0, 0.0), ("lin-noisy", 0.0, NOISE),
                               ("nl-noisy", 10.0, NOISE)):
        run_config(config_from_table(sweep_table(name, alpha, noise)), path, append=True)
    run_predictions(config_from_table(sweep_table("nl-noisy", 10.0, 0.0)), path, append=True,
                    suffix="-pred")
    return path


@pytest.fixture(scope="module")
def sweeps(h5):
    return {d.name: d for d in load_datasets(h5)}


def one_line(info):
    text = str(info.value)
    assert "\n" not in text
    return text


def rel_errors(result, names=MCK):
    return {n: result.estimates[n].value / TRUE[n] - 1.0 for n in names}


# -- the plant estimate ------------------------------------------------------------------------


def test_load_datasets_leaves_out_predictions(h5):
    assert [d.name for d in load_datasets(h5)] == ["lin-clean", "lin-noisy", "nl-noisy"]
    assert [d.name for d in load_datasets(h5, ["nl-noisy"])] == ["nl-noisy"]
    with pytest.raises(ConfigError, match="'nl-noisy-pred' is not a measured sweep"):
        load_datasets(h5, ["nl-noisy-pred"])


def test_plant_estimate_is_plus_ol_over_c_and_its_uncertainty_covers_the_noise(sweeps):
    """P = OL/C = -e/u = y/u is the exact discrete plant (noise-free: within 1e-3 at every
    point, 1e-8 below 300 Hz, where the simulator's second-order sections differ from the
    exact state space by 3e-9; -OL/C would be off by a factor -1). With noise, P's
    uncertainty comes from the joint covariance of e and u (the noise enters the loop
    once): on the linear drive it covers the error as stated (1.73 u at >= 90 % of the
    points, measured 97 %; E|dP|^2/u^2 0.79). The nonlinear drive's noise grows with the
    excitation where the dead zone opens, beyond what the floor at rest shows: its points
    are flagged excess_scatter and take their own scatter, which covers 89 % (measured;
    asserted >= 80 %), the worst point 4 u off."""
    model = CDDriveModel({k: v["value"] for k, v in load_parameters().items()})
    exact = model.plant(delay_s=1.5 / 90_000.0).discretise(90_000.0)
    for name in ("lin-clean", "lin-noisy", "nl-noisy"):
        ds = sweeps[name]
        f = ds.frequency_hz
        p = ds.responses["OL"].value / ds.responses["C"].value
        np.testing.assert_allclose(p, -ds.channels["e"].fundamental / ds.channels["u"].fundamental,
                                   rtol=1e-12)
        q = p / exact.freqresp(f)
        if name == "lin-clean":
            assert np.max(np.abs(q - 1)) < 1e-3
            assert np.max(np.abs(q[f < 300] - 1)) < 1e-8   # measured 3.1e-9: the sections
            assert np.max(np.abs(q[f < 1000] - 1)) < 1e-6  # transient left, 2.8e-7
            np.testing.assert_allclose(p, ds.channels["y"].fundamental
                                       / ds.channels["u"].fundamental, rtol=1e-3)
        else:
            ol, c = ds.responses["OL"], ds.responses["C"]
            value, u = ds.ratio("e", "u", -1.0)
            np.testing.assert_allclose(value, p, rtol=1e-12)
            z = np.abs(p - exact.freqresp(f)) / u
            if name == "lin-noisy":
                assert np.mean(z <= COVERAGE_95) >= 0.9 and z.max() < 4.0, name
                assert 0.5 < np.mean(z ** 2) < 1.5
            else:
                assert np.mean(z <= COVERAGE_95) >= 0.8 and z.max() < 6.0, name
                assert ds.diagnostics["excess_scatter"].mean() > 0.5
            assert ol.value.size == c.value.size == 35


# -- acceptance ------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["lin-noisy", "nl-noisy"])
def test_fit_of_p_recovers_m_c_k_within_1_percent_with_intervals(sweeps, name):
    """Noise 1e-10 m, alpha = 0 and alpha = 10: m, c, k within 1 % (measured: <= 0.4 %),
    95 % intervals contain the truth. The uncertainties are the measured ones (the joint
    covariance of e and u, see above): chi2/dof of the right model is near 1 (measured
    0.76 linear, 2.1 nonlinear, whose grown noise the points' own scatter estimates), so
    the intervals are the data's: half-widths below 0.1 % (m) and 6 % (c, k). (With the
    channels taken as independent and their broadband residual as the noise, chi2/dof was
    0.02-0.06: the intervals were 4-7x too wide.)"""
    r = fit_model(sweeps[name])
    assert r.responses == ("P",) and r.sweeps == (name,) and r.model == "cd-drive"
    for n, err in rel_errors(r).items():
        assert abs(err) < 0.01, (n, err)
        assert r.estimates[n].contains(TRUE[n]), n
    assert 0.3 < r.reduced_chi2 < (1.5 if name == "lin-noisy" else 3.0)
    half = {n: (e.ci_high - e.ci_low) / 2 / TRUE[n] for n, e in r.estimates.items()}
    assert half["m"] < 1e-3 and half["c"] < 0.06 and half["k"] < 0.06, half
    assert r.n_residuals == 70 and r.dof == 67
    assert r.estimates["m"].unit == "kg" and r.estimates["c"].unit == "N s/m"
    # every other parameter of the drive is fixed at the sweep's own value
    assert set(r.values()) == set(load_parameters())
    assert r.fixed["alpha"] == (10.0 if name == "nl-noisy" else 0.0)
    assert r.fixed["noise_rms"] == NOISE


@pytest.mark.parametrize("name", ["lin-noisy", "nl-noisy"])
def test_start_30_percent_off_converges_to_the_same_values(sweeps, name):
    a = fit_model(sweeps[name])
    b = fit_model(sweeps[name], start=OFF)
    assert b.info["start"] == OFF
    for n in MCK:
        assert b.estimates[n].value == pytest.approx(a.estimates[n].value, rel=1e-6)


def test_noise_free_sweep_discrete_to_1e_6_continuous_biased_a_little(sweeps):
    """Discrete model: m, c, k within 1e-6 (measured 5e-8). The continuous P(s) on the same
    sweep: biased by 3.9e-5 (m), 6e-7 (c), 3.2e-5 (k), asserted < 2e-4, and its misfit shows
    (chi2/dof ~1900, asserted > 100; the discrete model's is < 1)."""
    ds = sweeps["lin-clean"]
    d = fit_model(ds, start=OFF)
    assert max(abs(e) for e in rel_errors(d).values()) < 1e-6
    assert d.reduced_chi2 < 1.0
    c = fit_model(ds, kind="continuous", start=OFF)
    bias = rel_errors(c)
    assert max(abs(e) for e in bias.values()) < 2e-4
    assert abs(bias["m"]) > 1e-5          # the discrete model is the better one
    assert c.reduced_chi2 > 100


def test_two_sweeps_fitted_together(sweeps):
    """The linear and the nonlinear drive share the plant: one fit of both, within 1 %."""
    r = fit_model([sweeps["lin-noisy"], sweeps["nl-noisy"]], start=OFF)
    assert r.sweeps == ("lin-noisy", "nl-noisy") and r.n_residuals == 140
    for n, err in rel_errors(r).items():
        assert abs(err) < 0.01 and r.estimates[n].contains(TRUE[n]), n


# -- through the loop --------------------------------------------------------------------


def test_ps_ol_fit_of_the_linear_drive_recovers_the_same_values(sweeps):
    """alpha = 0 through the full loop (DF machinery, exact for alpha = 0): noise-free PS and
    OL give m, c, k within 1e-4 (measured: PS 2.4e-5, OL 3e-9); noisy (1e-10) PS + OL within
    1 % of the truth (measured 0.11 %) and within 1 % of the P fit, intervals containing the
    truth."""
    clean = sweeps["lin-clean"]
    for resp in ("PS", "OL"):
        r = fit_model(clean, responses=resp, start=OFF)
        assert r.responses == (resp,)
        assert max(abs(e) for e in rel_errors(r).values()) < 1e-4, resp
    noisy = sweeps["lin-noisy"]
    loop = fit_model(noisy, responses=["PS", "OL"], start=OFF)
    plant = fit_model(noisy)
    for n, err in rel_errors(loop).items():
        assert abs(err) < 0.01 and loop.estimates[n].contains(TRUE[n]), n
        assert loop.estimates[n].value == pytest.approx(plant.estimates[n].value, rel=0.01)


def test_omega_a_and_delay_free(sweeps):
    """All five free, starting 30 % off. Noise-free, discrete: m, c, k within 1e-6 (measured
    4e-8), omega_a and delay_s within 1e-3 (measured 1.2e-4, 5.4e-5: they are strongly
    correlated through the phase). Noise 1e-10, alpha = 0 and 10: m and k within 1 %, c
    within 2 %, omega_a within 3 %, delay_s within 1.5 % (alpha = 10, seeds 0-3: c <= 1.52 %,
    omega_a <= 1.09 %, delay_s <= 0.42 %), intervals containing the truth. With five
    parameters free the damping is barely determined: c's standard error is 3.4 % at
    alpha = 10, so its bound is looser than m's and k's."""
    five = ("m", "c", "k", "omega_a", "delay_s")
    start = dict(OFF, omega_a=0.7 * TRUE["omega_a"], delay_s=1.3 * TRUE["delay_s"])
    r = fit_model(sweeps["lin-clean"], free=five, start=start)
    err = rel_errors(r, five)
    assert max(abs(err[n]) for n in MCK) < 1e-6
    assert abs(err["omega_a"]) < 1e-3 and abs(err["delay_s"]) < 1e-3
    assert r.estimates["delay_s"].unit == "s" and r.estimates["omega_a"].unit == "rad/s"
    for name in ("lin-noisy", "nl-noisy"):
        r = fit_model(sweeps[name], free=five, start=start)
        err = rel_errors(r, five)
        assert max(abs(err["m"]), abs(err["k"])) < 0.01 and abs(err["c"]) < 0.02, (name, err)
        assert abs(err["omega_a"]) < 0.03 and abs(err["delay_s"]) < 0.015, (name, err)
        assert all(r.estimates[n].contains(TRUE[n]) for n in five), name


def test_frequency_range_selects_points(sweeps):
    ds = sweeps["lin-clean"]
    inside = int(np.sum((ds.frequency_hz >= 20.0) & (ds.frequency_hz <= 2000.0)))
    r = fit_model(ds, frequency_range_hz=(20.0, 2000.0))
    assert r.n_residuals == 2 * inside and 0 < inside < len(ds)
    assert max(abs(e) for e in rel_errors(r).values()) < 1e-6
    above = fit_model(ds, frequency_range_hz=(100.0, None))
    assert above.n_residuals == 2 * int(np.sum(ds.frequency_hz >= 100.0))


def test_fitted_responses_are_the_model_at_the_fitted_values(sweeps):
    """Against the exact discrete plant with the fitted values (TransferFunction.discretise),
    and against the measured PS within 1e-3 (noise-free linear sweep)."""
    ds = sweeps["lin-clean"]
    r = fit_model(ds, free=("m", "c", "k"))
    curves = fitted_responses(r, ds)
    assert set(curves) == {"P"}
    model = CDDriveModel(r.values())
    exact = model.plant(delay_s=1.5 / 90_000.0).discretise(90_000.0).freqresp(ds.frequency_hz)
    np.testing.assert_allclose(curves["P"], exact, rtol=1e-12)
    loop = fit_model(ds, responses=["PS", "OL"])
    curves = fitted_responses(loop, ds)
    assert set(curves) == {"PS", "OL"}
    np.testing.assert_allclose(curves["PS"], ds.responses["PS"].value, rtol=1e-3)


def test_default_responses_without_c_are_those_through_the_loop(sweeps):
    """A sweep without C (no plant estimate): the default is PS, OL and S through the loop."""
    from dataclasses import replace

    ds = sweeps["lin-clean"]
    no_c = replace(ds, responses={k: v for k, v in ds.responses.items() if k != "C"})
    r = fit_model(no_c, start=OFF)
    assert r.responses == ("PS", "OL", "S")
    assert max(abs(e) for e in rel_errors(r).values()) < 1e-4
    with pytest.raises(ConfigError) as info:
        fit_model(no_c, responses="P")
    assert "'P'" in one_line(info) and "needs C and OL" in str(info.value)


# -- bad input --------------------------------------------------------------------------------


def test_bad_input_is_refused_naming_the_value(sweeps):
    ds = sweeps["lin-clean"]
    with pytest.raises(ConfigError) as info:
        fit_model(ds, free=("m", "mass"))
    msg = one_line(info)
    assert "'mass'" in msg and all(n in msg for n in FREE_NAMES)
    with pytest.raises(ConfigError) as info:
        fit_model(ds, responses="XY")
    msg = one_line(info)
    assert "'XY'" in msg and "lin-clean" in msg and "C, OL, PS, S" in msg
    with pytest.raises(ConfigError) as info:
        fit_model([])
    assert "datasets = []" in one_line(info)
    with pytest.raises(ConfigError) as info:
        fit_model(ds, kind="analog")
    assert "'analog'" in one_line(info)
    with pytest.raises(ConfigError) as info:
        fit_model(ds, start={"alpha": 1.0})
    assert "start.alpha" in one_line(info)
    with pytest.raises(ConfigError) as info:
        fit_model(ds, start={"m": -1.0})
    assert "start.m = -1.0" in one_line(info)
    with pytest.raises(ConfigError) as info:
        fit_model(ds, frequency_range_hz=(6000.0, 7000.0))
    assert "(6000.0, 7000.0)" in one_line(info)
    with pytest.raises(ConfigError) as info:
        fit_model(ds, parameters={"mass": 1.0})
    assert "parameters.mass" in one_line(info)


# -- parameter files ----------------------------------------------------------------------------


def test_parameter_file_round_trips_exactly_as_a_simulated_drive(sweeps, tmp_path):
    """The written file loads as a sim:cd-drive's parameters with every value exactly
    result.values(); a fitted delay_s stays whole samples (2) and is recorded in the
    provenance."""
    five = ("m", "c", "k", "omega_a", "delay_s")
    r = fit_model(sweeps["nl-noisy"], free=five)
    path = write_parameter_file(r, tmp_path / "FIT.toml", name="my-fit")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["FIT.toml"]   # no temp file left
    doc = tomllib.loads(path.read_text(encoding="utf-8"))
    assert doc["name"] == "my-fit" and "nl-noisy" in doc["description"]
    params = doc["parameters"]
    assert params["m"]["provenance"].startswith("fit: ") and "±" in params["m"]["provenance"]
    assert "nl-noisy" in params["k"]["provenance"] and "95 %" in params["k"]["provenance"]
    assert params["delay_samples"]["value"] == 2
    assert "delay_s" in params["delay_samples"]["provenance"] and "delay_s" not in params
    assert params["alpha"]["provenance"] == load_parameters()["alpha"]["provenance"]
    assert params["noise_rms"]["provenance"].startswith("as the fitted sweeps had it")
    values = r.values()
    # through a sweep config, as [instrument] parameters = "FIT.toml"
    table = sweep_table("refit", 10.0, 0.0)
    table["instrument"] = {"kind": "sim:cd-drive", "parameters": str(path)}
    cfg = config_from_table(table)
    with open_instrument(cfg.instrument) as inst:
        p = inst.model.p
    for name, value in values.items():
        if name == "delay_s":
            continue
        assert p[name] == value and type(p[name]) is type(value), name
    for n in five[:4]:
        assert p[n] == r.estimates[n].value
    assert p["noise_rms"] == NOISE and p["alpha"] == 10.0
    # units come from the drive's parameter file
    shipped = load_parameters()
    loaded = load_parameters(path)
    assert all(loaded[k]["unit"] == shipped[k]["unit"] for k in shipped)
    # a base file gives the name and the fixed provenance; the refit drive's plant is the fit's
    from sinelab.data import shipped_path

    write_parameter_file(r, path, base=shipped_path("drives/heertjes2006.toml"))
    assert tomllib.loads(path.read_text(encoding="utf-8"))["name"] == "heertjes2006-fit"
    with pytest.raises(ConfigError, match="does not exist"):
        write_parameter_file(r, tmp_path / "nowhere" / "FIT.toml")
