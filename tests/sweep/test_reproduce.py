"""The Heertjes (2006) reproduction pipeline, run small (12 campaign points, 5 dropout
points), each result checked against an independent truth with a stated tolerance."""

from __future__ import annotations

import math
import shutil

import h5py
import numpy as np
import pytest

from sinelab.data.dropout_store import read_dropout
from sinelab.data.errors import ConfigError
from sinelab.data.store import read_sweep
from sinelab.data.timeseries import read_simulation
from sinelab.sweep.workflows.reproduce import (FILES, SIMULATIONS, df_error_phasor,
                                               reproduction_simulations, run_heertjes2006)
from sinelab.identify.stability import margins
from sinelab.sweep.campaign.output import read_campaign_index

POINTS, DROPOUT_POINTS = 12, 5


def _run(out, **kw):
    events = []
    rep = run_heertjes2006(out, jobs=2, points=POINTS, dropout_points=DROPOUT_POINTS,
                           progress=lambda stage, info: events.append((stage, info["event"])),
                           **kw)
    return rep, events


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce") / "heertjes2006"   # created by the call
    rep, events = _run(out)
    return out, rep, events


def test_files_are_written_and_read_back_with_the_projects_readers(small):
    out, rep, events = small
    assert rep.files == {k: out / v for k, v in FILES.items()}
    idx = read_campaign_index(rep.files["campaign"])
    assert len(set(idx["variant"])) == 8 and set(idx["status"]) == {"complete"}
    assert list(idx["points"]) == [POINTS] * 8
    for sweep in idx["sweep"]:
        for name in (sweep, f"{sweep}-pred"):
            ds = read_sweep(rep.files["campaign"], name)
            assert len(ds) == POINTS and ds.status == "complete"
    ds = read_dropout(rep.files["dropout"])
    assert len(ds) == DROPOUT_POINTS and all(lv.measured for lv in ds.levels.values())
    assert set(ds.levels) == {"nominal", "low_gain", "high_gain"}
    assert rep.records == tuple(SIMULATIONS)
    sims = reproduction_simulations()
    for name in rep.records:
        ts = read_simulation(rep.files["timeseries"], name)
        # the whole record of its config (the black dots: 6 ms, the 40 Hz records: 0.2 s)
        assert "e" in ts.channels
        assert len(ts) == round(sims[name].scenario.duration_s * 90_000) >= 540
    assert rep.reused == {"campaign": False, "dropout": False, "timeseries": False}
    stages = [s for s, e in events if e == "finished"]
    assert stages == ["campaign", "dropout", "simulate", "analyse", "done"]
    assert set(rep.wall_s) == {"campaign", "dropout", "simulate", "analyse", "total"}
    keys = [t.key for t in rep.numbers]
    assert len(keys) == len(set(keys))


def test_extra_effort_is_the_ratio_of_the_measured_controllers_read_with_h5py(small):
    """Truth: C = o/e from the stored channel phasors (plain h5py), at the lowest
    frequency; the same numbers, so equal to 1e-9 dB."""
    _, rep, _ = small
    with h5py.File(rep.files["campaign"], "r") as f:
        c = {}
        for name in ("linear-low-3mN", "linear-high-3mN"):
            g = f["sweeps"][name]
            k = int(np.argmin(g["frequency_hz"][()]))
            c[name] = g["channels/o/phasor"][k, 0] / g["channels/e/phasor"][k, 0]
            f_low = g["frequency_hz"][k]
    want = 20 * math.log10(abs(c["linear-high-3mN"] / c["linear-low-3mN"]))
    row = rep.number("extra-effort-measured")
    assert row.reproduced == pytest.approx(want, abs=1e-9)
    assert f"{f_low:.3g} Hz" in row.quantity
    assert row.paper_value == pytest.approx(20 * math.log10(11.0))
    # the prediction of the linear limits is the measurement's, to < 0.01 dB
    assert rep.number("extra-effort-predicted").reproduced == pytest.approx(want, abs=0.01)


def test_predicted_margins_are_margins_of_the_pred_sweeps(small):
    """Truth: ``margins()`` on the OL of the stored -pred sweeps (exact: same data)."""
    _, rep, _ = small
    for tag, sweep in (("low", "linear-low-3mN-pred"), ("high", "linear-high-3mN-pred")):
        ds = read_sweep(rep.files["campaign"], sweep)
        m = margins(ds.frequency_hz, ds.response("OL").value)
        assert rep.number(f"bandwidth-{tag}-predicted").reproduced == pytest.approx(
            m.crossover_hz, rel=1e-12)
        assert rep.number(f"phase-margin-{tag}-predicted").reproduced == pytest.approx(
            m.phase_margin_deg, rel=1e-12)
        assert rep.number(f"gain-margin-{tag}-predicted").reproduced == pytest.approx(
            m.gain_margin_db, rel=1e-12)


def test_table_i_matches_the_model_file(small):
    """Truth: the design note's Table I (34.8, 33.7, 32.5, 29.0, 22.9, 11.1 deg, given to
    0.1 deg): within 0.2 deg; gain margins 7.2 and 7.0 dB (0.1 dB digits) within 0.1 dB."""
    _, rep, _ = small
    assert [r.alpha for r in rep.table_i] == [0, 1, 2, 5, 10, 20]
    for r in rep.table_i:
        assert abs(r.phase_margin_deg - r.reconstruction_phase_margin_deg) <= 0.2, r
    by = {r.alpha: r for r in rep.table_i}
    assert abs(by[0].phase_margin_deg - 34.8) <= 0.2 and abs(by[10].phase_margin_deg - 22.9) <= 0.2
    assert abs(by[0].gain_margin_db - 7.2) <= 0.1 and abs(by[10].gain_margin_db - 7.0) <= 0.1
    assert by[0].paper_phase_margin_deg == 35 and math.isnan(by[1].paper_phase_margin_deg)
    # the model rows do not depend on the (coarse) measurement: they all agree
    assert all(t.agrees for t in rep.numbers if t.source == "model")


def test_dropout_rows_are_the_ratios_stored_in_the_file(small):
    """Truth: i_drop_measured of the nominal drive over the low-gain limit, read with
    h5py, at the grid frequency nearest 50 Hz (exact)."""
    _, rep, _ = small
    with h5py.File(rep.files["dropout"], "r") as f:
        g = f["dropout/cd-dropout"]
        fr = g["frequency_hz"][()]
        k = int(np.argmin(np.abs(np.log(fr / 50.0))))
        want = g["i_drop_measured"][k] / g["low_gain/i_drop_measured"][k]
    row = rep.number("dropout-improvement-50hz-measured")
    assert row.reproduced == pytest.approx(want, rel=1e-12)
    assert fr[k] == pytest.approx(50.0)     # 5 points from 12.5 Hz: x4 steps
    assert row.agrees   # the paper's "at most 6x near 50 Hz", within 10 %


def test_df_phase_reference_is_exact_on_a_linear_drive():
    """Truth: a simulation of the low-gain limit (alpha = 0, no nonlinearity acting):
    the DF phasor is then the exact linear response, so the sinusoid over the record's
    time axis matches the simulated e(t) to numerical precision (1e-9 of the amplitude;
    one sample of timing error at 40 Hz would be 3e-3)."""
    from dataclasses import replace

    from sinelab.sweep.simulate import simulate

    cfg = reproduction_simulations()["40hz-1mN"]
    lin = replace(cfg, instrument=dict(cfg.instrument, alpha=0.0))
    ts = simulate(lin)
    z = df_error_phasor(lin.instrument, lin.scenario.amplitude, 40.0)
    e_df = np.imag(z * np.exp(2j * np.pi * 40.0 * ts.time_s))
    assert np.max(np.abs(ts.channel("e") - e_df)) <= 1e-9 * abs(z)


def test_fig9_df_sinusoid_lies_on_the_simulated_1mN_record(small):
    """At 1 mN the DF amplitude is 20.8 nm, 4 % above the dead zone (20 nm): the dead
    zone clips only the peaks (D = 0.1, 1 % of alpha), so the DF is nearly exact there.
    Truth: the simulated e(t) in the file. Tolerances: fundamental amplitude 1.5 %, phase
    2 deg (the DF's own error: 0.5 %, 0.9 deg), every sample within 5 % of the amplitude
    (adds the peaks' harmonics: 2.9 %). A wrong phase reference (sign, cosine for sine)
    would miss by 100 % or more."""
    _, rep, _ = small
    t, e_df = rep.df_40hz["40hz-1mN"]
    ts = read_simulation(rep.files["timeseries"], "40hz-1mN")
    np.testing.assert_array_equal(t, ts.time_s)
    e = ts.channel("e")
    z = rep.df_40hz_phasor_m["40hz-1mN"]
    assert 20e-9 < abs(z) < 21e-9
    w = 2 * np.pi * 40.0
    a, b = np.linalg.lstsq(np.column_stack([np.sin(w * t), np.cos(w * t)]), e, rcond=None)[0]
    sim = complex(a, b)     # e = Im(sim exp(j w t)); 0.2 s = 8 whole periods
    assert abs(sim) == pytest.approx(abs(z), rel=0.015)
    assert abs(np.degrees(np.angle(sim / z))) <= 2.0
    assert np.max(np.abs(e - e_df)) <= 0.05 * abs(z)
    assert set(rep.df_40hz) == {"40hz-1mN", "40hz-3mN", "40hz-9mN"}


def test_a_second_call_reuses_the_files_and_force_redoes_them(small, tmp_path):
    out, first, _ = small
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)    # copy2: the mtimes are kept
    mtimes = {k: (copy / v).stat().st_mtime_ns for k, v in FILES.items()}
    rep, events = _run(copy)
    assert rep.reused == {"campaign": True, "dropout": True, "timeseries": True}
    assert {k: (copy / v).stat().st_mtime_ns for k, v in FILES.items()} == mtimes
    assert [s for s, e in events if e == "reused"] == ["campaign", "dropout", "simulate"]
    assert rep.wall_s["campaign"] < 0.2 * first.wall_s["campaign"]
    assert [t.reproduced for t in rep.numbers] == [t.reproduced for t in first.numbers]
    rep, events = _run(copy, force=True)
    assert rep.reused == {"campaign": False, "dropout": False, "timeseries": False}
    assert all((copy / v).stat().st_mtime_ns > mtimes[k] for k, v in FILES.items())
    assert ("campaign", "sweep-done") in events
    # deterministic simulator: the redone numbers are the same
    assert [t.reproduced for t in rep.numbers] == pytest.approx(
        [t.reproduced for t in first.numbers], rel=1e-9)


def test_an_interrupted_campaign_is_resumed_from_its_journal(small, tmp_path):
    """The output gone but the journal kept (a kill before the first rebuild): resumed,
    nothing measured again (no sweep starts), the same numbers."""
    out, first, _ = small
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    (copy / FILES["campaign"]).unlink()
    rep, events = _run(copy)
    assert rep.reused == {"campaign": False, "dropout": True, "timeseries": True}
    campaign = [e for s, e in events if s == "campaign"]
    assert campaign[0] == "resume" and "sweep-start" not in campaign
    assert [t.reproduced for t in rep.numbers] == [t.reproduced for t in first.numbers]


def test_files_of_other_settings_are_refused_without_force(small):
    out, _, _ = small
    with pytest.raises(ConfigError, match="force=True") as exc:
        run_heertjes2006(out, points=POINTS + 1, dropout_points=DROPOUT_POINTS)
    assert "\n" not in str(exc.value) and "heertjes2006.h5" in str(exc.value)


@pytest.mark.parametrize("key", ["points", "dropout_points"])
@pytest.mark.parametrize("bad", [0, -1, 2.5, 1, True, "12"])
def test_bad_points_are_refused_before_anything_is_written(tmp_path, key, bad):
    out = tmp_path / "never"
    with pytest.raises(ConfigError) as exc:
        run_heertjes2006(out, **{key: bad})
    msg = str(exc.value)
    assert msg.startswith(f"{key} = ") and "\n" not in msg
    assert not out.exists()


@pytest.mark.parametrize("bad", [0, 1.5])
def test_bad_jobs_are_refused(tmp_path, bad):
    with pytest.raises(ConfigError, match=r"^jobs = "):
        run_heertjes2006(tmp_path / "never", jobs=bad)


# --------------------------------------------------------------------------------------
# `sweep reproduce heertjes2006`: the report of the paper
# --------------------------------------------------------------------------------------

def test_sweep_reproduce_writes_the_papers_report(small, tmp_path):
    """The command on the small run's folder reuses its files (the same settings) and
    writes a report with a text per paper figure and the tables of the reproduction."""
    import html as html_mod
    import re

    from click.testing import CliRunner

    from sinelab.sweep.cli.app import main

    out, rep, _ = small
    res = CliRunner().invoke(main, ["reproduce", "heertjes2006", "-o", str(out), "--points",
                                    str(POINTS)])
    # the dropout points follow --points in the CLI: a different setting from the fixture's
    # 5, refused without --force, with one line and exit 2
    last = res.stderr.strip().splitlines()[-1]
    assert res.exit_code == 2 and last.startswith("error: ") and "--force" in last
    assert "force=True" not in last   # the library's parameter, named by the CLI's flag
    assert "Traceback" not in res.output
    d = tmp_path / "paper"
    res = CliRunner().invoke(main, ["reproduce", "heertjes2006", "-o", str(d), "--points",
                                    str(POINTS)])
    assert res.exit_code == 0, (res.output, res.exception)
    assert f"quick run with {POINTS} points: not the paper's grid" in res.stdout
    text = html_mod.unescape((d / "report.html").read_text())
    for fig in ("Paper Fig. 6", "Paper Fig. 10", "Paper Fig. 11", "Paper Fig. 12",
                "Paper Figs. 13-14", "Paper Fig. 15", "Paper Fig. 16", "Paper Figs. 7 and 9",
                "Paper Table I"):
        assert fig in text, fig
    # every reproduced number is in the targets table, with its full value
    again = run_heertjes2006(d, points=POINTS, dropout_points=POINTS)
    assert all(again.reused.values())
    cells = re.findall(r'<table id="table-targets">(.*?)</table>', text, re.S)[0]
    values = [float(v) for v in re.findall(r'data-value="([^"]+)"', cells)]
    assert values == [t.reproduced for t in again.numbers]
    t1 = re.findall(r'<table id="table-table-i">(.*?)</table>', text, re.S)[0]
    pms = [float(v) for v in re.findall(r'<tr><td data-value="[^"]+">[^<]*</td>'
                                        r'<td data-value="[^"]+">[^<]*</td>'
                                        r'<td data-value="([^"]+)"', t1)]
    assert pms == [r.phase_margin_deg for r in again.table_i]
    # Fig. 9: the describing-function response drawn over each 40 Hz record
    for name in ("40hz-1mN", "40hz-3mN", "40hz-9mN"):
        assert re.search(rf'<figure id="fig-time-{name}" data-measured="4" data-predicted="1"',
                         text)


@pytest.mark.parametrize("args, words", [
    (["reproduce", "nosuchpaper", "-o", "x"], ["nosuchpaper"]),
    (["reproduce", "heertjes2006", "-o", "missing/x"], ["--output-dir", "does not exist"]),
    (["reproduce", "heertjes2006", "-o", "x", "--points", "1"], ["--points 1:"]),
])
def test_sweep_reproduce_bad_input(tmp_path, monkeypatch, args, words):
    from click.testing import CliRunner

    from sinelab.sweep.cli.app import main

    monkeypatch.chdir(tmp_path)
    res = CliRunner().invoke(main, args)
    assert res.exit_code == 2, res.output
    assert all(w in res.stderr for w in words), res.stderr
    assert "Traceback" not in res.output
    assert not (tmp_path / "x" / "report.html").exists()
