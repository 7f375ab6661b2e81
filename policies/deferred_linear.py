"""A linear layer whose weight gradient is summed once per backward pass, for dense or mostly constant inputs.

A rollout calls its policy at every step. A plain :class:`torch.nn.Linear` then writes a full ``(out, in)``
weight gradient at every step of the backward and adds it to the last: for the CNN policy's hidden layer,
4.7 M entries a step. :class:`DeferredWeightLinear` records each use instead and sums the weight gradient once,
when the backward pass has gone through every use of the weight.

Its :meth:`DeferredWeightLinear.forward_sparse` takes an input that equals a per-channel constant (the
*background*) everywhere but at a few positions. That is the CNN's convolution features on the camera labels:
where a 3 × 3 patch of the image is all zero, the feature is ``activation(conv bias)``. The product then costs
what the active positions cost: ``x Wᵀ = (x − β) Wᵀ + β Wᵀ``, where ``x − β`` is zero outside the active
positions and ``β Wᵀ`` needs only the weight's sums over positions. The weight gradient is, per use,
``gᵀ(x − β)`` at the active positions plus ``(Σ_b g) ⊗ β`` broadcast over the positions; these too are summed
once per backward pass.

Both give the plain layer's values and gradients up to the order of the sums' round-off (tested in float64 in
``tests/policies/test_networks.py``). First-order gradients only (no double backward).
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn
from torch.optim.optimizer import register_optimizer_step_post_hook

__all__ = ["DeferredWeightLinear"]

#: Optimizer steps taken in this process (any ``torch.optim`` optimizer). A weight's version counter misses the
#: steps of PyTorch's fused Adam, which writes the parameters in place without counting: a tap made before a step
#: is renewed after it (:meth:`DeferredWeightLinear._tapped_weight`).
_optimizer_steps = 0


def _count_optimizer_step(_optimizer: torch.optim.Optimizer, _args: Any, _kwargs: Any) -> None:
    global _optimizer_steps
    _optimizer_steps += 1


register_optimizer_step_post_hook(_count_optimizer_step)


class _WeightUses:
    """A linear layer's uses in one backward pass, summed into the weight gradient once by :class:`_WeightTap`.

    Dense uses record their input ``(B_t, F)`` and output gradient ``(B_t, H)``; sparse uses (see
    :class:`_SparseTappedLinear`) their output gradient, input less the background ``(B_t, C, P_t)``, active
    positions ``(P_t,)`` and background ``(C,)``. ``channel_sums`` keeps the weight's sums over the positions
    ``(H, C)`` for the sparse uses: the weight does not change while its tap is current (see
    :meth:`DeferredWeightLinear._tapped_weight`), so they are summed once per tap, not at every use.
    """

    def __init__(self) -> None:
        self.inputs: list[Tensor] = []
        self.grads: list[Tensor] = []
        self.sparse: list[tuple[Tensor, Tensor, Tensor, Tensor]] = []
        self.channel_sums: Tensor | None = None
        self.spent = False


def _sparse_weight_gradient(uses: list[tuple[Tensor, Tensor, Tensor, Tensor]], shape: torch.Size) -> Tensor:
    """``Σ_t g_tᵀ x_t`` ``(H, C·P)`` for sparse uses: ``(Σ_b g) ⊗ β`` at every position, plus ``gᵀ(x − β)`` at
    the active ones (one ``index_add_`` over all uses)."""
    out_features, in_features = shape
    channels = uses[0][3].shape[0]
    outer = sum(grad.sum(0)[:, None] * background[None, :] for grad, _, _, background in uses)  # (H, C)
    total = outer[:, :, None].expand(out_features, channels, in_features // channels).contiguous()
    index = torch.cat([positions for _, _, positions, _ in uses])
    values = torch.cat([(grad.t() @ delta.flatten(1)).view(out_features, channels, -1)
                        for grad, delta, _, _ in uses], dim=2)
    total.index_add_(2, index, values)
    return total.view(out_features, in_features)


class _WeightTap(torch.autograd.Function):
    """The weight as a view whose backward runs once, after every use of it in the pass (the engine runs a node
    when all its consumers are done): there it sums the uses' weight gradients in one matrix product."""

    @staticmethod
    def forward(ctx: Any, weight: Tensor, uses: _WeightUses) -> Tensor:
        ctx.set_materialize_grads(False)
        ctx.uses = uses
        ctx.shape = weight.shape
        return weight.view_as(weight)

    @staticmethod
    def backward(ctx: Any, grad: Tensor | None) -> tuple[Tensor | None, None]:
        uses = ctx.uses
        uses.spent = True
        if uses.inputs:
            summed = torch.cat(uses.grads).t() @ torch.cat(uses.inputs)
            grad = summed if grad is None else grad + summed
        if uses.sparse:
            summed = _sparse_weight_gradient(uses.sparse, ctx.shape)
            grad = summed if grad is None else grad + summed
        uses.inputs.clear()
        uses.grads.clear()
        uses.sparse.clear()
        return grad, None


class _TappedLinear(torch.autograd.Function):
    """``x Wᵀ + b`` whose backward leaves the weight gradient to the tap (it records ``x`` and the gradient)."""

    @staticmethod
    def forward(ctx: Any, x: Tensor, weight: Tensor, bias: Tensor | None, uses: _WeightUses) -> Tensor:
        ctx.save_for_backward(x, weight)
        ctx.uses = uses
        out = x @ weight.t()
        return out if bias is None else out + bias

    @staticmethod
    def backward(ctx: Any, grad: Tensor) -> tuple[Tensor | None, None, Tensor | None, None]:
        x, weight = ctx.saved_tensors
        if ctx.needs_input_grad[1]:
            ctx.uses.inputs.append(x)
            ctx.uses.grads.append(grad)
        grad_x = grad @ weight if ctx.needs_input_grad[0] else None
        grad_bias = grad.sum(0) if ctx.needs_input_grad[2] else None
        return grad_x, None, grad_bias, None


def _sparse_product(delta: Tensor, background: Tensor, weight: Tensor, index: Tensor,
                    channel_sums: Tensor) -> tuple[Tensor, Tensor]:
    """``(x Wᵀ (B, H), the weight's active columns (H, C, P_a))`` for ``x`` given as in
    :meth:`DeferredWeightLinear.forward_sparse` (``delta = x − β`` at the active positions)."""
    out_features, channels = channel_sums.shape
    active_weight = weight.view(out_features, channels, -1).index_select(2, index)
    out = delta.flatten(1) @ active_weight.reshape(out_features, -1).t() + background @ channel_sums.t()
    return out, active_weight


class _SparseTappedLinear(torch.autograd.Function):
    """``x Wᵀ + b`` for ``x`` equal to the background but at the active positions; the tap sums the weight
    gradient (this node records the output gradient, ``delta``, the positions and the background)."""

    @staticmethod
    def forward(ctx: Any, delta: Tensor, background: Tensor, weight: Tensor, bias: Tensor | None, index: Tensor,
                channel_sums: Tensor, uses: _WeightUses) -> Tensor:
        out, active_weight = _sparse_product(delta, background, weight, index, channel_sums)
        ctx.save_for_backward(delta, background, active_weight, channel_sums, index)
        ctx.uses = uses
        return out if bias is None else out + bias

    @staticmethod
    def backward(ctx: Any, grad: Tensor) -> tuple[Tensor | None, ...]:
        delta, background, active_weight, channel_sums, index = ctx.saved_tensors
        if ctx.needs_input_grad[2]:
            ctx.uses.sparse.append((grad, delta, index, background))
        grad_delta = (grad @ active_weight.flatten(1)).view_as(delta) if ctx.needs_input_grad[0] else None
        summed = grad.sum(0)
        grad_background = summed @ channel_sums if ctx.needs_input_grad[1] else None
        grad_bias = summed if ctx.needs_input_grad[3] else None
        return grad_delta, grad_background, None, grad_bias, None, None, None


class DeferredWeightLinear(nn.Linear):
    """:class:`torch.nn.Linear` whose weight gradient is summed once per backward pass, not once per use.

    Each use records its input and output gradient, and one matrix product over all of them gives the same
    gradient (up to the order of the sums' round-off). The weight enters the graph through one tap node per
    backward pass: it is made at the first use under autograd, and again after a backward has used it, after
    an in-place change of the weight (its version counter) and after any ``torch.optim`` optimizer's step (which
    PyTorch's fused Adam takes without counting a version).
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._tap: tuple[Tensor, _WeightUses, int, int] | None = None

    def _tapped_weight(self) -> tuple[Tensor, _WeightUses]:
        """The current backward pass's tap: the weight's view in the graph and its uses."""
        weight = self.weight
        tap = self._tap
        if tap is None or tap[1].spent or tap[2] != weight._version or tap[3] != _optimizer_steps:
            uses = _WeightUses()
            tap = self._tap = (_WeightTap.apply(weight, uses), uses, weight._version, _optimizer_steps)
        return tap[0], tap[1]

    def forward(self, x: Tensor) -> Tensor:
        if not (torch.is_grad_enabled() and self.weight.requires_grad):
            return super().forward(x)
        weight, uses = self._tapped_weight()
        rows = x.reshape(-1, x.shape[-1])  # (..., in) as (rows, in), as nn.Linear takes any leading shape
        return _TappedLinear.apply(rows, weight, self.bias, uses).reshape(*x.shape[:-1], self.out_features)

    def forward_sparse(self, active: Tensor, index: Tensor, background: Tensor) -> Tensor:
        """The layer on inputs ``x (B, C·P)`` (``C`` channels of ``P`` positions, channel-major as
        ``Tensor.flatten`` of ``(B, C, P)`` lays them out) that equal ``background[c]`` at every position but
        the active ones.

        Args:
            active: ``x`` at the active positions ``(B, C, P_a)``.
            index: the active positions ``(P_a,)`` int64 in ``[0, P)``, distinct (empty: ``x`` is the
                background everywhere).
            background: ``(C,)``.

        Returns:
            ``x Wᵀ + b`` ``(B, out_features)``, with autograd to ``active``, ``background``, the weight and bias.
        """
        channels = background.shape[0]
        if active.dim() != 3 or active.shape[1:] != (channels, index.shape[0]) or self.in_features % channels:
            raise ValueError(f"forward_sparse: active must be (B, C, P_a) = (B, {channels}, {index.shape[0]}) "
                             f"with C dividing in_features = {self.in_features}, got {tuple(active.shape)}")
        delta = active - background[:, None]
        weight = self.weight
        if not (torch.is_grad_enabled() and weight.requires_grad):
            out = _sparse_product(delta, background, weight, index, self._channel_sums(weight, channels))[0]
            return out if self.bias is None else out + self.bias
        tapped, uses = self._tapped_weight()
        if uses.channel_sums is None or uses.channel_sums.shape[1] != channels:  # once per tap
            uses.channel_sums = self._channel_sums(weight.detach(), channels)
        return _SparseTappedLinear.apply(delta, background, tapped, self.bias, index, uses.channel_sums, uses)

    def _channel_sums(self, weight: Tensor, channels: int) -> Tensor:
        """The weight's sums over the positions ``(H, C)``, for :func:`_sparse_product`'s ``β Wᵀ``."""
        return weight.view(self.out_features, channels, -1).sum(-1)

    def __getstate__(self) -> dict[str, Any]:  # copies and pickles start without a tap (it holds a graph)
        state = super().__getstate__()
        return {**state, "_tap": None}
