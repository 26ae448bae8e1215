"""``python -m lftrain fit`` / ``reconstruct`` end to end on shards from ``lfsim render``."""

import json

import h5py
import numpy as np
import pytest

from lftrain.cli import main
from lftrain.common.vtk import read_vti
from lftrain.lfdnn.checkpoint import load_checkpoint
from tests.helpers import ROOT


@pytest.fixture(scope="module")
def shards_dir(tiny_shards):
    return tiny_shards


def test_fit_resume_and_reconstruct(shards_dir, tmp_path, capsys):
    run = tmp_path / "run"
    base = ["fit", "--config", str(ROOT / "configs" / "fit-tiny.toml"), "--data", str(shards_dir),
            "--out", str(run), "--quiet"]
    assert main([*base, "--epochs", "1"]) == 0
    assert main([*base, "--epochs", "1"]) == 2  # a run is there: --resume or another folder
    assert "--resume" in capsys.readouterr().err
    assert main([*base, "--epochs", "2", "--resume"]) == 0
    ck = load_checkpoint(run / "last.pt")
    rec = ck["run"]
    assert ck["epoch"] == 2 and "[mla]" in rec.camera_toml and rec.decoder.views == "all"
    assert rec.decoder.orientation == "object" and rec.target.spread == "trilinear"
    assert rec.data == str(shards_dir) and rec.split.seed == 0 and rec.fit.preset == "tiny"
    split = json.loads((run / "split.json").read_text())
    assert sum(len(split["ids"][k]) for k in ("train", "val", "test")) == 24
    assert (run / "curve.png").stat().st_size > 5000
    assert len((run / "log.csv").read_text().splitlines()) == 3

    out, vti = tmp_path / "vol.h5", tmp_path / "vol.vti"
    rc = main(["reconstruct", "--run", str(run), "--input", str(shards_dir / "shard-00001.h5"),
               "--sample", "13", "--out", str(out), "--vti", str(vti)])
    assert rc == 0
    with h5py.File(out) as f:
        vol = f["volume"][...]
        assert vol.shape == (71, 5, 5) and vol.dtype == np.float32
        np.testing.assert_allclose(f.attrs["origin_mm"], [-0.2, -0.2, -3.5])
        np.testing.assert_allclose(f.attrs["spacing_mm"], [0.1, 0.1, 0.1])
    v, origin, spacing = read_vti(vti)
    np.testing.assert_array_equal(v, vol)
    assert origin == pytest.approx((-0.2, -0.2, -3.5)) and spacing == pytest.approx((0.1, 0.1, 0.1))


def test_fit_bad_input(shards_dir, tmp_path, capsys):
    cfg = str(ROOT / "configs" / "fit-tiny.toml")
    assert main(["fit", "--config", cfg, "--data", str(tmp_path / "none"), "--out", str(tmp_path / "r")]) == 2
    assert "--data" in capsys.readouterr().err
    assert main(["fit", "--config", cfg, "--data", str(shards_dir), "--out", str(tmp_path / "r"), "--resume"]) == 2
    assert "last.pt" in capsys.readouterr().err
    bad = tmp_path / "bad.toml"
    bad.write_text("[train]\nepochs = 0\n")
    assert main(["fit", "--config", str(bad), "--data", str(shards_dir), "--out", str(tmp_path / "r")]) == 2
    assert "train.epochs" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()
    assert main(["reconstruct", "--run", str(tmp_path / "nothing"), "--input", "x.h5", "--out", str(tmp_path / "v.h5")]) == 2


def test_fit_from_python_with_another_orientation_reconstructs_with_it(shards_dir, tmp_path):
    """The run record carries the decoder: a run trained on sensor-oriented views is decoded the
    same way by reconstruct (it used to fall back to "object" and flip the views silently)."""
    import torch

    from lftrain.data.dataset import ShardDataset
    from lftrain.data.shards import read_raw
    from lftrain.lfdnn.checkpoint import model_from_checkpoint
    from lftrain.lfdnn.fit import fit
    from lftrain.lfdnn.reconstruct import reconstruct
    from lftrain.lfdnn.settings import FitConfig

    kw = dict(orientation="sensor", interpolation="nearest", views="aperture", spread="box")
    train = ShardDataset(shards_dir, split="train", noise_mu=None, **kw)
    val = ShardDataset(shards_dir, split="val", noise_mu=None, **kw)
    cfg = FitConfig(preset="tiny", epochs=1, batch_size=4, augment=False)
    fit(cfg, train, val, tmp_path / "run", progress=False)
    ck = load_checkpoint(tmp_path / "run" / "last.pt")
    d = ck["run"].decoder
    assert (d.orientation, d.interpolation, d.views) == ("sensor", "nearest", "aperture")
    assert ck["run"].target.spread == "box"
    raw = np.asarray(read_raw(shards_dir / "shard-00001.h5", 13).raw, dtype=np.float32)
    got = reconstruct(ck, raw).volume
    views = train.decoder()(np.clip(raw / raw.max(), 0, 1))
    with torch.no_grad():
        want = model_from_checkpoint(ck)(torch.from_numpy(views)[None])[0].numpy()
    np.testing.assert_array_equal(got, want)
    flipped = ShardDataset(shards_dir, split="val", noise_mu=None).decoder()(raw / raw.max())
    assert not np.array_equal(flipped, views)  # the old fallback would have decoded these


@pytest.mark.slow
def test_torchrun_ddp_on_cpu(shards_dir, tmp_path):
    import subprocess
    import sys

    run = tmp_path / "ddp"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           "-m", "lftrain", "fit", "--config", str(ROOT / "configs" / "fit-tiny.toml"), "--data",
           str(shards_dir), "--out", str(run), "--epochs", "1", "--quiet"]
    r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert load_checkpoint(run / "last.pt")["epoch"] == 1
