"""The live view from the command line (a command module of the ``sweep`` CLI, registered
by :mod:`sinelab.sweep.cli.app`): ``sweep view FILE.h5 ...``, and the ``--live``,
``--port``, ``--host`` options that ``sweep run`` and ``sweep campaign`` take
(:func:`live_options`, :func:`start_live`, :func:`stop_live`).

The server is started before anything is measured or written, so a bad ``--port`` (not
0..65535, or in use) or ``--host`` is a one-line error and exit status 2 with no file
touched. Its URL goes to stderr, with the progress lines. When the measurement ends the
command ends: the page says "finished" (or "interrupted", "failed") and keeps what it
drew; a page that polls after that says it is disconnected and keeps the last data.
"""

from __future__ import annotations

import functools
import sys
import time

import click

from sinelab.sweep.cli.format import count, fmt_s

__all__ = ["live_options", "start_live", "stop_live", "view"]


def live_options(command):
    """Add ``--live``, ``--port`` and ``--host`` to a measuring command; its callback gets
    ``live=(host, port)`` when ``--live`` is given, else ``live=None``. ``--port`` or
    ``--host`` without ``--live`` is a usage error."""
    @functools.wraps(command)
    def wrapped(*args, live, port, host, **kwargs):
        if not live and (port is not None or host is not None):
            raise click.UsageError("--port and --host go with --live")
        return command(*args, live=(host or "127.0.0.1", 0 if port is None else port)
                       if live else None, **kwargs)

    wrapped = click.option("--host", default=None, metavar="HOST",
                           help="Address the live view listens on (default 127.0.0.1: this "
                                "machine only; 0.0.0.0: every interface).")(wrapped)
    wrapped = click.option("--port", type=int, default=None, metavar="N",
                           help="Port of the live view (default 0: any free port).")(wrapped)
    wrapped = click.option("--live", is_flag=True,
                           help="Watch the measurement in a browser: serves a local page "
                                "and prints its URL.")(wrapped)
    return wrapped


def start_live(title: str, host: str, port: int, mode: str = "live"):
    """A :class:`~sinelab.sweep.live.feed.LiveFeed` and its running
    :class:`~sinelab.sweep.live.server.LiveServer`; prints the URL on stderr. Raises
    ConfigError (exit status 2) for a bad or busy port or host."""
    from sinelab.sweep.live import LiveFeed, LiveServer

    feed = LiveFeed(title=title, mode=mode)
    server = LiveServer(feed, host=host, port=port)
    what = "live view" if mode == "live" else "view"
    click.echo(f"{what}: {server.url}" + ("  (open it in a browser; Ctrl-C stops the "
                                          "measurement)" if mode == "live" else ""),
               err=True)
    sys.stderr.flush()
    return feed, server


def stop_live(server) -> None:
    """Close the server (it waits up to a second for a polling page to see the end); a
    second Ctrl-C meanwhile cuts the wait short."""
    if server is None:
        return
    try:
        server.close()
    except KeyboardInterrupt:
        server.close(linger_s=0.0)


def _open_browser(url: str) -> bool:
    """Open ``url`` in the system's browser (:mod:`webbrowser`); not on a Linux machine
    without a display, where webbrowser would start a text browser in this terminal."""
    import os
    import webbrowser

    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY")
                                                 or os.environ.get("WAYLAND_DISPLAY")):
        return False
    try:
        return bool(webbrowser.open(url))
    except webbrowser.Error:
        return False


@click.command()
@click.argument("files", nargs=-1, required=True, metavar="FILE.h5...")
@click.option("--port", type=int, default=0, show_default=True, metavar="N",
              help="Port to serve on (0: any free port).")
@click.option("--host", default="127.0.0.1", show_default=True, metavar="HOST",
              help="Address to listen on (127.0.0.1: this machine only).")
@click.option("--no-browser", is_flag=True, help="Print the URL only; do not open a browser.")
def view(files, port, host, no_browser):
    """Serve the interactive view of the sweeps in FILE.h5 (one or more) until Ctrl-C.

    Bode magnitude and phase per response with the cursor readout (f, |R|, arg R, u,
    flags), zoom and pan, curves switched on and off in the legend, predictions
    (NAME-pred, NAME-fit, NAME-hb) dashed in their measurement's colour, and a Nyquist
    view of open loops (OL, -o/u). The page works offline."""
    from sinelab.sweep.live import LiveServer, feed_from_files

    feed = feed_from_files(files)
    server = LiveServer(feed, host=host, port=port)
    sweeps = len(feed.snapshot()["sweeps"])
    click.echo(f"view of {count(len(files), 'file')} ({count(sweeps, 'sweep')}): {server.url}  "
               "(Ctrl-C stops)", err=True)
    sys.stderr.flush()
    t0 = time.monotonic()
    try:
        if not no_browser and not _open_browser(server.url):
            click.echo("note: no graphical browser here; open the URL yourself", err=True)
        while True:
            time.sleep(0.5)
    except KeyboardInterrupt:
        click.echo(f"\nstopped serving after {fmt_s(time.monotonic() - t0)}", err=True)
    finally:
        server.close(linger_s=0.0)
