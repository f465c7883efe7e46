"""Sweep configs: the shipped examples parse to what their TOML says; bad input is refused.

Truths: the TOML text itself (read independently with ``tomllib``), the defaults and the
meaning of each key documented in :mod:`sinelab.sweep.config`, and closed forms of the
frequency grids (a constant ratio for log spacing, a constant step for linear spacing).
Every refusal is a :class:`ConfigError` whose message names the key and the value.

``BAD_CASES`` is shared with ``test_cli.py``, which runs the same cases through the CLI.
"""

from __future__ import annotations

import json
import re
import tomllib
from importlib import resources

import numpy as np
import pytest

from sinelab.data import shipped_path
from sinelab.data.errors import ConfigError, SinelabError
from sinelab.instruments import open_instrument
from sinelab.sweep.config import load_config, parse_config
from sinelab.sweep.measure import run_config

# --------------------------------------------------------------------------------------
# the shipped examples
# --------------------------------------------------------------------------------------

# sweep configs only: a config with a [scenario] table is a time-domain simulation
# (sweep simulate; tested in test_simulate.py), one with [dropout] a dropout study
# (sweep dropout; tested in test_dropout.py)
EXAMPLES = sorted(p.name for p in resources.files("sinelab.data").joinpath("examples").iterdir()
                  if p.name.endswith(".toml")
                  and not {"scenario", "dropout"} & set(tomllib.loads(p.read_text())))

#: defaults documented in the module docstring of sinelab.sweep.config
DEFAULTS = {
    "excitation": {"ramp_periods": 10.0, "ramp_min_s": 0.0},
    "frequencies": {"spacing": "log", "direction": "up"},
    "settling": {"mode": "adaptive", "periods": 5.0, "min_s": 0.0, "tolerance": 1e-4,
                 "max_s": 10.0},
    "integration": {"periods": 10, "min_s": 0.0, "harmonics": 4, "blocks": 10},
}


def test_the_examples_are_shipped():
    assert {"demo.toml", "resonance.toml", "resonance-auto.toml"} <= set(EXAMPLES)


@pytest.mark.parametrize("name", EXAMPLES)
def test_shipped_example_parses_to_its_toml(name):
    path = shipped_path(f"examples/{name}")
    text = path.read_text(encoding="utf-8")
    t = tomllib.loads(text)
    cfg = load_config(path)

    assert cfg.name == t["name"]
    assert cfg.description == t.get("description", "")
    assert cfg.source == text
    assert cfg.instrument == t["instrument"]
    # the CD drive takes its sample rate from its parameter set (90 kHz)
    assert cfg.sample_rate_hz == t["instrument"].get("sample_rate_hz", 90_000.0)
    assert cfg.excitation_channel == t["excitation"]["channel"]
    assert cfg.amplitude == t["excitation"]["amplitude"]

    def value(section, key):
        return t.get(section, {}).get(key, DEFAULTS[section][key])

    assert cfg.ramp.periods == value("excitation", "ramp_periods")
    assert cfg.ramp.min_s == value("excitation", "ramp_min_s")
    for key in DEFAULTS["settling"]:
        assert getattr(cfg.settling, key) == value("settling", key), key
    for key in DEFAULTS["integration"]:
        assert getattr(cfg.integration, key) == value("integration", key), key
    assert cfg.direction == value("frequencies", "direction")

    fr = t["frequencies"]
    f = cfg.frequency_hz
    if "list_hz" in fr:
        np.testing.assert_array_equal(f, fr["list_hz"])
    else:
        start, stop, n = fr["start_hz"], fr["stop_hz"], fr["points"]
        assert f.shape == (n,) and f[0] == start and f[-1] == stop
        if value("frequencies", "spacing") == "log":
            np.testing.assert_array_equal(f, np.geomspace(start, stop, n))
            np.testing.assert_allclose(f[1:] / f[:-1], (stop / start) ** (1 / (n - 1)), rtol=1e-12)
        else:
            np.testing.assert_array_equal(f, np.linspace(start, stop, n))

    assert [(r.name, r.expression) for r in cfg.responses] == list(t["responses"].items())
    assert tomllib.loads(text) == json.loads(cfg.to_json())

    plans = cfg.plans()
    directions = ["up", "down"] if cfg.direction == "up-down" else [cfg.direction]
    assert [p.direction for p in plans] == directions
    for p in plans:
        expected = f if p.direction == "up" else f[::-1]
        np.testing.assert_array_equal(p.frequency_hz, expected)
        np.testing.assert_array_equal(p.amplitude, np.full(f.shape, t["excitation"]["amplitude"]))
        assert p.sample_rate_hz == cfg.sample_rate_hz
        assert p.excitation_channel == cfg.excitation_channel
        assert [q.index for q in p.points] == list(range(len(f)))

    if not cfg.instrument["kind"].startswith("sim:"):
        # hardware (daq, soundcard): the keys are checked before the driver or the device
        # is looked for, so opening here fails for want of the hardware, not for a bad key
        from sinelab.instruments.base import InstrumentError

        with pytest.raises((InstrumentError, ConfigError)) as info:
            open_instrument(cfg.instrument)
        msg = str(info.value)
        # whichever part of the chain is missing on this machine (fresh: no PortAudio
        # until the sound-card tests install it; no NI-DAQmx driver anywhere here)
        assert any(w in msg for w in ("NI-DAQmx", "daq extra", "instrument.device",
                                      "soundcard extra", "PortAudio library is missing",
                                      "PortAudio cannot list the devices")), msg
        return
    with open_instrument(cfg.instrument) as inst:  # the instrument keys are valid too
        assert inst.sample_rate_hz == cfg.sample_rate_hz
        expected = {"sim:lti": ["x", "y"],
                    "sim:cd-drive": ["i", "e", "o", "u", "y", "phi_in", "phi_out"],
                    "sim:loop": ["i", "e", "o", "u", "y", "phi_in", "phi_out"]}
        assert [c.name for c in inst.channels] == expected[inst.kind]


def test_shipped_path_refuses_a_missing_file():
    with pytest.raises(ConfigError, match="'examples/nope.toml'"):
        shipped_path("examples/nope.toml")


# --------------------------------------------------------------------------------------
# plans from the keys (closed forms)
# --------------------------------------------------------------------------------------

def edit(path, *changes):
    """The config text at ``path`` with each (old, new) replaced; old must occur once."""
    text = path.read_text()
    for old, new in changes:
        assert text.count(old) == 1, old
        text = text.replace(old, new)
    return text


GRID = "start_hz = 10.0\nstop_hz = 1000.0\npoints = 8"


def test_small_config_values(small_config):
    cfg = load_config(small_config)
    assert cfg.name == "lowpass" and cfg.path == small_config
    np.testing.assert_array_equal(cfg.frequency_hz, np.geomspace(10.0, 1000.0, 8))
    assert cfg.settling.mode == "fixed" and cfg.settling.periods == 20
    assert cfg.integration.periods == 10 and cfg.integration.harmonics == 2
    (plan,) = cfg.plans()
    assert plan.name == "lowpass" and len(plan.points) == 8
    for q in plan.points:
        # fixed settling of 20 periods, 10 integrated periods, in whole blocks
        assert q.settle_blocks_min == q.settle_blocks_max
        assert q.settle_blocks_min * q.periods_per_block >= 20
        assert q.integration_blocks * q.periods_per_block >= 10
        assert q.block_samples == round(q.periods_per_block * 8000.0 / q.frequency_hz)


def test_linear_spacing(small_config):
    cfg = parse_config(edit(small_config, ("points = 8", 'points = 5\nspacing = "lin"')))
    np.testing.assert_allclose(cfg.frequency_hz, [10.0, 257.5, 505.0, 752.5, 1000.0], rtol=1e-15)


def test_list_hz_and_directions(small_config):
    text = edit(small_config, (GRID, 'list_hz = [15.0, 40, 400.5]\ndirection = "up-down"'))
    cfg = parse_config(text)
    np.testing.assert_array_equal(cfg.frequency_hz, [15.0, 40.0, 400.5])
    up, down = cfg.plans()
    assert (up.name, up.direction, down.name, down.direction) == (
        "lowpass-up", "up", "lowpass-down", "down")
    np.testing.assert_array_equal(up.frequency_hz, [15.0, 40.0, 400.5])
    np.testing.assert_array_equal(down.frequency_hz, [400.5, 40.0, 15.0])
    (only,) = parse_config(text.replace('"up-down"', '"down"')).plans()
    assert only.name == "lowpass"
    np.testing.assert_array_equal(only.frequency_hz, [400.5, 40.0, 15.0])


def test_amplitude_table_is_linear_in_log_frequency(small_config):
    text = edit(small_config,
                (GRID, "list_hz = [10.0, 100.0, 1000.0]"),
                ("amplitude = 1.0", "amplitude = {frequency_hz = [10.0, 1000.0], value = [1.0, 0.2]}"))
    (plan,) = parse_config(text).plans()
    # 100 Hz is halfway between 10 and 1000 Hz in log frequency
    np.testing.assert_allclose(plan.amplitude, [1.0, 0.6, 0.2], rtol=1e-14)


def test_integer_valued_floats_are_accepted_where_integers_are_needed(small_config):
    cfg = parse_config(edit(small_config, ("harmonics = 2", "harmonics = 3.0")))
    assert cfg.integration.harmonics == 3 and isinstance(cfg.integration.harmonics, int)


# --------------------------------------------------------------------------------------
# refusals: (id, [(old, new), ...] applied to small_config, stage, words in the message)
#   "load":       load_config refuses.
#   "instrument": the config loads (the [instrument] keys belong to the backend);
#                 open_instrument refuses, and so does run_config, before writing anything.
#   "run":        the config loads and the instrument opens; run_config refuses what the
#                 instrument cannot do (check_plans), before writing anything.
# --------------------------------------------------------------------------------------

BAD_CASES = [
    ("unknown-top-level", [('name = "lowpass"', 'name = "lowpass"\ncolour = "red"')],
     "load", ["colour", "unknown key", "top level"]),
    ("unknown-excitation", [('channel = "x"', 'channel = "x"\namplitde = 2')],
     "load", ["excitation.amplitde", "unknown key", "amplitude"]),
    ("unknown-frequencies", [("points = 8", 'points = 8\nspacng = "lin"')],
     "load", ["frequencies.spacng", "unknown key", "spacing"]),
    ("unknown-settling", [('mode = "fixed"', 'mode = "fixed"\ntolerence = 1e-3')],
     "load", ["settling.tolerence", "unknown key", "tolerance"]),
    ("unknown-integration", [("harmonics = 2", "harmonics = 2\nblokcs = 3")],
     "load", ["integration.blokcs", "unknown key", "blocks"]),
    ("unknown-instrument", [("sample_rate_hz = 8000.0", "sample_rate_hz = 8000.0\nnoise = 0.1")],
     "instrument", ["instrument.noise", "unknown key", "noise_rms"]),
    ("unknown-amplitude-table",
     [("amplitude = 1.0", "amplitude = {frequency_hz = [1.0, 2000.0], values = [1.0, 0.5]}")],
     "load", ["excitation.amplitude.values", "unknown key"]),
    ("string-start", [("start_hz = 10.0", 'start_hz = "ten"')],
     "load", ["frequencies.start_hz", "'ten'", "number"]),
    ("string-settling", [("periods = 20", 'periods = "20"')],
     "load", ["settling.periods", "'20'", "number"]),
    ("string-sample-rate", [("sample_rate_hz = 8000.0", 'sample_rate_hz = "8 kHz"')],
     "load", ["instrument.sample_rate_hz", "'8 kHz'", "number"]),
    ("string-amplitude", [("amplitude = 1.0", 'amplitude = "1 V"')],
     "load", ["excitation.amplitude", "'1 V'", "number"]),
    ("string-noise", [("sample_rate_hz = 8000.0", 'sample_rate_hz = 8000.0\nnoise_rms = "lots"')],
     "instrument", ["instrument.noise_rms", "'lots'", "number"]),
    ("bool-points", [("points = 8", "points = true")],
     "load", ["frequencies.points", "True", "integer"]),
    ("float-harmonics", [("harmonics = 2", "harmonics = 2.5")],
     "load", ["integration.harmonics", "2.5", "integer"]),
    ("negative-start", [("start_hz = 10.0", "start_hz = -5.0")],
     "load", ["frequencies.start_hz", "-5.0", "> 0"]),
    ("negative-list", [(GRID, "list_hz = [-5.0, 10.0]")],
     "load", ["frequencies.list_hz", "-5.0", "> 0"]),
    ("zero-sample-rate", [("sample_rate_hz = 8000.0", "sample_rate_hz = 0")],
     "load", ["instrument.sample_rate_hz", "= 0", "> 0"]),
    ("negative-amplitude", [("amplitude = 1.0", "amplitude = -1.0")],
     "load", ["excitation.amplitude", "-1.0", "> 0"]),
    ("negative-delay", [("sample_rate_hz = 8000.0", "sample_rate_hz = 8000.0\ndelay_s = -1e-3")],
     "instrument", ["instrument.delay_s", "-0.001", ">= 0"]),
    ("stop-below-start", [("stop_hz = 1000.0", "stop_hz = 5.0")],
     "load", ["frequencies.stop_hz", "5.0", "start_hz"]),
    ("non-monotonic-list", [(GRID, "list_hz = [10.0, 30.0, 20.0]")],
     "load", ["frequencies.list_hz", "30", "20", "increasing"]),
    ("list-and-grid", [("points = 8", "points = 8\nlist_hz = [10.0, 20.0]")],
     "load", ["frequencies.list_hz", "start_hz"]),
    ("above-nyquist-margin", [("stop_hz = 1000.0", "stop_hz = 4000.0")],
     "load", ["4000", "sample_rate_hz"]),
    ("amplitude-table-short",
     [("amplitude = 1.0", "amplitude = {frequency_hz = [20.0, 1000.0], value = [1.0, 0.5]}")],
     "load", ["excitation.amplitude", "20..1000", "10..1000"]),
    ("bad-choice", [("points = 8", 'points = 8\ndirection = "sideways"')],
     "load", ["frequencies.direction", "'sideways'", "up-down"]),
    ("bad-name", [('name = "lowpass"', 'name = "low pass"')],
     "load", ["name", "'low pass'"]),
    ("missing-name", [('name = "lowpass"\n', "")], "load", ["name", "missing"]),
    ("missing-instrument",
     [("[instrument]\nkind", "[instrumentx]\nkind")], "load", ["instrument", "missing"]),
    ("missing-channel", [('channel = "x"\n', "")], "load", ["excitation.channel", "missing"]),
    ("missing-numerator", [("numerator = [628.3185307179587]\n", "")],
     "instrument", ["instrument.numerator", "missing"]),
    ("invalid-toml", [("points = 8", "points = = 8")], "load", ["not valid TOML", "line"]),
    ("bad-response", [('H = "y/x"', 'H = "y*x"')], "load", ["responses.H", "'y*x'", "ratio"]),
    ("response-not-a-string", [('H = "y/x"', "H = 3")], "load", ["responses.H", "3"]),
    ("response-channel", [('H = "y/x"', 'H = "z/x"')],
     "run", ["responses.H", "'z/x'", "'z'", "channels: x, y"]),
    ("excitation-channel", [('channel = "x"', 'channel = "y"')],
     "run", ["excitation.channel", "'y'", "'x'"]),
    ("above-full-scale", [("sample_rate_hz = 8000.0", "sample_rate_hz = 8000.0\nfull_scale = 0.5")],
     "run", ["excitation.amplitude", "1 V", "full scale 0.5"]),
    ("unknown-kind", [('kind = "sim:lti"', 'kind = "sim:nope"')],
     "load", ["instrument.kind", "'sim:nope'", "'sim:lti'"]),
    ("unstable-system", [("denominator = [1.0, 628.3185307179587]", "denominator = [1.0, -628.3]")],
     "instrument", ["instrument.denominator", "628.3", "stable"]),
]

#: message defects found outside the files these tests may change (reported): the refusal
#: and its key and value are right, but the message shows numpy reprs
MESSAGE_BUGS: dict[str, str] = {}


def bad_params(mark_message_bugs: bool = False) -> list:
    """BAD_CASES as pytest params (changes, stage, words)."""
    return [pytest.param(changes, stage, words, id=case_id,
                         marks=[pytest.mark.xfail(strict=True, reason=MESSAGE_BUGS[case_id])]
                         if mark_message_bugs and case_id in MESSAGE_BUGS else [])
            for case_id, changes, stage, words in BAD_CASES]


def refusal(small_config, tmp_path, changes, stage) -> ConfigError:
    """Apply ``changes`` and return the ConfigError, checking the stage that refuses it."""
    path = tmp_path / "bad.toml"
    path.write_text(edit(small_config, *changes))
    out = tmp_path / "out.h5"
    if stage == "load":
        with pytest.raises(ConfigError) as info:
            load_config(path)
    else:
        cfg = load_config(path)
        if stage == "instrument":
            with pytest.raises(ConfigError) as direct:
                open_instrument(cfg.instrument)
        else:
            with open_instrument(cfg.instrument):
                pass
        with pytest.raises(ConfigError) as info:
            run_config(cfg, out)
        if stage == "instrument":
            assert str(direct.value) == str(info.value)
    assert not out.exists()
    if "TOML" in str(info.value):
        assert str(path) in str(info.value)
    return info.value


@pytest.mark.parametrize("changes, stage, words", bad_params())
def test_bad_config_is_refused_naming_key_and_value(small_config, tmp_path, changes, stage,
                                                     words):
    exc = refusal(small_config, tmp_path, changes, stage)
    assert isinstance(exc, ValueError) and isinstance(exc, SinelabError)
    msg = str(exc)
    assert "\n" not in msg, msg
    for w in words:
        assert w in msg, (w, msg)


@pytest.mark.parametrize("changes, stage, words", bad_params(mark_message_bugs=True))
def test_bad_config_message_shows_plain_values(small_config, tmp_path, changes, stage, words):
    msg = str(refusal(small_config, tmp_path, changes, stage))
    assert not re.search(r"np\.\w+\(|array\(|dtype", msg), msg


def test_missing_config_file(tmp_path):
    path = tmp_path / "nope.toml"
    with pytest.raises(ConfigError, match="no such config file") as info:
        load_config(path)
    assert str(path) in str(info.value)


def test_config_path_that_is_a_folder(tmp_path):
    with pytest.raises(ConfigError, match="cannot read") as info:
        load_config(tmp_path)
    assert str(tmp_path) in str(info.value)


def test_binary_file_as_config(tmp_path):
    """An HDF5 file given where the config belongs (arguments swapped) is a ConfigError."""
    path = tmp_path / "out.h5"
    path.write_bytes(b"\x89HDF\r\n\x1a\n" + bytes(range(256)))
    with pytest.raises(ConfigError, match="not a UTF-8 text") as info:
        load_config(path)
    assert str(path) in str(info.value)


def test_config_error_is_raised_before_the_output_is_touched(small_config, tmp_path):
    """A refusal at run time leaves an existing output file byte for byte unchanged."""
    good = load_config(small_config)
    out = tmp_path / "keep.h5"
    run_config(good, out)
    before = out.read_bytes()
    bad = parse_config(edit(small_config, ('H = "y/x"', 'H = "z/x"')))
    for kw in ({}, {"overwrite": True}, {"append": True}):
        with pytest.raises(ConfigError):
            run_config(bad, out, **kw)
        assert out.read_bytes() == before, kw
