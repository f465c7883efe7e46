"""Harmonic-balance predictions (identify/harmonic_balance.py) against the simulator, closed
forms, finite differences and brute-force simulations written here."""

from __future__ import annotations

import math
import tomllib
from itertools import pairwise

import numpy as np
import pytest
from sinelab.data.errors import ConfigError
from sinelab.identify.df.predict import predict_plan
from sinelab.identify.hb.predict import HB_PREDICTION_EXTRA, HBPredictor, predict_plan_hb
from sinelab.identify.hb.system import HBSystem
from sinelab.instruments import open_instrument
from sinelab.instruments.loop import Block, Junction, Loop, NonlinearElement, Program
from sinelab.instruments.models import DeadZone, Relay, Saturation, TransferFunction
from sinelab.sweep.config import config_from_table

#: frequencies where the drive's error carries 10-20 % harmonics
FREQS = [20.0, 30.0, 45.0, 70.0, 100.0]
#: (delta, force level): the paper's levels at three dead zones
CASES = [(d, a) for d in (1e-8, 2e-8, 1e-7) for a in (0.001, 0.003, 0.009)]
H_LADDER = (1, 3, 5, 9, 15, 25)


def drive_config(delta=2e-8, amplitude=0.003, freqs=FREQS, alpha=10.0, direction="up",
                 settle_periods=100, integration_periods=40):
    return config_from_table(tomllib.loads(f"""
        name = "hb"
        [instrument]
        kind = "sim:cd-drive"
        alpha = {alpha}
        delta = {delta}
        [excitation]
        channel = "i"
        amplitude = {amplitude}
        [frequencies]
        list_hz = {list(freqs)}
        direction = "{direction}"
        [settling]
        mode = "fixed"
        periods = {settle_periods}
        [integration]
        periods = {integration_periods}
        harmonics = 4
        [responses]
        C = "o/e"
        PS = "e/i"
        """))


def _errors(pred, meas):
    """max |dB| and |deg| of predicted over measured responses C and PS."""
    db, deg = 0.0, 0.0
    for r in ("C", "PS"):
        ratio = np.array([p.response[r] for p in pred]) / meas.responses[r].value
        db = max(db, float(np.max(np.abs(20 * np.log10(np.abs(ratio))))))
        deg = max(deg, float(np.max(np.abs(np.degrees(np.angle(ratio))))))
    return db, deg


@pytest.fixture(scope="module")
def measured(tmp_path_factory):
    """Noise-free steady-state sweeps of the simulated drive, one per case (run_config:
    100 periods of fixed settling, 40 of integration; the fundamental is settled to
    well below 1e-4 dB there: 400 periods change it by < 1e-6 dB)."""
    from sinelab.data.store import read_sweep
    from sinelab.sweep.measure import run_config

    out = {}
    for k, (delta, amp) in enumerate(CASES):
        cfg = drive_config(delta, amp)
        path = tmp_path_factory.mktemp("hb") / f"case{k}.h5"
        run_config(cfg, path)
        out[(delta, amp)] = (cfg, read_sweep(path))
    return out


# -- acceptance: the simulated drive -----------------------------------------------------


def test_hb_converges_to_the_simulated_fundamental(measured):
    """HB with H = 25 within 0.01 dB and 0.1 deg of the simulator's C and PS in every case
    where the DF is several degrees off; the error falls with H."""
    table = {h: [0.0, 0.0] for h in H_LADDER + ("DF",)}
    df_deg = []
    for (delta, amp), (cfg, ds) in measured.items():
        plan = cfg.plans()[0]
        with open_instrument(cfg.instrument) as inst:
            for h in H_LADDER:
                pts, sols = predict_plan_hb(inst, plan, cfg.responses, harmonics=h)
                assert all(s.converged for s in sols)
                db, deg = _errors(pts, ds)
                table[h] = [max(table[h][0], db), max(table[h][1], deg)]
                if h == 25:
                    assert db < 0.01 and deg < 0.1, (delta, amp, db, deg)
            dfp, _ = predict_plan(inst, plan, cfg.responses)
        db, deg = _errors(dfp, ds)
        table["DF"] = [max(table["DF"][0], db), max(table["DF"][1], deg)]
        df_deg.append(deg)
    print("\nH: max |dB|, max |deg| against the simulator")
    for h, (db, deg) in table.items():
        print(f"  {h!s:>3}: {db:.5f} dB  {deg:.4f} deg")
    # the DF is several degrees off in all but the linear case (1e-7 m at 1 mN: e stays
    # inside the dead zone, DF = HB = linear)
    assert sorted(df_deg)[1] > 2.5 and max(df_deg) > 8.0
    degs = [table[h][1] for h in H_LADDER]
    dbs = [table[h][0] for h in H_LADDER]
    assert all(a > b for a, b in pairwise(degs)), degs
    assert all(a > b for a, b in pairwise(dbs)), dbs
    assert table[1] == pytest.approx(table["DF"], rel=1e-3)   # H = 1 is the DF


def test_hb_harmonics_match_the_measured_harmonics(measured):
    """Orders 2..5 of phi_in (= e) and of o: HB (H = 25) within 2e-4 of the fundamental's
    size of the measured phasors, THD within 2e-3; the DF predicts no harmonics."""
    for (delta, amp), (cfg, ds) in measured.items():
        with open_instrument(cfg.instrument) as inst:
            pts, _ = predict_plan_hb(inst, cfg.plans()[0], cfg.responses, harmonics=25)
        for ch in ("phi_in", "o"):
            meas = ds.channels[ch].phasor                       # (F, 5): orders 1..5
            pred = np.array([p.phasor[ch] for p in pts])
            size = np.max(np.abs(meas[:, 0]))
            assert np.max(np.abs(pred - meas)) < 2e-4 * size, (delta, amp, ch)
            thd = np.array([p.thd[ch] for p in pts])
            np.testing.assert_allclose(thd, ds.channels[ch].thd, atol=2e-3)
    # the cases do carry harmonics worth predicting: 10-20 % THD in e
    _, ds = measured[(2e-8, 0.003)]
    assert 0.1 < np.max(ds.channels["e"].thd) < 0.2


def test_h1_is_the_describing_function():
    """With one harmonic (and a fine phase grid) the HB is the DF solution."""
    cfg = drive_config(1e-8, 0.003)
    with open_instrument(cfg.instrument) as inst:
        plan = cfg.plans()[0]
        pts, sols = predict_plan_hb(inst, plan, cfg.responses, harmonics=1, samples=2 ** 16)
        dfp, _ = predict_plan(inst, plan, cfg.responses)
    for p, q in zip(pts, dfp):
        for r in ("C", "PS"):
            assert abs(p.response[r] / q.response[r] - 1) < 3e-9
        assert abs(p.phasor["e"][0] / q.phasor["e"][0] - 1) < 3e-9
    assert all(abs(s.x[0]) < 1e-12 * abs(s.x[1]) for s in sols)   # no DC for an odd phi


def test_continuous_model():
    """The continuous model: H = 1 is the continuous DF; H = 25 is within the discrete
    model's distance from the continuous one (cddrive: < 0.1 dB and 1 deg to 5 kHz)."""
    cfg = drive_config(2e-8, 0.003)
    with open_instrument(cfg.instrument) as inst:
        plan = cfg.plans()[0]
        h1, _ = predict_plan_hb(inst, plan, cfg.responses, harmonics=1, model="continuous",
                                samples=2 ** 16)
        df, _ = predict_plan(inst, plan, cfg.responses, model="continuous")
        cont, sols = predict_plan_hb(inst, plan, cfg.responses, harmonics=25,
                                     model="continuous")
        disc, _ = predict_plan_hb(inst, plan, cfg.responses, harmonics=25)
    for p, q in zip(h1, df):
        assert abs(p.response["PS"] / q.response["PS"] - 1) < 3e-9
    assert all(s.converged for s in sols)
    ratio = np.array([p.response["PS"] / q.response["PS"] for p, q in zip(cont, disc)])
    assert np.max(np.abs(20 * np.log10(np.abs(ratio)))) < 0.1
    assert 0 < np.max(np.abs(np.degrees(np.angle(ratio)))) < 1.0


def test_odd_nonlinearity_has_no_even_harmonics_and_an_asymmetric_one_does():
    cfg = drive_config(2e-8, 0.003)
    with open_instrument(cfg.instrument) as inst:
        odd = HBSystem.from_instrument(inst, excitation="i", harmonics=12)
        s = odd.solve(45.0, 0.003)
        asym = HBSystem.from_instrument(
            inst, excitation="i", harmonics=12,
            nonlinearity=lambda x: 10.0 * np.maximum(x - 2e-8, 0.0))
        t = asym.solve(45.0, 0.003)
    assert s.converged and t.converged
    size = abs(s.x[1])
    assert np.max(np.abs(s.x[0::2])) < 1e-12 * size
    assert np.max(np.abs(s.x[3::2])) > 1e-2 * size          # odd harmonics are there
    assert np.max(np.abs(t.x[0::2])) > 1e-2 * abs(t.x[1])    # the one-sided gain: DC, even


# -- closed forms ------------------------------------------------------------------------


def test_linear_drive_gives_the_linear_response():
    """alpha = 0: PS = -P / (1 + P C_nom) from the discrete blocks, no harmonics."""
    cfg = drive_config(2e-8, 0.003, alpha=0.0)
    with open_instrument(cfg.instrument) as inst:
        pts, sols = predict_plan_hb(inst, cfg.plans()[0], cfg.responses, harmonics=5)
        blocks = {b.output: inst.program.discrete[b.name] for b in inst.loop.blocks}
    f = np.array(FREQS)
    p = blocks["y"].freqresp(f)
    c = blocks["o"].freqresp(f)
    ps = -p / (1 + p * c)
    np.testing.assert_allclose([q.response["PS"] for q in pts], ps, rtol=1e-12)
    np.testing.assert_allclose([q.response["C"] for q in pts], c, rtol=1e-12)
    for s in sols:
        assert np.all(s.signals["e"][2:] == 0) and s.signals["e"][0] == 0


def test_loop_without_nonlinearity_matches_scipy():
    """sim:lti (no nonlinearity): the HB response is the ZOH-discretised TF (scipy)."""
    from scipy.signal import cont2discrete, freqz

    wn, zeta, fs = 2 * math.pi * 100.0, 0.05, 8000.0
    num, den = [wn * wn], [1.0, 2 * zeta * wn, wn * wn]
    freqs = [20.0, 95.0, 300.0, 1500.0]
    cfg = config_from_table({
        "name": "lti", "instrument": {"kind": "sim:lti", "sample_rate_hz": fs,
                                      "numerator": num, "denominator": den},
        "excitation": {"channel": "x", "amplitude": 0.5},
        "frequencies": {"list_hz": freqs}, "integration": {"harmonics": 4},
        "responses": {"H": "y/x"}})
    with open_instrument(cfg.instrument) as inst:
        pts, _ = predict_plan_hb(inst, cfg.plans()[0], cfg.responses, harmonics=5)
    b, a, _ = cont2discrete((num, den), 1 / fs, method="zoh")
    _, h = freqz(b.ravel(), a, worN=np.array(freqs), fs=fs)
    np.testing.assert_allclose([p.response["H"] for p in pts], h, rtol=1e-9)
    np.testing.assert_allclose([p.phasor["y"][0] for p in pts], 0.5 * h, rtol=1e-9)
    # orders 1..5 of the plan: all predicted (zero, linear) at 300 Hz; at 1500 Hz the
    # orders from 3 (4500 Hz) are at or above Nyquist (4 kHz): NaN, as a measurement
    assert np.all(pts[2].phasor["y"][1:] == 0)
    assert pts[3].phasor["y"][1] == 0 and np.all(np.isnan(pts[3].phasor["y"][2:]))


def _simple_loop(nl=None, fs=1000.0, gain=0.5, corner_hz=20.0, integrator=False):
    """x = i - v, v = G[w], w = phi(x): G = gain / (1 + s / (2 pi corner)) through a ZOH
    (``integrator``: G = 2 pi corner gain / s). ``nl`` a sinelab Nonlinearity (user
    functions are given to HBSystem instead)."""
    w = 2 * math.pi * corner_hz
    tf = TransferFunction((gain * w,), (1.0, 0.0 if integrator else w))
    loop = Loop(name="simple", inputs=("i",),
                blocks=(Block("G", "w", "v", tf, "zoh"),),
                junctions=(Junction("x", (("i", 1.0), ("v", -1.0))),),
                nonlinearity=NonlinearElement("x", "w", nl or DeadZone(1.0, 0.0)))
    return loop, Program(loop, fs)


@pytest.mark.parametrize("nl, dfun", [
    (DeadZone(3.0, 0.4), None), (Saturation(2.0, 0.7), None),
    (Relay(0.5, 0.0), None), (Relay(0.5, 0.3), None)])
def test_aft_of_a_sine_is_the_closed_form_describing_function(nl, dfun):
    """x = a sin(theta + psi): W_1 = N(a) X_1 (grid: 1e-8 at N = 2^16; relay: exact)."""
    loop, prog = _simple_loop(nl)
    system = HBSystem(loop, prog, excitation="i", harmonics=5, samples=2 ** 16)
    exact = isinstance(nl, Relay)
    for a in (0.35, 0.5, 1.3, 4.0):
        x = np.zeros(6, dtype=complex)
        x[1] = a * np.exp(0.7j)
        w = system.w_harmonics(x)
        n = complex(nl.describing_function(a))
        assert abs(w[1] - n * x[1]) <= (1e-12 if exact else 1e-8) * max(abs(n * x[1]), 1e-30) \
            + 1e-15
        assert np.max(np.abs(w[0::2])) < 1e-9 * max(abs(w[1]), 1.0)   # odd: no even orders
    if isinstance(nl, Relay) and nl.hysteresis == 0:
        # square wave: W_k = 4 M / (pi k) for odd k at x = a sin theta
        x = np.zeros(6, dtype=complex)
        x[1] = 1.0
        w = system.w_harmonics(x)
        np.testing.assert_allclose(w[1::2], 4 * 0.5 / (np.pi * np.array([1, 3, 5])), rtol=1e-12)


def test_aft_of_a_cubic_is_exact():
    loop, prog = _simple_loop()
    system = HBSystem(loop, prog, excitation="i", harmonics=4, nonlinearity=lambda x: x ** 3)
    x = np.array([0, 2.0, 0, 0, 0], dtype=complex)
    w = system.w_harmonics(x)          # sin^3 = (3 sin - sin 3) / 4
    np.testing.assert_allclose(w, [0, 6.0, 0, -2.0, 0], atol=1e-13)


# -- Jacobians ---------------------------------------------------------------------------


@pytest.mark.parametrize("which", ["deadzone", "saturation", "relay", "callable", "pair"])
def test_analytic_jacobian_matches_finite_differences(which):
    cases = {
        "deadzone": DeadZone(3.0, 0.3), "saturation": Saturation(2.0, 0.6),
        "relay": Relay(0.5, 0.2), "callable": lambda x: 2 * np.tanh(x) + 0.3 * x ** 2,
        "pair": (lambda x: 2 * np.tanh(x), lambda x: 2 / np.cosh(x) ** 2)}
    nl = cases[which]
    builtin = isinstance(nl, (DeadZone, Saturation, Relay))
    loop, prog = _simple_loop(nl if builtin else None)
    system = HBSystem(loop, prog, excitation="i", harmonics=6, model="continuous",
                      nonlinearity=None if builtin else nl)
    rng = np.random.default_rng(3)
    f, a = 10.0, 1.0
    y = system.df_start(f, a) + 0.1 * rng.standard_normal(system.n_unknowns)
    jac = system.jacobian(y, f, a)
    h = 1e-6
    fd = np.column_stack([(system.residual(y + h * e, f, a) - system.residual(y - h * e, f, a))
                          / (2 * h) for e in np.eye(system.n_unknowns)])
    assert np.max(np.abs(jac - fd)) < 1e-6 * np.max(np.abs(jac))
    for par, step in (("frequency", 1e-4), ("amplitude", 1e-6)):
        d = system.dresidual_dparameter(y, f, a, par)
        lo = system.residual(y, f - step if par == "frequency" else f, a - step if par == "amplitude" else a)
        hi = system.residual(y, f + step if par == "frequency" else f, a + step if par == "amplitude" else a)
        np.testing.assert_allclose(d, (hi - lo) / (2 * step), atol=1e-7 * np.max(np.abs(d)))


def test_drive_jacobian_matches_finite_differences():
    cfg = drive_config(2e-8, 0.003)
    with open_instrument(cfg.instrument) as inst:
        system = HBSystem.from_instrument(inst, excitation="i", harmonics=9)
    y = system.solve(40.0, 0.003).x
    y = system.pack(y) * 1.1
    jac = system.jacobian(y, 40.0, 0.003)
    h = 1e-7 * np.max(np.abs(y))
    fd = np.column_stack([(system.residual(y + h * e, 40.0, 0.003)
                           - system.residual(y - h * e, 40.0, 0.003)) / (2 * h)
                          for e in np.eye(system.n_unknowns)])
    assert np.max(np.abs(jac - fd)) < 1e-6 * np.max(np.abs(jac))


# -- user functions and the relay in a loop, against brute-force simulations --------------


def _simulate(phi, fs=1000.0, f=10.0, amp=1.0, gain=0.5, corner_hz=20.0, periods=60,
              integrator=False):
    """The simple loop sample by sample (exact ZOH of the first-order G, or of the
    integrator); harmonics 0..H of x over the last period (phasors against the
    excitation's phase)."""
    p = math.exp(-2 * math.pi * corner_hz / fs)
    n_per = round(fs / f)
    v, w_prev = 0.0, 0.0
    xs = np.empty(n_per * periods)
    for n in range(xs.size):
        if integrator:
            v = v + gain * 2 * math.pi * corner_hz / fs * w_prev
        else:
            v = p * v + gain * (1 - p) * w_prev
        x = amp * math.sin(2 * math.pi * f * n / fs) - v
        w_prev = phi(x)
        xs[n] = x
    c = np.fft.rfft(xs[-n_per:]) / n_per
    return np.concatenate(([c[0].real], 2j * c[1:]))


def test_user_function_in_a_loop_matches_a_brute_force_simulation():
    phi = lambda x: 1.5 * np.tanh(2 * x) + 0.2 * x ** 2
    loop, prog = _simple_loop()
    system = HBSystem(loop, prog, excitation="i", harmonics=20, nonlinearity=phi)
    s = system.solve(10.0, 1.0)
    assert s.converged and s.residual_norm < 1e-12
    truth = _simulate(lambda x: 1.5 * math.tanh(2 * x) + 0.2 * x * x)
    np.testing.assert_allclose(s.x[:11], truth[:11], atol=1e-9)
    np.testing.assert_allclose(s.signals["x"], s.x)
    assert abs(s.x[0]) > 1e-3 and abs(s.x[2]) > 1e-3        # the asymmetry's DC and order 2


def test_integrator_in_the_loop_balances_dc():
    """G = k / s (a pole at DC): the DC balance is W_0 = 0 and x keeps the DC that needs,
    against the brute-force simulation."""
    phi = lambda x: 1.5 * np.tanh(2 * x) + 0.2 * x ** 2
    loop, prog = _simple_loop(integrator=True, corner_hz=5.0)
    system = HBSystem(loop, prog, excitation="i", harmonics=20, nonlinearity=phi)
    s = system.solve(10.0, 1.0)
    assert s.converged
    truth = _simulate(lambda x: 1.5 * math.tanh(2 * x) + 0.2 * x * x, corner_hz=5.0,
                      integrator=True)
    assert abs(truth[0]) > 1e-2                               # a DC worth balancing
    np.testing.assert_allclose(s.x[:11], truth[:11], atol=1e-9)
    np.testing.assert_allclose(s.signals["v"][0], -s.x[0], rtol=1e-9)   # x = i - v at DC
    assert abs(s.signals["w"][0]) < 1e-12


def test_user_function_equals_the_builtin_dead_zone():
    """The dead zone as a plain callable (central-difference Jacobian) converges to the
    DeadZone's own solution."""
    cfg = drive_config(2e-8, 0.003)
    with open_instrument(cfg.instrument) as inst:
        a = HBSystem.from_instrument(inst, excitation="i", harmonics=9).solve(30.0, 0.003)
        user = HBSystem.from_instrument(
            inst, excitation="i", harmonics=9,
            nonlinearity=lambda x: 10.0 * np.sign(x) * np.maximum(np.abs(x) - 2e-8, 0.0))
        b = user.solve(30.0, 0.003)
    assert b.converged
    np.testing.assert_allclose(b.x, a.x, atol=1e-10 * abs(a.x[1]))


def test_relay_loop_matches_a_brute_force_simulation():
    """A hysteretic relay in the simple loop: HB against a 100 kHz sample-by-sample
    simulation. The relay's square wave (harmonics ~ 1/k) through the first-order G gives
    x harmonics ~ 1/k^2, so the truncation error falls like 1/H: it must fall with H and be
    below 5e-4 of the fundamental at H = 480."""
    state = [1.0]

    def phi(x):
        if x > 0.2:
            state[0] = 1.0
        elif x < -0.2:
            state[0] = -1.0
        return 0.5 * state[0]

    truth = _simulate(phi, fs=100_000.0, periods=12)
    loop, prog = _simple_loop(Relay(0.5, 0.2), fs=100_000.0)
    errors = []
    for h in (30, 60, 120, 240, 480):
        s = HBSystem(loop, prog, excitation="i", harmonics=h).solve(10.0, 1.0)
        assert s.converged and s.residual_norm < 1e-12
        errors.append(np.max(np.abs(s.x[1:6] - truth[1:6])) / abs(truth[1]))
    assert all(a > b for a, b in pairwise(errors)), errors
    assert errors[-1] < 5e-4, errors


# -- predictor interface and bad input ---------------------------------------------------


def test_predictor_interface_and_store_round_trip(tmp_path):
    from dataclasses import replace

    from sinelab.data.store import Store, read_sweep
    from sinelab.sweep.measure import layout_for

    cfg = drive_config(2e-8, 0.003, freqs=[30.0, 60.0], direction="up-down")
    pred = HBPredictor(harmonics=9)
    assert pred.attrs["method"] == "harmonic balance" and pred.attrs["harmonics"] == 9
    assert repr(pred) == "HBPredictor(harmonics=9, model='discrete')"
    plans = cfg.plans()
    with open_instrument(cfg.instrument) as inst:
        points = [pred(inst, p, cfg.responses) for p in plans]
        layout = replace(layout_for(inst, cfg), flags=(), extra=pred.extra)
    up, down = points
    assert [p.frequency_hz for p in down] == [60.0, 30.0]
    assert down[1].response["PS"] == pytest.approx(up[0].response["PS"], rel=1e-9)
    path = tmp_path / "pred.h5"
    with Store(path, "w") as store:
        w = store.create_sweep("up", layout, points_planned=2, attrs=dict(pred.attrs))
        for p in up:
            w.append(p)
        w.finish("complete")
    ds = read_sweep(path)
    np.testing.assert_allclose(ds.responses["PS"].value, [p.response["PS"] for p in up])
    assert {n for n, _, _ in HB_PREDICTION_EXTRA} <= set(up[0].extra)


@pytest.mark.parametrize("kwargs, word", [
    ({"harmonics": 0}, "harmonics"), ({"harmonics": 2.5}, "harmonics"),
    ({"harmonics": True}, "harmonics"), ({"harmonics": "3"}, "harmonics"),
    ({"harmonics": 3, "model": "analog"}, "model"),
    ({"harmonics": 3, "samples": 7}, "samples"),
    ({"harmonics": 3, "excitation": "q"}, "excitation"),
    ({"harmonics": 3, "nonlinearity": 42}, "nonlinearity")])
def test_bad_input_is_a_one_line_config_error(kwargs, word):
    loop, prog = _simple_loop()
    kwargs = {"excitation": "i", **kwargs}
    with pytest.raises(ConfigError) as err:
        HBSystem(loop, prog, **kwargs)
    assert word in str(err.value) and "\n" not in str(err.value)


def test_bad_calls_are_config_errors():
    loop, prog = _simple_loop()
    system = HBSystem(loop, prog, excitation="i", harmonics=3)
    for call in (lambda: system.solve(-1.0, 1.0), lambda: system.solve(10.0, 0.0),
                 lambda: system.dresidual_dparameter(np.zeros(7), 10.0, 1.0, "phase"),
                 lambda: system.unpack(np.zeros(5)), lambda: HBPredictor(harmonics=0),
                 lambda: HBPredictor(harmonics=3, model="z")):
        with pytest.raises(ConfigError) as err:
            call()
        assert "\n" not in str(err.value)
