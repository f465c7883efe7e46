"""The CLI's flags in its error messages.

The library's errors name its Python parameters (``harmonics = 0: must be an integer from
1 to 64``, ``... use overwrite=True to replace it``); the user of ``sweep`` gave flags. So:

1. Each command checks what it cheaply can before calling the library, in its own words:
   click.Choice for the options with fixed values, flags that exclude or need each other
   (``--append`` and ``--force``, ``--harmonics`` only with ``--method hb``).
2. Each command declares, with :func:`parameter_flags` on its callback, the library
   parameters it passes from its flags (``overwrite="--force"``). When a
   :class:`~sinelab.data.errors.SinelabError` reaches the ``sweep`` group
   (:mod:`sinelab.sweep.cli.app`), :func:`flag_message` rewrites its message with the
   table of the command that ran:

   - a message that starts with ``<parameter> = <value>`` starts with ``<flag> <value>``
     (``harmonics = 0: ...`` -> ``--harmonics 0: ...``); ``<parameter> = True`` (an on/off
     flag) becomes ``<flag>`` alone;
   - ``<parameter>=True`` elsewhere (an on/off flag) becomes ``<flag>`` (``use
     overwrite=True to replace it`` -> ``use --force to replace it``).

   Everything else (config keys such as ``frequencies.points = 1``) is left as it is.
"""

from __future__ import annotations

import functools
import re
from typing import Callable, Mapping

import click

__all__ = ["FLAGS_KEY", "flag_message", "parameter_flags"]

#: where the running command's table lives in ``click.Context.meta`` (shared by the group's
#: context and the command's)
FLAGS_KEY = "sinelab.parameter_flags"


def parameter_flags(**table: str) -> Callable:
    """Decorator of a command's callback (put it right above ``def``, below the click
    decorators): the library parameters the command passes from its flags, as
    ``parameter="--flag"``. The table is also the callback's ``parameter_flags``
    attribute."""
    for parameter, flag in table.items():
        if not (parameter.isidentifier() and flag.startswith("--")):
            raise ValueError(f"{parameter}={flag!r}: give parameter='--flag'")

    def decorate(callback: Callable) -> Callable:
        @functools.wraps(callback)
        def run(*args, **kwargs):
            click.get_current_context().meta[FLAGS_KEY] = dict(table)
            return callback(*args, **kwargs)

        run.parameter_flags = dict(table)
        return run

    return decorate


def flag_message(message: str, table: Mapping[str, str]) -> str:
    """``message`` with the parameters of ``table`` named by their flags (the rules of the
    module docstring)."""
    for parameter, flag in table.items():
        head = f"{parameter} = "
        if message.startswith(head):
            rest = message[len(head):]
            message = flag + rest[len("True"):] if re.match(r"True\b", rest) else (
                f"{flag} {rest}")
            break
    for parameter, flag in table.items():
        message = re.sub(rf"(?<![\w.-]){re.escape(parameter)} ?= ?True\b", flag, message)
    return message
