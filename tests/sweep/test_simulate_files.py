"""``sweep simulate``'s outputs: the time-series file, its plot and the CLI.

Truths: the values written (an HDF5 round trip is exact) and the layout of
:mod:`sinelab.data.timeseries`, read with plain h5py; the figure's panels and units;
the CLI contract: exit 0 and both files, or one line ``error: ...``, exit 2, no file.
The scenarios themselves are tested against the continuous model in test_simulate.py.
"""

from __future__ import annotations

import json
import math
import textwrap
from pathlib import Path

import h5py
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sinelab.data.errors import ConfigError, StoreError
from sinelab.data.store import Store, read_sweep
from sinelab.data.timeseries import (TimeSeries, read_simulation, simulation_summaries,
                                     write_simulation)

from test_cli import PNG_SIGNATURE, assert_refused, invoke, listing, ok, runner  # noqa: F401
from test_simulate import LTI, SHOCK, cd, run


# --------------------------------------------------------------------------------------
# the file
# --------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def shock_ts():
    return run(cd(10.0), **dict(SHOCK, amplitude=0.02, width_s=5e-4))  # track loss


def test_round_trip_is_exact_and_the_layout_is_documented(shock_ts, tmp_path):
    ts = shock_ts
    assert ts.flags["track_loss"].any()
    path = tmp_path / "s.h5"
    write_simulation(path, ts)
    back = read_simulation(path)
    assert back.name == ts.name and list(back.channels) == list(ts.channels)
    np.testing.assert_array_equal(back.time_s, ts.time_s)
    for ch in ts.channels:
        np.testing.assert_array_equal(back.channels[ch], ts.channels[ch])
    assert back.units == ts.units
    assert set(back.flags) == set(ts.flags) == {"saturated", "track_loss"}
    for f in ts.flags:
        np.testing.assert_array_equal(back.flags[f], ts.flags[f])
    for key, value in ts.metadata.items():
        assert back.metadata[key] == value, key
    assert back.metadata["kind"] == "simulation"
    assert back.first_flagged_s() == ts.first_flagged_s()
    with h5py.File(path, "r") as f:
        assert f.attrs["format"] == "sinelab" and f.attrs["format_version"] == 1
        g = f["simulations/t"]
        assert g.attrs["kind"] == "simulation" and g.attrs["scenario_kind"] == "shock"
        assert json.loads(g.attrs["scenario"]) == ts.scenario
        assert json.loads(g.attrs["instrument_json"])["kind"] == "sim:cd-drive"
        assert g.attrs["config_toml"] == ts.metadata["config_toml"]
        for key in ("software_version", "created_utc"):
            assert isinstance(g.attrs[key], str) and g.attrs[key]
        assert g["time_s"].dtype == np.float64 and g["time_s"].attrs["units"] == "s"
        assert g["time_s"].shape == (len(ts),)
        for ch, unit in ts.units.items():
            assert g[f"channels/{ch}"].dtype == np.float64
            assert g[f"channels/{ch}"].attrs["units"] == unit
        assert g["channels/e"].attrs["units"] == "m" and g["channels/i"].attrs["units"] == "N"
        assert g["flags/track_loss"].dtype == bool
        assert g["flags"].attrs["resolution_samples"] == 1
        first = g["flags/track_loss"].attrs["first_s"]
        assert first == ts.time_s[np.argmax(ts.flags["track_loss"])]
        assert math.isnan(g["flags/saturated"].attrs["first_s"])


names = st.from_regex(r"[A-Za-z0-9_.\-]{1,12}", fullmatch=True).filter(
    lambda n: n not in (".", ".."))


@settings(max_examples=25, deadline=None)
@given(n=st.integers(1, 50), chans=st.lists(names, min_size=1, max_size=4, unique=True),
       seed=st.integers(0, 2**32 - 1), name=names,
       unit=st.text(st.characters(blacklist_characters="\x00", blacklist_categories=("Cs",)),
                    max_size=5))
def test_round_trip_of_any_time_series(tmp_path_factory, n, chans, seed, name, unit):
    rng = np.random.default_rng(seed)
    ts = TimeSeries(name=name, time_s=np.arange(n) / 1000.0 + rng.uniform(-1, 1),
                    channels={c: rng.standard_normal(n) * 10.0 ** rng.integers(-12, 6)
                              for c in chans},
                    units={c: unit for c in chans},
                    flags={"f": rng.random(n) < 0.3},
                    metadata={"sample_rate_hz": 1000.0, "scenario": {"kind": "sine", "x": [1, 2]},
                              "note": "ü", "nested": {"a": None}})
    path = tmp_path_factory.mktemp("rt") / "x.h5"
    write_simulation(path, ts)
    back = read_simulation(path, name)
    np.testing.assert_array_equal(back.time_s, ts.time_s)
    assert list(back.channels) == chans
    for c in chans:
        np.testing.assert_array_equal(back.channels[c], ts.channels[c])
    assert back.units == ts.units
    np.testing.assert_array_equal(back.flags["f"], ts.flags["f"])
    for key in ("sample_rate_hz", "scenario", "note", "nested"):
        assert back.metadata[key] == ts.metadata[key]


def test_time_series_refuses_inconsistent_arrays():
    for bad in (".", "..", "a/b", ""):  # not one HDF5 path component
        with pytest.raises(ConfigError, match="name"):
            TimeSeries(bad, np.arange(3.0), {}, {})
        with pytest.raises(ConfigError, match="channel"):
            TimeSeries("x", np.arange(3.0), {bad: np.zeros(3)}, {bad: "m"})
    with pytest.raises(ConfigError, match="NUL"):
        TimeSeries("x", np.arange(3.0), {"e": np.zeros(3)}, {"e": "m\x00"})
    with pytest.raises(ConfigError, match="'e'"):
        TimeSeries("x", np.arange(3.0), {"e": np.zeros(4)}, {"e": "m"})
    with pytest.raises(ConfigError, match="units"):
        TimeSeries("x", np.arange(3.0), {"e": np.zeros(3)}, {})
    with pytest.raises(ConfigError, match="increasing"):
        TimeSeries("x", np.zeros(3), {}, {})
    with pytest.raises(ConfigError, match="bool"):
        TimeSeries("x", np.arange(3.0), {}, {}, flags={"f": np.zeros(3)})
    ts = TimeSeries("x", np.arange(3.0), {"e": np.zeros(3)}, {"e": "m"})
    with pytest.raises(ValueError):
        ts.channels["e"][0] = 1.0  # read-only


def test_write_refuses_existing_files_and_name_clashes(shock_ts, tmp_path):
    path = tmp_path / "s.h5"
    write_simulation(path, shock_ts)
    before = path.read_bytes()
    with pytest.raises(StoreError, match="exists"):
        write_simulation(path, shock_ts)
    with pytest.raises(StoreError, match="already holds simulation 't'"):
        write_simulation(path, shock_ts, append=True)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.h5"]  # no temporary left
    with pytest.raises(StoreError, match="does not exist"):
        write_simulation(tmp_path / "no" / "s.h5", shock_ts)
    write_simulation(path, shock_ts, overwrite=True)
    assert read_simulation(path).name == "t"


def test_store_reads_files_with_simulations_and_sweeps(shock_ts, small_config, tmp_path):
    from sinelab.sweep.config import load_config
    from sinelab.sweep.measure import run_config

    path = tmp_path / "both.h5"
    run_config(load_config(small_config), path)
    other = TimeSeries("second", shock_ts.time_s, dict(shock_ts.channels), shock_ts.units,
                       metadata=dict(shock_ts.metadata))
    write_simulation(path, shock_ts, append=True)
    write_simulation(path, other, append=True)
    assert len(read_sweep(path)) == 8  # the sweep is untouched
    with Store(path, "r") as s:
        assert s.names() == ["lowpass"]
        rows = simulation_summaries(s.file)
    assert [r["name"] for r in rows] == ["t", "second"]
    assert rows[0]["scenario_kind"] == "shock" and rows[0]["samples"] == len(shock_ts)
    assert rows[0]["duration_s"] == pytest.approx(0.03)
    assert set(rows[0]["flags_fired"]) == {"track_loss"} and rows[1]["flags_fired"] == {}
    with pytest.raises(StoreError, match="holds 2 simulations"):
        read_simulation(path)
    assert read_simulation(path, "second").name == "second"
    # a file that holds only simulations (no /sweeps group) is a sinelab file too
    only = tmp_path / "only.h5"
    write_simulation(only, shock_ts)
    with h5py.File(only, "a") as f:
        del f["sweeps"]
    with Store(only, "r") as s:
        assert s.names() == [] and s.summaries() == []
    assert read_simulation(only).name == "t"
    with Store(only, "a") as s:  # opens for appending too
        assert "sweeps" not in s.file and s.names() == []


# --------------------------------------------------------------------------------------
# the plot
# --------------------------------------------------------------------------------------

def test_time_series_plot_has_one_panel_per_channel_with_units(shock_ts):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from sinelab.identify.report.plots import time_series

    axes = time_series(shock_ts, ["i", "e"])
    try:
        assert len(axes) == 2
        assert axes[0].get_ylabel() == "i [mN]" and axes[1].get_ylabel() == "e [nm]"
        assert axes[1].get_xlabel() == "time [ms]"
        x, y = axes[1].lines[0].get_data()
        np.testing.assert_allclose(x, shock_ts.time_s * 1e3)
        np.testing.assert_allclose(y, shock_ts.channels["e"] * 1e9)
        labels = axes[0].get_legend_handles_labels()[1]
        assert "pulse" in labels and "track_loss" in labels
    finally:
        plt.close(axes[0].figure)
    with pytest.raises(ConfigError, match="'nope'"):
        time_series(shock_ts, ["nope"])


# --------------------------------------------------------------------------------------
# the CLI
# --------------------------------------------------------------------------------------

def write(tmp_path: Path, text: str, name: str = "sim.toml") -> Path:
    p = tmp_path / name
    p.write_text(textwrap.dedent(text))
    return p


SHOCK_TOML = """\
name = "kick"
[instrument]
kind = "sim:cd-drive"
[scenario]
kind = "shock"
amplitude = 0.01
width_s = 1e-3
start_s = 2e-3
duration_s = 0.01
record = ["i", "e"]
"""


def test_simulate_writes_the_file_and_the_png(runner, tmp_path):
    cfg = write(tmp_path, SHOCK_TOML)
    out = tmp_path / "kick.h5"
    result = ok(invoke(runner, "simulate", cfg, "-o", out))
    png = tmp_path / "kick.png"
    assert result.stdout.strip() == (
        f"wrote simulation kick (shock, 0.01 s, 900 samples at 90000 Hz; channels i, e) to "
        f"{out} and {png}; flags: none")
    assert png.read_bytes()[:8] == PNG_SIGNATURE and png.stat().st_size > 10_000
    ts = read_simulation(out)
    assert list(ts.channels) == ["i", "e"] and len(ts) == 900
    assert ts.metadata["config_toml"] == cfg.read_text()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["kick.h5", "kick.png", "sim.toml"]
    line = ok(invoke(runner, "show", out)).stdout.strip()
    assert line.split()[:3] == ["kick", "simulation", "shock"]
    assert "0.01 s (900 samples at 90000 Hz)" in line
    assert "channels: i, e" in line and "flags: none" in line


def test_simulate_plot_option_and_append_to_a_sweep_file(runner, tmp_path, small_config):
    sweeps = tmp_path / "both.h5"
    ok(invoke(runner, "run", small_config, "-o", sweeps, "-q"))
    cfg = write(tmp_path, SHOCK_TOML.replace("amplitude = 0.01", "amplitude = 0.03"))
    svg = tmp_path / "fig.svg"
    result = ok(invoke(runner, "simulate", cfg, "-o", sweeps, "--append", "--plot", svg))
    assert "flags: track_loss from 2." in result.stdout
    assert svg.read_text().lstrip().startswith("<?xml")
    lines = ok(invoke(runner, "show", sweeps)).stdout.strip().splitlines()
    assert [ln.split()[:2] for ln in lines] == [["lowpass", "measurement"],
                                                ["kick", "simulation"]]
    assert "flags: track_loss (from 2." in lines[1]
    assert len(read_sweep(sweeps)) == 8


def test_simulate_refusals_write_nothing(runner, tmp_path):
    cfg = write(tmp_path, SHOCK_TOML)
    lti = write(tmp_path, LTI + 'kind = "black-dot"\nduration_s = 0.01\nstart_s = 0.002\n',
                "lti.toml")
    bad = write(tmp_path, SHOCK_TOML.replace("width_s = 1e-3", "width_s = -1e-3"), "bad.toml")
    existing = tmp_path / "existing.h5"
    existing.write_bytes(b"precious")
    out = tmp_path / "out.h5"
    before = listing(tmp_path)
    cases = [
        ((bad, "-o", out), ["scenario.width_s = -0.001"]),
        ((lti, "-o", out), ["black-dot", "no gated signal"]),
        ((tmp_path / "missing.toml", "-o", out), ["missing.toml", "no such config file"]),
        ((cfg, "-o", out, "--plot", tmp_path / "fig.txt"), ["--plot", ".png"]),
        ((cfg, "-o", out, "--plot", tmp_path / "no" / "fig.png"), ["--plot", "does not exist"]),
        ((cfg, "-o", tmp_path / "no" / "out.h5"), ["does not exist"]),
        ((cfg, "-o", existing), ["exists", "--force"]),
        ((cfg, "-o", existing, "--append"), ["not an HDF5 file"]),
        ((cfg, "-o", tmp_path / "o.png", "--plot", tmp_path / "o.png"), ["HDF5 output"]),
    ]
    for args, words in cases:
        assert_refused(invoke(runner, "simulate", *args), *words)
    assert listing(tmp_path) == before
    result = invoke(runner, "simulate", cfg, "-o", out, "--append", "--force")
    assert result.exit_code == 2 and "exclude each other" in result.output
    assert listing(tmp_path) == before


def test_simulate_is_listed_in_help(runner):
    assert "simulate" in ok(invoke(runner, "--help")).stdout
    assert ok(invoke(runner, "simulate", "-h")).stdout.startswith("Usage:")


def test_an_appended_simulation_without_plot_keeps_the_first_image(runner, tmp_path):
    """The overwrite rules (sinelab.sweep.cli): the first simulation into OUT.h5 draws
    OUT.png; a second one appended without --plot draws OUT-NAME.png and leaves OUT.png
    byte for byte as it was."""
    out = tmp_path / "sims.h5"
    first = write(tmp_path, SHOCK_TOML)
    ok(invoke(runner, "simulate", first, "-o", out))
    png = tmp_path / "sims.png"
    before = png.read_bytes()
    second = write(tmp_path, SHOCK_TOML.replace('name = "kick"', 'name = "kick2"')
                   .replace("amplitude = 0.01", "amplitude = 0.02"), "second.toml")
    result = ok(invoke(runner, "simulate", second, "-o", out, "--append"))
    assert png.read_bytes() == before
    other = tmp_path / "sims-kick2.png"
    assert other.read_bytes()[:8] == PNG_SIGNATURE and str(other) in result.stdout
