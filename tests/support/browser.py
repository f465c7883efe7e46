"""Render an HTML file in headless Chromium and report what a person would see.

Playwright (the Python package only: no browser download) drives Debian's Chromium,
which `system_packages.chromium_path` installs when it is missing. A self-contained
report must not touch the network, so every request that is not to a file:// or
data: URL is blocked and recorded as a failed request.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import matplotlib.image
import numpy as np
import pytest
from playwright.sync_api import sync_playwright

from system_packages import chromium_path

CHROMIUM_ARGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
]


@dataclass
class PageResult:
    """What loading one page gave.

    Attributes
    ----------
    console_errors : list of str
        Text of the console messages of type "error".
    page_errors : list of str
        Uncaught exceptions thrown by the page's scripts.
    failed_requests : list of str
        Requests that failed, and every request not to a file:// or data: URL.
    title : str
        The document's title.
    text : str
        ``document.body.innerText``.
    screenshot_path : pathlib.Path
        The full-page PNG screenshot.
    """

    console_errors: list[str]
    page_errors: list[str]
    failed_requests: list[str]
    title: str
    text: str
    screenshot_path: Path


def _is_local(url: str) -> bool:
    """Return True for a file:// or data: URL."""
    return url.startswith(("file:", "data:"))


def render_page(
    html_path: str | Path,
    screenshot_path: str | Path,
    *,
    width: int = 1280,
    height: int = 2000,
    timeout_s: float = 60,
) -> PageResult:
    """Load an HTML file in headless Chromium and take a full-page screenshot.

    Parameters
    ----------
    html_path : str or pathlib.Path
        The page to load.
    screenshot_path : str or pathlib.Path
        Where to write the PNG screenshot.
    width, height : int
        The viewport's size in CSS pixels (one device pixel each).
    timeout_s : float
        Time limit for launching, loading and the screenshot, each.

    Returns
    -------
    PageResult
        Errors, requests, title and text of the page, and the screenshot's path.
    """
    console_errors: list[str] = []
    page_errors: list[str] = []
    failed_requests: list[str] = []

    def on_request(request) -> None:
        if not _is_local(request.url):
            failed_requests.append(f"{request.method} {request.url}: not file:// or data:")

    def on_request_failed(request) -> None:
        if _is_local(request.url):
            failed_requests.append(f"{request.method} {request.url}: {request.failure}")

    def on_console(message) -> None:
        if message.type == "error":
            console_errors.append(message.text)

    def on_web_socket(web_socket) -> None:
        failed_requests.append(f"WebSocket {web_socket.url}: not file:// or data:")
        web_socket.close()

    screenshot_path = Path(screenshot_path)
    timeout_ms = timeout_s * 1000
    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(
            executable_path=chromium_path(), args=CHROMIUM_ARGS, timeout=timeout_ms
        )
        try:
            page = browser.new_page(viewport={"width": width, "height": height})
            page.set_default_timeout(timeout_ms)
            page.route(lambda url: not _is_local(url),
                       lambda route: route.abort("blockedbyclient"))
            page.route_web_socket(lambda url: True, on_web_socket)
            page.on("console", on_console)
            page.on("pageerror", lambda exc: page_errors.append(str(exc)))
            page.on("request", on_request)
            page.on("requestfailed", on_request_failed)
            page.goto(Path(html_path).resolve().as_uri(), wait_until="load")
            page.evaluate("document.fonts.ready.then(() => undefined)")
            page.screenshot(path=screenshot_path, full_page=True)
            title = page.title()
            text = page.evaluate("document.body ? document.body.innerText : ''")
        finally:
            browser.close()
    return PageResult(console_errors, page_errors, failed_requests, title, text,
                      screenshot_path)


def is_blank(png_path: str | Path, *, max_fraction: float = 0.005) -> bool:
    """Decide from its pixels whether an image is essentially one colour.

    Parameters
    ----------
    png_path : str or pathlib.Path
        The PNG image.
    max_fraction : float
        The image is blank when fewer than this fraction of its pixels differ from
        its most common colour.

    Returns
    -------
    bool
        True for an essentially one-coloured image.
    """
    pixels = matplotlib.image.imread(png_path)
    pixels = np.atleast_3d(np.rint(np.asarray(pixels, dtype=float) * 255).astype(np.uint32))
    packed = np.zeros(pixels.shape[:2], dtype=np.uint32)
    for channel in range(pixels.shape[2]):
        packed = (packed << 8) | pixels[..., channel]
    _, counts = np.unique(packed, return_counts=True)
    return 1 - counts.max() / packed.size < max_fraction


@pytest.fixture(scope="session")
def chromium() -> str:
    """The path of Debian's Chromium, installed on first use."""
    return chromium_path()
