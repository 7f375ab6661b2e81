"""Coulomb friction in the SDF collision response (spnets_gym/physics/convsdf.py, pbf.py)."""

from __future__ import annotations

import math

import pytest
import torch

from spnets_gym.physics.convsdf import SDFCollision, check_friction
from spnets_gym.physics.pbf import SPNet, SPNetConfig
from spnets_gym.physics.sdf import BoxSDF
from spnets_gym.physics.transforms import identity_rotation, quaternion_to_matrix

DTYPE = torch.float64
G = 9.8
DT = 1.0 / 60.0
MARGIN = 1e-3  # SPNetConfig.collision_margin


def _slope(alpha: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """A 10 m square slab whose top face passes through the origin, tilted by ``alpha`` about z.

    Returns the pose ``(1, 1, 3)``, ``(1, 1, 4)``, the face's unit normal and the downhill unit vector.
    """
    rotation = torch.tensor([[[math.cos(alpha / 2), 0.0, 0.0, math.sin(alpha / 2)]]], dtype=DTYPE)
    normal = torch.tensor([-math.sin(alpha), math.cos(alpha), 0.0], dtype=DTYPE)
    translation = (-0.5 * normal)[None, None]
    downhill = -torch.tensor([math.cos(alpha), math.sin(alpha), 0.0], dtype=DTYPE)
    return translation, rotation, normal, downhill


def _slide(alpha: float, friction, *, steps: int = 60, substeps: int = 1) -> tuple[float, float]:
    """One particle released at rest on the slope; returns (distance travelled downhill [m], final height [m])."""
    net = SPNet(SPNetConfig(collision_substeps=substeps), sdfs=[BoxSDF((5.0, 0.5, 5.0))],
                friction=friction).to(DTYPE)
    translation, rotation, normal, downhill = _slope(alpha)
    start = (MARGIN * normal)[None, None]
    positions, velocities = start.clone(), torch.zeros_like(start)
    previous = {"previous_translation": translation, "previous_rotation": rotation} if substeps > 1 else {}
    with torch.no_grad():
        for _ in range(steps):
            positions, velocities = net(positions, velocities, translation, rotation, **previous)
    offset = (positions - start)[0, 0]
    return float(offset @ downhill), float(positions[0, 0] @ normal)


def _acceleration(distance: float, steps: int) -> float:
    # Semi-implicit Euler from rest under a constant acceleration a: s_T = a Δt² T(T+1)/2.
    return 2.0 * distance / (DT * DT * steps * (steps + 1))


# ------------------------------------------------------------------------------- inclined plane
@pytest.mark.parametrize("substeps", [1, 4])
def test_inclined_plane_sticks_below_and_slides_above_the_friction_angle(substeps: int) -> None:
    """On a 30° slope a particle sticks for μ_s = 0.8 > tan 30°, slides at g(sin α − μ_k cos α) for μ_s = 0.4, μ_k = 0.3,
    and at g sin α without friction; it stays on the surface (at the margin) throughout.

    For a planar face the position-based Coulomb law is exact in discrete time (penetration per step
    g cos α Δt², tangential step v Δt + g sin α Δt², kinetic removal μ_k g cos α Δt²), so the fitted
    acceleration matches to 0.5 % (round-off and the margin only); the sweep's sub-steps (4) give the same.
    """
    alpha, steps = math.radians(30.0), 60
    stuck, height = _slide(alpha, [(0.8, 0.6)], steps=steps, substeps=substeps)
    assert abs(stuck) < 1e-9 and height == pytest.approx(MARGIN, abs=1e-9)
    # Just below the friction angle it still sticks; the kinetic coefficient plays no role while static.
    stuck, _ = _slide(alpha, [(math.tan(alpha) + 0.02, 0.0)], steps=steps, substeps=substeps)
    assert abs(stuck) < 1e-9
    for friction, mu_k in (([(0.4, 0.3)], 0.3), (None, 0.0), ([(0.0, 0.0)], 0.0)):
        distance, height = _slide(alpha, friction, steps=steps, substeps=substeps)
        expected = G * (math.sin(alpha) - mu_k * math.cos(alpha))
        assert _acceleration(distance, steps) == pytest.approx(expected, rel=5e-3), friction
        assert height == pytest.approx(MARGIN, abs=1e-6)


def test_inclined_plane_threshold_is_the_friction_angle() -> None:
    """With μ_s = μ_k = 0.5 a particle sticks at 25° (tan = 0.47) and slides at 28° (tan = 0.53) at g(sin α − 0.5 cos α)."""
    stuck, _ = _slide(math.radians(25.0), [(0.5, 0.5)], steps=30)
    assert abs(stuck) < 1e-9
    alpha = math.radians(28.0)
    distance, _ = _slide(alpha, [(0.5, 0.5)], steps=30)
    assert _acceleration(distance, 30) == pytest.approx(G * (math.sin(alpha) - 0.5 * math.cos(alpha)), rel=1e-2)


# ------------------------------------------------------------------------------- moving objects
@pytest.mark.parametrize("friction, expected", [((2.0, 2.0), "carried"), ((0.1, 0.1), "kinetic"), (None, "left")])
def test_accelerating_plate_carries_a_particle_by_friction(friction, expected) -> None:
    """A plate accelerating at 2 m/s² in x carries a resting particle along with μ_s = 2 (needs μ_s g > 2), drags it
    at μ_k g = 0.98 m/s² with μ = 0.1, and leaves it behind without friction."""
    accel, steps = 2.0, 40
    net = SPNet(SPNetConfig(collision_substeps=2), sdfs=[BoxSDF((1.0, 0.05, 1.0))],
                friction=None if friction is None else [friction]).to(DTYPE)
    rotation = identity_rotation(1, 1, dtype=DTYPE)
    plate = lambda k: torch.tensor([[[0.5 * accel * (k * DT) ** 2, -0.05, 0.0]]], dtype=DTYPE)  # noqa: E731
    positions = torch.tensor([[[0.0, MARGIN, 0.0]]], dtype=DTYPE)
    velocities = torch.zeros_like(positions)
    with torch.no_grad():
        for k in range(1, steps + 1):
            positions, velocities = net(positions, velocities, plate(k), rotation,
                                        previous_translation=plate(k - 1), previous_rotation=rotation)
    x, plate_x = float(positions[0, 0, 0]), float(plate(steps)[0, 0, 0])
    assert float(positions[0, 0, 1]) == pytest.approx(MARGIN, abs=1e-9)
    if expected == "carried":
        assert x == pytest.approx(plate_x, abs=1e-9)  # exactly where the plate took its start point
        # the plate's mean velocity over the last step
        assert float(velocities[0, 0, 0]) == pytest.approx(accel * (steps - 0.5) * DT, rel=1e-9)
    elif expected == "kinetic":
        assert _acceleration(x, steps) == pytest.approx(0.1 * G, rel=2e-2)
    else:
        assert x == 0.0


def test_rotating_turntable_carries_a_static_particle_along_its_arc() -> None:
    """A slowly turning disc (0.5 rad/s about y) with μ_s = 1 carries a particle at radius 0.3 m along the circle."""
    net = SPNet(SPNetConfig(), sdfs=[BoxSDF((1.0, 0.05, 1.0))], friction=[(1.0, 1.0)]).to(DTYPE)
    rate, steps = 0.5, 30

    def pose(k: int) -> tuple[torch.Tensor, torch.Tensor]:
        angle = rate * k * DT
        return (torch.tensor([[[0.0, -0.05, 0.0]]], dtype=DTYPE),
                torch.tensor([[[math.cos(angle / 2), 0.0, math.sin(angle / 2), 0.0]]], dtype=DTYPE))

    positions = torch.tensor([[[0.3, MARGIN, 0.0]]], dtype=DTYPE)
    velocities = torch.zeros_like(positions)
    with torch.no_grad():
        for k in range(1, steps + 1):
            (t, q), (t0, q0) = pose(k), pose(k - 1)
            positions, velocities = net(positions, velocities, t, q, previous_translation=t0, previous_rotation=q0)
    angle = rate * steps * DT  # rotation about +y takes +x towards −z
    expected = torch.tensor([0.3 * math.cos(angle), MARGIN, -0.3 * math.sin(angle)], dtype=DTYPE)
    torch.testing.assert_close(positions[0, 0], expected, atol=1e-9, rtol=0)


# ------------------------------------------------------------------------------- gradients
def _contact_case(regime: str):
    """A tilted, moving box and 3 particles penetrating its top face, all in one friction regime.

    Returns ``(layer, locs, start, translation, rotation, previous_translation, previous_rotation)``.
    """
    layer = SDFCollision([BoxSDF((0.5, 0.1, 0.5))], margin=MARGIN, friction=[(0.5, 0.3)]).to(DTYPE)
    translation = torch.tensor([[[0.01, -0.1, 0.02]]], dtype=DTYPE)
    rotation = torch.tensor([[[0.98, 0.05, 0.02, 0.1]]], dtype=DTYPE)  # unnormalised on purpose
    previous_translation = translation - torch.tensor([[[0.004, 0.0, -0.002]]], dtype=DTYPE)
    previous_rotation = rotation + torch.tensor([[[0.0, 0.0, 0.01, -0.01]]], dtype=DTYPE)
    matrix = quaternion_to_matrix(rotation[0, 0])
    normal = matrix[:, 1]
    face = torch.tensor([[0.05, 0.1, 0.03], [-0.1, 0.1, 0.12], [0.15, 0.1, -0.08]], dtype=DTYPE)
    face = face @ matrix.T + translation[0]  # points on the top face, well inside its edges
    depth = torch.tensor([0.010, 0.006, 0.008], dtype=DTYPE)[:, None]
    locs = face - (depth - MARGIN) * normal  # penetration R = margin − SDF = depth
    tangent = torch.linalg.cross(normal.expand(3, 3), torch.tensor([[1.0, 0.3, 0.2]] * 3, dtype=DTYPE), dim=-1)
    tangent = tangent / tangent.norm(dim=-1, keepdim=True)
    slip = torch.tensor([0.03, 0.02, 0.025] if regime == "kinetic" else [0.0015, 0.001, 0.0012], dtype=DTYPE)
    # The start position is the point that the object's motion carries to locs − slip·tangent (+ a normal offset).
    target = locs - slip[:, None] * tangent + 0.004 * normal
    index = torch.zeros(1, 3, dtype=torch.long)
    start = layer.carried(target[None], index, previous_translation, previous_rotation, translation, rotation)
    return layer, locs[None], start, translation, rotation, previous_translation, previous_rotation


@pytest.mark.parametrize("regime", ["kinetic", "static"])
def test_friction_response_gradcheck(regime: str) -> None:
    """gradcheck (float64) of the collision response with friction w.r.t. positions, start positions and the object's
    current and previous translation and rotation, at a kinetic-regime and a static-regime contact."""
    layer, locs, start, t, r, t0, r0 = _contact_case(regime)
    with torch.no_grad():  # the regime is the intended one, for every particle
        out = layer(locs, t, r, start=start, previous_translation=t0, previous_rotation=r0)
        pushed = layer(locs, t, r)
        removed = (out - pushed).norm(dim=-1)
        depth = layer.penetration(locs, t, r)[..., 0]
    assert bool((depth > 5e-3).all())
    if regime == "kinetic":  # shortened by exactly μ_k R
        torch.testing.assert_close(removed, 0.3 * depth, rtol=1e-9, atol=0)
    else:  # the tangential slip is removed entirely: the particle is where the object carried its start
        carried = layer.carried(start, torch.zeros(1, 3, dtype=torch.long), t, r, t0, r0)
        normal = layer.normals(locs, t, r)
        gap = out - carried
        tangential = gap - (gap * normal).sum(-1, keepdim=True) * normal
        assert float(tangential.norm(dim=-1).max()) < 1e-12
        assert bool((removed < 0.5 * depth).all()) and bool((removed > 1e-4).all())

    def response(locs, start, t, r, t0, r0):
        return layer(locs, t, r, start=start, previous_translation=t0, previous_rotation=r0)

    inputs = tuple(x.clone().requires_grad_(True) for x in (locs, start, t, r, t0, r0))
    assert torch.autograd.gradcheck(response, inputs, eps=1e-7, atol=1e-7, rtol=1e-5)


def test_step_with_friction_gradcheck() -> None:
    """gradcheck (float64) of a full SPNet step (sweep + 2 solver passes) with kinetic friction on a slope, w.r.t.
    positions, velocities and the slope's translation."""
    net = SPNet(SPNetConfig(iterations=2, collision_substeps=2), sdfs=[BoxSDF((5.0, 0.5, 5.0))],
                friction=[(0.3, 0.2)]).to(DTYPE)
    translation, rotation, normal, downhill = _slope(math.radians(30.0))
    offsets = torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.0, 0.3]], dtype=DTYPE)  # two particles, not neighbours
    positions = ((MARGIN * normal) + offsets)[None]
    velocities = (0.5 * downhill + torch.tensor([[0.0, 0.0, 0.1], [0.0, 0.0, -0.2]], dtype=DTYPE))[None]

    previous_translation = translation - torch.tensor([0.002, 0.001, 0.0], dtype=DTYPE)  # the slope moves

    def step(p, v, t):
        return net(p, v, t, rotation, previous_translation=previous_translation, previous_rotation=rotation)

    inputs = tuple(x.clone().requires_grad_(True) for x in (positions, velocities, translation))
    assert torch.autograd.gradcheck(step, inputs, eps=1e-7, atol=1e-6, rtol=1e-5)


def test_friction_gradient_is_finite_without_tangential_motion() -> None:
    """A penetrating particle with no tangential displacement at all (|Δx_⊥| = 0, μ_s = 0) has a finite gradient."""
    layer = SDFCollision([BoxSDF((0.5, 0.1, 0.5))], margin=MARGIN, friction=[(0.0, 0.4)]).to(DTYPE)
    t = torch.tensor([[[0.0, -0.1, 0.0]]], dtype=DTYPE)
    r = identity_rotation(1, 1, dtype=DTYPE)
    locs = torch.tensor([[[0.1, -0.005, 0.1]]], dtype=DTYPE, requires_grad=True)
    start = torch.tensor([[[0.1, 0.02, 0.1]]], dtype=DTYPE, requires_grad=True)
    out = layer(locs, t, r, start=start)
    torch.testing.assert_close(out.detach(), torch.tensor([[[0.1, MARGIN, 0.1]]], dtype=DTYPE))
    grad_locs, grad_start = torch.autograd.grad(out.sum(), (locs, start))
    assert bool(torch.isfinite(grad_locs).all()) and bool(torch.isfinite(grad_start).all())


# ------------------------------------------------------------------------------- frictionless is unchanged
def _block_case():
    """A 27-particle block in a moving, tilted closed box (inside-out BoxSDF) above a ground: B = 2, 2 objects."""
    gen = torch.Generator().manual_seed(3)
    grid = torch.stack(torch.meshgrid(*[torch.arange(3, dtype=DTYPE) * 0.05] * 3, indexing="ij"), -1).reshape(-1, 3)
    positions = (grid + torch.tensor([-0.05, 0.02, -0.05], dtype=DTYPE)
                 + 0.005 * torch.rand(27, 3, generator=gen, dtype=DTYPE))[None].repeat(2, 1, 1)
    velocities = 0.2 * torch.randn(2, 27, 3, generator=gen, dtype=DTYPE)
    t = torch.tensor([[[0.0, 0.1, 0.0], [0.0, -0.7, 0.0]]], dtype=DTYPE).repeat(2, 1, 1)  # ground 0.2 m below
    r = torch.tensor([[[0.995, 0.0, 0.0, 0.1], [1.0, 0.0, 0.0, 0.0]]], dtype=DTYPE).repeat(2, 1, 1)
    t0, r0 = t - torch.tensor([0.01, 0.0, 0.0], dtype=DTYPE), r.clone()
    r0[:, 0] = torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=DTYPE)
    sdfs = [BoxSDF((0.15, 0.15, 0.15), inside_out=True), BoxSDF((1.0, 0.5, 1.0))]
    return sdfs, (positions, velocities, t, r), {"previous_translation": t0, "previous_rotation": r0}


def test_friction_none_and_all_zero_are_the_frictionless_step_bit_for_bit(monkeypatch: pytest.MonkeyPatch) -> None:
    """friction=None and all-(0, 0) coefficients run the frictionless step (no friction code at all): bitwise equal."""
    sdfs, args, previous = _block_case()
    config = SPNetConfig(collision_substeps=3)
    plain = SPNet(config, sdfs=sdfs).to(DTYPE)
    expected = plain(*args, **previous)

    def forbidden(*_args, **_kwargs):
        raise AssertionError("friction code ran for a frictionless SPNet")

    monkeypatch.setattr(SDFCollision, "carried", forbidden)
    monkeypatch.setattr(SDFCollision, "_friction_correction", forbidden)
    for friction in (None, [(0.0, 0.0), (0.0, 0.0)], ((0, 0), (0, 0))):
        net = SPNet(config, sdfs=sdfs, friction=friction).to(DTYPE)
        assert "friction" not in net.active_terms and net.friction is None
        for got, want in zip(net(*args, **previous), expected):
            assert torch.equal(got, want)


def test_zero_coefficients_on_the_friction_path_change_nothing() -> None:
    """The friction path with (0, 0) on every object, or friction only on an object no particle touches, equals the
    frictionless response to round-off (collision layer and full step)."""
    sdfs, (positions, velocities, t, r), previous = _block_case()
    locs = positions + 0.1 * torch.randn(positions.shape, generator=torch.Generator().manual_seed(4), dtype=DTYPE)
    start = positions
    plain = SDFCollision(sdfs, margin=MARGIN).to(DTYPE)(locs, t, r)
    zero = SDFCollision(sdfs, margin=MARGIN, friction=[(0.0, 0.0), (0.0, 0.0)]).to(DTYPE)
    assert float((plain - locs).norm(dim=-1).max()) > 1e-3  # some particles are in contact
    torch.testing.assert_close(zero(locs, t, r, start=start, **previous), plain, rtol=0, atol=1e-15)
    # Friction on the ground only: the block never reaches it in one step.
    config = SPNetConfig(collision_substeps=3)
    expected = SPNet(config, sdfs=sdfs).to(DTYPE)(positions, velocities, t, r, **previous)
    net = SPNet(config, sdfs=sdfs, friction=[(0.0, 0.0), (1.0, 0.8)]).to(DTYPE)
    assert "friction" in net.active_terms
    for got, want in zip(net(positions, velocities, t, r, **previous), expected):
        torch.testing.assert_close(got, want, rtol=0, atol=1e-12)


def test_friction_slows_a_block_sliding_in_a_box() -> None:
    """A 27-particle block sliding along a box floor at 0.5 m/s travels less far with friction in 6 steps: in a liquid
    the boundary pressure, not the penetration, holds the bottom layer off the wall, and friction counts it."""
    sdfs, (positions, velocities, t, r), _ = _block_case()
    t, r = t[:1, :1], identity_rotation(1, 1, dtype=DTYPE)
    # The lowest layer just above the box's floor (y = 0.1 − 0.15), with a sideways velocity of 0.5 m/s.
    floor = positions[:1].clone()
    floor[..., 1] += -0.05 + 2 * MARGIN - floor[..., 1].min()
    sideways = torch.zeros_like(floor)
    sideways[..., 0] = 0.5
    travel = {}
    for friction in (None, [(0.6, 0.5)]):
        net = SPNet(SPNetConfig(), sdfs=sdfs[:1], friction=friction).to(DTYPE)
        p, v = floor.clone(), sideways.clone()
        with torch.no_grad():
            for _ in range(6):
                p, v = net(p, v, t, r)
        travel[friction is None] = float((p - floor)[..., 0].mean())
        assert bool(torch.isfinite(p).all())
    assert travel[False] < 0.8 * travel[True]  # 3.2 cm instead of 4.9 cm


# ------------------------------------------------------------------------------- validation
@pytest.mark.parametrize("friction, message", [
    ([(0.5, 0.3)], "one .static, kinetic. pair per object: 2 objects, got 1"),
    ([(0.5, 0.3), (0.1,)], r"friction\[1\] must be a \(static, kinetic\) pair"),
    ([(0.5, 0.3), (-0.1, 0.0)], r"friction\[1\] static coefficient must be finite and >= 0, got -0.1"),
    ([(0.5, float("nan")), (0.1, 0.0)], r"friction\[0\] kinetic coefficient must be finite and >= 0, got nan"),
    ([(0.5, 0.3), (0.1, float("inf"))], r"friction\[1\] kinetic coefficient must be finite"),
    ([(0.5, 0.3), ("a", 0.1)], r"friction\[1\] static coefficient must be a number"),
    ("0.5", "sequence of .static, kinetic. pairs"),
])
def test_bad_friction_is_rejected_by_name(friction, message) -> None:
    """Wrong length, a non-pair, negative, NaN, inf or non-number coefficients raise a ValueError that names them."""
    sdfs = [BoxSDF((0.1, 0.1, 0.1)), BoxSDF((0.2, 0.2, 0.2))]
    with pytest.raises(ValueError, match=message):
        SPNet(SPNetConfig(), sdfs=sdfs, friction=friction)
    with pytest.raises(ValueError, match=message):
        SDFCollision(sdfs, friction=friction)


def test_check_friction_accepts_pairs_and_allows_static_below_kinetic() -> None:
    """Valid coefficients come back as float pairs; μ_s < μ_k is allowed; an SPNet without objects takes ()."""
    assert check_friction([(1, 0.5), (0.2, 0.4)], 2) == ((1.0, 0.5), (0.2, 0.4))
    assert check_friction(None, 3) is None
    assert SPNet(SPNetConfig(), friction=()).friction is None
    with pytest.raises(ValueError, match="start must have the shape"):
        SDFCollision([BoxSDF((0.1, 0.1, 0.1))], friction=[(0.1, 0.1)])(
            torch.zeros(1, 2, 3), torch.zeros(1, 1, 3), identity_rotation(1, 1), start=torch.zeros(1, 3, 3))
