"""The liquid's rest lattice and its jitter: tensor helpers shared by the scene base class and the scenes.

:func:`liquid_lattice` is the one filler of the scenes' initial liquid: the points of a cubic lattice
(per-axis start and count, at the rest spacing), optionally clipped by a mask, with the particle count
checked against the config's limits *before* anything is allocated. :func:`jittered` copies it into a
batch with a per-element uniform jitter (:meth:`Scene.initial_state <spnets_gym.scenes.base.Scene.initial_state>`).

This module imports nothing from the scenes, so :mod:`~spnets_gym.scenes.base` imports it at module level,
and :mod:`~spnets_gym.scenes.parts` (which needs ``base``'s :class:`~spnets_gym.scenes.base.SceneObject`)
re-exports it: the imports flow one way (``parts`` → ``base`` → ``lattice``, ``parts`` → ``lattice``).
"""

from __future__ import annotations

import math
from typing import Callable, Sequence

import torch
from torch import Tensor

from spnets_gym.config import ConfigError

__all__ = ["lattice_count", "liquid_lattice", "jittered"]


def lattice_count(length: float, spacing: float) -> int:
    """Lattice points of ``spacing`` [m] that fit in ``length`` [m] (round-off tolerant floor, ≥ 0)."""
    return max(int(math.floor(length / spacing + 1e-9)), 0)


def liquid_lattice(starts: Sequence[float], counts: Sequence[int], spacing: float, *,
                   keep: Callable[[Tensor], Tensor] | None = None, min_particles: int = 1,
                   max_particles: int = 1_000_000, what: str = "the liquid") -> Tensor:
    """Points ``(N, 3)`` float64 [m] of the lattice ``starts[a] + spacing · k``, ``k < counts[a]``, clipped by ``keep``.

    Args:
        starts: the first coordinate [m] along x, y, z.
        counts: points per axis.
        spacing: lattice spacing [m].
        keep: maps ``(P, 3)`` float64 points to a ``(P,)`` bool mask of the ones to keep.
        min_particles: fewest particles accepted.
        max_particles: most lattice points accepted (checked before allocating).
        what: how messages name the liquid (``"pouring: the cup's liquid"``).

    Raises:
        ConfigError: the lattice would exceed ``max_particles`` points, or fewer than ``min_particles``
            survive; the message names ``resolution`` and the spacing.
    """
    total = math.prod(int(c) for c in counts)
    hint = f"(rest spacing {spacing:g} m: change the config's resolution or spacing"
    if total > max_particles:
        raise ConfigError(f"{what}: resolution gives a {' x '.join(map(str, counts))} lattice = {total:,} points, "
                          f"more than max_particles = {max_particles:,} {hint}, or raise max_particles)")
    points = torch.zeros(0, 3, dtype=torch.float64)
    if total > 0:
        axes = [start + spacing * torch.arange(int(count), dtype=torch.float64) for start, count in zip(starts, counts)]
        points = torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).reshape(-1, 3)
        if keep is not None:
            points = points[keep(points)]
    if points.shape[0] < min_particles:
        raise ConfigError(f"{what}: resolution gives {points.shape[0]} particles, fewer than min_particles = "
                          f"{min_particles} {hint})")
    return points


def jittered(points: Tensor, batch_size: int, amplitude: float, *, generator: torch.Generator | None = None,
             dtype: torch.dtype = torch.float32, device: torch.device | str | None = None) -> Tensor:
    """``batch_size`` copies ``(B, N, 3)`` of ``points`` ``(N, 3)`` [m], each moved by ``U(−a, a)`` per coordinate.

    The jitter (``amplitude`` [m], symmetry breaking) is drawn per batch element from ``generator``;
    without one, a fixed pattern (seed 0) is shared by the batch, so batch elements are identical.
    """
    count = points.shape[0]
    if generator is None:
        noise = torch.rand(1, count, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
        noise = noise.expand(batch_size, count, 3)
    else:
        noise = torch.rand(batch_size, count, 3, generator=generator, dtype=torch.float64,
                           device=generator.device).cpu()
    block = points.to(torch.float64)[None] + (2.0 * noise - 1.0) * amplitude
    return block.to(dtype=dtype, device=device).contiguous()
