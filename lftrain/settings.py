"""The training settings: the [model] and [train] tables of ``configs/fit-*.toml``.

Read with the one settings loader (:mod:`lfsim.settings`): unknown tables and keys are refused,
types come from the annotations (options are ``Literal``), and each table checks itself
(``validate``). Every error is a :class:`lfsim.settings.ConfigError` reading
``FILE: table.key: message``, e.g. ``configs/fit-x.toml: train.lr: must be > 0 (got 0.0)``.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from lfsim.settings import ConfigError, build, load_toml, positive
from lftrain.model import ModelSpec, Preset

__all__ = ["ModelSettings", "TrainSettings", "FitConfig", "Amp", "load_fit_config"]

#: autocast: ``auto`` = bf16/fp16 autocast + channels-last on CUDA, fp32 on CPU; ``off``; ``bf16``
Amp = Literal["auto", "off", "bf16"]

TABLES = ("model", "train")


@dataclass(frozen=True)
class ModelSettings:
    """The [model] table: a preset (:meth:`lftrain.model.ModelSpec.preset`) and overrides."""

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
        if self.width < 0:
            raise ConfigError(source, "model.width", f"must be >= 0 (got {self.width})")
        for name in ("enc_blocks", "dec_blocks"):
            if getattr(self, name) < -1:
                raise ConfigError(
                    source, f"model.{name}", f"must be >= 0, or -1 (got {getattr(self, name)})"
                )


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
    augment: bool = True  # the paper's Gaussian noise, lfsim.noise.PAPER_MU_RANGE
    amp: Amp = "auto"
    max_train_samples: int = 0  # 0: all of the training split

    def validate(self, source: str | Path | None) -> None:
        for name in ("epochs", "batch_size"):
            if getattr(self, name) < 1:
                raise ConfigError(
                    source, f"train.{name}", f"must be >= 1 (got {getattr(self, name)})"
                )
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise ConfigError(source, "train.lr", f"must be > 0 (got {self.lr})")
        for name in ("micro_batch", "workers", "max_train_samples"):
            if getattr(self, name) < 0:
                raise ConfigError(
                    source, f"train.{name}", f"must be >= 0 (got {getattr(self, name)})"
                )
        if self.amp not in typing.get_args(Amp):
            raise ConfigError(source, "train.amp", f"must be auto, off or bf16 (got {self.amp!r})")


@dataclass(frozen=True)
class FitConfig(TrainSettings, ModelSettings):
    """All the training settings, flat: the [model] table's and the [train] table's fields."""

    def validate(self, source: str | Path | None) -> None:
        ModelSettings.validate(self, source)
        TrainSettings.validate(self, source)

    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str | Path | None) -> FitConfig:
        """A FitConfig from its flat :func:`dataclasses.asdict` form (a checkpoint's record)."""
        model = {f.name for f in dataclasses.fields(ModelSettings)}
        return _combine(
            build(ModelSettings, {k: v for k, v in data.items() if k in model}, source, "model"),
            build(TrainSettings, {k: v for k, v in data.items() if k not in model}, source, "train"),
            source,
        )


def _combine(m: ModelSettings, t: TrainSettings, source) -> FitConfig:
    cfg = FitConfig(**dataclasses.asdict(m), **dataclasses.asdict(t))
    cfg.validate(source)
    return cfg


def load_fit_config(path: str | Path, overrides: dict[str, Any] | None = None) -> FitConfig:
    """Read a fit settings file (``configs/fit-*.toml``); ``overrides`` (None values ignored)
    replace fields after reading, and are checked like the file's values."""
    data = load_toml(path)
    for table in data:
        if table not in TABLES or not isinstance(data[table], dict):
            raise ConfigError(path, table, "unknown table (expected [model] and [train])")
    cfg = _combine(
        build(ModelSettings, data.get("model", {}), path, "model"),
        build(TrainSettings, data.get("train", {}), path, "train"),
        path,
    )
    cfg = dataclasses.replace(cfg, **{k: v for k, v in (overrides or {}).items() if v is not None})
    cfg.validate(path)
    return cfg
