"""Shards: bitwise round trips in both formats, atomic writes, verification, compression
fallback, and readers that survive close/reopen, pickling, fork and spawn."""

import multiprocessing
import os
import pickle
import sys

import h5py
import numpy as np
import pytest

from lfsim.data import shards
from lfsim.data.noise import NoiseSpec
from lfsim.data.shards import (
    PARTICLE_COLUMNS,
    SINGLE_SCHEMA_VERSION,
    CorruptShardError,
    MissingFilterError,
    Sample,
    compression,
    open_shard,
    verify_shard,
    write_shard,
)
from lfsim.fields.particles import COLUMNS

FORMATS = ["hdf5", "exr"]
EXT = {"hdf5": ".h5", "exr": ".exr"}
SHAPE = (37, 53)  # odd, non-square: catches transposes
CONFIG = 'name = "tiny"\n# µm and ü survive: UTF-8\n\n[sensor]\npixel_um = 5.5\n'


def make_sample(sid: int, n_particles: int, *, renderer="mitsuba", shape=SHAPE) -> Sample:
    g = np.random.default_rng(1000 + sid)
    raw = np.zeros(shape, np.float32)
    idx = g.integers(0, raw.size, raw.size // 5)
    raw.flat[idx] = g.random(idx.size, dtype=np.float32)
    raw.flat[:4] = [1.0, 0.0, np.float32(1e-40), np.nextafter(np.float32(1), np.float32(0))]
    particles = np.column_stack(
        [g.uniform(-7, 7, (n_particles, 3)), np.full(n_particles, 0.01), g.random(n_particles)]
    )
    attrs = {"raw_scale": 0.123456789012345, "note": "µ-test", "chunk": 3}
    attrs.update(NoiseSpec.parse("camera:read_noise_e=3").to_attrs())
    return Sample(
        id=sid,
        raw=raw,
        particles=particles,  # float64 in: stored as float32
        seed=2**40 + sid,  # beyond int32: EXR's own int attributes would wrap
        concentration_ppm=0.1 * (sid % 10 + 1),  # not a float32 value
        renderer=renderer,
        rays_per_particle=0 if renderer == "analytic" else 4096,
        attrs=attrs,
    )


@pytest.fixture
def samples():
    return [make_sample(17, 50), make_sample(3, 0), make_sample(250, 1, renderer="analytic")]


def shard_path(tmp_path, fmt, name="shard"):
    return tmp_path / f"{name}{EXT[fmt]}"


# --------------------------------------------------------------------------------------------
# Sample


def test_particle_columns_match_the_generator():
    assert PARTICLE_COLUMNS == COLUMNS


def test_sample_normalises_arrays_and_compares_bitwise():
    s = make_sample(1, 4)
    assert s.raw.dtype == np.float32 and s.particles.dtype == np.float32
    assert s.raw.flags.c_contiguous and s.particles.shape == (4, 5)
    assert s == make_sample(1, 4)
    raw = s.raw.copy()
    raw[5, 5] = np.nextafter(raw[5, 5], np.float32(2))
    assert s != Sample(**{**s.__dict__, "raw": raw})
    assert s != Sample(**{**s.__dict__, "attrs": {}})


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"id": -1}, "id"),
        ({"id": 1.0}, "id"),
        ({"raw": np.zeros(10, np.float32)}, "raw"),
        ({"raw": np.zeros((0, 4), np.float32)}, "raw"),
        ({"raw": np.zeros((4, 4), np.uint16)}, "raw"),
        ({"particles": np.zeros((3, 4))}, "particles"),
        ({"seed": -1}, "seed"),
        ({"concentration_ppm": float("nan")}, "concentration_ppm"),
        ({"renderer": "blender"}, "renderer"),
        ({"renderer": "analytic", "rays_per_particle": 10}, "rays_per_particle"),
        ({"attrs": {"seed": 1}}, "reserved"),
        ({"attrs": {"flag": True}}, "flag"),
        ({"attrs": {"v": [1, 2]}}, "'v'"),
        ({"attrs": {"a b": 1}}, "a b"),
    ],
)
def test_sample_rejects_bad_fields(change, match):
    fields = {**make_sample(1, 2).__dict__, **change}
    with pytest.raises(ValueError, match=match):
        Sample(**fields)


# --------------------------------------------------------------------------------------------
# round trips


@pytest.mark.parametrize("fmt", FORMATS)
def test_round_trip_is_bitwise(tmp_path, samples, fmt):
    path = shard_path(tmp_path, fmt)
    write_shard(
        path, samples, config_toml=CONFIG, fmt=fmt, root_attrs={"run": "r1", "shard_index": 2}
    )
    with open_shard(path) as r:
        assert r.format == fmt
        assert r.schema_version == SINGLE_SCHEMA_VERSION == 1  # no pairs: version 1 as ever
        assert r.config_toml == CONFIG
        assert r.root_attrs == {"run": "r1", "shard_index": 2}
        assert r.ids() == [3, 17, 250] and len(r) == 3 and 17 in r and 4 not in r
        for s in samples:
            got = r.read(s.id)
            assert got == s
            assert got.raw.dtype == np.float32 and got.particles.dtype == np.float32
            assert type(got.seed) is int and type(got.concentration_ppm) is float
            assert {k: type(v) for k, v in got.attrs.items()} == {
                k: type(v) for k, v in s.attrs.items()
            }
        assert r.read(3).particles.shape == (0, 5)
        assert NoiseSpec.from_attrs(r.read(17).attrs) == NoiseSpec.parse("camera:read_noise_e=3")
        with pytest.raises(KeyError):
            r.read(4)
    verify_shard(path, expected_ids=[250, 17, 3])


@pytest.mark.parametrize("fmt", FORMATS)
def test_one_sample_shard_without_particles(tmp_path, fmt):
    s = make_sample(0, 0, shape=(1, 7))
    path = shard_path(tmp_path, fmt)
    write_shard(path, [s], config_toml="", fmt=fmt)
    with open_shard(path) as r:
        assert r.ids() == [0] and r.read(0) == s and r.config_toml == "" and r.root_attrs == {}
    verify_shard(path, [0])


def test_both_formats_give_the_same_samples(tmp_path, samples):
    write_shard(tmp_path / "a.h5", samples, config_toml=CONFIG)
    write_shard(tmp_path / "a.exr", samples, config_toml=CONFIG, fmt="exr")
    with open_shard(tmp_path / "a.h5") as h, open_shard(tmp_path / "a.exr") as e:
        assert h.ids() == e.ids()
        assert all(h.read(i) == e.read(i) for i in h.ids())
        assert (h.config_toml, h.root_attrs) == (e.config_toml, e.root_attrs)


@pytest.mark.parametrize("fmt", FORMATS)
def test_writes_are_byte_reproducible(tmp_path, samples, fmt):
    # a resumed run must produce exactly the bytes of an uninterrupted one
    a, b = shard_path(tmp_path, fmt, "a"), shard_path(tmp_path, fmt, "b")
    write_shard(a, samples, config_toml=CONFIG, fmt=fmt)
    write_shard(
        b,
        [make_sample(s.id, s.particles.shape[0], renderer=s.renderer) for s in samples],
        config_toml=CONFIG,
        fmt=fmt,
    )
    assert a.read_bytes() == b.read_bytes()


def test_hdf5_layout_is_exactly_the_schema(tmp_path, samples):
    path = tmp_path / "s.h5"
    write_shard(path, samples, config_toml=CONFIG, root_attrs={"run": "r1"})
    with h5py.File(path, "r") as f:
        assert set(f) == {"samples"} and set(f["samples"]) == {"3", "17", "250"}
        assert dict(f.attrs) == {
            "schema_version": SINGLE_SCHEMA_VERSION,
            "config_toml": CONFIG,
            "compression": compression(),
            "run": "r1",
        }
        g = f["samples/17"]
        assert set(g) == {"raw", "particles"}
        assert g["raw"].dtype == np.float32 and g["raw"].shape == SHAPE
        assert g["raw"].chunks[1] == SHAPE[1]  # blocks of whole rows
        assert g["raw"].fletcher32
        assert g["particles"].dtype == np.float32 and g["particles"].shape == (50, 5)
        assert f["samples/3/particles"].shape == (0, 5)
        assert set(g.attrs) == {"seed", "concentration_ppm", "renderer", "rays_per_particle"} | set(
            samples[0].attrs
        )
        assert g.attrs["seed"] == 2**40 + 17 and g.attrs["renderer"] == "mitsuba"


def test_exr_layout_is_read_by_openexr_itself(tmp_path, samples):
    import OpenEXR

    path = tmp_path / "s.exr"
    write_shard(path, samples, config_toml=CONFIG, fmt="exr", root_attrs={"run": "r1"})
    f = OpenEXR.File(str(path), separate_channels=True)  # the whole file, by the library
    names = [p.name() for p in f.parts]
    assert names == [f"{k}_{i}" for i in (17, 3, 250) for k in ("sample", "particles")]
    first, table = f.parts[0], f.parts[1]
    assert first.compression() == OpenEXR.ZIP_COMPRESSION
    assert set(first.channels) == {"Y"}
    y = first.channels["Y"].pixels
    assert y.dtype == np.float32 and y.shape == SHAPE
    np.testing.assert_array_equal(y, samples[0].raw)
    assert first.header["lfsim.schema_version"] == "1"
    assert first.header["lfsim.seed"] == str(2**40 + 17)
    assert first.header["lfsim.renderer"] == '"mitsuba"'
    assert first.header["lfsim.root.run"] == '"r1"'
    assert "lfsim.config_toml" not in f.parts[2].header  # root metadata: first part only
    assert set(table.channels) == set(PARTICLE_COLUMNS)
    np.testing.assert_array_equal(table.channels["z_mm"].pixels[0], samples[0].particles[:, 2])
    assert table.header["lfsim.particle_count"] == "50"
    assert f.parts[3].header["lfsim.particle_count"] == "0"


# --------------------------------------------------------------------------------------------
# writing: validation and atomicity


@pytest.mark.parametrize("fmt", FORMATS)
def test_write_is_atomic_when_it_fails_midway(tmp_path, samples, monkeypatch, fmt):
    path = shard_path(tmp_path, fmt)
    write_shard(path, samples[:1], config_toml="old", fmt=fmt)
    before = path.read_bytes()
    target = "_h5_write_sample" if fmt == "hdf5" else "_exr_sample_parts"
    real = getattr(shards, target)
    calls = []

    def fail_after_first(*args, **kw):
        calls.append(1)
        if len(calls) > 1:
            raise RuntimeError("disk full")
        return real(*args, **kw)

    monkeypatch.setattr(shards, target, fail_after_first)
    with pytest.raises(RuntimeError, match="disk full"):
        write_shard(path, samples, config_toml=CONFIG, fmt=fmt)
    assert len(calls) == 2
    assert path.read_bytes() == before  # the old shard is untouched
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]  # no temp file left
    new = shard_path(tmp_path, fmt, "new")
    with pytest.raises(RuntimeError):
        write_shard(new, samples, config_toml=CONFIG, fmt=fmt)
    assert not new.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]


@pytest.mark.parametrize(
    ("args", "match"),
    [
        ({"samples": []}, "at least one"),
        ({"samples": [make_sample(1, 1), make_sample(1, 2)]}, "twice"),
        ({"samples": [make_sample(1, 1), make_sample(2, 1, shape=(37, 52))]}, "shape"),
        ({"fmt": "tiff"}, "fmt"),
        ({"path": "x.exr"}, "extension"),
        ({"root_attrs": {"schema_version": 2}}, "reserved"),
        ({"root_attrs": {"big": 2**64}}, "int64"),
        ({"config_toml": None}, "config_toml"),
    ],
)
def test_write_rejects_bad_input_and_writes_nothing(tmp_path, args, match):
    kw = {"path": "x.h5", "samples": [make_sample(1, 1)], "config_toml": CONFIG, "fmt": "hdf5"}
    kw.update(args)
    path = tmp_path / kw.pop("path")
    with pytest.raises(ValueError, match=match):
        write_shard(path, kw.pop("samples"), **kw)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("bad", [np.nan, np.inf, -0.5, 1.5])
def test_write_rejects_raw_values_outside_the_unit_range(tmp_path, bad):
    s = make_sample(1, 1)
    raw = s.raw.copy()
    raw[3, 4] = bad
    with pytest.raises(ValueError, match="sample 1: raw"):
        write_shard(tmp_path / "x.h5", [Sample(**{**s.__dict__, "raw": raw})], config_toml="")
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------------------------
# verify_shard


@pytest.mark.parametrize("fmt", FORMATS)
def test_verify_catches_a_truncated_file(tmp_path, samples, fmt):
    path = shard_path(tmp_path, fmt)
    write_shard(path, samples, config_toml=CONFIG, fmt=fmt)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(CorruptShardError) as err:
        verify_shard(path)
    assert err.value.path == str(path)
    path.write_bytes(b"")
    with pytest.raises(CorruptShardError, match="neither"):
        verify_shard(path)


@pytest.mark.parametrize("fmt", FORMATS)
def test_verify_catches_a_flipped_bit_in_the_image_data(tmp_path, fmt):
    # Fletcher-32 chunk checksums (HDF5) and zlib's Adler-32 (EXR ZIP) see it
    s = make_sample(5, 3, shape=(200, 300))
    path = shard_path(tmp_path, fmt)
    write_shard(path, [s], config_toml="", fmt=fmt)
    if fmt == "hdf5":
        with h5py.File(path, "r") as f:
            offset = f["samples/5/raw"].id.get_chunk_info(0).byte_offset
    else:
        offset = open_shard(path)._parts["sample_5"].offsets[0] + 12  # past the chunk header
    data = bytearray(path.read_bytes())
    data[offset + 100] ^= 0x10
    path.write_bytes(bytes(data))
    with pytest.raises(CorruptShardError) as err:
        verify_shard(path)
    assert err.value.sample_id == 5


@pytest.mark.parametrize("fmt", FORMATS)
def test_verify_checks_the_expected_ids(tmp_path, samples, fmt):
    path = shard_path(tmp_path, fmt)
    write_shard(path, samples, config_toml=CONFIG, fmt=fmt)
    with pytest.raises(CorruptShardError, match="missing") as err:
        verify_shard(path, expected_ids=[3, 17, 250, 251])
    assert err.value.sample_id == 251
    with pytest.raises(CorruptShardError, match="not expected") as err:
        verify_shard(path, expected_ids=[3, 250])
    assert err.value.sample_id == 17
    with pytest.raises(ValueError, match="duplicates"):
        verify_shard(path, expected_ids=[3, 3, 17, 250])


@pytest.mark.parametrize("fmt", FORMATS)
@pytest.mark.parametrize("bad", [np.nan, np.inf, 1.25])
def test_verify_catches_bad_raw_values(tmp_path, monkeypatch, fmt, bad):
    s = make_sample(9, 2)
    raw = s.raw.copy()
    raw[10, 10] = bad
    path = shard_path(tmp_path, fmt)
    with monkeypatch.context() as m:  # a writer that does not check, as a buggy one would
        m.setattr(shards, "_check_values", lambda sample: None)
        write_shard(
            path, [make_sample(8, 1), Sample(**{**s.__dict__, "raw": raw})], config_toml="", fmt=fmt
        )
    with pytest.raises(CorruptShardError, match=r"raw: 1 of \d+ pixels are NaN or infinite \(the first at row 10, col 10\)|outside") as err:
        verify_shard(path)
    assert err.value.sample_id == 9


@pytest.mark.parametrize("fmt", FORMATS)
def test_verify_and_open_refuse_another_schema_version(tmp_path, monkeypatch, fmt):
    path = shard_path(tmp_path, fmt)
    with monkeypatch.context() as m:
        m.setattr(shards, "SINGLE_SCHEMA_VERSION", 3)  # a version from the future
        write_shard(path, [make_sample(1, 1)], config_toml="", fmt=fmt)
    with pytest.raises(
        CorruptShardError, match="schema version 3; this code reads versions 1 and 2"
    ):
        verify_shard(path)
    with pytest.raises(CorruptShardError, match="schema version 3"):
        open_shard(path)


def test_verify_catches_members_outside_the_schema(tmp_path):
    path = tmp_path / "s.h5"
    write_shard(path, [make_sample(1, 1)], config_toml="")
    verify_shard(path)
    with h5py.File(path, "a") as f:
        f["samples/1/mask"] = np.zeros(3)
    with pytest.raises(CorruptShardError, match="unexpected member 'mask'"):
        verify_shard(path)
    with h5py.File(path, "a") as f:
        del f["samples/1/mask"]
        f["samples/01"] = np.zeros(1)
    with pytest.raises(CorruptShardError, match="not a decimal sample id"):
        verify_shard(path)


def test_corrupt_shard_error_carries_its_fields_and_pickles():
    e = CorruptShardError("a.h5", 7, "truncated")
    assert (e.path, e.sample_id, e.reason) == ("a.h5", 7, "truncated")
    assert str(e) == "a.h5: sample 7: truncated"
    e2 = pickle.loads(pickle.dumps(e))
    assert (e2.path, e2.sample_id, e2.reason) == ("a.h5", 7, "truncated")
    assert str(CorruptShardError("a.h5", None, "bad")) == "a.h5: bad"


# --------------------------------------------------------------------------------------------
# compression


def test_compression_is_zstd_with_hdf5plugin():
    pytest.importorskip("hdf5plugin")
    assert compression() == "zstd"


def test_compression_falls_back_to_gzip_without_hdf5plugin(tmp_path, monkeypatch, samples):
    monkeypatch.setitem(sys.modules, "hdf5plugin", None)  # import hdf5plugin -> ImportError
    assert compression() == "gzip"
    path = tmp_path / "g.h5"
    write_shard(path, samples, config_toml=CONFIG)
    with h5py.File(path, "r") as f:
        assert f.attrs["compression"] == "gzip"
        ds = f["samples/17/raw"]
        assert (ds.compression, ds.compression_opts, ds.shuffle) == ("gzip", 4, False)
    with open_shard(path) as r:
        assert r.compression == "gzip"
        assert all(r.read(s.id) == s for s in samples)
    verify_shard(path)


def test_reading_zstd_without_the_filter_says_what_to_install(tmp_path, monkeypatch):
    pytest.importorskip("hdf5plugin")
    path = tmp_path / "z.h5"
    write_shard(path, [make_sample(1, 1)], config_toml="")
    monkeypatch.setattr(shards, "_zstd_readable", lambda: False)
    with open_shard(path) as r, pytest.raises(MissingFilterError, match="hdf5plugin"):
        r.read(1)


# --------------------------------------------------------------------------------------------
# readers across processes


@pytest.mark.parametrize("fmt", FORMATS)
def test_reader_closes_reopens_and_pickles(tmp_path, samples, fmt):
    path = shard_path(tmp_path, fmt)
    write_shard(path, samples, config_toml=CONFIG, fmt=fmt)
    r = open_shard(path)
    assert r._handle is None  # opening reads the metadata only
    assert r.read(17) == samples[0]
    r.close()
    assert r._handle is None
    assert r.read(250) == samples[2]  # re-opens
    clone = pickle.loads(pickle.dumps(r))  # with an open handle
    assert clone._handle is None and clone.ids() == r.ids()
    assert clone.read(3) == samples[1]
    # a process id that changed (fork) makes the reader open its own handle
    old = r._handle
    r._pid = -1
    assert r.read(3) == samples[1] and r._handle is not old
    r.close()
    clone.close()


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs os.fork")
@pytest.mark.parametrize("fmt", FORMATS)
def test_reader_opened_before_fork_reads_in_the_child(tmp_path, samples, fmt):
    path = shard_path(tmp_path, fmt)
    write_shard(path, samples, config_toml=CONFIG, fmt=fmt)
    with open_shard(path) as r:
        assert r.read(17) == samples[0]  # the parent holds an open handle
        rfd, wfd = os.pipe()
        pid = os.fork()
        if pid == 0:  # child: read, report, and leave without running pytest's teardown
            code = 1
            try:
                code = 0 if r.read(250) == samples[2] and r.read(17) == samples[0] else 2
            finally:
                os.write(wfd, bytes([code]))
                os._exit(0)
        os.close(wfd)
        status = os.read(rfd, 1)
        os.close(rfd)
        os.waitpid(pid, 0)
        assert status == b"\x00"
        assert r.read(3) == samples[1]  # the parent's handle still works


def test_reader_works_in_a_spawned_worker(tmp_path, samples):
    write_shard(tmp_path / "s.h5", samples, config_toml=CONFIG)
    write_shard(tmp_path / "s.exr", samples, config_toml=CONFIG, fmt="exr")
    readers = [open_shard(tmp_path / "s.h5"), open_shard(tmp_path / "s.exr")]
    readers[0].read(3)  # one of them with an open handle
    with multiprocessing.get_context("spawn").Pool(1) as pool:
        got = pool.starmap(shards.ShardReader.read, [(r, 17) for r in readers])
    assert got == [samples[0], samples[0]]
    for r in readers:
        r.close()
