"""Tests of the pouring scene (cup turned about z pours a target mass into a bowl)."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch

from spnets_gym.physics.convsdf import scene_sdf
from spnets_gym.physics.transforms import local_to_world
from spnets_gym.config import ConfigError
from spnets_gym.scenes import load_scene_config, make_scene
from spnets_gym.scenes.pouring import PouringConfig, PouringScene

CONFIG = Path(__file__).resolve().parents[2] / "configs" / "scenes" / "pouring.yaml"
#: Reduced size for the tests: 2 cm spacing, 27 particles (8 g each, 216 g: targets up to 200 g).
SMALL = {"spacing": 0.02, "target_grams_max": 200.0}


def small_scene(dtype: torch.dtype = torch.float32) -> PouringScene:
    return make_scene("pouring", config=SMALL, dtype=dtype)


def test_scripted_pour_conserves_particles_and_never_enters_walls() -> None:
    """A 150-step scripted pour stays finite, keeps every particle, keeps all outside every solid, and fills the bowl."""
    scene = make_scene("pouring", config={**SMALL, "scripted_rate": 1.5})
    state = scene.initial_state(1, variation={"target_grams": 150.0})
    count = state.positions.shape[1]
    sdfs = [obj.sdf for obj in scene.objects]
    tolerance = 1e-4
    with torch.no_grad():
        for t in range(150):
            state = scene.step(state, scene.scripted_control(state))
            assert state.positions.shape[1] == count
            assert bool(torch.isfinite(state.positions).all() and torch.isfinite(state.velocities).all())
            if t % 5 == 0 or t == 149:
                for m, sdf in enumerate(sdfs):
                    distance = scene_sdf(state.positions, state.translation[:, m:m + 1], state.rotation[:, m:m + 1], [sdf])
                    assert float(distance.min()) >= -tolerance, f"step {t}: a particle is inside {scene.objects[m].name}"
        metrics = scene.metrics(state)
    assert float(metrics["grams_poured"]) > 0.0, "the scripted pour put nothing in the bowl"
    total = metrics["grams_poured"] + metrics["grams_spilled"] + metrics["grams_in_flight"] + metrics["grams_in_cup"]
    assert float(total) == pytest.approx(count * scene.particle_mass * 1000.0)


def test_loss_gradient_matches_finite_differences() -> None:
    """d(sum_t loss_t)/d(controls) over a 4-step tilt matches central finite differences (float64)."""
    scene = small_scene(torch.float64)
    state0 = scene.initial_state(1, variation={"target_grams": 100.0})
    base = torch.tensor([[[1.5]], [[1.2]], [[1.5]], [[0.8]]], dtype=torch.float64)

    def total_loss(controls: torch.Tensor) -> torch.Tensor:
        states = scene.rollout(state0, controls)
        return sum(scene.loss(s, u).sum() for s, u in zip(states, controls))

    controls = base.clone().requires_grad_(True)
    (gradient,) = torch.autograd.grad(total_loss(controls), controls)
    eps = 1e-6
    numeric = torch.zeros_like(base)
    with torch.no_grad():
        for t in range(base.shape[0]):
            plus, minus = base.clone(), base.clone()
            plus[t, 0, 0] += eps
            minus[t, 0, 0] -= eps
            numeric[t, 0, 0] = (total_loss(plus) - total_loss(minus)) / (2 * eps)
    assert float(numeric.abs().max()) > 1e-6, "the control does not move the liquid"
    error = float((gradient - numeric).norm() / numeric.norm())
    assert error <= 1e-4, f"relative gradient error {error:.2e}\nautograd {gradient.flatten()}\nfd {numeric.flatten()}"


def test_metrics_count_hand_placed_particles() -> None:
    """Particles placed in the (tilted) cup, the bowl and on the ground are counted in the right grams."""
    scene = make_scene("pouring", dtype=torch.float64)
    cfg = scene.config
    angle = torch.tensor([[0.0], [math.pi / 2]], dtype=scene.dtype)
    translation, rotation = scene.object_poses(angle, 0.0, {})
    cup_local = torch.tensor([[0.0, 0.03, 0.0], [0.02, 0.05, 0.01], [-0.03, 0.09, 0.0]], dtype=scene.dtype)
    cup_world = local_to_world(cup_local.expand(2, 1, 3, 3), translation[:, :1], rotation[:, :1])[:, 0]
    bowl = torch.tensor([[cfg.bowl_x, cfg.bowl_wall + 0.01, 0.0], [cfg.bowl_x + 0.03, cfg.bowl_wall + 0.02, 0.0]],
                        dtype=scene.dtype).expand(2, 2, 3)
    ground = torch.tensor([[0.5, 0.005, 0.0], [-0.5, 0.005, 0.3], [0.3, 0.005, -0.3], [0.0, 0.005, 0.6]],
                          dtype=scene.dtype).expand(2, 4, 3)
    positions = torch.cat([cup_world, bowl, ground], dim=1)
    state = scene.make_state(positions, angle, variation={"target_grams": torch.tensor([100.0, 200.0], dtype=torch.float64)})
    metrics = scene.metrics(state)
    gram = scene.particle_mass * 1000.0
    assert metrics["grams_in_cup"].tolist() == [3 * gram, 3 * gram]
    assert metrics["grams_poured"].tolist() == [2 * gram, 2 * gram]
    assert metrics["grams_spilled"].tolist() == [4 * gram, 4 * gram]
    assert metrics["target_grams"].tolist() == [100.0, 200.0]
    assert metrics["pour_error_grams"].tolist() == [abs(2 * gram - 100.0), abs(2 * gram - 200.0)]
    # The same cup-frame points, seen with the other batch element's cup pose, are outside the cup.
    swapped = scene.make_state(positions.flip(0), angle, variation={"target_grams": torch.tensor([100.0, 200.0])})
    assert scene.metrics(swapped)["grams_in_cup"].tolist() == [0.0, 0.0]


def test_variation_is_used_validated_and_batches_like_single_runs() -> None:
    """A given target is used, bad targets raise, sampling stays in range, and B = 2 equals two single runs."""
    scene = small_scene(torch.float64)
    state = scene.initial_state(1, variation={"target_grams": 123.0})
    assert state.variation["target_grams"].tolist() == [123.0]
    for bad in ({"target_grams": 10.0}, {"target_grams": 300.0}, {"target_grams": float("nan")},
                {"target_grams": [100.0, 200.0, 150.0]}, {"target": 100.0}, {"target_grams": "lots"}):
        with pytest.raises(ValueError):
            scene.initial_state(2, variation=bad)
    sampled = scene.initial_state(64, generator=torch.Generator().manual_seed(3)).variation["target_grams"]
    assert float(sampled.min()) >= 75.0 and float(sampled.max()) <= 200.0 and float(sampled.std()) > 20.0
    for bad in ({"target_grams": None}, {"target_grams": True}, {"target_grams": 100 + 0j}, {"target_grams": "100"}):
        with pytest.raises(ValueError, match="target_grams"):
            scene.initial_state(1, variation=bad)
    with pytest.raises(ConfigError, match="target_grams_max"):  # more than the 216 g the small cup holds
        make_scene("pouring", config={"spacing": 0.02})

    targets = [80.0, 200.0]
    controls = torch.tensor([[1.5, -0.5], [1.0, -1.5], [1.5, 0.0], [0.5, 1.5]], dtype=torch.float64)[..., None]
    batch = scene.initial_state(2, variation={"target_grams": torch.tensor(targets)})
    batch_states = scene.rollout(batch, controls)
    for b, target in enumerate(targets):
        single = scene.initial_state(1, variation={"target_grams": target})
        single_states = scene.rollout(single, controls[:, b:b + 1])
        for s_batch, s_single, u in zip(batch_states, single_states, controls):
            assert torch.allclose(s_batch.positions[b:b + 1], s_single.positions, rtol=0, atol=1e-10)
            assert torch.allclose(s_batch.translation[b:b + 1], s_single.translation, rtol=0, atol=1e-10)
            loss_batch = scene.loss(s_batch, u)[b]
            loss_single = scene.loss(s_single, u[b:b + 1])[0]
            assert abs(float((loss_batch - loss_single).detach())) <= 1e-10
    # The switch reacts to the target: with 18 of 27 particles (144 g) poured out, a target below it gives the
    # θ² phase and one above it the lip phase.
    moved = batch.positions.clone()
    moved[:, :18] -= torch.tensor([0.0, 0.2, 0.0], dtype=torch.float64)
    emptied = scene.make_state(moved, torch.full((2, 1), 0.5, dtype=torch.float64), variation=batch.variation)
    loss = scene.loss(emptied, torch.zeros(2, 1, dtype=torch.float64))
    in_cup, _ = scene._regions(emptied)  # the cup is tilted by 0.5 rad: count what it still holds
    left = (~in_cup).sum(dim=1).double() * scene.particle_mass * 1000.0
    assert bool((left >= 144.0).all()) and bool((left <= 170.0).all()), left
    # The lip term averages over the liquid still in the cup (the default) or over all of it (the paper's).
    to_lip = (emptied.positions - scene.lip_point(emptied)[:, None]).norm(dim=-1)
    distance = (to_lip * in_cup).sum(dim=1) / in_cup.sum(dim=1)
    weight = torch.sigmoid((left - torch.tensor(targets, dtype=torch.float64)) / scene.config.switch_grams)
    expected = (1 - weight) * distance + weight * 0.25
    assert torch.allclose(loss, expected, rtol=1e-12, atol=0)
    paper = make_scene("pouring", config={**SMALL, "loss": "paper"}, dtype=torch.float64)
    expected_paper = (1 - weight) * to_lip.mean(dim=1) + weight * 0.25
    assert torch.allclose(paper.loss(emptied, torch.zeros(2, 1, dtype=torch.float64)), expected_paper, rtol=1e-12, atol=0)
    assert float(weight[0]) > 0.999 and float(weight[1]) < 0.01  # 144–170 g left: past 80 g, short of 200 g


def test_config_yaml_loads_and_rejects_bad_keys(tmp_path: Path) -> None:
    """configs/scenes/pouring.yaml loads to the code defaults; an unknown key or a bad value is rejected."""
    config = load_scene_config("pouring", CONFIG)
    assert config == PouringConfig()
    with pytest.raises(ValueError, match="bogus"):
        load_scene_config("pouring", {"bogus": 1.0})
    bad = tmp_path / "bad.yaml"
    bad.write_text(CONFIG.read_text() + "cup_radius: 0.05\n")
    with pytest.raises(ValueError, match="cup_radius"):
        load_scene_config("pouring", bad)
    with pytest.raises(ValueError, match="cup_wall"):
        PouringConfig(cup_wall=0.0)
    with pytest.raises(ValueError, match="fill_height"):
        PouringConfig(fill_height=0.2)


def test_overshoot_weight_adds_the_excess_fraction_without_gradient() -> None:
    """``overshoot_weight`` adds ``λ_o · max(0, m_out − m*) / m_total`` (0 by default, the paper's loss)."""
    base = make_scene("pouring", dtype=torch.float64)
    weighted = make_scene("pouring", {"overshoot_weight": 2.0}, dtype=torch.float64)
    state = base.initial_state(2, variation={"target_grams": torch.tensor([100.0, 275.0], dtype=torch.float64)})
    positions = state.positions.clone()
    positions[:, : 200, 1] = 0.005  # 200 of the 343 particles on the ground: 200 g have left the cup
    positions = positions.requires_grad_(True)
    state = base.make_state(positions, state.controlled, variation=state.variation)
    control = torch.zeros(2, 1, dtype=torch.float64)
    difference = weighted.loss(state, control) - base.loss(state, control)
    total = base.particle_count * base.particle_mass * 1000.0
    gram = base.particle_mass * 1000.0
    assert difference.tolist() == pytest.approx([2.0 * (200 * gram - 100.0) / total, 0.0], abs=1e-12)
    grad_base, = torch.autograd.grad(base.loss(state, control).sum(), positions)
    grad_weighted, = torch.autograd.grad(weighted.loss(state, control).sum(), positions)
    assert torch.equal(grad_base, grad_weighted)
    with pytest.raises(Exception, match="overshoot_weight"):
        make_scene("pouring", {"overshoot_weight": -1.0})


def test_liquid_in_mid_air_is_in_flight_not_spilled() -> None:
    """Liquid between the cup and the bowl, above the bowl's rim, counts in flight; landed or lost liquid spills.

    The four masses (in cup, poured, spilled, in flight) add up to the liquid, and the env's third
    ``liquid_fractions`` entry is still all the liquid outside cup and bowl (spilled + in flight).
    """
    from spnets_gym.envs.pouring import PouringTask

    scene = make_scene("pouring", dtype=torch.float64)
    cfg = scene.config
    gram = scene.particle_mass * 1000.0
    rim = cfg.bowl_wall + cfg.bowl_depth  # the bowl's rim plane (world y: the bowl stands on the ground)
    angle = torch.tensor([[0.7]], dtype=scene.dtype)  # tilted towards the bowl, pouring
    translation, rotation = scene.object_poses(angle, 0.0, {})
    in_cup = local_to_world(torch.tensor([[[[0.0, 0.03, 0.0]]]], dtype=scene.dtype), translation[:, :1],
                            rotation[:, :1])[:, 0]
    points = torch.tensor([[
        [cfg.bowl_x + 0.03, cfg.bowl_wall + 0.01, 0.0],    # in the bowl
        [-0.01, 0.16, 0.0],                                 # just left the lip, falling towards the bowl
        [cfg.bowl_x, rim + 0.05, 0.0],                      # over the bowl, about to land in it
        [cfg.bowl_x + cfg.bowl_inner_radius + 0.05, rim + 0.05, 0.0],  # falling past the bowl: not landed yet
        [cfg.bowl_x + cfg.bowl_inner_radius + 0.05, 0.005, 0.0],       # landed on the ground beside the bowl
        [cfg.bowl_x - cfg.bowl_inner_radius - cfg.bowl_wall / 2, rim + 0.005, 0.0],  # on the bowl's rim
        [0.0, 0.3, 0.5],                                    # beyond the world bounds (z > 0.4 m): lost
    ]], dtype=scene.dtype)
    positions = torch.cat([in_cup, points], dim=1)
    state = scene.make_state(positions, angle, variation={"target_grams": torch.tensor([100.0], dtype=torch.float64)})
    metrics = scene.metrics(state)
    assert float(metrics["grams_in_cup"][0]) == 1 * gram
    assert float(metrics["grams_poured"][0]) == 1 * gram
    assert float(metrics["grams_in_flight"][0]) == 3 * gram
    assert float(metrics["grams_spilled"][0]) == 3 * gram
    total = sum(float(metrics[k][0]) for k in ("grams_in_cup", "grams_poured", "grams_in_flight", "grams_spilled"))
    assert total == pytest.approx(positions.shape[1] * gram)
    # The same mid-air liquid dropped below the bowl's rim, beside the bowl, has spilled.
    landed = positions.clone()
    landed[0, 2:5] = torch.tensor([[cfg.bowl_x + cfg.bowl_inner_radius + 0.05, 0.005, z] for z in (-0.1, 0.0, 0.1)],
                                  dtype=scene.dtype)
    landed_metrics = scene.metrics(scene.make_state(landed, angle, variation=state.variation))
    assert float(landed_metrics["grams_in_flight"][0]) == 0.0
    assert float(landed_metrics["grams_spilled"][0]) == 6 * gram
    # The observation keeps its meaning: poured, in the cup, and everything else (spilled or in flight).
    task = PouringTask(scene, obs_mode="state")
    fractions = task.task_values(state, metrics)[1]
    total_grams = positions.shape[1] * gram
    assert fractions[0].tolist() == pytest.approx([1 * gram / total_grams, 1 * gram / total_grams,
                                                   6 * gram / total_grams])
