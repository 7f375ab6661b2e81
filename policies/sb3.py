"""Stable-Baselines3 PPO and SAC on the registered envs, through the batched adapter (one SPNet call per step).

:func:`train_sb3` trains ``PPO`` or ``SAC`` (chosen by the config's type, :class:`PPOConfig` or
:class:`SACConfig`) on :meth:`EnvSpec.make_vector_env`'s batched env wrapped in
:class:`~spnets_gym.envs.sb3.SB3VecEnv` (and SB3's ``VecMonitor`` for episode returns): ``CnnPolicy`` on
pixels, ``MlpPolicy`` on the state vector, ``MultiInputPolicy`` on ``"dict"`` (``policy: auto``). Like the
analytic-gradient trainer it is a plain function that writes no files: a callback hands one metrics row per
update (PPO: per rollout) or every ``log_every`` steps (SAC) — ``timesteps``, ``rollout/ep_rew_mean``,
``rollout/ep_len_mean``, ``time/fps`` and the ``train/*`` values of that update — plus ``eval/*`` rows every
``eval_every`` steps (the one :func:`~spnets_gym.policies.evaluate.evaluate`, quick variation set) to
``on_metrics``, and the training state every ``checkpoint_every`` steps to ``on_checkpoint``; the train job
(:mod:`spnets_gym.jobs.train`) writes them into the run folder (``checkpoints/latest.pt``, and SB3's
``checkpoints/model.zip`` for :meth:`SB3Policy.load`).

:class:`SB3Policy` loads a saved model as a :class:`~spnets_gym.policies.base.Policy` (SB3 models take the
env's observations as they are), so ``evaluate`` and ``train.py evaluate --run`` run it.

Exact resume: training from a state continues the run that made it step for step, to the same parameters
and metric rows as an uninterrupted run with the same seed (tested). A state holds SB3's ``model.zip`` as
bytes (networks, optimisers, ``num_timesteps``, ``_episode_num``, ``_last_obs``, ``_last_episode_starts``, the
episode-info buffers), SAC's replay buffer as bytes, the batched env mid-episode
(:func:`~spnets_gym.envs.sb3.vec_env_state_dict`: scene state, each copy's RNG, ``VecMonitor``'s running
returns), the random streams SB3 draws from (torch — action sampling —, NumPy's global generator — minibatch
and replay sampling —, Python's, the action space's — SAC's warm-up actions) and the callback's counters.
States are taken only where nothing is half done: at the end of an update, after SB3's ``train()`` — for PPO
after the update on a rollout, for SAC after the gradient steps that follow each ``train_freq`` collection —
and before the next collection starts (the callback's ``on_rollout_start``, and ``on_training_end`` for the
last update). Not from ``on_step``: there SB3 has not yet stored the transition nor moved ``_last_obs`` on
(SAC), or is halfway through a rollout (PPO). ``should_stop`` is asked at the same points (the job's deferred
Ctrl-C: for PPO up to one rollout and its update later). ``state=`` reloads everything and learns the
remaining steps with ``reset_num_timesteps=False`` and the saved ``_last_obs``, so SB3 does not reset the env.
A resumed run may raise ``total_timesteps`` and change when rows, evaluations and checkpoints are written
(:data:`RESUME_MAY_CHANGE`); the train job refuses any other changed setting by name.
"""

from __future__ import annotations

import contextlib
import io
import logging
import random
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

try:
    from stable_baselines3.common.callbacks import BaseCallback
except ImportError:  # pragma: no cover - without the sb3 extra the configs still load; train_sb3 says what is missing
    BaseCallback = object  # type: ignore[assignment,misc]

from spnets_gym.config import require_integers, require_numbers
from spnets_gym.envs.spec import EnvSpec
from spnets_gym.policies.base import Policy, TrainingDiverged
from spnets_gym.registry import variation_set
from spnets_gym.scenes.base import SceneState

__all__ = ["PPOConfig", "SACConfig", "SB3Policy", "train_sb3", "model_file_bytes", "RESUME_MAY_CHANGE",
           "policy_class_name", "random_state", "set_random_state"]

logger = logging.getLogger(__name__)
#: Trainer config fields a resumed run may change: the budget and when rows, evaluations and checkpoints are
#: written (none of them changes the training itself).
RESUME_MAY_CHANGE = ("total_timesteps", "checkpoint_every", "eval_every", "eval_steps", "log_every")

PolicyName = Literal["auto", "CnnPolicy", "MlpPolicy", "MultiInputPolicy"]


@dataclass(frozen=True)
class PPOConfig:
    """PPO settings (SB3 names; the rollout is ``n_steps × num_envs`` transitions).

    Attributes:
        total_timesteps: env steps in all (summed over the copies).
        num_envs: copies in the batched env.
        n_steps: steps per copy per rollout.
        batch_size: minibatch size.
        n_epochs: passes over each rollout.
        learning_rate: Adam's step size.
        gamma: discount.
        gae_lambda: GAE λ.
        clip_range: PPO's clip ε.
        ent_coef: entropy bonus.
        policy: SB3 policy class name (``auto``: CnnPolicy on pixels, MlpPolicy on state, MultiInputPolicy on dict).
        checkpoint_every: save the model every this many env steps (and at the end).
        eval_every: evaluate (quick variation set) every this many env steps (``None``: only at the end).
        eval_steps: step limit of those evaluations.
        seed: SB3's seed (network, sampling) and the env's.
    """

    total_timesteps: int = 100_000
    num_envs: int = 8
    n_steps: int = 64
    batch_size: int = 64
    n_epochs: int = 10
    learning_rate: float = 3e-4
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_range: float = 0.2
    ent_coef: float = 0.0
    policy: PolicyName = "auto"
    checkpoint_every: int = 10_000
    eval_every: int | None = None
    eval_steps: int = 30
    seed: int = 0

    #: The algorithm's name on the command line.
    algorithm = "ppo"

    def __post_init__(self) -> None:
        require_integers(self, ("total_timesteps", "num_envs", "n_steps", "batch_size", "n_epochs", "checkpoint_every",
                                "eval_steps"), minimum=1)
        require_integers(self, ("eval_every",), minimum=1, allow_none=True)
        require_numbers(self, ("learning_rate", "clip_range"), minimum=0.0, strict=True)
        require_numbers(self, ("gamma", "gae_lambda", "ent_coef"), minimum=0.0)


@dataclass(frozen=True)
class SACConfig:
    """SAC settings (SB3 names).

    Attributes:
        total_timesteps: env steps in all (summed over the copies).
        num_envs: copies in the batched env.
        learning_rate: Adam's step size.
        buffer_size: replay buffer transitions (an image is 19 kB: keep it modest with pixels).
        learning_starts: steps before the first update.
        batch_size: minibatch size.
        train_freq: env steps (per copy) between updates.
        gradient_steps: updates each time.
        gamma: discount.
        tau: target-network averaging.
        policy: SB3 policy class name (``auto`` as for PPO).
        log_every: write a metrics row every this many env steps.
        checkpoint_every: save the model every this many env steps (and at the end).
        eval_every: evaluate (quick variation set) every this many env steps (``None``: only at the end).
        eval_steps: step limit of those evaluations.
        seed: SB3's seed and the env's.
    """

    total_timesteps: int = 100_000
    num_envs: int = 4
    learning_rate: float = 3e-4
    buffer_size: int = 20_000
    learning_starts: int = 100
    batch_size: int = 64
    train_freq: int = 1
    gradient_steps: int = 1
    gamma: float = 0.99
    tau: float = 0.005
    policy: PolicyName = "auto"
    log_every: int = 100
    checkpoint_every: int = 10_000
    eval_every: int | None = None
    eval_steps: int = 30
    seed: int = 0

    algorithm = "sac"

    def __post_init__(self) -> None:
        require_integers(self, ("total_timesteps", "num_envs", "buffer_size", "batch_size", "train_freq",
                                "gradient_steps", "log_every", "checkpoint_every", "eval_steps"), minimum=1)
        require_integers(self, ("learning_starts",), minimum=0)
        require_integers(self, ("eval_every",), minimum=1, allow_none=True)
        require_numbers(self, ("learning_rate", "tau"), minimum=0.0, strict=True)
        require_numbers(self, ("gamma",), minimum=0.0)


def policy_class_name(policy: str, obs_mode: str) -> str:
    """The SB3 policy class for ``obs_mode`` (``policy="auto"``), else ``policy``."""
    if policy != "auto":
        return policy
    return {"pixels": "CnnPolicy", "state": "MlpPolicy", "dict": "MultiInputPolicy"}[obs_mode]


def _algorithm_class(name: str) -> type:
    from stable_baselines3 import PPO, SAC

    return {"ppo": PPO, "sac": SAC}[name]


class SB3Policy(Policy):
    """A Stable-Baselines3 model as a :class:`Policy` (deterministic actions; the state is ignored).

    Args:
        model: a trained ``PPO`` / ``SAC`` model.
        name: the policy's name in tables.
    """

    def __init__(self, model: Any, *, name: str = "sb3") -> None:
        self.model = model
        self.name = name

    @classmethod
    def load(cls, path: str | Path, algorithm: str, *, device: str = "cpu") -> SB3Policy:
        """Load a model saved by :func:`train_sb3` (``checkpoints/model.zip``) for ``algorithm`` (``ppo``/``sac``)."""
        if algorithm not in ("ppo", "sac"):
            raise ValueError(f"SB3Policy.load: algorithm must be 'ppo' or 'sac', got {algorithm!r}")
        if not Path(path).is_file():
            raise FileNotFoundError(f"no saved SB3 model at {path}")
        return cls(_algorithm_class(algorithm).load(str(path), device=device), name=algorithm)

    def act(self, observation: Any, state: SceneState) -> np.ndarray:
        actions, _ = self.model.predict(observation, deterministic=True)
        return np.clip(np.asarray(actions, dtype=np.float32).reshape(state.batch_size, -1), -1.0, 1.0)


def random_state(device: torch.device | str = "cpu") -> dict[str, Any]:
    """The global random streams SB3 draws from: torch's (and ``device``'s if CUDA), NumPy's and Python's.

    A mapping of tensors, numbers and tuples (``torch.load(..., weights_only=True)`` reads it back) for
    :func:`set_random_state`.
    """
    name, keys, position, has_gauss, cached = np.random.get_state()
    state: dict[str, Any] = {"torch": torch.get_rng_state(),
                             "numpy": {"name": name, "keys": torch.from_numpy(keys.astype(np.int64)),
                                       "position": int(position), "has_gauss": int(has_gauss),
                                       "cached_gaussian": float(cached)},
                             "python": random.getstate()}
    if torch.device(device).type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state(torch.device(device))
    return state


def set_random_state(state: Mapping[str, Any], device: torch.device | str = "cpu") -> None:
    """Restore the streams of :func:`random_state` (CUDA's only where it was saved and ``device`` is CUDA)."""
    torch.set_rng_state(state["torch"])
    numpy = state["numpy"]
    np.random.set_state((numpy["name"], numpy["keys"].numpy().astype(np.uint32), numpy["position"],
                         numpy["has_gauss"], numpy["cached_gaussian"]))
    python = state["python"]
    random.setstate((python[0], tuple(python[1]), python[2]))
    if "cuda" in state and torch.device(device).type == "cuda":
        torch.cuda.set_rng_state(state["cuda"], torch.device(device))


@contextlib.contextmanager
def _kept_random_state(device: torch.device | str = "cpu") -> Iterator[None]:
    """Leave the global random streams as they were on entry (SB3 seeds and draws from them)."""
    saved = random_state(device)
    try:
        yield
    finally:
        set_random_state(saved, device)


class _StopTraining(Exception):
    """Raised by the callback at an update's end when ``should_stop`` says so; ends ``model.learn``."""


class _Buffer(io.BytesIO):
    """An in-memory file that SB3 may close after writing (its ``close`` keeps the bytes)."""

    def close(self) -> None:  # SB3's save_to_pkl closes what it writes
        pass


def _to_bytes_tensor(data: bytes) -> torch.Tensor:
    """``data`` as a uint8 tensor (what ``torch.load(weights_only=True)`` reads back)."""
    return torch.frombuffer(bytearray(data), dtype=torch.uint8).clone()


def model_file_bytes(state: Mapping[str, Any]) -> bytes:
    """The SB3 ``model.zip`` held in a training state of :func:`train_sb3` (to write it as a file)."""
    return state["model"].numpy().tobytes()


class _TrainingCallback(BaseCallback):
    """Reports SB3's progress through the trainer's hooks: metric rows, checkpoints, evaluations, a stop, a bar.

    Rows, evaluations and checkpoints happen at the end of an update (``on_rollout_start`` of the next
    collection, and ``on_training_end``): the points from which a resumed run is exact (module docstring).

    Args:
        config: the trainer config (its ``checkpoint_every``, ``eval_every``, ``eval_steps``; SAC's ``log_every``).
        env_spec: the environment (for the periodic evaluations).
        device: torch device of the evaluation's simulation.
        progress: show a tqdm bar.
        on_metrics, on_checkpoint, should_stop: :func:`train_sb3`'s hooks.
    """

    def __init__(self, config: PPOConfig | SACConfig, env_spec: EnvSpec, *, device: str = "cpu",
                 progress: bool = False, on_metrics: Callable[[dict[str, Any]], None] | None = None,
                 on_checkpoint: Callable[[dict[str, Any]], None] | None = None,
                 should_stop: Callable[[], bool] | None = None) -> None:
        super().__init__(verbose=0)
        self.config, self.env_spec, self.device, self.progress = config, env_spec, device, progress
        self.on_metrics, self.on_checkpoint, self.should_stop = on_metrics, on_checkpoint, should_stop
        self.rows: list[dict[str, Any]] = []
        self._bar: Any = None
        self._last_log = self._last_checkpoint = self._last_eval = 0
        self._restored = False
        self._start_time = time.perf_counter()
        self._start_steps = 0
        self._eval_task: Any = None
        #: The state at the update's end where training stopped (``should_stop``).
        self.stopped_state: dict[str, Any] | None = None

    def state_dict(self) -> dict[str, int]:
        """The step counts of the last row, evaluation and checkpoint (they decide when the next ones come)."""
        return {"last_log": self._last_log, "last_eval": self._last_eval, "last_checkpoint": self._last_checkpoint}

    def load_state_dict(self, state: Mapping[str, int]) -> None:
        """Go on from :meth:`state_dict`'s counters (a resumed run) instead of starting them at the current step."""
        self._last_log, self._last_eval = int(state["last_log"]), int(state["last_eval"])
        self._last_checkpoint = int(state["last_checkpoint"])
        self._restored = True

    def _on_training_start(self) -> None:
        from tqdm import tqdm

        steps = self.model.num_timesteps
        if not self._restored:
            self._last_log = self._last_checkpoint = self._last_eval = steps
        self._start_steps = steps
        self._start_time = time.perf_counter()
        self._bar = tqdm(total=self.config.total_timesteps, initial=steps, desc=self.config.algorithm,
                         disable=not self.progress)

    def _on_step(self) -> bool:
        self._bar.update(self.training_env.num_envs)
        return True

    def _on_rollout_start(self) -> None:
        self._update_done()

    def _on_training_end(self) -> None:
        self._update_done(final=True)

    def close(self) -> None:
        """Close the progress bar (idempotent; ``train_sb3`` calls it however training ended)."""
        if self._bar is not None:
            self._bar.close()

    def _emit(self, row: dict[str, Any]) -> None:
        self.rows.append(row)
        if self.on_metrics is not None:
            self.on_metrics(row)

    def _check_finite(self) -> None:
        """Raise :class:`TrainingDiverged` if the last update left a non-finite parameter or loss (before it is
        logged, evaluated or saved: the last checkpoint stays the last finite one)."""
        bad = _non_finite(self.model)
        if bad:
            raise _diverged(self.model, self.config, bad)

    def _update_done(self, *, final: bool = False) -> None:
        """At the end of an update: the row, the evaluation and the checkpoint that are due, in this order."""
        self._check_finite()
        steps = self.model.num_timesteps
        if steps > self._last_log and (isinstance(self.config, PPOConfig)
                                       or steps - self._last_log >= self.config.log_every):
            self._log_row()
        if self.config.eval_every is not None and steps - self._last_eval >= self.config.eval_every:
            self.evaluate_now()
        if final:
            self._last_checkpoint = steps  # the returned state is this checkpoint
            return
        if self.should_stop is not None and self.should_stop():
            self._last_checkpoint = steps
            self.stopped_state = self.snapshot()
            raise _StopTraining
        if steps - self._last_checkpoint >= self.config.checkpoint_every:
            self._last_checkpoint = steps
            if self.on_checkpoint is not None:
                self.on_checkpoint(self.snapshot())

    def _log_row(self) -> None:
        from stable_baselines3.common.utils import safe_mean

        self._last_log = self.model.num_timesteps
        episodes = self.model.ep_info_buffer
        elapsed = max(time.perf_counter() - self._start_time, 1e-9)
        row: dict[str, Any] = {"timesteps": self.model.num_timesteps,
                               "rollout/ep_rew_mean": safe_mean([e["r"] for e in episodes]) if episodes else None,
                               "rollout/ep_len_mean": safe_mean([e["l"] for e in episodes]) if episodes else None,
                               "rollout/episodes": len(episodes),
                               "time/fps": (self.model.num_timesteps - self._start_steps) / elapsed}
        for key, value in self.model.logger.name_to_value.items():
            if key.startswith("train/") and isinstance(value, (int, float, np.floating, np.integer)):
                row[key] = float(value)
        self._emit(row)
        if row["rollout/ep_rew_mean"] is not None:
            self._bar.set_postfix(ep_rew_mean=f"{row['rollout/ep_rew_mean']:.4g}")

    def snapshot(self) -> dict[str, Any]:
        """The training state now (exact only at the end of an update, where the callback takes it).

        ``model`` (SB3's ``model.zip`` as uint8 bytes: networks, optimisers, ``num_timesteps``, ``_last_obs``,
        ...), SAC's ``replay_buffer`` (pickled, as bytes), the batched env mid-episode, the random streams, the
        action space's generator and the callback's counters: plain data and tensors, for ``torch.save``.
        """
        from spnets_gym.envs.sb3 import vec_env_state_dict

        model = self.model
        archive = _Buffer()
        model.save(archive)
        state: dict[str, Any] = {"algorithm": self.config.algorithm, "timesteps": model.num_timesteps,
                                 "model": _to_bytes_tensor(archive.getvalue()),
                                 "env": vec_env_state_dict(model.get_env()),
                                 "random": random_state(model.device),
                                 "action_space": model.action_space.np_random.bit_generator.state,
                                 "callback": self.state_dict()}
        if isinstance(self.config, SACConfig):
            buffer = _Buffer()
            model.save_replay_buffer(buffer)
            state["replay_buffer"] = _to_bytes_tensor(buffer.getvalue())
        return state

    def evaluate_now(self) -> dict[str, Any]:
        """Evaluate the current model on the quick variation set; emit an ``eval/*`` row; return the summary.

        The global random streams are left as they were, so evaluating does not change the training.
        """
        from spnets_gym.policies.evaluate import evaluate, summarise

        self._last_eval = self.model.num_timesteps
        with _kept_random_state(self.model.device):
            if self._eval_task is None:
                self._eval_task = self.env_spec.task(device=self.device)
            task = self._eval_task
            result = evaluate(SB3Policy(self.model, name=self.config.algorithm), task,
                              variation_set(task.scene.name, quick=True), max_steps=self.config.eval_steps,
                              video_index=None, progress=False)
        summary = summarise(result)
        self._emit({"timesteps": self.model.num_timesteps,
                    **{f"eval/{k}": v for k, v in summary.items() if isinstance(v, (int, float))}})
        return summary


def _non_finite(model: Any) -> list[str]:
    """The names of the model's non-finite parameters and last ``train/*`` losses."""
    bad = [name for name, p in model.policy.named_parameters() if not bool(torch.isfinite(p).all())]
    for key, value in model.logger.name_to_value.items():
        if key.startswith("train/") and isinstance(value, (int, float, np.floating, np.integer)) and not np.isfinite(value):
            bad.append(key)
    return bad


def _diverged(model: Any, config: PPOConfig | SACConfig, bad: list[str]) -> TrainingDiverged:
    steps = model.num_timesteps
    return TrainingDiverged(f"{config.algorithm} diverged at {steps} steps: non-finite {', '.join(bad[:4])}"
                            f"{' ...' if len(bad) > 4 else ''} after an update (a lower algorithm.learning_rate "
                            f"usually helps)", steps=steps)


def _restore(model: Any, saved: Mapping[str, Any]) -> None:
    """Put the rest of a training state back into a loaded model: its env, random streams and (SAC) replay buffer."""
    from spnets_gym.envs.sb3 import load_vec_env_state_dict

    if "replay_buffer" in saved:
        model.load_replay_buffer(io.BytesIO(saved["replay_buffer"].numpy().tobytes()))
    observations = load_vec_env_state_dict(model.get_env(), saved["env"])
    if not _same_observations(observations, model._last_obs):
        raise ValueError("the env's last observations in the training state are not the saved model's _last_obs")
    # The env's own arrays rather than model.zip's unpickled copy: the same values in the memory layout that
    # the uninterrupted run computes on (a strided CNN input picks another kernel that rounds differently).
    model._last_obs = observations
    # After SB3's load, which reseeded every stream (set_random_seed) and drew the new networks' weights.
    set_random_state(saved["random"], model.device)
    model.action_space.np_random.bit_generator.state = saved["action_space"]


def _same_observations(a: Any, b: Any) -> bool:
    """Whether two observation batches (arrays, or dicts of them) hold the same values."""
    if isinstance(a, dict) or isinstance(b, dict):
        return (isinstance(a, dict) and isinstance(b, dict) and a.keys() == b.keys()
                and all(np.array_equal(a[k], b[k]) for k in a))
    return np.array_equal(a, b)


def train_sb3(env_spec: EnvSpec, config: PPOConfig | SACConfig, *, state: Mapping[str, Any] | None = None,
              device: str = "cpu", progress: bool = False, tensorboard_log: str | Path | None = None,
              on_metrics: Callable[[dict[str, Any]], None] | None = None,
              on_checkpoint: Callable[[dict[str, Any]], None] | None = None,
              should_stop: Callable[[], bool] | None = None,
              ) -> tuple[SB3Policy, dict[str, Any], list[dict[str, Any]]]:
    """Train PPO or SAC (by the type of ``config``) on ``env_spec``'s batched env (a plain function: no files).

    The global random streams (torch, NumPy, Python) are left as they were.

    Args:
        env_spec: the environment (scene preset, overrides, observation mode).
        config: :class:`PPOConfig` or :class:`SACConfig`.
        state: a training state this function returned or passed to ``on_checkpoint`` (``None``: start
            afresh); training goes on from it step for step (module docstring).
        device: torch device of SB3's networks and of the simulation.
        progress: show a tqdm bar.
        tensorboard_log: SB3's TensorBoard folder (``None``: no events).
        on_metrics: called with each metrics row as it is made.
        on_checkpoint: called with the training state every ``checkpoint_every`` steps (at an update's end).
        should_stop: asked at every update's end; ``True`` ends training there (a deferred Ctrl-C).

    Returns:
        ``(policy, state, rows)``: the :class:`SB3Policy`, the training state at the end (see
        :meth:`_TrainingCallback.snapshot`; :func:`model_file_bytes` gives its ``model.zip``) and the metrics
        rows of this call.

    Raises:
        ValueError: ``state`` is another algorithm's.
        TrainingDiverged: an update made the networks or losses non-finite (the states handed to
            ``on_checkpoint`` before it are finite).
    """
    from gymnasium.vector import AutoresetMode

    if BaseCallback is object:  # pragma: no cover
        raise ImportError("train_sb3 needs Stable-Baselines3: pip install spnets-gym[sb3]")
    from stable_baselines3.common.vec_env import VecMonitor

    from spnets_gym.envs.sb3 import SB3VecEnv

    if not isinstance(config, (PPOConfig, SACConfig)):
        raise ValueError(f"train_sb3 needs a PPOConfig or SACConfig, got {type(config).__name__}")
    if state is not None and state.get("algorithm") != config.algorithm:
        raise ValueError(f"train_sb3: the state is {state.get('algorithm')!r}'s, not {config.algorithm!r}'s")
    venv = VecMonitor(SB3VecEnv(env_spec.make_vector_env(config.num_envs, autoreset_mode=AutoresetMode.DISABLED,
                                                         device=device)))
    venv.seed(config.seed)
    algorithm = _algorithm_class(config.algorithm)
    model: Any = None
    callback = _TrainingCallback(config, env_spec, device=device, progress=progress, on_metrics=on_metrics,
                                 on_checkpoint=on_checkpoint, should_stop=should_stop)
    try:
        with _kept_random_state(device):
            if state is not None:
                # force_reset=False keeps the saved _last_obs, so learn() continues the episodes instead of resetting.
                model = algorithm.load(io.BytesIO(model_file_bytes(state)), env=venv, device=device, force_reset=False,
                                       tensorboard_log=None if tensorboard_log is None else str(tensorboard_log))
                _restore(model, state)
                logger.info("resuming %s from %d steps", config.algorithm, model.num_timesteps)
            else:
                common = dict(learning_rate=config.learning_rate, gamma=config.gamma, batch_size=config.batch_size,
                              seed=config.seed, device=device, verbose=0,
                              tensorboard_log=None if tensorboard_log is None else str(tensorboard_log))
                if isinstance(config, PPOConfig):
                    extra = dict(n_steps=config.n_steps, n_epochs=config.n_epochs, gae_lambda=config.gae_lambda,
                                 clip_range=config.clip_range, ent_coef=config.ent_coef)
                else:
                    extra = dict(buffer_size=config.buffer_size, learning_starts=config.learning_starts,
                                 train_freq=config.train_freq, gradient_steps=config.gradient_steps, tau=config.tau)
                model = algorithm(policy_class_name(config.policy, env_spec.obs_mode), venv, **common, **extra)
            if tensorboard_log is None:  # else SB3 makes an empty SB3-<time> folder in the temp dir at every learn()
                from stable_baselines3.common.logger import Logger

                model.set_logger(Logger(folder=None, output_formats=[]))
            logger.info("%s on %s (%s observations, %d copies): %d steps", config.algorithm, env_spec.scene,
                        env_spec.obs_mode, config.num_envs, config.total_timesteps)
            callback.init_callback(model)
            if state is not None:
                callback.load_state_dict(state["callback"])
            remaining = config.total_timesteps - model.num_timesteps
            final: dict[str, Any] | None = None
            if remaining > 0:
                try:
                    model.learn(remaining, callback=callback, reset_num_timesteps=state is None,
                                tb_log_name=config.algorithm)
                except _StopTraining:
                    final = callback.stopped_state
                    logger.warning("stopping at %d steps as asked", model.num_timesteps)
                except (ValueError, RuntimeError) as error:  # e.g. torch's Normal(loc=nan) inside SB3's train()
                    bad = _non_finite(model)
                    if not bad:
                        raise
                    raise _diverged(model, config, bad) from error
            if final is None:
                final = callback.snapshot()
    finally:
        callback.close()
        venv.close()
    return SB3Policy(model, name=config.algorithm), final, callback.rows
