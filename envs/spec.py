"""What a trainer or an evaluation config says about its environment: a scene preset plus overrides.

An :class:`EnvSpec` names the scene, optionally a YAML preset (``configs/scenes/<scene>.yaml``), and the
few config values the run changes (``overrides``, merged over the preset by the one merge rule of
:mod:`spnets_gym.config`); it never copies scene fields. :meth:`EnvSpec.task` builds the batched
:class:`~spnets_gym.envs.task.SceneTask` that the envs, the evaluation and the gradient trainers share,
:meth:`EnvSpec.make_env` the Gymnasium env and :meth:`EnvSpec.make_vector_env` the batched vector env.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

import torch

from spnets_gym.envs.task import OBS_MODES, SceneTask, build_scene
from spnets_gym.registry import import_object, scene_entry
from spnets_gym.scenes import resolve_scene_config
from spnets_gym.scenes.base import SceneConfig

__all__ = ["EnvSpec"]


@dataclass(frozen=True)
class EnvSpec:
    """The environment of a run.

    Attributes:
        scene: a scene with an env (:func:`spnets_gym.registry.env_scenes`: plate, pouring, catching).
        preset: a YAML preset of the scene's config (``None``: the code defaults); a relative path is
            taken from the working directory.
        overrides: config values merged over the preset (``{"physics": {"iterations": 4}}``).
        obs_mode: ``"pixels"``, ``"state"`` or ``"dict"`` (see the env pages).
        dtype: ``"float32"`` or ``"float64"``.
    """

    scene: str = "catching"
    preset: str | None = None
    overrides: Any = field(default_factory=dict)
    obs_mode: Literal["pixels", "state", "dict"] = "pixels"
    dtype: Literal["float32", "float64"] = "float32"

    def __post_init__(self) -> None:
        scene_entry(self.scene, env=True)  # an unknown scene, or one without an env, names the scenes with one
        if not isinstance(self.overrides, dict):
            raise ValueError(f"EnvSpec.overrides must be a mapping of config keys, got {self.overrides!r}")
        if self.obs_mode not in OBS_MODES:  # from_dict checks the Literal; direct construction does not
            raise ValueError(f"EnvSpec.obs_mode must be one of {OBS_MODES}, got {self.obs_mode!r}")

    @property
    def env_id(self) -> str:
        """The registered Gymnasium id."""
        return scene_entry(self.scene).env_id

    def scene_config(self) -> SceneConfig:
        """The resolved scene config: the preset (or the defaults) with the overrides merged in.

        Resolved once per spec (the preset is read on the first call; a spec is immutable).

        Raises:
            ConfigError: a missing preset file, an unknown key or a bad value (named).
        """
        resolved = self.__dict__.get("_resolved_scene_config")
        if resolved is None:
            resolved = resolve_scene_config(self.scene, self.preset, self.overrides, where="env.")
            object.__setattr__(self, "_resolved_scene_config", resolved)  # frozen: a cache, not a field
        return resolved

    def task(self, *, device: torch.device | str | None = None) -> SceneTask:
        """The batched scene task (scene, spaces, observations, rewards) of this spec."""
        task_class = import_object(scene_entry(self.scene).task)
        scene = build_scene(self.scene, config=self.scene_config(), device=device, dtype=self.dtype)
        return task_class(scene, obs_mode=self.obs_mode)

    def make_env(self, **kwargs: Any):
        """``gym.make(env_id, config=..., obs_mode=..., dtype=...)``; keyword arguments go to the env."""
        import gymnasium as gym

        import spnets_gym  # noqa: F401  (registers the ids)

        return gym.make(self.env_id, config=self.scene_config(), obs_mode=self.obs_mode,
                        dtype=getattr(torch, self.dtype), **kwargs)

    def make_vector_env(self, num_envs: int, **kwargs: Any):
        """The batched vector env (:class:`~spnets_gym.envs.vector.SPNetsVectorEnv`) of ``num_envs`` copies."""
        import gymnasium as gym

        import spnets_gym  # noqa: F401

        return gym.make_vec(self.env_id, num_envs=num_envs, vectorization_mode="vector_entry_point",
                            config=self.scene_config(), obs_mode=self.obs_mode, dtype=getattr(torch, self.dtype),
                            **kwargs)
