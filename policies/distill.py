"""Distilling gradient MPC into a policy network by DAgger (Ross, Gordon & Bagnell 2011), a plain trainer function.

Gradient MPC through the differentiable scene reaches the paper's pouring and plate results, but it plans at
every step (tenths of a second per step on 2 cores); a policy network acts in milliseconds. :func:`train_distill`
turns the first into the second. Each round:

1. one batch of episodes — ``episodes`` task variations sampled by the scene, or a named variation set — runs
   through the one evaluation loop (:func:`~spnets_gym.policies.evaluate.evaluate`, so the observations are
   exactly the env's) under a mixture policy: at every step the **expert** (:class:`~spnets_gym.policies.mpc.
   GradientMPC` on the scene's loss, :class:`~spnets_gym.policies.mpc.MPCConfig`) plans from the state, and its
   action is recorded with the observation; the action executed is the expert's with probability
   ``expert_share ** round`` (round 0: the expert alone, behaviour cloning) and the student's otherwise, so
   later rounds visit the states the student's own mistakes lead to and label them with what MPC would do;
2. the student is fitted to every round's (observation, expert action) pairs so far by mean squared error
   (Adam, ``epochs`` passes of shuffled minibatches).

The learning signal is the expert's actions on the task's own loss: nothing here pays for ending early.

:func:`train_distill` writes no files. It returns ``(policy, state, rows)``; the state (network, Adam, the
aggregated data set, the counters) goes to ``on_checkpoint`` every ``checkpoint_every`` rounds and back in as
``state=`` to go on. Each round draws its randomness from ``(seed, round)``, so a resumed run reproduces an
uninterrupted one (tested). ``should_stop`` ends training after the current round.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
import torch
from torch import Tensor, nn
from tqdm import tqdm

from spnets_gym.config import require_integers, require_numbers
from spnets_gym.envs.spec import EnvSpec
from spnets_gym.envs.task import SceneTask
from spnets_gym.policies.apg import make_network
from spnets_gym.policies.base import Policy
from spnets_gym.policies.evaluate import evaluate, quick_evaluation, summarise
from spnets_gym.policies.mpc import MPCConfig, MPCPolicy
from spnets_gym.policies.networks import NetworkConfig, NetworkPolicy, health_metrics, unhealthy_reason
from spnets_gym.registry import variation_set
from spnets_gym.scenes.base import SceneState

__all__ = ["DistillConfig", "train_distill", "RESUME_MAY_CHANGE"]

logger = logging.getLogger(__name__)

#: DistillConfig fields a resumed run may change (the budget and the cadence).
RESUME_MAY_CHANGE = ("rounds", "checkpoint_every", "eval_every", "eval_steps")


@dataclass(frozen=True)
class DistillConfig:
    """Settings of :func:`train_distill`.

    Attributes:
        rounds: DAgger rounds (each one batch of episodes, then a fit).
        episodes: episodes per round, their variations sampled by the scene (its training distribution, e.g.
            pouring's targets uniform in 75–275 g) from ``(seed, round)``; ignored with ``variation_set``.
        variation_set: run the scene's variation set of this name every round instead
            (:func:`~spnets_gym.registry.variation_set`; e.g. catching's ``both_senses``). ``None``: sampled.
        max_steps: steps per episode (``None``: the scene's ``episode_steps``, the env's time limit; episodes
            that terminate leave the batch earlier, as in the evaluation).
        expert_share: ``β``: in round ``r ≥ 1`` each step executes the expert's action with probability ``β^r``
            (per copy), else the student's; round 0 always the expert's. 0: pure DAgger after round 0.
        epochs: passes over the aggregated data set per round.
        minibatch: samples per Adam step.
        learning_rate: Adam's step size.
        expert: the gradient-MPC expert's settings (those of ``train.py evaluate --policy mpc``).
        network: the student network (an MLP on the state vector, or the CNN on pixels).
        checkpoint_every: hand the state to ``on_checkpoint`` every this many rounds (and at the end).
        eval_every: evaluate the student on the quick variation set every this many rounds (``None``: only
            the final evaluation of the train job).
        eval_steps: step limit of those evaluations (``None``: the scene's episode length).
        seed: seed of the network's initialisation, the sampled variations, the mixture and the shuffling.
    """

    rounds: int = 4
    episodes: int = 16
    variation_set: str | None = None
    max_steps: int | None = None
    expert_share: float = 0.5
    epochs: int = 100
    minibatch: int = 256
    learning_rate: float = 1e-3
    expert: MPCConfig = field(default_factory=MPCConfig)
    network: NetworkConfig = field(default_factory=NetworkConfig)
    checkpoint_every: int = 1
    eval_every: int | None = None
    eval_steps: int | None = None
    seed: int = 0

    #: The algorithm's name on the command line.
    algorithm = "distill"

    def __post_init__(self) -> None:
        require_integers(self, ("rounds", "episodes", "epochs", "minibatch", "checkpoint_every"), minimum=1)
        require_integers(self, ("max_steps", "eval_every", "eval_steps"), minimum=1, allow_none=True)
        require_integers(self, ("seed",))
        require_numbers(self, ("learning_rate",), minimum=0.0, strict=True)
        require_numbers(self, ("expert_share",), minimum=0.0)
        if self.expert_share > 1.0:
            raise ValueError(f"DistillConfig.expert_share must be within [0, 1], got {self.expert_share}")
        if self.variation_set is not None and not isinstance(self.variation_set, str):
            raise ValueError(f"DistillConfig.variation_set must be a set's name, got {self.variation_set!r}")


class _Mixture(Policy):
    """DAgger's data-collecting policy: records the expert's action at every step, executes a mixture."""

    name = "dagger"

    def __init__(self, expert: MPCPolicy, student: NetworkPolicy, share: float, rng: np.random.Generator) -> None:
        self.expert, self.student, self.share, self.rng = expert, student, share, rng
        self.observations: list[np.ndarray] = []
        self.actions: list[np.ndarray] = []

    def reset(self, batch_size: int) -> None:
        self.expert.reset(batch_size)

    def keep(self, mask: np.ndarray) -> None:
        self.expert.keep(mask)

    def act(self, observation: Any, state: SceneState) -> np.ndarray:
        target = self.expert.act(observation, state)
        self.observations.append(np.array(observation, copy=True))
        self.actions.append(target)
        if self.share >= 1.0:
            return target
        own = self.student.act(observation, state)
        take_expert = self.rng.random(len(target)) < self.share
        return np.where(take_expert[:, None], target, own).astype(np.float32)


def _round_variations(task: SceneTask, config: DistillConfig, generator: torch.Generator) -> list[dict[str, Any]]:
    """The round's task variations: the named set, or ``episodes`` drawn by the scene's own sampler."""
    if config.variation_set is not None:
        return variation_set(task.scene.name, config.variation_set)
    with torch.no_grad():
        drawn = task.scene.initial_state(config.episodes, generator=generator).variation
    return [{key: values[i].item() for key, values in drawn.items()} for i in range(config.episodes)]


def _fit(network: nn.Module, optimizer: torch.optim.Optimizer, observations: Tensor, actions: Tensor,
         config: DistillConfig, generator: torch.Generator) -> float:
    """``epochs`` passes of minibatch Adam on the mean squared action error; the last pass's mean loss."""
    parameter = next(network.parameters())
    count = observations.shape[0]
    last = math.nan
    for _ in range(config.epochs):
        order = torch.randperm(count, generator=generator)
        total = 0.0
        for begin in range(0, count, config.minibatch):
            rows = order[begin:begin + config.minibatch]
            target = actions[rows].to(device=parameter.device, dtype=parameter.dtype)
            inputs = observations[rows].to(device=parameter.device)
            loss = (network(inputs) - target).pow(2).mean()
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            total += float(loss.detach()) * len(rows)
        last = total / count
    return last


def train_distill(env_spec: EnvSpec, config: DistillConfig, *, state: Mapping[str, Any] | None = None,
                  task: SceneTask | None = None, device: torch.device | str = "cpu", progress: bool = False,
                  on_metrics: Callable[[dict[str, Any]], None] | None = None,
                  on_checkpoint: Callable[[dict[str, Any]], None] | None = None,
                  should_stop: Callable[[], bool] | None = None,
                  ) -> tuple[NetworkPolicy, dict[str, Any], list[dict[str, Any]]]:
    """Distil gradient MPC into a policy network by DAgger (a plain function: it writes no files).

    Args:
        env_spec: the environment (scene preset, overrides, observation mode ``"state"`` or ``"pixels"``).
        config: the trainer's settings.
        state: a training state this function returned or passed to ``on_checkpoint`` (``None``: start afresh).
        task: ``env_spec``'s task, if the caller built it already.
        device: torch device of the simulation and the network.
        progress: show a tqdm bar over the rounds.
        on_metrics: called with each metrics row as it is made.
        on_checkpoint: called with the training state every ``checkpoint_every`` rounds.
        should_stop: asked after every round; ``True`` ends training there.

    Returns:
        ``(policy, state, rows)``: the student as a :class:`NetworkPolicy`, the training state after the last
        round (network, Adam, the data set ``{"observations", "actions"}``, counters) and this call's rows.

    Metrics rows (one per round, ``iteration`` = the round): ``train/loss`` (the last epoch's mean squared
    action error), ``train/samples`` (the data set's size), ``train/expert_share`` (``β^r``), ``train/reward``
    (mean reward per step of the round's episodes, under the mixture), ``train/env_steps`` (steps simulated so
    far, every copy counted), ``train/dead_units`` and ``train/saturated_actions`` (the student's health on the
    round's observations), ``time/iteration_s``, and the round's episodes' headline numbers under ``round/*``
    (e.g. ``round/within_tolerance``); every ``eval_every`` rounds an ``eval/*`` row of the student alone.
    """
    task = env_spec.task(device=device) if task is None else task
    if task.obs_mode not in ("state", "pixels"):
        raise ValueError(f"train_distill needs env.obs_mode 'state' or 'pixels', got {task.obs_mode!r}")
    network = make_network(task, config)
    optimizer = torch.optim.Adam(network.parameters(), lr=config.learning_rate)
    observations: Tensor | None = None
    actions: Tensor | None = None
    start, env_steps = 0, 0
    if state is not None:
        network.load_state_dict(state["policy"])
        optimizer.load_state_dict(state["optimizer"])
        observations, actions = state["dataset"]["observations"], state["dataset"]["actions"]
        start, env_steps = int(state["iteration"]) + 1, int(state["env_steps"])
        logger.info("resuming distill from round %d (%d samples)", start, observations.shape[0])
    student = NetworkPolicy(network, name="distill")
    expert = MPCPolicy(task.scene, config.expert)
    logger.info("distill on %s: gradient MPC (T=%d, %d iteration(s)) into a %s, %d rounds",
                task.scene.name, config.expert.horizon, config.expert.iterations, type(network).__name__,
                config.rounds)
    rows: list[dict[str, Any]] = []

    def emit(row: dict[str, Any]) -> None:
        rows.append(row)
        if on_metrics is not None:
            on_metrics(row)

    def snapshot(round_: int) -> dict[str, Any]:
        return {"iteration": round_, "policy": network.state_dict(), "optimizer": optimizer.state_dict(),
                "dataset": {"observations": observations, "actions": actions}, "env_steps": env_steps}

    done, warned = start - 1, ""
    bar = tqdm(range(start, config.rounds), desc="distill", disable=not progress, initial=start,
               total=config.rounds)
    try:
        for round_ in bar:
            began = time.perf_counter()
            generator = torch.Generator().manual_seed(config.seed * 1_000_003 + round_)
            share = 1.0 if round_ == 0 else config.expert_share**round_
            mixture = _Mixture(expert, student, share, np.random.default_rng([config.seed, round_]))
            episodes = evaluate(mixture, task, _round_variations(task, config, generator),
                                max_steps=config.max_steps, seed=config.seed * 1_000_003 + round_,
                                video_index=None, progress=False)
            new_observations = torch.as_tensor(np.concatenate(mixture.observations))
            new_actions = torch.as_tensor(np.concatenate(mixture.actions))
            observations = new_observations if observations is None else torch.cat([observations, new_observations])
            actions = new_actions if actions is None else torch.cat([actions, new_actions])
            normalizer = getattr(network, "normalizer", None)
            if normalizer is not None:
                normalizer.update(new_observations)
            loss = _fit(network, optimizer, observations, actions, config, generator)
            steps = sum(e.length for e in episodes.episodes)
            env_steps += steps
            returns = sum(e.episode_return for e in episodes.episodes)
            sample = student.observation_tensor(np.asarray(mixture.observations[0]))
            health = health_metrics(network, sample)
            row = {"iteration": round_, "train/loss": loss, "train/samples": int(observations.shape[0]),
                   "train/expert_share": share, "train/reward": returns / max(steps, 1),
                   "train/env_steps": env_steps, **health, "time/iteration_s": time.perf_counter() - began}
            row.update({f"round/{k}": v for k, v in summarise(episodes).items()
                        if isinstance(v, (int, float)) and not isinstance(v, bool) and k not in ("episodes", "seconds")})
            unhealthy = unhealthy_reason(health)
            if unhealthy and unhealthy != warned:
                logger.warning("round %d: %s: the student cannot fit the expert from here", round_, unhealthy)
            warned = unhealthy
            done = round_
            emit(row)
            bar.set_postfix(loss=f"{loss:.4g}", samples=row["train/samples"])
            if config.eval_every is not None and (round_ + 1) % config.eval_every == 0:
                emit({"iteration": round_, **quick_evaluation(student, task, config.eval_steps)})
            last = round_ + 1 == config.rounds
            stop = should_stop is not None and should_stop()
            if on_checkpoint is not None and (round_ + 1) % config.checkpoint_every == 0 and not (last or stop):
                on_checkpoint(snapshot(round_))
            if stop:
                logger.warning("stopping after round %d as asked", round_)
                break
    finally:
        bar.close()
    return student, snapshot(done), rows
