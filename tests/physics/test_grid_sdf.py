"""Tests for spnets_gym.physics.grid_sdf: GridSDF interpolation and mesh SDF grids with their disk cache."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

from spnets_gym.cache import CACHE_ENV_VAR
from spnets_gym.physics.grid_sdf import GridSDF
from spnets_gym.physics.sdf import BoxSDF

DTYPE = torch.float64

# ---------------------------------------------------------------------------------------
# GridSDF
# ---------------------------------------------------------------------------------------

ORIGIN3 = (-0.3, 0.1, 0.25)
CELL = 0.1
LINEAR_COEFFS = (1.0, 10.0, 100.0)  # distinct per axis: catches a swapped grid_sample axis


def linear_grid(shape=(3, 4, 5), origin=ORIGIN3, coeffs=LINEAR_COEFFS) -> GridSDF:
    """Grid whose values are a linear function of the node index (reproduced exactly by trilinear)."""
    index = torch.stack(torch.meshgrid(*[torch.arange(n, dtype=DTYPE) for n in shape], indexing="ij"), -1)
    values = (index * torch.tensor(coeffs[: len(shape)], dtype=DTYPE)).sum(-1)
    return GridSDF(values, origin[: len(shape)], CELL)


def linear_value(points: torch.Tensor, origin=ORIGIN3, coeffs=LINEAR_COEFFS) -> torch.Tensor:
    dim = points.shape[-1]
    index = (points - torch.tensor(origin[:dim], dtype=DTYPE)) / CELL
    return (index * torch.tensor(coeffs[:dim], dtype=DTYPE)).sum(-1)


def test_grid_sdf_exact_at_nodes():
    """A GridSDF sampled from a BoxSDF returns the box's value at every node."""
    box = BoxSDF((0.3, 0.2, 0.25))
    grid = GridSDF.from_function(box, (-0.5, -0.4, -0.45), (0.5, 0.4, 0.45), 0.05, dtype=DTYPE)
    nodes = grid.node_positions()
    assert grid.shape == (21, 17, 19)
    torch.testing.assert_close(grid(nodes), box(nodes), rtol=0, atol=1e-12)
    torch.testing.assert_close(grid.values, box(nodes), rtol=0, atol=0)


def test_grid_sdf_trilinear_between_nodes():
    """Between nodes a GridSDF equals an explicit trilinear interpolation of random node values."""
    gen = torch.Generator().manual_seed(0)
    values = torch.rand(3, 4, 5, generator=gen, dtype=DTYPE)
    grid = GridSDF(values, ORIGIN3, CELL)
    index = torch.rand(50, 3, generator=gen, dtype=DTYPE) * (torch.tensor([2.0, 3.0, 4.0], dtype=DTYPE))
    points = torch.tensor(ORIGIN3, dtype=DTYPE) + index * CELL
    base = index.floor().long().clamp(max=torch.tensor([1, 2, 3]))
    frac = index - base
    expected = torch.zeros(50, dtype=DTYPE)
    for corner in np.ndindex(2, 2, 2):
        c = torch.tensor(corner)
        weight = torch.where(c.bool(), frac, 1 - frac).prod(-1)
        node = base + c
        expected += weight * values[node[:, 0], node[:, 1], node[:, 2]]
    torch.testing.assert_close(grid(points), expected, rtol=0, atol=1e-12)


@pytest.mark.parametrize("dim", [2, 3])
def test_grid_sdf_axis_order(dim):
    """A non-cubic grid with a different slope per axis is sampled along the right axes (2-D and 3-D)."""
    shape = (3, 4, 5)[:dim]
    grid = linear_grid(shape)
    gen = torch.Generator().manual_seed(1)
    upper = torch.tensor(shape[:dim], dtype=DTYPE) - 1
    points = torch.tensor(ORIGIN3[:dim], dtype=DTYPE) + torch.rand(40, dim, generator=gen, dtype=DTYPE) * upper * CELL
    assert grid.dim == dim
    torch.testing.assert_close(grid(points), linear_value(points), rtol=0, atol=1e-10)


def test_grid_sdf_outside_is_border_value_plus_distance():
    """Outside the grid box the value is the nearest box point's value plus the distance to the box."""
    grid = linear_grid()
    lower = torch.tensor(ORIGIN3, dtype=DTYPE)
    upper = lower + torch.tensor([2.0, 3.0, 4.0], dtype=DTYPE) * CELL
    points = torch.stack([
        torch.tensor([upper[0] + 0.7, lower[1] + 0.15, lower[2] + 0.2], dtype=DTYPE),  # beyond the +x face
        torch.tensor([lower[0] - 0.3, lower[1] - 0.4, lower[2] + 0.05], dtype=DTYPE),  # beyond an edge
        upper + torch.tensor([0.1, 0.2, 0.2], dtype=DTYPE),  # beyond a corner
    ])
    nearest = torch.minimum(torch.maximum(points, lower), upper)
    expected = linear_value(nearest) + (points - nearest).norm(dim=-1)
    torch.testing.assert_close(grid(points), expected, rtol=0, atol=1e-10)
    # Continuity across the border: just outside ≈ just inside.
    eps = 1e-9
    inside = torch.tensor([upper[0] - eps, lower[1] + 0.15, lower[2] + 0.2], dtype=DTYPE)
    outside = inside + torch.tensor([2 * eps, 0.0, 0.0], dtype=DTYPE)
    assert abs(grid(outside) - grid(inside)).item() < 1e-6


def test_grid_sdf_gradient_wrt_points():
    """Gradients w.r.t. points: the slope inside, slope + unit distance outside; gradcheck passes."""
    grid = linear_grid()
    lower = torch.tensor(ORIGIN3, dtype=DTYPE)
    slope = torch.tensor(LINEAR_COEFFS, dtype=DTYPE) / CELL
    inside = (lower + torch.tensor([0.13, 0.17, 0.21], dtype=DTYPE)).requires_grad_()
    grid(inside).backward()
    torch.testing.assert_close(inside.grad, slope)
    outside = (lower + torch.tensor([0.5, 0.17, 0.21], dtype=DTYPE)).requires_grad_()  # x beyond upper (0.2)
    grid(outside).backward()
    torch.testing.assert_close(outside.grad, torch.tensor([1.0, slope[1], slope[2]], dtype=DTYPE))

    gen = torch.Generator().manual_seed(2)
    smooth = GridSDF(torch.rand(3, 4, 5, generator=gen, dtype=DTYPE), ORIGIN3, CELL)
    points = lower + torch.tensor([[0.13, 0.17, 0.21], [0.07, 0.26, 0.33], [0.5, -0.2, 0.12]], dtype=DTYPE)
    assert torch.autograd.gradcheck(smooth, (points.requires_grad_(),))


def test_grid_sdf_to_dtype_and_float32_input():
    """GridSDF follows the input dtype and its buffers move with .to(dtype)."""
    grid = linear_grid()
    out = grid(torch.zeros(2, 7, 3, dtype=torch.float32))
    assert out.shape == (2, 7) and out.dtype == torch.float32
    assert grid.to(torch.float32).grid.dtype == torch.float32


def test_grid_sdf_rejects_bad_arguments():
    """GridSDF rejects a non-positive cell size, a too-small grid and a mismatched origin."""
    with pytest.raises(ValueError, match="cell_size"):
        GridSDF(torch.zeros(3, 3, 3), (0.0, 0.0, 0.0), 0.0)
    with pytest.raises(ValueError, match="at least"):
        GridSDF(torch.zeros(1, 3, 3), (0.0, 0.0, 0.0), 0.1)
    with pytest.raises(ValueError, match="origin"):
        GridSDF(torch.zeros(3, 3, 3), (0.0, 0.0), 0.1)


# ---------------------------------------------------------------------------------------
# GridSDF.from_mesh
# ---------------------------------------------------------------------------------------

MESH_CELL = 0.05
BOX_EXTENTS = (0.4, 0.6, 0.8)
SPHERE_RADIUS = 0.3


def interior_points(grid: GridSDF, count: int, seed: int) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    lower, upper = grid.origin.to(DTYPE), grid.upper.to(DTYPE)
    return lower + torch.rand(count, 3, generator=gen, dtype=DTYPE) * (upper - lower)


def test_from_mesh_box(tmp_path: Path):
    """A mesh box grid has the right sign and matches the exact box SDF to within a cell."""
    grid = GridSDF.from_mesh(trimesh.creation.box(extents=BOX_EXTENTS), MESH_CELL, cache_dir=tmp_path, dtype=DTYPE)
    exact = BoxSDF(tuple(e / 2 for e in BOX_EXTENTS))
    assert max(grid.shape) <= 30
    # Default padding is 3 cells around the bounds.
    torch.testing.assert_close(grid.origin, -torch.tensor(BOX_EXTENTS, dtype=DTYPE) / 2 - 3 * MESH_CELL)
    assert grid(torch.zeros(1, 3, dtype=DTYPE)).item() < 0
    assert grid(torch.tensor([[0.0, 0.0, 0.55]], dtype=DTYPE)).item() > 0
    points = interior_points(grid, 300, seed=3)
    assert (grid(points) - exact(points)).abs().max().item() < MESH_CELL
    nodes = grid.node_positions()
    torch.testing.assert_close(grid.values, exact(nodes), rtol=0, atol=1e-6)  # trimesh round-off


def test_from_mesh_icosphere(tmp_path: Path):
    """An icosphere grid is negative inside, positive outside and |value| ≈ distance to the sphere."""
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=SPHERE_RADIUS)
    grid = GridSDF.from_mesh(mesh, MESH_CELL, cache_dir=tmp_path, dtype=DTYPE)
    points = interior_points(grid, 300, seed=4)
    radius = points.norm(dim=-1)
    exact = radius - SPHERE_RADIUS
    values = grid(points)
    clear = exact.abs() > MESH_CELL  # away from the surface the sign is unambiguous
    assert clear.sum() > 100
    assert torch.equal(values[clear] > 0, exact[clear] > 0)
    assert (values - exact).abs().max().item() < MESH_CELL
    assert grid(torch.zeros(1, 3, dtype=DTYPE)).item() == pytest.approx(-SPHERE_RADIUS, abs=MESH_CELL)


def test_from_mesh_cache_written_and_reused(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    """The first call writes one .npz; the second loads it without recomputing the distances."""
    mesh = trimesh.creation.box(extents=BOX_EXTENTS)
    first = GridSDF.from_mesh(mesh, MESH_CELL, cache_dir=tmp_path, dtype=DTYPE)
    files = list(tmp_path.glob("*.npz"))
    assert len(files) == 1 and len(files[0].stem) == 64  # sha256 hex digest

    def fail(*args, **kwargs):
        raise AssertionError("signed_distance must not be called on a cache hit")

    monkeypatch.setattr(trimesh.proximity, "signed_distance", fail)
    second = GridSDF.from_mesh(mesh, MESH_CELL, cache_dir=tmp_path, dtype=DTYPE)
    torch.testing.assert_close(second.values, first.values, rtol=0, atol=0)
    torch.testing.assert_close(second.origin, first.origin, rtol=0, atol=0)
    with pytest.raises(AssertionError, match="cache hit"):  # a different cell size is a different key
        GridSDF.from_mesh(mesh, 2 * MESH_CELL, cache_dir=tmp_path)


def test_from_mesh_cache_dir_from_environment(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    """Without cache_dir the grid is cached in sdf/ under the cache root $SPNETS_GYM_CACHE."""
    monkeypatch.setenv(CACHE_ENV_VAR, str(tmp_path / "env_cache"))
    GridSDF.from_mesh(trimesh.creation.box(extents=BOX_EXTENTS), 2 * MESH_CELL)
    assert len(list((tmp_path / "env_cache" / "sdf").glob("*.npz"))) == 1
    assert not list(tmp_path.rglob("*.tmp*"))  # the atomic writer leaves no temporary file behind


def test_truncated_grid_cache_file_is_recomputed(tmp_path: Path):
    """A truncated cache file is recomputed (and rewritten whole) instead of raising."""
    mesh = trimesh.creation.box(extents=BOX_EXTENTS)
    first = GridSDF.from_mesh(mesh, 2 * MESH_CELL, cache_dir=tmp_path, dtype=DTYPE)
    (path,) = tmp_path.glob("*.npz")
    whole = path.read_bytes()
    path.write_bytes(whole[: len(whole) // 3])
    again = GridSDF.from_mesh(mesh, 2 * MESH_CELL, cache_dir=tmp_path, dtype=DTYPE)
    torch.testing.assert_close(again.values, first.values, rtol=0, atol=0)
    assert np.load(path)["values"].shape == first.shape


def test_grid_sdf_still_importable_from_old_places():
    """GridSDF and the cache helpers moved to grid_sdf / cache but the old import paths still work."""
    from spnets_gym import physics
    from spnets_gym.physics import sdf
    from spnets_gym.physics.grid_sdf import default_cache_dir

    assert physics.GridSDF is sdf.GridSDF is GridSDF
    assert sdf.default_cache_dir is default_cache_dir and sdf.CACHE_ENV_VAR == CACHE_ENV_VAR
    with pytest.raises(AttributeError, match="no attribute"):
        sdf.NoSuchSDF  # noqa: B018


def test_from_mesh_rejects_open_mesh_and_bad_cell(tmp_path: Path):
    """from_mesh raises ValueError for a non-watertight mesh and for cell_size <= 0."""
    box = trimesh.creation.box(extents=BOX_EXTENTS)
    open_box = trimesh.Trimesh(vertices=box.vertices, faces=box.faces[1:], process=False)
    assert not open_box.is_watertight
    with pytest.raises(ValueError, match="watertight"):
        GridSDF.from_mesh(open_box, MESH_CELL, cache_dir=tmp_path)
    with pytest.raises(ValueError, match="cell_size"):
        GridSDF.from_mesh(box, 0.0, cache_dir=tmp_path)
    assert not list(tmp_path.glob("*.npz"))
