"""The batched vector envs: equal to single envs, autoreset semantics, SB3 VecEnv adapter, PPO smoke runs."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.vector import AutoresetMode

import spnets_gym  # noqa: F401  (registers the ids)
from spnets_gym.registration import ENV_SPECS

ENV_IDS = sorted(ENV_SPECS)


def _vector(env_id: str, num_envs: int, **kwargs):
    return gym.make_vec(env_id, num_envs=num_envs, vectorization_mode="vector_entry_point", **kwargs)


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_vector_env_equals_single_envs(env_id: str) -> None:
    """B = 4 copies in one batched call equal four single envs (seed + i, same actions) in float64."""
    steps, batch = 8, 4
    venv = _vector(env_id, batch, obs_mode="dict", dtype=torch.float64)
    singles = [gym.make(env_id, obs_mode="dict", dtype=torch.float64) for _ in range(batch)]
    v_obs, v_info = venv.reset(seed=11)
    s_obs = [env.reset(seed=11 + i) for i, env in enumerate(singles)]
    for i in range(batch):
        np.testing.assert_array_equal(v_obs["pixels"][i], s_obs[i][0]["pixels"])
        np.testing.assert_allclose(v_obs["state"][i], s_obs[i][0]["state"], rtol=1e-6, atol=1e-7)
    rng = np.random.default_rng(0)
    for _ in range(steps):
        actions = rng.uniform(-1.2, 1.2, venv.action_space.shape).astype(np.float32)
        v_obs, v_rew, v_term, v_trunc, v_info = venv.step(actions)
        for i, env in enumerate(singles):
            obs, reward, terminated, truncated, info = env.step(actions[i])
            state_i = venv.unwrapped.state.index([i])
            np.testing.assert_allclose(state_i.positions.numpy(), env.unwrapped.state.positions.numpy(),
                                       rtol=0, atol=1e-12)
            assert v_rew[i] == pytest.approx(reward, rel=1e-10, abs=1e-12)
            assert v_term[i] == terminated and v_trunc[i] == truncated
            np.testing.assert_allclose(v_obs["state"][i], obs["state"], rtol=1e-6, atol=1e-6)
            for key, value in info.items():
                assert v_info[key][i] == pytest.approx(value, abs=1e-9), key


def test_vector_spaces_and_info_layout() -> None:
    """Batched spaces, float64 rewards, bool flags and Gymnasium's {key, _key} info layout."""
    venv = _vector("SPNets/Plate-v0", 3)
    obs, info = venv.reset(seed=0)
    assert venv.observation_space.contains(obs) and obs.shape == (3, 120, 160, 1)
    assert venv.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    obs, rewards, terminated, truncated, info = venv.step(venv.action_space.sample())
    assert rewards.shape == (3,) and rewards.dtype == np.float64
    assert terminated.dtype == bool and truncated.dtype == bool
    assert info["fraction_in_target"].shape == (3,) and info["_fraction_in_target"].all()


def test_vector_time_limit_and_next_step_autoreset() -> None:
    """Copies truncate at max_episode_steps; the next step resets them with reward 0 and a fresh time."""
    venv = _vector("SPNets/Catching-v0", 2, obs_mode="state", max_episode_steps=3)
    venv.reset(seed=0)
    actions = np.zeros((2, 1), dtype=np.float32)
    for _ in range(2):
        _, _, _, truncated, _ = venv.step(actions)
        assert not truncated.any()
    _, _, _, truncated, info = venv.step(actions)
    assert truncated.all() and np.allclose(info["time"], 3 / 60)
    _, rewards, terminated, truncated, info = venv.step(actions)
    assert (rewards == 0).all() and not terminated.any() and not truncated.any()
    assert np.allclose(info["time"], 0.0)


def test_partial_reset_gives_per_copy_times() -> None:
    """Resetting one copy (reset_mask) leaves the others' time; the batch then runs at two times in one call."""
    venv = _vector("SPNets/Catching-v0", 2, obs_mode="state", autoreset_mode=AutoresetMode.DISABLED)
    venv.reset(seed=0, options={"initial_direction": 1, "switch_time": 3.3})
    for _ in range(3):
        venv.step(np.zeros((2, 1), dtype=np.float32))
    _, info = venv.reset(options={"reset_mask": np.array([True, False])})
    assert np.allclose(info["time"], [0.0, 3 / 60])
    _, _, _, _, info = venv.step(np.zeros((2, 1), dtype=np.float32))
    assert np.allclose(info["time"], [1 / 60, 4 / 60])
    state = venv.unwrapped.state
    expected = venv.unwrapped.scene.source_x(torch.tensor([1 / 60, 4 / 60], dtype=torch.float64),
                                             state.variation["initial_direction"], state.variation["switch_time"])
    half = 0.5 * venv.unwrapped.scene.config.source_height
    angle = venv.unwrapped.scene.source_angle(torch.tensor([1 / 60, 4 / 60]), state.variation["rotation_sense"])
    np.testing.assert_allclose(state.translation[:, 0, 0].numpy(), (expected + half * torch.sin(angle)).numpy(),
                               atol=1e-6)


def test_vector_bad_input_raises() -> None:
    """Wrong-shape or NaN actions, bad masks, seeds and options raise ValueError naming them."""
    venv = _vector("SPNets/Pouring-v0", 2, obs_mode="state")
    venv.reset(seed=0)
    before = venv.unwrapped.state
    for actions in (np.zeros((3, 1)), np.array([[0.0], [np.nan]])):
        with pytest.raises(ValueError, match="action"):
            venv.step(actions)
    assert venv.unwrapped.state is before
    with pytest.raises(ValueError, match="reset_mask"):
        venv.reset(options={"reset_mask": [1, 0]})
    with pytest.raises(ValueError, match="seed"):
        venv.reset(seed=[1, 2, 3])
    with pytest.raises(ValueError, match="unknown reset option"):
        venv.reset(options={"grams": 100})
    _, info = venv.reset(seed=0, options={"target_grams": [100.0, 200.0]})
    np.testing.assert_allclose(info["target_grams"], [100.0, 200.0])


def test_sb3_vec_env_adapter() -> None:
    """The SB3 adapter passes reset/step through, resets finished copies at once and records terminal obs."""
    from spnets_gym.envs.sb3 import make_sb3_vec_env

    venv = make_sb3_vec_env("SPNets/Plate-v0", num_envs=2, obs_mode="state", max_episode_steps=2)
    venv.seed(5)
    obs = venv.reset()
    assert obs.shape == (2, venv.observation_space.shape[0])
    venv.step(np.zeros((2, 2), dtype=np.float32))
    obs, rewards, dones, infos = venv.step(np.zeros((2, 2), dtype=np.float32))
    assert dones.all() and rewards.dtype == np.float32
    assert all(info["TimeLimit.truncated"] for info in infos)
    assert all(venv.observation_space.contains(info["terminal_observation"]) for info in infos)
    assert np.allclose(obs[:, 0], 0.0)  # the reset copies start at time 0
    assert venv.get_attr("num_envs") == [2, 2]


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_ppo_cnn_policy_runs(env_id: str, tmp_path) -> None:
    """PPO("CnnPolicy", env).learn(64) runs on the pixel observations (small rollout buffer)."""
    from stable_baselines3 import PPO

    from stable_baselines3.common.logger import configure

    env = gym.make(env_id)
    model = PPO("CnnPolicy", env, n_steps=32, batch_size=32, n_epochs=1, seed=0, device="cpu")
    model.set_logger(configure(str(tmp_path / "log"), []))  # no SB3-<date> folders in the system temp dir
    model.learn(64)
    assert model.num_timesteps >= 64
    model.save(tmp_path / "ppo")


def test_ppo_on_the_sb3_vec_env(tmp_path) -> None:
    """PPO's MlpPolicy trains on the batched adapter with state observations."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.logger import configure

    from spnets_gym.envs.sb3 import make_sb3_vec_env

    venv = make_sb3_vec_env("SPNets/Pouring-v0", num_envs=4, obs_mode="state")
    model = PPO("MlpPolicy", venv, n_steps=8, batch_size=16, n_epochs=1, seed=0, device="cpu")
    model.set_logger(configure(str(tmp_path / "log"), []))
    model.learn(64)
    assert model.num_timesteps >= 64


def test_sb3_terminal_observation_is_the_final_observation() -> None:
    """info["terminal_observation"] holds the finished episode's last observation, not the reset one."""
    from spnets_gym.envs.sb3 import make_sb3_vec_env

    venv = make_sb3_vec_env("SPNets/Plate-v0", num_envs=2, obs_mode="state", max_episode_steps=2)
    venv.seed(5)
    venv.reset()
    venv.step(np.zeros((2, 2), np.float32))
    obs, _, dones, infos = venv.step(np.full((2, 2), 0.5, np.float32))
    assert dones.all()
    for info in infos:
        terminal = info["terminal_observation"]
        assert terminal[0] == pytest.approx(2 / 150, rel=1e-5)  # the time block: 2 steps into the episode
        np.testing.assert_allclose(terminal[3:5], 0.5)  # the control block: the last action
    assert np.allclose(obs[:, 0], 0.0)  # the returned observations are the reset ones


def test_vector_failed_reset_leaves_the_rngs_alone() -> None:
    """A vector reset that raises for copy 1 reseeds no copy: the next episodes are unchanged."""
    venv = _vector("SPNets/Pouring-v0", 2, obs_mode="state")
    venv.reset(seed=0)
    expected, _ = venv.reset()
    venv.reset(seed=0)
    with pytest.raises(ValueError, match="target_grams"):
        venv.reset(seed=123, options={"target_grams": [100.0, 1000.0]})
    got, _ = venv.reset()
    np.testing.assert_array_equal(got, expected)


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_vector_env_steps_on_cuda() -> None:
    """The vector env and its observations work with the simulation on cuda."""
    venv = _vector("SPNets/Plate-v0", 2, obs_mode="dict", device="cuda")
    venv.reset(seed=0)
    obs, rewards, *_ = venv.step(np.zeros((2, 2), np.float32))
    assert venv.observation_space.contains(obs) and np.isfinite(rewards).all()


def test_vector_state_dict_continues_exactly() -> None:
    """A fresh env loaded with state_dict() mid-episode steps, autoresets and draws new episodes bit for bit as
    the saved one (torch.save round trip with weights_only); another copy count is refused."""
    import io

    def make(num_envs: int = 2):
        return _vector("SPNets/Pouring-v0", num_envs, obs_mode="state", max_episode_steps=3,
                       config={"spacing": 0.02, "target_grams_max": 200.0})

    rng = np.random.default_rng(0)
    actions = [rng.uniform(-1, 1, (2, 1)).astype(np.float32) for _ in range(6)]
    venv = make()
    venv.reset(seed=3)
    venv.step(actions[0])
    venv.step(actions[1])
    buffer = io.BytesIO()
    torch.save(venv.unwrapped.state_dict(), buffer)
    expected = [venv.step(a) for a in actions[2:]]  # crosses the time limit: a NEXT_STEP reset draws from the RNGs
    restored = make()
    buffer.seek(0)
    restored.unwrapped.load_state_dict(torch.load(buffer, weights_only=True))
    for a, (obs, rewards, terminated, truncated, _) in zip(actions[2:], expected):
        got = restored.step(a)
        np.testing.assert_array_equal(got[0], obs)
        np.testing.assert_array_equal(got[1], rewards)
        assert (got[2] == terminated).all() and (got[3] == truncated).all()
    assert torch.equal(restored.unwrapped.state.positions, venv.unwrapped.state.positions)
    np.testing.assert_array_equal(restored.reset()[0], venv.reset()[0])  # the RNGs went on alike
    with pytest.raises(ValueError, match="copies"):
        make(3).unwrapped.load_state_dict(venv.unwrapped.state_dict())


def test_sb3_vec_env_state_dict_through_vec_monitor() -> None:
    """vec_env_state_dict over VecMonitor(SB3VecEnv): a restored stack returns the last observations and goes on
    with the same steps and episode returns; a wrapper with unknown state (VecNormalize) is refused by name."""
    from stable_baselines3.common.vec_env import VecMonitor, VecNormalize

    from spnets_gym.envs.sb3 import load_vec_env_state_dict, make_sb3_vec_env, vec_env_state_dict

    def make():
        return VecMonitor(make_sb3_vec_env("SPNets/Plate-v0", num_envs=2, obs_mode="state", max_episode_steps=3))

    actions = np.full((2, 2), 0.3, np.float32)
    venv = make()
    venv.seed(5)
    venv.reset()
    last, *_ = venv.step(actions)
    state = vec_env_state_dict(venv)
    expected = [venv.step(actions) for _ in range(3)]
    restored = make()
    np.testing.assert_array_equal(load_vec_env_state_dict(restored, state), last)
    for obs, rewards, dones, infos in expected:
        got = restored.step(actions)
        np.testing.assert_array_equal(got[0], obs)
        np.testing.assert_array_equal(got[1], rewards)
        assert (got[2] == dones).all()
        assert [i.get("episode", {}).get("r") for i in got[3]] == [i.get("episode", {}).get("r") for i in infos]
    assert any("episode" in info for info in expected[-2][3])
    with pytest.raises(ValueError, match="VecNormalize"):
        vec_env_state_dict(VecNormalize(make()))
