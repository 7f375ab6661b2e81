"""Every registered env against the Gymnasium and SB3 API contracts (parametrised over the ids)."""

from __future__ import annotations

import copy
import pickle

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

import spnets_gym
from spnets_gym.envs import PlateEnv
from spnets_gym.registration import ENV_SPECS
from spnets_gym.scenes import load_scene_config

ENV_IDS = sorted(ENV_SPECS)
SCENE_OF = {"SPNets/Plate-v0": "plate", "SPNets/Pouring-v0": "pouring", "SPNets/Catching-v0": "catching"}


def _equal(a, b) -> bool:
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_equal(a[k], b[k]) for k in a)
    return np.array_equal(np.asarray(a), np.asarray(b))


def _actions(env, steps: int, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    shape = env.action_space.shape
    return [rng.uniform(-1.0, 1.0, shape).astype(np.float32) for _ in range(steps)]


def test_registration_table_registers_no_time_limit() -> None:
    """Each id has a vector entry point and no registered TimeLimit (the env's config ends episodes)."""
    for env_id in ENV_IDS:
        spec = gym.spec(env_id)
        assert spec.max_episode_steps is None
        assert spec.vector_entry_point is not None
    assert spnets_gym.__version__


@pytest.mark.parametrize("vector", [False, True])
def test_config_episode_steps_above_the_default_is_not_cut(vector: bool) -> None:
    """config={"episode_steps": 153} on Plate (default 150) truncates at step 153 in the single and vector env."""
    config = {"episode_steps": 153, "block": [2, 2, 2]}
    if vector:
        env = gym.make_vec("SPNets/Plate-v0", num_envs=2, vectorization_mode="vector_entry_point",
                           obs_mode="state", config=config)
    else:
        env = gym.make("SPNets/Plate-v0", obs_mode="state", config=config)
    env.reset(seed=0)
    zero = np.zeros(env.action_space.shape, dtype=np.float32)
    truncated_at = None
    for step in range(1, 160):
        _, _, terminated, truncated, _ = env.step(zero)
        assert not np.any(terminated)
        if np.any(truncated):
            truncated_at = step
            break
    assert truncated_at == 153
    env.close()


def test_make_with_module_prefix_needs_no_prior_import() -> None:
    """gym.make("spnets_gym:SPNets/Catching-v0") works in a fresh interpreter."""
    import subprocess
    import sys

    code = ("import gymnasium as gym\n"
            "env = gym.make('spnets_gym:SPNets/Catching-v0', obs_mode='state')\n"
            "obs, info = env.reset(seed=0)\n"
            "assert env.observation_space.contains(obs)\n")
    subprocess.run([sys.executable, "-c", code], check=True)


@pytest.mark.parametrize("obs_mode", ["pixels", "state"])
@pytest.mark.parametrize("env_id", ENV_IDS)
def test_gymnasium_check_env(env_id: str, obs_mode: str) -> None:
    """gymnasium's check_env passes (spaces, seeding determinism, render frames)."""
    env = gym.make(env_id, obs_mode=obs_mode, render_mode="rgb_array", render_size=(96, 72))
    check_env(env.unwrapped, skip_render_check=False)


@pytest.mark.parametrize("obs_mode", ["pixels", "state", "dict"])
@pytest.mark.parametrize("env_id", ENV_IDS)
def test_sb3_check_env(env_id: str, obs_mode: str) -> None:
    """Stable-Baselines3's check_env passes with no warning about the observation or action spaces."""
    import warnings

    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    env = gym.make(env_id, obs_mode=obs_mode)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        sb3_check_env(env, warn=True)
    assert not [str(w.message) for w in caught if "space" in str(w.message).lower()]


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_same_seed_same_actions_same_episode(env_id: str) -> None:
    """Same seed and actions give identical observations, rewards and infos over 50 steps."""
    runs = []
    for _ in range(2):
        env = gym.make(env_id, obs_mode="dict")
        obs, info = env.reset(seed=7)
        record = [(obs, info)]
        for action in _actions(env, 50):
            obs, reward, terminated, truncated, info = env.step(action)
            record.append((obs, reward, terminated, truncated, info))
            assert isinstance(reward, float) and isinstance(terminated, bool) and isinstance(truncated, bool)
            assert env.observation_space.contains(obs)
        runs.append(record)
    for first, second in zip(*runs):
        for a, b in zip(first, second):
            assert _equal(a, b)


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_different_seeds_differ(env_id: str) -> None:
    """The seed reaches the initial state (jitter or variation)."""
    env = gym.make(env_id, obs_mode="state")
    a, _ = env.reset(seed=0)
    b, _ = env.reset(seed=1)
    assert not np.array_equal(a, b)


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_copy_and_pickle_reproduce_reset_and_step(env_id: str) -> None:
    """A deep copy and a pickled round trip reset and step exactly like the original."""
    env = gym.make(env_id, obs_mode="dict")
    clones = [copy.deepcopy(env), pickle.loads(pickle.dumps(env))]
    action = _actions(env, 1)[0]
    expected = (env.reset(seed=3), env.step(action))
    for clone in clones:
        assert _equal(clone.reset(seed=3)[0], expected[0][0]) and clone.reset(seed=3)[1] == expected[0][1]
        obs, reward, terminated, truncated, info = clone.step(action)
        assert _equal(obs, expected[1][0]) and reward == expected[1][1] and info == expected[1][4]


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_bad_actions_raise_before_any_change(env_id: str) -> None:
    """NaN, inf, non-numeric and wrong-shape actions raise ValueError and leave the state untouched."""
    env = gym.make(env_id, obs_mode="state")
    env.reset(seed=0)
    before = env.unwrapped.state
    size = env.action_space.shape[0]
    bad = [np.full(size, np.nan), np.full(size, np.inf), np.zeros(size + 1), np.zeros((1, size)), "left"]
    for action in bad:
        with pytest.raises(ValueError, match="action"):
            env.step(action)
        assert env.unwrapped.state is before


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_out_of_bounds_actions_act_like_clipped_ones(env_id: str) -> None:
    """Actions outside [-1, 1] behave exactly like the clipped actions."""
    results = []
    for scale in (5.0, 1.0):
        env = gym.make(env_id, obs_mode="dict")
        env.reset(seed=2)
        size = env.action_space.shape[0]
        action = scale * np.where(np.arange(size) % 2 == 0, 1.0, -1.0).astype(np.float32)
        results.append([env.step(action) for _ in range(3)])
    for a, b in zip(*results):
        assert _equal(a[0], b[0]) and a[1:] == b[1:]


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_unknown_reset_option_raises(env_id: str) -> None:
    """reset(options=...) rejects keys that are not the task's variation keys."""
    env = gym.make(env_id)
    with pytest.raises(ValueError, match="unknown reset option"):
        env.reset(seed=0, options={"colour": "blue"})


def test_reset_options_select_the_variation() -> None:
    """options fix the variation (target bowl, target grams, catching schedule) and it reaches info."""
    plate = gym.make("SPNets/Plate-v0", obs_mode="state")
    _, info = plate.reset(seed=0, options={"target_bowl": 5})
    assert info["target_bowl"] == 5
    pouring = gym.make("SPNets/Pouring-v0", obs_mode="state")
    _, info = pouring.reset(seed=0, options={"target_grams": 120.0})
    assert info["target_grams"] == pytest.approx(120.0)
    catching = gym.make("SPNets/Catching-v0", obs_mode="state")
    _, info = catching.reset(seed=0, options={"switch_time": 4.4, "initial_direction": -1})
    assert info["switch_time"] == pytest.approx(4.4) and info["initial_direction"] == -1
    with pytest.raises(ValueError, match="target_bowl"):
        plate.reset(seed=0, options={"target_bowl": 9})


def test_rewards_are_minus_the_scene_loss() -> None:
    """The reward is minus the scene's per-step loss of the new state."""
    env = gym.make("SPNets/Pouring-v0", obs_mode="state")
    env.reset(seed=0)
    inner = env.unwrapped
    state = inner.state
    action = np.array([0.5], dtype=np.float32)
    _, reward, *_ = env.step(action)
    control = torch.tensor([[0.5 * inner.scene.control_limits[0]]], dtype=inner.scene.dtype)
    with torch.no_grad():
        expected = -float(inner.scene.loss(inner.scene.step(state, control), control)[0])
    assert reward == pytest.approx(expected, rel=1e-6, abs=1e-9)


def test_unstable_simulation_is_flagged_and_refused(monkeypatch) -> None:
    """A non-finite state ends the episode with sim_unstable, a finite observation and no further steps."""
    env = gym.make("SPNets/Plate-v0", obs_mode="state", unstable_penalty=3.0)
    obs0, _ = env.reset(seed=0)
    scene = env.unwrapped.scene
    original = scene.step

    def exploding(state, control, **kwargs):
        nxt = original(state, control, **kwargs)
        return type(nxt)(**{**nxt.__dict__, "positions": nxt.positions * float("nan")})

    monkeypatch.setattr(scene, "step", exploding)
    obs, reward, terminated, truncated, info = env.step(np.zeros(2, dtype=np.float32))
    assert info["sim_unstable"] and terminated and not truncated and reward == -3.0
    assert np.isfinite(obs).all() and env.observation_space.contains(obs)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(2, dtype=np.float32))
    monkeypatch.setattr(scene, "step", original)
    _, info = env.reset(seed=0)
    assert not info["sim_unstable"]


def test_bad_keyword_arguments_raise() -> None:
    """Unknown obs modes, render modes, config keys and fluid keys raise errors that name them."""
    from spnets_gym.config import ConfigError

    with pytest.raises(ValueError, match="obs_mode"):
        gym.make("SPNets/Plate-v0", obs_mode="depth")
    with pytest.raises(ValueError, match="render_mode"):
        PlateEnv(render_mode="human")
    with pytest.raises(ConfigError, match="viscosty"):
        gym.make("SPNets/Plate-v0", fluid={"viscosty": 1.0})
    with pytest.raises(ConfigError, match="resolution"):
        gym.make("SPNets/Plate-v0", resolution=-1.0)


def test_keyword_knobs_reach_the_scene() -> None:
    """resolution, fluid, camera_size and dtype reach the scene and the spaces."""
    env = gym.make("SPNets/Plate-v0", resolution=0.5, fluid={"viscosity": 30.0}, camera_size=(64, 48),
                   dtype=torch.float64)
    obs, _ = env.reset(seed=0)
    scene = env.unwrapped.scene
    assert obs.shape == (48, 64, 1) and env.observation_space.shape == (48, 64, 1)
    assert scene.config.resolution == 0.5 and scene.dtype == torch.float64
    assert float(scene.spnet.params.viscosity.detach()) == 30.0
    assert env.unwrapped.state.positions.shape[1] < 100


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_render_frames(env_id: str) -> None:
    """render() returns uint8 (H, W, 3) frames of the configured size."""
    env = gym.make(env_id, render_mode="rgb_array", render_size=(80, 60))
    env.reset(seed=0)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.shape == (60, 80, 3) and frame.std() > 0


def test_record_video_writes_a_file(tmp_path) -> None:
    """gymnasium.wrappers.RecordVideo records an episode of rgb_array frames to mp4."""
    from gymnasium.wrappers import RecordVideo

    env = gym.make("SPNets/Plate-v0", render_mode="rgb_array", render_size=(96, 64), max_episode_steps=4)
    env = RecordVideo(env, str(tmp_path), episode_trigger=lambda episode: True, disable_logger=True)
    env.reset(seed=0)
    done = False
    while not done:
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        done = terminated or truncated
    env.close()
    videos = list(tmp_path.glob("*.mp4"))
    assert videos and videos[0].stat().st_size > 0


def test_differentiable_step_gives_gradients_matching_finite_differences() -> None:
    """env.unwrapped.differentiable_step: d reward / d action agrees with a central difference (float64)."""
    env = gym.make("SPNets/Plate-v0", obs_mode="state", dtype=torch.float64)
    env.reset(seed=0)
    inner = env.unwrapped
    state = inner.state
    for _ in range(5):  # get the liquid moving first
        state, _ = inner.differentiable_step(state, torch.tensor([[0.3, -0.6]], dtype=torch.float64))
    state = state.detach()

    def total_reward(action: torch.Tensor) -> torch.Tensor:
        s, total = state, 0.0
        for _ in range(3):
            s, reward = inner.differentiable_step(s, action)
            total = total + reward.sum()
        return total

    action = torch.tensor([[0.2, -0.4]], dtype=torch.float64, requires_grad=True)
    (grad,) = torch.autograd.grad(total_reward(action), action)
    direction = torch.tensor([[0.6, 0.8]], dtype=torch.float64)
    eps = 1e-5
    with torch.no_grad():
        fd = (total_reward(action + eps * direction) - total_reward(action - eps * direction)) / (2 * eps)
    analytic = (grad * direction).sum()
    assert torch.isfinite(grad).all() and analytic.abs() > 0
    assert float(analytic) == pytest.approx(float(fd), rel=1e-3, abs=1e-9)
    assert inner.state is not state  # the env's own state is untouched by planning


def test_failed_reset_leaves_the_rng_alone() -> None:
    """A reset that raises (a bad option) does not change the random stream of later episodes."""
    env = gym.make("SPNets/Plate-v0", obs_mode="state")
    env.reset(seed=0)
    expected, _ = env.reset()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="target_bowl"):
        env.reset(options={"target_bowl": 99})
    got, _ = env.reset()
    np.testing.assert_array_equal(got, expected)


def test_config_episode_steps_is_the_time_limit() -> None:
    """A config's episode_steps truncates gym.make and gym.make_vec episodes alike (not the registered 150)."""
    env = gym.make("SPNets/Plate-v0", obs_mode="state", config={"episode_steps": 3})
    env.reset(seed=0)
    assert [env.step(np.zeros(2, np.float32))[3] for _ in range(3)] == [False, False, True]
    venv = gym.make_vec("SPNets/Plate-v0", num_envs=2, vectorization_mode="vector_entry_point", obs_mode="state",
                        config={"episode_steps": 3})
    venv.reset(seed=0)
    assert [bool(venv.step(np.zeros((2, 2), np.float32))[3].all()) for _ in range(3)] == [False, False, True]


def test_bad_dtype_and_render_size_raise() -> None:
    """Only float32/float64 (or their names) are accepted; render sizes must be positive integers."""
    assert gym.make("SPNets/Plate-v0", dtype="float64").unwrapped.scene.dtype == torch.float64
    for dtype in (torch.int64, "double", torch.float16):
        with pytest.raises(ValueError, match="dtype"):
            PlateEnv(dtype=dtype)
    for size in ((0, 10), (64,), (64.0, 48)):
        with pytest.raises(ValueError, match="render_size"):
            PlateEnv(render_size=size)
    with pytest.raises(ValueError, match="unstable_penalty"):
        PlateEnv(unstable_penalty=True)
