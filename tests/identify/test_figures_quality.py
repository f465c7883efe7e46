"""Every figure of `sweep plot`, `sweep report` (and so `sweep reproduce`, which draws the
same figures) checked as a reader of a paper would check it, from the matplotlib Figure
objects themselves: axis labels with units; one unit per axis; readable ticks (decades
on frequency axes, at least three labelled phase ticks at multiples of 45 degrees); the
legend inside the figure and off the data; a prediction in its measurement's colour;
physical curve labels; coinciding curves merged with a legend entry that says so;
flag markers only where a flag means something; the circle criterion's G inside the
view; no phase drawn where the describing function is zero.

The inputs are made as a user makes them (a small campaign of the simulated CD drive with
its predictions, a plain sweep, a dropout study, a simulation). Every figure is written to
/tmp/s19figs/ as PNG for looking at."""

from __future__ import annotations

import os
import re
import tempfile
import textwrap
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from configs import DRIVE_TOML
from sinelab.data.store import Store
from sinelab.sweep.cli.app import main

import matplotlib
matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from sinelab.identify.report import _drawing as drawing  # noqa: E402
from sinelab.identify.report.build import build_report, curve_labels  # noqa: E402
from sinelab.identify.report.figures import (build_figures, close_figures,  # noqa: E402
                                            describing_function, time_series_overlay)
from sinelab.identify.report.plots import bode, save_bode  # noqa: E402

#: where the rendered figures go, to be looked at: SINELAB_FIGURES=folder, else a
#: temporary folder of the test session (os.environ read once, at import)
FIGS = Path(os.environ.get("SINELAB_FIGURES") or tempfile.mkdtemp(prefix="sinelab-figures-"))

DRIVE = DRIVE_TOML

# three low-gain (alpha = 0) sweeps at 1, 3, 9 mN: a linear loop, so they coincide; the
# 9 mN one loses track (|e| > e_max) at mid frequencies
CAMPAIGN = """
name = "quality"
base = "drive.toml"
predict = true
[[variant]]
name = "low-1mN"
"instrument.alpha" = 0.0
"excitation.amplitude" = 0.001
[[variant]]
name = "low-3mN"
"instrument.alpha" = 0.0
[[variant]]
name = "low-9mN"
"instrument.alpha" = 0.0
"excitation.amplitude" = 0.009
[[variant]]
name = "high"
"instrument.delta" = 0.0
[[variant]]
name = "nom1"
"excitation.amplitude" = 0.001
[[variant]]
name = "nom3"
"""

#: the physical labels of the variants, written out from the campaign above: the
#: excitation amplitude, alpha and delta vary between them
LABELS = {"low-1mN": "1 mN, α = 0, δ = 20 nm", "low-3mN": "3 mN, α = 0, δ = 20 nm",
          "low-9mN": "9 mN, α = 0, δ = 20 nm", "high": "3 mN, α = 10, δ = 0",
          "nom1": "1 mN, α = 10, δ = 20 nm", "nom3": "3 mN, α = 10, δ = 20 nm"}
UNITS = {"C": "N/m", "OL": "N/N", "PS": "m/N", "S": "N/N"}


def invoke(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    from sinelab.data import shipped_path

    d = tmp_path_factory.mktemp("figq")
    (d / "drive.toml").write_text(textwrap.dedent(DRIVE))
    (d / "camp.toml").write_text(textwrap.dedent(CAMPAIGN))
    r = invoke("campaign", d / "camp.toml", "-o", d / "camp.h5", "-q")
    assert r.exit_code == 0, r.output
    r = invoke("run", d / "drive.toml", "-o", d / "plain.h5", "-q")
    assert r.exit_code == 0, r.output
    drop = Path(shipped_path("examples/cd-dropout.toml")).read_text()
    drop = re.sub(r"(?m)^points = .*$", "points = 3", drop)
    drop = re.sub(r"(?m)^start_hz = .*$", "start_hz = 25.0", drop)
    drop = re.sub(r"(?m)^stop_hz = .*$", "stop_hz = 200.0", drop)
    (d / "drop.toml").write_text(drop)
    r = invoke("dropout", d / "drop.toml", "-o", d / "drop.h5", "-q")
    assert r.exit_code == 0, r.output
    sim = Path(shipped_path("examples/cd-black-dot.toml")).read_text()
    (d / "sim.toml").write_text(sim)
    r = invoke("simulate", d / "sim.toml", "-o", d / "sim.h5")
    assert r.exit_code == 0, r.output
    FIGS.mkdir(parents=True, exist_ok=True)
    return d


@pytest.fixture(scope="module")
def datasets(inputs):
    with Store(inputs / "camp.h5", "r") as s:
        return {n: s.read(n).by_frequency() for n in s.names()}


@pytest.fixture(scope="module")
def report(inputs):
    return build_report([inputs / "camp.h5", inputs / "drop.h5", inputs / "sim.h5"])


@pytest.fixture(scope="module")
def figures(report):
    figs = build_figures(report)
    for f in figs:
        f.figure.savefig(FIGS / f"report-{f.id}.png", dpi=110)
    yield {f.id: f for f in figs}
    close_figures(figs)


# -- the checks, on any Figure ---------------------------------------------------------------


_DRAWN: set[int] = set()


def _renderer(fig):
    """The figure's renderer, the figure drawn once (the checks do not change it)."""
    if id(fig) not in _DRAWN:
        fig.canvas.draw()
        _DRAWN.add(id(fig))
    return fig.canvas.get_renderer()


def legend_off_the_data(fig) -> int:
    """Every legend lies inside the figure and overlaps no axes; returns how many."""
    r = _renderer(fig)
    legends = list(fig.legends) + [ax.get_legend() for ax in fig.axes if ax.get_legend()]
    box = fig.bbox
    for leg in legends:
        e = leg.get_window_extent(r)
        assert e.x0 >= box.x0 - 1 and e.y0 >= box.y0 - 1 and e.x1 <= box.x1 + 1 \
            and e.y1 <= box.y1 + 1, (e, box)
        for ax in fig.axes:
            assert not e.overlaps(ax.get_window_extent(r)), (ax.get_ylabel(), e)
    return len(legends)


def labels_inside(fig) -> None:
    """Axis labels and tick labels within the figure (nothing cut off)."""
    r = _renderer(fig)
    w, h = fig.bbox.width, fig.bbox.height
    for ax in fig.axes:
        for t in (ax.xaxis.label, ax.yaxis.label):
            if t.get_text() and t.get_visible():
                e = t.get_window_extent(r)
                assert e.x0 >= -1 and e.y0 >= -1 and e.x1 <= w + 1 and e.y1 <= h + 1, t


def units_in_brackets(ax, which="y") -> str:
    label = ax.get_ylabel() if which == "y" else ax.get_xlabel()
    m = re.search(r"\[([^\]]+)\]", label)
    assert m, f"{which} label {label!r} has no unit in brackets"
    return m.group(1)


def visible_ticks(ax, which="y"):
    """Major tick locations within the view, and the texts of the tick labels (major and
    minor) shown within it."""
    _renderer(ax.figure)
    axis = ax.yaxis if which == "y" else ax.xaxis
    lo, hi = sorted(ax.get_ylim() if which == "y" else ax.get_xlim())
    tol = 1e-9 * abs(hi - lo)
    locs = [v for v in axis.get_majorticklocs() if lo - tol <= v <= hi + tol]
    k = 1 if which == "y" else 0
    texts = [t.get_text() for t in axis.get_ticklabels(which="both")
             if t.get_text() and t.get_visible() and lo - tol <= t.get_position()[k] <= hi + tol]
    return np.asarray(locs), texts


def phase_ticks_readable(ax) -> None:
    _renderer(ax.figure)
    locs, texts = visible_ticks(ax, "y")
    assert locs.size >= 3 and len(texts) >= 3, (ax.get_ylabel(), locs, texts)
    lo, hi = sorted(ax.get_ylim())
    if hi - lo >= 135:
        assert np.allclose(locs / 45.0, np.round(locs / 45.0)), locs


def decade_ticks(ax) -> None:
    assert ax.get_xscale() == "log"
    _renderer(ax.figure)
    locs, texts = visible_ticks(ax, "x")
    assert locs.size >= 1 and np.allclose(np.log10(locs), np.round(np.log10(locs))), locs
    lo, hi = sorted(ax.get_xlim())
    if np.log10(hi / lo) >= 2:
        assert locs.size >= 2
    assert len(texts) >= 2, texts


def lines_by_gid(fig) -> dict:
    return {ln.get_gid(): ln for ax in fig.axes for ln in ax.get_lines() if ln.get_gid()}


def legend_texts(legend) -> list[str]:
    """The legend's entries, each on one line (long ones are wrapped in the figure)."""
    return [" ".join(t.get_text().split()) for t in legend.get_texts()]


def same_colour(a, b) -> bool:
    return np.allclose(matplotlib.colors.to_rgba(a), matplotlib.colors.to_rgba(b))


# -- sweep plot ------------------------------------------------------------------------------


def test_sweep_plot_one_pair_per_response_with_its_unit(inputs, datasets):
    """`sweep plot` of a campaign file (4 responses of 3 units, 6 sweeps and their
    predictions): a (magnitude, phase) pair per response, each magnitude axis in its
    response's unit, and every line on it of that response."""
    png = FIGS / "sweep-plot-campaign.png"
    r = invoke("plot", inputs / "camp.h5", "-o", png)
    assert r.exit_code == 0, r.output
    assert r.output.strip().endswith(f"{12 * 4} curves")
    with warnings.catch_warnings():
        warnings.simplefilter("error")   # no constrained-layout warning
        pairs, curves = bode(list(datasets.values()))
    fig = pairs[0][0].figure
    try:
        assert curves == 48 and len(pairs) == 4
        seen = set()
        for ax_mag, ax_ph in pairs:
            name = ax_mag.get_title().split(" = ")[0]
            seen.add(name)
            assert units_in_brackets(ax_mag) == f"dB re 1 {UNITS[name]}"
            assert units_in_brackets(ax_ph) == "deg"
            assert units_in_brackets(ax_ph, "x") == "Hz"
            for ax in (ax_mag, ax_ph):
                gids = [ln.get_gid() for ln in ax.get_lines() if ln.get_gid()]
                assert len(gids) == 12
                for g in gids:   # "measured|SWEEP|R" / "predicted|SWEEP|R(-phase)"
                    _, sweep, resp = g.split("|")
                    resp = resp.removesuffix("-phase")
                    assert resp == name
                    assert datasets[sweep].responses[resp].unit == UNITS[name]
            phase_ticks_readable(ax_ph)
            decade_ticks(ax_ph)
        assert seen == set(UNITS)
        assert fig.get_suptitle() == "campaign quality"
        assert legend_off_the_data(fig) == 1
        labels_inside(fig)
    finally:
        plt.close(fig)


def test_sweep_plot_predictions_in_their_measurements_colour(datasets):
    pairs, _ = bode(list(datasets.values()))
    fig = pairs[0][0].figure
    try:
        lines = lines_by_gid(fig)
        n = 0
        for gid, ln in lines.items():
            kind, sweep, resp = gid.split("|")
            if kind == "predicted":
                m = lines[f"measured|{sweep.removesuffix('-pred')}|{resp}"]
                assert same_colour(ln.get_color(), m.get_color()), gid
                assert ln.get_linestyle() == "--" and m.get_linestyle() == "-"
                assert ln.get_marker() in ("None", "", None)
                n += 1
        assert n == 6 * 4 * 2
        # measured points have markers (coinciding sweeps: once, on the first)
        for ax in fig.axes:
            measured = [ln for ln in ax.get_lines() if (ln.get_gid() or "").startswith("measured")]
            for c in {matplotlib.colors.to_hex(ln.get_color()) for ln in measured}:
                assert any(ln.get_marker() == "o" for ln in measured
                           if matplotlib.colors.to_hex(ln.get_color()) == c)
        # distinct colours for the curves that do not coincide: the three low-gain sweeps
        # share one, the others have their own
        col = {s: matplotlib.colors.to_hex(lines[f"measured|{s}|PS"].get_color())
               for s in LABELS}
        assert col["low-1mN"] == col["low-3mN"] == col["low-9mN"]
        assert len({col[s] for s in ("low-1mN", "high", "nom1", "nom3")}) == 4
        texts = legend_texts(fig.legends[0])
        assert "1 mN / 3 mN / 9 mN, α = 0, δ = 20 nm (3 coincide)" in texts
        assert all("_" not in t and "low-" not in t for t in texts), texts
    finally:
        plt.close(fig)


def test_the_band_covers_two_standard_uncertainties():
    """The band's edges hold 95.45 % of the magnitudes and phases of a complex value
    with standard uncertainty u (E|dH|^2 = u^2: u/sqrt 2 per component), as two standard
    deviations of a normal variable do (Monte Carlo, 4e5 draws: +-0.3 %)."""
    rng = np.random.default_rng(7)
    h, u = 0.5 * np.exp(0.3j), 0.004
    d = (rng.standard_normal(400_000) + 1j * rng.standard_normal(400_000)) * u / np.sqrt(2)
    x = h + d
    lo, hi = drawing.band_db(np.array([h]), np.array([u]))
    db = 20 * np.log10(np.abs(x))
    assert np.mean((db >= lo[0]) & (db <= hi[0])) == pytest.approx(0.9545, abs=0.003)
    w = drawing.band_deg(np.array([h]), np.array([u]))[0]
    dph = np.degrees(np.angle(x / h))
    assert np.mean(np.abs(dph) <= w) == pytest.approx(0.9545, abs=0.003)
    # where 2 u_c exceeds |H|, the lower edge stops BAND_FLOOR_DB below |H|
    lo, _ = drawing.band_db(np.array([1e-3]), np.array([1.0]))
    assert lo[0] == pytest.approx(-60.0 - drawing.BAND_FLOOR_DB)


def test_sweep_plot_draws_the_band_of_each_measured_point(datasets):
    ds = datasets["nom3"]
    pairs, _ = bode([ds], ["PS"])
    fig = pairs[0][0].figure
    try:
        ax_mag, _ = pairs[0]
        r = ds.responses["PS"]
        lo, hi = drawing.band_db(r.value, r.uncertainty)
        verts = np.concatenate([p.vertices for c in ax_mag.collections for p in c.get_paths()])
        for f, a, b in zip(ds.frequency_hz, lo, hi):
            ys = verts[np.isclose(verts[:, 0], f, rtol=1e-12), 1]
            assert ys.max() == pytest.approx(b, abs=1e-9) and ys.min() == pytest.approx(a, abs=1e-9)
        assert np.all(hi > r.mag_db) and np.all(lo < r.mag_db)
        assert fig.get_suptitle() == "nom3"
    finally:
        plt.close(fig)


def test_twenty_curves_twenty_colours_legend_in_the_figure(datasets):
    """With 20 sweeps the colours do not repeat and the legend stays inside the figure,
    off the data, with no constrained-layout warning."""
    base = datasets["nom3"]
    many = []
    for i in range(20):
        scale = 10 ** (i / 40)
        many.append(replace(base, name=f"sweep-{i:02d}", metadata={**base.metadata,
                    "campaign": "", "variant": ""}, responses={
                        k: replace(v, value=v.value * scale) for k, v in base.responses.items()}))
    assert len({matplotlib.colors.to_hex(c) for c in drawing.colours(20)}) == 20
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        pairs, curves = bode(many, ["PS", "C"])
        fig = pairs[0][0].figure
        fig.savefig(FIGS / "sweep-plot-20-curves.png", dpi=80)
    try:
        assert curves == 40
        cols = {matplotlib.colors.to_hex(ln.get_color()) for ln in pairs[0][0].get_lines()
                if ln.get_gid()}
        assert len(cols) == 20
        assert legend_off_the_data(fig) == 1
        labels_inside(fig)
    finally:
        plt.close(fig)


def test_save_bode_keeps_its_signature(inputs, tmp_path):
    with Store(inputs / "plain.h5", "r") as s:
        ds = s.read()
    out = tmp_path / "b.svg"
    assert save_bode([ds], out) == 4
    assert save_bode([ds], tmp_path / "c.png", responses=["PS"], title="my drive") == 1
    assert out.read_text().count("measured|drive|") >= 8


# -- the report's figures --------------------------------------------------------------------


def test_curve_labels_are_the_varied_parameters_with_units(datasets, report):
    names = list(LABELS)
    assert curve_labels([datasets[n] for n in names]) == [LABELS[n] for n in names]
    assert {c.label: c.legend for c in report.curves} == LABELS
    # one sweep: nothing varies, its name
    assert curve_labels([datasets["nom3"]]) == ["nom3"]


def test_every_report_figure_has_units_ticks_and_a_legend_off_the_data(figures):
    assert set(figures) == {"bode-C", "bode-OL", "bode-PS", "bode-S", "nyquist-OL", "circle",
                            "dropout-cd-dropout", "df", "df-validity", "time-cd-black-dot"}
    for fid, f in figures.items():
        fig = f.figure
        for ax in fig.axes:
            if any(ln.get_xydata().size for ln in ax.get_lines()):
                units_in_brackets(ax)
        units_in_brackets(fig.axes[-1], "x")
        assert legend_off_the_data(fig) >= 1, fid
        labels_inside(fig)
        for ax in fig.axes:
            if ax.get_ylabel().startswith("arg "):
                phase_ticks_readable(ax)
            if ax.get_xscale() == "log" and ax.get_xlabel():
                decade_ticks(ax)
        assert f.caption and f.title not in f.caption, fid


def test_report_bode_one_unit_prediction_colours_and_physical_labels(report, figures):
    for r, unit in UNITS.items():
        f = figures[f"bode-{r}"]
        ax_mag, ax_ph = f.figure.axes[:2]
        assert units_in_brackets(ax_mag) == f"dB re 1 {unit}"
        lines = lines_by_gid(f.figure)
        assert {g.split("|")[2].removesuffix("-phase") for g in lines} == {r}
        for gid, ln in lines.items():
            kind, label, resp = gid.split("|")
            if kind == "predicted":
                assert same_colour(ln.get_color(), lines[f"measured|{label}|{resp}"].get_color())
                assert ln.get_linestyle() == "--"
        assert sum(g.startswith("predicted|") for g in lines) == 12
        assert f.title.startswith(f"{r} = ") and "against predicted" in f.title
        texts = legend_texts(f.figure.legends[0])
        merged = "1 mN / 3 mN / 9 mN, α = 0, δ = 20 nm (3 coincide)"
        assert merged in texts and "predicted (dashed)" in texts
        assert {LABELS[k] for k in ("high", "nom1", "nom3")} <= set(texts)
        assert not any(re.search(r"[a-z]+-\d", t) for t in texts), texts   # no machine names
        assert merged in " ".join(f.caption.split())
        cols = {matplotlib.colors.to_hex(lines[f"measured|{v}|{r}"].get_color())
                for v in ("low-1mN", "low-3mN", "low-9mN")}
        assert len(cols) == 1


def test_flag_markers_only_where_flags_are(report, figures):
    """x marks exactly the points during which an instrument event fired (the 9 mN
    low-gain sweep's track loss, marked on the curve it coincides with); hollow markers
    the unsettled or excess-scatter points; nothing else is marked."""
    by = {c.label: c for c in report.curves}
    events = {}
    hollow = {}
    for c in report.curves:
        h, e, _ = drawing.flag_masks(c.measured)
        events[c.label], hollow[c.label] = e, h & ~e
    low = ("low-1mN", "low-3mN", "low-9mN")
    assert events["low-9mN"].sum() >= 2   # the fixture has track loss to mark
    f = by["low-1mN"].measured.frequency_hz
    expect_x = {("low",): set(f[np.any([events[v] for v in low], axis=0)])}
    for v in ("high", "nom1", "nom3"):
        expect_x[(v,)] = set(by[v].measured.frequency_hz[events[v]])
    fig = figures["bode-PS"].figure
    ax_mag = fig.axes[0]
    colours = {v: matplotlib.colors.to_hex(lines_by_gid(fig)[f"measured|{v}|PS"].get_color())
               for v in by}
    for ln in ax_mag.get_lines():
        if ln.get_marker() == "x":
            owner = [v for v in by if colours[v] == matplotlib.colors.to_hex(ln.get_color())]
            key = ("low",) if owner[0] in low else (owner[0],)
            assert set(ln.get_xdata()) == expect_x[key]
        elif ln.get_marker() == "o" and ln.get_markerfacecolor() == "white":
            owner = [v for v in by if colours[v] == matplotlib.colors.to_hex(ln.get_color())]
            xs = set(ln.get_xdata())
            allowed = set()
            for v in owner:
                allowed |= set(by[v].measured.frequency_hz[hollow[v]])
            assert xs <= allowed


def test_titles_and_captions_without_predictions(inputs):
    rep = build_report(inputs / "plain.h5")
    figs = build_figures(rep)
    try:
        bode_ps = next(f for f in figs if f.id == "bode-PS")
        assert bode_ps.title == "PS = e/i: measured" and bode_ps.drawn["predicted"] == 0
        assert "no predictions" in bode_ps.caption and "dashed" not in bode_ps.caption
        texts = legend_texts(bode_ps.figure.legends[0])
        assert texts[0] == "drive" and not any("predicted" in t for t in texts)
        nyq = next(f for f in figs if f.id == "nyquist-OL")
        assert "predicted" not in nyq.title
        for f in figs:
            assert f.caption and f.title not in f.caption
    finally:
        close_figures(figs)


def test_html_captions_are_not_the_titles(report, figures):
    from sinelab.identify.report.html import render_html

    figs = [figures["circle"], figures["df-validity"]]
    page = render_html(report, figs)
    caps = re.findall(r"<figcaption>(.*?)</figcaption>", page, flags=re.S)
    assert len(caps) == len(figs)
    import html as h

    for f, cap in zip(figs, caps):
        assert h.unescape(cap) == f.caption


def test_circle_criterion_shows_the_whole_curve(report, figures):
    ax = figures["circle"].figure.axes[0]
    g = report.limits.g_measured
    x0, x1 = ax.get_xlim()
    y0, y1 = ax.get_ylim()
    assert np.all((g.real > x0) & (g.real < x1) & (g.imag > y0) & (g.imag < y1))
    assert x0 < -1 / report.limits.alpha < x1 and x0 < 0 < x1
    lines = lines_by_gid(figures["circle"].figure)
    assert same_colour(lines["predicted|G|circle"].get_color(),
                       lines["measured|G|circle"].get_color())
    assert units_in_brackets(ax) == "1" and units_in_brackets(ax, "x") == "1"


def test_df_phase_only_where_the_describing_function_has_one(report, figures):
    fig = figures["df"].figure
    ax_mag, ax_ph = fig.axes[:2]
    curves = [c for c in report.curves if c.measured_df is not None
              and c.nonlinearity.alpha > 0 and c.nonlinearity.delta > 0]
    zero_x = []
    for c in curves:
        m, nl = c.measured_df, c.nonlinearity
        small = np.abs(m.value) < 1e-9 * nl.alpha
        zero_x += list(m.amplitude[small] / nl.delta)
    assert len(zero_x) >= 3   # the dead zone passes nothing at these points
    drawn = np.concatenate([ln.get_xdata() for ln in ax_ph.get_lines()
                            if ln.get_marker() == "o"])
    assert drawn.size > 0
    assert not np.any(np.isin(drawn, zero_x))
    # the magnitude shows them (|N| = 0 inside the dead zone)
    shown = np.concatenate([ln.get_xdata() for ln in ax_mag.get_lines() if ln.get_marker() == "o"])
    assert np.all(np.isin(zero_x, shown))
    # the limit line of the validity figure has a colour no curve uses
    vfig = figures["df-validity"].figure
    ax = vfig.axes[0]
    curve_cols = {matplotlib.colors.to_hex(ln.get_color()) for ln in ax.get_lines()
                  if ln.get_gid()}
    limit = [ln for ln in ax.get_lines() if not ln.get_gid()]
    assert len(limit) == 1 and np.allclose(limit[0].get_ydata(), report.thd_max)
    assert matplotlib.colors.to_hex(limit[0].get_color()) not in curve_cols


def test_df_figure_colours_match_the_bode_figures(report, figures):
    bode_lines = lines_by_gid(figures["bode-PS"].figure)
    df_lines = lines_by_gid(figures["df"].figure)
    for c in report.curves:
        if f"measured|{c.label}|df" in df_lines and c.label not in ("low-1mN", "low-3mN",
                                                                    "low-9mN"):
            assert same_colour(df_lines[f"measured|{c.label}|df"].get_color(),
                               bode_lines[f"measured|{c.label}|PS"].get_color())


def test_time_series_overlay_in_its_channels_colour(report):
    ts = report.simulations[0]
    e = ts.channels["e"]
    axes, drawn = time_series_overlay(ts, [("describing function", "e", ts.time_s, 0.9 * e)])
    fig = axes[0].figure
    try:
        fig.savefig(FIGS / "time-series-overlay.png", dpi=90)
        assert drawn["predicted"] == 1
        ax_e = axes[list(ts.channels).index("e")]
        solid, dashed = ax_e.get_lines()[0], ax_e.get_lines()[-1]
        assert dashed.get_linestyle() == "--" and same_colour(solid.get_color(),
                                                                dashed.get_color())
        assert legend_off_the_data(fig) == 1
        labels_inside(fig)
        for ax in axes:
            units_in_brackets(ax)
        assert units_in_brackets(axes[-1], "x") == "ms"
    finally:
        plt.close(fig)


def test_describing_function_into_given_axes(report):
    fig, (a, b) = plt.subplots(2, 1)
    try:
        (ax, ax_ph), drawn = describing_function(report.curves, axes=(a, b))
        assert (ax, ax_ph) == (a, b) and drawn["measured"] == 2 and drawn["predicted"] == 1
    finally:
        plt.close(fig)


@pytest.mark.parametrize("lo, hi", [(-280, -40), (-450, 270), (-400, -80), (-2, 15), (0, 100),
                                    (-100, -95), (-3000, 0), (-190, -10), (10, 12)])
def test_phase_ticks_are_readable_multiples(lo, hi):
    """3 to 10 ticks inside the range; multiples of 90 whenever those give 4, else of 45
    over at least 135 degrees."""
    fig, ax = plt.subplots()
    try:
        ax.set_ylim(lo, hi)
        drawing.phase_axis(ax)
        locs, texts = visible_ticks(ax, "y")
        assert 3 <= locs.size <= 10 and len(texts) == locs.size
        n90 = np.floor(hi / 90) - np.ceil(lo / 90) + 1
        if n90 >= 4:
            assert np.allclose(locs % 90, 0)
        elif hi - lo >= 135:
            assert np.allclose(locs % 45, 0)
        assert all("-" not in t for t in texts)   # the minus sign, not a hyphen
    finally:
        plt.close(fig)
