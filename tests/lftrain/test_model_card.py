"""Model folders (lftrain export, lftrain.lfdnn.checkpoint.check_card): weights + run record + card."""

import json

import h5py
import pytest

from lftrain.cli import main
from lftrain.lfdnn.checkpoint import CheckpointError, load_run_checkpoint
from tests.helpers import CONFIGS


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("card")
    run = tmp / "run"
    assert main(["fit", "--camera", "tiny", "--config", str(CONFIGS / "fit-tiny.toml"),
                 "--out", str(run), "--epochs", "1", "--quiet"]) == 0  # fmt: skip
    out = tmp / "models" / "tiny"
    assert main(["export", "--run", str(run), "--out", str(out),
                 "--command", "python -m lftrain fit --camera tiny"]) == 0  # fmt: skip
    return out


def test_export_writes_a_small_weights_only_checkpoint_and_its_card(model_dir):
    card = json.loads((model_dir / "card.json").read_text())
    assert card["camera"] == "tiny" and card["target"] == "trilinear"
    assert card["checkpoint"] == "best.pt" and len(card["checkpoint_sha256"]) == 64
    assert card["command"] == "python -m lftrain fit --camera tiny"
    assert card["data"]["source"] == "analytic:tiny" and card["training"]["seconds"] > 0
    assert (model_dir / "best.pt").stat().st_size < 10e6
    ck = load_run_checkpoint(model_dir)
    assert "optimizer" not in ck and ck["run"].config.name == "tiny"
    assert "Model card" in (model_dir / "README.md").read_text()


def test_reconstruct_with_a_model_folder(model_dir, tiny_shards, tmp_path):
    out = tmp_path / "v.h5"
    rc = main(["reconstruct", "--run", str(model_dir), "--input",
               str(tiny_shards / "shard-00000.h5"), "--sample", "0", "--out", str(out)])  # fmt: skip
    assert rc == 0
    with h5py.File(out) as f:
        assert f["volume"].shape == (71, 5, 5)


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda c: c.update(checkpoint_sha256="0" * 64), "checkpoint_sha256"),
        (lambda c: c.update(target="gaussian-0.75"), "target is 'gaussian-0.75' in the card"),
        (lambda c: c.update(camera="small"), "camera is 'small' in the card"),
    ],
)
def test_a_card_that_does_not_match_is_refused(model_dir, tmp_path, edit, message, capsys):
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(model_dir, bad)
    card = json.loads((bad / "card.json").read_text())
    edit(card)
    (bad / "card.json").write_text(json.dumps(card))
    with pytest.raises(CheckpointError, match="does not match"):
        load_run_checkpoint(bad)
    rc = main(["reconstruct", "--run", str(bad), "--input", "x.h5", "--out", str(tmp_path / "v.h5")])
    assert rc == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "v.h5").exists()


def test_reconstruct_refuses_shards_of_another_camera(model_dir, tmp_path, capsys):
    from lfsim.cli import main as lfsim_main

    data = tmp_path / "small"
    assert lfsim_main(["render", "--config", "small", "--count", "1", "--renderer", "analytic",
                       "--out", str(data), "--quiet"]) == 0  # fmt: skip
    rc = main(["reconstruct", "--run", str(model_dir), "--input", str(data / "shard-00000.h5"),
               "--out", str(tmp_path / "v.h5")])  # fmt: skip
    assert rc == 2
    err = capsys.readouterr().err
    assert "'small'" in err and "'tiny'" in err
