"""Stable-Baselines3 through the batched adapter: train_sb3 logs into the run, saves the model, SB3Policy evaluates it."""

from __future__ import annotations

import os
import signal
from dataclasses import replace

import numpy as np
import pytest
import torch

from spnets_gym.envs.spec import EnvSpec
from spnets_gym.policies.evaluate import evaluate
from spnets_gym.jobs.rundir import RunDir
from spnets_gym.jobs.train import MODEL_FILE, TrainConfig, train_in_run
from spnets_gym.policies.sb3 import PPOConfig, SACConfig, SB3Policy, policy_class_name, train_sb3

TINY = {"spacing": 0.02, "target_grams_max": 200.0, "episode_steps": 8}


def test_ppo_on_pixels_logs_saves_and_evaluates(tmp_path, monkeypatch) -> None:
    """PPO with SB3's CnnPolicy on the 160 × 120 labels: a row per rollout, an eval row, a saved model that
    SB3Policy loads and evaluate runs; --resume with a larger budget goes on from the saved step count; no
    SB3-<time> folder is left in the temp dir."""
    import tempfile

    temp = tmp_path / "temp"
    temp.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(temp))
    spec = EnvSpec(scene="pouring", overrides=TINY, obs_mode="pixels")
    config = PPOConfig(total_timesteps=16, num_envs=2, n_steps=4, batch_size=8, n_epochs=1, eval_every=8, eval_steps=2)
    policy, rows = _train(tmp_path / "run", spec, config)
    assert policy_class_name("auto", "pixels") == "CnnPolicy" and type(policy.model.policy).__name__ == "ActorCriticCnnPolicy"
    rollouts = [r for r in rows if "rollout/ep_len_mean" in r]
    assert [r["timesteps"] for r in rollouts] == [8, 16] and any("eval/mean_return" in r for r in rows)
    assert (tmp_path / "run" / MODEL_FILE).is_file()
    loaded = SB3Policy.load(tmp_path / "run" / MODEL_FILE, "ppo")
    task = spec.task()
    result = evaluate(loaded, task, [{"target_grams": 100.0}], max_steps=3, video_index=None, progress=False)
    assert result.episodes[0].length == 3 and np.isfinite(result.episodes[0].episode_return)
    policy, rows = _train(tmp_path / "run", spec, replace(config, total_timesteps=24), resume=True)
    assert policy.model.num_timesteps == 24 and [r["timesteps"] for r in rows if "rollout/ep_len_mean" in r] == [8, 16, 24]
    assert any("train/value_loss" in r for r in rows) and not list(temp.glob("SB3-*"))


def test_sac_saves_its_replay_buffer_and_a_resumed_run_reloads_it(tmp_path) -> None:
    """SAC on state vectors: the buffer is in the training state (and so the checkpoint); --resume starts with it
    full, not empty. train_sb3 itself writes no file."""
    spec = EnvSpec(scene="pouring", overrides=TINY, obs_mode="state")
    config = SACConfig(total_timesteps=12, num_envs=2, learning_starts=4, batch_size=4, buffer_size=100,
                       log_every=4, checkpoint_every=100)
    policy, state, _ = train_sb3(spec, config)
    saved = policy.model.replay_buffer.size()
    assert saved > 0 and state["replay_buffer"].numel() > 0 and state["timesteps"] == 12
    policy, _, rows = train_sb3(spec, replace(config, total_timesteps=16), state=state)
    assert policy.model.num_timesteps == 16
    assert policy.model.replay_buffer.size() == saved + 4 // config.num_envs  # kept the old transitions


STATE = EnvSpec(scene="pouring", overrides=TINY, obs_mode="state")


def _train(path, spec: EnvSpec, config, *, resume: bool = False):
    """Train in a run folder through the train job (checkpoints, resume, Ctrl-C); ``(policy, all rows)``."""
    run = RunDir.open(path, console=False) if resume else RunDir.create(path, console=False)
    with run:
        return train_in_run(TrainConfig(trainer=config.algorithm, env=spec, algorithm=config), run, progress=False)


def _without_wall_times(rows: list[dict]) -> list[dict]:
    return [{k: v for k, v in row.items() if not k.startswith("time/") and k != "eval/seconds"} for row in rows]


def _assert_same_run(straight, straight_rows, resumed, resumed_rows, resumed_at: int) -> None:
    """Bit-identical networks (every state_dict tensor) and the same metric rows, some of them after the resume."""
    expected, got = straight.model.policy.state_dict(), resumed.model.policy.state_dict()
    assert list(expected) == list(got)
    for name in expected:
        assert torch.equal(expected[name], got[name]), name
    assert straight.model.num_timesteps == resumed.model.num_timesteps
    assert any(r["timesteps"] > resumed_at and r.get("rollout/episodes") for r in resumed_rows)
    assert _without_wall_times(resumed_rows) == _without_wall_times(straight_rows)


def _step_hook(monkeypatch, call: int, action) -> None:
    """Run ``action()`` just before the batched env's ``call``-th step (1-based)."""
    from spnets_gym.envs.vector import SPNetsVectorEnv

    original, calls = SPNetsVectorEnv.step, []

    def step(self, actions):
        calls.append(None)
        if len(calls) == call:
            action()
        return original(self, actions)

    monkeypatch.setattr(SPNetsVectorEnv, "step", step)


def test_ppo_ctrl_c_and_resume_equal_an_uninterrupted_run(tmp_path, monkeypatch, python_sigint) -> None:
    """PPO on pixels (CnnPolicy, VecTransposeImage): a SIGINT mid-rollout stops at the end of that rollout's
    update with a checkpoint there; --resume then gives bit-identical networks and the same metric rows as an
    uninterrupted run (episodes of 3 steps, one of them spanning the interruption)."""
    spec = EnvSpec(scene="pouring", overrides={**TINY, "episode_steps": 3}, obs_mode="pixels")
    config = PPOConfig(total_timesteps=12, num_envs=2, n_steps=2, batch_size=2, n_epochs=2, checkpoint_every=100)
    straight, rows = _train(tmp_path / "straight", spec, config)
    with monkeypatch.context() as patch:
        _step_hook(patch, 3, lambda: os.kill(os.getpid(), signal.SIGINT))  # first step of the second rollout
        with pytest.raises(KeyboardInterrupt):
            _train(tmp_path / "split", spec, config)
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    with RunDir.open(tmp_path / "split", console=False) as run:
        assert run.load_checkpoint()["trainer_state"]["timesteps"] == 8 and [r["timesteps"] for r in run.read_metrics()] == [4, 8]
    resumed, resumed_rows = _train(tmp_path / "split", spec, config, resume=True)
    _assert_same_run(straight, rows, resumed, resumed_rows, resumed_at=8)


def test_sac_resume_equals_an_uninterrupted_run(tmp_path, monkeypatch) -> None:
    """SAC on state vectors, warm-up (action-space samples) and updates on both sides of the resume: a run
    stopped by its budget mid-episode, and one interrupted at once (KeyboardInterrupt) after a periodic
    checkpoint, both resume to bit-identical networks, replay buffer and metric rows of an uninterrupted run."""
    config = SACConfig(total_timesteps=16, num_envs=2, learning_starts=8, batch_size=4, buffer_size=100,
                       log_every=4, checkpoint_every=6, eval_every=8, eval_steps=2)
    straight, rows = _train(tmp_path / "straight", STATE, config)
    assert [r["timesteps"] for r in rows if "eval/mean_return" in r] == [8, 16]
    assert any("train/actor_loss" in r for r in rows)
    _train(tmp_path / "budget", STATE, replace(config, total_timesteps=6))
    resumed, resumed_rows = _train(tmp_path / "budget", STATE, config, resume=True)
    _assert_same_run(straight, rows, resumed, resumed_rows, resumed_at=6)

    def interrupt():
        raise KeyboardInterrupt

    with monkeypatch.context() as patch:
        _step_hook(patch, 6, interrupt)  # at 10 steps: the checkpoint at 6 stays, the rows after it go on resume
        with pytest.raises(KeyboardInterrupt):
            _train(tmp_path / "ctrl_c", STATE, config)
    with RunDir.open(tmp_path / "ctrl_c", console=False) as run:
        assert run.load_checkpoint()["trainer_state"]["timesteps"] == 6 and run.read_metrics()[-1]["timesteps"] == 8
    resumed, resumed_rows = _train(tmp_path / "ctrl_c", STATE, config, resume=True)
    _assert_same_run(straight, rows, resumed, resumed_rows, resumed_at=6)
    buffers = straight.model.replay_buffer, resumed.model.replay_buffer
    assert buffers[0].pos == buffers[1].pos and np.array_equal(buffers[0].observations, buffers[1].observations)
    assert np.array_equal(buffers[0].actions, buffers[1].actions)


def test_resume_refuses_a_changed_setting(tmp_path) -> None:
    """--resume with a setting that decides the training changed (num_envs, the observations) is a ConfigError
    naming it; the budget may change."""
    from spnets_gym.config import ConfigError

    config = SACConfig(total_timesteps=4, num_envs=2, learning_starts=2, batch_size=2, buffer_size=20)
    _train(tmp_path / "run", STATE, config)
    with pytest.raises(ConfigError, match=r"algorithm\.num_envs is 3, but the run was trained with 2"):
        _train(tmp_path / "run", STATE, replace(config, num_envs=3), resume=True)
    with pytest.raises(ConfigError, match=r"env\.obs_mode"):
        _train(tmp_path / "run", replace(STATE, obs_mode="dict"), config, resume=True)
    policy, _ = _train(tmp_path / "run", STATE, replace(config, total_timesteps=6), resume=True)
    assert policy.model.num_timesteps == 6
