"""Tests for spnets_gym.physics.convsdf: the ConvSDF layer and SDF collision resolution."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from spnets_gym.physics.convsdf import ConvSDF, SDFCollision, kernel_offsets, normalize_guarded
from spnets_gym.physics.sdf import SDF, BoxSDF, GridSDF

DTYPE = torch.float64
REL_TOL = 1e-10
GRID_CELL = 0.1
KINK_CLEARANCE = 1e-5  # [m] gradcheck points stay this far from kinks (10× the gradcheck step)


# ---------------------------------------------------------------------------------------
# Scene helpers and an independent reference implementation
# ---------------------------------------------------------------------------------------

def random_grid(dim: int, seed: int) -> GridSDF:
    """Smooth-ish random GridSDF on [-0.5, 0.5]^D (values need not be a true SDF here)."""
    gen = torch.Generator().manual_seed(seed)
    nodes = 11
    values = 0.2 * (torch.rand((nodes,) * dim, generator=gen, dtype=DTYPE) - 0.5)
    return GridSDF(values, (-0.5,) * dim, GRID_CELL)


def scene_objects(dim: int) -> list[SDF]:
    """A solid box and a random grid: M = 2 objects."""
    box = BoxSDF((0.3, 0.2, 0.25)[:dim])
    return [box, random_grid(dim, seed=10 + dim)]


def random_poses(batch: int, num_objects: int, dim: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    translation = 0.1 * torch.randn(batch, num_objects, dim, generator=gen, dtype=DTYPE)
    if dim == 3:  # deliberately unnormalised quaternions
        rotation = torch.randn(batch, num_objects, 4, generator=gen, dtype=DTYPE)
    else:
        rotation = 2.0 * torch.randn(batch, num_objects, 1, generator=gen, dtype=DTYPE)
    return translation, rotation


def random_locs(batch: int, count: int, dim: int, seed: int, scale: float = 0.6) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    return scale * (2 * torch.rand(batch, count, dim, generator=gen, dtype=DTYPE) - 1)


def reference_matrices(rotation: torch.Tensor) -> torch.Tensor:
    """Rotation matrices built independently of spnets_gym (scipy in 3-D, by hand in 2-D)."""
    if rotation.shape[-1] == 4:
        flat = rotation.detach().reshape(-1, 4).numpy()
        mats = Rotation.from_quat(flat, scalar_first=True).as_matrix()
        return torch.from_numpy(mats).reshape(*rotation.shape[:-1], 3, 3)
    angle = rotation.detach()[..., 0].numpy()
    c, s = np.cos(angle), np.sin(angle)
    mats = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)
    return torch.from_numpy(mats)


def reference_local(points: torch.Tensor, translation: torch.Tensor, matrix: torch.Tensor) -> torch.Tensor:
    """Object-frame coordinates R^T (x - t) of points (P, D) for one pose."""
    return torch.einsum("ji,pj->pi", matrix, points - translation)


def reference_convsdf(locs, translation, rotation, sdfs, kernel_size, dilation, weight) -> torch.Tensor:
    """Explicit loops over batches, kernel taps and objects; returns (B, N, 1)."""
    batch, count, dim = locs.shape
    matrices = reference_matrices(rotation)
    axes = [range(-(s // 2), s // 2 + 1) for s in kernel_size]
    taps = list(itertools.product(*axes))  # first axis slowest == C order
    out = torch.zeros(batch, count, dtype=DTYPE)
    for b in range(batch):
        for tap, w in zip(taps, weight):
            points = locs[b] + torch.tensor(tap, dtype=DTYPE) * dilation
            per_object = [sdf(reference_local(points, translation[b, m], matrices[b, m]))
                          for m, sdf in enumerate(sdfs)]
            out[b] += float(w) * torch.stack(per_object).min(dim=0).values
    return out[..., None]


class CountingSDF(SDF):
    """Wraps an SDF and records the shape of every batch of points it evaluates."""

    def __init__(self, inner: SDF) -> None:
        super().__init__(inner.dim)
        self.inner = inner
        self.calls: list[tuple[int, ...]] = []

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        self.calls.append(tuple(points.shape))
        return self.inner(points)


# ---------------------------------------------------------------------------------------
# ConvSDF
# ---------------------------------------------------------------------------------------

KERNELS_3D = [
    ((1, 1, 1), 0.0, None),
    ((3, 3, 3), 0.05, "random"),
    ((3, 1, 1), 0.02, (-1.0, 0.0, 1.0)),
    ((1, 3, 1), 0.03, (0.5, -2.0, 1.5)),
]
KERNELS_2D = [
    ((1, 1), 0.0, None),
    ((3, 3), 0.05, "random"),
    ((3, 1), 0.02, (-1.0, 0.0, 1.0)),
    ((1, 3), 0.04, (2.0, 1.0, -0.5)),
]


def make_weight(spec, kernel_size, seed: int) -> torch.Tensor:
    num_taps = int(np.prod(kernel_size))
    if spec is None:
        return torch.ones(num_taps, dtype=DTYPE)
    if spec == "random":
        return torch.randn(num_taps, generator=torch.Generator().manual_seed(seed), dtype=DTYPE)
    return torch.tensor(spec, dtype=DTYPE)


@pytest.mark.parametrize("dim, kernel_size, dilation, weight_spec",
                         [(3, *k) for k in KERNELS_3D] + [(2, *k) for k in KERNELS_2D])
def test_convsdf_matches_loop_reference(dim, kernel_size, dilation, weight_spec):
    """ConvSDF equals an explicit per-tap, per-object loop with scipy/hand-built rotations (rel. err ≤ 1e-10)."""
    sdfs = scene_objects(dim)
    weight = make_weight(weight_spec, kernel_size, seed=5)
    layer = ConvSDF(sdfs, kernel_size, dilation, None if weight_spec is None else weight, dim=dim)
    locs = random_locs(2, 25, dim, seed=6)
    translation, rotation = random_poses(2, len(sdfs), dim, seed=7)
    out = layer(locs, translation, rotation)
    expected = reference_convsdf(locs, translation, rotation, sdfs, kernel_size, dilation, weight)
    assert out.shape == (2, 25, 1) and out.dtype == DTYPE
    torch.testing.assert_close(out, expected, rtol=REL_TOL, atol=1e-14)


def test_convsdf_int_kernel_size_and_offsets_order():
    """An int kernel size means the same size on every axis; offsets are in C order, first axis slowest."""
    offsets = kernel_offsets((3, 1, 3))
    assert offsets.shape == (9, 3)
    assert offsets[:3].tolist() == [[-1, 0, -1], [-1, 0, 0], [-1, 0, 1]]
    layer = ConvSDF([BoxSDF((0.5, 0.5))], kernel_size=3, dilation=0.1, dim=2)
    assert layer.kernel_size == (3, 3) and layer.offsets.shape == (9, 2)


def test_convsdf_skips_zero_weight_taps_and_batches_per_object():
    """Taps with a fixed weight of 0 are not evaluated and each object is evaluated in one call."""
    counters = [CountingSDF(BoxSDF((0.3, 0.3, 0.3))), CountingSDF(BoxSDF((0.2, 0.4, 0.1)))]
    layer = ConvSDF(counters, (3, 1, 1), 0.01, torch.tensor([-1.0, 0.0, 1.0]))
    translation, rotation = random_poses(2, 2, 3, seed=8)
    layer(random_locs(2, 7, 3, seed=9, scale=0.3).float(), translation.float(), rotation.float())
    assert [c.calls for c in counters] == [[(2, 14, 3)], [(2, 14, 3)]]  # 7 particles × 2 non-zero taps
    learnable = ConvSDF(counters, (3, 1, 1), 0.01, torch.tensor([-1.0, 0.0, 1.0]), learnable=True)
    counters[0].calls.clear()
    learnable(random_locs(1, 7, 3, seed=9).float(), translation[:1].float(), rotation[:1].float())
    assert counters[0].calls == [(1, 21, 3)]  # a learnable zero weight must still be evaluated


def test_convsdf_learnable_weight_gradient():
    """A learnable weight is a Parameter whose gradient is the per-tap scene SDF summed over particles."""
    sdfs = scene_objects(3)
    layer = ConvSDF(sdfs, (3, 1, 1), 0.05, torch.tensor([1.0, 2.0, 3.0], dtype=DTYPE), learnable=True)
    assert isinstance(layer.weight, torch.nn.Parameter)
    locs = random_locs(2, 5, 3, seed=11)
    translation, rotation = random_poses(2, 2, 3, seed=12)
    layer(locs, translation, rotation).sum().backward()
    expected = torch.stack([
        reference_convsdf(locs, translation, rotation, sdfs, (3, 1, 1), 0.05, torch.eye(3, dtype=DTYPE)[k]).sum()
        for k in range(3)
    ])
    torch.testing.assert_close(layer.weight.grad, expected, rtol=REL_TOL, atol=1e-14)


def _clearance_ok(layer: ConvSDF, locs, translation, rotation) -> bool:
    """True if every sample point is clear of grid-cell faces, box kinks and object ties."""
    matrices = reference_matrices(rotation)
    offsets = layer.offsets.to(DTYPE) * layer.dilation
    batch, count, dim = locs.shape
    samples = (locs[:, :, None, :] + offsets).reshape(batch, -1, dim)
    values = []
    for m, sdf in enumerate(layer.sdfs):
        local = torch.stack([reference_local(samples[b], translation[b, m], matrices[b, m]) for b in range(batch)])
        if isinstance(sdf, GridSDF):
            index = (local - sdf.origin) / sdf.cell_size
            inside = (index > 0) & (index < torch.tensor(sdf.shape, dtype=DTYPE) - 1)
            face_gap = (index - index.round()).abs() * sdf.cell_size
            if bool((inside & (face_gap < KINK_CLEARANCE)).any()):
                return False
        if isinstance(sdf, BoxSDF):
            q = (local.abs() - sdf.half_extents.to(DTYPE)).sort(dim=-1, descending=True).values
            interior = q[..., 0] < 0
            if bool((interior & (q[..., 0] - q[..., 1] < KINK_CLEARANCE)).any()):
                return False
            if bool((local.abs() < KINK_CLEARANCE).any()):
                return False
        values.append(sdf(local))
    top2 = torch.stack(values).sort(dim=0).values
    return bool(((top2[1] - top2[0]) > KINK_CLEARANCE).all())


@pytest.mark.parametrize("dim", [3, 2], ids=["quaternion", "angle"])
def test_convsdf_gradcheck(dim):
    """gradcheck (float64) of ConvSDF w.r.t. locs, translation and rotation (quaternions / angles)."""
    layer = ConvSDF(scene_objects(dim), 3, 0.03, torch.linspace(-1.0, 1.0, 3**dim, dtype=DTYPE), dim=dim)
    locs = random_locs(2, 3, dim, seed=20 + dim, scale=0.4)
    translation, rotation = random_poses(2, 2, dim, seed=30 + dim)
    assert _clearance_ok(layer, locs, translation, rotation), "test points too close to a kink"
    inputs = tuple(t.clone().requires_grad_() for t in (locs, translation, rotation))
    assert torch.autograd.gradcheck(layer, inputs)


def test_convsdf_float32_follows_input():
    """A float32 input gives a float32 output from a default-dtype layer."""
    layer = ConvSDF([BoxSDF((0.3, 0.3, 0.3))], 3, 0.01)
    translation, rotation = random_poses(1, 1, 3, seed=1)
    out = layer(torch.zeros(1, 4, 3), translation.float(), rotation.float())
    assert out.dtype == torch.float32 and out.shape == (1, 4, 1)


def test_convsdf_rejects_bad_configuration():
    """Even kernel sizes, wrongly sized weights and mismatched SDF dimensions raise ValueError."""
    box = BoxSDF((0.3, 0.3, 0.3))
    with pytest.raises(ValueError, match="odd"):
        ConvSDF([box], 2)
    with pytest.raises(ValueError, match=r"weight must have shape \(3,\)"):
        ConvSDF([box], (3, 1, 1), 0.1, [1.0, 2.0])
    with pytest.raises(ValueError, match="kernel_size must have 3 entries"):
        ConvSDF([box], (3, 1))
    with pytest.raises(ValueError, match="2-D"):
        ConvSDF([BoxSDF((0.3, 0.3))], 1, dim=3)


@pytest.mark.parametrize("bad, pattern", [
    ("locs", r"locs must have shape \(B, N, 3\); got \(2, 5, 2\)"),
    ("translation", r"translation must have shape .*\(2, 2, 3\).*got \(2, 1, 3\)"),
    ("rotation", r"rotation must have shape .*\(2, 2, 4\).*got \(2, 2, 1\)"),
])
def test_convsdf_shape_errors_name_argument(bad, pattern):
    """Wrong input shapes raise a ValueError naming the argument, expected and actual shapes."""
    layer = ConvSDF(scene_objects(3))
    translation, rotation = random_poses(2, 2, 3, seed=0)
    args = {"locs": random_locs(2, 5, 3, seed=0), "translation": translation, "rotation": rotation}
    args[bad] = {"locs": torch.zeros(2, 5, 2, dtype=DTYPE), "translation": torch.zeros(2, 1, 3, dtype=DTYPE),
                 "rotation": torch.zeros(2, 2, 1, dtype=DTYPE)}[bad]
    with pytest.raises(ValueError, match=pattern):
        layer(**args)
    with pytest.raises(ValueError, match=pattern):
        SDFCollision(scene_objects(3))(**args)


# ---------------------------------------------------------------------------------------
# SDFCollision
# ---------------------------------------------------------------------------------------

CONTAINER_HALF = (0.5, 0.4, 0.3)
MARGIN = 0.01
PUSH_TOL = 1e-9  # [m]


def container_pose(dim: int):
    """An inside-out box, translated and rotated, as a (translation, rotation) pose for B = 1, M = 1."""
    translation = torch.tensor([[[0.2, -0.1, 0.05][:dim]]], dtype=DTYPE)
    if dim == 3:
        quaternion = Rotation.from_rotvec([0.2, -0.4, 0.3]).as_quat(scalar_first=True)
        rotation = torch.from_numpy(quaternion).reshape(1, 1, 4)
    else:
        rotation = torch.tensor([[[0.6]]], dtype=DTYPE)
    return translation, rotation


def to_world(local: torch.Tensor, translation, rotation) -> torch.Tensor:
    matrix = reference_matrices(rotation)[0, 0]
    return local @ matrix.T + translation[0]


@pytest.mark.parametrize("dim", [3, 2])
def test_collision_pushes_wall_penetration_back_to_margin(dim):
    """Particles inside the wall of an inside-out box end with SDF ≥ margin − tiny (and no farther)."""
    container = BoxSDF(CONTAINER_HALF[:dim], inside_out=True)
    collision = SDFCollision([container], dim=dim, margin=MARGIN)
    # One particle beyond each kind of wall (±x, −y, ±z or +y), one just inside the margin.
    third = [0.2, 0.1, -0.32] if dim == 3 else [0.2, 0.395]
    local = torch.tensor([[0.55, 0.1, 0.05][:dim], [-0.1, -0.43, 0.0][:dim], third, [0.495, 0.0, 0.0][:dim]],
                         dtype=DTYPE)
    translation, rotation = container_pose(dim)
    locs = to_world(local, translation, rotation)[None]
    before = collision.penetration(locs, translation, rotation)
    out = collision(locs, translation, rotation)
    after_local = reference_local(out[0], translation[0, 0], reference_matrices(rotation)[0, 0])
    distance = container(after_local)
    assert (before > 0).all()
    assert (distance >= MARGIN - PUSH_TOL).all()
    torch.testing.assert_close(distance, torch.full_like(distance, MARGIN), rtol=0, atol=1e-9)
    assert collision.penetration(out, translation, rotation).max().item() < PUSH_TOL


@pytest.mark.parametrize("dim", [3, 2])
def test_collision_leaves_free_particles_alone(dim):
    """Particles in free space farther than the margin from every surface are not moved at all."""
    container = BoxSDF(CONTAINER_HALF[:dim], inside_out=True)
    collision = SDFCollision([container, BoxSDF((0.05,) * dim)], dim=dim, margin=MARGIN)
    local = torch.tensor([[0.3, 0.1, 0.05], [-0.2, 0.2, -0.1], [0.0, 0.3, 0.2]], dtype=DTYPE)[:, :dim]
    translation, rotation = container_pose(dim)
    translation, rotation = translation.repeat(1, 2, 1), rotation.repeat(1, 2, 1)
    locs = to_world(local, translation[:, :1], rotation[:, :1])[None]
    assert torch.equal(collision(locs, translation, rotation), locs)
    assert torch.equal(collision.penetration(locs, translation, rotation), torch.zeros(1, 3, 1, dtype=DTYPE))


@pytest.mark.parametrize("dim", [3, 2])
def test_collision_equals_four_convsdf_layers(dim):
    """SDFCollision equals R = ReLU(margin − ConvSDF_R), n = normalize(ConvSDF_X, _Y[, _Z]), P + R·n."""
    step, margin = 2e-3, 0.02
    sdfs = scene_objects(dim) + [BoxSDF((0.5,) * dim, inside_out=True)]
    collision = SDFCollision(sdfs, dim=dim, normal_step=step, margin=margin)
    conv_r = ConvSDF(sdfs, 1, dim=dim)
    diff_weight = torch.tensor([-1.0, 0.0, 1.0], dtype=DTYPE) / (2 * step)
    conv_axes = [ConvSDF(sdfs, tuple(3 if a == axis else 1 for a in range(dim)), step, diff_weight, dim=dim)
                 for axis in range(dim)]
    locs = random_locs(2, 40, dim, seed=40)
    translation, rotation = random_poses(2, len(sdfs), dim, seed=41)
    penetration = torch.relu(margin - conv_r(locs, translation, rotation))
    gradient = torch.cat([conv(locs, translation, rotation) for conv in conv_axes], dim=-1)
    expected = locs + penetration * gradient / gradient.norm(dim=-1, keepdim=True)
    out = collision(locs, translation, rotation)
    assert (penetration > 0).sum() >= 10  # the comparison covers moved particles
    torch.testing.assert_close(out, expected, rtol=REL_TOL, atol=1e-14)
    torch.testing.assert_close(collision.penetration(locs, translation, rotation), penetration,
                               rtol=REL_TOL, atol=1e-14)


def test_collision_evaluates_normals_only_near_surfaces():
    """SDFCollision evaluates each object once on all particles, then the 2D normal probes only near surfaces."""
    counter = CountingSDF(BoxSDF(CONTAINER_HALF, inside_out=True))
    collision = SDFCollision([counter], margin=MARGIN)
    translation, rotation = container_pose(3)
    locs = random_locs(1, 6, 3, seed=2, scale=0.4)
    near = int((collision.penetration(locs, translation, rotation) > 0).sum())
    counter.calls.clear()
    collision(locs, translation, rotation)
    assert 0 < near < 6
    assert counter.calls == [(1, 6, 3), (1, near * 6, 3)]


@pytest.mark.parametrize("sdf", [BoxSDF((0.1, 0.2, 0.3)), GridSDF(torch.full((3, 3, 3), -0.1), (-0.1,) * 3, 0.1)],
                         ids=["box-centre", "flat-grid"])
def test_collision_zero_sdf_gradient_is_finite(sdf):
    """With a zero SDF difference (box centre, constant grid) output and gradients are finite and P is kept."""
    collision = SDFCollision([sdf.to(DTYPE)], margin=MARGIN)
    locs = torch.zeros(1, 1, 3, dtype=DTYPE, requires_grad=True)
    translation = torch.zeros(1, 1, 3, dtype=DTYPE, requires_grad=True)
    rotation = torch.tensor([[[1.0, 0.0, 0.0, 0.0]]], dtype=DTYPE, requires_grad=True)
    out = collision(locs, translation, rotation)
    assert collision.penetration(locs, translation, rotation).item() > 0  # it is penetrating …
    assert torch.equal(out, locs.detach())  # … but has no direction to move in
    out.sum().backward()
    for tensor in (locs, translation, rotation):
        assert torch.isfinite(tensor.grad).all()


def test_normalize_guarded():
    """normalize_guarded returns unit vectors, and 0 with a finite gradient for a zero vector."""
    v = torch.tensor([[3.0, 4.0], [0.0, 0.0]], dtype=DTYPE, requires_grad=True)
    n = normalize_guarded(v)
    n.sum().backward()
    torch.testing.assert_close(n.detach(), torch.tensor([[0.6, 0.8], [0.0, 0.0]], dtype=DTYPE))
    assert torch.isfinite(v.grad).all()


def test_collision_rejects_bad_arguments():
    """SDFCollision rejects a non-positive normal step and an empty SDF list."""
    with pytest.raises(ValueError, match="normal_step"):
        SDFCollision([BoxSDF((0.1, 0.1, 0.1))], normal_step=0.0)
    with pytest.raises(ValueError, match="at least one"):
        SDFCollision([])


def test_normals_point_out_of_the_walls():
    """SDFCollision.normals is the unit outward normal: +y on a container's floor, −x at its +x wall."""
    collision = SDFCollision([BoxSDF(CONTAINER_HALF, inside_out=True)])
    translation, rotation = torch.zeros(1, 1, 3, dtype=DTYPE), torch.tensor([[[1.0, 0, 0, 0]]], dtype=DTYPE)
    floor = -CONTAINER_HALF[1] + 0.01
    wall = CONTAINER_HALF[0] - 0.01
    locs = torch.tensor([[[0.0, floor, 0.0], [wall, 0.0, 0.0]]], dtype=DTYPE)
    normals = collision.normals(locs, translation, rotation)
    expected = torch.tensor([[[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]]], dtype=DTYPE)
    torch.testing.assert_close(normals, expected, atol=1e-9, rtol=0)
