"""Mitsuba scenes of the camera, built from the in-memory :class:`~lfsim.camera.config.Config`, and the
particle field inside them.

:func:`scene_dict` turns a config into a ``mi.load_dict`` scene: the ``lfsim_plenoptic`` sensor
with the camera as properties (:func:`lfsim.renderers.plugins.camera_properties`) and one
``lfsim_particles`` emitter with id ``particles``. Nothing is written to disk and the config is
never parsed again, so a config changed in memory, or one read back from a shard, is the camera
Mitsuba renders. ``scenes/*.xml`` are the same scenes written out as documented examples
(:func:`scene_xml`); ``mi.load_file`` loads them once the plugins are registered, and a test
checks them against ``configs/*.toml``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from lfsim.camera.config import Config
from lfsim.camera.geometry import particle_square_side
from lfsim.camera.optics import Camera
from lfsim.renderers.mitsuba_env import use_variant

__all__ = ["scene_dict", "scene_xml", "load_scene", "sensor_of", "emitter_of", "set_particles"]


def _camera_properties(cfg: Config) -> dict[str, Any]:
    # heavy: Mitsuba (lfsim.renderers.plugins imports it at its top)
    from lfsim.renderers.plugins import camera_properties

    return camera_properties(Camera.from_config(cfg))


def scene_dict(cfg: Config) -> dict[str, Any]:
    """The camera of ``cfg`` as a Mitsuba scene dictionary for ``mi.load_dict`` (needs a variant
    set and the plugins registered: :func:`lfsim.renderers.mitsuba_env.use_variant`)."""
    return {
        "type": "scene",
        "sensor": {
            "type": "lfsim_plenoptic",
            **_camera_properties(cfg),
            # the forward kernel draws its own samples (lfsim.renderers.render); ptracer uses this one
            "sampler": {"type": "independent", "sample_count": 1},
        },
        "particles": {"type": "lfsim_particles", **_emitter_properties(cfg)},
    }


def _emitter_properties(cfg: Config) -> dict[str, Any]:
    """A rotated MLA turns the particles' squares with its lenses (docs/analytic.md)."""
    rot = Camera.from_config(cfg).mla_rotation
    return {"square_rotation_rad": float(rot)} if rot != 0.0 else {}


def scene_xml(cfg: Config, source: str = "") -> str:
    """The same scene as :func:`scene_dict`, as Mitsuba 3 XML (``scenes/NAME.xml``)."""
    lines = [
        '<?xml version="1.0" encoding="utf-8"?>',
        f"<!-- The {cfg.name or 'lfsim'} camera as a Mitsuba 3 scene, written by "
        "lfsim.renderers.scene.scene_xml" + (f" from {source}" if source else "") + ".",
        "     Lengths in mm (the fields of lfsim.camera.optics.Camera); the particle field is set per",
        "     image through traverse(). Load with lfsim.renderers.scene.load_scene(PATH), or with",
        "     mi.load_file once lfsim.renderers.mitsuba_env.use_variant() has registered the plugins.",
        "     tests/lfsim/test_scene.py checks it against the config. -->",
        '<scene version="3.0.0">',
        '    <sensor type="lfsim_plenoptic">',
    ]
    for name, value in _camera_properties(cfg).items():
        kind = "integer" if isinstance(value, int) else "float"
        lines.append(f'        <{kind} name="{name}" value="{value!r}"/>')
    lines += [
        '        <sampler type="independent">',
        '            <integer name="sample_count" value="1"/>',
        "        </sampler>",
        "    </sensor>",
    ]
    emitter = _emitter_properties(cfg)
    if emitter:
        lines.append('    <emitter type="lfsim_particles" id="particles">')
        for name, value in emitter.items():
            lines.append(f'        <float name="{name}" value="{value!r}"/>')
        lines.append("    </emitter>")
    else:
        lines.append('    <emitter type="lfsim_particles" id="particles"/>')
    lines += ["</scene>", ""]
    return "\n".join(lines)


def load_scene(scene_or_cfg: str | Path | Config, variant: str | None = None):
    """Load a camera scene with lfsim's plugins: from a config in memory (``mi.load_dict``), or
    from an XML file (``mi.load_file``)."""
    use_variant(variant)
    import mitsuba as mi  # heavy: Mitsuba (imported when a render starts)

    if isinstance(scene_or_cfg, Config):
        return mi.load_dict(scene_dict(scene_or_cfg))
    return mi.load_file(str(Path(scene_or_cfg)))


def sensor_of(scene):
    return scene.sensors()[0]


def emitter_of(scene):
    return scene.emitters()[0]


def set_particles(scene, table: np.ndarray) -> None:
    """Put a particle table (P, 5: x_mm, y_mm, z_mm, diameter_mm, intensity) into the scene."""
    import mitsuba as mi  # heavy: Mitsuba (imported when a render starts)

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
