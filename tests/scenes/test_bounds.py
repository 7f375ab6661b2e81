"""World bounds: lost liquid stops being simulated, is counted and settles episodes; controls clamp in the scene."""

from __future__ import annotations

from dataclasses import replace

import torch

from spnets_gym.physics.pbf import FluidParams, SPNet, SPNetConfig
from spnets_gym.scenes import make_scene

SMALL_POURING = {"spacing": 0.02, "target_grams_max": 200.0}


def test_a_bad_pour_stays_inside_the_bounds_and_is_counted_lost() -> None:
    """Pouring beside the bowl spills everything on the frictionless ground; it slides out, is lost and frozen
    within one step's travel of the bounds, and the episode settles (it slid for ever before)."""
    scene = make_scene("pouring", {**SMALL_POURING, "bowl_x": 0.25})  # the bowl on the wrong side
    state = scene.initial_state(1, variation={"target_grams": 100.0}, generator=torch.Generator().manual_seed(0))
    lost_seen = []
    with torch.no_grad():
        for t in range(220):  # the last particle leaves between steps ~130 and ~195 (float32 round-off decides)
            state = scene.step(state, torch.full((1, 1), 1.5 if t < 100 else 0.0))
            lost_seen.append(float(scene.metrics(state)["fraction_lost"][0]))
    bounds = scene.config.bounds
    travel = scene.config.physics.max_speed * scene.timestep
    lower = torch.tensor(bounds.lower) - travel - 1e-6
    upper = torch.tensor(bounds.upper) + travel + 1e-6
    assert bool(((state.positions >= lower) & (state.positions <= upper)).all())
    assert lost_seen[-1] == 1.0 and lost_seen == sorted(lost_seen)  # once lost, always lost
    assert bool((state.velocities == 0).all())
    assert bool(scene.terminated(state)[0])


def test_lost_particles_are_frozen_and_interact_with_nothing() -> None:
    """A lost particle keeps its position at rest; the others step exactly as if it were not there."""
    scene = make_scene("pouring", SMALL_POURING, dtype=torch.float64)
    state = scene.initial_state(1, variation={"target_grams": 100.0}, generator=torch.Generator().manual_seed(1))
    far = torch.tensor([0.45, 0.3, 0.0], dtype=torch.float64)  # outside |x| <= 0.4, close to nothing
    positions = state.positions.clone()
    positions[0, 0] = far
    moved = replace(state, positions=positions)
    control = torch.zeros(1, 1, dtype=torch.float64)
    nxt = scene.step(moved, control)
    assert torch.equal(nxt.positions[0, 0], far) and torch.equal(nxt.velocities[0, 0], torch.zeros(3, dtype=torch.float64))
    # Put the lost particle right next to the liquid, in the SPNet directly: it must not push the others.
    net = SPNet(SPNetConfig(smoothing_radius=0.04, particle_spacing=0.02), FluidParams()).double()
    block = state.positions[:, 1:].clone()
    intruder = block[:, :1] + torch.tensor([0.005, 0.0, 0.0], dtype=torch.float64)
    with_intruder = torch.cat([intruder, block], dim=1)
    active = torch.ones(1, with_intruder.shape[1], dtype=torch.bool)
    active[0, 0] = False
    p_a, v_a = net(with_intruder, torch.zeros_like(with_intruder), active=active)
    p_b, v_b = net(block, torch.zeros_like(block))
    assert torch.allclose(p_a[:, 1:], p_b, atol=1e-12, rtol=0) and torch.allclose(v_a[:, 1:], v_b, atol=1e-12, rtol=0)
    assert torch.equal(p_a[:, 0], intruder[:, 0]) and bool((v_a[:, 0] == 0).all())


def test_every_particle_active_steps_as_no_mask_bit_for_bit() -> None:
    """A mask of every particle takes the unmasked step (its selects skipped): the same positions, velocities and
    gradients bit for bit, in float32 and float64; the pouring cup moves, so the sweep and the walls take part."""
    for dtype in (torch.float32, torch.float64):
        scene = make_scene("pouring", SMALL_POURING, dtype=dtype)
        state = scene.initial_state(2, variation={"target_grams": 100.0}, generator=torch.Generator().manual_seed(2))
        with torch.no_grad():
            for _ in range(3):
                state = scene.step(state, torch.full((2, 1), 1.0, dtype=dtype))
        translation, rotation = scene.object_poses(state.controlled, 4 * scene.timestep, state.variation)
        results = []
        for active in (None, torch.ones(state.positions.shape[:2], dtype=torch.bool)):
            positions = state.positions.clone().requires_grad_(True)
            new_p, new_v = scene.spnet(positions, state.velocities, translation, rotation,
                                       previous_translation=state.translation, previous_rotation=state.rotation,
                                       active=active)
            (new_p.square().sum() + new_v.square().sum()).backward()
            results.append((new_p.detach(), new_v.detach(), positions.grad))
        for unmasked, masked in zip(*results):
            assert torch.equal(unmasked, masked)


def test_all_lost_liquid_settles_the_catching_episode() -> None:
    """Catching's `terminated` fires once the source is empty and every particle is lost (it could not before)."""
    scene = make_scene("catching", {"resolution": 0.5})
    state = scene.initial_state(1, variation={"initial_direction": 1, "switch_time": 3.3, "rotation_sense": 1})
    assert not bool(scene.terminated(state)[0])
    positions = state.positions.clone()
    positions[..., 0] = 1.3  # beyond |x| <= 1.2 m, in the air
    positions[..., 1] = 0.5
    lost = replace(state, positions=positions, velocities=torch.zeros_like(positions))
    assert float(scene.metrics(lost)["fraction_lost"][0]) == 1.0
    assert bool(scene.terminated(lost)[0])


def test_scene_step_clamps_controls_to_the_limits() -> None:
    """A control 10× the limit steps exactly like the limit itself (planners see the env's physics)."""
    scene = make_scene("pouring", SMALL_POURING, dtype=torch.float64)
    state = scene.initial_state(1, variation={"target_grams": 100.0})
    limit = scene.control_limits[0]
    big = scene.step(state, torch.full((1, 1), 10.0 * limit, dtype=torch.float64))
    at = scene.step(state, torch.full((1, 1), limit, dtype=torch.float64))
    assert torch.equal(big.controlled, at.controlled) and torch.equal(big.positions, at.positions)
    control = torch.full((1, 1), 10.0 * limit, dtype=torch.float64, requires_grad=True)
    scene.step(state, control).controlled.sum().backward()
    assert float(control.grad) == 0.0  # beyond the limit the control has no effect
