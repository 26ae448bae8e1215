"""The analytic tracer's worker processes (``render_image(threads > 1)`` on an aligned MLA,
issue 15, :mod:`lfsim.renderers.forkpool`): each adds the light of one band of rows, so the image and the
stats must be the same bytes as with one worker; a worker that fails or dies is reported, never
a silent hole in the image, and its set of workers is ended; :func:`lfsim.renderers.forkpool.close`
leaves nothing running."""

import dataclasses
import os
import signal

import numpy as np
import pytest

from lfsim.camera.load import load_config
from lfsim.camera.optics import Camera
from lfsim.renderers import analytic, forkpool
from tests.helpers import CONFIGS

pytestmark = pytest.mark.skipif(not hasattr(os, "fork"), reason="needs os.fork")


def _camera(pixels=None, **mla):
    cfg = load_config(CONFIGS / "tiny.toml")
    if pixels:  # 191^2 px (1.05 mm) under the 1.1 mm MLA: the outer sub-images leave it
        cfg = dataclasses.replace(cfg, sensor=dataclasses.replace(cfg.sensor, pixels=pixels))
    if mla:
        cfg = dataclasses.replace(cfg, mla=dataclasses.replace(cfg.mla, **mla))
    return Camera.from_config(cfg)


def _field(cam: Camera, n: int, seed: int, spread: float = 1.2) -> np.ndarray:
    """n particles out to ``spread`` x the lens array's half-width (light leaving the sensor
    and the MLA: blocks that reach no band), over the whole depth range, exact focus too."""
    rng = np.random.default_rng(seed)
    half = 0.5 * cam.mla_pitch * cam.lenses[0]
    z = rng.uniform(-3.55, 3.55, n)
    z[rng.random(n) < 0.1] = 0.0
    return np.column_stack(
        [
            rng.uniform(-spread * half, spread * half, (n, 2)),
            z,
            rng.choice([0.0, 0.010, 0.020], n),
            rng.uniform(0.5, 2.0, n),
        ]
    )


# chunk 4: blocks of 16 particles, so that 300 particles make 19 blocks: every worker count
# below takes the band path (>= BANDS_MIN_BLOCKS per worker)
CHUNK = 4


@pytest.mark.parametrize("offset_um", [(0.0, 0.0), (13.0, -7.0)])
def test_workers_give_the_bytes_of_one(offset_um):
    cam = _camera(pixels=(191, 191), offset_um=offset_um)
    table = _field(cam, 300, 1)
    ref, ref_stats = analytic.render_image(cam, table, chunk=CHUNK, threads=1)
    assert ref_stats.flux_off_sensor > 0 and ref_stats.flux_off_mla > 0
    for workers in (2, 3, 5):
        assert len(range(0, 300, 4 * CHUNK)) >= analytic.BANDS_MIN_BLOCKS * workers
        img, stats = analytic.render_image(cam, table, chunk=CHUNK, threads=workers)
        assert img.tobytes() == ref.tobytes(), workers
        assert stats == ref_stats, workers
        assert img.flags.writeable and img.shape == ref.shape


def test_row_bounds_hold_every_particles_light():
    """The band a block is computed for comes from _row_bounds: every row a particle's light
    reaches must lie inside its bound (else a band would miss light)."""
    cam = _camera(offset_um=(5.0, 11.0))
    table = _field(cam, 200, 2, spread=1.0)
    lo, hi = analytic._row_bounds(cam, table)
    for i, row in enumerate(table):
        c = analytic.contributions(cam, row[None, :])
        rows = c.row[c.value > 0]
        if rows.size:
            assert lo[i] <= rows.min() and rows.max() <= hi[i], i
    # and the bound is not vacuous: a few lenses' worth of rows, not the sensor
    assert np.median(hi - lo) < 0.5 * cam.pixels[1]


def test_a_field_that_misses_the_sensor_keeps_its_stats():
    """Blocks that reach no band (all their light off the sensor) still count in the stats."""
    cam = _camera()
    table = _field(cam, 300, 3, spread=3.0)
    ref, ref_stats = analytic.render_image(cam, table, chunk=CHUNK, threads=1)
    img, stats = analytic.render_image(cam, table, chunk=CHUNK, threads=2)
    assert img.tobytes() == ref.tobytes() and stats == ref_stats
    assert ref_stats.flux_off_sensor + ref_stats.flux_off_mla > 0.5 * ref_stats.flux_total


def _children_of_this_process() -> set[int]:
    try:
        with open(f"/proc/{os.getpid()}/task/{os.getpid()}/children") as f:
            text = f.read()
    except OSError:
        return set()
    return {int(p) for p in text.split()}


def _fail_pairs(monkeypatch, in_worker: bool, fail) -> set[int]:
    """Make ``_AlignedField.pairs`` call ``fail()`` in the forked workers (``in_worker``) or in
    the caller only; the workers are ended first, so that those forked next see the patch.
    Returns the child processes there were before."""
    parent = os.getpid()
    real = analytic._AlignedField

    class Failing(real):
        def pairs(self, p0, p1):
            if (os.getpid() != parent) == in_worker:
                fail()
            return super().pairs(p0, p1)

    forkpool.close()
    before = _children_of_this_process()
    monkeypatch.setattr(analytic, "_AlignedField", Failing)
    return before


@pytest.mark.parametrize("how", ["raises", "dies"])
def test_a_failing_worker_is_reported_and_nothing_is_left(monkeypatch, how):
    cam = _camera()
    table = _field(cam, 300, 4)
    real = analytic._AlignedField

    def fail():
        if how == "raises":
            raise ValueError("boom in the worker")
        os.kill(os.getpid(), signal.SIGKILL)

    before = _fail_pairs(monkeypatch, True, fail)
    want = "failed: ValueError: boom in the worker" if how == "raises" else r"died \(signal 9\)"
    with pytest.raises(RuntimeError, match=r"worker for rows \d+\.\.\d+: worker 0 " + want):
        analytic.render_image(cam, table, chunk=CHUNK, threads=2)
    assert _children_of_this_process() == before  # the failed set was ended
    # and the next image is whole again, from a fresh set of workers
    monkeypatch.setattr(analytic, "_AlignedField", real)
    ref, _ = analytic.render_image(cam, table, chunk=CHUNK, threads=1)
    img, _ = analytic.render_image(cam, table, chunk=CHUNK, threads=2)
    assert img.tobytes() == ref.tobytes()
    assert len(_children_of_this_process() - before) == 1  # kept for the next call
    forkpool.close()
    assert _children_of_this_process() == before


def test_a_failure_in_the_caller_reaps_the_workers(monkeypatch):
    cam = _camera()
    table = _field(cam, 300, 5)

    def interrupt():
        raise KeyboardInterrupt  # as Ctrl-C would, in the caller's own band

    before = _fail_pairs(monkeypatch, False, interrupt)
    with pytest.raises(KeyboardInterrupt):
        analytic.render_image(cam, table, chunk=CHUNK, threads=3)
    # the workers may still be busy or hold a half-read reply: the set is ended
    assert _children_of_this_process() == before


def test_few_blocks_and_a_rotated_mla_stay_in_one_process(monkeypatch):
    def no_fork():
        raise AssertionError("forked")

    monkeypatch.setattr(os, "fork", no_fork)
    cam = _camera()
    small = _field(cam, 20, 6)  # 2 blocks of 16: fewer than BANDS_MIN_BLOCKS per worker
    analytic.render_image(cam, small, chunk=CHUNK, threads=2)
    cfg = load_config(CONFIGS / "tiny-misaligned.toml")
    rot = Camera.from_config(cfg)
    assert rot.mla_rotation != 0.0
    a, _ = analytic.render_image(rot, _field(rot, 40, 7), chunk=CHUNK, threads=2)
    b, _ = analytic.render_image(rot, _field(rot, 40, 7), chunk=CHUNK, threads=1)
    assert a.tobytes() == b.tobytes()


def test_workers_are_kept_between_images_and_a_dead_one_is_replaced():
    cam = _camera()
    table = _field(cam, 300, 8)
    ref, _ = analytic.render_image(cam, table, chunk=CHUNK, threads=1)
    forkpool.close()
    before = _children_of_this_process()
    analytic.render_image(cam, table, chunk=CHUNK, threads=3)
    first = _children_of_this_process() - before
    assert len(first) == 2
    img, _ = analytic.render_image(cam, table, chunk=CHUNK, threads=3)
    assert _children_of_this_process() - before == first and img.tobytes() == ref.tobytes()
    # one killed between two images (OOM killer, a stray kill): the next image forks anew
    victim = sorted(first)[0]
    os.kill(victim, signal.SIGKILL)
    img, _ = analytic.render_image(cam, table, chunk=CHUNK, threads=3)
    assert img.tobytes() == ref.tobytes()
    now = _children_of_this_process() - before
    assert len(now) == 2 and victim not in now
    forkpool.close()
    assert _children_of_this_process() == before


def test_a_worker_keeps_no_inherited_descriptor():
    """A kept worker must not hold another program's pipe open (its reader would never see the
    end): it closes what it inherited but its own pipes and the standard streams."""
    r, w = os.pipe()
    try:
        forkpool.close()
        pool = forkpool.workers(1, 4096)
        try:
            pid = pool.procs[0][0]
            fds = set(os.listdir(f"/proc/{pid}/fd"))
            deadline = 50
            while str(w) in fds and deadline:  # the worker closes them as it starts
                import time

                time.sleep(0.02)
                deadline -= 1
                fds = set(os.listdir(f"/proc/{pid}/fd"))
            assert str(w) not in fds and str(r) not in fds
            assert len(fds) <= 5  # 0, 1, 2 and its two pipes
        finally:
            forkpool.release()
    finally:
        os.close(r)
        os.close(w)
        forkpool.close()
