"""``sweep fit`` as a user runs it, and the fit in reports.

Truths: the simulated drive's true parameters (m, c, k, alpha, delta of the shipped set),
the exact plant formula P(s) = omega_a / ((m s^2 + c s + k)(s + omega_a)) through its ZOH
discretisation, the resonance's true natural frequency and damping, and the CLI contract
(one line ``error: ...``, exit status 2, no output file).
"""

from __future__ import annotations

import math
import textwrap
import tomllib

import numpy as np
import pytest
from click.testing import CliRunner

from sinelab.data.store import read_sweep
from sinelab.instruments.cddrive import load_parameters
from sinelab.sweep.cli.app import main
from sinelab.sweep.config import load_config
from sinelab.sweep.measure import run_config

TRUE = {k: e["value"] for k, e in load_parameters().items()}

DRIVE = """
name = "{name}"
[instrument]
kind = "sim:cd-drive"
alpha = 10.0
delta = 2e-8
noise_rms = 1e-10
seed = {seed}
[excitation]
channel = "i"
amplitude = {amp}
[frequencies]
start_hz = 10.0
stop_hz = 5000.0
points = 30
[settling]
mode = "adaptive"
periods = 10
tolerance = 1e-4
max_s = 1.0
[integration]
periods = 10
harmonics = 8
[responses]
C = "o/e"
OL = "-o/u"
PS = "e/i"
S = "u/i"
"""


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    """Sweeps of the noisy drive at 1, 3 and 9 mN in one file."""
    d = tmp_path_factory.mktemp("fitcli")
    out = d / "drive.h5"
    for i, amp in enumerate((1e-3, 3e-3, 9e-3)):
        p = d / f"d{i}.toml"
        p.write_text(DRIVE.format(name=f"drive-{amp * 1e3:g}mN", seed=i + 1, amp=amp))
        run_config(load_config(p), out, append=out.exists())
    return out


def _run(args):
    return CliRunner().invoke(main, [str(a) for a in args])


def test_fit_drive_plant_and_dead_zone_and_the_parameter_file(drive, tmp_path):
    fit = tmp_path / "fit.toml"
    res = _run(["fit", drive, "--free", "m,c,k,alpha,delta", "-o", fit])
    assert res.exit_code == 0, res.output
    for name in ("m", "c", "k", "alpha", "delta", "95% interval", "residuals"):
        assert name in res.output
    params = load_parameters(fit)
    for k, tol in (("m", 0.01), ("c", 0.01), ("k", 0.01), ("alpha", 0.05), ("delta", 0.05)):
        assert params[k]["value"] == pytest.approx(TRUE[k], rel=tol), k
        assert params[k]["provenance"].startswith("fit:")
    # the file is a drive's parameter set as it stands
    cfg = tmp_path / "use.toml"
    cfg.write_text(textwrap.dedent(f"""
        name = "refit"
        [instrument]
        kind = "sim:cd-drive"
        parameters = "{fit}"
        [excitation]
        channel = "i"
        amplitude = 0.003
        [frequencies]
        start_hz = 100.0
        stop_hz = 1000.0
        points = 3
        [responses]
        PS = "e/i"
    """))
    res = _run(["plan", cfg])
    assert res.exit_code == 0, res.output


def test_fit_curves_are_the_fitted_plant_and_appear_in_the_report(drive, tmp_path):
    """The stored NAME-fit curve's OL/C is the plant with the fitted m, c, k through the
    simulator's ZOH (1e-8), and the report draws it as one more curve per Bode figure."""
    from sinelab.instruments.models import TransferFunction

    fit, curves = tmp_path / "fit.toml", tmp_path / "fit.h5"
    res = _run(["fit", drive, "--free", "m,c,k", "--sweep", "drive-3mN", "-o", fit,
                "--curves", curves])
    assert res.exit_code == 0, res.output
    p = {k: e["value"] for k, e in load_parameters(fit).items()}
    ds = read_sweep(curves, "drive-3mN-fit")
    assert ds.metadata["method"] == "fit" and ds.metadata["kind"] == "prediction"
    f = ds.frequency_hz
    fs = p["sample_rate_hz"]
    plant = TransferFunction((p["omega_a"],),
                             tuple(np.polymul([p["m"], p["c"], p["k"]], [1.0, p["omega_a"]])),
                             (p["delay_samples"] - 0.5) / fs)
    exact = plant.discretise(fs).freqresp(f)
    got = ds.response("OL").value / ds.response("C").value
    # 1e-8: the simulator's second-order sections of the ZOH model and the state space
    # used here differ by a few 1e-9
    np.testing.assert_allclose(got, exact, rtol=1e-8)
    # and the plant the file holds is within 1 % of the true one
    assert np.max(np.abs(np.abs(exact) / np.abs(
        TransferFunction((TRUE["omega_a"],), tuple(np.polymul([TRUE["m"], TRUE["c"], TRUE["k"]],
                         [1.0, TRUE["omega_a"]])), plant.delay_s).discretise(fs).freqresp(f))
        - 1)) < 0.01
    html = tmp_path / "r.html"
    res = _run(["report", drive, curves, "-o", html])
    assert res.exit_code == 0, res.output
    text = html.read_text()
    for r in ("C", "OL", "PS", "S"):
        assert f'id="fitted|drive-3mN|{r}"' in text, r
    assert text.count('data-fitted="1"') == 4   # one fitted curve in each Bode figure
    assert "drive-3mN (fitted)" in text   # its rows in the summary table


RESONANCE = """
name = "res"
[instrument]
kind = "sim:lti"
sample_rate_hz = 10000.0
numerator = [394784.1760435743]
denominator = [1.0, 12.566370614359172, 394784.1760435743]
delay_s = 3e-4
[excitation]
channel = "x"
amplitude = 1.0
[frequencies]
start_hz = 20.0
stop_hz = 1000.0
points = 40
[settling]
mode = "fixed"
min_s = 3.0
[integration]
periods = 10
harmonics = 2
[responses]
H = "y/x"
"""
# 3 s of fixed settling: the resonance's 0.16 s time constant leaves 1.7e-3 after 1 s at the
# points next to it, which the steady-state check (rightly) calls unsettled and the fit
# leaves out


def test_fit_rational_writes_a_sim_lti_table(tmp_path):
    """A 100 Hz, zeta = 0.01 resonance with 0.3 ms delay: an s-domain 0/2 fit with the
    delay estimated gives wn within 1e-4 and zeta within 1 % (the ZOH's half sample goes
    into the delay: 0.35 ms within 1 us), and the file is a sim:lti instrument."""
    cfgp = tmp_path / "res.toml"
    cfgp.write_text(RESONANCE)
    h5 = tmp_path / "res.h5"
    run_config(load_config(cfgp), h5)
    out = tmp_path / "rat.toml"
    res = _run(["fit", h5, "--model", "rational", "--response", "H", "--order", "0/2",
                "--delay", "fit", "-o", out])
    assert res.exit_code == 0, res.output
    inst = tomllib.loads(out.read_text())["instrument"]
    assert inst["kind"] == "sim:lti"
    den = inst["denominator"]
    wn, zeta = math.sqrt(den[2] / den[0]), den[1] / den[0] / 2 / math.sqrt(den[2] / den[0])
    assert wn == pytest.approx(2 * math.pi * 100.0, rel=1e-4)
    assert zeta == pytest.approx(0.01, rel=0.01)
    assert inst["delay_s"] == pytest.approx(3.5e-4, abs=1e-6)
    assert "poles" in res.output and "residuals" in res.output


@pytest.mark.parametrize("args,needle", [
    (["--free", "m,zz"], "--free 'zz'"),
    (["--free", "m", "--response", "XX"], "'XX'"),
    (["--model", "rational"], "--response"),
    (["--model", "rational", "--response", "PS", "--sweep", "drive-3mN", "--order", "x"],
     "--order 'x'"),
    (["--sweep", "nope"], "sweep 'nope' is not a measured sweep"),
])
def test_bad_input_is_one_line_exit_2_and_no_file(drive, tmp_path, args, needle):
    out = tmp_path / "bad.toml"
    res = _run(["fit", drive, "-o", out, *args])
    assert res.exit_code == 2, res.output
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert lines[-1].startswith("error: ") and needle in lines[-1], res.output
    assert "Traceback" not in res.output
    assert not out.exists()


def test_existing_output_needs_force(drive, tmp_path):
    out = tmp_path / "fit.toml"
    out.write_text("keep")
    res = _run(["fit", drive, "--free", "m", "-o", out])
    assert res.exit_code == 2 and "--force" in res.output
    assert out.read_text() == "keep"
