"""Gain crossover and phase margin read from sampled frequency responses.

Truth: L(s) = K / (s (s + a)), whose crossover and phase margin have closed forms:
|L(j w_c)| = 1 -> w_c^2 = (-a^2 + sqrt(a^4 + 4 K^2)) / 2, PM = 90 - atan(w_c / a) deg.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from sinelab.data.errors import ConfigError
from sinelab.identify.stability import crossover, margins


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


def test_gain_and_modulus_margin_of_a_closed_form_loop():
    """L = K / (s (s + a)(s + b)): the phase is -180 deg at w = sqrt(a b), where
    |L| = K / (sqrt(ab) (a + b) sqrt(ab)) -> GM = (a + b) a b / K."""
    k, a, b = 2e5, 20.0, 200.0
    f = np.geomspace(0.1, 1e4, 4000)
    s = 2j * np.pi * f
    ol = k / (s * (s + a) * (s + b))
    m = margins(f, ol)
    assert m.phase_crossover_hz == pytest.approx(math.sqrt(a * b) / (2 * np.pi), rel=1e-4)
    assert m.gain_margin_db == pytest.approx(20 * math.log10((a + b) * a * b / k), abs=1e-3)
    assert m.modulus_margin == pytest.approx(np.min(np.abs(1 + ol)), rel=1e-12)
    assert m.modulus_margin < 1 and m.phase_margin_u_deg == 0.0


def test_margin_uncertainty_follows_the_response_uncertainty():
    k, a = 1e4, 50.0
    f = np.geomspace(1, 1e4, 400)
    s = 2j * np.pi * f
    ol = k / (s * (s + a))
    u = 0.01 * np.abs(ol)                      # 1 % standard uncertainty
    m = margins(f, ol, u)
    # phase: 0.01/sqrt(2) rad from the phase itself, more from the crossover's shift
    assert m.phase_margin_u_deg > np.degrees(0.01 / math.sqrt(2)) * 0.99
    assert m.phase_margin_u_deg < 2.0


def test_table_one_of_the_paper_and_the_circle_criterion(tmp_path):
    """The model file's reconstruction: PM 34.8 deg (alpha 0) and 22.9 deg (alpha 10),
    crossover 1.40 and 1.39 kHz; PM 33.7, 32.5, 29.0, 11.1 deg for alpha 1, 2, 5, 20;
    min Re G = -0.0345 at 1345 Hz, so alpha < 29."""
    from sinelab.data import shipped_path
    from sinelab.sweep.config import load_config
    from sinelab.sweep.workflows.predictions import margins_table

    cfg = load_config(shipped_path("examples/cd-nominal-3mN.toml"))
    rows, circle = margins_table(cfg, [0, 1, 2, 5, 10, 20])
    pm = [r.phase_margin_deg for r in rows]
    np.testing.assert_allclose(pm, [34.8, 33.7, 32.5, 29.0, 22.9, 11.1], atol=0.1)
    assert rows[0].crossover_hz == pytest.approx(1400, rel=0.005)
    assert rows[4].crossover_hz == pytest.approx(1393, rel=0.005)
    assert rows[0].gain_margin_db == pytest.approx(7.2, abs=0.1)
    assert rows[4].gain_margin_db == pytest.approx(7.0, abs=0.1)
    assert circle.min_re_g == pytest.approx(-0.0345, abs=5e-5)
    assert circle.frequency_hz == pytest.approx(1345, rel=0.01)
    assert circle.alpha_max == pytest.approx(29.0, abs=0.1)
    assert circle.holds_for(10) and not circle.holds_for(30)


def test_margins_and_circle_criterion_from_measured_sweeps(tmp_path):
    """Measured linear limits give the same margins and G as the model, within what the
    measurement grid resolves (60 points, 200 Hz..5 kHz)."""
    from sinelab.data.store import read_sweep
    from sinelab.identify.stability import dataset_margins, measured_circle_criterion
    from sinelab.sweep.config import config_from_table
    from sinelab.sweep.measure import run_config

    def table(name, inst):
        return {"name": name, "instrument": {"kind": "sim:cd-drive", "noise_rms": 1e-10,
                                             "seed": 3, **inst},
                "excitation": {"channel": "i", "amplitude": 3e-3},
                "frequencies": {"start_hz": 200.0, "stop_hz": 5000.0, "points": 60},
                "settling": {"mode": "adaptive"}, "integration": {"periods": 20},
                "responses": {"C": "o/e", "OL": "-o/u", "PS": "e/i"}}

    out = tmp_path / "lin.h5"
    run_config(config_from_table(table("low", {"alpha": 0.0})), out)
    run_config(config_from_table(table("high", {"alpha": 10.0, "delta": 0.0})), out,
               append=True)
    low, high = read_sweep(out, "low"), read_sweep(out, "high")
    m0, m10 = dataset_margins(low), dataset_margins(high)
    assert m0.phase_margin_deg == pytest.approx(34.8, abs=0.3)
    assert m10.phase_margin_deg == pytest.approx(22.9, abs=0.3)
    assert 0 < m0.phase_margin_u_deg < 0.1          # with 0.1 nm sensor noise
    assert m0.gain_margin_db == pytest.approx(7.1, abs=0.2)
    cc = measured_circle_criterion(low, high, 10.0)
    assert cc.min_re_g == pytest.approx(-0.0345, rel=0.02)
    assert cc.alpha_max == pytest.approx(29.0, rel=0.02)


def test_sweep_margins_prints_table_one():
    from click.testing import CliRunner

    from sinelab.data import shipped_path
    from sinelab.sweep.cli.app import main

    runner = CliRunner()
    cfg = str(shipped_path("examples/cd-nominal-3mN.toml"))
    res = runner.invoke(main, ["margins", cfg, "--alpha", "0,10"])
    assert res.exit_code == 0, res.output
    lines = res.stdout.splitlines()
    row0 = [ln for ln in lines if ln.split() and ln.split()[0] == "0"][0].split()
    row10 = [ln for ln in lines if ln.split() and ln.split()[0] == "10"][0].split()
    assert float(row0[2]) == pytest.approx(34.82, abs=0.01)
    assert float(row10[2]) == pytest.approx(22.91, abs=0.01)
    assert "min Re G = -0.0345" in res.stdout and "alpha < 29.0" in res.stdout
    bad = runner.invoke(main, ["margins", cfg, "--alpha", "0,x"])
    assert bad.exit_code == 2 and bad.stderr.startswith("error: --alpha")
    bad = runner.invoke(main, ["margins", cfg, "--response", "L"])
    assert bad.exit_code == 2 and "--response 'L'" in bad.stderr
