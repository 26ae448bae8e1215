"""Rendering one raw light-field image of a particle field: Mitsuba forward light tracing (the fast
batched Dr.Jit kernel, or Mitsuba's own ``ptracer`` as a cross-check) or the analytic tracer.

Forward light tracing (DESIGN.md §3): particle -> aperture point -> MLA -> pixel. Backward tracing
hits a 10 um particle with ~3e-4 of rays, so the sensor plugin only supports this direction.

Exact, deterministic accumulation. Every particle sends the same number of rays N
(``rays_per_particle``); a ray carries the particle's intensity as a fixed-point integer
(``round(intensity * 2^24)``) and lands in a uint64 image with ``dr.scatter_reduce``. Integer
addition does not depend on order, so the image is the same bit for bit whatever the batch size,
thread count, ray order or restart. Random numbers are counter-based (a per-particle key from
TEA hashes of the sample seed and the particle index, then murmur3-finalised Weyl sequences over
the ray index), so any particle's rays - and any sample - can be re-rendered alone. The image in
flux units is ``counts / (2^24 N)``: an unbiased estimate of the analytic image
(:func:`lfsim.renderers.analytic.render_image`), with shot noise ~ 1/sqrt(rays per pixel).

Two kernels trace the same rays: ``fast`` (the default, issue 15: a symbolic loop per particle,
rays in the Z order of :func:`ld_ray_order`) and ``reference`` (one lane per ray, the kernel
before it); the same bytes (tests/lfsim/test_render_kernel.py), ``benchmarks/render.py`` times
both.
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass
from typing import Literal

import numpy as np

from lfsim.renderers.analytic import render_image
from lfsim.renderers.scene import sensor_of, set_particles

Renderer = Literal["mitsuba", "ptracer", "analytic"]
Sampling = Literal["independent", "stratified", "lowdiscrepancy"]
Kernel = Literal["fast", "reference"]
RENDERERS: tuple[str, ...] = ("mitsuba", "ptracer", "analytic")
SAMPLINGS: tuple[str, ...] = ("independent", "stratified", "lowdiscrepancy")
KERNELS: tuple[str, ...] = ("fast", "reference")

#: fixed-point scale of a ray's weight: intensity 1 -> 2^24 (float32's resolution)
WEIGHT_ONE = 1 << 24
#: rays per kernel launch (DESIGN.md §3: ~1e7 per launch runs fastest on 2 cores; 2^22 and 2^26
#: measured the same with the fast kernel, benchmarks/render.py), ~0.1 s of work, so Ctrl-C is
#: seen well within a second; the result never depends on it
BATCH_RAYS = 1 << 23
#: SIMD lanes per particle in the fast kernel: 32 packets, each looping over n / 512 rays
#: (2^14 rays: 32 iterations), so a launch of 2^23 rays has 2^18 lanes, work for 16 threads
LANES_PER_PARTICLE = 512
#: default rays per particle and aperture sampling, chosen from the measured speed/error curve
#: (docs/psf.md): 2^14 low-discrepancy rays give 2.6 % relative L1 against the exact image at
#: C = 0.5 on the paper camera in 0.94 s, below the mildest augmentation noise (mu = 0.002:
#: 4.9 %); 2^16 independent rays took 7.3 s for 4.9 %
DEFAULT_RAYS = 1 << 14
DEFAULT_SAMPLING = "lowdiscrepancy"
#: rays of one particle per block of the interleaved ray order (see _reference_kernel), and the
#: block the fast kernel's ray order permutes (see ld_ray_order)
INTERLEAVE_BLOCK = 1 << 14
#: how the fast kernel adds a ray into the image (``dr.ReduceMode`` name; the benchmark swaps it)
SCATTER_MODE_NAME = "Local"
# 2^32 / golden ratio: the Weyl increment of the per-ray counter
WEYL_GOLDEN = 0x9E3779B9


def fmix32(x):
    """murmur3's 32-bit finaliser: a bijective avalanche mix (wrapping uint32 arithmetic).

    Used instead of ``mi.sample_tea_32``: TEA with its default 4 rounds is visibly correlated over
    consecutive ray indices (a chi-square test against the analytic image fails by ~20 sigma),
    and 8 rounds cost a third of the kernel's speed."""
    import mitsuba as mi  # heavy: Mitsuba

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


def sobol_2(index, scramble):
    """Mitsuba's ``sobol_2`` (the second dimension of the (0, 2)-sequence of its ``ldsampler``) in
    closed form, the same float32 bits for every 32-bit index and scramble (tested).

    Mitsuba evaluates it as a symbolic loop over the index's bits (``v ^= v >> 1`` per bit).
    The generator is the Pascal matrix mod 2: output bit j (from the top) is the XOR of the
    index bits k with C(k, j) odd, i.e. (Lucas) with j a submask of k. That is a superset XOR
    transform, five shift-and-mask steps, then a bit reversal."""
    import mitsuba as mi  # heavy: Mitsuba

    y = index
    for shift, mask in ((1, 0x55555555), (2, 0x33333333), (4, 0x0F0F0F0F), (8, 0x00FF00FF)):
        y = y ^ ((y >> shift) & mi.UInt32(mask))
    y = y ^ (y >> 16)
    return mi.Float(reverse_bits32(y) ^ scramble) / mi.Float(2.0**32)


def reverse_bits32(x):
    """The 32 bits of ``x`` (Dr.Jit or numpy uint32) in reverse order."""
    x = (x << 16) | (x >> 16)
    for shift, mask in ((8, 0x00FF00FF), (4, 0x0F0F0F0F), (2, 0x33333333), (1, 0x55555555)):
        x = ((x & mask) << shift) | ((x >> shift) & mask)
    return x


def _spread16(v: np.ndarray) -> np.ndarray:
    """The 16 low bits of ``v`` moved to the even bit positions (a Morton code's half)."""
    v = v.astype(np.uint64) & 0xFFFF
    for shift, mask in ((8, 0x00FF00FF), (4, 0x0F0F0F0F), (2, 0x33333333), (1, 0x55555555)):
        v = (v | (v << shift)) & mask
    return v


@functools.lru_cache(maxsize=8)
def ld_ray_order(m: int) -> np.ndarray:
    """The order in which the fast kernel traces rays 0 .. m-1 of a particle (low-discrepancy
    sampling): sorted along the Morton (Z) curve of their unscrambled aperture samples.

    Returns (m,) uint32, a permutation of 0 .. m-1. Why: both coordinates of the (0, 2)-sequence
    are linear in the ray index over GF(2), and a particle's XOR scramble maps dyadic cells of
    the unit square onto dyadic cells, so rays next to each other in this order lie in the same
    small cell of the aperture *for every particle* (2^14 rays: a packet's 16 in one 4 x 4 block
    of the 128 x 128 cells, tested), so a packet's atomic adds fall on a few pixels
    (``benchmarks/render.py`` counts them). For m = 2^k blocks of a longer sequence (ray
    s = B m + r) the same order holds, the high index bits adding a constant XOR to both
    coordinates. Cached, read-only: every image needs it."""
    s = np.arange(m, dtype=np.uint32)
    y = s.copy()
    for shift, mask in ((1, 0x55555555), (2, 0x33333333), (4, 0x0F0F0F0F), (8, 0x00FF00FF)):
        y ^= (y >> np.uint32(shift)) & np.uint32(mask)
    y ^= y >> np.uint32(16)
    u0 = reverse_bits32(s) >> np.uint32(16)
    u1 = reverse_bits32(y) >> np.uint32(16)
    code = _spread16(u0) | (_spread16(u1) << np.uint64(1))
    order = np.argsort(code, kind="stable").astype(np.uint32)
    order.flags.writeable = False  # cached: one per m for the whole process
    return order


@dataclass(frozen=True)
class RaySpec:
    """What a ray's computation depends on besides its particle and index (module constants of
    one render)."""

    n: int  # rays per particle
    sampling: str
    m: int  # stratified: the m x m grid (0 otherwise)
    ld_grid: int  # low-discrepancy: g x g strata of the particle's square
    ld_block: int  # low-discrepancy: rays per stratum block
    cols: int  # sensor columns
    crop: tuple[int, int, int, int] | None  # (row0, col0, rows, cols)
    rotation: float  # MLA rotation (rad)


def ray_target(sensor, spec: RaySpec, s, key, sc0, sc1, x, y, z, hs, sobol):
    """Ray ``s`` of the particles (key, scrambles, position, half size): its flat pixel index in
    the (cropped) accumulator and whether it lands there. One definition for both kernels, so
    they trace the same rays (the same float32 operations in the same order)."""
    import drjit as dr  # heavy: Mitsuba
    import mitsuba as mi  # heavy: Mitsuba

    # four 32-bit random words per ray: a Weyl sequence over the ray index, offset by the
    # particle's key, through the murmur3 finaliser (counter-based, batch independent)
    base = key + s * mi.UInt32((4 * WEYL_GOLDEN) & 0xFFFFFFFF)
    inv = 2.0**-24
    if spec.sampling == "lowdiscrepancy":
        # one scrambled (0, 2)-sequence per particle for the aperture, and its aligned
        # blocks of n / g^2 indices (each a (0, m, 2)-net itself) tied to the g x g strata
        # of the particle's square: a lens edge through the particle thins only the strata
        # it crosses, and every other stratum keeps a whole net on either side
        q = s // spec.ld_block
        u0 = mi.radical_inverse_2(s, sc0)
        u1 = sobol(s, sc1)
    else:
        u0 = mi.Float(fmix32(base) >> 8) * inv
        u1 = mi.Float(fmix32(base + mi.UInt32(WEYL_GOLDEN)) >> 8) * inv
    m = spec.m
    if m > 0:
        strat = s < m * m
        cx = mi.Float(s % m)
        cy = mi.Float(s // m)
        u0 = dr.select(strat, (cx + u0) * (1.0 / m), u0)
        u1 = dr.select(strat, (cy + u1) * (1.0 / m), u1)
    a, b = sensor.aperture_point(mi.Point2f(u0, u1))
    v0 = mi.Float(fmix32(base + mi.UInt32(2 * WEYL_GOLDEN & 0xFFFFFFFF)) >> 8) * inv
    v1 = mi.Float(fmix32(base + mi.UInt32(3 * WEYL_GOLDEN & 0xFFFFFFFF)) >> 8) * inv
    g = spec.ld_grid
    if spec.sampling == "lowdiscrepancy" and g > 1:
        v0 = (mi.Float(q % g) + v0) * (1.0 / g)
        v1 = (mi.Float(q // g) + v1) * (1.0 / g)
    if spec.rotation == 0.0:
        p = mi.Point3f(x + (2.0 * v0 - 1.0) * hs, y + (2.0 * v1 - 1.0) * hs, z)
    else:
        # the particle's square turns with the lenses, as in lfsim.renderers.analytic (docs/analytic.md)
        rot_c, rot_s = math.cos(spec.rotation), math.sin(spec.rotation)
        du, dv = (2.0 * v0 - 1.0) * hs, (2.0 * v1 - 1.0) * hs
        p = mi.Point3f(x + rot_c * du - rot_s * dv, y + rot_s * du + rot_c * dv, z)
    uv, ok = sensor.transfer(p, a, b)
    if spec.crop is None:
        return mi.UInt32(uv.y) * spec.cols + mi.UInt32(uv.x), ok
    row0, col0, rows_c, cols_c = spec.crop
    r = mi.Int32(dr.floor(uv.y)) - row0
    c = mi.Int32(dr.floor(uv.x)) - col0
    ok &= (r >= 0) & (r < rows_c) & (c >= 0) & (c < cols_c)
    return mi.UInt32(r * cols_c + c), ok


def render_mitsuba(
    scene,
    table: np.ndarray,
    rays_per_particle: int = DEFAULT_RAYS,
    seed: int = 0,
    sampling: Sampling = DEFAULT_SAMPLING,
    batch_rays: int = BATCH_RAYS,
    crop: tuple[int, int, int, int] | None = None,
    kernel: Kernel = "fast",
) -> RenderResult:
    """Forward-trace ``rays_per_particle`` rays from every particle through the scene's sensor.

    Args:
        scene: a scene from :func:`lfsim.renderers.scene.load_scene` (its particle emitter is set here).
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
        kernel: ``fast`` (default: a symbolic loop over each particle's rays in an order that
            keeps neighbouring SIMD lanes on neighbouring pixels, see :func:`ld_ray_order`) or
            ``reference`` (the plain kernel it replaced: one lane per ray, the particle's data
            gathered per ray, Mitsuba's own ``sobol_2``). Both trace the same rays and give
            the same bytes (tested); ``reference`` is there to check ``fast`` against.

    Returns:
        :class:`RenderResult`; ``image`` in flux units.
    """
    import drjit as dr  # heavy: Mitsuba
    import mitsuba as mi  # heavy: Mitsuba

    if rays_per_particle < 1:
        raise ValueError(f"rays_per_particle must be >= 1 (got {rays_per_particle})")
    if sampling not in SAMPLINGS:
        raise ValueError(f"sampling must be one of {SAMPLINGS} (got {sampling!r})")
    if kernel not in KERNELS:
        raise ValueError(f"kernel must be one of {KERNELS} (got {kernel!r})")
    t0 = time.perf_counter()
    table = np.asarray(table, dtype=np.float64).reshape(-1, 5)
    set_particles(scene, table)
    sensor = sensor_of(scene)
    cam = sensor.camera
    cols, rows = cam.pixels
    if crop is not None:
        crop = tuple(int(v) for v in crop)
        rows_c, cols_c = crop[2], crop[3]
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
    # particle strata of the low-discrepancy sampler: 8 x 8 once each keeps >= 64 rays
    ld_grid = 8 if n >= 4096 else (4 if n >= 256 else 1)
    spec = RaySpec(
        n=n,
        sampling=sampling,
        m=int(np.floor(np.sqrt(n))) if sampling == "stratified" else 0,
        ld_grid=ld_grid,
        ld_block=max(1, n // (ld_grid * ld_grid)),
        cols=cols,
        crop=crop,
        rotation=cam.mla_rotation,
    )
    image = zeroed_accumulator(rows_c * cols_c)
    counts_on = mi.UInt64(0)  # the counts that land on the (cropped) sensor, all particles
    if P:
        emitter = scene.emitters()[0]
        s_lo, s_hi = _seed_words(seed)
        # per-particle keys from the seed, once: (k0, k1) = TEA(TEA(pid, seed_lo) ^ seed_hi)
        k0_all, k1_all = mi.sample_tea_32(dr.arange(mi.UInt32, P), mi.UInt32(s_lo))
        k0_all, k1_all = mi.sample_tea_32(k0_all ^ mi.UInt32(s_hi), k1_all)
        parts = (k0_all, k1_all, emitter, mi.UInt64(weights))
        if kernel == "fast":
            counts_on = _fast_kernel(
                sensor, spec, image, parts, P, batch_rays, particle_z_order(table)
            )
        else:
            _reference_kernel(sensor, spec, image, parts, P, batch_rays)
            counts_on = dr.sum(image)
    # flux = counts / (2^24 N), converted by Dr.Jit on every thread into its cached memory (no
    # fresh 72 MB buffer per image for numpy to fault in): the same IEEE quotient as numpy's
    # (tested); the divisor is opaque, as a literal one may become a reciprocal multiplication
    denominator = float(WEIGHT_ONE) * n
    flux_dr = mi.Float64(image) / dr.opaque(mi.Float64, denominator)
    # the light on the sensor from the integer counts (exact, order-free: one rounding at the
    # end), counted by the kernel as it scatters, instead of a single-threaded float sum of the
    # image (4 ms) or another pass over it (2.6 ms)
    dr.eval(flux_dr, counts_on)
    flux = np.asarray(flux_dr).reshape(rows_c, cols_c)
    total = float(weights.sum()) / WEIGHT_ONE
    on = int(counts_on[0]) / denominator
    return RenderResult(flux, total, on, P * n, time.perf_counter() - t0)


def zeroed_accumulator(size: int):
    """A Dr.Jit ``UInt64`` array of ``size`` zeros, evaluated, to scatter into. Written by a
    parallel kernel (the zero is opaque, so it is not a literal): 1.7 ms for the paper camera's
    9.0e6 pixels on 2 cores, where materialising ``dr.zeros`` on the first scatter is a
    single-threaded memset of 4-7 ms on the caller's thread (``benchmarks/render.py``)."""
    import drjit as dr  # heavy: Mitsuba
    import mitsuba as mi  # heavy: Mitsuba

    image = mi.UInt64(dr.arange(mi.UInt32, size) * dr.opaque(mi.UInt32, 0))
    dr.eval(image)
    return image


def particle_z_order(table: np.ndarray, bits: int = 10) -> np.ndarray:
    """The order in which the fast kernel takes the particles: along a Z (Morton) curve of their
    lateral position (x_mm, y_mm quantised to 2^bits steps over the field's extent), so that
    particles traced one after the other light neighbouring sub-images and their atomic adds
    find the image's cache lines in cache. Only the order changes: a particle keeps its index,
    so its rays (and the image's bytes) are the same. Returns (P,) uint32."""
    P = len(table)
    code = np.zeros(P, dtype=np.uint64)
    for axis in (0, 1):
        v = np.asarray(table[:, axis], dtype=np.float64)
        lo, span = (float(v.min()), float(np.ptp(v))) if P else (0.0, 0.0)
        q = ((v - lo) * ((2**bits - 1) / span) if span > 0 else np.zeros(P)).astype(np.uint64)
        for b in range(bits):
            code |= ((q >> np.uint64(b)) & np.uint64(1)) << np.uint64(2 * b + axis)
    return np.argsort(code, kind="stable").astype(np.uint32)


def _fast_kernel(
    sensor, spec: RaySpec, image, parts, P: int, batch_rays: int, particle_order: np.ndarray
):
    """Scatter every ray into ``image`` and return the sum of what landed (a 1-element Dr.Jit
    ``UInt64``, unevaluated: the counts each lane scattered, added up): each particle gets
    ``lanes`` SIMD lanes that loop (``dr.while_loop``, one compiled loop) over its rays in the
    order of :func:`ld_ray_order`, 16 consecutive rays per packet per iteration; the particles
    are taken in ``particle_order`` (:func:`particle_z_order`). The particle's data is loaded
    once per lane, not once per ray; the launch size and its first particle are opaque, so one
    kernel serves every image of a run."""
    import drjit as dr  # heavy: Mitsuba
    import mitsuba as mi  # heavy: Mitsuba

    k0_all, k1_all, emitter, w_all = parts
    n = spec.n
    # the order is a permutation of each aligned block of min(n, 2^14) rays
    block = n if n < INTERLEAVE_BLOCK else INTERLEAVE_BLOCK
    if spec.sampling == "lowdiscrepancy":
        order = mi.UInt32(ld_ray_order(block))
        n_pad = -(-n // block) * block
    else:
        order, n_pad = None, n
    lanes = min(LANES_PER_PARTICLE, 16 * -(-n_pad // 16))  # a multiple of 16 (one packet)
    iters = -(-n_pad // lanes)
    sc0_all = fmix32(k1_all)  # the per-particle scrambles, once (integers: exact)
    sc1_all = fmix32(k1_all + mi.UInt32(WEYL_GOLDEN))
    p_order = mi.UInt32(particle_order)
    dr.eval(k0_all, sc0_all, sc1_all, w_all, p_order)
    per_batch = max(1, batch_rays // (iters * lanes))
    mode = getattr(dr.ReduceMode, SCATTER_MODE_NAME)
    landed = mi.UInt64(0)
    for p0 in range(0, P, per_batch):
        count = min(P, p0 + per_batch) - p0
        lane = dr.arange(mi.UInt32, count * lanes)
        # opaque: a Python int would be baked into the kernel and recompile it every image
        pid = dr.gather(mi.UInt32, p_order, lane // lanes + dr.opaque(mi.UInt32, p0))
        within = lane % lanes
        # packet-sized chunks: lane (chunk c, slot t) traces positions (c iters + i) 16 + t
        first = (within // 16) * (iters * 16) + within % 16
        args = [
            dr.gather(mi.UInt32, k0_all, pid),
            dr.gather(mi.UInt32, sc0_all, pid),
            dr.gather(mi.UInt32, sc1_all, pid),
            dr.gather(mi.Float, emitter.x, pid),
            dr.gather(mi.Float, emitter.y, pid),
            dr.gather(mi.Float, emitter.z, pid),
            dr.gather(mi.Float, emitter.half_size, pid),
        ]
        w = dr.gather(mi.UInt64, w_all, pid)

        def body(i, hits, first=first, args=args, w=w):
            pos = first + i * 16
            live = pos < n_pad
            if order is None:
                s = pos
            else:
                b = pos // block
                s = b * block + dr.gather(mi.UInt32, order, pos - b * block, live)
            flat, ok = ray_target(sensor, spec, s, *args, sobol=sobol_2)
            lands = ok & live & (s < n)
            # Local: a packet's lanes with the same target are added up first (in this order a
            # packet's 16 rays hit 2.5 pixels on average), then one atomic per distinct pixel:
            # 6-14 % faster than one atomic per lane (Direct), benchmarks/render.py
            dr.scatter_reduce(dr.ReduceOp.Add, image, w, flat, lands, mode=mode)
            return i + 1, dr.select(lands, hits + 1, hits)

        _, hits = _traced(
            dr.while_loop,
            state=(mi.UInt32(0), mi.UInt32(0)),
            cond=lambda i, hits: i < iters,
            body=body,
        )
        # evaluates the launch (the scatter is its side effect) and adds up its lanes' counts
        landed = landed + dr.sum(w * mi.UInt64(hits))
    return landed


def _traced(fn, *args, **kwargs):
    """``fn(*args, **kwargs)`` (a Dr.Jit symbolic construct, which runs Python to trace it),
    with a Ctrl-C or SIGTERM that arrives while it traces raised as itself: Dr.Jit wraps any
    exception of the traced function in a ``RuntimeError`` ("encountered an exception"), which
    turned an interrupted render into a traceback and exit 1 instead of exit 130 / 143."""
    try:
        return fn(*args, **kwargs)
    except RuntimeError as e:
        cause = e.__cause__
        if cause is not None and not isinstance(cause, Exception):  # KeyboardInterrupt, ...
            raise cause from None
        raise


def _reference_kernel(sensor, spec: RaySpec, image, parts, P: int, batch_rays: int) -> None:
    """The plain kernel (lfsim before issue 15): one lane per ray, ray s of a particle in order,
    its data gathered per ray, Mitsuba's ``sobol_2``. Kept to test the fast one against."""
    import drjit as dr  # heavy: Mitsuba
    import mitsuba as mi  # heavy: Mitsuba

    k0_all, k1_all, emitter, w_all = parts
    n = spec.n
    dr.eval(k0_all, k1_all)
    # Rays go out in blocks of B: consecutive blocks belong to different particles, so the two
    # (or more) threads, which take consecutive blocks, scatter into different parts of the
    # image. One particle's rays in a row made the threads fight over the same cache lines:
    # 83 M rays/s against 250 M rays/s interleaved (2 cores, paper camera, 2^16 rays).
    block = min(n, INTERLEAVE_BLOCK)
    blocks_per_particle = -(-n // block)
    per_batch = max(1, batch_rays // (blocks_per_particle * block))
    for p0 in range(0, P, per_batch):
        np_ = min(P, p0 + per_batch) - p0
        j = dr.arange(mi.UInt32, np_ * blocks_per_particle * block)
        blk = j // block
        local = blk % np_
        s = (blk // np_) * block + (j - blk * block)
        live = s < n  # the last block of a particle may be partly empty
        pid = local + dr.opaque(mi.UInt32, p0)
        k1 = dr.gather(mi.UInt32, k1_all, pid)
        flat, ok = ray_target(
            sensor,
            spec,
            s,
            dr.gather(mi.UInt32, k0_all, pid),
            fmix32(k1),
            fmix32(k1 + mi.UInt32(WEYL_GOLDEN)),
            dr.gather(mi.Float, emitter.x, pid),
            dr.gather(mi.Float, emitter.y, pid),
            dr.gather(mi.Float, emitter.z, pid),
            dr.gather(mi.Float, emitter.half_size, pid),
            sobol=mi.sobol_2,
        )
        w = dr.gather(mi.UInt64, w_all, pid)
        dr.scatter_reduce(dr.ReduceOp.Add, image, w, flat, ok & live, mode=dr.ReduceMode.Direct)
        dr.eval(image)


def render_ptracer(
    scene, table: np.ndarray, rays_per_particle: int = DEFAULT_RAYS, seed: int = 0
) -> RenderResult:
    """Mitsuba's built-in ``ptracer`` on the same scene (the cross-check of the fast kernel).

    ``ptracer`` splats flux x W x H per sample; the total number of samples is W H spp, so the
    image is divided by spp to get flux units. spp is chosen so that about ``rays_per_particle``
    rays leave each particle on average. Not bitwise reproducible (float32 splatting).
    """
    import mitsuba as mi  # heavy: Mitsuba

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


def render_analytic(cam, table: np.ndarray, threads: int | None = None) -> RenderResult:
    """The exact expectation (:func:`lfsim.renderers.analytic.render_image`, ``threads`` workers:
    default the CPUs), in the same form."""
    t0 = time.perf_counter()
    img, st = render_image(cam, table, threads=threads)
    return RenderResult(img, st.flux_total, st.flux_on_sensor, 0, time.perf_counter() - t0)


def normalise(image: np.ndarray) -> tuple[np.ndarray, float]:
    """Raw image in [0, 1] as float32: divided by its maximum. Returns (raw, raw_scale), where
    ``raw_scale`` is the flux per unit of raw value (1 for an empty image)."""
    peak = float(image.max()) if image.size else 0.0
    scale = peak if peak > 0 else 1.0
    # the float64 quotient rounded to float32 as it is stored: the bytes of
    # (image / scale).astype(float32) without its 72 MB float64 temporary (30 -> 15 ms on the
    # paper camera's image, a tenth of a render at C = 0.1)
    raw = np.empty(np.shape(image), dtype=np.float32)
    np.divide(image, scale, out=raw, casting="same_kind")
    return raw, scale
