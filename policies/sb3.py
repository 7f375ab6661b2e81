"""Stable-Baselines3 PPO and SAC on the registered envs, through the batched adapter (one SPNet call per step).

:func:`train_sb3` trains ``PPO`` or ``SAC`` (chosen by the config's type, :class:`PPOConfig` or
:class:`SACConfig`) on :meth:`EnvSpec.make_vector_env`'s batched env wrapped in
:class:`~spnets_gym.envs.sb3.SB3VecEnv` (and SB3's ``VecMonitor`` for episode returns): ``CnnPolicy`` on
pixels, ``MlpPolicy`` on the state vector, ``MultiInputPolicy`` on ``"dict"`` (``policy: auto``). A callback
(:class:`RunDirCallback`) writes one metrics row per rollout (PPO) or every ``log_every`` steps (SAC) —
``timesteps``, ``rollout/ep_rew_mean``, ``rollout/ep_len_mean``, ``time/fps`` and SB3's ``train/*``
values — plus ``eval/*`` rows every ``eval_every`` steps (the one :func:`~spnets_gym.policies.evaluate.evaluate`,
quick variation set), shows a tqdm bar with the mean episode return, and saves the model to
``checkpoints/model.zip`` every ``checkpoint_every`` steps and at the end. SB3's TensorBoard events go to
``tensorboard/`` when the ``tensorboard`` package is installed (``pip install spnets-gym[tensorboard]``).

:class:`SB3Policy` loads a saved model as a :class:`~spnets_gym.policies.base.Policy` (SB3 models take the
env's observations as they are), so ``evaluate`` and ``train.py evaluate --run`` run it.

Resuming (``--resume``) loads ``checkpoints/model.zip`` and learns the remaining steps
(``reset_num_timesteps=False``); SAC's replay buffer is saved beside the model
(``checkpoints/replay_buffer.pkl``) and reloaded. A resumed run starts new episodes (the envs are not
saved mid-episode), so it is not step for step the uninterrupted run.
"""

from __future__ import annotations

import importlib.util
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

try:
    from stable_baselines3.common.callbacks import BaseCallback
except ImportError:  # pragma: no cover - without the sb3 extra the configs still load; train_sb3 says what is missing
    BaseCallback = object  # type: ignore[assignment,misc]

from spnets_gym.config import require_numbers
from spnets_gym.envs.spec import EnvSpec
from spnets_gym.policies.base import Policy
from spnets_gym.scenes.base import SceneState

__all__ = ["PPOConfig", "SACConfig", "SB3Policy", "RunDirCallback", "train_sb3", "MODEL_FILE", "policy_class_name"]

#: The saved model inside a run folder.
MODEL_FILE = "checkpoints/model.zip"
#: SAC's replay buffer, saved with the model.
REPLAY_BUFFER_FILE = "checkpoints/replay_buffer.pkl"

PolicyName = Literal["auto", "CnnPolicy", "MlpPolicy", "MultiInputPolicy"]


def _positive_ints(config: Any, names: tuple[str, ...]) -> None:
    for name in names:
        value = getattr(config, name)
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{type(config).__name__}.{name} must be an integer >= 1, got {value!r}")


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
        _positive_ints(self, ("total_timesteps", "num_envs", "n_steps", "batch_size", "n_epochs", "checkpoint_every",
                              "eval_steps"))
        if self.eval_every is not None:
            _positive_ints(self, ("eval_every",))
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
        _positive_ints(self, ("total_timesteps", "num_envs", "buffer_size", "batch_size", "train_freq",
                              "gradient_steps", "log_every", "checkpoint_every", "eval_steps"))
        if isinstance(self.learning_starts, bool) or not isinstance(self.learning_starts, int) or self.learning_starts < 0:
            raise ValueError(f"SACConfig.learning_starts must be an integer >= 0, got {self.learning_starts!r}")
        if self.eval_every is not None:
            _positive_ints(self, ("eval_every",))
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


class RunDirCallback(BaseCallback):
    """Writes SB3's progress into a :class:`~spnets_gym.runs.RunDir`: metric rows, checkpoints, evaluations, a bar.

    Args:
        run: the run folder.
        config: the trainer config (its ``checkpoint_every``, ``eval_every``, ``eval_steps``; SAC's ``log_every``).
        env_spec: the environment (for the periodic evaluations).
        device: torch device of the evaluation's simulation.
        progress: show a tqdm bar.
    """

    def __init__(self, run: Any, config: PPOConfig | SACConfig, env_spec: EnvSpec, *, device: str = "cpu",
                 progress: bool = True) -> None:
        super().__init__(verbose=0)
        self.run, self.config, self.env_spec, self.device, self.progress = run, config, env_spec, device, progress
        self._bar: Any = None
        self._last_log = self._last_checkpoint = self._last_eval = 0
        self._start_time = time.perf_counter()
        self._start_steps = 0
        self._eval_task: Any = None

    def _on_training_start(self) -> None:
        from tqdm import tqdm

        self._start_steps = self._last_log = self._last_checkpoint = self._last_eval = self.num_timesteps
        self._start_time = time.perf_counter()
        self._bar = tqdm(total=self.config.total_timesteps, initial=self.num_timesteps,
                         desc=self.config.algorithm, disable=not self.progress)

    def _on_step(self) -> bool:
        self._bar.update(self.training_env.num_envs)
        steps = self.num_timesteps
        if isinstance(self.config, SACConfig) and steps - self._last_log >= self.config.log_every:
            self._log_row()
        if steps - self._last_checkpoint >= self.config.checkpoint_every:
            self.save()
        if self.config.eval_every is not None and steps - self._last_eval >= self.config.eval_every:
            self.evaluate_now()
        return True

    def _on_rollout_end(self) -> None:
        if isinstance(self.config, PPOConfig):
            self._log_row()

    def _on_training_end(self) -> None:
        if self._bar is not None:
            self._bar.close()

    def _log_row(self) -> None:
        from stable_baselines3.common.utils import safe_mean

        self._last_log = self.num_timesteps
        episodes = self.model.ep_info_buffer
        elapsed = max(time.perf_counter() - self._start_time, 1e-9)
        row: dict[str, Any] = {"timesteps": self.num_timesteps,
                               "rollout/ep_rew_mean": safe_mean([e["r"] for e in episodes]) if episodes else None,
                               "rollout/ep_len_mean": safe_mean([e["l"] for e in episodes]) if episodes else None,
                               "rollout/episodes": len(episodes),
                               "time/fps": (self.num_timesteps - self._start_steps) / elapsed}
        for key, value in self.model.logger.name_to_value.items():
            if key.startswith("train/") and isinstance(value, (int, float, np.floating, np.integer)):
                row[key] = float(value)
        self.run.log_metrics(row)
        if row["rollout/ep_rew_mean"] is not None:
            self._bar.set_postfix(ep_rew_mean=f"{row['rollout/ep_rew_mean']:.4g}")

    def save(self) -> Path:
        """Save the model to ``checkpoints/model.zip`` with the metric row count beside it."""
        self._last_checkpoint = self.num_timesteps
        path = self.run.path / MODEL_FILE
        path.parent.mkdir(parents=True, exist_ok=True)
        self.model.save(str(path))
        if isinstance(self.config, SACConfig):
            self.model.save_replay_buffer(str(self.run.path / REPLAY_BUFFER_FILE))
        self.run.write_json("checkpoints/model.json", {"timesteps": self.num_timesteps,
                                                       "metrics_rows": self.run.row_count(),
                                                       "algorithm": self.config.algorithm})
        return path

    def evaluate_now(self) -> dict[str, Any]:
        """Evaluate the current model on the quick variation set; log an ``eval/*`` row; return the summary."""
        from spnets_gym.policies.evaluate import evaluate, paper_variations, summarise

        self._last_eval = self.num_timesteps
        if self._eval_task is None:
            self._eval_task = self.env_spec.task(device=self.device)
        task = self._eval_task
        result = evaluate(SB3Policy(self.model, name=self.config.algorithm), task,
                          paper_variations(task.scene.name, quick=True), max_steps=self.config.eval_steps,
                          video_index=None, progress=False)
        summary = summarise(result)
        self.run.log_metrics({"timesteps": self.num_timesteps,
                              **{f"eval/{k}": v for k, v in summary.items() if isinstance(v, (int, float))}})
        return summary


def train_sb3(env_spec: EnvSpec, config: PPOConfig | SACConfig, run: Any, *, device: str = "cpu",
              progress: bool = True) -> tuple[SB3Policy, list[dict[str, Any]]]:
    """Train PPO or SAC (by the type of ``config``) on ``env_spec``'s batched env; return ``(policy, metrics rows)``.

    Args:
        env_spec: the environment (scene preset, overrides, observation mode).
        config: :class:`PPOConfig` or :class:`SACConfig`.
        run: the :class:`~spnets_gym.runs.RunDir`; a reopened run (``RunDir.open``) with a saved model resumes.
        device: torch device of SB3's networks and of the simulation.
        progress: show a tqdm bar.
    """
    from gymnasium.vector import AutoresetMode

    if BaseCallback is object:  # pragma: no cover
        raise ImportError("train_sb3 needs Stable-Baselines3: pip install spnets-gym[sb3]")
    from stable_baselines3.common.vec_env import VecMonitor

    from spnets_gym.envs.sb3 import SB3VecEnv

    if not isinstance(config, (PPOConfig, SACConfig)):
        raise ValueError(f"train_sb3 needs a PPOConfig or SACConfig, got {type(config).__name__}")
    venv = VecMonitor(SB3VecEnv(env_spec.make_vector_env(config.num_envs, autoreset_mode=AutoresetMode.DISABLED,
                                                         device=device)))
    venv.seed(config.seed)
    algorithm = _algorithm_class(config.algorithm)
    model_path = run.path / MODEL_FILE
    tensorboard = str(run.subdir("tensorboard")) if importlib.util.find_spec("tensorboard") else None
    if run.resumed and model_path.is_file():
        model = algorithm.load(str(model_path), env=venv, device=device)
        buffer_path = run.path / REPLAY_BUFFER_FILE
        if isinstance(config, SACConfig) and buffer_path.is_file():
            model.load_replay_buffer(str(buffer_path))
        saved = run.read_json("checkpoints/model.json")
        run.truncate_metrics(int(saved["metrics_rows"]))
        run.logger.info("resuming %s from %d steps", config.algorithm, model.num_timesteps)
    else:
        common = dict(learning_rate=config.learning_rate, gamma=config.gamma, batch_size=config.batch_size,
                      seed=config.seed, device=device, verbose=0, tensorboard_log=tensorboard)
        if isinstance(config, PPOConfig):
            extra = dict(n_steps=config.n_steps, n_epochs=config.n_epochs, gae_lambda=config.gae_lambda,
                         clip_range=config.clip_range, ent_coef=config.ent_coef)
        else:
            extra = dict(buffer_size=config.buffer_size, learning_starts=config.learning_starts,
                         train_freq=config.train_freq, gradient_steps=config.gradient_steps, tau=config.tau)
        model = algorithm(policy_class_name(config.policy, env_spec.obs_mode), venv, **common, **extra)
    run.logger.info("%s on %s (%s observations, %d copies): %d steps", config.algorithm, env_spec.scene,
                    env_spec.obs_mode, config.num_envs, config.total_timesteps)
    callback = RunDirCallback(run, config, env_spec, device=device, progress=progress)
    callback.init_callback(model)
    remaining = config.total_timesteps - model.num_timesteps
    try:
        if remaining > 0:
            with torch.random.fork_rng(devices=[]):
                model.learn(remaining, callback=callback, reset_num_timesteps=not run.resumed,
                            tb_log_name=config.algorithm)
    except KeyboardInterrupt:
        callback.save()
        run.logger.warning("interrupted at %d steps; model and metrics kept", model.num_timesteps)
        raise
    finally:
        venv.close()
    callback.save()
    return SB3Policy(model, name=config.algorithm), run.read_metrics()
