"""Sampled signed distance fields: :class:`GridSDF`, and its on-disk cache of mesh SDF grids.

A :class:`GridSDF` holds node values on a regular grid and interpolates them (bi/tri)linearly, so any
SDF, exact or from a triangle mesh, can be sampled once and queried cheaply. Mesh grids
(:meth:`GridSDF.from_mesh`) are expensive to compute and are cached as ``<sha256>.npz`` files in
:func:`default_cache_dir` (``sdf/`` under the cache root of :mod:`spnets_gym.cache`); a truncated or
foreign cache file is recomputed. The conventions are those of :mod:`spnets_gym.physics.sdf`.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from spnets_gym import cache
from spnets_gym.cache import UNREADABLE_CACHE_ERRORS, save_npz_atomic
from spnets_gym.physics.sdf import SDF, safe_norm

if TYPE_CHECKING:
    import trimesh

__all__ = ["GridSDF", "default_cache_dir"]

#: Bump when the cached ``.npz`` layout or the way grids are computed changes.
_CACHE_FORMAT_VERSION = 1
#: Default padding around a mesh's bounds, in grid cells.
_DEFAULT_PADDING_CELLS = 3
#: Slack (in cells) when counting nodes so that float round-off does not add a node.
_NODE_COUNT_TOLERANCE = 1e-9
#: Fewest nodes per axis a grid may have (interpolation needs two).
_MIN_NODES_PER_AXIS = 2


def default_cache_dir() -> Path:
    """Folder of the cached mesh SDF grids: ``sdf/`` under :func:`spnets_gym.cache.cache_root`
    (``$SPNETS_GYM_CACHE/sdf`` when that variable is set)."""
    return cache.cache_dir("sdf")


class GridSDF(SDF):
    """SDF sampled on a regular node grid, interpolated (bi/tri)linearly.

    Node ``(i, j[, k])`` sits at ``origin + (i, j[, k]) * cell_size`` and holds
    ``values[i, j[, k]]``. Inside the grid box the field is the (bi/tri)linear
    interpolation of the nodes (``grid_sample`` with ``align_corners=True``). Outside it
    is the value at the nearest point of the grid box plus the distance to the box, which
    is continuous and has finite gradients.

    Args:
        values: ``(X, Y, Z)`` or ``(X, Y)`` [m] node values, at least 2 nodes per axis.
        origin: ``(D,)`` [m] position of node ``(0, 0[, 0])`` in the object frame.
        cell_size: [m] node spacing, > 0.
    """

    def __init__(self, values: Tensor, origin: Sequence[float], cell_size: float) -> None:
        values = torch.as_tensor(values)
        super().__init__(values.dim())
        if not values.is_floating_point():
            values = values.to(torch.get_default_dtype())
        if min(values.shape) < _MIN_NODES_PER_AXIS:
            raise ValueError(
                f"values needs at least {_MIN_NODES_PER_AXIS} nodes per axis; got shape {tuple(values.shape)}"
            )
        if not cell_size > 0:
            raise ValueError(f"cell_size must be > 0, got {cell_size}")
        origin_t = torch.as_tensor(origin, dtype=values.dtype, device=values.device).reshape(-1)
        if origin_t.numel() != self.dim:
            raise ValueError(f"origin must have {self.dim} entries for values of shape {tuple(values.shape)}; "
                             f"got {origin_t.numel()}")
        self.cell_size = float(cell_size)
        self.shape = tuple(values.shape)
        extent = (torch.tensor(self.shape, dtype=values.dtype, device=values.device) - 1) * self.cell_size
        # grid_sample indexes its input as (N, C, [D,] H, W) with the sample coordinate
        # (x, y[, z]) addressing (W, H[, D]): store the values with the axes reversed.
        reversed_axes = tuple(range(self.dim - 1, -1, -1))
        self.register_buffer("grid", values.permute(reversed_axes).contiguous()[None, None])
        self.register_buffer("origin", origin_t)
        self.register_buffer("extent", extent)

    @property
    def values(self) -> Tensor:
        """``(X, Y[, Z])`` [m] node values (a view of the stored grid)."""
        return self.grid[0, 0].permute(tuple(range(self.dim - 1, -1, -1)))

    @property
    def upper(self) -> Tensor:
        """``(D,)`` [m] position of the last node."""
        return self.origin + self.extent

    def node_positions(self) -> Tensor:
        """``(X, Y[, Z], D)`` [m] object-frame positions of all nodes."""
        return _node_positions(self.origin, self.shape, self.cell_size)

    def forward(self, points: Tensor) -> Tensor:
        """Signed distance [m] of object-frame points ``(..., D)``; returns ``(...)``."""
        self._check_points(points)
        batch_shape = points.shape[:-1]
        flat = points.reshape(-1, self.dim)
        origin = self.origin.to(dtype=points.dtype, device=points.device)
        extent = self.extent.to(dtype=points.dtype, device=points.device)
        grid = self.grid.to(dtype=points.dtype, device=points.device)
        relative = flat - origin
        clamped = torch.minimum(relative.clamp_min(0.0), extent)
        normalized = 2.0 * clamped / extent - 1.0  # align_corners=True: -1 / +1 = first / last node
        sample_grid = normalized.reshape((1,) * self.dim + (-1, self.dim))
        sampled = F.grid_sample(grid, sample_grid, mode="bilinear", padding_mode="border", align_corners=True)
        inside_value = sampled.reshape(-1)
        distance_to_box = safe_norm(relative - clamped)
        return (inside_value + distance_to_box).reshape(batch_shape)

    def extra_repr(self) -> str:
        return f"shape={self.shape}, origin={self.origin.tolist()}, cell_size={self.cell_size}"

    @classmethod
    def from_function(
        cls,
        fn: Callable[[Tensor], Tensor],
        lower: Sequence[float],
        upper: Sequence[float],
        cell_size: float,
        *,
        dtype: torch.dtype | None = None,
    ) -> GridSDF:
        """Sample an SDF callable (e.g. a :class:`BoxSDF`) on a node grid.

        Nodes start at ``lower`` and are spaced ``cell_size`` apart; the last node along
        each axis is the first at or beyond ``upper``.

        Args:
            fn: maps ``(..., D)`` [m] points to ``(...)`` [m] signed distances.
            lower: ``(D,)`` [m] first node.
            upper: ``(D,)`` [m] the grid covers at least up to here.
            cell_size: [m] node spacing, > 0.
            dtype: dtype of the grid (default: ``torch.get_default_dtype()``).

        Returns:
            The sampled :class:`GridSDF`.
        """
        if not cell_size > 0:
            raise ValueError(f"cell_size must be > 0, got {cell_size}")
        dtype = dtype or torch.get_default_dtype()
        lower_t = torch.as_tensor(lower, dtype=torch.float64).reshape(-1)
        upper_t = torch.as_tensor(upper, dtype=torch.float64).reshape(-1)
        if lower_t.shape != upper_t.shape or not bool((upper_t > lower_t).all()):
            raise ValueError(f"need lower < upper with equal lengths; got lower={lower_t.tolist()}, "
                             f"upper={upper_t.tolist()}")
        shape = _node_counts(lower_t.numpy(), upper_t.numpy(), cell_size)
        nodes = _node_positions(lower_t.to(dtype), shape, cell_size)
        with torch.no_grad():
            values = fn(nodes).to(dtype)
        return cls(values, lower_t.tolist(), cell_size)

    @classmethod
    def from_mesh(
        cls,
        mesh: trimesh.Trimesh,
        cell_size: float,
        *,
        padding: float | None = None,
        cache_dir: str | Path | None = None,
        dtype: torch.dtype | None = None,
    ) -> GridSDF:
        """Signed distance of a watertight triangle mesh, sampled on a node grid and cached.

        The grid covers the mesh bounds grown by ``padding`` on every side. Values come
        from ``trimesh.proximity.signed_distance`` (positive inside, so negated here) and
        are cached as ``<sha256>.npz`` keyed by the vertices, faces, cell size, padding
        and a format version; a later call with the same inputs loads the file.

        Args:
            mesh: watertight ``trimesh.Trimesh`` in the object frame [m].
            cell_size: [m] node spacing, > 0.
            padding: [m] margin around the mesh bounds (default: 3 cells).
            cache_dir: cache directory (default: :func:`default_cache_dir`).
            dtype: dtype of the grid (default: ``torch.get_default_dtype()``).

        Returns:
            The sampled :class:`GridSDF` (3-D).

        Raises:
            ValueError: the mesh is not watertight, ``cell_size <= 0`` or ``padding < 0``.
        """
        if not cell_size > 0:
            raise ValueError(f"cell_size must be > 0, got {cell_size}")
        if padding is None:
            padding = _DEFAULT_PADDING_CELLS * cell_size
        if padding < 0:
            raise ValueError(f"padding must be >= 0, got {padding}")
        if not mesh.is_watertight:
            raise ValueError("mesh is not watertight: its signed distance (inside/outside) is undefined")
        dtype = dtype or torch.get_default_dtype()
        vertices = np.ascontiguousarray(mesh.vertices, dtype=np.float64)
        faces = np.ascontiguousarray(mesh.faces, dtype=np.int64)
        key = _mesh_cache_key(vertices, faces, float(cell_size), float(padding))
        folder = Path(cache_dir).expanduser() if cache_dir is not None else default_cache_dir()
        path = folder / f"{key}.npz"
        cached = _load_grid(path)
        if cached is None:
            cached = _compute_mesh_grid(mesh, vertices, float(cell_size), float(padding))
            save_npz_atomic(path, values=cached[0], origin=cached[1])
        values, origin = cached
        return cls(torch.from_numpy(values).to(dtype), origin.tolist(), cell_size)


def _node_counts(lower: np.ndarray, upper: np.ndarray, cell_size: float) -> tuple[int, ...]:
    """Nodes per axis so that ``lower + (n − 1) * cell_size >= upper``."""
    cells = np.ceil((upper - lower) / cell_size - _NODE_COUNT_TOLERANCE).astype(np.int64)
    return tuple(int(max(c, _MIN_NODES_PER_AXIS - 1)) + 1 for c in cells)


def _node_positions(origin: Tensor, shape: Sequence[int], cell_size: float) -> Tensor:
    """``(*shape, D)`` positions ``origin + index * cell_size`` (C order, first axis slowest)."""
    axes = [origin[i] + cell_size * torch.arange(n, dtype=origin.dtype, device=origin.device)
            for i, n in enumerate(shape)]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1)


def _mesh_cache_key(vertices: np.ndarray, faces: np.ndarray, cell_size: float, padding: float) -> str:
    digest = hashlib.sha256()
    digest.update(f"spnets_gym.GridSDF.from_mesh v{_CACHE_FORMAT_VERSION}".encode())
    digest.update(vertices.tobytes())
    digest.update(faces.tobytes())
    digest.update(repr((cell_size, padding)).encode())
    return digest.hexdigest()


def _compute_mesh_grid(mesh: trimesh.Trimesh, vertices: np.ndarray, cell_size: float,
                       padding: float) -> tuple[np.ndarray, np.ndarray]:
    """Node values ``(X, Y, Z)`` (negative inside) and origin ``(3,)`` for a mesh."""
    import trimesh.proximity  # noqa: PLC0415 (heavy import, only needed here)

    lower = vertices.min(axis=0) - padding
    upper = vertices.max(axis=0) + padding
    shape = _node_counts(lower, upper, cell_size)
    nodes = _node_positions(torch.from_numpy(lower), shape, cell_size).reshape(-1, 3).numpy()
    inside_positive = trimesh.proximity.signed_distance(mesh, nodes)
    values = -np.asarray(inside_positive, dtype=np.float64).reshape(shape)
    return values, lower


def _load_grid(path: Path) -> tuple[np.ndarray, np.ndarray] | None:
    """Cached ``(values, origin)``, or ``None`` if the file is missing or unreadable (then it is recomputed)."""
    if not path.is_file():
        return None
    try:
        with np.load(path) as data:
            return data["values"], data["origin"]
    except UNREADABLE_CACHE_ERRORS:
        return None
