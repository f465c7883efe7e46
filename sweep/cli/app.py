"""The ``sweep`` command: the click group :func:`main`, the console script :func:`entry`,
and the commands registered on it.

The commands live in modules by verb: :mod:`~sinelab.sweep.cli.measure` (run, plan, demo,
show, plot, export, simulate, devices), :mod:`~sinelab.sweep.cli.predict` (predict,
margins, dropout), :mod:`~sinelab.sweep.cli.campaign`, :mod:`~sinelab.sweep.cli.fit`,
:mod:`~sinelab.sweep.cli.report` (report, reproduce), :mod:`~sinelab.sweep.cli.live`
(view, and the --live options of run and campaign). They print through
:mod:`~sinelab.sweep.cli.format` and import nothing of this module.

Every command parses its arguments, calls library functions and prints. A
:class:`~sinelab.data.errors.SinelabError` becomes one line ``error: ...`` on stderr and
exit status 2, its message naming the command's flags where the library named the Python
parameters they were passed to (:func:`sinelab.sweep.cli.flags.flag_message`, with the
table the command declared by :func:`~sinelab.sweep.cli.flags.parameter_flags`). Ctrl-C
during a measurement keeps the completed points (the sweep is marked partial) and exits
with status 130. Heavy modules (numpy, scipy, numba, h5py, matplotlib) are imported inside
the commands, so ``sweep --help`` stays fast.

Every command, and the group (``sweep -v run ...``), takes ``-v/--verbose`` and
``-q/--quiet``, added here to each registered command (:func:`with_verbosity`):

* ``-v`` logs the ``"sinelab"`` logger at INFO on stderr (the noise floor, each sweep, the
  sound card's latency, repeats after a stream fault, flags, level adjustments, auto
  resolution's passes, unsettled points); ``-vv`` at DEBUG (a line per point). Without
  ``-v`` nothing is logged (the library's ``NullHandler``): the command's own lines say it.
* ``-q`` drops the progress lines (a command's own ``-q``, as ``run``, ``campaign`` and
  ``dropout`` had: the command gets ``quiet=True``; so do ``demo`` and ``reproduce``); the
  result lines and notes stay. ``-qq`` prints nothing but errors: the command's standard
  output is discarded too (the files are written all the same).

``-v`` and ``-q`` exclude each other; counts add up between the group and the command.
"""

from __future__ import annotations

import contextlib
import functools
import inspect
import logging
import os
import sys

import click

from sinelab.sweep.cli.campaign import campaign
from sinelab.sweep.cli.fit import fit
from sinelab.sweep.cli.flags import FLAGS_KEY, flag_message
from sinelab.sweep.cli.live import view
from sinelab.sweep.cli.measure import (demo, devices, export, plan, plot, run, show,
                                       simulate_command)
from sinelab.sweep.cli.predict import dropout_command, margins, predict
from sinelab.sweep.cli.report import report, reproduce


class _Group(click.Group):
    """Turns sinelab's own errors into a one-line message (with the command's flags) and
    exit status 2."""

    def invoke(self, ctx):
        from sinelab.data.errors import SinelabError

        try:
            return super().invoke(ctx)
        except SinelabError as exc:
            click.echo(f"error: {flag_message(str(exc), ctx.meta.get(FLAGS_KEY, {}))}",
                       err=True)
            ctx.exit(2)


#: where the group's -v / -q counts wait for the command (in ``click.Context.meta``, which
#: the group's context shares with the command's)
VERBOSITY_KEY = "sinelab.verbosity"
#: the log line on stderr (``-v``)
LOG_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"


def _verbosity_options() -> list[click.Option]:
    return [click.Option(["-v", "--verbose"], count=True,
                         help="Log on stderr: -v INFO (noise floor, sweeps, warnings), -vv "
                              "DEBUG (every point)."),
            click.Option(["-q", "--quiet"], count=True,
                         help="-q: no progress lines; -qq: nothing but errors.")]


class _LogHandler(logging.StreamHandler):
    """stderr; on a terminal it first clears the line a progress line may be on."""

    def emit(self, record: logging.LogRecord) -> None:
        try:
            if self.stream.isatty():
                self.stream.write("\r\x1b[2K")
        except (AttributeError, ValueError):
            pass
        super().emit(record)


@contextlib.contextmanager
def verbosity(verbose: int, quiet: int):
    """Log the ``"sinelab"`` logger on stderr at INFO (``verbose`` 1) or DEBUG (2 or more)
    for the duration; with ``quiet`` >= 2 discard standard output (nothing but errors).
    The logger's level and handlers are as before afterwards."""
    if verbose and quiet:
        raise click.UsageError("-v/--verbose and -q/--quiet exclude each other")
    logger = logging.getLogger("sinelab")
    handler, level = None, logger.level
    if verbose:
        handler = _LogHandler(sys.stderr)
        handler.setFormatter(logging.Formatter(LOG_FORMAT, datefmt="%H:%M:%S"))
        logger.setLevel(logging.INFO if verbose == 1 else logging.DEBUG)
        logger.addHandler(handler)
    try:
        if quiet >= 2:
            with open(os.devnull, "w") as sink, contextlib.redirect_stdout(sink):
                yield
        else:
            yield
    finally:
        if handler is not None:
            logger.removeHandler(handler)
            logger.setLevel(level)


def with_verbosity(command: click.Command) -> click.Command:
    """Give ``command`` the options ``-v/--verbose`` and ``-q/--quiet`` (replacing a
    ``-q`` of its own) and run its callback under :func:`verbosity`; a callback with a
    ``quiet`` parameter gets ``quiet=True`` from ``-q`` on (its progress lines off)."""
    command.params = [p for p in command.params if p.name not in ("verbose", "quiet")]
    command.params += _verbosity_options()
    callback = command.callback
    takes_quiet = "quiet" in inspect.signature(callback).parameters

    @functools.wraps(callback)
    def run(*args, verbose: int = 0, quiet: int = 0, **kwargs):
        group_v, group_q = click.get_current_context().meta.get(VERBOSITY_KEY, (0, 0))
        verbose, quiet = verbose + group_v, quiet + group_q
        if takes_quiet:
            kwargs["quiet"] = quiet >= 1
        with verbosity(verbose, quiet):
            return callback(*args, **kwargs)

    command.callback = run
    return command


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(None, "-V", "--version", package_name="sinelab", prog_name="sweep")
@click.option("-v", "--verbose", count=True,
              help="Log on stderr: -v INFO, -vv DEBUG (also after the command's name).")
@click.option("-q", "--quiet", count=True,
              help="-q: no progress lines; -qq: nothing but errors (also after the "
                   "command's name).")
def main(verbose: int, quiet: int) -> None:
    """sinelab: stepped-sine frequency-response measurement.

    Measure with `sweep run CONFIG.toml -o OUT.h5`, inspect with `sweep show`, `sweep
    plot` and `sweep export`; `sweep plan` prints a plan without measuring; `sweep demo`
    runs the whole chain on the built-in simulated system; `sweep simulate` runs a
    time-domain scenario (sine, shock, black dot) on a simulator; `sweep campaign` many
    sweeps; `sweep report` compares measured with predicted; `sweep reproduce
    heertjes2006` reproduces the reference paper; `sweep fit` fits models to measured
    FRFs; `sweep devices` lists sound cards and DAQ devices; `sweep view` serves an
    interactive view of measured files in the browser (`sweep run --live` and `sweep
    campaign --live` show the measurement there as it runs).

    Every command takes -v (log INFO on stderr; -vv DEBUG, a line per point) and -q (no
    progress lines; -qq nothing but errors).
    """
    click.get_current_context().meta[VERBOSITY_KEY] = (verbose, quiet)


for _command in (run, plan, show, export, plot, simulate_command, predict, margins,
                 dropout_command, demo, devices, campaign, fit, report, reproduce, view):
    main.add_command(with_verbosity(_command))


def entry() -> None:
    """The ``sweep`` console script: :func:`main`, then a quick exit.

    Everything is written and closed when a command returns. The interpreter's last
    garbage collection would then walk the whole heap (numpy, numba, h5py, matplotlib):
    0.2 s of every command, longer than a short simulated sweep. Freezing the heap skips
    it; memory is the operating system's to reclaim. (Not in :func:`main`, which the tests
    call in-process.)"""
    try:
        main()   # click's standalone mode: ends in SystemExit
    finally:
        import gc

        gc.freeze()


if __name__ == "__main__":  # pragma: no cover
    entry()
