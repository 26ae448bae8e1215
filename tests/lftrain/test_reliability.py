"""lftrain under hostile but fair use (issue 16): damaged checkpoints and shards, calibrations
that do not fit, inputs that are not what they claim, resumes with other settings, matrices that
cannot fit in memory, a full or read-only disk. Every case exits with the policy's status
(2 refused, 1 the environment failed; lfsim.common.errors), names the file, prints no traceback and
leaves nothing half-written (docs/reliability.md)."""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import hashlib
import json
import math
import os
import re
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

from lfsim.cli import main as lfsim_main
from lfsim.common.settings import ConfigError
from lfsim.data import shards as lfsim_shards
from lfsim.data.shards import Sample, open_shard, write_shard
from lftrain.cli import main
from lftrain.lfdnn.checkpoint import CheckpointError, load_checkpoint
from lftrain.lfdnn.fit import FitError, cosine_lr, fit
from lftrain.lfdnn.settings import FitConfig
from tests.helpers import CONFIGS, ROOT
from tests.lftrain.test_fit import ToyData

FIT_TINY = str(ROOT / "configs" / "fit-tiny.toml")


def run(argv):
    try:
        return main([str(a) for a in argv])
    except SystemExit as exc:  # argparse
        return exc.code


def sha(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def listing(folder: Path) -> list[str]:
    return sorted(p.name for p in Path(folder).iterdir()) if Path(folder).exists() else []


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """12 tiny analytic samples in two shards (ids 0-11)."""
    out = tmp_path_factory.mktemp("rel") / "data"
    rc = lfsim_main(["render", "--config", str(CONFIGS / "tiny.toml"), "--count", "12",
                     "--samples-per-shard", "6", "--renderer", "analytic", "--out", str(out),
                     "--quiet"])  # fmt: skip
    assert rc == 0
    return out


@pytest.fixture(scope="module")
def trained(data, tmp_path_factory):
    """A one-epoch tiny run on ``data``."""
    out = tmp_path_factory.mktemp("rel") / "run"
    assert run(["fit", "--config", FIT_TINY, "--data", data, "--out", out, "--epochs", 1,
                "--quiet"]) == 0  # fmt: skip
    return out


def shard_with_nan(src: Path, dst: Path, sample_id: int) -> Path:
    """A copy of shard ``src`` whose sample ``sample_id`` has a NaN pixel in ``raw``, written by
    a writer that does not check (as a buggy or foreign one would): checksums valid."""
    with open_shard(src) as r:
        samples = [r.read(i) for i in r.ids()]
        cfg = r.config_toml
    out = []
    for s in samples:
        if s.id == sample_id:
            raw = s.raw.copy()
            raw[100, 100] = np.nan
            s = Sample(**{**s.__dict__, "raw": raw})
        out.append(s)
    check = lfsim_shards._check_values
    lfsim_shards._check_values = lambda sample: None
    try:
        write_shard(dst, out, config_toml=cfg)
    finally:
        lfsim_shards._check_values = check
    return dst


# --------------------------------------------------------------------------------------------
# checkpoints: damage and NaN weights


def test_a_flipped_bit_in_a_weight_is_refused_naming_the_file(trained, tmp_path, capsys):
    src = trained / "last.pt"
    with zipfile.ZipFile(src) as z:
        info = next(i for i in z.infolist() if "/data/" in i.filename and i.file_size > 1000)
    raw = bytearray(src.read_bytes())
    # the member's bytes start after its local header (30 bytes, the name, the extra field)
    name_len, extra_len = (int.from_bytes(raw[info.header_offset + k : info.header_offset + k + 2], "little")
                           for k in (26, 28))  # fmt: skip
    raw[info.header_offset + 30 + name_len + extra_len + 500] ^= 0x10
    bad = tmp_path / "flipped.pt"
    bad.write_bytes(bytes(raw))
    torch.load(bad, weights_only=True)  # what the issue found: torch.load takes it silently
    with pytest.raises(CheckpointError, match=r"flipped.pt: damaged: .* CRC-32"):
        load_checkpoint(bad)
    assert run(["reconstruct", "--run", bad, "--input", trained.parent / "data" / "shard-00000.h5",
                "--sample", 2, "--out", tmp_path / "v.h5"]) == 2  # fmt: skip
    err = capsys.readouterr().err
    assert "flipped.pt: damaged" in err and "Traceback" not in err
    assert not (tmp_path / "v.h5").exists()


def test_a_truncated_or_foreign_checkpoint_is_refused(trained, tmp_path):
    half = tmp_path / "half.pt"
    half.write_bytes((trained / "last.pt").read_bytes()[:100_000])
    with pytest.raises(CheckpointError, match="half.pt: not a readable lftrain checkpoint"):
        load_checkpoint(half)
    foreign = tmp_path / "foreign.pt"
    with zipfile.ZipFile(foreign, "w") as z:
        z.writestr("readme.txt", "not a checkpoint")
    with pytest.raises(CheckpointError, match="foreign.pt: not a readable lftrain checkpoint"):
        load_checkpoint(foreign)


def test_non_finite_weights_are_refused(trained, data, tmp_path, capsys):
    ck = torch.load(trained / "last.pt", weights_only=True)
    name = next(k for k, v in ck["model"].items() if v.is_floating_point() and v.numel() > 4)
    ck["model"][name].view(-1)[3] = float("nan")
    bad = tmp_path / "nan.pt"
    torch.save(ck, bad)  # valid CRCs: the archive is intact, its numbers are not
    with pytest.raises(CheckpointError, match=rf"nan.pt: model.{name}: 1 of \d+ values are NaN"):
        load_checkpoint(bad)
    assert run(["reconstruct", "--run", bad, "--input", data / "shard-00000.h5", "--sample", 2,
                "--out", tmp_path / "v.h5"]) == 2  # fmt: skip
    assert "NaN or infinite" in capsys.readouterr().err
    assert not (tmp_path / "v.h5").exists()


def test_a_bad_camera_in_a_checkpoint_blames_the_checkpoint(trained, data, tmp_path, capsys):
    ck = torch.load(trained / "last.pt", weights_only=True)
    ck["run"]["camera_toml"] = ck["run"]["camera_toml"].replace("pitch_um = 100.0", "pitch_um = -1.0")
    bad = tmp_path / "camera.pt"
    torch.save(ck, bad)
    shard = data / "shard-00000.h5"
    assert run(["reconstruct", "--run", bad, "--input", shard, "--sample", 2,
                "--out", tmp_path / "v.h5"]) == 2  # fmt: skip
    err = capsys.readouterr().err
    assert "camera.pt: run.camera_toml: mla.pitch_um: must be > 0" in err
    assert str(shard) not in err


# --------------------------------------------------------------------------------------------
# inputs: NaN samples, calibrations off the sensor, images that are not white, own input


def test_a_nan_sample_is_refused_by_decode_reconstruct_and_mart(data, trained, tmp_path, capsys):
    from lfsim.camera.load import load_config
    from lftrain.data.dataset import ShardDataset
    from lftrain.lfdnn.reconstruct import reconstruct
    from lftrain.methods.mart import MartOperator
    from lftrain.methods.weights import build_weights

    bad = shard_with_nan(data / "shard-00000.h5", tmp_path / "shard-00000.h5", 2)
    for cmd in (["decode", "--input", bad, "--sample", 2, "--out", tmp_path / "views.h5"],
                ["reconstruct", "--run", trained, "--input", bad, "--sample", 2,
                 "--out", tmp_path / "vol.h5"]):  # fmt: skip
        assert run(cmd) == 2
        err = capsys.readouterr().err
        assert f"{bad}: sample 2: raw: 1 of 40401 pixels are NaN" in err, err
    assert listing(tmp_path) == ["shard-00000.h5"]
    # the library refuses it too (Python callers)
    raw = np.full((201, 201), 0.5, np.float32)
    raw[100, 100] = np.inf
    with pytest.raises(ValueError, match="1 of 40401 pixels are NaN or infinite"):
        reconstruct(load_checkpoint(trained / "last.pt"), raw)
    op = MartOperator(build_weights(load_config(CONFIGS / "tiny.toml")))
    with pytest.raises(ValueError, match=r"1 of 40401 pixels are NaN or infinite \(the first at row 100, col 100\): MART"):
        op.reconstruct(raw)
    decoder = ShardDataset(data).decoder()
    with pytest.raises(ValueError, match="pixels the decoder reads are NaN or infinite"):
        decoder(raw)


def test_fit_refuses_a_nan_sample_or_skips_it(data, tmp_path, capsys):
    folder = tmp_path / "data"
    folder.mkdir()
    from lftrain.data.dataset import split_of

    train_id = next(i for i in range(6) if split_of([i])[0] == "train")
    shard_with_nan(data / "shard-00000.h5", folder / "shard-00000.h5", train_id)
    shutil.copy(data / "shard-00001.h5", folder)
    base = ["fit", "--config", FIT_TINY, "--data", folder, "--epochs", 1, "--quiet"]
    assert run([*base, "--out", tmp_path / "r1"]) == 2
    err = capsys.readouterr().err
    assert "shard-00000.h5" in err and str(train_id) in err and "NaN" in err
    assert not (tmp_path / "r1").exists()  # nothing written
    assert run([*base, "--out", tmp_path / "r2", "--on-corrupt", "skip"]) == 0
    assert {"last.pt", "best.pt", "split.json", "fit.json"} <= set(listing(tmp_path / "r2"))


def test_a_calibration_off_the_sensor_is_refused(data, tmp_path, capsys):
    from lftrain.data.calibrate import CalibrationError, load_calibration

    white = tmp_path / "white.h5"
    assert lfsim_main(["white", "--config", str(CONFIGS / "tiny.toml"), "--out", str(white)]) == 0
    cal = tmp_path / "cal.json"
    assert run(["calibrate", "--input", white, "--config", CONFIGS / "tiny.toml", "--out", cal]) == 0
    d = json.loads(cal.read_text())
    d["centre_px"] = [5000.0, 100.0]
    off = tmp_path / "off.json"
    off.write_text(json.dumps(d))
    with pytest.raises(CalibrationError, match=r"off.json: centre_px: .* lie on the sensor of 201 x 201 px"):
        load_calibration(off)
    assert run(["decode", "--input", data / "shard-00000.h5", "--sample", 1, "--calibration",
                off, "--out", tmp_path / "v.h5"]) == 2  # fmt: skip
    assert "lie on the sensor" in capsys.readouterr().err and not (tmp_path / "v.h5").exists()
    binary = tmp_path / "binary.json"
    binary.write_bytes(b"\xff\xfe{}")
    with pytest.raises(CalibrationError, match="binary.json: <file>: not UTF-8"):
        load_calibration(binary)


def test_calibrate_refuses_a_particle_image(data, tmp_path, capsys):
    out = tmp_path / "cal.json"
    assert run(["calibrate", "--input", data / "shard-00000.h5", "--sample", 4, "--config",
                CONFIGS / "tiny.toml", "--out", out]) == 2  # fmt: skip
    err = capsys.readouterr().err
    assert "not a white image" in err and "% of the pixels are lit" in err
    assert "lights about 78 %" in err and not out.exists()


def test_outputs_that_are_their_own_input_or_a_folder_are_refused(data, trained, tmp_path, capsys):
    shard = tmp_path / "shard.h5"
    shutil.copy(data / "shard-00000.h5", shard)
    before = sha(shard)
    assert run(["decode", "--input", shard, "--sample", 2, "--out", shard]) == 2
    assert "own input" in capsys.readouterr().err and sha(shard) == before
    assert run(["reconstruct", "--run", trained, "--input", shard, "--sample", 2, "--out", tmp_path]) == 2
    assert "is a folder" in capsys.readouterr().err
    assert run(["reconstruct", "--run", trained, "--input", shard, "--sample", 2,
                "--out", tmp_path / "v.h5", "--vti", shard]) == 2  # fmt: skip
    assert "own input" in capsys.readouterr().err and sha(shard) == before
    assert listing(tmp_path) == ["shard.h5"]
    assert run(["decode", "--input", shard, "--sample", 2, "--out", tmp_path / "v.h5",
                "--png", tmp_path / "v.h5"]) == 2  # fmt: skip
    assert "the same file as another output" in capsys.readouterr().err
    assert run(["reconstruct", "--run", trained, "--input", shard, "--sample", 2,
                "--out", tmp_path / "v.h5", "--vti", tmp_path / "v.h5"]) == 2  # fmt: skip
    assert "the same file as another output" in capsys.readouterr().err
    assert listing(tmp_path) == ["shard.h5"]
    assert run(["export", "--run", trained, "--out", trained]) == 2
    assert "the run folder itself" in capsys.readouterr().err
    assert run(["split", "--data", shard, "--out", shard]) == 2
    assert "own input" in capsys.readouterr().err and sha(shard) == before


# --------------------------------------------------------------------------------------------
# fit: settings, resume, no validation


@pytest.mark.parametrize(
    "field, value, match",
    [
        ("alpha", float("nan"), "train.alpha: must be finite"),
        ("lr", 1e30, r"train.lr: must lie in \(0, 1\]"),
        ("lr_min", float("nan"), "train.lr_min: must be finite"),
        ("lr_min", 1.0, r"train.lr_min: must lie in \[0, 0.001\]"),
        ("micro_batch", -3, "train.micro_batch: must be >= 0"),
        ("seed", -1, r"train.seed: must be in \[0, 4294967296\)"),
        ("width", -4, r"model.width: must be in \[0, 4097\)"),
        ("epochs", 0, "train.epochs: must be >= 1"),
        ("lr", "0.1", "train.lr: must be a number"),
    ],
)
def test_fit_settings_validate_themselves_from_python(field, value, match):
    with pytest.raises(ConfigError, match=match):
        FitConfig(**{"lr": 1e-3, field: value})


@pytest.mark.parametrize(
    "line, match",
    [
        ("alpha = nan", "train.alpha: must be finite"),
        ("lr = 1e30", r"train.lr: must lie in \(0, 1\]"),
        ("lr_min = nan", "train.lr_min: must be finite"),
        ("micro_batch = -3", "train.micro_batch: must be >= 0"),
        ("seed = -1", "train.seed: must be in"),
    ],
)
def test_fit_config_nonsense_is_refused_naming_file_and_field(data, tmp_path, capsys, line, match):
    key = line.split()[0]
    text = "\n".join(
        line if ln.split("=")[0].strip() == key else ln
        for ln in Path(FIT_TINY).read_text().splitlines()
    )
    cfg = tmp_path / "fit.toml"
    cfg.write_text(text)
    assert run(["fit", "--config", cfg, "--data", data, "--out", tmp_path / "r", "--quiet"]) == 2
    assert f"{cfg}: " in (err := capsys.readouterr().err) and err.count("\n") == 1
    assert re.search(match, err), err
    assert not (tmp_path / "r").exists()


def test_fit_bad_flags_blame_the_flag_and_write_nothing(data, tmp_path, capsys):
    base = ["fit", "--config", FIT_TINY, "--data", data, "--out", tmp_path / "r", "--quiet"]
    for extra, words in ((["--workers", -1], "--workers must be >= 0"),
                         (["--device", "bogus"], "--device bogus: not a torch device"),
                         (["--epochs", 0], "--epochs must be >= 1")):  # fmt: skip
        assert run([*base, *extra]) == 2
        err = capsys.readouterr().err
        assert words in err and "Traceback" not in err and "fit-tiny.toml" not in err
    before = listing(data)
    assert run(["fit", "--config", "fit-tiny", "--data", data, "--out", data, "--quiet"]) == 2
    assert "is the --data folder" in capsys.readouterr().err and listing(data) == before
    binary = tmp_path / "binary.toml"
    binary.write_bytes(b"[train]\nepochs = 1 # \xff\xfe\n")
    assert run(["fit", "--config", binary, "--data", data, "--out", tmp_path / "r"]) == 2
    assert "binary.toml: <file>: " in capsys.readouterr().err
    assert listing(tmp_path) == ["binary.toml"]


def test_resume_with_more_epochs_replans_the_schedule_and_matches_an_uninterrupted_run(tmp_path):
    """--epochs 1 then --resume --epochs 2 trained epoch 2 at lr 0 (the 1-epoch cosine was
    restored). Now epoch 2 runs at the cosine over 2 epochs (lr/2) and, since epoch 1's lr is
    lr for any total, the weights equal an uninterrupted 2-epoch run's exactly (CPU)."""
    cfg = FitConfig(preset="tiny", epochs=1, batch_size=4, lr=1e-3, seed=1)
    fit(cfg, ToyData(8), ToyData(4, seed=9), tmp_path / "a", progress=False)
    two = dataclasses.replace(cfg, epochs=2)
    fit(two, ToyData(8), ToyData(4, seed=9), tmp_path / "a", resume=True, progress=False)
    fit(two, ToyData(8), ToyData(4, seed=9), tmp_path / "b", progress=False)
    a, b = load_checkpoint(tmp_path / "a" / "last.pt"), load_checkpoint(tmp_path / "b" / "last.pt")
    assert [h["lr"] for h in a["history"]] == pytest.approx([1e-3, 5e-4])
    assert cosine_lr(two, 1) == pytest.approx(5e-4) and cosine_lr(cfg, 1) == 0.0
    assert a["schedule"] == [{"from_epoch": 0, "epochs": 1}, {"from_epoch": 1, "epochs": 2}]
    assert a["run"].fit.epochs == 2 and a["epoch"] == 2
    for k in a["model"]:
        torch.testing.assert_close(a["model"][k], b["model"][k], rtol=0, atol=0)


def test_resume_with_other_settings_is_refused_naming_them(data, tmp_path, capsys):
    out = tmp_path / "r"
    base = ["fit", "--data", data, "--out", out, "--quiet"]
    assert run([*base, "--config", FIT_TINY, "--epochs", 1]) == 0
    before = {n: sha(out / n) for n in ("last.pt", "best.pt", "fit.json", "log.csv")}
    other = tmp_path / "other.toml"
    other.write_text(Path(FIT_TINY).read_text().replace("lr = 1e-3", "lr = 2e-3")
                     .replace("batch_size = 8 ", "batch_size = 4 "))  # fmt: skip
    assert run([*base, "--config", other, "--epochs", 2, "--resume"]) == 2
    err = capsys.readouterr().err
    assert "batch_size: 8 -> 4" in err and "lr: 0.001 -> 0.002" in err and "--resume" in err
    assert {n: sha(out / n) for n in before} == before
    # workers and micro_batch change how, not what: applied and recorded
    micro = tmp_path / "micro.toml"
    micro.write_text(Path(FIT_TINY).read_text().replace("micro_batch = 0", "micro_batch = 4"))
    assert run([*base, "--config", micro, "--epochs", 2, "--resume"]) == 0
    ck = load_checkpoint(out / "last.pt")
    assert ck["run"].fit.micro_batch == 4 and ck["run"].fit.epochs == 2 and ck["epoch"] == 2
    assert ck["history"][1]["lr"] == pytest.approx(5e-4)


def test_two_fits_into_one_folder_are_refused(trained, data, tmp_path, capsys):
    from lfsim.common.io import hold_lock
    from lftrain.lfdnn.fit import FIT_LOCK

    out = tmp_path / "r"
    out.mkdir()
    with hold_lock(out / FIT_LOCK):  # a fit training there (the lock is all the other sees)
        assert run(["fit", "--config", FIT_TINY, "--data", data, "--out", out, "--epochs", 1,
                    "--quiet"]) == 2  # fmt: skip
        err = capsys.readouterr().err
        assert "another lftrain fit is training into it: held by pid" in err
        assert listing(out) == [FIT_LOCK]


def test_no_validation_samples_gives_best_as_the_last_epoch(tmp_path):
    cfg = FitConfig(preset="tiny", epochs=2, batch_size=4, lr=1e-3)
    fit(cfg, ToyData(8), ToyData(0), tmp_path, progress=False)
    best, last = load_checkpoint(tmp_path / "best.pt"), load_checkpoint(tmp_path / "last.pt")
    assert best["epoch"] == last["epoch"] == 2 and math.isinf(best["best_val"])


class _NaNData(ToyData):
    def __getitem__(self, index):
        item = super().__getitem__(index)
        item["views"][0, 0, 0] = float("nan")
        return item


class _SkipLater(ToyData):
    """Every sample skipped after the first epoch (as on_corrupt="skip" would)."""

    def __getitem__(self, index):
        epoch = index[0] if isinstance(index, tuple) else self.epoch
        return None if epoch >= 1 else super().__getitem__(index)


def test_a_diverging_or_empty_epoch_stops_the_fit_without_a_checkpoint(tmp_path):
    cfg = FitConfig(preset="tiny", epochs=2, batch_size=4, lr=1e-3)
    with pytest.raises(FitError, match=r"epoch 1, step 1: the training loss is nan"):
        fit(cfg, _NaNData(8), ToyData(4), tmp_path / "nan", progress=False)
    assert not (tmp_path / "nan").exists()
    with pytest.raises(FitError, match="epoch 2: no optimiser step"):
        fit(cfg, _SkipLater(8), ToyData(4), tmp_path / "skip", progress=False)
    assert load_checkpoint(tmp_path / "skip" / "last.pt")["epoch"] == 1  # epoch 1 kept whole


# --------------------------------------------------------------------------------------------
# memory


def test_evaluate_refuses_a_weight_matrix_that_cannot_fit(trained, data, tmp_path, capsys):
    assert run(["evaluate", "--run", trained, "--data", data, "--out", tmp_path / "rep",
                "--supersample", 1000]) == 2  # fmt: skip
    err = capsys.readouterr().err
    assert "supersample 1000" in err and "GB of memory" in err and "GB is available" in err
    assert "--no-memory-check" in err and listing(tmp_path) == []


def test_a_weight_matrix_that_cannot_fit_the_gpu_is_refused_up_front(
    trained, data, tmp_path, monkeypatch, capsys
):
    """evaluate --device cuda: MART's operator must fit the device's free memory too (checked
    by the estimate, before W is built; and by MartOperator for Python callers). This machine
    may have no GPU: CUDA is stood in for, and the refusal comes before anything touches it."""
    import torch

    import lftrain.methods.mart as mart
    from lfsim.camera.load import load_config
    from lftrain.methods.weights import MemoryError_, build_weights

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    monkeypatch.setattr(mart, "device_free_bytes", lambda d: 10**6 if "cuda" in str(d) else None)
    assert run(["evaluate", "--run", trained, "--data", data, "--out", tmp_path / "rep",
                "--device", "cuda", *EVAL_QUICK[:-2], "--methods", "mart"]) == 2  # fmt: skip
    err = capsys.readouterr().err
    assert "MART's operator of the weight matrix (point basis, supersample 1" in err, err
    assert "GB on cuda, and 0.001 GB of it is free: refused before building" in err
    assert "--no-memory-check" in err and "building ..." not in err and listing(tmp_path) == []
    w = build_weights(load_config(CONFIGS / "tiny.toml"))
    with pytest.raises(MemoryError_, match=r"MART's operator \(747,752 non-zeros\) needs about"):
        mart.MartOperator(w, "cuda")


def test_evaluate_refuses_a_damaged_weight_file_and_nonsense_settings(trained, data, tmp_path, capsys):
    from lfsim.camera.load import load_config
    from lftrain.evaluate import EvalSettings
    from lftrain.methods.weights import build_weights

    w = build_weights(load_config(CONFIGS / "tiny.toml"))
    w.data[5] = np.nan
    bad = tmp_path / "w.npz"
    w.save(bad)
    assert run(["evaluate", "--run", trained, "--data", data, "--out", tmp_path / "rep",
                "--weights", bad]) == 2  # fmt: skip
    assert f"{bad}: data: the weights must be finite" in capsys.readouterr().err
    assert listing(tmp_path) == ["w.npz"]
    with pytest.raises(ConfigError, match="noise_c: must be a finite concentration"):
        EvalSettings(noise_c=float("nan"))


@pytest.mark.parametrize(
    "flag, value, words",
    [("--noise", "abc", "--noise abc: not a comma-separated list"),
     ("--radii", "nan", "--radii: every matching radius must be > 0"),
     ("--relax", "nan", r"--relax: must lie in \(0, 2\]"),
     ("--pr-dilate", "-1", "--pr-dilate: must be an integer >= 0"),
     ("--noise-c", "nan", "--noise-c: must be a finite concentration"),
     ("--per-c", "0", "--per-c: must be >= 1")],
)  # fmt: skip
def test_evaluate_nonsense_options_are_refused_naming_the_option(trained, data, tmp_path, capsys,
                                                                 flag, value, words):
    assert run(["evaluate", "--run", trained, "--data", data, "--out", tmp_path / "rep",
                f"{flag}={value}"]) == 2  # fmt: skip
    assert re.search(words, capsys.readouterr().err) and listing(tmp_path) == []


def test_the_weight_estimate_matches_the_built_matrix_and_refuses_over_the_memory():
    from lfsim.camera.load import load_config
    from lftrain.methods.weights import MemoryError_, build_weights, check_memory, estimate_weights

    cfg = load_config(CONFIGS / "tiny.toml")
    est, w = estimate_weights(cfg, supersample=2), build_weights(cfg, supersample=2)
    assert est.voxels == w.n_voxels and est.nnz == pytest.approx(w.nnz, rel=0.02)
    assert est.bytes >= w.nbytes
    check_memory(est.bytes, "W", available=est.bytes)
    with pytest.raises(MemoryError_, match=r"W needs about 0.\d+ GB of memory, and 0.001 GB"):
        check_memory(est.bytes, "W", available=10**6)
    with pytest.raises(MemoryError_, match=r"supersample 100: 1,775,000,000 voxels.* GB of memory"):
        build_weights(cfg, supersample=100)  # refused before allocating anything


# --------------------------------------------------------------------------------------------
# the environment: a full disk, a read-only folder


@contextlib.contextmanager
def tmpfs(folder: Path, options: str):
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    folder.mkdir(parents=True, exist_ok=True)
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(folder)],
                       capture_output=True, text=True)  # fmt: skip
    if r.returncode:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.strip()}")
    try:
        yield folder
    finally:
        subprocess.run(["umount", "-l", str(folder)], check=False)


def fill(folder: Path) -> None:
    """Write into ``folder`` until its file system is full."""
    with open(folder / "fill", "wb") as f:
        try:
            while True:
                f.write(b"\0" * 65536)
                f.flush()
        except OSError as exc:
            assert exc.errno == errno.ENOSPC


@pytest.fixture
def full_disk(tmp_path):
    with tmpfs(tmp_path / "full", "size=3m") as d:
        fill(d)
        yield d


def test_a_full_disk_exits_1_naming_the_file_and_leaves_nothing(data, trained, full_disk, capsys):
    shard = data / "shard-00000.h5"
    cases = [
        (["reconstruct", "--run", trained, "--input", shard, "--sample", 2,
          "--out", full_disk / "vol.h5", "--vti", full_disk / "vol.vti"], "vol.vti"),
        (["reconstruct", "--run", trained, "--input", shard, "--sample", 2,
          "--out", full_disk / "vol.h5"], "vol.h5"),
        (["decode", "--input", shard, "--sample", 2, "--out", full_disk / "views.h5"], "views.h5"),
        (["split", "--data", data, "--out", full_disk / "split.json"], "split.json"),
        (["export", "--run", trained, "--out", full_disk / "model"], "model/best.pt"),
    ]  # fmt: skip
    for argv, named in cases:
        assert run(argv) == 1, argv
        err = capsys.readouterr().err
        assert f"{full_disk}/{named}" in err and "Traceback" not in err, (argv, err)
        assert listing(full_disk) == ["fill"], (argv, listing(full_disk))


def test_evaluate_on_a_full_disk_exits_1_and_leaves_no_report(data, trained, full_disk, capsys):
    """It exited 2 (the bad-input status) naming no file; a report is now whole or absent."""
    assert run(["evaluate", "--run", trained, "--data", data, "--out", full_disk / "rep",
                "--per-c", 1, "--noise=", "--no-cross-renderer", "--curve-iterations", 1,
                "--iterations", 1, "--split", "val", "--methods", "lfdnn"]) == 1  # fmt: skip
    err = capsys.readouterr().err
    assert re.search(rf"{full_disk}/rep/[a-z0-9_]+\.(json|md|png): No space left", err), err
    assert "Traceback" not in err and listing(full_disk) == ["fill"]


def test_a_fit_that_fills_the_disk_leaves_no_run_folder(data, full_disk, capsys):
    base = ["fit", "--config", FIT_TINY, "--data", data, "--out", full_disk / "run", "--epochs", 1,
            "--quiet"]  # fmt: skip
    assert run(base) == 2  # refused up front, with the figures (as lfsim render's estimate)
    err = capsys.readouterr().err
    assert f"--out {full_disk}/run: no room for the checkpoints: they need about" in err
    assert "--no-space-check" in err and listing(full_disk) == ["fill"]
    assert run([*base, "--no-space-check"]) == 1  # trains, then the disk is full
    err = capsys.readouterr().err
    assert f"{full_disk}/run/last.pt: No space left on device" in err and "Traceback" not in err
    assert listing(full_disk) == ["fill"]  # no split.json, fit.json or run folder


def test_a_failed_volume_write_leaves_no_vti(data, trained, tmp_path, monkeypatch, capsys):
    import lftrain.lfdnn.reconstruct
    from lfsim.common.errors import EnvironmentFailure

    def full(path, rec, meta):
        raise EnvironmentFailure(path, "No space left on device")

    monkeypatch.setattr(lftrain.lfdnn.reconstruct, "write_volume", full)
    assert run(["reconstruct", "--run", trained, "--input", data / "shard-00000.h5", "--sample", 2,
                "--out", tmp_path / "vol.h5", "--vti", tmp_path / "vol.vti"]) == 1  # fmt: skip
    assert "vol.h5: No space left" in capsys.readouterr().err
    assert listing(tmp_path) == []


def test_a_read_only_out_exits_1_before_training(data, tmp_path, capsys):
    with tmpfs(tmp_path / "ro", "ro,size=1m") as ro:
        assert run(["fit", "--config", FIT_TINY, "--data", data, "--out", ro / "run", "--quiet"]) == 1
        err = capsys.readouterr().err
        assert f"{ro}/run" in err and "Read-only file system" in err and "Traceback" not in err
        assert listing(ro) == []


# --------------------------------------------------------------------------------------------
# signals


@pytest.mark.parametrize("signum, status", [(2, 130), (15, 143)])
def test_a_signal_stops_fit_at_once_and_the_run_resumes(data, tmp_path, signum, status):
    """SIGINT (Ctrl-C) or SIGTERM during a fit exits 130 / 143 within seconds, without a
    traceback; the finished epochs stay whole and the run resumes."""
    import signal
    import time

    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "lftrain", "fit", "--config", FIT_TINY, "--data", str(data),
           "--out", str(out), "--epochs", "200", "--quiet"]  # fmt: skip
    # SIGINT at its default in the child even when this runs in the background (SIG_IGN)
    p = subprocess.Popen(cmd, cwd=ROOT, stderr=subprocess.PIPE, text=True,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))  # fmt: skip
    t0 = time.monotonic()
    while not (out / "last.pt").exists() and time.monotonic() - t0 < 120:
        time.sleep(0.2)
    p.send_signal(signum)
    t1 = time.monotonic()
    _, err = p.communicate(timeout=60)
    word = "interrupted" if signum == signal.SIGINT else "terminated"
    assert p.returncode == status and word in err and "Traceback" not in err, err[-2000:]
    assert time.monotonic() - t1 < 10
    done = load_checkpoint(out / "last.pt")["epoch"]
    assert 1 <= done < 200
    assert run(["fit", "--config", FIT_TINY, "--data", data, "--out", out,
                "--epochs", done + 1, "--resume", "--quiet"]) == 0  # fmt: skip
    assert load_checkpoint(out / "last.pt")["epoch"] == done + 1


@pytest.mark.parametrize("to_group, signum, status", [(True, 2, 130), (False, 15, 143)])
def test_a_signal_stops_fit_with_dataloader_workers_and_leaves_no_process(
    data, tmp_path, to_group, signum, status
):
    """fit --workers 2: Ctrl-C reaches the whole process group (the DataLoader workers too:
    they leave the KeyboardInterrupt to the main process), SIGTERM only the main process
    (which ends its workers). Either way: 130 / 143 within seconds, one line, no traceback from
    any process, no worker left running, the finished epochs whole and resumable."""
    import signal
    import time

    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "lftrain", "fit", "--config", FIT_TINY, "--data", str(data),
           "--out", str(out), "--epochs", "200", "--workers", "2", "--quiet"]  # fmt: skip
    p = subprocess.Popen(cmd, cwd=ROOT, stderr=subprocess.PIPE, text=True,
                         start_new_session=True,  # its own group, as a shell's foreground job
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))  # fmt: skip
    try:
        t0 = time.monotonic()
        while not (out / "last.pt").exists() and time.monotonic() - t0 < 120:
            time.sleep(0.2)
        time.sleep(0.5)  # into the next epoch: its workers are loading
        os.killpg(p.pid, signum) if to_group else p.send_signal(signum)
        t1 = time.monotonic()
        _, err = p.communicate(timeout=60)
        assert p.returncode == status and "Traceback" not in err, err[-3000:]
        assert time.monotonic() - t1 < 15
        t2 = time.monotonic()
        while time.monotonic() - t2 < 10:  # the workers are gone with the main process
            try:
                os.killpg(p.pid, 0)
            except ProcessLookupError:
                break
            time.sleep(0.1)
        else:
            pytest.fail("DataLoader workers still run after fit exited")
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(p.pid, signal.SIGKILL)
    done = load_checkpoint(out / "last.pt")["epoch"]
    assert run(["fit", "--config", FIT_TINY, "--data", data, "--out", out,
                "--epochs", done + 1, "--resume", "--quiet"]) == 0  # fmt: skip
    assert load_checkpoint(out / "last.pt")["epoch"] == done + 1


# --------------------------------------------------------------------------------------------
# one evaluation per report folder


EVAL_QUICK = ["--per-c", 1, "--noise=", "--no-cross-renderer", "--curve-iterations", 1,
              "--iterations", 1, "--split", "val", "--methods", "lf-dnn"]  # fmt: skip


def test_a_second_evaluate_into_one_report_folder_is_refused_naming_the_holder(
    trained, data, tmp_path, monkeypatch, capsys
):
    """While one evaluate runs (here: from inside its protocol), another into the same --out
    (and --flows into it) is refused at once, naming the holder's pid; one into another folder
    beside it runs. Nothing is left beside the report: the lock file goes with the holder."""
    import lftrain.evaluate

    rep = tmp_path / "rep"
    real = lftrain.evaluate.run_protocol
    seen = {}

    def protocol_with_a_second_evaluate(*a, **k):
        seen["same"] = run(["evaluate", "--run", trained, "--data", data, "--out", rep,
                            *EVAL_QUICK])  # fmt: skip
        seen["err"] = capsys.readouterr().err
        seen["flows"] = run(["evaluate", "--flows", data, "--run", trained, "--out", rep])
        seen["flows_err"] = capsys.readouterr().err
        monkeypatch.setattr(lftrain.evaluate, "run_protocol", real)
        seen["other"] = run(["evaluate", "--run", trained, "--data", data, "--out",
                             tmp_path / "rep2", *EVAL_QUICK])  # fmt: skip
        return real(*a, **k)

    monkeypatch.setattr(lftrain.evaluate, "run_protocol", protocol_with_a_second_evaluate)
    assert run(["evaluate", "--run", trained, "--data", data, "--out", rep, *EVAL_QUICK]) == 0
    assert seen["same"] == 2 and seen["flows"] == 2 and seen["other"] == 0, seen
    for err in (seen["err"], seen["flows_err"]):
        assert f"--out {rep}: another lftrain evaluate" in err, err
        assert f"held by pid {os.getpid()} on " in err and "Traceback" not in err, err
    assert listing(tmp_path) == ["rep", "rep2"]  # no lock file left beside them
    assert (rep / "report.json").is_file()


def test_a_lock_removed_on_release_is_not_shared_with_a_late_opener(tmp_path):
    """hold_lock(remove=True): a process that opened the lock file before its holder removed
    it, and locks that removed file after, must not hold the lock beside the next holder of
    the new file: it notices the path names another file and opens that."""
    import fcntl

    from lfsim.common.io import LockHeld, hold_lock

    lock = tmp_path / ".rep.lock"
    with hold_lock(lock, remove=True):
        stale = os.open(lock, os.O_RDWR)  # a late opener's descriptor of this file
    assert not lock.exists()
    fcntl.flock(stale, fcntl.LOCK_EX | fcntl.LOCK_NB)  # it gets the removed file's lock
    with hold_lock(lock, remove=True):  # a new file: the next holder
        with pytest.raises(LockHeld):
            with hold_lock(lock, remove=True):
                pass
    os.close(stale)
    assert not lock.exists()
