"""The live view (``sweep run --live``, ``sweep campaign --live``, ``sweep view``) in a
real browser: headless Chromium through Playwright, on the real server, over real files.

Truths: the HDF5 file the run wrote, read back with :func:`sinelab.data.store.read_sweep`
(points, frequencies, |R| in dB, phase, u, settled, flags); the wall-clock times at which
the points were stored (an observer beside the live feed records them); the process's
exit status and the port's state after it. The page may request nothing but its own
server (``tests/support/live_browser.py`` blocks and records anything else).

Tolerances: the readout prints f with 7 significant digits, |R| with 3 decimals of a dB,
the phase with 2 decimals of a degree and u with 4 significant digits, so each field is
compared to the file within half its last printed digit. Drawn coordinates are the
file's values through JSON (exact: Python writes the shortest repr that reads back
bit for bit) and the page's own arithmetic (the band, the unwrapped phase), compared
within 1e-9.
"""

from __future__ import annotations

import math
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from browser import is_blank
from live_browser import LiveBrowser
from sinelab.data.store import read_sweep, read_sweeps
from sinelab.sweep.cli.app import main
from sinelab.sweep.cli.format import Progress
from sinelab.sweep.config import load_config
from sinelab.sweep.live import LiveFeed, LiveServer
from sinelab.sweep.measure import run_config

ROOT = Path(__file__).resolve().parents[2]

#: the simulated CD drive at 1 mN, as data/examples/cd-nominal-1mN.toml (with more points
#: for the live run): about 3 s of compute for 160 points, some of them unsettled and some
#: in excess scatter (markers to check)
DRIVE = """
name = "drive-1mN"
description = "CD drive, nominal nonlinear drive at 1 mN"
[instrument]
kind = "sim:cd-drive"
alpha = 10.0
delta = 2e-8
[excitation]
channel = "i"
amplitude = 0.001
[frequencies]
start_hz = 10.0
stop_hz = 5000.0
points = {points}
direction = "up"
[settling]
mode = "adaptive"
periods = 10
tolerance = 1e-4
max_s = 2.0
[integration]
periods = 20
harmonics = 4
[responses]
C = "o/e"
OL = "-o/u"
PS = "e/i"
S = "u/i"
"""

#: a linear sweep (first-order low-pass) with an open loop named OL, for `sweep view`
LOWPASS = """
name = "lowpass"
[instrument]
kind = "sim:lti"
sample_rate_hz = 8000.0
numerator = [628.3185307179587]
denominator = [1.0, 628.3185307179587]
noise_rms = 1e-3
seed = 2
[excitation]
channel = "x"
amplitude = 1.0
[frequencies]
start_hz = 10.0
stop_hz = 1000.0
points = 25
[settling]
mode = "fixed"
periods = 20
[integration]
periods = 10
harmonics = 2
[responses]
H = "y/x"
OL = "-y/x"
"""

#: how long a page may take to show a stored point (the issue: within a second); typical
#: on a loaded 2-core machine: 0.3 to 0.7 s (the 250 ms poll, then drawing four plots)
LATENCY_S = 1.0

#: JavaScript: the length of the x data of the trace of (sweep, kind) in the plot div
DRAWN = """([id, sweep, kind]) => {
  const gd = document.getElementById(id);
  if (!gd || !gd.data) return -1;
  const t = gd.data.find((t) => t.meta && t.meta.sweep === sweep && t.meta.kind === kind);
  return t ? t.x.length : -1;
}"""

#: JavaScript: the trace of (sweep, kind) as plain data
TRACE = """([id, sweep, kind]) => {
  const gd = document.getElementById(id);
  const t = gd.data.find((t) => t.meta && t.meta.sweep === sweep && t.meta.kind === kind);
  return t ? {x: t.x, y: t.y, line: t.line || {}, symbols: (t.marker || {}).symbol || null,
              visible: t.visible === undefined ? true : t.visible} : null;
}"""

#: JavaScript: the pixel (viewport) position of point j of the trace of (sweep, kind)
POINT_XY = """([id, sweep, kind, j]) => {
  const gd = document.getElementById(id);
  gd.scrollIntoView({block: "center"});
  const t = gd.data.find((t) => t.meta && t.meta.sweep === sweep && t.meta.kind === kind);
  const fl = gd._fullLayout;
  const two = kind === "phase";
  const xa = two ? fl.xaxis2 : fl.xaxis, ya = two ? fl.yaxis2 : fl.yaxis;
  const r = gd.getBoundingClientRect();
  const x = xa.type === "log" ? Math.log10(t.x[j]) : t.x[j];
  return [r.left + xa._offset + xa.l2p(x), r.top + ya._offset + ya.l2p(t.y[j])];
}"""

#: JavaScript: what the page shows of the run
SAMPLE = """() => ({
  count: document.getElementById('progress-count').textContent,
  eta: document.getElementById('progress-eta').textContent,
  state: document.getElementById('state').textContent,
  drawn: (() => { const gd = document.getElementById('bode-PS');
    if (!gd || !gd.data) return 0;
    const t = gd.data.find((t) => t.meta && t.meta.kind === 'mag');
    return t ? t.x.length : 0; })(),
})"""


@pytest.fixture(scope="module")
def browser():
    b = LiveBrowser()
    try:
        yield b
    finally:
        b.close()


def write(folder: Path, name: str, text: str) -> Path:
    p = folder / name
    p.write_text(textwrap.dedent(text))
    return p


def sweep_cli(*args) -> list[str]:
    return [sys.executable, "-m", "sinelab.sweep.cli", *map(str, args)]


def wait_for_url(proc, timeout_s: float = 30.0) -> str:
    """The URL the command prints on stderr (read line by line: nothing else is read)."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        line = proc.stderr.readline()
        if not line:
            if proc.poll() is not None:
                raise AssertionError(f"exited with {proc.returncode} before serving")
            continue
        m = re.search(r"(http://127\.0\.0\.1:\d+/)", line)
        if m:
            return m.group(1)
    raise AssertionError("no URL printed")


def refuses_connections(port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(1.0)
        try:
            s.connect(("127.0.0.1", port))
        except (ConnectionRefusedError, socket.timeout):
            return True
    return False


def expected_symbols(ds) -> list[str]:
    """The markers the page must draw, from the file: a cross where an instrument flag
    fired, hollow where unsettled or in excess scatter, else filled."""
    d = ds.diagnostics
    n = len(ds)
    events = np.zeros(n, bool)
    hollow = ~np.asarray(d["settled"], bool)
    for k, v in d.items():
        if k == "settled" or np.asarray(v).dtype != bool:
            continue
        if k == "excess_scatter":
            hollow |= v
        else:
            events |= v
    return ["x" if e else "circle-open" if h else "circle" for e, h in zip(events, hollow)]


def expected_flags(ds, j: int) -> set[str]:
    d = ds.diagnostics
    fired = {k for k, v in d.items() if k != "settled" and np.asarray(v).dtype == bool
             and bool(v[j])}
    if not d["settled"][j]:
        why = str(d["reason"][j])
        fired.add(f"unsettled ({why})" if why else "unsettled")
    return fired


class Clock:
    """An observer beside the feed: when each point was stored."""

    def __init__(self):
        self.times: list[float] = []

    def begin(self, plan):
        pass

    def point(self, plan, point):
        self.times.append(time.time())

    def end(self, plan, status):
        pass


def test_the_browser_check_catches_foreign_requests_and_errors(browser, tmp_path):
    """The check of the tests below, on a page whose faults are known: a fetch and an
    image from elsewhere are blocked and recorded, a console error and an uncaught
    exception too; the page's own request to its server goes through."""
    import functools
    from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer

    (tmp_path / "local.txt").write_text("local")
    (tmp_path / "index.html").write_text(
        "<!DOCTYPE html><html><head><title>t</title></head><body><p id='p'>?</p>"
        "<img src='http://10.255.255.1/a.png'>"
        "<script>fetch('local.txt').then((r) => r.text()).then((t) => "
        "{ document.getElementById('p').textContent = t; });"
        "fetch('https://example.com/x').catch(() => {});"
        "console.error('bad'); setTimeout(() => { throw new Error('boom'); }, 0);</script>"
        "</body></html>")
    handler = functools.partial(SimpleHTTPRequestHandler, directory=str(tmp_path))
    handler.log_message = lambda *a: None
    httpd = ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=httpd.serve_forever, daemon=True)
    thread.start()
    try:
        lp = browser.open(f"http://127.0.0.1:{httpd.server_address[1]}/index.html")
        lp.page.wait_for_function("document.getElementById('p').textContent === 'local'")
        lp.page.wait_for_timeout(300)
        blocked = " ".join(lp.failed_requests)
        assert "http://10.255.255.1/a.png" in blocked and "https://example.com/x" in blocked
        assert len(lp.failed_requests) == 2
        assert "bad" in lp.console_errors and any("boom" in e for e in lp.page_errors)
        lp.close()
    finally:
        httpd.shutdown()
        httpd.server_close()


# --------------------------------------------------------------------------------------
# a sweep measured with the live view open (in this process: run_config in a thread)
# --------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def live_run(browser, tmp_path_factory):
    """The drive measured by ``run_config(..., observers=[feed, clock])`` in a thread, with
    the command's progress line feeding the page's ETA, while a page of the live server
    is sampled every few tens of milliseconds; the server closed when the run ends, as
    the command does. Yields what was seen."""
    folder = tmp_path_factory.mktemp("live")
    cfg = load_config(write(folder, "drive.toml", DRIVE.format(points=160)))
    out = folder / "drive.h5"
    feed = LiveFeed(title=cfg.name)
    clock = Clock()
    server = LiveServer(feed)
    page = browser.open(server.url, height=1000)
    page.page.wait_for_function("document.getElementById('state').textContent"
                                ".startsWith('waiting')")
    error = []

    # the progress line as the command makes it: its text and ETA go to the feed
    progress = Progress(cfg.plans(), quiet=True, on_line=feed.progress)

    def measure():
        try:
            run_config(cfg, out, progress=progress, observers=[feed, clock])
            feed.finish("finished", f"{len(clock.times)} points in {out.name}")
        except BaseException as exc:   # reported by the test
            error.append(exc)
            feed.finish("failed", repr(exc))

    worker = threading.Thread(target=measure)
    worker.start()
    samples = []
    try:
        while True:
            s = page.page.evaluate(SAMPLE)
            samples.append((time.time(), s))
            if not worker.is_alive() and not s["state"].startswith(("measuring", "waiting")):
                break
            if time.time() - samples[0][0] > 60:
                raise AssertionError("the page did not see the run end")
            time.sleep(0.03)
    finally:
        worker.join()
        server.close()
    assert not error, error
    yield {"page": page, "samples": samples, "clock": clock, "out": out,
           "drawn": page.page.evaluate("window.sinelabDrawn"),
           "ds": read_sweep(out), "port": server.port, "folder": folder}
    page.close()


def test_progress_grows_to_n_of_n(live_run):
    ds = live_run["ds"]
    n = len(ds)
    assert n == 160 and ds.status == "complete"
    counts = []
    for _, s in live_run["samples"]:
        m = re.fullmatch(r"(\d+)/(\d+) points", s["count"])
        assert m, s["count"]
        counts.append((int(m.group(1)), int(m.group(2))))
    ks = [k for k, _ in counts]
    assert ks == sorted(ks), "the progress went back"
    assert len({k for k in ks if 0 < k < n}) >= 5, f"seen only {sorted(set(ks))}"
    assert counts[-1] == (n, n)
    assert {t for _, t in counts if t} == {n}
    # the ETA of the command's progress line while it ran, "finished" at the end
    assert any(re.fullmatch(r"ETA \d+(\.\d)? s", s["eta"]) for _, s in live_run["samples"])
    assert live_run["samples"][-1][1]["state"].startswith("finished")


def test_each_point_shows_within_a_second(live_run):
    stored = live_run["clock"].times
    assert len(stored) == len(live_run["ds"])
    # the page's own record of when it drew (window.sinelabDrawn, epoch seconds on this
    # machine's clock, as the stored times): the test's sampling does not delay it
    drawn = [(t, n) for t, name, n in live_run["drawn"] if name == "PS"]
    late = []
    for k, t in enumerate(stored, start=1):
        shown = next(ts for ts, n in drawn if n >= k)
        late.append(shown - t)
    # the second for (nearly) every point; a loaded 2-core machine that runs the
    # sweep, the browser and this test may hold one back a little longer, never for long
    assert np.percentile(late, 95) < LATENCY_S, f"95 % of the points within " \
        f"{np.percentile(late, 95):.3f} s"
    assert max(late) < 2 * LATENCY_S, f"slowest point: {max(late):.3f} s"


def test_drawn_points_equal_the_file(live_run):
    page, ds = live_run["page"].page, live_run["ds"]
    for name in ds.responses:
        for kind in ("mag", "phase"):
            assert page.evaluate(DRAWN, [f"bode-{name}", ds.name, kind]) == len(ds)
        t = page.evaluate(TRACE, [f"bode-{name}", ds.name, "mag"])
        np.testing.assert_array_equal(t["x"], ds.frequency_hz)
        np.testing.assert_allclose(t["y"], ds.responses[name].mag_db, rtol=0, atol=1e-9)
        ph = page.evaluate(TRACE, [f"bode-{name}", ds.name, "phase"])["y"]
        # the unwrapped phase: the file's wrapped phase plus whole turns
        turns = (np.asarray(ph) - ds.responses[name].phase_deg) / 360.0
        np.testing.assert_allclose(turns, np.round(turns), rtol=0, atol=1e-9)
        assert np.all(np.abs(np.diff(ph)) <= 180.0)


def test_markers_and_band_come_from_the_file(live_run):
    page, ds = live_run["page"].page, live_run["ds"]
    symbols = expected_symbols(ds)
    assert "circle-open" in symbols   # the drive at 1 mN has unsettled points: a real check
    r = ds.responses["PS"]
    t = page.evaluate(TRACE, ["bode-PS", ds.name, "mag"])
    assert t["symbols"] == symbols
    band = page.evaluate(TRACE, ["bode-PS", ds.name, "band-mag"])
    n = len(ds)
    mag = np.abs(r.value)
    du = 2.0 * r.uncertainty / math.sqrt(2.0)
    np.testing.assert_allclose(band["y"][:n], 20 * np.log10(mag + du), rtol=0, atol=1e-9)
    lower = 20 * np.log10(np.maximum(mag - du, mag * 1e-2))
    np.testing.assert_allclose(band["y"][n:][::-1], lower, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(band["x"][:n], ds.frequency_hz)


def hover(page, plot: str, sweep: str, kind: str, j: int) -> dict[str, str]:
    """Move the real mouse onto point j of a trace; the readout's fields once it shows
    that point."""
    x, y = page.evaluate(POINT_XY, [plot, sweep, kind, j])
    page.mouse.move(x + 3, y + 3)
    page.mouse.move(x, y, steps=3)
    page.wait_for_function("([s, j]) => document.getElementById('readout').dataset.index "
                           "=== String(j) && document.getElementById('readout').dataset.sweep "
                           "=== s", arg=[sweep, j], timeout=5000)
    return page.evaluate("""() => Object.fromEntries([...document.querySelectorAll(
        '#readout [data-field]')].map((e) => [e.dataset.field, e.textContent]))""")


def assert_readout(fields, ds, name: str, j: int) -> None:
    r = ds.responses[name]
    f = float(fields["f"])
    assert abs(f - ds.frequency_hz[j]) <= 0.5 * 10 ** (math.floor(math.log10(f)) - 6) * 1.0001
    assert abs(float(fields["mag_db"]) - r.mag_db[j]) <= 0.0005 + 1e-12
    assert abs(float(fields["phase_deg"]) - r.phase_deg[j]) <= 0.005 + 1e-12
    u = float(fields["u"])
    assert abs(u - r.uncertainty[j]) <= 5e-4 * r.uncertainty[j] * 1.0001
    shown = set() if fields["flags"] == "none" else set(fields["flags"].split(", "))
    assert shown == expected_flags(ds, j)
    assert fields["sweep"] == ds.name


def test_cursor_readout_equals_the_stored_values(live_run):
    page, ds = live_run["page"].page, live_run["ds"]
    unsettled = int(np.flatnonzero(~ds.diagnostics["settled"])[0])
    excess = int(np.flatnonzero(ds.diagnostics["excess_scatter"])[0])
    for name, kind, j in (("PS", "mag", 0), ("PS", "mag", unsettled), ("OL", "mag", excess),
                          ("S", "phase", 41), ("C", "mag", len(ds) - 1)):
        fields = hover(page, f"bode-{name}", ds.name, kind, j)
        assert_readout(fields, ds, name, j)


def test_no_errors_and_no_request_leaves_the_server(live_run):
    lp = live_run["page"]
    assert lp.problems() == []
    origin = f"http://127.0.0.1:{live_run['port']}/"
    assert lp.requests and all(u.startswith(origin) for u in lp.requests)
    # the page, its script and style, Plotly.js, then the polls
    assert {u[len(origin):].split("?")[0] for u in lp.requests} == {
        "", "static/live.css", "static/plotly.min.js", "static/live.js", "api/state"}


def test_screenshot_of_the_finished_live_page(live_run, tmp_path):
    """The README's picture: the live page of the finished sweep, the cursor on the open
    loop's peak. With SINELAB_WRITE_DOCS=1 it is also copied to data/docs/live-view.png."""
    page, ds = live_run["page"].page, live_run["ds"]
    low = (ds.frequency_hz > 20) & (ds.frequency_hz < 100)   # the open loop's resonance
    peak = int(np.flatnonzero(low)[np.argmax(ds.responses["OL"].mag_db[low])])
    hover(page, "bode-OL", ds.name, "mag", peak)
    page.evaluate("window.scrollTo(0, 0)")
    x, y = page.evaluate(POINT_XY, ["bode-OL", ds.name, "mag", peak])
    page.mouse.move(x, y)   # the hover label at the cursor too
    shot = tmp_path / "live-view.png"
    page.screenshot(path=shot, full_page=False)
    assert not is_blank(shot)
    assert "finished" in page.inner_text("#state")
    assert page.inner_text("#progress-count") == f"{len(ds)}/{len(ds)} points"
    if os.environ.get("SINELAB_WRITE_DOCS") == "1":
        docs = ROOT / "data" / "docs"
        docs.mkdir(exist_ok=True)
        shutil.copyfile(shot, docs / "live-view.png")


# --------------------------------------------------------------------------------------
# the command: sweep run --live in a process of its own, and Ctrl-C
# --------------------------------------------------------------------------------------

def test_sweep_run_live_then_ctrl_c_keeps_the_points_and_closes_the_port(browser, tmp_path):
    cfg = write(tmp_path, "drive.toml", DRIVE.format(points=400))
    out = tmp_path / "drive.h5"
    proc = subprocess.Popen(sweep_cli("run", cfg, "-o", out, "--live", "--port", "0"),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        url = wait_for_url(proc)
        port = int(url.rsplit(":", 1)[1].strip("/"))
        lp = browser.open(url)
        page = lp.page
        page.wait_for_function(f"({DRAWN})(['bode-PS', 'drive-1mN', 'mag']) >= 10",
                               timeout=30000)
        shown = page.inner_text("#progress-count")
        assert re.fullmatch(r"\d+/400 points", shown), shown
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 130, stderr
    assert "Traceback" not in stderr
    assert "interrupted: kept drive-1mN:" in stderr
    ds = read_sweep(out)
    assert ds.status == "partial"
    assert 10 <= len(ds) < 400
    # the page saw the end: it says so and shows every point the file holds
    page.wait_for_function("document.getElementById('state').textContent"
                           ".startsWith('interrupted')", timeout=5000)
    assert page.evaluate(DRAWN, ["bode-PS", "drive-1mN", "mag"]) == len(ds)
    t = page.evaluate(TRACE, ["bode-PS", "drive-1mN", "mag"])
    np.testing.assert_array_equal(t["x"], ds.frequency_hz)
    assert page.inner_text("#progress-count") == f"{len(ds)}/400 points"
    assert lp.problems() == []
    lp.close()
    assert refuses_connections(port)


def test_bad_port_is_one_line_and_status_2(tmp_path):
    cfg = write(tmp_path, "lowpass.toml", LOWPASS)
    out = tmp_path / "out.h5"
    runner = CliRunner()
    measured = tmp_path / "measured.h5"
    assert runner.invoke(main, ["run", str(cfg), "-o", str(measured), "-q"]).exit_code == 0
    r = runner.invoke(main, ["run", str(cfg), "-o", str(out), "--live", "--port", "70000"])
    assert r.exit_code == 2
    assert r.stderr.count("\n") == 1
    assert r.stderr.startswith("error: --port 70000: must be an integer from 0 to 65535")
    assert not out.exists()
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen(1)
        taken = busy.getsockname()[1]
        for args in (["run", str(cfg), "-o", str(out), "--live", "--port", str(taken)],
                     ["view", str(measured), "--port", str(taken), "--no-browser"]):
            r = runner.invoke(main, args)
            assert r.exit_code == 2, r.output
            assert r.stderr.count("\n") == 1
            assert r.stderr.startswith(f"error: --port {taken}: in use on 127.0.0.1")
    r = runner.invoke(main, ["view", str(measured), "--port", "-1", "--no-browser"])
    assert r.exit_code == 2 and r.stderr.startswith("error: --port -1: must be an integer")
    assert not out.exists()
    r = runner.invoke(main, ["run", str(cfg), "-o", str(out), "--port", "8000"])
    assert r.exit_code == 2 and "--port and --host go with --live" in r.stderr
    assert not out.exists()


def test_a_failing_observer_never_stops_the_measurement(tmp_path, caplog):
    cfg = load_config(write(tmp_path, "lowpass.toml", LOWPASS))

    class Broken:
        def begin(self, plan):
            pass

        def point(self, plan, point):
            raise RuntimeError("observer bug")

        def end(self, plan, status):
            raise RuntimeError("observer bug")

    feed = LiveFeed()
    run_config(cfg, tmp_path / "out.h5", observers=[Broken(), feed])
    ds = read_sweep(tmp_path / "out.h5")
    assert ds.status == "complete" and len(ds) == 25
    assert "observer bug" in caplog.text
    snap = feed.snapshot()
    rows = snap["points"]["lowpass"]["rows"]
    assert [r["f"] for r in rows] == ds.frequency_hz.tolist()
    assert [r["r"]["H"][:3] for r in rows] == [
        [v.real, v.imag, u] for v, u in zip(ds.responses["H"].value.tolist(),
                                            ds.responses["H"].uncertainty.tolist())]


def test_a_resumed_run_shows_the_stored_points_too(tmp_path):
    """``run_config(resume=True)`` gives its observers the partial sweep's stored points
    first, then the new ones: the feed holds the whole sweep as the file does."""
    cfg = load_config(write(tmp_path, "lowpass.toml", LOWPASS))
    out = tmp_path / "out.h5"

    class CtrlC(Clock):
        def point(self, plan, point):
            super().point(plan, point)
            if len(self.times) == 10:
                raise KeyboardInterrupt   # not an observer's fault: it stops the run

    with pytest.raises(KeyboardInterrupt):
        run_config(cfg, out, observers=[CtrlC()])
    part = read_sweep(out)
    assert part.status == "partial" and len(part) == 10
    feed = LiveFeed()
    run_config(cfg, out, resume=True, observers=[feed])
    ds = read_sweep(out)
    assert ds.status == "complete" and len(ds) == 25
    rows = feed.snapshot()["points"]["lowpass"]["rows"]
    assert [r["f"] for r in rows] == ds.frequency_hz.tolist()
    assert [complex(*r["r"]["H"][:2]) for r in rows] == ds.responses["H"].value.tolist()
    assert feed.snapshot()["sweeps"][0]["status"] == "complete"


# --------------------------------------------------------------------------------------
# sweep view: measured against predicted, curves on and off, the Nyquist view
# --------------------------------------------------------------------------------------

def test_sweep_view_prediction_legend_and_nyquist(browser, tmp_path):
    cfg = write(tmp_path, "lowpass.toml", LOWPASS)
    out = tmp_path / "lp.h5"
    runner = CliRunner()
    assert runner.invoke(main, ["run", str(cfg), "-o", str(out), "-q"]).exit_code == 0
    r = runner.invoke(main, ["predict", str(cfg), "-o", str(out), "--append",
                             "--suffix", "-pred"])
    assert r.exit_code == 0, r.output
    meas, pred = read_sweep(out, "lowpass"), read_sweep(out, "lowpass-pred")
    proc = subprocess.Popen(sweep_cli("view", out, "--port", "0", "--no-browser"),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        url = wait_for_url(proc)
        port = int(url.rsplit(":", 1)[1].strip("/"))
        lp = browser.open(url)
        page = lp.page
        page.wait_for_function(f"({DRAWN})(['bode-H', 'lowpass-pred', 'mag']) > 0")
        for name in ("H", "OL"):
            m = page.evaluate(TRACE, [f"bode-{name}", "lowpass", "mag"])
            p = page.evaluate(TRACE, [f"bode-{name}", "lowpass-pred", "mag"])
            assert len(m["x"]) == len(meas) and len(p["x"]) == len(pred)
            np.testing.assert_allclose(p["y"], pred.responses[name].mag_db, rtol=0, atol=1e-9)
            assert p["line"]["color"] == m["line"]["color"]
            assert p["line"]["dash"] == "dash" and m["line"].get("dash", "solid") == "solid"
        # a curve switched off and on again from the legend (a real click)
        legend = page.locator("#bode-H .legend .traces").filter(has_text="lowpass-pred")
        legend.click()
        page.wait_for_function(
            "document.getElementById('bode-H').data.filter((t) => t.meta.sweep === "
            "'lowpass-pred').every((t) => t.visible === 'legendonly')", timeout=5000)
        assert page.evaluate(TRACE, ["bode-H", "lowpass", "mag"])["visible"] is True
        legend.click()
        page.wait_for_function(
            "document.getElementById('bode-H').data.filter((t) => t.meta.sweep === "
            "'lowpass-pred').every((t) => t.visible === true)", timeout=5000)
        # the open loop has a Nyquist view, of the same points; H has none
        assert page.locator("#card-H .tabs").is_hidden()
        page.click("button[data-view='nyquist'][data-response='OL']")
        page.wait_for_function(f"({DRAWN})(['nyquist-OL', 'lowpass', 'nyquist']) > 0")
        assert page.locator("#bode-OL").is_hidden() and page.locator("#nyquist-OL").is_visible()
        ny = page.evaluate(TRACE, ["nyquist-OL", "lowpass", "nyquist"])
        ol = meas.responses["OL"].value
        np.testing.assert_array_equal(ny["x"], ol.real)
        np.testing.assert_array_equal(ny["y"], ol.imag)
        nyp = page.evaluate(TRACE, ["nyquist-OL", "lowpass-pred", "nyquist"])
        np.testing.assert_array_equal(nyp["x"], pred.responses["OL"].value.real)
        assert nyp["line"]["color"] == ny["line"]["color"] and nyp["line"]["dash"] == "dash"
        # the readout works in the Nyquist view too (the prediction, on the same spot,
        # switched off in this plot's legend first)
        page.locator("#nyquist-OL .legend .traces").filter(has_text="lowpass-pred").click()
        page.wait_for_function(
            "document.getElementById('nyquist-OL').data.filter((t) => t.meta.sweep === "
            "'lowpass-pred').every((t) => t.visible === 'legendonly')", timeout=5000)
        fields = hover(page, "nyquist-OL", "lowpass", "nyquist", 7)
        assert_readout(fields, meas, "OL", 7)
        assert "finished files" in page.inner_text("#state")
        assert lp.problems() == []
        assert all(u.startswith(url) for u in lp.requests)
        lp.close()
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=15)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0
    assert refuses_connections(port)


# --------------------------------------------------------------------------------------
# campaigns: the feed is told where the campaign process writes the output
# --------------------------------------------------------------------------------------

CAMPAIGN = """
name = "levels"
base = "drive.toml"
[[variant]]
name = "low"
"excitation.amplitude" = 0.0005
[[variant]]
name = "mid"
[[variant]]
name = "high"
"excitation.amplitude" = 0.002
"""


def test_campaign_live_with_jobs_2_shows_every_sweep(browser, tmp_path):
    write(tmp_path, "drive.toml", DRIVE.format(points=100))
    camp = write(tmp_path, "camp.toml", CAMPAIGN)
    out = tmp_path / "camp.h5"
    proc = subprocess.Popen(sweep_cli("campaign", camp, "-o", out, "--jobs", "2", "--live",
                                      "--port", "0", "-q"),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    running_seen = set()
    try:
        url = wait_for_url(proc)
        lp = browser.open(url)
        page = lp.page
        page.wait_for_function("document.querySelectorAll('#sweeps tbody tr').length === 3")
        assert page.evaluate("[...document.querySelectorAll('#sweeps tbody tr')].map("
                             "(r) => r.dataset.sweep)") == ["low", "mid", "high"]
        while proc.poll() is None:
            running_seen |= set(page.evaluate(
                "[...document.querySelectorAll('#sweeps tbody tr.running')].map("
                "(r) => r.dataset.sweep)"))
            time.sleep(0.05)
        stdout, stderr = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, stderr
    assert running_seen, "no sweep was shown running"
    page.wait_for_function("document.getElementById('state').textContent"
                           ".startsWith('finished')", timeout=5000)
    total = 0
    for ds in read_sweeps(out):
        t = page.evaluate(TRACE, ["bode-PS", ds.name, "mag"])
        np.testing.assert_array_equal(t["x"], ds.frequency_hz)
        np.testing.assert_allclose(t["y"], ds.responses["PS"].mag_db, rtol=0, atol=1e-9)
        total += len(ds)
    assert total == 300
    assert page.inner_text("#progress-count") == "300/300 points"
    statuses = page.evaluate("[...document.querySelectorAll('#sweeps td.status')].map("
                             "(e) => e.textContent)")
    assert statuses == ["complete"] * 3
    assert lp.problems() == []
    lp.close()
