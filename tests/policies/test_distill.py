"""DAgger from gradient MPC (policies/distill.py) on a tiny pouring scene (27 particles, state vectors, MLP)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from spnets_gym.envs.spec import EnvSpec
from spnets_gym.jobs.rundir import RunDir
from spnets_gym.jobs.train import TrainConfig, load_run_policy, train_in_run
from spnets_gym.policies.distill import DistillConfig, _Mixture, train_distill
from spnets_gym.policies.mpc import MPCConfig, MPCPolicy
from spnets_gym.policies.networks import NetworkConfig, NetworkPolicy

TINY = {"spacing": 0.02, "target_grams_max": 200.0}
SPEC = EnvSpec(scene="pouring", overrides=TINY, obs_mode="state")
QUICK = DistillConfig(rounds=2, episodes=2, max_steps=12, epochs=20, minibatch=8, learning_rate=3e-3,
                      expert=MPCConfig(horizon=3), network=NetworkConfig(normalize_observations=True))


def test_the_student_fits_the_expert_and_rows_count_the_data() -> None:
    """Each round adds every visited step's (observation, MPC action) pair; the fit lowers the squared action
    error well below that of the untrained student (whose actions are ~0)."""
    policy, state, rows = train_distill(SPEC, QUICK)
    samples = [r["train/samples"] for r in rows]
    assert samples[0] > 0 and samples[1] > samples[0] == rows[0]["train/env_steps"]
    assert state["dataset"]["observations"].shape[0] == samples[-1] == state["dataset"]["actions"].shape[0]
    assert [r["train/expert_share"] for r in rows] == [1.0, 0.5]
    data, targets = state["dataset"]["observations"], state["dataset"]["actions"]
    untrained = float(targets.pow(2).mean())  # the error of a policy that outputs 0
    with torch.no_grad():
        fitted = float((policy.network(data) - targets).pow(2).mean())
    assert fitted < 0.5 * untrained and rows[-1]["train/loss"] == pytest.approx(fitted, rel=0.5)
    assert {"train/dead_units", "train/saturated_actions", "round/within_tolerance"} <= set(rows[-1])


def test_round_zero_executes_the_expert_and_later_rounds_mix() -> None:
    """The mixture records the expert's action at every step; with share 1 it executes it, with share 0 the
    student's."""
    task = SPEC.task()
    state = task.scene.initial_state(3, generator=torch.Generator().manual_seed(0))
    observation = task.observations(state, task.metrics(state), torch.zeros(3, task.scene.control_dim))
    student = NetworkPolicy(torch.nn.Sequential(torch.nn.Linear(observation.shape[1], 1), torch.nn.Tanh()))
    for share in (1.0, 0.0):
        expert = MPCPolicy(task.scene, MPCConfig(horizon=2))
        mixture = _Mixture(expert, student, share, np.random.default_rng(0))
        mixture.reset(3)
        executed = mixture.act(observation, state)
        recorded = mixture.actions[-1]
        assert np.array_equal(executed, recorded if share == 1.0 else student.act(observation, state))
        assert len(mixture.observations) == 1 and mixture.observations[0].shape == np.asarray(observation).shape


def test_resume_equals_uninterrupted(tmp_path) -> None:
    """2 rounds straight and 1 + resume 1 give identical networks, data sets and losses (through the train job)."""
    def train(path, config, resume=False):
        run = RunDir.open(path, console=False) if resume else RunDir.create(path, console=False)
        with run:
            return train_in_run(TrainConfig(trainer="distill", env=SPEC, algorithm=config), run, progress=False)

    straight, rows = train(tmp_path / "straight", QUICK)
    train(tmp_path / "split", replace(QUICK, rounds=1))
    resumed, resumed_rows = train(tmp_path / "split", QUICK, resume=True)
    for a, b in zip(straight.network.state_dict().values(), resumed.network.state_dict().values()):
        assert torch.equal(a, b)
    assert [r["train/loss"] for r in rows] == [r["train/loss"] for r in resumed_rows]
    loaded = load_run_policy(tmp_path / "straight", SPEC.task())  # what train.py evaluate --run evaluates
    assert loaded.name == "distill"
    for a, b in zip(straight.network.state_dict().values(), loaded.network.state_dict().values()):
        assert torch.equal(a, b)


def test_bad_settings_are_named() -> None:
    with pytest.raises(ValueError, match="expert_share must be within"):
        DistillConfig(expert_share=1.5)
    with pytest.raises(ValueError, match="rounds"):
        DistillConfig(rounds=0)
    with pytest.raises(ValueError, match="obs_mode 'state' or 'pixels'"):
        train_distill(replace(SPEC, obs_mode="dict"), QUICK)
