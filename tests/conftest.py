"""Shared fixtures: the three configs and their cameras."""

from pathlib import Path

import pytest

from lfsim.config import load_config
from lfsim.optics import Camera

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"


@pytest.fixture(scope="session")
def paper_cfg():
    return load_config(CONFIGS / "paper.toml")


@pytest.fixture(scope="session")
def paper_cam(paper_cfg):
    return Camera.from_config(paper_cfg)


@pytest.fixture(scope="session")
def tiny_cfg():
    return load_config(CONFIGS / "tiny.toml")


@pytest.fixture(scope="session")
def tiny_cam(tiny_cfg):
    return Camera.from_config(tiny_cfg)
