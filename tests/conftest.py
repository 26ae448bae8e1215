"""Shared fixtures: the three configs and their cameras."""

import os

import pytest

from lfsim.camera.load import load_config
from lfsim.camera.optics import Camera

from .helpers import CONFIGS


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


@pytest.fixture(scope="session")
def tiny_shards(tmp_path_factory):
    """24 tiny samples from ``lfsim render`` (Mitsuba, 1024 rays), in two shards."""
    from lfsim.cli import main as lfsim_main

    out = tmp_path_factory.mktemp("data") / "tiny"
    rc = lfsim_main(["render", "--config", str(CONFIGS / "tiny.toml"), "--count", "24",
                     "--samples-per-shard", "12", "--rays", "1024", "--out", str(out), "--quiet"])
    assert rc == 0
    return out


def pytest_addoption(parser):
    parser.addoption(
        "--regenerate-golden",
        action="store_true",
        default=False,
        help="re-render tests/data/golden/ and rewrite its expected.json (tests/test_golden.py); "
        "LFSIM_REGENERATE_GOLDEN=1 does the same",
    )


@pytest.fixture(scope="session")
def regenerate_golden(request):
    """Whether this run rewrites the golden data (``--regenerate-golden`` or
    ``LFSIM_REGENERATE_GOLDEN=1``); without it no test writes into tests/data."""
    flag = request.config.getoption("--regenerate-golden")
    return bool(flag) or os.environ.get("LFSIM_REGENERATE_GOLDEN", "") not in ("", "0")
