"""The run record: everything a trained run needs to be used again, typed, in one place.

A run is trained on shards of one camera, decoded one way, against targets of one intensity
model, on one split, with one network and one set of training settings. The record holds all of
it (:class:`RunRecord`); the training source says where its samples come from (:meth:`lftrain.data.samples.SampleSource.provenance`) and :meth:`RunRecord.for_training` makes it,
:func:`lftrain.lfdnn.fit.fit` writes it into every checkpoint (``ck["run"]``, plain data:
:meth:`RunRecord.to_dict`), and :func:`lftrain.lfdnn.checkpoint.load_checkpoint` reads it back
(:meth:`RunRecord.from_dict`, strict: a missing or unknown key is an error naming the checkpoint
file and the key). ``lftrain reconstruct`` and ``lftrain evaluate`` take the camera, decoder,
target model and split from the record and nothing else: there are no defaults to fall back on.

Fields (``RunRecord``):

* ``camera_toml``: the shards' resolved camera config (TOML text); ``config`` is it parsed
  (:class:`lfsim.camera.config.Config`, not stored);
* ``decoder``: :class:`lftrain.data.decode.DecoderSettings` (views, orientation, interpolation);
* ``target``: :class:`lftrain.data.targets.TargetSettings` (the voxel target's spread);
* ``split``: :class:`SplitInfo` (rule, seed, fractions of :mod:`lftrain.data.dataset`'s split);
* ``model``: :class:`ModelRecord` (the network's shape: views, slices, upsample, width, blocks);
* ``fit``: :class:`lftrain.lfdnn.settings.FitConfig` (the resolved training settings);
* ``data``: the data folder the run was trained on (as given).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from lfsim.camera.config import Config, to_toml
from lfsim.camera.load import printed_warnings
from lfsim.common.settings import ConfigError, build, internal
from lftrain.data.decode import DecoderSettings
from lftrain.data.samples import Provenance, SplitInfo
from lftrain.data.shards import config_from_toml
from lftrain.data.targets import TargetSettings
from lftrain.lfdnn.settings import FitConfig

__all__ = ["RunRecord", "SplitInfo", "ModelRecord", "RECORD_KEY"]

#: the checkpoint key holding the record
RECORD_KEY = "run"


@dataclass(frozen=True)
class ModelRecord:
    """The network's shape (:meth:`lftrain.lfdnn.model.LFDNN.config`)."""

    views: int
    slices: int
    upsample: int
    width: int
    enc_blocks: int
    dec_blocks: int

    def config(self) -> dict[str, int]:
        """The :meth:`lftrain.lfdnn.model.LFDNN.from_config` dict."""
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class RunRecord:
    """A trained run's record (module docstring)."""

    camera_toml: str
    decoder: DecoderSettings
    target: TargetSettings
    split: SplitInfo
    model: ModelRecord
    fit: FitConfig
    data: str
    config: Config = internal(default=None)  # camera_toml parsed (set by validate)

    def validate(self, source: str | Path | None) -> None:
        """Parse the camera config (errors name ``source`` and ``run.camera_toml``)."""
        if self.config is None:
            where = f"{RECORD_KEY}.camera_toml"
            try:
                with printed_warnings("lftrain"):
                    cfg = config_from_toml(self.camera_toml, f"{source}: {where}")
            except ConfigError as exc:  # name the checkpoint once, then the camera's field
                raise ConfigError(source, f"{where}: {exc.field}", exc.message) from None
            except ValueError as exc:  # not TOML
                raise ConfigError(source, where, str(exc)) from None
            object.__setattr__(self, "config", cfg)

    @classmethod
    def create(cls, config: Config, **fields: Any) -> RunRecord:
        """A record of ``config`` (the parsed camera) and the other fields."""
        return cls(camera_toml=to_toml(config), config=config, **fields)

    @classmethod
    def for_training(
        cls, source: Provenance, fit: FitConfig, model_config: dict[str, int]
    ) -> RunRecord:
        """The record of a run trained on the samples of ``source`` (a training source's
        :meth:`lftrain.data.samples.SampleSource.provenance`) with the network
        ``model_config`` (:meth:`lftrain.lfdnn.model.LFDNN.config`) and settings ``fit``."""
        return cls.create(
            source.config,
            decoder=source.decoder,
            target=source.target,
            split=source.split,
            model=ModelRecord(**model_config),
            fit=fit,
            data=source.data,
        )

    def to_dict(self) -> dict[str, Any]:
        """Plain data for the checkpoint (``torch.load(weights_only=True)`` reads it)."""
        return {
            f.name: _plain(getattr(self, f.name))
            for f in dataclasses.fields(self)
            if not f.metadata.get("internal")
        }

    @classmethod
    def from_dict(cls, data: Any, source: str | Path) -> RunRecord:
        """The record of a checkpoint's ``ck["run"]``; strict (module docstring)."""
        return build(cls, data, source, RECORD_KEY)


def _plain(v: Any) -> Any:
    if dataclasses.is_dataclass(v):
        return {k: _plain(x) for k, x in dataclasses.asdict(v).items()}
    if isinstance(v, tuple):
        return list(v)
    return v
