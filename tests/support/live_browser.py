"""Headless Chromium on a page of the local live-view server, and nothing else.

The variant of ``browser.py`` (which allows only file:// and data: URLs) for a page that
polls a server: a page opened here may request only ``http://127.0.0.1:<port>/...`` of
the server it was opened on. Every other request is blocked and recorded as a failure,
as is every WebSocket, a failed request to the server, a console message of type
"error" and an uncaught exception of the page's scripts. The blocking is a route with a
regular expression that Playwright's driver matches, so the server's own requests go
through while the test's Python code is busy (sleeping, waiting for a process).

One browser serves a test module (:class:`LiveBrowser`, launched once: about a second);
each test opens its pages in a fresh context (:meth:`LiveBrowser.open`).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from urllib.parse import urlsplit

from playwright.sync_api import sync_playwright

from browser import CHROMIUM_ARGS
from system_packages import chromium_path


@dataclass
class LivePage:
    """One page on the live server and what it did.

    Attributes
    ----------
    page : playwright.sync_api.Page
    origin : str
        ``http://127.0.0.1:<port>``, the only origin it may request.
    console_errors, page_errors, failed_requests : list of str
        Console errors, uncaught exceptions, and requests that failed or were not to
        ``origin`` (blocked).
    requests : list of str
        Every URL it requested.
    """

    page: object
    origin: str
    context: object
    console_errors: list[str] = field(default_factory=list)
    page_errors: list[str] = field(default_factory=list)
    failed_requests: list[str] = field(default_factory=list)
    requests: list[str] = field(default_factory=list)

    def close(self) -> None:
        self.context.close()

    def problems(self) -> list[str]:
        """Everything that went wrong, one line each (empty for a clean page)."""
        return ([f"console: {m}" for m in self.console_errors]
                + [f"page error: {m}" for m in self.page_errors]
                + [f"request: {m}" for m in self.failed_requests])


def _local_origin(url: str) -> str:
    parts = urlsplit(url)
    if parts.scheme != "http" or parts.hostname != "127.0.0.1" or not parts.port:
        raise ValueError(f"{url}: the live view must be served on http://127.0.0.1:<port>")
    return f"http://127.0.0.1:{parts.port}"


class LiveBrowser:
    """Headless Chromium (Debian's, installed when missing) for live-view pages."""

    def __init__(self, timeout_s: float = 30):
        self.timeout_ms = timeout_s * 1000
        self._pw = sync_playwright().start()
        try:
            self.browser = self._pw.chromium.launch(
                executable_path=chromium_path(), args=CHROMIUM_ARGS, timeout=self.timeout_ms)
        except BaseException:
            self._pw.stop()
            raise

    def open(self, url: str, *, width: int = 1280, height: int = 1100) -> LivePage:
        """Open ``url`` (the server's page) in a new context; requests anywhere but the
        server's origin are blocked and recorded. Returns when the page has loaded."""
        origin = _local_origin(url)
        context = self.browser.new_context(viewport={"width": width, "height": height})
        page = context.new_page()
        page.set_default_timeout(self.timeout_ms)
        lp = LivePage(page, origin, context)

        def allowed(u: str) -> bool:
            return u == origin or u.startswith(origin + "/")

        def block(r) -> None:
            lp.failed_requests.append(f"{r.request.method} {r.request.url}: not {origin}")
            r.abort("blockedbyclient")

        def on_request_failed(request) -> None:
            if allowed(request.url):
                lp.failed_requests.append(f"{request.method} {request.url}: {request.failure}")

        def on_web_socket(ws) -> None:
            lp.failed_requests.append(f"WebSocket {ws.url}: not allowed")
            ws.close()

        def on_console(message) -> None:
            if message.type == "error":
                lp.console_errors.append(message.text)

        # a regular expression, matched by Playwright's driver: the server's own requests
        # never wait for this (Python) process, which may be busy elsewhere (a callable
        # matcher would hold every request until the test next calls Playwright)
        page.route(re.compile("^(?!" + re.escape(origin + "/") + ")"), block)
        page.route_web_socket(lambda u: True, on_web_socket)
        page.on("console", on_console)
        page.on("pageerror", lambda exc: lp.page_errors.append(str(exc)))
        page.on("request", lambda request: lp.requests.append(request.url))
        page.on("requestfailed", on_request_failed)
        page.goto(url, wait_until="load")
        return lp

    def close(self) -> None:
        try:
            self.browser.close()
        finally:
            self._pw.stop()
