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
"""

from __future__ import annotations

from typing import Any, Sequence

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices, VecEnvObs, VecEnvStepReturn

from spnets_gym.envs.vector import SPNetsVectorEnv

__all__ = ["SB3VecEnv", "make_sb3_vec_env"]


def _row(observations: Any, index: int) -> Any:
    """A copy of row ``index`` (a view would be overwritten by the reset rows written in place next)."""
    if isinstance(observations, dict):
        return {key: value[index].copy() for key, value in observations.items()}
    return observations[index].copy()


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

    def reset(self) -> VecEnvObs:
        seeds = list(self._seeds)
        options = self._merged_options()
        observations, infos = self.venv.reset(seed=seeds if any(s is not None for s in seeds) else None,
                                              options=options)
        self.reset_infos = self._split_infos(infos)
        self._reset_seeds()
        self._reset_options()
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
        return observations, rewards.astype(np.float32), dones, split

    def close(self) -> None:
        self.venv.close()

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
