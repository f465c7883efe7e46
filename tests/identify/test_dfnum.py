"""Numerical describing functions against closed forms, laws, and python-control.

Truths:

* dead zone ``alpha, delta``: ``N = (alpha/pi) (u - sin u)``, ``u = 2 acos(delta/a)``, the
  closed form of models.DeadZone rewritten without its cancellation near ``a = delta``
  (``1 - (2/pi)(asin r + r sqrt(1 - r^2))`` loses ``eps / N`` there: 1e-7 at
  ``a = delta (1 + 1e-6)``); ``u`` from ``atan2(sqrt((a-d)(a+d)), d)`` and ``u - sin u`` by
  its series for small ``u``. Far from ``delta`` it equals models.DeadZone's form.
* saturation ``alpha, limit``: models.Saturation's closed form (no cancellation).
* ideal relay ``M sign x``: ``4 M / (pi a)``; relay with hysteresis ``h``:
  ``(4M/(pi a)) (sqrt(1 - (h/a)^2) - j h/a)`` (models.Relay and python-control's
  relay_hysteresis_nonlinearity, written independently).
* ``x^3``: ``3 a^2 / 4``; ``x^5``: ``5 a^4 / 8`` (``sin^4``, ``sin^6`` averages).
* python-control's friction_backlash_nonlinearity closed form (a hysteretic element).
"""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sinelab.data.errors import ConfigError, SinelabError
from sinelab.identify.df.numerical import DescribingFunctionError, NumericDF, describing_function
from sinelab.instruments.models import DeadZone, Relay, Saturation

RTOL = 1e-9


def deadzone_truth(alpha, delta, a):
    """Cancellation-free dead-zone describing function (see the module docstring)."""
    a = np.asarray(a, dtype=float)
    above = a > delta
    am = np.where(above, a, 2 * delta)
    u = 2.0 * np.arctan2(np.sqrt((am - delta) * (am + delta)), delta)
    series = sum((-1) ** (k + 1) * u ** (2 * k + 1) / math.factorial(2 * k + 1)
                 for k in range(1, 16))
    u_sin = np.where(u < 0.5, series, u - np.sin(u))
    return np.where(above, alpha / np.pi * u_sin, 0.0)


def assert_rel(got, want, rtol=RTOL, atol=1e-12):
    got = np.asarray(got)
    want = np.asarray(want)
    err = np.abs(got - want)
    ok = (err <= rtol * np.abs(want)) | ((np.abs(want) < atol) & (err <= atol))
    assert ok.all(), (got[~ok], want[~ok], (err / np.abs(want))[~ok])


def deadzone_lambda(alpha, delta):
    return lambda x: alpha * np.sign(x) * np.maximum(np.abs(x) - delta, 0.0)


@pytest.mark.parametrize("alpha, delta", [(1.0, 1.0), (10.0, 2e-8), (0.3, 5.0)])
def test_dead_zone_against_closed_form(alpha, delta):
    a = delta * np.array([0.2, 0.999999, 1.0, 1 + 1e-6, 1 + 1e-3, 1.01, 1.3, 2.0, 7.5,
                          40.0, 1e3, 1e5])
    n = describing_function(deadzone_lambda(alpha, delta), a)
    assert_rel(n, deadzone_truth(alpha, delta, a), atol=1e-12 * alpha)
    assert np.all(n.imag == 0.0)
    assert np.all(n[a <= delta] == 0.0)  # phi is exactly 0 at every sample
    # and models.DeadZone's own closed form where it is well conditioned
    well = a >= 1.01 * delta
    assert_rel(n[well], DeadZone(alpha, delta).describing_function(a[well]))


@pytest.mark.parametrize("alpha, limit", [(1.0, 1.0), (3.0, 1.5), (1e3, 1e-4)])
def test_saturation_against_closed_form(alpha, limit):
    xs = limit / alpha
    a = xs * np.array([1e-3, 0.5, 1.0, 1 + 1e-6, 1 + 1e-3, 1.5, 3.0, 20.0, 1e4, 1e7])
    sat = Saturation(alpha, limit)
    n = describing_function(lambda x: np.clip(alpha * x, -limit, limit), a)
    assert_rel(n, sat.describing_function(a))
    # the object path, forced numeric, and the odd quarter period
    assert_rel(describing_function(sat, a, numeric=True, odd=True), sat.describing_function(a))


@pytest.mark.parametrize("m", [1.0, 0.25, 40.0])
def test_ideal_relay(m):
    a = np.geomspace(1e-3, 1e3, 13)
    truth = 4 * m / (np.pi * a)
    assert_rel(describing_function(lambda x: m * np.sign(x), a), truth)
    assert_rel(describing_function(Relay(m), a, numeric=True), truth)  # sample loop


def test_smooth_functions_with_known_describing_functions():
    a = np.geomspace(0.01, 100, 9)
    assert_rel(describing_function(lambda x: x ** 3, a), 0.75 * a ** 2, rtol=1e-13)
    assert_rel(describing_function(lambda x: x ** 5, a), 0.625 * a ** 4, rtol=1e-13)
    # an even function has no fundamental
    assert np.all(np.abs(describing_function(lambda x: x ** 2, a)) <= 1e-14 * a ** 2)


def test_relay_with_hysteresis_through_its_sample_loop():
    rl = Relay(2.0, 0.3)
    a = np.array([0.2, 0.3000001, 0.31, 0.5, 1.0, 3.0, 100.0])
    res = describing_function(rl, a, numeric=True, full_output=True)
    assert res.method == "hysteretic"
    assert_rel(res.value, rl.describing_function(a))
    assert np.all(res.value[a > 0.3].imag < 0)  # the output lags
    # the same element as a plain callable of the input samples
    n = describing_function(lambda x: rl.phi(x, state=-1.0), a, hysteretic=True)
    assert_rel(n, rl.describing_function(a))
    # its thresholds as breakpoints: converges in a few passes
    fast = describing_function(rl, a, numeric=True, breakpoints=[-0.3, 0.3], full_output=True)
    assert_rel(fast.value, rl.describing_function(a))
    assert fast.evaluations < res.evaluations / 5


def test_options_agree_and_save_work():
    phi = deadzone_lambda(2.0, 0.5)
    a = np.linspace(0.51, 5.0, 40)
    truth = deadzone_truth(2.0, 0.5, a)
    plain = describing_function(phi, a, learn=False, full_output=True)
    learned = describing_function(phi, a, full_output=True)
    odd = describing_function(phi, a, odd=True, full_output=True)
    bp = describing_function(phi, a, breakpoints=[-0.5, 0.5], full_output=True)
    for r in (plain, learned, odd, bp):
        assert_rel(r.value, truth)
        assert np.all(r.error <= 1e-10 * np.abs(r.value))  # within its own tolerance
    assert learned.evaluations < plain.evaluations / 2
    assert odd.evaluations < learned.evaluations
    assert bp.evaluations < 150 * a.size


def test_nonlinearity_objects_use_their_closed_form():
    dz = DeadZone(10.0, 2e-8)
    a = np.array([1e-8, 3e-8, 1e-6])
    res = describing_function(dz, a, full_output=True)
    assert isinstance(res, NumericDF) and res.method == "closed-form"
    assert res.evaluations == 0
    np.testing.assert_array_equal(res.value, dz.describing_function(a))
    assert_rel(describing_function(dz, a, numeric=True), res.value)


def test_non_vectorised_function_falls_back():
    calls = []

    def relay(x):  # scalar only: `if` on an array raises
        calls.append(x)
        return 1.5 if x > 0 else (-1.5 if x < 0 else 0.0)

    a = np.array([0.5, 2.0])
    assert_rel(describing_function(relay, a), 6.0 / (np.pi * a))
    assert all(np.ndim(x) == 0 for x in calls[1:])


def test_shapes():
    phi = deadzone_lambda(1.0, 0.5)
    assert describing_function(phi, 2.0).shape == ()
    assert describing_function(phi, np.full((2, 3), 2.0)).shape == (2, 3)
    assert describing_function(phi, []).shape == (0,)


@pytest.mark.parametrize("amps, where", [([1.0, 0.0], "amplitudes[1] = 0.0"),
                                         (-1.0, "amplitudes = -1.0"),
                                         ([[1.0, np.nan]], "amplitudes[0, 1] = nan")])
def test_amplitudes_must_be_positive(amps, where):
    with pytest.raises(ConfigError, match=rf"^{re.escape(where)}: every amplitude must be"):
        describing_function(np.tanh, amps)


def test_bad_input_is_a_config_error():
    with pytest.raises(ConfigError, match="rtol"):
        describing_function(np.tanh, [1.0], rtol=-1.0)
    with pytest.raises(ConfigError, match="phi returned nan"):
        describing_function(lambda x: np.where(x > 0.5, np.nan, x), [1.0])
    with pytest.raises(ConfigError, match="must be a callable"):
        describing_function(3.0, [1.0])


def test_too_many_jumps_is_reported():
    with pytest.raises(DescribingFunctionError, match="max_intervals = 50") as e:
        describing_function(lambda x: np.floor(1000 * x), [1.0], max_intervals=50)
    assert isinstance(e.value, SinelabError) and isinstance(e.value, ArithmeticError)


# -- laws ------------------------------------------------------------------------------


@settings(max_examples=25, deadline=None)
@given(k=st.floats(-1e3, 1e3).filter(lambda v: abs(v) > 1e-3),
       alpha=st.floats(0.01, 100), delta=st.floats(1e-3, 10),
       ratio=st.floats(1.0001, 1e3))
def test_scaling_law(k, alpha, delta, ratio):
    phi = deadzone_lambda(alpha, delta)
    a = np.array([delta * ratio, delta * math.sqrt(ratio)])
    assert_rel(describing_function(lambda x: k * phi(x), a), k * describing_function(phi, a))


@settings(max_examples=25, deadline=None)
@given(gain=st.floats(-1e6, 1e6).filter(lambda g: g == 0 or abs(g) > 1e-6),
       a=st.floats(1e-6, 1e6))
def test_linear_gain_is_its_own_describing_function(gain, a):
    n = describing_function(lambda x: gain * x, [a])
    assert abs(n[0] - gain) <= 1e-14 * abs(gain)


# -- python-control as a peer -----------------------------------------------------------


def test_python_control_numeric_describing_function_agrees_to_its_accuracy():
    import control
    a = np.linspace(0.8, 6.0, 12)
    for phi, truth in [(deadzone_lambda(2.0, 0.5), deadzone_truth(2.0, 0.5, a)),
                       (lambda x: np.clip(x, -1.0, 1.0),
                        Saturation(1.0, 1.0).describing_function(a).real)]:
        peer = control.describing_function(phi, a)   # 100-point rectangle rule
        ours = describing_function(phi, a)
        assert_rel(ours, truth)
        np.testing.assert_allclose(peer, ours, rtol=2e-3)
        # ours is the accurate one
        assert np.max(np.abs(ours - truth)) < 1e-6 * np.max(np.abs(peer - truth))
    # an ideal relay M sign(x): python-control's samples at theta = 0 and pi see
    # sign(0) = 0 and sign(a sin(pi)) = sign(1.2e-16 a) = +1, an asymmetry that gives it a
    # spurious imaginary part (2 pi / 100) M / (pi a) = 0.02 M / a (a 0.9 deg phase error)
    m = 3.0
    peer = control.describing_function(lambda x: m * np.sign(x), a)
    ours = describing_function(lambda x: m * np.sign(x), a)
    assert_rel(ours, 4 * m / (np.pi * a))
    np.testing.assert_allclose(peer.real, ours.real, rtol=2e-3)
    np.testing.assert_allclose(np.abs(peer.imag), 0.02 * m / a, rtol=1e-9)


def test_python_control_closed_forms():
    import control
    a = np.array([0.31, 0.5, 1.0, 4.0, 50.0])
    sat = control.saturation_nonlinearity(1.5)
    assert_rel(describing_function(sat, a), [sat.describing_function(v) for v in a])
    # hysteretic elements with memory, called one sample at a time (fallback)
    rh = control.relay_hysteresis_nonlinearity(2.0, 0.3)
    assert_rel(describing_function(rh, a, hysteretic=True),
               [rh.describing_function(v) for v in a])
    bl = control.friction_backlash_nonlinearity(0.5)
    assert_rel(describing_function(bl, a, hysteretic=True),
               [bl.describing_function(v) for v in a])
