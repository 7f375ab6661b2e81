"""Stable-Baselines3 adapter: a batched spnets-gym env as an SB3 ``VecEnv`` (one SPNet call per step).

    from stable_baselines3 import PPO
    from spnets_gym.envs.sb3 import make_sb3_vec_env

    venv = make_sb3_vec_env("SPNets/Pouring-v0", num_envs=8, obs_mode="state")
    PPO("MlpPolicy", venv).learn(10_000)

SB3 resets a finished copy at once (its final observation goes to ``info["terminal_observation"]``
and time-limit ends set ``info["TimeLimit.truncated"]``), so the wrapped
:class:`~spnets_gym.envs.vector.SPNetsVectorEnv` runs with ``autoreset_mode=DISABLED`` and the adapter
resets copies through ``reset_mask``. Single envs need no adapter: SB3 wraps ``gym.make(...)`` itself.
Needs the ``sb3`` extra (``pip install spnets-gym[sb3]``).

:func:`vec_env_state_dict` / :func:`load_vec_env_state_dict` save and restore an adapter with the SB3
wrappers around it (``VecMonitor``'s running episode returns and lengths, the batched env's
:meth:`~spnets_gym.envs.vector.SPNetsVectorEnv.state_dict`), so that a trainer resumes mid-episode exactly.
"""

from __future__ import annotations

import copy
from typing import Any, Mapping, Sequence

import gymnasium as gym
import numpy as np
import torch
from gymnasium.vector import AutoresetMode
from stable_baselines3.common.vec_env import VecEnvWrapper, VecMonitor, VecTransposeImage
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices, VecEnvObs, VecEnvStepReturn

from spnets_gym.envs.vector import SPNetsVectorEnv

__all__ = ["SB3VecEnv", "make_sb3_vec_env", "vec_env_state_dict", "load_vec_env_state_dict"]


def _row(observations: Any, index: int) -> Any:
    """A copy of row ``index`` (a view would be overwritten by the reset rows written in place next)."""
    if isinstance(observations, dict):
        return {key: value[index].copy() for key, value in observations.items()}
    return observations[index].copy()


def _tensors(observations: Any) -> Any:
    """Copies of observation arrays (or a dict of them) as tensors, for a ``weights_only`` checkpoint."""
    if isinstance(observations, dict):
        return {key: torch.from_numpy(np.array(value)) for key, value in observations.items()}
    return torch.from_numpy(np.array(observations))


def _arrays(observations: Any) -> Any:
    """:func:`_tensors`'s inverse: fresh C-ordered arrays, the layout the env returns."""
    if isinstance(observations, dict):
        return {key: value.cpu().numpy().copy() for key, value in observations.items()}
    return observations.cpu().numpy().copy()


def _batch_shapes(space: gym.Space, num_envs: int) -> Any:
    """The shape of ``num_envs`` observations of ``space`` (a dict of shapes for a ``Dict`` space)."""
    if isinstance(space, gym.spaces.Dict):
        return {key: (num_envs, *sub.shape) for key, sub in space.spaces.items()}
    return (num_envs, *space.shape)


def _set_rows(observations: Any, fresh: Any, mask: np.ndarray) -> Any:
    if isinstance(observations, dict):
        for key in observations:
            observations[key][mask] = fresh[key][mask]
    else:
        observations[mask] = fresh[mask]
    return observations


class SB3VecEnv(VecEnv):
    """An SB3 ``VecEnv`` over one :class:`SPNetsVectorEnv` (created with ``autoreset_mode=DISABLED``).

    ``get_attr``, ``set_attr`` and ``env_method`` act on the one batched env (once per requested index),
    not on separate sub-envs: the copies share one simulation.

    Args:
        venv: the batched env; its autoreset mode must be ``DISABLED``.
    """

    def __init__(self, venv: SPNetsVectorEnv) -> None:
        if venv.metadata["autoreset_mode"] != AutoresetMode.DISABLED:
            raise ValueError("SB3VecEnv needs an SPNetsVectorEnv made with autoreset_mode=AutoresetMode.DISABLED")
        self.venv = venv
        self.render_mode = venv.render_mode
        super().__init__(venv.num_envs, venv.single_observation_space, venv.single_action_space)
        self._actions: np.ndarray | None = None
        self._observations: VecEnvObs | None = None  # what reset / step_wait returned last (SB3's _last_obs)

    def reset(self) -> VecEnvObs:
        seeds = list(self._seeds)
        options = self._merged_options()
        observations, infos = self.venv.reset(seed=seeds if any(s is not None for s in seeds) else None,
                                              options=options)
        self.reset_infos = self._split_infos(infos)
        self._reset_seeds()
        self._reset_options()
        self._observations = observations
        return observations

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions)

    def step_wait(self) -> VecEnvStepReturn:
        if self._actions is None:
            raise RuntimeError("step_wait() called before step_async()")
        actions, self._actions = self._actions, None  # a rejected step must not leave stale actions behind
        observations, rewards, terminated, truncated, infos = self.venv.step(actions)
        dones = terminated | truncated
        split = self._split_infos(infos)
        for i in np.flatnonzero(dones):
            split[i]["terminal_observation"] = _row(observations, int(i))
            split[i]["TimeLimit.truncated"] = bool(truncated[i] and not terminated[i])
        if dones.any():
            fresh, reset_infos = self.venv.reset(options={"reset_mask": dones})
            observations = _set_rows(observations, fresh, dones)
            fresh_infos = self._split_infos(reset_infos)
            for i in np.flatnonzero(dones):
                self.reset_infos[i] = fresh_infos[i]
        self._observations = observations
        return observations, rewards.astype(np.float32), dones, split

    def close(self) -> None:
        self.venv.close()

    def state_dict(self) -> dict[str, Any]:
        """The batched env's :meth:`~SPNetsVectorEnv.state_dict`, the observations ``reset`` / ``step_wait``
        returned last (tensors), and the seeds, options and reset infos that SB3 queued here (``seed()``,
        ``set_options()``; used by the next ``reset()``), for :meth:`load_state_dict`.

        Raises:
            gymnasium.error.ResetNeeded: the env has not been reset yet.
        """
        if self._observations is None:
            raise gym.error.ResetNeeded("SB3VecEnv.state_dict() needs a reset env: call reset() first")
        return {"venv": self.venv.state_dict(), "observations": _tensors(self._observations),
                "seeds": list(self._seeds), "options": copy.deepcopy(self._options),
                "reset_infos": copy.deepcopy(self.reset_infos)}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Continue from a :meth:`state_dict`; the env is unchanged if it does not fit.

        Raises:
            ValueError: seeds, options, reset infos or observations not of this env's ``num_envs`` copies and
                observation shapes, or a batched-env state that does not fit (:meth:`SPNetsVectorEnv.load_state_dict`).
        """
        lengths = {key: len(state[key]) for key in ("seeds", "options", "reset_infos")}
        if any(length != self.num_envs for length in lengths.values()):
            raise ValueError(f"SB3VecEnv.load_state_dict: expected {self.num_envs} entries each, got {lengths}")
        observations = _arrays(state["observations"])
        shapes = {key: value.shape for key, value in observations.items()} if isinstance(observations, dict) \
            else observations.shape
        if shapes != _batch_shapes(self.observation_space, self.num_envs):
            raise ValueError(f"SB3VecEnv.load_state_dict: observations of shape {shapes}, expected "
                             f"{_batch_shapes(self.observation_space, self.num_envs)}")
        self.venv.load_state_dict(state["venv"])
        self._observations = observations
        self._seeds = list(state["seeds"])
        self._options = copy.deepcopy(list(state["options"]))
        self.reset_infos = copy.deepcopy(list(state["reset_infos"]))

    def get_images(self) -> Sequence[np.ndarray | None]:
        frames = self.venv.render()
        return list(frames) if frames is not None else [None] * self.num_envs

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        return [getattr(self.venv, attr_name) for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        setattr(self.venv, attr_name, value)

    def env_method(self, method_name: str, *method_args: Any, indices: VecEnvIndices = None,
                   **method_kwargs: Any) -> list[Any]:
        method = getattr(self.venv, method_name)
        return [method(*method_args, **method_kwargs) for _ in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: VecEnvIndices = None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]

    # ---------------------------------------------------------------- helpers
    def _split_infos(self, infos: dict[str, Any]) -> list[dict[str, Any]]:
        keys = [key for key in infos if not key.startswith("_")]
        return [{key: infos[key][i].item() for key in keys} for i in range(self.num_envs)]

    def _merged_options(self) -> dict[str, Any] | None:
        """SB3's per-copy options (``set_options``) as one mapping of ``B`` values per key."""
        rows = [dict(o) if o else {} for o in self._options]
        keys = set().union(*rows)
        if not keys:
            return None
        if any(set(row) != keys for row in rows):
            raise ValueError(f"set_options: every copy must set the same keys, got {rows}")
        return {key: [row[key] for row in rows] for key in sorted(keys)}


def make_sb3_vec_env(env_id: str, num_envs: int = 1, **kwargs: Any) -> SB3VecEnv:
    """``gym.make_vec(env_id, num_envs, vectorization_mode="vector_entry_point", autoreset_mode=DISABLED)`` for SB3.

    Keyword arguments go to the env (``obs_mode``, ``resolution``, ``device``, ...).
    """
    import spnets_gym  # noqa: F401  (registers the ids)

    venv = gym.make_vec(env_id, num_envs=num_envs, vectorization_mode="vector_entry_point",
                        autoreset_mode=AutoresetMode.DISABLED, **kwargs)
    return SB3VecEnv(venv)


def _layers(venv: VecEnv) -> list[VecEnv]:
    """``venv`` and the envs it wraps, outermost first; the innermost must be an :class:`SB3VecEnv`."""
    layers = [venv]
    while isinstance(layers[-1], VecEnvWrapper):
        layers.append(layers[-1].venv)
    for layer in layers:
        if not isinstance(layer, (VecMonitor, VecTransposeImage, SB3VecEnv)):
            raise ValueError(f"vec_env_state_dict: cannot save the state of {type(layer).__name__} (supported: "
                             "VecMonitor and VecTransposeImage around an SB3VecEnv)")
    if not isinstance(layers[-1], SB3VecEnv):
        raise ValueError(f"vec_env_state_dict: the innermost env is {type(layers[-1]).__name__}, not an SB3VecEnv")
    return layers


def vec_env_state_dict(venv: VecEnv) -> dict[str, Any]:
    """The state of an :class:`SB3VecEnv` and the SB3 wrappers around it, for :func:`load_vec_env_state_dict`.

    ``VecMonitor`` keeps each copy's running episode return ``(B,)`` float32 and length ``(B,)`` int32 and the
    episode count; ``VecTransposeImage`` keeps nothing; the adapter keeps its :meth:`SB3VecEnv.state_dict`.

    Raises:
        ValueError: a wrapper whose state is not known here (``VecNormalize``'s running statistics, ...).
    """
    layers = []
    for layer in _layers(venv):
        entry: dict[str, Any] = {"type": type(layer).__name__}
        if isinstance(layer, VecMonitor):
            entry.update(episode_returns=torch.from_numpy(layer.episode_returns.copy()),
                         episode_lengths=torch.from_numpy(layer.episode_lengths.copy()),
                         episode_count=int(layer.episode_count))
        elif isinstance(layer, SB3VecEnv):
            entry["env"] = layer.state_dict()
        layers.append(entry)
    return {"layers": layers}


def load_vec_env_state_dict(venv: VecEnv, state: Mapping[str, Any]) -> VecEnvObs:
    """Restore :func:`vec_env_state_dict` into ``venv``, the same stack of wrappers around an :class:`SB3VecEnv`.

    Returns the observations the stack delivered last, as it delivers them (``VecTransposeImage``'s
    channel-first view included): what an SB3 model keeps as ``_last_obs``. The memory layout matters, not only
    the values: torch picks its convolution kernels by the strides, and another kernel rounds differently.

    Raises:
        ValueError: another stack of wrappers, or a state that does not fit (see :meth:`SB3VecEnv.load_state_dict`).
    """
    layers = _layers(venv)
    saved = list(state["layers"])
    if [entry["type"] for entry in saved] != [type(layer).__name__ for layer in layers]:
        raise ValueError(f"load_vec_env_state_dict: the state is of {[entry['type'] for entry in saved]}, "
                         f"the env is {[type(layer).__name__ for layer in layers]}")
    for layer, entry in zip(layers, saved):
        if isinstance(layer, VecMonitor):
            returns, lengths = entry["episode_returns"].numpy(), entry["episode_lengths"].numpy()
            if returns.shape != (layer.num_envs,) or lengths.shape != (layer.num_envs,):
                raise ValueError(f"load_vec_env_state_dict: VecMonitor statistics of shape {returns.shape}, "
                                 f"expected ({layer.num_envs},)")
        elif isinstance(layer, SB3VecEnv):
            layer.load_state_dict(entry["env"])  # innermost, so after the wrappers' checks; raises unchanged
    for layer, entry in zip(layers, saved):
        if isinstance(layer, VecMonitor):
            layer.episode_returns = entry["episode_returns"].numpy().astype(np.float32)
            layer.episode_lengths = entry["episode_lengths"].numpy().astype(np.int32)
            layer.episode_count = int(entry["episode_count"])
    observations = layers[-1]._observations
    for layer in reversed(layers[:-1]):  # innermost first, as step_wait passes them out
        if isinstance(layer, VecTransposeImage):
            observations = layer.transpose_observations(observations)
    return observations
