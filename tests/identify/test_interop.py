"""sinelab responses to python-control FRDs and back; python-control's margins as a peer.

Truths: the response of a known transfer function, evaluated here with numpy; the
closed-form margins of

* ``L = K / (s (s + a))``: ``|L(j w_c)| = 1`` at ``w_c^2 = (-a^2 + sqrt(a^4 + 4 K^2)) / 2``,
  ``PM = 90 - atan(w_c / a)`` deg; the phase never reaches -180 deg, so ``GM = inf``;
* ``L = K / (s (s + a) (s + b))``: real and negative at ``w_180 = sqrt(a b)``, where
  ``L = -K / ((a + b) a b)``, so ``GM = (a + b) a b / K``.
"""

from __future__ import annotations

import math
import sys

import numpy as np
import pytest

from sinelab.data.errors import ConfigError, SinelabError
from sinelab.data.frf import FRFDataset, ResponseData
from sinelab.identify.interop import MissingDependencyError, from_frd, to_frd
from sinelab.identify.stability import crossover

@pytest.fixture
def control():
    return pytest.importorskip("control")


def dataset(frequency_hz, responses: dict[str, tuple[str, np.ndarray]], name="sweep"):
    f = np.asarray(frequency_hz, dtype=float)
    return FRFDataset(
        name=name, status="complete", frequency_hz=f, amplitude=np.ones(f.size),
        harmonics=np.array([1]), channels={},
        responses={k: ResponseData(name=k, expression=e, unit="V/V", value=np.asarray(v),
                                   uncertainty=np.zeros(f.size))
                   for k, (e, v) in responses.items()},
        diagnostics={}, metadata={})


def resonance(f_hz, fn_hz=100.0, zeta=0.05):
    wn = 2 * np.pi * fn_hz
    s = 2j * np.pi * np.asarray(f_hz)
    return wn * wn / (s * s + 2 * zeta * wn * s + wn * wn), ([wn * wn], [1, 2 * zeta * wn, wn * wn])


def test_round_trip_of_a_known_transfer_function(control):
    f = np.geomspace(1.0, 1e4, 200)
    h, (num, den) = resonance(f)
    ds = dataset(f, {"H": ("y/x", h)})
    frd = to_frd(ds)
    omega = 2 * np.pi * f
    np.testing.assert_allclose(frd.omega, omega, rtol=1e-15)
    np.testing.assert_allclose(frd.eval(omega), h, rtol=1e-15)
    np.testing.assert_allclose(frd(1j * omega), h, rtol=1e-15)
    assert frd.name == "H"
    assert list(frd.input_labels) == ["x"] and list(frd.output_labels) == ["y"]
    # python-control's own evaluation of the transfer function on the same grid
    peer = control.FrequencyResponseData(control.tf(num, den), omega)
    np.testing.assert_allclose(frd.frdata, peer.frdata, rtol=1e-12)
    # and back
    f2, r = from_frd(frd)
    np.testing.assert_allclose(f2, f, rtol=1e-15)
    np.testing.assert_array_equal(r.value, h)
    assert (r.name, r.expression, r.unit) == ("H", "y/x", "1")
    assert np.isnan(r.uncertainty).all()
    assert from_frd(frd, name="G", unit="V/V")[1].name == "G"


def test_order_labels_and_selection(control):
    f = np.array([30.0, 10.0, 20.0])
    h = np.array([3.0, 1.0, 2.0]) + 0j
    ds = dataset(f, {"OL": ("-o/u", h), "H": ("y/x", 2 * h)})
    frd = to_frd(ds, "OL", name="drive")
    np.testing.assert_array_equal(frd.omega, 2 * np.pi * np.array([10.0, 20.0, 30.0]))
    np.testing.assert_array_equal(frd.frdata[0, 0], [1.0, 2.0, 3.0])  # sign stays in data
    assert frd.name == "drive"
    assert list(frd.input_labels) == ["u"] and list(frd.output_labels) == ["o"]
    with pytest.raises(ConfigError, match="has 2 responses"):
        to_frd(ds)
    with pytest.raises(ConfigError, match="response 'X' is not in sweep"):
        to_frd(ds, "X")


def test_unusable_points_are_errors_unless_dropped(control):
    f = np.array([1.0, 2.0, 3.0])
    ds = dataset(f, {"H": ("y/x", np.array([1.0, np.nan, 3.0]) + 0j)})
    with pytest.raises(ConfigError, match="1 of 3 points are not finite"):
        to_frd(ds)
    np.testing.assert_array_equal(to_frd(ds, dropna=True).omega, 2 * np.pi * np.array([1.0, 3.0]))
    dup = dataset([5.0, 5.0], {"H": ("y/x", np.ones(2, complex))})
    with pytest.raises(ConfigError, match="occurs more than once"):
        to_frd(dup)


def test_from_frd_refuses_mimo_and_non_frd(control):
    mimo = control.FrequencyResponseData(np.ones((2, 1, 3), complex), [1.0, 2.0, 3.0])
    with pytest.raises(ConfigError, match="must be SISO"):
        from_frd(mimo)
    with pytest.raises(ConfigError, match="must be a control.FrequencyResponseData"):
        from_frd(np.ones(3))


def test_missing_python_control_is_a_one_line_sinelab_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "control", None)  # `import control` raises ImportError
    ds = dataset([1.0, 2.0], {"H": ("y/x", np.ones(2, complex))})
    with pytest.raises(MissingDependencyError,
                       match=r"^python-control is not installed: pip install control$") as e:
        to_frd(ds)
    assert isinstance(e.value, SinelabError) and isinstance(e.value, ImportError)


@pytest.mark.parametrize("k, a", [(4.0, 1.0), (1e4, 50.0)])
def test_python_control_phase_margin_of_a_measured_loop(control, k, a):
    wc = math.sqrt((-a * a + math.sqrt(a ** 4 + 4 * k * k)) / 2)
    pm = 90.0 - math.degrees(math.atan(wc / a))
    f = np.geomspace(wc / 2 / np.pi / 100, wc / 2 / np.pi * 100, 1000)
    s = 2j * np.pi * f
    ds = dataset(f, {"OL": ("-o/u", k / (s * (s + a)))})
    gm, pm_peer, wg, wp = control.margin(to_frd(ds))
    assert gm == math.inf
    assert pm_peer == pytest.approx(pm, abs=1e-4)
    assert wp == pytest.approx(wc, rel=1e-6)
    # sinelab's own reading of the same data agrees too
    xo = crossover(ds.frequency_hz, ds.response("OL").value)
    assert xo.phase_margin_deg == pytest.approx(pm, abs=0.01)


def test_python_control_gain_margin_of_a_measured_loop(control):
    k, a, b = 5.0, 1.0, 4.0
    f = np.geomspace(1e-3, 10.0, 1000)
    s = 2j * np.pi * f
    ds = dataset(f, {"OL": ("-o/u", k / (s * (s + a) * (s + b)))})
    gm, pm, wg, wp = control.margin(to_frd(ds))
    assert gm == pytest.approx((a + b) * a * b / k, rel=1e-6)
    assert wg == pytest.approx(math.sqrt(a * b), rel=1e-6)
    # python-control on the transfer function itself (its polynomial method) agrees
    gm_tf, pm_tf, _, _ = control.margin(control.tf([k], [1, a + b, a * b, 0]))
    assert pm == pytest.approx(pm_tf, abs=1e-4)
