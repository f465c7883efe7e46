"""Shared fixtures: simulated instruments and configs built in a temporary folder."""

from __future__ import annotations

import math
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

# the tests' support code (the JACK server, the browser, system packages, shared sinks and
# families) is imported by module name from tests/support
sys.path.insert(0, str(Path(__file__).resolve().parent / "support"))

# The JACK server (dummy driver) and the device under test for the sound-card tests,
# defined in jack_server.py: `jack` (session), `dut_client` (module), `dut` (function).
# Imported here, once, so that all test modules share the one session server.
from jack_server import dut_client_fixture, dut_fixture, jack_fixture  # noqa: F401


def resonance_tf(fn_hz: float = 100.0, zeta: float = 0.01):
    """Numerator and denominator of wn^2 / (s^2 + 2 zeta wn s + wn^2)."""
    wn = 2 * math.pi * fn_hz
    return [wn * wn], [1.0, 2 * zeta * wn, wn * wn]


@pytest.fixture
def write_config(tmp_path: Path):
    """Write a TOML config (dedented text) into tmp_path; return its path."""

    def write(text: str, name: str = "sweep.toml") -> Path:
        p = tmp_path / name
        p.write_text(textwrap.dedent(text))
        return p

    return write


@pytest.fixture
def small_config(write_config):
    """A fast sim:lti sweep: first-order low-pass at 100 Hz, 8 points, 10 Hz..1 kHz."""
    return write_config(
        """
        name = "lowpass"
        [instrument]
        kind = "sim:lti"
        sample_rate_hz = 8000.0
        numerator = [628.3185307179587]
        denominator = [1.0, 628.3185307179587]
        [excitation]
        channel = "x"
        amplitude = 1.0
        [frequencies]
        start_hz = 10.0
        stop_hz = 1000.0
        points = 8
        [settling]
        mode = "fixed"
        periods = 20
        [integration]
        periods = 10
        harmonics = 2
        [responses]
        H = "y/x"
        """
    )


@pytest.fixture
def rng():
    return np.random.default_rng(12345)
