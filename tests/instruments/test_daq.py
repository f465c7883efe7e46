"""The ``daq`` instrument (NI-DAQmx) without hardware.

Truths: the config contract (every bad key is one ConfigError line naming the key and its
value; validation needs no driver and runs before the driver is loaded), what the real
``nidaqmx`` package does on a machine without the NI-DAQmx driver (``DaqNotFoundError``,
which derives from ``nidaqmx.errors.Error``, not ``DaqError``), the CLI contract (one
``error:`` line, exit status 2, no output file) and ``sweep devices``.

The streaming code is exercised against :class:`FakeNidaqmx`, a stand-in for the parts of
the nidaqmx API that :mod:`sinelab.instruments.daq` calls. It checks the call sequence and
the bookkeeping (one clock, output started first, the lead of zeros, regeneration off,
pieces within the buffers, restarts after a stream fault, 0 V at close), with a wire from
the output to the inputs as the "device". It says nothing about how DAQmx itself behaves:
that needs a real device.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

from sinelab.data.errors import ConfigError, SinelabError
from sinelab.data.validate import parse_toml
from sinelab.instruments import daq, open_instrument
from sinelab.instruments.base import InstrumentUnavailable
from sinelab.instruments.daq import DAQ
from sinelab.instruments.daq_config import AnalogInput, AnalogOutput, DAQConfig
from sinelab.sweep.cli.app import main

EXAMPLE = Path(daq.__file__).resolve().parent.parent / "data" / "examples" / "daq-example.toml"

GOOD = """
kind = "daq"
device = "Dev1"
sample_rate_hz = 10000.0
reference = "u_mon"
lead_s = 0.01

[outputs.u]
channel = "ao0"
range_v = 10.0

[inputs.u_mon]
channel = "ai0"
range_v = 10.0
terminal = "diff"

[inputs.y]
channel = "ai1"
range_v = 1.0
terminal = "rse"
units = "m"
scale = 0.001
"""


def table(text: str = GOOD, *changes: tuple[str, str]) -> dict:
    for old, new in changes:
        assert text.count(old) == 1, old
        text = text.replace(old, new)
    return parse_toml(text)


def nidaqmx_or_skip():
    return pytest.importorskip("nidaqmx", reason="the nidaqmx package is not installed")


def driver_present() -> bool:
    try:
        import nidaqmx.system

        nidaqmx.system.System.local().driver_version  # noqa: B018
        return True
    except Exception:
        return False


# --------------------------------------------------------------------------------------
# configuration, no driver needed
# --------------------------------------------------------------------------------------

def test_good_config_validates_without_a_driver():
    cfg = DAQConfig.from_table(table())
    assert cfg.device == "Dev1" and cfg.sample_rate_hz == 10000.0 and cfg.lead_s == 0.01
    assert cfg.lead_samples == 100 and cfg.reference == "u_mon"
    assert cfg.outputs == (AnalogOutput("u", "ao0", 10.0, "V", 1.0),)
    assert cfg.inputs == (AnalogInput("u_mon", "ai0", 10.0, "diff", "V", 1.0),
                          AnalogInput("y", "ai1", 1.0, "rse", "m", 0.001))
    assert cfg.inputs[1].full_scale == pytest.approx(1e-3)
    with pytest.raises(AttributeError):
        cfg.device = "Dev2"  # frozen


def test_defaults_and_normalised_channels():
    t = table(GOOD, ('range_v = 10.0\n\n[inputs.u_mon]', '\n[inputs.u_mon]'),
              ('reference = "u_mon"\nlead_s = 0.01\n', ''), ('channel = "ao0"', 'channel = "AO0"'))
    cfg = DAQConfig.from_table(t)
    assert cfg.outputs[0] == AnalogOutput("u", "ao0", 10.0, "V", 1.0)
    assert cfg.reference is None and cfg.lead_s == 0.1


def test_the_example_config_validates():
    from sinelab.sweep.config import load_config

    cfg = load_config(EXAMPLE)
    d = DAQConfig.from_table(cfg.instrument)
    assert d.device == "Dev1" and [o.name for o in d.outputs] == ["u"]
    assert [i.name for i in d.inputs] == ["u_mon", "y"] and d.reference == "u_mon"


# (id, changes to GOOD, words the one-line message must hold: the key and the value)
BAD = [
    ("device-missing", [('device = "Dev1"\n', '')], ["instrument.device is missing"]),
    ("device-space", [('"Dev1"', '"Dev 1"')], ["instrument.device = 'Dev 1'", "sweep devices"]),
    ("device-slash", [('"Dev1"', '"Dev1/ai0"')], ["instrument.device = 'Dev1/ai0'"]),
    ("device-number", [('"Dev1"', '1')], ["instrument.device = 1"]),
    ("rate-missing", [('sample_rate_hz = 10000.0\n', '')], ["instrument.sample_rate_hz is missing"]),
    ("rate-zero", [('10000.0', '0')], ["instrument.sample_rate_hz = 0", "> 0"]),
    ("rate-negative", [('10000.0', '-5.0')], ["instrument.sample_rate_hz = -5.0"]),
    ("rate-string", [('10000.0', '"fast"')], ["instrument.sample_rate_hz = 'fast'"]),
    ("rate-huge", [('10000.0', '2e7')], ["instrument.sample_rate_hz = 20000000.0", "<= 1e+07"]),
    ("lead-zero", [('lead_s = 0.01', 'lead_s = 0')], ["instrument.lead_s = 0", "> 0"]),
    ("lead-long", [('lead_s = 0.01', 'lead_s = 60')], ["instrument.lead_s = 60", "<= 10"]),
    ("lead-sub-sample", [('lead_s = 0.01', 'lead_s = 1e-5')],
     ["instrument.lead_s = 1e-05", "one sample"]),
    ("unknown-top", [('lead_s = 0.01', 'lead_s = 0.01\ndevcie = "Dev2"')],
     ["instrument.devcie: unknown key", "device"]),
    ("reference-unknown", [('reference = "u_mon"', 'reference = "z"')],
     ["instrument.reference = 'z'", "u_mon, y"]),
    ("reference-number", [('reference = "u_mon"', 'reference = 3')],
     ["instrument.reference = 3"]),
    ("outputs-missing", [('[outputs.u]\nchannel = "ao0"\nrange_v = 10.0\n', '')],
     ["instrument.outputs is missing"]),
    ("outputs-string", [('[outputs.u]\nchannel = "ao0"\nrange_v = 10.0\n', 'outputs = "ao0"\n')],
     ["instrument.outputs = 'ao0'", "[instrument.outputs.NAME]"]),
    ("output-shorthand", [('[outputs.u]\nchannel = "ao0"\nrange_v = 10.0\n',
                           '[outputs]\nu = "ao0"\n')],
     ["instrument.outputs.u = 'ao0'", "must be a table"]),
    ("output-name", [('[outputs.u]', '[outputs.u-1]')],
     ["[instrument.outputs] name 'u-1'", "identifier"]),
    ("output-name-digit", [('[outputs.u]', '[outputs.1u]')], ["[instrument.outputs] name '1u'"]),
    ("output-channel-missing", [('channel = "ao0"\n', '')],
     ["instrument.outputs.u.channel is missing"]),
    ("output-channel-ai", [('channel = "ao0"', 'channel = "ai3"')],
     ["instrument.outputs.u.channel = 'ai3'", "'ao0'"]),
    ("output-channel-device", [('channel = "ao0"', 'channel = "Dev1/ao0"')],
     ["instrument.outputs.u.channel = 'Dev1/ao0'", "without the device"]),
    ("output-channel-number", [('channel = "ao0"', 'channel = 0')],
     ["instrument.outputs.u.channel = 0"]),
    ("output-range-zero", [('range_v = 10.0\n\n[inputs.u_mon]', 'range_v = 0\n\n[inputs.u_mon]')],
     ["instrument.outputs.u.range_v = 0", "> 0", "(V)"]),
    ("output-range-negative", [('range_v = 10.0\n\n[inputs.u_mon]',
                                'range_v = -10.0\n\n[inputs.u_mon]')],
     ["instrument.outputs.u.range_v = -10.0"]),
    ("output-range-huge", [('range_v = 10.0\n\n[inputs.u_mon]',
                            'range_v = 5000.0\n\n[inputs.u_mon]')],
     ["instrument.outputs.u.range_v = 5000.0", "<= 1000"]),
    ("output-range-bool", [('range_v = 10.0\n\n[inputs.u_mon]',
                            'range_v = true\n\n[inputs.u_mon]')],
     ["instrument.outputs.u.range_v = True"]),
    ("output-units-empty", [('range_v = 10.0\n\n[inputs.u_mon]',
                             'range_v = 10.0\nunits = ""\n\n[inputs.u_mon]')],
     ["instrument.outputs.u.units = ''"]),
    ("output-units-without-scale", [('range_v = 10.0\n\n[inputs.u_mon]',
                                     'range_v = 10.0\nunits = "A"\n\n[inputs.u_mon]')],
     ["instrument.outputs.u.units = 'A'", "needs scale"]),
    ("output-scale-zero", [('range_v = 10.0\n\n[inputs.u_mon]',
                            'range_v = 10.0\nscale = 0.0\n\n[inputs.u_mon]')],
     ["instrument.outputs.u.scale = 0.0", "nonzero"]),
    ("output-unknown-key", [('range_v = 10.0\n\n[inputs.u_mon]',
                             'range_v = 10.0\nrange = 5.0\n\n[inputs.u_mon]')],
     ["instrument.outputs.u.range: unknown key", "channel, range_v, scale, units"]),
    ("output-duplicate-channel", [('[inputs.u_mon]', '[outputs.v]\nchannel = "AO0"\n\n[inputs.u_mon]')],
     ["instrument.outputs.v.channel = 'ao0'", "already used by output 'u'"]),
    ("inputs-missing", [('[inputs.u_mon]\nchannel = "ai0"\nrange_v = 10.0\nterminal = "diff"\n', ''),
                        ('[inputs.y]\nchannel = "ai1"\nrange_v = 1.0\nterminal = "rse"\n'
                         'units = "m"\nscale = 0.001\n', ''),
                        ('reference = "u_mon"\n', '')],
     ["instrument.inputs is missing"]),
    ("inputs-empty", [('lead_s = 0.01', 'lead_s = 0.01\ninputs = {}'),
                      ('[inputs.u_mon]\nchannel = "ai0"\nrange_v = 10.0\nterminal = "diff"\n', ''),
                      ('[inputs.y]\nchannel = "ai1"\nrange_v = 1.0\nterminal = "rse"\n'
                       'units = "m"\nscale = 0.001\n', ''),
                      ('reference = "u_mon"\n', '')],
     ["instrument.inputs = {}"]),
    ("input-name", [('[inputs.y]', '[inputs."y out"]')], ["[instrument.inputs] name 'y out'"]),
    ("input-channel-ao", [('channel = "ai1"', 'channel = "ao1"')],
     ["instrument.inputs.y.channel = 'ao1'", "'ai0'"]),
    ("input-channel-duplicate", [('channel = "ai1"', 'channel = "ai0"')],
     ["instrument.inputs.y.channel = 'ai0'", "already used by input 'u_mon'"]),
    ("input-range-missing", [('range_v = 1.0\n', '')], ["instrument.inputs.y.range_v is missing"]),
    ("input-range-negative", [('range_v = 1.0', 'range_v = -1.0')],
     ["instrument.inputs.y.range_v = -1.0", "> 0"]),
    ("input-range-string", [('range_v = 1.0', 'range_v = "1 V"')],
     ["instrument.inputs.y.range_v = '1 V'"]),
    ("input-terminal-missing", [('terminal = "rse"\n', '')],
     ["instrument.inputs.y.terminal is missing"]),
    ("input-terminal-bad", [('terminal = "rse"', 'terminal = "single"')],
     ["instrument.inputs.y.terminal = 'single'", "'rse', 'nrse', 'diff', 'pseudodiff'"]),
    ("input-terminal-case", [('terminal = "rse"', 'terminal = "RSE"')],
     ["instrument.inputs.y.terminal = 'RSE'"]),
    ("input-units-without-scale", [('scale = 0.001\n', '')],
     ["instrument.inputs.y.units = 'm'", "needs scale (m per V)"]),
    ("input-scale-nan", [('scale = 0.001', 'scale = nan')],
     ["instrument.inputs.y.scale = nan", "finite nonzero"]),
    ("input-scale-string", [('scale = 0.001', 'scale = "1 mm/V"')],
     ["instrument.inputs.y.scale = '1 mm/V'"]),
    ("input-unknown-key", [('scale = 0.001', 'scale = 0.001\noffset = 0.1')],
     ["instrument.inputs.y.offset: unknown key", "terminal"]),
    ("input-not-table", [('[inputs.y]\nchannel = "ai1"\nrange_v = 1.0\nterminal = "rse"\n'
                          'units = "m"\nscale = 0.001\n', '[inputs]\ny = 1\n')],
     ["instrument.inputs.y = 1", "must be a table"]),
]


@pytest.mark.parametrize("changes, words", [pytest.param(c, w, id=i) for i, c, w in BAD])
def test_bad_key_is_one_config_error_line(changes, words):
    with pytest.raises(ConfigError) as info:
        DAQConfig.from_table(table(GOOD, *changes))
    msg = str(info.value)
    assert "\n" not in msg
    for w in words:
        assert w in msg, (w, msg)
    assert isinstance(info.value, ValueError)


def test_config_is_validated_before_the_driver_is_loaded(monkeypatch):
    def boom():
        raise AssertionError("the driver was loaded before the config was validated")

    monkeypatch.setattr(daq, "load_nidaqmx", boom)
    with pytest.raises(ConfigError, match=r"instrument\.inputs\.y\.terminal = 'single'"):
        open_instrument(table(GOOD, ('terminal = "rse"', 'terminal = "single"')))
    with pytest.raises(AssertionError):
        open_instrument(table())  # a good config goes on to load the driver


def test_dataclasses_validate_when_built_directly():
    with pytest.raises(ConfigError, match=r"instrument\.outputs\.u\.range_v = -1"):
        AnalogOutput("u", "ao0", range_v=-1)
    with pytest.raises(ConfigError, match=r"instrument\.inputs\.y\.terminal = 'bad'"):
        AnalogInput("y", "ai0", 1.0, "bad")
    out = AnalogOutput("u", "ao0")
    with pytest.raises(ConfigError, match=r"\[instrument\.outputs\]: needs at least one"):
        DAQConfig("Dev1", 1000.0, (), (AnalogInput("y", "ai0", 1.0, "diff"),))
    with pytest.raises(ConfigError, match=r"name 'u': used twice"):
        DAQConfig("Dev1", 1000.0, (out, AnalogOutput("u", "ao1")),
                  (AnalogInput("y", "ai0", 1.0, "diff"),))
    with pytest.raises(ConfigError, match=r"must be a DAQConfig"):
        DAQ({"kind": "daq"})


# --------------------------------------------------------------------------------------
# opening without the NI-DAQmx driver (the real nidaqmx package), or without nidaqmx
# --------------------------------------------------------------------------------------

def test_real_nidaqmx_without_driver_raises_daq_not_found_error():
    """What the installed nidaqmx does here: DaqNotFoundError, an errors.Error, no DaqError."""
    nidaqmx_or_skip()
    if driver_present():
        pytest.skip("the NI-DAQmx driver is installed")
    import nidaqmx
    import nidaqmx.errors
    import nidaqmx.system

    for attempt in (lambda: nidaqmx.Task(), lambda: nidaqmx.system.System.local().devices):
        with pytest.raises(nidaqmx.errors.Error) as info:
            attempt()
        assert isinstance(info.value, nidaqmx.errors.DaqNotFoundError)
        assert not isinstance(info.value, nidaqmx.errors.DaqError)
        assert "Could not find an installation of NI-DAQmx" in str(info.value)


def test_opening_without_driver_is_one_unavailable_line():
    nidaqmx_or_skip()
    if driver_present():
        pytest.skip("the NI-DAQmx driver is installed")
    for opener in (lambda: open_instrument(table()), lambda: DAQ.from_config(table())):
        with pytest.raises(InstrumentUnavailable) as info:
            opener()
        msg = str(info.value)
        assert "\n" not in msg
        assert msg.startswith('instrument.kind = "daq": the NI-DAQmx driver is not installed '
                              "(nidaqmx: Could not find an installation of NI-DAQmx.")
        assert msg.endswith("install NI-DAQmx from ni.com, or use a simulated instrument")
        assert isinstance(info.value, daq.DriverNotFound)
        assert isinstance(info.value, (SinelabError, RuntimeError))


def test_missing_nidaqmx_package_says_how_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "nidaqmx", None)
    with pytest.raises(InstrumentUnavailable) as info:
        open_instrument(table())
    msg = str(info.value)
    assert "\n" not in msg and not isinstance(info.value, daq.DriverNotFound)
    assert msg.startswith('instrument.kind = "daq" needs the daq extra (the nidaqmx package')
    assert msg.endswith("pip install 'sinelab[daq]'")


# --------------------------------------------------------------------------------------
# through the CLI
# --------------------------------------------------------------------------------------

@pytest.fixture
def runner():
    return CliRunner()


def test_sweep_run_with_a_daq_config_is_one_error_line_and_no_file(runner, tmp_path):
    nidaqmx_or_skip()
    if driver_present():
        pytest.skip("the NI-DAQmx driver is installed")
    out = tmp_path / "out.h5"
    result = runner.invoke(main, ["run", str(EXAMPLE), "-o", str(out)])
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "NI-DAQmx" in lines[0]
    assert result.stdout == ""
    assert not out.exists() and list(tmp_path.iterdir()) == []
    # an existing file is left as it was, even with --force
    out.write_bytes(b"keep me")
    result = runner.invoke(main, ["run", str(EXAMPLE), "-o", str(out), "--force"])
    assert result.exit_code == 2 and out.read_bytes() == b"keep me"


def test_sweep_run_without_nidaqmx_package(runner, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "nidaqmx", None)
    out = tmp_path / "out.h5"
    result = runner.invoke(main, ["run", str(EXAMPLE), "-o", str(out)])
    assert result.exit_code == 2
    assert result.stderr.strip().splitlines() == [
        "error: " + 'instrument.kind = "daq" needs the daq extra (the nidaqmx package: import of '
        "nidaqmx halted; None in sys.modules): pip install 'sinelab[daq]'"]
    assert not out.exists()


def test_sweep_run_with_a_bad_daq_key_names_it(runner, tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(EXAMPLE.read_text().replace('terminal = "diff"          #',
                                               'terminal = "differential" #'))
    result = runner.invoke(main, ["run", str(bad), "-o", str(tmp_path / "out.h5")])
    assert result.exit_code == 2
    assert result.stderr.strip().splitlines() == [
        "error: instrument.inputs.u_mon.terminal = 'differential': must be one of 'rse', "
        "'nrse', 'diff', 'pseudodiff'"]
    assert not (tmp_path / "out.h5").exists()


def test_sweep_plan_works_without_the_driver(runner):
    result = runner.invoke(main, ["plan", str(EXAMPLE), "--no-points"])
    assert result.exit_code == 0, result.output
    assert result.stdout.startswith("daq-example: daq at 50000 Hz, excitation 'u'")


def test_sweep_devices_without_the_driver(runner):
    nidaqmx_or_skip()
    if driver_present():
        pytest.skip("the NI-DAQmx driver is installed")
    result = runner.invoke(main, ["devices"])
    assert result.exit_code == 0, result.output
    assert result.stdout.splitlines()[-1] == "NI-DAQmx driver not found: no DAQ devices"
    assert result.stdout.splitlines()[0].startswith("audio")


def test_sweep_devices_without_packages(runner, monkeypatch):
    monkeypatch.setitem(sys.modules, "nidaqmx", None)
    monkeypatch.setitem(sys.modules, "sounddevice", None)
    result = runner.invoke(main, ["devices"])
    assert result.exit_code == 0, result.output
    assert result.stdout.splitlines() == [
        "audio: no audio devices: instrument.kind = 'soundcard' needs the soundcard extra: "
        "pip install 'sinelab[soundcard]'",
        "nidaqmx is not installed: no DAQ devices (pip install 'sinelab[daq]')"]
