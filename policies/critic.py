"""A learned value for the tails of the analytic-gradient trainer's windows (SHAC: Xu et al., ICLR 2022).

The actor (:func:`~spnets_gym.policies.apg.train_apg`) minimises, over each window of ``k`` steps,
``Σ_{t<k} γ^t l_t + γ^k V'(x_k)``: the per-step losses ``l_t = −r_t`` and the **target** critic ``V'`` at the
window's last state, differentiable w.r.t. that state, so what lies beyond the window still shapes the gradient.

:class:`Critic` holds the value network ``V``, its slowly moving copy ``V'`` and a running standardisation of
their input (the task's state vector, whatever the policy sees: an asymmetric critic for the CNN). After every
iteration :meth:`Critic.fit` regresses ``V`` onto the rollout's TD(λ) returns (:func:`lambda_returns`, computed
with ``V'``) for a few epochs of minibatches, then moves ``V'`` a fraction ``target_tau`` of the way to ``V``.
Episode ends inside a rollout are respected: nothing is owed after an end (its value is 0: the evaluation ends
there too, and the time is in the state vector), and nothing after it is trained on.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field
from typing import Sequence

import torch
from torch import Tensor

from spnets_gym.config import ConfigError, require_integers, require_numbers
from spnets_gym.envs.task import StateFeature
from spnets_gym.policies.networks import RunningNormalizer, ValueNet, require_widths

__all__ = ["CriticConfig", "RolloutRecord", "Critic", "lambda_returns"]


@dataclass(frozen=True)
class CriticConfig:
    """The critic of :class:`~spnets_gym.policies.apg.APGConfig` (SHAC's defaults where it has them).

    Attributes:
        hidden: hidden layer widths of the value MLP.
        learning_rate: Adam's step size for the critic.
        updates: epochs over each iteration's rollout (SHAC: 16).
        minibatches: minibatches per epoch (SHAC: 4; the rows are shuffled every epoch).
        td_lambda: λ of the TD(λ) targets (1: Monte-Carlo returns bootstrapped at the rollout's end; SHAC: 0.95).
        target_tau: fraction of the way the target critic moves to the critic after each fit (1: no separate
            target; SHAC: 0.8, its ``α = 0.2``).
        normalize: standardise the critic's input with running statistics.
        features: names of the state vector's blocks the critic sees (``None``: all of them; e.g.
            ``[time, controlled, control, target_fraction, liquid_fractions]`` keeps the value's input gradient
            to the controlled coordinates, away from the particle statistics).
    """

    hidden: tuple[int, ...] = (64, 64)
    learning_rate: float = 1e-3
    updates: int = 16
    minibatches: int = 4
    td_lambda: float = 0.95
    target_tau: float = 0.8
    normalize: bool = True
    features: tuple[str, ...] | None = None

    def __post_init__(self) -> None:
        require_integers(self, ("updates", "minibatches"), minimum=1)
        require_widths(self, "hidden")
        require_numbers(self, ("learning_rate", "target_tau"), minimum=0.0, strict=True)
        require_numbers(self, ("td_lambda",), minimum=0.0)
        for name in ("td_lambda", "target_tau"):
            if getattr(self, name) > 1.0:
                raise ValueError(f"CriticConfig.{name} must be in [0, 1], got {getattr(self, name)!r}")
        if not isinstance(self.normalize, bool):
            raise ValueError(f"CriticConfig.normalize must be true or false, got {self.normalize!r}")
        if self.features is not None and (not self.features or not all(isinstance(f, str) for f in self.features)):
            raise ValueError(f"CriticConfig.features must be None or a non-empty list of block names, got "
                             f"{self.features!r}")


@dataclass
class RolloutRecord:
    """What one rollout leaves for the critic, detached: per step ``t < T`` and per element ``(B,)``.

    Attributes:
        inputs: state vectors ``x_0 … x_T``, each ``(B, D)``.
        losses: per-step losses ``l_t = −r_t``.
        alive: the element's episode was running during step ``t`` (bool).
        done: its episode ended with step ``t`` (bool; no value after it).
    """

    inputs: list[Tensor] = field(default_factory=list)
    losses: list[Tensor] = field(default_factory=list)
    alive: list[Tensor] = field(default_factory=list)
    done: list[Tensor] = field(default_factory=list)

    @property
    def complete(self) -> bool:
        """Every step recorded its data (a rollout given up on a non-finite state is not)."""
        return len(self.inputs) == len(self.losses) + 1 == len(self.alive) + 1 == len(self.done) + 1


def lambda_returns(losses: Tensor, values: Tensor, done: Tensor, discount: float, td_lambda: float) -> Tensor:
    """TD(λ) cost-to-go targets ``(T, B)``.

    ``G_t = l_t`` where the episode ended with step ``t``; ``G_{T−1} = l_{T−1} + γ v_T`` at the rollout's end;
    otherwise ``G_t = l_t + γ [(1 − λ) v_{t+1} + λ G_{t+1}]``, ``v_{t+1}`` = ``values[t + 1]``.

    Args:
        losses: ``(T, B)`` per-step losses.
        values: ``(T + 1, B)`` values of the states ``x_0 … x_T``.
        done: ``(T, B)`` bool, the episode ended with step ``t`` (nothing is owed after it).
        discount: ``γ``.
        td_lambda: ``λ``.
    """
    steps = losses.shape[0]
    following = values[steps]
    targets = []
    for t in reversed(range(steps)):
        blended = (1.0 - td_lambda) * values[t + 1] + td_lambda * following
        following = losses[t] + discount * torch.where(done[t], torch.zeros_like(blended), blended)
        targets.append(following)
    return torch.stack(targets[::-1])


class Critic:
    """The value ``V``, its target copy ``V'`` and the input standardisation they share.

    Args:
        features: the state vector's blocks, in order (:meth:`SceneTask.state_features`).
        config: the critic's settings (``config.features`` selects blocks).
        seed: seed of ``V``'s initialisation (``V'`` starts equal to it).
        device: torch device.
        dtype: floating dtype (the scene's).
    """

    def __init__(self, features: Sequence[StateFeature], config: CriticConfig, *, seed: int,
                 device: torch.device | str, dtype: torch.dtype) -> None:
        self.config = config
        names = [f.name for f in features]
        unknown = sorted(set(config.features or ()) - set(names))
        if unknown:
            raise ConfigError(f"critic.features: unknown state-vector block(s) {unknown}; this task has {names}")
        starts = [0]
        for feature in features:
            starts.append(starts[-1] + feature.size)
        chosen = [k for k, name in enumerate(names) if config.features is None or name in config.features]
        columns = [c for k in chosen for c in range(starts[k], starts[k + 1])]
        #: Columns of the state vector the critic reads (``None``: all of them, no selection).
        self.columns = None if config.features is None else torch.tensor(columns, device=device)
        input_dim = len(columns)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            self.net = ValueNet(input_dim, tuple(config.hidden)).to(device=device, dtype=dtype)
        self.target_net = copy.deepcopy(self.net).requires_grad_(False)
        self.normalizer = RunningNormalizer(input_dim).to(device=device, dtype=dtype) if config.normalize else None
        self.optimizer = torch.optim.Adam(self.net.parameters(), lr=config.learning_rate)

    def _columns(self, x: Tensor) -> Tensor:
        return x if self.columns is None else x.index_select(-1, self.columns)

    def _input(self, x: Tensor) -> Tensor:
        x = self._columns(x)
        return self.normalizer(x) if self.normalizer is not None else x

    def value(self, x: Tensor) -> Tensor:
        """``V(x)`` ``(B,)`` of state vectors ``(B, D)``."""
        return self.net(self._input(x))

    def target(self, x: Tensor) -> Tensor:
        """``V'(x)`` ``(B,)``, differentiable w.r.t. ``x`` (the actor's tail)."""
        return self.target_net(self._input(x))

    def fit(self, record: RolloutRecord, discount: float, generator: torch.Generator) -> float:
        """Regress ``V`` onto the rollout's TD(λ) returns, then move ``V'``; returns the mean squared error.

        The error is that of the last epoch's minibatches (mean over them), in the losses' units squared.
        ``generator`` shuffles the rows (a resumed run repeats an uninterrupted one).
        """
        cfg = self.config
        inputs = torch.stack(record.inputs)  # (T + 1, B, D)
        with torch.no_grad():
            values = self.target(inputs.flatten(0, 1)).reshape(inputs.shape[:2])
            targets = lambda_returns(torch.stack(record.losses), values, torch.stack(record.done), discount,
                                     cfg.td_lambda)
        alive = torch.stack(record.alive)
        rows, goals = inputs[:-1][alive], targets[alive]
        if self.normalizer is not None:
            self.normalizer.update(self._columns(rows))
        count = rows.shape[0]
        error = math.nan
        for _ in range(cfg.updates):
            order = torch.randperm(count, generator=generator).to(rows.device)
            errors = []
            for chunk in order.chunk(min(cfg.minibatches, count)):
                self.optimizer.zero_grad(set_to_none=True)
                mse = ((self.value(rows[chunk]) - goals[chunk]) ** 2).mean()
                mse.backward()
                self.optimizer.step()
                errors.append(float(mse.detach()))
            error = sum(errors) / len(errors)
        with torch.no_grad():
            for target, current in zip(self.target_net.parameters(), self.net.parameters()):
                target.lerp_(current, cfg.target_tau)
        return error

    def state_dict(self) -> dict[str, object]:
        """The networks, the optimizer and the standardisation (for a checkpoint)."""
        state: dict[str, object] = {"net": self.net.state_dict(), "target": self.target_net.state_dict(),
                                    "optimizer": self.optimizer.state_dict()}
        if self.normalizer is not None:
            state["normalizer"] = self.normalizer.state_dict()
        return state

    def load_state_dict(self, state: dict[str, object]) -> None:
        """Restore :meth:`state_dict`."""
        self.net.load_state_dict(state["net"])
        self.target_net.load_state_dict(state["target"])
        self.optimizer.load_state_dict(state["optimizer"])
        if self.normalizer is not None:
            self.normalizer.load_state_dict(state["normalizer"])
