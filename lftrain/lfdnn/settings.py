"""The training settings: the [model], [train], [target] and [data] tables of
``configs/fit-*.toml``.

Read with the one settings loader (:mod:`lfsim.common.settings`): unknown tables and keys are refused,
types come from the annotations (options are ``Literal``), and each table checks itself
(``validate``). Every error is a :class:`lfsim.common.settings.ConfigError` reading
``FILE: table.key: message``, e.g. ``configs/fit-x.toml: train.lr: must be > 0 (got 0.0)``.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from lfsim.common.settings import ConfigError, build, load_toml, positive
from lftrain.data.targets import TargetSettings
from lftrain.lfdnn.model import ModelSpec, Preset

__all__ = [
    "ModelSettings",
    "TrainSettings",
    "DataSettings",
    "FitConfig",
    "Amp",
    "DataSource",
    "load_fit_config",
]

#: autocast: ``auto`` = bf16/fp16 autocast + channels-last on CUDA, fp32 on CPU; ``off``; ``bf16``
Amp = Literal["auto", "off", "bf16"]

#: where training samples come from: shards on disk, or fields rendered on the fly by the exact
#: analytic tracer (:class:`lftrain.data.synthetic.FieldStream`)
DataSource = Literal["shards", "analytic"]

TABLES = ("model", "train", "target", "data")

#: the largest learning rate accepted: Adam's step is ~lr per weight, and above 1 a step moves a
#: weight of this network (|w| ~ 0.1) by more than ten times its size (the run diverges)
MAX_LR = 1.0
#: seeds: numpy's SeedSequence and the split need 0 <= seed < 2^32
MAX_SEED = 2**32


def _integer(source, field_path: str, value: Any, lo: int, hi: int | None = None) -> None:
    """``value`` is an int (not a bool) in [lo, hi) (hi None: no bound), else ConfigError."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise ConfigError(source, field_path, f"must be an integer (got {value!r})")
    if value < lo or (hi is not None and value >= hi):
        bound = f">= {lo}" if hi is None else f"in [{lo}, {hi})"
        raise ConfigError(source, field_path, f"must be {bound} (got {value})")


def _number(
    source, field_path: str, value: Any, lo: float, hi: float = math.inf, *, lo_open: bool = False
) -> None:
    """``value`` is a finite real number in [lo, hi] ((lo, hi] with ``lo_open``), else ConfigError."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(source, field_path, f"must be a number (got {value!r})")
    if not math.isfinite(value):
        raise ConfigError(source, field_path, f"must be finite (got {value!r})")
    if (value <= lo if lo_open else value < lo) or value > hi:
        left = "(" if lo_open else "["
        raise ConfigError(source, field_path, f"must lie in {left}{lo:g}, {hi:g}] (got {value!r})")


@dataclass(frozen=True)
class ModelSettings:
    """The [model] table: a preset (:meth:`lftrain.lfdnn.model.ModelSpec.preset`) and overrides."""

    preset: Preset = "small"
    width: int = 0  # 0: the preset's
    enc_blocks: int = -1  # -1: the preset's
    dec_blocks: int = -1

    def spec(self) -> ModelSpec:
        base = ModelSpec.preset(self.preset)
        return ModelSpec(
            self.width or base.width,
            base.enc_blocks if self.enc_blocks < 0 else self.enc_blocks,
            base.dec_blocks if self.dec_blocks < 0 else self.dec_blocks,
        )

    def validate(self, source: str | Path | None) -> None:
        if not isinstance(self.preset, str) or self.preset not in typing.get_args(Preset):
            raise ConfigError(
                source, "model.preset",
                f"must be one of {', '.join(typing.get_args(Preset))} (got {self.preset!r})",
            )  # fmt: skip
        # 4096 channels: 16x the paper's 256, far beyond any memory the network would fit in
        _integer(source, "model.width", self.width, 0, 4097)
        for name in ("enc_blocks", "dec_blocks"):
            _integer(source, f"model.{name}", getattr(self, name), -1, 65)


@dataclass(frozen=True)
class TrainSettings:
    """The [train] table (paper 3.4: Adam at 1e-4, cosine annealing, batch 32)."""

    epochs: int = positive(default=20)
    batch_size: int = positive(default=32)
    micro_batch: int = 0  # 0: the whole batch at once; else accumulate gradients
    lr: float = positive(default=1e-4)
    lr_min: float = 0.0
    alpha: float = 2.0
    seed: int = 0
    workers: int = 0
    augment: bool = True  # the paper's Gaussian noise, lfsim.data.noise.PAPER_MU_RANGE
    #: the augmentation's largest mu (log-uniform from PAPER_MU_RANGE[0] = 0.002 up to it); the
    #: paper's 0.02, or up to its noise study's 0.2 (issue 22)
    augment_mu_max: float = 0.02
    #: a checkpoint (file, run or model folder) whose weights start the run (fine-tuning); the
    #: network's shape must be the same. "" starts from random weights
    init: str = ""
    #: the share of augmented samples given the physical camera's noise (shot, read, 12-bit
    #: ADC at a random exposure: lftrain.data.samples.augment_camera) instead of Gaussian noise
    augment_camera: float = 0.0
    amp: Amp = "auto"
    max_train_samples: int = 0  # 0: all of the training split
    #: the loss weight rule (paper Eq. 4): target voxels above this value get the weight w_n;
    #: 0 is the paper's "non-zero voxels" (a Gaussian target is non-zero almost everywhere)
    nonzero_threshold: float = 0.0
    #: w_n: 0 = the paper's adaptive rule (100 at 0.1 ppm, 5 at 1 ppm, lftrain.lfdnn.loss), else fixed
    nonzero_weight: float = 0.0

    def validate(self, source: str | Path | None) -> None:
        """Every field finite and in range; errors name the field (``train.lr``) and ``source``."""
        for name in ("epochs", "batch_size"):
            _integer(source, f"train.{name}", getattr(self, name), 1)
        for name in ("micro_batch", "workers", "max_train_samples"):
            _integer(source, f"train.{name}", getattr(self, name), 0)
        _integer(source, "train.seed", self.seed, 0, MAX_SEED)
        _number(source, "train.lr", self.lr, 0.0, MAX_LR, lo_open=True)
        _number(source, "train.lr_min", self.lr_min, 0.0, self.lr)
        _number(source, "train.alpha", self.alpha, 0.0)
        _number(source, "train.nonzero_threshold", self.nonzero_threshold, 0.0)
        if self.nonzero_threshold >= 1:
            raise ConfigError(
                source, "train.nonzero_threshold", f"must be < 1 (got {self.nonzero_threshold})"
            )
        _number(source, "train.nonzero_weight", self.nonzero_weight, 0.0)
        _number(source, "train.augment_mu_max", self.augment_mu_max, 0.002, 1.0)
        _number(source, "train.augment_camera", self.augment_camera, 0.0, 1.0)
        if not isinstance(self.init, str):
            raise ConfigError(source, "train.init", f"must be a path string (got {self.init!r})")
        if not isinstance(self.augment, bool):
            raise ConfigError(source, "train.augment", f"must be true or false (got {self.augment!r})")
        if self.amp not in typing.get_args(Amp):
            raise ConfigError(source, "train.amp", f"must be auto, off or bf16 (got {self.amp!r})")


@dataclass(frozen=True)
class DataSettings:
    """The [data] table: shards (``--data DIR``) or fields rendered on the fly (issue 11)."""

    source: DataSource = "shards"
    #: on the fly: the camera config (a file, or a shipped name: small, paper, tiny)
    camera: str = ""
    #: on the fly: fresh training fields per epoch, and the fixed validation set's size
    samples_per_epoch: int = 10_000
    val_samples: int = 256
    #: on the fly: mirrored copies per render, 1 (every sample a fresh field), 2, 4 or 8
    symmetries: int = 1
    #: on the fly: windows of this many lenses a side drawn anywhere on the sensor (odd; 0: the
    #: whole volume; lftrain.data.synthetic)
    window: int = 0

    def validate(self, source: str | Path | None) -> None:
        if self.source not in typing.get_args(DataSource):
            raise ConfigError(source, "data.source", f"must be shards or analytic (got {self.source!r})")
        if not isinstance(self.camera, str):
            raise ConfigError(source, "data.camera", f"must be a string (got {self.camera!r})")
        for name in ("samples_per_epoch", "val_samples"):
            _integer(source, f"data.{name}", getattr(self, name), 1)
        _integer(source, "data.window", self.window, 0)
        if self.window and self.window % 2 == 0:
            raise ConfigError(source, "data.window", f"must be odd or 0 (got {self.window})")
        if self.symmetries not in (1, 2, 4, 8) or isinstance(self.symmetries, bool):
            raise ConfigError(
                source, "data.symmetries", f"must be 1, 2, 4 or 8 (got {self.symmetries})"
            )


@dataclass(frozen=True)
class FitConfig(DataSettings, TargetSettings, TrainSettings, ModelSettings):
    """All the training settings, flat: the fields of the [model], [train], [target]
    (:class:`lftrain.data.targets.TargetSettings`) and [data] tables. Checked when built
    (:meth:`validate`), from a file or from Python: ``FitConfig(lr=float("nan"))`` raises the
    :class:`lfsim.common.settings.ConfigError` a fit config file with ``lr = nan`` does."""

    def __post_init__(self) -> None:
        TargetSettings.__post_init__(self)
        self.validate(None)

    def validate(self, source: str | Path | None) -> None:
        ModelSettings.validate(self, source)
        TrainSettings.validate(self, source)
        TargetSettings.validate(self, source)
        DataSettings.validate(self, source)

    @property
    def target(self) -> TargetSettings:
        """The [target] table as its own object (what the dataset and the record hold)."""
        return TargetSettings(self.spread, self.sigma_vox, self.frame)

    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str | Path | None) -> FitConfig:
        """A FitConfig from its flat :func:`dataclasses.asdict` form (a checkpoint's record)."""
        unknown = sorted(set(data) - {f.name for t in _TABLE_CLASSES.values() for f in dataclasses.fields(t)})
        if unknown:
            raise ConfigError(source, f"fit.{unknown[0]}", "unknown key")
        return _combine(
            {
                name: {f.name: data[f.name] for f in dataclasses.fields(t) if f.name in data}
                for name, t in _TABLE_CLASSES.items()
            },
            source,
        )


#: the tables of a fit settings file and their settings classes
_TABLE_CLASSES: dict[str, type] = {
    "model": ModelSettings,
    "train": TrainSettings,
    "target": TargetSettings,
    "data": DataSettings,
}


def _combine(tables: dict[str, dict[str, Any]], source) -> FitConfig:
    parts = {name: build(t, tables.get(name, {}), source, name) for name, t in _TABLE_CLASSES.items()}
    fields = {k: v for p in parts.values() for k, v in dataclasses.asdict(p).items()}
    try:
        return FitConfig(**fields)  # validates itself (the rules across tables)
    except ConfigError as exc:
        raise ConfigError(source, exc.field, exc.message) from None


def _table_of(name: str) -> str:
    for table, t in _TABLE_CLASSES.items():
        if name in {f.name for f in dataclasses.fields(t)}:
            return table
    raise KeyError(name)


def load_fit_config(path: str | Path, overrides: dict[str, Any] | None = None) -> FitConfig:
    """Read a fit settings file (``configs/fit-*.toml``); ``overrides`` (None values ignored)
    replace fields after reading, and are checked like the file's values (an error names the
    file and the field). A file that is not UTF-8 text is a ConfigError naming it."""
    try:
        data = load_toml(path)
    except UnicodeDecodeError as exc:  # lfsim.common.settings.load_toml reads UTF-8
        raise ConfigError(path, "<file>", f"not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    for table in data:
        if table not in TABLES or not isinstance(data[table], dict):
            raise ConfigError(
                path, table, f"unknown table (expected {', '.join(f'[{t}]' for t in TABLES)})"
            )
    for key, value in (overrides or {}).items():
        if value is not None:
            data.setdefault(_table_of(key), {})[key] = value
    return _combine(data, path)
