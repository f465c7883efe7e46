"""Logging (the ``"sinelab"`` logger) and the ``-v`` / ``-q`` options of every command.

Truths: what the file holds, read with plain h5py (points, frequencies, settled, flags,
the noise floor's length); the stream-fault repeats the engine counted, from an
instrument that raises the fault on chosen calls (tests/support/spy.py); the points a
closed-form response's auto resolution inserted; and, for the library's silence, a
fresh interpreter's stderr.
"""

from __future__ import annotations

import logging
import math
import re
import subprocess
import sys
import textwrap

import click
import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from sinelab.sweep.cli.app import main

#: a sim:lti resonance (100 Hz, zeta 0.01) with noise, 8 points, settling too short for
#: most of them (fixed, 2 periods): WARNING lines to log
CONFIG = """\
name = "res"
[instrument]
kind = "sim:lti"
sample_rate_hz = 10000.0
numerator = [394784.1760435743]
denominator = [1.0, 12.566370614359172, 394784.1760435743]
noise_rms = 1e-4
seed = 3
[excitation]
channel = "x"
amplitude = {amplitude}
{level}
[frequencies]
start_hz = 50.0
stop_hz = 200.0
points = 8
[settling]
mode = "fixed"
periods = 2
tolerance = 1e-4
[integration]
periods = 10
harmonics = 2
[responses]
H = "y/x"
"""
#: a level no point below 90 or above 110 Hz reaches under the 1.0 cap (|H| < 5 there)
LEVEL = """[excitation.level]
channel = "y"
target = 5.0
max_amplitude = 1.0
tolerance = 0.01"""

LINE = re.compile(r"^\d\d:\d\d:\d\d (DEBUG|INFO|WARNING|ERROR) (sinelab\.[\w.]+): (.*)$")


@pytest.fixture
def config(tmp_path):
    p = tmp_path / "res.toml"
    p.write_text(CONFIG.format(amplitude=1.0, level=""))
    return p


@pytest.fixture
def runner():
    return CliRunner()


def invoke(runner, *args):
    return runner.invoke(main, [str(a) for a in args])


def log_lines(stderr: str) -> list[tuple[str, str, str]]:
    return [m.groups() for m in map(LINE.match, stderr.splitlines()) if m]


def file_truth(path) -> dict:
    with h5py.File(path, "r") as f:
        g = f["sweeps/res"]
        n = int(g.attrs["points_written"])
        return {"status": str(g.attrs["status"]), "n": n,
                "f": g["frequency_hz"][:n], "settled": g["diagnostics/settled"][:n],
                "flags": {k: g["diagnostics/flags"][k][:n] for k in g["diagnostics/flags"]},
                "floor_samples": int(g["noise_floor"].attrs["samples"]),
                "floor_s": float(g["noise_floor"].attrs["duration_s"])}


# --------------------------------------------------------------------------------------
# -v, -vv
# --------------------------------------------------------------------------------------

def test_v_logs_the_run_at_info(runner, config, tmp_path):
    out = tmp_path / "out.h5"
    r = invoke(runner, "run", config, "-o", out, "-v")
    assert r.exit_code == 0, r.output
    t = file_truth(out)
    lines = log_lines(r.stderr)
    levels = {lv for lv, _, _ in lines}
    assert levels == {"INFO", "WARNING"}                        # no DEBUG at -v
    text = [msg for _, _, msg in lines]
    floor = next(m for m in text if m.startswith("noise floor recorded"))
    got = re.match(r"noise floor recorded: ([0-9.]+) s \((\d+) samples at 10000 Hz\)", floor)
    assert int(got.group(2)) == t["floor_samples"]
    assert float(got.group(1)) == pytest.approx(t["floor_s"], rel=1e-3)
    assert "res: sweep up, 8 planned points, 50..200 Hz" in text
    unsettled = int(np.count_nonzero(~t["settled"]))
    assert 1 <= unsettled < t["n"]
    assert f"res: sweep complete, {t['n']} points, {unsettled} unsettled" in text
    # a WARNING per unsettled point, at its frequency
    warned = [float(m.group(1)) for m in
              (re.match(r"res: point \d+ at ([0-9.e+]+) Hz not settled", msg) for msg in text)
              if m]
    np.testing.assert_allclose(warned, t["f"][~t["settled"]], rtol=1e-5)
    # the command's own lines are still there
    assert r.stdout.startswith(f"wrote res to {out}: 8 points, {unsettled} unsettled")


def test_vv_logs_every_point_at_debug(runner, config, tmp_path):
    out = tmp_path / "out.h5"
    r = invoke(runner, "run", config, "-o", out, "-vv")
    assert r.exit_code == 0, r.output
    t = file_truth(out)
    points = [re.match(r"res: point (\d+) at ([0-9.e+]+) Hz: settled (True|False), "
                       r"transient ([0-9.e+-]+|nan)", msg)
              for lv, name, msg in log_lines(r.stderr) if lv == "DEBUG"]
    points = [m for m in points if m]
    assert [int(m.group(1)) for m in points] == list(range(1, t["n"] + 1))
    np.testing.assert_allclose([float(m.group(2)) for m in points], t["f"], rtol=1e-5)
    assert [m.group(3) == "True" for m in points] == list(t["settled"])


def test_group_level_options_count_too(runner, config, tmp_path):
    r = invoke(runner, "-v", "run", config, "-o", tmp_path / "a.h5")
    assert r.exit_code == 0 and any("noise floor recorded" in m for _, _, m in
                                    log_lines(r.stderr))
    r = invoke(runner, "-v", "run", config, "-o", tmp_path / "b.h5", "-v")   # -v -v: DEBUG
    assert r.exit_code == 0 and "DEBUG" in {lv for lv, _, _ in log_lines(r.stderr)}
    r = invoke(runner, "-q", "run", config, "-o", tmp_path / "c.h5", "-q")   # -q -q: -qq
    assert r.exit_code == 0 and r.stdout == "" and r.stderr == ""
    assert file_truth(tmp_path / "c.h5")["status"] == "complete"


def test_the_logger_is_left_as_it_was(runner, config, tmp_path):
    logger = logging.getLogger("sinelab")
    before = (list(logger.handlers), logger.level)
    assert any(isinstance(h, logging.NullHandler) for h in logger.handlers)
    assert invoke(runner, "run", config, "-o", tmp_path / "o.h5", "-vv").exit_code == 0
    assert (list(logger.handlers), logger.level) == before
    # and without -v nothing is logged on stderr: the command's own lines only
    r = invoke(runner, "run", config, "-o", tmp_path / "p.h5")
    assert r.exit_code == 0 and log_lines(r.stderr) == []
    assert r.stderr.startswith("res: recording the noise floor first")


# --------------------------------------------------------------------------------------
# -q, -qq
# --------------------------------------------------------------------------------------

def test_q_drops_progress_and_qq_everything_but_errors(runner, config, tmp_path):
    r = invoke(runner, "run", config, "-o", tmp_path / "q.h5", "-q")
    assert r.exit_code == 0 and r.stderr == ""                  # no progress, no floor note
    assert r.stdout.startswith("wrote res to")                  # the result line stays
    out = tmp_path / "qq.h5"
    r = invoke(runner, "run", config, "-o", out, "-qq")
    assert r.exit_code == 0 and r.stdout == "" and r.stderr == ""
    t = file_truth(out)
    assert t["status"] == "complete" and t["n"] == 8
    # an error still shows, as one line, with status 2
    r = invoke(runner, "run", config, "-o", out, "-qq")
    assert r.exit_code == 2 and r.stdout == ""
    assert r.stderr.startswith("error:") and "exists" in r.stderr and \
        len(r.stderr.strip().splitlines()) == 1


def test_qq_silences_commands_without_progress_too(runner, config, tmp_path):
    out = tmp_path / "o.h5"
    assert invoke(runner, "run", config, "-o", out, "-q").exit_code == 0
    shown = invoke(runner, "show", out)
    assert shown.exit_code == 0 and shown.stdout.startswith("res ")
    for args in (("show", out), ("plan", config), ("export", out, "-o", tmp_path / "o.csv")):
        r = invoke(runner, *args, "-qq")
        assert r.exit_code == 0 and r.stdout == "" and r.stderr == "", (args, r.output)
    assert (tmp_path / "o.csv").read_text().startswith("frequency_hz")


def test_v_and_q_exclude_each_other(runner, config, tmp_path):
    r = invoke(runner, "run", config, "-o", tmp_path / "x.h5", "-v", "-q")
    assert r.exit_code == 2 and "-v/--verbose and -q/--quiet exclude each other" in r.stderr
    assert not (tmp_path / "x.h5").exists()


def test_every_command_takes_v_and_q(runner):
    commands = main.commands
    assert len(commands) >= 15
    for name, command in commands.items():
        opts = {o for p in command.params if isinstance(p, click.Option) for o in p.opts}
        assert {"-v", "--verbose", "-q", "--quiet"} <= opts, name
        r = invoke(runner, name, "--help")
        assert r.exit_code == 0, name
        assert re.search(r"^\s+-v, --verbose\s", r.stdout, re.M), name
        assert re.search(r"^\s+-q, --quiet\s", r.stdout, re.M), name
    r = invoke(runner, "--help")
    assert re.search(r"^\s+-v, --verbose\s", r.stdout, re.M)


# --------------------------------------------------------------------------------------
# the library's own logging
# --------------------------------------------------------------------------------------

def test_the_library_prints_nothing_unless_logging_is_configured(config, tmp_path):
    """A measurement with unsettled points logs WARNINGs; with the NullHandler on
    "sinelab" Python's last-resort handler does not print them."""
    code = textwrap.dedent(f"""
        from sinelab.sweep.config import load_config
        from sinelab.sweep.measure import run_config
        stats = run_config(load_config({str(config)!r}), {str(tmp_path / 'lib.h5')!r})
        print(stats.unsettled)
    """)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr == ""
    assert int(proc.stdout) >= 1          # there were warnings to print


def test_level_not_reached_is_a_warning_per_flagged_point(runner, tmp_path):
    cfg = tmp_path / "lvl.toml"
    cfg.write_text(CONFIG.format(amplitude=0.5, level=LEVEL))
    out = tmp_path / "lvl.h5"
    r = invoke(runner, "run", cfg, "-o", out, "-v")
    assert r.exit_code == 0, r.output
    t = file_truth(out)
    flagged = t["flags"]["level_unreached"]
    assert 1 <= flagged.sum() < t["n"]                 # the resonance's top reaches it
    warned = [re.match(r"res: point \d+ at ([0-9.e+]+) Hz: level not reached \(at the cap 1\)"
                       r": \|y\| = ([0-9.e+-]+), target 5", m)
              for lv, _, m in log_lines(r.stderr) if lv == "WARNING"]
    warned = [m for m in warned if m]
    np.testing.assert_allclose([float(m.group(1)) for m in warned], t["f"][flagged], rtol=1e-5)
    assert all(float(m.group(2)) < 5.0 * 0.99 for m in warned)


def test_stream_fault_repeats_are_warnings(caplog):
    """An instrument raising a stream fault (input_overflow, a repeat flag) on chosen
    calls: one WARNING per repeat, as many as the engine counted and stored."""
    from spy import Spy

    from sinelab.data.frf import ResponseSpec
    from sinelab.instruments import open_instrument
    from sinelab.sweep.plan import (Integration, Settling, frequency_grid, make_plans,
                                    ramp_blocks_for)
    from sinelab.sweep.scheduler import Engine

    from sinks import ListSink

    inner = open_instrument({"kind": "sim:lti", "sample_rate_hz": 10000.0,
                             "numerator": [628.3185307179587],
                             "denominator": [1.0, 628.3185307179587]})
    plans = make_plans(name="lp", sample_rate_hz=10000.0, excitation_channel="x",
                       frequency_hz=frequency_grid(start_hz=20, stop_hz=500, points=6),
                       amplitude=1.0, settling=Settling(mode="fixed", periods=5,
                                                       noise_floor_s=0.0),
                       integration=Integration(periods=5, harmonics=1))
    # a fixed-settling point plays in one call, after the ramp-in's calls (one a block):
    # the first point faults twice in a row, the third once
    first = ramp_blocks_for(plans[0].ramp, plans[0].points[0]) + 1
    inst = Spy(inner, fault_calls={first, first + 1, first + 4})
    sink = ListSink()
    with caplog.at_level(logging.DEBUG, logger="sinelab"):
        stats = Engine(inst, (ResponseSpec("H", "y/x"),)).run(plans, sink)
    repeats = [r for r in caplog.records if r.levelno == logging.WARNING
               and "stream fault (input_overflow), measuring it again" in r.getMessage()]
    stored = [p.extra["repeats"] for p in sink.points["lp"]]
    assert stored == [2, 0, 1, 0, 0, 0]
    assert len(repeats) == stats.repeats == sum(stored)
    assert all(r.name == "sinelab.sweep.scheduler" for r in repeats)
    debug = [r for r in caplog.records if r.levelno == logging.DEBUG]
    assert len(debug) == len(sink.points["lp"]) == 6      # the stored points, once each


def test_auto_resolution_logs_its_passes(caplog):
    """Auto resolution of a closed-form resonance (100 Hz, zeta 0.01): the points the
    passes say they split are the points inserted, and the last line says when it ends."""
    from sinelab.sweep.plan import Resolution
    from sinelab.sweep.resolution import place

    wn, zeta = 2 * math.pi * 100.0, 0.01

    def evaluate(f):
        s = 2j * math.pi * f
        return np.array([wn * wn / (s * s + 2 * zeta * wn * s + wn * wn)]), np.zeros(1)

    res = Resolution(mode="auto", max_step_db=1.0, max_step_deg=10.0, min_step_ratio=1.001,
                     max_points=400)
    with caplog.at_level(logging.INFO, logger="sinelab.sweep.resolution"):
        freqs, marks = place(np.geomspace(10, 1000, 30), res, evaluate)
    msgs = [r.getMessage() for r in caplog.records if r.name == "sinelab.sweep.resolution"]
    passes = [re.match(r"auto resolution pass (\d+): splitting (\d+) of (\d+) intervals", m)
              for m in msgs]
    passes = [m for m in passes if m]
    assert [int(m.group(1)) for m in passes] == list(range(1, len(passes) + 1))
    assert len(passes) >= 2
    assert sum(int(m.group(2)) for m in passes) == marks.count("inserted") > 0
    assert msgs[-1] == (f"auto resolution: done after {len(passes)} refinement pass(es), "
                        f"{len(freqs)} points")


def test_sound_card_latency_and_clipping_are_logged(dut, runner, tmp_path):
    """A sound card (PortAudio on the tests' JACK server, its DUT amplifying channel 1 by
    10 and clipping at full scale): the latency it measured at open is logged at INFO as
    the file's instrument description has it; each clipped point is a WARNING, at the
    frequencies the file flags; the clipped blocks are counted when it closes."""
    import json

    dut.configure(gain=10.0, clip=1.0)
    cfg = tmp_path / "card.toml"
    cfg.write_text(textwrap.dedent("""
        name = "card"
        [instrument]
        kind = "soundcard"
        device = "dut"
        sample_rate_hz = 48000.0
        output = 1
        loopback_output = 2
        reference = "ref"
        freewheel = true
        [instrument.inputs]
        y = 1
        ref = 2
        [excitation]
        channel = "out"
        amplitude = 0.3
        [frequencies]
        start_hz = 200.0
        stop_hz = 5000.0
        points = 8
        [integration]
        periods = 10
        [responses]
        H = "y/ref"
        """))
    out = tmp_path / "card.h5"
    r = invoke(runner, "run", cfg, "-o", out, "-v")
    assert r.exit_code == 0, r.output
    with h5py.File(out, "r") as f:
        g = f["sweeps/card"]
        desc = json.loads(g.attrs["instrument_json"])
        freq = g["frequency_hz"][()]
        clipped = g["diagnostics/flags/clipped"][()]
    lines = log_lines(r.stderr)
    latency = [re.search(r"round-trip latency (\d+) samples .*answer the excitation (\d+) "
                         r"samples earlier", m) for lv, name, m in lines
               if lv == "INFO" and name == "sinelab.instruments.soundcard"]
    latency = [m for m in latency if m]
    assert len(latency) == 1
    assert int(latency[0].group(1)) == desc["latency_samples"] == 256   # one JACK period
    assert int(latency[0].group(2)) == desc["record_delay_samples"]
    assert clipped.any() and not clipped.all()
    warned = [float(m.group(1)) for m in
              (re.match(r"card: point \d+ at ([0-9.e+]+) Hz flagged clipped", msg)
               for lv, _, msg in lines if lv == "WARNING") if m]
    np.testing.assert_allclose(warned, freq[clipped], rtol=1e-5)
    closing = [re.search(r"(\d+) clipped blocks while open", m) for _, _, m in lines]
    closing = [m for m in closing if m]
    assert len(closing) == 1 and int(closing[0].group(1)) >= clipped.sum()
