"""On-the-fly training data (lftrain.data.synthetic) and ``lftrain fit --camera``."""

import dataclasses
import json

import numpy as np
import pytest
import torch

from lfsim.camera.grids import VoxelGrid
from lfsim.camera.load import load_config
from lfsim.camera.optics import Camera
from lfsim.renderers.analytic import render_image
from lfsim.renderers.render import normalise
from lftrain.cli import main
from lftrain.data.synthetic import TRAIN, VALIDATION, FieldStream, mirrored
from lftrain.data.targets import TargetSettings, voxelize
from lftrain.lfdnn.checkpoint import load_checkpoint
from lftrain.lfdnn.fit import fit
from lftrain.lfdnn.settings import FitConfig
from tests.helpers import CONFIGS


@pytest.fixture(scope="module")
def tiny():
    return load_config(CONFIGS / "tiny.toml")


def test_items_are_a_function_of_seed_stream_and_sample(tiny):
    a = FieldStream(tiny, 8, seed=3)
    b = FieldStream(tiny, 8, seed=3)
    for key in [(0, 0), (0, 5), (2, 1)]:
        x, y = a[key], b[key]
        assert x["id"] == y["id"]
        assert torch.equal(x["views"], y["views"]) and torch.equal(x["target"], y["target"])
        assert x["noise_mu"] == y["noise_mu"] > 0
    assert a[(1, 0)]["id"] == 8  # epoch 1 holds samples 8 ... 15: new fields every epoch
    assert not torch.equal(a[(1, 0)]["target"], a[(0, 0)]["target"])
    other = FieldStream(tiny, 8, seed=4)[(0, 0)]
    assert not torch.equal(other["target"], a[(0, 0)]["target"])
    # concentrations cycle over the config's list, like lfsim render
    levels = tiny.particles.concentration_ppm
    assert [a[(0, i)]["concentration_ppm"] for i in range(3)] == list(levels[:3])


def test_validation_stream_is_fixed_and_apart_from_training(tiny):
    val = FieldStream(tiny, 4, seed=3, stream=VALIDATION, noise_mu=None, fixed=True)
    train = FieldStream(tiny, 4, seed=3, stream=TRAIN, noise_mu=None)
    assert torch.equal(val[(0, 2)]["views"], val[(7, 2)]["views"])  # the same every epoch
    assert val[(0, 2)]["noise_mu"] == 0
    assert not torch.equal(val[(0, 2)]["target"], train[(0, 2)]["target"])


def test_item_is_the_exact_image_decoded_and_its_target(tiny):
    ds = FieldStream(tiny, 4, seed=1, noise_mu=None, with_table=True,
                     target=TargetSettings("gaussian", 0.75))  # fmt: skip
    it = ds[(0, 3)]
    table = it["table"].numpy().astype(np.float64)
    raw, scale = normalise(render_image(Camera.from_config(tiny), table, threads=1)[0])
    np.testing.assert_array_equal(it["views"].numpy(), ds.decoder()(raw))
    assert it["raw_scale"] == scale
    want = voxelize(table, VoxelGrid.from_config(tiny), spread="gaussian", sigma_vox=0.75)
    np.testing.assert_array_equal(it["target"].numpy(), want.volume)


def test_mirrored_image_is_the_image_of_the_mirrored_field(tiny):
    cam = Camera.from_config(tiny)
    ds = FieldStream(tiny, 4, seed=2, noise_mu=None)
    _, table = ds.field(1)
    image, _ = render_image(cam, table, threads=1)
    for k in range(8):
        img_k, table_k = mirrored(image, table, k)
        want, _ = render_image(cam, table_k, threads=1)
        # the raw is float32: equal to its rounding (the camera is exactly symmetric)
        np.testing.assert_allclose(img_k, want, rtol=0, atol=4e-7 * image.max())
    assert np.array_equal(mirrored(image, table, 0)[1], table)


def test_symmetries_share_one_render(tiny):
    ds = FieldStream(tiny, 8, seed=2, noise_mu=None, symmetries=4, with_table=True)
    items = [ds[(0, i)] for i in range(4)]
    t0 = items[0]["table"].numpy()
    for k, it in enumerate(items):
        assert it["concentration_ppm"] == items[0]["concentration_ppm"]
        np.testing.assert_allclose(it["table"].numpy(), mirrored(np.zeros((1, 1)), t0, k)[1])
    assert not np.array_equal(ds[(0, 4)]["table"].numpy()[:1], t0[:1])
    with pytest.raises(ValueError, match="symmetries"):
        FieldStream(tiny, 8, symmetries=3)


def test_fit_on_the_fly_resumes_to_the_same_weights(tiny, tmp_path):
    cfg = FitConfig(preset="tiny", epochs=2, batch_size=4, lr=1e-3, seed=1)
    make = lambda n, **kw: FieldStream(tiny, n, seed=1, **kw)  # noqa: E731
    val = make(4, stream=VALIDATION, noise_mu=None, fixed=True)
    fit(cfg, make(8), val, tmp_path / "a", progress=False, log=lambda m: None)
    fit(cfg, make(8), val, tmp_path / "b", progress=False, log=lambda m: None, stop_after=1)
    fit(cfg, make(8), val, tmp_path / "b", resume=True, progress=False, log=lambda m: None)
    a = load_checkpoint(tmp_path / "a" / "last.pt")
    b = load_checkpoint(tmp_path / "b" / "last.pt")
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k
    rec = a["run"]
    assert rec.split.rule == "stream" and rec.data == "analytic:tiny"
    assert rec.target == TargetSettings("trilinear")


def test_fit_cli_camera_trains_and_records_the_target(tmp_path):
    fitcfg = tmp_path / "fit.toml"
    text = (CONFIGS / "fit-tiny.toml").read_text()
    fitcfg.write_text(text + '\n[target]\nspread = "gaussian"\nsigma_vox = 0.75\n')
    out = tmp_path / "run"
    rc = main(["fit", "--camera", "tiny", "--config", str(fitcfg), "--out", str(out),
               "--epochs", "1", "--quiet"])  # fmt: skip
    assert rc == 0
    run = json.loads((out / "fit.json").read_text())["run"]
    assert run["target"] == {"spread": "gaussian", "sigma_vox": 0.75, "frame": "world"}
    assert run["fit"]["samples_per_epoch"] == 64 and run["split"]["rule"] == "stream"


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--camera", "tiny", "--data", "x"], "exclude each other"),
        (["--camera", "nonesuch.toml"], "nonesuch.toml"),
    ],
)
def test_fit_cli_bad_sources(tmp_path, capsys, argv, message):
    rc = main(["fit", *argv, "--out", str(tmp_path / "r")])
    assert rc == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


def test_fit_with_no_arguments_says_how_to_get_data(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)  # no data/paper here
    assert main(["fit"]) == 2
    err = capsys.readouterr().err
    assert "data/paper" in err and "lfsim render --count 20000" in err and "--camera small" in err
    assert not (tmp_path / "runs").exists()


def test_fit_with_no_arguments_uses_the_shards_camera(tiny_shards, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "paper").symlink_to(tiny_shards)  # tiny shards where the default looks
    assert main(["fit", "--epochs", "1", "--quiet"]) == 0
    err = capsys.readouterr().err
    assert "--data data/paper" in err and "fit-tiny.toml" in err and "--out runs/tiny" in err
    assert (tmp_path / "runs" / "tiny" / "last.pt").exists()


def test_bad_target_settings_name_the_file_and_field(tmp_path, capsys):
    for body, field in [('spread = "blob"', "target.spread"), ('spread = "gaussian"\nsigma_vox = -1', "target.sigma_vox"),
                        ('spread = "trilinear"\nsigma_vox = 0.5', "target.sigma_vox")]:  # fmt: skip
        f = tmp_path / "fit.toml"
        f.write_text(f"[target]\n{body}\n")
        rc = main(["fit", "--camera", "tiny", "--config", str(f), "--out", str(tmp_path / "r")])
        assert rc == 2
        assert f"{f}: {field}" in capsys.readouterr().err
    assert dataclasses.is_dataclass(FitConfig)


def test_a_fit_config_with_analytic_source_needs_no_camera_option(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # no data/paper: the shards default must not get in the way
    fitcfg = tmp_path / "fit.toml"
    fitcfg.write_text((CONFIGS / "fit-tiny.toml").read_text().replace(
        "[data]", '[data]\nsource = "analytic"\ncamera = "tiny"'))  # fmt: skip
    assert main(["fit", "--config", str(fitcfg), "--out", "run", "--epochs", "1", "--quiet"]) == 0
    assert json.loads((tmp_path / "run" / "fit.json").read_text())["run"]["data"] == "analytic:tiny"
    assert main(["fit", "--config", str(fitcfg), "--data", "x", "--out", "run2"]) == 2
