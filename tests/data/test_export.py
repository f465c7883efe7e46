"""``sweep export`` and :mod:`sinelab.data.export`: the .mat and UFF 58 writers, the format
by suffix, several sweeps, and the refusals.

Truths: the HDF5 file's own values read with plain h5py (a round trip must give them back
to 1e-12, relative); the files read back by independent readers (``scipy.io.loadmat`` and
``whosmat`` for MATLAB, ``pyuff.UFF.read_sets`` and the raw bytes for UFF); MATLAB's rules
for identifiers (a letter, then letters, digits, ``_``; at most 63; no keyword); and the
CLI contract: a refusal is one line ``error: ...`` on stderr, exit status 2, and nothing
written (no output file, no temporary, an existing file untouched).
"""

from __future__ import annotations

import re
import subprocess
import sys
import textwrap
from pathlib import Path

import h5py
import numpy as np
import pandas as pd
import pytest
import scipy.io
from click.testing import CliRunner

from sinelab.data import shipped_path
from sinelab.data.export import FORMATS, format_for
from sinelab.data.export.mat import MATLAB_KEYWORDS, matlab_name
from sinelab.data.store import Store
from sinelab.sweep.campaign.run import run_campaign
from sinelab.sweep.campaign.spec import load_campaign
from sinelab.sweep.cli.app import main
from sinelab.sweep.config import load_config
from sinelab.sweep.measure import run_config

from configs import lowpass_toml

RTOL = 1e-12

# a noisy low-pass (so uncertainties are not zero) with response names MATLAB refuses or
# that clash with the file's own variables
LOWPASS = lowpass_toml(instrument="noise_rms = 1e-4\nseed = 3", responses="""H = "y/x"
end = "-y/x"
amplitude = "x/y"
""")

CAMPAIGN = """
name = "levels"
base = "lowpass.toml"
[grid]
"excitation.amplitude" = [0.5, 1.0]
"""

MATLAB_IDENT = re.compile(r"[A-Za-z][A-Za-z0-9_]{0,62}\Z")


@pytest.fixture(scope="module")
def demo(tmp_path_factory) -> Path:
    """The shipped demo (one sweep, H = y/x, 120 points, harmonics 1..5)."""
    out = tmp_path_factory.mktemp("demo") / "demo.h5"
    run_config(load_config(shipped_path("examples/demo.toml")), out)
    return out


@pytest.fixture(scope="module")
def campaign(tmp_path_factory) -> Path:
    """A campaign of two sweeps, amplitude-0.5 and amplitude-1, 6 points each."""
    folder = tmp_path_factory.mktemp("campaign")
    (folder / "lowpass.toml").write_text(textwrap.dedent(LOWPASS))
    (folder / "camp.toml").write_text(textwrap.dedent(CAMPAIGN))
    out = folder / "camp.h5"
    run_campaign(load_campaign(folder / "camp.toml"), out)
    return out


@pytest.fixture(scope="module")
def auto(tmp_path_factory) -> Path:
    """An auto-resolution sweep: stored in measured order, the inserted points last."""
    text = textwrap.dedent(LOWPASS).replace(
        "points = 6\n", 'points = 6\nresolution = "auto"\nmax_step_db = 3.0\n'
        "min_step_ratio = 1.01\nmax_points = 16\n").replace('"lowpass"', '"auto"')
    folder = tmp_path_factory.mktemp("auto")
    (folder / "auto.toml").write_text(text)
    out = folder / "auto.h5"
    run_config(load_config(folder / "auto.toml"), out)
    return out


@pytest.fixture
def runner():
    return CliRunner()


def invoke(runner, *args):
    return runner.invoke(main, [str(a) for a in args])


def ok(result):
    assert result.exit_code == 0, (result.output, result.exception)
    return result


def assert_refused(result, *words) -> str:
    """Exit 2, one line 'error: ...' on stderr, nothing on stdout, no traceback."""
    assert result.exit_code == 2, (result.output, result.exception)
    assert "Traceback" not in result.output
    lines = result.stderr.strip("\n").split("\n")
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    assert result.stdout == ""
    for w in words:
        assert w in lines[0], (w, lines[0])
    return lines[0]


def listing(folder: Path) -> dict[str, bytes]:
    """Every file under ``folder`` with its bytes (temporary files included)."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file()}


def h5_sweep(path: Path, name: str, *, sort: bool = False) -> dict:
    """A sweep's values and units as the HDF5 file holds them, read with plain h5py; with
    ``sort``, the per-point values in ascending frequency (else they must be so)."""
    with h5py.File(path, "r") as f:
        g = f["sweeps"][name]
        k = int(g.attrs["points_written"])
        out = {
            "frequency_hz": g["frequency_hz"][:k], "amplitude": g["amplitude"][:k],
            "frequency_units": g["frequency_hz"].attrs["units"],
            "amplitude_units": g["amplitude"].attrs["units"],
            "harmonic_orders": g.attrs["harmonic_orders"][()],
            "config_toml": g.attrs["config_toml"],
            "settled": g["diagnostics/settled"][:k],
            "flags": {fl: g["diagnostics/flags"][fl][:k] for fl in g["diagnostics/flags"]},
            "responses": {r: (g["responses"][r]["value"][:k],
                              g["responses"][r]["uncertainty"][:k],
                              g["responses"][r]["value"].attrs["units"],
                              g["responses"][r].attrs["expression"])
                          for r in g["responses"]},
            "channels": {c: (g["channels"][c]["phasor"][:k],
                             g["channels"][c]["uncertainty"][:k],
                             g["channels"][c]["phasor"].attrs["units"])
                         for c in g["channels"]},
            "names": list(f["sweeps"]),
        }
    order = np.argsort(out["frequency_hz"], kind="stable")
    if not sort:
        assert np.array_equal(order, np.arange(k)), "these sweeps are measured upward"
    for key in ("frequency_hz", "amplitude", "settled"):
        out[key] = out[key][order]
    out["flags"] = {fl: v[order] for fl, v in out["flags"].items()}
    out["responses"] = {r: (v[order], u[order], unit, e)
                        for r, (v, u, unit, e) in out["responses"].items()}
    out["channels"] = {c: (p[order], u[order], unit) for c, (p, u, unit) in
                       out["channels"].items()}
    return out


def close(actual, expected):
    np.testing.assert_allclose(actual, expected, rtol=RTOL, atol=0)


# --------------------------------------------------------------------------------------
# MATLAB
# --------------------------------------------------------------------------------------

def test_mat_single_sweep_round_trip(runner, demo, tmp_path):
    out = tmp_path / "demo.mat"
    result = ok(invoke(runner, "export", demo, "-o", out))
    assert result.stdout.strip() == f"wrote 120 points of demo to {out} (MATLAB 5 .mat)"
    truth = h5_sweep(demo, "demo")
    kinds = {name: (shape, cls) for name, shape, cls in scipy.io.whosmat(out)}
    # what frd(H, frequency_hz, 'FrequencyUnit', 'Hz') needs: n x 1 vectors, H complex
    assert kinds["frequency_hz"] == ((120, 1), "double")
    assert kinds["H"] == ((120, 1), "double") and kinds["H_u"] == ((120, 1), "double")
    assert kinds["settled"] == ((120, 1), "logical")
    assert kinds["x_phasor"] == ((120, 5), "double")
    assert kinds["units"][1] == kinds["flags"][1] == "struct"
    raw = scipy.io.loadmat(out)
    assert np.iscomplexobj(raw["H"]) and not np.iscomplexobj(raw["H_u"])
    m = scipy.io.loadmat(out, simplify_cells=True)
    close(m["frequency_hz"], truth["frequency_hz"])
    close(m["amplitude"], truth["amplitude"])
    h, u, unit, expression = truth["responses"]["H"]
    close(m["H"], h)
    close(m["H_u"], u)
    assert np.all(u > 0)
    np.testing.assert_array_equal(m["settled"].astype(bool), truth["settled"])
    assert set(m["flags"]) == set(truth["flags"]) == {"excess_scatter"}
    np.testing.assert_array_equal(m["flags"]["excess_scatter"].astype(bool),
                                  truth["flags"]["excess_scatter"])
    np.testing.assert_array_equal(m["harmonic_orders"], truth["harmonic_orders"])
    for c, (phasor, pu, cunit) in truth["channels"].items():
        close(m[f"{c}_phasor"], phasor)
        close(m[f"{c}_phasor_u"], pu)
        assert m["units"][f"{c}_phasor"] == cunit
    assert m["units"]["H"] == m["units"]["H_u"] == unit == "V/V"
    assert m["units"]["frequency_hz"] == truth["frequency_units"] == "Hz"
    assert m["units"]["amplitude"] == truth["amplitude_units"]
    assert m["responses"] == {"H": expression}
    assert m["config"] == truth["config_toml"] and "[responses]" in m["config"]
    assert m["sweep_name"] == "demo" and m["status"] == "complete"
    assert [list(r) for r in m["names"]] == [["response", "H", "H"],
                                             ["channel", "x", "x_phasor"],
                                             ["channel", "y", "y_phasor"],
                                             ["flag", "excess_scatter", "excess_scatter"]]


def test_mat_campaign_holds_every_sweep_with_matlab_names(runner, campaign, tmp_path):
    out = tmp_path / "camp.mat"
    result = ok(invoke(runner, "export", campaign, "-o", out))
    assert result.stdout.strip() == (f"wrote 12 points of 2 sweeps (amplitude-0.5, "
                                     f"amplitude-1) to {out} (MATLAB 5 .mat)")
    m = scipy.io.loadmat(out, simplify_cells=True)
    names = h5_sweep(campaign, "amplitude-1")["names"]
    assert sorted(names) == ["amplitude-0.5", "amplitude-1"]
    assert list(m["sweep_names"]) == ["amplitude-0.5", "amplitude-1"]
    assert [list(r) for r in m["names"]] == [["sweep", "amplitude-0.5", "amplitude_0_5"],
                                             ["sweep", "amplitude-1", "amplitude_1"]]
    assert list(m["sweeps"]) == ["amplitude_0_5", "amplitude_1"]
    for original, field in (("amplitude-0.5", "amplitude_0_5"), ("amplitude-1", "amplitude_1")):
        s, truth = m["sweeps"][field], h5_sweep(campaign, original)
        assert s["sweep_name"] == original
        # response names: 'end' is a MATLAB keyword, 'amplitude' is the excitation's
        table = {(k, o): v for k, o, v in s["names"]}
        assert table[("response", "H")] == "H"
        assert table[("response", "end")] == "end_"
        assert table[("response", "amplitude")] == "amplitude_2"
        for r, name in (("H", "H"), ("end", "end_"), ("amplitude", "amplitude_2")):
            value, u, unit, expression = truth["responses"][r]
            close(s[name], value)
            close(s[name.rstrip("_") + "_u"], u)
            assert s["units"][name] == unit and s["responses"][name] == expression
        close(s["frequency_hz"], truth["frequency_hz"])
        close(s["amplitude"], truth["amplitude"])   # the excitation, not the response
        np.testing.assert_array_equal(s["harmonic_orders"], [1, 2, 3])
        assert s["config"] == truth["config_toml"]
    # the two sweeps differ by their amplitude only: the truth says which is which
    np.testing.assert_array_equal(m["sweeps"]["amplitude_0_5"]["amplitude"], 0.5)
    np.testing.assert_array_equal(m["sweeps"]["amplitude_1"]["amplitude"], 1.0)
    # one --sweep: its variables at the top level
    one = tmp_path / "one.mat"
    ok(invoke(runner, "export", campaign, "-o", one, "--sweep", "amplitude-1"))
    top = scipy.io.loadmat(one, simplify_cells=True)
    assert "sweeps" not in top and top["sweep_name"] == "amplitude-1"
    close(top["end_"], h5_sweep(campaign, "amplitude-1")["responses"]["end"][0])


def test_auto_resolution_sweeps_are_exported_in_frequency_order(runner, auto, tmp_path):
    with h5py.File(auto, "r") as f:
        stored = f["sweeps/auto/frequency_hz"][()]
    assert np.any(np.diff(stored) < 0), "the inserted points are stored after the grid"
    truth = h5_sweep(auto, "auto", sort=True)
    assert np.all(np.diff(truth["frequency_hz"]) > 0)
    mat, uff = tmp_path / "auto.mat", tmp_path / "auto.uff"
    ok(invoke(runner, "export", auto, "-o", mat))
    ok(invoke(runner, "export", auto, "-o", uff))
    m = scipy.io.loadmat(mat, simplify_cells=True)
    close(m["frequency_hz"], truth["frequency_hz"])
    close(m["amplitude_2"], truth["responses"]["amplitude"][0])
    close(m["y_phasor"], truth["channels"]["y"][0])
    np.testing.assert_array_equal(m["settled"].astype(bool), truth["settled"])
    for rec in read_uff(uff):
        close(rec["x"], truth["frequency_hz"])
        close(rec["data"], truth["responses"][rec["id1"].split("/")[1]][0])


@pytest.mark.parametrize("name, expected", [
    ("H", "H"), ("amplitude-0.5_periods-20", "amplitude_0_5_periods_20"), ("1st", "x1st"),
    ("_H", "x_H"), ("end", "end_"), ("Hé", "H_"), ("a" * 70, "a" * 63), ("", "x")])
def test_matlab_names_follow_matlabs_rules(name, expected):
    got = matlab_name(name, set())
    assert got == expected
    assert MATLAB_IDENT.match(got) and got not in MATLAB_KEYWORDS


def test_matlab_names_never_clash():
    taken = {"frequency_hz"}
    got = [matlab_name(n, taken) for n in ("frequency_hz", "a-b", "a_b", "a.b", "b" * 64,
                                           "b" * 65)]
    assert got == ["frequency_hz_2", "a_b", "a_b_2", "a_b_3", "b" * 63, "b" * 61 + "_2"]
    assert len(set(got)) == len(got) and all(MATLAB_IDENT.match(g) for g in got)


# --------------------------------------------------------------------------------------
# UFF 58
# --------------------------------------------------------------------------------------

def read_uff(path: Path) -> list[dict]:
    import pyuff

    sets = pyuff.UFF(str(path)).read_sets()
    return [sets] if isinstance(sets, dict) else sets


def test_uff_round_trip_with_uncertainty_records(runner, demo, tmp_path):
    out = tmp_path / "demo.uff"
    result = ok(invoke(runner, "export", demo, "-o", out, "--uncertainty"))
    assert result.stdout.strip() == f"wrote 120 points of demo to {out} (UFF 58b)"
    truth = h5_sweep(demo, "demo")
    h, u, unit, _ = truth["responses"]["H"]
    frf, unc = read_uff(out)
    for rec in (frf, unc):
        assert rec["type"] == 58 and rec["binary"] == 1
        assert rec["abscissa_spec_data_type"] == 18          # frequency
        assert rec["abscissa_axis_units_lab"] == "Hz" and rec["abscissa_spacing"] == 0
        close(rec["x"], truth["frequency_hz"])
        # H = y/x: response y (node 2), reference x (node 1), both channels' units
        assert (rec["rsp_ent_name"], rec["rsp_node"]) == ("y", 2)
        assert (rec["ref_ent_name"], rec["ref_node"]) == ("x", 1)
        assert rec["ordinate_axis_units_lab"] == truth["channels"]["y"][2]
        assert rec["orddenom_axis_units_lab"] == truth["channels"]["x"][2]
        assert rec["num_pts"] == 120
    assert (frf["func_type"], frf["ord_data_type"], frf["id1"]) == (4, 6, "demo/H")
    assert frf["id2"] == f"H = y/x [{unit}]"
    assert np.iscomplexobj(frf["data"])
    close(frf["data"], h)
    assert (unc["func_type"], unc["ord_data_type"], unc["id1"]) == (0, 4, "demo/H_u")
    close(unc["data"], u)
    # the 58b ID line counts the bytes that follow the header: 8 per value, the
    # abscissa with the ordinate (x, re, im: 3 values a point; x, u: 2)
    assert (frf["n_bytes"], unc["n_bytes"]) == (120 * 3 * 8, 120 * 2 * 8)
    # .unv is the same format, byte for byte; without --uncertainty, the FRF alone
    unv = tmp_path / "demo.unv"
    ok(invoke(runner, "export", demo, "-o", unv, "--uncertainty"))
    assert unv.read_bytes() == out.read_bytes()
    ok(invoke(runner, "export", demo, "-o", out))
    (alone,) = read_uff(out)
    assert alone["id1"] == "demo/H"
    close(alone["data"], h)


def test_uff_campaign_holds_every_sweeps_responses(runner, campaign, tmp_path):
    out = tmp_path / "camp.unv"
    ok(invoke(runner, "export", campaign, "-o", out))
    records = read_uff(out)
    assert [r["id1"] for r in records] == [f"{s}/{r}" for s in ("amplitude-0.5", "amplitude-1")
                                           for r in ("H", "amplitude", "end")]
    assert [r["func_id"] for r in records] == list(range(1, 7))
    for rec in records:
        sweep, response = rec["id1"].split("/")
        truth = h5_sweep(campaign, sweep)
        value, _, _, expression = truth["responses"][response]
        close(rec["x"], truth["frequency_hz"])
        close(rec["data"], value)
        num, den = expression.lstrip("-").split("/")
        assert (rec["rsp_ent_name"], rec["ref_ent_name"]) == (num, den)
    # end = -y/x: the sign is in the values
    by_id = {r["id1"]: r["data"] for r in records}
    close(by_id["amplitude-1/end"], -by_id["amplitude-1/H"])


def test_missing_pyuff_names_the_uff_extra(runner, demo, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "pyuff", None)   # import pyuff raises ImportError
    before = listing(tmp_path)
    line = assert_refused(invoke(runner, "export", demo, "-o", tmp_path / "x.uff"),
                          "UFF export", "pyuff", ".[uff]")
    assert "not installed" in line
    assert listing(tmp_path) == before


# --------------------------------------------------------------------------------------
# the format by suffix, CSV, refusals
# --------------------------------------------------------------------------------------

def test_format_by_suffix_and_by_name():
    assert FORMATS == {".csv": "csv", ".mat": "mat", ".uff": "uff", ".unv": "uff",
                       ".nc": "netcdf"}
    assert [format_for(f"a{s}") for s in (".csv", ".MAT", ".uff", ".unv", ".nc")] == \
        ["csv", "mat", "uff", "uff", "netcdf"]
    assert format_for("a.txt", "csv") == "csv" and format_for("a.mat", "uff") == "uff"


def test_csv_by_format_is_the_csv_of_the_suffix(runner, campaign, tmp_path):
    a, b = tmp_path / "a.csv", tmp_path / "b.txt"
    ok(invoke(runner, "export", campaign, "-o", a, "--sweep", "amplitude-1", "--uncertainty"))
    ok(invoke(runner, "export", campaign, "-o", b, "--sweep", "amplitude-1", "--uncertainty",
              "--format", "csv"))
    assert a.read_bytes() == b.read_bytes()
    df = pd.read_csv(a)
    truth = h5_sweep(campaign, "amplitude-1")
    assert list(df.columns[:5]) == ["frequency_hz", "H_re", "H_im", "H_mag_db", "H_phase_deg"]
    # the CSV carries 10 significant digits
    np.testing.assert_allclose(df["end_re"], truth["responses"]["end"][0].real, rtol=1e-9)
    np.testing.assert_allclose(df["end_u"], truth["responses"]["end"][1], rtol=1e-9)


def test_import_loads_no_writer():
    code = ("import sys, sinelab.data.export; "
            "print(sorted(m for m in ('pyuff', 'scipy.io', 'pandas') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout
    assert out.strip() == "[]"


@pytest.fixture
def empty_file(tmp_path_factory) -> Path:
    """A sinelab file that holds no sweeps."""
    path = tmp_path_factory.mktemp("empty") / "empty.h5"
    with Store(path, "w"):
        pass
    return path


REFUSALS = {
    "unknown suffix": (("-o", "x.xlsx"), ("--output", "x.xlsx", "'.xlsx'", ".mat", ".unv",
                                          "netcdf")),
    "no suffix": (("-o", "x"), ("--output", "no suffix", ".csv")),
    "unknown format": (("-o", "x.mat", "--format", "matlab"),
                       ("--format 'matlab'", "csv, mat, uff, netcdf")),
    "unknown sweep": (("-o", "x.mat", "--sweep", "amplitude-1", "--sweep", "nope"),
                      ("'nope'", "sweeps: amplitude-0.5, amplitude-1")),
    "csv of several": (("-o", "x.csv"), ("--sweep", "2 sweeps", "amplitude-0.5, amplitude-1")),
    "csv of two named": (("-o", "x.csv", "--sweep", "amplitude-1", "--sweep", "amplitude-0.5"),
                         ("--sweep", "2 sweeps given", "amplitude-1, amplitude-0.5")),
    "missing folder": (("-o", "no/x.mat"), ("--output", "does not exist")),
}


@pytest.mark.parametrize("case", sorted(REFUSALS))
def test_refusals_are_one_line_and_write_nothing(runner, campaign, tmp_path, monkeypatch,
                                                 case):
    args, words = REFUSALS[case]
    monkeypatch.chdir(tmp_path)
    existing = tmp_path / "keep.mat"      # an existing file named as output stays as it is
    existing.write_bytes(b"old")
    before = listing(tmp_path)
    assert_refused(invoke(runner, "export", campaign, *args), *words)
    assert listing(tmp_path) == before
    if "-o" in args and args[args.index("-o") + 1] == "x.mat":
        assert_refused(invoke(runner, "export", campaign,
                              *[("keep.mat" if a == "x.mat" else a) for a in args]))
        assert existing.read_bytes() == b"old"


@pytest.mark.parametrize("suffix", [".mat", ".uff", ".csv"])
def test_a_file_without_sweeps_is_refused(runner, empty_file, tmp_path, suffix):
    before = listing(tmp_path)
    assert_refused(invoke(runner, "export", empty_file, "-o", tmp_path / f"x{suffix}"),
                   str(empty_file), "holds no sweeps")
    assert listing(tmp_path) == before


def test_the_input_file_is_not_an_output(runner, demo):
    before = demo.read_bytes()
    assert_refused(invoke(runner, "export", demo, "-o", demo, "--format", "mat"),
                   "--output", "FILE itself")
    assert demo.read_bytes() == before
