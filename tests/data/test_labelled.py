"""Sweeps as xarray datasets (sinelab.data.labelled) and as netCDF files
(sinelab.data.export.netcdf).

Truths: the HDF5 file read with plain h5py (an independent path to the stored values),
and the netCDF file read back with ``xarray.open_dataset(..., engine="h5netcdf")`` and with
h5py. The sweeps are real: the shipped demo config and small campaigns measured here
(sim:cd-drive for the parameter grid, sim:lti for the fallbacks; a few seconds in all).
Values are compared to 1e-12 relative (they are copied, not computed, so any difference is
a fault), NaN where the file has NaN.
"""

from __future__ import annotations

import json
import sys
from dataclasses import replace
from pathlib import Path

import h5py
import numpy as np
import pytest

from sinelab.data import shipped_path
from sinelab.data.errors import ConfigError, MissingDependencyError
from sinelab.data.export.netcdf import write_netcdf
from sinelab.data.labelled import campaign_to_xarray, dataset_to_xarray, restore_index
from sinelab.data.store import Store, read_sweep, read_sweeps
from sinelab.sweep.campaign.run import run_campaign
from sinelab.sweep.campaign.spec import load_campaign
from sinelab.sweep.config import load_config
from sinelab.sweep.measure import run_config

from configs import lowpass_toml

import xarray as xr

RTOL = 1e-12

#: the simulated CD drive, 8 points, fixed settling: about 0.4 s a sweep
DRIVE_SWEEP = """
name = "drive"
[instrument]
kind = "sim:cd-drive"
alpha = 10.0
delta = 2e-8
[excitation]
channel = "i"
amplitude = 0.003
[frequencies]
start_hz = 20.0
stop_hz = 2000.0
points = 8
[settling]
mode = "fixed"
periods = 10
[integration]
periods = 10
harmonics = 2
[responses]
PS = "e/i"
S = "u/i"
"""

#: a first-order low-pass, 6 points: a few ms a sweep
LTI_SWEEP = lowpass_toml(frequencies='direction = "{direction}"')


def _campaign(folder: Path, name: str, base: str, base_text: str, body: str,
              predictor=None) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / base).write_text(base_text)
    camp = folder / f"{name}.toml"
    camp.write_text(f'name = "{name}"\nbase = "{base}"\n{body}')
    out = folder / f"{name}.h5"
    run_campaign(load_campaign(camp), out, predictor=predictor)
    return out


@pytest.fixture(scope="module")
def demo(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("demo") / "demo.h5"
    run_config(load_config(shipped_path("examples/demo.toml")), out)
    return out


@pytest.fixture(scope="module")
def grid(tmp_path_factory) -> Path:
    """alpha x amplitude on the CD drive: a full 2 x 3 grid on one frequency grid."""
    return _campaign(tmp_path_factory.mktemp("grid"), "grid", "drive.toml", DRIVE_SWEEP,
                     '[grid]\n"instrument.alpha" = [0.0, 10.0]\n'
                     '"excitation.amplitude" = [0.001, 0.003, 0.009]\n')


@pytest.fixture(scope="module")
def updown(tmp_path_factory) -> Path:
    """Two amplitudes of an up-down low-pass: four sweeps, two per variant (the down
    sweeps stored in descending frequency)."""
    return _campaign(tmp_path_factory.mktemp("updown"), "updown", "lp.toml",
                     LTI_SWEEP.format(direction="up-down"),
                     '[grid]\n"excitation.amplitude" = [0.5, 1.0]\n')


def h5_sweep(path: Path, name: str) -> dict:
    """Every per-point dataset of one sweep group, with its units, read by plain h5py."""
    out: dict = {}
    with h5py.File(path, "r") as f:
        g = f["sweeps"][name]
        out["attrs"] = {k: g.attrs[k] for k in g.attrs}

        def visit(key, obj):
            if isinstance(obj, h5py.Dataset) and not key.startswith("noise_floor"):
                data = obj.asstr()[()] if obj.dtype.kind == "O" else obj[()]
                out[key] = (data, obj.attrs.get("units"))
        g.visititems(visit)
        out["covariance_channels"] = [c.decode() if isinstance(c, bytes) else str(c)
                                      for c in g["covariance"].attrs["channels"]]
        out["response_units"] = {r: g["responses"][r].attrs["units"] for r in g["responses"]}
        out["expressions"] = {r: g["responses"][r].attrs["expression"]
                              for r in g["responses"]}
    return out


def close(a, b) -> None:
    a, b = np.asarray(a), np.asarray(b)
    assert a.shape == b.shape
    if a.dtype.kind in "fc":
        np.testing.assert_allclose(a, b, rtol=RTOL, atol=0, equal_nan=True)
    else:
        np.testing.assert_array_equal(a, b)


def check_sweep(x, h5: dict, order=None) -> None:
    """The xarray dataset ``x`` (one sweep, dims frequency_hz [x harmonic]) holds what the
    HDF5 group ``h5`` holds, point ``i`` of ``x`` being row ``order[i]`` of the file."""
    n = len(h5["frequency_hz"][0])
    order = np.arange(n) if order is None else np.asarray(order)
    close(x["frequency_hz"], h5["frequency_hz"][0][order])
    assert x["frequency_hz"].attrs["units"] == "Hz" == h5["frequency_hz"][1]
    close(x["harmonic"], h5["attrs"]["harmonic_orders"])
    close(x["amplitude"], h5["amplitude"][0][order])
    assert x["amplitude"].attrs["units"] == h5["amplitude"][1]
    for r, unit in h5["response_units"].items():
        close(x[r], h5[f"responses/{r}/value"][0][order])
        close(x[f"{r}_u"], h5[f"responses/{r}/uncertainty"][0][order])
        assert x[r].attrs["units"] == x[f"{r}_u"].attrs["units"] == unit
        assert x[r].attrs["expression"] == h5["expressions"][r]
        assert x[r].dtype == np.complex128
    channels = sorted({k.split("/")[1] for k in h5 if k.startswith("channels/")})
    assert channels
    for c in channels:
        for leaf, name in (("phasor", c), ("uncertainty", f"{c}_u"), ("dc", f"{c}_dc"),
                           ("noise_rms", f"{c}_noise_rms"), ("thd", f"{c}_thd"),
                           ("snr_db", f"{c}_snr_db"), ("noise_floor", f"{c}_noise_floor")):
            data, unit = h5[f"channels/{c}/{leaf}"]
            close(x[name], data[order])
            assert x[name].attrs["units"] == unit, (c, leaf)
    for d in ("settled", "transient", "settle_s", "integration_s", "settle_blocks", "reason"):
        close(x[d], h5[f"diagnostics/{d}"][0][order])
        if h5[f"diagnostics/{d}"][1] is not None:
            assert x[d].attrs["units"] == h5[f"diagnostics/{d}"][1]
    flags = sorted(k.rsplit("/", 1)[1] for k in h5 if k.startswith("diagnostics/flags/"))
    assert sorted(x["flag"].values.tolist()) == flags
    for fl in flags:
        close(x["flags"].sel(flag=fl), h5[f"diagnostics/flags/{fl}"][0][order])
    # the file's covariance is in the order of its "channels" attribute; go by the labels
    rows = [h5["covariance_channels"].index(c) for c in x["cov_row"].values.tolist()]
    cols = [h5["covariance_channels"].index(c) for c in x["cov_column"].values.tolist()]
    close(x["covariance"], h5["covariance"][0][order][:, rows][:, :, cols])


# --------------------------------------------------------------------------------------
# one sweep
# --------------------------------------------------------------------------------------

def test_to_xarray_holds_what_the_hdf5_file_holds(demo):
    ds = read_sweep(demo)
    x = ds.to_xarray()
    h5 = h5_sweep(demo, "demo")
    assert np.all(np.diff(h5["frequency_hz"][0]) > 0)   # a fixed ascending grid: file order
    check_sweep(x, h5)
    assert x.sizes == {"frequency_hz": 120, "harmonic": 5, "flag": 1, "cov_row": 2,
                       "cov_column": 2}
    assert x["y"].dims == ("frequency_hz", "harmonic") and x["y"].dtype == np.complex128
    assert x.attrs["name"] == "demo" and x.attrs["status"] == "complete"
    for k in ("config_toml", "direction", "excitation_channel", "software_version"):
        assert x.attrs[k] == h5["attrs"][k], k
    assert x.attrs["sample_rate_hz"] == h5["attrs"]["sample_rate_hz"] == 48000.0
    assert x.attrs["format"] == "sinelab-xarray"
    # selection by label: the response at a measured frequency
    f0 = float(h5["frequency_hz"][0][57])
    assert complex(x["H"].sel(frequency_hz=f0)) == h5["responses/H/value"][0][57]


def test_to_xarray_of_an_auto_resolution_order_is_sorted(demo):
    """A sweep stored out of frequency order (auto resolution appends its inserted points)
    comes out in by_frequency order; a permuted copy of the demo stands in for one."""
    ds = read_sweep(demo)
    perm = np.random.default_rng(3).permutation(len(ds))
    shuffled = replace(
        ds, frequency_hz=ds.frequency_hz[perm], amplitude=ds.amplitude[perm],
        channels={k: replace(c, phasor=c.phasor[perm], uncertainty=c.uncertainty[perm],
                             dc=c.dc[perm], noise_rms=c.noise_rms[perm], thd=c.thd[perm],
                             snr_db=c.snr_db[perm], noise_floor=c.noise_floor[perm])
                  for k, c in ds.channels.items()},
        responses={k: replace(r, value=r.value[perm], uncertainty=r.uncertainty[perm])
                   for k, r in ds.responses.items()},
        diagnostics={k: v[perm] for k, v in ds.diagnostics.items()},
        covariance=ds.covariance[perm])
    check_sweep(dataset_to_xarray(shuffled), h5_sweep(demo, "demo"))


def test_netcdf_round_trip_of_one_sweep(demo, tmp_path):
    ds = read_sweep(demo)
    out = write_netcdf([ds], tmp_path / "demo.nc")
    with xr.open_dataset(out, engine="h5netcdf") as back:
        back = back.load()
    h5 = h5_sweep(demo, "demo")
    check_sweep(back, h5)   # frequencies, complex values, uncertainties, units: 1e-12
    assert back["H"].dtype == np.complex128 and back["settled"].dtype == bool
    xr.testing.assert_identical(back, ds.to_xarray())
    # a valid netCDF-4 file: complex as the nc-complex compound {r, i}, no invalid_netcdf
    with h5py.File(out, "r") as f:
        assert "_NCProperties" in f.attrs
        stored = f["H"].id.get_type()   # on disk: a compound of two doubles, r and i
        assert stored.get_class() == h5py.h5t.COMPOUND
        assert [stored.get_member_name(i) for i in range(stored.get_nmembers())] == [b"r", b"i"]
        assert "_PFNC_DOUBLE_COMPLEX_TYPE" in f
        np.testing.assert_array_equal(f["H"][()], h5["responses/H/value"][0])
        assert f["H_u"].attrs["units"] == "V/V"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["demo.nc"]   # no temporary


def test_netcdf_of_several_sweeps_is_one_group_each(updown, tmp_path):
    sweeps = read_sweeps(updown)
    out = write_netcdf(sweeps, tmp_path / "updown.nc")
    tree = xr.open_datatree(out, engine="h5netcdf")
    assert tree.attrs["layout"] == "groups"
    assert tree.attrs["sweeps"].split() == [s.name for s in sweeps]
    assert sorted(tree["sweeps"].children) == sorted(s.name for s in sweeps)
    assert "campaign" not in tree.children
    for s in sweeps:
        with xr.open_dataset(out, engine="h5netcdf", group=f"sweeps/{s.name}") as g:
            g = g.load()
        h5 = h5_sweep(updown, s.name)
        check_sweep(g, h5)   # each in its own order: a down sweep descending, as stored
        xr.testing.assert_identical(g, s.to_xarray())


def test_missing_folder_and_bad_lists_are_refused_and_write_nothing(demo, tmp_path):
    ds = read_sweep(demo)
    with pytest.raises(ConfigError, match=r"^path = .*: folder .* does not exist$"):
        write_netcdf([ds], tmp_path / "nowhere" / "x.nc")
    with pytest.raises(ConfigError, match="given twice"):
        write_netcdf([ds, ds], tmp_path / "x.nc")
    with pytest.raises(ConfigError, match=r"datasets = \[\]"):
        write_netcdf([], tmp_path / "x.nc")
    with pytest.raises(ConfigError, match="holds no campaign"):
        write_netcdf([ds], tmp_path / "x.nc", campaign=demo)
    assert list(tmp_path.iterdir()) == []


def test_a_failed_write_leaves_the_old_file(demo, tmp_path, monkeypatch):
    """A write that fails half-way leaves the old file as it was and no temporary file.
    The failure is injected (a full disk stands in): the second netCDF write, the first
    sweep's group after the root, raises."""
    ds = read_sweep(demo)
    out = write_netcdf([ds], tmp_path / "x.nc")
    before = out.read_bytes()
    real, calls = xr.Dataset.to_netcdf, []

    def failing(self, *args, **kwargs):
        calls.append(kwargs.get("group"))
        if len(calls) == 2:
            raise OSError("No space left on device")
        return real(self, *args, **kwargs)

    monkeypatch.setattr(xr.Dataset, "to_netcdf", failing)
    with pytest.raises(OSError, match="No space left"):
        write_netcdf([ds, replace(ds, name="copy")], out)
    assert calls == [None, "sweeps/demo"]
    assert out.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.nc"]
    with pytest.raises(ConfigError, match="^sweep name = 'a/b': use letters"):
        write_netcdf([ds, replace(ds, name="a/b")], out)


def test_without_xarray_the_error_names_the_extra(demo, tmp_path, monkeypatch):
    ds = read_sweep(demo)
    monkeypatch.setitem(sys.modules, "xarray", None)
    for call in (ds.to_xarray, lambda: campaign_to_xarray([ds]),
                 lambda: write_netcdf([ds], tmp_path / "x.nc")):
        with pytest.raises(MissingDependencyError) as info:
            call()
        text = str(info.value)
        assert "\n" not in text and "xarray" in text and '".[netcdf]"' in text
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------------------
# campaigns
# --------------------------------------------------------------------------------------

def index_rows(path: Path) -> list[dict]:
    """The campaign index read with h5py: sweep name and overrides of each row."""
    with h5py.File(path, "r") as f:
        idx = f["campaign/index"]
        return [{"sweep": s.decode(), "params": json.loads(p)}
                for s, p in zip(idx["sweep"][()], idx["params"][()])]


def test_a_full_grid_stacks_along_its_parameters(grid, tmp_path):
    with Store(grid) as s:
        x = campaign_to_xarray(s)
    assert x.attrs["layout"] == "grid"
    assert x.attrs["parameters"] == "instrument.alpha excitation.amplitude"
    assert x.attrs["parameter_names"] == "alpha excitation_amplitude"
    # alpha keeps its short name; amplitude would clash with the per-point variable
    assert x["PS"].dims == ("alpha", "excitation_amplitude", "frequency_hz")
    assert x["e"].dims == ("alpha", "excitation_amplitude", "frequency_hz", "harmonic")
    assert x["alpha"].attrs["parameter"] == "instrument.alpha"
    assert x["excitation_amplitude"].attrs["units"] == "N"
    assert x.attrs["campaign"] == "grid" and 'base = "drive.toml"' in x.attrs["campaign_toml"]
    rows = index_rows(grid)
    assert len(rows) == 6
    for row in rows:
        p = row["params"]
        one = x.sel(alpha=p["instrument.alpha"], excitation_amplitude=p["excitation.amplitude"])
        assert str(one["sweep_name"].values) == row["sweep"]
        assert str(one["status"].values) == "complete"
        check_sweep(one, h5_sweep(grid, row["sweep"]))
        # the selected response is the sweep read directly
        direct = read_sweep(grid, row["sweep"]).to_xarray()
        xr.testing.assert_equal(one["PS"].reset_coords(drop=True),
                                direct["PS"].reset_coords(drop=True))
    # the nonlinear drive's response does move with the level (the stack is not one sweep
    # repeated): at alpha = 10 the three levels differ by more than their uncertainty
    ps = x["PS"].sel(alpha=10.0)
    assert float(abs(ps.isel(excitation_amplitude=0) - ps.isel(excitation_amplitude=2)).max()) \
        > 10 * float(x["PS_u"].max())


def test_the_campaign_group_of_a_netcdf_file_round_trips(updown, tmp_path):
    """A grid stack (amplitude x direction) in group /campaign beside the sweeps' groups;
    the whole file opens as one tree although the down sweeps' frequencies descend."""
    out = write_netcdf(read_sweeps(updown), tmp_path / "updown.nc", campaign=updown)
    with Store(updown) as s:
        want = campaign_to_xarray(s)
    assert want.attrs["layout"] == "grid"
    with xr.open_dataset(out, engine="h5netcdf", group="campaign") as back:
        back = back.load()
    xr.testing.assert_identical(back, want)
    h5 = h5_sweep(updown, "amplitude-0.5-down")
    close(back["H"].sel(excitation_amplitude=0.5, direction="down"),
          h5["responses/H/value"][0][::-1])
    close(back["H_u"].sel(excitation_amplitude=0.5, direction="down"),
          h5["responses/H/uncertainty"][0][::-1])
    assert back["H"].attrs["units"] == back["H_u"].attrs["units"] == "V/V"
    tree = xr.open_datatree(out, engine="h5netcdf")
    assert tree.attrs["campaign"] == "updown" and len(tree["sweeps"].children) == 4
    assert tree["campaign"]["H"].dims == ("excitation_amplitude", "direction", "frequency_hz")


def test_up_down_sweeps_stack_along_direction(updown):
    """Two sweeps per variant with the same parameters: ``direction`` becomes a dimension,
    and the down sweep (stored descending) is stacked ascending."""
    out = updown
    with Store(out) as s:
        x = campaign_to_xarray(s)
    assert x.attrs["layout"] == "grid"
    assert x["H"].dims == ("excitation_amplitude", "direction", "frequency_hz")
    assert sorted(x["direction"].values.tolist()) == ["down", "up"]
    for row in index_rows(out):
        h5 = h5_sweep(out, row["sweep"])
        d = row["sweep"].rsplit("-", 1)[1]
        one = x.sel(excitation_amplitude=row["params"]["excitation.amplitude"], direction=d)
        assert str(one["sweep_name"].values) == row["sweep"]
        check_sweep(one, h5, order=np.argsort(h5["frequency_hz"][0]))
        if d == "down":
            assert np.all(np.diff(h5["frequency_hz"][0]) < 0)


def test_a_variant_list_that_is_no_grid_stacks_along_sweep(tmp_path):
    """Three of the four (amplitude, periods) combinations: dimension ``sweep`` with a
    MultiIndex of the parameters, a parameter a variant does not override taken from its
    config (amplitude 1.0, periods 20 of the base)."""
    out = _campaign(tmp_path, "list", "lp.toml", LTI_SWEEP.format(direction="up"),
                    '[[variant]]\nname = "half"\n"excitation.amplitude" = 0.5\n'
                    '[[variant]]\nname = "slow"\n"settling.periods" = 40\n'
                    '[[variant]]\nname = "both"\n"excitation.amplitude" = 0.5\n'
                    '"settling.periods" = 40\n')
    with Store(out) as s:
        x = campaign_to_xarray(s)
    assert x.attrs["layout"] == "sweep"
    assert x["H"].dims == ("sweep", "frequency_hz")
    got = dict(zip(x["sweep_name"].values.tolist(),
                   zip(x["excitation_amplitude"].values.tolist(), x["periods"].values.tolist())))
    assert got == {"half": (0.5, 20), "slow": (1.0, 40), "both": (0.5, 40)}
    half = x.sel(excitation_amplitude=0.5)
    assert sorted(half["sweep_name"].values.tolist()) == ["both", "half"]
    one = x.sel(excitation_amplitude=1.0, periods=40)
    assert one["H"].dims == ("frequency_hz",)   # the full key selects one sweep
    check_sweep(one, h5_sweep(out, "slow"))
    # the grid the list leaves incomplete: unstacked, the missing combination is NaN
    full = x.unstack("sweep")
    assert bool(np.isnan(full["H"].sel(excitation_amplitude=1.0, periods=20)).all())
    close(full["H"].sel(excitation_amplitude=0.5, periods=40),
          h5_sweep(out, "both")["responses/H/value"][0])
    # through a netCDF file: the MultiIndex made again from the stored levels
    nc = write_netcdf(read_sweeps(out), tmp_path / "list.nc", campaign=out)
    with xr.open_dataset(nc, engine="h5netcdf", group="campaign") as back:
        back = restore_index(back.load())
    xr.testing.assert_identical(back, x)
    close(back["H"].sel(excitation_amplitude=1.0, periods=40),
          h5_sweep(out, "slow")["responses/H/value"][0])


def test_sweeps_on_different_frequencies_stack_along_sweep_and_point(tmp_path):
    """Different frequency grids (4 and 6 points): dims (sweep, point), frequency_hz a 2-D
    coordinate, the shorter sweep padded with NaN; through a netCDF file and back."""
    out = _campaign(tmp_path, "grids", "lp.toml", LTI_SWEEP.format(direction="up"),
                    '[grid]\n"frequencies.points" = [4, 6]\n')
    with Store(out) as s:
        x = campaign_to_xarray(s)
    assert x.attrs["layout"] == "sweep-point"
    assert x["H"].dims == ("sweep", "point") and x["frequency_hz"].dims == ("sweep", "point")
    assert x.sizes["point"] == 6
    nc = write_netcdf(read_sweeps(out), tmp_path / "grids.nc", campaign=out)
    with xr.open_dataset(nc, engine="h5netcdf", group="campaign") as back:
        back = back.load()
    assert "sweep" not in back.xindexes   # netCDF holds no MultiIndex: levels as coordinates
    back = restore_index(back)
    xr.testing.assert_identical(back, x)
    for row in index_rows(out):
        n = row["params"]["frequencies.points"]
        one = back.sel(points=n)
        assert one["H"].dims == ("point",)
        assert str(one["sweep_name"].values) == row["sweep"]
        check_sweep(one.isel(point=slice(0, n)).swap_dims(point="frequency_hz")
                    .drop_vars("point"), h5_sweep(out, row["sweep"]))
        pad = one.isel(point=slice(n, None))
        assert bool(np.isnan(pad["frequency_hz"]).all()) and bool(np.isnan(pad["H"]).all())
        assert not bool(pad["settled"].any()) and pad["settled"].dtype == bool


def test_predictions_stack_like_their_measurements(tmp_path):
    """``predict = true``: kind="prediction" stacks the SWEEP-pred groups (which record no
    overrides of their own) on their variants' parameters."""
    from sinelab.identify.df.predict import PlanPredictor

    out = _campaign(tmp_path, "pred", "drive.toml", DRIVE_SWEEP,
                    'predict = true\n[grid]\n"instrument.alpha" = [0.0, 10.0]\n'
                    '"frequencies.points" = [5]\n', predictor=PlanPredictor())
    with Store(out) as s:
        meas = campaign_to_xarray(s)
        pred = campaign_to_xarray(s, kind="prediction")
    assert meas.attrs["layout"] == pred.attrs["layout"] == "grid"
    assert pred["PS"].dims == ("alpha", "points", "frequency_hz")
    assert pred.attrs["kind"] == "prediction" and "solutions" in pred
    for alpha in (0.0, 10.0):
        name = f"alpha-{alpha:g}_points-5"
        one = pred.sel(alpha=alpha, points=5)
        assert str(one["sweep_name"].values) == name + "-pred"
        with h5py.File(out, "r") as f:
            g = f["sweeps"][name + "-pred"]
            assert g.attrs["kind"] == "prediction"
            close(one["PS"], g["responses/PS/value"][()])
            close(one["frequency_hz"], g["frequency_hz"][()])
        close(meas["frequency_hz"], pred["frequency_hz"])


def test_sweeps_of_different_layouts_are_refused(demo, grid):
    with pytest.raises(ConfigError) as info:
        campaign_to_xarray([read_sweep(demo), read_sweep(grid, "alpha-0_amplitude-0.001")])
    text = str(info.value)
    assert "\n" not in text and "different channels or responses" in text
    assert "dataset_to_xarray" in text
    with pytest.raises(ConfigError, match="kind = 'both'"):
        campaign_to_xarray([read_sweep(demo)], kind="both")
    with pytest.raises(ConfigError, match="no prediction sweeps"):
        campaign_to_xarray([read_sweep(demo)], kind="prediction")


def test_sweep_export_of_a_campaign_to_netcdf_stacks_it(grid, tmp_path):
    """`sweep export CAMPAIGN.h5 -o OUT.nc`: every sweep in its group, and the campaign
    stacked in group /campaign, so that `ds.PS.sel(alpha=10)` works on the file read back
    with xarray (h5netcdf) and gives each sweep's values as read directly."""
    from click.testing import CliRunner

    from sinelab.sweep.cli.app import main

    out = tmp_path / "grid.nc"
    r = CliRunner().invoke(main, ["export", str(grid), "-o", str(out)])
    assert r.exit_code == 0, r.output
    stacked = xr.open_dataset(out, group="campaign", engine="h5netcdf")
    for row in index_rows(grid):
        p = row["params"]
        got = stacked.PS.sel(alpha=p["instrument.alpha"],
                             excitation_amplitude=p["excitation.amplitude"])
        direct = read_sweep(grid, row["sweep"]).by_frequency()
        assert np.allclose(got.values, direct.responses["PS"].value, rtol=1e-12, atol=0)
        assert np.array_equal(stacked.frequency_hz.values, direct.frequency_hz)
    stacked.close()


def test_read_campaign_xarray_is_the_one_call(grid):
    """`read_campaign_xarray(path)` opens the file and stacks it: the same dataset as
    `campaign_to_xarray` on the open store, `.PS.sel(alpha=10.0)` a (levels, frequency)
    array."""
    from sinelab.data.store import read_campaign_xarray

    x = read_campaign_xarray(grid)
    with Store(grid) as s:
        xr.testing.assert_identical(x, campaign_to_xarray(s))
    assert x.PS.sel(alpha=10.0).dims == ("excitation_amplitude", "frequency_hz")
