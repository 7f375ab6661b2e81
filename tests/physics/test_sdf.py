"""Tests for spnets_gym.physics.sdf: BoxSDF, safe_norm, RevolvedSDF, UnionSDF and BoxShellSDF (GridSDF: test_grid_sdf.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from spnets_gym.physics.sdf import BoxSDF, safe_norm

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
