"""Issue 19's rough edges of the commands, each checked as a user meets it."""

from __future__ import annotations

import h5py
import numpy as np
from click.testing import CliRunner

from sinelab.data import shipped_path
from sinelab.sweep.cli.app import main


def test_predicting_a_linear_system_reports_one_solution_per_point(tmp_path):
    """`sweep predict resonance.toml` (sim:lti, no nonlinearity): a linear system has one
    response at each frequency, so no point has "several solutions (jumps)" (the zero
    describing function balances at every amplitude, which used to count as many); the
    hardening loop's jump region still has three (tests/identify/test_describing.py)."""
    out = tmp_path / "pred.h5"
    r = CliRunner().invoke(main, ["predict", str(shipped_path("examples/resonance.toml")),
                                  "-o", str(out)])
    assert r.exit_code == 0, r.output
    assert "several solutions" not in r.output, r.output
    with h5py.File(out, "r") as f:
        (g,) = f["sweeps"].values()
        assert np.all(g["diagnostics/solutions"][()] == 1)


def test_a_dead_zone_fit_on_a_campaign_takes_its_start_from_the_command_line(tmp_path):
    """A campaign of the drive at alpha = 0 and 10: a dead-zone fit of all its sweeps
    starts from the first sweep's alpha = 0 and is refused, the message naming --start;
    `--start alpha=5,delta=2e-8` with `--sweep` given twice (the alpha = 10 sweeps) finds
    the simulated truth (alpha = 10, delta = 20 nm) within its 95 % intervals, widened to
    1 % for the model's own discretisation."""
    import re

    from sinelab.sweep.campaign.run import run_campaign
    from sinelab.sweep.campaign.spec import load_campaign

    camp = tmp_path / "levels.toml"
    base = shipped_path("examples/cd-nominal-3mN.toml").as_posix()
    camp.write_text(f'name = "lv"\nbase = "{base}"\n[grid]\n'
                    '"excitation.amplitude" = [1e-3, 9e-3]\n"instrument.alpha" = [0.0, 10.0]\n'
                    '"frequencies.points" = [24]\n')
    out = tmp_path / "lv.h5"
    run_campaign(load_campaign(camp), out)
    runner = CliRunner()
    r = runner.invoke(main, ["fit", str(out), "--free", "alpha,delta", "-o",
                             str(tmp_path / "a.toml")])
    assert r.exit_code == 2 and "--start" in r.output, r.output
    assert len(r.output.strip().splitlines()) == 1, r.output
    names = ["amplitude-0.001_alpha-10_points-24", "amplitude-0.009_alpha-10_points-24"]
    r = runner.invoke(main, ["fit", str(out), "--free", "alpha,delta", "--start",
                             "alpha=5,delta=2e-8", "-o", str(tmp_path / "b.toml"),
                             *sum((["--sweep", n] for n in names), [])])
    assert r.exit_code == 0, r.output
    assert "of 2 sweep(s)" in r.output, r.output
    rows = {m[0]: (float(m[1]), float(m[2]), float(m[3])) for m in re.findall(
        r"^(alpha|delta)\s+(\S+)\s+\S+\s+\[\s*(\S+),\s*(\S+)\]", r.output, re.M)}
    for name, truth in (("alpha", 10.0), ("delta", 2e-8)):
        est, lo, hi = rows[name]
        assert lo - 0.01 * truth <= truth <= hi + 0.01 * truth, (name, rows)
    bad = runner.invoke(main, ["fit", str(out), "--free", "alpha", "--start", "alpha5",
                               "-o", str(tmp_path / "c.toml")])
    assert bad.exit_code == 2 and "NAME=VALUE" in bad.output, bad.output


def test_a_campaign_base_is_looked_for_beside_the_campaign_file(tmp_path, monkeypatch):
    """The README's campaign names `base = "cd-nominal-3mN.toml"`: written into a folder
    without that file, `sweep campaign` says where it looked (the campaign file's folder)
    and where the shipped config of that name is, in one line, exit 2, no output file;
    the shipped data/campaigns/levels.toml loads from any working directory."""
    from sinelab.sweep.campaign.spec import load_campaign

    camp = tmp_path / "levels.toml"
    camp.write_text('name = "levels"\nbase = "cd-nominal-3mN.toml"\n[grid]\n'
                    '"excitation.amplitude" = [1e-3, 3e-3]\n')
    monkeypatch.chdir(tmp_path.parent)
    r = CliRunner().invoke(main, ["campaign", str(camp), "-o", str(tmp_path / "lv.h5")])
    assert r.exit_code == 2, r.output
    line = r.output.strip()
    assert "\n" not in line and str(tmp_path.resolve()) in line, line
    assert str(shipped_path("examples/cd-nominal-3mN.toml")) in line, line
    assert not (tmp_path / "lv.h5").exists()
    shipped = load_campaign(shipped_path("campaigns/levels.toml"))
    assert len(shipped.variants) == 6


LTI = """name = "dry"
[instrument]
kind = "sim:lti"
sample_rate_hz = 48000.0
numerator = [1.0]
denominator = DEN
EXTRA
[excitation]
channel = "x"
amplitude = 0.1
[frequencies]
start_hz = 10.0
stop_hz = 1000.0
points = 10
[responses]
H = "RESP"
"""


def _config(tmp_path, den="[1.0, 10.0]", extra="", resp="y/x"):
    p = tmp_path / "dry.toml"
    p.write_text(LTI.replace("DEN", den).replace("EXTRA", extra).replace("RESP", resp))
    return p


def test_plan_refuses_what_run_refuses_with_the_same_line(tmp_path):
    """`sweep plan` is the dry run: an unknown instrument key, a wrong type, an unstable
    system and a response of a channel the instrument does not record are refused by
    `plan` with exactly the line `run` gives (exit 2), and `run` writes no file."""
    runner = CliRunner()
    cases = [dict(extra="bogus = 3"), dict(extra='noise_rms = "loud"'),
             dict(den="[1.0, -10.0]"), dict(resp="q/x")]
    for case in cases:
        cfg = _config(tmp_path, **case)
        plan = runner.invoke(main, ["plan", str(cfg)])
        run = runner.invoke(main, ["run", str(cfg), "-o", str(tmp_path / "o.h5")])
        assert plan.exit_code == run.exit_code == 2, (case, plan.output, run.output)
        assert plan.output.strip() == run.output.strip(), (case, plan.output, run.output)
        assert len(plan.output.strip().splitlines()) == 1, plan.output
        assert not (tmp_path / "o.h5").exists()
    ok = runner.invoke(main, ["plan", str(_config(tmp_path))])
    assert ok.exit_code == 0 and "10 points" in ok.output, ok.output


def test_plan_of_hardware_configs_opens_no_device(tmp_path):
    """The shipped sound-card and DAQ configs plan on a machine with neither the device
    nor its driver (their keys are checked; no stream is opened); a bad key of either is
    refused by plan."""
    runner = CliRunner()
    for name in ("soundcard-loopback.toml", "daq-example.toml"):
        r = runner.invoke(main, ["plan", str(shipped_path(f"examples/{name}"))])
        assert r.exit_code == 0, (name, r.output)
        text = shipped_path(f"examples/{name}").read_text()
        bad = tmp_path / name
        bad.write_text(text.replace("[instrument]", "[instrument]\nbogus_key = 1", 1))
        r = runner.invoke(main, ["plan", str(bad)])
        assert r.exit_code == 2 and "bogus_key" in r.output, (name, r.output)


def test_the_eta_follows_the_measured_pace_not_the_start_up(capsys):
    """A scripted run (the clock and the excitation played are given): 20 s of start-up
    before the first point (opening, compiling), then every point plays twice its planned
    excitation (adaptive settling) at 0.5 s of wall time per excitation second. From the
    second point on, the ETA is exactly the wall time the remaining points take (their
    planned time x 2 x 0.5); at the first it says "estimating" instead of a guess 20 s
    off; the last line says the run is done. Durations read as durations: 614 s is
    "10 min 14 s", never "10:14"."""
    from sinelab.sweep.cli.format import Progress, fmt_s
    from sinelab.sweep.plan import Integration, Settling, frequency_grid, make_plans

    (plan,) = make_plans(name="p", sample_rate_hz=10_000.0, excitation_channel="x",
                         frequency_hz=frequency_grid(start_hz=10.0, stop_hz=1000.0, points=12),
                         amplitude=1.0, settling=Settling(mode="fixed", periods=20,
                                                          noise_floor_s=0.0),
                         integration=Integration(periods=10, harmonics=1))
    times = [plan.point_time_s(p) for p in plan.points]
    clock = {"t": 0.0}
    prog = Progress([plan], clock=lambda: clock["t"])
    prog.tty = False
    prog.last = -1e9
    played = 0.0
    clock["t"] = 20.0
    etas = []
    for k, p in enumerate(plan.points, 1):
        played += 2 * times[k - 1]
        clock["t"] += 0.5 * 2 * times[k - 1]
        prog.last = -1e9                       # print every point
        prog(plan, p, k, played)
        etas.append(capsys.readouterr().err.strip())
    assert etas[0].endswith("ETA estimating"), etas[0]
    for k in range(2, len(times)):
        truth = sum(times[k:])                 # 2 x 0.5 x the planned time left
        assert etas[k - 1].endswith(f"ETA {fmt_s(truth)}"), (k, etas[k - 1], truth)
    assert "done in" in etas[-1] and "ETA" not in etas[-1], etas[-1]
    assert fmt_s(614) == "10 min 14 s" and fmt_s(3725) == "1 h 02 min"


def test_version_flag_show_columns_and_the_noise_limited_note(tmp_path):
    """`sweep -V` is `--version`; `sweep show` aligns its columns for names longer than
    24 characters (a campaign's); the note on noise-limited points says what they are and
    what to do about them."""
    from importlib.metadata import version

    from sinelab.sweep.cli.format import noise_limited_note
    from sinelab.sweep.scheduler import RunStats

    runner = CliRunner()
    for flag in ("-V", "--version"):
        r = runner.invoke(main, [flag])
        assert r.exit_code == 0 and r.output.strip() == f"sweep, version {version('sinelab')}"
    cfg = _config(tmp_path)
    out = tmp_path / "two.h5"
    long = "a-sweep-name-much-longer-than-twenty-four"
    text = cfg.read_text()
    for name, extra in (("dry", []), (long, ["--append"])):
        cfg.write_text(text.replace('name = "dry"', f'name = "{name}"'))
        assert runner.invoke(main, ["run", str(cfg), "-o", str(out), "-q", *extra]).exit_code == 0
    lines = runner.invoke(main, ["show", str(out)]).output.strip().splitlines()
    assert len(lines) == 2
    assert len({line.index("measurement") for line in lines}) == 1, lines
    note = noise_limited_note(RunStats(noise_limited=3, noise_limited_max=2e-4))
    assert "3 settled point(s) are noise-limited" in note
    assert "raise the excitation amplitude or integration.periods" in note


def _interrupted_run(cfg_path, out, after):
    """`run_config` of the config, interrupted (a Ctrl-C) after ``after`` points."""
    from sinelab.sweep.config import load_config
    from sinelab.sweep.measure import run_config

    def progress(plan, point, k, signal_s):
        if k == after:
            raise KeyboardInterrupt

    try:
        run_config(load_config(cfg_path), out, progress=progress)
    except KeyboardInterrupt:
        pass


def test_sweep_run_resume_continues_an_interrupted_single_sweep(tmp_path):
    """`sweep run --resume` after a Ctrl-C at point 4 of 10: the sweep is completed in
    the same file, its first 4 points kept bit for bit, the other 6 at the plan's
    frequencies and equal to an uninterrupted run's within what each claims (the settling
    tolerance of |H| plus 3 standard uncertainties: the resumed points start from rest); a second --resume has nothing to do; a changed
    config, a missing file and --resume with --force are refused in one line."""
    from sinelab.data.store import read_sweep

    runner = CliRunner()
    cfg = _config(tmp_path)
    whole = tmp_path / "whole.h5"
    assert runner.invoke(main, ["run", str(cfg), "-o", str(whole), "-q"]).exit_code == 0
    out = tmp_path / "cut.h5"
    _interrupted_run(cfg, out, 4)
    cut = read_sweep(out)
    assert cut.status == "partial" and len(cut) == 4
    r = runner.invoke(main, ["run", str(cfg), "-o", str(out), "--resume", "-q"])
    assert r.exit_code == 0 and "6 points" in r.output, r.output
    done, ref = read_sweep(out), read_sweep(whole)
    assert done.status == "complete" and len(done) == 10
    assert np.array_equal(done.frequency_hz, ref.frequency_hz)
    assert np.array_equal(done.responses["H"].value[:4], cut.responses["H"].value)
    from sinelab.sweep.config import load_config

    tol = load_config(cfg).settling.tolerance
    h, h0 = done.responses["H"], ref.responses["H"]
    bound = tol * np.abs(h0.value) + 3 * np.hypot(h.uncertainty, h0.uncertainty)
    assert np.all(np.abs(h.value - h0.value) <= bound), np.abs(h.value - h0.value) / bound
    again = runner.invoke(main, ["run", str(cfg), "-o", str(out), "--resume"])
    assert again.exit_code == 0 and "nothing to resume" in again.output, again.output
    other = _config(tmp_path, den="[1.0, 20.0]")
    for args, words in (([str(other), "-o", str(out), "--resume"], "another config"),
                        ([str(cfg), "-o", str(tmp_path / "none.h5"), "--resume"],
                         "does not exist"),
                        ([str(cfg), "-o", str(out), "--resume", "--force"], "exclude")):
        bad = runner.invoke(main, ["run", *args])
        assert bad.exit_code == 2 and words in bad.output, (args, bad.output)
        assert len(bad.output.strip().splitlines()) == 1, bad.output


def test_sweep_run_resume_of_an_auto_sweep_places_as_it_would_have(tmp_path):
    """An auto-resolution sweep (resonance-auto.toml) interrupted after 40 points and
    resumed: complete, its points placed on from the stored ones, so that its count and
    its peak agree with the uninterrupted sweep's (the count within 5 %, the peak within
    0.01 dB)."""
    from sinelab.data.store import read_sweep

    runner = CliRunner()
    src = shipped_path("examples/resonance-auto.toml")
    whole = tmp_path / "whole.h5"
    assert runner.invoke(main, ["run", str(src), "-o", str(whole), "-q"]).exit_code == 0
    out = tmp_path / "cut.h5"
    _interrupted_run(src, out, 40)
    r = runner.invoke(main, ["run", str(src), "-o", str(out), "--resume", "-q"])
    assert r.exit_code == 0, r.output
    done, ref = read_sweep(out), read_sweep(whole)
    assert done.status == "complete"
    assert abs(len(done) - len(ref)) <= 0.05 * len(ref), (len(done), len(ref))
    peak = lambda d: float(np.max(d.responses["H"].mag_db))  # noqa: E731
    assert abs(peak(done) - peak(ref)) <= 0.01, (peak(done), peak(ref))
