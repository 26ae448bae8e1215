"""The model that ships with the code (models/small): it loads with its card and reconstructs a
small-camera field right after set-up, without training."""

import json

import numpy as np
import pytest

from lfsim.camera.grids import VoxelGrid
from lfsim.camera.load import load_config
from lfsim.camera.optics import Camera
from lfsim.fields.particles import generate_particles
from lfsim.renderers.analytic import render_image
from lfsim.renderers.render import normalise
from lftrain.data.targets import voxelize
from lftrain.evaluate.metrics import detect, quality
from lftrain.evaluate.positions import localize, match_sample, position_errors, true_positions
from lftrain.lfdnn.checkpoint import load_run_checkpoint
from lftrain.lfdnn.reconstruct import LFDNNReconstructor
from tests.helpers import CONFIGS, ROOT

MODEL = ROOT / "models" / "small"


@pytest.fixture(scope="module")
def model():
    return load_run_checkpoint(MODEL)


def test_the_model_folder_is_small_and_its_card_matches(model):
    card = json.loads((MODEL / "card.json").read_text())
    assert (MODEL / "best.pt").stat().st_size <= 10e6  # the brief's limit per model
    assert card["camera"] == "small" and card["target"] == model["run"].target.name
    assert "optimizer" not in model  # weights and record only
    assert card["command"].startswith("python -m lftrain fit")


def test_it_reconstructs_a_fresh_field(model):
    """A 0.2 ppm field of seeds the project never trained on: the network finds its particles.
    Bounds: well below what the card reports for this concentration (docs/model.md), so the
    test checks that the shipped weights work, not their exact quality."""
    cfg = load_config(CONFIGS / "small.toml")
    cam, grid = Camera.from_config(cfg), VoxelGrid.from_config(cfg)
    net = LFDNNReconstructor(model, device="cpu")
    qs, ms = [], []
    for seed in (910001, 910002):
        table = generate_particles(cfg, 0.2, seed)
        raw, _ = normalise(render_image(cam, table)[0])
        vol = np.maximum(net(raw).volume, 0)
        truth = voxelize(table, grid, spread="gaussian", sigma_vox=0.75).volume
        qs.append(quality(vol, truth))
        peaks, labels, _ = detect(vol)
        found = localize(vol, peaks, "gauss3", labels)
        ms.append(match_sample(found, true_positions(table, grid.size, grid.voxel), (2.0, 1.0)))
    e = position_errors(ms, grid.voxel, grid.counts[2])
    assert np.mean(qs) > Q_FLOOR, qs
    assert e.recall["2"] > RECALL_FLOOR, e.recall


Q_FLOOR = 0.6
RECALL_FLOOR = 0.4
