"""Auto resolution (issue 17): where the points go, checked against the exact response.

Truths: the exact ZOH response of each system computed with scipy.signal
(``resolution_family.zoh_truth``, independent of the simulator's own model) on a dense log
grid (ratio 1 + 2e-5, five points per finest step); the closed-form peak of a resonance,
``20 log10(1 / (2 zeta sqrt(1 - zeta^2)))``; an oracle that knows the response (a greedy
walk keeping every interval's true variation within the limits, never beyond the coarse
step, never finer than ``min_step_ratio``); a fixed fine grid's sweep of a hardening loop
for its jumps; the same sweep sorted by frequency (the file reordered with h5py) for the
readers; a direct run for a campaign's variant.

The acceptance, on systems nobody tuned for (random modal systems of
``settling_family``: 2 to 6 modes with damping 0.002 to 0.05, zeros near modes, slow lags;
and three hand-made ones: a lone zeta = 0.003 mode, a mode with an anti-resonance 3 %
above, two close modes), limits 1 dB / 10 deg, ``min_step_ratio = 1.0001``:

* over every interval between neighbouring measured points that could still be split
  (ratio >= min_step_ratio^2), the true response varies by at most 2 x the limits (with
  noise: plus 5 standard uncertainties of the difference: the placement takes a change
  within 2 of them for noise, and the measured change is off by up to 3 of them);
* every peak (prominence 3 dB) is measured within 0.25 dB of its true height;
* the count is within 2 x the oracle's.

The rates are in the assertion messages; ``bench/bench_resolution.py`` reports them over
more seeds, and the points and excitation time against fixed grids.
"""

from __future__ import annotations

import dataclasses
import math
import shutil

import h5py
import numpy as np
import pandas as pd
import pytest

import resolution_family as rf
from sinelab.data.errors import ConfigError
from sinelab.data.frf import ResponseSpec
from sinelab.data.store import read_sweep, read_sweeps
from sinelab.instruments.lti import LTIInstrument
from sinelab.sweep.config import config_from_table, load_config
from sinelab.sweep.measure import run_config
from sinelab.sweep.plan import (Integration, Resolution, Settling, frequency_grid,
                                make_plans)
from sinelab.sweep.resolution import PLACEMENT_EXTRA, place
from sinelab.sweep.scheduler import Engine
from sinks import ListSink

LIMITS = (1.0, 10.0)
MIN_RATIO = 1.0001
GRID = np.geomspace(*rf.F_SWEEP, 80)


def auto(monotonic=False, **kw) -> Resolution:
    kw = {"min_step_ratio": MIN_RATIO, "max_points": 20_000, **kw}
    return Resolution(mode="auto", max_step_db=LIMITS[0], max_step_deg=LIMITS[1],
                      monotonic=monotonic, **kw)


@pytest.fixture(scope="module")
def truths():
    """The dense truth of the hand-made systems and ten random ones (about 3 s)."""
    systems = rf.hand_made() + rf.family(10, seed=1515)
    return [rf.Dense(s, rf.FS, *rf.F_SWEEP, ratio=1 + 2e-5) for s in systems]


def judge(d: rf.Dense, f, grid=GRID, u=0.0, min_ratio=MIN_RATIO, limits=LIMITS):
    """(bad intervals, intervals, peak errors, count / oracle) of the points ``f``
    (:func:`resolution_family.judge`)."""
    bad, n, peaks, oracle, _ = rf.judge(d, f, grid, limits, min_ratio, u)
    return bad, n, peaks, np.asarray(f).size / oracle


def exact(d: rf.Dense):
    return lambda f: (d.at(f), np.zeros(1))


def noisy(d: rf.Dense, level: float, rng):
    """The truth plus circular Gaussian noise of ``level`` x the median |H| (one standard
    uncertainty, given to the placement)."""
    u = level * float(np.median(np.abs(d.h)))

    def evaluate(f):
        h = d.at(f)
        n = (rng.standard_normal(h.shape) + 1j * rng.standard_normal(h.shape)) / math.sqrt(2)
        return h + u * n, np.full(h.shape, u)

    return evaluate, u


# -- placement on the family, exact and noisy --------------------------------------------

@pytest.mark.parametrize("monotonic", [False, True], ids=["inserting", "stepping"])
def test_the_family_is_resolved_noise_free(truths, monotonic):
    bad = intervals = 0
    worst_peak, ratios, n_peaks = 0.0, [], 0
    for d in truths:
        f, _ = place(GRID, auto(monotonic), exact(d))
        b, n, peaks, ratio = judge(d, f)
        bad, intervals = bad + b, intervals + n
        worst_peak = max(worst_peak, *peaks)
        n_peaks += len(peaks)
        ratios.append(ratio)
    rates = (f"{bad}/{intervals} intervals beyond 2 x the limits, {n_peaks} peaks worst "
             f"{worst_peak:.3f} dB low, count / oracle {min(ratios):.2f}..{max(ratios):.2f}")
    # inserting goes back wherever a step was too big: none may remain; stepping never
    # goes back, and a feature the last points do not announce can fall inside a step
    assert bad <= (0 if not monotonic else 0.001 * intervals), rates
    assert n_peaks >= 40 and worst_peak <= 0.25, rates
    assert max(ratios) <= 2.0, rates


@pytest.mark.parametrize("monotonic", [False, True], ids=["inserting", "stepping"])
def test_the_family_is_resolved_with_noise_and_noise_is_not_refined(truths, monotonic):
    """Output noise of 1e-3 of the median |H| (SNR about 10 at the deepest notches): no
    interval beyond 2 x the limits plus 5 standard uncertainties of the difference
    (stepping: 0.2 %), the peaks within 0.25 dB, the count within 2 x the oracle: noise
    does not make points."""
    rng = np.random.default_rng(20261)
    bad = intervals = 0
    worst_peak, ratios = 0.0, []
    for d in truths:
        evaluate, u = noisy(d, 1e-3, rng)
        f, _ = place(GRID, auto(monotonic), evaluate)
        b, n, peaks, ratio = judge(d, f, u=u)
        bad, intervals = bad + b, intervals + n
        worst_peak = max(worst_peak, *peaks)
        ratios.append(ratio)
    rates = (f"{bad}/{intervals} intervals beyond 2 x the limits + noise, worst peak "
             f"{worst_peak:.3f} dB, count / oracle {min(ratios):.2f}..{max(ratios):.2f}")
    assert bad <= (0 if not monotonic else 0.002 * intervals), rates
    assert worst_peak <= 0.25, rates
    assert max(ratios) <= 2.0, rates


def test_pure_noise_and_huge_uncertainty_do_not_refine():
    """A flat response under noise 30 % of it (told), and a resonance whose every point
    claims an uncertainty as large as itself (an unsettled point's transient counts so):
    the placement adds (almost) nothing to the grid."""
    rng = np.random.default_rng(5)
    grid = np.geomspace(10, 1000, 30)

    def flat(f):
        return 1 + 0.3 * (rng.standard_normal(1) + 1j * rng.standard_normal(1)) / 2, np.full(1, 0.3)

    for monotonic in (False, True):
        f, marks = place(grid, auto(monotonic), flat)
        assert f.size <= grid.size + (8 if monotonic else 3), (monotonic, f.size)
    d = rf.Dense(rf.modal([(100.0, 0.01, 1.0)]), 10_000.0, 10, 1000, ratio=1 + 1e-4)
    # (the resonance's 180 deg still stands out of a 40 deg noise: a few points for it)
    f, _ = place(grid, auto(), lambda f: (d.at(f), np.abs(d.at(f))))
    assert f.size <= grid.size + 5, f.size
    f_sharp, _ = place(grid, auto(), exact(d))
    assert f_sharp.size > grid.size + 50


def test_max_points_min_step_and_order():
    d = rf.Dense(rf.modal([(47.0, 0.003, 1.0)]), 10_000.0, 10, 1000, ratio=1 + 1e-4)
    grid = np.geomspace(10, 1000, 40)
    # max_points: the grid and then the intervals with the largest excess, no more
    f, marks = place(grid, auto(max_points=55), exact(d))
    assert f.size == 55 and marks[:40] == ["grid"] * 40 and set(marks[40:]) == {"inserted"}
    np.testing.assert_array_equal(f[:40], grid)
    # min_step_ratio: no two neighbours closer (the grid's own are 1.1 apart)
    for monotonic in (False, True):
        f, marks = place(grid, auto(monotonic, min_step_ratio=1.003), exact(d))
        fs = np.sort(f)
        assert np.min(fs[1:] / fs[:-1]) >= 1.003 * (1 - 1e-12)
        assert set(grid) <= set(f)
    # a down sweep: grid descending first, then each pass descending; stepping: monotone
    f, marks = place(grid[::-1], auto(), exact(d))
    np.testing.assert_array_equal(f[:40], grid[::-1])
    f, marks = place(grid[::-1], auto(monotonic=True), exact(d))
    assert np.all(np.diff(f) < 0) and f[0] == grid[-1] and f[-1] == grid[0]
    assert {m for m, x in zip(marks, f) if x not in set(grid)} == {"stepped"}
    # up-down makes it monotonic, as the engine does for such sweeps
    f, _ = place(grid, auto(), exact(d), direction="up-down")
    assert np.all(np.diff(f) > 0)


def test_max_points_below_the_grid_is_refused_before_anything_is_played(tmp_path):
    table = resonance_table(points=60, resolution="auto", max_points=50)
    cfg = config_from_table(table)
    with pytest.raises(ConfigError, match=r"frequencies.max_points = 50: must be at least "
                                          r"the 60 points of the grid"):
        run_config(cfg, tmp_path / "x.h5")
    assert not (tmp_path / "x.h5").exists()


# -- measured: the engine ----------------------------------------------------------------

def resonance_table(name="res", **freq):
    """The shipped resonance (100 Hz, zeta 0.01, 3-sample delay) with ``freq`` in
    [frequencies]."""
    wn = 2 * math.pi * 100.0
    return {"name": name,
            "instrument": {"kind": "sim:lti", "sample_rate_hz": 10_000.0,
                           "numerator": [wn * wn], "denominator": [1.0, 0.02 * wn, wn * wn],
                           "delay_s": 3e-4},
            "excitation": {"channel": "x", "amplitude": 1.0},
            "frequencies": {"start_hz": 10.0, "stop_hz": 1000.0, "points": 40, **freq},
            "settling": {"mode": "adaptive", "tolerance": 1e-4, "max_s": 5.0,
                         "noise_floor_s": 0.2},
            "integration": {"periods": 10, "harmonics": 1},
            "responses": {"H": "y/x"}}


def resonance_truth():
    wn = 2 * math.pi * 100.0
    return rf.Dense(([wn * wn], [1.0, 0.02 * wn, wn * wn], 3e-4), 10_000.0, 10, 1000,
                    ratio=1 + 1e-5)


def test_the_shipped_example_shows_its_34_db_peak(tmp_path):
    """resonance-auto.toml: the grid of resonance.toml, auto resolution; the measured peak
    within 0.25 dB of 20 log10(1 / (2 zeta sqrt(1 - zeta^2))) = 33.98 dB (the fixed grid
    shows about 22 dB), stored in measured order (the grid, then the inserted points)
    with their placement, points_planned the grid's count."""
    from sinelab.data import shipped_path

    cfg = load_config(shipped_path("examples/resonance-auto.toml"))
    assert cfg.resolution.auto and cfg.frequency_hz.size == 60
    stats = run_config(cfg, tmp_path / "auto.h5")
    ds = read_sweep(tmp_path / "auto.h5")
    zeta = 0.01
    peak = 20 * math.log10(1 / (2 * zeta * math.sqrt(1 - zeta ** 2)))
    h = ds.response("H")
    assert abs(h.mag_db.max() - peak) <= 0.25, (h.mag_db.max(), peak)
    fixed = load_config(shipped_path("examples/resonance.toml"))
    d = resonance_truth()
    assert d.db.max() - 20 * np.log10(np.abs(d.at(fixed.frequency_hz))).max() > 10
    # stored as measured
    marks = list(ds.diagnostics["placement"])
    assert marks[:60] == ["grid"] * 60 and set(marks[60:]) == {"inserted"}
    np.testing.assert_array_equal(ds.frequency_hz[:60], cfg.frequency_hz)
    assert ds.metadata["points_planned"] == 60 and len(ds) == stats.points > 60
    # every interval within 2 x the limits (1 dB, 10 deg) or at the finest step (1.001)
    bad, _, peaks, ratio = judge(d, ds.frequency_hz, grid=cfg.frequency_hz, min_ratio=1.001)
    assert bad == 0 and max(peaks) <= 0.25 and ratio <= 2.0, (bad, peaks, ratio)
    # and the measurement is the exact response (adaptive settling at 3e-5)
    np.testing.assert_allclose(h.value, d.at(ds.frequency_hz), rtol=3e-4)


def test_fixed_sweeps_keep_their_layout(tmp_path):
    run_config(config_from_table(resonance_table(points=8)), tmp_path / "f.h5")
    with h5py.File(tmp_path / "f.h5", "r") as f:
        assert "placement" not in f["sweeps/res/diagnostics"]
    assert PLACEMENT_EXTRA == (("placement", "str", ""),)


MEASURED_FS = 10_000.0


def measured_sweep(system, monotonic: bool, noise_rms: float = 0.0, seed: int = 0):
    grid = frequency_grid(start_hz=30.0, stop_hz=3000.0, points=40)
    plans = make_plans(
        name="m", sample_rate_hz=MEASURED_FS, excitation_channel="x", frequency_hz=grid,
        amplitude=1.0, settling=Settling(mode="adaptive", tolerance=1e-3, max_s=4.0,
                                         noise_floor_s=0.3),
        integration=Integration(periods=10, harmonics=1),
        resolution=Resolution(mode="auto", min_step_ratio=1.0002, max_points=3000,
                              monotonic=monotonic))
    sink = ListSink()
    stats = Engine(LTIInstrument(system, MEASURED_FS, noise_rms=noise_rms, seed=seed),
                   (ResponseSpec("H", "y/x"),)).run(plans, sink)
    pts = sink.only()
    return grid, pts, stats


def test_measured_sweeps_of_random_systems():
    """Real sweeps (sim:lti, adaptive settling at 1e-3) of three random systems (1 to 3
    modes in 60..1500 Hz, damping 0.002..0.05, half of them with a zero near a mode), each
    inserting and stepping: the placement judged on the exact response, the placement
    marks, the measured order (about 8 s)."""
    rng = np.random.default_rng(1717)
    report = []
    for i in range(3):
        system = rf.small_system(rng)
        d = rf.Dense(system, MEASURED_FS, 30.0, 3000.0, ratio=1 + 2e-5)
        for monotonic in (False, True):
            grid, pts, stats = measured_sweep(system, monotonic)
            f = np.array([p.frequency_hz for p in pts])
            marks = [p.extra["placement"] for p in pts]
            assert [p.index for p in pts] == list(range(len(pts)))
            assert set(grid) <= set(f) and sum(m == "grid" for m in marks) == grid.size
            if monotonic:
                assert np.all(np.diff(f) > 0) and set(marks) <= {"grid", "stepped"}
            else:
                assert marks[:grid.size] == ["grid"] * grid.size
                assert set(marks[grid.size:]) <= {"inserted"}
            bad, n, peaks, ratio = judge(d, f, grid=grid, min_ratio=1.0002)
            h = np.array([p.response["H"] for p in pts])
            peak_err = d.peak_errors(f, h)
            report.append((i, monotonic, len(pts), bad, n, max(peak_err), ratio))
            assert ratio <= 2.0, report[-1]
            assert max(peak_err) <= 0.25, report[-1]
            if not monotonic:
                assert bad == 0, report[-1]
            assert stats.points == len(pts)
    # stepping: a feature the last points do not announce may fall inside a step
    stepped_bad = sum(r[3] for r in report if r[1])
    assert stepped_bad <= 2, report


def test_a_noisy_measured_sweep_does_not_refine_its_noise():
    """Output noise (1e-3 of the median |H|): the count stays within 2 x the oracle and
    every interval within 2 x the limits plus 5 standard uncertainties of the difference
    (the measured ones)."""
    system = rf.modal([(200.0, 0.005, 1.0), (212.0, 0.005, -0.5), (900.0, 0.02, 0.3)])
    d = rf.Dense(system, MEASURED_FS, 30.0, 3000.0, ratio=1 + 2e-5)
    noise = 1e-3 * float(np.median(np.abs(d.h)))
    grid, pts, _ = measured_sweep(system, False, noise_rms=noise, seed=3)
    f = np.array([p.frequency_hz for p in pts])
    u = float(np.median([p.response_uncertainty["H"] for p in pts]))
    bad, n, peaks, ratio = judge(d, f, grid=grid, u=u, min_ratio=1.0002)
    assert bad == 0 and ratio <= 2.0 and max(peaks) <= 0.25, (bad, n, peaks, ratio)


# -- jumps: an up-down sweep of a hardening loop ------------------------------------------

#: the hardening loop of tests/identify/test_hb_continuation.py: a 40 Hz oscillator
#: (zeta 0.05) whose spring stiffens 4 x beyond |y| > 1 mm (a dead-zone feedback)
M, ZETA_H, FN_H = 1.0, 0.05, 40.0
K = M * (2 * np.pi * FN_H) ** 2
C = 2 * ZETA_H * np.sqrt(K * M)
ALPHA, DELTA = 3 * K, 1e-3
FORCE = 0.5 * K * DELTA


def hardening_instrument():
    return {"kind": "sim:loop", "sample_rate_hz": 10_000.0, "inputs": ["i"],
            "record": ["i", "y", "u", "w"], "units": {"i": "N", "y": "m", "u": "N", "w": "N"},
            "blocks": [{"name": "P", "input": "u", "output": "y", "numerator": [1.0],
                        "denominator": [M, C, K], "discretisation": "zoh"}],
            "junctions": [{"output": "u", "terms": {"i": 1.0, "w": -1.0}}],
            "nonlinearity": {"kind": "deadzone", "input": "y", "output": "w",
                             "alpha": ALPHA, "delta": DELTA}}


def hardening_table(name, frequencies):
    return {"name": name, "instrument": hardening_instrument(),
            "excitation": {"channel": "i", "amplitude": FORCE},
            "frequencies": {"start_hz": 40.0, "stop_hz": 80.0, "direction": "up-down",
                            **frequencies},
            "settling": {"mode": "fixed", "periods": 1, "min_s": 0.5},
            "integration": {"periods": 20, "harmonics": 2},
            "responses": {"Y": "y/i"}}


def jumps(path):
    """Per direction: the last point on the branch the sweep came on (before the largest
    change of |Y| between neighbours) and the number of points."""
    out = {}
    for d in read_sweeps(path):
        db = d.responses["Y"].mag_db
        k = int(np.argmax(np.abs(np.diff(db))))
        assert abs(db[k + 1] - db[k]) > 3.0          # a jump, not a slope
        out[d.metadata["direction"]] = (float(d.frequency_hz[k]), len(d))
    return out


def brackets(path):
    """Per direction: the last point on the branch the sweep came on and the first on the
    other (the largest change of |Y| between neighbours, more than 3 dB), and the number
    of points; None when a direction has no jump."""
    out = {}
    for d in read_sweeps(path):
        db = d.responses["Y"].mag_db
        k = int(np.argmax(np.abs(np.diff(db))))
        if abs(db[k + 1] - db[k]) <= 3.0:
            return None
        out[d.metadata["direction"]] = (float(d.frequency_hz[k]), float(d.frequency_hz[k + 1]),
                                        len(d))
    return out


def loop_table(name, frequencies, zeta, force_share, alpha_share):
    """The hardening loop with damping zeta, force ``force_share K delta`` and the spring
    stiffening by ``alpha_share K`` beyond the dead zone."""
    t = hardening_table(name, frequencies)
    t["instrument"]["blocks"][0]["denominator"] = [M, 2 * zeta * math.sqrt(K * M), K]
    t["instrument"]["nonlinearity"]["alpha"] = alpha_share * K
    t["excitation"]["amplitude"] = force_share * K * DELTA
    return t


FINE = {"points": 348}
AUTO_1DB = {"points": 15, "resolution": "auto", "min_step_ratio": 1.002, "max_step_db": 1.0,
            "max_step_deg": 10.0, "max_points": 2000}


def test_stepping_finds_the_jumps_where_a_fine_grid_does(tmp_path):
    """The hardening loop of test_hb_continuation (folds at 69.66 and 48.72 Hz): a fixed
    log grid of ratio 1.002 (348 points a direction) against auto resolution on a 15-point
    grid (monotonic, as for every up-down sweep), min_step_ratio 1.002, at the default
    1 dB / 10 deg and at 0.15 dB: both jumps within the fine grid's step of where it
    finds them, with fewer than half the points.

    The glide between points is what keeps the down sweep's jump in place: on the way
    down the lower branch is linear up to its end (no trend announces it) and steps of
    1.6 %; stepped abruptly, the transient kicks the state over a step early (at 49.56
    Hz, 1.7 % before the fine grid); gliding, it stays on its branch."""
    fine = tmp_path / "fine.h5"
    run_config(config_from_table(hardening_table("fine", FINE)), fine)
    ref = jumps(fine)
    step = 2.0 ** (1 / 347)
    for db in (1.0, 0.15):
        out = tmp_path / f"auto{db}.h5"
        run_config(config_from_table(hardening_table("auto", {**AUTO_1DB, "max_step_db": db})),
                   out)
        got = jumps(out)
        for direction in ("up", "down"):
            f_auto, n_auto = got[direction]
            f_fine, n_fine = ref[direction]
            assert abs(math.log(f_auto / f_fine)) <= math.log(step), (db, direction, got, ref)
            assert n_auto < n_fine / 2, (db, direction, got, ref)


def test_without_the_glide_the_down_jump_comes_early(tmp_path, monkeypatch):
    """The same 1 dB sweep with abrupt steps between points (what a fixed grid does):
    the down sweep leaves its branch a step before the fine grid does. This is what the
    glide is for; if it fails, the glide is no longer needed, or no longer used."""
    from sinelab.sweep import resolution

    monkeypatch.setattr(resolution.Placement, "glides", property(lambda self: False))
    out = tmp_path / "abrupt.h5"
    run_config(config_from_table(hardening_table("abrupt", AUTO_1DB)), out)
    f_auto, _ = jumps(out)["down"]
    assert f_auto > 48.747 * 1.01, f_auto


@pytest.mark.parametrize("zeta, force_share, alpha_share",
                         [(0.03, 0.5, 3.0), (0.05, 0.7, 1.0), (0.08, 0.5, 1.0), (0.08, 0.7, 3.0)])
def test_stepping_brackets_every_jump_where_the_fine_grid_finds_it(tmp_path, zeta, force_share,
                                                                   alpha_share):
    """Loops nobody tuned for (damping, force, stiffening), at the default 1 dB / 10 deg:
    the step over which the auto sweep jumps holds the fine grid's jump (the two
    brackets overlap), with fewer than a third of the points. How tightly: the up jumps
    end branches that steepen towards their folds, and the steps shrink there; the down
    jumps end linear branches that nothing announces, and only the step's length
    brackets them (bench/bench_resolution.py --parts jumps reports both)."""
    got = {}
    for name, freq in (("fine", FINE), ("auto", AUTO_1DB)):
        out = tmp_path / f"{name}.h5"
        run_config(config_from_table(loop_table(name, freq, zeta, force_share, alpha_share)),
                   out)
        got[name] = brackets(out)
    assert got["fine"] is not None and got["auto"] is not None, got
    for direction in ("up", "down"):
        a0, a1, n_auto = got["auto"][direction]
        f0, f1, n_fine = got["fine"][direction]
        lo_a, hi_a = sorted((a0, a1))
        lo_f, hi_f = sorted((f0, f1))
        assert lo_a <= hi_f and lo_f <= hi_a, (direction, got)
        assert hi_a / lo_a < 1.05, (direction, got)          # never a coarse grid step
        assert n_auto < n_fine / 3, (direction, got)


def test_a_monotonic_sweep_glides_between_its_points():
    """The excitation of a monotonic auto sweep, as played: its instantaneous frequency
    (scipy.signal.hilbert) moves between points by at most the raised cosine's slope
    over GLIDE_PERIODS (pi / 2 of the change over the glide, per glide length), and
    never jumps; an inserting sweep of the same system steps abruptly (the check can
    fail)."""
    from scipy.signal import hilbert

    from sinelab.sweep.resolution import GLIDE_PERIODS
    from spy import Spy

    system = rf.modal([(120.0, 0.02, 1.0)])
    fs = 5_000.0
    grid = frequency_grid(start_hz=60.0, stop_hz=240.0, points=5)
    out = {}
    for monotonic in (True, False):
        plans = make_plans(
            name="g", sample_rate_hz=fs, excitation_channel="x", frequency_hz=grid,
            amplitude=1.0, settling=Settling(mode="fixed", periods=10, noise_floor_s=0.0),
            integration=Integration(periods=10, harmonics=1),
            resolution=Resolution(mode="auto", min_step_ratio=1.002, monotonic=monotonic))
        spy = Spy(LTIInstrument(system, fs))
        sink = ListSink()
        Engine(spy, (ResponseSpec("H", "y/x"),)).run(plans, sink)
        x = np.concatenate(spy.played)
        f_inst = np.diff(np.unwrap(np.angle(hilbert(x)))) * fs / (2 * np.pi)
        period = int(fs / 60.0)
        core = f_inst[5 * period:-5 * period]              # away from the ramps' edges
        smooth = np.convolve(core, np.ones(period) / period, mode="valid")
        pts = sink.only()
        fr = np.array([p.frequency_hz for p in pts])
        largest_step = np.max(np.abs(np.diff(fr)))
        # the largest change of the smoothed frequency over one 60 Hz period
        out[monotonic] = (np.max(np.abs(smooth[period:] - smooth[:-period])), largest_step,
                          len(pts))
    glide_move, step, n = out[True]
    # a glide of at least GLIDE_PERIODS periods of the higher frequency (<= 240 Hz) takes
    # >= GLIDE_PERIODS / 240 s; over one period (1 / 60 s) its frequency moves at most
    # pi / 2 * step * (240 / 60) / GLIDE_PERIODS, plus the smoothing's ripple
    bound = math.pi / 2 * step * (240.0 / 60.0) / GLIDE_PERIODS
    assert n > 5 and glide_move <= 1.2 * bound + 1.0, out
    abrupt_move, abrupt_step, _ = out[False]
    assert abrupt_move >= 0.8 * abrupt_step > 2 * (1.2 * bound + 1.0), out


# -- readers: plot, report, export of a sweep stored in measured order --------------------

def sorted_copy(src, dst):
    """The file with every per-point dataset of every sweep reordered by frequency (h5py,
    rows in place): what the sweep would be had it been measured in frequency order."""
    shutil.copyfile(src, dst)
    with h5py.File(dst, "r+") as f:
        for g in f["sweeps"].values():
            n = int(g.attrs["points_written"])
            order = np.argsort(g["frequency_hz"][()], kind="stable")

            def reorder(name, obj, n=n, order=order):
                if (isinstance(obj, h5py.Dataset) and not name.startswith("noise_floor")
                        and obj.shape[:1] == (n,)):
                    obj[...] = obj[()][order]

            g.visititems(reorder)


def test_an_auto_sweep_reads_like_a_sorted_one(tmp_path):
    """`sweep plot`, `sweep export` and `sweep report` of an auto sweep stored in
    measured order give what the same sweep sorted by frequency gives (same CSV, same
    figure, same report content: margins, comparisons, flagged points); its response is
    named OL so that the report computes margins (|OL| crosses 0 dB near 141 Hz)."""
    from click.testing import CliRunner

    from sinelab.identify.compare import compare
    from sinelab.identify.report.build import build_report
    from sinelab.identify.stability import dataset_margins
    from sinelab.sweep.cli.app import main

    table = resonance_table(resolution="auto", min_step_ratio=1.001)
    table["responses"] = {"OL": "y/x"}
    auto_h5, sorted_h5 = tmp_path / "auto.h5", tmp_path / "sorted.h5"
    run_config(config_from_table(table), auto_h5)
    sorted_copy(auto_h5, sorted_h5)
    a, s = read_sweep(auto_h5), read_sweep(sorted_h5)
    assert np.any(np.diff(a.frequency_hz) < 0) and np.all(np.diff(s.frequency_hz) > 0)
    b = a.by_frequency()
    np.testing.assert_array_equal(b.frequency_hz, s.frequency_hz)
    np.testing.assert_array_equal(b.response("OL").value, s.response("OL").value)
    np.testing.assert_array_equal(b.covariance, s.covariance)
    for k in s.diagnostics:
        np.testing.assert_array_equal(b.diagnostics[k], s.diagnostics[k])
    assert s.by_frequency() is s
    runner = CliRunner()
    outs = {}
    for name, h5 in (("auto", auto_h5), ("sorted", sorted_h5)):
        csv, png = tmp_path / f"{name}.csv", tmp_path / f"{name}.png"
        for args in (("export", h5, "-o", csv, "--uncertainty"), ("plot", h5, "-o", png),
                     ("report", h5, "-o", tmp_path / f"{name}.html")):
            r = runner.invoke(main, [str(x) for x in args])
            assert r.exit_code == 0, (args, r.output)
        outs[name] = (pd.read_csv(csv), png.read_bytes())
    pd.testing.assert_frame_equal(outs["auto"][0], outs["sorted"][0])
    assert np.all(np.diff(outs["auto"][0]["frequency_hz"]) > 0)
    assert outs["auto"][1] == outs["sorted"][1]
    ra, rs = build_report([auto_h5]), build_report([sorted_h5])
    ma, ms = ra.curves[0].margins_measured, rs.curves[0].margins_measured
    np.testing.assert_equal(dataclasses.astuple(ma), dataclasses.astuple(ms))
    assert 140 < ma.crossover_hz < 142
    np.testing.assert_equal(dataclasses.astuple(dataset_margins(a)),
                            dataclasses.astuple(dataset_margins(s)))
    for table_a, table_s in ((ra.flagged_table(), rs.flagged_table()),
                             (ra.margins_table(), rs.margins_table())):
        np.testing.assert_equal(table_a.rows, table_s.rows)
    # a comparison interpolates the prediction in frequency order, whatever its order
    c = compare(s, a)
    assert c.responses["OL"].summary.max_abs_mag_db == 0.0


# -- campaigns ----------------------------------------------------------------------------

def test_a_campaign_runs_auto_variants_like_a_direct_run(tmp_path):
    """A campaign over two delays of an auto-resolution sweep: each variant's sweep in the
    campaign file is the direct run of its config, point for point (the same engine; the
    journal keeps the placement), with its placement."""
    import tomli_w

    from sinelab.sweep.campaign.run import run_campaign
    from sinelab.sweep.campaign.spec import load_campaign

    table = resonance_table(name="res", resolution="auto", min_step_ratio=1.001)
    table["settling"] = {"mode": "fixed", "periods": 40, "noise_floor_s": 0.0}
    (tmp_path / "res.toml").write_text(tomli_w.dumps(table))
    delays = {"short": 1e-4, "long": 1e-3}
    (tmp_path / "camp.toml").write_text('name = "delays"\nbase = "res.toml"\n' + "".join(
        f'[[variant]]\nname = "{n}"\n"instrument.delay_s" = {v!r}\n'
        for n, v in delays.items()))
    run_campaign(load_campaign(tmp_path / "camp.toml"), tmp_path / "camp.h5")
    got = {d.metadata["variant"]: d for d in read_sweeps(tmp_path / "camp.h5")}
    assert set(got) == set(delays)
    for variant, delay in delays.items():
        t = {**table, "instrument": {**table["instrument"], "delay_s": delay}}
        run_config(config_from_table(t), tmp_path / f"{variant}.h5")
        direct = read_sweep(tmp_path / f"{variant}.h5")
        c = got[variant]
        np.testing.assert_array_equal(c.frequency_hz, direct.frequency_hz)
        np.testing.assert_array_equal(c.response("H").value, direct.response("H").value)
        assert list(c.diagnostics["placement"]) == list(direct.diagnostics["placement"])
        assert "inserted" in set(c.diagnostics["placement"])
    # the longer delay turns the phase faster: more points
    assert len(got["long"]) > len(got["short"])


# -- the CLI ------------------------------------------------------------------------------

def test_plan_shows_the_coarse_grid_and_says_the_rest_is_decided_while_measuring(tmp_path):
    from click.testing import CliRunner

    from sinelab.data import shipped_path
    from sinelab.sweep.cli.app import main

    r = CliRunner().invoke(main, ["plan", str(shipped_path("examples/resonance-auto.toml"))])
    assert r.exit_code == 0, r.output
    assert ("sweep resonance-auto (up): 60 points on the coarse grid; resolution auto: the "
            "rest is decided while measuring") in r.stdout
    assert "at most 1 dB and 10 deg between neighbours, never closer than a ratio of " \
           "1.001, at most 400 points in all" in r.stdout
    assert "estimated measurement time of the coarse grid:" in r.stdout
    assert "auto resolution may add up to 340 points" in r.stdout
    rows = [ln for ln in r.stdout.splitlines() if ln.split() and ln.split()[0].isdigit()]
    assert len(rows) == 60


def test_progress_says_planned_and_most(capsys):
    from sinelab.sweep.cli.format import Progress

    cfg = config_from_table(resonance_table(resolution="auto", max_points=300))
    (plan,) = cfg.plans()
    prog = Progress([plan])
    prog.tty = False
    prog(plan, dataclasses.replace(plan.points[0], index=0), 1, 0.0)
    prog.done = prog.grid_done = prog.total       # past the grid
    prog.last = -1e9
    prog(plan, plan.point_at(31.0, 40, "inserted"), 41, 0.0)
    prog.finish()
    lines = capsys.readouterr().err.splitlines()
    assert "point 1 (40 planned, up to 300, grid)" in lines[0], lines
    assert "+ refinement" in lines[0], lines
    assert "point 41 (40 planned, up to 300, inserted)" in lines[1], lines
    assert "ETA refining" in lines[1], lines


class _StopAfter(ListSink):
    """A sink that interrupts the run after ``n`` points (a Ctrl-C)."""

    def __init__(self, n):
        super().__init__()
        self.n = n

    def point(self, plan, point):
        super().point(plan, point)
        if len(self.points[plan.name]) >= self.n:
            raise KeyboardInterrupt


@pytest.mark.parametrize("monotonic", [False, True], ids=["inserting", "stepping"])
def test_a_resumed_auto_sweep_goes_on_as_it_would_have(monotonic):
    """Engine.run(..., prior=...) with the points an interrupted run kept (what a
    campaign's journal holds): the resumed sweep places the same points as an
    uninterrupted one, in the same order (its values differ only by the restart's
    settling: ramp-in and fresh settling at the first point)."""
    wn = 2 * math.pi * 100.0
    system = rf.modal([(100.0, 0.01, 1.0), (300.0, 0.02, -0.4)])
    (plan,) = make_plans(
        name="r", sample_rate_hz=10_000.0, excitation_channel="x",
        frequency_hz=frequency_grid(start_hz=20.0, stop_hz=1000.0, points=30),
        amplitude=1.0, settling=Settling(mode="fixed", periods=20, min_s=2.0, noise_floor_s=0.0),
        integration=Integration(periods=10, harmonics=1),
        resolution=Resolution(mode="auto", min_step_ratio=1.001, monotonic=monotonic))
    responses = (ResponseSpec("H", "y/x"),)
    whole = ListSink()
    Engine(LTIInstrument(system, 10_000.0), responses).run([plan], whole)
    full = whole.only()
    cut = len(full) // 2 if monotonic else 30 + 17      # inside the inserting passes
    first = _StopAfter(cut)
    with pytest.raises(KeyboardInterrupt):
        Engine(LTIInstrument(system, 10_000.0), responses).run([plan], first)
    kept = first.only()
    rest = ListSink()
    Engine(LTIInstrument(system, 10_000.0), responses).run([plan], rest, prior={"r": kept})
    resumed = kept + rest.only()
    assert len(resumed) == len(full)
    # the next point is exactly the one the uninterrupted run measured; later steps may
    # move by the restart's effect on the values (a stepping sweep's steps follow them)
    assert rest.only()[0].frequency_hz == full[cut].frequency_hz
    np.testing.assert_allclose([p.frequency_hz for p in resumed],
                               [p.frequency_hz for p in full], rtol=1e-5)
    assert [p.extra["placement"] for p in resumed] == [p.extra["placement"] for p in full]
    assert [p.index for p in rest.only()] == list(range(cut, len(full)))
    np.testing.assert_allclose([p.response["H"] for p in resumed],
                               [p.response["H"] for p in full], rtol=1e-4)


# --------------------------------------------------------------------------------------
# campaigns: an interrupted auto sweep resumes from its journaled points
# --------------------------------------------------------------------------------------

AUTO_SWEEP = """
name = "res"
[instrument]
kind = "sim:lti"
sample_rate_hz = 8000.0
numerator = [394784.1760435743]
denominator = [1.0, 25.132741228718345, 394784.1760435743]
[excitation]
channel = "x"
amplitude = 1.0
[frequencies]
start_hz = 20.0
stop_hz = 500.0
points = 8
resolution = "auto"
max_step_db = 2.0
max_step_deg = 20.0
[settling]
mode = "fixed"
periods = 30
min_s = 2.0
noise_floor_s = 0
[integration]
periods = 10
harmonics = 1
[responses]
H = "y/x"
"""


@pytest.mark.parametrize("monotonic", [False, True])
def test_an_interrupted_auto_campaign_resumes_as_the_uninterrupted_one(tmp_path, monotonic):
    """Truth: the same campaign run without interruption. A run stopped (KeyboardInterrupt
    from its progress callback) after 12 points and resumed keeps those 12 bit for bit,
    places the same further points (same frequencies, same markers) and measures them
    within the restart's settling (1e-3 relative: a ramp-in and fresh settling; the
    settling, 2 s, is 12 time constants of the 100 Hz mode)."""
    from sinelab.sweep.campaign.output import read_campaign_index
    from sinelab.sweep.campaign.run import run_campaign
    from sinelab.sweep.campaign.spec import load_campaign

    text = AUTO_SWEEP
    if monotonic:
        text = text.replace('resolution = "auto"', 'resolution = "auto"\nmonotonic = true')
    (tmp_path / "res.toml").write_text(text)
    (tmp_path / "camp.toml").write_text(
        'name = "c"\nbase = "res.toml"\n[[variant]]\nname = "one"\n')
    camp = load_campaign(tmp_path / "camp.toml")
    ref_out, cut_out = tmp_path / "ref.h5", tmp_path / "cut.h5"
    run_campaign(camp, ref_out)

    seen = []

    def stop_after_12(kind, what):
        if kind == "point":
            seen.append(what)
            if len(seen) == 12:
                raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_campaign(camp, cut_out, progress=stop_after_12)
    assert read_sweep(cut_out, "one").frequency_hz.size == 12
    run_campaign(camp, cut_out, resume=True)
    assert set(read_campaign_index(cut_out)["status"]) == {"complete"}
    ref, got = read_sweep(ref_out, "one"), read_sweep(cut_out, "one")
    assert ref.frequency_hz.size > 12             # the interruption fell inside the sweep
    # the 12 kept points, bit for bit
    assert got.frequency_hz[:12].tobytes() == ref.frequency_hz[:12].tobytes()
    h_ref, h_got = ref.responses["H"].value, got.responses["H"].value
    assert h_got[:12].tobytes() == h_ref[:12].tobytes()
    # then the same placement rules on values that differ by the restart's settling in
    # the last digits (a peak's vertex, and what is placed from it, moves with them): a
    # resolution as good, checked against the exact ZOH response: every point within
    # 1e-3 of it, every interval within 2x the limits, the peak within 0.25 dB, about as
    # many points as the uninterrupted run
    f_ref, f_got = ref.frequency_hz, got.frequency_hz
    assert abs(f_got.size - f_ref.size) <= 0.15 * f_ref.size + 2
    num, den = [394784.1760435743], [1.0, 25.132741228718345, 394784.1760435743]
    truth = rf.zoh_truth((num, den, 0.0), 8000.0)
    assert np.max(np.abs(h_got - truth(f_got)) / np.abs(truth(f_got))) < 1e-3
    dense = np.geomspace(20.0, 500.0, 20_000)
    db = 20 * np.log10(np.abs(truth(dense)))
    ph = np.degrees(np.unwrap(np.angle(truth(dense))))
    order = np.sort(f_got)
    for lo, hi in zip(order[:-1], order[1:]):
        sel = (dense >= lo) & (dense <= hi)
        if sel.sum() > 1:
            assert np.ptp(db[sel]) <= 2 * 2.0 + 1e-9
            assert np.ptp(ph[sel]) <= 2 * 20.0 + 1e-9
    peak = 20 * np.log10(np.max(np.abs(h_got)))
    assert peak >= db.max() - 0.25


def test_the_prediction_of_an_auto_config_resolves_what_the_measurement_does(tmp_path):
    """`sweep predict` of resonance-auto.toml places its points on the predicted responses
    as the measurement places them on the measured ones (then in the sweep's direction):
    more points than the 60 of the grid, ascending, every interval within 2 x the limits
    of the exact ZOH response and the peak within 0.25 dB of it; on the grid alone the
    predicted peak is > 10 dB low."""
    from click.testing import CliRunner

    from sinelab.data import shipped_path
    from sinelab.sweep.cli.app import main

    cfg = load_config(shipped_path("examples/resonance-auto.toml"))
    out = tmp_path / "pred.h5"
    r = CliRunner().invoke(main, ["predict", str(shipped_path("examples/resonance-auto.toml")),
                                  "-o", str(out)])
    assert r.exit_code == 0, r.output
    ds = read_sweep(out)
    f = ds.frequency_hz
    assert f.size > 60 and np.all(np.diff(f) > 0)
    d = resonance_truth()
    bad, _, peaks, ratio = judge(d, f, grid=cfg.frequency_hz, min_ratio=1.001)
    assert bad == 0 and max(peaks) <= 0.25 and ratio <= 2.0, (bad, peaks, ratio)
    assert d.db.max() - 20 * np.log10(np.abs(d.at(cfg.frequency_hz))).max() > 10
    h = ds.response("H").value
    assert np.max(np.abs(h - d.at(f)) / np.abs(d.at(f))) < 1e-6     # the exact response


def test_the_run_names_where_auto_resolution_left_a_step_beyond_the_limits(tmp_path):
    """`sweep run` of the up-down hardening loop: each jump is a step beyond the limits
    that a monotonic sweep cannot go back over; the note names both, the up jump's step
    holding where the fine grid of test_stepping_finds_the_jumps_where_a_fine_grid_does
    jumps (after 69.700 Hz), the down jump's the other (after 48.747 Hz), and each is a
    step the stored sweep has between neighbouring points."""
    import re
    import tomli_w
    from click.testing import CliRunner

    from sinelab.sweep.cli.app import main

    cfg = tmp_path / "loop.toml"
    cfg.write_text(tomli_w.dumps(hardening_table("loop", AUTO_1DB)))
    out = tmp_path / "loop.h5"
    r = CliRunner().invoke(main, ["run", str(cfg), "-o", str(out)])
    assert r.exit_code == 0, r.output
    note = next(line for line in r.output.splitlines() if "auto resolution left" in line)
    spans = [(float(a), float(b)) for a, b in re.findall(r"([\d.]+)-([\d.]+) Hz", note)]
    n = int(re.search(r"left (\d+) interval", note).group(1))
    assert len(spans) == n >= 2, note
    assert any(a < 69.70 < b for a, b in spans) and any(a < 48.747 < b for a, b in spans), note
    stored = {tuple(sorted(np.round(s, 3))) for d in read_sweeps(out)
              for s in zip(d.frequency_hz[:-1], d.frequency_hz[1:])}
    assert all((round(a, 3), round(b, 3)) in stored for a, b in spans), (spans, stored)
