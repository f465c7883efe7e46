"""Measured against predicted responses, DF validity and the measured describing function.

Truths:
* a "measured" dataset built directly as ``H(f) * 10^(d/20) * exp(j phi)`` from a known
  ``H`` and a known perturbation ``(d, phi)``: the differences are ``d`` and ``phi``
  (wrapped), and worst, median and counts follow by hand;
* ``H = K (f/f0)^(a + jb)``, whose dB and phase are linear in ``log f``, so interpolating
  a prediction on another grid is exact;
* the dead zone's describing function by numerical Fourier integration of an inline dead
  zone, and its slope in closed form;
* on the simulated CD drive, the measured ``N = W1/E1`` against eq. (10) where the dead
  zone's input is nearly sinusoidal, and the measured responses against the continuous
  model (eqs. 1-4, 11-13) with ``D`` at the measured amplitude of ``e``.
"""

from __future__ import annotations

import math
import tomllib

import numpy as np
import pytest

from sinelab.data import shipped_path
from sinelab.data.errors import ConfigError
from sinelab.data.frf import ChannelData, FRFDataset, ResponseData
from sinelab.data.store import read_sweep
from sinelab.identify.compare import (
    compare, decade_edges, df_validity, interpolate_response, wrap_deg)
from sinelab.identify.df.measured import df_error, measured_df
from sinelab.instruments.cddrive import CDDriveModel, load_parameters
from sinelab.instruments.models import DeadZone
from sinelab.sweep.config import config_from_table
from sinelab.sweep.measure import run_config

# 13 points, none on a decade except 1000 Hz (the half-open band boundary)
F = np.array([12.0, 20, 35, 60, 110, 200, 350, 600, 1000, 1500, 2500, 5000, 9000])
K = np.arange(F.size)
D_DB = 0.1 * K * (-1.0) ** K                 # |d|: max 1.2 (k = 12), median 0.6
D_DEG_RAW = 31.0 * K - 170.0                 # k = 12: 202 -> -158 wrapped
D_DEG = np.where(D_DEG_RAW > 180, D_DEG_RAW - 360, D_DEG_RAW)
# |D_DEG| = 170 139 108 77 46 15 16 47 78 109 140 171 158: max 171 (k = 11), median 108


def resonance(f, fn=300.0, zeta=0.05):
    s = 2j * np.pi * np.asarray(f)
    wn = 2 * np.pi * fn
    return wn * wn / (s * s + 2 * zeta * wn * s + wn * wn)


def power_law(f, a=-1.5, b=2.0, gain=3.0, f0=100.0):
    """``gain (f/f0)^(a + jb)``: dB and phase both linear in log f."""
    return gain * np.exp((a + 1j * b) * np.log(np.asarray(f) / f0))


def perturb(h, d_db=D_DB, d_deg=D_DEG_RAW):
    return h * 10 ** (d_db / 20) * np.exp(1j * np.radians(d_deg))


def dataset(f, responses, *, channels=None, settled=None, flags=None, name="m",
            kind="measurement", rel_u=0.01):
    """An FRFDataset built directly. ``responses``: {name: value}; uncertainty
    ``rel_u |value|``. ``channels``: {name: (fundamental, thd)} or (phasor, u, thd)."""
    f = np.asarray(f, dtype=float)
    n = f.size
    resp = {k: ResponseData(k, "y/x", "1", np.asarray(v, complex), rel_u * np.abs(v))
            for k, v in responses.items()}
    chans = {}
    for c, spec in (channels or {}).items():
        if len(spec) == 2:
            z1, thd = spec
            phasor = np.stack([z1, 0.01 * z1], axis=1)
            unc = np.full((n, 2), 1e-6)
        else:
            phasor, unc, thd = spec
        chans[c] = ChannelData(c, "m", np.asarray(phasor, complex), np.asarray(unc, float),
                               np.zeros(n), np.zeros(n), np.asarray(thd, float), np.full(n, 80.0))
    diag = {"settled": np.ones(n, bool) if settled is None else np.asarray(settled, bool),
            "transient": np.zeros(n)}
    for k, v in (flags or {}).items():
        diag[k] = np.asarray(v, bool)
    return FRFDataset(name=name, status="complete", frequency_hz=f, amplitude=np.ones(n),
                      harmonics=np.arange(1, 3), channels=chans, responses=resp,
                      diagnostics=diag, metadata={"kind": kind})


def mask(*idx):
    m = np.zeros(F.size, bool)
    m[list(idx)] = True
    return m


# -- point by point ---------------------------------------------------------------------------


def test_wrap_deg_is_half_open_at_minus_180():
    got = wrap_deg([180.0, -180.0, 540.0, -540.0, 190.0, -190.0, 0.0, -179.5, 359.0])
    assert got.tolist() == pytest.approx([180, 180, 180, 180, -170, 170, 0, -179.5, -1],
                                         abs=1e-12)


def test_pointwise_differences_are_the_known_perturbation():
    h = resonance(F)
    meas = dataset(F, {"H": perturb(h)})
    pred = dataset(F, {"H": h}, name="p", kind="prediction")
    c = compare(meas, pred)
    assert c.method == "pointwise"
    r = c["H"]
    np.testing.assert_allclose(r.mag_db_diff, D_DB, rtol=0, atol=1e-10)
    np.testing.assert_allclose(r.phase_deg_diff, D_DEG, rtol=0, atol=1e-9)
    assert r.phase_deg_diff[12] == pytest.approx(-158.0, abs=1e-9)
    np.testing.assert_allclose(r.predicted, h, rtol=1e-15)
    # uncertainty u = 0.01 |H|: one component in dB and deg
    np.testing.assert_allclose(r.mag_db_uncertainty, 20 / math.log(10) * 0.01 / math.sqrt(2),
                               rtol=1e-12)
    np.testing.assert_allclose(r.phase_deg_uncertainty, math.degrees(0.01 / math.sqrt(2)),
                               rtol=1e-12)
    s = r.summary
    assert (s.n_points, s.n_used, s.n_flagged, s.n_invalid_df, s.n_unpredicted) == (13, 13, 0, 0, 0)
    assert s.max_abs_mag_db == pytest.approx(1.2, abs=1e-10)
    assert s.worst_mag_frequency_hz == 9000.0
    assert s.median_abs_mag_db == pytest.approx(0.6, abs=1e-10)
    assert s.max_abs_phase_deg == pytest.approx(171.0, abs=1e-9)
    assert s.worst_phase_frequency_hz == 5000.0
    assert s.median_abs_phase_deg == pytest.approx(108.0, abs=1e-9)
    # 2 u = 0.123 dB: k = 0 (0 dB) and k = 1 (0.1 dB) are within it; every phase is beyond
    assert s.n_mag_significant == 11 and s.n_phase_significant == 13
    assert (s.f_lo_hz, s.f_hi_hz) == (12.0, 9000.0)


def test_same_frequencies_to_1e_9_are_pointwise_else_interpolated():
    h = resonance(F)
    meas = dataset(F, {"H": perturb(h)})
    near = dataset(F * (1 + 1e-12), {"H": h})
    assert compare(meas, near).method == "pointwise"
    # a prediction on a superset of the measured grid is still point by point, any order
    f2 = np.concatenate((F, F[:-1] * 1.3))[::-1]
    sup = compare(meas, dataset(f2, {"H": resonance(f2)}))
    assert sup.method == "pointwise"
    np.testing.assert_allclose(sup["H"].mag_db_diff, D_DB, atol=1e-10)
    off = dataset(F * (1 + 1e-6), {"H": resonance(F * (1 + 1e-6))})
    c = compare(meas, off)
    assert c.method == "interpolated"
    assert c["H"].summary.n_unpredicted == 1          # 12 Hz lies below 12.000012 Hz
    # 1e-6 of frequency is a small shift: the differences stay close to the perturbation
    np.testing.assert_allclose(c["H"].mag_db_diff[1:], D_DB[1:], atol=1e-3)


def test_flagged_points_are_counted_and_excluded():
    h = resonance(F)
    meas = dataset(F, {"H": perturb(h)}, settled=~mask(12),
                   flags={"track_loss": mask(11), "saturated": mask(), "excess_scatter": mask(3)})
    pred = dataset(F, {"H": h})
    c = compare(meas, pred)
    assert set(c.flags) == {"unsettled", "track_loss", "saturated", "excess_scatter"}
    assert c.flagged.tolist() == mask(3, 11, 12).tolist()
    s = c["H"].summary
    assert (s.n_points, s.n_used, s.n_flagged) == (13, 10, 3)
    assert s.max_abs_mag_db == pytest.approx(1.0, abs=1e-10)      # k = 10
    assert s.max_abs_phase_deg == pytest.approx(170.0, abs=1e-9)  # k = 0
    assert not c["H"].used[[3, 11, 12]].any()
    kept = compare(meas, pred, exclude_flagged=False)["H"].summary
    assert (kept.n_used, kept.n_flagged, kept.max_abs_mag_db) == (13, 3, pytest.approx(1.2))
    lax = compare(meas, pred, ignore_flags=("excess_scatter",))
    assert lax["H"].summary.n_flagged == 2 and "excess_scatter" not in lax.flags


def test_decade_and_user_bands():
    h = resonance(F)
    meas = dataset(F, {"H": perturb(h)})
    c = compare(meas, dataset(F, {"H": h}))
    assert c.bands_hz.tolist() == [10.0, 100.0, 1000.0, 10000.0]
    b = c["H"].bands
    assert [x.n_points for x in b] == [4, 4, 5]                     # 1000 Hz in the top band
    assert [x.max_abs_mag_db for x in b] == pytest.approx([0.3, 0.7, 1.2], abs=1e-10)
    assert [x.worst_mag_frequency_hz for x in b] == [60.0, 600.0, 9000.0]
    assert [x.median_abs_mag_db for x in b] == pytest.approx([0.15, 0.55, 1.0], abs=1e-10)
    assert [x.max_abs_phase_deg for x in b] == pytest.approx([170, 47, 171], abs=1e-9)
    user = compare(meas, dataset(F, {"H": h}), bands_hz=[10, 60, 2500])["H"].bands
    # [10, 60): k = 0..2; [60, 2500] closed at the top: k = 3..10; 5 and 9 kHz in no band
    assert [x.n_points for x in user] == [3, 8]
    assert user[1].max_abs_mag_db == pytest.approx(1.0, abs=1e-10)
    assert decade_edges([20.0, 2000.0]).tolist() == [10.0, 100.0, 1000.0, 10000.0]
    assert decade_edges([100.0, 1000.0]).tolist() == [100.0, 1000.0]
    rows = c.table()
    assert len(rows) == 4 and rows[0]["band"] == "all" and rows[1]["band"] == "10-100 Hz"
    with pytest.raises(ConfigError, match="bands_hz"):
        compare(meas, dataset(F, {"H": h}), bands_hz=[100, 10])


# -- interpolation ------------------------------------------------------------------------------


def test_interpolation_is_exact_for_a_power_law_and_never_extrapolates():
    fp = np.geomspace(5.0, 2e4, 40)   # phase turns 16.6 rad over the grid: unwrapping needed
    fm = np.concatenate(([2.0], F, [3e4]))
    d_db = np.concatenate(([0.0], D_DB, [0.0]))
    d_deg = np.concatenate(([0.0], D_DEG_RAW, [0.0]))
    meas = dataset(fm, {"H": perturb(power_law(fm), d_db, d_deg)})
    pred = dataset(fp, {"H": power_law(fp)}, kind="prediction")
    c = compare(meas, pred)
    assert c.method == "interpolated"
    r = c["H"]
    assert r.unpredicted.tolist() == [True] + [False] * 13 + [True]
    assert np.isnan(r.mag_db_diff[[0, -1]]).all() and np.isnan(r.phase_deg_diff[[0, -1]]).all()
    np.testing.assert_allclose(r.mag_db_diff[1:-1], D_DB, atol=1e-9)
    np.testing.assert_allclose(r.phase_deg_diff[1:-1], D_DEG, atol=1e-8)
    np.testing.assert_allclose(r.predicted[1:-1], power_law(F), rtol=1e-11)
    s = r.summary
    assert (s.n_points, s.n_used, s.n_unpredicted) == (15, 13, 2)
    assert s.max_abs_mag_db == pytest.approx(1.2, abs=1e-9)
    assert s.median_abs_phase_deg == pytest.approx(108.0, abs=1e-8)


def test_interpolation_of_a_resonance_is_within_the_linear_interpolation_bound():
    """Linear interpolation in x = log f errs by at most h^2/8 max|g''(x)| for each of
    g = dB and g = phase; the curvature is taken from the truth (a zeta = 0.05 resonance) by
    finite differences. At 100 points per decade: measured 0.049 dB and 0.41 deg at the
    peak, bounds 0.23 dB and 0.99 deg."""
    fp = np.geomspace(1.0, 1e5, 501)
    fm = np.geomspace(10.0, 1e4, 97)
    c = compare(dataset(fm, {"H": resonance(fm)}), dataset(fp, {"H": resonance(fp)}))
    s = c["H"].summary
    assert c.method == "interpolated" and s.n_used == 97
    x = np.linspace(np.log(10.0), np.log(1e4), 200001)
    h = resonance(np.exp(x))
    step = np.log(fp[1] / fp[0])
    dx = x[1] - x[0]
    for got, g in ((s.max_abs_mag_db, 20 * np.log10(np.abs(h))),
                   (s.max_abs_phase_deg, np.degrees(np.unwrap(np.angle(h))))):
        bound = step ** 2 / 8 * np.max(np.abs(np.diff(g, 2))) / dx ** 2
        assert 0 < got <= bound


def test_a_non_finite_prediction_leaves_its_neighbours_unpredicted():
    fp = np.array([10.0, 100.0, 1000.0, 10000.0])
    hp = power_law(fp, b=1.0)   # 2.3 rad per decade: unwrappable on this grid
    hp[2] = np.nan
    got = interpolate_response(fp, hp, [50.0, 100.0, 300.0, 1000.0, 3000.0, 10000.0])
    assert np.isfinite(got).tolist() == [True, True, False, False, False, True]
    assert got[0] == pytest.approx(power_law(50.0, b=1.0), rel=1e-12)
    assert got[1] == power_law(100.0, b=1.0)


def test_errors_name_what_is_wrong():
    h = resonance(F)
    meas = dataset(F, {"H": h})
    with pytest.raises(ConfigError, match="'G' is not in sweep"):
        compare(meas, dataset(F, {"H": h}), "G")
    with pytest.raises(ConfigError, match="share no response"):
        compare(meas, dataset(F, {"G": h}))
    dup = np.array([10.0, 20.0, 20.0, 40.0])
    with pytest.raises(ConfigError, match="appears twice"):
        compare(meas, dataset(dup, {"H": resonance(dup)}))
    with pytest.raises(ConfigError, match="thd_max"):
        compare(meas, dataset(F, {"H": h}), thd_max=0)
    with pytest.raises(ConfigError, match="df_channel = 'x'"):
        compare(meas, dataset(F, {"H": h}), df_channel="x")


# -- describing-function validity --------------------------------------------------------------


def test_validity_from_the_thd_of_the_nonlinearity_input():
    thd_phi = np.array([0.01, 0.2, 0.05, np.nan, 0.1, 0.0999, 0.3, 0, 0, 0, 0, 0, 0.5])
    thd_e = np.full(F.size, 0.02)
    z = np.full(F.size, 1e-7 + 0j)
    h = resonance(F)
    chans = {"phi_in": (z, thd_phi), "e": (z, thd_e)}
    meas = dataset(F, {"H": perturb(h)}, channels=chans)
    pred = dataset(F, {"H": h})
    expect_invalid = mask(1, 3, 4, 6, 12)          # >= 0.1 or unknown
    v = df_validity(meas)
    assert v.channel == "phi_in" and v.thd_max == 0.1
    assert (~v.valid).tolist() == expect_invalid.tolist() and v.n_invalid == 5
    c = compare(meas, pred)
    s = c["H"].summary
    assert (s.n_invalid_df, s.n_used) == (5, 13)                   # counted, kept
    assert [b.n_invalid_df for b in c["H"].bands] == [2, 2, 1]
    x = compare(meas, pred, exclude_invalid_df=True)["H"].summary
    assert (x.n_invalid_df, x.n_used) == (5, 8)
    # k = 12 (1.2 dB) is gone: the worst left is k = 11 (1.1 dB), median of k = 0 2 5 7..11 is 0.75
    assert x.max_abs_mag_db == pytest.approx(1.1, abs=1e-10)
    assert x.median_abs_mag_db == pytest.approx(0.75, abs=1e-10)
    assert compare(meas, pred, df_channel="e", exclude_invalid_df=True)["H"].summary.n_used == 13
    assert df_validity(meas, thd_max=0.25).n_invalid == 3
    # no phi_in: e decides; neither: no nonlinearity to doubt, every point valid
    only_e = dataset(F, {"H": h}, channels={"e": (z, thd_phi)})
    assert df_validity(only_e).channel == "e" and df_validity(only_e).n_invalid == 5
    lin = df_validity(dataset(F, {"H": h}, channels={"y": (z, thd_phi)}))
    assert lin.channel is None and lin.valid.all()


# -- the measured describing function -------------------------------------------------------


def deadzone_df_numerically(a, alpha, delta, n=20000):
    """First-harmonic gain of an inline dead zone for x = a sin(theta): (b1 + j a1) / a."""
    theta = (np.arange(n) + 0.5) * 2 * np.pi / n
    out = []
    for ai in np.atleast_1d(a):
        x = ai * np.sin(theta)
        w = np.where(x > delta, alpha * (x - delta), np.where(x < -delta, alpha * (x + delta), 0.0))
        b1 = 2 * np.mean(w * np.sin(theta))
        a1 = 2 * np.mean(w * np.cos(theta))
        out.append((b1 + 1j * a1) / ai)
    return np.array(out)


def test_measured_df_from_synthetic_channels():
    rng = np.random.default_rng(7)
    a = np.geomspace(1e-8, 1e-6, F.size)
    theta = rng.uniform(-np.pi, np.pi, F.size)
    n_true = rng.uniform(1, 9, F.size) * np.exp(1j * rng.uniform(-0.2, 0.2, F.size))
    zin = a * np.exp(1j * theta)
    zout = n_true * zin
    u_in, u_out = 1e-3 * a, 3e-3 * np.abs(zout)
    thd = np.linspace(0.0, 0.2, F.size)
    chans = {"phi_in": (np.stack([zin, 0 * zin], 1), np.stack([u_in, u_in], 1), thd),
             "phi_out": (np.stack([zout, 0 * zout], 1), np.stack([u_out, u_out], 1), thd)}
    ds = dataset(F, {"H": np.ones(F.size)}, channels=chans, settled=~mask(0))
    m = measured_df(ds)
    np.testing.assert_allclose(m.amplitude, a, rtol=1e-14)
    np.testing.assert_allclose(m.value, n_true, rtol=1e-13)
    np.testing.assert_allclose(m.uncertainty, np.abs(n_true) * math.hypot(1e-3, 3e-3), rtol=1e-12)
    np.testing.assert_allclose(m.amplitude_uncertainty, u_in / math.sqrt(2), rtol=1e-14)
    assert m.valid.tolist() == (thd < 0.1).tolist() and m.flagged.tolist() == mask(0).tolist()
    with pytest.raises(ConfigError, match="output = 'w'"):
        measured_df(ds, output="w")


def test_df_error_against_the_dead_zone_integrated_numerically():
    alpha, delta = 10.0, 2e-8
    dz = DeadZone(alpha, delta)
    a = np.array([1e-8, 2.1e-8, 3e-8, 1e-7, 1e-6])
    truth = deadzone_df_numerically(a, alpha, delta)
    assert np.abs(truth[0]) == 0.0
    meas = truth * np.array([1, 1.02, 0.97, 1 + 0.01j, 1.0])
    meas[0] = 0.05
    err = df_error(a, meas, dz)
    np.testing.assert_allclose(err.predicted[1:], truth[1:], rtol=1e-6)
    np.testing.assert_allclose(err.relative_error[1:], [0.02, 0.03, 0.01, 0.0], atol=1e-6)
    assert np.isnan(err.relative_error[0]) and err.abs_error[0] == pytest.approx(0.05)
    assert np.isnan(err.uncertainty).all()
    # uncertainty: N's, and the amplitude's through dN/da = (4 alpha / (pi a)) r sqrt(1 - r^2)
    r = delta / a[1:]
    slope = 4 * alpha / (np.pi * a[1:]) * r * np.sqrt(1 - r * r)
    ua = 1e-3 * a
    e2 = df_error(a, meas, dz, uncertainty=0.01, amplitude_uncertainty=ua)
    np.testing.assert_allclose(e2.uncertainty[1:], np.hypot(0.01, slope * ua[1:]), rtol=1e-5)
    with pytest.raises(ConfigError, match="shape"):
        df_error(a, meas[:3], dz)


# -- end to end on the simulated drive ------------------------------------------------------


@pytest.fixture(scope="module")
def nominal_sweep(tmp_path_factory):
    """cd-nominal-3mN.toml, shortened to 15 points 20 Hz .. 2 kHz (about 1 s)."""
    table = tomllib.loads(shipped_path("examples/cd-nominal-3mN.toml").read_text())
    table["frequencies"] = {"start_hz": 20.0, "stop_hz": 2000.0, "points": 15}
    out = tmp_path_factory.mktemp("compare") / "nominal.h5"
    run_config(config_from_table(table), out)
    return read_sweep(out)


def test_measured_df_of_the_drive_agrees_with_eq_10_where_the_input_is_sinusoidal(nominal_sweep):
    """Measured 20 Hz .. 2 kHz: THD of phi_in from 0.175 (39 Hz) down to 6e-4; where it is
    below 0.05 (278 Hz and up, 7 points) |N - N(a)| / N(a) <= 0.60 % (at THD 0.033); at
    THD 0.055 it is 2.0 %, at 0.08 4.0 %, and 7 % to 46 % where THD > 0.1. Bound: 1 %."""
    ds = nominal_sweep
    m = measured_df(ds)
    err = m.error(DeadZone(10.0, 2e-8))
    sine = m.input_thd < 0.05
    assert np.count_nonzero(sine) >= 6
    assert np.nanmax(err.relative_error[sine]) < 0.01
    # the measurement noise explains a small part only: the rest is the harmonics' effect
    assert np.all(err.uncertainty[sine] < 3e-3 * np.abs(err.predicted[sine]))
    # the validity indicator separates: every invalid point is worse than every sine one
    assert (~m.valid).sum() >= 4
    assert np.min(err.relative_error[~m.valid]) > 5 * np.max(err.relative_error[sine])
    np.testing.assert_allclose(m.amplitude, np.abs(ds.channels["e"].fundamental), rtol=1e-12)


def test_drive_responses_against_the_continuous_model_at_the_measured_amplitude(nominal_sweep):
    """Prediction built here from eqs. (1)-(4), (11)-(13) with D(|E1|) of eq. (10): where
    phi_in's THD < 0.05 the measured C, OL, PS, S agree to 0.029 dB and 0.15 deg (bound:
    the simulator's stated 0.1 dB / 1 deg against the continuous model); over all DF-valid
    points (THD < 0.1) to 0.16 dB and 1.5 deg; with the invalid points 1.7 dB and 9.8 deg."""
    ds = nominal_sweep
    model = CDDriveModel({k: v["value"] for k, v in load_parameters().items()})
    f = ds.frequency_hz
    d = DeadZone(10.0, 2e-8).describing_function(np.abs(ds.channels["e"].fundamental))
    p = model.plant().freqresp(f)
    c = model.c_nom().freqresp(f) * (1 + d * model.c_add().freqresp(f))
    resp = {"C": c, "OL": p * c, "PS": -p / (1 + p * c), "S": 1 / (1 + p * c)}
    pred = dataset(f, resp, name="continuous", kind="prediction", rel_u=0.0)
    sine = compare(ds, pred, thd_max=0.05, exclude_invalid_df=True)
    valid = compare(ds, pred, exclude_invalid_df=True)
    every = compare(ds, pred)
    assert sine.method == "pointwise" and set(sine.responses) == {"C", "OL", "PS", "S"}
    n_invalid = int(np.count_nonzero(~(ds.channels["phi_in"].thd < 0.1)))
    for name in resp:
        s, v, e = sine[name].summary, valid[name].summary, every[name].summary
        assert s.n_used >= 4
        assert s.max_abs_mag_db < 0.1 and s.max_abs_phase_deg < 1.0
        assert v.max_abs_mag_db < 0.3 and v.max_abs_phase_deg < 3.0
        assert e.n_invalid_df == n_invalid >= 4
        assert e.max_abs_mag_db > 1.0 and e.max_abs_phase_deg > 5.0
        assert e.n_flagged == int(np.count_nonzero(every.flagged))
