"""``SPNets/Catching-v0``: slide a cup under the stream of a moving, dumping cup (paper appendix D.2)."""

from __future__ import annotations

from typing import Mapping

import torch
from torch import Tensor

from spnets_gym.envs._docs import COMMON_SECTIONS
from spnets_gym.envs.base import SPNetsEnv
from spnets_gym.envs.task import SceneTask, StateFeature
from spnets_gym.envs.vector import SPNetsVectorEnv
from spnets_gym.scenes.base import SceneState

__all__ = ["CatchingTask", "CatchingEnv", "CatchingVectorEnv"]


class CatchingTask(SceneTask):
    """The catching task's state-vector blocks: the source's schedule and where the liquid is."""

    scene_name = "catching"
    moving_objects = (0, 1)

    def task_features(self) -> list[StateFeature]:
        return [StateFeature("source_schedule", 2, -1.0, 1.0, "initial_direction and rotation_sense (±1)"),
                StateFeature("switch_time", 1, 0.0, 1.0, "the source's switch time / episode length"),
                StateFeature("liquid_fractions", 4, 0.0, 1.0,
                             "fraction of the liquid caught, in the source cup, on the ground, in the air")]

    def task_values(self, state: SceneState, metrics: Mapping[str, Tensor]) -> list[Tensor]:
        dtype = state.positions.dtype
        variation = state.variation
        schedule = torch.stack([variation["initial_direction"], variation["rotation_sense"]], dim=-1).to(dtype)
        duration = self.scene.config.episode_steps * self.scene.timestep
        switch = variation["switch_time"].to(dtype)[:, None] / duration
        fractions = torch.stack([metrics["fraction_caught"], metrics["fraction_in_source"],
                                 metrics["fraction_on_ground"], metrics["fraction_in_air"]], dim=-1)
        return [schedule, switch, fractions.to(dtype)]


class CatchingEnv(SPNetsEnv):
    """Slide a cup along the ground to catch the liquid poured by a moving cup above it.

    ## Description

    The paper's catching scene (:class:`~spnets_gym.scenes.catching.CatchingScene`): a source cup with
    259 g of water hangs at 0.5 m, moves along x at 0.1 m/s (reversing at ``switch_time``) and tips
    over, pouring a stream from t ≈ 1.5 s to ≈ 5.5 s. The agent moves a wide cup on the ground along x.
    The camera follows the agent's cup.

    ## Action Space

    ``Box(-1, 1, (1,), float32)``: the target cup's velocity along x, scaled to ±0.5 m/s
    (``target_cup_velocity_x``).

    ## Task blocks of the state vector

    ``source_schedule`` (2: initial direction and rotation sense, ±1), ``switch_time`` (1: / episode
    length, ``[0, 1]``) and ``liquid_fractions`` (4: caught, in the source, on the ground, in the air).
    Moving objects: the source cup and the target cup.

    ## Rewards

    Minus the paper's per-step loss: the height-weighted x distance of the released particles to the
    target cup's axis, ``r = −Σ_i a_i w_i d_i / max(Σ_i a_i, 1)`` [m], with ``a_i`` = released from the
    source, ``d_i`` a smooth ``|x_i − x_cup|`` and ``w_i = 1 / (1 + max(y_i − y_rim, 0)/0.1 m)``.
    ``info["fraction_caught"]`` is the task metric.

    ## Starting State

    Both cups upright, the liquid at rest in the source (jittered from the RNG), the target cup at
    its start. ``reset(options=...)`` may fix ``initial_direction`` (±1), ``switch_time`` [s] and
    ``rotation_sense`` (±1); missing keys are drawn (switch times from the paper's 3.3/4.4/5.6/6.7 s).

    ## Episode End

    Terminated when the source is empty and every particle is on the ground or caught and settled
    (< 0.3 m/s); truncated by the time limit (480 steps = 8 s).
    """

    task_class = CatchingTask


CatchingEnv.__doc__ = (CatchingEnv.__doc__ or "") + COMMON_SECTIONS


class CatchingVectorEnv(SPNetsVectorEnv):
    """``num_envs`` catching envs in one batched simulation (see :class:`CatchingEnv` and :class:`SPNetsVectorEnv`)."""

    task_class = CatchingTask
