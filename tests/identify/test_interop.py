"""sinelab responses to python-control FRDs and back; python-control's margins as a peer.

Truths: the response of a known transfer function, evaluated here with numpy; the
closed-form margins of

* ``L = K / (s (s + a))``: ``|L(j w_c)| = 1`` at ``w_c^2 = (-a^2 + sqrt(a^4 + 4 K^2)) / 2``,
  ``PM = 90 - atan(w_c / a)`` deg; the phase never reaches -180 deg, so ``GM = inf``;
* ``L = K / (s (s + a) (s + b))``: real and negative at ``w_180 = sqrt(a b)``, where
  ``L = -K / ((a + b) a b)``, so ``GM = (a + b) a b / K``;

and, for a measured loop (the simulated CD drive's open loop ``OL = -o/u``), sinelab's own
margins (:func:`sinelab.identify.stability.dataset_margins`) as the peer of python-control's
``stability_margins`` on the FRD, within the error of sinelab's linear interpolation.
"""

from __future__ import annotations

import math
import sys

import numpy as np
import pytest

from sinelab.data.errors import ConfigError, SinelabError
from sinelab.data.frf import FRFDataset, ResponseData
from sinelab.identify.interop import MissingDependencyError, from_frd, to_frd
from sinelab.identify.stability import crossover, dataset_margins

@pytest.fixture
def control():
    import control

    return control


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
    for call, what in ((lambda: to_frd(ds), "to_frd"), (lambda: from_frd(object()), "from_frd")):
        with pytest.raises(MissingDependencyError,
                           match=rf'^{what} needs control, which is not installed: pip install '
                                 r'-e "\.\[control\]" \(or pip install control\)$') as e:
            call()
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


# --------------------------------------------------------------------------------------
# the uncertainty, beside the FRD
# --------------------------------------------------------------------------------------

def test_uncertainty_travels_beside_the_frd(control):
    f = np.array([30.0, 10.0, 20.0, 40.0])
    h = np.array([3.0, 1.0, np.nan, 4.0]) + 1j
    u = np.array([0.3, 0.1, 0.2, 0.4])
    ds = dataset(f, {"H": ("y/x", h)})
    ds.responses["H"] = ResponseData("H", "y/x", "V/V", h, u)
    frd, u_frd = to_frd(ds, dropna=True, with_uncertainty=True)
    # in the FRD's order (increasing frequency), the non-finite point left out of both
    np.testing.assert_array_equal(frd.omega, 2 * np.pi * np.array([10.0, 30.0, 40.0]))
    np.testing.assert_array_equal(u_frd, [0.1, 0.3, 0.4])
    assert isinstance(to_frd(ds, dropna=True), control.FrequencyResponseData)  # default: FRD only
    f2, r = from_frd(frd, uncertainty=u_frd, unit="V/V")
    np.testing.assert_allclose(f2, [10.0, 30.0, 40.0], rtol=1e-15)   # 2 pi f / 2 pi
    np.testing.assert_array_equal(r.uncertainty, u_frd)
    np.testing.assert_array_equal(r.value, [1 + 1j, 3 + 1j, 4 + 1j])
    with pytest.raises(ConfigError, match=r"shape \(2,\) must be the FRD's \(3,\)"):
        from_frd(frd, uncertainty=[0.1, 0.2])
    with pytest.raises(ConfigError, match="must be >= 0"):
        from_frd(frd, uncertainty=[0.1, -0.2, 0.3])


# --------------------------------------------------------------------------------------
# a measured loop: round trip, and python-control's margins against sinelab's
# --------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def measured_loop(tmp_path_factory):
    """The simulated CD drive's low-gain linear limit (80 points, 10 Hz to 5 kHz, its
    open loop OL = -o/u measured in closed loop), read back sorted."""
    from sinelab.data import shipped_path
    from sinelab.data.store import read_sweep
    from sinelab.sweep.config import load_config
    from sinelab.sweep.measure import run_config

    out = tmp_path_factory.mktemp("loop") / "cd-linear-low.h5"
    run_config(load_config(shipped_path("examples/cd-linear-low.toml")), out)
    return read_sweep(out).by_frequency()


def test_measured_loop_round_trip(control, measured_loop):
    ds = measured_loop
    ol = ds.response("OL")
    frd, u = to_frd(ds, "OL", with_uncertainty=True)
    f, back = from_frd(frd, uncertainty=u, unit=ol.unit)
    np.testing.assert_allclose(f, ds.frequency_hz, rtol=1e-12, atol=0)
    np.testing.assert_allclose(back.value, ol.value, rtol=1e-12, atol=0)
    np.testing.assert_allclose(back.uncertainty, ol.uncertainty, rtol=1e-12, atol=0)
    assert (back.name, back.expression, back.unit) == ("OL", "o/u", ol.unit)  # sign in data
    # python-control evaluates the FRD at its own points: the measured values
    np.testing.assert_allclose(frd.eval(frd.omega), ol.value, rtol=1e-12, atol=0)


def _interp_bound(x, y, i):
    """The error bound of linear interpolation of ``y(x)`` inside ``[x_i, x_i+1]``,
    ``h^2 / 8 max|y''|``, with ``y''`` estimated from the points i-1 .. i+2, and the
    smallest ``|y'|`` at the interval's ends."""
    d1 = np.gradient(y, x)
    d2 = np.gradient(d1, x)
    h = x[i + 1] - x[i]
    return h * h / 8 * np.max(np.abs(d2[i - 1:i + 3])), np.min(np.abs(d1[i:i + 2])), \
        np.max(np.abs(d1[i:i + 2]))


def test_python_control_margins_of_a_measured_loop(control, measured_loop):
    """python-control's ``stability_margins`` on the FRD against sinelab's
    ``dataset_margins`` on the same 80 points.

    They read between the points differently: sinelab linearly in ``ln f`` (magnitude in
    dB and unwrapped phase for the gain crossover, ``Im L`` for the phase crossover),
    python-control by a smoothing cubic spline of Re and Im over omega (``FRD(...,
    smooth=True)``) and a root search on it. Near both crossings the loop is smooth, so
    the spline's error (fourth order in the step) is far below the linear one, and the
    two differ by about sinelab's interpolation error: at most ``h^2/8 |y''|`` in ``y``
    (``h`` = 0.079, the log step of 80 points over 10-5000 Hz; ``y''`` from the measured
    points), which moves a crossing by that over ``|y'|`` in ``ln f``. The tolerance is
    that bound, 1.5 times (the second derivative is itself estimated from the points);
    measured, the crossings and margins differ by 0.45 to 0.6 of it (0.026 deg of phase
    margin, 0.011 dB of gain margin; the modulus margin's worst case, a point half a step
    from the minimum, is not met: 0.03 of it). The noise (the simulator's
    loop is noise-free: relative uncertainty 1e-14) does not count. An error of units
    (rad/s for Hz, 2 pi) or of sign would be off by orders of magnitude more.
    """
    ds = measured_loop
    m = dataset_margins(ds, "OL")
    gm, pm, sm, wpc, wgc, wms = control.stability_margins(to_frd(ds, "OL"))
    f = ds.frequency_hz
    x = np.log(f)
    ol = ds.response("OL").value
    mag_db = 20 * np.log10(np.abs(ol))
    phase_deg = np.degrees(np.unwrap(np.angle(ol)))
    slack = 1.5

    # gain crossover and phase margin
    i = int(np.searchsorted(f, m.crossover_hz)) - 1
    e_db, slope_db, _ = _interp_bound(x, mag_db, i)
    e_x = e_db / slope_db                                    # crossing, in ln f
    e_ph, _, slope_ph = _interp_bound(x, phase_deg, i)
    assert abs(math.log(m.crossover_hz / (wgc / (2 * np.pi)))) <= slack * e_x
    assert abs(m.phase_margin_deg - pm) <= slack * (e_ph + slope_ph * e_x)
    assert 30.0 < pm < 40.0          # the drive's low-gain limit: 35 deg near 1.4 kHz

    # phase crossover (the one python-control picks, closest to 0 dB) and gain margin
    k = int(np.searchsorted(f, m.phase_crossover_hz)) - 1
    e_im, slope_im, _ = _interp_bound(x, ol.imag, k)
    e_xp = e_im / slope_im
    e_db_k, _, slope_db_k = _interp_bound(x, mag_db, k)
    assert abs(math.log(m.phase_crossover_hz / (wpc / (2 * np.pi)))) <= slack * e_xp
    assert abs(m.gain_margin_db - 20 * math.log10(gm)) <= slack * (e_db_k + slope_db_k * e_xp)

    # modulus margin: sinelab's is the smallest |1 + L| at a measured point, so never
    # below python-control's minimum between points, and above it by at most the
    # parabola's rise over half a step, |1 + L|'' (h/2)^2 / 2
    d = np.abs(1 + ol)
    j = int(np.argmin(d))
    e_sm, _, _ = _interp_bound(x, d, j)
    assert 0.0 <= m.modulus_margin - sm <= slack * e_sm
    assert abs(math.log(m.modulus_frequency_hz / (wms / (2 * np.pi)))) <= (x[j + 1] - x[j - 1]) / 2
