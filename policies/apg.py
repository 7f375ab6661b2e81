"""Analytic policy gradients through the differentiable scenes (paper §5.3, appendix D.3; Brax APG style).

Each iteration of :func:`train_apg`:

1. samples ``B`` start states (:class:`StartConfig`): by default fresh initial states with random task
   variations, each advanced (without gradient) by its own random number of steps under a simple behaviour
   (the scene's scripted controller or zero control), so training sees mid-episode states; or states drawn
   from a pool of episodes recorded once at the start (under the scripted controller or gradient MPC —
   the paper's recorded MPC sequences —, with Gaussian noise on the controlled coordinates, the paper's
   perturbed target-cup x); or (``source: continue``, SHAC's way) the episodes the previous iteration left,
   those that ended replaced by fresh starts;
2. rolls the policy out from them in **one batched differentiable rollout** of ``horizon`` steps
   (:meth:`SceneTask.differentiable_step` with the policy's actions), the observation at every step being
   the state vector (MLP) or the camera image (CNN): the binary labels of the env (no gradient — with them
   the gradient reaches θ only through the controls) or, with ``soft_image``, the differentiable soft
   projection :meth:`Scene.soft_observe`;
3. minimises the mean per-step loss ``L = −(1/T) Σ_t γ^t r_t`` (averaged over the batch) with Adam; with a
   critic (:mod:`spnets_gym.policies.critic`, SHAC) each window's loss gets the target value of its last
   state, and the critic is fitted to the rollout's TD(λ) returns after the update.

Keeping gradients usable: the state is detached every ``truncate`` steps (each window is backpropagated on
its own, so memory holds one window), the gradient norm is clipped to ``max_grad_norm`` (computed in
float64, so a gradient of 1e28 is clipped rather than overflowing to inf), per-step checkpointing is
optional, and a non-finite loss or gradient skips the update (counted in ``train/skipped``; parameters
and Adam's moments are left exactly as they were). The gradient norm is logged every iteration.

:func:`train_apg` is a plain function of its inputs, as Brax's APG: it writes no files. It returns
``(policy, state, rows)`` and hands its training state to ``on_checkpoint`` every ``checkpoint_every``
iterations; the train job (:mod:`spnets_gym.jobs.train`) saves it, and passes it back as ``state=`` to go
on. Every iteration draws its randomness from a generator seeded with ``(seed, iteration)``, and the state
holds the network, Adam and the counters, so a resumed run reproduces an uninterrupted one exactly (tested).
``should_stop`` ends training after the current iteration (the job's deferred Ctrl-C); a
``KeyboardInterrupt`` between iterations hands the last finished iteration to ``on_checkpoint`` first.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any, Callable, Literal

import torch
from torch import Tensor, nn
from tqdm import tqdm

from spnets_gym.config import ConfigError, require_integers, require_numbers
from spnets_gym.envs.spec import EnvSpec
from spnets_gym.envs.task import SceneTask
from spnets_gym.policies.critic import Critic, CriticConfig, RolloutRecord
from spnets_gym.policies.evaluate import quick_evaluation
from spnets_gym.policies.networks import (CNNPolicyNet, NetworkConfig, NetworkPolicy, build_network, health_metrics,
                                          unhealthy_reason)
from spnets_gym.policies.parallel import DataParallel, current, shard_range
from spnets_gym.registry import variation_set
from spnets_gym.scenes.base import SceneState

__all__ = ["StartConfig", "APGConfig", "CriticConfig", "train_apg", "make_network", "sample_start_states",
           "record_pool", "clip_gradients", "fused_adam", "network_from_state", "RESUME_MAY_CHANGE"]

logger = logging.getLogger(__name__)

#: APGConfig fields a resumed run may change: the budget and when checkpoints and evaluations happen. Any
#: other changed setting (the learning rate, the horizon, the env …) is refused by name (the train job's check).
RESUME_MAY_CHANGE = ("iterations", "checkpoint_every", "eval_every", "eval_steps")


@dataclass(frozen=True)
class StartConfig:
    """Where each iteration's rollouts start.

    Attributes:
        source: ``"fresh"``: every iteration advances new initial states (random variations and jitter) by
            ``k ~ U{min_advance, …, max_advance}`` steps under ``behaviour`` (cost: up to ``max_advance``
            steps per iteration); ``"pool"``: once, at the start of training, ``pool_episodes`` episodes are
            recorded under ``behaviour`` (one batch, ``max_advance`` steps) and every iteration samples
            states of them at random steps in ``[min_advance, max_advance]`` (the paper trains from recorded
            MPC sequences of the catching scene: ``behaviour: mpc``, ``noise``); ``"continue"`` (SHAC's way):
            every iteration continues the ``B`` episodes where the previous iteration left them, and only the
            episodes that ended (at the scene's time limit, terminated if ``stop_at_termination``, or a rollout
            given up on a non-finite state) are replaced by fresh starts as above. Episodes then end inside
            rollouts: an ended episode's later steps count for nothing, and with a critic nothing is owed
            after the end (value 0: the evaluation ends there too, and the time is in the state vector).
        behaviour: control that advances the states: ``"scripted"`` (the scene's hand-written controller),
            ``"zero"``, or ``"mpc"`` (gradient MPC with the default :class:`~spnets_gym.policies.mpc.MPCConfig`;
            expensive, meant for ``source: pool``).
        min_advance: fewest steps a start state is advanced.
        max_advance: most steps a start state is advanced (0 with ``min_advance`` 0: always the initial state).
        pool_episodes: episodes recorded for ``source: pool``.
        noise: standard deviation of Gaussian noise added to the controlled coordinates of each start state
            (units of the coordinate: m for catching's target-cup x — the paper's perturbation —, rad for angles).
        variation: fixed task variation values (e.g. ``{"rotation_sense": 1}`` for the paper's CCW-only
            training); keys not given are sampled.
        stop_at_termination: ``source: continue`` only: end an episode when the scene says it terminated
            (the env's ``terminated``), with no cost after it. Off by default: the scenes' per-step costs
            are ≥ 0, so a terminal value of 0 rewards ending early whatever the liquid does — dumping
            the plate's liquid anywhere terminates its episode —; episodes then run to the time limit, as
            the paper's fixed-horizon losses count every step.
        paper_set: the episodes are the scene's paper evaluation set
            (``paper`` of :func:`~spnets_gym.registry.variation_set`; catching: the 8 CCW sequences, as the
            paper trains on) instead of sampled variations: a pool records each of them once (``pool_episodes``
            is then the set's size), fresh starts draw one of them per copy. Excludes ``variation``.
        variation_set: the episodes are the scene's variation set of this name instead
            (:func:`~spnets_gym.registry.variation_set`; e.g. catching's ``both_senses``: 16 sequences of both
            rotation senses at switch times that are not the paper's), as ``paper_set`` takes ``paper``.
            Excludes ``paper_set`` and ``variation``; an unknown set is an error naming the scene's sets.
    """

    source: Literal["fresh", "pool", "continue"] = "fresh"
    behaviour: Literal["scripted", "zero", "mpc"] = "scripted"
    min_advance: int = 0
    max_advance: int = 60
    pool_episodes: int = 8
    noise: float = 0.0
    variation: Any = field(default_factory=dict)
    paper_set: bool = False
    variation_set: str | None = None
    stop_at_termination: bool = False

    def __post_init__(self) -> None:
        require_integers(self, ("min_advance", "max_advance"), minimum=0)
        require_integers(self, ("pool_episodes",), minimum=1)
        if self.min_advance > self.max_advance:
            raise ValueError(f"StartConfig.min_advance ({self.min_advance}) must not exceed max_advance "
                             f"({self.max_advance})")
        require_numbers(self, ("noise",), minimum=0.0)
        if not isinstance(self.variation, dict):
            raise ValueError(f"StartConfig.variation must be a mapping of variation keys, got {self.variation!r}")
        if not isinstance(self.paper_set, bool):
            raise ValueError(f"StartConfig.paper_set must be true or false, got {self.paper_set!r}")
        if not isinstance(self.stop_at_termination, bool):
            raise ValueError(f"StartConfig.stop_at_termination must be true or false, got {self.stop_at_termination!r}")
        if self.paper_set and self.variation:
            raise ValueError("StartConfig: give either paper_set or variation, not both")
        if self.variation_set is not None:
            if not isinstance(self.variation_set, str):
                raise ValueError(f"StartConfig.variation_set must be a set's name, got {self.variation_set!r}")
            if self.paper_set or self.variation:
                raise ValueError("StartConfig: give one of variation_set, paper_set and variation")

    @property
    def episodes_set(self) -> str | None:
        """The variation set the episodes come from (``paper`` for ``paper_set``), or ``None`` (sampled)."""
        return "paper" if self.paper_set else self.variation_set


@dataclass(frozen=True)
class APGConfig:
    """Settings of :func:`train_apg`.

    Attributes:
        iterations: parameter updates (paper: 1,200).
        batch_size: start states per iteration ``B`` (paper: 8).
        horizon: steps ``T`` of each differentiable rollout. The default 10 is backpropagated whole: in float32,
            the scenes' gradients equal their float64 ones (within 20 %) up to 5–15 steps, beyond which round-off
            puts the rollout on other branches (``docs/stability.md``, "Why long-horizon gradients explode").
        truncate: detach the state every this many steps (``None``: backpropagate through the whole horizon);
            keep it at 10 or less for longer horizons (same measurement).
        learning_rate: Adam's step size (paper: 2.5e-5).
        max_grad_norm: clip the gradient's global norm to this (``None``: no clipping).
        action_noise: standard deviation of Gaussian noise added to the policy's actions in the training
            rollouts (exploration, as SHAC's stochastic actor; the reparameterised noise keeps the gradient;
            the env clips the sum to ``[-1, 1]``); 0: deterministic, the paper.
        discount: ``γ`` of the rollout loss.
        soft_image: CNN only: feed the differentiable soft projection instead of the binary labels.
        observation_gradient: let the gradient flow through the observations (state vector, soft image);
            ``False`` detaches them (the gradient then reaches θ only through the controls).
        checkpoint_steps: recompute each physics step in the backward pass (less memory, ~2× time).
        loss_scale: multiplies the loss (1; tests use huge values to check the clipping).
        checkpoint_every: save ``checkpoints/latest.pt`` every this many iterations (and at the end).
        eval_every: evaluate the policy (the quick variation set, :func:`~spnets_gym.policies.evaluate.evaluate`)
            every this many iterations and log an ``eval/*`` row (``None``: only the final evaluation).
        eval_steps: step limit of those evaluations.
        seed: seed of the network's initialisation and of every iteration's start states.
        network: the policy network.
        start: the start states.
        critic: ``None`` (plain APG, the paper) or a learned value for the windows' tails (:class:`CriticConfig`).
        batch_shards: the ``B`` start states (and their action noise) are drawn in this many equal shards, shard
            ``s`` of iteration ``i`` from its own random stream ``(seed, s, i)`` (shard 0's is that of a single
            process, so ``1`` reproduces it); data-parallel ranks (``torchrun``) each simulate
            ``batch_shards / world_size`` consecutive shards, so a run gives the same policy on any world size
            that divides it (to float32 round-off). ``None``: one shard per rank (1 in one process).
    """

    iterations: int = 100
    batch_size: int = 8
    horizon: int = 10
    truncate: int | None = None
    learning_rate: float = 1e-3
    max_grad_norm: float | None = 1.0
    action_noise: float = 0.0
    discount: float = 1.0
    soft_image: bool = False
    observation_gradient: bool = True
    checkpoint_steps: bool = False
    loss_scale: float = 1.0
    checkpoint_every: int = 10
    eval_every: int | None = None
    eval_steps: int = 30
    seed: int = 0
    network: NetworkConfig = field(default_factory=NetworkConfig)
    start: StartConfig = field(default_factory=StartConfig)
    critic: CriticConfig | None = None
    batch_shards: int | None = None

    #: The algorithm's name on the command line.
    algorithm = "apg"

    def __post_init__(self) -> None:
        require_integers(self, ("iterations", "batch_size", "horizon", "checkpoint_every", "eval_steps"), minimum=1)
        require_integers(self, ("truncate", "eval_every", "batch_shards"), minimum=1, allow_none=True)
        if self.batch_shards is not None and self.batch_size % self.batch_shards:
            raise ValueError(f"APGConfig.batch_size ({self.batch_size}) must be a multiple of batch_shards "
                             f"({self.batch_shards})")
        require_numbers(self, ("learning_rate", "loss_scale"), minimum=0.0, strict=True)
        require_numbers(self, ("discount", "action_noise"), minimum=0.0)
        if self.max_grad_norm is not None:
            require_numbers(self, ("max_grad_norm",), minimum=0.0, strict=True)
        if self.critic is not None and not self.discount < 1.0:
            raise ValueError(f"APGConfig: a critic needs discount < 1 (the bootstrapped value of an undiscounted "
                             f"tail need not be finite), got discount {self.discount}")


def make_network(task: SceneTask, config: APGConfig) -> nn.Module:
    """The policy network for ``task``'s observation mode, initialised from ``config.seed``."""
    camera = task.scene.config.camera
    dim = task.observation_space.shape[0] if task.obs_mode == "state" else None
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(config.seed)
        network = build_network(config.network, task.obs_mode, action_dim=task.scene.control_dim,
                                observation_dim=dim, image_size=(camera.width, camera.height))
    return network.to(device=task.scene.device, dtype=task.scene.dtype)


class _Behaviour:
    """The control ``(B, C)`` that advances start states (scripted, zero or gradient MPC)."""

    def __init__(self, scene: Any, name: str) -> None:
        self.scene, self.name = scene, name
        self.planner = None
        if name == "mpc":
            from spnets_gym.policies.mpc import GradientMPC

            self.planner = GradientMPC(scene)

    def __call__(self, state: SceneState) -> Tensor:
        scene = self.scene
        if self.name == "scripted":
            return scene.scripted_control(state)
        if self.name == "mpc":
            with torch.enable_grad():
                actions = self.planner.plan(state.detach())
            return actions.detach() * torch.tensor(scene.control_limits, dtype=scene.dtype, device=scene.device)
        return torch.zeros(state.batch_size, scene.control_dim, dtype=scene.dtype, device=scene.device)


def _start_variation(task: SceneTask, config: StartConfig, batch_size: int | None,
                     generator: torch.Generator) -> tuple[int, dict[str, Any] | None]:
    """The batch size and the variation of the initial states (``batch_size=None``: a pool's episodes)."""
    if config.episodes_set is None:
        return (config.pool_episodes if batch_size is None else batch_size), dict(config.variation) or None
    from spnets_gym.policies.evaluate import stack_variations

    variations = variation_set(task.scene.name, config.episodes_set)
    if batch_size is not None:  # fresh starts: one of the set per copy, at random
        picks = torch.randint(0, len(variations), (batch_size,), generator=generator).tolist()
        variations = [variations[k] for k in picks]
    return len(variations), stack_variations(variations)


def _advance(task: SceneTask, config: StartConfig, batch_size: int | None, generator: torch.Generator,
             keep: Callable[[int, SceneState], None], progress: str | None = None) -> None:
    """Initial states advanced ``max_advance`` steps under the behaviour; ``keep(step, state)`` sees each step.

    ``batch_size=None`` records a pool (``pool_episodes``, or the paper set); ``progress`` names a bar.
    """
    scene = task.scene
    behaviour = _Behaviour(scene, config.behaviour)
    batch_size, variation = _start_variation(task, config, batch_size, generator)
    with torch.no_grad():
        state = scene.initial_state(batch_size, variation=variation, generator=generator)
        keep(0, state)
        for step in tqdm(range(1, config.max_advance + 1), desc=progress, disable=progress is None, leave=False):
            state = scene.step(state, behaviour(state))
            keep(step, state)


def _perturb(task: SceneTask, state: SceneState, noise: float, generator: torch.Generator) -> SceneState:
    """``state`` with Gaussian noise of std ``noise`` on its controlled coordinates (object poses recomputed)."""
    if noise == 0.0:
        return state
    scene = task.scene
    delta = torch.randn(tuple(state.controlled.shape), generator=generator, dtype=torch.float64)
    controlled = state.controlled + noise * delta.to(dtype=scene.dtype, device=scene.device)
    translation, rotation = scene.object_poses(controlled, scene.time(state), state.variation)
    return replace(state, controlled=controlled, translation=translation, rotation=rotation)


def sample_start_states(task: SceneTask, config: StartConfig, batch_size: int, generator: torch.Generator,
                        pool: list[SceneState] | None = None) -> SceneState:
    """``batch_size`` start states (without gradient), as ``config.source`` says.

    Fresh: copy ``i`` is a new initial state advanced ``k_i ~ U{min_advance, …, max_advance}`` steps under
    ``config.behaviour`` (all copies in one batch for ``max k_i`` steps, each taken at its ``k_i``). Pool:
    ``pool[k]`` is the batch of recorded episodes at step ``min_advance + k`` (:func:`record_pool`); each copy
    is a random episode at a random step. Continue: as fresh (the trainer calls this for the episodes it
    replaces). Then ``config.noise`` perturbs the controlled coordinates.
    """
    steps = torch.randint(config.min_advance, config.max_advance + 1, (batch_size,), generator=generator).tolist()
    if config.source == "pool":
        if pool is None:
            raise ValueError("sample_start_states: source 'pool' needs the recorded pool (record_pool)")
        episodes = torch.randint(0, pool[0].batch_size, (batch_size,), generator=generator).tolist()
        rows = [pool[k - config.min_advance].index([e]) for k, e in zip(steps, episodes)]
    else:
        taken: dict[int, SceneState] = {}
        last = max(steps)

        def keep(step: int, state: SceneState) -> None:
            for i, k in enumerate(steps):
                if k == step:
                    taken[i] = state.index([i])

        _advance(task, _up_to(config, last), batch_size, generator, keep)
        rows = [taken[i] for i in range(batch_size)]
    with torch.no_grad():
        return _perturb(task, SceneState.concatenate(rows), config.noise, generator)


def _stream_seed(seed: int, iteration: int, shard: int) -> int:
    """The seed of shard ``shard``'s random stream in iteration ``iteration`` (shard 0: a single process's)."""
    return seed * 1_000_003 + iteration + shard * 1_000_000_007_000


def _shard_starts(task: SceneTask, config: APGConfig, generators: list[torch.Generator], shard_size: int,
                  pool: list[SceneState] | None) -> SceneState:
    """The start states of this rank's shards, ``shard_size`` from each shard's generator, in shard order."""
    return _joined([sample_start_states(task, config.start, shard_size, g, pool) for g in generators])


def _joined(parts: list[SceneState]) -> SceneState:
    """The shards' states as one batch, in shard order (one shard: itself, not a copy)."""
    return parts[0] if len(parts) == 1 else SceneState.concatenate(parts)


def _continued_states(task: SceneTask, config: APGConfig, carried: SceneState | None, ended: Tensor | None,
                      generators: list[torch.Generator], shard_size: int) -> SceneState:
    """``source: continue``: the carried episodes, those that ended replaced by fresh starts (all at first), each
    shard's replacements drawn from its own generator."""
    if carried is None:
        return _shard_starts(task, config, generators, shard_size, None)
    parts = []
    for k, generator in enumerate(generators):
        rows = slice(k * shard_size, (k + 1) * shard_size)
        part = carried if len(generators) == 1 else carried.index(rows)
        replaced = ended[rows].nonzero().flatten().tolist()
        if replaced:
            fresh = sample_start_states(task, config.start, len(replaced), generator)
            part = part.with_rows({row: fresh.index([j]) for j, row in enumerate(replaced)})
        parts.append(part)
    return _joined(parts)


def _up_to(config: StartConfig, max_advance: int) -> StartConfig:
    """``config`` advancing only ``max_advance`` steps (the largest step this batch needs)."""
    return replace(config, min_advance=min(config.min_advance, max_advance), max_advance=max_advance)


def record_pool(task: SceneTask, config: StartConfig, generator: torch.Generator,
                progress: bool = False) -> list[SceneState]:
    """The start-state pool: the episodes under the behaviour, states at steps ``min_advance…max_advance``.

    ``pool_episodes`` episodes of sampled variations, or a variation set of the scene (``paper_set``,
    ``variation_set``).
    """
    pool: list[SceneState] = []

    def keep(step: int, state: SceneState) -> None:
        if step >= config.min_advance:
            pool.append(state.detach())

    _advance(task, config, None, generator, keep, progress=f"recording {config.behaviour} pool" if progress else None)
    return pool


def clip_gradients(parameters: list[nn.Parameter], max_norm: float | None) -> tuple[float, float]:
    """Clip the global gradient norm in place; returns ``(norm before, norm after)`` (``inf``/``nan`` if non-finite).

    Where the squares would overflow the gradients' dtype, the norm is summed in float64, so float32 gradients
    up to ~1e38 give a finite norm and are clipped (``torch.nn.utils.clip_grad_norm_`` sums squares in the
    gradients' dtype, which overflows at ~1e19; :func:`_squared_sum`).
    Non-finite gradients are left untouched (the caller skips the update). The norm after clipping is
    ``norm × scale`` (the exact value up to the float32 rounding of the scaled gradient), not summed again.
    """
    grads = [p.grad for p in parameters if p.grad is not None]
    if not grads:
        return 0.0, 0.0
    norm = math.sqrt(sum(_squared_sum(g) for g in grads))
    if not math.isfinite(norm) or max_norm is None or norm <= max_norm:
        return norm, norm
    scale = max_norm / (norm + 1e-12)
    for g in grads:
        g.mul_(scale)
    return norm, norm * scale


def fused_adam(parameters: list[nn.Parameter], learning_rate: float) -> torch.optim.Adam:
    """Adam with its update fused into one kernel where this torch build has it for the parameters' device (CPU
    from torch 2.4, CUDA), else the default implementation: the same update up to float rounding, 9× faster on
    the 4.7 M parameters of the paper's CNN (3.7 against 33.7 ms a step, 2 threads)."""
    try:
        return torch.optim.Adam(parameters, lr=learning_rate, fused=True)
    except (RuntimeError, TypeError, ValueError):  # torch < 2.4 on CPU, or a device without the fused kernel
        return torch.optim.Adam(parameters, lr=learning_rate)


#: ``Σ g²`` below this is summed again in float64 (:func:`_squared_sum`): float32's squares of ``|g| < 1e-19``
#: underflow, which is negligible only in a sum well above them.
_SQUARED_SUM_FLOOR = 1e-30


def _squared_sum(gradient: Tensor) -> float:
    """``Σ g²``: in the gradient's dtype where that is finite and at least :data:`_SQUARED_SUM_FLOOR` (float32's
    squares and pairwise sum: ~1e-8 relative on the CNN's 4.7 M weights, 0.5 ms), else in float64 (one float64
    copy, squared in place: the same value as ``g.double().pow(2).sum()``, 12 ms), where float32's squares
    overflow (``|g| > 1.8e19``) or underflow."""
    gradient = gradient.detach()
    total = float(gradient.square().sum())
    if math.isfinite(total) and total >= _SQUARED_SUM_FLOOR:
        return total
    squares = gradient.to(torch.float64, copy=True)
    return float(squares.mul_(squares).sum())


def _state_vector(task: SceneTask, state: SceneState, actions: Tensor) -> Tensor:
    """The task's state vector ``(B, D)`` (differentiable w.r.t. the state): state observation, critic input."""
    with torch.no_grad():
        metrics = task.metrics(state)
    return task.state_vector(state, metrics, actions)


def _observation(task: SceneTask, config: APGConfig, state: SceneState, vector: Tensor | None) -> Tensor:
    """The network input of the rollout (with autograd where the config lets it through); ``vector`` is the
    state's :func:`_state_vector` (the input of an MLP; ``None`` for the CNN)."""
    if task.obs_mode == "state":
        obs = vector
    elif config.soft_image:
        obs = task.scene.soft_observe(state)
    else:
        obs = task.scene.observe(state).to(state.positions.dtype)  # binary labels: no gradient
    return obs if config.observation_gradient else obs.detach()


@dataclass
class _RolloutResult:
    """One rollout's numbers and where it left its episodes.

    Attributes:
        loss: the summed window losses (NaN: given up on a non-finite state; no gradient then).
        reward: mean reward per step and element.
        action_abs: mean |action|.
        state: the last state, detached (``None`` if given up).
        ended: ``(B,)`` bool, the episode ended inside the rollout (only with ``ends``).
        observations: the MLP's inputs of every step ``(T·B, D)`` for its standardisation (``None`` if it has none).
        first_observation: the network's input at the first step ``(B, ...)``, detached (its health metrics).
    """

    loss: float
    reward: float
    action_abs: float
    state: SceneState | None = None
    ended: Tensor | None = None
    observations: Tensor | None = None
    first_observation: Tensor | None = None


def _episode_ends(task: SceneTask, state: SceneState, stop_at_termination: bool) -> Tensor:
    """``(B,)`` bool after a step: at the scene's time limit, or (``stop_at_termination``) terminated by it."""
    with torch.no_grad():
        ended = state.steps() >= task.scene.config.episode_steps
        return ended | task.scene.terminated(state) if stop_at_termination else ended


def _rollout_loss(task: SceneTask, network: nn.Module, config: APGConfig, state: SceneState,
                  critic: Critic | None = None, record: RolloutRecord | None = None, *,
                  ends: bool = False, generators: list[torch.Generator | None] | None = None) -> _RolloutResult:
    """Roll out, backpropagate window by window (gradients in ``.grad``); see :class:`_RolloutResult`.

    With a ``critic`` every window's loss gets the tail ``γ^k V'(x_k)`` at its last state (SHAC), and ``record``
    collects the critic's training data. With ``ends`` an element whose episode ends (at the time limit, or
    terminated with ``start.stop_at_termination``) stops counting: its later losses are masked out and it gets
    no tail. ``generators`` draw the action noise, one per shard of the batch (equal consecutive shards).
    """
    scene = task.scene
    generators = generators or [None]
    horizon, window = config.horizon, config.truncate or config.horizon
    scale = config.loss_scale / horizon
    batch = state.batch_size
    actions = torch.zeros(batch, scene.control_dim, dtype=scene.dtype, device=scene.device)
    alive = torch.ones(batch, dtype=torch.bool, device=scene.device)
    total, reward_sum, action_sum = 0.0, 0.0, 0.0
    window_loss: Tensor | None = None
    normalizer = getattr(network, "normalizer", None)
    observed: list[Tensor] = []
    first_observation: Tensor | None = None
    # The state vector of the current state, computed once per step for whoever reads it: the MLP's input,
    # the critic's data and the window's tail.
    wants_vector = task.obs_mode == "state" or critic is not None or record is not None
    vector = _state_vector(task, state, actions) if wants_vector else None
    if record is not None:
        record.inputs.append(vector.detach())
    for t in range(horizon):
        observation = _observation(task, config, state, vector)
        if t == 0:
            first_observation = observation.detach()
        if normalizer is not None:
            observed.append(observation.detach()[alive])
        actions = network(observation)
        if config.action_noise > 0.0:
            rows = actions.shape[0] // len(generators)
            noise = torch.cat([torch.randn((rows, *actions.shape[1:]), generator=g, dtype=torch.float64)
                               for g in generators])
            noise = config.action_noise * noise.to(dtype=actions.dtype, device=actions.device)
            actions = (actions + noise).clamp(-1.0, 1.0)
        if not bool(torch.isfinite(actions).all()):  # a non-finite state reached the network: give up this rollout
            return _RolloutResult(math.nan, reward_sum / max(t, 1), action_sum / max(t, 1))
        state, rewards = task.differentiable_step(state, actions, checkpoint=config.checkpoint_steps)
        live = alive.to(rewards.dtype)
        step_loss = -(config.discount**t) * torch.where(alive, rewards, 0.0).mean() * scale
        reward_sum += float((rewards.detach() * live).sum() / live.sum().clamp_min(1.0))
        action_sum += float(actions.detach().abs().mean())
        done = alive & _episode_ends(task, state, config.start.stop_at_termination) if ends else torch.zeros_like(alive)
        window_loss = step_loss if window_loss is None else window_loss + step_loss
        vector = _state_vector(task, state, actions) if wants_vector else None
        if record is not None:
            record.losses.append(-rewards.detach())
            record.alive.append(alive)
            record.done.append(done)
            record.inputs.append(vector.detach())
        alive = alive & ~done
        if (t + 1) % window == 0 or t + 1 == horizon:
            if critic is not None and bool(alive.any()):  # the tail beyond the window, through its last state
                value = critic.target(vector)
                window_loss = window_loss + config.discount**(t + 1) * torch.where(alive, value, 0.0).mean() * scale
            total += float(window_loss.detach())
            if window_loss.requires_grad:
                window_loss.backward()
            window_loss = None
            state, actions = state.detach(), actions.detach()
            vector = vector.detach() if vector is not None else None
    observations = torch.cat(observed) if observed else None
    return _RolloutResult(total, reward_sum / horizon, action_sum / horizon, state, ~alive, observations,
                          first_observation)


def train_apg(env_spec: EnvSpec, config: APGConfig, *, state: Mapping[str, Any] | None = None,
              task: SceneTask | None = None, device: torch.device | str = "cpu", progress: bool = False,
              on_metrics: Callable[[dict[str, Any]], None] | None = None,
              on_checkpoint: Callable[[dict[str, Any]], None] | None = None,
              should_stop: Callable[[], bool] | None = None, parallel: DataParallel | None = None,
              initial_policy: Mapping[str, Tensor] | None = None,
              ) -> tuple[NetworkPolicy, dict[str, Any], list[dict[str, Any]]]:
    """Train a policy network by analytic policy gradients (a plain function: it writes no files).

    Args:
        env_spec: the environment (scene preset, overrides, observation mode ``"state"`` or ``"pixels"``).
        config: the trainer's settings.
        state: a training state this function returned or passed to ``on_checkpoint`` (``None``: start
            afresh); training goes on from it exactly as if it had not stopped (tested).
        task: ``env_spec``'s task, if the caller built it already (``env_spec.task(device=device)``).
        device: torch device of the simulation and the network.
        progress: show a tqdm bar with the current loss.
        on_metrics: called with each metrics row as it is made (a Brax-style ``progress_fn``).
        on_checkpoint: called with the training state every ``checkpoint_every`` iterations (and, on a
            ``KeyboardInterrupt`` between iterations, with the last whole iteration's state); the caller saves it.
        should_stop: asked after every iteration; ``True`` ends training there (a deferred Ctrl-C).
        parallel: this process's rank of a data-parallel group (default: the initialised ``torch.distributed``
            process group, e.g. under ``torchrun``, else a single process). Every rank calls this function with
            the same arguments; each simulates its :attr:`APGConfig.batch_shards` share of the batch, and one
            all-reduce per iteration averages the gradient (and the loss: a non-finite loss on any rank skips the
            update on every rank), so the ranks' parameters stay equal. The observation statistics and the
            critic are fitted on every rank's data (the critic on rank 0, then sent to the others); rank 0 makes
            the rows, the evaluations and the ``on_metrics``/``on_checkpoint`` calls (the other ranks return no
            rows); ``should_stop`` on any rank stops every rank after the iteration. The start-state pool
            (``source: pool``) is recorded by every rank alike.
        initial_policy: a ``state_dict`` of the policy network to start from instead of a fresh one (e.g. a
            distilled policy's, to fine-tune it); it must fit ``config.network`` (else :class:`ConfigError`, a
            ``ValueError``). Ignored with ``state``.

    Returns:
        ``(policy, state, rows)``: the trained :class:`NetworkPolicy`, the training state after the last
        iteration run (network, Adam, critic, carried episodes, counters; tensors and plain data, for
        ``torch.save``) and the metrics rows of this call.

    Metrics rows (one per iteration): ``iteration``, ``train/loss``, ``train/reward``, ``train/action_abs``,
    ``train/grad_norm`` (before clipping; under data parallel of the averaged gradient), ``train/grad_norm_clipped``,
    ``train/skipped`` (this update), ``train/skipped_total``, ``train/dead_units`` and ``train/saturated_actions``
    (the network's health on the rollout's start observations: a policy whose hidden units all died or whose
    actions all saturated passes no gradient, and a warning says so), ``time/iteration_s``, under data parallel ``time/all_reduce_s`` (the
    gradient's all-reduce, with the wait for the slowest rank), with a critic ``train/critic_loss`` (its TD(λ)
    regression error), with ``source: continue`` ``train/episodes_ended`` (in this rollout); every ``eval_every``
    iterations an ``iteration`` + ``eval/*`` row (``eval/mean_return`` and the scene's headline numbers).
    """
    task = env_spec.task(device=device) if task is None else task
    if task.obs_mode not in ("state", "pixels"):
        raise ValueError(f"train_apg needs env.obs_mode 'state' or 'pixels', got {task.obs_mode!r}")
    parallel = current() if parallel is None else parallel
    shards = config.batch_shards or parallel.world_size
    if config.batch_size % shards:
        raise ValueError(f"APGConfig.batch_size ({config.batch_size}) must be a multiple of the {shards} ranks "
                         f"(or set batch_shards)")
    mine = shard_range(shards, parallel.rank, parallel.world_size)
    shard_size = config.batch_size // shards
    own_rows = slice(mine.start * shard_size, mine.stop * shard_size)
    network = make_network(task, config)
    if config.soft_image and not isinstance(network, CNNPolicyNet):
        raise ValueError("APGConfig.soft_image needs the CNN policy (env.obs_mode 'pixels')")
    if initial_policy is not None and state is None:
        try:
            network.load_state_dict(initial_policy)
        except RuntimeError as error:  # missing, unexpected or differently shaped entries
            detail = "; ".join(line.strip() for line in str(error).splitlines()[1:]) or str(error)
            raise ConfigError(f"initial_policy does not fit the network of algorithm.network ({type(network).__name__}; "
                              f"give it the network settings of the policy's own run): {detail[:400]}") from None
    parameters = list(network.parameters())
    optimizer = fused_adam(parameters, config.learning_rate)
    critic = None
    if config.critic is not None:
        critic = Critic(task.features, config.critic, seed=config.seed + 1,
                        device=task.scene.device, dtype=task.scene.dtype)
    continuing = config.start.source == "continue"
    carried: SceneState | None = None  # "continue": the episodes the last iteration left, and which ended
    ended: Tensor | None = None
    start, skipped_total = 0, 0
    if state is not None:
        network.load_state_dict(state["policy"])
        optimizer.load_state_dict(state["optimizer"])
        if critic is not None:
            critic.load_state_dict(state["critic"])
        if state.get("carried") is not None:  # every rank's episodes: this rank goes on with its own
            carried = SceneState.from_dict(state["carried"]["state"], task.scene.device).index(own_rows)
            ended = state["carried"]["ended"].to(task.scene.device)[own_rows]
        start, skipped_total = int(state["iteration"]) + 1, int(state["skipped_total"])
        logger.info("resuming apg from iteration %d", start)
    if parallel.distributed:  # every rank starts from rank 0's parameters (as DistributedDataParallel does)
        network.load_state_dict(parallel.broadcast_object(network.state_dict()))
    logger.info("apg on %s: %d particles, %s observations, %d parameters, %d iterations of B=%d, T=%d",
                task.scene.name, task.scene.particle_count, task.obs_mode, sum(p.numel() for p in parameters),
                config.iterations, config.batch_size, config.horizon)
    if parallel.distributed:
        logger.info("data parallel: rank %d of %d simulates shards %d-%d of %d (%d start states)", parallel.rank,
                    parallel.world_size, mine.start, mine.stop - 1, shards, len(mine) * shard_size)
    rows: list[dict[str, Any]] = []

    def emit(row: dict[str, Any]) -> None:
        if not parallel.is_main:
            return
        rows.append(row)
        if on_metrics is not None:
            on_metrics(row)

    def snapshot(iteration: int) -> dict[str, Any]:
        """The training state (a collective under data parallel: the carried episodes of every rank)."""
        saved = {"iteration": iteration, "policy": network.state_dict(), "optimizer": optimizer.state_dict(),
                 "skipped_total": skipped_total}
        if critic is not None:
            saved["critic"] = critic.state_dict()
        if carried is not None:
            union = carried
            if parallel.distributed:
                union = SceneState.concatenate([SceneState.from_dict(part, task.scene.device)
                                                for part in parallel.gather_objects(carried.to_dict())])
            saved["carried"] = {"state": union.to_dict(), "ended": parallel.gather_rows(ended).clone()}
        return saved

    def checkpoint(iteration: int) -> None:
        saved = snapshot(iteration)  # on every rank: it may gather
        if on_checkpoint is not None and parallel.is_main:
            on_checkpoint(saved)

    network_normalizer = getattr(network, "normalizer", None)
    pool = None
    if config.start.source == "pool":
        began = time.perf_counter()
        pool = record_pool(task, config.start, torch.Generator().manual_seed(config.seed * 1_000_003 - 1),
                           progress=progress)
        logger.info("recorded the start-state pool: %d episodes × %d steps under %s (%.1f s)",
                    pool[0].batch_size, len(pool), config.start.behaviour, time.perf_counter() - began)
    done = start - 1
    warned = ""  # the health warning last logged (logged again only when it changes)
    whole = True  # the training state is that of the end of iteration `done`, not of a half-done update
    saved_at = start - 1
    bar = tqdm(range(start, config.iterations), desc="apg", disable=not (progress and parallel.is_main),
               initial=start, total=config.iterations)
    try:
        for iteration in bar:
            whole = False
            began = time.perf_counter()
            generators = [torch.Generator().manual_seed(_stream_seed(config.seed, iteration, shard)) for shard in mine]
            if continuing:
                starts = _continued_states(task, config, carried, ended, generators, shard_size)
            else:
                starts = _shard_starts(task, config, generators, shard_size, pool)
            optimizer.zero_grad(set_to_none=True)
            record = RolloutRecord() if critic is not None else None
            result = _rollout_loss(task, network, config, starts, critic, record, ends=continuing,
                                   generators=generators)
            # One all-reduce: the mean gradient, loss and numbers over the ranks, and whether any gave up.
            reduce_began = time.perf_counter()
            ended_here = float(result.ended.sum()) if result.ended is not None else 0.0
            loss, reward, action_abs, gave_up, ended_here = parallel.all_reduce_gradients(
                parameters, [result.loss, result.reward, result.action_abs, float(result.state is None), ended_here])
            reduce_s = time.perf_counter() - reduce_began
            gave_up = gave_up > 0.0
            norm, clipped = clip_gradients(parameters, config.max_grad_norm)
            skip = not (math.isfinite(loss) and math.isfinite(norm))
            if skip:
                skipped_total += 1
                optimizer.zero_grad(set_to_none=True)
                if parallel.is_main:
                    logger.warning("iteration %d: non-finite loss %s or gradient norm %s; update skipped",
                                   iteration, loss, norm)
            else:
                optimizer.step()
            # Under data parallel: on rank 0's share of the start observations (no collective for a diagnostic).
            health = health_metrics(network, result.first_observation) if parallel.is_main else {}
            if network_normalizer is not None and not gave_up:
                network_normalizer.update(parallel.gather_rows(result.observations))
            if continuing:
                carried, ended = (None, None) if gave_up else (result.state, result.ended)
            row = {"iteration": iteration, "train/loss": loss, "train/reward": reward,
                   "train/action_abs": action_abs,
                   "train/grad_norm": norm, "train/grad_norm_clipped": clipped, "train/skipped": skip,
                   "train/skipped_total": skipped_total, **health}
            unhealthy = unhealthy_reason(health)
            if unhealthy != warned and parallel.is_main:
                if unhealthy:
                    logger.warning("iteration %d: %s: the policy's gradient is (nearly) zero and it will not "
                                   "learn from here", iteration, unhealthy)
                warned = unhealthy
            if continuing:
                row["train/episodes_ended"] = (round(ended_here * parallel.world_size) if ended is not None
                                               else config.batch_size)
            if critic is not None:
                row["train/critic_loss"] = _fit_critic(critic, record, config, generators[0], parallel) \
                    if not skip else math.nan
            row["time/iteration_s"] = time.perf_counter() - began
            if parallel.distributed:  # the wait for the slowest rank included
                row["time/all_reduce_s"] = reduce_s
            done, whole = iteration, True  # parameters and counters of this iteration are complete
            emit(row)
            bar.set_postfix(loss=f"{loss:.4g}", grad=f"{norm:.3g}")
            if (config.eval_every is not None and (iteration + 1) % config.eval_every == 0
                    and parallel.is_main):
                emit({"iteration": iteration, **quick_evaluation(NetworkPolicy(network, name="apg"), task,
                                                                  config.eval_steps)})
            last = iteration + 1 == config.iterations
            stop = parallel.any(should_stop is not None and should_stop())
            if ((iteration + 1) % config.checkpoint_every == 0 and not (last or stop)
                    and (on_checkpoint is not None or parallel.distributed)):
                checkpoint(iteration)  # the last one is the returned state
                saved_at = iteration
            if stop:
                if parallel.is_main:
                    logger.warning("stopping after iteration %d as asked", iteration)
                break
    except KeyboardInterrupt:
        # Under data parallel the ranks may be interrupted at different points: no collective here, the
        # previous checkpoint is kept.
        if (whole and done >= start and saved_at != done and on_checkpoint is not None
                and not parallel.distributed):
            on_checkpoint(snapshot(done))
        raise
    finally:
        bar.close()
    return NetworkPolicy(network, name="apg"), snapshot(done), rows


def _fit_critic(critic: Critic, record: RolloutRecord, config: APGConfig, generator: torch.Generator,
                parallel: DataParallel) -> float:
    """Fit the critic to every rank's rollout data (on rank 0, with shard 0's generator; the fitted critic is
    then sent to the other ranks); returns its loss (NaN when a rank's rollout was given up)."""
    if not parallel.distributed:
        return critic.fit(record, config.discount, generator) if record.complete else math.nan
    parts = parallel.gather_objects(record)
    fitted = math.nan
    if parallel.is_main and all(part.complete for part in parts):
        union = RolloutRecord(*([torch.cat(step) for step in zip(*(getattr(part, name) for part in parts))]
                                for name in ("inputs", "losses", "alive", "done")))
        fitted = critic.fit(union, config.discount, generator)
    critic.load_state_dict(parallel.broadcast_object(critic.state_dict()))
    return fitted


def network_from_state(task: SceneTask, config: APGConfig, state: Mapping[str, Any]) -> NetworkPolicy:
    """The trained :class:`NetworkPolicy` of a training state of :func:`train_apg` (``train.py evaluate --run``),
    or of any trainer whose config has ``network`` and ``seed`` and whose state has ``policy`` (distill's)."""
    network = make_network(task, config)
    network.load_state_dict(state["policy"])
    network.eval()
    return NetworkPolicy(network, name=getattr(config, "algorithm", "apg"))
