"""States whose batch elements are at different times (a per-element ``step``), in every scene."""

from __future__ import annotations

import pytest
import torch

from spnets_gym.scenes.base import SceneState
from spnets_gym.scenes import SCENES, make_scene


@pytest.mark.parametrize("name", sorted(SCENES))
def test_per_element_steps_equal_separate_states(name: str) -> None:
    """Two states at steps 3 and 40, concatenated, get the poses, scripted controls and next states of each alone."""
    scene = make_scene(name, dtype=torch.float64)
    generator = torch.Generator().manual_seed(0)
    first = scene.initial_state(1, generator=generator)
    singles = [scene.make_state(first.positions, first.controlled, variation=first.variation, step=s)
               for s in (3, 40)]
    batch = SceneState.concatenate(singles)
    assert isinstance(batch.step, torch.Tensor) and batch.step.tolist() == [3, 40]
    for i, single in enumerate(singles):
        torch.testing.assert_close(batch.translation[i], single.translation[0], rtol=0, atol=1e-12)
        torch.testing.assert_close(batch.rotation[i], single.rotation[0], rtol=0, atol=1e-12)
        torch.testing.assert_close(scene.scripted_control(batch)[i], scene.scripted_control(single)[0])
        assert bool(scene.terminated(batch)[i]) == bool(scene.terminated(single)[0])
    control = scene.scripted_control(batch)
    stepped = scene.step(batch, control)
    assert stepped.step.tolist() == [4, 41]
    for i, single in enumerate(singles):
        alone = scene.step(single, control[i:i + 1])
        torch.testing.assert_close(stepped.positions[i], alone.positions[0], rtol=0, atol=1e-10)
        torch.testing.assert_close(stepped.index([i]).translation, alone.translation, rtol=0, atol=1e-12)


def test_shared_step_concatenates_to_an_int() -> None:
    """States at the same step concatenate to a shared int step; steps() expands it."""
    scene = make_scene("pouring")
    state = SceneState.concatenate([scene.initial_state(1), scene.initial_state(1)])
    assert state.step == 0 and state.steps().tolist() == [0, 0]
