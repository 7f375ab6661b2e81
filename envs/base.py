"""The single Gymnasium environment around a scene: :class:`SPNetsEnv`.

Subclasses (:class:`~spnets_gym.envs.plate.PlateEnv`, ...) only name their :class:`SceneTask` and carry
the documentation page. The env is thin: the physics, the loss and the metrics are the scene's, and the
same :meth:`SPNetsEnv.differentiable_step` that the gradient trainers use computes ``step``'s
reward under ``no_grad``.
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any, Mapping

import gymnasium as gym
import numpy as np
import torch
from gymnasium.utils import seeding
from torch import Tensor

from spnets_gym.envs.task import SceneTask, build_scene, check_env_arguments, check_render_size, render_fps
from spnets_gym.physics.kernel_manifest import compile_ahead, part_label
from spnets_gym.scenes.base import Scene, SceneConfig, SceneState

__all__ = ["SPNetsEnv"]


class SPNetsEnv(gym.Env):
    """Base class of the spnets-gym environments (see the subclasses for each task's page).

    Args:
        obs_mode: ``"pixels"`` (default), ``"state"`` or ``"dict"`` (see the subclass page).
        render_mode: ``None`` or ``"rgb_array"``.
        config: the scene's configuration: ``None`` (code defaults), a YAML path, a mapping or a config.
        resolution: particle resolution multiplier (2 = half the spacing, 8× the particles).
        fluid: fluid-parameter overrides, e.g. ``{"viscosity": 30.0}``.
        camera_size: observation image ``(width, height)`` [px] (default 160 × 120).
        render_size: ``render()`` frame ``(width, height)`` [px].
        unstable_penalty: reward of the step on which the simulation became non-finite, negated.
        device: torch device of the simulation.
        dtype: torch dtype of the simulation (float32; float64 for gradient checks).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 60}
    #: The scene task this env runs (set by subclasses).
    task_class: type[SceneTask] = SceneTask

    def __init__(self, *, obs_mode: str = "pixels", render_mode: str | None = None,
                 config: str | Path | Mapping[str, Any] | SceneConfig | None = None, resolution: float | None = None,
                 fluid: Mapping[str, float] | None = None, camera_size: tuple[int, int] | None = None,
                 render_size: tuple[int, int] = (480, 360), unstable_penalty: float = 10.0,
                 device: torch.device | str | None = None, dtype: torch.dtype = torch.float32) -> None:
        check_env_arguments(render_mode, self.metadata["render_modes"], unstable_penalty)
        scene = build_scene(self.task_class.scene_name, config=config, resolution=resolution, fluid=fluid,
                            camera_size=camera_size, device=device, dtype=dtype)
        if scene.device.type == "cpu":  # a fresh machine: the step's kernels compiled in parallel processes now
            compile_ahead((part_label(f"{self.task_class.scene_name} env", scene.dtype),))
        self.task = self.task_class(scene, obs_mode=obs_mode)
        self.observation_space = self.task.observation_space
        self.action_space = self.task.action_space
        self.metadata = {**type(self).metadata, "render_fps": render_fps(scene.timestep)}
        self.render_mode = render_mode
        self.render_size = check_render_size(render_size)
        self.unstable_penalty = float(unstable_penalty)
        self.state: SceneState | None = None
        self._action = torch.zeros(1, scene.control_dim, dtype=scene.dtype, device=scene.device)
        self._unstable = False
        self._last_observation: Any = None

    # ---------------------------------------------------------------- differentiable access
    @property
    def scene(self) -> Scene:
        """The differentiable scene (physics, loss, metrics, camera)."""
        return self.task.scene

    def action_to_control(self, action: Tensor) -> Tensor:
        """Physical controls ``(B, C)`` from actions ``(B, C)`` in ``[-1, 1]`` (clipped; differentiable)."""
        return self.task.action_to_control(action)

    def differentiable_step(self, state: SceneState, action: Tensor, *,
                            checkpoint: bool = False) -> tuple[SceneState, Tensor]:
        """One step with autograd: ``(next_state, reward (B,))`` from a state and actions ``(B, C)`` in ``[-1, 1]``.

        The same physics and reward as :meth:`step` (which runs this under ``no_grad``); gradients flow to
        the actions, the state and the fluid parameters (``env.unwrapped.scene.spnet.params``). It does
        not touch the env's own state.
        """
        return self.task.differentiable_step(state, action, checkpoint=checkpoint)

    def set_state(self, state: SceneState) -> None:
        """Continue the episode from ``state`` (``B = 1``), e.g. after planning on a copy.

        Raises:
            ValueError: not a ``B = 1`` state this scene can step (:meth:`Scene.check_state`: particle count,
                controlled width, object poses, dtype, variation keys and values), or not finite. The env is
                unchanged and stays usable.
        """
        if not isinstance(state, SceneState) or state.batch_size != 1:
            raise ValueError("set_state needs a SceneState with batch size 1")
        self.scene.check_state(state)
        if not bool(self.task.finite(state).all()):
            raise ValueError("set_state: the state is not finite")
        self.state = state.detach()
        self._unstable = False
        self._last_observation = None

    # ---------------------------------------------------------------- Gymnasium API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        # Draw from a candidate RNG and commit it only once the options are accepted: a reset that raises
        # changes nothing, not even the random stream of later episodes.
        rng = seeding.np_random(seed)[0] if seed is not None else copy.deepcopy(self.np_random)
        state = self.task.initial_state(rng, options)
        super().reset(seed=seed)
        self._np_random = rng
        self.state = state
        self._unstable = False
        self._action = torch.zeros_like(self._action)
        observation, info = self._observe(state, torch.zeros(1, dtype=torch.bool))
        return observation, info

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        if self.state is None:
            raise gym.error.ResetNeeded("call reset() before step()")
        if self._unstable:
            raise RuntimeError(f"{self.task.scene_name}: the simulation became non-finite; call reset() first")
        clipped = self.task.check_actions(action, 1, single=True)
        actions = torch.as_tensor(clipped, dtype=self.scene.dtype, device=self.scene.device)
        with torch.no_grad():
            next_state, reward = self.task.differentiable_step(self.state, actions)
        if not bool(self.task.finite(next_state, reward).all()):
            # Keep the last finite state so that the observation stays inside the space.
            self._unstable = True
            _, info = self._observe(self.state, torch.ones(1, dtype=torch.bool))
            return copy.deepcopy(self._last_observation), -self.unstable_penalty, True, False, info
        self.state = next_state
        self._action = actions
        observation, info = self._observe(next_state, torch.zeros(1, dtype=torch.bool))
        terminated = bool(self.scene.terminated(next_state)[0])
        # The config's episode_steps ends episodes (no TimeLimit is registered; a max_episode_steps passed
        # to gym.make adds one, which can only end them earlier).
        truncated = int(next_state.steps()[0]) >= self.scene.config.episode_steps
        return observation, float(reward[0]), terminated, truncated, info

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            gym.logger.warn("render() was called with render_mode=None; pass render_mode='rgb_array' to make")
            return None
        if self.state is None:
            raise gym.error.ResetNeeded("call reset() before render()")
        width, height = self.render_size
        return self.scene.render(self.state, 0, width=width, height=height)

    # ---------------------------------------------------------------- helpers
    def _observe(self, state: SceneState, unstable: Tensor) -> tuple[Any, dict[str, Any]]:
        with torch.no_grad():
            metrics = self.task.metrics(state)
            if self._last_observation is None or not bool(unstable[0]):
                batched = self.task.observations(state, metrics, self._action)
                if isinstance(batched, dict):
                    self._last_observation = {key: value[0] for key, value in batched.items()}
                else:
                    self._last_observation = batched[0]
            info = self.task.infos(state, metrics, unstable.numpy())[0]
        return self._last_observation, info
