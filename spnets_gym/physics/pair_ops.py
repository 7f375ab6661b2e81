"""Differentiable pair-list primitives: the only two data movements a pair-list SPH/PBF step needs.

* :func:`pair_scatter` ``(P, C) → (M, C)``: ``out[first] += v``, ``out[second] += sign·v``
  (one symmetric or antisymmetric sum over neighbours for every particle);
* :func:`pair_gather`  ``(M, C) → (P, C)``: ``x[first] + sign·x[second]``.

plus two fused forms of the hot path: :func:`pair_geometry` (offsets and safe distances in one pass)
and :func:`pair_scatter_scaled` (``Σ_j s_ij (p_i − p_j)``, the shape of every PBF position correction),
and the ConvSP sum itself, :func:`pair_convolve` (``Σ_j w_ij x_j`` for symmetric weights).

They are adjoint to each other, so each one's backward is the other — gradients are exact and
twice differentiable (so are the fused geometry and scaled scatter). The compiled
:func:`pair_convolve` is differentiable once (a second derivative raises; its PyTorch path is not
limited). On CPU both run as compiled Numba loops (PyTorch's generic ``index_add`` is
several times slower); elsewhere, or without Numba, plain PyTorch ops are used.
"""

from __future__ import annotations

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

from spnets_gym.physics._compiled import compiled_kernels
from spnets_gym.physics.neighbors import NeighborList

__all__ = [
    "pair_scatter",
    "pair_gather",
    "pair_sum",
    "pair_difference",
    "pair_geometry",
    "pair_scatter_scaled",
    "pair_convolve",
]


def _kernels():
    return compiled_kernels("_pair_kernels_numba")


def _parallel(name: str, pairs: int):
    """The parallel kernel ``name`` for large pair lists, its serial twin for small ones."""
    kernels = _kernels()
    return getattr(kernels, name if pairs >= kernels.PARALLEL_MIN_PAIRS else f"{name}_serial")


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
        _parallel("gather", first.shape[0])(values.detach().contiguous().numpy(), first.numpy(), second.numpy(),
                                            sign, out.numpy())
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


class _PairGeometry(torch.autograd.Function):
    @staticmethod
    def forward(ctx, points: Tensor, first: Tensor, second: Tensor, floor: float):
        delta = torch.empty(first.shape[0], points.shape[1], dtype=points.dtype)
        distance = torch.empty(first.shape[0], dtype=points.dtype)
        _parallel("geometry", first.shape[0])(points.detach().contiguous().numpy(), first.numpy(), second.numpy(),
                                              floor * floor, delta.numpy(), distance.numpy())
        ctx.save_for_backward(first, second, delta, distance)
        ctx.floor = floor
        ctx.size = points.shape[0]
        return delta, distance

    @staticmethod
    def backward(ctx, grad_delta: Tensor | None, grad_distance: Tensor | None):
        first, second, delta, distance = ctx.saved_tensors
        grad = torch.zeros_like(delta) if grad_delta is None else grad_delta
        if grad_distance is not None:
            above = (distance > ctx.floor).to(distance.dtype)  # the floored branch is constant
            grad = grad + delta * (grad_distance * above / distance).unsqueeze(-1)
        return _PairScatter.apply(grad.contiguous(), first, second, -1.0, ctx.size), None, None, None


class _PairScatterScaled(torch.autograd.Function):
    @staticmethod
    def forward(ctx, vectors: Tensor, scale: Tensor, first: Tensor, second: Tensor, size: int) -> Tensor:
        out = torch.zeros(size, vectors.shape[1], dtype=vectors.dtype)
        _kernels().scatter_scaled(vectors.detach().contiguous().numpy(), scale.detach().contiguous().numpy(),
                                  first.numpy(), second.numpy(), out.numpy())
        ctx.save_for_backward(vectors, scale, first, second)
        return out

    @staticmethod
    def backward(ctx, grad_out: Tensor):
        vectors, scale, first, second = ctx.saved_tensors
        pair_grad = _PairGather.apply(grad_out.contiguous(), first, second, -1.0)  # g_first − g_second
        grad_vectors = pair_grad * scale.unsqueeze(-1) if ctx.needs_input_grad[0] else None
        grad_scale = (pair_grad * vectors).sum(dim=-1) if ctx.needs_input_grad[1] else None
        return grad_vectors, grad_scale, None, None, None


def pair_geometry(points: Tensor, neighbors: NeighborList, floor: float) -> tuple[Tensor, Tensor]:
    """Offsets ``p_first − p_second`` ``(P, D)`` [m] and distances ``sqrt(max(r², floor²))`` ``(P,)`` [m].

    The floor keeps values and gradients finite for coincident particles; above it the distance is exact.
    """
    if _compiled(points):
        return _PairGeometry.apply(points, neighbors.first, neighbors.second, float(floor))
    delta = pair_difference(points, neighbors)
    sq = (delta * delta).sum(dim=-1)
    return delta, torch.where(sq > floor * floor, sq, torch.full_like(sq, floor * floor)).sqrt()


def pair_scatter_scaled(vectors: Tensor, scale: Tensor, neighbors: NeighborList) -> Tensor:
    """``out[first] += s·v``, ``out[second] −= s·v`` for pair vectors ``(P, D)`` and scales ``(P,)``."""
    if _compiled(vectors) and scale.dtype == vectors.dtype:
        size = neighbors.batch_size * neighbors.particle_count
        return _PairScatterScaled.apply(vectors, scale, neighbors.first, neighbors.second, size)
    return pair_scatter(vectors * scale.unsqueeze(-1), neighbors, -1.0)


class _PairConvolve(torch.autograd.Function):
    @staticmethod
    def forward(ctx, values: Tensor, weight: Tensor, first: Tensor, second: Tensor) -> Tensor:
        out = torch.zeros_like(values)
        _kernels().convolve(values.detach().contiguous().numpy(), weight.detach().contiguous().numpy(),
                            first.numpy(), second.numpy(), out.numpy())
        ctx.save_for_backward(values, weight, first, second)
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out: Tensor):
        values, weight, first, second = ctx.saved_tensors
        grad_out = grad_out.contiguous()
        grad_values = _PairConvolve.apply(grad_out, weight, first, second) if ctx.needs_input_grad[0] else None
        grad_weight = None
        if ctx.needs_input_grad[1]:
            grad_weight = torch.empty_like(weight)
            _parallel("cross_dot", first.shape[0])(grad_out.detach().numpy(), values.detach().contiguous().numpy(),
                                                   first.numpy(), second.numpy(), grad_weight.numpy())
        return grad_values, grad_weight, None, None


def pair_convolve(values: Tensor, weight: Tensor, neighbors: NeighborList) -> Tensor:
    """``out_i = Σ_j w_ij x_j`` over the pairs (symmetric weights ``(P,)``, values ``(B·N, C)``); no self term.

    Self-adjoint in ``values``. The compiled path is differentiable once (a second derivative raises);
    the PyTorch path is differentiable to any order.
    """
    if _compiled(values) and weight.dtype == values.dtype:
        return _PairConvolve.apply(values, weight, neighbors.first, neighbors.second)
    w = weight.unsqueeze(-1)
    out = torch.zeros_like(values)
    out = out.index_add(0, neighbors.first, values.index_select(0, neighbors.second) * w)
    return out.index_add(0, neighbors.second, values.index_select(0, neighbors.first) * w)

