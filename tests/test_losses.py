"""spnets_gym.losses: the state and image losses that identification and gradient trainers share."""

from __future__ import annotations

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
