"""Instrument kinds: the one list (registry.KINDS), which of them simulate a loop, every
instrument's ``loop`` and ``program`` (None for hardware) and ``require_loop``; the kernel
cache folder of the generated simulation kernels."""

from __future__ import annotations

import os
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from sinelab.data import shipped_path
from sinelab.data.errors import ConfigError
from sinelab.instruments import KINDS, open_instrument
from sinelab.instruments.base import InstrumentBase, require_loop
from sinelab.instruments.codegen import cache_dir
from sinelab.instruments.daq import DAQ
from sinelab.instruments.loop import Loop, Program
from sinelab.instruments.registry import SIMULATED_KINDS
from sinelab.instruments.soundcard import SoundCard

LTI = {"kind": "sim:lti", "sample_rate_hz": 1000.0, "numerator": [1.0],
       "denominator": [1e-3, 1.0]}


def simulated_configs() -> dict[str, dict]:
    loop = tomllib.loads(shipped_path("examples/loop-cd-drive.toml").read_text())["instrument"]
    return {"sim:lti": LTI, "sim:loop": loop, "sim:cd-drive": {"kind": "sim:cd-drive"}}


def test_the_simulated_kinds_are_the_sim_kinds_of_the_registry():
    assert SIMULATED_KINDS == ("sim:lti", "sim:loop", "sim:cd-drive")
    assert set(SIMULATED_KINDS) <= set(KINDS)
    assert set(KINDS) - set(SIMULATED_KINDS) == {"soundcard", "daq"}


@pytest.mark.parametrize("kind", ["sim:lti", "sim:loop", "sim:cd-drive"])
def test_require_loop_gives_the_loop_a_simulated_instrument_runs(kind):
    with open_instrument(simulated_configs()[kind]) as inst:
        assert inst.kind == kind
        loop, program = require_loop(inst)
        assert isinstance(loop, Loop) and isinstance(program, Program)
        assert loop is inst.loop and program is inst.program
        assert program.sample_rate_hz == inst.sample_rate_hz


@pytest.mark.parametrize("cls", [SoundCard, DAQ])
def test_hardware_inherits_no_loop(cls):
    assert issubclass(cls, InstrumentBase)
    assert cls.loop is None and cls.program is None


class FakeHardware(InstrumentBase):
    """A hardware-like instrument: InstrumentBase's loop and program (None)."""

    kind = "soundcard"
    sample_rate_hz = 48000.0


def test_require_loop_refuses_hardware_in_one_line_naming_the_kind():
    with pytest.raises(ConfigError) as info:
        require_loop(FakeHardware())
    msg = str(info.value)
    assert "\n" not in msg
    assert msg.startswith("instrument.kind = 'soundcard': ") and "sim:" in msg


def test_the_kernel_cache_follows_sinelab_cache_then_xdg_cache_home(monkeypatch, tmp_path):
    monkeypatch.setenv("SINELAB_CACHE", str(tmp_path / "own"))
    assert cache_dir() == tmp_path / "own" / "kernels"
    monkeypatch.delenv("SINELAB_CACHE")
    if sys.platform.startswith("linux"):  # platformdirs honours XDG_CACHE_HOME there
        monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
        assert cache_dir() == tmp_path / "xdg" / "sinelab" / "kernels"
        monkeypatch.delenv("XDG_CACHE_HOME")
        assert cache_dir() == Path.home() / ".cache" / "sinelab" / "kernels"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="XDG_CACHE_HOME is Linux's")
def test_a_simulation_writes_its_kernel_under_xdg_cache_home(tmp_path):
    """In a fresh process (no kernel loaded yet), with only XDG_CACHE_HOME set, the
    generated kernel module is written there, and nothing is left behind as a temporary."""
    env = {k: v for k, v in os.environ.items() if k != "SINELAB_CACHE"}
    env["XDG_CACHE_HOME"] = str(tmp_path)
    code = ("import numpy as np\n"
            "from sinelab.instruments import open_instrument\n"
            "cd = open_instrument({'kind': 'sim:cd-drive'})\n"
            "cd.run({'i': np.zeros(64)})\n")
    subprocess.run([sys.executable, "-c", code], env=env, check=True, timeout=300)
    folder = tmp_path / "sinelab" / "kernels"
    kernels = sorted(p.name for p in folder.glob("loop_*.py"))
    assert kernels and all(name.endswith(".py") for name in kernels)
    assert not list(folder.glob("*.tmp")) and not list(folder.glob(".*.tmp"))
