"""The field's other formats (lftrain.piv.formats, ``lftrain piv --format``): NetCDF-4 checked at
the HDF5 level (dimension scales, netCDF-4 attributes) and opened by xarray when it is
installed, Tecplot ASCII (header parsed, values back), MATLAB .mat (scipy.io.loadmat); every
per-vector dataset of FIELD.h5 flows through, units and long names on every variable."""

import h5py
import numpy as np
import pytest
from scipy.io import loadmat

from lfsim.common.errors import BadInput
from lftrain.cli import main
from lftrain.lfdnn.reconstruct import Reconstruction, write_volume
from lftrain.piv.core import PIVSettings
from lftrain.piv.field import Volume, field_bytes, piv, read_field
from lftrain.piv.formats import (
    field_data,
    long_name_of,
    mat_bytes,
    netcdf_bytes,
    parse_formats,
    read_tecplot,
    tecplot_bytes,
    units_of,
    vti_bytes,
)
from lftrain.piv.synthetic import synthetic_pair, uniform
from tests.helpers import run_cli

SPACING = 0.1
ORIGIN = (-1.0, -0.5, -0.8)


@pytest.fixture(scope="module")
def field():
    """A real field of the correlator (32 x 32 x 32 voxels shifted (1.5, -0.5, 0.25), 16^3
    windows, 1 pass: 3 x 3 x 3 vectors), dt 2 ms, and FIELD.h5's bytes with one extra
    per-vector dataset (as another part of lftrain might add) and a NaN vector."""
    pair = synthetic_pair((32, 32, 32), uniform((1.5, -0.5, 0.25)), sigma_vox=1.0, seed=3)
    a = Volume(pair.a, ORIGIN, (SPACING,) * 3, "a")
    b = Volume(pair.b, ORIGIN, (SPACING,) * 3, "b")
    vf = piv(a, b, PIVSettings(passes=1), 0.002)
    vf.disp_vox[0, 0, 0, 0] = np.nan
    data = field_data(field_bytes(vf))
    data.arrays["particles_per_window"] = np.full(data.shape, 7.5, np.float32)
    return vf, data


def test_parse_formats():
    assert parse_formats(None) == ("h5",)
    assert parse_formats("netcdf, TECPLOT,mat,nc") == ("netcdf", "tecplot", "mat")
    with pytest.raises(BadInput, match=r"--format h5,vtk: 'vtk' is not a format"):
        parse_formats("h5,vtk")


def test_units_and_long_names():
    assert units_of("u_vox") == "voxel" and units_of("v_mm_s") == "mm s-1"
    assert units_of("uv_vox2") == "voxel2" and units_of("uw_mm2_s2") == "mm2 s-2"
    assert units_of("flags") == "1" and units_of("x") == "mm" and units_of("z_mm") == "mm"
    assert long_name_of("w_mean_mm_s") == "mean velocity along z"
    assert long_name_of("u_rms_vox") == "rms fluctuation of the displacement along x"
    assert "Reynolds stress <u'v'>" in long_name_of("uv_mm2_s2")
    assert long_name_of("u_sigma_vox").startswith("uncertainty")


def test_netcdf_structure_at_the_hdf5_level(field, tmp_path):
    """The netCDF-4 data model as netCDF-C writes it, checked with h5py alone: dimension scales
    z, y, x (in that order of _Netcdf4Dimid) that every variable's DIMENSION_LIST points to,
    _Netcdf4Coordinates, _NCProperties, units and long_name on every variable."""
    _, data = field
    path = tmp_path / "f.nc"
    path.write_bytes(netcdf_bytes(data))
    with h5py.File(path, "r") as f:
        assert f.attrs["_NCProperties"].startswith(b"version=2,")
        assert f.attrs["dt_s"] == pytest.approx(0.002)
        assert f.attrs["outlier_detection"] in (0, 1)  # a boolean as a number
        for dimid, name in enumerate("zyx"):
            d = f[name]
            assert d.attrs["CLASS"] == b"DIMENSION_SCALE" and d.attrs["NAME"] == name.encode()
            assert int(d.attrs["_Netcdf4Dimid"]) == dimid and d.attrs["units"] == "mm"
        np.testing.assert_array_equal(f["x"][()], data.x_mm)
        names = set(f) - set("zyx")
        assert {"u", "v", "w", "u_vox", "u_mm_s", "peak", "flags", "particles_per_window"} <= names
        for name in names:
            ds = f[name]
            assert ds.shape == data.shape
            assert [f[ds.dims[i][0].name.lstrip("/")].name for i in range(3)] == ["/z", "/y", "/x"]
            assert list(ds.attrs["_Netcdf4Coordinates"]) == [0, 1, 2]
            assert ds.attrs["units"] and ds.attrs["long_name"]
        assert f["u"].attrs["units"] == "mm s-1"  # u, v, w: the velocity when dt is known
        np.testing.assert_array_equal(f["u"][()], data.arrays["u_mm_s"])
        np.testing.assert_array_equal(f["w_vox"][()], data.arrays["w_vox"])
        assert np.isnan(f["u_vox"][0, 0, 0])
        assert f["flags"].dtype == np.uint8


def test_a_plane_of_the_netcdf_works_in_pivpy(field, tmp_path):
    """pivpy (an xarray accessor for 2-D PIV) on one z-plane with a time axis added: its mean
    is the field's, and its vorticity runs (pivpy 0.4.0; skipped where it is not installed)."""
    xr = pytest.importorskip("xarray")
    pytest.importorskip("pivpy.pivpy")
    if not _has("h5netcdf") and not _has("netCDF4"):
        pytest.skip("no NetCDF-4 engine for xarray (h5netcdf or netCDF4)")
    _, data = field
    path = tmp_path / "f.nc"
    path.write_bytes(netcdf_bytes(data))
    with xr.open_dataset(path) as ds:
        plane = ds.isel(z=1).expand_dims("t")
        np.testing.assert_allclose(
            plane.piv.average["u"].values, np.asarray(ds["u"].values)[1], equal_nan=True
        )
        assert plane.piv.vorticity(name="omega_z")["omega_z"].shape == plane["u"].shape


def test_netcdf_opens_in_xarray(field, tmp_path):
    xr = pytest.importorskip("xarray")
    engines = [e for e in ("h5netcdf", "netcdf4") if _has(e.replace("netcdf4", "netCDF4"))]
    if not engines:
        pytest.skip("no NetCDF-4 engine for xarray (h5netcdf or netCDF4)")
    _, data = field
    path = tmp_path / "f.nc"
    path.write_bytes(netcdf_bytes(data))
    for engine in engines:
        with xr.open_dataset(path, engine=engine) as ds:
            assert ds["u"].dims == ("z", "y", "x")
            np.testing.assert_array_equal(ds["x"].values, data.x_mm)
            np.testing.assert_array_equal(ds["v_vox"].values, data.arrays["v_vox"])
            assert ds["u_mm_s"].attrs["units"] == "mm s-1" and ds["x"].attrs["units"] == "mm"
            assert ds["particles_per_window"].attrs["long_name"].startswith("particles")
            sl = ds.sel(z=ds.z[1])  # a plane, as pivpy takes it
            assert sl["u"].dims == ("y", "x")


def _has(module: str) -> bool:
    try:
        __import__(module)
    except ImportError:
        return False
    return True


def test_tecplot_header_and_values(field, tmp_path):
    _, data = field
    path = tmp_path / "f.dat"
    path.write_bytes(tecplot_bytes(data, "pair 0"))
    text = path.read_text().splitlines()
    assert text[0] == 'TITLE = "pair 0"'
    assert text[1].startswith('VARIABLES = "x [mm]" "y [mm]" "z [mm]" "u [mm/s]" "v [mm/s]"')
    head, values = read_tecplot(path)
    gz, gy, gx = data.shape
    assert head["zone"]["I"] == str(gx) and head["zone"]["K"] == str(gz)
    assert head["zone"]["DATAPACKING"] == "POINT" and head["aux"]["dt_s"] == "0.002"
    assert "u_vox [voxel]" in head["variables"] and "flags" in head["variables"]
    # x varies fastest: the first rows walk along x at the first y and z
    rows = [list(map(float, r.split()[:3])) for r in text if r[:1].isdigit() or r[:1] == "-"][:2]
    assert rows[0][1:] == rows[1][1:] and rows[1][0] > rows[0][0]
    np.testing.assert_allclose(values["x"][0, 0], data.x_mm, rtol=0, atol=1e-9)
    np.testing.assert_allclose(values["z"][:, 0, 0], data.z_mm, rtol=0, atol=1e-9)
    for name in ("u_vox", "w_mm_s", "peak", "particles_per_window"):
        np.testing.assert_array_equal(values[name].astype(np.float32), data.arrays[name])
    np.testing.assert_array_equal(values["flags"], data.arrays["flags"])


def test_mat_round_trip(field, tmp_path):
    _, data = field
    path = tmp_path / "f.mat"
    path.write_bytes(mat_bytes(data))
    m = loadmat(path, squeeze_me=True, struct_as_record=False)
    np.testing.assert_array_equal(m["y"], data.y_mm)
    for name in ("u_vox", "v_mm_s", "peak_ratio", "flags", "particles_per_window"):
        np.testing.assert_array_equal(m[name], data.arrays[name])
    np.testing.assert_array_equal(m["w"], data.arrays["w_mm_s"])
    assert m["units"].u_mm_s == "mm s-1" and m["attrs"].dt_s == pytest.approx(0.002)


def test_vti_of_any_field(field):
    _, data = field
    text = vti_bytes(data).decode()
    assert 'Vectors="mm_s"' in text and 'Name="vox" NumberOfComponents="3"' in text
    assert 'Name="particles_per_window" NumberOfComponents="1"' in text


def test_cli_writes_every_format_beside_out_and_refuses_bad_ones(field, tmp_path, capsys):
    vf, _ = field
    pair = synthetic_pair((32, 32, 32), uniform((1.5, -0.5, 0.25)), sigma_vox=1.0, seed=3)
    for name, vol in (("a.h5", pair.a), ("b.h5", pair.b)):
        write_volume(tmp_path / name, Reconstruction(vol, ORIGIN, (SPACING,) * 3, 0.0), {})
    out = tmp_path / "out" / "field.h5"
    base = ["piv", "--a", str(tmp_path / "a.h5"), "--b", str(tmp_path / "b.h5"),
            "--passes", "1", "--dt", "0.002", "--out", str(out)]  # fmt: skip
    assert run_cli(main, [*base, "--format", "netcdf,tecplot,mat", "--vti"]) == 0
    printed = capsys.readouterr().out
    for suffix in (".nc", ".dat", ".mat", ".vti"):
        assert out.with_suffix(suffix).is_file() and str(out.with_suffix(suffix)) in printed
    f = read_field(out)
    _, values = read_tecplot(out.with_suffix(".dat"))
    np.testing.assert_array_equal(values["v_vox"].astype(np.float32), f["v_vox"])
    assert not [p for p in out.parent.iterdir() if p.name.endswith(".part")]
    for extra, expect in (
        (["--format", "h5,csv"], "--format h5,csv: 'csv' is not a format"),
        (["--format", "tecplot", "--vti", str(tmp_path / "x" / "f.dat")], "is also --format"),
    ):
        assert run_cli(main, [*base[:-1], str(tmp_path / "x" / "f.h5"), *extra]) == 2
        assert expect in capsys.readouterr().err
    assert not (tmp_path / "x").exists()
