"""Differentiable pair-list primitives: the only two data movements a pair-list SPH/PBF step needs.

* :func:`pair_scatter` ``(P, C) → (M, C)``: ``out[first] += v``, ``out[second] += sign·v``
  (one symmetric or antisymmetric sum over neighbours for every particle);
* :func:`pair_gather`  ``(M, C) → (P, C)``: ``x[first] + sign·x[second]``.

They are adjoint to each other, so each one's backward is the other — gradients are exact and
twice differentiable. On CPU both run as compiled Numba loops (PyTorch's generic ``index_add`` is
several times slower); elsewhere, or without Numba, plain PyTorch ops are used.
"""

from __future__ import annotations

import torch
from torch import Tensor

from spnets_gym.physics.neighbors import NeighborList

__all__ = ["pair_scatter", "pair_gather", "pair_sum", "pair_difference"]

_KERNELS = None


def _kernels():
    global _KERNELS
    if _KERNELS is None:
        try:
            from spnets_gym.physics import _pair_kernels_numba as kernels
        except ImportError:  # pragma: no cover - exercised only without numba
            kernels = False
        _KERNELS = kernels
    return _KERNELS


def _compiled(tensor: Tensor) -> bool:
    return tensor.device.type == "cpu" and tensor.dtype in (torch.float32, torch.float64) and bool(_kernels())


def _scatter_impl(values: Tensor, first: Tensor, second: Tensor, sign: float, size: int) -> Tensor:
    out = torch.zeros(size, values.shape[1], dtype=values.dtype, device=values.device)
    if _compiled(values):
        _kernels().scatter(values.detach().contiguous().numpy(), first.numpy(), second.numpy(), sign, out.numpy())
        return out
    return out.index_add_(0, first, values).index_add_(0, second, values if sign == 1.0 else sign * values)


def _gather_impl(values: Tensor, first: Tensor, second: Tensor, sign: float) -> Tensor:
    if _compiled(values):
        out = torch.empty(first.shape[0], values.shape[1], dtype=values.dtype, device=values.device)
        _kernels().gather(values.detach().contiguous().numpy(), first.numpy(), second.numpy(), sign, out.numpy())
        return out
    return values.index_select(0, first) + sign * values.index_select(0, second)


class _PairScatter(torch.autograd.Function):
    @staticmethod
    def forward(ctx, values: Tensor, first: Tensor, second: Tensor, sign: float, size: int) -> Tensor:
        ctx.save_for_backward(first, second)
        ctx.sign = sign
        return _scatter_impl(values, first, second, sign, size)

    @staticmethod
    def backward(ctx, grad_out: Tensor):
        first, second = ctx.saved_tensors
        return _PairGather.apply(grad_out, first, second, ctx.sign), None, None, None, None


class _PairGather(torch.autograd.Function):
    @staticmethod
    def forward(ctx, values: Tensor, first: Tensor, second: Tensor, sign: float) -> Tensor:
        ctx.save_for_backward(first, second)
        ctx.sign = sign
        ctx.size = values.shape[0]
        return _gather_impl(values, first, second, sign)

    @staticmethod
    def backward(ctx, grad_out: Tensor):
        first, second = ctx.saved_tensors
        return _PairScatter.apply(grad_out.contiguous(), first, second, ctx.sign, ctx.size), None, None, None


def _as_2d(tensor: Tensor) -> tuple[Tensor, bool]:
    return (tensor.unsqueeze(-1), True) if tensor.dim() == 1 else (tensor, False)


def pair_scatter(values: Tensor, neighbors: NeighborList, sign: float) -> Tensor:
    """Per-particle sums ``(B·N, C)`` (or ``(B·N,)``) of pair values ``(P, C)`` (or ``(P,)``).

    ``sign = +1``: symmetric quantity (both particles receive ``v``); ``sign = −1``: antisymmetric
    (``first`` receives ``v``, ``second`` receives ``−v``: forces, position corrections).
    """
    values2d, squeeze = _as_2d(values)
    size = neighbors.batch_size * neighbors.particle_count
    out = _PairScatter.apply(values2d.contiguous(), neighbors.first, neighbors.second, float(sign), size)
    return out.squeeze(-1) if squeeze else out


def pair_gather(values: Tensor, neighbors: NeighborList, sign: float) -> Tensor:
    """``values[first] + sign·values[second]`` for particle values ``(B·N, C)`` (or ``(B·N,)``)."""
    values2d, squeeze = _as_2d(values)
    out = _PairGather.apply(values2d.contiguous(), neighbors.first, neighbors.second, float(sign))
    return out.squeeze(-1) if squeeze else out


def pair_sum(values: Tensor, neighbors: NeighborList) -> Tensor:
    """``values[first] + values[second]`` per pair."""
    return pair_gather(values, neighbors, 1.0)


def pair_difference(values: Tensor, neighbors: NeighborList) -> Tensor:
    """``values[first] − values[second]`` per pair."""
    return pair_gather(values, neighbors, -1.0)
