"""``SPNets/Pouring-v0``: turn a cup to pour a target mass of liquid into a bowl (paper appendix D.2)."""

from __future__ import annotations

from typing import Mapping

import torch
from torch import Tensor

from spnets_gym.envs._docs import COMMON_SECTIONS
from spnets_gym.envs.base import SPNetsEnv
from spnets_gym.envs.task import SceneTask, StateFeature
from spnets_gym.envs.vector import SPNetsVectorEnv
from spnets_gym.scenes.base import SceneState

__all__ = ["PouringTask", "PouringEnv", "PouringVectorEnv"]


class PouringTask(SceneTask):
    """The pouring task's state-vector blocks: the target and where the liquid is, as fractions of the total."""

    scene_name = "pouring"
    moving_objects = (0,)

    def task_features(self) -> list[StateFeature]:
        return [StateFeature("target_fraction", 1, 0.0, 1.0, "target grams / total grams of liquid"),
                StateFeature("liquid_fractions", 3, 0.0, 1.0,
                             "fraction of the liquid poured, in the cup, outside both (spilled or in flight)")]

    def task_values(self, state: SceneState, metrics: Mapping[str, Tensor]) -> list[Tensor]:
        total = state.positions.shape[1] * self.grams_per_particle
        target = state.variation["target_grams"].to(state.positions.dtype)[:, None] / total
        # The third block is all the liquid outside cup and bowl, as before the scene split it into spilled and
        # in flight (so the observation keeps its meaning).
        outside = metrics["grams_spilled"] + metrics["grams_in_flight"]
        fractions = torch.stack([metrics["grams_poured"], metrics["grams_in_cup"], outside], dim=-1)
        return [target, fractions.to(state.positions.dtype) / total]


class PouringEnv(SPNetsEnv):
    """Turn a cup full of liquid to pour a target mass into a bowl below it.

    ## Description

    The paper's pouring scene (:class:`~spnets_gym.scenes.pouring.PouringScene`): a cup holding 343 g
    of water (343 particles at 1 cm) is held in the air and turns about its outer lip on the −x side;
    a bowl stands on the ground under the pour.

    ## Action Space

    ``Box(-1, 1, (1,), float32)``: the cup's angular velocity about z, scaled to ±1.5 rad/s
    (``cup_angular_velocity``; positive tips the cup towards the bowl).

    ## Task blocks of the state vector

    ``target_fraction`` (1: target grams / total) and ``liquid_fractions`` (3: poured into the bowl,
    in the cup, outside both: spilled or still in flight), all in ``[0, 1]``. Moving objects: the cup.

    ## Rewards

    Minus the paper's per-step loss: ``r = −[(1 − w)·mean_i |p_i − p_lip| + w·θ²]`` with ``p_lip`` the
    cup's inner lip nearest the bowl, ``θ`` the cup angle and ``w = sigmoid((m_out − m*)/switch_grams)``
    the (detached) switch from "bring the liquid to the lip" to "turn upright" once the target mass
    ``m*`` has left the cup; with the scene's ``overshoot_weight`` ``λ_o`` > 0 (not the paper's) also
    ``−λ_o · max(0, m_out − m*) / m_total`` (a hard count: no gradient). ``info["grams_poured"]``,
    ``info["grams_spilled"]`` (landed outside the bowl or lost), ``info["grams_in_flight"]`` (left the cup, not
    yet in the bowl nor spilled) and ``info["pour_error_grams"]`` are the task metrics.

    ## Starting State

    The upright cup full of resting liquid (jittered from the RNG). ``reset(options={"target_grams":
    g})`` picks the target in [75, 275] g; otherwise it is drawn uniformly.

    ## Episode End

    Terminated when some liquid has left the cup, all of it has settled (< 0.15 m/s) and the cup is
    upright or empty; truncated by the time limit (360 steps = 6 s).
    """

    task_class = PouringTask


PouringEnv.__doc__ = (PouringEnv.__doc__ or "") + COMMON_SECTIONS


class PouringVectorEnv(SPNetsVectorEnv):
    """``num_envs`` pouring envs in one batched simulation (see :class:`PouringEnv` and :class:`SPNetsVectorEnv`)."""

    task_class = PouringTask
