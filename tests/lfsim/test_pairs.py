"""Image pairs: lfsim.fields.pairs (frame B = frame A advected, particles in and out, uniform density),
``lfsim render --flow --dt`` (shard schema 2, determinism, resume, split, bad input) and
:func:`lfsim.data.shards.read_pair`; old (schema 1) shards still read."""

import h5py
import numpy as np
import pytest

from lfsim.camera.load import load_config
from lfsim.cli import main
from lfsim.data import shards
from lfsim.data.dataset import seed_for
from lfsim.fields import flows
from lfsim.fields.pairs import TOL_VOXEL, pair_particles
from lfsim.fields.particles import generate_particles, intensity
from tests.helpers import CONFIGS, DATA
from tests.helpers import run_cli as _run_cli

TINY = str(CONFIGS / "tiny.toml")
SHIFT = "uniform:u_mm_s=50,v_mm_s=-10,w_mm_s=100"  # 0.1, -0.02, 0.2 mm in 2 ms


def run_cli(argv):
    return _run_cli(main, argv)


def render_pairs(out, *extra, count=3, k=2, flow=SHIFT, dt="0.002"):
    args = ["render", "--config", TINY, "--count", str(count), "--samples-per-shard", str(k),
            "--out", str(out), "--quiet", "--renderer", "analytic"]  # fmt: skip
    if flow is not None:
        args += ["--flow", flow]
    if dt is not None:
        args += ["--dt", dt]
    return run_cli(args + list(extra))


def shard_bytes(out):
    return {p.name: p.read_bytes() for p in sorted(out.glob("shard-*"))}


@pytest.fixture(scope="module")
def small_cfg():
    return load_config(CONFIGS / "small.toml")


# --------------------------------------------------------------------------------------------
# lfsim.fields.pairs


def test_frame_a_is_the_random_field_and_b_is_it_moved(small_cfg):
    flow = flows.parse_flow("uniform:u_mm_s=50,v_mm_s=-20,w_mm_s=300")
    dt = 0.002
    a, b, info = pair_particles(small_cfg, flow, dt, 1.0, seed_for(0, 4, 0), seed_for(0, 4, 3))
    np.testing.assert_array_equal(a, generate_particles(small_cfg, 1.0, seed_for(0, 4, 0)))
    shift = dt * np.array([50.0, -20.0, 300.0])
    half = 0.5 * np.array(small_cfg.volume.size_mm)
    moved = a[:, :3] + shift
    stay = np.all(np.abs(moved) <= half, axis=1)
    # B's first rows are A's survivors, in A's order, moved exactly (uniform flow), diameters kept
    n = int(stay.sum())
    np.testing.assert_allclose(b[:n, :3], moved[stay], atol=1e-12)
    np.testing.assert_array_equal(b[:n, 3], a[stay, 3])
    assert info.left == len(a) - n and info.entered == len(b) - n > 0
    # the newcomers came from upstream: before the step they were outside the volume
    before = b[n:, :3] - shift
    assert np.all(np.any(np.abs(before) > half, axis=1))
    assert np.all(np.abs(b[:, :3]) <= half)
    # intensity follows the new depth (solid angle), diameter stays
    np.testing.assert_allclose(b[:, 4], intensity(small_cfg, b[:, 3], b[:, 2]), rtol=1e-12)
    assert info.growth_mm >= 1.25 * np.linalg.norm(shift)


def test_the_same_seeds_give_the_same_pair(small_cfg):
    flow = flows.parse_flow("abc")
    one = pair_particles(small_cfg, flow, 0.002, 0.5, 1, 2)
    two = pair_particles(small_cfg, flow, 0.002, 0.5, 1, 2)
    assert one[0].tobytes() == two[0].tobytes() and one[1].tobytes() == two[1].tobytes()
    other = pair_particles(small_cfg, flow, 0.002, 0.5, 1, 3)  # another inflow seed
    assert other[1].tobytes() != one[1].tobytes()


@pytest.mark.parametrize(
    "spec",
    [
        "uniform:u_mm_s=300,v_mm_s=200,w_mm_s=-400",  # a fifth of the volume comes in per frame
        "abc:wavelength_mm=2.5",
        "cylinder:d_mm=0.8,x0_mm=-1.25,y0_mm=-0.5",
    ],
)
def test_density_of_frame_b_matches_frame_a(small_cfg, spec):
    """Over 30 pairs (small camera, C = 1: 625 particles in 2.5 × 2.5 × 7.1 mm), B holds as
    many particles as A within 4 standard errors, and so does the upstream fifth of the
    volume (all newcomers in the uniform case): the inflow has A's density."""
    flow = flows.parse_flow(spec)
    dt = 0.004
    half = 0.5 * np.array(small_cfg.volume.size_mm)
    counts, slab = [], []
    for i in range(30):
        a, b, _ = pair_particles(small_cfg, flow, dt, 1.0, seed_for(9, i, 0), seed_for(9, i, 3))
        counts.append((len(a), len(b)))
        lo = -half[0] + 0.2 * 2 * half[0]
        slab.append((np.count_nonzero(a[:, 0] < lo), np.count_nonzero(b[:, 0] < lo)))
    for pairs in (np.array(counts), np.array(slab)):
        diff = pairs[:, 1] - pairs[:, 0]
        # A's count is fixed; B's varies by ~sqrt(n): the standard error of the mean difference
        se = np.sqrt(max(pairs[:, 0].mean(), 1.0) / len(diff))
        assert abs(diff.mean()) < 4 * se + 1e-9, (spec, diff.mean(), se)


def test_a_compressible_field_would_change_the_density(small_cfg):
    """The density check above can fail: a converging field packs B."""

    class Squeeze(flows.Flow):
        def velocity(self, points_mm):
            p = np.asarray(points_mm)
            return -200.0 * p * [1, 1, 0]

    a, b, _ = pair_particles(small_cfg, Squeeze(), 0.002, 1.0, 1, 2)
    assert len(b) > len(a) + 8 * np.sqrt(len(a))


def test_no_particle_inside_the_cylinder(small_cfg):
    flow = flows.parse_flow("cylinder:d_mm=1,y0_mm=-0.5")
    a, b, _ = pair_particles(small_cfg, flow, 0.004, 1.0, 5, 6)
    assert not flow.solid(a[:, :3]).any() and not flow.solid(b[:, :3]).any()
    full = generate_particles(small_cfg, 1.0, 5)
    assert len(a) == len(full) - int(flow.solid(full[:, :3]).sum())


def test_the_advection_bound_is_a_ten_thousandth_of_a_voxel(small_cfg):
    """Frame B of a solid-body rotation (closed form) against the exact positions."""
    flow = flows.parse_flow("rotation:omega_rad_s=40,axis=x")  # 0.16 rad in 4 ms
    a, b, _ = pair_particles(small_cfg, flow, 0.004, 1.0, 3, 4)
    ang = 40 * 0.004
    c, s = np.cos(ang), np.sin(ang)
    y, z = a[:, 1], a[:, 2]
    exact = np.column_stack([a[:, 0], y * c - z * s, y * s + z * c])
    half = 0.5 * np.array(small_cfg.volume.size_mm)
    stay = np.all(np.abs(exact) <= half, axis=1)
    n = int(stay.sum())
    err = np.abs(b[:n, :3] - exact[stay]).max()
    assert err <= TOL_VOXEL * small_cfg.volume.voxel_um * 1e-3


# --------------------------------------------------------------------------------------------
# lfsim render --flow --dt


def test_pair_run_writes_schema_2_and_read_pair_reads_it(tmp_path, capsys):
    out = tmp_path / "pairs"
    assert render_pairs(out, count=3, k=2) == 0
    files = sorted(out.glob("shard-*.h5"))
    assert [f.name for f in files] == ["shard-00000.h5", "shard-00001.h5"]
    canon = flows.flow_to_text(flows.parse_flow(SHIFT))
    with h5py.File(files[0]) as f:
        assert f.attrs["schema_version"] == 2 and f.attrs["flow"] == canon
        assert f.attrs["dt_s"] == 0.002
        assert sorted(f["samples"], key=int) == ["0", "1", "2", "3"]
        g = f["samples/3"]
        assert (g.attrs["pair_id"], g.attrs["frame"], g.attrs["dt_s"]) == (1, 1, 0.002)
    with shards.open_shard(files[1]) as r:
        assert r.is_pairs and r.pair_ids() == [2] and r.flow == canon and r.dt_s == 0.002
    shards.verify_shard(files[0], expected_ids=range(4))
    pair = shards.read_pair(out, 1)
    assert {"raw_a", "raw_b", "particles_a", "particles_b", "dt_s", "flow"} <= set(pair)
    assert pair["dt_s"] == 0.002 and pair["flow"] == canon and pair["pair_id"] == 1
    assert pair["raw_a"].shape == pair["raw_b"].shape == (201, 201)
    assert pair["raw_a"].dtype == np.float32 and pair["particles_b"].shape[1] == 5
    assert not np.array_equal(pair["raw_a"], pair["raw_b"])
    # the same from the shard file itself, and a pair that is not there
    same = shards.read_pair(files[0], 1)
    assert same["particles_b"].tobytes() == pair["particles_b"].tobytes()
    with pytest.raises(shards.PairNotFoundError, match=r"no pair 3 \(pairs there: 0\.\.1, 2\)"):
        shards.read_pair(out, 3)
    with pytest.raises(shards.PairNotFoundError, match=r"no pair 2"):
        shards.read_pair(files[0], 2)
    # lfsim inspect lists them
    assert run_cli(["inspect", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "2 image pairs, ids 0..1, dt 0.002 s" in printed and f"flow {canon}" in printed
    # run.toml: the flow and dt in the settings and the identity
    text = (out / "run.toml").read_text()
    assert f'flow = "{canon}"' in text and "dt_s = 0.002" in text and "schema_version = 2" in text


def test_frame_a_is_the_single_frame_runs_sample(tmp_path):
    """Pair p's frame A is sample p of a single-frame run with the same seed (same field, and
    the analytic renderer is exact): a pair run differs only by what it adds."""
    single, pairs = tmp_path / "single", tmp_path / "pairs"
    assert render_pairs(single, count=3, k=3, flow=None, dt=None) == 0
    assert render_pairs(pairs, count=3, k=3) == 0
    with shards.open_shard(single / "shard-00000.h5") as r:
        assert r.schema_version == 1 and not r.is_pairs and r.pair_ids() == []
        s2 = r.read(2)
    p2 = shards.read_pair(pairs, 2)
    assert p2["raw_a"].tobytes() == s2.raw.tobytes()
    assert p2["particles_a"].tobytes() == s2.particles.tobytes()
    assert "flow" not in (single / "run.toml").read_text()  # single runs: as before pairs


def test_pair_runs_are_deterministic_split_resumable(tmp_path):
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    flow = "lamb-oseen:gamma_mm2_s=20,rc_mm=0.2"
    assert render_pairs(a, count=4, k=2, flow=flow) == 0
    for i in range(2):  # a job array
        assert (
            render_pairs(b, "--shard-index", str(i), "--num-shards", "2", count=4, k=2, flow=flow)
            == 0
        )
    assert shard_bytes(a) == shard_bytes(b)
    d = tmp_path / "d"  # two worker processes, one shard each
    assert render_pairs(d, "--workers", "2", count=4, k=2, flow=flow) == 0
    assert shard_bytes(d) == shard_bytes(a)
    # resume: a lost shard is rendered again, bitwise the same
    assert render_pairs(c, count=4, k=2, flow=flow) == 0
    (c / "shard-00001.h5").unlink()
    assert render_pairs(c, count=4, k=2, flow=flow) == 0
    assert shard_bytes(c) == shard_bytes(a)


@pytest.mark.parametrize(
    "flow, dt, words",
    [
        ("lamb-oseen:gamma_mm2_s=21,rc_mm=0.2", "0.002", "flow: 'lamb-oseen:gamma_mm2_s=20.0"),
        (SHIFT, "0.003", "dt_s: 0.002 -> 0.003"),
        (None, None, "flow: 'uniform:"),
    ],
)
def test_a_pair_run_never_mixes_with_another(tmp_path, capsys, flow, dt, words):
    out = tmp_path / "run"
    first = "lamb-oseen:gamma_mm2_s=20,rc_mm=0.2" if "lamb" in (flow or "") else SHIFT
    assert render_pairs(out, count=2, k=2, flow=first) == 0
    before = shard_bytes(out)
    capsys.readouterr()
    assert render_pairs(out, count=2, k=2, flow=flow, dt=dt) == 2
    assert words in capsys.readouterr().err
    assert shard_bytes(out) == before


def test_a_single_frame_folder_refuses_a_pair_run(tmp_path, capsys):
    out = tmp_path / "run"
    assert render_pairs(out, count=2, k=2, flow=None, dt=None) == 0
    capsys.readouterr()
    assert render_pairs(out, count=2, k=2) == 2
    assert "other settings" in capsys.readouterr().err


@pytest.mark.parametrize(
    "flow, dt, words",
    [
        ("vortex", "0.002", "--flow flow: unknown flow 'vortex'"),
        ("hill:radius=1", "0.002", "--flow hill.radius: unknown parameter of flow 'hill'"),
        ("hill:a_mm=nan", "0.002", "--flow hill.a_mm: must be finite"),
        ("abc:a_mm_s=inf", "0.002", "--flow abc.a_mm_s: must be finite"),
        (SHIFT, "0", "--dt must be > 0"),
        (SHIFT, "-0.001", "--dt must be > 0"),
        (SHIFT, "nan", "--dt must be finite"),
        (None, "0.002", "--dt needs --flow"),
        (SHIFT, None, "--flow needs --dt"),
        ("missing.toml", "0.002", "--flow missing.toml: <file>: cannot read"),
        # a dt far too long for PIV: the seeding region would not fit (and it names dt)
        (SHIFT, "10", "--dt 10: the flow moves particles up to 1122 mm (1.122e+04 voxels)"),
        ("cylinder", "0.002", "--flow cylinder:d_mm=2.0,"),
        ("cylinder", "0.002", "solid body fills the whole 0.5 x 0.5 x 7.1 mm volume"),
    ],
)
def test_bad_pair_options_exit_2_naming_the_option_and_write_nothing(
    tmp_path, capsys, flow, dt, words
):
    out = tmp_path / "out"
    assert render_pairs(out, count=1, k=1, flow=flow, dt=dt) == 2
    assert words in capsys.readouterr().err
    assert not out.exists()


def test_flow_from_a_toml_file(tmp_path):
    spec = tmp_path / "vortex.toml"
    spec.write_text('[flow]\nname = "burgers"\ngamma_mm2_s = 20\nrc_mm = 0.2\nalpha_1_s = 5\n')
    out = tmp_path / "run"
    assert render_pairs(out, count=1, k=1, flow=str(spec)) == 0
    assert shards.read_pair(out, 0)["flow"].startswith(
        "burgers:gamma_mm2_s=20.0,rc_mm=0.2,alpha_1_s=5.0"
    )


def test_exr_pairs_and_the_mitsuba_renderer(tmp_path):
    out = tmp_path / "exr"
    args = ["render", "--config", TINY, "--count", "1", "--out", str(out), "--quiet",
            "--rays", "256", "--format", "exr", "--flow", SHIFT, "--dt", "0.002"]  # fmt: skip
    assert run_cli(args) == 0
    pair = shards.read_pair(out, 0)
    assert pair["sample_a"].renderer == "mitsuba" and pair["sample_b"].attrs["frame"] == 1
    assert pair["path"].endswith(".exr") and pair["raw_b"].max() == 1.0
    shards.verify_shard(out / "shard-00000.exr")


# --------------------------------------------------------------------------------------------
# the schema


def test_old_schema_1_shards_still_read():
    """The golden shards were written before pairs (schema 1): they read as ever, and hold no
    pairs."""
    for name in ("analytic", "mitsuba"):
        path = DATA / "golden" / name / "shard-00000.h5"
        with shards.open_shard(path) as r:
            assert r.schema_version == 1 and not r.is_pairs and r.flow is None
        shards.verify_shard(path)
        with pytest.raises(shards.PairNotFoundError, match="holds no image pairs"):
            shards.read_pair(path, 0)


def _frame(i, **attrs):
    return shards.Sample(id=i, raw=np.zeros((4, 4), np.float32), particles=np.zeros((0, 5), np.float32),
                         seed=1, concentration_ppm=0.1, renderer="analytic", rays_per_particle=0,
                         attrs=attrs)  # fmt: skip


def test_write_shard_checks_the_pair_attributes(tmp_path):
    root = {"flow": "uniform:u_mm_s=1.0,v_mm_s=0.0,w_mm_s=0.0", "dt_s": 0.1}
    ok = [_frame(2 * p + f, pair_id=p, frame=f, dt_s=0.1) for p in (3, 4) for f in (0, 1)]
    shards.write_shard(tmp_path / "ok.h5", ok, config_toml="", root_attrs=root)
    with shards.open_shard(tmp_path / "ok.h5") as r:
        assert r.schema_version == 2 and r.pair_ids() == [3, 4]
    for samples, rattrs, words in (
        (ok[:3], root, "the other frame of pair 4"),
        ([_frame(8, pair_id=3, frame=0, dt_s=0.1), ok[1]], root, "its id must be 6"),
        (ok, dict(root, dt_s=0.2), "differs from the shard's"),
        (ok, {"flow": root["flow"]}, "dt_s must be a float > 0"),
        (ok, {}, "belongs to pair shards"),
    ):
        with pytest.raises(ValueError, match=words):
            shards.write_shard(tmp_path / "bad.h5", samples, config_toml="", root_attrs=rattrs)
        assert not (tmp_path / "bad.h5").exists()


def test_verify_catches_a_pair_shard_missing_a_frame(tmp_path):
    out = tmp_path / "pairs"
    assert render_pairs(out, count=2, k=2) == 0
    path = out / "shard-00000.h5"
    with h5py.File(path, "a") as f:
        del f["samples/3"]
    with pytest.raises(shards.CorruptShardError, match="the other frame of pair 1"):
        shards.verify_shard(path)


def test_run_settings_validate_the_pair_fields_for_python_callers():
    from lfsim.common.settings import ConfigError
    from lfsim.data.dataset import RunSettings

    for kwargs, field, words in (
        (dict(flow="vortex", dt_s=0.1), "flow", "unknown flow 'vortex'"),
        (dict(flow="hill:a_mm=-1", dt_s=0.1), "flow", "hill.a_mm: must be > 0"),
        (dict(flow="hill", dt_s=0.0), "dt_s", "must be > 0 s with a flow"),
        (dict(flow="hill", dt_s=float("nan")), "dt_s", "must be finite"),
        (dict(dt_s=0.1), "dt_s", "applies to image pairs only"),
    ):
        with pytest.raises(ConfigError) as e:
            RunSettings(count=1, **kwargs).validate()
        assert e.value.field == field and words in e.value.message
    run = RunSettings(count=3, samples_per_shard=2, flow="hill", dt_s=0.1)
    run.validate()
    assert run.frames == 2 and run.num_shards == 2 and run.shard_ids(1) == [4, 5]
    assert run.resolved().flow == flows.flow_to_text(flows.HillVortex())
