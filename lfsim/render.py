"""Rendering one raw light-field image of a particle field: Mitsuba forward light tracing (the fast
batched Dr.Jit kernel, or Mitsuba's own ``ptracer`` as a cross-check) or the analytic tracer.

Forward light tracing (DESIGN.md §3): particle -> aperture point -> MLA -> pixel. Backward tracing
hits a 10 um particle with ~3e-4 of rays, so the sensor plugin only supports this direction.

Exact, deterministic accumulation. Every particle sends the same number of rays N
(``rays_per_particle``); a ray carries the particle's intensity as a fixed-point integer
(``round(intensity * 2^24)``) and lands in a uint64 image with ``dr.scatter_reduce``. Integer
addition does not depend on order, so the image is the same bit for bit whatever the batch size,
thread count or restart. Random numbers are counter-based (TEA hashes of the sample seed, the
particle index and the ray index), so any particle's rays - and any sample - can be re-rendered
alone. The image in flux units is ``counts / (2^24 N)``: an unbiased estimate of the analytic
image (:func:`lfsim.analytic.render_image`), with shot noise ~ 1/sqrt(rays per pixel).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Literal

import numpy as np

Renderer = Literal["mitsuba", "ptracer", "analytic"]
Sampling = Literal["independent", "stratified", "lowdiscrepancy"]
RENDERERS: tuple[str, ...] = ("mitsuba", "ptracer", "analytic")
SAMPLINGS: tuple[str, ...] = ("independent", "stratified", "lowdiscrepancy")

#: fixed-point scale of a ray's weight: intensity 1 -> 2^24 (float32's resolution)
WEIGHT_ONE = 1 << 24
#: rays per kernel launch (DESIGN.md §3: ~1e7 per launch runs fastest on 2 cores)
BATCH_RAYS = 1 << 23
#: default rays per particle and aperture sampling, chosen from the measured speed/error curve
#: (docs/psf.md): 2^14 low-discrepancy rays give 2.6 % relative L1 against the exact image at
#: C = 0.5 on the paper camera in 0.94 s, below the mildest augmentation noise (mu = 0.002:
#: 4.9 %); 2^16 independent rays took 7.3 s for 4.9 %
DEFAULT_RAYS = 1 << 14
DEFAULT_SAMPLING = "lowdiscrepancy"
#: rays of one particle per block of the interleaved ray order (see render_mitsuba)
INTERLEAVE_BLOCK = 1 << 14
# 2^32 / golden ratio: the Weyl increment of the per-ray counter
_GOLDEN = 0x9E3779B9


def fmix32(x):
    """murmur3's 32-bit finaliser: a bijective avalanche mix (wrapping uint32 arithmetic).

    Used instead of ``mi.sample_tea_32``: TEA with its default 4 rounds is visibly correlated over
    consecutive ray indices (a chi-square test against the analytic image fails by ~20 sigma),
    and 8 rounds cost a third of the kernel's speed."""
    import mitsuba as mi

    x = x ^ (x >> 16)
    x = x * mi.UInt32(0x85EBCA6B)
    x = x ^ (x >> 13)
    x = x * mi.UInt32(0xC2B2AE35)
    return x ^ (x >> 16)


@dataclass(frozen=True)
class RenderResult:
    image: np.ndarray  # (rows, cols) float64, flux units (particle intensities)
    flux_total: float
    flux_on_sensor: float
    rays: int  # rays traced (0 for the analytic renderer)
    seconds: float


def _seed_words(seed: int) -> tuple[int, int]:
    seed = int(seed) & ((1 << 64) - 1)
    return seed & 0xFFFFFFFF, seed >> 32


def render_mitsuba(
    scene,
    table: np.ndarray,
    rays_per_particle: int = DEFAULT_RAYS,
    seed: int = 0,
    sampling: Sampling = DEFAULT_SAMPLING,
    batch_rays: int = BATCH_RAYS,
    crop: tuple[int, int, int, int] | None = None,
) -> RenderResult:
    """Forward-trace ``rays_per_particle`` rays from every particle through the scene's sensor.

    Args:
        scene: a scene from :func:`lfsim.scene.load_scene` (its particle emitter is set here).
        table: (P, 5) particle table (x_mm, y_mm, z_mm, diameter_mm, intensity).
        rays_per_particle: N >= 1.
        seed: the sample's seed (any 64-bit integer).
        sampling: ``independent`` aperture points; ``stratified`` (an m x m jittered grid of
            the unit square, m = floor(sqrt(N)), mapped to the disc concentrically; the rest
            independent); or ``lowdiscrepancy`` (the (0, 2)-sequence of Mitsuba's ``ldsampler``,
            ``radical_inverse_2`` x ``sobol_2``, XOR-scrambled per particle; its aligned
            blocks of indices tied to an 8 x 8 grid of strata over the particle's square).
        batch_rays: rays per kernel launch (changes speed, never the result).
        crop: (row0, col0, height, width): accumulate only this window of the sensor (a PSF
            study needs no 3001^2 buffer); light outside it counts as off the sensor.

    Returns:
        :class:`RenderResult`; ``image`` in flux units.
    """
    import drjit as dr
    import mitsuba as mi

    from lfsim.scene import sensor_of, set_particles

    if rays_per_particle < 1:
        raise ValueError(f"rays_per_particle must be >= 1 (got {rays_per_particle})")
    if sampling not in SAMPLINGS:
        raise ValueError(f"sampling must be one of {SAMPLINGS} (got {sampling!r})")
    t0 = time.perf_counter()
    table = np.asarray(table, dtype=np.float64).reshape(-1, 5)
    set_particles(scene, table)
    sensor = sensor_of(scene)
    cam = sensor.camera
    cols, rows = cam.pixels
    row0, col0 = 0, 0
    if crop is not None:
        row0, col0, rows_c, cols_c = (int(v) for v in crop)
        if rows_c <= 0 or cols_c <= 0:
            raise ValueError(f"crop must have a positive size (got {crop})")
    else:
        rows_c, cols_c = rows, cols
    n = int(rays_per_particle)
    P = table.shape[0]
    weights = np.rint(np.maximum(table[:, 4], 0.0) * WEIGHT_ONE).astype(np.uint64)
    if P and float(weights.max()) * P * n >= 2.0**63:
        raise ValueError(
            "too many rays x intensity for the uint64 accumulator: lower the ray count"
        )
    image = dr.zeros(mi.UInt64, rows_c * cols_c)
    emitter = scene.emitters()[0]
    s_lo, s_hi = _seed_words(seed)
    m = int(np.floor(np.sqrt(n))) if sampling == "stratified" else 0
    # particle strata of the low-discrepancy sampler: 8 x 8 once each keeps >= 64 rays
    ld_grid = 8 if n >= 4096 else (4 if n >= 256 else 1)
    ld_block = max(1, n // (ld_grid * ld_grid))
    # Rays go out in blocks of B: consecutive blocks belong to different particles, so the two
    # (or more) threads, which take consecutive blocks, scatter into different parts of the
    # image. One particle's rays in a row made the threads fight over the same cache lines:
    # 83 M rays/s against 250 M rays/s interleaved (2 cores, paper camera, 2^16 rays).
    block = min(n, INTERLEAVE_BLOCK)
    blocks_per_particle = -(-n // block)
    per_batch = max(1, batch_rays // (blocks_per_particle * block))
    w_all = mi.UInt64(weights) if P else None
    # per-particle keys from the seed, once: (k0, k1) = TEA(TEA(pid, seed_lo) ^ seed_hi)
    k0_all, k1_all = mi.sample_tea_32(dr.arange(mi.UInt32, max(P, 1)), mi.UInt32(s_lo))
    k0_all, k1_all = mi.sample_tea_32(k0_all ^ mi.UInt32(s_hi), k1_all)
    dr.eval(k0_all, k1_all)
    rot_c, rot_s = math.cos(cam.mla_rotation), math.sin(cam.mla_rotation)
    for p0 in range(0, P, per_batch):
        p1 = min(P, p0 + per_batch)
        np_ = p1 - p0
        j = dr.arange(mi.UInt32, np_ * blocks_per_particle * block)
        blk = j // block
        local = blk % np_
        s = (blk // np_) * block + (j - blk * block)
        live = s < n  # the last block of a particle may be partly empty
        # opaque: a Python int would be baked into the kernel and recompile it every batch
        pid = local + dr.opaque(mi.UInt32, p0)
        # four 32-bit random words per ray: a Weyl sequence over the ray index, offset by the
        # particle's key, through the murmur3 finaliser (counter-based, batch independent)
        key = dr.gather(mi.UInt32, k0_all, pid)
        base = key + s * mi.UInt32((4 * _GOLDEN) & 0xFFFFFFFF)
        r0 = fmix32(base)
        r1 = fmix32(base + mi.UInt32(_GOLDEN))
        r2 = fmix32(base + mi.UInt32(2 * _GOLDEN & 0xFFFFFFFF))
        r3 = fmix32(base + mi.UInt32(3 * _GOLDEN & 0xFFFFFFFF))
        inv = 2.0**-24
        u0 = mi.Float(r0 >> 8) * inv
        u1 = mi.Float(r1 >> 8) * inv
        if sampling == "lowdiscrepancy":
            # one scrambled (0, 2)-sequence per particle for the aperture, and its aligned
            # blocks of n / g^2 indices (each a (0, m, 2)-net itself) tied to the g x g strata
            # of the particle's square: a lens edge through the particle thins only the strata
            # it crosses, and every other stratum keeps a whole net on either side
            q = s // ld_block
            k1 = dr.gather(mi.UInt32, k1_all, pid)
            u0 = mi.radical_inverse_2(s, fmix32(k1))
            u1 = mi.sobol_2(s, fmix32(k1 + mi.UInt32(_GOLDEN)))
        if m > 0:
            strat = s < m * m
            cx = mi.Float(s % m)
            cy = mi.Float(s // m)
            u0 = dr.select(strat, (cx + u0) * (1.0 / m), u0)
            u1 = dr.select(strat, (cy + u1) * (1.0 / m), u1)
        a, b = sensor.aperture_point(mi.Point2f(u0, u1))
        v0 = mi.Float(r2 >> 8) * inv
        v1 = mi.Float(r3 >> 8) * inv
        if sampling == "lowdiscrepancy" and ld_grid > 1:
            v0 = (mi.Float(q % ld_grid) + v0) * (1.0 / ld_grid)
            v1 = (mi.Float(q // ld_grid) + v1) * (1.0 / ld_grid)
        hs = dr.gather(mi.Float, emitter.half_size, pid)
        if cam.mla_rotation == 0.0:
            p = mi.Point3f(
                dr.gather(mi.Float, emitter.x, pid) + (2.0 * v0 - 1.0) * hs,
                dr.gather(mi.Float, emitter.y, pid) + (2.0 * v1 - 1.0) * hs,
                dr.gather(mi.Float, emitter.z, pid),
            )
        else:
            # the particle's square turns with the lenses, as in lfsim.analytic (docs/analytic.md)
            du, dv = (2.0 * v0 - 1.0) * hs, (2.0 * v1 - 1.0) * hs
            p = mi.Point3f(
                dr.gather(mi.Float, emitter.x, pid) + rot_c * du - rot_s * dv,
                dr.gather(mi.Float, emitter.y, pid) + rot_s * du + rot_c * dv,
                dr.gather(mi.Float, emitter.z, pid),
            )
        uv, ok = sensor.transfer(p, a, b)
        if crop is None:
            flat = mi.UInt32(uv.y) * cols + mi.UInt32(uv.x)
        else:
            r = mi.Int32(dr.floor(uv.y)) - row0
            c = mi.Int32(dr.floor(uv.x)) - col0
            ok &= (r >= 0) & (r < rows_c) & (c >= 0) & (c < cols_c)
            flat = mi.UInt32(r * cols_c + c)
        w = dr.gather(mi.UInt64, w_all, pid)
        # Direct: one atomic per lane, measured fastest here (Auto 95, Local 100, Expand 68,
        # Direct 117 M rays/s on 2 cores, paper camera)
        dr.scatter_reduce(dr.ReduceOp.Add, image, w, flat, ok & live, mode=dr.ReduceMode.Direct)
        dr.eval(image)
    counts = np.asarray(image, dtype=np.uint64).reshape(rows_c, cols_c)
    flux = counts.astype(np.float64) / (float(WEIGHT_ONE) * n)
    total = float(weights.sum()) / WEIGHT_ONE
    return RenderResult(flux, total, float(flux.sum()), P * n, time.perf_counter() - t0)


def render_ptracer(
    scene, table: np.ndarray, rays_per_particle: int = DEFAULT_RAYS, seed: int = 0
) -> RenderResult:
    """Mitsuba's built-in ``ptracer`` on the same scene (the cross-check of the fast kernel).

    ``ptracer`` splats flux x W x H per sample; the total number of samples is W H spp, so the
    image is divided by spp to get flux units. spp is chosen so that about ``rays_per_particle``
    rays leave each particle on average. Not bitwise reproducible (float32 splatting).
    """
    import mitsuba as mi

    from lfsim.scene import sensor_of, set_particles

    t0 = time.perf_counter()
    table = np.asarray(table, dtype=np.float64).reshape(-1, 5)
    set_particles(scene, table)
    cam = sensor_of(scene).camera
    cols, rows = cam.pixels
    total = float(table[:, 4].sum())
    if table.shape[0] == 0 or total <= 0:
        return RenderResult(np.zeros((rows, cols)), 0.0, 0.0, 0, time.perf_counter() - t0)
    spp = max(1, int(round(rays_per_particle * table.shape[0] / (cols * rows))))
    integrator = mi.load_dict({"type": "ptracer", "max_depth": 2, "hide_emitters": False})
    img = mi.render(scene, integrator=integrator, spp=spp, seed=int(seed) & 0x7FFFFFFF)
    arr = np.asarray(img, dtype=np.float64).reshape(rows, cols)
    # ptracer's sample weight is the emitter's total intensity; the film averages over W H spp
    flux = arr / (cols * rows)
    return RenderResult(flux, total, float(flux.sum()), cols * rows * spp, time.perf_counter() - t0)


def render_analytic(cam, table: np.ndarray) -> RenderResult:
    """The exact expectation (:func:`lfsim.analytic.render_image`), in the same form."""
    from lfsim.analytic import render_image

    t0 = time.perf_counter()
    img, st = render_image(cam, table)
    return RenderResult(img, st.flux_total, st.flux_on_sensor, 0, time.perf_counter() - t0)


def normalise(image: np.ndarray) -> tuple[np.ndarray, float]:
    """Raw image in [0, 1] as float32: divided by its maximum. Returns (raw, raw_scale), where
    ``raw_scale`` is the flux per unit of raw value (1 for an empty image)."""
    peak = float(image.max()) if image.size else 0.0
    scale = peak if peak > 0 else 1.0
    return (image / scale).astype(np.float32), scale
