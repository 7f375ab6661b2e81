"""Tests of the plate scene (spnets_gym/scenes/plate.py)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from spnets_gym.config import ConfigError
from spnets_gym.scenes.base import SceneState
from spnets_gym.scenes import load_scene_config, make_scene
from spnets_gym.scenes.plate import NUM_BOWLS, PlateConfig, PlateScene

YAML = Path(__file__).resolve().parents[2] / "configs" / "scenes" / "plate.yaml"




def _scene(dtype=torch.float64, **overrides) -> PlateScene:
    return PlateScene(PlateConfig(**overrides), dtype=dtype)


def test_scripted_run_conserves_particles_and_never_enters_a_wall():
    """A 150-step scripted tilt (2 targets, 32 particles) stays finite, keeps N and no particle enters any wall."""
    scene = _scene(torch.float32, block=(4, 2, 4))
    state = scene.initial_state(2, variation={"target_bowl": torch.tensor([0, 2])},
                                generator=torch.Generator().manual_seed(1))
    count = state.positions.shape[1]
    assert count == 32
    worst = float("inf")
    with torch.no_grad():
        for _ in range(150):
            state = scene.step(state, scene.scripted_control(state))
            assert state.positions.shape == (2, count, 3)
            assert bool(torch.isfinite(state.positions).all()) and bool(torch.isfinite(state.velocities).all())
            worst = min(worst, float(scene.object_distance(state).min()))
    assert worst > -2e-3, f"a particle is {-worst:.4f} m inside a wall"
    metrics = scene.metrics(state)
    assert float(metrics["fraction_on_plate"].max()) < 0.5  # the tilt moved most liquid off the plate
    assert float(metrics["fraction_in_target"].min()) > 0.3  # and a good part of it into the target bowl


def test_loss_gradient_matches_central_differences():
    """d(sum_t loss)/d(controls) over a 4-step float64 rollout (18 particles, tilting plate) matches central FD."""
    scene = _scene(block=(3, 2, 3), jitter=0.0)
    state = scene.initial_state(1, variation={"target_bowl": 1})
    with torch.no_grad():  # let the liquid settle onto the plate first
        for _ in range(3):
            state = scene.step(state, torch.zeros(1, 2, dtype=torch.float64))
    state = state.detach()
    generator = torch.Generator().manual_seed(0)
    controls = (torch.tensor([1.2, -1.5], dtype=torch.float64)
                + 0.3 * torch.rand(4, 1, 2, generator=generator, dtype=torch.float64))

    def total(u: torch.Tensor) -> torch.Tensor:
        states = scene.rollout(state, u)
        return sum(scene.loss(s, u[t]).sum() for t, s in enumerate(states))

    u = controls.clone().requires_grad_(True)
    (gradient,) = torch.autograd.grad(total(u), u)
    eps = 1e-6
    numeric = torch.zeros_like(controls)
    with torch.no_grad():
        for index in range(controls.numel()):
            bump = torch.zeros(controls.numel(), dtype=torch.float64)
            bump[index] = eps
            bump = bump.reshape(controls.shape)
            numeric.view(-1)[index] = (total(controls + bump) - total(controls - bump)) / (2 * eps)
    assert float(gradient.abs().max()) > 1e-4  # the controls do move the liquid
    error = float((gradient - numeric).norm() / numeric.norm())
    assert error < 1e-4, f"relative error {error:.2e}\nautograd {gradient.flatten()}\nnumeric {numeric.flatten()}"


def test_metrics_on_hand_placed_particles():
    """Particles hand-placed in bowls 3 and 0, on the ground, plate, in flight, above bowl 5 give exact fractions."""
    scene = _scene(block=(1, 1, 1), min_particles=1)
    cfg = scene.config
    centres = scene.bowl_centres
    half_depth = cfg.bowl_wall + 0.5 * cfg.bowl_depth
    positions = torch.stack([
        centres[3] + torch.tensor([0.0, half_depth, 0.0], dtype=torch.float64),       # in bowl 3 (the target)
        centres[3] + torch.tensor([0.03, half_depth + 0.01, -0.02], dtype=torch.float64),  # in bowl 3, off-axis
        centres[0] + torch.tensor([0.0, half_depth, 0.0], dtype=torch.float64),       # in bowl 0
        torch.tensor([0.6, 0.006, 0.1], dtype=torch.float64),                         # on the ground
        torch.tensor([0.02, cfg.plate_height + 0.005, -0.01], dtype=torch.float64),   # on the plate
        torch.tensor([0.15, 0.15, 0.0], dtype=torch.float64),                          # in flight
        centres[5] + torch.tensor([0.0, cfg.bowl_rim_height + 0.01, 0.0], dtype=torch.float64),  # above bowl 5
        # on the ground, just outside bowl 6's opening radius
        centres[6] + torch.tensor([cfg.bowl_inner_radius + 0.005, 0.005, 0.0], dtype=torch.float64),
    ])[None]
    state = scene.make_state(positions, torch.zeros(1, 2, dtype=torch.float64),
                             variation={"target_bowl": torch.tensor([3])})
    metrics = scene.metrics(state)
    expected = {"fraction_in_target": 2 / 8, "fraction_on_ground": 2 / 8, "fraction_on_plate": 1 / 8,
                "fraction_in_bowl_3": 2 / 8, "fraction_in_bowl_0": 1 / 8}
    for k in range(NUM_BOWLS):
        expected.setdefault(f"fraction_in_bowl_{k}", 0.0)
    for name, value in expected.items():
        assert float(metrics[name]) == value, name
    assert float(metrics["grams_in_target"]) == pytest.approx(2.0, rel=1e-12)  # 1 g per particle at 1 cm
    assert not bool(scene.terminated(state))
    # Everything in bowls or on the ground: the task is decided.
    landed = positions[:, [0, 1, 2, 3, 7]]
    done = scene.make_state(landed, torch.zeros(1, 2, dtype=torch.float64),
                            variation={"target_bowl": torch.tensor([3])})
    assert bool(scene.terminated(done))
    assert float(scene.metrics(done)["fraction_in_target"]) == 2 / 5


def test_variation_is_used_validated_and_batches_equal_single_runs():
    """target_bowl is used as given, bad values raise ValueError, and a B=2 run equals the two single runs."""
    scene = _scene(block=(2, 2, 2))
    given = scene.initial_state(2, variation={"target_bowl": [3, 5]})
    assert given.variation["target_bowl"].tolist() == [3, 5]
    assert given.variation["target_bowl"].dtype == torch.long
    assert scene.initial_state(3, variation={"target_bowl": 7}).variation["target_bowl"].tolist() == [7, 7, 7]
    sampled = scene.initial_state(64, generator=torch.Generator().manual_seed(0)).variation["target_bowl"]
    assert sampled.dtype == torch.long and int(sampled.min()) >= 0 and int(sampled.max()) < NUM_BOWLS
    assert len(set(sampled.tolist())) == NUM_BOWLS  # uniform over the 8 bowls: all appear in 64 draws
    # The loss's target point follows the variation.
    point = scene.target_point(given)
    assert torch.allclose(point[:, 0::2], scene.bowl_centres[[3, 5]][:, 0::2])
    for bad in ({"target_bowl": 8}, {"target_bowl": -1}, {"target_bowl": 2.5}, {"target_bowl": [1, 2, 3]},
                {"target": 1}, {"target_bowl": True}, {"target_bowl": None}, {"target_bowl": "3"},
                {"target_bowl": 2**63}, {"target_bowl": 3 + 0j}):
        with pytest.raises(ValueError):
            scene.initial_state(2, variation=bad)

    singles = [scene.initial_state(1, variation={"target_bowl": k}, generator=torch.Generator().manual_seed(k))
               for k in (2, 7)]
    batch = SceneState.concatenate(singles)
    with torch.no_grad():
        for _ in range(12):
            batch = scene.step(batch, scene.scripted_control(batch))
            singles = [scene.step(s, scene.scripted_control(s)) for s in singles]
    assert float(batch.controlled.abs().max()) > 0.1
    for b, single in enumerate(singles):
        assert float((batch.positions[b] - single.positions[0]).abs().max()) <= 1e-10
        assert float((batch.velocities[b] - single.velocities[0]).abs().max()) <= 1e-10
        assert float((batch.controlled[b] - single.controlled[0]).abs().max()) <= 1e-10


def test_yaml_config_loads_and_bad_keys_are_rejected():
    """configs/scenes/plate.yaml loads to the code defaults; an unknown key and a bad value are rejected."""
    config = load_scene_config("plate", YAML)
    assert config == PlateConfig()
    assert config.physics.collision_substeps == 8 and not config.physics.terms.surface_tension
    with pytest.raises(ConfigError, match="bowl_radius"):
        load_scene_config("plate", {"bowl_radius": 0.1})
    with pytest.raises(ValueError, match="plate_radius"):
        load_scene_config("plate", {"plate_radius": -0.1})
    with pytest.raises(ValueError, match="bowl_ring_radius"):
        PlateConfig(bowl_ring_radius=0.15)
    scene = make_scene("plate", config={"block": [2, 2, 2]})
    assert isinstance(scene, PlateScene) and scene.initial_state(1).positions.shape == (1, 8, 3)


def test_liquid_under_a_bowl_is_not_in_it():
    """A particle on the ground in the wedge under a bowl's outer surface (within its opening radius) is not in the bowl;
    one in the cavity at the same radius is."""
    scene = _scene(block=(1, 1, 1), min_particles=1)
    cfg = scene.config
    centre = scene.bowl_centres[2]
    radial = torch.tensor([0.8 * cfg.bowl_inner_radius, 0.0, 0.0], dtype=torch.float64)
    under = centre + radial + torch.tensor([0.0, 0.005, 0.0], dtype=torch.float64)
    inside = centre + radial + torch.tensor([0.0, cfg.bowl_rim_height - 0.005, 0.0], dtype=torch.float64)
    positions = torch.stack([under, inside])[None]
    distance = scene.object_distance(scene.make_state(positions, torch.zeros(1, 2, dtype=torch.float64),
                                                      variation={"target_bowl": torch.tensor([2])}))
    assert bool((distance > 0).all())  # both are outside every solid
    membership = scene.bowl_membership(positions)
    assert membership[0, :, 2].tolist() == [False, True]
    assert scene.on_ground(positions)[0].tolist() == [True, False]


def test_landing_loss_scores_flight_by_its_landing_point_and_leaves_landed_liquid_out():
    """Hand-placed particles: one in flight towards the target bowl (closed-form landing), one in the bowl."""
    scene = _scene(loss="landing", block=(2, 2, 2))
    cfg = scene.config
    variation = {"target_bowl": torch.tensor([0])}
    target = scene.target_point(scene.initial_state(1, variation=variation))[0]  # bowl 0 lies along +x
    flying = (0.10, cfg.target_height + 0.1, 0.0)  # 0.1 m above the target height, short of the bowl
    in_bowl = (float(target[0]), cfg.bowl_wall + 0.02, 0.0)
    positions = torch.tensor([[flying, in_bowl]], dtype=torch.float64)
    velocities = torch.zeros(1, 2, 3, dtype=torch.float64)
    velocities[0, 0, 0] = 0.5
    velocities.requires_grad_()
    state = scene.make_state(positions, torch.zeros(1, 2, dtype=torch.float64), variation=variation,
                             velocities=velocities)
    assert bool(scene.bowl_membership(positions)[0, 1, 0]) and not bool(scene.on_plate(state)[0, 0])
    g = -cfg.physics.gravity[1]
    landing = 0.10 + 0.5 * (2 * 0.1 / g) ** 0.5
    loss = scene.loss(state, torch.zeros(1, 2, dtype=torch.float64))
    assert float(loss.detach()[0]) == pytest.approx(abs(float(target[0]) - landing), rel=1e-6)  # the bowl's particle: out
    (grad,) = torch.autograd.grad(loss.sum(), velocities)
    assert float(grad[0, 0, 0]) < 0  # throwing it faster towards the bowl lowers the loss
    assert float(grad[0, 1].abs().sum()) == 0.0  # landed liquid pulls nothing
    paper = _scene(block=(2, 2, 2)).loss(state, torch.zeros(1, 2, dtype=torch.float64))
    assert float(paper[0]) != pytest.approx(float(loss.detach()[0]))
    with pytest.raises(ValueError, match="loss"):
        PlateConfig(loss="landed")


def test_loss_reach_moves_the_target_point_along_the_bowls_direction():
    """``loss_reach`` puts the target point at that distance from the plate's centre, towards the target bowl."""
    near, far = _scene(block=(2, 2, 2)), _scene(block=(2, 2, 2), loss_reach=0.3)
    variation = {"target_bowl": torch.tensor([0, 2, 5])}
    default = near.target_point(near.initial_state(3, variation=variation))
    beyond = far.target_point(far.initial_state(3, variation=variation))
    ring = near.config.bowl_ring_radius
    assert torch.allclose(default[:, 0::2].norm(dim=-1), torch.full((3,), ring, dtype=default.dtype))
    assert torch.allclose(beyond[:, 0::2].norm(dim=-1), torch.full((3,), 0.3, dtype=beyond.dtype))
    assert torch.allclose(beyond[:, 0::2] * ring, default[:, 0::2] * 0.3)  # same direction
    assert torch.equal(beyond[:, 1], default[:, 1])
    for bad in (-0.1, float("nan")):
        with pytest.raises(ValueError, match="loss_reach"):
            _scene(block=(2, 2, 2), loss_reach=bad)
