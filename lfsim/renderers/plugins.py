"""Mitsuba 3 plugins of the plenoptic camera: ``lfsim_plenoptic`` (sensor) and ``lfsim_particles``
(emitter). Register them with :func:`register` after choosing a variant
(:func:`lfsim.renderers.mitsuba_env.use_variant` does both).

World frame (Mitsuba is unitless; lfsim uses mm): the thin main lens lies in the plane z_w = 0,
centred on the axis; the object is at z_w > 0, so the particle at lfsim's (x, y, z) sits at
world (x, y, s_o + z) (docs/conventions.md). The MLA and sensor are not geometry: the sensor
plugin maps a ray from an object point through an aperture point to a film position with the
ray transfer of paper Eq. 1 (the same affine maps as :mod:`lfsim.camera.optics`).

* ``lfsim_plenoptic`` takes the camera as properties, every length in mm (the fields of
  :class:`lfsim.camera.optics.Camera`, see :data:`CAMERA_PROPERTIES`): ``focal_length_mm``, ``f_number``,
  ``magnification``, ``mla_pitch_mm``, ``mla_focal_length_mm``, ``mla_distance_mm``, ``pixel_mm``
  and the integers ``lenses_x``, ``lenses_y``, ``pixels_x``, ``pixels_y``; a misaligned MLA adds
  ``mla_rotation_rad`` and ``mla_offset_x_mm``, ``mla_offset_y_mm`` (0 when absent, written only
  when not 0, docs/conventions.md "Misaligned MLA"). :func:`camera_properties`
  writes them from a camera, so a scene is built from the in-memory config
  (:func:`lfsim.renderers.scene.scene_dict`) with no file in between; it builds its own film from them.
  ``sample_direction`` samples the aperture uniformly and returns the film position of the ray
  (used by ``ptracer``); :meth:`transfer` is the same map for the batched forward kernel of
  :mod:`lfsim.renderers.render`.
* ``lfsim_particles`` holds every particle of a field in Dr.Jit arrays exposed through
  ``traverse`` (``x``, ``y``, ``z`` world positions, ``half_size`` of the particle's square,
  ``intensity``), so a new field needs no recompilation. A particle is a uniformly bright square of
  the disc's area (as in the analytic tracer). It is not a ``Surface`` emitter (a surface emitter
  with no shape is silently dropped) and not a delta emitter (``ptracer`` never connects those).
"""

from __future__ import annotations

import math
from typing import Any

import drjit as dr
import mitsuba as mi
import numpy as np

from lfsim.camera.optics import Camera

SENSOR = "lfsim_plenoptic"
EMITTER = "lfsim_particles"

_registered: set[str] = set()


#: sensor property -> :class:`lfsim.camera.optics.Camera` field (lengths in mm)
CAMERA_PROPERTIES: dict[str, str] = {
    "focal_length_mm": "focal_length",
    "f_number": "f_number",
    "magnification": "magnification",
    "mla_pitch_mm": "mla_pitch",
    "mla_focal_length_mm": "mla_focal_length",
    "mla_distance_mm": "mla_distance",
    "pixel_mm": "pixel",
}
#: integer pairs (x, y) of the camera, as two sensor properties each
CAMERA_PAIRS: dict[str, tuple[str, str]] = {
    "lenses": ("lenses_x", "lenses_y"),
    "pixels": ("pixels_x", "pixels_y"),
}
#: the misaligned MLA (docs/conventions.md, "Misaligned MLA"): optional properties, 0 when
#: absent, written only for a misaligned camera (so an aligned camera's scene is as before):
#: the rotation in radians (the Camera's own value, so it round-trips exactly) and the offset
#: (x, y) in mm
MLA_ROTATION = "mla_rotation_rad"
MLA_OFFSET = ("mla_offset_x_mm", "mla_offset_y_mm")


def camera_properties(cam: Camera) -> dict[str, Any]:
    """The ``lfsim_plenoptic`` properties of a camera (floats as Python floats: Mitsuba keeps
    them in double precision, so the plugin's camera equals ``cam`` exactly)."""
    props: dict[str, Any] = {name: float(getattr(cam, f)) for name, f in CAMERA_PROPERTIES.items()}
    for f, (nx, ny) in CAMERA_PAIRS.items():
        props[nx], props[ny] = (int(v) for v in getattr(cam, f))
    if not cam.mla_aligned:
        props[MLA_ROTATION] = float(cam.mla_rotation)
        props[MLA_OFFSET[0]], props[MLA_OFFSET[1]] = (float(v) for v in cam.mla_offset)
    return props


def camera_from_properties(props: Any) -> Camera:
    """The camera a sensor's properties describe; ValueError naming a missing property."""
    if "config" in props:
        raise ValueError(
            f"{SENSOR}: the 'config' property (a TOML path) is gone: give the camera as properties "
            f"({', '.join(CAMERA_PROPERTIES)}, lenses_x/y, pixels_x/y), e.g. from "
            "lfsim.renderers.scene.scene_dict(config) or scenes/*.xml"
        )
    missing = [n for n in (*CAMERA_PROPERTIES, *sum(CAMERA_PAIRS.values(), ())) if n not in props]
    if missing:
        raise ValueError(f"{SENSOR}: missing camera properties: {', '.join(missing)}")
    values: dict[str, Any] = {f: float(props[name]) for name, f in CAMERA_PROPERTIES.items()}
    for f, (nx, ny) in CAMERA_PAIRS.items():
        values[f] = (int(props[nx]), int(props[ny]))
    if MLA_ROTATION in props:
        values["mla_rotation"] = float(props[MLA_ROTATION])
    values["mla_offset"] = tuple(float(props[n]) if n in props else 0.0 for n in MLA_OFFSET)
    return Camera(**values)


def _classes():
    """Plugin classes for the current variant (mi.Sensor etc. are variant-specific)."""

    class PlenopticSensor(mi.Sensor):
        def __init__(self, props: mi.Properties):
            self.camera = camera_from_properties(props)
            cam = self.camera
            if "film" not in props:
                props["film"] = mi.load_dict(
                    {
                        "type": "hdrfilm",
                        "width": cam.pixels[0],
                        "height": cam.pixels[1],
                        "pixel_format": "luminance",
                        "component_format": "float32",
                        "sample_border": False,
                        "rfilter": {"type": "box"},
                    }
                )
            super().__init__(props)
            self.m_needs_sample_3 = False

        # the per-axis ray transfer, vectorised in Dr.Jit (float32 on the device)
        def _axis(self, u0, L, a, n_lens: int, n_pix: int):
            cam = self.camera
            theta1 = (a - u0) / L - a * (1.0 / cam.focal_length)
            x_m = a + cam.image_distance * theta1
            k = dr.floor(x_m * (1.0 / cam.mla_pitch) + 0.5 * n_lens)
            on_mla = (k >= 0) & (k < n_lens)
            c = (k - 0.5 * (n_lens - 1)) * cam.mla_pitch
            x_s = x_m + cam.mla_distance * (theta1 - (x_m - c) * (1.0 / cam.mla_focal_length))
            film = (
                x_s * (1.0 / cam.pixel) + 0.5 * n_pix
            )  # continuous column/row, pixel i = [i, i+1)
            return film, on_mla & (film >= 0) & (film < n_pix)

        def transfer(self, p: mi.Point3f, a: mi.Float, b: mi.Float):
            """Film position (col, row as continuous pixel coordinates) of the ray from world point
            ``p`` through aperture point (a, b), and whether it reaches the sensor through a lens."""
            cam = self.camera
            if not cam.mla_aligned:
                return self._transfer_misaligned(p, a, b)
            col, ok_x = self._axis(p.x, p.z, a, cam.lenses[0], cam.pixels[0])
            row, ok_y = self._axis(p.y, p.z, b, cam.lenses[1], cam.pixels[1])
            return mi.Point2f(col, row), ok_x & ok_y

        def _transfer_misaligned(self, p: mi.Point3f, a: mi.Float, b: mi.Float):
            """:meth:`transfer` for a rotated, shifted MLA: the lens is looked up in the array's
            own frame, ``R(-rotation) (x_mla - offset)`` (lfsim.camera.optics.Camera.lens_of), and the
            microlens is centred at ``offset + R(rotation) q`` (Camera.lens_centre_xy)."""
            cam = self.camera
            cs, sn = math.cos(cam.mla_rotation), math.sin(cam.mla_rotation)
            ox, oy = cam.mla_offset
            nx, ny = cam.lenses
            tx = (a - p.x) / p.z - a * (1.0 / cam.focal_length)
            ty = (b - p.y) / p.z - b * (1.0 / cam.focal_length)
            xm = a + cam.image_distance * tx
            ym = b + cam.image_distance * ty
            du, dv = xm - ox, ym - oy
            u = cs * du + sn * dv
            v = -sn * du + cs * dv
            kx = dr.floor(u * (1.0 / cam.mla_pitch) + 0.5 * nx)
            ky = dr.floor(v * (1.0 / cam.mla_pitch) + 0.5 * ny)
            on_mla = (kx >= 0) & (kx < nx) & (ky >= 0) & (ky < ny)
            qx = (kx - 0.5 * (nx - 1)) * cam.mla_pitch
            qy = (ky - 0.5 * (ny - 1)) * cam.mla_pitch
            cx = ox + cs * qx - sn * qy
            cy = oy + sn * qx + cs * qy
            xs = xm + cam.mla_distance * (tx - (xm - cx) * (1.0 / cam.mla_focal_length))
            ys = ym + cam.mla_distance * (ty - (ym - cy) * (1.0 / cam.mla_focal_length))
            col = xs * (1.0 / cam.pixel) + 0.5 * cam.pixels[0]
            row = ys * (1.0 / cam.pixel) + 0.5 * cam.pixels[1]
            ok = on_mla & (col >= 0) & (col < cam.pixels[0]) & (row >= 0) & (row < cam.pixels[1])
            return mi.Point2f(col, row), ok

        def aperture_point(self, sample: mi.Point2f):
            d = mi.warp.square_to_uniform_disk_concentric(sample) * self.camera.aperture_radius
            return d.x, d.y

        def sample_direction(self, it, sample, active=True):
            a, b = self.aperture_point(mi.Point2f(sample.x, sample.y))
            uv, ok = self.transfer(it.p, a, b)
            on_lens = mi.Point3f(a, b, 0.0)
            d = on_lens - it.p
            dist = dr.norm(d)
            ds = dr.zeros(mi.DirectionSample3f)
            ds.p = on_lens
            ds.n = mi.Vector3f(0.0, 0.0, 1.0)
            ds.uv = uv
            ds.d = d / dist
            ds.dist = dist
            ds.pdf = dr.select(ok, 1.0, 0.0)
            ds.delta = mi.Bool(False)
            return ds, dr.select(ok & active, mi.Spectrum(1.0), mi.Spectrum(0.0))

        def sample_ray(self, time, sample1, sample2, sample3, active=True):
            # Backward (sensor -> scene) tracing is useless for 10 um particles (DESIGN.md §3):
            # this sensor only supports forward light tracing; the rays returned carry no weight.
            ray = mi.Ray3f(mi.Point3f(0.0), mi.Vector3f(0.0, 0.0, 1.0), time)
            return ray, mi.Spectrum(0.0)

        def sample_ray_differential(self, time, sample1, sample2, sample3, active=True):
            ray, w = self.sample_ray(time, sample1, sample2, sample3, active)
            return mi.RayDifferential3f(ray), w

        def bbox(self):
            r = self.camera.aperture_radius
            return mi.ScalarBoundingBox3f([-r, -r, 0.0], [r, r, 0.0])

        def to_string(self):
            return f"PlenopticSensor[{self.camera}]"

    class ParticleEmitter(mi.Emitter):
        def __init__(self, props: mi.Properties):
            # a rotated MLA's particle squares turn with the lenses (lfsim.renderers.scene.scene_dict)
            self.square_rotation = (
                float(props["square_rotation_rad"]) if "square_rotation_rad" in props else 0.0
            )
            super().__init__(props)
            self.m_flags = mi.EmitterFlags.SpatiallyVarying
            self.x = mi.Float(0.0)
            self.y = mi.Float(0.0)
            self.z = mi.Float(1.0)
            self.half_size = mi.Float(0.0)
            self.intensity = mi.Float(0.0)
            self._update()

        def _update(self):
            # an empty field (or one without light) has nothing to sample
            w = np.maximum(np.asarray(self.intensity, dtype=np.float64), 0.0)
            self.distr = mi.DiscreteDistribution(mi.Float(w)) if w.size and w.sum() > 0 else None

        def traverse(self, cb):
            for name in ("x", "y", "z", "half_size", "intensity"):
                cb.put(name, getattr(self, name), mi.ParamFlags.NonDifferentiable)

        def parameters_changed(self, keys=None):
            self._update()

        def total_intensity(self) -> float:
            return float(dr.sum(self.intensity)[0]) if dr.width(self.intensity) else 0.0

        def sample_position(self, time, sample, active=True):
            if self.distr is None:
                return dr.zeros(mi.PositionSample3f), mi.Float(0.0)
            idx, u = self.distr.sample_reuse(sample.x, active)
            hs = dr.gather(mi.Float, self.half_size, idx, active)
            ps = dr.zeros(mi.PositionSample3f)
            du, dv = (2.0 * u - 1.0) * hs, (2.0 * sample.y - 1.0) * hs
            if self.square_rotation != 0.0:  # the square turns with a rotated MLA's lenses
                cs, sn = math.cos(self.square_rotation), math.sin(self.square_rotation)
                du, dv = cs * du - sn * dv, sn * du + cs * dv
            ps.p = mi.Point3f(
                dr.gather(mi.Float, self.x, idx, active) + du,
                dr.gather(mi.Float, self.y, idx, active) + dv,
                dr.gather(mi.Float, self.z, idx, active),
            )
            ps.n = mi.Normal3f(0.0, 0.0, -1.0)  # faces the camera (ptracer culls the back side)
            ps.pdf = mi.Float(1.0)
            ps.delta = mi.Bool(False)
            return ps, dr.select(active, mi.Float(self.distr.sum()), 0.0)

        def sample_wavelengths(self, si, sample, active=True):
            return dr.zeros(mi.Color0f), mi.Spectrum(1.0)

        def sample_ray(self, time, sample1, sample2, sample3, active=True):
            ray = mi.Ray3f(mi.Point3f(0.0), mi.Vector3f(0.0, 0.0, 1.0), time)
            return ray, mi.Spectrum(0.0)  # no scene geometry to scatter from: nothing to trace

        def sample_direction(self, it, sample, active=True):
            return dr.zeros(mi.DirectionSample3f), mi.Spectrum(0.0)

        def pdf_direction(self, it, ds, active=True):
            return mi.Float(0.0)

        def eval(self, si, active=True):
            return mi.Spectrum(0.0)

        def eval_direction(self, it, ds, active=True):
            return mi.Spectrum(0.0)

        def pdf_position(self, ps, active=True):
            return mi.Float(0.0)

        def bbox(self):
            return mi.ScalarBoundingBox3f([-1.0, -1.0, 0.0], [1.0, 1.0, 1.0])

        def to_string(self):
            return f"ParticleEmitter[{dr.width(self.intensity)} particles]"

    return PlenopticSensor, ParticleEmitter


def register() -> None:
    """Register both plugins with Mitsuba for the current variant (idempotent)."""
    variant = mi.variant()
    if variant is None:
        raise RuntimeError("set a Mitsuba variant first (lfsim.renderers.mitsuba_env.use_variant)")
    if variant in _registered:
        return
    sensor_cls, emitter_cls = _classes()
    mi.register_sensor(SENSOR, lambda props: sensor_cls(props))
    mi.register_emitter(EMITTER, lambda props: emitter_cls(props))
    _registered.add(variant)
