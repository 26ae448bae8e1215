"""Configuration: frozen dataclasses loaded from TOML, validated once.

Every error names the file and the dotted field (``mla.pitch_um``) and is raised as
:class:`ConfigError`; command-line tools turn it into exit status 2 before writing anything.
Each field is checked here (:func:`check_fields`); consistency between fields (MLA vs sensor,
volume vs MLA, f-numbers) needs the optics and is checked by :mod:`lfsim.camera.load`, which
reads configs (:func:`lfsim.camera.load.load_config`). This module imports nothing of the
optics it describes.

Units: lengths in mm unless the name says otherwise (``pitch_um``, ``pixel_um``).
Derived quantities (s_o, s_i, aperture, sub-image pitch, ...) are never stored here: they live in
:mod:`lfsim.camera.optics`.
"""

from __future__ import annotations

import dataclasses
import unicodedata
from dataclasses import dataclass
from typing import Literal

from lfsim.common.settings import (
    ConfigError,
    ConfigWarning,
    internal,
    positive,
    toml_value,
)

__all__ = [
    "ConfigError",
    "ConfigWarning",
    "MainLens",
    "MLA",
    "Sensor",
    "Volume",
    "Particles",
    "Config",
    "check_fields",
    "to_toml",
]


@dataclass(frozen=True)
class MainLens:
    """Thin main lens (paper Table 2)."""

    focal_length_mm: float = positive()
    f_number: float = positive()
    #: lateral magnification M of the focal plane onto the MLA; < 0 (real, inverted image)
    magnification: float = -1.0


@dataclass(frozen=True)
class MLA:
    """Square microlenses on a square grid; by default centred on the optical axis and aligned
    with the sensor's pixel grid.

    A real MLA sits rotated against the sensor and shifted (docs/conventions.md, "Misaligned
    MLA"): the lens centres are rotated about the optical axis by ``rotation_deg``
    (counter-clockwise seen from the object side, in the x-y axes of the conventions), then
    shifted by ``offset_um`` (x, y); each lens's square aperture turns with the array.
    """

    pitch_um: float = positive()
    focal_length_um: float = positive()
    #: number of lenses along x (columns) and y (rows); odd, so a lens sits on the axis
    lenses: tuple[int, int] = positive()
    #: rotation of the array about the optical axis, degrees, |rotation| <= 5
    rotation_deg: float = 0.0
    #: shift of the array's centre lens off the optical axis (x, y), um, each |.| <= one pitch
    offset_um: tuple[float, float] = (0.0, 0.0)

    @property
    def aligned(self) -> bool:
        """No rotation and no offset (the camera of every shipped config)."""
        return self.rotation_deg == 0.0 and tuple(self.offset_um) == (0.0, 0.0)


@dataclass(frozen=True)
class Sensor:
    """Pixel grid one microlens focal length behind the MLA (unfocused plenoptic 1.0)."""

    pixel_um: float = positive()
    #: pixels along x (columns) and y (rows)
    pixels: tuple[int, int] = positive()


@dataclass(frozen=True)
class Volume:
    """Measurement volume centred on the axis and on the focal plane (z = 0)."""

    #: extent along x, y and z (depth)
    size_mm: tuple[float, float, float] = positive()
    voxel_um: float = positive(default=100.0)


@dataclass(frozen=True)
class Particles:
    """Random tracer-particle fields (see :mod:`lfsim.fields.particles`)."""

    #: seeding concentrations C (particles per microlens, ppm) a dataset cycles over
    concentration_ppm: tuple[float, ...] = positive(
        default=(0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0)
    )
    #: particle diameter (the median when log-normal); 0 only for ideal points in tests
    diameter_um: float = 10.0
    diameter_distribution: Literal["fixed", "lognormal"] = "fixed"
    #: standard deviation of ln(diameter) when log-normal
    diameter_sigma: float = 0.0
    #: depth profile of the laser illumination
    illumination: Literal["tophat", "gaussian"] = "tophat"
    #: standard deviation of the Gaussian depth profile
    illumination_sigma_mm: float = 2.0


@dataclass(frozen=True)
class Config:
    """A whole camera + volume + particle description, as loaded from one TOML file."""

    main_lens: MainLens
    mla: MLA
    sensor: Sensor
    volume: Volume
    particles: Particles = Particles()
    name: str = ""
    #: the file it came from (not a TOML key); used in error messages
    source: str = internal(default="")


#: the largest MLA rotation a config may give (a real array is off by tenths of a degree; the
#: analytic tracer and the white image assume no edge of a lens is parallel to a pixel edge
#: unless the rotation is exactly 0)
MAX_MLA_ROTATION_DEG = 5.0

#: fields written by :func:`to_toml` only when they differ from their default, so that the
#: resolved config of an aligned camera (and every shard and golden file holding it) reads
#: byte for byte as before the fields existed
_OMITTED_AT_DEFAULT = {("mla", "rotation_deg"), ("mla", "offset_um")}

#: the longest camera name (it names folders, shards and plots)
MAX_NAME_LENGTH = 200


def check_fields(cfg: Config, src: str) -> None:
    """Per-field rules the schema cannot express."""
    bad = [c for c in cfg.name if unicodedata.category(c) in ("Cc", "Cf", "Zl", "Zp")]
    if bad:
        raise ConfigError(src, "name", f"must not contain control characters (got {cfg.name!r})")
    if len(cfg.name) > MAX_NAME_LENGTH:
        raise ConfigError(
            src, "name", f"must be at most {MAX_NAME_LENGTH} characters (got {len(cfg.name)})"
        )
    if cfg.main_lens.magnification >= 0:
        raise ConfigError(
            src,
            "main_lens.magnification",
            f"must be < 0: a thin lens forms a real, inverted image (got {cfg.main_lens.magnification})",
        )
    for i, n in enumerate(cfg.mla.lenses):
        if n % 2 == 0:
            raise ConfigError(
                src,
                f"mla.lenses[{i}]",
                f"must be odd so that a lens is centred on the axis (got {n})",
            )
    mla = cfg.mla
    if not abs(mla.rotation_deg) <= MAX_MLA_ROTATION_DEG:
        raise ConfigError(
            src,
            "mla.rotation_deg",
            f"must be within +-{MAX_MLA_ROTATION_DEG} degrees (got {mla.rotation_deg})",
        )
    for i, v in enumerate(mla.offset_um):
        if not abs(v) <= mla.pitch_um:
            raise ConfigError(
                src,
                f"mla.offset_um[{i}]",
                f"must be within one lens pitch, +-{mla.pitch_um} um (got {v})",
            )
    p = cfg.particles
    if p.diameter_um < 0:
        raise ConfigError(src, "particles.diameter_um", f"must be >= 0 (got {p.diameter_um})")
    if p.diameter_sigma < 0:
        raise ConfigError(src, "particles.diameter_sigma", f"must be >= 0 (got {p.diameter_sigma})")
    if p.diameter_distribution == "lognormal" and p.diameter_um == 0:
        raise ConfigError(src, "particles.diameter_um", "must be > 0 for a log-normal distribution")
    if p.illumination == "gaussian" and not p.illumination_sigma_mm > 0:
        raise ConfigError(
            src, "particles.illumination_sigma_mm", f"must be > 0 (got {p.illumination_sigma_mm})"
        )


# --------------------------------------------------------------------------------------------
# writing back (resolved configs are saved beside every output, as TOML)


def to_toml(cfg: Config) -> str:
    """The resolved config (every default filled in) as TOML that :func:`lfsim.camera.load.parse_config` reads back."""
    lines: list[str] = []
    if cfg.name:
        lines.append(f"name = {toml_value(cfg.name)}")
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if not dataclasses.is_dataclass(value):
            continue
        lines.append(f"\n[{f.name}]")
        for sub in dataclasses.fields(value):
            v = getattr(value, sub.name)
            if (f.name, sub.name) in _OMITTED_AT_DEFAULT and v == sub.default:
                continue
            lines.append(f"{sub.name} = {toml_value(v)}")
    return "\n".join(lines).lstrip("\n") + "\n"
