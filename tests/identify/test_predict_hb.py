"""``sweep predict --method hb`` as a user runs it, and DF and HB side by side in reports.

Truth: the simulator's measured steady state (a real sweep of sim:cd-drive, long fixed
settling, noise-free) at 20-100 Hz, where the nonlinearity's input carries 10-20 %
harmonics; the closed-form DF is degrees off there (identify/predict.py).
"""

from __future__ import annotations

import numpy as np
import pytest
from click.testing import CliRunner

from sinelab.data.store import read_sweep
from sinelab.sweep.cli.app import main

CONFIG = """
name = "drive"
[instrument]
kind = "sim:cd-drive"
alpha = 10.0
delta = 2e-8
[excitation]
channel = "i"
amplitude = 0.003
[frequencies]
start_hz = 20.0
stop_hz = 100.0
points = 6
[settling]
mode = "fixed"
periods = 100
[integration]
periods = 40
harmonics = 4
[responses]
C = "o/e"
PS = "e/i"
"""


def _run(args):
    return CliRunner().invoke(main, [str(a) for a in args])


@pytest.fixture(scope="module")
def measured(tmp_path_factory):
    d = tmp_path_factory.mktemp("hbcli")
    cfg = d / "drive.toml"
    cfg.write_text(CONFIG)
    out = d / "drive.h5"
    res = _run(["run", cfg, "-o", out, "-q"])
    assert res.exit_code == 0, res.output
    for extra in (["--suffix", "-pred"], ["--suffix", "-hb", "--method", "hb", "--harmonics", "25"]):
        res = _run(["predict", cfg, "-o", out, "--append", *extra])
        assert res.exit_code == 0, res.output
    return cfg, out


def _worst(meas, pred, name):
    hm, hp = meas.response(name).value, pred.response(name).value
    return (np.max(np.abs(20 * np.log10(np.abs(hm / hp)))),
            np.max(np.abs(np.degrees(np.angle(hm / hp)))))


def test_hb_prediction_agrees_with_the_simulator_where_the_df_does_not(measured):
    _, out = measured
    m = read_sweep(out, "drive")
    hb, df = read_sweep(out, "drive-hb"), read_sweep(out, "drive-pred")
    assert hb.metadata["method"] == "harmonic balance" and int(hb.metadata["harmonics"]) == 25
    for name in ("C", "PS"):
        db, deg = _worst(m, hb, name)
        assert db < 0.01 and deg < 0.1, (name, db, deg)
        db_df, deg_df = _worst(m, df, name)
        assert deg_df > 3.0, (name, deg_df)   # the DF's phase error this HB closes
    # the higher harmonics of the nonlinearity's input, against the measured ones, within
    # 1e-3 of the fundamental's size
    zm, zh = m.channels["phi_in"].phasor, hb.channels["phi_in"].phasor
    rel = np.abs(zm[:, 1:] - zh[:, 1:]) / np.abs(zm[:, :1])
    assert np.nanmax(rel) < 1e-3
    assert np.nanmax(np.abs(zm[:, 1:]) / np.abs(zm[:, :1])) > 0.05   # there are harmonics


def test_report_shows_df_and_hb_side_by_side(measured, tmp_path):
    _, out = measured
    html = tmp_path / "r.html"
    res = _run(["report", out, "-o", html])
    assert res.exit_code == 0, res.output
    text = html.read_text()
    for r in ("C", "PS"):
        assert f'id="predicted|drive|{r}"' in text and f'id="hb|drive|{r}"' in text
    assert text.count('data-hb="1"') == 2
    assert "drive (hb)" in text


@pytest.mark.parametrize("args,needle", [
    (["--method", "hb"], "--harmonics"),
    (["--harmonics", "5"], "--method hb"),
    (["--method", "hb", "--harmonics", "0"], "--harmonics 0"),
])
def test_bad_predict_options_are_one_line_exit_2(measured, tmp_path, args, needle):
    cfg, _ = measured
    out = tmp_path / "p.h5"
    res = _run(["predict", cfg, "-o", out, *args])
    assert res.exit_code == 2, res.output
    assert res.output.strip().splitlines()[-1].startswith("error: ") and needle in res.output
    assert not out.exists()
