"""``lfsim render``: determinism, resume, interruption, corrupt shards, full disk, bad arguments."""

import os
import signal
import subprocess
import sys
import time

import h5py
import numpy as np
import pytest

from lfsim.cli import main
from lfsim.data import shards
from lfsim.data.dataset import RunSettings, render_dataset
from lfsim.fields.particles import generate_particles
from lfsim.renderers.analytic import render_image
from tests.helpers import CONFIGS, ROOT, restore_sigint
from tests.helpers import run_cli as _run_cli

TINY = str(CONFIGS / "tiny.toml")


def run_cli(argv):
    return _run_cli(main, argv)


def render(out, *extra, count=5, k=2, rays=2048):
    args = [
        "render",
        "--config",
        TINY,
        "--count",
        str(count),
        "--samples-per-shard",
        str(k),
        "--out",
        str(out),
        "--quiet",
        *extra,
    ]
    if "--renderer" not in extra:
        args += ["--rays", str(rays)]
    return run_cli(args)


def shard_bytes(out):
    return {p.name: p.read_bytes() for p in sorted(out.glob("shard-*"))}


def test_render_end_to_end_and_schema(tmp_path, tiny_cfg, tiny_cam):
    out = tmp_path / "run"
    assert render(out, count=5, k=2) == 0
    files = sorted(out.glob("shard-*.h5"))
    assert [f.name for f in files] == ["shard-00000.h5", "shard-00001.h5", "shard-00002.h5"]
    assert (out / "run.toml").exists()
    with h5py.File(files[0]) as f:
        assert f.attrs["schema_version"] == shards.SINGLE_SCHEMA_VERSION == 1  # no pairs
        assert "[mla]" in f.attrs["config_toml"]
        g = f["samples/0"]
        assert g["raw"].dtype == np.float32 and g["raw"].shape == (201, 201)
        assert g["particles"].dtype == np.float32 and g["particles"].shape[1] == 5
        for key in ("seed", "concentration_ppm", "renderer", "rays_per_particle", "raw_scale"):
            assert key in g.attrs
        assert g.attrs["renderer"] == "mitsuba" and g.attrs["rays_per_particle"] == 2048
        raw = g["raw"][...]
        assert raw.max() == 1.0 and raw.min() >= 0.0  # normalised by its maximum
    # concentrations cycle over the config's list; the particle table is the generator's
    with shards.open_shard(files[1]) as r:
        s = r.read(3)
        assert s.concentration_ppm == tiny_cfg.particles.concentration_ppm[3]
        assert s.particles.shape[0] == round(s.concentration_ppm * 25)


def test_same_seed_same_bytes_whatever_workers_split_or_restart(tmp_path):
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    assert render(a, count=6, k=2) == 0
    assert render(b, "--workers", "2", count=6, k=2) == 0
    for i in range(3):  # a cluster job array: three processes, one shard each
        assert render(c, "--shard-index", str(i), "--num-shards", "3", count=6, k=2) == 0
    assert shard_bytes(a) == shard_bytes(b) == shard_bytes(c)
    # another master seed changes everything
    d = tmp_path / "d"
    assert render(d, "--seed", "1", count=6, k=2) == 0
    assert shard_bytes(d)["shard-00000.h5"] != shard_bytes(a)["shard-00000.h5"]


def test_any_sample_can_be_rendered_alone(tmp_path):
    full, alone = tmp_path / "full", tmp_path / "alone"
    assert render(full, count=4, k=1) == 0
    # shard 3 of a run of 4 equals shard 3 rendered by itself
    assert render(alone, "--shard-index", "3", "--num-shards", "4", count=4, k=1) == 0
    assert shard_bytes(alone)["shard-00003.h5"] == shard_bytes(full)["shard-00003.h5"]


def _flip_a_bit_in_raw(path, sample_id):
    """Flip one bit inside the first stored chunk of a sample's raw image (its Fletcher-32
    checksum then fails on reading, the metadata stay readable)."""
    with h5py.File(path, "r") as f:
        offset = f[f"samples/{sample_id}/raw"].id.get_chunk_info(0).byte_offset
    with open(path, "r+b") as fh:
        fh.seek(offset + 3)
        b = fh.read(1)
        fh.seek(offset + 3)
        fh.write(bytes([b[0] ^ 0x10]))


def test_resume_keeps_finished_shards_and_rerenders_missing_or_corrupt(tmp_path, capsys):
    out = tmp_path / "run"
    assert render(out, count=6, k=2) == 0
    before = shard_bytes(out)
    mtimes = {p.name: p.stat().st_mtime_ns for p in out.glob("shard-*")}
    (out / "shard-00001.h5").unlink()
    _flip_a_bit_in_raw(out / "shard-00002.h5", 5)  # this run's shard, one sample damaged
    (out / ".shard-00000.h5.x.part").write_bytes(b"half")  # a killed run's temporary file
    capsys.readouterr()
    assert render(out, count=6, k=2) == 0
    err = capsys.readouterr().err
    assert "shard-00002.h5" in err and "again" in err
    assert shard_bytes(out) == before
    assert (out / "shard-00000.h5").stat().st_mtime_ns == mtimes["shard-00000.h5"]  # untouched
    assert not list(out.glob("*.part"))


def test_a_truncated_shard_is_refused_and_left_alone(tmp_path, capsys):
    """A file that cannot even be opened cannot be told from a user's own: never deleted."""
    out = tmp_path / "run"
    assert render(out, count=4, k=2) == 0
    before = shard_bytes(out)
    path = out / "shard-00001.h5"
    with open(path, "r+b") as f:  # truncated, as by a crash of another tool
        f.truncate(os.path.getsize(path) // 2)
    cut = path.read_bytes()
    capsys.readouterr()
    assert render(out, count=4, k=2) == 2
    err = capsys.readouterr().err
    assert str(path) in err and "move it away" in err
    assert path.read_bytes() == cut
    path.rename(tmp_path / "aside.h5")
    assert render(out, count=4, k=2) == 0
    assert shard_bytes(out) == before


def test_resume_with_other_settings_is_refused(tmp_path, capsys):
    out = tmp_path / "run"
    assert render(out, count=2, k=2) == 0
    capsys.readouterr()
    assert render(out, "--seed", "5", count=2, k=2) == 2
    err = capsys.readouterr().err
    assert "run.toml" in err and "seed" in err


def test_analytic_renderer_and_baked_noise(tmp_path, tiny_cfg, tiny_cam):
    out = tmp_path / "an"
    assert render(out, "--renderer", "analytic", "--noise", "gaussian:0.01", count=2, k=2) == 0
    with shards.open_shard(out / "shard-00000.h5") as r:
        s = r.read(0)
    assert s.renderer == "analytic" and s.rays_per_particle == 0
    assert s.attrs["noise_kind"] == "gaussian" and s.attrs["noise_mu"] == 0.01
    # the noise-free image is the analytic one, normalised by its max
    exact, _ = render_image(tiny_cam, s.particles.astype(np.float64))
    clean = exact / s.attrs["raw_scale"]
    noise = s.raw - clean
    dark = clean == 0
    # N(mu, mu^2) added, then clipped at 0: in the dark, the mean is ~mu and the spread ~mu
    assert abs(noise[dark].mean() - 0.01) < 0.002 and 0.006 < noise[dark].std() < 0.012


def test_fixed_concentration_and_exr_format(tmp_path):
    out = tmp_path / "exr"
    assert (
        render(
            out, "--renderer", "analytic", "--concentration", "0.5", "--format", "exr", count=3, k=3
        )
        == 0
    )
    (f,) = out.glob("shard-*.exr")
    with shards.open_shard(f) as r:
        assert r.format == "exr" and r.ids() == [0, 1, 2]
        assert {r.read(i).concentration_ppm for i in r.ids()} == {0.5}


@pytest.mark.parametrize(
    ("extra", "words"),
    [
        (["--count", "0"], "--count"),
        (["--count", "-3"], "--count"),
        (["--count", "2", "--shard-index", "1"], "go together"),
        (["--count", "2", "--shard-index", "3", "--num-shards", "3"], "--shard-index"),
        (["--count", "2", "--workers", "0"], "--workers"),
        (["--count", "2", "--renderer", "analytic", "--rays", "10"], "--rays"),
        (["--count", "2", "--noise", "gaussian:x"], "--noise"),
        (["--count", "2", "--concentration", "0"], "--concentration"),
        (["--count", "2", "--samples-per-shard", "0"], "--samples-per-shard"),
    ],
)
def test_bad_arguments_exit_2_and_write_nothing(tmp_path, capsys, extra, words):
    out = tmp_path / "out"
    assert run_cli(["render", "--config", TINY, "--out", str(out), "--quiet", *extra]) == 2
    assert words in capsys.readouterr().err
    assert not out.exists()


def test_unwritable_output_folder(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    assert render(blocker / "sub", count=1, k=1) == 2
    err = capsys.readouterr().err
    assert "--out" in err and "cannot write" in err


def test_bad_config_exits_2(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text(
        (CONFIGS / "tiny.toml").read_text().replace("lenses = [11, 11]", "lenses = [12, 11]")
    )
    out = tmp_path / "out"
    assert run_cli(["render", "--config", str(bad), "--count", "1", "--out", str(out)]) == 2
    assert "mla.lenses[0]" in capsys.readouterr().err and not out.exists()


def _tmpfs(path):
    path.mkdir()
    r = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=96k", "tmpfs", str(path)], capture_output=True
    )
    return r.returncode == 0


def test_full_disk_is_reported_and_leaves_nothing_half_written(tmp_path, capsys):
    disk = tmp_path / "disk"
    if not _tmpfs(disk):
        pytest.skip("cannot mount a tmpfs here (needs root and mount rights)")
    try:
        rc = render(disk / "run", "--renderer", "analytic", count=6, k=1)
        err = capsys.readouterr().err
        assert rc == 1
        assert "No space left" in err or "space" in err.lower()
        assert not list((disk / "run").glob("*.part"))
        for f in (disk / "run").glob("shard-*"):
            shards.verify_shard(f)  # whatever was finished is whole
    finally:
        subprocess.run(["umount", str(disk)], check=False)


def test_sigterm_mid_run_leaves_only_whole_shards_and_resumes(tmp_path):
    out = tmp_path / "run"
    cmd = [
        sys.executable,
        "-m",
        "lfsim",
        "render",
        "--config",
        TINY,
        "--count",
        "400",
        "--samples-per-shard",
        "10",
        "--rays",
        "65536",
        "--out",
        str(out),
        "--quiet",
    ]
    proc = subprocess.Popen(
        preexec_fn=restore_sigint, args=cmd, cwd=ROOT, stderr=subprocess.PIPE, text=True
    )
    deadline = time.time() + 120
    while time.time() < deadline and not list(out.glob("shard-*.h5")):
        time.sleep(0.05)
    assert list(out.glob("shard-*.h5")), "no shard was finished in time"
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 143, err
    assert "resume" in err
    assert not list(out.glob("*.part"))
    done = sorted(out.glob("shard-*.h5"))
    for f in done:
        shards.verify_shard(f)
    assert len(done) < 40
    # running again resumes (here cut to the shards finished: only --count may change, and
    # shards beyond a cut count are refused, see test_reliability)
    first = done[0].read_bytes()
    n = 10 * len(done)
    proc = subprocess.run([*cmd[:7], str(n), *cmd[8:]], cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert "kept" in proc.stderr
    assert done[0].read_bytes() == first
    for i in range(len(done)):
        shards.verify_shard(out / f"shard-{i:05d}.h5", expected_ids=range(10 * i, 10 * i + 10))


def test_library_call_matches_the_generator(tmp_path, tiny_cfg):
    run = RunSettings(count=2, renderer="analytic", rays_per_particle=0, samples_per_shard=2)
    rep = render_dataset(tiny_cfg, run, tmp_path / "lib", progress=False)
    assert rep.rendered == [0] and rep.samples == 2
    with shards.open_shard(tmp_path / "lib" / "shard-00000.h5") as r:
        s = r.read(1)
    from lfsim.data.dataset import seed_for

    want = generate_particles(tiny_cfg, s.concentration_ppm, seed_for(0, 1, 0)).astype(np.float32)
    np.testing.assert_array_equal(s.particles, want)


def test_inspect_summarises_verifies_and_pictures(tmp_path, capsys):
    out = tmp_path / "run"
    assert render(out, count=3, k=2) == 0
    capsys.readouterr()
    png = tmp_path / "s.png"
    assert run_cli(["inspect", str(out), "--png", str(png), "--sample", "2"]) == 0
    text = capsys.readouterr().out
    assert "shard-00000.h5: ok" in text and "2 samples, ids 0..1" in text
    assert "concentrations (ppm): 0.2, 0.4" in text and "renderer mitsuba" in text
    assert "picture of sample 2" in text and png.stat().st_size > 10_000
    # a corrupt shard is reported, with exit status 1
    f = out / "shard-00001.h5"
    with open(f, "r+b") as fh:
        fh.truncate(f.stat().st_size // 3)
    assert run_cli(["inspect", str(f)]) == 1
    assert "CORRUPT" in capsys.readouterr().out
    assert run_cli(["inspect", str(tmp_path / "nothing")]) == 2


def _render_two(out, config, rays, sample):
    """``lfsim render`` of two samples of ``config`` with ``rays`` rays a particle: sample
    ``sample`` of the first shard."""
    args = [
        "render",
        "--config",
        str(CONFIGS / config),
        "--count",
        "2",
        "--out",
        str(out),
        "--rays",
        str(rays),
        "--quiet",
    ]
    assert run_cli(args) == 0
    with shards.open_shard(out / "shard-00000.h5") as r:
        return r.read(sample)


def test_small_scale_end_to_end(tmp_path):
    s = _render_two(tmp_path / "small", "small.toml", 4096, 1)
    assert s.raw.shape == (601, 601) and s.particles.shape[0] == round(0.2 * 625)


@pytest.mark.slow
def test_paper_scale_end_to_end(tmp_path):
    s = _render_two(tmp_path / "paper", "paper.toml", 1024, 0)
    assert s.raw.shape == (3001, 3001) and s.particles.shape[0] == 1988


def test_diffraction_option_is_applied_and_recorded(tmp_path, tiny_cam):
    from lfsim.renderers.diffraction import apply

    out = tmp_path / "dif"
    assert render(out, "--renderer", "analytic", "--diffraction-nm", "532", count=1, k=1) == 0
    with shards.open_shard(out / "shard-00000.h5") as r:
        s = r.read(0)
    assert s.attrs["diffraction_nm"] == 532.0
    exact, _ = render_image(tiny_cam, s.particles.astype(np.float64))
    want = apply(tiny_cam, exact, 532) / s.attrs["raw_scale"]
    # raw is float32: its values (<= 1) carry ~6e-8 rounding, the blur adds a few ulps
    np.testing.assert_allclose(s.raw, want, rtol=1e-6, atol=1e-6)
    assert render(tmp_path / "bad", "--diffraction-nm", "-1", count=1, k=1) == 2


def test_run_settings_validate_themselves_naming_the_field():
    from lfsim.common.settings import ConfigError

    ok = RunSettings(count=2, renderer="analytic", rays_per_particle=0)
    ok.validate()
    for kwargs, field in [
        ({"count": 0}, "count"),
        ({"count": 1, "samples_per_shard": 0}, "samples_per_shard"),
        ({"count": 1, "rays_per_particle": 0}, "rays_per_particle"),
        ({"count": 1, "renderer": "analytic"}, "rays_per_particle"),  # default rays, exact renderer
        ({"count": 1, "seed": -1}, "seed"),
        ({"count": 1, "concentration_ppm": -0.5}, "concentration_ppm"),
        ({"count": 1, "diffraction_nm": 2500.0}, "diffraction_nm"),
        ({"count": 1, "noise": "gaussian:x"}, "noise"),
        ({"count": 1, "sampling": "sobol"}, "sampling"),
    ]:
        with pytest.raises(ConfigError) as err:
            RunSettings(**kwargs).validate("run.toml")
        assert err.value.field == field and str(err.value).startswith("run.toml: ")
    with pytest.raises(ConfigError):  # render_dataset checks what a Python caller gives it too
        render_dataset(None, RunSettings(count=0), "unused", progress=False)
    assert RunSettings(count=1, noise="gaussian:1e-2").resolved().noise == "gaussian:0.01"


@pytest.mark.parametrize(
    ("extra", "words"),
    [
        (["--rays", "0"], "--rays must be >= 1"),
        (["--seed", "-1"], "--seed must be >= 0"),
        (["--diffraction-nm", "3000"], "--diffraction-nm must lie in [0, 2000] nm"),
        (["--renderer", "ptracer", "--sampling", "stratified"], "--sampling"),
    ],
)
def test_settings_errors_name_the_option(tmp_path, capsys, extra, words):
    out = tmp_path / "out"
    argv = ["render", "--config", TINY, "--out", str(out), "--quiet", "--count", "2", *extra]
    assert run_cli(argv) == 2
    assert words in capsys.readouterr().err
    assert not out.exists()


def test_run_toml_reads_back_with_the_settings_loader(tmp_path):
    from lfsim.common.settings import ConfigError
    from lfsim.data.dataset import load_run

    out = tmp_path / "out"
    assert render(out, "--renderer", "analytic", count=2, k=2) == 0
    cfg, run = load_run(out)
    assert run == RunSettings(
        count=2,
        renderer="analytic",
        rays_per_particle=0,
        sampling="independent",
        samples_per_shard=2,
    )
    assert cfg.name == "tiny"
    path = out / "run.toml"
    path.write_text(path.read_text().replace("count = 2", "count = -2"))
    with pytest.raises(ConfigError, match="count"):
        load_run(out)
