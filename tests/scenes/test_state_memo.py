"""memoized_on_state: one computation per state, and a fresh one whenever the state's tensors change."""

from __future__ import annotations

from dataclasses import replace

import torch

from spnets_gym.scenes.base import SceneState, memoized_on_state
from spnets_gym.scenes import make_scene


class _Counting:
    def __init__(self) -> None:
        self.calls = 0

    @memoized_on_state
    def centroid(self, state: SceneState) -> torch.Tensor:
        self.calls += 1
        return state.positions.mean(dim=1) + state.translation[:, 0]


def _state(seed: int = 0) -> SceneState:
    gen = torch.Generator().manual_seed(seed)
    return SceneState(torch.rand(2, 5, 3, generator=gen), torch.zeros(2, 5, 3), torch.zeros(2, 1),
                      torch.rand(2, 1, 3, generator=gen), torch.tensor([[[1.0, 0, 0, 0]]]).repeat(2, 1, 1))


def test_the_same_state_is_computed_once() -> None:
    owner, state = _Counting(), _state()
    first = owner.centroid(state)
    assert owner.centroid(state) is first and owner.centroid(state.detach()) is first  # a detached alias hits
    assert owner.calls == 1


def test_a_changed_or_new_state_is_recomputed() -> None:
    owner, state = _Counting(), _state()
    before = owner.centroid(state).clone()
    state.positions.add_(1.0)  # in place: the version moves
    after = owner.centroid(state)
    assert owner.calls == 2 and torch.allclose(after, before + 1.0)
    state.translation[:, 0, 1] = 5.0  # in place through a view of the poses
    expected = state.positions.mean(dim=1) + state.translation[:, 0]
    assert torch.equal(owner.centroid(state), expected) and owner.calls == 3
    other = _state(1)
    assert torch.allclose(owner.centroid(other), other.positions.mean(dim=1) + other.translation[:, 0])
    assert owner.calls == 4


def test_inference_mode_states_are_computed_every_time() -> None:
    """Inference tensors have no version counter: no memo, the same values."""
    owner = _Counting()
    with torch.inference_mode():
        state = _state()
        first = owner.centroid(state)
        assert torch.equal(owner.centroid(state), first) and owner.calls == 2


def test_pouring_masks_follow_the_state() -> None:
    """The pouring scene's region masks are memoized: the same masks for the same state, new ones for a new state."""
    scene = make_scene("pouring")
    state = scene.initial_state(2)
    in_cup, _ = regions = scene._regions(state)
    assert scene._regions(state) is regions and bool(in_cup.any())
    away = replace(state, translation=state.translation + torch.tensor([0.0, 5.0, 0.0], dtype=state.translation.dtype))
    moved_in_cup, _ = scene._regions(away)  # the cup lifted 5 m: nothing is in it any more
    assert not bool(moved_in_cup.any())
