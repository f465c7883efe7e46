"""How an FRFDataset shows in a terminal (``repr``) and a notebook (``_repr_html_``).

Truths: the counts read from the file with plain h5py (``diagnostics/settled``,
``diagnostics/flags/<flag>``, ``frequency_hz``), not through sinelab's reader; the HTML
parsed back with the standard library's ``html.parser``.
"""

from __future__ import annotations

import re
from dataclasses import replace
from html.parser import HTMLParser

import h5py
import numpy as np
import pytest

from sinelab.data import shipped_path
from sinelab.data.store import read_sweep


def _measure(tmp_path_factory, example: str):
    from sinelab.sweep.config import load_config
    from sinelab.sweep.measure import run_config

    out = tmp_path_factory.mktemp("repr") / f"{example}.h5"
    run_config(load_config(shipped_path(f"examples/{example}.toml")), out)
    return out


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    """The shipped demo sweep (120 points, 20 Hz to 5 kHz, response H = y/x)."""
    return _measure(tmp_path_factory, "demo")


def _truth(path) -> dict:
    """Counts straight from the file (h5py)."""
    with h5py.File(path, "r") as f:
        (name,) = list(f["sweeps"])
        g = f["sweeps"][name]
        n = int(g.attrs["points_written"])
        freq = g["frequency_hz"][:n]
        settled = g["diagnostics/settled"][:n]
        flags = {k: int(np.count_nonzero(g["diagnostics/flags"][k][:n]))
                 for k in g["diagnostics/flags"]}
        return {"name": name, "points": n, "f_min": float(freq.min()),
                "f_max": float(freq.max()), "sorted": bool(np.all(np.diff(freq) > 0)),
                "unsettled": int(np.count_nonzero(~settled)),
                "flags": {k: v for k, v in flags.items() if v},
                "config_toml": str(g.attrs["config_toml"])}


def _repr_counts(text: str) -> dict:
    """The numbers the repr states."""
    head = re.search(r"^<FRFDataset '([^']+)' \((\w+)\): (\d+) points, ([0-9.e+-]+)\.\."
                     r"([0-9.e+-]+) Hz$", text.splitlines()[0])
    assert head, text
    unsettled = re.search(r"(\d+) unsettled", text)
    flags_text = re.search(r"flags: ([^;>]*)", text).group(1)
    flags = {} if flags_text == "none" else {
        k: int(v) for k, v in (item.rsplit(" ", 1) for item in flags_text.split(", "))}
    return {"name": head.group(1), "status": head.group(2), "points": int(head.group(3)),
            "f_min": float(head.group(4)), "f_max": float(head.group(5)),
            "unsettled": int(unsettled.group(1)), "flags": flags}


def test_repr_of_a_measured_sweep_is_short_and_its_counts_are_the_files(demo):
    ds = read_sweep(demo)
    text = repr(ds)
    truth = _truth(demo)
    assert len(text) < 400, text
    assert len(text.splitlines()) <= 5
    # no array dumps, no config text
    assert "array(" not in text and "[" not in text and "..." not in text
    assert "numerator" not in text and truth["config_toml"].splitlines()[0] not in text
    got = _repr_counts(text)
    assert got["name"] == truth["name"] == "demo"
    assert got["status"] == "complete"
    assert got["points"] == truth["points"] == 120
    # 6 significant digits: 20 and 5000 Hz exactly
    assert got["f_min"] == pytest.approx(truth["f_min"], rel=5e-6)
    assert got["f_max"] == pytest.approx(truth["f_max"], rel=5e-6)
    assert got["unsettled"] == truth["unsettled"]
    assert got["flags"] == truth["flags"]
    # the demo's one excess_scatter point (seed 1): the count is not trivially empty
    assert truth["flags"] == {"excess_scatter": 1}
    assert "H = y/x (V/V)" in text and "x (V), y (V)" in text
    assert "measured order" not in text          # a fixed grid: stored in frequency order
    assert str(ds) == text


def test_response_and_channel_reprs_are_one_line(demo):
    ds = read_sweep(demo)
    r = ds.responses["H"]
    text = repr(r)
    db = 20 * np.log10(np.abs(r.value))
    m = re.fullmatch(r"<ResponseData H = y/x \(V/V\): 120 points, \|H\| ([0-9.e+-]+)\.\."
                     r"([0-9.e+-]+) dB>", text)
    assert m, text
    assert float(m.group(1)) == pytest.approx(db.min(), abs=0.01)
    assert float(m.group(2)) == pytest.approx(db.max(), abs=0.01)
    assert repr(ds.channels["y"]) == "<ChannelData 'y' (V): 120 points, 5 harmonic orders>"
    assert ds.channels["y"].phasor.shape == (120, 5)


class _Table(HTMLParser):
    """The rows (th text -> td text) and caption of one table; checks the tags nest."""

    def __init__(self):
        super().__init__(convert_charrefs=True)
        self.stack: list[str] = []
        self.rows: dict[str, str] = {}
        self.caption = ""
        self._th = self._cell = None

    def handle_starttag(self, tag, attrs):
        if tag != "br":
            self.stack.append(tag)
        if tag == "th":
            self._th = ""
        elif tag == "td":
            self._cell = ""

    def handle_endtag(self, tag):
        assert self.stack and self.stack[-1] == tag, (self.stack, tag)
        self.stack.pop()
        if tag == "td":
            self.rows[self._th] = self._cell
            self._th = self._cell = None

    def handle_data(self, data):
        if self._cell is not None:
            self._cell += data
        elif self._th is not None:
            self._th += data
        elif "caption" in self.stack:
            self.caption += data


def _parse(html_text: str) -> _Table:
    t = _Table()
    t.feed(html_text)
    t.close()
    assert t.stack == []
    return t


def test_html_table_parses_and_holds_the_same_numbers(demo):
    ds = read_sweep(demo)
    truth = _truth(demo)
    t = _parse(ds._repr_html_())
    assert t.caption == "FRFDataset demo"
    assert t.rows["points"] == str(truth["points"])
    lo, hi = re.fullmatch(r"([0-9.e+-]+) to ([0-9.e+-]+) Hz", t.rows["frequency"]).groups()
    assert float(lo) == pytest.approx(truth["f_min"], rel=5e-6)
    assert float(hi) == pytest.approx(truth["f_max"], rel=5e-6)
    assert t.rows["unsettled"] == str(truth["unsettled"])
    assert t.rows["flags"] == ", ".join(f"{k}: {v}" for k, v in truth["flags"].items())
    assert t.rows["responses"] == "H = y/x (V/V)"
    assert t.rows["status"] == "complete (measurement)"
    assert "order" not in t.rows


def test_html_escapes_names(demo):
    ds = read_sweep(demo)
    r = ds.responses["H"]
    odd = replace(ds, name="<b>a&b</b>",
                  responses={"H": replace(r, expression="<y>/x", unit="V&V")})
    text = odd._repr_html_()
    assert "<b>a&b</b>" not in text and "&lt;b&gt;a&amp;b&lt;/b&gt;" in text
    t = _parse(text)
    assert t.caption == "FRFDataset <b>a&b</b>"          # the name, as text
    assert t.rows["responses"] == "H = <y>/x (V&V)"


def test_auto_resolution_sweep_says_it_is_in_measured_order(tmp_path_factory):
    path = _measure(tmp_path_factory, "resonance-auto")
    truth = _truth(path)
    assert not truth["sorted"]          # the inserted points come after the grid
    ds = read_sweep(path)
    text = repr(ds)
    assert len(text) < 400, text
    assert "stored in measured order" in text and "by_frequency()" in text
    got = _repr_counts(text)
    assert got["points"] == truth["points"] > 60
    assert got["f_min"] == pytest.approx(truth["f_min"], rel=5e-6)
    assert got["f_max"] == pytest.approx(truth["f_max"], rel=5e-6)
    assert got["unsettled"] == truth["unsettled"] and got["flags"] == truth["flags"]
    assert _parse(ds._repr_html_()).rows["order"].startswith("measured order")


def test_unsettled_and_flags_count_what_the_arrays_hold(demo):
    """Counts follow the arrays (a partial sweep with a few points marked): computed, not
    taken from the file's summary."""
    ds = read_sweep(demo)
    d = dict(ds.diagnostics)
    d["settled"] = np.asarray(d["settled"]).copy()
    d["settled"][[3, 7, 11]] = False
    d["clipped"] = np.zeros(len(ds), bool)
    d["clipped"][:5] = True
    d["never"] = np.zeros(len(ds), bool)
    got = _repr_counts(repr(replace(ds, status="partial", diagnostics=d)))
    assert got["status"] == "partial"
    assert got["unsettled"] == int(np.count_nonzero(~d["settled"])) == 3
    assert got["flags"] == {"excess_scatter": 1, "clipped": 5}      # "never" fired: not shown


def test_an_empty_sweep_shows_too(demo):
    ds = read_sweep(demo)
    empty = replace(ds, status="partial", frequency_hz=np.zeros(0), amplitude=np.zeros(0),
                    diagnostics={"settled": np.zeros(0, bool)})
    text = repr(empty)
    assert text.splitlines()[0] == "<FRFDataset 'demo' (partial): 0 points, no frequencies"
    assert _parse(empty._repr_html_()).rows["frequency"] == "none"
