"""The catching scene: scripted run, loss gradients, metrics, variation handling and the YAML config."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import pytest
import torch

from spnets_gym.config import ConfigError
from spnets_gym.scenes import load_scene_config, make_scene
from spnets_gym.scenes.catching import CatchingConfig, CatchingScene

YAML = Path(__file__).resolve().parents[2] / "configs" / "scenes" / "catching.yaml"
CCW_RIGHT = {"initial_direction": 1, "switch_time": 1.0, "rotation_sense": 1}


def tiny_config(**overrides) -> CatchingConfig:
    """52 particles in a small source cup 0.2 m up that tilts fast: the whole pour fits in ~2 s."""
    # Falls of < 0.2 m (< 2 m/s, 3.3 cm per step): 8 collision sub-steps move < 5 mm, half the 1 cm walls.
    physics = replace(CatchingConfig().physics, collision_substeps=8)
    values = dict(source_inner_radius=0.025, source_height=0.07, fill_height=0.04, target_inner_radius=0.06,
                  target_height=0.07, source_center_height=0.2, tilt_angle=1.2, tilt_time=0.3, rotation_rate=1.5,
                  source_speed=0.2, episode_steps=150, switch_times=(1.0,), physics=physics)
    values.update(overrides)
    return CatchingConfig(**values)




def test_scripted_run_conserves_particles_and_never_enters_walls():
    """A scripted 100-step pour stays finite, keeps every particle, never puts one inside a wall, and catches."""
    scene = CatchingScene(tiny_config())
    state = scene.initial_state(1, variation=CCW_RIGHT, generator=torch.Generator().manual_seed(0))
    count = state.positions.shape[1]
    assert count == 52
    worst = float("inf")
    with torch.no_grad():
        for _ in range(100):
            state = scene.step(state, scene.scripted_control(state))
            assert torch.isfinite(state.positions).all() and torch.isfinite(state.velocities).all()
            assert state.positions.shape == (1, count, 3)
            worst = min(worst, float(scene.object_distance(state).min()))
    assert worst > -1e-4, f"a particle is {-worst:.2e} m inside a wall"
    metrics = scene.metrics(state)
    assert float(metrics["fraction_in_source"][0]) == 0.0
    assert float(metrics["fraction_caught"][0]) > 0.8
    total = sum(float(metrics[k][0]) for k in ("fraction_caught", "fraction_in_source", "fraction_on_ground",
                                               "fraction_in_air"))
    assert total == pytest.approx(1.0)


def _gradient_setup(loss: str = "landing"):
    scene = CatchingScene(tiny_config(loss=loss), dtype=torch.float64)
    base = scene.initial_state(1, variation=CCW_RIGHT, generator=torch.Generator().manual_seed(1))
    # 27 particles (3 x 3 x 3, 1 cm apart) falling next to the target cup's left inner wall, and 8 above its
    # rim (height-weighted loss), so the moving wall pushes the liquid within the rollout.
    axis = torch.arange(3, dtype=torch.float64) * 0.01
    grid = torch.stack(torch.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3)
    inside = grid + torch.tensor([-0.045, 0.018, -0.01], dtype=torch.float64)
    above = grid[:8] + torch.tensor([0.01, 0.09, 0.0], dtype=torch.float64)
    positions = torch.cat([inside, above]).unsqueeze(0)
    positions = positions + 1e-3 * torch.rand(positions.shape, generator=torch.Generator().manual_seed(2),
                                              dtype=torch.float64)
    velocities = torch.zeros_like(positions)
    velocities[..., 1] = -0.3
    state = scene.make_state(positions, torch.zeros(1, 1, dtype=torch.float64), variation=base.variation,
                             velocities=velocities)
    return scene, state


def _total_loss(scene, state, controls):
    total = 0.0
    for control in controls:
        state = scene.step(state, control)
        total = total + scene.loss(state, control).sum()
    return total


@pytest.mark.parametrize("loss", ["landing", "paper"])
def test_loss_gradient_matches_finite_differences(loss: str):
    """d(Σ_t loss)/d(controls) over 4 steps with a moving wall pushing liquid matches central differences."""
    scene, state = _gradient_setup(loss)
    controls = torch.tensor([0.4, 0.3, -0.2, 0.35], dtype=torch.float64).reshape(4, 1, 1).requires_grad_(True)
    (gradient,) = torch.autograd.grad(_total_loss(scene, state, controls), controls)
    eps = 1e-6
    numeric = torch.zeros_like(controls)
    with torch.no_grad():
        for t in range(controls.shape[0]):
            plus, minus = controls.detach().clone(), controls.detach().clone()
            plus[t] += eps
            minus[t] -= eps
            numeric[t] = (_total_loss(scene, state, plus) - _total_loss(scene, state, minus)) / (2 * eps)
    assert float(gradient.abs().max()) > 1e-3
    error = float((gradient - numeric).norm() / numeric.norm())
    assert error < 1e-4, (gradient.flatten().tolist(), numeric.flatten().tolist())


def test_metrics_of_hand_placed_particles():
    """Hand-placed particles give exact fractions/grams, the loss formula, the termination and the camera offset."""
    scene = CatchingScene(tiny_config(), dtype=torch.float64)
    base = scene.initial_state(1, variation=CCW_RIGHT)
    cfg = scene.config
    source_floor = cfg.source_center_height - 0.5 * cfg.source_height + cfg.source_wall
    points = [
        (0.0, 0.03, 0.0), (0.04, 0.05, 0.02),          # target cup at x = 0: caught
        (0.0, source_floor + 0.02, 0.0),               # in the source cup (upright at t = 0)
        (0.4, 0.005, 0.0), (-0.5, 0.01, 0.1),         # on the ground
        (0.2, 0.15, 0.0),                              # in the air
    ]
    state = scene.make_state(torch.tensor([points], dtype=torch.float64), torch.zeros(1, 1, dtype=torch.float64),
                             variation=base.variation)
    m = scene.metrics(state)
    assert float(m["fraction_caught"][0]) == 2 / 6
    assert float(m["fraction_in_source"][0]) == 1 / 6
    assert float(m["fraction_on_ground"][0]) == 2 / 6
    assert float(m["fraction_in_air"][0]) == 1 / 6
    assert float(m["caught_grams"][0]) == pytest.approx(2.0, abs=1e-12)
    assert float(m["on_ground_grams"][0]) == pytest.approx(2.0, abs=1e-12)
    assert not bool(scene.terminated(state)[0])
    offset = scene.camera_offset(state)
    assert float(offset[0, 0]) == pytest.approx(float(state.controlled[0, 0]) - float(scene.camera.eye[0]))
    # Paper loss: the particle in the source cup is excluded; one 0.1 m right of the cup, 0.1 m above its rim.
    paper = CatchingScene(tiny_config(loss="paper"), dtype=torch.float64)
    probe = paper.make_state(torch.tensor([[points[2], (0.1, cfg.target_height + 0.1, 0.0)]], dtype=torch.float64),
                             torch.zeros(1, 1, dtype=torch.float64), variation=base.variation)
    expected = 0.5 * ((0.1**2 + 1e-6) ** 0.5 - 1e-3)
    assert float(paper.loss(probe, torch.zeros(1, 1, dtype=torch.float64))[0]) == pytest.approx(expected, rel=1e-12)
    # Landing loss: the same particle moving at vx = 0.5 m/s, falling 0.1 m (t = sqrt(0.2/g)), lands 0.1 + 0.5 t
    # from the axis; the caught and the grounded particles do not count.
    g = -cfg.physics.gravity[1]
    velocities = torch.zeros(1, 5, 3, dtype=torch.float64)
    velocities[0, 0, 0] = 0.5
    probe = scene.make_state(torch.tensor([[(0.1, cfg.target_height + 0.1, 0.0), points[0], points[2], points[3],
                                            points[4]]], dtype=torch.float64),
                             torch.zeros(1, 1, dtype=torch.float64), variation=base.variation, velocities=velocities)
    landing = 0.1 + 0.5 * (2 * 0.1 / g) ** 0.5
    expected = 0.5 * ((landing**2 + 1e-6) ** 0.5 - 1e-3)
    assert float(scene.loss(probe, torch.zeros(1, 1, dtype=torch.float64))[0]) == pytest.approx(expected, rel=1e-6)
    settled = scene.make_state(state.positions[:, [0, 1, 3, 4]], state.controlled, variation=base.variation)
    assert bool(scene.terminated(settled)[0])


def test_variation_is_used_validated_and_batched_independently():
    """Given variations drive the script, bad ones raise, and a B = 2 batch equals the two single runs."""
    scene = CatchingScene(tiny_config(), dtype=torch.float64)
    generator = torch.Generator().manual_seed(3)
    variation = {"initial_direction": [1, -1], "switch_time": [0.5, 1.2], "rotation_sense": [1, -1]}
    state = scene.initial_state(2, variation=variation, generator=generator)
    assert state.variation["initial_direction"].tolist() == [1, -1]
    assert state.variation["rotation_sense"].tolist() == [1, -1]
    assert state.variation["switch_time"].tolist() == [0.5, 1.2]
    # Source x at t = 1 s: +0.2·(0.5 − 0.5) = 0 for the first, −0.2·1.0 for the second.
    x = scene.source_x(1.0, state.variation["initial_direction"], state.variation["switch_time"])
    assert torch.allclose(x, torch.tensor([0.0, -0.2], dtype=torch.float64))
    assert (scene.source_angle(0.5, state.variation["rotation_sense"]) * torch.tensor([1.0, -1.0]) > 0).all()
    sampled = scene.initial_state(64, generator=torch.Generator().manual_seed(0))
    assert set(sampled.variation["initial_direction"].tolist()) == {-1, 1}
    assert set(sampled.variation["switch_time"].tolist()) == {1.0}
    for bad in ({"initial_direction": 0}, {"rotation_sense": 2}, {"switch_time": 0.0}, {"switch_time": 2.5},
                {"switch_time": float("nan")}, {"initial_direction": [1, 1, 1]}, {"speed": 1.0},
                {"initial_direction": 0.5}):
        with pytest.raises(ValueError):
            scene.initial_state(2, variation=bad)
    singles = [state.index([0]), state.index([1])]
    batch = state
    with torch.no_grad():
        # 12 steps: the source cups already move and tilt in opposite senses; much longer runs drift apart
        # chaotically from round-off (the batched neighbour sums add in another order), ~1e-15 growing ×1.3/step.
        for _ in range(12):
            batch = scene.step(batch, scene.scripted_control(batch))
            singles = [scene.step(s, scene.scripted_control(s)) for s in singles]
    for b in range(2):
        assert torch.allclose(batch.positions[b], singles[b].positions[0], atol=1e-10, rtol=0)
        assert torch.allclose(batch.controlled[b], singles[b].controlled[0], atol=1e-10, rtol=0)
    assert not torch.allclose(batch.translation[0], batch.translation[1])


def test_yaml_config_loads_and_bad_keys_are_rejected(tmp_path):
    """configs/scenes/catching.yaml equals the code defaults; unknown keys and bad values are rejected."""
    config = load_scene_config("catching", YAML)
    assert config == CatchingConfig()
    assert isinstance(make_scene("catching", config), CatchingScene)
    bad = tmp_path / "bad.yaml"
    bad.write_text(YAML.read_text() + "cup_colour: red\n")
    with pytest.raises(ConfigError, match="cup_colour"):
        load_scene_config("catching", bad)
    with pytest.raises(ConfigError, match="switch_times"):
        load_scene_config("catching", {"switch_times": [9.0]})
    with pytest.raises(ValueError, match="fill_height"):
        replace(CatchingConfig(), fill_height=0.5)


def test_landing_loss_pulls_the_cup_towards_the_stream_not_the_caught_liquid():
    """Stream falling 0.2 m right of the cup, caught liquid inside it: d loss / d control < 0 (move right)."""
    scene = CatchingScene(tiny_config(), dtype=torch.float64)
    base = scene.initial_state(1, variation=CCW_RIGHT)
    rim = scene.config.target_height
    stream = [(0.2, rim + 0.05 + 0.02 * k, 0.0) for k in range(5)]  # in the air, right of the cup
    caught = [(-0.03, 0.03, 0.0), (-0.02, 0.03, 0.01)]              # inside the cup, left of its axis
    grounded = [(-0.4, 0.005, 0.0)]                                  # on the ground, far left
    positions = torch.tensor([stream + caught + grounded], dtype=torch.float64)
    velocities = torch.zeros_like(positions)
    velocities[..., 1] = -1.0
    state = scene.make_state(positions, torch.zeros(1, 1, dtype=torch.float64), variation=base.variation,
                             velocities=velocities)
    control = torch.zeros(1, 1, dtype=torch.float64, requires_grad=True)
    loss = scene.loss(scene.step(state, control), control)
    (gradient,) = torch.autograd.grad(loss.sum(), control)
    assert float(gradient) < 0.0  # increasing the cup's x velocity lowers the loss
    # Without the stream, nothing pulls: the caught and the grounded liquid give a zero loss.
    rest = scene.make_state(positions[:, 5:], torch.zeros(1, 1, dtype=torch.float64), variation=base.variation)
    assert float(scene.loss(rest, torch.zeros(1, 1, dtype=torch.float64))[0]) == 0.0
