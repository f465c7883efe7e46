"""Source auto level (``[excitation.level]``) against independent truths.

Truths: closed-form monotonic responses (the controller alone), the exact ZOH response of
sim:lti systems (scipy ``cont2discrete`` + ``freqz``: a levelled linear sweep must drive
``target / |H(f)|``), a separate fixed sweep of the nonlinear drive at the amplitudes the
levelled one stored (an amplitude table that hits every frequency exactly), the
harmonic-balance prediction of the levelled config, and the CLI contract (a refused run:
one line, exit status 2, no file, nothing played).
"""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
from click.testing import CliRunner
from scipy import signal

from sinelab.data import shipped_path
from sinelab.data.errors import ConfigError
from sinelab.data.store import read_sweep, read_sweeps
from sinelab.instruments import open_instrument
from sinelab.instruments.models import DeadZone
from sinelab.sweep.cli.app import main
from sinelab.sweep.config import load_config, parse_config
from sinelab.sweep.level import LEVEL_FLAG, LevelController, MAX_STEP_RATIO
from sinelab.sweep.measure import layout_for, run_config
from sinelab.sweep.plan import Level
from sinelab.sweep.scheduler import Engine, check_plans

from conftest import resonance_tf
from sinks import ListSink
from spy import Spy

FS = 10_000.0
EXAMPLE = "examples/cd-level-40nm.toml"


def zoh(num, den, f, fs=FS):
    """scipy: the exact ZOH discretisation, on the unit circle."""
    bd, ad, _ = signal.cont2discrete((num, den), 1.0 / fs, method="zoh")
    _, h = signal.freqz(np.ravel(bd), ad, worN=2 * np.pi * np.asarray(f) / fs)
    return h


def lti_config(num, den, *, level: str, frequencies: str = "start_hz = 20.0\n"
               "stop_hz = 2000.0\npoints = 6", amplitude="1.0", full_scale: str = "",
               settling: str = 'mode = "adaptive"\ntolerance = 1e-5\nmax_s = 5.0') -> str:
    return f"""
name = "lvl"
[instrument]
kind = "sim:lti"
sample_rate_hz = {FS}
numerator = {list(num)!r}
denominator = {list(den)!r}
{full_scale}
[excitation]
channel = "x"
amplitude = {amplitude}
[excitation.level]
{level}
[frequencies]
{frequencies}
[settling]
{settling}
[integration]
periods = 10
harmonics = 1
[responses]
H = "y/x"
"""


def measure(text: str):
    cfg = parse_config(text)
    with open_instrument(cfg.instrument) as inst:
        plans = cfg.plans()
        check_plans(inst, plans, cfg.responses)
        sink = ListSink()
        stats = Engine(inst, cfg.responses).run(plans, sink)
    return cfg, sink.only(), stats


# --------------------------------------------------------------------------------------
# the controller alone, on closed-form monotonic responses
# --------------------------------------------------------------------------------------

def _family(rng):
    """A random monotonic |channel|(amplitude): a power law, or the fundamental of a dead
    zone's output with a small linear path beside it (flat below delta, then steep)."""
    if rng.random() < 0.5:
        c, p = 10 ** rng.uniform(-3, 3), rng.uniform(0.3, 3.0)
        return lambda a: c * a ** p
    dz = DeadZone(alpha=rng.uniform(1, 20), delta=10 ** rng.uniform(-2, 0))
    leak = 10 ** rng.uniform(-3, -1)
    return lambda a: a * (abs(complex(dz.describing_function(a))) + leak)


def test_controller_converges_on_monotonic_families_and_flags_what_is_out_of_reach():
    """Random monotonic responses (power laws, and dead zones' outputs: flat below delta,
    then steep), targets within reach and beyond the cap: every reachable target is met
    within the tolerance, at least 95 % within the default 8 adjustments (the hard ones
    sit just above a dead zone's edge, where the output grows like (a - delta)^1.5); an
    unreachable one is measured at the cap and given up; no amplitude ever exceeds the cap
    or jumps by more than MAX_STEP_RATIO."""
    rng = np.random.default_rng(17)
    counts, reached, given_up = [], 0, 0
    trials = 400
    for _ in range(trials):
        fun = _family(rng)
        cap = 10 ** rng.uniform(-1, 1)
        start = cap * 10 ** rng.uniform(-2, 0)
        reachable = rng.random() < 0.8
        a_goal = cap * 10 ** rng.uniform(-1.5, -0.01) if reachable else cap * 1.5
        target = fun(a_goal)
        level = Level("y", target, tolerance=1e-3, max_iterations=30)
        ctl = LevelController(level, cap)
        a = ctl.start(start)
        tried = []
        while True:
            assert 0 < a <= cap
            if tried:
                assert a / tried[-1][0] <= MAX_STEP_RATIO * (1 + 1e-12)
                assert tried[-1][0] / a <= MAX_STEP_RATIO * (1 + 1e-12)
            m = fun(a)
            tried.append((a, m))
            if ctl.reached(m) or len(tried) > level.max_iterations:
                break
            nxt = ctl.next(tried)
            if nxt is None:
                break
            a = nxt
        if reachable:
            assert ctl.reached(tried[-1][1]), tried
            counts.append(len(tried) - 1)
            reached += 1
        else:
            assert not ctl.reached(tried[-1][1])
            assert tried[-1][0] == cap, tried           # stored at the largest allowed
            given_up += 1
    counts = np.array(counts)
    within = np.mean(counts <= 8)
    print(f"\ncontroller: {reached} reachable targets met, adjustments mean "
          f"{counts.mean():.2f}, {100 * within:.1f} % within 8, max {counts.max()}; "
          f"{given_up} unreachable given up at the cap")
    assert within >= 0.95 and counts.max() <= 20


def test_controller_starts_from_the_ratio_and_its_trend():
    ctl = LevelController(Level("y", 2.0), cap=100.0)
    assert ctl.start(0.7) == 0.7                    # first point: the planned amplitude
    ctl.learn(1.0, 4.0, 10.0)                       # ratio 0.25
    assert ctl.start(0.7, 20.0) == pytest.approx(0.5)
    ctl.learn(1.0, 2.0, 20.0)                       # ratio 0.5: doubling per octave
    assert ctl.start(0.7, 40.0) == pytest.approx(2.0)   # the trend: ratio 1 at 40 Hz
    assert LevelController(Level("y", 2.0), cap=0.1).start(0.7) == 0.1


# --------------------------------------------------------------------------------------
# linear systems: amplitude = target / |H(f)|
# --------------------------------------------------------------------------------------

def test_levelled_linear_systems_drive_target_over_the_exact_response():
    """Random lightly and well damped resonances (sim:lti), y levelled at random targets:
    every stored amplitude is target / |H_zoh(f)| within the level tolerance (plus the
    settling tolerance), every |y| within the tolerance of the target."""
    rng = np.random.default_rng(5)
    tol = 2e-3
    worst_amp, worst_y, adjustments, points = 0.0, 0.0, [], 0
    for _ in range(6):
        fn, zeta = 10 ** rng.uniform(1.8, 2.8), 10 ** rng.uniform(-1.5, -0.5)
        wn = 2 * math.pi * fn
        num, den = [wn * wn * rng.uniform(0.5, 2)], [1.0, 2 * zeta * wn, wn * wn]
        target = 10 ** rng.uniform(-1, 0.5)
        _, pts, _ = measure(lti_config(
            num, den, level=f'channel = "y"\ntarget = {target!r}\ntolerance = {tol}\n'
            'max_iterations = 12'))
        f = np.array([p.frequency_hz for p in pts])
        amp = np.array([p.amplitude for p in pts])
        want = target / np.abs(zoh(num, den, f))
        y = np.array([abs(p.phasor["y"][0]) for p in pts])
        assert not any(p.flags[LEVEL_FLAG] for p in pts)
        assert all(p.settled for p in pts)
        worst_amp = max(worst_amp, np.max(np.abs(amp / want - 1)))
        worst_y = max(worst_y, np.max(np.abs(y / target - 1)))
        adjustments += [p.extra["level_iterations"] for p in pts]
        points += len(pts)
    print(f"\nlinear: {points} points, worst amplitude vs target/|H| {worst_amp:.2e}, worst "
          f"|y| vs target {worst_y:.2e}, adjustments mean {np.mean(adjustments):.2f}")
    assert worst_y <= tol
    assert worst_amp <= tol + 1e-4


def test_levelling_a_target_met_at_the_start_changes_nothing():
    """Levelling the played excitation (x, recorded as played) at the planned amplitude:
    no adjustment, and the sweep equals the fixed one (to 1e-12)."""
    num, den = [628.3185307179587], [1.0, 628.3185307179587]
    text = lti_config(num, den, level='channel = "x"\ntarget = 0.5', amplitude="0.5",
                      settling='mode = "fixed"\nperiods = 20')
    _, levelled, _ = measure(text)
    _, fixed, _ = measure(re.sub(r"\[excitation\.level\]\n[^\[]*", "", text))
    assert [p.extra["level_iterations"] for p in levelled] == [0] * len(fixed)
    for p, q in zip(levelled, fixed):
        assert p.amplitude == pytest.approx(q.amplitude, rel=1e-12)
        assert p.response["H"] == pytest.approx(q.response["H"], rel=1e-12)
        assert "level_iterations" not in q.extra and LEVEL_FLAG not in q.flags


def test_targets_out_of_reach_are_flagged_and_stored_at_the_cap():
    """A 100 Hz low-pass, y levelled at 0.5 with the amplitude capped at 2 (by
    max_amplitude, or by the output's full scale): reachable below 387 Hz (|H| >= 0.25).
    Above, every point is flagged level_unreached and stored at exactly the cap, |y| =
    2 |H| (the exact response); below, no flag and |y| within the tolerance."""
    num, den = [628.3185307179587], [1.0, 628.3185307179587]
    f = [20.0, 100.0, 300.0, 500.0, 1000.0]
    freqs = f"list_hz = {f!r}"
    h = np.abs(zoh(num, den, f))
    for cap_keys in ('max_amplitude = 2.0', None):
        level = 'channel = "y"\ntarget = 0.5\ntolerance = 1e-3\n' + (cap_keys or "")
        full = "" if cap_keys else "full_scale = 2.0"
        _, pts, _ = measure(lti_config(num, den, level=level, frequencies=freqs,
                                       full_scale=full))
        flagged = np.array([p.flags[LEVEL_FLAG] for p in pts])
        assert flagged.tolist() == (h < 0.25).tolist()
        for p, hk in zip(pts, h):
            y = abs(p.phasor["y"][0])
            if p.flags[LEVEL_FLAG]:
                assert p.amplitude == 2.0
                assert y == pytest.approx(2.0 * hk, rel=1e-4) and y < 0.5
            else:
                assert abs(y / 0.5 - 1) <= 1e-3 and p.amplitude < 2.0


def test_max_iterations_used_up_is_flagged_at_the_last_amplitude():
    cfg = load_config(shipped_path(EXAMPLE))
    text = cfg.source.replace("tolerance = 0.002", "tolerance = 0.002\nmax_iterations = 1")
    text = re.sub(r"start_hz = [^\n]*\nstop_hz = [^\n]*\npoints = [^\n]*", "list_hz = [10.0]",
                  text)
    text = text.replace('mode = "adaptive"', 'mode = "fixed"')
    _, pts, _ = measure(text)
    (p,) = pts
    assert p.flags[LEVEL_FLAG] and p.extra["level_iterations"] == 1
    assert abs(abs(p.phasor["e"][0]) / 4e-8 - 1) > 0.002


# --------------------------------------------------------------------------------------
# the drive: |e| held at 40 nm, 10 Hz .. 1 kHz (the shipped example)
# --------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    """The shipped cd-level-40nm.toml measured, and a fixed sweep at its stored amplitudes
    (a table at exactly its frequencies)."""
    folder = tmp_path_factory.mktemp("level")
    cfg = load_config(shipped_path(EXAMPLE))
    stats = run_config(cfg, folder / "lvl.h5")
    ds = read_sweep(folder / "lvl.h5")
    f, a = ds.frequency_hz.tolist(), ds.amplitude.tolist()
    text = re.sub(r"\[excitation\.level\]\n[^\[]*", "", cfg.source)
    text = text.replace('name = "cd-level-40nm"', 'name = "cd-fixed-40nm"')
    text = re.sub(r"\namplitude = [^\n]*", "\namplitude = { frequency_hz = %r, value = %r }"
                  % (f, a), text)
    text = re.sub(r"start_hz = [^\n]*\nstop_hz = [^\n]*\npoints = [^\n]*", f"list_hz = {f!r}",
                  text)
    ref_stats = run_config(parse_config(text), folder / "ref.h5")
    ref = read_sweep(folder / "ref.h5")
    return cfg, ds, ref, stats, ref_stats, folder


def test_drive_every_point_holds_e_at_40_nm(drive):
    cfg, ds, _, stats, ref_stats, _ = drive
    e = np.abs(ds.channels["e"].fundamental)
    err = np.abs(e / 4e-8 - 1)
    it = ds.diagnostics["level_iterations"]
    print(f"\ndrive: {len(ds)} points, worst |e| error {err.max():.2e} (tolerance "
          f"{cfg.level.tolerance}), adjustments mean {it.mean():.2f} max {it.max()}, "
          f"excitation {stats.signal_s:.1f} s against {ref_stats.signal_s:.1f} s fixed at the "
          f"same amplitudes; unsettled {stats.unsettled} ({stats.reasons})")
    assert len(ds) == 30 and ds.status == "complete"
    assert err.max() <= 0.01 and err.max() <= cfg.level.tolerance
    assert not ds.diagnostics[LEVEL_FLAG].any()
    assert np.all(ds.amplitude <= cfg.level.max_amplitude)


def test_drive_responses_agree_with_a_fixed_sweep_at_the_stored_amplitudes(drive):
    """C and PS of the levelled sweep against the separate sweep at the same frequencies
    and amplitudes: noise-free, so u ~ 0 and the bound is the settling: |dH| <= 2 x the
    settling tolerance x |H| + 3 sqrt(u1^2 + u2^2)."""
    cfg, ds, ref, *_ = drive
    assert np.array_equal(ref.frequency_hz, ds.frequency_hz)
    assert np.array_equal(ref.amplitude, ds.amplitude)
    tol = cfg.settling.tolerance
    for r in ("C", "PS"):
        m, q = ds.response(r), ref.response(r)
        d = np.abs(m.value - q.value)
        bound = 2 * tol * np.abs(q.value) + 3 * np.hypot(m.uncertainty, q.uncertainty)
        print(f"\n{r}: worst |dH|/|H| {np.max(d / np.abs(q.value)):.2e}, worst |dH|/bound "
              f"{np.max(d / bound):.2f}")
        assert np.all(d <= bound), ds.frequency_hz[d > bound]


def test_drive_predictions_of_the_levelled_config(drive, tmp_path):
    """sweep predict of the levelled config: the DF holds |e| at 40 nm exactly, the HB
    (H = 15) to 1e-9; the HB agrees with the measurement within 0.05 dB and 0.5 deg on C
    and PS; the DF, which neglects the harmonics, within 0.6 dB and 7 deg."""
    cfg, ds, *_ , folder = drive
    runner = CliRunner()
    out = folder / "pred.h5"
    for args in (("--suffix", "-pred"), ("--suffix", "-hb", "--method", "hb",
                                         "--harmonics", "15")):
        result = runner.invoke(main, ["predict", str(shipped_path(EXAMPLE)), "-o", str(out),
                                      "--append", *args])
        assert result.exit_code == 0, result.output
    preds = {p.name: p for p in read_sweeps(out)}
    limits = {"cd-level-40nm-pred": (1e-12, 0.6, 7.0), "cd-level-40nm-hb": (1e-9, 0.05, 0.5)}
    for name, (e_tol, db_tol, deg_tol) in limits.items():
        p = preds[name]
        e = np.abs(p.channels["e"].fundamental)
        assert np.max(np.abs(e / 4e-8 - 1)) <= e_tol
        line = f"\n{name}: amplitude vs measured {np.max(np.abs(p.amplitude / ds.amplitude - 1)):.2e}"
        for r in ("C", "PS"):
            q = p.response(r).value / ds.response(r).value
            db, deg = np.abs(20 * np.log10(np.abs(q))), np.abs(np.degrees(np.angle(q)))
            line += f"; {r} {db.max():.4f} dB {deg.max():.3f} deg"
            assert db.max() <= db_tol and deg.max() <= deg_tol, (name, r, db.max(), deg.max())
        print(line)


def test_report_labels_a_levelled_sweep_with_its_target(drive):
    from sinelab.identify.report.build import build_report

    *_, folder = drive
    report = build_report([folder / "lvl.h5", folder / "ref.h5"])
    labels = sorted(c.label for c in report.curves)
    assert labels == ["cd-fixed-40nm", "cd-level-40nm (|e| = 40 nm)"], labels


def test_drive_targets_out_of_reach_at_some_frequencies_are_flagged():
    """max_amplitude = 5 mN: |e| = 40 nm needs about 20 and 8 mN at 10 and 30 Hz (out of
    reach: flagged, stored at 5 mN, |e| below the target), 1.7 mN at 100 Hz (reached)."""
    cfg = load_config(shipped_path(EXAMPLE))
    text = cfg.source.replace("max_amplitude = 0.05", "max_amplitude = 0.005")
    text = re.sub(r"start_hz = [^\n]*\nstop_hz = [^\n]*\npoints = [^\n]*",
                  "list_hz = [10.0, 30.0, 100.0]", text)
    text = text.replace('mode = "adaptive"', 'mode = "fixed"')
    _, pts, _ = measure(text)
    assert [p.flags[LEVEL_FLAG] for p in pts] == [True, True, False]
    for p in pts[:2]:
        assert p.amplitude == 0.005 and abs(p.phasor["e"][0]) < 4e-8 * (1 - 0.002)
    assert abs(abs(pts[2].phasor["e"][0]) / 4e-8 - 1) <= 0.002


# --------------------------------------------------------------------------------------
# layout, campaigns, smooth transitions, repeats
# --------------------------------------------------------------------------------------

def test_only_levelled_sweeps_have_the_level_datasets():
    cfg = load_config(shipped_path(EXAMPLE))
    fixed = load_config(shipped_path("examples/cd-nominal-3mN.toml"))
    with open_instrument(cfg.instrument) as inst:
        lv, fx = layout_for(inst, cfg), layout_for(inst, fixed)
    assert LEVEL_FLAG in lv.flags and LEVEL_FLAG not in fx.flags
    assert {e[0] for e in lv.extra} == {"level_iterations", "level_s"}
    assert fx.extra == ()


def test_a_campaign_of_levelled_sweeps(tmp_path):
    from sinelab.sweep.campaign.run import run_campaign
    from sinelab.sweep.campaign.spec import load_campaign

    camp = tmp_path / "c.toml"
    camp.write_text(f'''
name = "lv"
base = "{shipped_path(EXAMPLE)}"
[grid]
"excitation.level.target" = [3e-8, 6e-8]
"frequencies.points" = [3]
"settling.mode" = ["fixed"]
''')
    run_campaign(load_campaign(camp), tmp_path / "c.h5")
    sweeps = read_sweeps(tmp_path / "c.h5")
    assert len(sweeps) == 2
    for ds in sweeps:
        target = 3e-8 if "3e-08" in ds.name else 6e-8
        e = np.abs(ds.channels["e"].fundamental)
        assert np.all(np.abs(e / target - 1) <= 0.002)
        assert not ds.diagnostics[LEVEL_FLAG].any()


def test_amplitude_changes_are_smooth_and_phase_continuous():
    """Every amplitude change (between points and at each adjustment) is a smooth
    transition: the played excitation never moves by more from one sample to the next
    than a sine of the largest amplitude at the highest frequency, plus the raised
    cosine's slope (an amplitude step at a block boundary would be 30x that)."""
    num, den = resonance_tf(12.0, 0.2)
    f = [5.0, 7.0, 10.0, 14.0]
    text = lti_config(num, den, level='channel = "y"\ntarget = 0.5\ntolerance = 1e-4',
                      frequencies=f"list_hz = {f!r}", amplitude="0.05",
                      settling='mode = "fixed"\nperiods = 5')
    cfg = parse_config(text)
    with open_instrument(cfg.instrument) as inner:
        spy = Spy(inner)
        plans = cfg.plans()
        sink = ListSink()
        Engine(spy, cfg.responses).run(plans, sink)
    pts = sink.only()
    assert sum(p.extra["level_iterations"] for p in pts) >= 4     # adjustments happened
    last = plans[0].points[-1]
    from sinelab.sweep.plan import ramp_blocks_for
    ramp_out = ramp_blocks_for(plans[0].ramp, last) * last.block_samples
    # the ramp-out is the run loop's (it starts from the planned amplitude): left out
    x = np.concatenate(spy.played)[:-ramp_out]
    a_max = max(p.amplitude for p in pts)
    shortest = min(p.block_samples for p in plans[0].points)
    bound = 2 * a_max * math.sin(math.pi * max(f) / FS) + math.pi / 2 * a_max / shortest
    jumps = np.abs(np.diff(x))
    assert jumps.max() <= bound * (1 + 1e-9), (jumps.max(), bound)
    # the amplitudes changed by far more than the bound, at adjustments and between points
    amps = [0.05] + [p.amplitude for p in pts]
    print(f"\nlargest sample-to-sample change {jumps.max():.4f}, bound {bound:.4f}, "
          f"amplitudes {np.round(amps, 4).tolist()}")
    assert pts[0].amplitude - 0.05 > 30 * bound
    assert max(abs(np.diff(amps[1:]))) > 3 * bound


def test_a_stream_fault_repeats_the_measurement_of_a_levelled_point():
    num, den = [628.3185307179587], [1.0, 628.3185307179587]
    text = lti_config(num, den, level='channel = "y"\ntarget = 0.5\ntolerance = 1e-3',
                      frequencies="list_hz = [50.0, 200.0]",
                      settling='mode = "fixed"\nperiods = 5')
    cfg = parse_config(text)
    from sinelab.sweep.plan import ramp_blocks_for

    plan = cfg.plans()[0]
    first_measurement = ramp_blocks_for(plan.ramp, plan.points[0]) + 1   # after the ramp-in
    with open_instrument(cfg.instrument) as inner:
        spy = Spy(inner, fault_calls=(first_measurement,))
        sink = ListSink()
        Engine(spy, cfg.responses).run(cfg.plans(), sink)
    pts = sink.only()
    assert pts[0].extra["repeats"] == 1 and pts[1].extra["repeats"] == 0
    h = np.abs(zoh(num, den, [50.0, 200.0]))
    for p, hk in zip(pts, h):
        assert not p.flags[LEVEL_FLAG] and not p.flags["input_overflow"]
        assert p.amplitude == pytest.approx(0.5 / hk, rel=2e-3)


# --------------------------------------------------------------------------------------
# predictions (identify receives the plan duck-typed)
# --------------------------------------------------------------------------------------

@pytest.mark.parametrize("channel", ["e", "o", "y"])
def test_df_and_hb_levelled_predictions_solve_for_the_excitation(channel):
    """The drive, levelled at a channel that is the dead zone's input (e) or not (o, y):
    the DF prediction's channel is at the target to 1e-12 and the HB's (H = 9) to 1e-9,
    and each equals its own prediction of a fixed plan at the solved amplitudes."""
    from dataclasses import replace

    from sinelab.identify.df.predict import predict_plan
    from sinelab.identify.hb.predict import predict_plan_hb
    from sinelab.sweep.plan import make_plans

    cfg = load_config(shipped_path("examples/cd-nominal-3mN.toml"))
    base = cfg.plans()[0]
    f = base.frequency_hz[::8]
    with open_instrument(cfg.instrument) as inst:
        fixed = make_plans(name="x", sample_rate_hz=base.sample_rate_hz,
                           excitation_channel="i", frequency_hz=f, amplitude=0.003,
                           integration=base.integration)[0]
        df0 = predict_plan(inst, fixed, cfg.responses)[0]
        target = float(np.median([abs(p.phasor[channel][0]) for p in df0]))
        plan = replace(fixed, level=Level(channel, target))
        for name, fun, tol in (("df", lambda pl: predict_plan(inst, pl, cfg.responses)[0],
                                1e-12),
                               ("hb", lambda pl: predict_plan_hb(inst, pl, cfg.responses,
                                                                 harmonics=9)[0], 1e-9)):
            pts = fun(plan)
            amp = np.array([p.amplitude for p in pts])
            got = np.array([abs(p.phasor[channel][0]) for p in pts])
            assert np.max(np.abs(got / target - 1)) <= tol, (name, got / target - 1)
            again = fun(make_plans(name="x", sample_rate_hz=base.sample_rate_hz,
                                   excitation_channel="i", frequency_hz=f,
                                   amplitude={"frequency_hz": f.tolist(),
                                              "value": amp.tolist()},
                                   integration=base.integration)[0])
            for p, q in zip(pts, again):
                assert p.response["C"] == pytest.approx(q.response["C"], rel=1e-8)


def test_levelled_predictions_of_a_linear_system_and_their_cap():
    """sim:lti: the DF and HB predictions drive target / |H_zoh| exactly (1e-9), capped
    at max_amplitude where that is more (the channel is then below the target)."""
    from sinelab.identify.df.predict import predict_plan
    from sinelab.identify.hb.predict import predict_plan_hb

    num, den = [628.3185307179587], [1.0, 628.3185307179587]
    f = [20.0, 100.0, 300.0, 500.0, 1000.0]
    cfg = parse_config(lti_config(num, den, frequencies=f"list_hz = {f!r}",
                                  level='channel = "y"\ntarget = 0.5\nmax_amplitude = 2.0'))
    want = np.minimum(0.5 / np.abs(zoh(num, den, f)), 2.0)
    with open_instrument(cfg.instrument) as inst:
        plan = cfg.plans()[0]
        for pts in (predict_plan(inst, plan, cfg.responses)[0],
                    predict_plan_hb(inst, plan, cfg.responses, harmonics=3)[0]):
            amp = np.array([p.amplitude for p in pts])
            assert np.max(np.abs(amp / want - 1)) <= 1e-9


# --------------------------------------------------------------------------------------
# bad input: refused in one line before anything is played
# --------------------------------------------------------------------------------------

LOWPASS = ([628.3185307179587], [1.0, 628.3185307179587])
BAD = [
    ("unknown-channel", 'channel = "q"\ntarget = 0.5', "", "excitation.level.channel = 'q'"),
    ("negative-target", 'channel = "y"\ntarget = -1.0', "", "excitation.level.target = -1"),
    ("above-full-scale", 'channel = "y"\ntarget = 0.5\nmax_amplitude = 2.0',
     "full_scale = 1.0", "excitation.level.max_amplitude = 2"),
    ("start-above-cap", 'channel = "y"\ntarget = 0.5\nmax_amplitude = 0.5', "",
     "excitation.amplitude = 1"),
]


@pytest.mark.parametrize("level, full, words", [b[1:] for b in BAD], ids=[b[0] for b in BAD])
def test_bad_level_is_refused_before_anything_is_played(level, full, words, tmp_path,
                                                         monkeypatch):
    from sinelab.instruments.lti import LTIInstrument

    def never(self, excitation):
        raise AssertionError("played before the refusal")

    monkeypatch.setattr(LTIInstrument, "run", never)
    text = lti_config(*LOWPASS, level=level, full_scale=full)
    with pytest.raises(ConfigError) as info:
        run_config(parse_config(text), tmp_path / "out.h5")
    assert words in str(info.value) and "\n" not in str(info.value)
    assert not (tmp_path / "out.h5").exists()
    # the CLI: exit status 2, one line on stderr, no file (run and predict)
    cfg = tmp_path / "bad.toml"
    cfg.write_text(text)
    for verb in ("run", "predict"):
        result = CliRunner().invoke(main, [verb, str(cfg), "-o", str(tmp_path / "o.h5")])
        assert result.exit_code == 2, (result.output, result.exception)
        lines = result.stderr.strip("\n").split("\n")
        assert len(lines) == 1 and lines[0].startswith("error: ") and words in lines[0], lines
        assert "Traceback" not in result.output
        assert not (tmp_path / "o.h5").exists()
