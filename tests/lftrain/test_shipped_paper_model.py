"""The paper camera's shipped model (models/paper, issue 22): it loads with its card, predicts in
the chief-ray grid, and places particles at the field's edge where they are, not under their
chief rays."""

import json

import numpy as np
import pytest

from lfsim.camera.grids import VoxelGrid
from lfsim.camera.load import load_config
from lfsim.camera.optics import Camera
from lfsim.renderers.analytic import render_image
from lfsim.renderers.render import normalise
from lftrain.data.chiefray import to_chief_ray
from lftrain.evaluate.metrics import detect
from lftrain.evaluate.positions import localize, match_sample, true_positions
from lftrain.lfdnn.checkpoint import load_run_checkpoint
from lftrain.lfdnn.reconstruct import LFDNNReconstructor
from tests.helpers import CONFIGS, ROOT

MODEL = ROOT / "models" / "paper"


@pytest.fixture(scope="module")
def model():
    return load_run_checkpoint(MODEL)


def test_the_model_folder_is_small_and_its_card_matches(model):
    card = json.loads((MODEL / "card.json").read_text())
    assert (MODEL / "best.pt").stat().st_size <= 10e6
    assert card["camera"] == "paper" and tuple(model["run"].config.sensor.pixels) == (3001, 3001)
    assert model["run"].target.frame == "chief-ray" and model["run"].fit.window == 25
    assert card["command"].startswith("python -m lftrain fit")


def test_particles_at_the_field_edge_land_where_they_are(model):
    """Sparse particles near the paper field's corners, at z = +-3 mm, where the chief ray is
    0.6-0.9 voxel from the particle: each is found within 0.45 voxel laterally of its world
    position (the card's lateral RMS is ~0.1-0.2 voxel), farther from its chief-ray position."""
    cfg = load_config(CONFIGS / "paper.toml")
    cam, grid = Camera.from_config(cfg), VoxelGrid.from_config(cfg)
    xyz = [(6.0, 5.5, 3.0), (-6.2, 5.8, -3.0), (5.6, -6.1, -2.8), (-5.9, -6.0, 2.9),
           (6.3, 0.4, 3.1), (0.2, -6.4, -3.1)]  # fmt: skip
    table = np.array([[*p, 0.01, 1.0] for p in xyz])
    raw, _ = normalise(render_image(cam, table)[0])
    vol = LFDNNReconstructor(model, device="cpu")(raw).volume
    peaks, labels, _ = detect(vol)
    found = localize(vol, peaks, "gauss3", labels)
    truth = true_positions(table, grid.size, grid.voxel)
    m = match_sample(found, truth, (2.0,))
    assert m.true_hit[2.0].all(), m.true_hit
    lateral = np.hypot(m.errors[:, 1], m.errors[:, 2])
    assert lateral.max() < 0.45, lateral
    chief = true_positions(to_chief_ray(table, cam.object_distance), grid.size, grid.voxel)
    d_chief = np.hypot(*(truth[:, 1:] - chief[:, 1:]).T)
    assert (d_chief > 0.55).all() and (lateral < d_chief).all()
