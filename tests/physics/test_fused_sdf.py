"""The fused scene-SDF kernel equals the PyTorch reference (values, nearest object, exact gradients)."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from spnets_gym.geometry import cup_profile
from spnets_gym.physics import set_threads
from spnets_gym.physics.convsdf import SDFCollision, scene_sdf
from spnets_gym.physics.fused_sdf import FusedSceneSDF
from spnets_gym.physics.pbf import SPNet, SPNetConfig
from spnets_gym.physics.sdf import SDF, BowlRingSDF, BoxShellSDF, BoxSDF, CulledSDF, RevolvedSDF, UnionSDF
from spnets_gym.physics.transforms import interpolate_rotation, normalize_quaternion, rotation_matrix
from spnets_gym.scenes import load_scene_config, make_scene

DTYPE = torch.float64
BOWL = [(0.0, 0.0), (0.05, 0.0), (0.06, 0.01), (0.06, 0.05), (0.055, 0.05), (0.055, 0.006), (0.0, 0.006)]


def objects() -> list:
    """One object of every supported kind, close together so that each is the nearest somewhere."""
    return [RevolvedSDF(cup_profile(inner_radius=0.04, height=0.08, wall=0.004, bottom=0.006)),
            BowlRingSDF(BOWL, ring_radius=0.2, count=8),
            BoxSDF([0.3, 0.05, 0.3]),
            BoxSDF([0.5, 0.4, 0.5], inside_out=True),
            BoxShellSDF([0.06, 0.04, 0.05], 0.012, open_top=True, center=(-0.12, 0.03, 0.1)),
            BoxShellSDF([0.03, 0.02, 0.04], 0.008, center=(0.1, -0.02, -0.12))]


def poses(batch: int, count: int, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """Random poses near the origin; objects past the first four (the box shells) draw theirs after the others',
    so that the first four keep the poses they had before the shells were added."""
    def draw(objects: int) -> tuple[torch.Tensor, torch.Tensor]:
        translation = 0.05 * torch.randn(batch, objects, 3, generator=generator, dtype=DTYPE)
        rotation = normalize_quaternion(torch.tensor([1.0, 0, 0, 0], dtype=DTYPE)
                                        + 0.3 * torch.randn(batch, objects, 4, generator=generator, dtype=DTYPE))
        return translation, rotation

    first, rest = draw(min(count, 4)), draw(max(count - 4, 0))
    translation, rotation = torch.cat([first[0], rest[0]], dim=1), torch.cat([first[1], rest[1]], dim=1)
    if count > 2:
        translation[:, 2, 1] -= 0.1  # the slab under the others
    return translation, rotation


def points(batch: int, count: int, generator: torch.Generator) -> torch.Tensor:
    x = 0.15 * torch.randn(batch, count, 3, generator=generator, dtype=DTYPE)
    x[:, :4, 0::2] = 0.0  # some on an axis (r = 0 in a revolved frame before the pose moves them)
    return x


def test_values_index_and_gradients_equal_the_reference() -> None:
    gen = torch.Generator().manual_seed(0)
    sdfs = objects()
    x = points(3, 400, gen).requires_grad_()
    translation, rotation = (t.requires_grad_() for t in poses(3, len(sdfs), gen))
    values, index = FusedSceneSDF(sdfs)(x, translation, rotation_matrix(rotation, 3))
    reference, reference_index = scene_sdf(x, translation, rotation, sdfs, with_index=True)
    assert values.shape == (3, 400, 1) and index.shape == (3, 400, 1)
    torch.testing.assert_close(values[..., 0], reference, rtol=0, atol=1e-14)
    assert torch.equal(index[..., 0], reference_index)
    assert set(index.unique().tolist()) == set(range(len(sdfs)))  # every kind was the nearest somewhere
    weight = torch.randn(reference.shape, generator=gen, dtype=DTYPE)
    fused_grads = torch.autograd.grad((values[..., 0] * weight).sum(), (x, translation, rotation))
    reference_grads = torch.autograd.grad((reference * weight).sum(), (x, translation, rotation))
    for fused, ref in zip(fused_grads, reference_grads):
        torch.testing.assert_close(fused, ref, rtol=1e-10, atol=1e-12)


def test_gradcheck_against_finite_differences() -> None:
    gen = torch.Generator().manual_seed(1)
    sdfs = objects()
    fused = FusedSceneSDF(sdfs)
    x = points(1, 12, gen).requires_grad_()
    x.data[:, :4, 0::2] += 1e-3  # off the axis, where the field is smooth
    translation, rotation = poses(1, len(sdfs), gen)
    matrix = rotation_matrix(rotation, 3).requires_grad_()  # any matrix: local = Mᵀ (x − t)
    translation.requires_grad_()
    offsets = torch.tensor([[0.0, 0, 0], [1e-3, 0, 0], [0, -1e-3, 0]], dtype=DTYPE)
    assert torch.autograd.gradcheck(lambda p, t, m: fused(p, t, m, offsets)[0], (x, translation, matrix),
                                    eps=1e-7, atol=1e-6)


def test_probes_beyond_within_repeat_the_particle_value() -> None:
    gen = torch.Generator().manual_seed(2)
    sdfs = objects()
    x = points(2, 200, gen).requires_grad_()
    translation, rotation = poses(2, len(sdfs), gen)
    offsets = torch.tensor([[0.0, 0, 0], [-1e-3, 0, 0], [1e-3, 0, 0]], dtype=DTYPE)
    values, _ = FusedSceneSDF(sdfs)(x, translation, rotation_matrix(rotation, 3), offsets, within=0.02)
    everywhere, _ = FusedSceneSDF(sdfs)(x, translation, rotation_matrix(rotation, 3), offsets)
    far = values[..., 0] >= 0.02
    assert far.any() and (~far).any()
    torch.testing.assert_close(values[~far], everywhere[~far], rtol=0, atol=0)
    assert torch.equal(values[far][:, 1:], values[far][:, :1].expand(-1, 2))
    difference = values[..., 2] - values[..., 1]
    (grad,) = torch.autograd.grad((difference * far).sum(), x)
    assert torch.equal(grad, torch.zeros_like(grad))  # a far particle's zero difference has a zero gradient


def test_probes_across_a_gap_equal_every_probe_on_its_own() -> None:
    """Probes skip an object by its value at the particle (1-Lipschitz); where the nearest object changes
    between the particle and its probes, every probe still gets the minimum over all objects. The matrices
    are float32 rotations in float64 (norm 1 ± 1e-7), which the bound's slack covers."""
    gen = torch.Generator().manual_seed(5)
    cup = RevolvedSDF(cup_profile(inner_radius=0.04, height=0.08, wall=0.004, bottom=0.006))
    sdfs = [BoxSDF([0.05, 0.05, 0.05]), BoxSDF([0.05, 0.05, 0.05]), cup]
    batch = 3
    translation = torch.tensor([[-0.06, 0.0, 0.0], [0.06, 0.0, 0.0], [0.0, 0.2, 0.0]], dtype=DTYPE).repeat(batch, 1, 1)
    rotation = normalize_quaternion(torch.tensor([1.0, 0, 0, 0]) + 0.05 * torch.randn(batch, 3, 4, generator=gen))
    matrix = rotation_matrix(rotation, 3).to(DTYPE)  # float32 rounding: not exactly orthonormal
    x = torch.rand(batch, 300, 3, generator=gen, dtype=DTYPE) * 0.08 - 0.04
    x[:, :150, 0] = 0.004 * torch.randn(batch, 150, generator=gen, dtype=DTYPE)  # near the middle of the gap
    x[:, 150:, :] += torch.tensor([0.0, 0.2, 0.0], dtype=DTYPE)  # in and around the cup
    offsets = torch.tensor([[0.0, 0, 0], [-3e-3, 0, 0], [3e-3, 0, 0], [0, -3e-3, 0], [0, 3e-3, 0],
                            [0, 0, -3e-3], [0, 0, 3e-3]], dtype=DTYPE)
    fused = FusedSceneSDF(sdfs)
    values, index = fused(x, translation, matrix, offsets, within=0.05)
    near = values[..., 0] < 0.05
    probes = (x[:, :, None, :] + offsets).reshape(batch, -1, 3)  # every probe as a particle: no probe bound
    alone, alone_index = (t.reshape(values.shape) for t in fused(probes, translation, matrix))
    torch.testing.assert_close(values[near], alone[near], rtol=0, atol=0)
    assert torch.equal(index[near], alone_index[near])
    flips = (index[..., 1:] != index[..., :1]) & near[..., None]
    assert flips.sum() > 20  # the nearest object does change between particles and their probes


@pytest.mark.parametrize("friction", [None, [(0.5, 0.3)] * len(objects())])
def test_collision_layer_fused_equals_reference(friction) -> None:
    gen = torch.Generator().manual_seed(3)
    sdfs = objects()
    fused = SDFCollision(sdfs, margin=0.01, friction=friction).double()
    reference = SDFCollision(sdfs, margin=0.01, friction=friction, fused=False).double()
    assert fused.fused is not None and reference.fused is None
    x = points(2, 300, gen).requires_grad_()
    start = (x + 0.01 * torch.randn(x.shape, generator=gen, dtype=DTYPE)).detach()
    translation, rotation = (t.requires_grad_() for t in poses(2, len(sdfs), gen))
    extra = {} if friction is None else {"start": start}
    out_fused = fused(x, translation, rotation, **extra)
    out_reference = reference(x, translation, rotation, **extra)
    assert (out_reference != x).any()  # some particles were pushed out
    torch.testing.assert_close(out_fused, out_reference, rtol=0, atol=1e-13)
    weight = torch.randn(x.shape, generator=gen, dtype=DTYPE)
    grads = [torch.autograd.grad((out * weight).sum(), (x, translation, rotation))
             for out in (out_fused, out_reference)]
    for a, b in zip(*grads):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-10)
    for name in ("penetration", "normals"):
        torch.testing.assert_close(getattr(fused, name)(x, translation, rotation),
                                   getattr(reference, name)(x, translation, rotation), rtol=0, atol=1e-12)
    matrices = rotation_matrix(rotation, 3)  # the layer also takes rotation matrices
    torch.testing.assert_close(fused(x, translation, matrices, **extra), out_fused, rtol=0, atol=1e-14)


@pytest.mark.parametrize("within", [None, 0.02])
def test_distance_and_normal_fused_equal_the_reference(within) -> None:
    """The one-call surface kernel (distance, normal, nearest object) against the PyTorch reference."""
    gen = torch.Generator().manual_seed(5)
    sdfs = objects()
    fused = SDFCollision(sdfs).double()
    reference = SDFCollision(sdfs, fused=False).double()
    x = points(2, 300, gen).requires_grad_()
    translation, rotation = (t.requires_grad_() for t in poses(2, len(sdfs), gen))
    outputs = [layer.distance_and_normal(x, translation, rotation, within=within) for layer in (fused, reference)]
    for a, b in zip(*outputs):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-12)
    if within is not None:
        far = outputs[1][0][..., 0] >= within
        assert far.any() and (~far).any()
        assert torch.equal(outputs[0][1][far], torch.zeros_like(outputs[0][1][far]))
    weights = [torch.randn(t.shape, generator=gen, dtype=DTYPE) for t in outputs[1]]
    grads = [torch.autograd.grad(sum((t * w).sum() for t, w in zip(out, weights)), (x, translation, rotation))
             for out in outputs]
    for a, b in zip(*grads):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-10)


def test_surface_and_collide_gradcheck() -> None:
    gen = torch.Generator().manual_seed(6)
    sdfs = objects()
    kernel = FusedSceneSDF(sdfs)
    x = points(1, 40, gen)
    x[:, :4, 0::2] += 1e-3  # off the axis, where the field is smooth
    translation, rotation = poses(1, len(sdfs), gen)
    matrix = rotation_matrix(rotation, 3).requires_grad_()
    translation.requires_grad_()
    x.requires_grad_()
    margin = 0.03  # deep enough that several particles are pushed out

    def surface(p, t, m):
        distance, normal, _ = kernel.surface(p, t, m, 1e-3, 1e-6, within=0.05)
        return distance, normal

    assert (kernel.collide(x, translation, matrix, 1e-3, 1e-6, margin) != x).any()
    assert torch.autograd.gradcheck(surface, (x, translation, matrix), eps=1e-7, atol=1e-5)
    assert torch.autograd.gradcheck(lambda p, t, m: kernel.collide(p, t, m, 1e-3, 1e-6, margin),
                                    (x, translation, matrix), eps=1e-7, atol=1e-5)


@pytest.mark.parametrize("name", ["plate", "pouring", "catching"])
def test_scene_rollout_and_its_gradient_equal_the_reference(name: str, compare_paths) -> None:
    """Three steps of a paper scene (sweep, solver passes) and d(loss)/d(controls), both scene-SDF paths."""
    scene = make_scene(name, load_scene_config(name), dtype=DTYPE)
    kernel = scene.spnet.collision.fused
    assert kernel is not None

    def switch(fused: bool) -> None:
        scene.spnet.collision.fused = kernel if fused else None

    compare_paths(scene, switch)


def test_the_ladle_scene_goes_to_the_kernel_and_equals_the_reference() -> None:
    """The ladle scene (a box-shell tank and a union ladle) on the compiled scene SDF: three steps from mid-task and
    the gradient of their end state w.r.t. the start velocities equal the PyTorch reference's (float64)."""
    scene = make_scene("ladle", load_scene_config("ladle"), dtype=DTYPE)
    kernel = scene.spnet.collision.fused
    assert kernel is not None and len(kernel.sdfs) == 4  # the tank, and the ladle's bowl and two handle boxes
    state = scene.initial_state(1)
    with torch.no_grad():
        for _ in range(20):
            state = scene.step(state, scene.scripted_control(state))
    results = []
    for compiled in (True, False):
        scene.spnet.collision.fused = kernel if compiled else None
        try:
            start = state.velocities.clone().requires_grad_()
            x = dataclasses.replace(state, velocities=start)
            control = scene.scripted_control(state)
            for _ in range(3):
                x = scene.step(x, control)
            (grad,) = torch.autograd.grad(x.positions.square().sum() + x.velocities.square().sum(), start)
            results.append((x.positions.detach(), grad))
        finally:
            scene.spnet.collision.fused = kernel
    torch.testing.assert_close(results[0][0], results[1][0], rtol=0, atol=1e-12)
    torch.testing.assert_close(results[0][1], results[1][1], rtol=1e-8, atol=1e-10)
    assert results[1][1].abs().sum() > 0


def test_unsupported_objects_and_2d_keep_the_reference_path() -> None:
    union = UnionSDF([BoxSDF([0.1, 0.1, 0.1])])
    assert SDFCollision([union]).fused is not None  # a union of supported parts goes part by part (next test)
    class Sphere(SDF):  # a kind the kernel does not have
        def forward(self, points: torch.Tensor) -> torch.Tensor:
            return points.norm(dim=-1) - 0.1

    assert SDFCollision([UnionSDF([BoxSDF([0.1, 0.1, 0.1]), Sphere(3)])]).fused is None
    assert SDFCollision([BoxSDF([0.1, 0.1])], dim=2).fused is None
    assert not FusedSceneSDF.supports([union])
    with pytest.raises(TypeError, match="UnionSDF"):
        FusedSceneSDF([union])
    net = SPNet(SPNetConfig(), sdfs=[BoxSDF([0.2, 0.2, 0.2], inside_out=True)])
    assert net.collision.fused is not None
    off = SPNet(SPNetConfig(fused_collisions=False), sdfs=[BoxSDF([0.2, 0.2, 0.2], inside_out=True)])
    assert off.collision.fused is None
    scene = make_scene("pouring", {"physics": {"fused_collisions": False}})
    assert scene.spnet.collision.fused is None


def test_unions_go_to_the_kernel_part_by_part() -> None:
    """A union of supported parts (nested, translated, rotated; a culled revolved part evaluated exactly) is
    evaluated by the kernel as objects of its own, their poses composed with the union's: the reference's values,
    normals, nearest objects, pushes and gradients (float64)."""
    gen = torch.Generator().manual_seed(11)
    cup = RevolvedSDF(cup_profile(inner_radius=0.04, height=0.08, wall=0.004, bottom=0.006))
    inner = UnionSDF([BoxSDF([0.02, 0.01, 0.05])], translations=[[0.0, 0.03, 0.0]],
                     rotations=[[math.cos(0.2), 0.0, math.sin(0.2), 0.0]])
    union = UnionSDF([CulledSDF(cup, (0.0, 0.04, 0.0), 0.1, 10.0), BoxSDF([0.1, 0.01, 0.02]), inner],
                     translations=[[0.0, 0.0, 0.0], [0.12, 0.05, 0.0], [-0.1, 0.0, 0.02]],
                     rotations=[[1.0, 0.0, 0.0, 0.0], [math.cos(0.3), 0.0, 0.0, math.sin(0.3)], [1.0, 0.0, 0.0, 0.0]])
    sdfs = [union, BoxSDF([0.5, 0.4, 0.5], inside_out=True)]
    compiled, reference = SDFCollision(sdfs, margin=0.01), SDFCollision(sdfs, margin=0.01, fused=False)
    assert compiled.fused is not None and len(compiled.fused.sdfs) == 4 and reference.fused is None
    x = 0.12 * torch.randn(2, 300, 3, generator=gen, dtype=DTYPE)
    translation = 0.03 * torch.randn(2, 2, 3, generator=gen, dtype=DTYPE)
    rotation = normalize_quaternion(torch.tensor([1.0, 0, 0, 0], dtype=DTYPE)
                                    + 0.3 * torch.randn(2, 2, 4, generator=gen, dtype=DTYPE))
    distance, normal = compiled.distance_and_normal(x, translation, rotation, within=0.05)
    expected_distance, expected_normal = reference.distance_and_normal(x, translation, rotation, within=0.05)
    torch.testing.assert_close(distance, expected_distance, rtol=0, atol=1e-12)
    torch.testing.assert_close(normal, expected_normal, rtol=0, atol=1e-9)
    nearest = compiled._fused_contact(x, translation, rotation, 0.05)[2]
    assert torch.equal(nearest, scene_sdf(x, translation, rotation, sdfs, with_index=True)[1])
    assert bool((nearest == 0).any()) and bool((nearest == 1).any())
    torch.testing.assert_close(compiled(x, translation, rotation), reference(x, translation, rotation),
                               rtol=0, atol=1e-12)
    pushed_ones = (reference.penetration(x, translation, rotation)[0, :, 0] > 0).nonzero()[:, 0]
    assert pushed_ones.numel() >= 5
    points = torch.cat([x[:1, pushed_ones[:20]], x[:1, :20]], dim=1).clone().requires_grad_()
    t = translation[:1].clone().requires_grad_()
    q = rotation[:1].clone().requires_grad_()
    pushed = compiled(points, t, q)
    assert ((pushed - points).abs() > 1e-6).any()
    gradients = torch.autograd.grad(pushed.square().sum(), (points, t, q))
    expected = torch.autograd.grad(reference(points, t, q).square().sum(), (points, t, q))
    for got, want in zip(gradients, expected):
        torch.testing.assert_close(got, want, rtol=1e-8, atol=1e-9)
    # the sweep (one kernel call; the union moving over 3 sub-steps) is the per-sub-step pushes bit for bit
    move = 0.01 * torch.randn(2, 300, 3, generator=gen, dtype=DTYPE)
    fractions = torch.tensor([1 / 3, 2 / 3, 1.0], dtype=DTYPE).reshape(3, 1, 1, 1)
    translations = translation + fractions * 0.02
    matrices = rotation_matrix(interpolate_rotation(rotation, rotation.roll(1, dims=-1), fractions), 3)
    with torch.no_grad():
        near = compiled.may_touch(x, x + 3 * move, translation, rotation, translations[-1], matrices[-1], 0.02)
        swept = compiled.sweep(x, move, translations, matrices, near=near, skip_beyond=0.02)
        current = x
        for k in range(3):
            current = compiled(current + move, translations[k], matrices[k])
    assert torch.equal(swept, current) and not torch.equal(swept, x + 3 * move)


def test_float32_agrees_with_float64() -> None:
    gen = torch.Generator().manual_seed(4)
    sdfs = objects()
    x = points(1, 300, gen)
    translation, rotation = poses(1, len(sdfs), gen)
    wide, _ = FusedSceneSDF(sdfs)(x, translation, rotation_matrix(rotation, 3))
    narrow, _ = FusedSceneSDF(sdfs)(x.float(), translation.float(), rotation_matrix(rotation, 3).float())
    assert narrow.dtype == torch.float32
    torch.testing.assert_close(narrow.double(), wide, rtol=0, atol=1e-6)
    assert math.isfinite(float(narrow.sum()))


@pytest.mark.parametrize("batch, count", [(4, 100), (1, 4500)])
def test_threads_do_not_change_the_result(batch: int, count: int) -> None:
    """The kernel shares batch elements between threads, or splits one element's particles into chunks for them
    (B = 1 and 4,500 particles: two chunks at two threads): the same values with one thread and with two."""
    numba = pytest.importorskip("numba")
    gen = torch.Generator().manual_seed(7)
    sdfs = objects()
    x = points(batch, count, gen)
    translation, rotation = poses(batch, len(sdfs), gen)
    kernel = FusedSceneSDF(sdfs)
    results = []
    for threads in (1, min(2, numba.config.NUMBA_NUM_THREADS)):
        set_threads(threads)
        results.append(kernel.surface(x, translation, rotation_matrix(rotation, 3), 1e-3, 1e-6, within=0.02))
    set_threads(1)
    for a, b in zip(*results):
        assert torch.equal(a, b)


def test_threads_do_not_change_the_adjoints() -> None:
    """The adjoints of a walls' query, a collision pass and a sweep (``surface_adjoint``, ``sweep_adjoint``) give
    each batch element a thread: the same gradients, bit for bit, with one thread and with two."""
    numba = pytest.importorskip("numba")
    gen = torch.Generator().manual_seed(9)
    sdfs = objects()
    kernel = FusedSceneSDF(sdfs)
    x = points(4, 60, gen)
    move = 0.004 * torch.randn(4, 60, 3, generator=gen, dtype=DTYPE)
    poses_ = [poses(4, len(sdfs), gen) for _ in range(3)]
    translations = torch.stack([p[0] for p in poses_])
    matrices = torch.stack([rotation_matrix(p[1], 3) for p in poses_])
    weights = torch.randn(4, 60, 3, generator=gen, dtype=DTYPE)
    results = []
    for threads in (1, min(2, numba.config.NUMBA_NUM_THREADS)):
        set_threads(threads)
        inputs = [t.clone().requires_grad_() for t in (x, move, translations, matrices)]
        start, step, t, m = inputs
        distance, normal, _ = kernel.surface(start, t[0], m[0], 1e-3, 1e-6, within=0.05)
        pushed = kernel.collide(start, t[1], m[1], 1e-3, 1e-6, 0.03)
        swept = kernel.sweep(start, step, t, m, 1e-3, 1e-6, 0.03)
        loss = (distance.sum() + (normal * weights).sum() + (pushed * weights).sum()
                + (swept * weights.flip(0)).sum())
        results.append(torch.autograd.grad(loss, inputs))
    set_threads(1)
    assert all(g.abs().sum() > 0 for g in results[0])
    for a, b in zip(*results):
        assert torch.equal(a, b)


def test_set_threads_rejects_a_bad_count() -> None:
    with pytest.raises(ValueError, match="threads"):
        set_threads(0)


def test_forward_only_calls_equal_the_differentiable_ones() -> None:
    """Without a gradient to compute, the kernel skips autograd and the gradient arrays: the same values."""
    gen = torch.Generator().manual_seed(8)
    sdfs = objects()
    kernel = FusedSceneSDF(sdfs)
    x = points(2, 200, gen).requires_grad_()
    translation, rotation = poses(2, len(sdfs), gen)
    matrix = rotation_matrix(rotation, 3)
    offsets = kernel._probes(DTYPE, 1e-3)
    calls = {"values": lambda: kernel(x, translation, matrix, offsets, within=0.02),
             "surface": lambda: kernel.surface(x, translation, matrix, 1e-3, 1e-6, within=0.02),
             "collide": lambda: (kernel.collide(x, translation, matrix, 1e-3, 1e-6, 0.02),)}
    for name, call in calls.items():
        differentiable = call()
        assert differentiable[0].requires_grad, name
        with torch.no_grad():
            forward_only = call()
        assert not forward_only[0].requires_grad, name
        for a, b in zip(differentiable, forward_only):
            assert torch.equal(a.detach(), b), name


@pytest.mark.parametrize("batch, count", [(2, 300), (1, 4500)])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("lone", range(5))
def test_a_lone_object_forward_only_equals_the_differentiable_calls(lone: int, dtype: torch.dtype, batch: int,
                                                                    count: int) -> None:
    """A scene of one box or box shell takes its own loop in a forward-only walls' query or collision (particle by
    particle, samples in registers): bit for bit the values of the differentiable call, which takes the general one,
    for particles near and far, pushed or not, and not evaluated (``near`` false); B = 1 with 4,500 particles runs
    as two jobs of one element on two threads. The revolved profile (its own kind's loop is not compiled) checks
    that the general loop still serves the other kinds."""
    numba = pytest.importorskip("numba")
    gen = torch.Generator().manual_seed(31 + lone)
    sdf = [BoxSDF([0.12, 0.08, 0.1]), BoxSDF([0.12, 0.08, 0.1], inside_out=True),
           BoxShellSDF([0.06, 0.04, 0.05], 0.012, open_top=True), BoxShellSDF([0.06, 0.04, 0.05], 0.012),
           RevolvedSDF(cup_profile(inner_radius=0.04, height=0.08, wall=0.004, bottom=0.006))][lone]
    kernel = FusedSceneSDF([sdf])
    x = (0.1 * torch.randn(batch, count, 3, generator=gen, dtype=DTYPE)).to(dtype).requires_grad_()
    translation, rotation = poses(batch, 1, gen)
    translation, matrix = translation.to(dtype), rotation_matrix(rotation, 3).to(dtype)
    near = torch.rand(batch, count, generator=gen) < 0.7
    within, margin = 0.02, 0.01
    set_threads(min(2, numba.config.NUMBA_NUM_THREADS))  # the autouse fixture restores the suite's one thread
    calls = {"surface": lambda: kernel.surface(x, translation, matrix, 1e-3, 1e-6, within=within),
             "collide": lambda: (kernel.collide(x, translation, matrix, 1e-3, 1e-6, margin),),
             "collide near": lambda: (kernel.collide(x, translation, matrix, 1e-3, 1e-6, margin, near=near),)}
    for name, call in calls.items():
        differentiable = call()
        assert differentiable[0].requires_grad, name
        with torch.no_grad():
            forward_only = call()
        for a, b in zip(differentiable, forward_only):
            assert torch.equal(a.detach(), b), name
    distance = kernel.surface(x.detach(), translation, matrix, 1e-3, 1e-6, within=within)[0]
    assert bool((distance.abs() < within).any()) and bool((distance.abs() >= within).any())  # both sides tested
    assert bool((distance < margin).any())  # and some pushed


def test_may_touch_is_a_proven_bound_and_skips_far_particles() -> None:
    """A particle marked far stays beyond the threshold at every point of its move (brute force over 50
    sub-steps of the interpolated poses); most particles of a wide cloud are far; the push ignores them."""
    gen = torch.Generator().manual_seed(9)
    sdfs = objects()
    kernel = FusedSceneSDF(sdfs)
    start = points(2, 400, gen)
    end = start + 0.005 * torch.randn(start.shape, generator=gen, dtype=DTYPE)
    t0, q0 = poses(2, len(sdfs), gen)
    t1 = t0 + 0.002 * torch.randn(t0.shape, generator=gen, dtype=DTYPE)
    q1 = normalize_quaternion(q0 + 0.01 * torch.randn(q0.shape, generator=gen, dtype=DTYPE))
    threshold = 0.01
    near = kernel.may_touch(start, end, t0, rotation_matrix(q0, 3), t1, rotation_matrix(q1, 3), threshold)
    assert near.dtype == torch.bool and near.shape == (2, 400)
    assert 0.3 < float((~near).float().mean()) < 0.95  # the bound is not vacuous, nor everything
    fractions = torch.linspace(0, 1, 51, dtype=DTYPE)
    closest = torch.full(near.shape, math.inf, dtype=DTYPE)
    for f in fractions:
        t = t0 + f * (t1 - t0)
        q = interpolate_rotation(q0, q1, f)
        closest = torch.minimum(closest, scene_sdf(start + f * (end - start), t, q, sdfs))
    assert bool((closest[~near] > threshold).all())
    assert bool((closest <= threshold)[near].any())  # and it keeps the ones that do come close
    pushed = kernel.collide(end, t1, rotation_matrix(q1, 3), 1e-3, 1e-6, threshold)
    skipping = kernel.collide(end, t1, rotation_matrix(q1, 3), 1e-3, 1e-6, threshold, near)
    assert torch.equal(pushed, skipping)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("name", ["plate", "pouring", "catching"])
def test_one_call_sweep_equals_the_sub_steps(name: str, dtype: torch.dtype, advanced_state) -> None:
    """Forward only, the sweep's sub-steps run in one kernel call: bit for bit the per-sub-step calls (moving
    objects included: the pouring cup turns, the catching cup slides)."""
    scene = make_scene(name, load_scene_config(name), dtype=dtype)
    state = advanced_state(scene, batch=2, seed=3)
    collision = scene.spnet.collision
    original = type(collision).sweep
    with torch.no_grad():
        calls = []

        def counted(self, *args, **kwargs):
            result = original(self, *args, **kwargs)
            calls.append(result is not None)
            return result

        results = []
        for one_call in (True, False):
            collision.sweep = (lambda *a, **k: counted(collision, *a, **k)) if one_call else (lambda *a, **k: None)
            try:
                results.append(scene.step(state, scene.scripted_control(state)))
            finally:
                del collision.sweep
    assert calls == [True]
    assert torch.equal(results[0].positions, results[1].positions)
    assert torch.equal(results[0].velocities, results[1].velocities)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("name", ["plate", "pouring", "catching"])
def test_differentiable_sweep_equals_the_sub_steps(name: str, dtype: torch.dtype, advanced_state) -> None:
    """With gradients the sweep is one autograd node: the positions and the control gradients of a 3-step rollout
    equal the per-sub-step collide calls' bit for bit."""
    scene = make_scene(name, load_scene_config(name), dtype=dtype)
    state = advanced_state(scene, batch=2, seed=3)
    collision = scene.spnet.collision
    original = type(collision).sweep
    calls, results = [], []
    for one_node in (True, False):
        collision.sweep = ((lambda *a, **k: calls.append(original(collision, *a, **k)) or calls[-1]) if one_node
                           else (lambda *a, **k: None))
        try:
            controls = torch.full((2, 3, scene.control_dim), 0.2, dtype=dtype, requires_grad=True)
            x, loss = state, 0.0
            for t in range(3):
                x = scene.step(x, controls[:, t])
                loss = loss + scene.loss(x, controls[:, t]).sum() + x.positions.square().sum()
            (grad,) = torch.autograd.grad(loss, controls)
            results.append((x.positions.detach(), grad))
        finally:
            del collision.sweep
    assert len(calls) == 3 and all(c is not None and c.grad_fn is not None for c in calls)
    assert torch.equal(results[0][0], results[1][0])
    assert torch.equal(results[0][1], results[1][1])
    assert results[1][1].abs().sum() > 0


def test_differentiable_sweep_gradcheck() -> None:
    """gradcheck (float64) of three sub-steps w.r.t. the start, the move and every sub-step's pose, some particles
    pushed out, some masked off by ``near``."""
    gen = torch.Generator().manual_seed(8)
    sdfs = objects()
    kernel = FusedSceneSDF(sdfs)
    x = points(1, 40, gen)
    x[:, :4, 0::2] += 1e-3  # off the axis, where the field is smooth
    move = 0.004 * torch.randn(1, 40, 3, generator=gen, dtype=DTYPE)
    poses_ = [poses(1, len(sdfs), gen) for _ in range(3)]
    translations = torch.stack([p[0] for p in poses_])
    matrices = torch.stack([rotation_matrix(p[1], 3) for p in poses_])
    near = torch.ones(1, 40, dtype=torch.bool)
    near[:, 30:] = False
    margin = 0.03
    for tensor in (x, move, translations, matrices):
        tensor.requires_grad_()
    swept = kernel.sweep(x, move, translations, matrices, 1e-3, 1e-6, margin, near)
    assert swept.grad_fn is not None and ((swept - (x + 3 * move)).abs() > 1e-6).any()
    assert torch.autograd.gradcheck(lambda p, s, t, m: kernel.sweep(p, s, t, m, 1e-3, 1e-6, margin, near),
                                    (x, move, translations, matrices), eps=1e-7, atol=1e-5)


@pytest.mark.parametrize("name", ["pouring", "catching"])
def test_the_sweep_skips_particles_it_proves_far_and_changes_nothing(name: str, advanced_state) -> None:
    """A particle is evaluated at a sub-step only where its last value, less its moves and the objects' motion
    since, may be within reach: the same positions as evaluating every particle at every sub-step (bit for bit,
    the pouring cup turning, the catching cup sliding), with fewer evaluations."""
    scene = make_scene(name, load_scene_config(name), dtype=torch.float32)
    state = advanced_state(scene, batch=2, seed=3)
    collision = scene.spnet.collision
    fused = collision.fused
    original = type(fused).sweep
    results, evaluations = [], []
    with torch.no_grad():
        for skipping in (True, False):
            def sweep(*args, **kwargs):
                if not skipping:
                    kwargs["skip_beyond"] = None
                return original(fused, *args, **kwargs)

            fused.sweep = sweep
            try:
                results.append(scene.step(state, scene.scripted_control(state)))
            finally:
                del fused.sweep
            evaluations.append(int(fused.last_sweep_evaluations.sum()))
    assert torch.equal(results[0].positions, results[1].positions)
    assert torch.equal(results[0].velocities, results[1].velocities)
    assert 0 < evaluations[0] < 0.9 * evaluations[1]
