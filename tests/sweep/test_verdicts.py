"""Per-point verdicts on systems nobody tuned for: the acceptance of issue 15.

* The torture family (``settling_family.py``): random modal systems, 2 to 6 modes over
  three decades, slow real poles, zeros near modes; noise-free and with output noise of
  1e-5 and 1e-3 of the response; 6 systems x 3 levels x 60 points. No point claimed
  settled whose error against the exact discrete response exceeds 3 x tolerance (+ 3.5 u
  with noise), at least 90 % settled.
* Noise-free shipped linear sweeps: at most 2 % of the points within 3 x tolerance of the
  truth carry a flag.
* Coverage of |H - H_noise-free| <= 1.73 u: the drive's two linear limits with 1 nm sensor
  noise (C, PS, OL, S), where the noise enters the loop once and is coloured by it.

The seeds here are not the ones the method was developed on (bench/bench_settling.py
reports the rates over other seeds and more systems).
"""

from __future__ import annotations

import numpy as np
import pytest

import settling_family as sf
from sinelab.data import shipped_path
from sinelab.data.frf import COVERAGE_95
from sinelab.instruments import open_instrument
from sinelab.sweep.config import config_from_table, load_config
from sinelab.sweep.scheduler import Engine
from sinks import ListSink

TOL = 1e-4


@pytest.fixture(scope="module")
def family_runs():
    """Every system at every noise level (about 40 s)."""
    runs = []
    for i, system in enumerate(sf.family(6, seed=915)):
        for level in (0.0, 1e-5, 1e-3):
            runs.append((i, level, sf.sweep(system, noise_level=level, seed=100 + i)))
    return runs


def test_no_false_claims_on_the_torture_family(family_runs):
    points = sum(len(r.h) for _, _, r in family_runs)
    assert points >= 1000
    wrong = [(i, level, f"{r.frequency_hz[k]:.1f} Hz", f"{r.error[k]:.1e}")
             for i, level, r in family_runs for k in np.flatnonzero(r.false_claims(TOL))]
    assert wrong == []
    settled = sum(int(r.settled.sum()) for _, _, r in family_runs)
    assert settled >= 0.9 * points, settled / points


def test_the_torture_familys_uncertainty_covers_the_noise(family_runs):
    """With noise, the measured H against the same points replayed noise-free from the
    same states (the noise's part exactly): within 1.73 u for 90..98.5 % of them."""
    inside = np.concatenate([np.abs(r.h - sf.replay(r)) <= COVERAGE_95 * r.u
                             for _, level, r in family_runs if level])
    assert 0.90 <= inside.mean() <= 0.985, inside.mean()


def test_noise_free_family_points_within_the_tolerance_carry_no_flag(family_runs):
    good = flagged = 0
    for _, level, r in family_runs:
        if level == 0.0:
            g = r.error <= 3 * TOL
            good += int(g.sum())
            flagged += int((g & r.flagged).sum())
    assert flagged <= 0.02 * good, (flagged, good)


def test_adaptive_settling_takes_at_most_twice_the_oracles_time(family_runs):
    """Noise-free: the excitation time of adaptive settling against, per point, the
    shortest settling after which it stays within the tolerance (the simulator's twin)."""
    t_meas = t_orc = 0.0
    for _, level, r in family_runs:
        if level == 0.0:
            orc = np.minimum(sf.oracle(r, TOL), [p.settle_blocks_max for p in r.plan.points])
            t_meas += sf.block_seconds(r.plan, r.settle_blocks)
            t_orc += sf.block_seconds(r.plan, orc)
    assert t_meas <= 2.0 * t_orc, t_meas / t_orc


def _shipped_points(name, **instrument):
    cfg = load_config(shipped_path(f"examples/{name}"))
    inst_cfg = dict(cfg.instrument, **instrument)
    (plan,) = cfg.plans()
    sink = ListSink()
    with open_instrument(inst_cfg) as inst:
        Engine(inst, cfg.responses).run([plan], sink)
    return cfg, inst_cfg, plan, sink.only()


@pytest.mark.parametrize("name, instrument", [
    ("demo.toml", {"noise_rms": 0.0}), ("resonance.toml", {}),
    ("cd-linear-low.toml", {}), ("cd-linear-high.toml", {})])
def test_noise_free_shipped_sweeps_flag_at_most_2_percent_of_good_points(name, instrument):
    """Truth: `settling_family.shipped_truth`, the exact discrete response of each."""
    cfg, inst_cfg, plan, pts = _shipped_points(name, **instrument)
    flagged = np.array([any(p.flags.values()) or not p.settled for p in pts])
    for r, ref in sf.shipped_truth(cfg, inst_cfg, plan).items():
        h = np.array([p.response[r] for p in pts])
        good = np.abs(h / ref - 1) <= 3 * cfg.settling.tolerance
        assert good.sum() >= 0.9 * len(pts), (r, good.sum())
        assert (good & flagged).sum() <= 0.02 * good.sum(), (r, int((good & flagged).sum()))


def _drive_limit(table, noise):
    t = dict(table)
    t["instrument"] = dict(t["instrument"], noise_rms=noise, seed=5)
    cfg = config_from_table(t)
    (plan,) = cfg.plans()
    sink = ListSink()
    with open_instrument(cfg.instrument) as inst:
        Engine(inst, cfg.responses).run([plan], sink)
    return cfg, sink.only()


@pytest.mark.parametrize("name", ["cd-linear-low.toml", "cd-linear-high.toml"])
def test_in_loop_ratios_are_covered_at_their_stated_confidence(name):
    """1 nm of sensor noise enters the loop once: o and e carry it together (C = o/e is
    nearly free of it) and coloured by the loop. 200 points, fixed settling of 20 periods
    (so the noisy and noise-free sweeps settle alike and their difference is the noise's
    part exactly: the loop is linear); |R - R_noise-free| <= 1.73 u for 90..98.5 % of the
    points of every response (measured over seeds 3, 5, 6, 7 of the noise: 0.900-0.960;
    here seed 5). Before the joint covariance and the floor: C 100 % (its u 20x too
    large), OL and S 100 %, PS 98.5 %."""
    base = load_config(shipped_path(f"examples/{name}"))
    table = dict(base.raw)
    table["frequencies"] = {"start_hz": 10.0, "stop_hz": 5000.0, "points": 200}
    table["settling"] = {"mode": "fixed", "periods": 20}
    table["responses"] = {"C": "o/e", "PS": "e/i", "OL": "-o/u", "S": "u/i"}
    cfg, noisy = _drive_limit(table, 1e-9)
    _, clean = _drive_limit(table, 0.0)
    for r in cfg.responses:
        h = np.array([p.response[r.name] for p in noisy])
        h0 = np.array([p.response[r.name] for p in clean])
        u = np.array([p.response_uncertainty[r.name] for p in noisy])
        q = np.abs(h - h0) / u
        assert 0.90 <= np.mean(q <= COVERAGE_95) <= 0.985, (r.name, np.mean(q <= COVERAGE_95))
        # a standard uncertainty: E|dR|^2 / u^2 near 1 (0.7 .. 1.4 for 200 points whose u
        # is itself estimated)
        assert 0.7 < np.mean(q ** 2) < 1.4, (r.name, np.mean(q ** 2))


def test_the_issues_four_mode_plant_claims_no_false_settled_point(tmp_path):
    """The case of issue 15, as a user would run it: a noise-free four-mode sim:lti at
    20 kHz (35 Hz, zeta 0.004, time constant 1.1 s, down to 3.4 kHz), 70 points 8 Hz - 6 kHz,
    adaptive, tolerance 1e-4. Before, three points above 4.5 kHz were 'settled' up to 25x
    the tolerance off while the 35 Hz mode still rang. Truth: scipy's ZOH discretisation
    of the same polynomial, evaluated with freqz; tolerance 3 x 1e-4."""
    from scipy import signal

    from sinelab.data.store import read_sweep
    from sinelab.sweep.measure import run_config

    fs = 20000.0
    sections = [signal.TransferFunction([(2 * np.pi * f) ** 2],
                                        [1, 2 * z * 2 * np.pi * f, (2 * np.pi * f) ** 2])
                for f, z in ((35, 0.004), (260, 0.01), (1100, 0.015), (3400, 0.03))]
    num, den = np.zeros(1), np.ones(1)
    for i, s in enumerate(sections):
        rest = np.ones(1)
        for j, o in enumerate(sections):
            if j != i:
                rest = np.polymul(rest, o.den)
        num = np.polyadd(num, np.polymul(s.num, rest))
        den = np.polymul(den, s.den)
    cfg = config_from_table({
        "name": "four", "instrument": {"kind": "sim:lti", "sample_rate_hz": fs,
                                       "numerator": num.tolist(), "denominator": den.tolist()},
        "excitation": {"channel": "x", "amplitude": 1.0},
        "frequencies": {"start_hz": 8.0, "stop_hz": 6000.0, "points": 70},
        "settling": {"mode": "adaptive", "tolerance": TOL, "max_s": 20.0},
        "responses": {"H": "y/x"}})
    out = tmp_path / "four.h5"
    run_config(cfg, out)
    ds = read_sweep(out)
    bz, az, _ = signal.cont2discrete((num, den), 1 / fs, method="zoh")
    _, truth = signal.freqz(bz.ravel(), az, worN=ds.frequency_hz, fs=fs)
    err = np.abs(ds.response("H").value - truth) / np.abs(truth)
    settled = ds.diagnostics["settled"]
    assert settled.mean() >= 0.9, settled.mean()
    assert np.all(err[settled] <= 3 * TOL), (ds.frequency_hz[settled & (err > 3 * TOL)],
                                            err[settled].max())
    assert not ds.diagnostics["excess_scatter"][err <= 3 * TOL].any()
