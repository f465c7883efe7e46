"""sinelab's HDF5 files read by generic tools: h5py dimension scales, ``xarray.open_dataset``
with the h5netcdf engine, and the NeXus attributes that viewers (h5web, silx) follow.

Truths: the stored values read with plain h5py and with :func:`sinelab.data.store.read_sweep`
(xarray must give the same numbers to 1e-12 relative: they are copied, not computed); the
HDF5 dimension-scale model as h5py reports it (``Dataset.dims``); the NeXus NXdata rules
(``signal`` and ``axes`` name children of the group, one axis per dimension of the signal,
of that dimension's length; ``default`` attributes lead from the root to an NXdata group).
The sweeps are real: the shipped demo config, the shipped auto-resolution config (points in
measured order, datasets grown past the planned length), a small sim:lti campaign and its
resume (sweeps copied between files), and a sweep appended to an existing file. A file as
format version 1 wrote it before the scales is made by stripping them, and read back.
"""

from __future__ import annotations

import shutil
import textwrap
from pathlib import Path

import h5py
import numpy as np
import pytest

from sinelab.data import shipped_path
from sinelab.data.store import AXIS_DATASETS, FORMAT_VERSION, Store, read_sweep, read_sweeps
from sinelab.sweep.campaign.run import run_campaign
from sinelab.sweep.campaign.spec import load_campaign
from sinelab.sweep.config import load_config
from sinelab.sweep.measure import run_config

from configs import lowpass_toml

import h5netcdf  # noqa: F401  (the engine xarray opens the files with; the test extra has it)
import xarray as xr

RTOL = 1e-12

#: a 6-point sim:lti sweep (a first-order low-pass), fixed settling: well under a second
LTI_SWEEP = lowpass_toml("{name}", responses='H = "y/x"\nG = "x/y"')

#: the NeXus attributes and links this change adds (stripped to make a version-1 file)
NX_ATTRS = ("NX_class", "default", "signal", "axes", "frequency_hz_indices")
SCALE_ATTRS = ("DIMENSION_LIST", "REFERENCE_LIST", "CLASS", "NAME")


def write(folder: Path, name: str, text: str) -> Path:
    p = folder / name
    p.write_text(textwrap.dedent(text))
    return p


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """demo.h5 (shipped demo), auto.h5 (shipped resonance-auto), camp.h5 (a campaign of
    two variants, then resumed with a third: the first two copied from the old file),
    appended.h5 (demo.h5 plus a sim:lti sweep appended with ``append=True``)."""
    folder = tmp_path_factory.mktemp("generic")
    out = {"demo": folder / "demo.h5", "auto": folder / "auto.h5"}
    run_config(load_config(shipped_path("examples/demo.toml")), out["demo"])
    run_config(load_config(shipped_path("examples/resonance-auto.toml")), out["auto"])
    base = write(folder, "lowpass.toml", LTI_SWEEP.format(name="lowpass"))
    camp = folder / "camp.toml"

    def campaign(variants):
        body = "".join(f'[[variant]]\nname = "{n}"\n"excitation.amplitude" = {a}\n'
                       for n, a in variants.items())
        camp.write_text(f'name = "levels"\nbase = "{base.name}"\n{body}')
        return load_campaign(camp)

    out["camp"] = folder / "camp.h5"
    run_campaign(campaign({"half": 0.5, "full": 1.0}), out["camp"])
    run_campaign(campaign({"half": 0.5, "full": 1.0, "quarter": 0.25}), out["camp"],
                 resume=True)
    out["appended"] = folder / "appended.h5"
    shutil.copyfile(out["demo"], out["appended"])
    extra = write(folder, "extra.toml", LTI_SWEEP.format(name="extra"))
    run_config(load_config(extra), out["appended"], append=True)
    return out


def sweep_groups(path):
    """(name, points_written) of every sweep of the file."""
    with h5py.File(path, "r") as f:
        return [(n, int(g.attrs["points_written"])) for n, g in f["sweeps"].items()]


def per_point_datasets(g):
    """Names of the sweep group's datasets but the axes (frequency_hz itself, the
    AXIS_DATASETS) and the noise floor group, which has its own frequency axis."""
    names = []

    def visit(name, obj):
        if (isinstance(obj, h5py.Dataset) and not name.startswith("noise_floor/")
                and name not in AXIS_DATASETS and obj != g["frequency_hz"]):
            names.append(name)

    g.visititems(visit)
    return names


def scale_names(ds, dim):
    return [s.name for s in ds.dims[dim].values()]


# --------------------------------------------------------------------------------------
# h5py: dimension scales
# --------------------------------------------------------------------------------------

@pytest.mark.parametrize("which", ["demo", "auto", "camp", "appended"])
def test_every_per_point_dataset_has_frequency_as_dimension_0(files, which):
    path = files[which]
    with h5py.File(path, "r") as f:
        assert f.attrs["format_version"] == FORMAT_VERSION == 1
        for name, g in f["sweeps"].items():
            n = int(g.attrs["points_written"])
            freq = g["frequency_hz"]
            assert freq.is_scale and freq.shape == (n,) and freq.attrs["NAME"] == b"frequency_hz"
            names = per_point_datasets(g)
            # every dataset of the layout: 2 + 7 per channel, 2 per response, covariance,
            # the six diagnostics, the extras (placement of an auto sweep) and the flags
            channels, responses = list(g["channels"]), list(g["responses"])
            flags = list(g["diagnostics/flags"])
            extras = set(g["diagnostics"]) - {"flags", "settled", "reason", "transient",
                                              "settle_s", "integration_s", "settle_blocks"}
            assert len(names) == (1 + 7 * len(channels) + 2 * len(responses) + 1 + 6
                                  + len(extras) + len(flags)), (name, names)
            if which == "auto":
                assert "placement" in extras and n > int(g.attrs["points_planned"])
            for path_ in names:
                ds = g[path_]
                assert ds.shape[0] == n, (name, path_)
                assert scale_names(ds, 0) == [freq.name], (name, path_)
                assert ds.dims[0][0] == freq
            orders = np.asarray(g.attrs["harmonic_orders"])
            np.testing.assert_array_equal(g["harmonic"][()], orders)
            for c in channels:
                for leaf in ("phasor", "uncertainty"):
                    ds = g[f"channels/{c}/{leaf}"]
                    assert ds.shape == (n, orders.size)
                    assert scale_names(ds, 1) == [g["harmonic"].name]
            cov = g["covariance"]
            order = [x.decode() if isinstance(x, bytes) else x for x in cov.attrs["channels"]]
            assert scale_names(cov, 1) == [g["channel_a"].name]
            assert scale_names(cov, 2) == [g["channel_b"].name]
            for axis in ("channel_a", "channel_b"):
                assert list(g[axis].asstr()[()]) == order == channels
            if "noise_floor" in g:
                nf = g["noise_floor"]
                assert scale_names(nf["psd"], 0) == scale_names(nf["rms"], 0) == [
                    nf["channel"].name]
                assert scale_names(nf["psd"], 1) == [nf["frequency_hz"].name]
                assert list(nf["channel"].asstr()[()]) == [
                    x.decode() if isinstance(x, bytes) else x for x in nf.attrs["channels"]]


def test_copied_and_appended_sweeps_keep_working_references(files):
    """A campaign resume copies measured sweeps between files (an HDF5 object copy, whose
    dimension-scale references would point into the old file); every reference of the
    rebuilt file resolves to a dataset of the same sweep group."""
    for which in ("camp", "appended"):
        with h5py.File(files[which], "r") as f:
            for name, g in f["sweeps"].items():
                for path_ in per_point_datasets(g):
                    for dim in g[path_].dims:
                        for scale in dim.values():
                            assert scale.name.startswith(f"/sweeps/{name}/"), (which, path_)
                refs = g["frequency_hz"].attrs["REFERENCE_LIST"]
                assert len(refs) == len(per_point_datasets(g))
                assert {f[r[0]].name for r in refs} == {
                    f"/sweeps/{name}/{p}" for p in per_point_datasets(g)}
    with Store(files["camp"]) as s:
        assert s.names() == ["half", "full", "quarter"]
    with Store(files["appended"]) as s:
        assert s.names() == ["demo", "extra"]


# --------------------------------------------------------------------------------------
# xarray with the h5netcdf engine
# --------------------------------------------------------------------------------------

@pytest.mark.parametrize("which", ["demo", "auto", "camp", "appended"])
def test_xarray_reads_the_responses_against_frequency(files, which):
    path = files[which]
    for name, n in sweep_groups(path):
        ref = read_sweep(path, name)
        with h5py.File(path, "r") as f:
            f_h5 = f[f"sweeps/{name}/frequency_hz"][()]
        for r, resp in ref.responses.items():
            with xr.open_dataset(path, group=f"sweeps/{name}/responses/{r}",
                                 engine="h5netcdf") as ds:
                assert list(ds.coords) == ["frequency_hz"]
                assert ds["value"].dims == ds["uncertainty"].dims == ("frequency_hz",)
                assert ds.sizes["frequency_hz"] == n
                np.testing.assert_allclose(ds["frequency_hz"].values, f_h5, rtol=RTOL, atol=0)
                np.testing.assert_allclose(ds["value"].values, resp.value, rtol=RTOL, atol=0)
                np.testing.assert_allclose(ds["uncertainty"].values, resp.uncertainty,
                                           rtol=RTOL, atol=0)
                assert ds["value"].dtype == np.complex128
                assert ds["frequency_hz"].attrs["units"] == "Hz"
                assert ds.attrs["expression"] == resp.expression
                if which == "auto":   # measured order; sorting by the coordinate
                    assert np.any(np.diff(ds["frequency_hz"].values) < 0)
                    s = ds.sortby("frequency_hz")
                    b = ref.by_frequency()
                    np.testing.assert_allclose(s["frequency_hz"].values, b.frequency_hz,
                                               rtol=RTOL, atol=0)
                    np.testing.assert_allclose(s["value"].values, b.response(r).value,
                                               rtol=RTOL, atol=0)


@pytest.mark.parametrize("which", ["demo", "auto"])
def test_xarray_opens_every_group_of_a_sweep_with_named_dimensions(files, which):
    """Without ``phony_dims``: every dimension of every dataset is labelled."""
    path = files[which]
    (name, n), = sweep_groups(path)
    ref = read_sweep(path)
    base = f"sweeps/{name}"
    with xr.open_dataset(path, group=base, engine="h5netcdf") as ds:
        assert ds["covariance"].dims == ("frequency_hz", "channel_a", "channel_b")
        assert ds["amplitude"].dims == ("frequency_hz",)
        assert list(ds["channel_a"].values) == list(ds["channel_b"].values) == list(ref.channels)
        np.testing.assert_array_equal(ds["harmonic"].values, ref.harmonics)
        np.testing.assert_allclose(ds["amplitude"].values, ref.amplitude, rtol=RTOL, atol=0)
        np.testing.assert_allclose(ds["covariance"].values, ref.covariance, rtol=RTOL, atol=0)
        assert ds.attrs["status"] == ref.status and ds.attrs["config_json"] == ref.metadata[
            "config_json"]
    for c, ch in ref.channels.items():
        with xr.open_dataset(path, group=f"{base}/channels/{c}", engine="h5netcdf") as ds:
            assert ds["phasor"].dims == ("frequency_hz", "harmonic")
            assert ds.sizes == {"frequency_hz": n, "harmonic": ref.harmonics.size}
            np.testing.assert_allclose(ds["phasor"].values, ch.phasor, rtol=RTOL, atol=0)
            np.testing.assert_allclose(ds["snr_db"].values, ch.snr_db, rtol=RTOL, atol=0)
    with xr.open_dataset(path, group=f"{base}/diagnostics", engine="h5netcdf") as ds:
        assert list(ds["reason"].values) == list(ref.diagnostics["reason"])
        np.testing.assert_array_equal(ds["settled"].values, ref.diagnostics["settled"])
        assert ds["settled"].dtype == bool
        if which == "auto":
            assert list(ds["placement"].values) == list(ref.diagnostics["placement"])
    with xr.open_dataset(path, group=f"{base}/diagnostics/flags", engine="h5netcdf") as ds:
        for fl in ds.data_vars:
            np.testing.assert_array_equal(ds[fl].values, ref.diagnostics[fl])
    with xr.open_dataset(path, group=f"{base}/noise_floor", engine="h5netcdf") as ds:
        assert ds["psd"].dims == ("channel", "frequency_hz")
        np.testing.assert_allclose(ds["psd"].values, ref.noise_floor["psd"], rtol=RTOL, atol=0)
        np.testing.assert_allclose(ds["frequency_hz"].values, ref.noise_floor["frequency_hz"],
                                   rtol=RTOL, atol=0)


# --------------------------------------------------------------------------------------
# NeXus: NXdata groups and the default chain
# --------------------------------------------------------------------------------------

def text(value):
    return value.decode() if isinstance(value, bytes) else str(value)


def check_nxdata(group):
    """The NXdata rules: ``signal`` and every name of ``axes`` are datasets (or links)
    that are children of the group; one axis per dimension, of that dimension's length."""
    assert text(group.attrs["NX_class"]) == "NXdata"
    signal = group[text(group.attrs["signal"])]
    assert isinstance(signal, h5py.Dataset) and signal.parent == group
    axes = [text(a) for a in np.atleast_1d(group.attrs["axes"])]
    assert len(axes) == signal.ndim
    for dim, axis in enumerate(axes):
        assert axis in group and isinstance(group[axis], h5py.Dataset)
        assert group[axis].shape == (signal.shape[dim],)
        assert int(group.attrs[f"{axis}_indices"]) == dim
    return signal, [group[a] for a in axes]


@pytest.mark.parametrize("which", ["demo", "auto", "camp", "appended"])
def test_responses_are_nxdata_plotted_against_frequency(files, which):
    with h5py.File(files[which], "r") as f:
        # the default chain: root -> the first sweep (NXentry) -> its first response
        # (NXdata; the first of the config: "H" of LTI_SWEEP and of the shipped configs)
        assert text(f.attrs["NX_class"]) == "NXroot"
        first = min(f["sweeps"], key=lambda n: f["sweeps"][n].attrs["created_index"])
        assert f[text(f.attrs["default"])] == f[f"sweeps/{first}"]
        for name, g in f["sweeps"].items():
            assert text(g.attrs["NX_class"]) == "NXentry"
            assert text(g.attrs["default"]) == "responses/H"
            for r, rg in g["responses"].items():
                signal, (axis,) = check_nxdata(rg)
                assert signal == rg["value"] and signal.dtype == np.complex128
                assert axis == g["frequency_hz"]    # a hard link: the same dataset
                np.testing.assert_array_equal(axis[()], g["frequency_hz"][()])


# --------------------------------------------------------------------------------------
# the sinelab readers: new files and version-1 files
# --------------------------------------------------------------------------------------

def strip_to_version_1(path):
    """The file as format version 1 wrote it before the scales: no axis datasets, no links,
    no NeXus attributes, no dimension-scale attributes."""
    with h5py.File(path, "r+") as f:
        for key in NX_ATTRS:
            if key in f.attrs:
                del f.attrs[key]
        for g in f["sweeps"].values():

            def strip(_name, obj):
                for key in (SCALE_ATTRS if isinstance(obj, h5py.Dataset) else NX_ATTRS):
                    if key in obj.attrs:
                        del obj.attrs[key]

            g.visititems(strip)
            for key in NX_ATTRS:
                if key in g.attrs:
                    del g.attrs[key]
            for rg in g["responses"].values():
                del rg["frequency_hz"]
            for axis in AXIS_DATASETS:
                del g[axis]


def assert_same_sweep(a, b):
    assert (a.name, a.status) == (b.name, b.status)
    for key in ("frequency_hz", "amplitude", "harmonics", "covariance"):
        np.testing.assert_array_equal(getattr(a, key), getattr(b, key), err_msg=key)
    assert list(a.channels) == list(b.channels)
    for c in a.channels:
        for key in ("phasor", "uncertainty", "dc", "noise_rms", "thd", "snr_db", "noise_floor"):
            np.testing.assert_array_equal(getattr(a.channels[c], key),
                                          getattr(b.channels[c], key), err_msg=key)
        assert a.channels[c].unit == b.channels[c].unit
    assert list(a.responses) == list(b.responses)
    for r in a.responses:
        np.testing.assert_array_equal(a.responses[r].value, b.responses[r].value)
        np.testing.assert_array_equal(a.responses[r].uncertainty, b.responses[r].uncertainty)
        assert (a.responses[r].unit, a.responses[r].expression) == (
            b.responses[r].unit, b.responses[r].expression)
    assert sorted(a.diagnostics) == sorted(b.diagnostics)
    for k in a.diagnostics:
        np.testing.assert_array_equal(a.diagnostics[k], b.diagnostics[k], err_msg=k)
    for k in ("psd", "rms", "frequency_hz"):
        np.testing.assert_array_equal(a.noise_floor[k], b.noise_floor[k])
    strip = {"NX_class", "default"}
    assert ({k: v for k, v in a.metadata.items() if k not in strip}
            == {k: v for k, v in b.metadata.items() if k not in strip})


@pytest.mark.parametrize("which", ["demo", "auto", "appended"])
def test_version_1_files_read_as_before(files, which, tmp_path):
    old = tmp_path / "v1.h5"
    shutil.copyfile(files[which], old)
    strip_to_version_1(old)
    with h5py.File(old, "r") as f:   # the stripped file really has no scales left
        found = []
        f.visititems(lambda n, o: found.append(n) if "CLASS" in o.attrs
                     or "DIMENSION_LIST" in o.attrs or "NX_class" in o.attrs else None)
        assert found == [] and "NX_class" not in f.attrs
    new, v1 = read_sweeps(files[which]), read_sweeps(old)
    assert len(new) == len(v1) >= 1
    for a, b in zip(new, v1):
        assert_same_sweep(a, b)
        assert a.metadata["NX_class"] == "NXentry" and "NX_class" not in b.metadata

    # a sweep appended to the version-1 file gets its scales; the old one stays as it was
    extra = write(tmp_path, "more.toml", LTI_SWEEP.format(name="more"))
    run_config(load_config(extra), old, append=True)
    with h5py.File(old, "r") as f:
        assert not f["sweeps"][v1[0].name]["frequency_hz"].is_scale
        g = f["sweeps/more"]
        assert all(scale_names(g[p], 0) == [g["frequency_hz"].name]
                   for p in per_point_datasets(g))
        assert text(f.attrs["default"]) == "sweeps/more"   # the first sweep with a plot
    assert_same_sweep(read_sweep(old, v1[0].name), v1[0])
    with xr.open_dataset(old, group="sweeps/more/responses/H", engine="h5netcdf") as ds:
        np.testing.assert_allclose(ds["value"].values, read_sweep(old, "more").response(
            "H").value, rtol=RTOL, atol=0)


def test_deleting_the_default_sweep_moves_the_root_default(files, tmp_path):
    path = tmp_path / "two.h5"
    shutil.copyfile(files["appended"], path)
    with Store(path, "a") as s:
        assert text(s.file.attrs["default"]) == "sweeps/demo"
        s.delete_sweep("demo")
        assert text(s.file.attrs["default"]) == "sweeps/extra"
        s.delete_sweep("extra")
        assert "default" not in s.file.attrs
