"""Config loading: every bad config gets an error naming the file and the field."""

import math
import tomllib
import warnings

import numpy as np
import pytest

from lfsim.camera.config import ConfigError, ConfigWarning, to_toml
from lfsim.camera.load import load_config, parse_config
from lfsim.camera.optics import lens_grid, particles_per_ppm, voxel_grid
from tests.helpers import CONFIGS


def paper_data():
    return tomllib.loads((CONFIGS / "paper.toml").read_text())


@pytest.mark.parametrize("name", ["paper", "small", "tiny"])
def test_shipped_configs_load_without_warnings(name):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        cfg = load_config(CONFIGS / f"{name}.toml")
    assert cfg.name == name
    assert cfg.source.endswith(f"{name}.toml")


def test_paper_config_is_table_2_with_the_resolved_sensor(paper_cfg):
    assert paper_cfg.main_lens.focal_length_mm == 100.0
    assert paper_cfg.main_lens.f_number == 4.0
    assert paper_cfg.main_lens.magnification == -1.0
    assert paper_cfg.mla.focal_length_um == 800.0
    assert paper_cfg.mla.pitch_um == 100.0
    assert paper_cfg.mla.lenses == (165, 165)  # DESIGN.md §2: what a 3001^2 sensor covers
    assert paper_cfg.sensor.pixel_um == 5.5
    assert paper_cfg.sensor.pixels == (3001, 3001)
    assert lens_grid(paper_cfg) == (141, 141)
    assert voxel_grid(paper_cfg) == (141, 141, 71)
    assert particles_per_ppm(paper_cfg) == pytest.approx(19881)


def test_frozen(paper_cfg):
    with pytest.raises(AttributeError):
        paper_cfg.mla.pitch_um = 1.0  # type: ignore[misc]


def test_round_trip_through_toml(paper_cfg):
    again = parse_config(tomllib.loads(to_toml(paper_cfg)), "again.toml")
    assert again == paper_cfg


def _set(data, dotted, value):
    keys = dotted.split(".")
    node = data
    for k in keys[:-1]:
        node = node[k]
    if value is DELETE:
        del node[keys[-1]]
    else:
        node[keys[-1]] = value
    return data


DELETE = object()

BAD = [
    # (dotted key, value, field named in the error, words in the message)
    ("mla.colour", "red", "mla.colour", "unknown key"),
    ("optics", {"x": 1}, "optics", "unknown key"),
    ("mla.pitch_um", "100", "mla.pitch_um", "must be a number"),
    ("mla.pitch_um", True, "mla.pitch_um", "must be a number"),
    ("mla.lenses", [165.0, 165], "mla.lenses[0]", "must be an integer"),
    ("mla.lenses", [165], "mla.lenses", "2 integers"),
    ("sensor.pixels", 3001, "sensor.pixels", "must be a list"),
    ("mla.pitch_um", -100.0, "mla.pitch_um", "> 0"),
    ("mla.pitch_um", 0, "mla.pitch_um", "> 0"),
    ("main_lens.focal_length_mm", -1.0, "main_lens.focal_length_mm", "> 0"),
    ("sensor.pixel_um", 0.0, "sensor.pixel_um", "> 0"),
    ("volume.size_mm", [14.1, -14.1, 7.1], "volume.size_mm[1]", "> 0"),
    ("main_lens.f_number", math.nan, "main_lens.f_number", "finite"),
    ("mla.focal_length_um", math.inf, "mla.focal_length_um", "finite"),
    ("main_lens.magnification", 1.0, "main_lens.magnification", "< 0"),
    ("mla.lenses", [166, 165], "mla.lenses[0]", "odd"),
    ("mla.lenses", [167, 165], "mla.lenses[0]", "MLA is"),  # 16.7 mm MLA on a 16.5 mm sensor
    ("volume.size_mm", [16.1, 14.1, 7.1], "volume.size_mm[0]", "defocused image"),
    ("volume.size_mm", [14.1, 14.1, 205.0], "volume.size_mm[2]", "focal point"),
    ("volume.size_mm", [14.15, 14.1, 7.1], "volume.size_mm[0]", "whole number"),
    ("particles.concentration_ppm", [0.5, 0.0], "particles.concentration_ppm[1]", "> 0"),
    ("particles.concentration_ppm", [-0.1], "particles.concentration_ppm[0]", "> 0"),
    ("particles.concentration_ppm", [], "particles.concentration_ppm", "empty"),
    ("particles.diameter_distribution", "gamma", "particles.diameter_distribution", "one of"),
    ("particles.diameter_um", -1.0, "particles.diameter_um", ">= 0"),
    ("particles.diameter_um", 150.0, "particles.diameter_um", "lens pitch"),
    ("mla.pitch_um", DELETE, "mla.pitch_um", "missing"),
]


@pytest.mark.parametrize(
    ("key", "value", "field", "words"), BAD, ids=[b[0] + "-" + b[3] for b in BAD]
)
def test_bad_config_names_file_and_field(tmp_path, key, value, field, words):
    data = _set(paper_data(), key, value)
    path = tmp_path / "bad.toml"
    with pytest.raises(ConfigError) as info:
        parse_config(data, path)
    err = info.value
    assert err.field == field
    assert words in err.message
    assert str(path) in str(err) and field in str(err)


def test_unreadable_and_invalid_toml(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "missing.toml")
    bad = tmp_path / "broken.toml"
    bad.write_text("[mla\npitch_um = 1")
    with pytest.raises(ConfigError, match="invalid TOML") as info:
        load_config(bad)
    assert str(bad) in str(info.value)


def test_f_number_mismatch_warns_with_crosstalk():
    data = _set(paper_data(), "main_lens.f_number", 2.8)  # image side f/5.6 < microlens f/8
    with pytest.warns(ConfigWarning, match=r"crosstalk") as rec:
        parse_config(data, "fast.toml")
    msg = str(rec[0].message)
    assert "main_lens.f_number" in msg and "fast.toml" in msg
    # sub-image diameter D s_mu / s_i = (100/2.8) 0.8 / 200 mm = 142.9 um on a 100.4 um pitch
    assert "25.97 px across" in msg
    # the share of the disc outside its 100.4 um cell, by brute-force counting on a fine grid
    d, pitch = 100 / 2.8 * 0.8 / 200, 0.1004
    u = (np.arange(4000) + 0.5) / 4000 * d - d / 2
    uu, vv = np.meshgrid(u, u)
    disc = uu**2 + vv**2 <= (d / 2) ** 2
    outside = disc & ((np.abs(uu) > pitch / 2) | (np.abs(vv) > pitch / 2))
    spill = 100 * outside.sum() / disc.sum()
    assert f"{spill:.1f} % of each sub-image's light" in msg


def test_f_number_mismatch_warns_with_wasted_pixels():
    data = _set(paper_data(), "main_lens.f_number", 5.6)  # image side f/11.2 > f/8
    with pytest.warns(ConfigWarning, match=r"wasted pixels") as rec:
        parse_config(data, "slow.toml")
    msg = str(rec[0].message)
    # d = 17.857 mm * 0.8 / 200 = 71.43 um = 12.99 px on the 100.4 um sub-image pitch:
    # lit fraction pi d^2 / (4 pitch^2) = 39.76 %, so 60.2 % dark
    assert "12.99 px across" in msg
    assert "60.2 % of the pixels" in msg
