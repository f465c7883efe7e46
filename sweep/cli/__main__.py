"""``python -m sinelab.sweep.cli``: the ``sweep`` command."""

from sinelab.sweep.cli.app import entry

entry()
