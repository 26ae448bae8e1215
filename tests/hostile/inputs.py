"""The pristine inputs the mutation suite damages, made once per session on the tiny camera
(about 10 s): each lives in a folder of its own, so that a case copies only the folder of the
file it damages.

====== ===============================================================================
folder what it holds
====== ===============================================================================
data   ``lfsim render`` (analytic, 4 samples, one HDF5 shard) with its ``run.toml``
exr    the same camera as an EXR shard (2 samples)
pairs  one image pair of a uniform flow (schema 2) for ``lftrain piv --input``
run    a one-epoch ``lftrain fit`` of ``data`` (last.pt, best.pt, fit.json, split.json ...)
model  ``lftrain export`` of ``run`` (best.pt, card.json, README.md)
cal    ``lftrain calibrate`` of the white image: cal.json
white  ``lfsim white``: white.h5, and the same image as a 16-bit TIFF (white.tif)
raw    sample 0 as an HDF5 file with a root ``raw`` (raw.h5) and as a 16-bit TIFF (frame.tif)
vol    ``lftrain reconstruct`` of samples 0 and 1: a.h5, b.h5
cfg    the tiny camera config (tiny.toml) and its fit config (fit-tiny.toml)
report an evaluation report as ``lftrain export --report`` reads it (report.json, report.md)
====== ===============================================================================
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import h5py
import numpy as np

from lfsim.cli import main as lfsim_main
from lfsim.data.shards import open_shard
from lftrain.cli import main as lftrain_main
from tests.helpers import CONFIGS, run_cli

#: what a successful command's output must look like (shapes on the tiny camera)
VIEWS_SHAPE = (324, 5, 5)
VOLUME_SHAPE = (71, 5, 5)


#: the pristine folders (module docstring)
FOLDERS = ("data", "exr", "pairs", "run", "model", "cal", "white", "raw", "vol", "cfg", "report")


def _ok(main, argv) -> None:
    rc = run_cli(main, [str(a) for a in argv])
    assert rc == 0, f"building the pristine inputs: {argv} exited {rc}"


def build(root: Path) -> dict[str, Path]:
    """Make every pristine input under ``root``; returns folder name -> path."""
    import tifffile  # heavy: tifffile

    root.mkdir(parents=True, exist_ok=True)
    P = {name: root / name for name in FOLDERS}
    tiny, fit_tiny = CONFIGS / "tiny.toml", CONFIGS / "fit-tiny.toml"
    P["cfg"].mkdir()
    shutil.copy(tiny, P["cfg"] / "tiny.toml")
    shutil.copy(fit_tiny, P["cfg"] / "fit-tiny.toml")
    render = ["render", "--config", tiny, "--renderer", "analytic", "--quiet"]
    _ok(lfsim_main, [*render, "--count", 4, "--samples-per-shard", 4, "--out", P["data"]])
    _ok(lfsim_main, [*render, "--count", 2, "--samples-per-shard", 2, "--format", "exr",
                     "--out", P["exr"]])  # fmt: skip
    _ok(lfsim_main, [*render, "--count", 1, "--flow", "uniform", "--dt", "0.001",
                     "--out", P["pairs"]])  # fmt: skip
    P["white"].mkdir()
    _ok(lfsim_main, ["white", "--config", tiny, "--out", P["white"] / "white.h5"])
    with h5py.File(P["white"] / "white.h5", "r") as f:
        white = f["raw"][()]
    tifffile.imwrite(P["white"] / "white.tif", np.round(white * 65535).astype(np.uint16))
    _ok(lftrain_main, ["calibrate", "--input", P["white"] / "white.h5", "--config", tiny,
                       "--out", P["cal"] / "cal.json"])  # fmt: skip
    _ok(lftrain_main, ["fit", "--config", fit_tiny, "--data", P["data"], "--out", P["run"],
                       "--epochs", 1, "--quiet"])  # fmt: skip
    _ok(lftrain_main, ["export", "--run", P["run"], "--out", P["model"]])
    shard = P["data"] / "shard-00000.h5"
    with open_shard(shard) as r:
        s, cfg = r.read(0), r.config_toml
    P["raw"].mkdir()
    with h5py.File(P["raw"] / "raw.h5", "w") as f:
        f["raw"] = s.raw
        f.attrs["config_toml"] = cfg
    peak = float(s.raw.max())
    tifffile.imwrite(P["raw"] / "frame.tif", np.round(s.raw / peak * 65535).astype(np.uint16))
    for sid, name in ((0, "a.h5"), (1, "b.h5")):
        _ok(lftrain_main, ["reconstruct", "--run", P["run"], "--input", shard, "--sample", sid,
                           "--out", P["vol"] / name])  # fmt: skip
    P["report"].mkdir()
    report = {"data": str(P["data"]), "machine": "test", "results": {"lf-dnn": {"q": 0.5}},
              "positions": {"noise_free": {"recall": 0.5}}}  # fmt: skip
    (P["report"] / "report.json").write_text(json.dumps(report))
    (P["report"] / "report.md").write_text("# Evaluation\n\n| C | Q |\n|---|---|\n| 0.2 | 0.5 |\n")
    return P
