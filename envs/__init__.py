"""Gymnasium environments of spnets-gym (installed as ``spnets_gym.envs``).

``import spnets_gym`` registers ``SPNets/Plate-v0``, ``SPNets/Pouring-v0`` and ``SPNets/Catching-v0``;
``gym.make`` builds the single envs below and ``gym.make_vec(..., vectorization_mode="vector_entry_point")``
the batched ones. :mod:`spnets_gym.envs.sb3` adapts a batched env to Stable-Baselines3's ``VecEnv``.
"""

from spnets_gym.envs.base import SPNetsEnv
from spnets_gym.envs.catching import CatchingEnv, CatchingTask, CatchingVectorEnv
from spnets_gym.envs.plate import PlateEnv, PlateTask, PlateVectorEnv
from spnets_gym.envs.pouring import PouringEnv, PouringTask, PouringVectorEnv
from spnets_gym.envs.task import OBS_MODES, SceneTask, StateFeature, build_scene
from spnets_gym.envs.vector import SPNetsVectorEnv

__all__ = [
    "OBS_MODES", "SceneTask", "StateFeature", "build_scene", "SPNetsEnv", "SPNetsVectorEnv",
    "PlateEnv", "PlateTask", "PlateVectorEnv", "PouringEnv", "PouringTask", "PouringVectorEnv",
    "CatchingEnv", "CatchingTask", "CatchingVectorEnv",
]
