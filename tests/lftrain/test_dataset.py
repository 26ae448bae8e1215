"""lftrain.data.dataset: a DataLoader over shards from ``lfsim render``; split, noise, corrupt samples."""

import json
import logging
import shutil

import h5py
import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from lfsim.camera.load import load_config
from lfsim.data.dataset import RunSettings, render_dataset
from lfsim.data.noise import gaussian_noise, sample_mu
from lfsim.data.shards import CorruptShardError, open_shard
from lftrain.data.dataset import (
    SPLITS,
    ShardDataset,
    check_split,
    collate,
    save_split,
    split_of,
    split_record,
)
from lftrain.data.shards import InputError
from lftrain.data.targets import voxelize
from tests.helpers import CONFIGS

SMALL = CONFIGS / "small.toml"


def render(out, fmt="hdf5", count=6, per_shard=3, noise="none", seed=0):
    cfg = load_config(SMALL)
    run = RunSettings(
        count=count,
        seed=seed,
        renderer="analytic",
        rays_per_particle=0,
        samples_per_shard=per_shard,
        format=fmt,
        noise=noise,
    )
    render_dataset(cfg, run, out, progress=False)
    return out


@pytest.fixture(scope="module")
def h5_data(tmp_path_factory):
    return render(tmp_path_factory.mktemp("h5"))


@pytest.fixture(scope="module")
def exr_data(tmp_path_factory):
    return render(tmp_path_factory.mktemp("exr"), fmt="exr")


def batches(ds, workers):
    dl = DataLoader(ds, batch_size=2, num_workers=workers, collate_fn=collate)
    return list(dl)


@pytest.mark.parametrize("fmt", ["hdf5", "exr"])
def test_dataloader_from_rendered_shards_with_0_and_2_workers(fmt, h5_data, exr_data):
    ds = ShardDataset(h5_data if fmt == "hdf5" else exr_data)
    assert len(ds) == 6 and ds.ids() == list(range(6))
    assert ds.views_shape == (324, 25, 25) and ds.voxels.shape == (71, 25, 25)
    b0, b2 = batches(ds, 0), batches(ds, 2)
    assert len(b0) == len(b2) == 3
    for a, b in zip(b0, b2, strict=True):
        assert a["views"].shape == (2, 324, 25, 25) and a["views"].dtype == torch.float32
        assert a["target"].shape == (2, 71, 25, 25)
        assert torch.equal(a["views"], b["views"]) and torch.equal(a["target"], b["target"])
        assert a["id"].tolist() == b["id"].tolist()
        assert a["noise_mu"].tolist() == b["noise_mu"].tolist()
        assert all(0.002 <= m <= 0.02 for m in a["noise_mu"].tolist())
        assert a["shard"][0].endswith(".exr" if fmt == "exr" else ".h5")


def test_spawned_workers_get_the_same_items(h5_data):
    """Under spawn the dataset is pickled to the worker (readers re-open their files there);
    items indexed by (epoch, index) need no state in the worker."""
    ds = ShardDataset(h5_data, split="train")
    batches_ = [[(2, i) for i in range(len(ds))]]
    dl = DataLoader(
        ds,
        batch_sampler=batches_,
        num_workers=1,
        multiprocessing_context="spawn",
        collate_fn=collate,
    )
    (got,) = list(dl)
    want = collate([ds[(2, i)] for i in range(len(ds))])
    assert torch.equal(got["views"], want["views"]) and got["id"].tolist() == ds.ids()
    assert got["epoch"].tolist() == [2] * len(ds)


def test_an_item_is_the_noisy_raw_decoded_and_the_voxel_target(h5_data):
    """Reproduce an item from its documented recipe: mu and noise from
    default_rng(SeedSequence(seed, spawn_key=(epoch, id))), added on the decoder's footprint."""
    ds = ShardDataset(h5_data, seed=7)
    ds.set_epoch(3)
    item = ds[4]
    with open_shard(h5_data / "shard-00001.h5") as r:
        s = r.read(4)
    rng = np.random.default_rng(np.random.SeedSequence(7, spawn_key=(3, 4)))
    mu = sample_mu(rng, 0.002, 0.02)
    dec = ds.decoder()
    raw = s.raw.copy()
    rows, cols = dec.footprint
    raw[rows, cols] = gaussian_noise(raw[rows, cols], mu, rng)
    assert item["noise_mu"] == mu and item["epoch"] == 3 and item["id"] == 4
    np.testing.assert_array_equal(item["views"].numpy(), dec(raw))
    t = voxelize(s.particles, ds.voxels)
    np.testing.assert_array_equal(item["target"].numpy(), t.volume)
    assert item["target_scale"] == t.scale
    assert item["particles"] == s.particles.shape[0]
    assert item["concentration_ppm"] == s.concentration_ppm
    # object orientation by default: the views' lateral axes are the target's
    assert dec.orientation == "object"


def test_noise_is_seeded_per_epoch_and_sample(h5_data):
    ds = ShardDataset(h5_data)
    a = ds[(0, 2)]
    b = ds[(0, 2)]
    c = ds[(1, 2)]
    assert torch.equal(a["views"], b["views"]) and a["noise_mu"] == b["noise_mu"]
    assert not torch.equal(a["views"], c["views"]) and a["noise_mu"] != c["noise_mu"]
    ds.set_epoch(1)
    assert torch.equal(ds[2]["views"], c["views"])
    # another sample in the same epoch gets other noise
    assert ds[(0, 3)]["noise_mu"] != a["noise_mu"]
    clean = ShardDataset(h5_data, noise_mu=None)
    item = clean[2]
    with open_shard(h5_data / "shard-00000.h5") as r:
        np.testing.assert_array_equal(item["views"].numpy(), clean.decoder()(r.read(2).raw))
    assert item["noise_mu"] == 0.0


def test_samples_with_baked_noise_get_no_more(tmp_path):
    out = render(tmp_path / "noisy", count=2, per_shard=2, noise="gaussian:0.01")
    ds = ShardDataset(out)
    item = ds[0]
    assert item["noise_mu"] == 0.0
    with open_shard(out / "shard-00000.h5") as r:
        np.testing.assert_array_equal(item["views"].numpy(), ds.decoder()(r.read(0).raw))


# ---- the split ------------------------------------------------------------------------------


def test_split_is_70_15_15_by_id_and_deterministic():
    ids = np.arange(20000)
    which = split_of(ids)
    # binomial: the share of 20000 draws at p = 0.7 has a std of 0.32 %; 1 % is 3 sigma
    for s, f in zip(SPLITS, (0.70, 0.15, 0.15), strict=True):
        assert abs((which == s).mean() - f) < 0.01
    # a function of the id alone: any subset, any order, gives the same assignment
    perm = np.random.default_rng(0).permutation(ids)[:777]
    assert np.array_equal(split_of(perm), which[perm])
    assert np.array_equal(split_of(ids), which)
    # the seed changes it
    assert (split_of(ids, seed=1) != which).mean() > 0.3
    # concentrations cycle with id % 10: the split keeps them balanced
    for c in range(10):
        share = (which[ids % 10 == c] == "train").mean()
        assert abs(share - 0.7) < 0.03


def test_dataset_splits_are_disjoint_and_recorded(tmp_path, h5_data):
    parts = {s: ShardDataset(h5_data, split=s, noise_mu=None).ids() for s in SPLITS}
    all_ids = ShardDataset(h5_data).ids()
    assert sorted(sum(parts.values(), [])) == all_ids
    assert sum(len(v) for v in parts.values()) == len(all_ids)
    rec = ShardDataset(h5_data).split_record()
    for s in SPLITS:
        assert rec["ids"][s] == parts[s] and rec["counts"][s] == len(parts[s])
    path = tmp_path / "split.json"
    save_split(path, rec)
    check_split(path, 0)
    ShardDataset(h5_data, split="train", split_file=path)
    with pytest.raises(InputError, match="seed"):
        check_split(path, 1)
    wrong = [i for i in range(100) if split_of([i])[0] != "train"][:1]  # an id of val or test
    bad = dict(rec, ids=dict(rec["ids"], train=rec["ids"]["train"] + wrong))
    path.write_text(json.dumps(bad))
    with pytest.raises(InputError, match="no longer"):
        ShardDataset(h5_data, split_file=path)
    assert split_record([3, 1, 3])["counts"] == {
        s: int((split_of([1, 3]) == s).sum()) for s in SPLITS
    }


# ---- corrupt samples ------------------------------------------------------------------------


def test_corrupt_exr_sample_reports_file_and_id(tmp_path, exr_data, caplog):
    """Bytes flipped inside a sample's compressed chunks (zlib's Adler-32 catches them): that
    sample raises CorruptShardError naming the file and its id, or is skipped and logged."""
    data = tmp_path / "exr"
    shutil.copytree(exr_data, data)
    victim = data / "shard-00001.exr"  # samples 3, 4, 5
    size = victim.stat().st_size
    with open(victim, "r+b") as f:
        f.seek(int(size * 0.7))
        chunk = f.read(64)
        f.seek(int(size * 0.7))
        f.write(bytes(b ^ 0x5A for b in chunk))
    ds = ShardDataset(data)  # the headers are intact: every id is known
    assert len(ds) == 6
    bad = []
    for i in range(len(ds)):
        try:
            ds[i]
        except CorruptShardError as exc:
            assert exc.path == str(victim) and exc.sample_id in (3, 4, 5)
            assert str(victim) in str(exc) and f"sample {exc.sample_id}" in str(exc)
            bad.append(exc.sample_id)
    assert len(bad) >= 1
    skip = ShardDataset(data, on_corrupt="skip")
    with caplog.at_level(logging.WARNING, logger="lftrain.data.dataset"):
        got = [b for b in batches(skip, 0) if b is not None]
    ids = sorted(i for b in got for i in b["id"].tolist())
    assert ids == sorted(set(range(6)) - set(bad))
    for i in bad:
        assert any(
            str(victim) in r.getMessage() and f"sample {i}" in r.getMessage()
            for r in caplog.records
        )
    got2 = [b for b in batches(skip, 2) if b is not None]  # and in workers
    assert sorted(i for b in got2 for i in b["id"].tolist()) == ids


def test_corrupted_hdf5_chunk_is_caught_by_its_checksum(tmp_path, h5_data, caplog):
    data = tmp_path / "h5"
    shutil.copytree(h5_data, data)
    victim = data / "shard-00000.h5"
    with h5py.File(victim, "r") as f:
        info = f["samples/1/raw"].id.get_chunk_info(2)
    with open(victim, "r+b") as f:
        f.seek(info.byte_offset + info.size // 2)
        chunk = bytearray(f.read(16))
        f.seek(info.byte_offset + info.size // 2)
        f.write(bytes(b ^ 0xFF for b in chunk))
    ds = ShardDataset(data)
    ds[0]
    with pytest.raises(CorruptShardError, match=r"shard-00000\.h5: sample 1: cannot read"):
        ds[1]
    skip = ShardDataset(data, on_corrupt="skip")
    with caplog.at_level(logging.WARNING, logger="lftrain.data.dataset"):
        assert skip[1] is None
    assert "shard-00000.h5: sample 1" in caplog.text


@pytest.mark.parametrize("fmt", ["hdf5", "exr"])
def test_truncated_shard_is_fatal_or_skipped(tmp_path, h5_data, exr_data, caplog, fmt):
    """A truncated shard cannot be opened (HDF5's end-of-file check, the EXR chunk tables): it is
    reported with its file when the dataset is built, and either fatal or left out."""
    data = tmp_path / fmt
    shutil.copytree(h5_data if fmt == "hdf5" else exr_data, data)
    victim = data / ("shard-00001.h5" if fmt == "hdf5" else "shard-00001.exr")
    with open(victim, "r+b") as f:
        f.truncate(int(victim.stat().st_size * 0.6))
    with pytest.raises(CorruptShardError, match=victim.name):
        ShardDataset(data)
    with caplog.at_level(logging.WARNING, logger="lftrain.data.dataset"):
        ds = ShardDataset(data, on_corrupt="skip")
    assert ds.ids() == [0, 1, 2] and ds.skipped_shards == [str(victim)]
    assert victim.name in caplog.text


def test_out_of_range_raw_is_never_used(tmp_path, h5_data):
    """A sample whose values break the format (written around the writer's checks)."""
    data = tmp_path / "h5"
    shutil.copytree(h5_data, data)
    with h5py.File(data / "shard-00000.h5", "r+") as f:
        raw = f["samples/2/raw"][()]
        raw[5, 5] = 2.0
        del f["samples/2/raw"]
        f.create_dataset("samples/2/raw", data=raw)
    ds = ShardDataset(data)
    with pytest.raises(CorruptShardError, match=r"sample 2: raw outside \[0, 1\]"):
        ds[2]
    assert ShardDataset(data, on_corrupt="skip")[2] is None


def test_mixed_configs_and_duplicate_ids_are_refused(tmp_path, h5_data):
    other = render(tmp_path / "other", count=1, per_shard=1)  # same config, sample 0 again
    with pytest.raises(InputError, match="sample 0 is also in"):
        ShardDataset([h5_data, other])
    tiny = tmp_path / "tiny"
    cfg = load_config(CONFIGS / "tiny.toml")
    render_dataset(
        cfg, RunSettings(count=1, renderer="analytic", rays_per_particle=0), tiny, progress=False
    )
    with pytest.raises(InputError, match="config_toml: differs"):
        ShardDataset([h5_data, tiny])
    with pytest.raises(InputError, match="no such file"):
        ShardDataset(tmp_path / "nothing-here")
    with pytest.raises(ValueError, match="noise_mu"):
        ShardDataset(h5_data, noise_mu=(0.02, 0.002))
    from lfsim.camera.optics import Camera
    from lftrain.data.decode import SubimageGrid

    wrong = SubimageGrid.from_camera(Camera.from_config(cfg))  # tiny's grid on small's shards
    with pytest.raises(InputError, match="calibration: the calibration is for a 201 x 201"):
        ShardDataset(h5_data, calibration=wrong)


def test_pair_shards_are_refused_for_training(tmp_path):
    """Frames A and B of one pair must not fall on both sides of the split: fit refuses pairs."""
    from lfsim.cli import main as lfsim_main
    from lftrain.data.dataset import ShardDataset
    from lftrain.data.shards import InputError

    out = tmp_path / "pairs"
    rc = lfsim_main(["render", "--config", "tiny", "--renderer", "analytic", "--count", "1",
                     "--flow", "uniform:u_mm_s=50", "--dt", "0.001", "--out", str(out), "--quiet"])  # fmt: skip
    assert rc == 0
    with pytest.raises(InputError, match="image pairs"):
        ShardDataset(out, split="train")
