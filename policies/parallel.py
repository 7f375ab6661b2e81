"""Data-parallel training over ``torch.distributed`` ranks (``torchrun``): who computes what, and the collectives.

A trainer that takes a :class:`DataParallel` splits its batch over the ranks and keeps every rank's copy of the
parameters equal by averaging the gradient with **one all-reduce per update** of the flattened gradient (with
the loss and the rank's flags appended, so a rank whose loss is non-finite makes every rank skip the update,
and no rank waits on a collective another skipped). :func:`current` reads the process group that
``torchrun`` + :func:`init_from_environment` set up; a single process is ``DataParallel()`` (rank 0 of 1),
whose collectives are the identity, so a trainer's code has one path.

The backend follows the device: gloo on CPU, NCCL on CUDA (one rank per GPU, ``cuda:<LOCAL_RANK>``).
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

__all__ = ["DataParallel", "current", "init_from_environment", "launched_by_torchrun", "rank_from_environment",
           "shard_range"]


def launched_by_torchrun() -> bool:
    """Whether this process is one of several ranks started by ``torchrun`` (``WORLD_SIZE`` > 1)."""
    return int(os.environ.get("WORLD_SIZE", "1")) > 1


def rank_from_environment() -> int:
    """This process's rank as ``torchrun`` set it (``RANK``; 0 without ``torchrun``)."""
    return int(os.environ.get("RANK", "0"))


def init_from_environment(device: str = "cpu") -> "DataParallel":
    """Join the process group ``torchrun`` describes (``RANK``, ``WORLD_SIZE``, ``MASTER_ADDR``/``PORT``), with
    gloo for a CPU ``device`` and NCCL for CUDA; returns this rank's :class:`DataParallel` (a single process
    without ``torchrun``). Idempotent."""
    if not launched_by_torchrun():
        return DataParallel()
    import torch.distributed as dist

    if not dist.is_initialized():
        backend = "nccl" if str(device).startswith("cuda") else "gloo"
        if backend == "nccl":
            torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
        dist.init_process_group(backend=backend)
    return current()


def current() -> "DataParallel":
    """This process's place in the initialised process group (``DataParallel()`` when there is none)."""
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        return DataParallel(rank=dist.get_rank(), world_size=dist.get_world_size())
    return DataParallel()


def shard_range(shards: int, rank: int, world_size: int) -> range:
    """The shards rank ``rank`` of ``world_size`` computes: ``shards / world_size`` consecutive ones.

    Raises:
        ValueError: ``shards`` is not a multiple of ``world_size``.
    """
    if shards % world_size:
        raise ValueError(f"the batch's {shards} shards cannot be split evenly over {world_size} ranks: the shard "
                         f"count must be a multiple of the world size")
    per = shards // world_size
    return range(rank * per, (rank + 1) * per)


@dataclass(frozen=True)
class DataParallel:
    """A rank of a data-parallel group (default: the only rank of one process; every collective is then the
    identity and costs nothing).

    Attributes:
        rank: this process's rank, 0 … ``world_size − 1``.
        world_size: the number of ranks.
    """

    rank: int = 0
    world_size: int = 1

    @property
    def is_main(self) -> bool:
        """Rank 0: the one that logs, writes files and evaluates."""
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        """More than one rank."""
        return self.world_size > 1

    def all_reduce_gradients(self, parameters: Sequence[nn.Parameter], values: Sequence[float]) -> list[float]:
        """Average the parameters' ``.grad`` over the ranks in place and the ``values`` (the loss, flags) with them,
        in **one** all-reduce; returns the averaged ``values`` (in the parameters' dtype: float32 round-off).

        A gradient missing on a rank counts as zero there; a parameter without a gradient on every rank keeps
        none (as in one process: the optimiser leaves it alone). A non-finite gradient or value on any rank makes
        the average non-finite on every rank.
        """
        if not self.distributed:
            return [float(v) for v in values]
        import torch.distributed as dist

        device, dtype = parameters[0].device, parameters[0].dtype
        grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in parameters]
        present = [1.0 if p.grad is not None else 0.0 for p in parameters]
        flat = torch.cat([g.reshape(-1) for g in grads]
                         + [torch.tensor([float(v) for v in values] + present, dtype=dtype, device=device)])
        dist.all_reduce(flat, op=dist.ReduceOp.SUM)
        flat /= self.world_size
        offset = 0
        for p in parameters:
            n = p.numel()
            p.grad = flat[offset:offset + n].view_as(p).clone()
            offset += n
        reduced = flat[offset:].tolist()
        for p, anywhere in zip(parameters, reduced[len(values):]):
            if anywhere == 0.0:
                p.grad = None
        return reduced[:len(values)]

    def any(self, flag: bool) -> bool:
        """Whether ``flag`` is true on any rank (every rank gets the same answer)."""
        if not self.distributed:
            return bool(flag)
        import torch.distributed as dist

        value = torch.tensor([1 if flag else 0], dtype=torch.int64, device=self._device())
        dist.all_reduce(value, op=dist.ReduceOp.MAX)
        return bool(value.item())

    def gather_objects(self, value: Any) -> list[Any]:
        """Every rank's ``value`` (picklable), in rank order, on every rank."""
        if not self.distributed:
            return [value]
        import torch.distributed as dist

        parts: list[Any] = [None] * self.world_size
        dist.all_gather_object(parts, _to_cpu(value))
        return parts

    def gather_rows(self, tensor: Tensor) -> Tensor:
        """Every rank's ``tensor`` ``(n_r, ...)`` concatenated along dim 0 in rank order (the ``n_r`` may differ)."""
        if not self.distributed:
            return tensor
        return torch.cat(self.gather_objects(tensor.detach())).to(tensor.device)

    def broadcast_object(self, value: Any) -> Any:
        """Rank 0's ``value`` on every rank (picklable; tensors come back on the CPU)."""
        if not self.distributed:
            return value
        import torch.distributed as dist

        box = [value if self.is_main else None]
        dist.broadcast_object_list(box, src=0)
        return box[0]

    def _device(self) -> torch.device:
        import torch.distributed as dist

        if dist.get_backend() == "nccl":
            return torch.device("cuda", torch.cuda.current_device())
        return torch.device("cpu")


def _to_cpu(value: Any) -> Any:
    """``value`` with every tensor in it (nested in dicts, lists, tuples and dataclasses' fields) on the CPU."""
    if isinstance(value, Tensor):
        return value.detach().cpu()
    if isinstance(value, dict):
        return {k: _to_cpu(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(_to_cpu(v) for v in value)
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return dataclasses.replace(value, **{f.name: _to_cpu(getattr(value, f.name))
                                             for f in dataclasses.fields(value) if f.init})
    return value
