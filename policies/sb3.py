"""Stable-Baselines3 PPO and SAC on the registered envs, through the batched adapter (one SPNet call per step).

:func:`train_sb3` trains ``PPO`` or ``SAC`` (chosen by the config's type, :class:`PPOConfig` or
:class:`SACConfig`) on :meth:`EnvSpec.make_vector_env`'s batched env wrapped in
:class:`~spnets_gym.envs.sb3.SB3VecEnv` (and SB3's ``VecMonitor`` for episode returns): ``CnnPolicy`` on
pixels, ``MlpPolicy`` on the state vector, ``MultiInputPolicy`` on ``"dict"`` (``policy: auto``). A callback
(:class:`RunDirCallback`) writes one metrics row per update (PPO: per rollout) or every ``log_every`` steps
(SAC) — ``timesteps``, ``rollout/ep_rew_mean``, ``rollout/ep_len_mean``, ``time/fps`` and the ``train/*`` values
of that update — plus ``eval/*`` rows every ``eval_every`` steps (the one
:func:`~spnets_gym.policies.evaluate.evaluate`, quick variation set), shows a tqdm bar with the mean episode
return, and checkpoints every ``checkpoint_every`` steps and at the end. SB3's TensorBoard events go to
``tensorboard/`` when the ``tensorboard`` package is installed (``pip install spnets-gym[tensorboard]``).

:class:`SB3Policy` loads a saved model as a :class:`~spnets_gym.policies.base.Policy` (SB3 models take the
env's observations as they are), so ``evaluate`` and ``train.py evaluate --run`` run it.

Checkpoints and ``--resume``: a resumed run continues the interrupted one step for step, to the same
parameters and metric rows as an uninterrupted run with the same seed (tested). A checkpoint is
``checkpoints/model.zip`` (SB3's save: networks, optimisers, ``num_timesteps``, ``_episode_num``, ``_last_obs``,
``_last_episode_starts``, the episode-info buffers), SAC's replay buffer ``checkpoints/replay_buffer.pkl``, and
``checkpoints/latest.pt`` (the run folder's trainer state): the batched env mid-episode
(:func:`~spnets_gym.envs.sb3.vec_env_state_dict`: scene state, each copy's RNG, ``VecMonitor``'s running
returns), the random streams SB3 draws from (torch — action sampling —, NumPy's global generator — minibatch
and replay sampling —, Python's, the action space's — SAC's warm-up actions), the callback's counters, the
metric row count and the config. Checkpoints are taken only where nothing is half done: at the end of an
update, after SB3's ``train()`` — for PPO after the update on a rollout, for SAC after the gradient steps
that follow each ``train_freq`` collection — and before the next collection starts (the callback's
``on_rollout_start``, and ``on_training_end`` for the last update). Not from ``on_step``: there SB3 has not
yet stored the transition nor moved ``_last_obs`` on (SAC), or is halfway through a rollout (PPO).

Ctrl-C asks the run to stop at the next such point: it checkpoints there and raises ``KeyboardInterrupt``
(for PPO up to one rollout and its update later). A second Ctrl-C stops at once, keeping the last
checkpoint and its metric rows (the rows after it are dropped on resume). ``--resume`` reloads everything
and learns the remaining steps with ``reset_num_timesteps=False`` and the saved ``_last_obs``, so SB3 does not
reset the env. It may raise ``total_timesteps`` and change when rows, evaluations and checkpoints are
written (:data:`RESUME_MAY_CHANGE`); any other changed setting is a :class:`~spnets_gym.config.ConfigError`
naming it (SB3 would keep the saved hyperparameters and the env would not fit).
"""

from __future__ import annotations

import contextlib
import importlib.util
import random
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

try:
    from stable_baselines3.common.callbacks import BaseCallback
except ImportError:  # pragma: no cover - without the sb3 extra the configs still load; train_sb3 says what is missing
    BaseCallback = object  # type: ignore[assignment,misc]

from spnets_gym.cache import atomic_path
from spnets_gym.config import ConfigError, require_numbers
from spnets_gym.envs.spec import EnvSpec
from spnets_gym.policies.base import Policy
from spnets_gym.policies.resume import check_settings, ctrl_c_stops_at_update_end, run_settings
from spnets_gym.scenes.base import SceneState

__all__ = ["PPOConfig", "SACConfig", "SB3Policy", "RunDirCallback", "train_sb3", "MODEL_FILE", "REPLAY_BUFFER_FILE",
           "RESUME_MAY_CHANGE", "check_resume", "policy_class_name", "random_state", "set_random_state"]

#: The saved model inside a run folder.
MODEL_FILE = "checkpoints/model.zip"
#: SAC's replay buffer, saved with the model.
REPLAY_BUFFER_FILE = "checkpoints/replay_buffer.pkl"
#: Trainer config fields a resumed run may change: the budget and when rows, evaluations and checkpoints are
#: written (none of them changes the training itself).
RESUME_MAY_CHANGE = ("total_timesteps", "checkpoint_every", "eval_every", "eval_steps", "log_every")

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


class RunDirCallback(BaseCallback):
    """Writes SB3's progress into a :class:`~spnets_gym.runs.RunDir`: metric rows, checkpoints, evaluations, a bar.

    Rows, evaluations and checkpoints happen at the end of an update (``on_rollout_start`` of the next
    collection, and ``on_training_end``): the points from which a resumed run is exact (module docstring).

    Args:
        run: the run folder.
        config: the trainer config (its ``checkpoint_every``, ``eval_every``, ``eval_steps``; SAC's ``log_every``).
        env_spec: the environment (for the periodic evaluations and the checkpoint's settings).
        device: torch device of the evaluation's simulation.
        progress: show a tqdm bar.
    """

    def __init__(self, run: Any, config: PPOConfig | SACConfig, env_spec: EnvSpec, *, device: str = "cpu",
                 progress: bool = True) -> None:
        super().__init__(verbose=0)
        self.run, self.config, self.env_spec, self.device, self.progress = run, config, env_spec, device, progress
        self._bar: Any = None
        self._last_log = self._last_checkpoint = self._last_eval = 0
        self._restored = False
        self._checkpointed: int | None = None  # steps of the last checkpoint written or resumed from
        self._start_time = time.perf_counter()
        self._start_steps = 0
        self._eval_task: Any = None
        #: True while :meth:`save` writes the checkpoint (a second Ctrl-C waits for it).
        self.saving = False
        #: Set by Ctrl-C (:meth:`request_stop`): checkpoint and raise ``KeyboardInterrupt`` at the next update's end.
        self.stop_requested = False

    def state_dict(self) -> dict[str, int]:
        """The step counts of the last row, evaluation and checkpoint (they decide when the next ones come)."""
        return {"last_log": self._last_log, "last_eval": self._last_eval, "last_checkpoint": self._last_checkpoint}

    def load_state_dict(self, state: Mapping[str, int]) -> None:
        """Go on from :meth:`state_dict`'s counters (a resumed run) instead of starting them at the current step."""
        self._last_log, self._last_eval = int(state["last_log"]), int(state["last_eval"])
        self._last_checkpoint = int(state["last_checkpoint"])
        self._checkpointed = self._last_checkpoint
        self._restored = True

    def request_stop(self) -> None:
        """Stop at the next update's end, with a checkpoint there (the first Ctrl-C)."""
        self.stop_requested = True
        kept = "no checkpoint yet" if self._checkpointed is None else f"the checkpoint at {self._checkpointed} steps"
        self.run.logger.warning("Ctrl-C: stopping after the current update with a checkpoint (at most one %s); "
                                "Ctrl-C again stops at once and keeps %s",
                                "rollout" if isinstance(self.config, PPOConfig) else "collection", kept)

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

    def _update_done(self, *, final: bool = False) -> None:
        """At the end of an update: the row, the evaluation and the checkpoint that are due, in this order."""
        steps = self.model.num_timesteps
        if steps > self._last_log and (isinstance(self.config, PPOConfig)
                                       or steps - self._last_log >= self.config.log_every):
            self._log_row()
        if self.config.eval_every is not None and steps - self._last_eval >= self.config.eval_every:
            self.evaluate_now()
        if final or self.stop_requested or steps - self._last_checkpoint >= self.config.checkpoint_every:
            self.save()
        if self.stop_requested:
            raise KeyboardInterrupt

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
        self.run.log_metrics(row)
        if row["rollout/ep_rew_mean"] is not None:
            self._bar.set_postfix(ep_rew_mean=f"{row['rollout/ep_rew_mean']:.4g}")

    def save(self) -> Path:
        """Checkpoint: ``model.zip`` (+ SAC's replay buffer), then ``latest.pt`` (module docstring); returns model.zip.

        Each file is written atomically and ``latest.pt`` last, so a resume finds a consistent set (it checks).
        Exact only at the end of an update, where the callback calls it.
        """
        from spnets_gym.envs.sb3 import vec_env_state_dict

        self.saving = True
        try:
            model = self.model
            self._last_checkpoint = model.num_timesteps
            path = self.run.path / MODEL_FILE
            with atomic_path(path, suffix=".zip") as tmp:
                model.save(str(tmp))
            state: dict[str, Any] = {"algorithm": self.config.algorithm, "timesteps": model.num_timesteps,
                                     "metrics_rows": self.run.row_count(),
                                     "settings": run_settings(self.env_spec, self.config, RESUME_MAY_CHANGE),
                                     "env": vec_env_state_dict(model.get_env()),
                                     "random": random_state(model.device),
                                     "action_space": model.action_space.np_random.bit_generator.state,
                                     "callback": self.state_dict()}
            if isinstance(self.config, SACConfig):
                with atomic_path(self.run.path / REPLAY_BUFFER_FILE, suffix=".pkl") as tmp:
                    model.save_replay_buffer(str(tmp))
                state["replay_buffer"] = {"pos": int(model.replay_buffer.pos), "full": bool(model.replay_buffer.full)}
            self.run.save_checkpoint(state)
            self._checkpointed = model.num_timesteps
            return path
        finally:
            self.saving = False

    def evaluate_now(self) -> dict[str, Any]:
        """Evaluate the current model on the quick variation set; log an ``eval/*`` row; return the summary.

        The global random streams are left as they were, so evaluating does not change the training.
        """
        from spnets_gym.policies.evaluate import evaluate, paper_variations, summarise

        self._last_eval = self.model.num_timesteps
        with _kept_random_state(self.model.device):
            if self._eval_task is None:
                self._eval_task = self.env_spec.task(device=self.device)
            task = self._eval_task
            result = evaluate(SB3Policy(self.model, name=self.config.algorithm), task,
                              paper_variations(task.scene.name, quick=True), max_steps=self.config.eval_steps,
                              video_index=None, progress=False)
        summary = summarise(result)
        self.run.log_metrics({"timesteps": self.model.num_timesteps,
                              **{f"eval/{k}": v for k, v in summary.items() if isinstance(v, (int, float))}})
        return summary


def _read_checkpoint(run: Any, env_spec: EnvSpec, config: PPOConfig | SACConfig) -> dict[str, Any] | None:
    """The resumed run's ``latest.pt``, checked against the current settings; ``None`` for a new run or none saved.

    Raises:
        ConfigError: a setting that decides the training differs from the checkpoint's (named), or the
            checkpoint is another algorithm's.
        FileNotFoundError: ``model.zip`` without ``latest.pt`` (a run saved before exact resume) or the reverse.
    """
    if not run.resumed:
        return None
    model_path = run.path / MODEL_FILE
    if not run.has_checkpoint():
        if model_path.is_file():
            raise FileNotFoundError(f"run {run.path} has {MODEL_FILE} but no checkpoints/latest.pt (saved by a "
                                    "version without exact resume); start a new run")
        return None
    saved = run.load_checkpoint()
    if saved.get("algorithm") != config.algorithm:
        raise ConfigError(f"--resume: the checkpoint of {run.path} is {saved.get('algorithm')!r}'s, "
                          f"not {config.algorithm!r}'s")
    if not model_path.is_file():
        raise FileNotFoundError(f"run {run.path} has checkpoints/latest.pt but no {MODEL_FILE}")
    check_settings(saved["settings"], run_settings(env_spec, config, RESUME_MAY_CHANGE), RESUME_MAY_CHANGE, run.path)
    return saved


def check_resume(run: Any, env_spec: EnvSpec, config: PPOConfig | SACConfig) -> None:
    """Raise what :func:`train_sb3` would raise for resuming ``run`` with these settings, before any work.

    Raises:
        ConfigError: a changed setting that decides the training (named), or another algorithm's checkpoint.
        FileNotFoundError: an incomplete checkpoint (``model.zip`` without ``latest.pt`` or the reverse).
    """
    _read_checkpoint(run, env_spec, config)


def _restore(model: Any, saved: Mapping[str, Any], run: Any) -> None:
    """Put the rest of a checkpoint back into a loaded model: its env, random streams and (SAC) replay buffer."""
    from spnets_gym.envs.sb3 import load_vec_env_state_dict

    if model.num_timesteps != saved["timesteps"]:
        raise ValueError(f"run {run.path}: {MODEL_FILE} is at {model.num_timesteps} steps but checkpoints/latest.pt "
                         f"at {saved['timesteps']} (an interrupted save); start a new run")
    if "replay_buffer" in saved:
        model.load_replay_buffer(str(run.path / REPLAY_BUFFER_FILE))
        buffer = {"pos": int(model.replay_buffer.pos), "full": bool(model.replay_buffer.full)}
        if buffer != saved["replay_buffer"]:
            raise ValueError(f"run {run.path}: {REPLAY_BUFFER_FILE} is at {buffer}, checkpoints/latest.pt expects "
                             f"{saved['replay_buffer']} (an interrupted save); start a new run")
    observations = load_vec_env_state_dict(model.get_env(), saved["env"])
    if not _same_observations(observations, model._last_obs):
        raise ValueError(f"run {run.path}: the env's last observations in checkpoints/latest.pt are not the model's "
                         f"_last_obs in {MODEL_FILE} (an interrupted save); start a new run")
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


def train_sb3(env_spec: EnvSpec, config: PPOConfig | SACConfig, run: Any, *, device: str = "cpu",
              progress: bool = True) -> tuple[SB3Policy, list[dict[str, Any]]]:
    """Train PPO or SAC (by the type of ``config``) on ``env_spec``'s batched env; return ``(policy, metrics rows)``.

    The global random streams (torch, NumPy, Python) are left as they were.

    Args:
        env_spec: the environment (scene preset, overrides, observation mode).
        config: :class:`PPOConfig` or :class:`SACConfig`.
        run: the :class:`~spnets_gym.runs.RunDir`; a reopened run (``RunDir.open``) with a checkpoint resumes
            it exactly (module docstring).
        device: torch device of SB3's networks and of the simulation.
        progress: show a tqdm bar.

    Raises:
        ConfigError: resuming with a changed setting that decides the training (named).
        KeyboardInterrupt: Ctrl-C, after the checkpoint (module docstring).
    """
    from gymnasium.vector import AutoresetMode

    if BaseCallback is object:  # pragma: no cover
        raise ImportError("train_sb3 needs Stable-Baselines3: pip install spnets-gym[sb3]")
    from stable_baselines3.common.vec_env import VecMonitor

    from spnets_gym.envs.sb3 import SB3VecEnv

    if not isinstance(config, (PPOConfig, SACConfig)):
        raise ValueError(f"train_sb3 needs a PPOConfig or SACConfig, got {type(config).__name__}")
    saved = _read_checkpoint(run, env_spec, config)  # before the env is built: a changed setting fails fast
    venv = VecMonitor(SB3VecEnv(env_spec.make_vector_env(config.num_envs, autoreset_mode=AutoresetMode.DISABLED,
                                                         device=device)))
    venv.seed(config.seed)
    algorithm = _algorithm_class(config.algorithm)
    tensorboard = str(run.subdir("tensorboard")) if importlib.util.find_spec("tensorboard") else None
    model: Any = None
    callback: RunDirCallback | None = None
    try:
        with _kept_random_state(device):
            if saved is not None:
                # force_reset=False keeps the saved _last_obs, so learn() continues the episodes instead of resetting.
                model = algorithm.load(str(run.path / MODEL_FILE), env=venv, device=device, force_reset=False)
                _restore(model, saved, run)
                run.truncate_metrics(int(saved["metrics_rows"]))
                run.logger.info("resuming %s from %d steps", config.algorithm, model.num_timesteps)
            else:
                if run.resumed:
                    run.truncate_metrics(0)
                    run.logger.info("no checkpoint to resume from: %s starts over", config.algorithm)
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
            if saved is not None:
                callback.load_state_dict(saved["callback"])
            remaining = config.total_timesteps - model.num_timesteps
            if remaining > 0:
                with ctrl_c_stops_at_update_end(callback):
                    model.learn(remaining, callback=callback, reset_num_timesteps=saved is None,
                                tb_log_name=config.algorithm)
    except KeyboardInterrupt:
        kept = run.load_checkpoint()["timesteps"] if run.has_checkpoint() else None
        run.logger.warning("interrupted at %s steps; the checkpoint (%s steps) and its metric rows are kept",
                           getattr(model, "num_timesteps", None), kept)
        raise
    finally:
        if callback is not None:
            callback.close()
        venv.close()
    return SB3Policy(model, name=config.algorithm), run.read_metrics()
