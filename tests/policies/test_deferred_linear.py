"""DeferredWeightLinear: the weight gradient summed once per backward pass, for dense and sparse inputs, equal to
torch.nn.Linear's in float64."""

from __future__ import annotations

import copy
import pickle

import pytest
import torch

from spnets_gym.policies.deferred_linear import (
    DeferredWeightLinear,
    _SparseTappedLinear,
    _TappedLinear,
    _WeightTap,
    _WeightUses,
)


def _chained(layer: torch.nn.Module, x: torch.Tensor, steps: int) -> torch.Tensor:
    """``steps`` uses of one square layer in a chain, as a rollout calls its policy at every step."""
    total = torch.zeros((), dtype=x.dtype)
    for _ in range(steps):
        x = torch.tanh(layer(x))
        total = total + (x * x).sum()
    return total


def test_deferred_weight_gradient_equals_the_plain_layers() -> None:
    """Float64: five chained uses, backpropagated in two windows (two tap nodes), give the weight, bias and input
    gradients of :class:`torch.nn.Linear` to round-off; gradcheck passes; a forward without autograd, a copy and
    a pickle need no tap."""
    torch.manual_seed(0)
    plain = torch.nn.Linear(6, 6, dtype=torch.float64)
    deferred = DeferredWeightLinear(6, 6, dtype=torch.float64)
    deferred.load_state_dict(plain.state_dict())
    x = torch.randn(3, 6, dtype=torch.float64, requires_grad=True)
    grads = []
    for layer in (plain, deferred):
        x.grad = None
        _chained(layer, x, 3).backward()
        _chained(layer, x, 2).backward()  # a second window: a new tap, the gradients add up
        grads.append([layer.weight.grad.clone(), layer.bias.grad.clone(), x.grad.clone()])
    for a, b in zip(*grads):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)

    def tapped(weight: torch.Tensor, bias: torch.Tensor, inputs: torch.Tensor) -> torch.Tensor:
        uses = _WeightUses()
        view = _WeightTap.apply(weight, uses)
        for _ in range(3):
            inputs = torch.tanh(_TappedLinear.apply(inputs, view, bias, uses))
        return inputs

    leaves = (deferred.weight.detach().clone(), deferred.bias.detach().clone(), x.detach().clone())
    assert torch.autograd.gradcheck(tapped, tuple(t.requires_grad_(True) for t in leaves))
    with torch.no_grad():
        assert torch.equal(deferred(x), plain(x))
    deferred(x)  # leaves a tap on the layer
    for copied in (copy.deepcopy(deferred), pickle.loads(pickle.dumps(deferred))):
        assert torch.equal(copied.weight, deferred.weight) and copied._tap is None


def test_a_changed_weight_or_a_spent_tap_gets_a_new_tap() -> None:
    """An abandoned forward's tap is reused while the weight is unchanged, replaced after an in-place change
    (the optimizer's step) and after a backward has used it."""
    layer = DeferredWeightLinear(4, 2)
    x = torch.randn(5, 4)
    layer(x)
    first = layer._tap
    layer(x)
    assert layer._tap is first
    with torch.no_grad():
        layer.weight.add_(1.0)
    layer(x).sum().backward()
    second = layer._tap
    assert second is not first and second[1].spent
    torch.testing.assert_close(layer.weight.grad, torch.ones(2, 5) @ x)
    layer(x)
    assert layer._tap is not second
    batch = torch.randn(3, 5, 4)
    torch.testing.assert_close(layer(batch), torch.nn.functional.linear(batch, layer.weight, layer.bias))


def test_an_optimizer_step_renews_the_tap_and_its_channel_sums() -> None:
    """Fused Adam writes the weight without counting a version: after its step a sparse use still sees the new
    weight (the tap, and the channel sums it keeps, are renewed), where an abandoned forward left a tap."""
    generator = torch.Generator().manual_seed(4)
    channels, positions = 2, 5
    layer = DeferredWeightLinear(channels * positions, 3, dtype=torch.float64)
    index = torch.tensor([1, 4])
    x, active, background = _sparse_input(2, channels, positions, index, generator)
    layer.forward_sparse(active, index, background)  # abandoned: no backward spends its tap
    first = layer._tap
    optimizer = torch.optim.Adam(layer.parameters(), lr=0.5, fused=True)
    layer.weight.grad = torch.ones_like(layer.weight)
    layer.bias.grad = torch.ones_like(layer.bias)
    version = layer.weight._version
    optimizer.step()
    assert layer.weight._version == version  # what the step counter is for
    y = layer.forward_sparse(active, index, background)
    assert layer._tap is not first
    torch.testing.assert_close(y, torch.nn.functional.linear(x, layer.weight, layer.bias), rtol=1e-12, atol=1e-12)


def _sparse_input(batch: int, channels: int, positions: int, index: torch.Tensor,
                  generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(x (B, C·P), active (B, C, P_a), background (C,))``: ``x`` equals the background but at ``index``."""
    background = torch.randn(channels, dtype=torch.float64, generator=generator)
    active = torch.randn(batch, channels, index.numel(), dtype=torch.float64, generator=generator)
    x = background[None, :, None].repeat(batch, 1, positions)
    x[:, :, index] = active
    return x.flatten(1), active, background


def test_sparse_uses_equal_the_plain_layer_in_float64() -> None:
    """forward_sparse on inputs that are a per-channel background but at a few positions: mixed with dense uses
    in one backward window and over two windows, the outputs and the weight, bias, active-value and background
    gradients equal torch.nn.Linear's on the dense input to round-off; an empty index (all background) works;
    without autograd it equals the plain layer too."""
    generator = torch.Generator().manual_seed(1)
    channels, positions, out = 3, 7, 4
    plain = torch.nn.Linear(channels * positions, out, dtype=torch.float64)
    deferred = DeferredWeightLinear(channels * positions, out, dtype=torch.float64)
    deferred.load_state_dict(plain.state_dict())
    indices = [torch.tensor([0, 3, 6]), torch.tensor([2]), torch.tensor([], dtype=torch.long), torch.tensor([5, 1])]
    inputs = [_sparse_input(2, channels, positions, index, generator) for index in indices]
    leaves = [(x.clone().requires_grad_(), active.clone().requires_grad_(), background.clone().requires_grad_())
              for x, active, background in inputs]
    results = []
    for layer in (plain, deferred):
        layer.zero_grad()
        for window in ((0, 1), (2, 3)):
            total = torch.zeros((), dtype=torch.float64)
            for k in window:
                (x, active, background), index = leaves[k], indices[k]
                y = layer(x) if layer is plain else layer.forward_sparse(active, index, background)
                total = total + (torch.tanh(y) * torch.arange(1.0, out + 1, dtype=torch.float64)).sum()
            total = total + layer(leaves[window[0]][0].detach()).square().sum()  # a dense use in the window
            total.backward()
        results.append([layer.weight.grad.clone(), layer.bias.grad.clone()])
    for (x, active, background), index in zip(leaves, indices):  # d/d(active), d/d(background) from the dense x
        grad_x = x.grad.view(-1, channels, positions)
        outside = torch.ones(positions, dtype=torch.bool)
        outside[index] = False
        torch.testing.assert_close(active.grad, grad_x[:, :, index], rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(background.grad, grad_x[:, :, outside].sum((0, 2)), rtol=1e-12, atol=1e-12)
    for a, b in zip(*results):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)
    with torch.no_grad():
        for (x, active, background), index in zip(inputs, indices):
            torch.testing.assert_close(deferred.forward_sparse(active, index, background), plain(x),
                                       rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError, match=r"active must be \(B, C, P_a\) = \(B, 3, 2\)"):
        deferred.forward_sparse(torch.zeros(2, 3, 5, dtype=torch.float64), indices[3], inputs[3][2])


def test_sparse_tapped_linear_passes_gradcheck() -> None:
    """Float64 gradcheck of two sparse uses and one dense use of one tapped weight: the weight, bias, active
    values and backgrounds."""
    generator = torch.Generator().manual_seed(2)
    channels, positions, out = 2, 5, 3
    first, second = torch.tensor([1, 4]), torch.tensor([0, 2, 3])
    _, active_1, background_1 = _sparse_input(2, channels, positions, first, generator)
    _, active_2, background_2 = _sparse_input(3, channels, positions, second, generator)
    dense = torch.randn(2, channels * positions, dtype=torch.float64, generator=generator)
    weight = torch.randn(out, channels * positions, dtype=torch.float64, generator=generator)
    bias = torch.randn(out, dtype=torch.float64, generator=generator)

    def layer(weight: torch.Tensor, bias: torch.Tensor, active_1: torch.Tensor, background_1: torch.Tensor,
              active_2: torch.Tensor, background_2: torch.Tensor) -> torch.Tensor:
        uses = _WeightUses()
        view = _WeightTap.apply(weight, uses)
        sums = weight.detach().view(out, channels, positions).sum(-1)
        y_1 = _SparseTappedLinear.apply(active_1 - background_1[:, None], background_1, view, bias, first, sums, uses)
        y_2 = _SparseTappedLinear.apply(active_2 - background_2[:, None], background_2, view, bias, second, sums,
                                        uses)
        y_3 = _TappedLinear.apply(dense, view, bias, uses)
        return torch.cat([torch.tanh(y_1), y_2.square(), y_3])

    leaves = (weight, bias, active_1, background_1, active_2, background_2)
    assert torch.autograd.gradcheck(layer, tuple(t.clone().requires_grad_(True) for t in leaves))
