"""Sweep configs the tests share: the quick sim:lti low-pass most file-format tests use.

A first-order low-pass at 100 Hz (``wc = 628.3 rad/s``), 8 kHz, 6 log points from 10 Hz to
1 kHz, fixed settling (20 periods), 10 periods of integration, 2 harmonics: a few ms a
sweep. Each test changes what it needs through the arguments.
"""

from __future__ import annotations


def lowpass_toml(name: str = "lowpass", *, responses: str = 'H = "y/x"',
                 instrument: str = "", frequencies: str = "", points: int = 6) -> str:
    """The low-pass config as TOML text.

    Parameters
    ----------
    name : str
        The sweep's name.
    responses : str
        The ``[responses]`` table's lines.
    instrument, frequencies : str
        Extra lines for ``[instrument]`` (``noise_rms = 1e-4``) and ``[frequencies]``
        (``direction = "up-down"``).
    points : int
        Log-spaced points from 10 Hz to 1 kHz.
    """
    return f"""
name = "{name}"
[instrument]
kind = "sim:lti"
sample_rate_hz = 8000.0
numerator = [628.3185307179587]
denominator = [1.0, 628.3185307179587]
{instrument}
[excitation]
channel = "x"
amplitude = 1.0
[frequencies]
start_hz = 10.0
stop_hz = 1000.0
points = {points}
{frequencies}
[settling]
mode = "fixed"
periods = 20
[integration]
periods = 10
harmonics = 2
[responses]
{responses}
"""


#: the nominal CD drive (alpha = 10, delta = 20 nm) at 3 mN, 12 points from 20 Hz to 3 kHz,
#: adaptive settling: the reports' tests' drive sweep
DRIVE_TOML = """
name = "drive"
[instrument]
kind = "sim:cd-drive"
alpha = 10.0
delta = 2e-8
[excitation]
channel = "i"
amplitude = 0.003
[frequencies]
start_hz = 20.0
stop_hz = 3000.0
points = 12
[settling]
mode = "adaptive"
periods = 10
tolerance = 1e-4
max_s = 1.0
[integration]
periods = 20
harmonics = 3
[responses]
C = "o/e"
OL = "-o/u"
PS = "e/i"
S = "u/i"
"""
