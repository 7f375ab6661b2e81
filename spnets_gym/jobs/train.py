"""The training job: one config per algorithm, one run folder, one final evaluation (``train.py train``).

``python train.py train {apg,ppo,sac} --config configs/train/<scene>_<algo>.yaml`` reads a trainer config
— :class:`APGTrainConfig`, :class:`PPOTrainConfig` or :class:`SACTrainConfig`, each with the sections
``env`` (an :class:`~spnets_gym.envs.spec.EnvSpec`: scene preset plus overrides), ``algorithm`` (the
trainer's settings), ``run`` and ``evaluation`` (:class:`~spnets_gym.policies.control.EvaluationConfig`) —
and :func:`run_training` writes the run folder::

    config.yaml          the resolved config (with ``trainer: <algo>`` at the top)
    metrics.jsonl/.csv   one row per iteration (apg) or rollout (ppo, sac), plus eval/* rows
    checkpoints/         latest.pt (apg: everything; ppo, sac: the env, random streams and counters beside
                         SB3's model.zip and SAC's replay_buffer.pkl), for an exact --resume
    learning_curve.png   the training metric (and eval/mean_return) against iterations or steps
    <scene>_<set>.md/.json/.png/.mp4   the final evaluation (policies.evaluate: tables, plot, video)
    summary.json, log.txt

:func:`load_run_policy` rebuilds a run's trained policy (``train.py evaluate --run``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from spnets_gym.config import ConfigError, from_dict, load_yaml_text, merge, to_dict
from spnets_gym.envs.spec import EnvSpec
from spnets_gym.envs.task import SceneTask
from spnets_gym.policies.apg import APGConfig, network_from_checkpoint, train_apg
from spnets_gym.policies.apg import check_resume as check_apg_resume
from spnets_gym.policies.base import Policy
from spnets_gym.policies.control import EvaluationConfig
from spnets_gym.policies.sb3 import MODEL_FILE, PPOConfig, SACConfig, SB3Policy, check_resume, train_sb3
from spnets_gym.runs import RunConfig

__all__ = ["RunConfig", "APGTrainConfig", "PPOTrainConfig", "SACTrainConfig", "ALGORITHMS", "train_config_class",
           "resolve_train_config", "read_run_config", "run_training", "policy_file", "load_run_policy", "evaluate_policy",
           "plot_learning_curve"]


def _pixels() -> EnvSpec:
    return EnvSpec(scene="catching", obs_mode="pixels")


@dataclass(frozen=True)
class APGTrainConfig:
    """``train.py train apg``: analytic policy gradients (:func:`~spnets_gym.policies.apg.train_apg`)."""

    env: EnvSpec = field(default_factory=_pixels)
    algorithm: APGConfig = field(default_factory=APGConfig)
    run: RunConfig = field(default_factory=RunConfig)
    evaluation: EvaluationConfig = field(default_factory=EvaluationConfig)


@dataclass(frozen=True)
class PPOTrainConfig:
    """``train.py train ppo``: Stable-Baselines3 PPO (:func:`~spnets_gym.policies.sb3.train_sb3`)."""

    env: EnvSpec = field(default_factory=_pixels)
    algorithm: PPOConfig = field(default_factory=PPOConfig)
    run: RunConfig = field(default_factory=RunConfig)
    evaluation: EvaluationConfig = field(default_factory=EvaluationConfig)


@dataclass(frozen=True)
class SACTrainConfig:
    """``train.py train sac``: Stable-Baselines3 SAC (:func:`~spnets_gym.policies.sb3.train_sb3`)."""

    env: EnvSpec = field(default_factory=_pixels)
    algorithm: SACConfig = field(default_factory=SACConfig)
    run: RunConfig = field(default_factory=RunConfig)
    evaluation: EvaluationConfig = field(default_factory=EvaluationConfig)


#: Algorithm name -> its trainer config class.
ALGORITHMS: dict[str, type] = {"apg": APGTrainConfig, "ppo": PPOTrainConfig, "sac": SACTrainConfig}

TrainConfig = APGTrainConfig | PPOTrainConfig | SACTrainConfig


def train_config_class(algorithm: str) -> type:
    """The trainer config class of ``algorithm``; ``ValueError`` naming the known ones."""
    if algorithm not in ALGORITHMS:
        raise ValueError(f"unknown algorithm {algorithm!r}; expected one of {list(ALGORITHMS)}")
    return ALGORITHMS[algorithm]


def resolve_train_config(algorithm: str, data: dict[str, Any] | None = None,
                         overrides: dict[str, Any] | None = None) -> TrainConfig:
    """The trainer config: the class defaults, ``data`` (a YAML file's mapping) and ``overrides`` merged in.

    Raises:
        ConfigError: an unknown key or bad value (named by its path), or a bad env preset / override.
    """
    data = dict(data or {})
    trainer = data.pop("trainer", algorithm)
    if trainer != algorithm:
        raise ConfigError(f"the config is for trainer {trainer!r}, not {algorithm!r}")
    config = from_dict(train_config_class(algorithm), data)
    if overrides:
        config = merge(config, overrides)
    config.env.scene_config()  # a bad preset or scene override is a usage error, before the job starts
    if "clockwise" in config.evaluation.sets and config.env.scene != "catching":
        raise ConfigError("evaluation.sets: 'clockwise' exists for catching only")
    if algorithm == "apg" and config.env.obs_mode == "dict":
        raise ConfigError("env.obs_mode: apg trains on 'state' or 'pixels', not 'dict'")
    return config


def read_run_config(path: str | Path) -> tuple[str, TrainConfig]:
    """``(algorithm, config)`` of a training run folder.

    Raises:
        FileNotFoundError: no run folder or no ``config.yaml``.
        ConfigError: the config is not a training run's.
    """

    file = Path(path) / "config.yaml"
    if not file.is_file():
        raise FileNotFoundError(f"no training run at {path} (no config.yaml)")
    data = load_yaml_text(file.read_text()) or {}
    algorithm = data.get("trainer") if isinstance(data, dict) else None
    if algorithm not in ALGORITHMS:
        raise ConfigError(f"{file}: not a training run (trainer: {algorithm!r}; expected one of {list(ALGORITHMS)})")
    return algorithm, resolve_train_config(algorithm, data)


def plot_learning_curve(rows: list[dict[str, Any]], path: Path, *, title: str = "") -> Path:
    """``learning_curve.png``: the training metric (apg loss, or mean episode return) and ``eval/mean_return``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x_key = "iteration" if any("iteration" in r for r in rows) else "timesteps"
    curves = [("train/loss", "loss (−reward per step)"), ("rollout/ep_rew_mean", "mean episode return"),
              ("eval/mean_return", "evaluation return")]
    present = [(key, label) for key, label in curves
               if any(isinstance(r.get(key), (int, float)) and math.isfinite(r[key]) for r in rows)]
    fig, axes = plt.subplots(max(1, len(present)), 1, figsize=(6, 2.6 * max(1, len(present))), dpi=110, squeeze=False)
    for ax, (key, label) in zip(axes[:, 0], present):
        points = [(r[x_key], r[key]) for r in rows if x_key in r and isinstance(r.get(key), (int, float))
                  and math.isfinite(r[key])]
        xs, ys = zip(*points)
        ax.plot(xs, ys, marker="." if len(xs) < 50 else None)
        ax.set(xlabel=x_key, ylabel=label)
        ax.grid(alpha=0.3)
    if not present:
        axes[0, 0].text(0.5, 0.5, "no metrics yet", ha="center", va="center")
    axes[0, 0].set_title(title)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def evaluate_policy(policy: Policy, task: SceneTask, evaluation: EvaluationConfig, run: Any, *,
                    progress: bool = True) -> dict[str, Any]:
    """Evaluate ``policy`` on each set of ``evaluation`` and write the reports into ``run``; returns the summaries.

    The one evaluation of :mod:`spnets_gym.policies.evaluate` (tables, plot, video per set); one row per
    episode goes to the run's ``eval`` metric stream.
    """
    from spnets_gym.policies.evaluate import evaluate, paper_variations, write_report

    import torch
    from spnets_gym.physics import set_threads

    if evaluation.threads is not None:
        set_threads(evaluation.threads)
    scene = task.scene
    steps = evaluation.max_steps
    if evaluation.quick:
        steps = min(steps or evaluation.quick_steps, evaluation.quick_steps)
    summaries: dict[str, Any] = {}
    for name in evaluation.sets:
        variations = paper_variations(scene.name, quick=evaluation.quick, clockwise=name == "clockwise")
        label = f"{scene.name}_{name}"
        run.logger.info("evaluating %s on %s (%d variations)", policy.name, label, len(variations))
        result = evaluate(policy, task, variations, max_steps=steps, seed=evaluation.seed,
                          video_index=0 if evaluation.video else None, progress=progress, label=label)
        for episode in result.episodes:
            run.log_metrics({"set": name, **{f"variation/{k}": v for k, v in episode.variation.items()},
                             **{f"eval/{k}": v for k, v in episode.metrics.items()},
                             "eval/return": episode.episode_return, "eval/length": episode.length}, stream="eval")
        summaries[name] = write_report(result, run.path, fps=min(30, int(round(1.0 / scene.timestep))))
    return summaries


def policy_file(path: str | Path, algorithm: str) -> Path:
    """The trained policy's checkpoint of a run (``checkpoints/latest.pt`` or ``checkpoints/model.zip``).

    Raises:
        FileNotFoundError: the run has not saved its policy yet.
    """
    file = Path(path) / ("checkpoints/latest.pt" if algorithm == "apg" else MODEL_FILE)
    if not file.is_file():
        raise FileNotFoundError(f"run {path} has no trained policy yet (no {file.relative_to(path)})")
    return file


def load_run_policy(path: str | Path, task: SceneTask, *, device: str = "cpu") -> Policy:
    """The trained policy of the run folder ``path`` for ``task`` (a :class:`NetworkPolicy` or :class:`SB3Policy`).

    Raises:
        FileNotFoundError: the run has no checkpoint yet.
    """
    from spnets_gym.runs import RunDir

    algorithm, config = read_run_config(path)
    policy_file(path, algorithm)
    if algorithm == "apg":
        with RunDir.open(path, console=False) as run:
            state = run.load_checkpoint(map_location=device)
        return network_from_checkpoint(task, config.algorithm, state)
    return SB3Policy.load(Path(path) / MODEL_FILE, algorithm, device=device)


def run_training(algorithm: str, config: TrainConfig, out: str | Path, *, resume: bool = False, device: str = "cpu",
                 progress: bool = True) -> dict[str, Any]:
    """Train ``algorithm`` as ``config`` says in the run folder ``out`` (``resume``: go on from its checkpoint).

    Writes the folder described in the module docstring; returns the summary. ``KeyboardInterrupt``
    propagates after the trainer has saved its checkpoint (the command line exits with 130).
    """
    import torch
    from spnets_gym.physics import set_threads

    from spnets_gym.runs import RunDir

    if config.run.threads is not None:
        set_threads(config.run.threads)
    written = {"trainer": algorithm, **to_dict(config)}
    run = RunDir.open(out) if resume else RunDir.create(out)
    with run:
        if resume:  # a refused setting must not overwrite the run's config.yaml first
            (check_apg_resume if algorithm == "apg" else check_resume)(run, config.env, config.algorithm)
        run.write_config(written)
        if algorithm == "apg":
            policy, rows = train_apg(config.env, config.algorithm, run, device=device, progress=progress)
        else:
            policy, rows = train_sb3(config.env, config.algorithm, run, device=device, progress=progress)
        plot_learning_curve(rows, run.plot_path("learning_curve.png"), title=f"{algorithm} on {config.env.scene}")
        task = config.env.task(device=device)
        sets = evaluate_policy(policy, task, config.evaluation, run, progress=progress)
        last = rows[-1] if rows else {}
        summary = {"trainer": algorithm, "scene": config.env.scene, "obs_mode": config.env.obs_mode,
                   "metrics_rows": len(rows), "last": last,
                   "sets": sets}
        run.write_summary(summary)
    return summary
