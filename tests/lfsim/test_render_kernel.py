"""The fast forward kernel (issue 15) against the reference kernel it replaced: the same rays, so
the same bytes; its closed-form ``sobol_2`` against Mitsuba's; its ray order's locality."""

import numpy as np
import pytest

from lfsim.fields.particles import generate_particles
from lfsim.renderers.render import KERNELS, ld_ray_order, render_mitsuba, reverse_bits32
from lfsim.renderers.scene import load_scene
from tests.helpers import CONFIGS


@pytest.fixture(scope="module")
def tiny_scene():
    return load_scene(CONFIGS.parent / "scenes" / "tiny.xml")


def _pascal_np(s: np.ndarray) -> np.ndarray:
    """Unscrambled sobol_2 bits of index s, the plain way: XOR of v_k over the set bits k of s,
    v_0 = 2^31, v_{k+1} = v_k ^ (v_k >> 1) (Mitsuba's loop, in numpy)."""
    out = np.zeros_like(s)
    v = np.uint32(1 << 31)
    for k in range(32):
        out ^= np.where((s >> np.uint32(k)) & np.uint32(1), v, np.uint32(0)).astype(np.uint32)
        v ^= v >> np.uint32(1)
    return out


def test_sobol_2_closed_form_is_mitsubas_bit_for_bit(tiny_scene):  # (the scene sets a variant)
    import drjit as dr
    import mitsuba as mi

    from lfsim.renderers.render import sobol_2

    rng = np.random.default_rng(4)
    idx = np.concatenate(
        [np.arange(1 << 16), rng.integers(0, 1 << 32, 1 << 16, dtype=np.uint64)]
    ).astype(np.uint32)
    for scramble in (0, 0xFFFFFFFF, int(rng.integers(0, 1 << 32))):
        i, sc = mi.UInt32(idx), mi.UInt32(scramble)
        got = np.asarray(sobol_2(i, sc))
        want = np.asarray(mi.sobol_2(i, sc))
        assert got.tobytes() == want.tobytes(), scramble
    # and the bits themselves, against the definition
    i = mi.UInt32(idx)
    dr.eval(i)
    bits = np.asarray(sobol_2(i, mi.UInt32(0))).astype(np.float64) * 2.0**32
    ref = _pascal_np(idx).astype(np.float32).astype(np.float64)
    np.testing.assert_array_equal(bits, ref)


def test_reverse_bits32():
    rng = np.random.default_rng(1)
    x = rng.integers(0, 1 << 32, 1000, dtype=np.uint64).astype(np.uint32)
    want = np.array([int(f"{v:032b}"[::-1], 2) for v in x.tolist()], dtype=np.uint32)
    np.testing.assert_array_equal(reverse_bits32(x), want)


@pytest.mark.parametrize("m", [1 << 14, 1 << 8, 1000, 1])
def test_ld_ray_order_is_a_permutation(m):
    order = ld_ray_order(m)
    assert order.dtype == np.uint32 and order.shape == (m,)
    np.testing.assert_array_equal(np.sort(order), np.arange(m))


def test_ld_ray_order_keeps_a_packet_in_one_cell_for_every_scramble():
    """2^14 points of the (0, 2)-sequence: one per cell of the 128 x 128 grid (a (0, 14, 2)-net),
    so in Z order 16 consecutive rays fill a 4 x 4 block of cells: the top 5 bits of both
    coordinates agree. A particle's XOR scramble moves whole dyadic cells, so this holds for
    every particle."""
    s = ld_ray_order(1 << 14)
    u0 = reverse_bits32(s)
    u1 = reverse_bits32(_pascal_np(s))
    rng = np.random.default_rng(0)
    for sc0, sc1 in [(0, 0), *rng.integers(0, 1 << 32, (3, 2), dtype=np.uint64).tolist()]:
        a = ((u0 ^ np.uint32(sc0)) >> np.uint32(27)).reshape(-1, 16)
        b = ((u1 ^ np.uint32(sc1)) >> np.uint32(27)).reshape(-1, 16)
        assert (a == a[:, :1]).all() and (b == b[:, :1]).all()
    # and the identity order does not (the check can fail)
    ident = np.arange(1 << 14, dtype=np.uint32)
    a = (reverse_bits32(ident) >> np.uint32(27)).reshape(-1, 16)
    assert not (a == a[:, :1]).all()


@pytest.mark.parametrize(
    "n, sampling, crop",
    [
        (4096, "lowdiscrepancy", None),  # the default sampler, 8 x 8 strata
        (1000, "lowdiscrepancy", None),  # n not a power of 2: a partial Z-order block
        ((1 << 14) + 100, "lowdiscrepancy", None),  # a second, partial block of 2^14
        (256, "lowdiscrepancy", None),  # the golden shard's setting
        (2000, "stratified", None),
        (1500, "independent", None),
        (4096, "lowdiscrepancy", (10, 20, 50, 60)),
    ],
)
def test_fast_kernel_gives_the_reference_bytes(tiny_scene, tiny_cfg, n, sampling, crop):
    table = generate_particles(tiny_cfg, 1.0, 3)
    ref = render_mitsuba(
        tiny_scene, table, n, seed=7, sampling=sampling, crop=crop, kernel="reference"
    )
    fast = render_mitsuba(tiny_scene, table, n, seed=7, sampling=sampling, crop=crop)
    assert ref.image.sum() > 0
    assert fast.image.tobytes() == ref.image.tobytes()
    assert (fast.flux_total, fast.flux_on_sensor, fast.rays) == (
        ref.flux_total, ref.flux_on_sensor, ref.rays,
    )  # fmt: skip
    # many small launches (the last one partial) give the same bytes too
    small = render_mitsuba(
        tiny_scene, table, n, seed=7, sampling=sampling, crop=crop, batch_rays=3 * n
    )
    assert small.image.tobytes() == ref.image.tobytes()


def test_fast_kernel_gives_the_reference_bytes_misaligned():
    from lfsim.camera.load import load_config

    cfg = load_config(CONFIGS / "tiny-misaligned.toml")
    scene = load_scene(cfg)
    table = generate_particles(cfg, 1.0, 5)
    ref = render_mitsuba(scene, table, 4096, seed=2, kernel="reference")
    fast = render_mitsuba(scene, table, 4096, seed=2)
    assert ref.image.sum() > 0 and fast.image.tobytes() == ref.image.tobytes()


def test_empty_field_and_bad_kernel(tiny_scene):
    for kernel in KERNELS:
        res = render_mitsuba(tiny_scene, np.zeros((0, 5)), 1000, seed=1, kernel=kernel)
        assert res.image.shape == (201, 201) and res.image.sum() == 0
    with pytest.raises(ValueError, match="kernel"):
        render_mitsuba(tiny_scene, np.zeros((0, 5)), 1000, kernel="fastest")


def test_image_is_an_ordinary_array(tiny_scene, tiny_cfg):
    """The image lives in Dr.Jit's memory: it must outlive the render and be writable."""
    import gc

    table = generate_particles(tiny_cfg, 0.5, 3)
    a = render_mitsuba(tiny_scene, table, 1024, seed=1).image
    keep = a.copy()
    for s in range(3):  # later renders must not reuse its memory
        render_mitsuba(tiny_scene, table, 1024, seed=s + 2)
        gc.collect()
    np.testing.assert_array_equal(a, keep)
    assert a.flags.writeable and a.dtype == np.float64
    a[0, 0] += 1.0


def test_particle_z_order(tiny_cfg):
    """A permutation; neighbours in it are near each other: over n points spread uniformly on a
    square, a Z curve's mean step is O(1/sqrt(n)) of the side (~0.03 at n = 4096), a random
    order's ~0.52 of it."""
    from lfsim.renderers.render import particle_z_order

    rng = np.random.default_rng(2)
    table = np.column_stack([rng.uniform(-5, 5, (4096, 2)), np.zeros((4096, 3))])
    order = particle_z_order(table)
    assert order.dtype == np.uint32
    np.testing.assert_array_equal(np.sort(order), np.arange(len(table)))
    z_step = np.linalg.norm(np.diff(table[order, :2], axis=0), axis=1).mean() / 10
    table_step = np.linalg.norm(np.diff(table[:, :2], axis=0), axis=1).mean() / 10
    assert table_step == pytest.approx(0.52, abs=0.03)
    assert z_step < 0.1 * table_step
    small = generate_particles(tiny_cfg, 1.0, 3)
    for t in (np.zeros((0, 5)), small[:1], np.repeat(small[:1], 3, axis=0), small):
        np.testing.assert_array_equal(np.sort(particle_z_order(t)), np.arange(len(t)))


@pytest.mark.parametrize("signal_error", ["KeyboardInterrupt", "Terminated"])
def test_a_signal_while_the_loop_is_traced_comes_out_as_itself(tiny_scene, tiny_cfg, monkeypatch,
                                                              signal_error):  # fmt: skip
    """Ctrl-C or SIGTERM arriving while Dr.Jit traces the fast kernel's loop (Python runs the
    body then): Dr.Jit wraps whatever the body raised in a RuntimeError, which made an
    interrupted render exit 1 with a traceback instead of 130 / 143 (seen in the signal test of
    test_reliability, ~1 run in 10)."""
    from lfsim.common.errors import Terminated
    from lfsim.renderers import render

    error = KeyboardInterrupt if signal_error == "KeyboardInterrupt" else Terminated

    def interrupted(*args, **kwargs):
        raise error()

    monkeypatch.setattr(render, "ray_target", interrupted)
    with pytest.raises(error):
        render_mitsuba(tiny_scene, generate_particles(tiny_cfg, 0.5, 3), 1024, seed=1)
    # and an ordinary error in the body stays Dr.Jit's RuntimeError, its cause kept
    def broken(*args, **kwargs):
        raise ValueError("a bug")

    monkeypatch.setattr(render, "ray_target", broken)
    with pytest.raises(RuntimeError) as info:
        render_mitsuba(tiny_scene, generate_particles(tiny_cfg, 0.5, 3), 1024, seed=1)
    assert isinstance(info.value.__cause__, ValueError)
