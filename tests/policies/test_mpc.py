"""Gradient MPC: lowers the horizon loss, survives zero gradients, and batches exactly (float64, tiny scenes)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from spnets_gym.policies.mpc import GradientMPC, MPCConfig, MPCPolicy
from spnets_gym.scenes import make_scene

SMALL_POURING = {"spacing": 0.02, "target_grams_max": 200.0}


def _pouring(dtype=torch.float64):
    return make_scene("pouring", SMALL_POURING, dtype=dtype)


def test_mpc_lowers_the_horizon_loss() -> None:
    """Three normalised gradient steps on a 5-step horizon lower the summed loss of the plan."""
    scene = _pouring()
    state = scene.initial_state(1, variation={"target_grams": 150.0}, generator=torch.Generator().manual_seed(0))
    planner = GradientMPC(scene, MPCConfig(horizon=5, iterations=3, step_size=0.3))
    zeros = torch.zeros(5, 1, 1, dtype=torch.float64)
    before, _ = scene.horizon_loss(state, zeros * planner.limits)
    plan, _ = planner.optimise(state, zeros)
    after, _ = scene.horizon_loss(state, plan * planner.limits)
    assert float(after.detach()) < float(before.detach())
    assert bool((plan.abs() <= 1.0).all()) and float(plan.abs().max()) > 0.0


def test_the_guard_keeps_actions_finite_on_a_zero_gradient() -> None:
    """Catching before any liquid leaves the source: the loss is exactly 0, the plan stays 0 and finite."""
    scene = make_scene("catching", {"resolution": 0.5}, dtype=torch.float64)
    state = scene.initial_state(1, variation={"initial_direction": 1, "switch_time": 3.3, "rotation_sense": 1})
    planner = GradientMPC(scene, MPCConfig(horizon=3, iterations=2))
    action = planner.plan(state)
    assert torch.isfinite(action).all() and float(action.abs().max()) == 0.0
    assert planner.stats.guarded == 2 * 3  # every planned action of both iterations was guarded


def test_batched_mpc_equals_per_element_mpc() -> None:
    """Two targets planned in one batch give the actions of two separate planners (to 1e-10) over 3 steps."""
    scene = _pouring()
    config = MPCConfig(horizon=4, iterations=2, step_size=0.2)
    targets = [100.0, 180.0]
    batch_state = scene.initial_state(2, variation={"target_grams": torch.tensor(targets)})
    batch_planner = GradientMPC(scene, config)
    singles = [(scene.initial_state(1, variation={"target_grams": t}), GradientMPC(scene, config)) for t in targets]
    with torch.no_grad():
        for _ in range(3):
            batch_action = batch_planner.plan(batch_state)
            for b, (state, planner) in enumerate(singles):
                action = planner.plan(state)
                assert torch.allclose(batch_action[b:b + 1], action, rtol=0, atol=1e-10)
                singles[b] = (scene.step(state, action * planner.limits), planner)
            batch_state = scene.step(batch_state, batch_action * batch_planner.limits)


def test_restarts_pick_the_lowest_loss_and_keep_drops_copies() -> None:
    """With 3 restarts the executed plan is the best of them; keep() drops the plans of finished copies."""
    scene = _pouring()
    state = scene.initial_state(2, variation={"target_grams": torch.tensor([100.0, 150.0])})
    planner = GradientMPC(scene, MPCConfig(horizon=3, iterations=1, restarts=3, seed=1))
    action = planner.plan(state)
    assert action.shape == (2, 1) and planner.plan_actions.shape == (3, 2, 1)
    single = GradientMPC(scene, MPCConfig(horizon=3, iterations=1))
    single.plan(state)
    assert bool((torch.as_tensor(planner.stats.last_loss) <= torch.as_tensor(single.stats.last_loss) + 1e-12).all())
    planner.keep(np.array([False, True]))
    assert planner.plan_actions.shape == (3, 1, 1)


def test_mpc_policy_acts_through_the_policy_interface() -> None:
    """MPCPolicy returns float32 actions (B, C) in [-1, 1] from (observation, state)."""
    scene = _pouring(torch.float32)
    policy = MPCPolicy(scene, MPCConfig(horizon=2))
    state = scene.initial_state(2, variation={"target_grams": torch.tensor([100.0, 150.0])})
    policy.reset(2)
    actions = policy.act(None, state)
    assert actions.dtype == np.float32 and actions.shape == (2, 1) and np.all(np.abs(actions) <= 1.0)


def test_bad_mpc_configs_raise() -> None:
    """Horizon 0, a negative step size or restart_scale > 1 are errors that name the field."""
    for bad, name in (({"horizon": 0}, "horizon"), ({"step_size": -1.0}, "step_size"),
                      ({"restart_scale": 2.0}, "restart_scale")):
        with pytest.raises(ValueError, match=name):
            MPCConfig(**bad)


def test_knots_smooth_the_update_and_as_many_knots_as_steps_change_nothing() -> None:
    """The hat functions interpolate linearly (rows sum to 1, K = T is the identity); with K = T the planner
    plans exactly as without knots, and with K = 2 each update is a straight line over the horizon."""
    from spnets_gym.policies.mpc import hat_basis

    basis = hat_basis(7, 3)
    assert torch.allclose(basis.sum(1), torch.ones(7, dtype=torch.float64))
    assert basis[:, 1].tolist() == pytest.approx([0, 1 / 3, 2 / 3, 1, 2 / 3, 1 / 3, 0])
    assert torch.equal(hat_basis(5, 5), torch.eye(5, dtype=torch.float64))
    scene = _pouring()
    state = scene.initial_state(1, variation={"target_grams": 150.0}, generator=torch.Generator().manual_seed(0))
    zeros = torch.zeros(5, 1, 1, dtype=torch.float64)
    plain, _ = GradientMPC(scene, MPCConfig(horizon=5, step_size=0.3)).optimise(state, zeros)
    same, _ = GradientMPC(scene, MPCConfig(horizon=5, step_size=0.3, knots=5)).optimise(state, zeros)
    assert torch.allclose(plain, same, rtol=0, atol=1e-12)
    line, _ = GradientMPC(scene, MPCConfig(horizon=5, step_size=0.3, knots=2)).optimise(state, zeros)
    steps = line[:, 0, 0]
    assert float(steps.abs().max()) > 0 and torch.allclose(steps[1:] - steps[:-1], (steps[1] - steps[0]).expand(4))
    with pytest.raises(ValueError, match="knots"):
        MPCConfig(horizon=4, knots=5)
    with pytest.raises(ValueError, match="knots"):
        MPCConfig(knots=1)
