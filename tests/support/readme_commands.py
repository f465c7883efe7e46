"""The shell commands of the README, as a user would copy them.

:func:`readme_commands` reads every ```sh block of ``README.md`` in order and gives each
command line with its comment. A line whose comment says ``needs: WHAT`` (hardware, a
cluster) is one a fresh machine cannot run; the test command CI runs is this very run.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

FENCE = re.compile(r"^```(sh|bash|shell)\s*$")


@dataclass(frozen=True)
class Command:
    line: int        # 1-based line number in the README
    text: str        # the command, as written (without its comment)
    comment: str     # the comment after it ("" if none)

    @property
    def needs(self) -> str | None:
        """What the line needs that no fresh machine has (``# needs: hardware``)."""
        m = re.search(r"needs:\s*([\w -]+)", self.comment)
        return m.group(1).strip() if m else None


def split_comment(line: str) -> tuple[str, str]:
    """``(command, comment)``: the comment starts at the first ``#`` outside quotes."""
    quote = None
    for i, ch in enumerate(line):
        if quote:
            if ch == quote:
                quote = None
        elif ch in "'\"":
            quote = ch
        elif ch == "#" and (i == 0 or line[i - 1].isspace()):
            return line[:i].rstrip(), line[i + 1:].strip()
    return line.rstrip(), ""


def readme_commands(readme: Path) -> list[Command]:
    """Every command line of the README's shell blocks, in order."""
    out: list[Command] = []
    inside = False
    for n, raw in enumerate(readme.read_text().splitlines(), 1):
        if not inside:
            inside = bool(FENCE.match(raw.strip()))
            continue
        if raw.strip().startswith("```"):
            inside = False
            continue
        text, comment = split_comment(raw)
        if text.strip():
            out.append(Command(n, text.strip(), comment))
    return out
