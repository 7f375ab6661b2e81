"""A native vector environment: ``B`` copies of a scene stepped in one batched SPNet call.

``gym.make_vec("SPNets/Pouring-v0", num_envs=8, vectorization_mode="vector_entry_point")`` builds one.
Each copy has its own RNG (seeded ``seed + i``), variation, step counter and time limit; the physics of
all copies runs in one call. Copies are independent: copy ``i`` equals a single env reset with
``seed + i`` and stepped with the same actions (tested to float64 round-off).

:meth:`SPNetsVectorEnv.state_dict` / :meth:`~SPNetsVectorEnv.load_state_dict` save and restore everything
that decides the env's future (the batched scene state, each copy's RNG, the last actions, the episode
flags): a restored env steps and resets exactly as the saved one would have (a trainer's exact resume).
"""

from __future__ import annotations

import copy
from dataclasses import replace
from pathlib import Path
from typing import Any, Mapping, Sequence

import gymnasium as gym
import numpy as np
import torch
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from spnets_gym.envs.task import SceneTask, build_scene, check_env_arguments, check_render_size, render_fps, rows_of
from spnets_gym.physics.kernel_manifest import compile_ahead, part_label
from spnets_gym.scenes.base import Scene, SceneConfig, SceneState

__all__ = ["SPNetsVectorEnv"]


def _stack_infos(infos: list[dict[str, Any]]) -> dict[str, Any]:
    """Gymnasium's vector info layout: ``{key: (B,) array, "_key": (B,) bool mask}``."""
    result: dict[str, Any] = {}
    for key in infos[0]:
        result[key] = np.array([info[key] for info in infos])
        result[f"_{key}"] = np.ones(len(infos), dtype=bool)
    return result


class SPNetsVectorEnv(VectorEnv):
    """``num_envs`` copies of one task in one batched simulation (Gymnasium ``VectorEnv``).

    Observations, rewards, termination and infos are those of the single env (see its page), batched:
    observations ``(B, ...)``, rewards ``(B,)`` float64, infos ``{key: (B,) array, "_key": mask}``.

    Autoreset (``metadata["autoreset_mode"]``): ``NEXT_STEP`` (default, Gymnasium's): the step after a
    copy's episode ended resets that copy and returns its first observation with reward 0.
    ``DISABLED``: no automatic resets; reset copies with ``reset(options={"reset_mask": mask})`` (the
    Stable-Baselines3 adapter does). A copy whose simulation (or reward) becomes non-finite keeps its last
    finite state, reports ``sim_unstable`` and is terminated with reward ``-unstable_penalty``. As in the
    single env, it is not stepped again: in ``DISABLED`` mode, ``step`` raises ``RuntimeError`` (before
    anything changes) until that copy is reset; in ``NEXT_STEP`` mode the next step resets it.

    Args:
        num_envs: number of copies ``B``.
        max_episode_steps: time limit per copy (truncation): the config's ``episode_steps``, or this if smaller
            (as a ``TimeLimit`` on the single env: it can only end episodes earlier).
        autoreset_mode: :class:`gymnasium.vector.AutoresetMode` ``NEXT_STEP`` or ``DISABLED`` (or their values).
        obs_mode, render_mode, config, resolution, fluid, camera_size, render_size, unstable_penalty,
        device, dtype: as for the single env.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 60, "autoreset_mode": AutoresetMode.NEXT_STEP}
    #: The scene task (set by subclasses).
    task_class: type[SceneTask] = SceneTask

    def __init__(self, num_envs: int = 1, *, max_episode_steps: int | None = None,
                 autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP, obs_mode: str = "pixels",
                 render_mode: str | None = None, config: str | Path | Mapping[str, Any] | SceneConfig | None = None,
                 resolution: float | None = None, fluid: Mapping[str, float] | None = None,
                 camera_size: tuple[int, int] | None = None, render_size: tuple[int, int] = (480, 360),
                 unstable_penalty: float = 10.0, device: torch.device | str | None = None,
                 dtype: torch.dtype = torch.float32) -> None:
        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs must be an integer >= 1, got {num_envs!r}")
        mode = AutoresetMode(autoreset_mode)
        if mode not in (AutoresetMode.NEXT_STEP, AutoresetMode.DISABLED):
            raise ValueError(f"autoreset_mode must be NEXT_STEP or DISABLED, got {mode}")
        check_env_arguments(render_mode, self.metadata["render_modes"], unstable_penalty)
        scene = build_scene(self.task_class.scene_name, config=config, resolution=resolution, fluid=fluid,
                            camera_size=camera_size, device=device, dtype=dtype)
        if scene.device.type == "cpu":  # a fresh machine: the batch step's kernels compiled in parallel processes now
            kind = "vector" if num_envs > 1 else "env"  # one copy steps as the single env does
            compile_ahead((part_label(f"{self.task_class.scene_name} {kind}", scene.dtype),))
        self.task = self.task_class(scene, obs_mode=obs_mode)
        self.num_envs = num_envs
        self.single_observation_space = self.task.observation_space
        self.single_action_space = self.task.action_space
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self.metadata = {**type(self).metadata, "render_fps": render_fps(scene.timestep), "autoreset_mode": mode}
        self.render_mode = render_mode
        self.render_size = check_render_size(render_size)
        self.unstable_penalty = float(unstable_penalty)
        if max_episode_steps is not None and (not isinstance(max_episode_steps, int) or max_episode_steps < 1):
            raise ValueError(f"max_episode_steps must be None or an integer >= 1, got {max_episode_steps!r}")
        # The config's episode_steps ends episodes, as in the single env; a smaller max_episode_steps earlier.
        steps = scene.config.episode_steps
        self.max_episode_steps = steps if max_episode_steps is None else min(max_episode_steps, steps)
        self._rngs = [seeding.np_random()[0] for _ in range(num_envs)]
        self.state: SceneState | None = None
        self._actions = torch.zeros(num_envs, scene.control_dim, dtype=scene.dtype, device=scene.device)
        self._ended = np.zeros(num_envs, dtype=bool)
        self._unstable = np.zeros(num_envs, dtype=bool)

    @property
    def scene(self) -> Scene:
        """The differentiable scene (one batched world of ``num_envs`` copies)."""
        return self.task.scene

    @property
    def np_random(self) -> list[np.random.Generator]:  # type: ignore[override]
        """One RNG per copy."""
        return self._rngs

    def differentiable_step(self, state: SceneState, action: torch.Tensor, *,
                            checkpoint: bool = False) -> tuple[SceneState, torch.Tensor]:
        """``(next_state, reward (B,))`` with autograd, as :meth:`SPNetsEnv.differentiable_step`."""
        return self.task.differentiable_step(state, action, checkpoint=checkpoint)

    # ---------------------------------------------------------------- Gymnasium API
    def reset(self, *, seed: int | Sequence[int | None] | None = None,
              options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        """Reset every copy, or those in ``options["reset_mask"]`` (``(B,)`` bool).

        ``seed``: an int (copy ``i`` gets ``seed + i``) or one seed per copy. Other ``options`` keys select
        the variation (a scalar for every copy or ``B`` values), as for the single env.
        """
        options = dict(options or {})
        mask = np.asarray(options.pop("reset_mask", np.ones(self.num_envs, dtype=bool)))
        if mask.shape != (self.num_envs,) or mask.dtype != bool:
            raise ValueError(f"reset_mask must be a ({self.num_envs},) bool array, got {mask!r}")
        if self.state is None and not mask.all():
            raise gym.error.ResetNeeded("the first reset must reset every copy")
        if seed is None or isinstance(seed, (int, np.integer)):
            seeds = [None if seed is None else int(seed) + i for i in range(self.num_envs)]
        else:
            seeds = list(seed)
            if len(seeds) != self.num_envs:
                raise ValueError(f"seed must be an int or {self.num_envs} seeds, got {len(seeds)}")
        self.task.variation_from_options(options)  # rejects unknown keys before anything changes
        rows = rows_of(options or None, self.num_envs, self.task.variation_keys)
        fresh, rngs = {}, list(self._rngs)
        for i in np.flatnonzero(mask):  # candidate RNGs, committed only when every copy's variation is accepted
            rngs[i] = seeding.np_random(seeds[i])[0] if seeds[i] is not None else copy.deepcopy(rngs[i])
            fresh[int(i)] = self.task.initial_state(rngs[i], rows[i])
        self._rngs = rngs
        self.state = self._replace_rows(self.state, fresh)
        self._actions[torch.as_tensor(mask)] = 0.0
        self._ended[mask] = False
        self._unstable[mask] = False
        return self._observe(self.state)

    def step(self, actions: Any) -> tuple[Any, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        if self.state is None:
            raise gym.error.ResetNeeded("call reset() before step()")
        clipped = self.task.check_actions(actions, self.num_envs, single=False)
        if self.metadata["autoreset_mode"] == AutoresetMode.DISABLED and self._unstable.any():
            raise RuntimeError(f"{self.task.scene_name}: copies {np.flatnonzero(self._unstable).tolist()} became "
                               "non-finite; reset them first with reset(options={'reset_mask': mask})")
        actions_t = torch.as_tensor(clipped, dtype=self.scene.dtype, device=self.scene.device)
        with torch.no_grad():
            next_state, rewards_t = self.task.differentiable_step(self.state, actions_t)
            finite = self.task.finite(next_state, rewards_t).cpu().numpy()
            terminated = self.scene.terminated(next_state).cpu().numpy()
        rewards = rewards_t.detach().cpu().double().numpy()
        unstable = ~finite
        keep = {int(i): self.state.index([int(i)]) for i in np.flatnonzero(unstable)}
        resetting = self._ended.copy() if self.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP else None
        if resetting is not None:
            for i in np.flatnonzero(resetting):
                keep[int(i)] = self.task.initial_state(self._rngs[i], None)
        self.state = self._replace_rows(next_state, keep)
        self._actions = torch.where(torch.as_tensor(unstable, device=actions_t.device)[:, None], self._actions,
                                    actions_t)
        steps = self.state.steps().cpu().numpy()
        truncated = steps >= self.max_episode_steps
        terminated = terminated | unstable
        rewards = np.where(unstable, -self.unstable_penalty, rewards)
        self._unstable = unstable
        if resetting is not None and resetting.any():
            self._actions[torch.as_tensor(resetting)] = 0.0
            rewards[resetting] = 0.0
            terminated[resetting] = False
            truncated[resetting] = False
            self._unstable[resetting] = False
            self._ended = (terminated | truncated) & ~resetting
        else:
            self._ended = terminated | truncated
        observations, infos = self._observe(self.state)
        return observations, rewards, terminated, truncated, infos

    def render(self) -> tuple[np.ndarray, ...] | None:
        """One RGB frame ``(height, width, 3)`` uint8 per copy (``render_mode="rgb_array"``)."""
        if self.render_mode is None:
            gym.logger.warn("render() was called with render_mode=None; pass render_mode='rgb_array'")
            return None
        if self.state is None:
            raise gym.error.ResetNeeded("call reset() before render()")
        width, height = self.render_size
        return tuple(self.scene.render(self.state, i, width=width, height=height) for i in range(self.num_envs))

    # ---------------------------------------------------------------- checkpoints
    def state_dict(self) -> dict[str, Any]:
        """Everything that decides this env's future steps and resets, for :meth:`load_state_dict`.

        Keys: ``"num_envs"``; ``"scene"`` (the scene's name); ``"state"``, the batched scene state as a mapping of
        its fields (``positions (B, N, 3)`` [m], ``velocities (B, N, 3)`` [m/s], ``controlled (B, C)``,
        ``translation (B, M, 3)`` [m], ``rotation (B, M, 4)``, ``step (B,)`` long, ``variation {key: (B,)}``);
        ``"rngs"``, each copy's NumPy bit-generator state (what its next resets draw); ``"actions" (B, C)``,
        the last actions in ``[-1, 1]`` (part of the state observation); ``"ended"`` and ``"unstable"``, ``(B,)``
        bool tensors (next-step autoreset, copies that must be reset). Tensors are copies; the mapping holds only
        tensors, numbers, strings, lists and dicts (``torch.load(..., weights_only=True)`` reads it back).

        Raises:
            gymnasium.error.ResetNeeded: the env has not been reset yet.
        """
        if self.state is None:
            raise gym.error.ResetNeeded("state_dict() needs a reset env: call reset() first")
        return {"num_envs": self.num_envs, "scene": self.scene.name, "state": self.state.to_dict(),
                "rngs": [copy.deepcopy(rng.bit_generator.state) for rng in self._rngs],
                "actions": self._actions.detach().clone(), "ended": torch.from_numpy(self._ended.copy()),
                "unstable": torch.from_numpy(self._unstable.copy())}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Continue from a :meth:`state_dict` of an env of this scene, copy count and config.

        Tensors are moved to this env's device. The env is unchanged if anything does not fit.

        Raises:
            ValueError: another scene or copy count, a scene state this scene cannot step
                (:meth:`Scene.check_state`: particle count, object poses, dtype, variation), an unknown bit
                generator, or actions / flags of the wrong shape.
        """
        if state.get("scene") != self.scene.name or state.get("num_envs") != self.num_envs:
            raise ValueError(f"load_state_dict: the state is of {state.get('num_envs')!r} copies of scene "
                             f"{state.get('scene')!r}; this env has {self.num_envs} copies of {self.scene.name!r}")
        device = self.scene.device
        scene_state = SceneState.from_dict(state["state"], device)
        self.scene.check_state(scene_state)
        if scene_state.batch_size != self.num_envs:
            raise ValueError(f"load_state_dict: the scene state has {scene_state.batch_size} copies, expected "
                             f"{self.num_envs}")
        rngs = [_generator(rng) for rng in state["rngs"]]
        actions = state["actions"].to(device=device, dtype=self.scene.dtype)
        ended, unstable = (state[key].cpu().numpy().astype(bool) for key in ("ended", "unstable"))
        if (len(rngs) != self.num_envs or tuple(actions.shape) != tuple(self._actions.shape)
                or ended.shape != (self.num_envs,) or unstable.shape != (self.num_envs,)):
            raise ValueError(f"load_state_dict: expected {self.num_envs} RNGs, actions {tuple(self._actions.shape)} "
                             f"and ({self.num_envs},) flags; got {len(rngs)}, {tuple(actions.shape)}, "
                             f"{ended.shape} and {unstable.shape}")
        self.state, self._rngs, self._actions = scene_state, rngs, actions.clone()
        self._ended, self._unstable = ended.copy(), unstable.copy()

    # ---------------------------------------------------------------- helpers
    def _replace_rows(self, state: SceneState | None, rows: dict[int, SceneState]) -> SceneState:
        """``state`` with the copies in ``rows`` replaced (a per-copy ``step`` tensor in the result)."""
        if state is None:
            state = SceneState.concatenate([rows[i] for i in range(self.num_envs)])
        else:
            state = state.with_rows(rows)
        return state if isinstance(state.step, torch.Tensor) else _with_step_tensor(state)

    def _observe(self, state: SceneState) -> tuple[Any, dict[str, Any]]:
        with torch.no_grad():
            metrics = self.task.metrics(state)
            observations = self.task.observations(state, metrics, self._actions)
            infos = self.task.infos(state, metrics, self._unstable)
        return observations, _stack_infos(infos)


def _with_step_tensor(state: SceneState) -> SceneState:
    return replace(state, step=state.steps())


def _generator(state: Mapping[str, Any]) -> np.random.Generator:
    """A NumPy generator in the bit-generator ``state`` saved by :meth:`SPNetsVectorEnv.state_dict`."""
    name = state.get("bit_generator") if isinstance(state, Mapping) else None
    kind = getattr(np.random, name, None) if isinstance(name, str) else None
    if not (isinstance(kind, type) and issubclass(kind, np.random.BitGenerator)):
        raise ValueError(f"load_state_dict: not a NumPy bit-generator state: {state!r}")
    bit_generator = kind()
    bit_generator.state = state
    return np.random.Generator(bit_generator)
