"""`sweep report`: the content of a report from a small campaign, checked against the
metrics computed independently from the files; its PDF and figure outputs; its errors;
and the HTML opened for real in headless Chromium."""

from __future__ import annotations

import re
import textwrap
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from browser import chromium  # noqa: F401  (the fixture: Chromium installed when missing)
from configs import DRIVE_TOML
from sinelab.data.store import read_sweep
from sinelab.identify.stability import dataset_margins, measured_circle_criterion
from sinelab.sweep.cli.app import main

DRIVE = DRIVE_TOML

CAMPAIGN = """
name = "small"
base = "drive.toml"
predict = true
[[variant]]
name = "low"
"instrument.alpha" = 0.0
[[variant]]
name = "high"
"instrument.delta" = 0.0
[[variant]]
name = "nom1"
"excitation.amplitude" = 0.001
[[variant]]
name = "nom3"
"""

VARIANTS = ("low", "high", "nom1", "nom3")
RESPONSES = ("C", "OL", "PS", "S")
SECTIONS = ("overview", "bode", "nyquist", "margins", "dropout", "df", "time", "summary",
            "provenance")


def invoke(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    """A 4-variant campaign with predictions, a 3-frequency dropout study and a 40 Hz
    simulation, each made with the CLI as a user would."""
    from sinelab.data import shipped_path

    d = tmp_path_factory.mktemp("report")
    (d / "drive.toml").write_text(textwrap.dedent(DRIVE))
    (d / "camp.toml").write_text(textwrap.dedent(CAMPAIGN))
    r = invoke("campaign", d / "camp.toml", "-o", d / "camp.h5", "-q")
    assert r.exit_code == 0, r.output
    drop = Path(shipped_path("examples/cd-dropout.toml")).read_text()
    drop = re.sub(r"(?m)^points = 17.*$", "points = 3", drop)
    drop = re.sub(r"(?m)^start_hz = .*$", "start_hz = 25.0", drop)
    drop = re.sub(r"(?m)^stop_hz = .*$", "stop_hz = 200.0", drop)
    (d / "drop.toml").write_text(drop)
    r = invoke("dropout", d / "drop.toml", "-o", d / "drop.h5", "-q")
    assert r.exit_code == 0, r.output
    sim = Path(shipped_path("examples/cd-40hz.toml")).read_text()
    sim = re.sub(r"(?m)^duration_s = .*$", "duration_s = 0.05", sim)
    sim = re.sub(r"(?m)^settle_s = .*$", "settle_s = 0.1", sim)
    (d / "sim.toml").write_text(sim)
    r = invoke("simulate", d / "sim.toml", "-o", d / "sim.h5")
    assert r.exit_code == 0, r.output
    return d


class Page(HTMLParser):
    """Sections, figures (with their SVG element ids) and tables of a report."""

    def __init__(self):
        super().__init__()
        self.sections, self.figures, self.tables = [], {}, {}
        self._fig = self._table = self._row = None
        self._cell = None

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "section":
            self.sections.append(a["id"])
        elif tag == "figure":
            self._fig = a["id"][4:]
            self.figures[self._fig] = {"measured": int(a["data-measured"]),
                                       "predicted": int(a["data-predicted"]), "ids": []}
        elif self._fig is not None and "id" in a:
            self.figures[self._fig]["ids"].append(a["id"])
        elif tag == "table":
            self._table = a["id"][6:]
            self.tables[self._table] = []
        elif tag == "tr" and self._table is not None:
            self._row = []
        elif tag == "td" and self._row is not None:
            self._cell = [a.get("data-value"), ""]

    def handle_data(self, data):
        if self._cell is not None:
            self._cell[1] += data

    def handle_endtag(self, tag):
        if tag == "figure":
            self._fig = None
        elif tag == "table":
            self._table = None
        elif tag == "tr" and self._row is not None:
            if self._row:
                self.tables[self._table].append(self._row)
            self._row = None
        elif tag == "td" and self._cell is not None:
            self._row.append(tuple(self._cell))
            self._cell = None


@pytest.fixture(scope="module")
def report(inputs):
    out = inputs / "report.html"
    r = invoke("report", inputs / "camp.h5", inputs / "drop.h5", inputs / "sim.h5", "-o", out)
    assert r.exit_code == 0, r.output
    assert re.fullmatch(rf"wrote {re.escape(str(out))}: 4 curves, 10 figures\n", r.output)
    page = Page()
    page.feed(out.read_text())
    return out, page


def value(cell) -> float:
    return float(cell[0])


def test_every_section_is_present(report):
    _, page = report
    assert page.sections == list(SECTIONS)


def test_curves_per_figure_in_the_svg(report):
    """Each figure declares its curves, and its SVG holds exactly those lines."""
    _, page = report
    expect = {f"bode-{r}": (4, 4) for r in RESPONSES}
    expect.update({"nyquist-OL": (4, 4), "circle": (1, 1), "dropout-cd-dropout": (3, 3),
                   "df": (2, 1), "df-validity": (4, 0), "time-cd-40hz": (4, 0)})
    assert set(page.figures) == set(expect)
    for fid, (m, p) in expect.items():
        fig = page.figures[fid]
        assert (fig["measured"], fig["predicted"]) == (m, p), fid
    for r in RESPONSES:
        ids = page.figures[f"bode-{r}"]["ids"]
        for v in VARIANTS:
            # magnitude and phase lines of every curve, measured and predicted
            for kind in ("measured", "predicted"):
                assert f"{kind}|{v}|{r}" in ids and f"{kind}|{v}|{r}-phase" in ids, (r, v, kind)
    df_ids = page.figures["df"]["ids"]
    assert "measured|nom1|df" in df_ids and "measured|nom3|df" in df_ids
    assert "measured|low|df" not in df_ids   # alpha = 0: no describing function to show


def test_margins_table_equals_the_margins_computed_from_the_file(inputs, report):
    _, page = report
    rows = {(r[0][1], r[1][1]): r for r in page.tables["margins"]}
    assert len(rows) == 8
    for v in VARIANTS:
        for kind, name in (("measured", v), ("predicted", f"{v}-pred")):
            m = dataset_margins(read_sweep(inputs / "camp.h5", name))
            row = rows[(v, kind)]
            assert value(row[2]) == m.crossover_hz
            assert value(row[3]) == m.phase_margin_deg
            assert value(row[5]) == m.gain_margin_db
            assert value(row[7]) == m.modulus_margin
    # the high-gain limit has the smaller phase margin (the paper: 35 -> 23 deg)
    assert value(rows[("high", "measured")][3]) < value(rows[("low", "measured")][3]) - 8


def test_circle_criterion_table(inputs, report):
    _, page = report
    low, high = (read_sweep(inputs / "camp.h5", n) for n in ("low", "high"))
    cc = measured_circle_criterion(low, high, 10.0)
    row = page.tables["circle"][0]
    assert row[0][1] == "measured"
    assert value(row[1]) == cc.min_re_g and value(row[3]) == cc.alpha_max
    assert row[5][1] == "yes" and cc.alpha_max > 10   # the paper: holds for alpha = 10


def test_summary_table_worst_differences_recomputed(inputs, report):
    """The worst |dB| and |deg| per curve over the settled, unflagged points, recomputed
    from the measured and predicted values with plain numpy."""
    _, page = report
    rows = {(r[0][1], r[1][1], r[2][1]): r for r in page.tables["summary"]}
    for v in VARIANTS:
        m, p = (read_sweep(inputs / "camp.h5", n) for n in (v, f"{v}-pred"))
        ok = np.asarray(m.diagnostics["settled"], bool)
        for k, a in m.diagnostics.items():
            if k != "settled" and np.asarray(a).dtype == bool:
                ok &= ~np.asarray(a, bool)
        for r in RESPONSES:
            hm, hp = m.responses[r].value, p.responses[r].value
            dmag = np.abs(20 * np.log10(np.abs(hm) / np.abs(hp)))[ok]
            dph = np.abs((np.degrees(np.angle(hm / hp)) + 180) % 360 - 180)[ok]
            row = rows[(v, r, "all")]
            assert value(row[4]) == ok.sum()
            assert value(row[5]) == pytest.approx(dmag.max(), rel=1e-9, abs=1e-12)
            assert value(row[7]) == pytest.approx(dph.max(), rel=1e-9, abs=1e-9)
            assert value(row[6]) == pytest.approx(np.median(dmag), rel=1e-9, abs=1e-12)
    # the linear limits agree with their (exact, discrete) predictions to measurement
    # accuracy; the describing function is within the paper's half dB on |PS|
    assert value(rows[("low", "PS", "all")][5]) < 0.01
    assert value(rows[("nom3", "PS", "all")][5]) < 1.0


def test_verdicts_follow_the_tolerances(inputs, report):
    """A curve agrees exactly when its worst differences (the summary table's) are within
    both tolerances; with tolerances of 1e-9 the describing-function curves differ."""
    r = invoke("report", inputs / "camp.h5", "-o", inputs / "tight.html", "--tolerance-db",
               "1e-9", "--tolerance-deg", "1e-9")
    assert r.exit_code == 0, r.output
    for page, tol in ((report[1], (1.0, 10.0)), (None, (1e-9, 1e-9))):
        if page is None:
            page = Page()
            page.feed((inputs / "tight.html").read_text())
        worst = {(row[0][1], row[1][1]): (value(row[5]), value(row[7]))
                 for row in page.tables["summary"] if row[2][1] == "all"}
        verdicts = {(row[0][1], row[1][1]): row[4][1] for row in page.tables["overview"]}
        assert len(verdicts) == 16
        for key, v in verdicts.items():
            ok = worst[key][0] <= tol[0] and worst[key][1] <= tol[1]
            assert v == "agrees" if ok else v.startswith("differs: "), (key, v, worst[key])
    assert all(verdicts[(c, r)].startswith("differs") for c in ("nom1", "nom3")
               for r in RESPONSES)
    assert all(v == "agrees" for v in
               (row[4][1] for row in report[1].tables["overview"]))


def test_provenance_of_every_sweep(inputs, report):
    _, page = report
    rows = {r[0][1]: r for r in page.tables["provenance"]}
    assert set(rows) == set(VARIANTS) | {f"{v}-pred" for v in VARIANTS}
    for v in VARIANTS:
        meta = read_sweep(inputs / "camp.h5", v).metadata
        assert rows[v][1][1] == "measurement" and rows[v][2][1] == "complete"
        assert rows[v][3][1] == meta["started_utc"] and rows[v][5][1] == meta["software_version"]
    import html

    text = html.unescape(report[0].read_text())
    assert textwrap.dedent(CAMPAIGN).strip() in text   # the campaign file, whole
    for v in VARIANTS:   # and every sweep's resolved config
        assert read_sweep(inputs / "camp.h5", v).metadata["config_toml"] in text


def test_report_is_self_contained(report):
    """No scripts, and nothing referenced outside the file: every href and url() is an
    in-page anchor (XML namespace names are not references)."""
    text = report[0].read_text()
    assert "<script" not in text and "<img" not in text and "<link" not in text
    refs = re.findall(r"""(?:\bsrc|\bhref|xlink:href)\s*=\s*["']([^"']*)["']""", text)
    refs += re.findall(r"url\(([^)]*)\)", text)
    assert refs and all(r.strip("'\"").startswith("#") for r in refs), set(refs) - {""}
    assert text.count("<svg") == 10


def test_pdf_and_figures(inputs):
    pdf, figs = inputs / "report.pdf", inputs / "figs"
    r = invoke("report", inputs / "camp.h5", inputs / "drop.h5", inputs / "sim.h5", "-o", pdf,
               "--figures", figs, "--figure-format", "png")
    assert r.exit_code == 0, r.output
    data = pdf.read_bytes()
    assert data.startswith(b"%PDF-")
    pages = len(re.findall(rb"/Type\s*/Page\b", data))
    assert pages >= 1 + 10 + 5   # a title page, the figures, at least five tables
    pngs = sorted(p.name for p in figs.iterdir())
    assert pngs == sorted(f"{i}.png" for i in (
        *(f"bode-{r}" for r in RESPONSES), "nyquist-OL", "circle", "dropout-cd-dropout", "df",
        "df-validity", "time-cd-40hz"))
    import matplotlib.image as mpimg

    img = mpimg.imread(figs / "bode-PS.png")
    assert img.shape[0] > 300 and img.std() > 0.05   # a drawn figure, not an empty canvas


def test_plot_functions_draw_into_given_axes(inputs):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from sinelab.identify.report.build import build_report
    from sinelab.identify.report.figures import bode_comparison, nyquist_circle

    rep = build_report(inputs / "camp.h5")
    fig, (a, b) = plt.subplots(2, 1)
    axes, drawn = bode_comparison(rep.curves, "PS", axes=(a, b))
    assert axes == (a, b) and drawn == {"measured": 4, "predicted": 4, "fitted": 0, "hb": 0}
    assert len([ln for ln in a.get_lines() if ln.get_gid()]) == 8
    fig2, c = plt.subplots()
    assert nyquist_circle(rep.limits, ax=c)[0] is c
    plt.close(fig)
    plt.close(fig2)


@pytest.mark.parametrize("args, words", [
    (["report", "nope.h5", "-o", "r.html"], ["nope.h5", "no such file"]),
    (["report", "{camp}", "-o", "missing/r.html"], ["--output", "does not exist"]),
    (["report", "{camp}", "-o", "r.html", "--tolerance-db", "0"], ["--tolerance-db 0", "> 0"]),
    (["report", "{camp}", "-o", "r.html", "--thd-max", "-1"], ["--thd-max -1"]),
    (["report", "{camp}", "-o", "r.txt"], ["--format", "html, pdf"]),
])
def test_bad_input_one_line_exit_2_no_file(inputs, tmp_path, monkeypatch, args, words):
    monkeypatch.chdir(tmp_path)
    args = [a.replace("{camp}", str(inputs / "camp.h5")) for a in args]
    r = CliRunner().invoke(main, args)
    assert r.exit_code == 2, r.output
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), r.stderr
    for w in words:
        assert w in lines[0]
    assert list(tmp_path.iterdir()) == []


def test_a_failure_while_writing_leaves_no_file(inputs, tmp_path, monkeypatch):
    from sinelab.identify.report import html as report_html

    def boom(*_):
        raise RuntimeError("disk full")

    monkeypatch.setattr(report_html, "render_html", boom)
    from sinelab.identify.report.build import build_report

    with pytest.raises(RuntimeError):
        report_html.write_report(build_report(inputs / "camp.h5"), tmp_path / "r.html")
    assert list(tmp_path.iterdir()) == []


def test_report_opens_in_headless_chromium(report, tmp_path, chromium):
    from browser import is_blank, render_page

    shot = tmp_path / "report.png"
    res = render_page(report[0], shot, height=1400)
    assert res.console_errors == [] and res.page_errors == [] and res.failed_requests == []
    assert res.title == "small"
    for heading in ("Bode diagrams", "Stability margins", "Dropout levels",
                    "The describing function", "Provenance"):
        assert heading in res.text
    assert not is_blank(shot)
