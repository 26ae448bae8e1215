"""Mitsuba scenes built from the in-memory config (lfsim.renderers.scene), the shipped example scenes, and
the configs and scenes as package data (lfsim.common.resources)."""

import dataclasses
import os
import subprocess
import sys
import zipfile

import numpy as np
import pytest

from lfsim.camera.load import load_config
from lfsim.camera.optics import Camera
from lfsim.common.resources import config_path, scene_path, shipped_configs
from lfsim.fields.particles import generate_particles
from lfsim.renderers.analytic import render_image
from lfsim.renderers.render import render_mitsuba
from lfsim.renderers.scene import load_scene, scene_dict, scene_xml, sensor_of
from tests.helpers import CONFIGS, ROOT, chi2_score

CAMERAS = ("paper", "small", "tiny")


@pytest.mark.parametrize("name", CAMERAS)
def test_shipped_scene_is_the_config_camera(name):
    """scenes/NAME.xml, loaded by mi.load_file, describes exactly configs/NAME.toml's camera."""
    cfg = load_config(CONFIGS / f"{name}.toml")
    scene = load_scene(ROOT / "scenes" / f"{name}.xml")
    sensor = sensor_of(scene)
    assert sensor.camera == Camera.from_config(cfg)  # exact: repr() floats round-trip
    assert list(sensor.film().size()) == list(cfg.sensor.pixels)
    assert len(scene.emitters()) == 1
    # the file is what scene_xml writes (regenerate: see lfsim.renderers.scene.scene_xml)
    text = (ROOT / "scenes" / f"{name}.xml").read_text()
    assert text == scene_xml(cfg, f"configs/{name}.toml")


def test_scene_from_memory_equals_scene_from_file(tiny_cfg):
    a = sensor_of(load_scene(tiny_cfg)).camera
    b = sensor_of(load_scene(ROOT / "scenes" / "tiny.xml")).camera
    assert a == b == Camera.from_config(tiny_cfg)
    assert scene_dict(tiny_cfg)["sensor"]["pixels_x"] == 201


def test_config_changed_in_memory_changes_the_mitsuba_image(tiny_cfg, tiny_cam):
    """A config edited in memory (no file behind it) is the camera Mitsuba renders: its image
    agrees with the analytic image of the edited camera, not with the original one's."""
    cfg2 = dataclasses.replace(
        tiny_cfg,
        main_lens=dataclasses.replace(tiny_cfg.main_lens, f_number=5.0),
        source="<edited in memory>",
    )
    cam2 = Camera.from_config(cfg2)
    table = generate_particles(tiny_cfg, 0.5, 4)
    table[:, 2] = np.linspace(-3.0, 3.0, len(table))  # defocused: the aperture shows
    n = 1 << 16
    img2 = render_mitsuba(load_scene(cfg2), table, n, seed=5, sampling="independent").image
    img1 = render_mitsuba(load_scene(tiny_cfg), table, n, seed=5, sampling="independent").image
    exact1, _ = render_image(tiny_cam, table)
    exact2, _ = render_image(cam2, table)
    assert not np.array_equal(img1, img2)
    # chi-square scores ~N(0, 1) for the right expectation (tests/helpers.py); 5 sigma bounds
    assert chi2_score(img2, exact2, n)[0] < 5
    assert chi2_score(img1, exact1, n)[0] < 5
    assert chi2_score(img2, exact1, n)[0] > 50


def test_scene_from_a_shard_config_writes_nothing(tmp_path, tiny_cfg):
    """A config with no file behind it (as read from a shard) loads without touching the disk."""
    cfg = dataclasses.replace(tiny_cfg, source=f"{tmp_path}/data:config_toml")
    before = set(tmp_path.rglob("*"))
    cwd = os.getcwd()
    os.chdir(tmp_path)
    try:
        scene = load_scene(cfg)
    finally:
        os.chdir(cwd)
    assert sensor_of(scene).camera == Camera.from_config(tiny_cfg)
    assert set(tmp_path.rglob("*")) == before
    assert not list(CONFIGS.parent.glob("*.scene.xml")) and not list(CONFIGS.glob("*.scene.xml"))


def test_sensor_without_camera_properties_is_refused():
    from lfsim.renderers.mitsuba_env import use_variant

    use_variant("llvm_ad_mono")
    import mitsuba as mi

    with pytest.raises(Exception, match="missing camera properties: .*focal_length_mm"):
        mi.load_dict({"type": "lfsim_plenoptic"})
    with pytest.raises(Exception, match="'config' property .* is gone"):
        mi.load_dict({"type": "lfsim_plenoptic", "config": "configs/tiny.toml"})


def test_shipped_configs_found_by_short_name(tmp_path):
    assert {"paper", "small", "tiny", "fit-small"} <= set(shipped_configs())
    assert config_path("tiny") == CONFIGS / "tiny.toml"
    assert config_path("configs/small.toml").resolve() == (CONFIGS / "small.toml").resolve()
    own = tmp_path / "tiny.toml"
    own.write_text("x = 1")
    assert config_path(own) == own  # a file of the user's wins
    assert config_path(tmp_path / "nope.toml") == tmp_path / "nope.toml"
    assert scene_path("tiny") == ROOT / "scenes" / "tiny.xml"


def test_wheel_carries_configs_and_scenes_and_renders(tmp_path):
    """A built wheel, installed outside the source tree, finds its configs and renders with
    Mitsuba from a folder that has no configs/ or scenes/."""
    wheels = tmp_path / "wheels"
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation",
         "-w", str(wheels), str(ROOT)],
        check=True, capture_output=True, cwd=tmp_path,
    )  # fmt: skip
    (wheel,) = wheels.glob("*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    for name in CAMERAS:
        assert f"lfsim/configs/{name}.toml" in names
        assert f"lfsim/scenes/{name}.xml" in names
    site = tmp_path / "site"
    with zipfile.ZipFile(wheel) as z:
        z.extractall(site)  # a wheel is a zip laid out as site-packages
    work = tmp_path / "work"
    work.mkdir()
    code = (
        "import lfsim, lfsim.common.resources as r, numpy as np\n"
        f"assert lfsim.__file__.startswith({str(site)!r}), lfsim.__file__\n"
        "from lfsim.camera.load import load_config\n"
        "from lfsim.renderers.scene import load_scene\n"
        "from lfsim.renderers.render import render_mitsuba\n"
        "cfg = load_config(r.config_path('tiny'))\n"
        "assert r.shipped_dir('scenes').parent.name == 'lfsim'\n"
        "load_scene(r.scene_path('tiny'))\n"
        "res = render_mitsuba(load_scene(cfg), np.array([[0, 0, 1.0, 0.01, 1.0]]), 4096)\n"
        "print(round(res.flux_total, 6))\n"
    )
    env = {**os.environ, "PYTHONPATH": str(site)}
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=work, env=env, capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "1.0"
    assert sorted(p.name for p in work.iterdir()) == []  # nothing written where it ran
