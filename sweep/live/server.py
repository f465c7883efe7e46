"""The live view's web server: the page, its scripts, and the feed as JSON.

:class:`LiveServer` serves a :class:`~sinelab.sweep.live.feed.LiveFeed` on
:class:`http.server.ThreadingHTTPServer` in a daemon thread (each request in a daemon
thread of its own):

* ``/`` the page (``static/index.html``);
* ``/static/NAME`` the files of ``static/`` (the page's ``live.js`` and ``live.css``,
  Plotly.js and its licence), nothing else;
* ``/api/state?since=N[&epoch=E]`` the feed's :meth:`~LiveFeed.snapshot` as JSON: what
  changed after change ``N`` of feed ``E``.

It binds to 127.0.0.1 unless another host is asked for (``--host``): a measurement is
nobody else's business. Bound to a loopback address, it answers only requests whose
``Host`` is that address or ``localhost`` (a page elsewhere cannot read it through a DNS
name that points here). The page polls about every 250 ms, so a point shows within a
second of being stored.

A closed or slow browser costs the measurement nothing: a request reads the feed under
its lock only to copy references (:meth:`LiveFeed.snapshot`), and serialises outside it;
a browser that goes away mid-answer is a broken pipe in its own thread, logged at DEBUG.
:meth:`LiveServer.close` waits (a second at most) until a page that is still polling
has seen the end of the run, so it can say "finished", then shuts the server down.
"""

from __future__ import annotations

import ipaddress
import json
import logging
import socket
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import parse_qs, urlsplit

from sinelab.data.errors import ConfigError

__all__ = ["LiveServer", "STATIC_DIR", "check_port"]

log = logging.getLogger(__name__)

#: the page's files
STATIC_DIR = Path(__file__).resolve().parent / "static"

_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
          ".css": "text/css; charset=utf-8", ".txt": "text/plain; charset=utf-8",
          ".png": "image/png", ".svg": "image/svg+xml"}

#: a page that polled within this many seconds is waited for by :meth:`LiveServer.close`
_ACTIVE_S = 5.0   # s: a page that polled this recently is still watching


def check_port(port) -> int:
    """``port`` as an int from 0 to 65535 (0: any free port), or a ConfigError naming
    ``--port``."""
    try:
        p = int(port)
    except (TypeError, ValueError):
        p = None
    if p is None or p != port or not 0 <= p <= 65535:
        raise ConfigError(f"--port {port!r}: must be an integer from 0 to 65535 "
                          "(0: any free port)")
    return p


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class _HTTPServer(ThreadingHTTPServer):
    daemon_threads = True
    allow_reuse_address = True   # a restarted run can take the port of a finished one

    def handle_error(self, request, client_address) -> None:
        # a browser that went away, a malformed request: the server goes on
        log.debug("live view: request from %s failed", client_address, exc_info=True)


class _HTTPServer6(_HTTPServer):
    address_family = socket.AF_INET6


class _Handler(BaseHTTPRequestHandler):
    server_version = "sinelab-live"
    protocol_version = "HTTP/1.0"
    live: "LiveServer"   # set on the subclass made per server

    def log_message(self, format, *args) -> None:   # noqa: A002 (the base's name)
        log.debug("live view: %s %s", self.address_string(), format % args)

    def _send(self, status: int, ctype: str, body: bytes, cache: str = "no-cache") -> None:
        try:
            self.send_response(status)
            self.send_header("Content-Type", ctype)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", cache)
            self.send_header("X-Content-Type-Options", "nosniff")
            self.end_headers()
            if self.command != "HEAD":
                self.wfile.write(body)
        except (BrokenPipeError, ConnectionResetError):
            log.debug("live view: %s went away", self.address_string())

    def _error(self, status: int, text: str) -> None:
        self._send(status, "text/plain; charset=utf-8", (text + "\n").encode())

    def do_HEAD(self) -> None:
        self.do_GET()

    def do_GET(self) -> None:
        live = self.live
        if not live.host_allowed(self.headers.get("Host", "")):
            self._error(403, "forbidden: unknown Host")
            return
        url = urlsplit(self.path)
        path = url.path
        if path in ("/", "/index.html"):
            self._static("index.html")
        elif path.startswith("/static/"):
            self._static(path[len("/static/"):])
        elif path == "/api/state":
            q = parse_qs(url.query)
            try:
                since = int(q.get("since", ["-1"])[0])
            except ValueError:
                self._error(400, "since: must be an integer")
                return
            epoch = q.get("epoch", [None])[0]
            snap = live.feed.snapshot(since, epoch)
            body = json.dumps(snap, allow_nan=False, separators=(",", ":")).encode()
            live.served(snap["seq"])
            self._send(200, "application/json", body, cache="no-store")
        else:
            self._error(404, "not found")

    def _static(self, name: str) -> None:
        body = self.live.files.get(name)
        if body is None:
            self._error(404, "not found")
            return
        self._send(200, _TYPES.get(Path(name).suffix, "application/octet-stream"), body)


class LiveServer:
    """Serve ``feed`` on ``http://HOST:PORT/`` from a daemon thread until :meth:`close`.

    Parameters
    ----------
    feed : LiveFeed
    host : str
        The address to bind (default 127.0.0.1, this machine only; ``0.0.0.0`` every
        interface).
    port : int
        0 (default): any free port; :attr:`port` says which.

    Raises
    ------
    ConfigError
        ``port`` not 0..65535, in use, or ``host`` not an address of this machine.
    """

    def __init__(self, feed, host: str = "127.0.0.1", port: int = 0):
        self.feed = feed
        port = check_port(port)
        self.host = str(host)
        cls = _HTTPServer6 if ":" in self.host else _HTTPServer
        handler = type("Handler", (_Handler,), {"live": self})
        self._files: dict[str, bytes] | None = None
        try:
            self._httpd = cls((self.host, port), handler)
        except OSError as exc:
            import errno

            if exc.errno == errno.EADDRINUSE:
                raise ConfigError(f"--port {port}: in use on {self.host} (another program "
                                  "listens there); choose another port, or 0 for any free "
                                  "one") from None
            if exc.errno == errno.EACCES:
                raise ConfigError(f"--port {port}: not allowed on {self.host} (ports below "
                                  "1024 need root); choose a port from 1024 to 65535, or 0 "
                                  "for any free one") from None
            raise ConfigError(f"--host {self.host!r}: cannot listen there "
                              f"({exc.strerror or exc}); give an address of this machine, "
                              "such as 127.0.0.1") from None
        self.port = int(self._httpd.server_address[1])
        self._loopback = _is_loopback(self.host)
        self._allowed = {f"{h}:{self.port}" for h in ("127.0.0.1", "localhost", "[::1]",
                                                       self._url_host())}
        self._served_seq = -1
        self._last_poll = -float("inf")
        self._mutex = threading.Lock()
        self._closed = False
        # serve_forever wakes every poll_interval to look for a shutdown: seldom, so as
        # not to take the measurement's time; close() wakes it at once
        self._thread = threading.Thread(target=self._httpd.serve_forever,
                                        kwargs={"poll_interval": 0.5}, daemon=True,
                                        name="sinelab-live-server")
        self._thread.start()

    @property
    def files(self) -> dict[str, bytes]:
        """The page's files by name, read on the first request (Plotly.js is 4.8 MB: read
        once, not per request, and not at all when no browser comes)."""
        with self._mutex:
            if self._files is None:
                self._files = {p.name: p.read_bytes() for p in STATIC_DIR.iterdir()
                               if p.is_file()}
            return self._files

    def _url_host(self) -> str:
        return f"[{self.host}]" if ":" in self.host else self.host

    @property
    def url(self) -> str:
        """``http://HOST:PORT/``."""
        return f"http://{self._url_host()}:{self.port}/"

    def host_allowed(self, host_header: str) -> bool:
        """Any Host when bound to a non-loopback address; else this address or localhost
        with this port."""
        return not self._loopback or host_header.strip().lower() in self._allowed

    def served(self, seq: int) -> None:
        """A page polled and got everything up to change ``seq``."""
        with self._mutex:
            self._served_seq = max(self._served_seq, int(seq))
            self._last_poll = time.monotonic()

    def _page_behind(self) -> bool:
        with self._mutex:
            active = time.monotonic() - self._last_poll < _ACTIVE_S
            return active and self._served_seq < self.feed.seq

    def close(self, linger_s: float = 5.0) -> None:
        """Shut the server down. A page that polled in the last ``_ACTIVE_S`` seconds is
        given up to ``linger_s`` seconds to fetch the last changes (the run's end) first
        (a loaded machine can hold a browser's poll back by a second or more); with no
        page watching it closes at once. Safe to call twice."""
        if self._closed:
            return
        self._closed = True
        deadline = time.monotonic() + max(0.0, linger_s)
        while time.monotonic() < deadline and self._page_behind():
            time.sleep(0.02)
        stopper = threading.Thread(target=self._httpd.shutdown, daemon=True)
        stopper.start()
        # a connection wakes serve_forever's select() now rather than at its next poll
        wake = {"0.0.0.0": "127.0.0.1", "::": "::1", "": "127.0.0.1"}.get(self.host, self.host)
        t_end = time.monotonic() + 5.0
        while stopper.is_alive() and time.monotonic() < t_end:
            try:
                with socket.create_connection((wake, self.port), timeout=0.2):
                    pass
            except OSError:
                pass
            stopper.join(0.01)
        self._httpd.server_close()
        self._thread.join(timeout=5.0)

    def __enter__(self) -> "LiveServer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
