"""``python -m lfsim``: help, config, psf, exit status 2 for bad input with nothing written."""

import tomllib

import h5py
import numpy as np
import pytest

from lfsim.cli import main
from lfsim.renderers.analytic import render_psf
from tests.helpers import CONFIGS, config_argv, python_m
from tests.helpers import run_cli as _run_cli


def test_help_lists_every_subcommand():
    out = python_m("lfsim", "--help", check=True).stdout
    for cmd in ("config", "psf"):
        assert cmd in out


def test_config_prints_resolved_config_and_derived(capsys):
    assert main(["config", "--config", str(CONFIGS / "paper.toml")]) == 0
    out = capsys.readouterr().out
    for key in (
        "object_distance_mm (s_o)",
        "image_distance_mm (s_i)",
        "aperture_diameter_mm (D)",
        "image_side_f_number",
        "subimage_pitch_px",
        "subimage_diameter_px",
        "views_per_axis (n_p)",
        "lens_grid",
        "voxel_grid",
        "particles_per_ppm",
        "depth_range_mm",
        "defocus_blur_lenses",
    ):
        assert key in out
    assert "141  141  71" in out and "19881" in out
    toml_part = out.split("# derived quantities")[0].split("\n", 1)[1]
    assert tomllib.loads(toml_part)["mla"]["lenses"] == [165, 165]


def test_psf_writes_the_exact_psf(tmp_path, paper_cam, capsys):
    out = tmp_path / "sub" / "psf.h5"
    png = tmp_path / "psf.png"
    argv = config_argv("psf", "paper", "--point", "0.3,-0.2,1.5", "--renderer", "analytic")
    rc = main([*argv, "--out", str(out), "--png", str(png)])
    assert rc == 0
    want = render_psf(paper_cam, 0.3, -0.2, 1.5, 0.010)
    with h5py.File(out) as f:
        psf = f["psf"][...]
        assert psf.dtype == np.float32
        np.testing.assert_allclose(psf, want.image, rtol=1e-6, atol=1e-9)
        assert f.attrs["row0"] == want.row0 and f.attrs["col0"] == want.col0
        assert f.attrs["depth_mm"] == 1.5
        assert f.attrs["diameter_um"] == 10.0
        assert psf.sum(dtype=np.float64) == pytest.approx(1.0, abs=1e-6)  # float32 storage
        assert "[mla]" in f.attrs["config_toml"]
    assert png.stat().st_size > 1000
    assert list(tmp_path.glob("**/*.part")) == []


def test_psf_ideal_point_and_off_field(tmp_path, capsys):
    out = tmp_path / "far.h5"
    rc = main(config_argv("psf", "tiny", "--point", "30,0,0", "--diameter-um", "0", "--out", out))
    assert rc == 0
    assert "no light reaches the sensor" in capsys.readouterr().err
    with h5py.File(out) as f:
        assert f["psf"].shape == (0, 0)
        assert f.attrs["flux_off_mla"] == pytest.approx(1.0)


def test_psf_reports_light_leaving_the_sensor(tmp_path, capsys):
    rc = main(config_argv("psf", "paper", "--point=-8.2,0,0", "--out", tmp_path / "edge.h5"))
    assert rc == 0
    assert "misses the sensor" in capsys.readouterr().err


def run_cli(argv):
    return _run_cli(main, argv)


@pytest.mark.parametrize(
    ("args", "words"),
    [
        (["--point", "1,2"], "X,Y,Z"),
        (["--point", "a,b,c"], "X,Y,Z"),
        (["--point", "nan,0,0"], "finite"),
        (["--point", "0,0,0", "--diameter-um", "-1"], "--diameter-um"),
        (["--point", "0,0,0", "--flux", "0"], "--flux"),
        (["--point", "0,0,0", "--renderer", "ptracer"], "invalid choice"),
    ],
)
def test_psf_bad_arguments_exit_2_and_write_nothing(tmp_path, capsys, args, words):
    out = tmp_path / "psf.h5"
    assert run_cli(["psf", "--config", str(CONFIGS / "tiny.toml"), *args, "--out", str(out)]) == 2
    assert words in capsys.readouterr().err
    assert not out.exists()


def test_bad_config_exits_2_naming_file_and_field(tmp_path):
    bad = tmp_path / "bad.toml"
    text = (CONFIGS / "paper.toml").read_text().replace("pitch_um = 100.0", "pitch_um = -100.0")
    bad.write_text(text)
    out = tmp_path / "psf.h5"
    for cmd in (
        ["config", "--config", str(bad)],
        ["psf", "--config", str(bad), "--point", "0,0,0", "--out", str(out)],
    ):
        r = python_m("lfsim", *cmd)
        assert r.returncode == 2
        assert str(bad) in r.stderr and "mla.pitch_um" in r.stderr and "> 0" in r.stderr
        assert "Traceback" not in r.stderr
    assert not out.exists() and list(tmp_path.iterdir()) == [bad]


def test_f_number_mismatch_is_a_warning_not_an_error(tmp_path, capsys):
    cfg = tmp_path / "fast.toml"
    cfg.write_text((CONFIGS / "paper.toml").read_text().replace("f_number = 4.0", "f_number = 2.8"))
    assert main(["config", "--config", str(cfg)]) == 0
    assert "crosstalk" in capsys.readouterr().err


def test_psf_and_white_files_read_back_as_written(tmp_path, tiny_cam):
    from lfsim.tools.psf import read_psf
    from lfsim.tools.white import read_white, white_image

    out = tmp_path / "psf.h5"
    assert main(config_argv("psf", "tiny", "--point", "0.1,0,0.5", "--out", out)) == 0
    got = read_psf(out)
    want = render_psf(tiny_cam, 0.1, 0.0, 0.5, 0.010)
    assert (got.row0, got.col0) == (want.row0, want.col0)
    np.testing.assert_array_equal(got.image, want.image.astype(np.float32))
    assert got.attrs["renderer"] == "analytic" and got.attrs["rays_per_particle"] == 0
    assert got.attrs["depth_mm"] == 0.5 and "[mla]" in got.attrs["config_toml"]

    white = tmp_path / "white.h5"
    assert main(["white", "--config", str(CONFIGS / "tiny.toml"), "--out", str(white)]) == 0
    w = read_white(white)
    raw, scale = white_image(tiny_cam)
    np.testing.assert_array_equal(w.raw, raw)
    assert w.raw_scale == scale and w.lens_cell and w.attrs["kind"] == "white"
    assert "[sensor]" in w.config_toml


def test_white_out_folder_exits_2(tmp_path, capsys):
    assert main(["white", "--config", str(CONFIGS / "tiny.toml"), "--out", str(tmp_path)]) == 2
    assert "is a folder" in capsys.readouterr().err
