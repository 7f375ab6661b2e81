"""``SPNets/Plate-v0``: tilt a plate so that its liquid lands in the target bowl (paper appendix D.2)."""

from __future__ import annotations

from typing import Mapping

import torch
from torch import Tensor

from spnets_gym.envs._docs import COMMON_SECTIONS
from spnets_gym.envs.base import SPNetsEnv
from spnets_gym.envs.task import SceneTask, StateFeature
from spnets_gym.envs.vector import SPNetsVectorEnv
from spnets_gym.scenes.base import SceneState
from spnets_gym.scenes.plate import NUM_BOWLS

__all__ = ["PlateTask", "PlateEnv", "PlateVectorEnv"]


class PlateTask(SceneTask):
    """The plate task's state-vector blocks: the target bowl (one-hot) and where the liquid is."""

    scene_name = "plate"
    moving_objects = (0,)

    def task_features(self) -> list[StateFeature]:
        return [StateFeature("target_bowl", NUM_BOWLS, 0.0, 1.0, "one-hot target bowl (bowl k at angle 2πk/8)"),
                StateFeature("liquid_fractions", 3, 0.0, 1.0,
                             "fraction of the liquid in the target bowl, on the plate, on the ground")]

    def task_values(self, state: SceneState, metrics: Mapping[str, Tensor]) -> list[Tensor]:
        target = torch.nn.functional.one_hot(state.variation["target_bowl"], NUM_BOWLS).to(state.positions.dtype)
        fractions = torch.stack([metrics["fraction_in_target"], metrics["fraction_on_plate"],
                                 metrics["fraction_on_ground"]], dim=-1)
        return [target, fractions.to(state.positions.dtype)]


class PlateEnv(SPNetsEnv):
    """Tilt a plate so that the liquid on it lands in the target bowl, one of 8 around it.

    ## Description

    The paper's plate scene (:class:`~spnets_gym.scenes.plate.PlateScene`): 100 g of a cohesive,
    viscous liquid (100 particles at 1 cm) rests on a rimmed plate 0.25 m above the ground; 8 bowls
    stand on a circle of radius 0.22 m around it (bowl k at angle 2πk/8 from +x towards +z). The agent
    tilts the plate about two horizontal axes.

    ## Action Space

    ``Box(-1, 1, (2,), float32)``: the rates of the plate's two tilt angles ``(θx, θz)``, scaled to
    ±2 rad/s (``plate_rate_x``, ``plate_rate_z``). The plate's orientation is the rotation vector
    ``(θx, 0, θz)``.

    ## Task blocks of the state vector

    ``target_bowl`` (8, one-hot) and ``liquid_fractions`` (3: in the target bowl, on the plate, on
    the ground), all in ``[0, 1]``. Moving objects: the plate (position and orientation).

    ## Rewards

    Minus the paper's per-step loss: ``r = −(1/N) Σ_i |p_i − g|`` [m], with ``g`` the centre of the
    target bowl's opening (rim plane, 0.08 m high). ``info["fraction_in_target"]`` is the task metric.

    ## Starting State

    The liquid block at rest on the level plate (jittered from the RNG). ``reset(options={"target_bowl":
    k})`` picks the target bowl (0–7); otherwise it is drawn uniformly.

    ## Episode End

    Terminated when every particle is in a bowl or on the ground, or every particle is slow (< 0.05
    m/s) and below the plate's lowest reach; truncated by the time limit (150 steps = 2.5 s).
    """

    task_class = PlateTask


PlateEnv.__doc__ = (PlateEnv.__doc__ or "") + COMMON_SECTIONS


class PlateVectorEnv(SPNetsVectorEnv):
    """``num_envs`` plate envs in one batched simulation (see :class:`PlateEnv` and :class:`SPNetsVectorEnv`)."""

    task_class = PlateTask
