"""Gain crossover and phase margin read from sampled frequency responses.

Truth: L(s) = K / (s (s + a)), whose crossover and phase margin have closed forms:
|L(j w_c)| = 1 -> w_c^2 = (-a^2 + sqrt(a^4 + 4 K^2)) / 2, PM = 90 - atan(w_c / a) deg.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from sinelab.data.errors import ConfigError
from sinelab.identify.stability import crossover


@pytest.mark.parametrize("k, a", [(1e4, 50.0), (4e6, 300.0)])
def test_crossover_and_phase_margin_of_a_closed_form_loop(k, a):
    wc = math.sqrt((-a * a + math.sqrt(a ** 4 + 4 * k * k)) / 2)
    pm = 90.0 - math.degrees(math.atan(wc / a))
    f = np.geomspace(1, 1e5, 2000)
    s = 2j * np.pi * f
    xo = crossover(f, k / (s * (s + a)))
    assert xo.frequency_hz == pytest.approx(wc / (2 * np.pi), rel=1e-4)
    assert xo.phase_margin_deg == pytest.approx(pm, abs=0.01)
    # a coarse grid still interpolates well
    fc = np.geomspace(1, 1e5, 60)
    sc = 2j * np.pi * fc
    coarse = crossover(fc, k / (sc * (sc + a)))
    assert coarse.frequency_hz == pytest.approx(wc / (2 * np.pi), rel=0.02)
    assert coarse.phase_margin_deg == pytest.approx(pm, abs=1.0)


def test_no_crossover_in_range_is_an_error():
    f = np.geomspace(1, 10, 20)
    with pytest.raises(ConfigError, match="does not fall through 0 dB"):
        crossover(f, 10.0 / (1 + 1j * f / 1e4))
