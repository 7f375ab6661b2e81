"""The control job: a policy (gradient MPC, scripted, zero) evaluated on a scene's paper variation set.

``python train.py evaluate --policy mpc --config configs/control/pouring.yaml --out runs/control/pouring``
reads a :class:`ControlConfig` (an env spec — scene preset plus overrides —, the MPC settings and the
evaluation settings), runs :func:`~spnets_gym.policies.evaluate.evaluate` and writes the run folder: the
resolved config, one metrics row per episode, ``summary.json``, and for each variation set the paper-form
table (``<label>.md`` / ``.json``), its plot (``<label>.png``) and a video of one episode
(``<label>.mp4``). ``quick`` evaluates a few variations for a few seconds of simulated time (tests and
trying it out).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Literal

import torch

from spnets_gym.config import to_dict
from spnets_gym.envs.spec import EnvSpec
from spnets_gym.physics import set_threads
from spnets_gym.policies.base import Policy, ScriptedPolicy, ZeroPolicy
from spnets_gym.policies.evaluate import evaluate, paper_variations, write_report
from spnets_gym.policies.mpc import MPCConfig, MPCPolicy

__all__ = ["EvaluationConfig", "ControlConfig", "make_policy", "run_control", "POLICIES"]

#: Policies the control job can build from a config.
POLICIES = ("mpc", "scripted", "zero")


@dataclass(frozen=True)
class EvaluationConfig:
    """How a policy is evaluated.

    Attributes:
        sets: the variation sets: ``"paper"`` (plate: 8 bowls; pouring: 11 targets; catching: the 8 CCW
            sequences) and, for catching, ``"clockwise"`` (the 8 CW sequences, generalisation).
        quick: a few variations only (plate bowls 0 and 3, pouring 100 and 200 g, catching the 3.3 s
            sequences) and at most ``quick_steps`` steps.
        quick_steps: the step limit of ``quick``.
        max_steps: step limit per episode (``None``: the scene's ``episode_steps``).
        seed: seed of the initial states' jitter.
        video: record a video of the first episode of each set.
        threads: torch threads (``None``: torch's default).
    """

    sets: tuple[Literal["paper", "clockwise"], ...] = ("paper",)
    quick: bool = False
    quick_steps: int = 30
    max_steps: int | None = None
    seed: int = 0
    video: bool = True
    threads: int | None = None

    def __post_init__(self) -> None:
        if not self.sets:
            raise ValueError("EvaluationConfig.sets must name at least one set")
        for name in ("quick_steps", "max_steps", "threads"):
            value = getattr(self, name)
            if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
                raise ValueError(f"EvaluationConfig.{name} must be an integer >= 1, got {value!r}")


@dataclass(frozen=True)
class ControlConfig:
    """A control run: the environment, the planner and the evaluation (configs/control/*.yaml)."""

    env: EnvSpec = field(default_factory=lambda: EnvSpec(obs_mode="state"))
    mpc: MPCConfig = field(default_factory=MPCConfig)
    evaluation: EvaluationConfig = field(default_factory=EvaluationConfig)


def make_policy(name: str, scene: Any, config: ControlConfig) -> Policy:
    """The policy ``name`` (one of :data:`POLICIES`) for ``scene``."""
    if name == "mpc":
        return MPCPolicy(scene, config.mpc)
    if name == "scripted":
        return ScriptedPolicy(scene)
    if name == "zero":
        return ZeroPolicy(scene.control_dim)
    raise ValueError(f"unknown policy {name!r}; expected one of {list(POLICIES)}")


def run_control(config: ControlConfig, policy_name: str, out: str | Path, *, device: str = "cpu",
                progress: bool = True, make: Callable[[Any], Policy] | None = None) -> dict[str, Any]:
    """Evaluate ``policy_name`` as ``config`` says and write the run folder ``out``; returns the summary.

    ``make``: builds the policy from the env task instead of :func:`make_policy` (a trained policy read from
    a training run: ``train.py evaluate --run``).
    """
    from spnets_gym.runs import as_run_dir

    evaluation = config.evaluation
    if evaluation.threads is not None:
        set_threads(evaluation.threads)
    task = config.env.task(device=device)
    scene = task.scene
    if "clockwise" in evaluation.sets and scene.name != "catching":
        raise ValueError(f"evaluation set 'clockwise' exists for catching only, not {scene.name!r}")
    steps = evaluation.max_steps
    if evaluation.quick:
        steps = min(steps or evaluation.quick_steps, evaluation.quick_steps)
    summary: dict[str, Any] = {"policy": policy_name, "scene": scene.name, "sets": {}}
    with as_run_dir(out, config={"policy": policy_name, **to_dict(config)}) as run:
        for name in evaluation.sets:
            policy = make(task) if make is not None else make_policy(policy_name, scene, config)
            variations = paper_variations(scene.name, quick=evaluation.quick, clockwise=name == "clockwise")
            label = f"{scene.name}_{name}"
            run.logger.info("evaluating %s on %s (%d variations, %s steps)", policy_name, label, len(variations),
                            steps or scene.config.episode_steps)
            result = evaluate(policy, task, variations, max_steps=steps, seed=evaluation.seed,
                              video_index=0 if evaluation.video else None, progress=progress, label=label)
            for episode in result.episodes:
                run.log_metrics({"set": name, **{f"variation/{k}": v for k, v in episode.variation.items()},
                                 **{f"eval/{k}": v for k, v in episode.metrics.items()},
                                 "eval/return": episode.episode_return, "eval/length": episode.length,
                                 "eval/unstable": episode.unstable})
            set_summary = write_report(result, run.path, fps=min(30, int(round(1.0 / scene.timestep))))
            if hasattr(policy, "planner"):
                set_summary["mpc_guarded_actions"] = policy.planner.stats.guarded
                set_summary["mpc_updates"] = policy.planner.stats.updates
            summary["sets"][name] = set_summary
            run.logger.info("%s: %s", label, {k: v for k, v in set_summary.items() if not isinstance(v, dict)})
        run.write_summary(summary)
    return summary

