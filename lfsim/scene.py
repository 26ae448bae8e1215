"""Mitsuba scenes of the camera (scenes/*.xml) and the particle field inside them."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lfsim.analytic import particle_square_side
from lfsim.config import Config
from lfsim.mitsuba_env import use_variant

ROOT = Path(__file__).resolve().parents[1]
SCENES = ROOT / "scenes"


def scene_path_for(cfg: Config) -> Path:
    """The shipped scene of a config named paper/small/tiny, else a generated one beside it."""
    shipped = SCENES / f"{cfg.name}.xml"
    if cfg.name and shipped.exists() and _scene_config(shipped) == Path(cfg.source).resolve():
        return shipped
    return write_scene(cfg)


def _scene_config(scene: Path) -> Path | None:
    import re

    m = re.search(r'<string name="config" value="([^"]+)"', scene.read_text())
    return (scene.parent / m.group(1)).resolve() if m else None


def write_scene(cfg: Config, path: Path | None = None) -> Path:
    """Write a scene whose sensor names ``cfg``'s file (for configs without a shipped scene)."""
    src = Path(cfg.source).resolve()
    path = path or src.with_suffix(".scene.xml")
    text = (SCENES / "tiny.xml").read_text().replace("../configs/tiny.toml", str(src))
    text = text.replace("The tiny camera", f"The camera of {src.name}")
    from lfsim.io import atomic_output

    with atomic_output(path) as tmp:
        tmp.write_text(text)
    return path


def load_scene(scene_or_cfg: str | Path | Config, variant: str | None = None):
    """Load a camera scene (an XML path, or the scene of a config) with lfsim's plugins."""
    use_variant(variant)
    import mitsuba as mi

    path = scene_path_for(scene_or_cfg) if isinstance(scene_or_cfg, Config) else Path(scene_or_cfg)
    return mi.load_file(str(path))


def sensor_of(scene):
    return scene.sensors()[0]


def emitter_of(scene):
    return scene.emitters()[0]


def set_particles(scene, table: np.ndarray) -> None:
    """Put a particle table (P, 5: x_mm, y_mm, z_mm, diameter_mm, intensity) into the scene."""
    import mitsuba as mi

    table = np.asarray(table, dtype=np.float64).reshape(-1, 5)
    cam = sensor_of(scene).camera
    params = mi.traverse(scene)
    key = "particles." if "particles.x" in params else _emitter_prefix(params)
    params[key + "x"] = mi.Float(table[:, 0].astype(np.float32))
    params[key + "y"] = mi.Float(table[:, 1].astype(np.float32))
    params[key + "z"] = mi.Float((cam.object_distance + table[:, 2]).astype(np.float32))
    params[key + "half_size"] = mi.Float(
        (0.5 * particle_square_side(table[:, 3])).astype(np.float32)
    )
    params[key + "intensity"] = mi.Float(table[:, 4].astype(np.float32))
    params.update()


def _emitter_prefix(params) -> str:
    for k in params.keys():
        if k.endswith(".half_size"):
            return k[: -len("half_size")]
    raise ValueError("the scene has no lfsim_particles emitter")
