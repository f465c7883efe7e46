"""The paper's Fig. 16 on the simulated drive: black-dot recoveries from one state, the
dominant closed-loop poles, the fitted modes, and the nonlinear drive's transition.

Truths, none taken from the code under test:

* the dominant closed-loop poles of both linear limits from the design note's parameters
  (``cd-drive-model.md``), as the roots (numpy.roots) of the closed-loop characteristic
  polynomial of the continuous model ``1 + P C_nom (1 + g C_add) = 0``, the loop delay as
  a (4, 4) Padé approximant (scipy.interpolate.pade); they equal the design note's
  reconstruction (-7.6e3 +- 1.1e4 j, -1.37e3 +- 3.9e3 j) to its digits;
* the matrix-pencil fit on a synthetic sum of known damped exponentials;
* the scenario's physics: with the drive at rest and the force only while the controller is
  blind, its output stays 0 and every setting has the same state when the dot ends;
* the dead zone's definition: where |e| <= delta the nonlinear loop is the low-gain loop
  exactly (likeness 0), and its gain alpha (1 - delta/|e|) is half of alpha at |e| =
  2 delta, where the transition is expected.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from scipy.interpolate import pade

from sinelab.data.errors import ConfigError
from sinelab.identify.recovery import fit_free_response
from sinelab.instruments import open_instrument
from sinelab.sweep.simulate import load_simulation_config, simulate
from sinelab.sweep.threads import one_blas_thread
from sinelab.sweep.workflows.blackdot import black_dot_study, branch_likeness
from sinelab.sweep.workflows.reproduce import BLACK_DOT, reproduction_simulations
from sinelab.sweep.workflows.targets import black_dot_targets

#: the design note's parameters (cd-drive-model.md, table "Parameters")
FS = 90_000.0
DESIGN = dict(m=7.0e-4, c=0.04, k=56.0, omega_a=1.0e5, k_p=1.3377e4, beta=10.0,
              omega_i=2 * math.pi * 140, omega_d=2 * math.pi * 360,
              omega_lp=2 * math.pi * 5500, beta_lp=0.66, omega_n=2 * math.pi * 770,
              beta_1=0.25, beta_2=0.40, omega_I=200.0, delay_s=2 / FS)
ALPHA, DELTA = 10.0, 2e-8
#: the design note's reconstruction of the dominant poles, and half a unit of its last
#: digit (real, imaginary part)
NOTE_POLES = {0.0: (complex(-7.6e3, 1.1e4), (50.0, 500.0)),
              10.0: (complex(-1.37e3, 3.9e3), (5.0, 50.0))}
#: Fig. 16's acceptance: fitted rates within 5 % of the dominant poles
REL = 0.05


def _scaled(coeffs, w0):
    """Polynomial in s (highest power first) as one in x = s / w0."""
    c = np.asarray(coeffs, float)
    n = len(c) - 1
    return c * w0 ** np.arange(n, -1, -1)


def independent_dominant_pole(gain: float) -> complex:
    """The slowest oscillating root of the continuous closed-loop characteristic
    polynomial with the parameters of the design note (s scaled by 1e4 for numpy.roots)."""
    p = DESIGN
    w0 = 1e4
    mul = np.polymul
    lp_n, lp_d = [p["omega_lp"] ** 2], [1, 2 * p["beta_lp"] * p["omega_lp"], p["omega_lp"] ** 2]
    plant_d = mul([p["m"], p["c"], p["k"]], [1, p["omega_a"]])
    plant_n = [p["omega_a"]]
    cn_n = p["k_p"] * mul(mul([1, p["omega_i"]], [1 / p["omega_d"], 1]), lp_n)
    cn_d = mul([1, p["omega_i"] / p["beta"]], lp_d)
    wn = p["omega_n"]
    ca_n = mul(mul([1, 2 * p["beta_1"] * wn, wn * wn], [p["omega_I"]]), lp_n)
    ca_d = mul(mul([1, 2 * p["beta_2"] * wn, wn * wn], [1, p["omega_I"]]), lp_d)
    # exp(-x) ~ num(x)/den(x), x = s delay
    num, den = pade([(-1) ** k / math.factorial(k) for k in range(9)], 4)
    tau = p["delay_s"]
    pd_n = num.coeffs * tau ** np.arange(num.order, -1, -1)
    pd_d = den.coeffs * tau ** np.arange(den.order, -1, -1)
    if gain == 0:   # C_add's factor cancels: 1 + P C_nom = 0
        char = np.polyadd(mul(mul(plant_d, cn_d), pd_d), mul(mul(plant_n, cn_n), pd_n))
    else:
        char = np.polyadd(mul(mul(mul(plant_d, cn_d), ca_d), pd_d),
                          mul(mul(mul(plant_n, cn_n), np.polyadd(ca_d, gain * np.asarray(ca_n))),
                              pd_n))
    # s -> w0 x: a polynomial in x with coefficients of similar size
    roots = np.roots(_scaled(char, w0)) * w0
    osc = roots[roots.imag > 1.0]
    return complex(osc[np.argmax(osc.real)])


@pytest.fixture(scope="module")
def configs():
    """The reproduction's own three black-dot configs (examples/cd-black-dot-step.toml)."""
    sims = reproduction_simulations()
    return {role: sims[name] for role, name in BLACK_DOT.items()}


@pytest.fixture(scope="module")
def study(configs):
    with one_blas_thread():
        records = {role: simulate(cfg) for role, cfg in configs.items()}
        return black_dot_study(configs, records), records


# --------------------------------------------------------------------------------------
# the truths themselves
# --------------------------------------------------------------------------------------

@pytest.mark.parametrize("gain", [0.0, ALPHA])
def test_independent_poles_are_the_design_notes(gain):
    """The roots reproduce the design note's values to its digits (two for -7.6e3, 1.1e4,
    3.9e3; three for -1.37e3)."""
    s = independent_dominant_pole(gain)
    note, (tol_re, tol_im) = NOTE_POLES[gain]
    assert abs(s.real - note.real) <= tol_re, s
    assert abs(s.imag - note.imag) <= tol_im, s


def test_matrix_pencil_recovers_known_modes():
    """A sum of two damped cosines and two real exponentials, sampled at 90 kHz: every
    pole within 1e-6 relative, the dominant (slowest oscillating) one picked."""
    t = np.arange(900) / FS
    modes = [(-3000 + 8000j, 1e-7, 0.3), (-1200 + 4000j, 3e-8, -1.0)]
    y = sum(a * np.exp(s.real * t) * np.cos(s.imag * t + ph) for s, a, ph in modes)
    y = y + 5e-8 * np.exp(-900 * t) - 2e-8 * np.exp(-20000 * t)
    fit = fit_free_response(t, y, start_s=0.0, length_s=len(t) / FS)
    assert fit.order == 6 and fit.rms_residual < 1e-8
    for s, a, ph in modes:
        j = np.argmin(np.abs(fit.poles - s))
        assert abs(fit.poles[j] - s) < 1e-6 * abs(s)
    for lam in (-900, -20000):
        assert np.min(np.abs(fit.poles - lam)) < 1e-6 * abs(lam)
    dom = fit.dominant()
    assert dom.pole == pytest.approx(-1200 + 4000j, rel=1e-6)
    assert dom.amplitude == pytest.approx(3e-8, rel=1e-6)
    assert dom.phase == pytest.approx(-1.0, abs=1e-6)
    # the baseline: the real modes slower than twice the dominant decay (-900 only)
    np.testing.assert_allclose(fit.part(t, "baseline"), 5e-8 * np.exp(-900 * t), rtol=1e-6,
                               atol=1e-15)


@pytest.mark.parametrize("kw, words", [
    (dict(start_s=0.0, length_s=3 / FS), ["length_s", "6"]),
    (dict(start_s=0.0, length_s=-1.0), ["length_s = -1.0"]),
    (dict(start_s=float("nan"), length_s=1e-3), ["start_s = nan"]),
])
def test_fit_refuses_bad_windows(kw, words):
    t = np.arange(200) / FS
    with pytest.raises(ConfigError) as exc:
        fit_free_response(t, np.exp(-1000 * t) * np.cos(5000 * t), **kw)
    msg = str(exc.value)
    assert "\n" not in msg and all(w in msg for w in words), msg


# --------------------------------------------------------------------------------------
# comparable conditions
# --------------------------------------------------------------------------------------

def test_every_setting_starts_its_recovery_from_the_same_state(study, configs):
    """Up to the dot's end the three records are identical, bit for bit, and the
    controller's output is exactly 0 (its input reads 0); the drift of the lens under the
    1 mN force over 0.6 ms is that of the plant alone: about F t^2 / (2 m) = 257 nm for a
    free mass (the 45 Hz spring and the actuator's lag take 10 %)."""
    _, records = study
    sc = configs["nonlinear"].scenario
    assert sc.drift_force == pytest.approx(1e-3) and sc.amplitude is None
    t = records["low"].time_s
    before = t < sc.end_s - 1e-12
    for ch in ("i", "e", "o", "y"):
        ref = records["low"].channel(ch)[before]
        for role in ("high", "nonlinear"):
            np.testing.assert_array_equal(records[role].channel(ch)[before], ref)
    assert np.all(records["nonlinear"].channel("o")[before] == 0.0)
    k = int(np.searchsorted(t, sc.end_s - 1e-12))
    e_end = records["low"].channel("e")[k]
    free_mass = 1e-3 * sc.length_s ** 2 / (2 * 7.0e-4)
    assert -free_mass < e_end < -0.8 * free_mass
    # no track loss and no saturation: the recovery is the loop's own
    for ts in records.values():
        assert not any(ts.flags[f].any() for f in ts.flags)


def test_the_drift_force_scenario_is_checked():
    from sinelab.sweep.simulate import simulation_config_from_table

    base = {"name": "x", "instrument": {"kind": "sim:cd-drive"},
            "scenario": {"kind": "black-dot", "start_s": 1e-3, "duration_s": 4e-3}}
    for bad, words in ((0, ["scenario.drift_force = 0", "!= 0"]),
                       ("1", ["scenario.drift_force = '1'"]),
                       (float("inf"), ["scenario.drift_force = inf"])):
        table = {**base, "scenario": {**base["scenario"], "drift_force": bad}}
        with pytest.raises(ConfigError) as exc:
            simulate(simulation_config_from_table(table))
        msg = str(exc.value)
        assert "\n" not in msg and all(w in msg for w in words), msg
    # the force acts on exactly the defect's samples, and adds to a sine
    from sinelab.sweep.simulate import BlackDot

    dot = BlackDot(start_s=1e-3, length_s=6e-4, duration_s=4e-3, drift_force=-2e-3,
                   amplitude=1e-3, frequency_hz=40.0)
    t = np.arange(360) / FS
    on = (t >= 1e-3) & (t < 1.6e-3)
    np.testing.assert_array_equal(dot.excitation(t) - 1e-3 * np.sin(2 * np.pi * 40 * t),
                                  np.where(on, -2e-3, 0.0))
    assert dot.peak() == pytest.approx(3e-3)


# --------------------------------------------------------------------------------------
# the linear limits: fitted rates against the poles
# --------------------------------------------------------------------------------------

@pytest.mark.parametrize("role, gain", [("low", 0.0), ("high", ALPHA)])
def test_fitted_rates_are_the_dominant_poles(study, role, gain):
    """The acceptance: sigma and omega_d fitted to the simulated recovery within 5 % of the
    independent poles (they agree to 0.4 %: the discretisation at 90 kHz); the repo's own
    discrete-model poles within 1 % of the independent continuous ones."""
    st, _ = study
    resp = getattr(st, role)
    truth = independent_dominant_pole(gain)
    assert resp.mode.sigma == pytest.approx(truth.real, rel=REL)
    assert resp.mode.omega_d == pytest.approx(truth.imag, rel=REL)
    assert abs(resp.mode.pole - truth) < 0.01 * abs(truth)
    assert abs(resp.model_pole - truth) < 0.01 * abs(truth)
    # the fit is of a free response: it reproduces the record over its window
    assert resp.fit.rms_residual < 1e-6


def test_the_two_limits_differ_as_the_paper_says(study):
    """Damped natural frequency and damping differ: the high-gain limit rings slower
    (3.9e3 against 1.1e4 rad/s) and less damped (0.33 against 0.57)."""
    st, _ = study
    lo, hi = st.low.mode, st.high.mode
    assert hi.omega_d < 0.5 * lo.omega_d
    assert hi.damping == pytest.approx(0.33, abs=0.02)
    assert lo.damping == pytest.approx(0.57, abs=0.02)


# --------------------------------------------------------------------------------------
# the nonlinear drive
# --------------------------------------------------------------------------------------

def test_branches_from_a_linear_limit_into_itself_reproduce_it(configs):
    """The state copy is complete: the high-gain limit continued from its own state is
    itself (likeness exactly 1), the low-gain limit likewise (exactly 0)."""
    sc = configs["nonlinear"].scenario
    short = replace(sc, duration_s=sc.end_s + 5e-4)
    for role, want in (("high", 1.0), ("low", 0.0)):
        cfg = replace(configs[role], scenario=short)
        lk, _ = branch_likeness(cfg, configs["high"].instrument, configs["low"].instrument,
                                from_s=sc.end_s)
        assert np.all(lk.value == want)
        assert np.all((lk.d_high if want else lk.d_low) == 0.0)


def test_nonlinear_drive_is_high_gain_like_then_low_gain_like(study):
    """The paper's claim: right after the dot (|e| about 250 nm) the local dynamics are the
    high-gain limit's (likeness near 1 - delta/|e| = 0.92); wherever |e| <= delta for the
    whole horizon they are exactly the low-gain limit's (w = 0); where |e| > 2 delta the
    likeness follows the dead zone's gain fraction 1 - delta/|e| within 0.1."""
    st, _ = study
    lk, nl = st.likeness, st.nonlinear
    assert st.start_likeness > 0.85
    e = np.asarray(nl.e)
    k = np.searchsorted(nl.time_s, lk.time_s - 1e-12)
    h = int(round(lk.horizon_s * FS))
    inside = np.array([np.all(np.abs(e[i:i + h]) <= DELTA) for i in k])
    assert inside.sum() > 100
    assert np.all(lk.value[inside] == 0.0)
    big = np.abs(e[k]) > 2 * DELTA
    frac = 1 - DELTA / np.abs(e[k][big])
    assert big.sum() > 20
    assert np.max(np.abs(lk.value[big] - frac)) < 0.1


def test_transition_happens_near_twice_delta(study):
    """The last crossing of 1/2: within 25 % of |e| = 2 delta (where alpha (1 - delta/|e|)
    = alpha/2), and after it the dynamics stay low-gain-like (mean likeness < 0.1)."""
    st, _ = study
    assert st.transition_level_m == pytest.approx(2 * DELTA, rel=0.25)
    assert 0 < st.transition_s - st.nonlinear.dot_end_s < 2e-3
    after = st.likeness.time_s >= st.transition_s
    assert np.all(st.likeness.value[after] < 0.5)
    assert np.mean(st.likeness.value[after]) < 0.1


def test_fig16_rows_of_the_reproduction_table(study):
    """The rows added to the reproduction's table: all agree, with the numbers of the
    study (the measured rates are the fit's, the model rows the discrete poles)."""
    st, _ = study
    rows = {t.key: t for t in black_dot_targets(st)}
    assert set(rows) == {f"fig16-{q}-{lim}-{src}" for q in ("sigma", "omega")
                         for lim in ("low", "high") for src in ("model", "measured")} | {
        "fig16-start-likeness-measured", "fig16-transition-level-measured",
        "fig16-late-likeness-measured"}
    assert all(t.agrees for t in rows.values()), [k for k, t in rows.items() if not t.agrees]
    assert all(t.figure == "Fig. 16" for t in rows.values())
    assert rows["fig16-sigma-low-measured"].reproduced == st.low.mode.sigma
    assert rows["fig16-omega-high-model"].reproduced == st.high.model_pole.imag
    assert rows["fig16-sigma-low-model"].paper_value == -7.7e3
    assert rows["fig16-omega-high-model"].paper_value == 4.0e3
    assert rows["fig16-transition-level-measured"].reproduced == pytest.approx(
        st.transition_level_m * 1e9)
    assert rows["fig16-transition-level-measured"].unit == "nm"


# --------------------------------------------------------------------------------------
# the figure
# --------------------------------------------------------------------------------------

def test_recovery_figure_renders_with_the_envelopes(study, tmp_path):
    """Real matplotlib, written to PNG: 3 responses, 6 envelope lines whose half-width
    decays at the independent dominant pole's rate (1 %), physical labels, legends right
    of the axes (never over the data)."""
    from matplotlib.image import imread

    from sinelab.identify.report.recovery import envelope_traces, recovery_figure

    st, _ = study
    axes, drawn = recovery_figure(st)
    assert drawn == {"measured": 3, "predicted": 6}
    fig = axes[0].figure
    path = tmp_path / "fig16.png"
    fig.savefig(path, dpi=80)
    img = imread(path)
    assert img.shape[0] > 600 and img.shape[1] > 600 and img[..., :3].std() > 0.05
    for ax, role, gain in ((axes[0], "low", 0.0), (axes[1], "high", ALPHA)):
        env = [ln for ln in ax.get_lines() if (ln.get_gid() or "").endswith("|envelope")]
        assert len(env) == 2
        (x, up), (_, down) = ((ln.get_xdata(), ln.get_ydata()) for ln in env)
        half = (np.asarray(up) - np.asarray(down)) / 2
        slope = np.polyfit(np.asarray(x) * 1e-3, np.log(half), 1)[0]
        assert slope == pytest.approx(independent_dominant_pole(gain).real, rel=0.01)
        assert ax.get_ylabel() == "radial error e [nm]"
    assert axes[-1].get_xlabel() == "time after the black dot [ms]"
    fig.draw_without_rendering()
    for ax in axes:
        assert [t.get_text() for t in ax.get_yticklabels() if t.get_text()]
        leg = ax.get_legend()
        assert leg is not None and len(leg.get_texts()) >= 2
        assert leg.get_window_extent().x0 >= ax.get_window_extent().x1
        assert leg.get_window_extent().x1 <= fig.bbox.x1 + 1   # inside the figure
    # the report's overlays: one trace per black-dot record, both branches apart by a NaN
    traces = envelope_traces(st)
    assert set(traces) == {st.low.name, st.high.name, st.nonlinear.name}
    for (label, channel, t, y), in traces.values():
        assert channel == "e" and np.isnan(t).sum() == 1 and np.isnan(y).sum() == 1
    # the nonlinear record's envelope stops at the transition
    t_nl = traces[st.nonlinear.name][0][2]
    assert np.nanmax(t_nl) == pytest.approx(st.transition_s)


def test_study_refuses_mismatched_settings(configs, study):
    _, records = study
    bad = dict(configs, high=configs["nonlinear"])
    with pytest.raises(ConfigError, match="^configs: need alpha = 0"):
        black_dot_study(bad, records)
    with pytest.raises(ConfigError, match="^configs: needs low, high, nonlinear"):
        black_dot_study({k: v for k, v in configs.items() if k != "low"}, records)


def test_poles_of_a_loop_without_nonlinearity_are_refused():
    from sinelab.identify.recovery import closed_loop_poles

    with open_instrument({"kind": "sim:cd-drive"}) as inst:
        with pytest.raises(ConfigError, match="^gain = "):
            closed_loop_poles(inst, float("inf"))
