"""Reading a camera config: TOML -> :class:`lfsim.camera.config.Config`, each field checked
(:func:`lfsim.camera.config.check_fields`), then the fields against each other through the
optics they describe (:func:`check_consistency`). Every error names the file and the field
(:class:`ConfigError`, exit status 2 in the command-line tools); an f-number mismatch is a
:class:`ConfigWarning`."""

from __future__ import annotations

import contextlib
import dataclasses
import sys
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from lfsim.camera.config import Config, check_fields
from lfsim.camera.optics import Camera, f_number_mismatch
from lfsim.common.settings import ConfigError, ConfigWarning, build, load_toml
from lfsim.common.units import mm_to_um, um_to_mm

__all__ = ["parse_config", "load_config", "printed_warnings", "check_consistency"]

# A configured length is compared with a physical bound to this relative tolerance, so that
# 165 lenses x 100 um = 16.5 mm "fit" a 16.5055 mm sensor without float noise deciding.
_REL_TOL = 1e-9


def parse_config(data: dict[str, Any], source: str | Path | None = None) -> Config:
    """Build and validate a :class:`Config` from a parsed TOML table.

    Raises :class:`ConfigError` naming ``source`` and the offending field; emits
    :class:`ConfigWarning` for an f-number mismatch.
    """
    src = str(source) if source is not None else "<config>"
    cfg = build(Config, data, src)
    cfg = dataclasses.replace(cfg, source=src)
    check_fields(cfg, src)
    check_consistency(cfg)
    return cfg


@contextlib.contextmanager
def printed_warnings(prog: str) -> Iterator[None]:
    """Run the block with warnings recorded, then print them as ``PROG: warning: ...`` (how the
    command-line tools report an f-number mismatch without a traceback)."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", ConfigWarning)
        yield
    for w in caught:
        print(f"{prog}: warning: {w.message}", file=sys.stderr)


def load_config(path: str | Path) -> Config:
    """Read a TOML config file; see :func:`parse_config`."""
    return parse_config(load_toml(path), path)


# --------------------------------------------------------------------------------------------
# consistency between a config's fields (called by parse_config)


def check_consistency(cfg: Config) -> None:
    """Reject configs whose parts do not fit together; warn about f-number mismatch.

    Raises :class:`ConfigError` naming the field; emits :class:`ConfigWarning`.
    """
    src = cfg.source or None
    cam = Camera.from_config(cfg)
    vol = cfg.volume

    for axis, name in enumerate("xy"):
        if cam.mla_size[axis] > cam.sensor_size[axis] * (1 + _REL_TOL):
            raise ConfigError(
                src,
                f"mla.lenses[{axis}]",
                f"MLA is {cam.mla_size[axis]:.4f} mm along {name} but the sensor only "
                f"{cam.sensor_size[axis]:.4f} mm ({cfg.sensor.pixels[axis]} x {cfg.sensor.pixel_um} um): "
                f"at most {int(cam.sensor_size[axis] / cam.mla_pitch * (1 + _REL_TOL))} lenses fit",
            )

    nvox = [s / um_to_mm(vol.voxel_um) for s in vol.size_mm]
    for i, n in enumerate(nvox):
        if abs(n - round(n)) > 1e-6 * max(1.0, n):
            raise ConfigError(
                src,
                f"volume.size_mm[{i}]",
                f"{vol.size_mm[i]} mm is not a whole number of {vol.voxel_um} um voxels ({n:.4f})",
            )

    zmin = -0.5 * vol.size_mm[2]
    if cam.object_distance + zmin <= cam.focal_length * (1 + 1e-6):
        raise ConfigError(
            src,
            "volume.size_mm[2]",
            f"the volume's near face ({zmin} mm) reaches the main lens's focal point "
            f"(s_o = {cam.object_distance} mm, F_m = {cam.focal_length} mm): no real image",
        )

    # the volume's image, blur included, must stay on the MLA
    extents = []
    for axis, name in enumerate("xy"):
        half = 0.5 * vol.size_mm[axis]
        worst = 0.0
        for z in (zmin, 0.0, -zmin):
            L = cam.object_distance + z
            extent = half * cam.image_distance / L + 0.5 * float(cam.blur_diameter(z))
            worst = max(worst, extent)
        extents.append(worst)
        limit = 0.5 * cam.mla_size[axis]
        if worst > limit * (1 + _REL_TOL):
            raise ConfigError(
                src,
                f"volume.size_mm[{axis}]",
                f"the volume's defocused image reaches {worst:.4f} mm off axis along {name} "
                f"but the MLA ends at {limit:.4f} mm: shrink the volume or add lenses",
            )

    if not cam.mla_aligned:
        # a rotated, shifted array: the corners of that image, in the array's own frame
        ex, ey = extents
        u, v = cam.mla_frame(np.array([ex, ex, -ex, -ex]), np.array([ey, -ey, ey, -ey]))
        reach = max(
            float(np.abs(u).max()) / cam.mla_size[0], float(np.abs(v).max()) / cam.mla_size[1]
        )
        if reach > 0.5 * (1 + _REL_TOL):
            field = "mla.rotation_deg" if cam.mla_rotation != 0.0 else "mla.offset_um"
            raise ConfigError(
                src,
                field,
                f"the rotated, shifted MLA (rotation {cfg.mla.rotation_deg} deg, offset "
                f"{list(cfg.mla.offset_um)} um) no longer covers the volume's defocused image "
                f"({ex:.4f} x {ey:.4f} mm half-extent): reduce the misalignment, shrink the "
                "volume or add lenses",
            )

    d_img = um_to_mm(cfg.particles.diameter_um) * abs(cam.magnification)
    if d_img > cam.mla_pitch:
        raise ConfigError(
            src,
            "particles.diameter_um",
            f"a particle's image ({mm_to_um(d_img):.1f} um) must not exceed the lens pitch "
            f"({cfg.mla.pitch_um} um)",
        )

    msg = f_number_mismatch(cam)
    if msg:
        warnings.warn(
            f"{src or '<config>'}: main_lens.f_number: {msg}", ConfigWarning, stacklevel=3
        )


