"""Campaign files through the CLI: refused files, resume rules, the index and ``sweep
show``, the shipped campaign, and ``predict = true``.

Truths: the CLI contract (a refused campaign is one line ``error: ...``, exit status 2,
and nothing written), the campaign files themselves (their variants, overrides and point
counts), and for predictions what ``sweep predict`` writes for the same resolved config.
The crash-safety and executor tests are in ``test_campaign.py``, whose configs and
readers these tests share.
"""

from __future__ import annotations

import importlib.util
import json
import re

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from sinelab.sweep.campaign.journal import journal_dir
from sinelab.sweep.campaign.output import read_campaign_index
from sinelab.sweep.campaign.spec import load_campaign
from sinelab.sweep.cli.app import main

from test_campaign import (DRIVE_SWEEP, LTI_SWEEP, assert_identical, file_arrays,
                           lti_campaign, write)
from test_cli import assert_refused, listing

# --------------------------------------------------------------------------------------
# (c) bad campaign files: refused before anything is measured
# --------------------------------------------------------------------------------------

@pytest.fixture
def runner():
    return CliRunner()


BAD = {
    "unknown instrument key": (
        '[grid]\n"instrument.colour" = [1.0]', ("instrument.colour", "unknown key")),
    "unknown settling key": (
        '[grid]\n"settling.speed" = [2.0]', ("settling.speed", "unknown key")),
    "empty grid list": ('[grid]\n"excitation.amplitude" = []', ("non-empty list",)),
    "empty grid": ("[grid]", ("[grid]",)),
    "grid value not a list": ('[grid]\n"instrument.alpha" = 1.0', ("non-empty list",)),
    "string amplitude": (
        '[grid]\n"excitation.amplitude" = ["big"]', ("excitation.amplitude", "'big'")),
    "string settling periods": ('[[variant]]\nname = "a"\n"settling.periods" = "ten"',
                                ("settling.periods", "'ten'")),
    "string in an instrument key": ('[grid]\n"instrument.noise_rms" = ["none"]',
                                    ("instrument.noise_rms", "'none'")),
    "override not dotted": ('[grid]\n"excitation" = [1.0]', ("dotted key",)),
    "both grid and variants": (
        '[grid]\n"instrument.alpha" = [0.0]\n[[variant]]\nname = "a"', ("[grid] or [[variant]]",)),
    "duplicate variant names": (
        '[[variant]]\nname = "a"\n[[variant]]\nname = "a"', ("'a'", "occurs twice")),
    "variant without a name": ('[[variant]]\n"instrument.alpha" = 0.0', ("variant[0]",)),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_campaign_files_are_refused_before_measuring(runner, tmp_path, case):
    body, words = BAD[case]
    write(tmp_path, "lowpass.toml", LTI_SWEEP)
    camp = write(tmp_path, "camp.toml", f'name = "bad"\nbase = "lowpass.toml"\n{body}\n')
    before = listing(tmp_path)
    out = tmp_path / "bad.h5"
    assert_refused(runner.invoke(main, ["campaign", str(camp), "-o", str(out)]), *words)
    assert listing(tmp_path) == before   # no output, no journal folder, no temporary


def test_missing_base_file_and_bad_options_are_refused(runner, tmp_path):
    camp = write(tmp_path, "camp.toml",
                 'name = "bad"\nbase = "nowhere.toml"\n[grid]\n"instrument.alpha" = [0.0]\n')
    out = tmp_path / "bad.h5"
    assert_refused(runner.invoke(main, ["campaign", str(camp), "-o", str(out)]),
                   "nowhere.toml", "no such config file")
    write(tmp_path, "lowpass.toml", LTI_SWEEP)
    camp.write_text('name = "ok"\nbase = "lowpass.toml"\n[grid]\n"excitation.amplitude" = [1.0]\n')
    before = listing(tmp_path)
    assert_refused(runner.invoke(main, ["campaign", str(camp), "-o", str(out), "--jobs", "0"]),
                   "--jobs")
    assert_refused(runner.invoke(main, ["campaign", str(camp), "-o",
                                     str(tmp_path / "no" / "x.h5")]),
                   "does not exist")
    assert_refused(runner.invoke(main, ["campaign", str(camp), "-o", str(out), "--resume"]),
                   "no campaign journal")
    assert_refused(runner.invoke(main, ["campaign", str(camp), "-o", str(out),
                                        "--executor", "dask"]), "--scheduler")
    if importlib.util.find_spec("distributed") is not None:
        assert_refused(runner.invoke(main, ["campaign", str(camp), "-o", str(out), "--executor",
                                            "dask", "--scheduler", "nonsense://x"]),
                       "--scheduler 'nonsense://x'", "cannot connect")
    assert listing(tmp_path) == before


# --------------------------------------------------------------------------------------
# (d) resume rules
# --------------------------------------------------------------------------------------

def test_resume_refuses_a_changed_campaign_and_measures_only_added_variants(runner, tmp_path):
    out = tmp_path / "levels.h5"
    camp = lti_campaign(tmp_path, {"half": 0.5, "full": 1.0})
    r = runner.invoke(main, ["campaign", str(camp), "-o", str(out), "-q"])
    assert r.exit_code == 0, r.output
    assert "2 variants measured, 0 already complete" in r.stdout
    measured = file_arrays(out)
    state = listing(tmp_path)

    # a measured variant's override changed
    lti_campaign(tmp_path, {"half": 0.6, "full": 1.0})
    assert_refused(runner.invoke(main, ["campaign", str(camp), "-o", str(out), "--resume"]),
                   "'half'", "changed since it was measured")
    # the base changed: every measured variant changed
    lti_campaign(tmp_path, {"half": 0.5, "full": 1.0})
    (tmp_path / "lowpass.toml").write_text(LTI_SWEEP.replace("periods = 20", "periods = 30"))
    assert_refused(runner.invoke(main, ["campaign", str(camp), "-o", str(out), "--resume"]),
                   "changed since it was measured", "base changed")
    # a measured variant removed
    lti_campaign(tmp_path, {"half": 0.5})
    assert_refused(runner.invoke(main, ["campaign", str(camp), "-o", str(out), "--resume"]),
                   "'full'", "no longer in the campaign")
    # without --resume or --force: refused too
    lti_campaign(tmp_path, {"half": 0.5, "full": 1.0})
    assert_refused(runner.invoke(main, ["campaign", str(camp), "-o", str(out)]),
                   "--resume", "--force")
    assert listing(tmp_path) == state   # refusals touched nothing

    # adding a variant: only it is measured, the others stay bit for bit
    lti_campaign(tmp_path, {"half": 0.5, "full": 1.0, "quarter": 0.25})
    r = runner.invoke(main, ["campaign", str(camp), "-o", str(out), "-q", "--resume"])
    assert r.exit_code == 0, r.output
    assert "1 variants measured, 2 already complete" in r.stdout
    after = file_arrays(out)
    assert sorted(after) == ["full", "half", "quarter"]
    assert_identical({k: after[k] for k in measured}, measured)
    q = after["quarter"]["arrays"]
    np.testing.assert_array_equal(q["amplitude"], 0.25)
    # a linear system: a quarter of the drive, the same response (closed form: the same
    # simulated low-pass) to 1e-9 relative
    np.testing.assert_allclose(q["responses/H/value"], after["full"]["arrays"]["responses/H/value"],
                               rtol=1e-9)
    # --force starts over
    r = runner.invoke(main, ["campaign", str(camp), "-o", str(out), "-q", "--force"])
    assert r.exit_code == 0 and "3 variants measured, 0 already complete" in r.stdout


def test_index_table_and_show(runner, tmp_path):
    write(tmp_path, "lowpass.toml", LTI_SWEEP)
    camp = write(tmp_path, "grid.toml", 'name = "grid"\nbase = "lowpass.toml"\n[grid]\n'
                 '"excitation.amplitude" = [0.5, 1.0]\n"settling.periods" = [20, 40]\n')
    out = tmp_path / "grid.h5"
    r = runner.invoke(main, ["campaign", str(camp), "-o", str(out), "-q"])
    assert r.exit_code == 0, r.output
    df = read_campaign_index(out)
    assert list(df.columns[:2]) == ["excitation.amplitude", "settling.periods"]
    assert {"variant", "sweep", "status", "points", "planned"} <= set(df.columns)
    assert len(df) == 4 and set(df["status"]) == {"complete"}
    assert list(df["points"]) == [6] * 4 and list(df["planned"]) == [6] * 4
    assert sorted(zip(df["excitation.amplitude"], df["settling.periods"])) == \
        [(0.5, 20), (0.5, 40), (1.0, 20), (1.0, 40)]
    names = ["amplitude-0.5_periods-20", "amplitude-0.5_periods-40",
             "amplitude-1_periods-20", "amplitude-1_periods-40"]
    assert sorted(df["sweep"]) == names and list(df["sweep"]) == list(df["variant"])
    with h5py.File(out, "r") as f:
        for _, row in df.iterrows():
            g = f["sweeps"][row["sweep"]]
            assert g.attrs["variant"] == row["variant"]
            assert json.loads(g.attrs["variant_overrides_json"]) == {
                "excitation.amplitude": row["excitation.amplitude"],
                "settling.periods": row["settling.periods"]}
            np.testing.assert_array_equal(g["amplitude"][()], row["excitation.amplitude"])
    shown = runner.invoke(main, ["show", str(out)])
    assert shown.exit_code == 0, shown.output
    assert shown.stdout.splitlines()[0].startswith(
        "campaign grid: 4 variants, 4 sweeps (4 complete, 0 partial, 0 pending), 24/24 "
        "points, varied: excitation.amplitude, settling.periods, predictions: no, updated 20")
    for n in names:
        assert re.search(rf"^{re.escape(n)}\s+measurement\s+complete\s+6/6", shown.stdout, re.M)


# --------------------------------------------------------------------------------------
# the shipped campaign
# --------------------------------------------------------------------------------------

def test_shipped_heertjes2006_campaign_loads():
    from sinelab.data import shipped_path

    c = load_campaign(shipped_path("campaigns/heertjes2006.toml"))
    assert c.predict and c.simulated
    got = {v.name: (v.config.instrument["alpha"], v.config.instrument["delta"],
                    v.config.amplitude) for v in c.variants}
    assert got == {
        "linear-low-3mN": (0.0, 2e-8, 0.003), "linear-high-3mN": (10.0, 0.0, 0.003),
        "nominal-1mN": (10.0, 2e-8, 0.001), "nominal-3mN": (10.0, 2e-8, 0.003),
        "nominal-9mN": (10.0, 2e-8, 0.009), "delta-1e-8-3mN": (10.0, 1e-8, 0.003),
        "delta-5e-8-3mN": (10.0, 5e-8, 0.003), "delta-1e-7-3mN": (10.0, 1e-7, 0.003)}
    assert all(len(v.config.plans()[0].points) == 80 for v in c.variants)


# --------------------------------------------------------------------------------------
# predict = true: each sweep's DF prediction stored beside it
# --------------------------------------------------------------------------------------

PREDICT_CAMPAIGN = """
name = "predicted"
base = "drive.toml"
predict = true
[grid]
"instrument.alpha" = [0.0, 10.0]
"frequencies.points" = [5]
"integration.min_s" = [0.0]
"""


def test_predict_true_stores_the_prediction_of_sweep_predict(tmp_path, runner):
    """The campaign's SWEEP-pred groups equal what ``sweep predict`` writes for the same
    resolved config (exactly: one computation), and for the linear variant (alpha = 0) the
    prediction is the measured response within the measurement's own uncertainty (3 u +
    1e-6 relative, an independent check of what was stored)."""
    from sinelab.data.store import read_sweep
    from sinelab.sweep.workflows.predictions import run_predictions

    write(tmp_path, "drive.toml", DRIVE_SWEEP)
    camp = write(tmp_path, "camp.toml", PREDICT_CAMPAIGN)
    out = tmp_path / "camp.h5"
    res = runner.invoke(main, ["campaign", str(camp), "-o", str(out), "-q"])
    assert res.exit_code == 0, (res.output, res.exception)
    c = load_campaign(camp)
    with h5py.File(out, "r") as f:
        names = sorted(f["sweeps"])
        assert all(f["sweeps"][n].attrs["kind"] == "prediction" for n in names
                   if n.endswith("-pred"))
    assert names == sorted([s for v in c.variants for s in v.sweep_names()]
                           + [f"{s}-pred" for v in c.variants for s in v.sweep_names()])
    for v in c.variants:
        alone = tmp_path / f"{v.name}-pred.h5"
        run_predictions(v.config, alone)
        for s in v.sweep_names():
            got, want = read_sweep(out, f"{s}-pred"), read_sweep(alone, s)
            for r in ("PS", "S"):
                np.testing.assert_array_equal(got.responses[r].value, want.responses[r].value)
            if v.config.instrument["alpha"] == 0.0:
                meas = read_sweep(out, s)
                for r in ("PS", "S"):
                    m, p = meas.responses[r], got.responses[r]
                    assert np.all(np.abs(m.value - p.value)
                                  <= 3 * m.uncertainty + 1e-6 * np.abs(p.value)), r


def test_predict_true_needs_a_predictor_from_python(tmp_path):
    from sinelab.data.errors import ConfigError
    from sinelab.sweep.campaign.run import run_campaign

    write(tmp_path, "drive.toml", DRIVE_SWEEP)
    c = load_campaign(write(tmp_path, "camp.toml", PREDICT_CAMPAIGN))
    with pytest.raises(ConfigError, match="predict = true needs a predictor"):
        run_campaign(c, tmp_path / "camp.h5")
    assert not (tmp_path / "camp.h5").exists()
    assert not journal_dir(tmp_path / "camp.h5").exists()
