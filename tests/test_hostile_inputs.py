"""Damaged and hostile input files fed to the command lines (issue 25): a seeded mutation suite.

Every input kind the commands read (shards in HDF5 and EXR, pair shards, checkpoints and run
and model folders, model cards, calibration JSON, camera and fit TOML, lfsim's run.toml, volumes,
TIFF frames, HDF5 raw and white images) is damaged (emptied, truncated, a flipped bit, a zeroed
block, garbage appended: :mod:`tests.hostile.damage`; offsets drawn from a fixed seed), edited
(HDF5 datasets of the wrong dtype or shape, or missing; attributes of the wrong type) or has its
embedded text replaced (a shard's ``config_toml``, a volume's ``camera_toml``, a checkpoint's
run record, JSON fields: garbage, invalid TOML or JSON, invalid UTF-8, the wrong types), and fed
to each command that reads it. The policy (:mod:`tests.hostile.harness`, docs/reliability.md):
exit 2 with one ``PROG: error:`` line naming the file, no traceback, no signal death, no hang,
nothing left in the output folder; or exit 0 with whole outputs where the damage left a valid
file. The test id is ``KIND:DAMAGE:COMMAND``.

The default run takes a representative subset (a few offsets per kind, the fast commands, and
each slow command once or twice); ``-m slow`` runs the sweep: more offsets, every command.
"""

from __future__ import annotations

import numpy as np
import pytest

from tests.hostile import damage as D
from tests.hostile.harness import (
    Case,
    Target,
    argv_of,
    call_subprocess,
    check,
    listing,
    prepare,
    run_case,
)
from tests.hostile.inputs import build

SHARD = Target("shard.h5", "data", "shard-00000.h5")
EXR = Target("shard.exr", "exr", "shard-00000.exr")
PAIRS = Target("pairs.h5", "pairs", "shard-00000.h5")
RUN_BEST = Target("run/best.pt", "run", "best.pt")
RUN_LAST = Target("run/last.pt", "run", "last.pt")
SPLIT = Target("run/split.json", "run", "split.json")
MODEL_PT = Target("model/best.pt", "model", "best.pt")
CARD = Target("model/card.json", "model", "card.json")
CAL = Target("cal.json", "cal", "cal.json")
CAMERA = Target("camera.toml", "cfg", "tiny.toml")
FIT_TOML = Target("fit.toml", "cfg", "fit-tiny.toml")
RUN_TOML = Target("run.toml", "data", "run.toml")
VOLUME = Target("volume.h5", "vol", "a.h5")
TIF = Target("frame.tif", "raw", "frame.tif")
WHITE_TIF = Target("white.tif", "white", "white.tif")
RAW_H5 = Target("raw.h5", "raw", "raw.h5")
WHITE_H5 = Target("white.h5", "white", "white.h5")
LOG_CSV = Target("run/log.csv", "run", "log.csv")
REPORT_JSON = Target("report.json", "report", "report.json")
REPORT_MD = Target("report.md", "report", "report.md")

CAL_FIELDS = ("format", "version", "pixels", "lenses", "centre_px", "pitch_px", "rotation_deg",
              "subimage_diameter_px", "views_per_axis", "residual_field")  # fmt: skip
CARD_FIELDS = ("checkpoint", "checkpoint_sha256", "camera", "target", "model", "decoder")


def _bytes(kind: str, slow: bool, heads=(5, 300)) -> list[D.Damage]:
    if slow:
        return D.byte_damages(kind, heads=heads, k_trunc=4, k_flip=8, k_zero=3)
    return D.byte_damages(kind, heads=heads, k_trunc=1, k_flip=2, k_zero=1)


def _text_file(kind: str, edits: dict[str, tuple[str, str]]) -> list[D.Damage]:
    """A text file (TOML): garbage, half of it and junk, invalid UTF-8, and ``edits``
    (name -> (old, new): a replacement that keeps it well-formed with a wrong type)."""

    def put(fn):
        return lambda p: p.write_bytes(fn(p.read_bytes()))

    out = [
        D.Damage("text-garbage", put(lambda b: D.garbage_text(kind).encode())),
        D.Damage("text-invalid-toml", put(lambda b: b[: len(b) // 2] + b"\n[x\n= = ]]\n")),
        D.Damage("text-invalid-utf8", put(lambda b: D.INVALID_UTF8 + b)),
    ]
    for name, (old, new) in edits.items():
        out.append(D.Damage(f"text-{name}", put(lambda b, o=old, n=new: _replace(b, o, n)),
                            legal=name in LEGAL_EDITS))  # fmt: skip
    return out


#: edits that leave legal values (absurd ones): refused as the command meets them
LEGAL_EDITS = frozenset({"huge", "huge-width"})


def _replace(b: bytes, old: str, new: str) -> bytes:
    assert old.encode() in b, old
    return b.replace(old.encode(), new.encode(), 1)


def _h5_shard_edits() -> list[D.Damage]:
    ds, at, txt = D.replace_dataset, D.set_attr, D.with_attr_text
    e = D.h5_edit
    raw = "samples/0/raw"
    out = [
        e("raw-float64", ds(raw, lambda: np.zeros((201, 201)))),
        e("raw-int32", ds(raw, lambda: np.zeros((201, 201), np.int32))),
        e("raw-1d", ds(raw, lambda: np.zeros(201, np.float32))),
        e("raw-3d", ds(raw, lambda: np.zeros((2, 201, 201), np.float32))),
        e("raw-empty", ds(raw, lambda: np.zeros((0, 0), np.float32))),
        e("raw-other-sensor", ds(raw, lambda: np.zeros((100, 120), np.float32))),
        e("raw-missing", ds(raw, None)),
        e("particles-4cols", ds("samples/0/particles", lambda: np.zeros((5, 4), np.float32))),
        e("particles-missing", ds("samples/0/particles", None)),
        e("samples-missing", ds("samples", None)),
        e("sample-not-group", ds("samples/0", lambda: np.zeros(3))),
        e("attr-schema_version=str", at("/", "schema_version", "1")),
        e("attr-compression=int", at("/", "compression", 5)),
        e("attr-concentration=str", at("samples/0", "concentration_ppm", "lots")),
        e("attr-seed=float", at("samples/0", "seed", 0.5)),
        e("attr-renderer=int", at("samples/0", "renderer", 3)),
        e("attr-seed-missing", at("samples/0", "seed", None)),
    ]
    out += [e(f"config_toml-{n}", txt("/", "config_toml", f)) for n, f in D.BAD_TOML.items()]
    out.append(e("config_toml-missing", at("/", "config_toml", None)))
    return out


def _exr_text_edits() -> list[D.Damage]:
    """An EXR shard written again by lfsim's writer with another config_toml (text only: the
    writer takes a str)."""

    def rewrite(edit):
        def f(p):
            from lfsim.data.shards import open_shard, write_shard

            with open_shard(p) as r:
                samples, cfg = [r.read(i) for i in r.ids()], r.config_toml
                root = dict(r.root_attrs)
            p.unlink()
            write_shard(p, samples, config_toml=edit(cfg), fmt="exr", root_attrs=root)

        return f

    names = ("garbage", "invalid-toml", "wrong-type", "wrong-table", "empty")
    return [D.Damage(f"config_toml-{n}", rewrite(D.BAD_TOML[n])) for n in names]


def _h5_image_edits(name: str, shape: tuple[int, ...]) -> list[D.Damage]:
    """A root dataset ``name`` (raw, volume) of the wrong dtype, shape or kind, or missing."""
    ds, e = D.replace_dataset, D.h5_edit
    nd = len(shape)
    return [
        e(f"{name}-float64", ds(name, lambda: np.zeros(shape))),
        e(f"{name}-uint16", ds(name, lambda: np.full(shape, 7, np.uint16))),
        e(f"{name}-bool", ds(name, lambda: np.ones(shape, bool))),
        e(f"{name}-complex", ds(name, lambda: np.zeros(shape, np.complex64))),
        e(f"{name}-strings", ds(name, lambda: np.array(["a", "b"], dtype=object))),
        e(f"{name}-{nd - 1}d", ds(name, lambda: np.zeros(shape[1:], np.float32))),
        e(f"{name}-{nd + 1}d", ds(name, lambda: np.zeros((2, *shape), np.float32))),
        e(f"{name}-empty", ds(name, lambda: np.zeros((0,) * nd, np.float32))),
        e(f"{name}-scalar", ds(name, lambda: np.float32(1))),
        e(f"{name}-missing", ds(name, None)),
        e(f"{name}-group", lambda h: (h.__delitem__(name), h.create_group(name))),
    ]


def _volume_edits() -> list[D.Damage]:
    at, e = D.set_attr, D.h5_edit
    out = _h5_image_edits("volume", (71, 5, 5))
    out += [
        e("volume-other-shape", D.replace_dataset("volume", lambda: np.zeros((71, 6, 5), np.float32))),
        e("origin_mm-missing", at("/", "origin_mm", None)),
        e("origin_mm=str", at("/", "origin_mm", "here")),
        e("spacing_mm-2", at("/", "spacing_mm", np.array([0.1, 0.1]))),
        e("spacing_mm-0", at("/", "spacing_mm", np.zeros(3))),
        e("spacing_mm-nan", at("/", "spacing_mm", np.array([0.1, np.nan, 0.1]))),
    ]
    out += [e(f"camera_toml-{n}", D.with_attr_text("/", "camera_toml", f))
            for n, f in D.BAD_TOML.items()]  # fmt: skip
    return out


def _raw_h5_edits() -> list[D.Damage]:
    out = _h5_image_edits("raw", (201, 201))
    out.append(D.h5_edit("raw-other-sensor", D.replace_dataset("raw", lambda: np.zeros((100, 120), np.float32))))
    out += [D.h5_edit(f"config_toml-{n}", D.with_attr_text("/", "config_toml", f))
            for n, f in D.BAD_TOML.items()]  # fmt: skip
    return out


CAMERA_EDITS = {"wrong-type": ("focal_length_mm = 100.0", 'focal_length_mm = "100"'),
                "wrong-list": ("pixels = [201, 201]", 'pixels = ["a", 201]'),
                "unknown-table": ("[sensor]", "[sensors]"),
                "nan": ("pixel_um = 5.5", "pixel_um = nan"),
                "huge": ("pixels = [201, 201]", "pixels = [201, 99999999999999999]")}  # fmt: skip
FIT_EDITS = {"wrong-type": ("epochs = 3", 'epochs = "3"'),
             "wrong-list": ("lr = 1e-3", "lr = [1e-3]"),
             "table-is-value": ("[model]", "model = 5\n[model_]"),
             "huge-width": ('preset = "tiny"', 'preset = "tiny"\nwidth = 1e9')}  # fmt: skip
LOG_EDITS = {"seconds=str": ("seconds\r\n", "seconds\r\n0,0,0.001,1.0,nan,nan,soon\r\n"),
             "seconds=inf": ("seconds\r\n", "seconds\r\n0,0,0.001,1.0,nan,nan,1e999\r\n"),
             "short-row": ("seconds\r\n", "seconds\r\n0,0\r\n")}  # fmt: skip
REPORT_FIELDS = ("data", "machine", "results", "positions")
RUN_TOML_EDITS = {"wrong-type": ("count = 4", 'count = "4"'),
                  "identity-wrong-type": ("schema_version = 1", "schema_version = [1]"),
                  "missing-identity": ("[identity]", "[identity_]")}  # fmt: skip


def cases(slow: bool) -> list[Case]:
    """The matrix: the default subset (``slow=False``) or the sweep (``slow=True``)."""
    out: list[Case] = []

    def add(target, damages, clis, *, only_slow=False):
        if only_slow and not slow:
            return
        out.extend(Case(target, d, c, slow) for d in damages for c in clis)

    fast_shard_clis = ("inspect", "decode", "reconstruct")
    slow_shard_clis = ("evaluate", "fit", "render-resume")
    # shards: bytes, HDF5 edits, the embedded config
    add(SHARD, _bytes("shard.h5", slow), fast_shard_clis)
    if slow:
        add(SHARD, _bytes("shard.h5", True), slow_shard_clis)
    else:  # the slow commands once or twice
        d = {str(x): x for x in _bytes("shard.h5", False)}
        add(SHARD, [d["trunc@-1"], d["pad+1024"]], ("evaluate", "fit"))
    edits = _h5_shard_edits()
    add(SHARD, edits if slow else edits[::2], ("decode", "reconstruct", "inspect"))
    text = {str(x): x for x in edits if str(x).startswith("config_toml")}
    some = [text["config_toml-invalid-toml"], text["config_toml-invalid-utf8"],
            text["config_toml-wrong-type"]]  # fmt: skip
    add(SHARD, list(text.values()) if slow else some, ("fit", "evaluate"))
    add(SHARD, list(text.values()), ("render-resume",), only_slow=True)
    add(EXR, _bytes("shard.exr", slow, heads=(3, 200)), ("inspect", "decode", "reconstruct"))
    add(EXR, _exr_text_edits(), ("decode", "reconstruct", "inspect"))
    add(PAIRS, _bytes("pairs.h5", slow)[::1 if slow else 3], ("piv-pairs",))
    add(PAIRS, [text["config_toml-invalid-toml"], text["config_toml-not-text"]], ("piv-pairs",))
    # checkpoints, run and model folders
    ck_bytes = _bytes("checkpoint", slow, heads=(2, 40))
    add(RUN_BEST, ck_bytes, ("reconstruct-run",))
    add(RUN_BEST, ck_bytes, ("export", "evaluate-run"), only_slow=True)
    add(RUN_BEST, D.checkpoint_damages(slow), ("reconstruct-run", "export"))
    add(RUN_BEST, D.checkpoint_damages(True), ("evaluate-run",), only_slow=True)
    add(RUN_LAST, ck_bytes[::1 if slow else 4], ("reconstruct-last",))
    add(RUN_LAST, ck_bytes, ("fit-resume",), only_slow=True)
    add(RUN_LAST, D.checkpoint_damages(slow), ("fit-resume",), only_slow=True)
    add(SPLIT, D.json_damages(), ("fit-resume", "evaluate-run"), only_slow=True)
    add(MODEL_PT, ck_bytes[::1 if slow else 3], ("reconstruct-run",))
    card = [*D.json_damages(), *D.json_field_damages("card", CARD_FIELDS, every=slow)]
    add(CARD, card, ("reconstruct-run",))
    add(CARD, card, ("evaluate-run",), only_slow=True)
    log = [*_bytes("log.csv", slow, heads=(1, 30)), *_text_file("log", LOG_EDITS)]
    add(LOG_CSV, log if slow else log[::3], ("export",))
    report = [*D.json_damages(), *D.json_field_damages("report", REPORT_FIELDS, every=slow)]
    add(REPORT_JSON, report, ("export-report",))
    add(REPORT_MD, [D.empty(), *_text_file("report.md", {})], ("export-report",))
    # pair shards: the flow and dt_s attributes
    pair_attrs = [D.h5_edit("attr-flow=garbage", D.set_attr("/", "flow", D.garbage_text("flow"))),
                  D.h5_edit("attr-flow=int", D.set_attr("/", "flow", 3)),
                  D.h5_edit("attr-dt_s=str", D.set_attr("/", "dt_s", "soon")),
                  D.h5_edit("attr-dt_s=-1", D.set_attr("/", "dt_s", -1.0)),
                  D.h5_edit("attr-frame=str", D.set_attr("samples/0", "frame", "A"))]  # fmt: skip
    add(PAIRS, pair_attrs, ("piv-pairs", "inspect"))
    add(PAIRS, pair_attrs, ("evaluate-flows",), only_slow=True)
    add(PAIRS, _bytes("pairs.h5", slow)[:: 1 if slow else 4], ("evaluate-flows",))
    # calibration JSON
    cal = [*_bytes("cal.json", slow, heads=(1, 30)), *D.json_damages(),
           *D.json_field_damages("cal", CAL_FIELDS, every=slow)]  # fmt: skip
    add(CAL, cal, ("decode-cal",))
    add(CAL, cal, ("reconstruct-cal",), only_slow=True)
    # configs
    camera = [*_bytes("camera.toml", slow, heads=(1, 30)), *_text_file("camera", CAMERA_EDITS)]
    add(CAMERA, camera, ("config", "decode-config"))
    add(CAMERA, camera, ("render", "calibrate-config"), only_slow=True)
    fit_toml = [*_bytes("fit.toml", slow, heads=(1, 30)), *_text_file("fit", FIT_EDITS)]
    add(FIT_TOML, fit_toml if slow else fit_toml[::2], ("fit-config",))
    run_toml = [*_bytes("run.toml", slow, heads=(1, 30)), *_text_file("run", RUN_TOML_EDITS)]
    add(RUN_TOML, run_toml if slow else run_toml[::2], ("render-resume",))
    # volumes
    add(VOLUME, [*_bytes("volume.h5", slow), *_volume_edits()], ("piv",))
    # camera frames and HDF5 images
    add(TIF, _bytes("frame.tif", slow, heads=(2, 9)), ("decode-tif",))
    add(TIF, _bytes("frame.tif", slow, heads=(2, 9)), ("reconstruct-image", "decode-dark"),
        only_slow=True)  # fmt: skip
    add(WHITE_TIF, _bytes("white.tif", slow, heads=(2, 9)), ("calibrate",), only_slow=True)
    raw_edits = _raw_h5_edits()
    add(RAW_H5, [*_bytes("raw.h5", slow), *raw_edits], ("decode-image",))
    add(RAW_H5, raw_edits if slow else raw_edits[::4], ("reconstruct-image",))
    add(WHITE_H5, [*_bytes("white.h5", slow), *_raw_h5_edits()], ("calibrate",), only_slow=True)
    return out


DEFAULT = cases(slow=False)
SWEEP = [c for c in cases(slow=True) if str(c) not in {str(d) for d in DEFAULT}]


@pytest.fixture(scope="session")
def pristine(tmp_path_factory):
    return build(tmp_path_factory.mktemp("hostile") / "pristine")


@pytest.mark.parametrize("case", DEFAULT, ids=str)
def test_a_damaged_input_is_refused_cleanly_or_read_whole(case, pristine, tmp_path, capfd):
    run_case(case, pristine, tmp_path, capfd)


@pytest.mark.slow
@pytest.mark.parametrize("case", SWEEP, ids=str)
def test_the_sweep_of_damaged_inputs(case, pristine, tmp_path, capfd):
    run_case(case, pristine, tmp_path, capfd)


def _by_id(cases_: list[Case], ids: list[str]) -> list[Case]:
    by = {str(c): c for c in cases_}
    return [by[i] for i in ids]


#: a few cases through a child process: no signal death, no hang, HDF5's and torch's own
#: native code included
SUBPROCESS = [
    "shard.h5:trunc@-1:decode",
    "run/best.pt:trunc@-1:reconstruct-run",
    "volume.h5:zero@0+512:piv",
]
SUBPROCESS_SLOW = [
    "shard.exr:trunc@-1:reconstruct",
    "frame.tif:trunc@-1:decode-tif",
    "cal.json:text-invalid-utf8:decode-cal",
    "shard.h5:config_toml-invalid-utf8:decode",
]


def _in_subprocess(case: Case, pristine, tmp_path):
    work, out = prepare(case, pristine, tmp_path)
    before = listing(out)
    res = call_subprocess(argv_of(case, pristine, work, out), timeout=120)
    assert isinstance(res.rc, int) and res.rc >= 0, f"{case}: died or hung: {res}"
    check(case, res, work, out, before)


@pytest.mark.parametrize("case", _by_id(cases(True), SUBPROCESS), ids=str)
def test_in_a_child_process_no_signal_death_or_hang(case, pristine, tmp_path):
    _in_subprocess(case, pristine, tmp_path)


@pytest.mark.slow
@pytest.mark.parametrize("case", _by_id(cases(True), SUBPROCESS_SLOW), ids=str)
def test_in_a_child_process_the_sweep(case, pristine, tmp_path):
    _in_subprocess(case, pristine, tmp_path)


def test_the_matrix_is_seeded_and_named():
    """The same cases every run (the offsets and garbage come from a fixed seed), each id once,
    and the default run is a subset of the sweep's commands and kinds."""
    assert [str(c) for c in cases(False)] == [str(c) for c in DEFAULT]
    ids = [str(c) for c in DEFAULT + SWEEP]
    assert len(ids) == len(set(ids))
    assert D.offsets("shard.h5", 3) == D.offsets("shard.h5", 3)
    kinds = {c.target.kind for c in DEFAULT}
    assert kinds >= {"shard.h5", "shard.exr", "run/best.pt", "cal.json", "camera.toml",
                     "fit.toml", "volume.h5", "frame.tif", "raw.h5"}  # fmt: skip
