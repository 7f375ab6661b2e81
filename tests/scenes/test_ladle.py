"""The ladle scene: walls hold, fluid-parameter gradients, metrics, (no) variation, config."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from spnets_gym.config import ConfigError
from spnets_gym.physics.sdf import RevolvedSDF
from spnets_gym.physics.transforms import local_to_world
from spnets_gym.scenes import load_scene_config, make_scene
from spnets_gym.geometry import ladle_profile
from spnets_gym.scenes.ladle import LadleConfig, LadleScene

CONFIG = Path(__file__).resolve().parents[2] / "configs" / "scenes" / "ladle.yaml"

#: A compressed script (descend, sweep, lift, tilt, return) for the short tests.
SHORT_SCRIPT = ((0.0, -0.05, 0.14, 0.0), (35.0, -0.05, 0.013, 0.0), (60.0, 0.0, 0.013, 0.0),
                (90.0, 0.0, 0.14, 0.0), (120.0, -0.02, 0.14, 115.0), (150.0, -0.05, 0.14, 0.0))




def small_config(**overrides) -> LadleConfig:
    """2 cm spacing (h = 4 cm), a shallow fill: 10 × 3 × 6 = 180 particles."""
    values = dict(resolution=0.5, fill_depth=0.06, script=SHORT_SCRIPT, episode_steps=150)
    values.update(overrides)
    return LadleConfig(**values)


def test_scripted_run_keeps_particles_out_of_walls() -> None:
    """The compressed script (150 steps, 180 particles): no NaN, count kept, no particle inside the tank or ladle."""
    torch.manual_seed(0)
    scene = LadleScene(small_config())
    state = scene.initial_state(1, generator=torch.Generator().manual_seed(1))
    count = state.positions.shape[1]
    control = torch.zeros(1, 0)
    assert scene.scripted_control(state).shape == (1, 0)
    with torch.no_grad():
        for step in range(scene.config.episode_steps):
            assert not bool(scene.terminated(state).any())
            state = scene.step(state, control)
            if step % 3 == 0:
                assert bool(torch.isfinite(state.positions).all())
                assert state.positions.shape[1] == count
                assert float(scene.object_distance(state).min()) > -2e-3, f"particle inside a wall at step {step + 1}"
    assert bool(scene.terminated(state).all())
    metrics = scene.metrics(state)
    grams = count * scene.particle_mass * 1000.0
    assert float(metrics["grams_in_ladle"] + metrics["grams_in_tank"] + metrics["grams_spilled"]) == pytest.approx(grams)
    assert float(metrics["grams_in_tank"]) >= 0.95 * grams  # poured back


def gradient_scene() -> tuple[LadleScene, object]:
    """A 60-particle float64 scene whose liquid starts moving (random velocities), the ladle dipping in."""
    script = ((0.0, 0.0, 0.06, 0.0), (5.0, 0.0, 0.03, 0.0))
    config = LadleConfig(resolution=0.5, tank_inner_size=(0.12, 0.10, 0.10), fill_depth=0.04, script=script,
                         fluid=replace(LadleConfig().fluid, viscosity=20.0), jitter=0.05)
    scene = LadleScene(config, dtype=torch.float64)
    state = scene.initial_state(1, generator=torch.Generator().manual_seed(3))
    velocities = 0.3 * torch.randn(state.positions.shape, generator=torch.Generator().manual_seed(4),
                                   dtype=torch.float64)
    return scene, replace(state, velocities=velocities)


def rollout_loss(scene: LadleScene, state, steps: int = 3) -> torch.Tensor:
    control = torch.zeros(1, 0, dtype=torch.float64)
    total = scene.loss(state, control).sum() * 0
    for _ in range(steps):
        state = scene.step(state, control)
        total = total + scene.loss(state, control).sum()
    return total


def test_fluid_parameter_gradient_matches_finite_differences() -> None:
    """d(Σ_t loss)/d(λ_c, λ_v) over 3 float64 steps matches central differences (rel. error ≤ 1e-4), non-zero.

    The rollout is only piecewise smooth in λ (correction caps, ReLUs, collisions): steps of 1e-3–1e-4 in λ_c
    already straddle kinks, so the difference steps are small (1e-6 for λ_c = 0.1, 1e-4 for λ_v = 20).
    """
    scene, state = gradient_scene()
    params = scene.spnet.params
    assert {"cohesion", "viscosity"} <= scene.spnet.active_terms
    loss = rollout_loss(scene, state)
    grad_c, grad_v = torch.autograd.grad(loss, [params.cohesion, params.viscosity])
    for parameter, analytic, eps in ((params.cohesion, grad_c, 1e-6), (params.viscosity, grad_v, 1e-4)):
        value = float(parameter.detach())
        with torch.no_grad():
            parameter.fill_(value + eps)
            plus = float(rollout_loss(scene, state))
            parameter.fill_(value - eps)
            minus = float(rollout_loss(scene, state))
            parameter.fill_(value)
        numeric = (plus - minus) / (2 * eps)
        assert abs(float(analytic)) > 1e-9, "gradient is zero: the liquid does not respond"
        assert abs(float(analytic) - numeric) <= 1e-4 * abs(numeric), (float(analytic), numeric)


def test_metrics_on_hand_placed_particles() -> None:
    """Particles placed in the (tilted) bowl, in the tank and outside both give the expected grams exactly."""
    scene = LadleScene(LadleConfig(), dtype=torch.float64)
    gram = scene.particle_mass * 1000.0
    c = scene.config.bowl_radius + scene.config.ladle_wall
    for step in (360, 500):  # ladle lifted upright; ladle tilted 115°
        controlled = torch.zeros(1, 0, dtype=torch.float64)
        translation, rotation = scene.object_poses(controlled, step * scene.timestep, {})
        bowl_local = torch.tensor([[[[0.0, 0.015, 0.0], [0.01, c, 0.01], [0.0, c + 0.008, 0.02]]]],
                                  dtype=torch.float64)
        in_bowl = local_to_world(bowl_local, translation[:, 1:], rotation[:, 1:])[:, 0]  # (1, 3, 3)
        in_tank = torch.tensor([[[0.0, 0.02, 0.0], [0.09, 0.10, 0.05], [-0.09, 0.015, -0.05], [0.05, 0.05, 0.0]]],
                               dtype=torch.float64)
        outside = torch.tensor([[[0.0, -0.05, 0.0], [0.2, 0.05, 0.0]]], dtype=torch.float64)  # below; beside the tank
        positions = torch.cat([in_bowl, in_tank, outside], dim=1).double()
        state = scene.make_state(positions, controlled, step=step)
        metrics = scene.metrics(state)
        assert float(metrics["grams_in_ladle"]) == 3 * gram
        assert float(metrics["grams_in_tank"]) == 4 * gram
        assert float(metrics["grams_spilled"]) == 2 * gram


def test_ladle_sdf_sign_and_culling() -> None:
    """The ladle SDF is negative in the bowl material, positive in its cavity, and culling changes no near value."""
    cfg = LadleConfig()
    scene = LadleScene(cfg, dtype=torch.float64)
    sdf = scene.objects[1].sdf
    c = cfg.bowl_radius + cfg.ladle_wall
    points = torch.tensor([[0.0, cfg.ladle_wall / 2, 0.0], [0.0, c, c - cfg.ladle_wall / 2],  # material
                           [0.0, cfg.ladle_wall + 0.01, 0.0], [0.01, c, 0.0]], dtype=torch.float64)  # cavity
    values = sdf(points)
    assert bool((values[:2] < 0).all()) and bool((values[2:] > 0).all())
    exact = RevolvedSDF(ladle_profile(bowl_radius=cfg.bowl_radius, wall=cfg.ladle_wall,
                                      handle_radius=cfg.handle_radius)).double()
    near = torch.rand(2000, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64) * 0.16 - 0.08
    near[:, 1] += 0.03
    bowl = sdf.parts[0]
    culled = bowl(near)
    close = (near - bowl.centre).norm(dim=-1) - bowl.radius < bowl.cull_distance
    assert bool(close.any()) and bool((~close).any())
    assert torch.allclose(culled[close], exact(near)[close], rtol=0.0, atol=1e-15)
    assert bool((culled <= exact(near) + 1e-12).all())  # a lower bound elsewhere


def test_no_variation_and_batch_equals_single_runs() -> None:
    """variation must be None/{} (a key raises ValueError); a B = 2 batch equals its two single runs (float64)."""
    scene, _ = gradient_scene()
    assert scene.initial_state(1, variation={}).variation == {}
    for bad in ({"phase": 1.0}, {"target": torch.zeros(1)}, [1, 2]):
        with pytest.raises(ValueError):
            scene.initial_state(1, variation=bad)
    singles = [scene.initial_state(1, generator=torch.Generator().manual_seed(seed)) for seed in (5, 6)]
    assert not torch.equal(singles[0].positions, singles[1].positions)
    batch = scene.initial_state(2, generator=torch.Generator().manual_seed(5))
    assert torch.equal(batch.positions[:1], singles[0].positions)  # each element its own jitter draw
    batch = type(batch).concatenate(singles)
    with torch.no_grad():
        for _ in range(3):
            batch = scene.step(batch, torch.zeros(2, 0, dtype=torch.float64))
            singles = [scene.step(s, torch.zeros(1, 0, dtype=torch.float64)) for s in singles]
    for b, single in enumerate(singles):
        assert float((batch.positions[b] - single.positions[0]).abs().max()) <= 1e-10
        assert float((batch.velocities[b] - single.velocities[0]).abs().max()) <= 1e-10
    with pytest.raises(ValueError):
        scene.step(batch, torch.zeros(2, 1, dtype=torch.float64))  # the scene has no controls


def test_config_yaml_loads_and_bad_values_are_rejected() -> None:
    """configs/scenes/ladle.yaml loads to the code defaults; an unknown key and bad values raise."""
    config = load_scene_config("ladle", CONFIG)
    assert config == LadleConfig()
    assert config.episode_steps == 620 and make_scene("ladle", config=config).control_dim == 0
    with pytest.raises(ConfigError):
        load_scene_config("ladle", {"fill_dept": 0.05})
    with pytest.raises(ValueError, match="fill_depth"):
        LadleConfig(fill_depth=0.2)
    with pytest.raises(ValueError, match="script"):
        LadleConfig(script=((5.0, 0.0, 0.1, 0.0),))
    with pytest.raises(ValueError, match="fill_length"):
        LadleConfig(fill_length=0.3)
    assert math.isclose(LadleScene(config).particle_mass, 1e-3)


def test_fill_length_makes_a_dam_break_column_against_the_minus_x_wall() -> None:
    """``fill_length`` keeps the liquid to the first metres of x from the −x wall; ``None`` fills the floor."""
    full = LadleScene(LadleConfig()).rest_liquid
    column = LadleScene(LadleConfig(fill_length=0.08, fill_depth=0.09)).rest_liquid
    assert column.shape[0] == 8 * 9 * 12 and full.shape[0] == 20 * 8 * 12
    assert math.isclose(float(column[:, 0].min()), float(full[:, 0].min()), abs_tol=1e-12)
    assert float(column[:, 0].max()) < -0.1 + 0.08
