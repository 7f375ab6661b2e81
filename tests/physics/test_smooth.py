"""The smooth variants of the step (SPNetConfig.smooth): same physics away from the switches, C¹ everywhere."""

from __future__ import annotations

import torch

from spnets_gym.physics import BoxSDF, FluidParams, SPNet, SPNetConfig
from spnets_gym.physics.pbf import _smooth_max_one, _smooth_relu, _soft_cap


def _net(smooth: bool) -> SPNet:
    config = SPNetConfig(smoothing_radius=0.1, particle_spacing=0.05, max_speed=3.0, smooth=smooth)
    return SPNet(config, FluidParams(cohesion=0.1, viscosity=60.0), sdfs=[BoxSDF([0.3, 0.3, 0.3], inside_out=True)]).double()


def _block(seed: int = 0) -> torch.Tensor:
    axis = torch.arange(4, dtype=torch.float64) * 0.05 - 0.075
    grid = torch.stack(torch.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(1, -1, 3)
    grid[..., 1] += 0.1
    return grid + 0.01 * torch.rand(grid.shape, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)


def test_the_smooth_switches_equal_the_hard_ones_away_from_the_switch() -> None:
    """Soft relu, max and caps equal the hard ones far from their switch and are C¹ at it."""
    x = torch.tensor([-1.0, 0.0, 0.5, 2.0], dtype=torch.float64)
    assert torch.allclose(_smooth_relu(x, 0.1), torch.tensor([0.0, 0.0, 0.45, 1.95], dtype=torch.float64))
    assert abs(float(_smooth_max_one(torch.tensor(5.0))) - 5.0) < 0.01
    assert abs(float(_smooth_max_one(torch.tensor(-3.0))) - 1.0) < 0.01
    assert float(_soft_cap(torch.tensor(0.25), 1.0)) > 0.9995 and float(_soft_cap(torch.tensor(100.0), 1.0)) * 10 < 1.01
    zero = torch.zeros(3, dtype=torch.float64, requires_grad=True)  # a zero correction or velocity
    (grad,) = torch.autograd.grad((zero * _soft_cap((zero * zero).sum(), 0.1)).sum(), zero)
    assert torch.isfinite(grad).all()
    at = torch.tensor([0.0, 0.1], dtype=torch.float64, requires_grad=True)  # the relu's two joints
    (slope,) = torch.autograd.grad(_smooth_relu(at, 0.1).sum(), at)
    assert torch.allclose(slope, torch.tensor([0.0, 1.0], dtype=torch.float64))


def test_smooth_step_stays_close_to_the_hard_step() -> None:
    """Ten steps of a jittered block falling onto the floor: the centres of mass agree within 2 mm and every
    particle within 1 cm (h = 10 cm; the splash differs a little: the smooth count relaxes another way)."""
    p_hard = p_smooth = _block()
    v_hard = v_smooth = torch.zeros_like(p_hard)
    pose = (torch.zeros(1, 1, 3, dtype=torch.float64), torch.tensor([[[1.0, 0, 0, 0]]], dtype=torch.float64))
    hard, smooth = _net(False), _net(True)
    for _ in range(10):
        p_hard, v_hard = hard(p_hard, v_hard, *pose)
        p_smooth, v_smooth = smooth(p_smooth, v_smooth, *pose)
    assert float((p_hard - p_smooth).detach().norm(dim=-1).max()) < 1e-2
    assert float((p_hard.mean(dim=1) - p_smooth.mean(dim=1)).detach().norm()) < 2e-3


def test_smooth_step_gradcheck() -> None:
    """gradcheck (float64) of the smooth step w.r.t. positions and velocities on 8 particles in a box, one of
    them isolated and at rest (zero correction and velocity: the soft caps' gradient must stay finite)."""
    net = _net(True)
    positions = _block()[:, :8].clone()
    positions[0, 0] = torch.tensor([0.25, -0.2, 0.25], dtype=torch.float64)
    positions.requires_grad_(True)
    velocities = 0.1 * torch.randn(positions.shape, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    velocities[0, 0] = 0.0
    velocities.requires_grad_(True)
    pose = (torch.zeros(1, 1, 3, dtype=torch.float64), torch.tensor([[[1.0, 0, 0, 0]]], dtype=torch.float64))
    assert torch.autograd.gradcheck(lambda p, v: net(p, v, *pose), (positions, velocities), eps=1e-6, atol=1e-5)
