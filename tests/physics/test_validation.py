"""Accuracy and validation metrics (spnets_gym.validation) against hand-computed values."""

from __future__ import annotations

import math

import pytest
import torch

from spnets_gym.physics.pbf import FluidParams, PhysicsTerms, SPNet, SPNetConfig
from spnets_gym.validation import (
    MARTIN_MOYCE_1952,
    compression_error,
    kinetic_energy,
    martin_moyce_error,
    particle_set_iou,
    position_error,
    stability_check,
    surge_front,
)

DTYPE = torch.float64


def test_particle_set_iou_counts_matched_particles_of_both_sets() -> None:
    """Identical sets give 1, far sets 0; a hand-counted partial overlap and different sizes match the paper's rule."""
    a = torch.tensor([[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0]], dtype=DTYPE)
    assert float(particle_set_iou(a, a)[0]) == 1.0
    assert float(particle_set_iou(a, a + 10.0)[0]) == 0.0
    # b matches a[0] (1 cm away) and a[1] (2 cm); its third particle is 4 cm from a[2]: 2 + 2 of 6 matched.
    b = a + torch.tensor([[0.01, 0, 0], [0.0, 0.02, 0], [0.0, 0, 0.04]], dtype=DTYPE)
    assert float(particle_set_iou(a, b)[0]) == pytest.approx(4 / 6)
    assert float(particle_set_iou(a, b, epsilon=0.05)[0]) == pytest.approx(1.0)
    # Another resolution: two particles near a[0] and none elsewhere: 2 + 1 matched of 5.
    c = torch.tensor([[0.005, 0, 0], [-0.005, 0, 0]], dtype=DTYPE)
    assert float(particle_set_iou(a, c)[0]) == pytest.approx(3 / 5)
    empty = torch.zeros(0, 3, dtype=DTYPE)
    assert float(particle_set_iou(empty, empty)[0]) == 1.0
    assert float(particle_set_iou(a, empty)[0]) == 0.0


def test_position_compression_and_energy() -> None:
    """Position error, compression over compressed particles only, and kinetic energy on known inputs."""
    p = torch.zeros(1, 4, 3, dtype=DTYPE)
    q = p.clone()
    q[0, 0, 0] = 0.3
    q[0, 1, 1] = 0.1
    mean, maximum = position_error(p, q)
    assert float(mean[0]) == pytest.approx(0.1) and float(maximum[0]) == pytest.approx(0.3)
    rho = torch.tensor([[0.8, 1.0, 1.1, 1.3]], dtype=DTYPE) * 500.0
    average, top = compression_error(rho, 500.0)
    assert float(average[0]) == pytest.approx(0.2) and float(top[0]) == pytest.approx(0.3)
    average, top = compression_error(torch.full((1, 3), 400.0, dtype=DTYPE), 500.0)
    assert float(average[0]) == 0.0 and float(top[0]) == 0.0
    v = torch.zeros(1, 2, 3, dtype=DTYPE)
    v[0, 0, 0], v[0, 1, 2] = 2.0, 1.0
    assert float(kinetic_energy(v, 0.5)[0]) == pytest.approx(0.5 * 0.5 * 5.0)
    with pytest.raises(ValueError, match="equal shapes"):
        position_error(p, torch.zeros(1, 3, 3, dtype=DTYPE))


def test_martin_moyce_error_and_surge_front() -> None:
    """The reference scores 0 against itself, a 10 % longer front scores 0.1; a lattice column's front is a."""
    a, g = 0.2, 9.8
    scale = math.sqrt(2 * g / a)
    times = [t / scale for t, _ in MARTIN_MOYCE_1952]
    fronts = [z * a for _, z in MARTIN_MOYCE_1952]
    exact = martin_moyce_error(times, fronts, column_width=a)
    assert exact.mean_relative_error == pytest.approx(0.0, abs=1e-12)
    assert all(0.8 <= t <= 3.0 for t, _, _ in exact.points) and len(exact.points) == 12
    longer = martin_moyce_error(times, [1.1 * f for f in fronts], column_width=a)
    assert longer.mean_relative_error == pytest.approx(0.1)
    spacing = 0.02
    x = (torch.arange(10, dtype=DTYPE) + 0.5) * spacing
    column = torch.stack([x, torch.zeros_like(x), torch.zeros_like(x)], dim=-1)
    assert float(surge_front(column, spacing=spacing)[0]) == pytest.approx(a)
    with pytest.raises(ValueError, match="window"):
        martin_moyce_error([0.0, 0.01], [a, a], column_width=a)


def test_stability_check_passes_a_calm_case_and_flags_a_blow_up() -> None:
    """A free falling pair passes; the paper's explicit viscosity at λ_v = 400 fails on speed."""
    p = torch.tensor([[[0.0, 0.0, 0.0], [0.06, 0.0, 0.0]]], dtype=DTYPE)
    net = SPNet(SPNetConfig(), FluidParams(dtype=DTYPE))
    report = stability_check(net, p, torch.zeros_like(p), steps=10)
    assert report.passed and report.finite_gradients and report.max_speed == pytest.approx(9.8 / 6, rel=1e-6)
    gen = torch.Generator().manual_seed(0)
    axes = torch.arange(6, dtype=DTYPE) * 0.05
    block = torch.stack(torch.meshgrid(axes, axes, axes, indexing="ij"), -1).reshape(1, -1, 3)
    v = 0.5 * torch.randn(block.shape, generator=gen, dtype=DTYPE)
    terms = PhysicsTerms(pressure=False, cohesion=False, surface_tension=False)
    explicit = SPNet(SPNetConfig(gravity=(0, 0, 0), terms=terms, viscosity_limit=None, iterations=0),
                     FluidParams(viscosity=400.0, dtype=DTYPE))
    report = stability_check(explicit, block, v, steps=5, gradient_steps=2)
    assert not report.passed and not report.speed_bounded
    assert stability_check(net, p, v[:, :2], steps=3, inside=lambda q, t: False).contained is False
