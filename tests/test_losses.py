"""spnets_gym.losses: the state and image losses that identification and gradient trainers share."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import spnets_gym.identify as identify
import spnets_gym.losses as losses


def test_identify_re_exports_the_shared_losses() -> None:
    """identify re-exports the very functions of spnets_gym.losses; the ambiguous name `project` is gone."""
    for name in losses.__all__:
        assert getattr(identify, name) is getattr(losses, name)
    assert not hasattr(identify, "project")


def test_l1_state_loss_value_and_gradient() -> None:
    """l1_state_loss is mean|ΔP| + w_v mean|ΔV|, masked by `observed`, with the L1 gradient sign(Δ)/count."""
    pred_p = torch.tensor([[[1.0, 2.0, 3.0], [0.0, 0.0, 0.0]]], dtype=torch.float64, requires_grad=True)
    true_p = torch.zeros(1, 2, 3, dtype=torch.float64)
    vel = torch.full((1, 2, 3), 0.5, dtype=torch.float64)
    loss = losses.l1_state_loss(pred_p, vel, true_p, torch.zeros_like(vel), velocity_weight=2.0)
    assert float(loss.detach()) == (1 + 2 + 3) / 6 + 2.0 * 0.5
    loss.backward()
    torch.testing.assert_close(pred_p.grad, torch.tensor([[[1.0, 1.0, 1.0], [0.0, 0.0, 0.0]]],
                                                         dtype=torch.float64) / 6)
    observed = torch.tensor([[True, False]])
    masked = losses.l1_state_loss(pred_p, vel, true_p, vel, observed=observed)
    assert float(masked.detach()) == (1 + 2 + 3) / 3


def test_particle_moments_are_the_per_axis_mean_and_spread() -> None:
    """particle_moments matches numpy's mean and population std per axis over any leading shape; one particle
    has a zero spread with a finite gradient (the variance is floored before the square root)."""
    generator = torch.Generator().manual_seed(0)
    points = torch.randn(4, 2, 7, 3, generator=generator, dtype=torch.float64)
    moments = losses.particle_moments(points)
    assert moments.shape == (4, 2, 6)
    array = points.numpy()
    np.testing.assert_allclose(moments[..., :3].numpy(), array.mean(-2), rtol=0, atol=1e-12)
    np.testing.assert_allclose(moments[..., 3:].numpy(), array.std(-2), rtol=0, atol=1e-12)
    single = torch.ones(1, 1, 3, dtype=torch.float64, requires_grad=True)
    losses.particle_moments(single).sum().backward()
    assert torch.isfinite(single.grad).all()
    with pytest.raises(ValueError, match="N >= 1"):
        losses.particle_moments(torch.zeros(1, 0, 3))


def test_moment_loss_ignores_correspondence_and_counts_the_bulk_motion() -> None:
    """The moments loss is 0 for a permuted copy and for a set of another size with the same moments, equals the
    mean |Δ| of the moments for a shifted and a stretched set, passes gradcheck, and names bad shapes."""
    generator = torch.Generator().manual_seed(1)
    truth = torch.randn(3, 2, 10, 3, generator=generator, dtype=torch.float64)
    permuted = truth[:, :, torch.randperm(10, generator=generator)]
    assert float(losses.moment_loss(permuted, truth)) < 1e-12
    doubled = torch.cat([truth, truth], dim=2)  # 20 particles, the same mean and spread
    assert float(losses.moment_loss(doubled, truth)) < 1e-12
    shift = torch.tensor([0.3, 0.0, 0.0], dtype=torch.float64)
    assert float(losses.moment_loss(truth + shift, truth)) == pytest.approx(0.3 / 6)
    mean = truth.mean(-2, keepdim=True)
    stretched = mean + 2.0 * (truth - mean)
    expected = (truth.numpy().std(-2)).mean() / 2  # the spreads double; the means stay: mean of |Δ| over 6 moments
    assert float(losses.moment_loss(stretched, truth)) == pytest.approx(expected, rel=1e-9)
    assert float(losses.moment_loss(truth[0], truth[0] + shift)) == pytest.approx(0.3 / 6)  # (B, N, 3) works too
    prediction = truth.clone().requires_grad_()
    assert torch.autograd.gradcheck(lambda p: losses.moment_loss(p, truth + 0.1 * truth.square()), (prediction,))
    with pytest.raises(ValueError, match="same T, B and D"):
        losses.moment_loss(truth, truth[:2])
    with pytest.raises(ValueError, match="same T, B and D"):
        losses.moment_loss(truth[..., :2], truth)
