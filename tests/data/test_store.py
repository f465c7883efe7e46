"""The HDF5 store: round trips, the documented layout, interrupted sweeps, refusals.

Truths: the values written (a round trip must be exact, bit for bit), the layout written
in the module docstring of :mod:`sinelab.data.store` (read back with plain h5py), an
uninterrupted run of the same deterministic simulation, and the exact discrete model of
the simulated system.
"""

from __future__ import annotations

import json
import math
import tempfile
from pathlib import Path

import h5py
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sinelab.data.errors import SinelabError, StoreError
from sinelab.data.frf import FRFPoint, ResponseSpec
from sinelab.data.store import (FORMAT_VERSION, ChannelInfo, Store, SweepLayout, read_dataframe,
                                read_sweep, read_sweeps)
from sinelab.instruments.lti import LTIInstrument
from sinelab.instruments.models import TransferFunction
from sinelab.sweep.config import load_config
from sinelab.sweep.measure import run_config

# --------------------------------------------------------------------------------------
# hand-built points
# --------------------------------------------------------------------------------------

CHANNELS = (ChannelInfo("x", "V"), ChannelInfo("y", "V"), ChannelInfo("d", "m"))
RESPONSES = (ResponseSpec("H", "y/x"), ResponseSpec("G", "-d/x"))
FLAGS = ("clipped", "excess_scatter")


def layout(harmonics: int = 2, flags=FLAGS) -> SweepLayout:
    return SweepLayout(channels=CHANNELS, responses=RESPONSES, flags=tuple(flags),
                       harmonics=harmonics, excitation_channel="x", excitation_unit="V")


def random_point(rng, index: int, harmonics: int, flags=FLAGS) -> FRFPoint:
    cols = harmonics + 1
    names = [c.name for c in CHANNELS]

    def cplx(n):
        return rng.normal(size=n) + 1j * rng.normal(size=n)

    phasor = {c: cplx(cols) for c in names}
    if cols > 1:  # orders above Nyquist are NaN, as the engine writes them
        phasor["y"][-1] = complex(np.nan, np.nan)
    return FRFPoint(
        index=index, frequency_hz=float(rng.uniform(1, 1e4)), amplitude=float(rng.uniform(0.1, 2)),
        phasor=phasor,
        uncertainty={c: rng.uniform(0, 1e-3, cols) for c in names},
        dc={c: float(rng.normal()) for c in names},
        noise_rms={c: float(rng.uniform(0, 1e-3)) for c in names},
        thd={c: float(rng.uniform(0, 0.1)) for c in names},
        snr_db={c: float(rng.uniform(0, 120)) for c in names},
        response={r.name: complex(cplx(1)[0]) for r in RESPONSES},
        response_uncertainty={r.name: float(rng.uniform(0, 1e-3)) for r in RESPONSES},
        settled=bool(rng.integers(2)), transient=float(rng.uniform(0, 1e-4)),
        settle_s=float(rng.uniform(0, 1)), integration_s=float(rng.uniform(0, 1)),
        settle_blocks=int(rng.integers(0, 1000)),
        flags={f: bool(rng.integers(2)) for f in flags},
        covariance=cplx(len(names) ** 2).reshape(len(names), len(names)),
        noise_floor={c: float(rng.uniform(0, 1e-3)) for c in names},
        reason=str(rng.choice(["", "transient", "drift", "unexplained"])))


CONFIG = {"name": "hand", "excitation": {"channel": "x", "amplitude": 1.0}, "list": [1, 2.5]}
INSTRUMENT = {"kind": "hand-made", "sample_rate_hz": 1000.0}


def write_points(path, points, *, name="hand", harmonics=2, planned=None, finish="complete",
                 flags=FLAGS):
    with Store(path, "w") as s:
        w = s.create_sweep(name, layout(harmonics, flags),
                           points_planned=len(points) if planned is None else planned,
                           attrs={"direction": "up", "sample_rate_hz": 1000.0,
                                  "config_toml": "name = 'hand'\n",
                                  "config_json": json.dumps(CONFIG),
                                  "instrument_json": json.dumps(INSTRUMENT)})
        for p in points:
            w.append(p)
        if finish is not None:
            w.finish(finish)


def assert_bits_equal(a, b):
    """Equal element for element, NaN equal to NaN, signed zeros told apart."""
    a, b = np.asarray(a), np.asarray(b)
    assert a.shape == b.shape
    if np.iscomplexobj(a) or np.iscomplexobj(b):
        assert np.iscomplexobj(a) and np.iscomplexobj(b)
        assert_bits_equal(a.real, b.real)
        assert_bits_equal(a.imag, b.imag)
        return
    np.testing.assert_array_equal(a, b)
    if a.dtype.kind == "f":
        np.testing.assert_array_equal(np.signbit(a), np.signbit(b))


def assert_dataset_holds(ds, points, harmonics, flags=FLAGS):
    n = len(points)
    assert len(ds) == n
    assert_bits_equal(ds.frequency_hz, [p.frequency_hz for p in points])
    assert_bits_equal(ds.amplitude, [p.amplitude for p in points])
    assert_bits_equal(ds.harmonics, np.arange(1, harmonics + 2))
    for ch in CHANNELS:
        c = ds.channels[ch.name]
        assert c.unit == ch.unit
        assert_bits_equal(c.phasor, np.array([p.phasor[ch.name] for p in points], complex).reshape(n, harmonics + 1))
        assert_bits_equal(c.uncertainty,
                          np.array([p.uncertainty[ch.name] for p in points]).reshape(n, harmonics + 1))
        for attr in ("dc", "noise_rms", "thd", "snr_db", "noise_floor"):
            assert_bits_equal(getattr(c, attr), [getattr(p, attr)[ch.name] for p in points])
    # the covariance is read in the order of ds.channels (the file's own order of groups)
    idx = [[c.name for c in CHANNELS].index(name) for name in ds.channels]
    expect = np.array([p.covariance for p in points], dtype=complex).reshape(
        n, len(CHANNELS), len(CHANNELS))
    assert_bits_equal(ds.covariance, expect[:, idx][:, :, idx])
    for r in RESPONSES:
        d = ds.responses[r.name]
        assert d.expression == r.expression
        assert_bits_equal(d.value, np.array([p.response[r.name] for p in points], complex))
        assert_bits_equal(d.uncertainty, [p.response_uncertainty[r.name] for p in points])
    dg = ds.diagnostics
    assert set(dg) == {"settled", "transient", "settle_s", "integration_s", "settle_blocks",
                       "reason", *flags}
    assert list(dg["reason"]) == [p.reason for p in points]
    assert dg["settled"].dtype == bool and dg["settle_blocks"].dtype == np.int64
    assert_bits_equal(dg["settled"], [p.settled for p in points])
    for attr in ("transient", "settle_s", "integration_s", "settle_blocks"):
        assert_bits_equal(dg[attr], [getattr(p, attr) for p in points])
    for f in flags:
        assert_bits_equal(dg[f], [p.flags[f] for p in points])


def test_round_trip_of_hand_built_points_is_exact(tmp_path, rng):
    points = [random_point(rng, i, 2) for i in range(5)]
    path = tmp_path / "hand.h5"
    write_points(path, points, planned=7)
    ds = read_sweep(path)
    assert ds.name == "hand" and ds.status == "complete"
    assert_dataset_holds(ds, points, 2)
    # units: the channel's own, and "<num unit>/<den unit>" for a response
    assert ds.responses["H"].unit == "V/V"
    assert ds.responses["G"].unit == "m/V"
    md = ds.metadata
    assert md["points_written"] == 5 and md["points_planned"] == 7
    assert md["status"] == "complete" and md["kind"] == "measurement"
    assert md["direction"] == "up" and md["sample_rate_hz"] == 1000.0
    assert md["excitation_channel"] == "x"
    assert md["harmonic_orders"] == [1, 2, 3]
    assert md["config_toml"] == "name = 'hand'\n"
    assert md["config"] == CONFIG  # config_json parsed back
    assert md["instrument"] == INSTRUMENT
    for key in ("software_version", "host", "started_utc", "finished_utc"):
        assert isinstance(md[key], str) and md[key]


def test_unfinished_sweep_reads_as_partial(tmp_path, rng):
    """A writer that never reaches finish() (a crash) leaves status 'partial'."""
    points = [random_point(rng, i, 1) for i in range(3)]
    path = tmp_path / "crash.h5"
    with Store(path, "w") as s:
        w = s.create_sweep("crash", layout(1), points_planned=10, attrs={})
        for p in points:
            w.append(p)
        w.finish("partial")
    ds = read_sweep(path)
    assert ds.status == "partial"
    assert_dataset_holds(ds, points, 1)


def test_reader_trusts_only_points_written(tmp_path, rng):
    """Rows beyond points_written (a crash between the data and the counter) are ignored."""
    points = [random_point(rng, i, 2) for i in range(4)]
    path = tmp_path / "rows.h5"
    write_points(path, points)
    with h5py.File(path, "r+") as f:
        g = f["sweeps/hand"]
        g.attrs["points_written"] = 2

        def grow(name, obj):
            if isinstance(obj, h5py.Dataset) and obj.maxshape[0] is None:  # per point
                obj.resize(obj.shape[0] + 3, axis=0)  # garbage rows (fill value)

        g.visititems(grow)
    ds = read_sweep(path)
    assert_dataset_holds(ds, points[:2], 2)
    with Store(path) as s:
        (summary,) = s.summaries()
    assert summary["points"] == 2
    assert summary["f_max_hz"] == max(p.frequency_hz for p in points[:2])


finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
any_float = st.floats(allow_nan=True, allow_infinity=True, width=64)


@st.composite
def sweeps(draw):
    harmonics = draw(st.integers(0, 3))
    n = draw(st.integers(0, 4))
    cols = harmonics + 1
    names = [c.name for c in CHANNELS]
    vec = st.lists(st.complex_numbers(allow_nan=True, allow_infinity=True), min_size=cols,
                   max_size=cols)
    pts = []
    for i in range(n):
        pts.append(FRFPoint(
            index=i, frequency_hz=draw(finite), amplitude=draw(finite),
            phasor={c: np.array(draw(vec), complex) for c in names},
            uncertainty={c: np.array(draw(st.lists(any_float, min_size=cols, max_size=cols)))
                         for c in names},
            dc={c: draw(any_float) for c in names},
            noise_rms={c: draw(any_float) for c in names},
            thd={c: draw(any_float) for c in names},
            snr_db={c: draw(any_float) for c in names},
            response={r.name: draw(st.complex_numbers(allow_nan=True, allow_infinity=True))
                      for r in RESPONSES},
            response_uncertainty={r.name: draw(any_float) for r in RESPONSES},
            settled=draw(st.booleans()), transient=draw(any_float), settle_s=draw(finite),
            integration_s=draw(finite), settle_blocks=draw(st.integers(-2**63, 2**63 - 1)),
            flags={f: draw(st.booleans()) for f in FLAGS},
            covariance=np.array(draw(st.lists(st.complex_numbers(allow_nan=True,
                                                                  allow_infinity=True),
                                              min_size=len(names) ** 2,
                                              max_size=len(names) ** 2)),
                                complex).reshape(len(names), len(names)),
            noise_floor={c: draw(any_float) for c in names},
            reason=draw(st.sampled_from(["", "transient", "drift", "moving", "ünicode"]))))
    return harmonics, pts


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(sweeps())
def test_round_trip_property(data):
    harmonics, points = data
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "p.h5"
        write_points(path, points, harmonics=harmonics, finish="partial")
        ds = read_sweep(path)
        assert ds.status == "partial"
        assert ds.metadata["points_written"] == len(points)
        assert_dataset_holds(ds, points, harmonics)


def test_several_sweeps_keep_their_order_and_names(tmp_path, rng):
    path = tmp_path / "many.h5"
    pts = {n: [random_point(rng, i, 0) for i in range(k)] for n, k in
           (("zeta", 2), ("alpha", 3), ("mid", 1))}
    with Store(path, "w") as s:
        for name, points in pts.items():
            w = s.create_sweep(name, layout(0), points_planned=len(points), attrs={})
            for p in points:
                w.append(p)
            w.finish("complete")
        with pytest.raises(StoreError, match="'alpha' exists already"):
            s.create_sweep("alpha", layout(0), points_planned=1, attrs={})
    with Store(path) as s:
        assert s.names() == ["zeta", "alpha", "mid"]  # creation order, not alphabetical
        assert [d["points"] for d in s.summaries()] == [2, 3, 1]
    for ds, name in zip(read_sweeps(path), ["zeta", "alpha", "mid"]):
        assert ds.name == name
        assert_dataset_holds(ds, pts[name], 0)


# --------------------------------------------------------------------------------------
# the documented layout, read with plain h5py
# --------------------------------------------------------------------------------------

LOWPASS_A = 628.3185307179587
FS = 8000.0


def exact_lowpass(f):
    return TransferFunction((LOWPASS_A,), (1.0, LOWPASS_A)).discretise(FS).freqresp(f)


@pytest.fixture
def measured(small_config, tmp_path):
    """The small_config sweep measured into an HDF5 file by the real engine."""
    out = tmp_path / "lowpass.h5"
    stats = run_config(load_config(small_config), out)
    assert stats.points == 8
    return out


def test_file_follows_the_documented_layout(measured):
    n, cols = 8, 3  # harmonics = 2
    with h5py.File(measured, "r") as f:
        assert f.attrs["format"] == "sinelab"
        assert int(f.attrs["format_version"]) == FORMAT_VERSION == 1
        assert str(f.attrs["created_utc"]).endswith("+00:00")
        assert list(f["sweeps"]) == ["lowpass"]
        g = f["sweeps/lowpass"]
        for key in ("kind", "status", "direction", "points_planned", "points_written",
                    "sample_rate_hz", "excitation_channel", "harmonic_orders",
                    "software_version", "host", "started_utc", "finished_utc", "config_toml",
                    "config_json", "instrument_json"):
            assert key in g.attrs, key
        assert g.attrs["kind"] == "measurement" and g.attrs["status"] == "complete"
        assert g.attrs["direction"] == "up" and g.attrs["excitation_channel"] == "x"
        assert int(g.attrs["points_planned"]) == int(g.attrs["points_written"]) == n
        assert float(g.attrs["sample_rate_hz"]) == FS
        np.testing.assert_array_equal(g.attrs["harmonic_orders"], [1, 2, 3])
        assert json.loads(g.attrs["config_json"])["name"] == "lowpass"
        assert json.loads(g.attrs["instrument_json"])["kind"] == "sim:lti"
        assert "[instrument]" in g.attrs["config_toml"]

        expected = {  # path: (shape, dtype, units or None)
            "frequency_hz": ((n,), np.float64, "Hz"),
            "amplitude": ((n,), np.float64, "V"),
            "diagnostics/settled": ((n,), np.bool_, None),
            "diagnostics/transient": ((n,), np.float64, "1"),
            "diagnostics/settle_s": ((n,), np.float64, "s"),
            "diagnostics/integration_s": ((n,), np.float64, "s"),
            "diagnostics/settle_blocks": ((n,), np.int64, "1"),
            "diagnostics/reason": ((n,), object, None),
            "diagnostics/flags/excess_scatter": ((n,), np.bool_, None),
            "covariance": ((n, 2, 2), np.complex128, "row channel's unit x column channel's unit"),
            "noise_floor/rms": ((2,), np.float64, None),
            "noise_floor/frequency_hz": (None, np.float64, "Hz"),
            "noise_floor/psd": (None, np.float64, None),
            "responses/H/value": ((n,), np.complex128, "V/V"),
            "responses/H/uncertainty": ((n,), np.float64, "V/V"),
            # axes only (dimension scales), see tests/data/test_generic_readers.py
            "harmonic": ((3,), np.int64, "1"),
            "channel_a": ((2,), object, None),
            "channel_b": ((2,), object, None),
            "noise_floor/channel": ((2,), object, None),
        }
        for ch in ("x", "y"):
            expected |= {
                f"channels/{ch}/phasor": ((n, cols), np.complex128, "V"),
                f"channels/{ch}/uncertainty": ((n, cols), np.float64, "V"),
                f"channels/{ch}/dc": ((n,), np.float64, "V"),
                f"channels/{ch}/noise_rms": ((n,), np.float64, "V"),
                f"channels/{ch}/thd": ((n,), np.float64, "1"),
                f"channels/{ch}/snr_db": ((n,), np.float64, "dB"),
                f"channels/{ch}/noise_floor": ((n,), np.float64, "V"),
            }
            assert g[f"channels/{ch}"].attrs["units"] == "V"
        found = []
        g.visititems(lambda name, obj: found.append(name) if isinstance(obj, h5py.Dataset) else None)
        assert sorted(found) == sorted(expected)
        for path, (shape, dtype, units) in expected.items():
            ds = g[path]
            assert ds.dtype == dtype, path
            if shape is not None:
                assert ds[:].shape == shape, path
            if units is not None:
                assert ds.attrs["units"] == units, path
        assert list(g["covariance"].attrs["channels"]) == ["x", "y"]
        nf = g["noise_floor"]
        assert list(nf.attrs["channels"]) == ["x", "y"]
        assert list(nf["rms"].attrs["units"]) == ["V", "V"]
        assert list(nf["psd"].attrs["units"]) == ["V^2/Hz", "V^2/Hz"]
        assert nf["psd"].shape == (2, nf["frequency_hz"].shape[0])
        assert nf.attrs["duration_s"] == nf.attrs["samples"] / FS > 0
        assert g["responses/H"].attrs["expression"] == "y/x"
        assert g["responses/H"].attrs["units"] == "V/V"

        # the values mean what the layout says: plain h5py, checked against physics
        f_hz = g["frequency_hz"][:]
        np.testing.assert_array_equal(f_hz, np.geomspace(10.0, 1000.0, 8))
        np.testing.assert_array_equal(g["amplitude"][:], np.ones(n))
        h = g["responses/H/value"][:]
        x1, y1 = g["channels/x/phasor"][:, 0], g["channels/y/phasor"][:, 0]
        np.testing.assert_allclose(h, y1 / x1, rtol=1e-15, atol=0)
        np.testing.assert_allclose(x1, 1.0, rtol=0, atol=1e-12)  # the excitation is A sin
        np.testing.assert_allclose(h, exact_lowpass(f_hz), rtol=1e-6, atol=0)


def test_plain_h5py_matches_read_sweep(measured):
    ds = read_sweep(measured)
    with h5py.File(measured, "r") as f:
        g = f["sweeps/lowpass"]
        assert_bits_equal(ds.frequency_hz, g["frequency_hz"][:])
        assert_bits_equal(ds.responses["H"].value, g["responses/H/value"][:])
        assert_bits_equal(ds.channels["y"].phasor, g["channels/y/phasor"][:])
        assert_bits_equal(ds.diagnostics["settle_blocks"], g["diagnostics/settle_blocks"][:])


def test_dataframe_columns_and_values(measured):
    ds = read_sweep(measured)
    df = read_dataframe(measured)
    diag = {"settled", "transient", "settle_s", "integration_s", "settle_blocks", "reason",
            "excess_scatter"}
    head = ["frequency_hz", "amplitude", "H_re", "H_im", "H_mag_db", "H_phase_deg", "H_u",
            "x_abs", "x_thd", "x_snr_db", "y_abs", "y_thd", "y_snr_db"]
    assert list(df.columns[:len(head)]) == head
    assert set(df.columns[len(head):]) == diag
    assert len(df) == len(ds) == 8
    with h5py.File(measured, "r") as f:
        g = f["sweeps/lowpass"]
        h = g["responses/H/value"][:]
        assert_bits_equal(df["frequency_hz"].to_numpy(), g["frequency_hz"][:])
        assert_bits_equal(df["amplitude"].to_numpy(), g["amplitude"][:])
        assert_bits_equal(df["H_re"].to_numpy(), h.real)
        assert_bits_equal(df["H_im"].to_numpy(), h.imag)
        np.testing.assert_allclose(df["H_mag_db"], 20 * np.log10(np.hypot(h.real, h.imag)),
                                   rtol=0, atol=1e-12)
        np.testing.assert_allclose(df["H_phase_deg"],
                                   np.arctan2(h.imag, h.real) * 180 / math.pi, rtol=0, atol=1e-12)
        assert_bits_equal(df["H_u"].to_numpy(), g["responses/H/uncertainty"][:])
        for ch in ("x", "y"):
            z = g[f"channels/{ch}/phasor"][:, 0]
            np.testing.assert_allclose(df[f"{ch}_abs"], np.hypot(z.real, z.imag), rtol=1e-15)
            assert_bits_equal(df[f"{ch}_thd"].to_numpy(), g[f"channels/{ch}/thd"][:])
            assert_bits_equal(df[f"{ch}_snr_db"].to_numpy(), g[f"channels/{ch}/snr_db"][:])
        for d in diag - {"excess_scatter", "reason"}:
            assert_bits_equal(df[d].to_numpy(), g[f"diagnostics/{d}"][:])
        assert list(df["reason"]) == list(g["diagnostics/reason"].asstr()[:])
        assert_bits_equal(df["excess_scatter"].to_numpy(),
                          g["diagnostics/flags/excess_scatter"][:])
    # the dataframe's phase is the wrapped one, within (-180, 180]
    assert ((df["H_phase_deg"] > -180) & (df["H_phase_deg"] <= 180)).all()


# --------------------------------------------------------------------------------------
# interrupted sweeps keep exactly the completed points
# --------------------------------------------------------------------------------------

def reference_run(cfg, path):
    """An uninterrupted run; also counts instrument calls when each point completes."""
    calls = {"n": 0}
    done_calls = [0]
    original = LTIInstrument.run

    def counting(self, excitation):
        calls["n"] += 1
        return original(self, excitation)

    def progress(plan, point, k, signal_s):
        done_calls.append(calls["n"])

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(LTIInstrument, "run", counting)
        run_config(cfg, path, progress=progress)
    return read_sweeps(path), done_calls


def assert_prefix_of(partial, full, k):
    """``partial`` holds exactly the first k points of ``full``, bit for bit."""
    assert partial.name == full.name
    assert len(partial) == k
    assert partial.status == "partial" and partial.metadata["points_written"] == k
    assert_bits_equal(partial.frequency_hz, full.frequency_hz[:k])
    assert_bits_equal(partial.amplitude, full.amplitude[:k])
    for c in full.channels:
        for attr in ("phasor", "uncertainty", "dc", "noise_rms", "thd", "snr_db", "noise_floor"):
            assert_bits_equal(getattr(partial.channels[c], attr), getattr(full.channels[c], attr)[:k])
    assert_bits_equal(partial.covariance, full.covariance[:k])
    for r in full.responses:
        assert_bits_equal(partial.responses[r].value, full.responses[r].value[:k])
        assert_bits_equal(partial.responses[r].uncertainty, full.responses[r].uncertainty[:k])
    assert set(partial.diagnostics) == set(full.diagnostics)
    for d in full.diagnostics:
        assert_bits_equal(partial.diagnostics[d], full.diagnostics[d][:k])


def assert_opens_cleanly(path, k):
    with h5py.File(path, "r") as f:  # plain h5py, no sinelab
        g = f["sweeps/lowpass"]
        assert int(g.attrs["points_written"]) == k
        assert g.attrs["status"] == "partial"
        assert g["frequency_hz"].shape[0] >= k
    with Store(path, "r") as s:
        (summary,) = s.summaries()
        assert summary["points"] == k and summary["status"] == "partial"
    with Store(path, "a"):  # and it can be appended to: nothing left locked or half-open
        pass


@pytest.mark.parametrize("k", [1, 3, 7])
def test_keyboard_interrupt_keeps_exactly_the_completed_points(small_config, tmp_path, k):
    cfg = load_config(small_config)
    (full,), _ = reference_run(cfg, tmp_path / "full.h5")
    assert full.status == "complete" and len(full) == 8

    def progress(plan, point, done, signal_s):
        if done == k:
            raise KeyboardInterrupt

    out = tmp_path / "cut.h5"
    with pytest.raises(KeyboardInterrupt):
        run_config(cfg, out, progress=progress)
    assert_opens_cleanly(out, k)
    assert_prefix_of(read_sweep(out), full, k)


@pytest.mark.parametrize("k", [0, 2, 7])
def test_instrument_error_keeps_exactly_the_completed_points(small_config, tmp_path, k,
                                                              monkeypatch):
    cfg = load_config(small_config)
    (full,), done_calls = reference_run(cfg, tmp_path / "full.h5")
    assert len(done_calls) == 9
    # fail in the middle of point k + 1 (for k = 0: on the very first block, the ramp)
    fail_at = 1 if k == 0 else (done_calls[k] + done_calls[k + 1]) // 2 + 1
    assert done_calls[k] < fail_at <= done_calls[k + 1]
    calls = {"n": 0}
    original = LTIInstrument.run

    def failing(self, excitation):
        calls["n"] += 1
        if calls["n"] == fail_at:
            raise RuntimeError("simulated instrument failure")
        return original(self, excitation)

    monkeypatch.setattr(LTIInstrument, "run", failing)
    out = tmp_path / "cut.h5"
    with pytest.raises(RuntimeError, match="simulated instrument failure"):
        run_config(cfg, out)
    if k:
        assert calls["n"] > fail_at  # the excitation was still ramped down after the failure
    assert_opens_cleanly(out, k)
    assert_prefix_of(read_sweep(out), full, k)


def test_interrupt_in_second_sweep_of_up_down(small_config, tmp_path):
    text = small_config.read_text().replace("points = 8", 'points = 8\ndirection = "up-down"')
    cfg_path = tmp_path / "ud.toml"
    cfg_path.write_text(text)
    cfg = load_config(cfg_path)
    full, _ = reference_run(cfg, tmp_path / "full.h5")
    assert [d.name for d in full] == ["lowpass-up", "lowpass-down"]

    def progress(plan, point, done, signal_s):
        if plan.name == "lowpass-down" and done == 2:
            raise KeyboardInterrupt

    out = tmp_path / "cut.h5"
    with pytest.raises(KeyboardInterrupt):
        run_config(cfg, out, progress=progress)
    up, down = read_sweeps(out)
    assert up.status == "complete" and len(up) == 8
    assert_bits_equal(up.responses["H"].value, full[0].responses["H"].value)
    assert_prefix_of(down, full[1], 2)
    np.testing.assert_array_equal(down.frequency_hz, full[0].frequency_hz[::-1][:2])


# --------------------------------------------------------------------------------------
# refusals
# --------------------------------------------------------------------------------------

def assert_refused(path, match, mode="r"):
    with pytest.raises(StoreError, match=match or None) as info:
        Store(path, mode)
    assert isinstance(info.value, OSError) and isinstance(info.value, SinelabError)
    assert str(path) in str(info.value)
    return info.value


def test_missing_file_is_refused(tmp_path):
    path = tmp_path / "missing.h5"
    assert_refused(path, "no such file")
    assert_refused(path, "no such file", mode="a")
    with pytest.raises(StoreError, match="no such file"):
        read_sweep(path)
    with pytest.raises(OSError):  # callers that know only the builtin can catch it
        read_dataframe(path)
    assert not path.exists()


def test_non_sinelab_hdf5_is_refused_and_released(tmp_path):
    path = tmp_path / "other.h5"
    with h5py.File(path, "w") as f:
        f["data"] = np.arange(3)
        f.attrs["format"] = "something-else"
    assert_refused(path, "not a sinelab file")
    assert_refused(path, "not a sinelab file", mode="a")
    # a group 'sweeps' without the format attribute is not enough either
    with h5py.File(path, "a") as f:  # opening read-write proves the refusal closed it
        del f.attrs["format"]
        f.create_group("sweeps")
    assert_refused(path, "not a sinelab file")


def test_newer_format_version_is_refused(tmp_path, rng):
    path = tmp_path / "future.h5"
    write_points(path, [random_point(rng, 0, 1)], harmonics=1)
    with h5py.File(path, "a") as f:
        f.attrs["format_version"] = FORMAT_VERSION + 1
    err = assert_refused(path, "newer")
    assert f"format_version {FORMAT_VERSION + 1}" in str(err)
    assert_refused(path, "newer", mode="a")
    with h5py.File(path, "a") as f:  # released
        f.attrs["format_version"] = FORMAT_VERSION
    assert len(read_sweep(path)) == 1


NOT_HDF5 = {"empty": b"", "csv": b"frequency_hz,H_re\n1,2\n", "binary": bytes(range(256)) * 8}


@pytest.mark.parametrize("content", NOT_HDF5.values(), ids=NOT_HDF5.keys())
def test_non_hdf5_file_is_refused(tmp_path, content):
    path = tmp_path / "data.h5"
    path.write_bytes(content)
    assert_refused(path, "not an HDF5 file")
    with pytest.raises(StoreError, match="not an HDF5 file"):
        read_sweep(path)
    assert path.read_bytes() == content


@pytest.mark.parametrize("content", [
    pytest.param(NOT_HDF5["empty"], id="empty"),
    pytest.param(NOT_HDF5["csv"], id="csv"),
    pytest.param(NOT_HDF5["binary"], id="binary"),
])
def test_non_hdf5_file_is_refused_for_append_and_left_alone(tmp_path, content):
    path = tmp_path / "data.h5"
    path.write_bytes(content)
    with pytest.raises(StoreError) as info:
        Store(path, "a")
    assert str(path) in str(info.value)
    assert path.read_bytes() == content


def test_directory_is_refused(tmp_path):
    for mode in ("r", "a", "w"):
        assert_refused(tmp_path, "", mode=mode)
    assert tmp_path.is_dir()


def test_mode_w_refuses_an_existing_file(tmp_path, rng):
    path = tmp_path / "keep.h5"
    write_points(path, [random_point(rng, 0, 2)])
    before = path.read_bytes()
    assert_refused(path, "exists", mode="w")
    other = tmp_path / "notes.txt"
    other.write_text("precious")
    assert_refused(other, "exists", mode="w")
    assert path.read_bytes() == before and other.read_text() == "precious"


def test_bad_mode_is_refused(tmp_path):
    with pytest.raises(StoreError, match="mode = 'x'"):
        Store(tmp_path / "a.h5", "x")


def test_read_without_name_needs_a_single_sweep(tmp_path, rng):
    path = tmp_path / "two.h5"
    with Store(path, "w") as s:
        assert s.names() == []
        with pytest.raises(StoreError, match="holds no sweeps"):
            s.read()
        for name in ("first", "second"):
            w = s.create_sweep(name, layout(0), points_planned=1, attrs={})
            w.append(random_point(rng, 0, 0))
            w.finish("complete")
    with pytest.raises(StoreError, match=r"holds 2 sweeps \(first, second\); name one") as info:
        read_sweep(path)
    assert str(path) in str(info.value)
    assert read_sweep(path, "second").name == "second"
    with pytest.raises(StoreError, match=r"'third' is not in .*; sweeps: first, second"):
        read_sweep(path, "third")
    with pytest.raises(StoreError, match="'third'"):
        read_dataframe(path, "third")
