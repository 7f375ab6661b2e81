"""Tests for spnets_gym.geometry: watertight scene meshes, their volumes, SDF signs and argument checks."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import trimesh

from spnets_gym import geometry
from spnets_gym.physics.sdf import GridSDF

# (name, constructor, keyword arguments)
SHAPES = [
    ("cup", geometry.cup, {}),
    ("cup_coarse", geometry.cup, {"segments": 8}),
    ("bowl", geometry.bowl, {}),
    ("bowl_deep", geometry.bowl, {"inner_radius": 0.04, "depth": 0.06}),
    ("plate", geometry.plate, {}),
    ("plate_rim", geometry.plate, {"rim_height": 0.01}),
    ("open_box", geometry.open_box, {}),
    ("ladle", geometry.ladle, {}),
    ("ladle_flat", geometry.ladle, {"handle_angle": 0.0, "segments": 16}),
]


def _polygon_area(radius: float, segments: int) -> float:
    """Area [m²] of the regular ``segments``-gon inscribed in a circle of ``radius``."""
    return 0.5 * segments * radius**2 * math.sin(2.0 * math.pi / segments)


def _cap_volume(radius: float, height: float) -> float:
    """Volume [m³] of a spherical cap of ``height`` cut from a ball of ``radius``."""
    return math.pi * height**2 * (3.0 * radius - height) / 3.0


@pytest.mark.parametrize(("name", "make", "kwargs"), SHAPES, ids=[s[0] for s in SHAPES])
def test_mesh_is_closed_outward_volume(name, make, kwargs):
    """Every shape is one watertight, consistently outward-wound body of positive volume without degenerate faces."""
    mesh = make(**kwargs)
    assert mesh.is_watertight
    assert mesh.is_winding_consistent
    assert mesh.is_volume
    assert mesh.volume > 0
    assert mesh.euler_number == 2  # a single closed genus-0 surface (one body, no handles)
    assert len(mesh.split(only_watertight=False)) == 1
    assert mesh.area_faces.min() > 1e-9
    assert np.unique(np.sort(mesh.faces, axis=1), axis=0).shape[0] == len(mesh.faces)
    assert np.unique(mesh.vertices.round(12), axis=0).shape[0] == len(mesh.vertices)
    assert mesh.bounds[0, 1] == pytest.approx(0.0, abs=1e-12)  # stands on y = 0


def test_cup_volume_matches_closed_form():
    """The cup's volume equals the revolved polygon's exact prism volume and the annulus+floor formula within 1%."""
    ri, h, w, b, n = 0.04, 0.1, 0.008, 0.008, 48
    mesh = geometry.cup(inner_radius=ri, height=h, wall=w, bottom=b, segments=n)
    exact_polygon = _polygon_area(ri + w, n) * h - _polygon_area(ri, n) * (h - b)
    assert mesh.volume == pytest.approx(exact_polygon, rel=1e-9)
    smooth = math.pi * ((ri + w) ** 2 - ri**2) * h + math.pi * ri**2 * b
    assert mesh.volume == pytest.approx(smooth, rel=0.01)
    np.testing.assert_allclose(mesh.bounds, [[-(ri + w), 0.0, -(ri + w)], [ri + w, h, ri + w]], atol=1e-12)


def test_plate_and_box_volumes_are_exact():
    """Plate (with and without rim) and open box volumes equal their exact polygonal closed forms."""
    r, t, rim, n = 0.12, 0.01, 0.015, 64
    assert geometry.plate(radius=r, thickness=t, segments=n).volume == pytest.approx(
        _polygon_area(r, n) * t, rel=1e-9)
    with_rim = _polygon_area(r, n) * t + (_polygon_area(r, n) - _polygon_area(r - t, n)) * rim
    assert geometry.plate(radius=r, thickness=t, rim_height=rim, segments=n).volume == pytest.approx(
        with_rim, rel=1e-9)
    sx, sy, sz, w = 0.3, 0.15, 0.2, 0.01
    box = geometry.open_box(inner_size=(sx, sy, sz), wall=w)
    assert box.volume == pytest.approx((sx + 2 * w) * (sy + w) * (sz + 2 * w) - sx * sy * sz, rel=1e-12)
    np.testing.assert_allclose(box.bounds, [[-sx / 2 - w, 0, -sz / 2 - w], [sx / 2 + w, sy + w, sz / 2 + w]],
                               atol=1e-12)


@pytest.mark.parametrize(("radius", "depth"), [(0.07, 0.05), (0.04, 0.06)])
def test_bowl_volume_matches_spherical_shell(radius, depth):
    """The bowl's volume is the outer spherical cap minus the inner cap (within 1%), its rim at the stated height."""
    w = 0.008
    mesh = geometry.bowl(inner_radius=radius, depth=depth, wall=w)
    rho = (radius**2 + depth**2) / (2 * depth)
    expected = _cap_volume(rho + w, depth + w) - _cap_volume(rho, depth)
    assert mesh.volume == pytest.approx(expected, rel=0.01)
    assert mesh.bounds[1, 1] == pytest.approx(w + depth, abs=1e-12)


def test_ladle_volume_is_bowl_plus_handle():
    """The ladle's volume is the hemispherical shell plus its collar plus the square handle tube (within 1%)."""
    a, w, length, hr = 0.035, 0.006, 0.25, 0.008
    mesh = geometry.ladle(bowl_radius=a, wall=w, handle_length=length, handle_radius=hr)
    shell = 2.0 / 3.0 * math.pi * ((a + w) ** 3 - a**3)
    collar = math.pi * ((a + w) ** 2 - a**2) * 2 * hr
    assert mesh.volume == pytest.approx(shell + collar + (2 * hr) ** 2 * length, rel=0.01)
    assert mesh.bounds[1, 0] > a + w + 0.5 * length  # the handle really sticks out along +x


@pytest.mark.parametrize("angle_deg", [0.0, 45.0, 80.0])
def test_ladle_handle_end_points_along_handle_angle(angle_deg):
    """The handle's end face is a 2*handle_radius square facing (cos a, sin a, 0) for the requested tilt a."""
    hr = 0.008
    mesh = geometry.ladle(handle_radius=hr, handle_angle=math.radians(angle_deg))
    end = mesh.vertices[-4:]
    normal = np.cross(end[1] - end[0], end[2] - end[0])
    normal /= np.linalg.norm(normal)
    a = math.radians(angle_deg)
    np.testing.assert_allclose(normal, [math.cos(a), math.sin(a), 0.0], atol=1e-9)
    sides = np.linalg.norm(end - np.roll(end, 1, axis=0), axis=1)
    np.testing.assert_allclose(sides, 2 * hr, rtol=1e-9)
    # The end face's outward normal (from the winding) matches: the far cap faces point along it.
    cap = mesh.face_normals[-2:]
    np.testing.assert_allclose(cap, np.tile(normal, (2, 1)), atol=1e-9)


def test_ladle_inside_is_union_of_bowl_and_handle():
    """Mesh containment equals (bowl shell with collar) OR (handle tube pieces) at points clear of the bowl surfaces."""
    a, w, length, hr, n = 0.035, 0.006, 0.06, 0.008, 24
    mesh = geometry.ladle(bowl_radius=a, wall=w, handle_length=length, handle_radius=hr, segments=n)
    c, outer = a + w, a + w
    root_x = outer * math.cos(math.asin(hr / outer))
    root = np.array([[root_x, c, -hr], [root_x, c + 2 * hr, -hr], [root_x, c + 2 * hr, hr], [root_x, c, hr]])
    handle_vertices = np.flatnonzero(mesh.vertices[:, 0] > root_x + 1e-9)
    assert handle_vertices.size % 4 == 0 and handle_vertices.size >= 8
    assert (handle_vertices == np.arange(len(mesh.vertices) - handle_vertices.size, len(mesh.vertices))).all()
    sections = [root] + list(mesh.vertices[handle_vertices].reshape(-1, 4, 3))
    # Each tube piece between consecutive square sections is convex (its sides are planar).
    pieces = [trimesh.convex.convex_hull(np.concatenate([s0, s1])) for s0, s1 in zip(sections[:-1], sections[1:])]

    axes = [np.linspace(lo, hi, 20) for lo, hi in zip(mesh.bounds[0] - 0.004, mesh.bounds[1] + 0.004)]
    points = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    radius = np.linalg.norm(points - [0.0, c, 0.0], axis=1)
    axial = np.hypot(points[:, 0], points[:, 2])
    y = points[:, 1]
    margin = 1.5e-3  # well above the polygonal sag of the spheres and circles (< 0.7 mm at 24 segments)
    below = y < c
    shell_r = np.where(below, radius, axial)  # sphere below the equator, cylinder (collar) above
    clear = (np.abs(shell_r - a) > margin) & (np.abs(shell_r - outer) > margin) & (np.abs(y - c - 2 * hr) > margin)
    points, shell_r, y = points[clear], shell_r[clear], y[clear]
    in_bowl = (shell_r > a) & (shell_r < outer) & (y < c + 2 * hr)
    in_handle = np.zeros(len(points), dtype=bool)
    for piece in pieces:
        in_handle |= piece.contains(points)
    expected = in_bowl | in_handle
    assert in_bowl.sum() > 30 and in_handle.sum() > 5  # the sample does probe both parts
    np.testing.assert_array_equal(mesh.contains(points), expected)


# (name, mesh, cell size [m], material points, cavity / free points)
def _sdf_cases():
    cup_ri, cup_w, cup_h, cup_b = 0.04, 0.008, 0.1, 0.008
    bowl_r, bowl_d, bowl_w = 0.07, 0.05, 0.008
    rho = (bowl_r**2 + bowl_d**2) / (2 * bowl_d)
    mid = rho + bowl_w / 2
    lad_a, lad_w, lad_len, lad_hr = 0.035, 0.006, 0.08, 0.008
    lad_c = lad_a + lad_w
    lad_mid = lad_a + lad_w / 2
    tilt = math.radians(45.0)
    up = np.array([math.cos(tilt), math.sin(tilt), 0.0])
    root_x = lad_c * math.cos(math.asin(lad_hr / lad_c))
    bend_end = np.array([root_x, lad_c + lad_hr, 0.0]) + 2 * lad_hr * np.array([math.sin(tilt), 1 - math.cos(tilt), 0])
    handle_mid = bend_end + 0.5 * (lad_len - 2 * lad_hr * tilt) * up
    box_size, box_w = (0.3, 0.15, 0.2), 0.01
    return [
        ("cup", geometry.cup(segments=24), 0.004,
         [(cup_ri + cup_w / 2, cup_h / 2, 0.0), (0.0, cup_b / 2, 0.0), (0.0, cup_b / 2, 0.02)],
         [(0.0, (cup_b + cup_h) / 2, 0.0), (cup_ri + cup_w + 0.01, cup_h / 2, 0.0), (0.0, cup_h + 0.01, 0.0)]),
        ("bowl", geometry.bowl(segments=24), 0.005,
         [(mid * math.sin(0.5), bowl_w + rho - mid * math.cos(0.5), 0.0), (0.0, bowl_w / 2, 0.0)],
         [(0.0, bowl_w + bowl_d / 2, 0.0), (0.0, -0.01, 0.0), (0.0, bowl_w + bowl_d + 0.01, 0.0)]),
        ("plate_rim", geometry.plate(rim_height=0.01), 0.008,
         [(0.0, 0.005, 0.0), (0.115, 0.015, 0.0)],
         [(0.0, 0.018, 0.0), (0.0, -0.01, 0.0), (0.13, 0.005, 0.0)]),
        ("open_box", geometry.open_box(inner_size=box_size, wall=box_w), 0.008,
         [(box_size[0] / 2 + box_w / 2, 0.08, 0.0), (0.0, box_w / 2, 0.0), (0.05, 0.1, -box_size[2] / 2 - box_w / 2)],
         [(0.0, box_w + box_size[1] / 2, 0.0), (0.0, -0.01, 0.0), (0.0, 0.08, box_size[2] / 2 + box_w + 0.01)]),
        ("ladle", geometry.ladle(handle_length=lad_len, segments=24), 0.004,
         [(-lad_mid * math.sin(0.8), lad_c - lad_mid * math.cos(0.8), 0.0), (0.0, lad_w / 2, 0.0), tuple(handle_mid)],
         [(0.0, lad_w + lad_a / 2, 0.0), (0.0, lad_c + lad_hr, 0.0), (0.0, lad_c + 2 * lad_hr + 0.01, 0.0),
          (-(lad_c + 0.01), lad_c / 2, 0.0), tuple(handle_mid + [0.0, 0.0, 2 * lad_hr])]),
    ]


SDF_CASES = _sdf_cases()


@pytest.mark.parametrize(("name", "mesh", "cell", "material", "free"), SDF_CASES, ids=[c[0] for c in SDF_CASES])
def test_grid_sdf_sign(tmp_path, name, mesh, cell, material, free):
    """GridSDF.from_mesh is negative in the wall material and positive in the cavity and outside; trimesh agrees."""
    sdf = GridSDF.from_mesh(mesh, cell, cache_dir=tmp_path, dtype=torch.float64)
    assert math.prod(sdf.shape) <= 64_000  # keeps the test fast
    material_values = sdf(torch.tensor(material, dtype=torch.float64))
    free_values = sdf(torch.tensor(free, dtype=torch.float64))
    assert (material_values < 0).all(), material_values
    assert (free_values > 0).all(), free_values
    # trimesh's own convention is positive inside the solid.
    assert (trimesh.proximity.signed_distance(mesh, np.asarray(material)) > 0).all()
    assert (trimesh.proximity.signed_distance(mesh, np.asarray(free)) < 0).all()


def test_cup_sdf_values_near_wall(tmp_path):
    """The cup's grid SDF at the wall centre is about minus half the wall, and in the cavity about the clearance."""
    ri, w = 0.04, 0.012
    cell = 0.004
    mesh = geometry.cup(inner_radius=ri, wall=w, bottom=w, segments=24)
    sdf = GridSDF.from_mesh(mesh, cell, cache_dir=tmp_path, dtype=torch.float64)
    values = sdf(torch.tensor([[ri + w / 2, 0.05, 0.0], [ri - 0.01, 0.05, 0.0]], dtype=torch.float64))
    # Linear interpolation of the |distance| tent across the wall loses up to half a cell at its peak.
    assert -w / 2 - 1e-4 <= values[0].item() <= -w / 2 + cell / 2 + 1e-4
    assert values[1].item() == pytest.approx(0.01, abs=cell / 2)


INVALID = [
    (geometry.cup, {"inner_radius": 0.0}, "inner_radius"),
    (geometry.cup, {"height": -0.1}, "height"),
    (geometry.cup, {"wall": 0.0}, "wall"),
    (geometry.cup, {"bottom": float("nan")}, "bottom"),
    (geometry.cup, {"wall": 0.05}, "wall"),  # thicker than inner_radius = 0.04
    (geometry.cup, {"bottom": 0.2}, "bottom"),  # thicker than the cup is tall
    (geometry.cup, {"segments": 3}, "segments"),
    (geometry.cup, {"segments": 48.0}, "segments"),
    (geometry.bowl, {"inner_radius": -0.07}, "inner_radius"),
    (geometry.bowl, {"depth": 0.0}, "depth"),
    (geometry.bowl, {"wall": 0.08}, "wall"),
    (geometry.bowl, {"wall": float("inf")}, "wall"),
    (geometry.plate, {"radius": 0.0}, "radius"),
    (geometry.plate, {"thickness": -0.01}, "thickness"),
    (geometry.plate, {"thickness": 0.2}, "thickness"),  # thicker than radius = 0.12
    (geometry.plate, {"rim_height": -0.01}, "rim_height"),
    (geometry.open_box, {"inner_size": (0.3, 0.0, 0.2)}, r"inner_size\[1\]"),
    (geometry.open_box, {"inner_size": (0.3, 0.2)}, "inner_size"),
    (geometry.open_box, {"wall": -0.01}, "wall"),
    (geometry.ladle, {"bowl_radius": 0.0}, "bowl_radius"),
    (geometry.ladle, {"wall": 0.04}, "wall"),  # thicker than bowl_radius = 0.035
    (geometry.ladle, {"handle_length": 0.0}, "handle_length"),
    (geometry.ladle, {"handle_radius": 0.0}, "handle_radius"),
    (geometry.ladle, {"handle_radius": 0.03}, "handle_radius"),  # band taller than the bowl
    (geometry.ladle, {"handle_angle": math.radians(85.0)}, "handle_angle"),
    (geometry.ladle, {"handle_angle": -0.1}, "handle_angle"),
]


@pytest.mark.parametrize(("make", "kwargs", "argument"), INVALID,
                         ids=[f"{m.__name__}-{next(iter(k))}-{i}" for i, (m, k, _) in enumerate(INVALID)])
def test_invalid_arguments_raise(make, kwargs, argument):
    """Non-positive, non-finite or inconsistent sizes raise ValueError naming the offending argument."""
    with pytest.raises(ValueError, match=argument):
        make(**kwargs)
