"""The numpy conversions of instruments/signal_np.py against scipy.signal itself.

The truth is scipy's implementation of the same algorithms; the tolerances are a few
hundred ulps of the coefficients' scale (the root-finding and eigenvalue steps are the
same LAPACK calls, so the results agree to rounding)."""

import numpy as np
import pytest
import scipy.signal as ss
from sinelab.instruments import signal_np as sn



def _stable_tf(order: int, zeros: int, rng) -> tuple[np.ndarray, np.ndarray]:
    """A random continuous system with complex and real poles and zeros."""
    def roots(n):
        out = []
        while len(out) < n:
            if n - len(out) >= 2 and rng.random() < 0.6:
                w = 10 ** rng.uniform(1, 4)
                zeta = rng.uniform(0.01, 0.9)
                r = -zeta * w + 1j * w * np.sqrt(1 - zeta ** 2)
                out += [r, np.conj(r)]
            else:
                out.append(-(10 ** rng.uniform(0, 4)))
        return np.array(out)
    return (rng.uniform(0.5, 2) * np.real(np.poly(roots(zeros))),
            np.real(np.poly(roots(order))))


CASES = [(o, z) for o in range(1, 7) for z in range(o + 1)]


@pytest.mark.parametrize("order,zeros", CASES)
def test_state_space_round_trip_equals_scipy(order, zeros):
    num, den = _stable_tf(order, zeros, np.random.default_rng([1, order, zeros]))
    mine, ref = sn.tf2ss(num, den), ss.tf2ss(num, den)
    for m, r in zip(mine, ref):
        np.testing.assert_allclose(m, r, rtol=1e-13, atol=0)
    a, b, c, d = ref
    nm, dm = sn.ss2tf(a, b, c, d)
    nr, dr = ss.ss2tf(a, b, c, d)
    scale = np.max(np.abs(dr))
    np.testing.assert_allclose(dm, dr, rtol=0, atol=1e-12 * scale)
    np.testing.assert_allclose(nm, nr, rtol=0, atol=1e-12 * scale)


@pytest.mark.parametrize("order,zeros", CASES)
def test_tustin_sections_equal_scipy(order, zeros):
    num, den = _stable_tf(order, zeros, np.random.default_rng([2, order, zeros]))
    fs = 50_000.0
    z, p, k = sn.tf2zpk(num, den)
    zr, pr, kr = ss.tf2zpk(num, den)
    assert k == pytest.approx(kr, rel=1e-14)
    np.testing.assert_allclose(np.sort_complex(z), np.sort_complex(zr), rtol=1e-12)
    np.testing.assert_allclose(np.sort_complex(p), np.sort_complex(pr), rtol=1e-12)
    bz, bp, bk = sn.bilinear_zpk(z, p, k, fs)
    rz, rp, rk = ss.bilinear_zpk(zr, pr, kr, fs)
    assert bk == pytest.approx(rk, rel=1e-12)
    mine, ref = sn.zpk2sos(bz, bp, bk), ss.zpk2sos(rz, rp, rk)
    assert mine.shape == ref.shape
    np.testing.assert_allclose(mine, ref, rtol=1e-9, atol=1e-12 * np.max(np.abs(ref)))


@pytest.mark.parametrize("b,a", [([1.0, 0.5], [1.0, -0.9]), ([0.2, 0.3, 0.1], [1.0, -1.2, 0.5]),
                                 ([1.0, 2.0, 3.0, 4.0, 5.0], [1.0, -0.5, 0.3, -0.1, 0.02]),
                                 ([1.0, 0.0, -1.0], [1.0, -0.3, 0.4]), ([3.0], [2.0, 1.0])])
def test_tf2sos_response_equals_scipy(b, a):
    mine, ref = sn.tf2sos(b, a), ss.tf2sos(b, a)
    np.testing.assert_allclose(mine, ref, rtol=1e-12, atol=1e-14)
    w = np.linspace(0.01, 3.1, 50)
    np.testing.assert_allclose(ss.sosfreqz(mine, w)[1], ss.freqz(b, a, w)[1], rtol=1e-10)


@pytest.mark.parametrize("norm", [1e-6, 1e-3, 0.1, 1.0, 5.0, 40.0])
def test_expm_equals_scipy(norm):
    """Random matrices of 1-norm 1e-6 to 40 (40 is scaled and squared 3 times; a ZOH
    step A T of the drive has norm below 1), and the augmented ZOH matrix of a sixth-
    order block at 50 kHz and at 10x that step. Tolerance for the random matrices: 1e-13
    of the result's size times the dimension and the norm (expm's condition number grows
    with the norm). The block's companion form has entries from 1 to 1e13 (coefficients
    of w^6), so the two implementations agree there to 1e-9 of the largest entry; the
    discretised responses themselves are checked to 1e-9 in test_lti."""
    from scipy.linalg import expm

    # a generator of this case's own: the matrices do not depend on the tests run before
    rng = np.random.default_rng([20261215, int(norm * 1e6)])
    for n in (1, 2, 5, 9):
        m = rng.standard_normal((n, n))
        m *= norm / np.max(np.sum(np.abs(m), axis=0))
        ref = expm(m)
        tol = 1e-13 * n * max(1.0, np.max(np.abs(ref))) * max(1.0, norm)
        np.testing.assert_allclose(sn.expm(m), ref, rtol=0, atol=tol)
    a, b, _, _ = ss.tf2ss(*_stable_tf(6, 2, rng))
    aug = np.zeros((7, 7))
    aug[:6, :6], aug[:6, 6] = a / 50_000.0, b[:, 0] / 50_000.0
    for step in (1.0, 10.0):
        ref = expm(aug * step)
        np.testing.assert_allclose(sn.expm(aug * step), ref, rtol=0,
                                   atol=1e-9 * np.max(np.abs(ref)))


def test_improper_and_empty_are_refused():
    with pytest.raises(ValueError, match="improper"):
        sn.tf2ss([1.0, 2.0, 3.0], [1.0, 1.0])
    with pytest.raises(ValueError, match="denominator"):
        sn.tf2ss([1.0], [0.0])


def test_simulator_modules_do_not_import_scipy_signal():
    """The point of the module: building a simulated drive stays clear of scipy."""
    import subprocess
    import sys

    code = ("import sys\nfrom sinelab.instruments import open_instrument\n"
            "from sinelab.sweep.config import load_config\nfrom sinelab.data import shipped_path\n"
            "c = load_config(shipped_path('examples/cd-nominal-3mN.toml'))\n"
            "open_instrument(c.instrument).close()\n"
            "print(any(m in sys.modules for m in ('scipy.signal', 'scipy.linalg')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
