"""Kernels: closed forms, the W_ω = −∂W_ρ/∂d identity and the corrected cohesion kernel's zeros."""

from __future__ import annotations

import math

import pytest
import torch

from spnets_gym.physics.kernels import KERNELS, cohesion, constant, dspiky, get_kernel, spiky

H = 0.1


def test_dspiky_is_negative_derivative_of_spiky() -> None:
    """W_ω(d) equals −dW_ρ/dd (autograd) everywhere inside the support."""
    d = torch.linspace(0.0, 0.999 * H, 200, dtype=torch.float64, requires_grad=True)
    (grad,) = torch.autograd.grad(spiky(d, H).sum(), d)
    torch.testing.assert_close(-grad, dspiky(d.detach(), H), rtol=1e-12, atol=0)


def test_spiky_closed_form_and_normalisation() -> None:
    """W_ρ matches 15/(πh³)(1−d/h)² and integrates to 2 over the ball (Macklin & Müller 3-D)."""
    assert float(spiky(torch.tensor(0.0, dtype=torch.float64), H)) == pytest.approx(15 / (math.pi * H**3))
    r = torch.linspace(0, H, 20001, dtype=torch.float64)
    integral = torch.trapezoid(spiky(r, H) * 4 * math.pi * r**2, r)
    assert float(integral) == pytest.approx(2.0, rel=1e-6)


@pytest.mark.parametrize("rest_fraction", [0.5, 0.4, 0.6])
def test_cohesion_zero_at_rest_distance_and_cutoff(rest_fraction: float) -> None:
    """W_c is −1 at 0 and vanishes at d₀·h and at h (the printed kernel is 4 at h for d₀ = 0.5)."""
    d = torch.tensor([0.0, rest_fraction * H, H], dtype=torch.float64)
    values = cohesion(d, H, rest_fraction)
    torch.testing.assert_close(values, torch.tensor([-1.0, 0.0, 0.0], dtype=torch.float64), atol=1e-12, rtol=0)
    x = torch.tensor(0.75, dtype=torch.float64)
    assert float(cohesion(x * H, H, 0.5)) == pytest.approx(-6 * 0.75**3 + 7 * 0.75**2 - 1)


def test_kernels_vanish_outside_support() -> None:
    """Every kernel is exactly zero for d ≥ h."""
    d = torch.tensor([H, 1.5 * H, 10 * H], dtype=torch.float64)
    for name, kernel in KERNELS.items():
        assert torch.all(kernel(d, H) == 0), name
    assert float(constant(torch.tensor(0.5 * H), H)) == 1.0


def test_unknown_kernel_is_rejected() -> None:
    """An unknown kernel name raises a ValueError that lists the known ones."""
    with pytest.raises(ValueError, match="spiky"):
        get_kernel("gaussian")
