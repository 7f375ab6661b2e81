"""Fixtures of the physics tests."""

from __future__ import annotations

from collections.abc import Callable

import pytest
import torch

#: Steps of the scripted controller before a checked rollout, per scene (until liquid touches the
#: controlled object; before ~step 80 the catching loss is 0).
ADVANCE = {"plate": 5, "pouring": 40, "catching": 110}


def _advanced_state(scene, batch: int = 1, seed: int = 0):
    """``batch`` start states of ``scene`` advanced by its scripted controller to mid-task (:data:`ADVANCE`)."""
    state = scene.initial_state(batch, generator=torch.Generator().manual_seed(seed))
    with torch.no_grad():
        for _ in range(ADVANCE[scene.name]):
            state = scene.step(state, scene.scripted_control(state))
    return state


def _rollout_gradient(scene, state) -> tuple[torch.Tensor, torch.Tensor]:
    """Three steps from ``state`` at constant controls 0.3: the final positions and d(loss)/d(controls), where
    the loss is the scene loss of every step plus the positions' sum."""
    controls = torch.full((1, 3, scene.control_dim), 0.3, dtype=state.positions.dtype, requires_grad=True)
    x, loss = state, 0.0
    for t in range(3):
        x = scene.step(x, controls[:, t])
        loss = loss + scene.loss(x, controls[:, t]).sum() + x.positions.sum()
    (grad,) = torch.autograd.grad(loss, controls)
    return x.positions.detach(), grad


@pytest.fixture
def compare_paths() -> Callable:
    """``compare_paths(scene, switch)``: the scene advanced to mid-task, then a 3-step rollout and its control
    gradient with ``switch(True)`` (the compiled path) and ``switch(False)`` (the reference), which must agree
    (positions to 1e-12, gradients to 1e-8 relative; the gradient is not zero)."""

    def compare(scene, switch: Callable[[bool], None]) -> None:
        state = _advanced_state(scene)
        results = []
        for compiled in (True, False):
            switch(compiled)
            results.append(_rollout_gradient(scene, state))
        switch(True)
        torch.testing.assert_close(results[0][0], results[1][0], rtol=0, atol=1e-12)
        torch.testing.assert_close(results[0][1], results[1][1], rtol=1e-8, atol=1e-10)
        assert results[1][1].abs().sum() > 0

    return compare


@pytest.fixture
def advanced_state() -> Callable:
    """``advanced_state(scene, batch=1, seed=0)``: start states advanced by the scripted controller to mid-task."""
    return _advanced_state
