"""The ``sweep`` command, through click's CliRunner (and a real subprocess where it matters).

Truths: the exact discrete model of the simulated system, the HDF5 file read with plain
h5py, the plan objects the library builds, and the CLI contract of the architecture notes:
a SinelabError is one line ``error: ...`` on stderr with exit status 2, and a refused run
creates no file and leaves an existing one byte for byte as it was.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import subprocess
import sys
import textwrap
from importlib.metadata import version
from pathlib import Path

import h5py
import numpy as np
import pandas as pd
import click
import pytest
from click.testing import CliRunner

from sinelab.data.store import read_sweep, read_sweeps
from sinelab.instruments.models import TransferFunction
from sinelab.sweep.cli.app import main
from sinelab.sweep.cli.format import Progress
from sinelab.sweep.config import load_config
from sinelab.sweep.measure import run_config

from test_config import bad_params, edit

LOWPASS_A = 628.3185307179587
FS = 8000.0
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def exact_lowpass(f):
    """The sim:lti model: exact ZOH discretisation of a / (s + a) at FS."""
    return TransferFunction((LOWPASS_A,), (1.0, LOWPASS_A)).discretise(FS).freqresp(f)


@pytest.fixture
def runner():
    # click >= 8.2 keeps stderr apart from stdout (result.stderr; result.output has both);
    # 8.1 needed CliRunner(mix_stderr=False)
    major, minor = (int(v) for v in version("click").split(".")[:2])
    assert (major, minor) >= (8, 2), "these tests read result.stderr separately"
    return CliRunner()


def invoke(runner, *args):
    return runner.invoke(main, [str(a) for a in args])


def ok(result):
    assert result.exit_code == 0, (result.output, result.exception)
    return result


def assert_refused(result, *words):
    """Exit 2, one line 'error: ...' on stderr, nothing on stdout, no traceback."""
    assert result.exit_code == 2, (result.output, result.exception)
    assert isinstance(result.exception, SystemExit)
    assert "Traceback" not in result.output
    lines = result.stderr.strip("\n").split("\n")
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith("error: "), result.stderr
    assert result.stdout == ""
    for w in words:
        assert w in lines[0], (w, lines[0])
    return lines[0]


def listing(folder: Path) -> dict[str, bytes]:
    """Every file under ``folder`` with its bytes (temporary files included)."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file()}


@pytest.fixture
def measured(runner, small_config, tmp_path):
    out = tmp_path / "out.h5"
    result = ok(invoke(runner, "run", small_config, "-o", out))
    return out, result


@pytest.fixture
def up_down(runner, small_config, tmp_path):
    cfg = tmp_path / "ud.toml"
    cfg.write_text(edit(small_config, ("points = 8", 'points = 8\ndirection = "up-down"')))
    out = tmp_path / "ud.h5"
    ok(invoke(runner, "run", cfg, "-o", out, "-q"))
    return out


# --------------------------------------------------------------------------------------
# help and imports
# --------------------------------------------------------------------------------------

def test_help_lists_every_command(runner):
    result = ok(invoke(runner, "--help"))
    for command in ("run", "plan", "show", "export", "plot", "demo"):
        assert re.search(rf"^\s+{command}\s", result.stdout, re.M), command
    for command in ("run", "plan", "show", "export", "plot", "demo"):
        assert ok(invoke(runner, command, "-h")).stdout.startswith("Usage:")


def test_version(runner):
    assert ok(invoke(runner, "--version")).stdout.strip() == f"sweep, version {version('sinelab')}"


HEAVY = ("numpy", "scipy", "numba", "h5py", "matplotlib", "pandas")


def test_importing_the_cli_imports_no_heavy_module():
    code = textwrap.dedent(f"""
        import json, sys
        import sinelab.sweep.cli.app as cli
        heavy = {HEAVY!r}
        loaded = lambda: sorted(m for m in sys.modules if m.split(".")[0] in heavy)
        first = loaded()
        try:
            cli.main(["--help"])
        except SystemExit:
            pass
        print(json.dumps({{"import": first, "help": loaded()}}))
    """)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          check=True, env={**os.environ, "PYTHONWARNINGS": "error"})
    loaded = json.loads(proc.stdout.strip().splitlines()[-1])
    assert loaded == {"import": [], "help": []}


def test_real_process_reports_one_line_and_status_2(small_config, tmp_path):
    """Outside CliRunner too: the console entry point, a bad config, no traceback."""
    bad = tmp_path / "bad.toml"
    bad.write_text(edit(small_config, ('H = "y/x"', 'H = "z/x"')))
    out = tmp_path / "out.h5"
    proc = subprocess.run([sys.executable, "-m", "sinelab.sweep.cli.app", "run", str(bad), "-o",
                           str(out)], capture_output=True, text=True)
    assert proc.returncode == 2
    assert proc.stdout == ""
    assert proc.stderr.count("\n") == 1 and proc.stderr.startswith("error: responses.H")
    assert not out.exists()


def test_console_script_keeps_the_exit_status_and_skips_the_last_collection(small_config,
                                                                           tmp_path):
    """The installed ``sweep`` is :func:`entry`: the command's own exit status and output,
    then the heap frozen so that the interpreter's exit does not walk it (0.2 s)."""
    from importlib.metadata import entry_points

    (ep,) = [e for e in entry_points(group="console_scripts") if e.name == "sweep"]
    assert ep.value == "sinelab.sweep.cli.app:entry"
    out = tmp_path / "out.h5"
    code = textwrap.dedent("""
        import atexit, gc, sys
        atexit.register(lambda: print("frozen", gc.get_freeze_count() > 0, file=sys.stderr))
        from sinelab.sweep.cli.app import entry
        sys.argv = ["sweep", *sys.argv[1:]]
        entry()
    """)
    for args, status in ((["run", str(small_config), "-o", str(out), "-q"], 0),
                         (["run", str(small_config), "-o", str(out)], 2)):   # exists now
        proc = subprocess.run([sys.executable, "-c", code, *args], capture_output=True,
                              text=True)
        assert proc.returncode == status, proc.stderr
        assert proc.stderr.splitlines()[-1] == "frozen True"
    assert "exists" in proc.stderr.splitlines()[0]
    with h5py.File(out, "r") as f:
        assert int(f["sweeps/lowpass"].attrs["points_written"]) == 8


def test_python_m_runs_the_command():
    proc = subprocess.run([sys.executable, "-m", "sinelab.sweep.cli", "--help"],
                          capture_output=True, text=True, check=True)
    assert proc.stdout.startswith("Usage:") and re.search(r"^\s+predict\s", proc.stdout, re.M)


# --------------------------------------------------------------------------------------
# the library's parameters named by the CLI's flags
# --------------------------------------------------------------------------------------

@pytest.mark.parametrize("message, table, expected", [
    ("harmonics = 0: must be an integer from 1 to 64", {"harmonics": "--harmonics"},
     "--harmonics 0: must be an integer from 1 to 64"),
    ("resume = True: the journal is of campaign 'a'", {"resume": "--resume"},
     "--resume: the journal is of campaign 'a'"),
    ("o.h5: exists; use append=True to add or overwrite = True to replace it",
     {"append": "--append", "overwrite": "--force"},
     "o.h5: exists; use --append to add or --force to replace it"),
    # only the parameters of the table, only as whole names, never config keys
    ("frequencies.points = 1: must be an integer >= 2", {"points": "--points"},
     "frequencies.points = 1: must be an integer >= 2"),
    ("points = 1: must be >= 2 (see frequencies.points=True)", {"points": "--points"},
     "--points 1: must be >= 2 (see frequencies.points=True)"),
    ("harmonics_max = 3: too many", {"harmonics": "--harmonics"}, "harmonics_max = 3: too many"),
    ("model = 'x': must be 'discrete'", {}, "model = 'x': must be 'discrete'"),
])
def test_flag_message_rules(message, table, expected):
    from sinelab.sweep.cli.flags import flag_message

    assert flag_message(message, table) == expected


def test_every_declared_flag_is_an_option_of_its_command():
    declared = 0
    for name, command in main.commands.items():
        table = getattr(command.callback, "parameter_flags", {})
        opts = {o for p in command.params if isinstance(p, click.Option) for o in p.opts}
        for parameter, flag in table.items():
            assert set(flag.split("/")) <= opts, (name, parameter, flag)
            declared += 1
    assert declared > 30


def test_a_library_error_naming_a_parameter_reaches_the_user_with_the_flag(runner,
                                                                           small_config,
                                                                           tmp_path):
    """The library names its parameter (``harmonics = 0``, ``response = 'L'``); the user
    of `sweep predict` / `sweep margins` reads the flag they typed, with the library's
    own words after it."""
    from sinelab.data.errors import ConfigError
    from sinelab.identify.hb.predict import HBPredictor
    from sinelab.sweep.workflows.predictions import margins_table

    with pytest.raises(ConfigError) as exc:
        HBPredictor(harmonics=0)
    library = str(exc.value)
    assert library.startswith("harmonics = 0: ")
    out = tmp_path / "p.h5"
    line = assert_refused(invoke(runner, "predict", small_config, "-o", out, "--method", "hb",
                                 "--harmonics", "0"))
    assert line == "error: --harmonics 0: " + library[len("harmonics = 0: "):]
    assert not out.exists()

    with pytest.raises(ConfigError) as exc:
        margins_table(load_config(small_config), [0.0], response="L")
    library = str(exc.value)
    assert library.startswith("response = 'L': ")
    line = assert_refused(invoke(runner, "margins", small_config, "--response", "L"))
    assert line == "error: --response 'L': " + library[len("response = 'L': "):]


def test_flags_that_need_each_other_are_checked_by_the_cli(runner, small_config, tmp_path):
    out = tmp_path / "p.h5"
    assert_refused(invoke(runner, "predict", small_config, "-o", out, "--method", "hb"),
                   "--method hb needs --harmonics")
    assert_refused(invoke(runner, "predict", small_config, "-o", out, "--harmonics", "5"),
                   "--harmonics 5: only with --method hb")
    assert_refused(invoke(runner, "margins", small_config, "--alpha", "0,x"),
                   "--alpha '0,x'", "comma-separated")
    assert not out.exists()


# --------------------------------------------------------------------------------------
# run, show, export, plot
# --------------------------------------------------------------------------------------

def test_run_stores_the_exact_response(measured, small_config):
    out, result = measured
    assert re.match(rf"wrote lowpass to {re.escape(str(out))}: 8 points, \d+ unsettled, "
                    r"[\d.]+ s of excitation in [\d.]+ s$", result.stdout.strip())
    assert "point 8/8" in result.stderr  # progress goes to stderr
    ds = read_sweep(out)
    assert ds.status == "complete" and len(ds) == 8
    np.testing.assert_array_equal(ds.frequency_hz, np.geomspace(10.0, 1000.0, 8))
    ratio = ds.response("H").value / exact_lowpass(ds.frequency_hz)
    assert np.max(np.abs(20 * np.log10(np.abs(ratio)))) < 1e-3  # dB
    assert np.max(np.abs(np.degrees(np.angle(ratio)))) < 0.01  # deg
    assert ds.response("H").unit == "V/V"
    assert ds.metadata["config"]["name"] == "lowpass"
    assert ds.metadata["config_path"] == str(small_config)
    assert ds.metadata["config_toml"] == small_config.read_text()


def test_noise_free_settled_run_reports_no_unsettled_points(measured):
    out, result = measured
    assert ", 0 unsettled," in result.stdout
    assert read_sweep(out).diagnostics["settled"].all()


def test_run_notes_the_unsettled_points_by_reason(runner, tmp_path):
    """The shipped nonlinear drive at 3 mN: some points do not settle within max_s (the
    dead zone's loop does not settle to 1e-4 everywhere); `sweep run` counts them by
    reason and the excess-scatter points, the same as the file's diagnostics."""
    import collections

    from sinelab.data import shipped_path

    cfg = shipped_path("examples/cd-nominal-3mN.toml")
    out = tmp_path / "cd.h5"
    result = ok(invoke(runner, "run", cfg, "-o", out, "-q"))
    first, *notes = result.stdout.strip().splitlines()
    d = read_sweep(out).diagnostics
    unsettled = int(np.sum(~d["settled"]))
    assert first.startswith(f"wrote cd-nominal-3mN to {out}: 80 points, {unsettled} unsettled, ")
    assert unsettled >= 1
    why = collections.Counter(d["reason"][~d["settled"]])
    expect = ", ".join(f"{n} {r}" for r, n in sorted(why.items(), key=lambda kv: (-kv[1], kv[0])))
    assert notes[0] == (f"note: {unsettled} point(s) not settled within settling.max_s "
                        f"({expect}); diagnostics/reason in the file has it per point")
    excess = int(np.sum(d["excess_scatter"]))
    if excess:
        assert notes[1].startswith(f"note: {excess} point(s) scatter more than the noise floor")
    assert set(d["reason"][d["settled"]]) == {""}


def test_show_lists_the_sweep_and_its_points(runner, measured):
    out, _ = measured
    result = ok(invoke(runner, "show", out))
    (line,) = result.stdout.strip().splitlines()
    assert line.split()[:4] == ["lowpass", "measurement", "complete", "8/8"]
    assert "10..1000 Hz" in line and "responses: H" in line


def test_show_up_down_lists_both(runner, up_down):
    lines = ok(invoke(runner, "show", up_down)).stdout.strip().splitlines()
    assert [ln.split()[0] for ln in lines] == ["lowpass-up", "lowpass-down"]
    assert all(ln.split()[3] == "8/8" for ln in lines)


def test_export_writes_exactly_the_responses(runner, measured, tmp_path):
    out, _ = measured
    csv = tmp_path / "out.csv"
    result = ok(invoke(runner, "export", out, "-o", csv))
    assert result.stdout.strip() == f"wrote 8 points of lowpass to {csv}"
    df = pd.read_csv(csv)
    assert list(df.columns) == ["frequency_hz", "H_re", "H_im", "H_mag_db", "H_phase_deg"]
    with h5py.File(out, "r") as f:
        g = f["sweeps/lowpass"]
        freq, h = g["frequency_hz"][:], g["responses/H/value"][:]
    # the CSV carries 10 significant digits: relative error <= 5e-10
    rtol = 1e-9
    np.testing.assert_allclose(df["frequency_hz"], freq, rtol=rtol, atol=0)
    np.testing.assert_allclose(df["H_re"], h.real, rtol=rtol, atol=0)
    np.testing.assert_allclose(df["H_im"], h.imag, rtol=rtol, atol=0)
    np.testing.assert_allclose(df["H_mag_db"], 20 * np.log10(np.hypot(h.real, h.imag)),
                               rtol=rtol, atol=0)
    np.testing.assert_allclose(df["H_phase_deg"], np.arctan2(h.imag, h.real) * 180 / math.pi,
                               rtol=rtol, atol=0)
    # a CSV is written with the mode a plain open() gives (not mkstemp's 0600)
    plain = tmp_path / "plain.txt"
    plain.write_text("")
    assert csv.stat().st_mode & 0o777 == plain.stat().st_mode & 0o777
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == []


def test_export_uncertainty_columns(runner, small_config, tmp_path):
    cfg = tmp_path / "noisy.toml"
    cfg.write_text(edit(small_config, ("sample_rate_hz = 8000.0",
                                       "sample_rate_hz = 8000.0\nnoise_rms = 1e-3\nseed = 7")))
    out, csv = tmp_path / "noisy.h5", tmp_path / "noisy.csv"
    ok(invoke(runner, "run", cfg, "-o", out, "-q"))
    ok(invoke(runner, "export", out, "-o", csv, "--uncertainty"))
    df = pd.read_csv(csv)
    assert list(df.columns) == ["frequency_hz", "H_re", "H_im", "H_mag_db", "H_phase_deg",
                                "H_u", "H_mag_db_u", "H_phase_deg_u"]
    with h5py.File(out, "r") as f:
        h = f["sweeps/lowpass/responses/H/value"][:]
        u = f["sweeps/lowpass/responses/H/uncertainty"][:]
    assert np.all(u > 0) and np.all(np.isfinite(u))
    # u is the radius of both components together; one component is u / sqrt(2)
    rel = u / math.sqrt(2) / np.abs(h)
    np.testing.assert_allclose(df["H_u"], u, rtol=1e-9, atol=0)
    np.testing.assert_allclose(df["H_mag_db_u"], 20 / math.log(10) * rel, rtol=1e-9, atol=0)
    np.testing.assert_allclose(df["H_phase_deg_u"], rel * 180 / math.pi, rtol=1e-9, atol=0)


def test_export_of_up_down_needs_a_sweep_name(runner, up_down, tmp_path):
    csv = tmp_path / "ud.csv"
    assert_refused(invoke(runner, "export", up_down, "-o", csv), "2 sweeps", "lowpass-up",
                   "lowpass-down")
    assert not csv.exists()
    assert_refused(invoke(runner, "export", up_down, "-o", csv, "--sweep", "lowpass"),
                   "'lowpass'", "lowpass-up, lowpass-down")
    assert not csv.exists()
    ok(invoke(runner, "export", up_down, "-o", csv, "--sweep", "lowpass-down"))
    f = pd.read_csv(csv)["frequency_hz"].to_numpy()
    np.testing.assert_allclose(f, np.geomspace(10.0, 1000.0, 8)[::-1], rtol=1e-9)
    assert [d.name for d in read_sweeps(up_down)] == ["lowpass-up", "lowpass-down"]


def assert_png(path: Path, min_bytes: int = 20_000):
    import matplotlib.image

    data = path.read_bytes()
    assert data[:8] == PNG_SIGNATURE
    assert len(data) > min_bytes
    img = matplotlib.image.imread(path)
    assert img.ndim == 3 and img.shape[0] >= 300 and img.shape[1] >= 400
    assert img.std() > 0.05  # something is drawn, not a blank canvas


def test_plot_writes_a_real_png(runner, measured, tmp_path):
    out, _ = measured
    png = tmp_path / "bode.png"
    result = ok(invoke(runner, "plot", out, "-o", png))
    assert result.stdout.strip() == f"wrote {png}: 1 curve"
    assert_png(png)
    plain = tmp_path / "plain.txt"
    plain.write_text("")
    assert png.stat().st_mode & 0o777 == plain.stat().st_mode & 0o777


def test_plot_of_up_down_and_svg(runner, up_down, tmp_path):
    png = tmp_path / "ud.png"
    assert ok(invoke(runner, "plot", up_down, "-o", png)).stdout.strip().endswith("2 curves")
    assert_png(png)
    svg = tmp_path / "ud.svg"
    result = ok(invoke(runner, "plot", up_down, "-o", svg, "--sweep", "lowpass-down"))
    assert result.stdout.strip().endswith("1 curve")
    assert svg.read_text().lstrip().startswith("<?xml") and "<svg" in svg.read_text()


@pytest.mark.parametrize("args, words", [
    (["-o", "bode.jpg"], ["bode.jpg", ".png, .svg, .pdf"]),
    (["-o", "bode"], ["bode", ".png"]),
    (["-o", "bode.png", "--response", "G"], ["'G'", "responses: H"]),
    (["-o", "bode.png", "--sweep", "other"], ["'other'", "sweeps: lowpass"]),
    (["-o", "nofolder/bode.png"], ["nofolder"]),
])
def test_plot_refusals_write_nothing(runner, measured, tmp_path, monkeypatch, args, words):
    out, _ = measured
    monkeypatch.chdir(tmp_path)
    before = listing(tmp_path)
    assert_refused(invoke(runner, "plot", out, *args), *words)
    assert listing(tmp_path) == before


# --------------------------------------------------------------------------------------
# plan
# --------------------------------------------------------------------------------------

def parse_plan_rows(stdout: str):
    rows = []
    for line in stdout.splitlines():
        parts = line.split()
        if len(parts) == 8 and parts[0].isdigit():
            rows.append(parts)
    return rows


def test_plan_prints_every_point_and_the_estimate(runner, small_config):
    cfg = load_config(small_config)
    (plan,) = cfg.plans()
    result = ok(invoke(runner, "plan", small_config))
    rows = parse_plan_rows(result.stdout)
    assert len(rows) == len(plan.points) == 8
    for row, q in zip(rows, plan.points):
        assert int(row[0]) == q.index + 1
        assert float(row[1]) == pytest.approx(q.frequency_hz, rel=5e-6)  # printed %.6g
        assert float(row[2]) == pytest.approx(q.amplitude, rel=5e-4)
        assert (int(row[3]), int(row[4])) == (q.periods_per_block, q.block_samples)
        assert int(row[5]) == q.settle_blocks_min == q.settle_blocks_max  # fixed settling
        assert int(row[6]) == q.integration_blocks
        assert float(row[7]) == pytest.approx(plan.point_time_s(q), rel=5e-4)
    lo, hi = plan.estimate_s()
    assert lo == hi
    m = re.search(r"estimated measurement time: ([\d.]+) s \(excitation time\)", result.stdout)
    assert m, result.stdout
    assert abs(float(m.group(1)) - lo) <= 0.05  # printed with one decimal
    assert "sweep lowpass (up): 8 points" in result.stdout
    assert result.stderr == ""
    totals = ok(invoke(runner, "plan", small_config, "--no-points")).stdout
    assert parse_plan_rows(totals) == [] and m.group(0) in totals


def clock(text: str) -> float:
    """Seconds from the CLI's durations: '12.3 s', '4 min 05 s' or '1 h 02 min'."""
    m = re.fullmatch(r"(?:(\d+) h )?(?:(\d+) min)?(?: ?([\d.]+) s)?", text.strip())
    assert m and any(m.groups()), text
    h, mi, s = (float(g) if g else 0.0 for g in m.groups())
    return 3600 * h + 60 * mi + s


def test_plan_of_adaptive_example_prints_the_range(runner):
    from sinelab.data import shipped_path

    path = shipped_path("examples/resonance.toml")
    (plan,) = load_config(path).plans()
    lo, hi = plan.estimate_s()
    result = ok(invoke(runner, "plan", path))
    assert len(parse_plan_rows(result.stdout)) == 60
    m = re.search(r"estimated measurement time: (.+?) to (.+?) \(excitation time; adaptive",
                  result.stdout)
    assert m, result.stdout
    assert abs(clock(m.group(1)) - lo) <= 0.5 and abs(clock(m.group(2)) - hi) <= 0.5
    assert lo < hi


def test_plan_estimate_is_the_excitation_time_of_the_run(small_config, tmp_path):
    cfg = load_config(small_config)
    est = sum(p.estimate_s()[0] for p in cfg.plans())
    stats = run_config(cfg, tmp_path / "t.h5")
    assert est == pytest.approx(stats.signal_s, rel=1e-12)


def test_plan_estimate_of_up_down_is_the_excitation_time_of_the_run(small_config, tmp_path):
    cfg = load_config(small_config)
    cfg = dataclasses.replace(cfg, direction="up-down")
    est = sum(p.estimate_s()[0] for p in cfg.plans())
    stats = run_config(cfg, tmp_path / "t.h5")
    assert est == pytest.approx(stats.signal_s, rel=1e-12)


# --------------------------------------------------------------------------------------
# demo
# --------------------------------------------------------------------------------------

def test_demo_writes_the_file_and_the_figure(runner, tmp_path):
    folder = tmp_path / "demo"
    result = ok(invoke(runner, "demo", "-o", folder))
    h5, png = folder / "demo.h5", folder / "demo-bode.png"
    assert sorted(p.name for p in folder.iterdir()) == ["demo-bode.png", "demo.h5"]
    ds = read_sweep(h5)
    assert ds.name == "demo" and ds.status == "complete" and len(ds) == 120
    assert_png(png)
    m = re.search(r"largest deviation from the exact response: (\S+) dB, (\S+) deg",
                  result.stdout)
    assert m, result.stdout
    assert float(m.group(1)) < 0.05 and float(m.group(2)) < 0.5  # with 1e-5 V of noise


# --------------------------------------------------------------------------------------
# refusals: nothing is created, nothing existing is touched
# --------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def precious(tmp_path_factory):
    """Bytes of a real sinelab file, measured once for the module."""
    folder = tmp_path_factory.mktemp("precious")
    cfg = folder / "p.toml"
    cfg.write_text(textwrap.dedent("""
        name = "precious"
        [instrument]
        kind = "sim:lti"
        sample_rate_hz = 8000.0
        numerator = [628.3185307179587]
        denominator = [1.0, 628.3185307179587]
        [excitation]
        channel = "x"
        amplitude = 0.5
        [frequencies]
        list_hz = [50.0, 500.0]
        [settling]
        mode = "fixed"
        [responses]
        H = "y/x"
    """))
    run_config(load_config(cfg), folder / "p.h5")
    return (folder / "p.h5").read_bytes()


@pytest.mark.parametrize("changes, stage, words", bad_params())
def test_bad_config_through_the_cli(runner, small_config, tmp_path, precious, changes, stage,
                                    words):
    bad = tmp_path / "bad.toml"
    bad.write_text(edit(small_config, *changes))
    out = tmp_path / "new.h5"
    line = assert_refused(invoke(runner, "run", bad, "-o", out), *words)
    assert not out.exists()
    existing = tmp_path / "existing.h5"
    existing.write_bytes(precious)
    before = listing(tmp_path)
    for flag in ("--force", "--append"):
        assert assert_refused(invoke(runner, "run", bad, "-o", existing, flag)) == line, flag
        assert listing(tmp_path) == before, flag
    if stage == "load":  # `sweep plan` refuses what the config itself refuses
        assert assert_refused(invoke(runner, "plan", bad)) == line


def test_bad_inputs_without_a_config_file(runner, small_config, tmp_path, precious):
    existing = tmp_path / "existing.h5"
    existing.write_bytes(precious)
    before = listing(tmp_path)
    missing = tmp_path / "nope.toml"
    assert_refused(invoke(runner, "run", missing, "-o", tmp_path / "new.h5"), str(missing),
                   "no such config file")
    assert_refused(invoke(runner, "run", missing, "-o", existing, "--force"), "no such")
    assert_refused(invoke(runner, "plan", missing), "no such config file")
    # the arguments swapped: an HDF5 file given as the config
    assert_refused(invoke(runner, "run", existing, "-o", tmp_path / "new.h5"), str(existing),
                   "not a UTF-8 text")
    assert_refused(invoke(runner, "run", tmp_path, "-o", tmp_path / "new.h5"), "cannot read")
    assert listing(tmp_path) == before


def test_existing_output_needs_force(runner, small_config, tmp_path, precious):
    existing = tmp_path / "existing.h5"
    existing.write_bytes(precious)
    assert_refused(invoke(runner, "run", small_config, "-o", existing), str(existing), "exists",
                   "--force")
    assert existing.read_bytes() == precious
    # a file that is not sinelab's is refused the same way, and kept
    notes = tmp_path / "notes.txt"
    notes.write_text("precious")
    assert_refused(invoke(runner, "run", small_config, "-o", notes), "exists")
    assert notes.read_text() == "precious"
    # --force replaces it
    ok(invoke(runner, "run", small_config, "-o", existing, "--force", "-q"))
    assert [d.name for d in read_sweeps(existing)] == ["lowpass"]


def test_output_that_is_a_folder_is_refused(runner, small_config, tmp_path):
    folder = tmp_path / "results"
    folder.mkdir()
    (folder / "keep.txt").write_text("keep")
    for flags in ([], ["--force"], ["--append"]):
        assert_refused(invoke(runner, "run", small_config, "-o", folder, *flags), str(folder))
    assert listing(folder) == {"keep.txt": b"keep"}


def test_output_in_a_missing_folder_is_refused(runner, small_config, tmp_path):
    assert_refused(invoke(runner, "run", small_config, "-o", tmp_path / "no" / "out.h5"),
                   "out.h5")
    assert not (tmp_path / "no").exists()


def test_append_and_force_exclude_each_other(runner, small_config, tmp_path):
    result = invoke(runner, "run", small_config, "-o", tmp_path / "o.h5", "--append", "--force")
    assert result.exit_code == 2 and "exclude each other" in result.stderr
    assert not (tmp_path / "o.h5").exists()


def test_append_adds_a_sweep_and_refuses_a_duplicate(runner, small_config, tmp_path, precious):
    out = tmp_path / "both.h5"
    out.write_bytes(precious)
    ok(invoke(runner, "run", small_config, "-o", out, "--append", "-q"))
    assert [d.name for d in read_sweeps(out)] == ["precious", "lowpass"]
    assert len(read_sweep(out, "precious")) == 2 and len(read_sweep(out, "lowpass")) == 8
    lines = ok(invoke(runner, "show", out)).stdout.strip().splitlines()
    assert [ln.split()[0] for ln in lines] == ["precious", "lowpass"]
    before = out.read_bytes()
    assert_refused(invoke(runner, "run", small_config, "-o", out, "--append"),
                   "already holds sweep 'lowpass'")
    assert out.read_bytes() == before
    # appending to a file that is not sinelab's is refused and leaves it alone
    notes = tmp_path / "notes.h5"
    notes.write_text("not hdf5")
    assert_refused(invoke(runner, "run", small_config, "-o", notes, "--append"), str(notes))
    assert notes.read_text() == "not hdf5"


def test_append_up_down_refuses_either_name(runner, small_config, tmp_path, up_down):
    before = up_down.read_bytes()
    cfg = tmp_path / "ud2.toml"
    cfg.write_text(edit(small_config, ("points = 8", 'points = 4\ndirection = "up-down"')))
    assert_refused(invoke(runner, "run", cfg, "-o", up_down, "--append"), "'lowpass-down'")
    assert up_down.read_bytes() == before


@pytest.mark.parametrize("command", ["show", "export", "plot"])
def test_reading_commands_refuse_bad_files(runner, tmp_path, command):
    extra = {"show": [], "export": ["-o", tmp_path / "x.csv"], "plot": ["-o", tmp_path / "x.png"]}
    missing = tmp_path / "missing.h5"
    text = tmp_path / "text.h5"
    text.write_text("hello")
    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as f:
        f["a"] = 1
    before = listing(tmp_path)
    assert_refused(invoke(runner, command, missing, *extra[command]), str(missing), "no such file")
    assert_refused(invoke(runner, command, text, *extra[command]), str(text), "HDF5")
    assert_refused(invoke(runner, command, other, *extra[command]), str(other),
                   "not a sinelab file")
    assert listing(tmp_path) == before


def test_export_refusals_write_nothing(runner, measured, tmp_path):
    out, _ = measured
    before = listing(tmp_path)
    assert_refused(invoke(runner, "export", out, "-o", tmp_path / "no" / "x.csv"), "no")
    assert_refused(invoke(runner, "export", out, "-o", tmp_path / "x.csv", "--sweep", "nope"),
                   "'nope'", "sweeps: lowpass")
    assert listing(tmp_path) == before


def test_ctrl_c_keeps_the_completed_points_and_exits_130(runner, small_config, tmp_path,
                                                         monkeypatch):
    original = Progress.__call__

    def interrupted(self, plan, point, k, signal_s):
        original(self, plan, point, k, signal_s)
        if k == 3:
            raise KeyboardInterrupt

    monkeypatch.setattr(Progress, "__call__", interrupted)
    out = tmp_path / "cut.h5"
    result = invoke(runner, "run", small_config, "-o", out)
    assert result.exit_code == 130
    assert "Traceback" not in result.output
    assert f"interrupted: kept lowpass: 3 points (partial) in {out}" in result.stderr
    ds = read_sweep(out)
    assert ds.status == "partial" and len(ds) == 3
    np.testing.assert_array_equal(ds.frequency_hz, np.geomspace(10.0, 1000.0, 8)[:3])
