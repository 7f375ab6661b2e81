"""The policy interface every controller implements, so that one evaluation runs them all.

A policy maps a batch of observations to actions in the env's ``Box(-1, 1)`` units. Planners that need
the simulator's state (gradient MPC) receive it too: :meth:`Policy.act` takes the observation *and* the
:class:`~spnets_gym.scenes.base.SceneState` of the same ``B`` copies, and a policy that needs only the
observation (a network, an SB3 model) ignores the state. Stateful policies (MPC keeps a plan per copy)
are told when an episode starts (:meth:`Policy.reset`) and when copies leave the batch
(:meth:`Policy.keep`), which is how :func:`spnets_gym.policies.evaluate.evaluate` drops finished episodes.
"""

from __future__ import annotations

import abc
from typing import Any

import numpy as np

from spnets_gym.scenes.base import SceneState

__all__ = ["Policy", "ZeroPolicy", "ScriptedPolicy", "TrainingDiverged"]


class TrainingDiverged(RuntimeError):
    """A trainer's update made its parameters or losses non-finite; training stopped before it could spread.

    Attributes:
        steps: the trainer's progress (env steps or iterations) when it was found.
    """

    def __init__(self, message: str, *, steps: int) -> None:
        super().__init__(message)
        self.steps = steps


class Policy(abc.ABC):
    """A batched controller: observations ``(B, ...)`` (and states) → actions ``(B, C)`` in ``[-1, 1]``."""

    #: A short name for tables and run folders.
    name: str = "policy"

    def reset(self, batch_size: int) -> None:
        """A new batch of ``batch_size`` episodes starts (clear plans, recurrent state, ...)."""

    def keep(self, mask: np.ndarray) -> None:
        """Only the copies where ``mask`` (``(B,)`` bool) is true go on; drop the others' internal state."""

    @abc.abstractmethod
    def act(self, observation: Any, state: SceneState) -> np.ndarray:
        """Actions ``(B, C)`` float32 in ``[-1, 1]`` for the ``B`` copies (observation as the env gives it)."""


class ZeroPolicy(Policy):
    """Always the zero action (a baseline: plate level, cup upright, target cup still)."""

    name = "zero"

    def __init__(self, action_dim: int) -> None:
        self.action_dim = int(action_dim)

    def act(self, observation: Any, state: SceneState) -> np.ndarray:
        return np.zeros((state.batch_size, self.action_dim), dtype=np.float32)


class ScriptedPolicy(Policy):
    """The scene's hand-written controller (:meth:`Scene.scripted_control`) as a policy."""

    name = "scripted"

    def __init__(self, scene: Any) -> None:
        import torch  # noqa: PLC0415

        self.scene = scene
        self._limits = torch.tensor(scene.control_limits, dtype=scene.dtype, device=scene.device)

    def act(self, observation: Any, state: SceneState) -> np.ndarray:
        control = self.scene.scripted_control(state)
        return (control / self._limits).clamp(-1.0, 1.0).detach().cpu().numpy().astype(np.float32)
