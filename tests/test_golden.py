"""The golden shards in tests/data/golden/: reading (lfsim.data.shards, lftrain.data.shards) and decoding
(lftrain.data.decode) tested against checked-in files and values, without rendering; and a re-render
of the same samples compared with the stored images.

The data (about 100 kB, tests/data/README.md): two shards of the tiny camera, three samples each
(seed 7, concentrations 0.2, 0.4, 0.6 ppm), one from the Mitsuba renderer (256 rays per particle,
``llvm_ad_mono``) and one from the analytic renderer, each with the ``run.toml`` that
``lfsim render`` wrote beside it; and ``expected.json``: the sha256 of every file and of every
dataset's bytes, the metadata, the particle tables, and the decoded views of every sample (sha256,
sums, the central view).

**Regenerating** (after a deliberate change of the shard format, the renderers or the decoder)::

    .venv/bin/python -m pytest -q -p no:cacheprovider tests/test_golden.py --regenerate-golden
    # or: LFSIM_REGENERATE_GOLDEN=1 .venv/bin/python -m pytest -q tests/test_golden.py

renders both shards again with ``python -m lfsim render`` (the commands are in ``GOLDEN``),
rewrites tests/data/golden/ and expected.json, then runs every test against the new files.
Without the switch no test writes into tests/data. Review the diff of expected.json before
committing: it says what changed.
"""

from __future__ import annotations

import hashlib
import json
import shutil

import numpy as np
import pytest

from lfsim.camera.load import load_config
from lfsim.camera.optics import Camera
from lfsim.data.dataset import load_run
from lfsim.data.shards import open_shard, verify_shard
from tests.helpers import CONFIGS, DATA

GOLDEN_DIR = DATA / "golden"
EXPECTED = GOLDEN_DIR / "expected.json"
SHARD = "shard-00000.h5"
#: what each golden shard is made with: ``lfsim render`` arguments after ``--out``
GOLDEN = {
    "mitsuba": [
        "--config", str(CONFIGS / "tiny.toml"), "--count", "3", "--samples-per-shard", "3",
        "--seed", "7", "--rays", "256", "--variant", "llvm_ad_mono", "--quiet",
    ],
    "analytic": [
        "--config", str(CONFIGS / "tiny.toml"), "--count", "3", "--samples-per-shard", "3",
        "--seed", "7", "--renderer", "analytic", "--quiet",
    ],
}  # fmt: skip
RENDERERS = tuple(GOLDEN)


def _sha(a: np.ndarray | bytes) -> str:
    data = a if isinstance(a, bytes) else np.ascontiguousarray(a).tobytes()
    return hashlib.sha256(data).hexdigest()


def _decoder(cfg):
    """The decoder the golden views are made with: the volume's lenses, all views, bilinear."""
    from lftrain.data.decode import SubimageGrid, decoder_for, volume_crop

    return decoder_for(SubimageGrid.from_camera(Camera.from_config(cfg)), volume_crop(cfg))


def _describe(folder) -> dict:
    """expected.json's entry for one golden folder, computed from the files in it."""
    path = folder / SHARD
    cfg, _run = load_run(folder)
    dec = _decoder(cfg)
    with open_shard(path) as r:
        entry = {
            "file_sha256": _sha(path.read_bytes()),
            "run_toml_sha256": _sha((folder / "run.toml").read_bytes()),
            "format": r.format,
            "schema_version": r.schema_version,
            "config_toml_sha256": _sha(r.config_toml.encode()),
            "root_attrs": r.root_attrs,
            "ids": r.ids(),
            "samples": [],
        }
        for s in r:
            views = dec(s.raw)
            c = views.shape[0] // 2
            entry["samples"].append(
                {
                    "id": s.id,
                    "seed": s.seed,
                    "concentration_ppm": s.concentration_ppm,
                    "renderer": s.renderer,
                    "rays_per_particle": s.rays_per_particle,
                    "attrs": s.attrs,
                    "raw": {
                        "shape": list(s.raw.shape),
                        "dtype": str(s.raw.dtype),
                        "sha256": _sha(s.raw),
                        "sum": float(s.raw.sum(dtype=np.float64)),
                        "max": float(s.raw.max()),
                        "argmax": [int(i) for i in np.unravel_index(s.raw.argmax(), s.raw.shape)],
                    },
                    "particles": {
                        "shape": list(s.particles.shape),
                        "dtype": str(s.particles.dtype),
                        "sha256": _sha(s.particles),
                        # float32 values are exact in JSON's float64
                        "table": s.particles.astype(np.float64).tolist(),
                    },
                    "views": {
                        "shape": list(views.shape),
                        "sha256": _sha(views),
                        "sum": float(views.sum(dtype=np.float64)),
                        "view_sums": views.sum(axis=(1, 2), dtype=np.float64).tolist(),
                        "central_view_index": c,
                        "central_view": views[c].astype(np.float64).tolist(),
                    },
                }
            )
    return entry


def _regenerate(tmp_path) -> None:
    from lfsim.cli import main as lfsim_main

    expected = {
        "about": "tests/test_golden.py: values of the golden shards; regenerate with "
        "pytest tests/test_golden.py --regenerate-golden",
        "commands": {k: ["lfsim", "render", "--out", "DIR", *v] for k, v in GOLDEN.items()},
        "shards": {},
    }
    for renderer, argv in GOLDEN.items():
        out = tmp_path / renderer
        assert lfsim_main(["render", "--out", str(out), *argv]) == 0
        dest = GOLDEN_DIR / renderer
        dest.mkdir(parents=True, exist_ok=True)
        for name in (SHARD, "run.toml"):
            shutil.copyfile(out / name, dest / name)
        expected["shards"][renderer] = _describe(dest)
    text = json.dumps(expected, indent=1, sort_keys=True) + "\n"
    # paths in the commands relative to the repository, so the file does not name this machine
    EXPECTED.write_text(text.replace(str(CONFIGS) + "/", "configs/"))


@pytest.fixture(scope="module")
def expected(regenerate_golden, tmp_path_factory) -> dict:
    if regenerate_golden:
        _regenerate(tmp_path_factory.mktemp("golden"))
    return json.loads(EXPECTED.read_text())


@pytest.fixture(scope="module")
def tiny_cfg_golden():
    return load_config(CONFIGS / "tiny.toml")


# --------------------------------------------------------------------------------------------
# the files


def test_golden_data_is_small_and_complete(expected):
    files = sorted(p for p in GOLDEN_DIR.rglob("*") if p.is_file())
    names = {p.relative_to(GOLDEN_DIR).as_posix() for p in files}
    want = {"expected.json"} | {f"{r}/{n}" for r in RENDERERS for n in (SHARD, "run.toml")}
    assert names == want
    assert sum(p.stat().st_size for p in files) <= 1_000_000  # issue 14: at most 1 MB
    assert set(expected["shards"]) == set(RENDERERS)


@pytest.mark.parametrize("renderer", RENDERERS)
def test_golden_files_unchanged(expected, renderer):
    """The checked-in files are the ones expected.json describes (nothing edited them)."""
    e = expected["shards"][renderer]
    assert _sha((GOLDEN_DIR / renderer / SHARD).read_bytes()) == e["file_sha256"]
    assert _sha((GOLDEN_DIR / renderer / "run.toml").read_bytes()) == e["run_toml_sha256"]


# --------------------------------------------------------------------------------------------
# reading


@pytest.mark.parametrize("renderer", RENDERERS)
def test_lfsim_reads_golden_shard(expected, renderer):
    e = expected["shards"][renderer]
    path = GOLDEN_DIR / renderer / SHARD
    verify_shard(path, expected_ids=e["ids"])
    with open_shard(path) as r:
        assert r.format == e["format"] == "hdf5"
        assert r.schema_version == e["schema_version"] == 1
        assert _sha(r.config_toml.encode()) == e["config_toml_sha256"]
        assert r.root_attrs == e["root_attrs"]
        assert r.ids() == e["ids"] == [0, 1, 2]
        for want in e["samples"]:
            s = r.read(want["id"])
            assert (s.seed, s.concentration_ppm, s.renderer, s.rays_per_particle) == (
                want["seed"], want["concentration_ppm"], want["renderer"], want["rays_per_particle"],
            )  # fmt: skip
            assert s.attrs == want["attrs"]
            assert {k: type(v) for k, v in s.attrs.items()} == {
                k: type(v) for k, v in want["attrs"].items()
            }
            assert list(s.raw.shape) == want["raw"]["shape"]
            assert str(s.raw.dtype) == want["raw"]["dtype"] == "float32"
            assert _sha(s.raw) == want["raw"]["sha256"]
            assert float(s.raw.max()) == want["raw"]["max"] == 1.0
            idx = np.unravel_index(s.raw.argmax(), s.raw.shape)
            assert [int(i) for i in idx] == want["raw"]["argmax"]
            # float64 accumulation of float32 values: the order is numpy's, so allow rounding
            assert float(s.raw.sum(dtype=np.float64)) == pytest.approx(want["raw"]["sum"], rel=1e-12)
            assert str(s.particles.dtype) == want["particles"]["dtype"] == "float32"
            assert _sha(s.particles) == want["particles"]["sha256"]
            np.testing.assert_array_equal(
                s.particles, np.asarray(want["particles"]["table"], dtype=np.float32).reshape(
                    want["particles"]["shape"]
                ),
            )


@pytest.mark.parametrize("renderer", RENDERERS)
def test_lfsim_golden_config_and_run(tiny_cfg_golden, renderer):
    """The shard's embedded config and run.toml are the tiny config and the recorded run."""
    from lftrain.data.shards import config_from_toml

    folder = GOLDEN_DIR / renderer
    cfg, run = load_run(folder)
    assert cfg == tiny_cfg_golden
    with open_shard(folder / SHARD) as r:
        assert config_from_toml(r.config_toml, "golden") == tiny_cfg_golden
        assert r.root_attrs["master_seed"] == run.seed == 7
    assert run.renderer == renderer
    assert (run.count, run.samples_per_shard) == (3, 3)
    if renderer == "mitsuba":
        assert (run.rays_per_particle, run.sampling) == (256, "lowdiscrepancy")


@pytest.mark.parametrize("renderer", RENDERERS)
def test_lftrain_reads_golden_shard(expected, renderer):
    from lftrain.data.shards import read_raw, shard_files

    folder = GOLDEN_DIR / renderer
    assert shard_files(folder) == [folder / SHARD]
    for want in expected["shards"][renderer]["samples"]:
        got = read_raw(folder / SHARD, want["id"])
        assert _sha(got.raw) == want["raw"]["sha256"]
        assert got.sample is not None and got.sample.seed == want["seed"]
        assert got.config_toml is not None
        assert _sha(got.config_toml.encode()) == expected["shards"][renderer]["config_toml_sha256"]


# --------------------------------------------------------------------------------------------
# decoding


@pytest.mark.parametrize("renderer", RENDERERS)
def test_decode_golden_shard(expected, tiny_cfg_golden, renderer):
    """numpy decoding is exact: per-element float32 multiplies and adds, correctly rounded on
    every CPU whatever the SIMD width, so the views' bytes are compared."""
    dec = _decoder(tiny_cfg_golden)
    with open_shard(GOLDEN_DIR / renderer / SHARD) as r:
        for want in expected["shards"][renderer]["samples"]:
            views = dec(r.read(want["id"]).raw)
            w = want["views"]
            assert list(views.shape) == w["shape"]
            assert views.dtype == np.float32
            np.testing.assert_array_equal(
                views[w["central_view_index"]], np.asarray(w["central_view"], dtype=np.float32)
            )
            assert _sha(views) == w["sha256"]
            np.testing.assert_allclose(
                views.sum(axis=(1, 2), dtype=np.float64), w["view_sums"], rtol=1e-12, atol=1e-12
            )
            assert float(views.sum(dtype=np.float64)) == pytest.approx(w["sum"], rel=1e-12)


@pytest.mark.parametrize("renderer", RENDERERS)
def test_decode_golden_shard_torch(expected, tiny_cfg_golden, renderer):
    """The torch path gives the numpy views up to float32 rounding (it may fuse or reorder)."""
    import torch

    dec = _decoder(tiny_cfg_golden)
    with open_shard(GOLDEN_DIR / renderer / SHARD) as r:
        for want in expected["shards"][renderer]["samples"]:
            raw = torch.from_numpy(r.read(want["id"]).raw)
            views = dec.torch(raw).numpy()
            w = want["views"]
            assert list(views.shape) == w["shape"]
            np.testing.assert_allclose(
                views[w["central_view_index"]], w["central_view"], rtol=0, atol=1e-6
            )
            np.testing.assert_allclose(
                views.sum(axis=(1, 2), dtype=np.float64), w["view_sums"], rtol=1e-5, atol=1e-5
            )


# --------------------------------------------------------------------------------------------
# rendering again


@pytest.mark.parametrize("renderer", RENDERERS)
def test_rerender_golden_samples(expected, renderer):
    """The same seed and settings render the stored samples again.

    Everything that is not floating-point rendering is compared exactly: the particle tables
    (numpy's generator, bit-stable across platforms for a given SeedSequence), seeds,
    concentrations, renderer, rays and string/int attrs. The images are bit-identical on the
    machine that made them, but not necessarily on another CPU:

    * analytic: float64 numpy math whose transcendental functions may use other SIMD kernels
      (SVML on AVX-512) and differ in the last float64 bit; after the cast to float32 and the
      normalisation that moves a pixel by at most one float32 ulp of 1.0 (2**-23), so 2 ulps.
    * mitsuba: LLVM JIT code for another CPU may contract to FMA or change the vector width, so
      each ray's float32 arithmetic differs by a few ulps; a ray whose hit lies within that of
      a pixel edge lands in the neighbour pixel and moves its whole weight. That is rare (about
      1e-6 of the rays), so: the flux images (raw * raw_scale, which also absorbs a change of the
      normalising peak, itself a pixel) agree to 1e-5 of the peak at all but 0.2% of the pixels,
      and the totals, which a move between pixels keeps, to 1e-4.
    """
    from lfsim.data.dataset import SampleRenderer

    folder = GOLDEN_DIR / renderer
    cfg, run = load_run(folder)
    variant = "llvm_ad_mono" if renderer == "mitsuba" else None
    if variant:
        pytest.importorskip("mitsuba")
    sr = SampleRenderer(cfg, run, variant=variant)
    with open_shard(folder / SHARD) as r:
        for sid in r.ids():
            old = r.read(sid)
            new = sr.sample(sid)
            # not rendering: exact
            np.testing.assert_array_equal(new.particles, old.particles)
            assert new.particles.dtype == old.particles.dtype
            assert (new.id, new.seed, new.concentration_ppm, new.renderer) == (
                old.id, old.seed, old.concentration_ppm, old.renderer,
            )  # fmt: skip
            assert new.rays_per_particle == old.rays_per_particle
            assert set(new.attrs) == set(old.attrs)
            for k in ("diffraction_nm", "noise_kind"):
                assert new.attrs[k] == old.attrs[k]
            assert new.raw.shape == old.raw.shape and new.raw.dtype == old.raw.dtype
            # rendering: tight tolerances (docstring)
            f_new = new.raw.astype(np.float64) * new.attrs["raw_scale"]
            f_old = old.raw.astype(np.float64) * old.attrs["raw_scale"]
            peak = old.attrs["raw_scale"]
            for k in ("flux_total", "flux_on_sensor"):
                assert new.attrs[k] == pytest.approx(old.attrs[k], rel=1e-4 if variant else 1e-12)
            if variant:
                off = np.abs(f_new - f_old) > 1e-5 * peak
                assert off.mean() <= 2e-3, f"sample {sid}: {off.sum()} pixels differ"
                # a ray moved to a neighbour pixel keeps the total: rounding only
                assert f_new.sum() == pytest.approx(f_old.sum(), rel=1e-4)
            else:
                np.testing.assert_allclose(new.raw, old.raw, rtol=0, atol=2 * 2.0**-23)
                assert new.attrs["raw_scale"] == pytest.approx(peak, rel=1e-12)
