"""The walk of one ``sweep run`` and one ``sweep campaign`` through the modules, measured
while they run (a profiler on every call into a sinelab module):

    python tests/support/walk.py

Prints, for each command, the modules in the order first entered, and every call that runs
up a layer (a lower layer calling a higher one: at run time only the callbacks a higher
layer passed down, such as a sink or a progress line, may do that; imports never do, which
tests/test_architecture.py enforces)."""

from __future__ import annotations

import sys
import tempfile
import textwrap
from pathlib import Path

from click.testing import CliRunner

from sinelab.data import shipped_path
from sinelab.sweep.cli.app import main

#: layer ranks of the packages (the longest matching prefix counts)
RANK = {"data": 0, "instruments": 1, "identify": 2, "sweep": 2, "sweep.campaign": 3,
        "sweep.workflows": 3, "sweep.cli": 4}

LOWPASS = """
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
points = 6
[settling]
mode = "fixed"
periods = 20
[integration]
periods = 10
harmonics = 2
[responses]
H = "y/x"
"""

CAMPAIGN = """
name = "levels"
base = "lowpass.toml"
[[variant]]
name = "a"
"excitation.amplitude" = 0.5
[[variant]]
name = "b"
"excitation.amplitude" = 1.0
"""


def rank(module: str) -> int:
    parts = module.split(".")[1:]
    two = ".".join(parts[:2])
    return RANK[two] if two in RANK else RANK[parts[0]]


def walk(args: list[str]) -> tuple[list[str], dict[tuple[str, str], int]]:
    """Modules in the order first entered, and the upward calls (caller -> callee: count)."""
    order: dict[str, None] = {}
    up: dict[tuple[str, str], int] = {}

    def profile(frame, event, arg):
        if event != "call":
            return
        m = frame.f_globals.get("__name__", "")
        if not m.startswith("sinelab."):
            return
        order.setdefault(m, None)
        back = frame.f_back
        c = back.f_globals.get("__name__", "") if back is not None else ""
        if c.startswith("sinelab.") and rank(m) > rank(c):
            key = (f"{c}.{back.f_code.co_name}", f"{m}.{frame.f_code.co_name}")
            up[key] = up.get(key, 0) + 1

    runner = CliRunner()
    sys.setprofile(profile)
    try:
        result = runner.invoke(main, args)
    finally:
        sys.setprofile(None)
    if result.exit_code != 0:
        raise SystemExit(f"sweep {' '.join(args)}: exit {result.exit_code}: {result.output}")
    return list(order), up


def main_() -> None:
    tmp = Path(tempfile.mkdtemp())
    (tmp / "lowpass.toml").write_text(textwrap.dedent(LOWPASS))
    (tmp / "camp.toml").write_text(textwrap.dedent(CAMPAIGN))
    demo = str(shipped_path("examples/demo.toml"))
    commands = {"sweep run demo.toml": ["run", demo, "-o", str(tmp / "run.h5"), "-q"],
                "sweep campaign (2 variants, serial)":
                    ["campaign", str(tmp / "camp.toml"), "-o", str(tmp / "camp.h5"), "-q"]}
    for title, args in commands.items():
        walk(args[:3] + [str(tmp / "warm.h5")] + args[4:])      # imports, compilation
        (tmp / "warm.h5").unlink()
        order, up = walk(args)
        print(f"{title}: {len(order)} modules")
        print("  " + " -> ".join(m.removeprefix("sinelab.") for m in order))
        print("  calls up a layer:")
        for (c, m), n in sorted(up.items()):
            print(f"    {c.removeprefix('sinelab.')} -> {m.removeprefix('sinelab.')}  x{n}")


if __name__ == "__main__":
    main_()
