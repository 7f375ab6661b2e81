"""ConvSP: the particle–particle layer of SPNets (paper §4.1).

``ConvSP(X, Y) = { Σ_j y_j W(d_ij, h) | i ∈ X }`` — a smoothing kernel over an unordered particle set,
evaluated on a neighbour pair list, differentiable w.r.t. both the locations and the features.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from spnets_gym.physics.kernels import get_kernel
from spnets_gym.physics.neighbors import NeighborList, find_neighbors
from spnets_gym.physics import pair_ops

__all__ = ["ConvSP", "pair_geometry", "safe_distance"]

#: Distances are floored at ``DISTANCE_FLOOR · h`` so coincident particles give finite values and gradients.
DISTANCE_FLOOR = 1e-7


def safe_distance(sq_distance: Tensor, floor: float) -> Tensor:
    """``sqrt(max(r², floor²))``: the exact distance above ``floor`` [m], with a finite gradient everywhere."""
    return torch.where(sq_distance > floor * floor, sq_distance, torch.full_like(sq_distance, floor * floor)).sqrt()


def pair_geometry(flat_positions: Tensor, neighbors: NeighborList, floor: float) -> tuple[Tensor, Tensor]:
    """Offsets ``p_first − p_second`` ``(P, D)`` [m] and safe distances ``(P,)`` [m] of every pair."""
    return pair_ops.pair_geometry(flat_positions, neighbors, floor)


class ConvSP(nn.Module):
    """Smoothing-kernel convolution over particles.

    ``out_i = Σ_j data_j · W(d_ij, h)`` over the particles ``j`` of the same batch element with
    ``d_ij < h`` (``j = i`` included when ``include_self``). With ``divide_by_distance`` the kernel is
    the paper's ``W̄(d, h) = W(d, h) / d`` (§4.1), which needs ``include_self=False``.

    Args:
        radius: cutoff ``h`` [m].
        kernel: kernel name from :data:`spnets_gym.physics.kernels.KERNELS`
            (``"spiky"``, ``"dspiky"``, ``"cohesion"``, ``"constant"``).
        include_self: add the ``j = i`` term ``data_i · W(0, h)``.
        divide_by_distance: use ``W(d, h) / d``.

    Shapes:
        ``forward(locs (B, N, D) [m], data (B, N, C), neighbors=None) -> (B, N, C)``; D = 2 or 3.
        A precomputed :class:`NeighborList` (radius ≥ h) may be passed to share one search between layers.
    """

    def __init__(self, radius: float, kernel: str = "spiky", include_self: bool = True,
                 divide_by_distance: bool = False) -> None:
        super().__init__()
        if not radius > 0:
            raise ValueError(f"radius must be > 0, got {radius}")
        if divide_by_distance and include_self:
            raise ValueError("divide_by_distance=True divides by d_ii = 0; use include_self=False")
        self.radius = float(radius)
        self.kernel_name = kernel
        self.kernel = get_kernel(kernel)
        self.include_self = include_self
        self.divide_by_distance = divide_by_distance

    def extra_repr(self) -> str:
        return (f"radius={self.radius}, kernel={self.kernel_name!r}, include_self={self.include_self}, "
                f"divide_by_distance={self.divide_by_distance}")

    def forward(self, locs: Tensor, data: Tensor, neighbors: NeighborList | None = None) -> Tensor:
        if locs.dim() != 3 or locs.shape[-1] not in (2, 3):
            raise ValueError(f"locs must have shape (B, N, 2|3); got {tuple(locs.shape)}")
        if data.dim() != 3 or data.shape[:2] != locs.shape[:2]:
            raise ValueError(f"data must have shape (B, N, C) = {tuple(locs.shape[:2])} + (C,); got {tuple(data.shape)}")
        batch_size, count, dim = locs.shape
        if neighbors is None:
            neighbors = find_neighbors(locs, self.radius)
        elif neighbors.radius < self.radius or (neighbors.batch_size, neighbors.particle_count) != (batch_size, count):
            raise ValueError("neighbors were built for another batch shape or a smaller radius")
        flat_locs = locs.reshape(batch_size * count, dim)
        flat_data = data.reshape(batch_size * count, -1)
        _, distance = pair_geometry(flat_locs, neighbors, DISTANCE_FLOOR * self.radius)
        weight = self.kernel(distance, self.radius)
        if self.divide_by_distance:
            weight = weight / distance
        weight = weight.unsqueeze(-1)
        out = torch.zeros_like(flat_data, dtype=torch.result_type(flat_data, weight))
        out = out.index_add(0, neighbors.first, flat_data[neighbors.second] * weight)
        out = out.index_add(0, neighbors.second, flat_data[neighbors.first] * weight)
        if self.include_self:
            zero = torch.zeros((), dtype=weight.dtype, device=weight.device)
            out = out + flat_data * self.kernel(zero, self.radius)
        return out.reshape(batch_size, count, -1)
