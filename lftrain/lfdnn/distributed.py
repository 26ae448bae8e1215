"""Distributed data parallel (torchrun) helpers for :func:`lftrain.lfdnn.fit.fit`."""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as tdist

__all__ = [
    "Dist", "init_dist", "close_dist", "rank_batches", "ranks_flagged", "DeviceError", "torch_device"
]  # fmt: skip


@dataclass
class Dist:
    """This process's place: ``rank`` of ``world`` processes, ``local_rank`` on its machine."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0


def init_dist() -> Dist:
    """DDP when launched by torchrun (WORLD_SIZE > 1): NCCL on CUDA, gloo on CPU."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Dist()
    backend = "nccl" if torch.cuda.is_available() else "gloo"
    tdist.init_process_group(backend)
    local = int(os.environ.get("LOCAL_RANK", "0"))
    if torch.cuda.is_available():
        torch.cuda.set_device(local)
    return Dist(tdist.get_rank(), world, local)


def close_dist(dist: Dist) -> None:
    """End the process group :func:`init_dist` started (nothing for one process, or when it
    is gone already)."""
    if dist.world > 1 and tdist.is_initialized():
        tdist.destroy_process_group()


def rank_batches(
    n: int, batch: int, generator: torch.Generator, dist: Dist, shuffle: bool = True
) -> list[list[int]]:
    """This rank's batches of an epoch: a permutation of ``range(n)`` from ``generator``, each
    rank a disjoint share of the same order, all of the same length (a rank with one batch more
    than the others would wait for them forever). ``shuffle=False`` (data that is fresh every
    epoch, :class:`lftrain.data.synthetic.FieldStream`): ``range(n)`` in order, each rank a
    contiguous block, so that consecutive items that share a render stay together."""
    if not shuffle:
        share = n // dist.world
        order = list(range(dist.rank * share, (dist.rank + 1) * share))
        return [order[i : i + batch] for i in range(0, len(order), batch)]
    order = torch.randperm(n, generator=generator).tolist()
    order = order[: len(order) - len(order) % dist.world][dist.rank :: dist.world]
    return [order[i : i + batch] for i in range(0, len(order), batch)]


def ranks_flagged(
    flags: tuple[bool, ...], dist: Dist, device: torch.device
) -> list[list[int]]:
    """For each of this rank's ``flags``, the ranks that set it, agreed by every rank (one
    all-reduce of ``len(flags) x world`` numbers; no collective with one process). Every rank
    must call it at the same point: a rank that stops on its own (a non-finite loss) while the
    others enter the gradient's all-reduce leaves them waiting until the process group's
    timeout (30 min for gloo)."""
    if dist.world <= 1:
        return [[0] if f else [] for f in flags]
    table = torch.zeros((len(flags), dist.world), device=device)
    table[:, dist.rank] = torch.tensor([float(f) for f in flags], device=device)
    tdist.all_reduce(table)
    return [[int(r) for r in torch.nonzero(row.cpu()).flatten()] for row in table]


class DeviceError(ValueError):
    """A device option this machine cannot give (the message names the option)."""


def torch_device(text: str | None, what: str = "--device", training: bool = False) -> torch.device:
    """The torch device ``text`` names (None: cuda when available, else cpu), checked against
    this machine; ``training``: also refuse device types lftrain does not train on."""
    if text is None:
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(text)
    except (RuntimeError, ValueError, TypeError):
        raise DeviceError(f"{what} {text}: not a torch device (cpu, cuda, cuda:1 ...)") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise DeviceError(f"{what} {text}: no CUDA device is available here")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise DeviceError(
                f"{what} {text}: there are {torch.cuda.device_count()} CUDA devices here"
            )
    elif training and dev.type not in ("cpu", "mps"):
        raise DeviceError(f"{what} {text}: lftrain trains on cpu or cuda (got {dev.type})")
    return dev
