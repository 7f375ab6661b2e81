"""Tests for spnets_gym.physics.sdf: BoxSDF, GridSDF and mesh SDF grids with caching."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

from spnets_gym.physics.sdf import CACHE_ENV_VAR, BoxSDF, GridSDF, safe_norm

DTYPE = torch.float64
SQRT2, SQRT3 = math.sqrt(2.0), math.sqrt(3.0)

# ---------------------------------------------------------------------------------------
# BoxSDF
# ---------------------------------------------------------------------------------------

BOX3_HALF = (1.0, 2.0, 3.0)
BOX3_CASES = [  # (point, exact SDF of the solid box with half extents BOX3_HALF)
    ((0.0, 0.0, 0.0), -1.0),  # centre: nearest faces are x = ±1
    ((0.5, 0.0, 0.0), -0.5),
    ((0.0, 1.5, 0.0), -0.5),
    ((0.0, 0.0, -2.9), -0.1),
    ((1.0, 0.0, 0.0), 0.0),  # on a face
    ((0.3, -2.0, 1.0), 0.0),  # on a face
    ((1.0, 2.0, 3.0), 0.0),  # on a corner
    ((2.0, 0.0, 0.0), 1.0),  # outside a face
    ((0.0, 0.0, 4.5), 1.5),
    ((2.0, 3.0, 0.0), SQRT2),  # outside an edge
    ((-2.0, -3.0, 4.0), SQRT3),  # outside a corner
]
BOX2_HALF = (1.0, 2.0)
BOX2_CASES = [
    ((0.0, 0.0), -1.0),
    ((0.0, 1.8), -0.2),
    ((1.0, 0.5), 0.0),
    ((1.0, 2.0), 0.0),
    ((0.0, -3.0), 1.0),
    ((2.0, 3.0), SQRT2),
    ((-4.0, 6.0), 5.0),
]


@pytest.mark.parametrize("inside_out", [False, True])
@pytest.mark.parametrize("half, cases", [(BOX3_HALF, BOX3_CASES), (BOX2_HALF, BOX2_CASES)], ids=["3d", "2d"])
def test_box_sdf_matches_closed_form(half, cases, inside_out):
    """BoxSDF equals the hand-computed distance at inside, face, edge, corner and outside points."""
    sdf = BoxSDF(half, inside_out=inside_out)
    points = torch.tensor([p for p, _ in cases], dtype=DTYPE)
    expected = torch.tensor([d for _, d in cases], dtype=DTYPE)
    if inside_out:
        expected = -expected
    assert sdf.dim == len(half)
    torch.testing.assert_close(sdf(points), expected, rtol=0, atol=1e-12)


def test_box_sdf_batch_shape_and_dtype_follow_input():
    """BoxSDF keeps the leading batch shape and follows the input's dtype."""
    sdf = BoxSDF((0.5, 0.5, 0.5))
    out32 = sdf(torch.zeros(2, 5, 3, dtype=torch.float32))
    out64 = sdf.to(torch.float64)(torch.zeros(4, 3, dtype=torch.float64))
    assert out32.shape == (2, 5) and out32.dtype == torch.float32
    assert out64.shape == (4,) and out64.dtype == torch.float64


@pytest.mark.parametrize("point", [
    (0.0, 0.0, 0.0),  # centre: three-way tie in the max
    (1.0, 2.0, 0.0),  # on an edge
    (1.0, 2.0, 3.0),  # on a corner
    (1.0, 0.0, 0.0),  # on a face
    (0.0, 2.0, 5.0),  # outside, exactly in line with an edge plane
])
def test_box_sdf_gradient_finite_at_kinks(point):
    """BoxSDF has finite gradients at the centre, on faces, edges and corners."""
    x = torch.tensor(point, dtype=DTYPE, requires_grad=True)
    BoxSDF(BOX3_HALF)(x).backward()
    assert torch.isfinite(x.grad).all()


def test_box_sdf_gradient_is_unit_outside():
    """Outside the box the SDF gradient is the unit vector from the nearest surface point."""
    x = torch.tensor([2.0, 3.0, 3.5], dtype=DTYPE, requires_grad=True)
    BoxSDF(BOX3_HALF)(x).backward()
    torch.testing.assert_close(x.grad, torch.tensor([1.0, 1.0, 0.5], dtype=DTYPE) / 1.5)


def test_box_sdf_rejects_bad_half_extents():
    """BoxSDF refuses non-positive or wrongly sized half extents."""
    with pytest.raises(ValueError, match="> 0"):
        BoxSDF((1.0, 0.0, 1.0))
    with pytest.raises(ValueError, match="2 or 3"):
        BoxSDF((1.0,))


def test_safe_norm_zero_value_and_gradient():
    """safe_norm is exactly 0 with a zero (finite) gradient at the origin."""
    x = torch.zeros(3, dtype=DTYPE, requires_grad=True)
    n = safe_norm(x)
    n.backward()
    assert n.item() == 0.0 and torch.equal(x.grad, torch.zeros(3, dtype=DTYPE))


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
    """Without cache_dir the grid is cached under $SPNETS_GYM_CACHE."""
    monkeypatch.setenv(CACHE_ENV_VAR, str(tmp_path / "env_cache"))
    GridSDF.from_mesh(trimesh.creation.box(extents=BOX_EXTENTS), 2 * MESH_CELL)
    assert len(list((tmp_path / "env_cache").glob("*.npz"))) == 1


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


# ---------------------------------------------------------------------------------------
# Solids of revolution and unions (exact SDFs for thin-walled containers)
# ---------------------------------------------------------------------------------------

def test_revolved_cup_matches_closed_form_and_trimesh():
    """RevolvedSDF of the cup profile: closed-form values, and trimesh's distance to a fine mesh."""
    import trimesh

    from spnets_gym import geometry
    from spnets_gym.physics.sdf import RevolvedSDF

    sdf = RevolvedSDF(geometry.cup_profile(inner_radius=0.04, height=0.1, wall=0.008, bottom=0.008))
    points = torch.tensor([[0.0, 0.05, 0.0], [0.044, 0.05, 0.0], [0.0, 0.05, 0.1], [0.0, 0.004, 0.0],
                           [0.0, -0.01, 0.0]], dtype=DTYPE)
    expected = torch.tensor([0.04, -0.004, 0.052, -0.004, 0.01], dtype=DTYPE)
    torch.testing.assert_close(sdf(points), expected, atol=1e-12, rtol=0)
    mesh = geometry.cup(segments=256)
    rng = np.random.default_rng(0)
    samples = rng.uniform([-0.07, -0.02, -0.07], [0.07, 0.13, 0.07], size=(400, 3))
    reference = -trimesh.proximity.signed_distance(mesh, samples)  # trimesh: positive inside
    got = sdf(torch.from_numpy(samples)).numpy()
    assert np.abs(got - reference).max() < 5e-5  # the 256-gon's deviation from the circle


def test_revolved_sdf_gradcheck_and_axis():
    """Gradients w.r.t. points are exact, and finite on the axis of revolution."""
    from spnets_gym import geometry
    from spnets_gym.physics.sdf import RevolvedSDF

    sdf = RevolvedSDF(geometry.bowl_profile())
    gen = torch.Generator().manual_seed(0)
    points = (torch.rand(12, 3, generator=gen, dtype=DTYPE) * torch.tensor([0.1, 0.08, 0.1], dtype=DTYPE)
              + torch.tensor([0.0, -0.01, 0.0], dtype=DTYPE)).requires_grad_(True)
    assert torch.autograd.gradcheck(sdf, (points,), eps=1e-7, atol=1e-6)
    axis = torch.tensor([[0.0, 0.03, 0.0]], dtype=DTYPE, requires_grad=True)
    sdf(axis).sum().backward()
    assert torch.isfinite(axis.grad).all()


def test_open_box_signs_and_exterior_distance():
    """The tank: negative in the walls, positive in the cavity, exact outside."""
    from spnets_gym import geometry

    sdf = geometry.open_box_sdf(inner_size=(0.3, 0.15, 0.2), wall=0.01)
    points = torch.tensor([[0.0, 0.005, 0.0], [0.155, 0.08, 0.0], [0.0, 0.08, 0.0], [0.0, -0.05, 0.0],
                           [0.3, 0.08, 0.0]], dtype=DTYPE)
    values = sdf(points)
    assert values[0] < 0 and values[1] < 0 and values[2] > 0
    torch.testing.assert_close(values[3:], torch.tensor([0.05, 0.14], dtype=DTYPE), atol=1e-12, rtol=0)
    with pytest.raises(ValueError, match="wall"):
        geometry.open_box_sdf(wall=0.0)


def test_revolved_sdf_ignores_repeated_vertices():
    """A closing copy of the first vertex (a zero-length edge) changes nothing; too few vertices raise."""
    from spnets_gym import geometry
    from spnets_gym.physics.sdf import RevolvedSDF

    profile = geometry.cup_profile()
    closed = np.concatenate([profile, profile[:1]])
    points = torch.tensor([[0.0, 0.05, 0.0], [0.044, 0.05, 0.0]], dtype=DTYPE)
    torch.testing.assert_close(RevolvedSDF(closed)(points), RevolvedSDF(profile)(points))
    with pytest.raises(ValueError, match="distinct"):
        RevolvedSDF([[0.0, 0.0], [0.1, 0.0], [0.1, 0.0]])


def test_open_box_shell_equals_the_mesh_distance():
    """The open BoxShellSDF equals trimesh's exact signed distance to the open_box mesh (inside and out)."""
    import trimesh

    from spnets_gym import geometry

    inner, wall = (0.2, 0.1, 0.12), 0.01
    sdf = geometry.open_box_sdf(inner_size=inner, wall=wall)
    mesh = geometry.open_box(inner_size=inner, wall=wall)
    rng = np.random.default_rng(0)
    points = rng.uniform([-0.13, -0.03, -0.09], [0.13, 0.15, 0.09], size=(3000, 3))
    # Concentrate half of them in and near the walls and corners, where unions of slabs go wrong.
    near = rng.uniform(-0.012, 0.012, size=(1500, 3)) + rng.choice([-1, 1], size=(1500, 3)) * np.array(
        [inner[0] / 2 + wall / 2, 0.0, inner[2] / 2 + wall / 2])
    near[:, 1] = rng.uniform(-0.005, 0.125, size=1500)
    points = np.concatenate([points, near])
    reference = -trimesh.proximity.signed_distance(mesh, points)  # trimesh: positive inside
    values = sdf(torch.tensor(points, dtype=DTYPE)).numpy()
    # trimesh's closest-point query is approximate at a few points (up to 1.6e-5 m here); a union of wall slabs
    # is off by up to the wall thickness in the corners.
    np.testing.assert_allclose(values, reference, atol=3e-5, rtol=0)


def test_closed_box_shell_pushes_corner_particles_back_inside():
    """Closed BoxShellSDF: exact outside, and in a corner's material the gradient points to the nearer (inner) face."""
    from spnets_gym.physics.sdf import BoxShellSDF

    shell = BoxShellSDF((0.2, 0.2, 0.2), 0.02, center=(0.1, 0.2, 0.3))
    outside = torch.tensor([[0.6, 0.2, 0.3], [0.1, 0.2, 0.3 - 0.5]], dtype=DTYPE)
    torch.testing.assert_close(shell(outside), torch.tensor([0.28, 0.28], dtype=DTYPE), atol=1e-12, rtol=0)
    corner = torch.tensor([[0.1 + 0.204, 0.2 - 0.203, 0.3]], dtype=DTYPE, requires_grad=True)
    value = shell(corner)
    # 4 mm into the +x wall and 3 mm into the floor: the nearest surface is the cavity's edge, 5 mm away.
    torch.testing.assert_close(value, torch.tensor([-0.005], dtype=DTYPE), atol=1e-12, rtol=0)
    (grad,) = torch.autograd.grad(value.sum(), corner)
    # The gradient points out of the material towards the cavity (a slab union points out of the box).
    torch.testing.assert_close(grad, torch.tensor([[-0.8, 0.6, 0.0]], dtype=DTYPE))
    assert shell(torch.tensor([[0.1, 0.2, 0.3]], dtype=DTYPE)) == pytest.approx(0.2)
    for bad in (dict(inner_half_extents=(0.1, 0.1), wall=0.01), dict(inner_half_extents=(0.1, 0.1, 0.1), wall=0.0)):
        with pytest.raises(ValueError):
            BoxShellSDF(**bad)
