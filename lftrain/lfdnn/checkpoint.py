"""Checkpoints: save, load (``weights_only=True``), version, RNG state, the network.

A checkpoint is a plain dict saved with ``torch.save`` and loaded with ``weights_only=True``:
tensors, numbers, strings, lists and dicts only (never pickled objects). Version 2:

* ``version`` (2), ``model`` (state dict), ``optimizer``, ``scheduler``, ``epoch`` (finished
  epochs), ``step``, ``best_val``, ``history`` (log.csv's rows), ``rng`` (torch, numpy and
  Python states: :func:`rng_state`);
* ``run``: the run record (:class:`lftrain.lfdnn.run.RunRecord`: camera, decoder, target model, split,
  network shape, training settings), read back by :func:`load_checkpoint` as a ``RunRecord``.

**Version 1** (before the run record) held ``model_config``, ``fit_config``, ``camera_toml`` and
``data`` (the CLI's dataset info) instead of ``run``. It is upgraded on load by this documented
mapping (:func:`upgrade_v1`), exact for every checkpoint ``lftrain fit`` wrote:

* ``run.camera_toml`` <- ``camera_toml``; ``run.model`` <- ``model_config``; ``run.fit`` <-
  ``fit_config``; ``run.data`` <- ``data.data``;
* ``run.decoder`` <- ``data.decoder`` (views, orientation, interpolation);
* ``run.target.spread`` <- ``"trilinear"`` and ``run.split.seed`` <- 0: the only values the
  version-1 command line could train with.

A version-1 checkpoint without ``data.decoder`` (``fit()`` called from Python) is refused: its
view orientation is unknown, and guessing it is the silent fallback the record exists to end.

**Integrity** (:func:`load_checkpoint`). Before ``torch.load`` every member of the zip
archive is checked against the CRC-32 stored with it (:func:`verify_archive`): a flipped bit in
a weight, which ``torch.load`` would read silently, is a :class:`CheckpointError` naming the file
and the member. CRCs rather than a SHA-256 in the run record: they are in every checkpoint
``torch.save`` ever wrote (version 1, version 2, the shipped models: nothing to migrate), cover
every member (weights, optimiser state, the pickled record itself), and a hash of the state
could not be stored inside the state it hashes. They guard against damage, not against a
deliberate edit (the model card's ``checkpoint_sha256`` pins a shipped file). After loading,
every floating tensor of ``model`` must be finite (:func:`check_finite`): NaN weights are
refused, naming the tensor. A checkpoint is written in memory and then to disk
(:func:`save_checkpoint`): a full disk fails cleanly, naming the file, and leaves the previous
checkpoint whole.

**A model folder** (``models/NAME/``, what ships with the code; :func:`export_model` writes
one from a run): ``best.pt``, a version-2 checkpoint holding only ``model``, ``run`` and the
training history (no optimiser or RNG state: it is for use, not for resuming), beside
``card.json`` (the model card: the checkpoint's sha256, camera, target model, network, the
command that trained it, data seeds, training time and machine, metrics) and ``README.md`` (the
card for people). :func:`load_run_checkpoint` checks a folder's card against its checkpoint and
refuses a card that does not match (another file, camera, target model or network).

This module never imports the training loop (:mod:`lftrain.lfdnn.fit`): ``lftrain reconstruct`` and
``lftrain evaluate`` load checkpoints through it alone.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import math
import random
import re
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from lfsim.common.finite import nonfinite
from lfsim.common.io import write_bytes
from lftrain.common.errors import CheckpointError  # defined without torch: the CLI maps it
from lftrain.common.outputs import staged_folder
from lftrain.data.dataset import SPLIT_FRACTIONS, SPLIT_RULE
from lftrain.lfdnn.model import LFDNN
from lftrain.lfdnn.run import RECORD_KEY, RunRecord

__all__ = [
    "CHECKPOINT_VERSION",
    "CheckpointError",
    "save_checkpoint",
    "load_checkpoint",
    "load_run_checkpoint",
    "model_from_checkpoint",
    "check_weights",
    "check_bookkeeping",
    "rng_state",
    "set_rng_state",
    "upgrade_v1",
    "CARD",
    "export_model",
    "check_card",
    "training_seconds",
    "verify_archive",
    "check_finite",
]

#: the model card's file name in a run or model folder
CARD = "card.json"

CHECKPOINT_VERSION = 2


def rng_state() -> dict:
    """The torch, numpy (legacy global) and Python generators' states, as plain data."""
    return {
        "torch": torch.get_rng_state(),
        # the legacy global generator: saved because libraries may draw from it
        "numpy": np.random.get_state()[1].tolist(),  # noqa: NPY002
        "numpy_pos": int(np.random.get_state()[2]),  # noqa: NPY002
        "python": list(random.getstate()[1]),
    }


def set_rng_state(s: dict) -> None:
    """Restore the states :func:`rng_state` saved."""
    torch.set_rng_state(s["torch"])
    np.random.set_state(("MT19937", np.array(s["numpy"], dtype=np.uint32), s["numpy_pos"], 0, 0.0))  # noqa: NPY002
    random.setstate((3, tuple(s["python"]), None))


def save_checkpoint(path: str | Path, state: dict[str, Any], record: RunRecord) -> None:
    """Write ``state`` (the keys of the module docstring but ``version`` and ``run``) with the
    run record, atomically: serialised in memory, then written and flushed
    (:func:`lfsim.common.io.write_bytes`), so that a full disk is an
    :class:`lfsim.common.errors.EnvironmentFailure` naming ``path`` and the previous file stays whole."""
    full = {"version": CHECKPOINT_VERSION, **state, RECORD_KEY: record.to_dict()}
    buf = io.BytesIO()
    torch.save(full, buf)
    write_bytes(Path(path), buf.getvalue(), what="checkpoint")


def verify_archive(path: str | Path) -> None:
    """Check every member of a checkpoint's zip archive (``torch.save``'s format) against the
    CRC-32 stored beside it (:meth:`zipfile.ZipFile.testzip`): ``torch.load`` does not, so a
    flipped bit in a weight would load silently. :class:`CheckpointError` names the file and the
    damaged member. Costs one read of the file (~1 ms per MB)."""
    path = Path(path)
    try:
        with zipfile.ZipFile(path) as z:
            bad = z.testzip()
    except (zipfile.BadZipFile, zipfile.LargeZipFile, EOFError, ValueError, NotImplementedError) as exc:
        raise CheckpointError(
            f"{path}: not a readable lftrain checkpoint (not an intact zip archive, the format "
            f"torch.save writes: {exc})"
        ) from None
    except OSError as exc:
        if exc.errno is None:  # zlib/zipfile errors on damaged headers, not the machine's
            raise CheckpointError(f"{path}: not a readable lftrain checkpoint ({exc})") from None
        raise
    if bad is not None:
        raise CheckpointError(
            f"{path}: damaged: the bytes of {bad!r} do not match the CRC-32 stored with them "
            "(the file changed after it was written): restore it from a copy or train again"
        )


def check_finite(path: str | Path, state: Any, key: str = "model") -> None:
    """Every floating tensor of a state dict finite, else :class:`CheckpointError` naming the
    file and the tensor (a diverged run, or weights damaged before they were saved)."""
    if not isinstance(state, dict):
        raise CheckpointError(f"{path}: {key}: not a state dict (got {type(state).__name__})")
    for name, v in state.items():
        if not isinstance(v, torch.Tensor):
            raise CheckpointError(f"{path}: {key}.{name}: not a tensor (got {type(v).__name__})")
        why = nonfinite(v.detach().float().cpu()) if v.is_floating_point() else None
        if why:
            raise CheckpointError(
                f"{path}: {key}.{name}: {why} (a diverged run, or damaged weights): the network "
                "cannot be used"
            )


def upgrade_v1(ck: dict, path: str | Path) -> dict:
    """A version-1 checkpoint in version-2 form (module docstring: the mapping)."""
    data = ck.get("data") or {}
    if "decoder" not in data:
        raise CheckpointError(
            f"{path}: an lftrain checkpoint of version 1 without a decoder record (fitted from "
            "Python): its view orientation is unknown, so it cannot be upgraded to version "
            f"{CHECKPOINT_VERSION}; fit the run again"
        )

    run = {
        "camera_toml": ck["camera_toml"],
        "decoder": dict(data["decoder"]),
        "target": {"spread": "trilinear"},
        "split": {"rule": SPLIT_RULE, "seed": 0, "fractions": list(SPLIT_FRACTIONS)},
        "model": dict(ck["model_config"]),
        "fit": dict(ck["fit_config"]),
        "data": str(data.get("data", "")),
    }
    old = ("model_config", "fit_config", "camera_toml", "data")
    return {**{k: v for k, v in ck.items() if k not in old}, "version": 2, RECORD_KEY: run}


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict:
    """Load a checkpoint with ``weights_only=True`` (no arbitrary unpickling); ``ck["run"]`` is
    its :class:`~lftrain.lfdnn.run.RunRecord`. Raises :class:`CheckpointError` (or a
    :class:`lfsim.common.settings.ConfigError` naming the record's key)."""
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"{path}: no such checkpoint")
    if path.is_dir():
        raise CheckpointError(f"{path}: a folder, not a checkpoint file")
    verify_archive(path)
    try:
        ck = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # noqa: BLE001 - a corrupt file is reported, never half-loaded
        raise CheckpointError(f"{path}: not a readable lftrain checkpoint ({_why(exc)})") from None
    version = ck.get("version") if isinstance(ck, dict) else None
    if version == 1:
        ck = upgrade_v1(ck, path)
    elif version != CHECKPOINT_VERSION:
        raise CheckpointError(
            f"{path}: not an lftrain checkpoint of version {CHECKPOINT_VERSION} (or 1, upgraded "
            f"on load); it has version {version!r}"
        )
    if RECORD_KEY not in ck:
        raise CheckpointError(f"{path}: {RECORD_KEY}: missing (the run record)")
    if "model" not in ck:
        raise CheckpointError(f"{path}: model: missing (the network's weights)")
    check_finite(path, ck["model"])
    check_bookkeeping(path, ck)
    ck[RECORD_KEY] = RunRecord.from_dict(ck[RECORD_KEY], path)
    check_weights(path, ck["model"], ck[RECORD_KEY], ck.get("optimizer"))
    return ck


#: a checkpoint's bookkeeping key -> (what it must be, the test): checked when present
_BOOKKEEPING: dict[str, tuple[str, Any]] = {
    "epoch": ("an integer >= 0", lambda v: type(v) is int and v >= 0),
    "step": ("an integer >= 0", lambda v: type(v) is int and v >= 0),
    "best_val": ("a number", lambda v: type(v) in (int, float)),
    "history": ("a list of tables", lambda v: _is_tables(v)),
    "schedule": ("a list of tables", lambda v: _is_tables(v)),
    "optimizer": ("a table", lambda v: isinstance(v, dict)),
    "scheduler": ("a table", lambda v: isinstance(v, dict)),
    "rng": ("the states rng_state() saves", lambda v: _is_rng_state(v)),
}


def _is_tables(v: Any) -> bool:
    return isinstance(v, list) and all(isinstance(x, dict) for x in v)


def _is_rng_state(v: Any) -> bool:
    """Whether ``v`` has the layout of :func:`rng_state` (what :func:`set_rng_state` restores)."""

    def ints(x, n):
        return isinstance(x, list) and len(x) == n and all(type(i) is int for i in x)

    return (
        isinstance(v, dict)
        and isinstance(v.get("torch"), torch.Tensor)
        and v["torch"].dtype == torch.uint8
        and v["torch"].ndim == 1
        and ints(v.get("numpy"), 624)
        and type(v.get("numpy_pos")) is int
        and 0 <= v["numpy_pos"] <= 624
        and ints(v.get("python"), 625)
    )


def check_bookkeeping(path: str | Path, ck: dict) -> None:
    """The checkpoint's epoch, step, best validation loss, history, schedule, optimiser and RNG
    states of the types fit writes, else :class:`CheckpointError` naming the file and the key
    (reconstruct, export and ``fit --resume`` read them: a damaged record, not a traceback)."""
    for key, (what, ok) in _BOOKKEEPING.items():
        if key in ck and not ok(ck[key]):
            raise CheckpointError(
                f"{path}: {key}: must be {what} (got {type(ck[key]).__name__} {ck[key]!r:.60})"
            )


def check_weights(
    path: str | Path, state: dict, record: RunRecord, optimizer: dict | None = None
) -> None:
    """The weights are those of the network the record describes (``run.model``): the same
    tensor names and shapes, else :class:`CheckpointError` naming the file and the tensor (a
    record and weights of two networks: ``load_state_dict`` would fail with a traceback); so is
    the optimiser's state, when given (one group of the network's parameters, moments of their
    shapes: what ``fit --resume`` loads). The network is built on the meta device: nothing is
    allocated."""
    try:
        with torch.device("meta"):
            net = LFDNN.from_config(record.model.config())
    except (ValueError, TypeError, RuntimeError) as exc:
        raise CheckpointError(f"{path}: {RECORD_KEY}.model: not a network ({exc})") from None
    want = {k: tuple(v.shape) for k, v in net.state_dict().items()}
    have = {k: tuple(v.shape) for k, v in state.items()}
    for name in sorted(set(want) | set(have)):
        if name not in have:
            problem = f"missing (the network of {RECORD_KEY}.model has it, {want[name]})"
        elif name not in want:
            problem = f"not a tensor of the network {RECORD_KEY}.model describes"
        elif have[name] != want[name]:
            problem = f"shape {have[name]}, the network of {RECORD_KEY}.model has {want[name]}"
        else:
            continue
        raise CheckpointError(f"{path}: model.{name}: {problem}: the weights and the record differ")
    if optimizer is not None:
        _check_optimizer(path, optimizer, [tuple(p.shape) for p in net.parameters()])


def _check_optimizer(path: str | Path, opt: dict, shapes: list[tuple[int, ...]]) -> None:
    groups, state = opt.get("param_groups"), opt.get("state")
    if not (
        isinstance(groups, list)
        and all(isinstance(g, dict) and isinstance(g.get("params"), list) for g in groups)
        and isinstance(state, dict)
    ):
        raise CheckpointError(f"{path}: optimizer: not an optimiser's state (param_groups, state)")
    ids = [i for g in groups for i in g["params"]]
    if len(groups) != 1 or ids != list(range(len(shapes))):
        raise CheckpointError(
            f"{path}: optimizer.param_groups: {len(ids)} parameters in {len(groups)} group(s), "
            f"the network of {RECORD_KEY}.model has {len(shapes)} in one"
        )
    for i, st in state.items():
        if type(i) is not int or not 0 <= i < len(shapes) or not isinstance(st, dict):
            raise CheckpointError(f"{path}: optimizer.state: entry {i!r} is no parameter's state")
        for name, v in st.items():
            if isinstance(v, torch.Tensor) and v.ndim > 0 and tuple(v.shape) != shapes[i]:
                raise CheckpointError(
                    f"{path}: optimizer.state.{i}.{name}: shape {tuple(v.shape)}, the parameter "
                    f"has {shapes[i]}"
                )


def _why(exc: Exception) -> str:
    """One line for why ``torch.load`` refused a file. weights_only's refusal of a pickled
    object (torch's message spans lines and suggests ``weights_only=False``, which would run the
    file's code) names the object instead."""
    text = str(exc)
    if "weights only" in text.lower() or "weights_only" in text:
        m = re.search(r"GLOBAL ([\w.]+)", text)
        what = f" ({m.group(1)})" if m else ""
        return (
            f"it holds a pickled object{what} that is not plain data: refused, unpickling it "
            "could run code"
        )
    return " ".join(text.split()) or type(exc).__name__


def load_run_checkpoint(run: str | Path, which: str = "best") -> dict:
    """The checkpoint ``which`` (best, last) of a run folder, or the checkpoint file ``run``.
    A folder with a model card (``card.json``) must match it (:func:`check_card`)."""
    run = Path(run)
    path = run / f"{which}.pt" if run.is_dir() else run
    ck = load_checkpoint(path)
    card = path.parent / CARD
    if card.exists():
        check_card(card, path, ck)
    return ck


def training_seconds(run: str | Path) -> float:
    """The sum of the epochs' seconds in a run folder's ``log.csv`` (0 without one, or for a
    checkpoint file)."""
    log = Path(run) / "log.csv"
    if not log.is_file():
        return 0.0
    try:
        with open(log, newline="", encoding="utf-8") as f:
            reader = csv.DictReader(f)
            rows, columns = list(reader), reader.fieldnames or []
    except (UnicodeDecodeError, csv.Error) as exc:
        raise CheckpointError(f"{log}: not a training log ({exc})") from None
    if "seconds" not in columns:
        raise CheckpointError(f"{log}: not a training log (no 'seconds' column)")
    total = 0.0
    for i, row in enumerate(rows, start=1):
        text = row.get("seconds") or 0
        try:
            seconds = float(text)
        except (TypeError, ValueError):
            seconds = math.nan
        if not math.isfinite(seconds) or seconds < 0:
            raise CheckpointError(
                f"{log}: row {i}: seconds: must be a finite number >= 0 (got {text!r:.60}): a "
                "damaged training log"
            )
        total += seconds
    return total


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _card_summary(record: RunRecord) -> dict[str, Any]:
    """What a card states about its checkpoint's record (compared on load)."""
    return {
        "camera": record.config.name,
        "target": record.target.name,
        "model": record.model.config(),
        "decoder": {
            "views": record.decoder.views,
            "orientation": record.decoder.orientation,
            "interpolation": record.decoder.interpolation,
        },
    }


def check_card(card_path: str | Path, ck_path: str | Path, ck: dict) -> dict:
    """The model card of ``card_path`` if it describes the checkpoint ``ck_path`` (loaded as
    ``ck``), else :class:`CheckpointError` naming what differs."""
    card_path, ck_path = Path(card_path), Path(ck_path)
    try:
        card = json.loads(card_path.read_text())
    except (OSError, ValueError) as exc:
        raise CheckpointError(f"{card_path}: not a readable model card ({exc})") from None
    if not isinstance(card, dict):
        raise CheckpointError(f"{card_path}: not a model card (a JSON object)")
    if card.get("checkpoint") not in (None, ck_path.name):
        return card  # the card describes another checkpoint of the folder (e.g. best, not last)
    want = card.get("checkpoint_sha256")
    got = _sha256(ck_path)
    if want != got:
        raise CheckpointError(
            f"{card_path}: the model card does not match {ck_path} (checkpoint_sha256 {want!r}, "
            f"the file's is {got!r})"
        )
    summary = _card_summary(ck[RECORD_KEY])
    for key, value in summary.items():
        if card.get(key) != value:
            raise CheckpointError(
                f"{card_path}: the model card does not match {ck_path}: {key} is "
                f"{card.get(key)!r} in the card, {value!r} in the checkpoint"
            )
    return card


def export_model(run: str | Path, out: str | Path, card: dict[str, Any] | None = None) -> Path:
    """Write a model folder (module docstring) from a run's best checkpoint: ``out/best.pt``
    (weights, record, history), ``out/card.json`` (``card``'s fields plus what the checkpoint
    says) and ``out/README.md``. Returns the checkpoint's path."""
    run, out = Path(run), Path(out)
    ck = load_run_checkpoint(run)
    record: RunRecord = ck[RECORD_KEY]
    state = {k: ck[k] for k in ("model", "epoch", "step", "best_val", "history") if k in ck}
    path = out / "best.pt"
    with staged_folder(out) as stage:  # the three files whole, or none of them
        save_checkpoint(stage / path.name, state, record)
        n_par = sum(int(v.numel()) for v in ck["model"].values())
        full = {
            **(card or {}),
            "checkpoint": path.name,
            "checkpoint_sha256": _sha256(stage / path.name),
            "checkpoint_bytes": (stage / path.name).stat().st_size,
            "parameters": n_par,
            **_card_summary(record),
            "fit": record.to_dict()["fit"],
            "epochs": ck.get("epoch"),
            "best_val_loss": ck.get("best_val"),
        }
        text = json.dumps(full, indent=1, default=float) + "\n"
        write_bytes(stage / CARD, text.encode("utf-8"), what="model card")
        write_bytes(stage / "README.md", _card_markdown(full).encode("utf-8"), what="model card")
    return path


def _card_markdown(card: dict[str, Any]) -> str:
    """README.md of a model folder: the card for people (card.json is the one checked)."""
    L = [f"# Model card: {card.get('name', 'LF-DNN')}", ""]
    if card.get("summary"):
        L += [card["summary"], ""]
    L += [
        f"* camera: `{card['camera']}`; target model: `{card['target']}`; network: "
        f"{card['model']} ({card['parameters']:,} parameters); decoder: {card['decoder']}",
        f"* checkpoint: `{card['checkpoint']}` ({card['checkpoint_bytes'] / 1e6:.1f} MB, sha256 "
        f"`{card['checkpoint_sha256']}`; loaded with `torch.load(weights_only=True)`)",
    ]
    for key, title in (("command", "trained by"), ("data", "data"), ("training", "training"),
                       ("evaluation", "evaluated by")):  # fmt: skip
        if key in card:
            v = card[key]
            L.append(f"* {title}: " + (f"`{v}`" if isinstance(v, str) else json.dumps(v)))
    if card.get("metrics_markdown"):
        L += ["", "## Metrics", "", card["metrics_markdown"]]
    if card.get("limits"):
        L += ["", "## Limits", "", card["limits"]]
    L += ["", "Use: `python -m lftrain reconstruct --run models/NAME --input RAW --out VOLUME.h5`; "
          "`python -m lftrain evaluate --run models/NAME --data DIR --out REPORT`. The card is "
          "checked against the checkpoint on load (`lftrain.lfdnn.checkpoint.check_card`).", ""]  # fmt: skip
    return "\n".join(L)


def model_from_checkpoint(ck: dict, device: str | torch.device = "cpu") -> LFDNN:
    """The checkpoint's network, in eval mode on ``device``."""
    m = LFDNN.from_config(ck[RECORD_KEY].model.config())
    m.load_state_dict(ck["model"])
    return m.to(device).eval()
