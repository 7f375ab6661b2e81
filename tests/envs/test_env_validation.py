"""Bad input reaches no tensor: configs, reset options, actions and states are checked and named (issue 10)."""

from __future__ import annotations

import datetime
from dataclasses import replace

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.vector import AutoresetMode

import spnets_gym  # noqa: F401
from spnets_gym.config import ConfigError
from spnets_gym.envs.sb3 import make_sb3_vec_env
from spnets_gym.scenes import make_scene


def _small(env_id: str, **kwargs):
    return gym.make(env_id, obs_mode="state", camera_size=(40, 30), **kwargs)


@pytest.mark.parametrize("env_id, kwargs", [("SPNets/Plate-v0", {"resolution": 0.01}),
                                            ("SPNets/Catching-v0", {"resolution": 0.01}),
                                            ("SPNets/Pouring-v0", {"resolution": 0.3})])
def test_too_few_particles_is_a_config_error_naming_resolution(env_id: str, kwargs: dict) -> None:
    """resolution=0.01 (N = 0 on Plate, a torch RuntimeError on Catching before) is a ConfigError naming resolution."""
    with pytest.raises(ConfigError, match="resolution.*min_particles"):
        gym.make(env_id, **kwargs)


def test_too_many_particles_fails_before_allocating() -> None:
    """spacing=1e-9 (6 s, then an overflow before) fails at once with a ConfigError naming max_particles."""
    import time

    start = time.perf_counter()
    with pytest.raises(ConfigError, match="max_particles"):
        make_scene("plate", {"spacing": 1e-9, "block": [100000, 100000, 100000]})
    with pytest.raises(ConfigError, match="max_particles"):
        make_scene("pouring", {"spacing": 1e-9})
    assert time.perf_counter() - start < 5.0  # generous: the point is that nothing huge was allocated


@pytest.mark.parametrize("env_id, options", [
    ("SPNets/Plate-v0", {"target_bowl": None}), ("SPNets/Plate-v0", {"target_bowl": "3"}),
    ("SPNets/Plate-v0", {"target_bowl": 2**63}), ("SPNets/Plate-v0", {"target_bowl": 2**64}),
    ("SPNets/Plate-v0", {"target_bowl": True}),
    ("SPNets/Catching-v0", {"switch_time": None}), ("SPNets/Catching-v0", {"initial_direction": "1"}),
    ("SPNets/Catching-v0", {"initial_direction": 1 + 0j}), ("SPNets/Catching-v0", {"rotation_sense": 0}),
    ("SPNets/Pouring-v0", {"target_grams": None}), ("SPNets/Pouring-v0", {"target_grams": "150"}),
])
def test_wrong_typed_reset_options_raise_value_errors_naming_the_key(env_id: str, options: dict) -> None:
    """Each reported option raises ValueError naming its key; the env then resets normally."""
    env = _small(env_id)
    key = next(iter(options))
    with pytest.raises(ValueError, match=key):
        env.reset(seed=0, options=options)
    env.reset(seed=0)


def test_wrong_typed_vector_reset_options_raise() -> None:
    """The vector env passes each copy's option to the same checks."""
    venv = gym.make_vec("SPNets/Plate-v0", num_envs=2, vectorization_mode="vector_entry_point", obs_mode="state")
    for options in ({"target_bowl": [1, "2"]}, {"target_bowl": None}, {"target_bowl": [0, 9]}):
        with pytest.raises(ValueError, match="target_bowl"):
            venv.reset(seed=0, options=options)
    venv.reset(seed=0, options={"target_bowl": [1, 2]})


@pytest.mark.parametrize("action", [
    ["1"], np.array(["1"]), np.array([1 + 0j]), np.array([True]), [None],
    np.array(["2020-01-01"], dtype="datetime64[D]"), np.array([1], dtype="timedelta64[s]"),
    np.ma.masked_array([0.5], mask=[True]), [datetime.datetime(2020, 1, 1)],
])
def test_non_real_actions_raise_and_change_nothing(action) -> None:
    """Strings, complex, bools, dates, durations, objects and masked arrays are rejected before any change."""
    env = _small("SPNets/Pouring-v0")
    env.reset(seed=0)
    before = env.unwrapped.state
    with pytest.raises(ValueError, match="action"):
        env.step(action)
    assert env.unwrapped.state is before


def test_a_tensor_that_requires_grad_is_a_valid_action() -> None:
    """A torch tensor with requires_grad=True steps like the same numbers as an array."""
    results = []
    for action in (torch.tensor([0.3], requires_grad=True), np.array([0.3], dtype=np.float32)):
        env = _small("SPNets/Pouring-v0")
        env.reset(seed=0)
        results.append(env.step(action)[1])
    assert results[0] == results[1]


def test_non_finite_reward_from_a_finite_state_takes_the_unstable_path() -> None:
    """Gravity −1e25 without a speed cap: finite float32 positions (~1e23 m) but an infinite loss is flagged
    sim_unstable, penalised, and the env refuses to go on."""
    config = {"physics": {"gravity": [0.0, -1e25, 0.0], "max_speed": None}}
    env = _small("SPNets/Pouring-v0", config=config, unstable_penalty=4.0)
    env.reset(seed=0)
    for _ in range(5):
        obs, reward, terminated, _, info = env.step(np.zeros(1, dtype=np.float32))
        if info["sim_unstable"]:
            break
    assert info["sim_unstable"] and terminated and reward == -4.0
    assert env.observation_space.contains(obs)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(1, dtype=np.float32))


def test_vector_env_in_disabled_mode_refuses_to_step_unstable_copies(monkeypatch) -> None:
    """DISABLED autoreset: after a copy turns non-finite, step raises (changing nothing) until it is reset."""
    venv = gym.make_vec("SPNets/Plate-v0", num_envs=2, vectorization_mode="vector_entry_point", obs_mode="state",
                        autoreset_mode=AutoresetMode.DISABLED)
    venv.reset(seed=0)
    task = venv.unwrapped.task if hasattr(venv, "unwrapped") else venv.task
    original = task.scene.step

    def half_exploding(state, control, **kwargs):
        nxt = original(state, control, **kwargs)
        positions = nxt.positions.clone()
        positions[1] = float("nan")
        return replace(nxt, positions=positions)

    monkeypatch.setattr(task.scene, "step", half_exploding)
    zeros = np.zeros((2, 2), dtype=np.float32)
    _, rewards, terminated, _, infos = venv.step(zeros)
    assert terminated.tolist() == [False, True] and infos["sim_unstable"].tolist() == [False, True]
    monkeypatch.setattr(task.scene, "step", original)
    state = venv.state
    with pytest.raises(RuntimeError, match=r"copies \[1\]"):
        venv.step(zeros)
    assert venv.state is state
    venv.reset(options={"reset_mask": np.array([False, True])})
    _, _, terminated, _, infos = venv.step(zeros)
    assert not terminated.any() and not infos["sim_unstable"].any()


@pytest.mark.parametrize("make_bad", [
    lambda env, other: other,                                                  # another scene's state
    lambda env, other: replace(env.state, variation={"target_bowl": torch.tensor([9])}),
    lambda env, other: replace(env.state, positions=env.state.positions[:, :10],
                               velocities=env.state.velocities[:, :10]),       # 10 of 100 particles
    lambda env, other: replace(env.state, controlled=env.state.controlled[:, :1]),
    lambda env, other: replace(env.state, positions=env.state.positions.double()),
    lambda env, other: replace(env.state, translation=env.state.translation[:, :2]),
])
def test_set_state_rejects_states_it_cannot_step(make_bad) -> None:
    """Another scene's state, target_bowl=9, 10 of 100 particles, wrong widths or dtype: ValueError; env usable."""
    env = gym.make("SPNets/Plate-v0", obs_mode="state").unwrapped
    env.reset(seed=0)
    other = make_scene("pouring", {"spacing": 0.02, "target_grams_max": 200.0}).initial_state(1)
    good = env.state
    with pytest.raises(ValueError):
        env.set_state(make_bad(env, other))
    assert env.state is good
    env.step(np.zeros(2, dtype=np.float32))


def test_render_fps_never_rounds_to_zero() -> None:
    """A 10 s timestep gives render_fps 1, not 0 (RecordVideo asserts on 0)."""
    env = gym.make("SPNets/Plate-v0", obs_mode="state", config={"physics": {"timestep": 10.0}})
    assert env.metadata["render_fps"] == 1
    venv = gym.make_vec("SPNets/Plate-v0", num_envs=1, vectorization_mode="vector_entry_point", obs_mode="state",
                        config={"physics": {"timestep": 10.0}})
    assert venv.metadata["render_fps"] == 1


def test_sb3_adapter_drops_actions_of_a_rejected_step() -> None:
    """After step_wait raises on a bad action, a second step_wait without step_async raises too."""
    venv = make_sb3_vec_env("SPNets/Plate-v0", num_envs=2, obs_mode="state")
    venv.reset()
    venv.step_async(np.full((2, 2), np.nan))
    with pytest.raises(ValueError, match="NaN"):
        venv.step_wait()
    with pytest.raises(RuntimeError, match="step_async"):
        venv.step_wait()


def test_gym_make_config_42_is_a_config_error() -> None:
    """config=42 raises ConfigError naming what config may be, not a TypeError from Path."""
    with pytest.raises(ConfigError, match="config must be"):
        gym.make("SPNets/Plate-v0", config=42)
