"""Extra solver constraints in the PBF loop (SPNet.forward(constraints=...); paper appendix E)."""

from __future__ import annotations

import torch

from spnets_gym.physics.pbf import ConstraintContext, SPNet, SPNetConfig
from spnets_gym.physics.sdf import BoxSDF


def _block(count: int = 4) -> torch.Tensor:
    axis = torch.arange(count, dtype=torch.float64) * 0.05
    grid = torch.stack(torch.meshgrid(axis, axis + 0.3, axis, indexing="ij"), dim=-1).reshape(1, -1, 3)
    return grid + 0.003 * torch.sin(torch.arange(grid.numel(), dtype=torch.float64)).reshape(grid.shape)


def _net() -> SPNet:
    ground = BoxSDF((1.0, 0.1, 1.0))
    return SPNet(SPNetConfig(), sdfs=[ground]).double()


def _poses() -> tuple[torch.Tensor, torch.Tensor]:
    return torch.tensor([[[0.0, -0.1, 0.0]]], dtype=torch.float64), torch.tensor([[[1.0, 0.0, 0.0, 0.0]]],
                                                                                  dtype=torch.float64)


def test_no_constraint_is_bit_identical() -> None:
    """constraints=None and constraints=[] give exactly the plain step."""
    net, positions = _net(), _block()
    velocities = torch.zeros_like(positions)
    plain = net(positions, velocities, *_poses())
    for constraints in (None, []):
        other = net(positions, velocities, *_poses(), constraints=constraints)
        assert torch.equal(plain[0], other[0]) and torch.equal(plain[1], other[1])


def test_constraint_is_added_every_pass_and_moves_the_velocity() -> None:
    """A constant correction c per pass shifts the result by iterations·c (away from walls) and V' by that / Δt."""
    net, positions = _net(), _block()
    velocities = torch.zeros_like(positions)
    calls: list[ConstraintContext] = []
    shift = torch.tensor([1e-3, 0.0, 0.0], dtype=torch.float64)

    def constraint(points: torch.Tensor, context: ConstraintContext) -> torch.Tensor:
        calls.append(context)
        return shift.expand_as(points)

    plain = net(positions, velocities, *_poses())
    moved = net(positions, velocities, *_poses(), constraints=[constraint])
    assert [c.iteration for c in calls] == list(range(net.config.iterations))
    assert calls[0].translation is not None
    drift = (moved[0] - plain[0]).detach().mean(dim=1)[0]
    assert abs(float(drift[0]) - net.config.iterations * 1e-3) < 3e-4  # pairs move together: pressure barely changes
    assert float((moved[1] - plain[1]).detach().mean(dim=1)[0, 0]) > 0.5 * net.config.iterations * 1e-3 / net.config.timestep


def test_inactive_particles_get_no_constraint_correction() -> None:
    """Particles outside ``active`` are left where they are even when a constraint pushes them."""
    net, positions = _net(), _block(3)
    active = torch.ones(positions.shape[:2], dtype=torch.bool)
    active[0, :5] = False
    out, _ = net(positions, torch.zeros_like(positions), *_poses(), active=active,
                 constraints=[lambda p, c: torch.full_like(p, 1e-3)])
    assert torch.equal(out[0, :5], positions[0, :5])
