"""The Scene base class, on a minimal scene: a box that slides in x with liquid in it."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
import torch

from spnets_gym import geometry
from spnets_gym.physics.pbf import SPNetConfig
from spnets_gym.physics.sdf import BoxSDF
from spnets_gym.scenes.base import Scene, SceneConfig, SceneObject, SceneState
from spnets_gym.jobs.simulate import block_positions

DTYPE = torch.float64


@dataclass(frozen=True)
class SlidingBoxConfig(SceneConfig):
    spacing: float = 0.02
    episode_steps: int = 20
    jitter: float = 0.0
    physics: SPNetConfig = SPNetConfig(collision_substeps=2)


class SlidingBox(Scene):
    """A closed 0.2 m box whose x velocity is the control; liquid inside."""

    name = "sliding_box"
    config_class = SlidingBoxConfig
    control_names = ("box_velocity_x",)
    control_limits = (0.5,)

    def build_objects(self):
        mesh = geometry.open_box(inner_size=(0.2, 0.2, 0.2), wall=0.01)
        return [SceneObject("box", BoxSDF([0.1, 0.1, 0.1], inside_out=True), mesh)]

    def liquid_points(self):
        return block_positions((4, 4, 4), self.config.particle_spacing, (-0.04, 0.02, -0.04), dtype=torch.float64)[0]

    def object_poses(self, controlled, time, variation):
        batch = controlled.shape[0]
        translation = torch.zeros(batch, 1, 3, dtype=self.dtype)
        translation[:, 0, 0] = controlled[:, 0]
        translation = translation + torch.tensor([0.0, 0.1, 0.0], dtype=self.dtype)
        rotation = torch.zeros(batch, 1, 4, dtype=self.dtype)
        rotation[..., 0] = 1.0
        return translation, rotation

    def loss(self, state, control):
        return (state.positions[..., 0] - 0.05).square().mean(dim=1)

    def metrics(self, state):
        return {"mean_height": state.positions[..., 1].mean(dim=1).detach()}


@pytest.fixture(scope="module")
def scene():
    return SlidingBox(SlidingBoxConfig(), dtype=DTYPE)


def test_controls_are_integrated_into_poses_and_carry_the_liquid(scene) -> None:
    """Velocity controls move the box; the liquid moves with it and stays inside."""
    state = scene.initial_state(2)
    control = torch.tensor([[0.3], [-0.3]], dtype=DTYPE)
    with torch.no_grad():
        for _ in range(20):
            state = scene.step(state, control)
    assert state.step == 20
    torch.testing.assert_close(state.controlled[:, 0], torch.tensor([0.1, -0.1], dtype=DTYPE))
    torch.testing.assert_close(state.translation[:, 0, 0], torch.tensor([0.1, -0.1], dtype=DTYPE))
    mean_x = state.positions[..., 0].mean(dim=1)
    assert float(mean_x[0]) > 0.03 and float(mean_x[1]) < -0.03
    inside = (state.positions[..., 0] - state.translation[:, :, 0]).abs() <= 0.1
    assert bool(inside.all())


def test_bad_controls_are_rejected(scene) -> None:
    """Wrong shapes and non-finite controls raise ValueError naming the problem."""
    state = scene.initial_state(1)
    with pytest.raises(ValueError, match=r"shape \(1, 1\)"):
        scene.step(state, torch.zeros(1, 2, dtype=DTYPE))
    with pytest.raises(ValueError, match="NaN"):
        scene.step(state, torch.tensor([[float("nan")]], dtype=DTYPE))
    with pytest.raises(ValueError, match=r"\(T, B, C\)"):
        scene.rollout(state, torch.zeros(3, 1, dtype=DTYPE))


def test_rollout_gradient_reaches_the_controls(scene) -> None:
    """The summed loss of a rollout has a finite, non-zero gradient w.r.t. the control sequence."""
    from dataclasses import replace

    state = scene.initial_state(1)
    state = replace(state, positions=state.positions + torch.tensor([0.05, 0.0, 0.0], dtype=DTYPE))  # at the +x wall
    controls = torch.full((4, 1, 1), -0.3, dtype=DTYPE, requires_grad=True)  # the wall moves into the liquid
    states = scene.rollout(state, controls)
    total = sum(scene.loss(s, c).sum() for s, c in zip(states, controls))
    (grad,) = torch.autograd.grad(total, controls)
    assert torch.isfinite(grad).all() and float(grad.abs().sum()) > 0


def test_state_index_and_concatenate_round_trip(scene) -> None:
    """Splitting a batch and concatenating it back gives the same state."""
    state = scene.initial_state(3)
    parts = [state.index(slice(k, k + 1)) for k in range(3)]
    joined = SceneState.concatenate(parts)
    for name in ("positions", "velocities", "controlled", "translation", "rotation"):
        assert torch.equal(getattr(joined, name), getattr(state, name))


def test_with_rows_replaces_only_the_given_elements(scene) -> None:
    """with_rows swaps in batches of one at their indices, keeps the others, and is the state itself for none."""
    state = scene.initial_state(3)
    other = scene.step(scene.initial_state(1), torch.zeros(1, scene.control_dim))
    mixed = state.with_rows({1: other})
    assert state.with_rows({}) is state
    assert torch.equal(mixed.positions[1], other.positions[0])
    assert torch.equal(mixed.positions[[0, 2]], state.positions[[0, 2]])
    assert mixed.steps().tolist() == [0, 1, 0]


def test_observation_and_picture(scene) -> None:
    """observe gives (B, H, W) bool labels; render gives an RGB picture with the liquid drawn."""
    state = scene.initial_state(2)
    labels = scene.observe(state)
    assert labels.shape == (2, scene.camera.height, scene.camera.width) and labels.dtype == torch.bool
    picture = scene.render(state, width=160, height=120)
    assert picture.shape == (120, 160, 3) and picture.dtype == np.uint8
    assert len(np.unique(picture.reshape(-1, 3), axis=0)) > 10


def test_friction_config_gives_one_pair_per_object_with_overrides_by_name() -> None:
    """friction.static/kinetic is every object's default, objects[] overrides by name; the SPNet gets them in order."""
    from spnets_gym.config import from_dict, to_dict
    from spnets_gym.scenes.plate import PlateConfig, PlateScene

    data = {"block": [1, 1, 1], "min_particles": 1, "friction": {"static": 0.2, "kinetic": 0.1,
                                              "objects": [{"name": "bowls", "static": 0.9, "kinetic": 0.7}]}}
    config = from_dict(PlateConfig, data)
    assert from_dict(PlateConfig, to_dict(config)) == config
    scene = PlateScene(config)
    assert [obj.name for obj in scene.objects] == ["plate", "bowls", "ground"]
    assert scene.spnet.friction == ((0.2, 0.1), (0.9, 0.7), (0.2, 0.1))
    assert "friction" in scene.spnet.active_terms
    frictionless = from_dict(PlateConfig, {"block": [1, 1, 1], "min_particles": 1, "friction": {"static": 0.0, "kinetic": 0.0}})
    assert PlateScene(frictionless).spnet.friction is None
    assert "friction" not in PlateScene(frictionless).spnet.active_terms


def test_friction_config_errors_name_the_problem(scene) -> None:
    """An override naming an unknown object, a negative or NaN coefficient and a duplicate name raise ConfigError."""
    from dataclasses import replace

    from spnets_gym.config import ConfigError, from_dict
    from spnets_gym.scenes.base import FrictionConfig, ObjectFriction

    bad = replace(scene.config, friction=FrictionConfig(objects=(ObjectFriction("lid", 0.5, 0.5),)))
    with pytest.raises(ConfigError, match=r"unknown object\(s\) 'lid'; the scene's objects are 'box'"):
        SlidingBox(bad, dtype=DTYPE)
    for data, message in (({"static": -0.1}, r"friction: FrictionConfig.static must be a finite number >= 0"),
                          ({"objects": [{"name": "box", "static": 0.5, "kinetic": -1.0}]},
                           r"friction.objects\[0\]: ObjectFriction.kinetic must be a finite number >= 0"),
                          ({"kinetic": float("nan")}, r"friction.kinetic: expected a finite number"),
                          ({"objects": [{"name": "box", "static": 0.5}]}, r"friction.objects\[0\].*kinetic"),
                          ({"objects": [{"name": "box", "static": 0.5, "kinetic": 0.1}] * 2},
                           "names box more than once")):
        with pytest.raises(ConfigError, match=message):
            from_dict(SlidingBoxConfig, {"friction": data})


def test_friction_makes_a_sliding_box_drag_its_liquid() -> None:
    """With μ = 1 the liquid resting in a box that starts to move follows it (2.5 of 3.3 cm in 4 steps; 0.2 cm frictionless)."""
    from dataclasses import replace

    from spnets_gym.scenes.base import FrictionConfig

    shift = {}
    for mu in (0.0, 1.0):
        box = SlidingBox(replace(SlidingBoxConfig(), friction=FrictionConfig(static=mu, kinetic=mu)), dtype=DTYPE)
        state = box.initial_state(1)
        with torch.no_grad():
            for _ in range(8):  # settle onto the floor
                state = box.step(state, torch.zeros(1, 1, dtype=DTYPE))
            start = state.positions[..., 0].mean()
            for _ in range(4):
                state = box.step(state, torch.full((1, 1), 0.5, dtype=DTYPE))
        shift[mu] = float(state.positions[..., 0].mean() - start)
    assert shift[1.0] > 3.0 * shift[0.0] > 0  # 2.5 cm vs 0.2 cm of the box's 3.3 cm
