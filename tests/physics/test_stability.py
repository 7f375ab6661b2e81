"""A fast subset of the stiff/extreme sweep (benchmarks/stability.py): pass = finite, finite gradients, contained, bounded."""

from __future__ import annotations

import pytest
import torch

from spnets_gym.physics.pbf import FluidParams, SPNet, SPNetConfig
from spnets_gym.physics.sdf import BoxSDF
from spnets_gym.validation import stability_check

DTYPE = torch.float64
IDENTITY = torch.tensor([1.0, 0.0, 0.0, 0.0])


def lattice(counts, spacing, origin, dtype=DTYPE):
    axes = [torch.arange(n, dtype=dtype) * spacing + o + spacing / 2 for n, o in zip(counts, origin)]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(1, -1, 3)


def boxed(size, config: SPNetConfig, params: FluidParams, dtype=DTYPE):
    """A net with a closed box (lower corner at the origin), its pose function and a containment test."""
    half = [s / 2 for s in size]
    net = SPNet(config, params, sdfs=[BoxSDF(half, inside_out=True)])
    pose = (torch.tensor(half, dtype=dtype).reshape(1, 1, 3), IDENTITY.to(dtype).reshape(1, 1, 4))
    upper = torch.tensor(size, dtype=dtype)
    return net, (lambda t: pose), (lambda p, t: bool(((p >= -1e-5) & (p <= upper + 1e-5)).all()))


@pytest.mark.parametrize("rate, limit, passes", [(60, 1.0, True), (60, None, True), (30, 1.0, True),
                                                (30, None, False)])
def test_explicit_viscosity_diverges_past_its_limit_and_the_default_cap_is_stable(rate, limit, passes) -> None:
    """λ_v = 120 on a falling block: the paper's explicit update survives Δt = 1/60 (blend ≈ 1.4) but not 1/30 (≈ 2.8).

    The default cap (blend factor ≤ 1) passes both.
    """
    net, poses, inside = boxed((0.3, 0.6, 0.3), SPNetConfig(timestep=1.0 / rate, viscosity_limit=limit),
                               FluidParams(viscosity=120.0, dtype=DTYPE))
    p = lattice((5, 5, 5), 0.05, (0.0, 0.05, 0.0))
    report = stability_check(net, p, torch.zeros_like(p), steps=rate // 3, poses=poses, inside=inside)
    assert report.passed is passes, report


def test_cohesion_scaled_with_timestep_keeps_a_resting_box_calm_at_small_dt() -> None:
    """Δt = 1/240, 8 passes: the paper's per-pass cohesion boils a resting liquid; scaled by (Δt/Δt₀)² it stays put."""
    p = lattice((6, 4, 6), 0.05, (0.0, 0.0, 0.0))
    heights = {}
    for reference in (1.0 / 60.0, None):
        config = SPNetConfig(timestep=1.0 / 240.0, iterations=8, tension_timestep=reference)
        net, poses, inside = boxed((0.3, 0.5, 0.3), config, FluidParams(dtype=DTYPE))
        q, v = p, torch.zeros_like(p)
        with torch.no_grad():
            for t in range(48):
                q, v = net(q, v, *poses(t))
        assert inside(q, 0)
        heights[reference] = float(q[..., 1].mean())
    start = float(p[..., 1].mean())
    assert abs(heights[1.0 / 60.0] - start) < 0.02  # settles within 2 cm of the lattice
    assert heights[None] > start + 0.04  # the liquid rises: boiling


def test_coincident_block_gradients_stay_finite_in_float32() -> None:
    """Every particle doubled (coincident pairs): 10-step gradients are finite in float32 (they were ~1e180 in float64)."""
    net, poses, inside = boxed((0.3, 0.5, 0.3), SPNetConfig(), FluidParams(dtype=torch.float32), dtype=torch.float32)
    p = lattice((3, 3, 3), 0.05, (0.05, 0.05, 0.05), dtype=torch.float32)
    p = torch.cat([p, p], dim=1)
    report = stability_check(net, p, torch.zeros_like(p), steps=10, poses=poses, inside=inside)
    assert report.passed, report
    assert report.gradient_norm < 1e12


def test_particles_spawned_deep_inside_an_object_are_ejected() -> None:
    """27 particles 5–10 cm deep in a solid cube hanging in a box leave it within two steps and stay bounded."""
    net = SPNet(SPNetConfig(), FluidParams(dtype=DTYPE),
                sdfs=[BoxSDF([0.3, 0.3, 0.3], inside_out=True), BoxSDF([0.1, 0.1, 0.1])])
    translation = torch.full((1, 2, 3), 0.3, dtype=DTYPE)
    rotation = IDENTITY.to(DTYPE).expand(1, 2, 4)
    p = lattice((3, 3, 3), 0.05, (0.225, 0.225, 0.225))

    def inside(q, t):
        out_of_cube = t < 2 or not bool(((q[0] - 0.3).abs() < 0.1 - 1e-4).all(dim=-1).any())
        return out_of_cube and bool(((q >= -1e-5) & (q <= 0.6 + 1e-5)).all())

    report = stability_check(net, p, torch.zeros_like(p), steps=20, poses=lambda t: (translation, rotation),
                             inside=inside)
    assert report.passed, report


@pytest.mark.parametrize("rate, iterations", [(30, 1), (120, 10)])
def test_timestep_and_iteration_extremes_pass(rate: int, iterations: int) -> None:
    """Δt = 1/30 with 1 pass and Δt = 1/120 with 10 passes: the default step passes on a falling block."""
    net, poses, inside = boxed((0.3, 0.6, 0.3), SPNetConfig(timestep=1.0 / rate, iterations=iterations),
                               FluidParams(dtype=DTYPE))
    p = lattice((4, 4, 4), 0.05, (0.0, 0.05, 0.0))
    report = stability_check(net, p, torch.zeros_like(p), steps=rate // 6, poses=poses, inside=inside)
    assert report.passed, report


@pytest.mark.parametrize("substeps, passes", [(1, False), (14, True)])
def test_shaken_thin_walled_container_holds_its_liquid_with_a_sized_sweep(substeps: int, passes: bool) -> None:
    """A closed shell with 2 cm walls (0.2 h) shaken by 0.5 h per step: one collision pass per step lets
    particles through; a sweep whose sub-steps keep the relative travel under half a wall holds them."""
    from spnets_gym.physics.sdf import BoxShellSDF

    inner, wall, h = 0.2, 0.02, 0.1
    net = SPNet(SPNetConfig(smoothing_radius=h, particle_spacing=0.05, collision_substeps=substeps),
                FluidParams(dtype=DTYPE), sdfs=[BoxShellSDF((inner,) * 3, wall).to(DTYPE)])
    start = torch.tensor([0.6, inner, inner], dtype=DTYPE)
    travel, leg = 0.5 * h, 4  # [m per step], steps per sweep of the shake

    def poses(t):
        phase = (t + 1) % (2 * leg)
        x = phase if phase <= leg else 2 * leg - phase
        return (start + torch.tensor([x * travel, 0.0, 0.0], dtype=DTYPE)).reshape(1, 1, 3), IDENTITY.to(DTYPE).reshape(1, 1, 4)

    def inside(q, t):
        return bool(((q[0] - poses(t)[0][0, 0]).abs() <= inner + wall).all())

    p = lattice((8, 4, 8), 0.05, (0.4, 0.0, 0.0))
    report = stability_check(net, p, torch.zeros_like(p), steps=24, poses=poses, inside=inside, gradient_steps=0)
    assert report.finite and report.contained is passes, report


def test_cohesion_per_step_does_not_grow_with_solver_passes() -> None:
    """With tension_iterations, one step's cohesion displacement is (to first order) the same at 3 and 6 passes;
    in the paper's per-pass form it doubles."""
    gen = torch.Generator().manual_seed(0)
    p = lattice((4, 4, 4), 0.05, (0.0, 0.0, 0.0)) + 0.004 * torch.rand(1, 64, 3, generator=gen, dtype=DTYPE)
    terms = dict(pressure=False, viscosity=False, surface_tension=False, collisions=False)
    from spnets_gym.physics.pbf import PhysicsTerms

    def displacement(iterations: int, reference: int | None) -> torch.Tensor:
        config = SPNetConfig(iterations=iterations, gravity=(0.0, 0.0, 0.0), terms=PhysicsTerms(**terms),
                             tension_iterations=reference, correction_limit=None)
        net = SPNet(config, FluidParams(cohesion=0.05, dtype=DTYPE))
        with torch.no_grad():
            q, _ = net(p, torch.zeros_like(p))
        return q - p

    three, six = displacement(3, 3), displacement(6, 3)
    paper_three, paper_six = displacement(3, None), displacement(6, None)
    torch.testing.assert_close(three, paper_three)  # unchanged at K = K₀
    assert float((six - three).norm() / three.norm()) < 0.05
    assert float(paper_six.norm() / paper_three.norm()) > 1.8
