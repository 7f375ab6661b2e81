"""Analytic policy gradients through the differentiable scenes (paper §5.3, appendix D.3; Brax APG style).

Each iteration of :func:`train_apg`:

1. samples ``B`` start states (:class:`StartConfig`): fresh initial states with random task variations,
   each advanced (without gradient) by its own random number of steps under a simple behaviour (the
   scene's scripted controller or zero control), so training sees mid-episode states;
2. rolls the policy out from them in **one batched differentiable rollout** of ``horizon`` steps
   (:meth:`SceneTask.differentiable_step` with the policy's actions), the observation at every step being
   the state vector (MLP) or the camera image (CNN): the binary labels of the env (no gradient — with them
   the gradient reaches θ only through the controls) or, with ``soft_image``, the differentiable soft
   projection :meth:`Scene.soft_observe`;
3. minimises the mean per-step loss ``L = −(1/T) Σ_t γ^t r_t`` (averaged over the batch) with Adam.

Keeping gradients usable: the state is detached every ``truncate`` steps (each window is backpropagated on
its own, so memory holds one window), the gradient norm is clipped to ``max_grad_norm`` (computed in
float64, so a gradient of 1e28 is clipped rather than overflowing to inf), per-step checkpointing is
optional, and a non-finite loss or gradient skips the update (counted in ``train/skipped``; parameters
and Adam's moments are left exactly as they were). The gradient norm is logged every iteration.

Every iteration draws its randomness from a generator seeded with ``(seed, iteration)``, and a checkpoint
holds the network, Adam and the counters, so a resumed run reproduces an uninterrupted one exactly
(tested). ``KeyboardInterrupt`` checkpoints the last finished iteration before it propagates.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Literal

import torch
from torch import Tensor, nn

from spnets_gym.config import require_numbers
from spnets_gym.envs.spec import EnvSpec
from spnets_gym.envs.task import SceneTask
from spnets_gym.policies.networks import CNNPolicyNet, NetworkConfig, NetworkPolicy, build_network
from spnets_gym.scenes.base import SceneState

__all__ = ["StartConfig", "APGConfig", "train_apg", "make_network", "sample_start_states", "clip_gradients",
           "network_from_checkpoint"]


@dataclass(frozen=True)
class StartConfig:
    """Where each iteration's rollouts start.

    Attributes:
        behaviour: control that advances the fresh initial states: ``"scripted"`` (the scene's hand-written
            controller) or ``"zero"``.
        max_advance: each start state is advanced by a uniform random number of steps in
            ``[0, max_advance]`` (0: always the initial state).
        variation: fixed task variation values (e.g. ``{"rotation_sense": 1}`` for the paper's CCW-only
            training); keys not given are sampled.
    """

    behaviour: Literal["scripted", "zero"] = "scripted"
    max_advance: int = 60
    variation: Any = field(default_factory=dict)

    def __post_init__(self) -> None:
        if isinstance(self.max_advance, bool) or not isinstance(self.max_advance, int) or self.max_advance < 0:
            raise ValueError(f"StartConfig.max_advance must be an integer >= 0, got {self.max_advance!r}")
        if not isinstance(self.variation, dict):
            raise ValueError(f"StartConfig.variation must be a mapping of variation keys, got {self.variation!r}")


@dataclass(frozen=True)
class APGConfig:
    """Settings of :func:`train_apg`.

    Attributes:
        iterations: parameter updates (paper: 1,200).
        batch_size: start states per iteration ``B`` (paper: 8).
        horizon: steps ``T`` of each differentiable rollout.
        truncate: detach the state every this many steps (``None``: backpropagate through the whole horizon).
        learning_rate: Adam's step size (paper: 2.5e-5).
        max_grad_norm: clip the gradient's global norm to this (``None``: no clipping).
        discount: ``γ`` of the rollout loss.
        soft_image: CNN only: feed the differentiable soft projection instead of the binary labels.
        observation_gradient: let the gradient flow through the observations (state vector, soft image);
            ``False`` detaches them (the gradient then reaches θ only through the controls).
        checkpoint_steps: recompute each physics step in the backward pass (less memory, ~2× time).
        loss_scale: multiplies the loss (1; tests use huge values to check the clipping).
        checkpoint_every: save ``checkpoints/latest.pt`` every this many iterations (and at the end).
        seed: seed of the network's initialisation and of every iteration's start states.
        network: the policy network.
        start: the start states.
    """

    iterations: int = 100
    batch_size: int = 8
    horizon: int = 10
    truncate: int | None = None
    learning_rate: float = 1e-3
    max_grad_norm: float | None = 1.0
    discount: float = 1.0
    soft_image: bool = False
    observation_gradient: bool = True
    checkpoint_steps: bool = False
    loss_scale: float = 1.0
    checkpoint_every: int = 10
    seed: int = 0
    network: NetworkConfig = field(default_factory=NetworkConfig)
    start: StartConfig = field(default_factory=StartConfig)

    #: The algorithm's name on the command line.
    algorithm = "apg"

    def __post_init__(self) -> None:
        for name in ("iterations", "batch_size", "horizon", "checkpoint_every"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"APGConfig.{name} must be an integer >= 1, got {value!r}")
        if self.truncate is not None and (isinstance(self.truncate, bool) or not isinstance(self.truncate, int)
                                          or self.truncate < 1):
            raise ValueError(f"APGConfig.truncate must be None or an integer >= 1, got {self.truncate!r}")
        require_numbers(self, ("learning_rate", "loss_scale"), minimum=0.0, strict=True)
        require_numbers(self, ("discount",), minimum=0.0)
        if self.max_grad_norm is not None:
            require_numbers(self, ("max_grad_norm",), minimum=0.0, strict=True)


def make_network(task: SceneTask, config: APGConfig) -> nn.Module:
    """The policy network for ``task``'s observation mode, initialised from ``config.seed``."""
    camera = task.scene.config.camera
    dim = task.observation_space.shape[0] if task.obs_mode == "state" else None
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(config.seed)
        network = build_network(config.network, task.obs_mode, action_dim=task.scene.control_dim,
                                observation_dim=dim, image_size=(camera.width, camera.height))
    return network.to(device=task.scene.device, dtype=task.scene.dtype)


def sample_start_states(task: SceneTask, config: StartConfig, batch_size: int, generator: torch.Generator) -> SceneState:
    """``batch_size`` start states: fresh initial states, each advanced by its own random number of steps.

    Without gradient. Copy ``i`` is advanced ``k_i ~ U{0, …, max_advance}`` steps under ``config.behaviour``;
    all copies run in one batch for ``max k_i`` steps and each is taken at its ``k_i``.
    """
    scene = task.scene
    with torch.no_grad():
        state = scene.initial_state(batch_size, variation=dict(config.variation) or None, generator=generator)
        advance = torch.randint(0, config.max_advance + 1, (batch_size,), generator=generator).tolist()
        taken: dict[int, SceneState] = {i: state.index([i]) for i in range(batch_size) if advance[i] == 0}
        for step in range(1, max(advance) + 1):
            if config.behaviour == "scripted":
                control = scene.scripted_control(state)
            else:
                control = torch.zeros(state.batch_size, scene.control_dim, dtype=scene.dtype, device=scene.device)
            state = scene.step(state, control)
            for i in range(batch_size):
                if advance[i] == step:
                    taken[i] = state.index([i])
        return SceneState.concatenate([taken[i] for i in range(batch_size)])


def clip_gradients(parameters: list[nn.Parameter], max_norm: float | None) -> tuple[float, float]:
    """Clip the global gradient norm in place; returns ``(norm before, norm after)`` (``inf``/``nan`` if non-finite).

    The norm is summed in float64, so float32 gradients up to ~1e38 give a finite norm and are clipped
    (``torch.nn.utils.clip_grad_norm_`` sums squares in the gradients' dtype, which overflows at ~1e19).
    Non-finite gradients are left untouched (the caller skips the update).
    """
    grads = [p.grad for p in parameters if p.grad is not None]
    if not grads:
        return 0.0, 0.0
    norm = math.sqrt(sum(float(g.detach().double().pow(2).sum()) for g in grads))
    if not math.isfinite(norm) or max_norm is None or norm <= max_norm:
        return norm, norm
    scale = max_norm / (norm + 1e-12)
    for g in grads:
        g.mul_(scale)
    return norm, math.sqrt(sum(float(g.detach().double().pow(2).sum()) for g in grads))


def _observation(task: SceneTask, config: APGConfig, state: SceneState, actions: Tensor) -> Tensor:
    """The network input of the rollout (with autograd where the config lets it through)."""
    if task.obs_mode == "state":
        with torch.no_grad():
            metrics = task.metrics(state)
        obs = task.state_vector(state, metrics, actions)
    elif config.soft_image:
        obs = task.scene.soft_observe(state)
    else:
        obs = task.scene.observe(state).to(state.positions.dtype)  # binary labels: no gradient
    return obs if config.observation_gradient else obs.detach()


def _rollout_loss(task: SceneTask, network: nn.Module, config: APGConfig, state: SceneState) -> tuple[float, float, float]:
    """Roll out, backpropagate window by window; returns ``(loss, mean reward, mean |action|)`` (grads in ``.grad``)."""
    scene = task.scene
    horizon, window = config.horizon, config.truncate or config.horizon
    actions = torch.zeros(state.batch_size, scene.control_dim, dtype=scene.dtype, device=scene.device)
    total, reward_sum, action_sum = 0.0, 0.0, 0.0
    window_loss: Tensor | None = None
    for t in range(horizon):
        actions = network(_observation(task, config, state, actions))
        state, rewards = task.differentiable_step(state, actions, checkpoint=config.checkpoint_steps)
        step_loss = -(config.discount**t) * rewards.mean() * (config.loss_scale / horizon)
        window_loss = step_loss if window_loss is None else window_loss + step_loss
        reward_sum += float(rewards.detach().mean())
        action_sum += float(actions.detach().abs().mean())
        if (t + 1) % window == 0 or t + 1 == horizon:
            total += float(window_loss.detach())
            if window_loss.requires_grad:
                window_loss.backward()
            window_loss = None
            state, actions = state.detach(), actions.detach()
    return total, reward_sum / horizon, action_sum / horizon


def train_apg(env_spec: EnvSpec, config: APGConfig, run: Any, *, device: torch.device | str = "cpu",
              progress: bool = True, on_iteration: Callable[[dict[str, Any]], None] | None = None,
              ) -> tuple[NetworkPolicy, list[dict[str, Any]]]:
    """Train a policy network by analytic policy gradients; log into ``run``; return ``(policy, metrics rows)``.

    Args:
        env_spec: the environment (scene preset, overrides, observation mode ``"state"`` or ``"pixels"``).
        config: the trainer's settings.
        run: the :class:`~spnets_gym.runs.RunDir` (metrics rows, checkpoints; resumes from
            ``checkpoints/latest.pt`` when it was reopened with ``RunDir.open``).
        device: torch device of the simulation and the network.
        progress: show a tqdm bar with the current loss.
        on_iteration: called with each metrics row (a Brax-style ``progress_fn``).

    Metrics rows (one per iteration): ``iteration``, ``train/loss``, ``train/reward``, ``train/action_abs``,
    ``train/grad_norm`` (before clipping), ``train/grad_norm_clipped``, ``train/skipped`` (this update),
    ``train/skipped_total``, ``time/iteration_s``.
    """
    from tqdm import tqdm

    task = env_spec.task(device=device)
    if task.obs_mode not in ("state", "pixels"):
        raise ValueError(f"train_apg needs env.obs_mode 'state' or 'pixels', got {task.obs_mode!r}")
    network = make_network(task, config)
    if config.soft_image and not isinstance(network, CNNPolicyNet):
        raise ValueError("APGConfig.soft_image needs the CNN policy (env.obs_mode 'pixels')")
    parameters = list(network.parameters())
    optimizer = torch.optim.Adam(parameters, lr=config.learning_rate)
    start, skipped_total = 0, 0
    if run.resumed and run.has_checkpoint():
        saved = run.load_checkpoint(map_location=device)
        network.load_state_dict(saved["policy"])
        optimizer.load_state_dict(saved["optimizer"])
        start, skipped_total = int(saved["iteration"]) + 1, int(saved["skipped_total"])
        run.truncate_metrics(int(saved["metrics_rows"]))
        run.logger.info("resuming apg from iteration %d", start)
    run.logger.info("apg on %s: %d particles, %s observations, %d parameters, %d iterations of B=%d, T=%d",
                    task.scene.name, task.scene.particle_count, task.obs_mode, sum(p.numel() for p in parameters),
                    config.iterations, config.batch_size, config.horizon)

    def save(iteration: int) -> None:
        run.save_checkpoint({"iteration": iteration, "policy": network.state_dict(),
                             "optimizer": optimizer.state_dict(), "skipped_total": skipped_total,
                             "metrics_rows": run.row_count(), "algorithm": "apg"})

    done = start - 1
    bar = tqdm(range(start, config.iterations), desc="apg", disable=not progress, initial=start,
               total=config.iterations)
    try:
        for iteration in bar:
            began = time.perf_counter()
            generator = torch.Generator().manual_seed(config.seed * 1_000_003 + iteration)
            state = sample_start_states(task, config.start, config.batch_size, generator)
            optimizer.zero_grad(set_to_none=True)
            loss, reward, action_abs = _rollout_loss(task, network, config, state)
            norm, clipped = clip_gradients(parameters, config.max_grad_norm)
            skip = not (math.isfinite(loss) and math.isfinite(norm))
            if skip:
                skipped_total += 1
                optimizer.zero_grad(set_to_none=True)
                run.logger.warning("iteration %d: non-finite loss %s or gradient norm %s; update skipped",
                                   iteration, loss, norm)
            else:
                optimizer.step()
            row = {"iteration": iteration, "train/loss": loss, "train/reward": reward, "train/action_abs": action_abs,
                   "train/grad_norm": norm, "train/grad_norm_clipped": clipped, "train/skipped": skip,
                   "train/skipped_total": skipped_total, "time/iteration_s": time.perf_counter() - began}
            run.log_metrics(row)
            done = iteration  # parameters and row of this iteration are complete: an interrupt keeps them
            if on_iteration is not None:
                on_iteration(row)
            bar.set_postfix(loss=f"{loss:.4g}", grad=f"{norm:.3g}")
            if (iteration + 1) % config.checkpoint_every == 0 or iteration + 1 == config.iterations:
                save(iteration)
    except KeyboardInterrupt:
        if done >= start:
            save(done)
        run.logger.warning("interrupted after iteration %d; checkpoint and metrics kept", done)
        raise
    finally:
        bar.close()
    return NetworkPolicy(network, name="apg"), run.read_metrics()


def network_from_checkpoint(task: SceneTask, config: APGConfig, state: dict[str, Any]) -> NetworkPolicy:
    """The trained :class:`NetworkPolicy` from an APG checkpoint (for ``train.py evaluate --run``)."""
    network = make_network(task, config)
    network.load_state_dict(state["policy"])
    network.eval()
    return NetworkPolicy(network, name="apg")
