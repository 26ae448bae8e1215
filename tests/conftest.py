"""Shared fixtures: the shipped configs (paper, small, tiny, tiny-misaligned as ``mis``) and
their cameras."""

import os

import pytest

from lfsim.camera.load import load_config
from lfsim.camera.optics import Camera

from .helpers import CONFIGS, config_argv


def _camera_fixtures(config: str, prefix: str):
    """Session fixtures ``PREFIX_cfg`` (configs/CONFIG.toml) and ``PREFIX_cam`` (its camera)."""

    @pytest.fixture(scope="session", name=f"{prefix}_cfg")
    def cfg():
        return load_config(CONFIGS / f"{config}.toml")

    @pytest.fixture(scope="session", name=f"{prefix}_cam")
    def cam(request):
        return Camera.from_config(request.getfixturevalue(f"{prefix}_cfg"))

    return cfg, cam


paper_cfg, paper_cam = _camera_fixtures("paper", "paper")
small_cfg, small_cam = _camera_fixtures("small", "small")
tiny_cfg, tiny_cam = _camera_fixtures("tiny", "tiny")
mis_cfg, mis_cam = _camera_fixtures("tiny-misaligned", "mis")


@pytest.fixture(scope="session")
def tiny_shards(tmp_path_factory):
    """24 tiny samples from ``lfsim render`` (Mitsuba, 1024 rays), in two shards."""
    from lfsim.cli import main as lfsim_main

    out = tmp_path_factory.mktemp("data") / "tiny"
    argv = config_argv("render", "tiny", "--count", 24, "--samples-per-shard", 12, "--rays", 1024)
    rc = lfsim_main([*argv, "--out", str(out), "--quiet"])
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
