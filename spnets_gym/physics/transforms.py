"""Rigid-body poses: quaternions, rotation matrices and point transforms.

Conventions (used everywhere in spnets-gym):

* 3-D rotations are unit quaternions ``(w, x, y, z)`` with shape ``(..., 4)``; they are
  normalised inside every function, so an unnormalised quaternion is accepted and the
  gradient flows through the normalisation.
* 2-D rotations are angles in radians with shape ``(..., 1)`` (counter-clockwise).
* A pose maps object-frame points to world-frame points: ``x_world = R @ x_obj + t``.
"""

from __future__ import annotations

import functools

import torch
from torch import Tensor

__all__ = [
    "normalize_quaternion",
    "quaternion_to_matrix",
    "quaternion_multiply",
    "axis_angle_to_quaternion",
    "angle_to_matrix",
    "rotation_matrix",
    "world_to_local",
    "local_to_world",
    "identity_rotation",
    "interpolate_rotation",
]


def normalize_quaternion(q: Tensor, eps: float = 1e-12) -> Tensor:
    """Return ``q / |q|``; ``q`` has shape ``(..., 4)``."""
    return q / q.norm(dim=-1, keepdim=True).clamp_min(eps)


def _quadratic_map() -> Tensor:
    """``(16, 9)``: row-major ``R`` of a unit quaternion as a linear map of its products ``q_i q_j`` (w, x, y, z)."""
    entries = {  # R_ab = Σ c · q_i q_j, the homogeneous form (w² + x² + y² + z² = 1 for the diagonal's 1)
        0: {(0, 0): 1, (1, 1): 1, (2, 2): -1, (3, 3): -1}, 1: {(1, 2): 2, (0, 3): -2}, 2: {(1, 3): 2, (0, 2): 2},
        3: {(1, 2): 2, (0, 3): 2}, 4: {(0, 0): 1, (1, 1): -1, (2, 2): 1, (3, 3): -1}, 5: {(2, 3): 2, (0, 1): -2},
        6: {(1, 3): 2, (0, 2): -2}, 7: {(2, 3): 2, (0, 1): 2}, 8: {(0, 0): 1, (1, 1): -1, (2, 2): -1, (3, 3): 1},
    }
    table = torch.zeros(16, 9, dtype=torch.float64)
    for entry, terms in entries.items():
        for (i, j), c in terms.items():
            table[4 * i + j, entry] = c
    return table


_QUADRATIC_MAP = _quadratic_map()


@functools.lru_cache(maxsize=None)
def _quadratic_map_as(dtype: torch.dtype, device: torch.device) -> Tensor:
    """:data:`_QUADRATIC_MAP` in ``dtype`` on ``device``, converted once (not copied at every pose)."""
    return _QUADRATIC_MAP.to(dtype=dtype, device=device)


def quaternion_to_matrix(q: Tensor) -> Tensor:
    """Rotation matrices ``(..., 3, 3)`` from quaternions ``(..., 4)`` in ``(w, x, y, z)`` order (any length ≠ 0).

    ``R(q/|q|)`` written as ``(Σ c_ij q_i q_j) / |q|²``: a handful of operations for any batch shape.
    """
    products = (q.unsqueeze(-1) * q.unsqueeze(-2)).reshape(*q.shape[:-1], 16)
    squared = (q * q).sum(-1, keepdim=True).clamp_min(1e-24)
    matrix = (products @ _quadratic_map_as(q.dtype, q.device)) / squared
    return matrix.reshape(*q.shape[:-1], 3, 3)


def quaternion_multiply(a: Tensor, b: Tensor) -> Tensor:
    """Hamilton product ``a * b`` of quaternions ``(..., 4)``; rotating by the result = ``b`` then ``a``."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        -1,
    )


def axis_angle_to_quaternion(axis_angle: Tensor) -> Tensor:
    """Quaternions ``(..., 4)`` from rotation vectors ``(..., 3)`` [rad] (axis × angle).

    Smooth at zero: uses ``sin(θ/2)/θ`` written through ``sinc`` so the gradient at the
    identity is finite.
    """
    angle = axis_angle.norm(dim=-1, keepdim=True)
    half = 0.5 * angle
    # torch.sinc(x) = sin(pi x)/(pi x); sin(half)/angle = 0.5 * sinc(half/pi).
    scale = 0.5 * torch.sinc(half / torch.pi)
    return torch.cat([torch.cos(half), axis_angle * scale], dim=-1)


def angle_to_matrix(angle: Tensor) -> Tensor:
    """2-D rotation matrices ``(..., 2, 2)`` from angles ``(..., 1)`` [rad]."""
    c, s = torch.cos(angle[..., 0]), torch.sin(angle[..., 0])
    return torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2)


def rotation_matrix(rotation: Tensor, dim: int) -> Tensor:
    """Rotation matrices ``(..., dim, dim)`` from quaternions (``dim == 3``) or angles (``dim == 2``).

    Matrices ``(..., dim, dim)`` are returned as they are, so that a caller evaluating many points
    against the same poses converts them once.
    """
    if rotation.dim() >= 2 and rotation.shape[-2:] == (dim, dim):
        return rotation
    if dim == 3:
        if rotation.shape[-1] != 4:
            raise ValueError(f"3-D rotations are quaternions (..., 4); got shape {tuple(rotation.shape)}")
        return quaternion_to_matrix(rotation)
    if dim == 2:
        if rotation.shape[-1] != 1:
            raise ValueError(f"2-D rotations are angles (..., 1); got shape {tuple(rotation.shape)}")
        return angle_to_matrix(rotation)
    raise ValueError(f"dimension must be 2 or 3, got {dim}")


def identity_rotation(*shape: int, dim: int = 3, dtype: torch.dtype | None = None,
                      device: torch.device | str | None = None) -> Tensor:
    """Identity rotations of shape ``(*shape, 4)`` (3-D) or ``(*shape, 1)`` (2-D)."""
    if dim == 3:
        q = torch.zeros(*shape, 4, dtype=dtype, device=device)
        q[..., 0] = 1.0
        return q
    if dim == 2:
        return torch.zeros(*shape, 1, dtype=dtype, device=device)
    raise ValueError(f"dimension must be 2 or 3, got {dim}")


def world_to_local(points: Tensor, translation: Tensor, rotation: Tensor) -> Tensor:
    """Express world points in each object's frame.

    Args:
        points: ``(B, N, D)`` [m] world positions.
        translation: ``(B, M, D)`` [m] object origins in the world.
        rotation: ``(B, M, 4)`` quaternions (D = 3) or ``(B, M, 1)`` angles [rad] (D = 2).

    Returns:
        ``(B, M, N, D)`` [m]: ``R_mᵀ (x_n − t_m)`` for every object m and point n.
    """
    dim = points.shape[-1]
    rot = rotation_matrix(rotation, dim)  # (B, M, D, D)
    rel = points[:, None, :, :] - translation[:, :, None, :]  # (B, M, N, D)
    # (R^T rel) per point == rel @ R
    return rel @ rot


def local_to_world(points: Tensor, translation: Tensor, rotation: Tensor) -> Tensor:
    """Inverse of :func:`world_to_local` for ``(B, M, N, D)`` object-frame points; returns ``(B, M, N, D)``."""
    dim = points.shape[-1]
    rot = rotation_matrix(rotation, dim)
    return points @ rot.transpose(-1, -2) + translation[:, :, None, :]


def interpolate_rotation(start: Tensor, end: Tensor, fraction: float | Tensor) -> Tensor:
    """Rotation a ``fraction`` ∈ [0, 1] of the way from ``start`` to ``end`` (same shapes).

    ``fraction`` may be a tensor broadcastable against ``start[..., :1]`` (e.g. ``(S, 1, 1, 1)`` for S
    fractions of ``(B, M, 4)`` rotations at once).

    Quaternions ``(..., 4)``: normalised linear interpolation along the shorter arc (the sign of
    ``end`` is flipped where ``start · end < 0``). Angles ``(..., 1)``: linear interpolation.
    """
    if start.shape[-1] == 4:
        aligned = torch.where((start * end).sum(-1, keepdim=True) < 0, -end, end)
        return normalize_quaternion(start + fraction * (aligned - start))
    return start + fraction * (end - start)
