"""The ``sweep`` command: thin click commands over the library.

:mod:`~sinelab.sweep.cli.app` holds the group and the console script; the commands are in
modules by verb (measure, predict, campaign, fit, report), their output formats in
:mod:`~sinelab.sweep.cli.format`, and the mapping of the library's parameter names to the
commands' flags in :mod:`~sinelab.sweep.cli.flags`.
"""
