"""Stable-Baselines3 through the batched adapter: train_sb3 logs into the run, saves the model, SB3Policy evaluates it."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from spnets_gym.envs.spec import EnvSpec
from spnets_gym.policies.evaluate import evaluate
from spnets_gym.policies.sb3 import (MODEL_FILE, REPLAY_BUFFER_FILE, PPOConfig, SACConfig, SB3Policy, policy_class_name,
                                    train_sb3)
from spnets_gym.runs import RunDir

TINY = {"spacing": 0.02, "target_grams_max": 200.0, "episode_steps": 8}


def test_ppo_on_pixels_logs_saves_and_evaluates(tmp_path) -> None:
    """PPO with SB3's CnnPolicy on the 160 × 120 labels: a row per rollout, an eval row, a saved model that
    SB3Policy loads and evaluate runs; --resume with a larger budget goes on from the saved step count."""
    spec = EnvSpec(scene="pouring", overrides=TINY, obs_mode="pixels")
    config = PPOConfig(total_timesteps=16, num_envs=2, n_steps=4, batch_size=8, n_epochs=1, eval_every=8, eval_steps=2)
    with RunDir.create(tmp_path / "run", console=False) as run:
        policy, rows = train_sb3(spec, config, run, progress=False)
    assert policy_class_name("auto", "pixels") == "CnnPolicy" and type(policy.model.policy).__name__ == "ActorCriticCnnPolicy"
    rollouts = [r for r in rows if "rollout/ep_len_mean" in r]
    assert [r["timesteps"] for r in rollouts] == [8, 16] and any("eval/mean_return" in r for r in rows)
    assert (tmp_path / "run" / MODEL_FILE).is_file()
    loaded = SB3Policy.load(tmp_path / "run" / MODEL_FILE, "ppo")
    task = spec.task()
    result = evaluate(loaded, task, [{"target_grams": 100.0}], max_steps=3, video_index=None, progress=False)
    assert result.episodes[0].length == 3 and np.isfinite(result.episodes[0].episode_return)
    with RunDir.open(tmp_path / "run", console=False) as run:
        policy, rows = train_sb3(spec, replace(config, total_timesteps=24), run, progress=False)
    assert policy.model.num_timesteps == 24 and [r["timesteps"] for r in rows if "rollout/ep_len_mean" in r] == [8, 16, 24]


def test_sac_saves_its_replay_buffer_and_a_resumed_run_reloads_it(tmp_path) -> None:
    """SAC on state vectors: the buffer is saved beside the model; --resume starts with it full, not empty."""
    spec = EnvSpec(scene="pouring", overrides=TINY, obs_mode="state")
    config = SACConfig(total_timesteps=12, num_envs=2, learning_starts=4, batch_size=4, buffer_size=100,
                       log_every=4, checkpoint_every=100)
    with RunDir.create(tmp_path / "run", console=False) as run:
        policy, _ = train_sb3(spec, config, run, progress=False)
    saved = policy.model.replay_buffer.size()
    assert saved > 0 and (tmp_path / "run" / REPLAY_BUFFER_FILE).is_file()
    with RunDir.open(tmp_path / "run", console=False) as run:
        policy, _ = train_sb3(spec, replace(config, total_timesteps=16), run, progress=False)
    assert policy.model.num_timesteps == 16
    assert policy.model.replay_buffer.size() == saved + 4 // config.num_envs  # kept the old transitions
