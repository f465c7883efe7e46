"""The ``sweep`` command: the click group :func:`main`, the console script :func:`entry`,
and the commands registered on it.

The commands live in modules by verb: :mod:`~sinelab.sweep.cli.measure` (run, plan, demo,
show, plot, export, simulate, devices), :mod:`~sinelab.sweep.cli.predict` (predict,
margins, dropout), :mod:`~sinelab.sweep.cli.campaign`, :mod:`~sinelab.sweep.cli.fit`,
:mod:`~sinelab.sweep.cli.report` (report, reproduce). They print through
:mod:`~sinelab.sweep.cli.format` and import nothing of this module.

Every command parses its arguments, calls library functions and prints. A
:class:`~sinelab.data.errors.SinelabError` becomes one line ``error: ...`` on stderr and
exit status 2, its message naming the command's flags where the library named the Python
parameters they were passed to (:func:`sinelab.sweep.cli.flags.flag_message`, with the
table the command declared by :func:`~sinelab.sweep.cli.flags.parameter_flags`). Ctrl-C
during a measurement keeps the completed points (the sweep is marked partial) and exits
with status 130. Heavy modules (numpy, scipy, numba, h5py, matplotlib) are imported inside
the commands, so ``sweep --help`` stays fast.
"""

from __future__ import annotations

import click

from sinelab.sweep.cli.campaign import campaign
from sinelab.sweep.cli.fit import fit
from sinelab.sweep.cli.flags import FLAGS_KEY, flag_message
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


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="sinelab", prog_name="sweep")
def main() -> None:
    """sinelab: stepped-sine frequency-response measurement.

    Measure with `sweep run CONFIG.toml -o OUT.h5`, inspect with `sweep show`, `sweep
    plot` and `sweep export`; `sweep plan` prints a plan without measuring; `sweep demo`
    runs the whole chain on the built-in simulated system; `sweep simulate` runs a
    time-domain scenario (sine, shock, black dot) on a simulator; `sweep campaign` many
    sweeps; `sweep report` compares measured with predicted; `sweep reproduce
    heertjes2006` reproduces the reference paper; `sweep fit` fits models to measured
    FRFs; `sweep devices` lists sound cards and DAQ devices.
    """


for _command in (run, plan, show, export, plot, simulate_command, predict, margins,
                 dropout_command, demo, devices, campaign, fit, report, reproduce):
    main.add_command(_command)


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
