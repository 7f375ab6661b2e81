"""Gradient model-predictive control through the differentiable scenes (paper §5.2, appendix D.2).

At every real step the planner rolls the scene ``T`` steps ahead from the current state under its plan
``a_t … a_{t+T−1}`` (actions in ``[-1, 1]``, controls ``a · control_limits``), sums the scene's per-step
loss (:meth:`Scene.horizon_loss`), takes the gradient with respect to every planned action and updates

    ``a_i ← clip(a_i − s · ∇_{a_i} L / ‖∇_{a_i} L‖, −1, 1)``  for each step ``i`` of the horizon and each copy,

then executes ``a_t`` and shifts the plan (warm start). The paper runs one update per real step with the
controls initialised to 0 and ``T = 10``.

Beyond the paper (configuration, :class:`MPCConfig`): several gradient iterations per step with a
step-size schedule, updates smoothed through a few knots of the horizon (``knots``: a longer horizon with few
degrees of freedom per update), several restarts per copy (the best horizon loss wins), per-step checkpointing of the
rollout, and a **guard**: where ``∇_{a_i} L`` is zero or not finite the action is left as it is (catching's
loss is exactly 0 until liquid leaves the source, and the normalised step would be 0/0 there). Every copy
of the batch is normalised on its own, so a batch of ``B`` variations plans exactly like ``B`` separate
planners (tested).

The planner works on a :class:`~spnets_gym.scenes.base.Scene` and its states (:class:`GradientMPC`), and as
a :class:`~spnets_gym.policies.base.Policy` over the envs (:class:`MPCPolicy`: it reads the state).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import Tensor

from spnets_gym.config import require_integers, require_numbers
from spnets_gym.policies.base import Policy
from spnets_gym.scenes.base import Scene, SceneState

__all__ = ["MPCConfig", "MPCStats", "GradientMPC", "MPCPolicy", "hat_basis"]


@dataclass(frozen=True)
class MPCConfig:
    """Settings of :class:`GradientMPC` (actions in units of the control limits).

    Attributes:
        horizon: planned steps ``T`` (paper: 10).
        iterations: gradient updates of the plan per real step (paper: 1).
        step_size: ``s``, the length of one update of each planned action, in ``[-1, 1]`` action units.
        step_decay: the ``k``-th update of a real step has length ``s · step_decay^k``.
        warm_start: shift the plan after each real step (the paper); ``False`` restarts from zeros.
        restarts: candidate plans per copy (the first is the warm-started plan, the others start from
            uniform noise of ``± restart_scale``); the lowest horizon loss after the updates is executed.
        restart_scale: amplitude of the restarts' initial plans.
        discount: ``γ`` of the horizon loss ``Σ_t γ^t l_t`` (1 = the paper's plain sum).
        checkpoint: recompute each step of the rollout in the backward pass (memory flat in ``T``).
        knots: ``K`` (2 ≤ K ≤ T) smooths each update through K knots spread evenly over the horizon: the
            gradient is gathered onto the knots through the hat functions ``φ_k(t)`` of linear interpolation
            (``g_k = Σ_t φ_k(t) ∇_{a_t} L``), each knot's ``g_k`` is normalised, and the plan moves by
            ``s · Σ_k φ_k(t) ĝ_k`` (at most ``s`` a step, a piecewise-linear change). ``None``: every planned
            action on its own (the paper); ``K = T`` is the same.
        seed: seed of the restarts' noise.
    """

    horizon: int = 10
    iterations: int = 1
    step_size: float = 0.25
    step_decay: float = 1.0
    warm_start: bool = True
    restarts: int = 1
    restart_scale: float = 0.5
    discount: float = 1.0
    checkpoint: bool = False
    knots: int | None = None
    seed: int = 0

    def __post_init__(self) -> None:
        require_integers(self, ("horizon", "iterations", "restarts"), minimum=1)
        require_integers(self, ("knots",), minimum=2, allow_none=True)
        if self.knots is not None and self.knots > self.horizon:
            raise ValueError(f"MPCConfig.knots ({self.knots}) must not exceed the horizon ({self.horizon})")
        require_numbers(self, ("step_size", "step_decay", "discount"), minimum=0.0, strict=True)
        require_numbers(self, ("restart_scale",), minimum=0.0)
        if self.restart_scale > 1.0:
            raise ValueError(f"MPCConfig.restart_scale must be <= 1 (action units), got {self.restart_scale}")


@dataclass
class MPCStats:
    """What the planner did so far (for logs and reports).

    Attributes:
        steps: real steps planned.
        updates: gradient updates (iterations × steps).
        guarded: planned actions left unchanged because their gradient was zero or not finite.
        last_loss: horizon loss ``(B,)`` of the executed plans at the last step (before its last update).
    """

    steps: int = 0
    updates: int = 0
    guarded: int = 0
    last_loss: np.ndarray = field(default_factory=lambda: np.zeros(0))


class GradientMPC:
    """Gradient MPC on a scene: :meth:`plan` gives the next actions ``(B, C)`` for a batch of states.

    Args:
        scene: the differentiable scene (its ``loss`` is the objective).
        config: the planner's settings.
    """

    def __init__(self, scene: Scene, config: MPCConfig | None = None) -> None:
        self.scene = scene
        self.config = config if config is not None else MPCConfig()
        self.limits = torch.tensor(scene.control_limits, dtype=scene.dtype, device=scene.device)
        self.plan_actions: Tensor | None = None  # (T, B, C) in [-1, 1]
        self.stats = MPCStats()
        self._generator = torch.Generator().manual_seed(self.config.seed)
        self._basis = None if self.config.knots is None else hat_basis(self.config.horizon, self.config.knots).to(
            dtype=scene.dtype, device=scene.device)

    def reset(self) -> None:
        """Forget the plan (a new episode)."""
        self.plan_actions = None
        self.stats = MPCStats()
        self._generator = torch.Generator().manual_seed(self.config.seed)

    def keep(self, mask: np.ndarray | Tensor) -> None:
        """Keep the plans of the copies where ``mask`` is true (finished episodes leave the batch)."""
        if self.plan_actions is not None:
            index = torch.as_tensor(np.flatnonzero(np.asarray(mask)), device=self.plan_actions.device)
            self.plan_actions = self.plan_actions[:, index]

    def _initial_plan(self, batch_size: int) -> Tensor:
        cfg = self.config
        shape = (cfg.horizon, batch_size, self.scene.control_dim)
        if self.plan_actions is None or not cfg.warm_start or self.plan_actions.shape[1] != batch_size:
            return torch.zeros(shape, dtype=self.scene.dtype, device=self.scene.device)
        shifted = torch.cat([self.plan_actions[1:], torch.zeros_like(self.plan_actions[:1])])
        return shifted.detach()

    def _candidates(self, plan: Tensor) -> Tensor:
        """``(T, B·R, C)``: per copy, the plan and ``R − 1`` random restarts (copy-major order)."""
        restarts = self.config.restarts
        if restarts == 1:
            return plan
        horizon, batch, dim = plan.shape
        noise = torch.rand(horizon, batch, restarts - 1, dim, generator=self._generator, dtype=torch.float64)
        noise = ((2.0 * noise - 1.0) * self.config.restart_scale).to(plan)
        return torch.cat([plan.unsqueeze(2), noise], dim=2).reshape(horizon, batch * restarts, dim)

    def optimise(self, state: SceneState, plan: Tensor) -> tuple[Tensor, Tensor]:
        """Improve ``plan`` ``(T, B, C)`` by ``config.iterations`` normalised gradient steps from ``state``.

        Returns the updated plan and the horizon loss ``(B,)`` measured before the last update.
        """
        cfg = self.config
        actions = plan.detach().clone()
        loss = torch.zeros(plan.shape[1], dtype=plan.dtype, device=plan.device)
        for k in range(cfg.iterations):
            actions.requires_grad_(True)
            with torch.enable_grad():
                loss, _ = self.scene.horizon_loss(state, actions * self.limits, checkpoint=cfg.checkpoint,
                                                  discount=cfg.discount)
                (gradient,) = torch.autograd.grad(loss.sum(), actions)
            if self._basis is not None:  # (K, B, C): the gradient gathered onto the knots
                gradient = torch.einsum("tk,tbc->kbc", self._basis, gradient)
            norm = gradient.norm(dim=-1, keepdim=True)  # (T or K, B, 1): each planned action (knot) on its own
            usable = torch.isfinite(norm) & (norm > 1e-30)
            direction = torch.where(usable, gradient / torch.where(usable, norm, torch.ones_like(norm)),
                                    torch.zeros_like(gradient))
            if self._basis is not None:
                direction = torch.einsum("tk,kbc->tbc", self._basis, direction)
            self.stats.guarded += int((~usable).sum())
            self.stats.updates += 1
            step = cfg.step_size * cfg.step_decay**k
            actions = (actions.detach() - step * direction).clamp(-1.0, 1.0)
        return actions.detach(), loss.detach()

    def plan(self, state: SceneState) -> Tensor:
        """The actions ``(B, C)`` in ``[-1, 1]`` to execute now (the plan is kept for the next step)."""
        cfg = self.config
        batch = state.batch_size
        plan = self._initial_plan(batch)
        if cfg.restarts > 1:
            index = torch.arange(batch, device=state.positions.device).repeat_interleave(cfg.restarts)
            expanded = state.index(index)
            actions, loss = self.optimise(expanded, self._candidates(plan))
            loss = loss.reshape(batch, cfg.restarts)
            best = torch.where(torch.isfinite(loss), loss, torch.full_like(loss, float("inf"))).argmin(dim=1)
            actions = actions.reshape(cfg.horizon, batch, cfg.restarts, -1)
            actions = actions[:, torch.arange(batch), best]
            loss = loss[torch.arange(batch), best]
        else:
            actions, loss = self.optimise(state, plan)
        self.plan_actions = actions
        self.stats.steps += 1
        self.stats.last_loss = loss.cpu().numpy()
        return actions[0]


def hat_basis(horizon: int, knots: int) -> Tensor:
    """``(T, K)`` float64: ``φ_k(t)``, the hat functions of linear interpolation between ``K`` knots at the evenly
    spaced steps ``t_k = k (T − 1)/(K − 1)`` (each row sums to 1; ``K = T`` is the identity)."""
    steps = torch.arange(horizon, dtype=torch.float64)
    spacing = (horizon - 1) / (knots - 1)
    knot_steps = torch.arange(knots, dtype=torch.float64) * spacing
    return (1.0 - (steps[:, None] - knot_steps[None, :]).abs() / spacing).clamp_min(0.0)


class MPCPolicy(Policy):
    """Gradient MPC as a :class:`Policy` over an env's scene: it plans from the state it is given.

    Args:
        scene: the scene of the env (``env.unwrapped.scene``) or an equal one.
        config: the planner's settings.
    """

    name = "mpc"

    def __init__(self, scene: Scene, config: MPCConfig | None = None) -> None:
        self.planner = GradientMPC(scene, config)

    def reset(self, batch_size: int) -> None:
        self.planner.reset()

    def keep(self, mask: np.ndarray) -> None:
        self.planner.keep(mask)

    def act(self, observation: Any, state: SceneState) -> np.ndarray:
        return self.planner.plan(state).cpu().numpy().astype(np.float32)
