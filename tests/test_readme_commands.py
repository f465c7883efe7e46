"""Every command of the README's shell blocks, run as written, in order, from a fresh clone.

The clone (``git clone`` of this repository: what is committed) gets its own virtual
environment, and each command line runs in a shell in the clone's folder with that
environment first on ``PATH``, so ``pip install -e .`` installs the clone into it and every
``sweep`` is the clone's. Skipped: a line whose comment says ``needs: hardware`` or
``needs: cluster`` (what no fresh machine has), and the README's test command, which is
this very run. Chromium (PDF reports) is installed first by the tests' own script, as
for the report tests, so the order of the tests does not matter.

It takes several minutes (a campaign, reports, the paper's reproduction): the README
cannot drift from what the commands do.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from readme_commands import readme_commands
from system_packages import chromium_path

ROOT = Path(__file__).resolve().parents[1]
TEST_COMMAND = 'pip install -e ".[test]" && python -m pytest'
#: the longest any one command may take, s (the paper's reproduction is the longest)
TIMEOUT_S = 900


def test_the_parser_sees_every_block_and_every_skip():
    """The README's commands as the test below runs them: its two set-up commands
    first, at least 25 commands, each skip a `needs:` line, and no line whose comment
    says it is skipped for another reason."""
    cmds = readme_commands(ROOT / "README.md")
    assert cmds[0].text == "pip install -e . && sweep demo"
    assert cmds[1].text == TEST_COMMAND
    assert len(cmds) >= 25
    skipped = [c for c in cmds if c.needs]
    assert skipped and all(c.needs in ("hardware", "cluster") for c in skipped), skipped


@pytest.fixture(scope="module")
def clone(tmp_path_factory):
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.fail("the README test clones the repository: git and a .git folder are needed")
    folder = tmp_path_factory.mktemp("readme")
    work = folder / "sinelab"
    subprocess.run(["git", "clone", "--quiet", str(ROOT), str(work)], check=True)
    venv = folder / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    env = {k: v for k, v in os.environ.items()
           if k not in ("PYTHONPATH", "VIRTUAL_ENV", "PYTHONHOME")}
    env["VIRTUAL_ENV"] = str(venv)
    env["PATH"] = f"{venv / 'bin'}{os.pathsep}{env.get('PATH', '')}"
    env["PIP_DISABLE_PIP_VERSION_CHECK"] = "1"
    env["MPLBACKEND"] = "Agg"
    return work, env


def test_every_readme_command_runs_as_written(clone):
    chromium_path()            # PDF reports print through Chromium
    work, env = clone
    log = []
    for cmd in readme_commands(work / "README.md"):
        if cmd.needs or cmd.text == TEST_COMMAND:
            log.append(f"skipped  README:{cmd.line}  {cmd.text}")
            continue
        t0 = time.perf_counter()
        r = subprocess.run(["bash", "-c", cmd.text], cwd=work, env=env, capture_output=True,
                           text=True, timeout=TIMEOUT_S)
        took = time.perf_counter() - t0
        log.append(f"{r.returncode:>3} {took:6.1f} s  README:{cmd.line}  {cmd.text}")
        tail = "\n".join((r.stdout + r.stderr).strip().splitlines()[-8:])
        assert r.returncode == 0, (f"README line {cmd.line}: {cmd.text}\nexit status "
                                   f"{r.returncode}\n{tail}\n\n" + "\n".join(log))
    print("\n" + "\n".join(log))
