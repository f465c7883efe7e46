"""The headless-browser check itself, against pages whose outcome is known.

Each page is written here, so what Chromium must report (errors, requests, text,
pixels) is known in advance; the checks must both pass a good page and catch a bad one.
"""

from __future__ import annotations

import matplotlib.image
import numpy as np
import pytest

from browser import chromium, is_blank, render_page  # noqa: F401  (chromium: a fixture)

# the browser tests install Chromium first if it is missing
browser_test = pytest.mark.usefixtures("chromium")

GOOD_PAGE = """<!DOCTYPE html>
<html><head><meta charset="utf-8"><title>Inline SVG</title></head>
<body style="margin:0; background:#ffffff">
<svg xmlns="http://www.w3.org/2000/svg" width="400" height="300">
  <rect x="0" y="0" width="400" height="200" fill="#d62728"/>
  <text x="10" y="250" font-size="24" font-family="sans-serif">Resonance at 100 Hz</text>
</svg>
<p>Sweep complete</p>
</body></html>
"""


def write(tmp_path, html):
    """Write `html` into tmp_path/page.html; return its path."""
    path = tmp_path / "page.html"
    path.write_text(html, encoding="utf-8")
    return path


@browser_test
def test_good_page_renders_cleanly(tmp_path):
    result = render_page(write(tmp_path, GOOD_PAGE), tmp_path / "shot.png")
    assert result.console_errors == []
    assert result.page_errors == []
    assert result.failed_requests == []
    assert result.title == "Inline SVG"
    assert "Sweep complete" in result.text
    assert not is_blank(result.screenshot_path)
    pixels = matplotlib.image.imread(result.screenshot_path)
    assert pixels.shape[:2] == (2000, 1280)
    # the rectangle's colour, 0xd6 0x27 0x28, at its centre; white beside it
    np.testing.assert_allclose(pixels[100, 200, :3], [0xD6 / 255, 0x27 / 255, 0x28 / 255],
                               atol=1.5 / 255)
    np.testing.assert_allclose(pixels[100, 800, :3], [1, 1, 1], atol=1.5 / 255)


@browser_test
def test_script_errors_are_reported(tmp_path):
    html = """<!DOCTYPE html><html><head><title>Broken</title></head><body>
    <p>text</p>
    <script>console.error("bad");</script>
    <script>throw new Error("boom");</script>
    </body></html>"""
    result = render_page(write(tmp_path, html), tmp_path / "shot.png")
    assert result.console_errors == ["bad"]
    assert len(result.page_errors) == 1 and "boom" in result.page_errors[0]


@browser_test
def test_white_page_is_blank(tmp_path):
    html = "<!DOCTYPE html><html><body style='background:#fff'></body></html>"
    result = render_page(write(tmp_path, html), tmp_path / "shot.png")
    assert result.text == ""
    assert is_blank(result.screenshot_path)


@browser_test
def test_external_request_is_recorded(tmp_path):
    html = """<!DOCTYPE html><html><body>
    <img src="http://example.invalid/x.png" alt="">
    </body></html>"""
    result = render_page(write(tmp_path, html), tmp_path / "shot.png")
    assert any("http://example.invalid/x.png" in r for r in result.failed_requests)


def test_is_blank_threshold(tmp_path):
    # independent of the browser: 0.4 % of pixels differ -> blank, 1 % -> not blank
    image = np.ones((100, 100, 3))
    image[:2, :20] = [0, 0, 1]
    matplotlib.image.imsave(tmp_path / "speck.png", image)
    image[:5, :20] = [0, 0, 1]
    matplotlib.image.imsave(tmp_path / "block.png", image)
    assert is_blank(tmp_path / "speck.png")
    assert not is_blank(tmp_path / "block.png")
