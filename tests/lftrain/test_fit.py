"""lftrain fit: trains, validates, checkpoints (weights_only), resumes to the same weights."""

import numpy as np
import pytest
import torch

from lfsim.camera.load import load_config
from lfsim.common.settings import ConfigError
from lftrain.data.decode import DecoderSettings
from lftrain.data.samples import Provenance, SplitInfo
from lftrain.data.targets import TargetSettings
from lftrain.lfdnn.checkpoint import CheckpointError, load_checkpoint, model_from_checkpoint
from lftrain.lfdnn.fit import FitError, fit
from lftrain.lfdnn.run import RunRecord
from lftrain.lfdnn.settings import FitConfig, load_fit_config
from tests.helpers import CONFIGS


class ToyData:
    """Views of 4 channels on a 6 x 6 lens grid; the target puts a bright voxel where the views
    are brightest. Items depend only on (index, epoch), like the real dataset's augmentation."""

    def __init__(self, n, seed=0):
        self.n, self.seed, self.epoch = n, seed, 0

    def set_epoch(self, e):
        self.epoch = e

    def provenance(self):
        return Provenance(
            load_config(CONFIGS / "tiny.toml"),
            DecoderSettings("all", "object", "bilinear"),
            TargetSettings("trilinear"),
            SplitInfo("toy", self.seed, (0.7, 0.15, 0.15)),
            "toy",
        )

    def __len__(self):
        return self.n

    def __getitem__(self, index):
        epoch, i = index if isinstance(index, tuple) else (self.epoch, index)
        rng = np.random.default_rng([self.seed, i])
        views = np.zeros((4, 6, 6), np.float32)
        target = np.zeros((3, 6, 6), np.float32)
        r, c, k = rng.integers(0, 6), rng.integers(0, 6), rng.integers(0, 3)
        views[:, r, c] = 1.0
        target[k, r, c] = 1.0
        noise = np.random.default_rng([self.seed, i, epoch]).normal(0, 0.01, views.shape)
        return {
            "views": torch.from_numpy(views + noise.astype(np.float32)),
            "target": torch.from_numpy(target),
            "concentration_ppm": 0.1 + 0.1 * (i % 10),
        }


CFG = FitConfig(preset="tiny", epochs=3, batch_size=4, lr=1e-3, seed=1)


def test_fit_writes_checkpoints_log_and_curve(tmp_path):
    res = fit(
        CFG,
        ToyData(12),
        ToyData(4, seed=9),
        tmp_path / "run",
        progress=False,
    )
    assert len(res.history) == 3 and res.history[-1]["train_loss"] < res.history[0]["train_loss"]
    for name in ("last.pt", "best.pt", "log.csv", "curve.png", "fit.json"):
        assert (tmp_path / "run" / name).exists()
    ck = load_checkpoint(tmp_path / "run" / "last.pt")  # weights_only=True inside
    rec = ck["run"]
    assert ck["epoch"] == 3 and ck["version"] == 2 and rec.fit == CFG and rec.fit.seed == 1
    assert "[mla]" in rec.camera_toml and rec.config.name == "tiny" and rec.split.seed == 0
    m = model_from_checkpoint(ck)
    assert m(torch.zeros(1, 4, 6, 6)).shape == (1, 3, 6, 6)
    lines = (tmp_path / "run" / "log.csv").read_text().splitlines()
    assert lines[0].startswith("epoch,step,lr,train_loss,val_loss,val_q") and len(lines) == 4
    with pytest.raises(FitError, match="--resume"):
        fit(CFG, ToyData(12), ToyData(4), tmp_path / "run", progress=False)


def test_resume_gives_the_same_weights_as_an_uninterrupted_run(tmp_path):
    full = fit(CFG, ToyData(12), ToyData(4, seed=9), tmp_path / "full", progress=False)
    # interrupted after epoch 1, then resumed with the same command
    fit(CFG, ToyData(12), ToyData(4, seed=9), tmp_path / "cut", progress=False, stop_after=1)
    assert load_checkpoint(tmp_path / "cut" / "last.pt")["epoch"] == 1
    fit(CFG, ToyData(12), ToyData(4, seed=9), tmp_path / "cut", resume=True, progress=False)
    a = load_checkpoint(tmp_path / "full" / "last.pt")["model"]
    b = load_checkpoint(tmp_path / "cut" / "last.pt")["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert full.history[-1]["val_loss"] == pytest.approx(
        load_checkpoint(tmp_path / "cut" / "last.pt")["history"][-1]["val_loss"], rel=0, abs=0
    )


def test_gradient_accumulation_matches_the_whole_batch(tmp_path):
    whole = fit(CFG, ToyData(8), ToyData(2), tmp_path / "w", progress=False)
    acc = FitConfig(**{**CFG.__dict__, "micro_batch": 2})
    parts = fit(acc, ToyData(8), ToyData(2), tmp_path / "a", progress=False)
    a = load_checkpoint(tmp_path / "w" / "last.pt")["model"]
    b = load_checkpoint(tmp_path / "a" / "last.pt")["model"]
    # the same gradients up to float32 summation order
    assert all(torch.allclose(a[k], b[k], atol=1e-5) for k in a)
    assert whole.history[-1]["train_loss"] == pytest.approx(
        parts.history[-1]["train_loss"], rel=1e-4
    )


def test_checkpoint_refuses_pickled_objects(tmp_path):
    class Evil:
        def __reduce__(self):
            return (print, ("pwned",))

    torch.save({"version": 1, "x": Evil()}, tmp_path / "evil.pt")
    with pytest.raises(CheckpointError, match="not a readable"):
        load_checkpoint(tmp_path / "evil.pt")


def test_fit_config_validation(tmp_path):
    good = tmp_path / "fit.toml"
    good.write_text('[model]\npreset = "tiny"\n[train]\nepochs = 2\nlr = 1\n')
    cfg = load_fit_config(good, {"epochs": 5})
    assert cfg.epochs == 5 and cfg.lr == 1.0 and cfg.preset == "tiny"
    for text, words in (
        ("[train]\nepoch = 2\n", "train.epoch: unknown key"),
        ("[train]\nepochs = 0\n", "train.epochs"),
        ("[train]\nlr = -1.0\n", "train.lr"),
        ('[model]\npreset = "huge"\n', "model.preset"),
        ("[optim]\nx = 1\n", "unknown table"),
        ('[train]\nepochs = "2"\n', "train.epochs: must be an integer"),
        ("[train]\nlr = 0.0\n", r"bad.toml: train.lr: must be > 0 \(got 0.0\)"),
        ('[train]\namp = "fp8"\n', "train.amp: must be one of"),
    ):
        bad = tmp_path / "bad.toml"
        bad.write_text(text)
        with pytest.raises(ConfigError, match=words):
            load_fit_config(bad)


def test_run_record_round_trips_and_is_strict(tmp_path):
    fit(CFG, ToyData(8), ToyData(2), tmp_path / "r", progress=False)
    path = tmp_path / "r" / "last.pt"
    rec = load_checkpoint(path)["run"]
    assert RunRecord.from_dict(rec.to_dict(), "x") == rec
    raw = torch.load(path, weights_only=True)
    for change, words in (
        (lambda r: r["decoder"].pop("orientation"), "run.decoder.orientation: missing"),
        (lambda r: r.update(extra=1), "run.extra: unknown key"),
        (lambda r: r["target"].update(spread="gauss"), "run.target.spread: must be one of"),
        (lambda r: r.pop("split"), "run.split: missing"),
    ):
        bad = {**raw, "run": __import__("copy").deepcopy(raw["run"])}
        change(bad["run"])
        torch.save(bad, tmp_path / "bad.pt")
        with pytest.raises(ConfigError, match=f"bad.pt: {words}"):
            load_checkpoint(tmp_path / "bad.pt")


def test_version_1_checkpoints_are_upgraded_by_the_documented_mapping_or_refused(tmp_path):
    fit(CFG, ToyData(8), ToyData(2), tmp_path / "r", progress=False)
    v2 = torch.load(tmp_path / "r" / "last.pt", weights_only=True)
    run = v2.pop("run")
    v1 = {**v2, "version": 1, "model_config": run["model"], "fit_config": run["fit"],
          "camera_toml": run["camera_toml"], "data": {"data": "d", "decoder": run["decoder"]}}  # fmt: skip
    torch.save(v1, tmp_path / "v1.pt")
    ck = load_checkpoint(tmp_path / "v1.pt")
    rec = ck["run"]
    assert ck["version"] == 2 and rec.decoder == DecoderSettings("all", "object", "bilinear")
    assert rec.target.spread == "trilinear" and rec.split.seed == 0 and rec.fit == CFG
    assert rec.model.config() == run["model"] and rec.data == "d"
    del v1["data"]["decoder"]
    torch.save(v1, tmp_path / "v1.pt")
    with pytest.raises(CheckpointError, match="version 1 without a decoder record"):
        load_checkpoint(tmp_path / "v1.pt")
    torch.save({**v1, "version": 7}, tmp_path / "v7.pt")
    with pytest.raises(CheckpointError, match="version 7"):
        load_checkpoint(tmp_path / "v7.pt")


def test_fit_needs_a_dataset_with_a_run_record(tmp_path):
    class NoRecord(ToyData):
        provenance = None

    with pytest.raises(FitError, match="run record"):
        fit(CFG, NoRecord(4), ToyData(2), tmp_path / "n", progress=False)


def test_a_warm_start_begins_from_the_given_weights_and_refuses_another_shape(tmp_path):
    """train.init: epoch 1 of a run started from run A's weights with lr ~ 0 ends where A ended;
    a network of another shape is refused naming train.init."""
    fit(CFG, ToyData(12), ToyData(4, seed=9), tmp_path / "a", progress=False)
    a = load_checkpoint(tmp_path / "a" / "best.pt")["model"]
    still = FitConfig(**{**CFG.__dict__, "epochs": 1, "lr": 1e-12, "lr_min": 0.0,
                         "init": str(tmp_path / "a")})  # fmt: skip
    fit(still, ToyData(12), ToyData(4, seed=9), tmp_path / "b", progress=False)
    b = load_checkpoint(tmp_path / "b" / "last.pt")
    assert b["run"].fit.init == str(tmp_path / "a")  # the record says where it started
    assert all(torch.allclose(a[k].float(), b["model"][k].float(), atol=1e-6) for k in a)
    cold = FitConfig(**{**still.__dict__, "init": ""})
    fit(cold, ToyData(12), ToyData(4, seed=9), tmp_path / "c", progress=False)
    c = load_checkpoint(tmp_path / "c" / "last.pt")["model"]
    assert not all(torch.allclose(a[k].float(), c[k].float(), atol=1e-6) for k in a)
    other = FitConfig(**{**still.__dict__, "preset": "small"})
    with pytest.raises(FitError, match="train.init .*differs"):
        fit(other, ToyData(12), ToyData(4, seed=9), tmp_path / "d", progress=False)
    with pytest.raises(FitError, match="train.init: .*no such"):
        fit(FitConfig(**{**still.__dict__, "init": str(tmp_path / "none.pt")}), ToyData(12),
            ToyData(4, seed=9), tmp_path / "e", progress=False)  # fmt: skip
    assert not (tmp_path / "d").exists() and not (tmp_path / "e").exists()


DDP_SCRIPT = """
import sys, torch
from tests.lftrain.test_fit import CFG, ToyData
from lftrain.lfdnn.fit import FitError, fit

class PoisonOnRank1(ToyData):
    def __getitem__(self, index):
        item = super().__getitem__(index)
        if torch.distributed.get_rank() == 1:  # this rank's first batch holds a NaN
            item["views"][0, 0, 0] = float("nan")
        return item

try:
    fit(CFG, PoisonOnRank1(16), ToyData(4), sys.argv[1], progress=False, space_check=False)
except FitError as e:
    print("FitError:", e, file=sys.stderr)
    sys.exit(2)
"""


def test_a_nan_loss_on_one_ddp_rank_stops_every_rank(tmp_path):
    """Two gloo ranks; only rank 1 meets a NaN loss. Both stop at the same step with a
    FitError naming that rank, instead of rank 0 waiting in the gradient all-reduce until the
    process group's timeout (30 minutes for gloo)."""
    import os
    import socket
    import subprocess
    import sys

    from tests.helpers import ROOT

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    procs = []
    for rank in (0, 1):
        env = {**os.environ, "WORLD_SIZE": "2", "RANK": str(rank), "LOCAL_RANK": str(rank),
               "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port), "OMP_NUM_THREADS": "1"}
        procs.append(subprocess.Popen(
            [sys.executable, "-c", DDP_SCRIPT, str(tmp_path / "run")], cwd=ROOT, env=env,
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        ))
    try:
        errs = [p.communicate(timeout=120)[1] for p in procs]
    finally:
        for p in procs:
            p.kill()
    assert [p.returncode for p in procs] == [2, 2], errs
    for err in errs:
        assert "epoch 1, step 1: the training loss on rank 1 of 2 " in err, err
    assert "is nan" in errs[1] and "is not finite" in errs[0]
    assert not (tmp_path / "run" / "last.pt").exists()
