"""Batched cell-list neighbour search.

Particles of a batch ``(B, N, D)`` are binned into cubic cells of edge ``radius``; the batch index is
part of the cell key, so B independent scenes share one search and never see each other. Particles
are sorted by key, and every particle looks at its own cell and the *half shell* of neighbouring
cells (13 of the 26 in 3-D, 4 of the 8 in 2-D), so every unordered pair is produced exactly once.
Candidates are filtered by distance. The whole search is a handful of tensor operations: no Python
loop over particles, O(N) work for bounded density.

The result is a :class:`NeighborList` of flat indices into ``B·N`` particles. PBF builds it once per
step at the predicted positions and reuses the pair indices for every solver iteration (distances are
recomputed from the current positions, so gradients flow through them; pair indices carry none).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from functools import cached_property, lru_cache

import numpy as np
import torch
from torch import Tensor

__all__ = ["NeighborList", "find_neighbors", "brute_force_pairs"]

# Cell coordinates are clamped to this many cells per axis (2**20 cells of 0.1 m = 100 km). Clamping is
# monotone and 1-Lipschitz, so two particles in adjacent cells stay in adjacent cells: no pair is lost,
# runaway particles only share a crowded border cell.
_MAX_CELLS_PER_AXIS = 1 << 20


@dataclass(frozen=True)
class NeighborList:
    """Unordered particle pairs closer than ``radius``, each listed once.

    Attributes:
        first: ``(P,)`` int64 flat index ``b·N + i`` of one particle of each pair.
        second: ``(P,)`` int64 flat index ``b·N + j`` of the other (same batch ``b``, ``j ≠ i``).
        batch_size: B.
        particle_count: N.
        radius: the search radius [m].
    """

    first: Tensor
    second: Tensor
    batch_size: int
    particle_count: int
    radius: float
    #: :attr:`batch_offsets` where the search that listed the pairs already knows them (else computed on demand).
    known_batch_offsets: Tensor | None = field(default=None, repr=False, compare=False)
    #: The compiled search's layout of the pairs, ``(slot_offsets, reach)``: grouped by the sorted slot of one
    #: particle (slot ``s``'s pairs are ``slot_offsets[s]:slot_offsets[s + 1]``, ``(B·N + 1,)`` int64), the other
    #: particle's slot at most ``reach`` ahead. Lets :attr:`scatter_chunks` cut the chunks without a pass over
    #: the pairs; ``None`` where unknown.
    known_layout: tuple[Tensor, int] | None = field(default=None, repr=False, compare=False)

    @property
    def pair_count(self) -> int:
        """Number of unordered pairs P."""
        return int(self.first.numel())

    @cached_property
    def batch_offsets(self) -> Tensor | None:
        """``(B + 1,)`` int64 offsets: batch element ``b``'s pairs are ``offsets[b]:offsets[b + 1]``, where the pairs
        are grouped by element (as :func:`find_neighbors` lists them and :meth:`among` keeps them); ``None`` where
        they are not. Computed once per list."""
        if self.known_batch_offsets is not None:
            return self.known_batch_offsets
        element = self.first // self.particle_count
        if self.pair_count and (bool((element[1:] < element[:-1]).any())
                                or bool((self.second // self.particle_count != element).any())):
            return None
        return torch.searchsorted(element, torch.arange(self.batch_size + 1, device=element.device))

    @cached_property
    def scatter_chunks(self) -> np.ndarray:
        """``(K + 1,)`` int64 pair offsets (a NumPy array, CPU lists only) of contiguous chunks of the pairs such that
        every particle's pairs lie in at most two consecutive chunks, for the compiled pass kernels' threads
        (:mod:`spnets_gym.physics._pass_kernels_numba`); ``K = 1`` for lists too small to share. Computed once
        per list: from :attr:`known_layout` where the search gave one (no pass over the pairs), else, or where the
        layout's bound allows no chunks (a small dense system whose reach spans most of its slots), from the pairs."""
        from spnets_gym.physics import _pass_kernels_numba as kernels

        target = min(kernels.MAX_CHUNKS, self.pair_count // kernels.CHUNK_PAIRS)
        if self.known_layout is not None:
            slot_offsets, reach = self.known_layout
            bounds = kernels.slot_chunks(slot_offsets.numpy(), reach, target, kernels.MIN_CHUNKS)
            if bounds.shape[0] > 2 or target < kernels.MIN_CHUNKS:
                return bounds
        return kernels.scatter_chunks(self.first.numpy(), self.second.numpy(), self.batch_size * self.particle_count,
                                      target, kernels.MIN_CHUNKS)

    def among(self, members: Tensor) -> "NeighborList":
        """The pairs whose two particles are both ``members`` (``(B·N,)`` bool, flat like the indices); this list
        itself when every particle is one."""
        if bool(members.all()):
            return self
        keep = members[self.first] & members[self.second]
        # The kept pairs stay grouped as they were (by element, by slot): count them up to each group's start.
        kept_before = torch.cat([keep.new_zeros(1, dtype=torch.long), torch.cumsum(keep, 0)])
        offsets = None if self.known_batch_offsets is None else kept_before[self.known_batch_offsets]
        layout = None if self.known_layout is None else (kept_before[self.known_layout[0]], self.known_layout[1])
        return NeighborList(self.first[keep], self.second[keep], self.batch_size, self.particle_count, self.radius,
                            known_batch_offsets=offsets, known_layout=layout)


@lru_cache(maxsize=None)
def _half_shell_offsets(dim: int) -> tuple[tuple[int, ...], ...]:
    """Cell offsets ``o`` with ``o > 0`` lexicographically: one of each ``±o`` pair of neighbour cells."""
    offsets = []
    for o in itertools.product((-1, 0, 1), repeat=dim):
        if o > (0,) * dim:
            offsets.append(o)
    return tuple(offsets)


def _cell_keys(points: Tensor, batch_size: int, radius: float) -> tuple[Tensor, Tensor]:
    """Integer cell key per particle and the key stride per axis (padding keeps ``±1`` offsets in range)."""
    flat = points.reshape(-1, points.shape[-1])
    dim = flat.shape[-1]
    cells = torch.floor(flat / radius).clamp(-_MAX_CELLS_PER_AXIS, _MAX_CELLS_PER_AXIS).long()
    lowest = cells.min(dim=0).values
    cells = cells - lowest + 1  # one empty layer below ...
    extent = (cells.max(dim=0).values + 2).tolist()  # ... and above, so key + offset never wraps
    strides = [1] * dim
    for axis in range(dim - 2, -1, -1):
        strides[axis] = strides[axis + 1] * extent[axis + 1]
    cells_per_batch = strides[0] * extent[0]
    stride = torch.tensor(strides, dtype=torch.long, device=flat.device)
    batch = torch.arange(batch_size, device=flat.device).repeat_interleave(flat.shape[0] // batch_size)
    keys = batch * cells_per_batch + (cells * stride).sum(dim=1)
    return keys, stride


def _numba_module():
    """The compiled cell-list module, or ``None`` when Numba is unavailable."""
    try:
        from spnets_gym.physics import _cell_list_numba
    except ImportError:  # pragma: no cover - exercised only without numba
        return None
    return _cell_list_numba


# A dense cell grid is used while it has at most this many cells per particle (or 2**20 in all);
# beyond that (particles spread far apart) the sorted sparse grid is used.
_DENSE_CELLS_PER_PARTICLE = 8
_DENSE_CELLS_MIN = 1 << 20


def _enumerate_pairs_torch(sorted_points: Tensor, cell_keys: Tensor, cell_starts: Tensor, cell_sizes: Tensor,
                           cell_of: Tensor, shell_deltas: Tensor, radius: float) -> tuple[Tensor, Tensor]:
    """Pure-PyTorch pair enumeration (any device): expand candidate ranges, then filter by distance."""
    device = sorted_points.device
    total_slots = sorted_points.shape[0]
    slot = torch.arange(total_slots, device=device)
    shifted = cell_keys[:, None] + shell_deltas[None, :]  # (cells, shell)
    found = torch.searchsorted(cell_keys, shifted).clamp_max(cell_keys.numel() - 1)
    present = cell_keys[found] == shifted
    shell_start = torch.where(present, cell_starts[found], 0)[cell_of]
    shell_size = torch.where(present, cell_sizes[found], 0)[cell_of]
    # Own cell: only the particles after this one; then the half shell.
    own_size = cell_starts[cell_of] + cell_sizes[cell_of] - slot - 1
    start = torch.cat([(slot + 1)[:, None], shell_start], dim=1).reshape(-1)
    size = torch.cat([own_size[:, None], shell_size], dim=1).reshape(-1)
    owner = slot.repeat_interleave(1 + shell_deltas.numel())

    total = int(size.sum())
    first = torch.repeat_interleave(owner, size, output_size=total)
    offset_in_range = torch.arange(total, device=device) - torch.repeat_interleave(
        torch.cumsum(size, 0) - size, size, output_size=total
    )
    second = torch.repeat_interleave(start, size, output_size=total) + offset_in_range
    delta = sorted_points[first] - sorted_points[second]
    close = (delta * delta).sum(dim=1) < radius * radius
    return first[close], second[close]


def _all_finite(points: Tensor) -> bool:
    """Whether every coordinate is finite. One sum first (finite only where every term is; 1 operation, not the 5 of
    ``isfinite(...).all()``), the element-wise test only where the sum is not (a NaN or inf, or finite coordinates
    whose sum overflows)."""
    return bool(torch.isfinite(points.sum())) or bool(torch.isfinite(points).all())


def find_neighbors(positions: Tensor, radius: float, *, backend: str = "auto") -> NeighborList:
    """All unordered pairs of particles of the same batch element closer than ``radius``.

    Args:
        positions: ``(B, N, D)`` [m], D = 2 or 3. Must be finite.
        radius: cutoff [m], > 0.
        backend: ``"auto"`` (compiled Numba dense-grid search for CPU tensors when Numba is installed,
            else PyTorch), ``"numba"`` (the same, but an error without Numba) or ``"torch"``. All give
            the same pairs; the compiled search hands over to PyTorch only beyond its int64 cell arithmetic
            (coordinates past 2²⁴ cells), or where particles crowd so that its table of each particle's
            half-shell neighbours (as wide as the most crowded particle's) would exceed 2²⁵ entries and 4 a pair.
            Particles spread too far apart for a dense grid get a virtual one (sorted keys, bisection).

    Returns:
        A :class:`NeighborList` (pairs with ``|p_i − p_j| < radius``; coincident particles included).
    """
    if positions.dim() != 3 or positions.shape[-1] not in (2, 3):
        raise ValueError(f"positions must have shape (B, N, 2|3); got {tuple(positions.shape)}")
    if not radius > 0:
        raise ValueError(f"radius must be > 0, got {radius}")
    if backend not in ("auto", "numba", "torch"):
        raise ValueError(f"backend must be 'auto', 'numba' or 'torch', got {backend!r}")
    batch_size, count, dim = positions.shape
    device = positions.device
    if batch_size * count < 2:
        empty = torch.zeros(0, dtype=torch.long, device=device)
        return NeighborList(empty, empty, batch_size, count, float(radius))
    points = positions.detach()
    if not _all_finite(points):
        raise ValueError("positions contain NaN or inf; cannot build a neighbour list")
    compiled = _numba_module() if backend != "torch" and device.type == "cpu" else None
    if backend == "numba" and compiled is None:
        raise RuntimeError("backend='numba' needs Numba and CPU tensors")
    if compiled is not None:  # a cell grid (virtual where too large); None where it cannot -> PyTorch below
        max_cells = max(_DENSE_CELLS_MIN, _DENSE_CELLS_PER_PARTICLE * batch_size * count)
        half_shell = np.asarray(_half_shell_offsets(dim), dtype=np.int64)
        flat = points.reshape(-1, dim).contiguous().numpy()
        pairs = compiled.dense_pairs(flat, batch_size, float(radius), half_shell, max_cells)
        if pairs is not None:
            first, second, batch_offsets, slot_offsets, reach = pairs
            return NeighborList(torch.from_numpy(first), torch.from_numpy(second), batch_size, count, float(radius),
                                known_batch_offsets=torch.from_numpy(batch_offsets),
                                known_layout=(torch.from_numpy(slot_offsets), reach))

    keys, stride = _cell_keys(points, batch_size, radius)
    keys_sorted, order = torch.sort(keys)
    cell_keys, cell_sizes = torch.unique_consecutive(keys_sorted, return_counts=True)
    cell_starts = torch.cumsum(cell_sizes, 0) - cell_sizes
    cell_of = torch.repeat_interleave(torch.arange(cell_keys.numel(), device=device), cell_sizes)
    offsets = torch.tensor(_half_shell_offsets(dim), dtype=torch.long, device=device)
    shell_deltas = (offsets * stride).sum(dim=1)
    sorted_points = points.reshape(-1, dim)[order]
    first_sorted, second_sorted = _enumerate_pairs_torch(
        sorted_points, cell_keys, cell_starts, cell_sizes, cell_of, shell_deltas, radius
    )
    return NeighborList(order[first_sorted], order[second_sorted], batch_size, count, float(radius))


def brute_force_pairs(positions: Tensor, radius: float) -> set[tuple[int, int]]:
    """Reference O(N²) search: the set of ``(min, max)`` flat index pairs with ``|Δ|² < radius²``."""
    batch_size, count, _ = positions.shape
    pairs: set[tuple[int, int]] = set()
    for b in range(batch_size):
        delta = positions[b, :, None, :] - positions[b, None, :, :]
        close = torch.nonzero(torch.triu((delta * delta).sum(dim=-1) < radius * radius, diagonal=1))
        pairs.update((b * count + int(i), b * count + int(j)) for i, j in close)
    return pairs
