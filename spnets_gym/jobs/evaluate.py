"""The evaluation job (``train.py evaluate``), and the one evaluation loop that ``train`` ends with too.

``python train.py evaluate --policy mpc --config configs/control/pouring.yaml --out runs/control/pouring``
reads an :class:`EvaluateConfig` (an env spec — scene preset plus overrides —, the policy, the MPC settings
and the evaluation settings), runs :func:`evaluate_sets` and writes the run folder: the resolved config, one
metrics row per episode, ``summary.json``, and for each variation set the paper-form table (``<label>.md`` /
``.json``), its plot (``<label>.png``) and a video of one episode (``<label>.mp4``). ``--run D`` evaluates
the trained policy of the training run ``D`` on its own env and evaluation settings (into ``D/evaluate``).
``quick`` evaluates a few variations for a few seconds of simulated time (tests and trying it out).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from spnets_gym.config import ConfigError, require_integers, to_dict
from spnets_gym.envs.spec import EnvSpec
from spnets_gym.envs.task import SceneTask
from spnets_gym.jobs.base import RunOptions
from spnets_gym.jobs.results import results_record, write_results
from spnets_gym.jobs.rundir import RunDir, as_run_dir
from spnets_gym.policies.base import Policy, ScriptedPolicy, ZeroPolicy
from spnets_gym.policies.evaluate import evaluate, write_report
from spnets_gym.policies.mpc import MPCConfig, MPCPolicy
from spnets_gym.registry import variation_set, variation_set_names

__all__ = ["EvaluationConfig", "EvaluateConfig", "POLICIES", "POLICY_NAMES", "make_policy", "check_evaluation", "evaluate_sets",
           "headline", "trained_run_data", "default_out", "base_data", "check", "run"]

#: A policy's name in results files, where it is not the ``policy`` key itself.
POLICY_NAMES = {"mpc": "gradient MPC"}

#: Policies the evaluation job builds from its config (a trained run's policy comes with ``trained_run``).
POLICIES = ("mpc", "scripted", "zero")


@dataclass(frozen=True)
class EvaluationConfig:
    """How a policy is evaluated.

    Attributes:
        sets: the variation sets (:func:`~spnets_gym.registry.variation_set`): ``"paper"`` (plate: 8 bowls;
            pouring: 11 targets; catching: the 8 CCW sequences) and, for catching, ``"clockwise"`` (the 8 CW
            sequences, generalisation).
        quick: a few variations only (plate bowls 0 and 3, pouring 100 and 200 g, catching the 3.3 s
            sequences) and at most ``quick_steps`` steps.
        quick_steps: the step limit of ``quick``.
        max_steps: step limit per episode (``None``: the scene's ``episode_steps``).
        seed: seed of the initial states' jitter.
        video: record a video of the first episode of each set.
        threads: torch threads (``None``: torch's default).
    """

    sets: tuple[str, ...] = ("paper",)
    quick: bool = False
    quick_steps: int = 30
    max_steps: int | None = None
    seed: int = 0
    video: bool = True
    threads: int | None = None

    def __post_init__(self) -> None:
        if not self.sets:
            raise ValueError("EvaluationConfig.sets must name at least one set")
        require_integers(self, ("quick_steps",), minimum=1)
        require_integers(self, ("max_steps", "threads"), minimum=1, allow_none=True)

    def steps(self) -> int | None:
        """The step limit of an episode (``None``: the scene's own)."""
        if self.quick:
            return min(self.max_steps or self.quick_steps, self.quick_steps)
        return self.max_steps


@dataclass(frozen=True)
class EvaluateConfig:
    """``train.py evaluate``: the environment, the policy and the evaluation (configs/control/*.yaml).

    Attributes:
        env: the environment.
        policy: ``"mpc"`` (gradient MPC), ``"scripted"`` or ``"zero"``; with ``trained_run``, the run's
            trainer (``"apg"``, ``"ppo"``, ``"sac"``).
        mpc: the planner's settings (``policy: mpc``).
        evaluation: the variation sets and step limits.
        trained_run: a training run folder whose trained policy is evaluated (``--run``).
    """

    env: EnvSpec = field(default_factory=lambda: EnvSpec(obs_mode="state"))
    policy: str = "mpc"
    mpc: MPCConfig = field(default_factory=MPCConfig)
    evaluation: EvaluationConfig = field(default_factory=EvaluationConfig)
    trained_run: str | None = None

    def __post_init__(self) -> None:
        if self.trained_run is None and self.policy not in POLICIES:
            raise ValueError(f"EvaluateConfig.policy must be one of {list(POLICIES)} (or a trained run's), "
                             f"got {self.policy!r}")


def check_evaluation(evaluation: EvaluationConfig, env: EnvSpec) -> None:
    """Raise a :class:`ConfigError` before any work if ``env``'s scene lacks a set of ``evaluation``, or its
    preset or overrides are bad."""
    env.scene_config()
    known = variation_set_names(env.scene)
    unknown = [name for name in evaluation.sets if name not in known]
    if unknown:
        raise ConfigError(f"evaluation.sets: {unknown} not among scene {env.scene!r}'s sets {list(known)}")


def make_policy(name: str, task: SceneTask, config: EvaluateConfig) -> Policy:
    """The policy ``name`` (one of :data:`POLICIES`) for ``task``'s scene."""
    scene = task.scene
    if name == "mpc":
        return MPCPolicy(scene, config.mpc)
    if name == "scripted":
        return ScriptedPolicy(scene)
    if name == "zero":
        return ZeroPolicy(scene.control_dim)
    raise ValueError(f"unknown policy {name!r}; expected one of {list(POLICIES)}")


def evaluate_sets(make: Callable[[], Policy], task: SceneTask, evaluation: EvaluationConfig, run: RunDir, *,
                  stream: str = RunDir.METRICS, progress: bool = True) -> dict[str, Any]:
    """Evaluate a policy on each set of ``evaluation`` and write the reports into ``run``; the one loop of the
    ``evaluate`` and ``train`` jobs.

    Args:
        make: builds a fresh policy (one per set: a planner's warm start must not leak between sets).
        task: the env task the policy acts in.
        evaluation: the sets, step limits, seed and video.
        run: the run folder (tables, plots and videos of :func:`~spnets_gym.policies.evaluate.write_report`;
            one metrics row per episode in ``stream``).
        stream: the metric stream of the episode rows.
        progress: show progress bars.

    Returns:
        The summary of each set, by set name (gradient MPC adds its guarded actions and updates).
    """
    from spnets_gym.physics import set_threads

    if evaluation.threads is not None:
        set_threads(evaluation.threads)
    scene = task.scene
    steps = evaluation.steps()
    summaries: dict[str, Any] = {}
    for name in evaluation.sets:
        policy = make()
        variations = variation_set(scene.name, name, quick=evaluation.quick)
        label = f"{scene.name}_{name}"
        run.logger.info("evaluating %s on %s (%d variations, %s steps)", policy.name, label, len(variations),
                        steps or scene.config.episode_steps)
        result = evaluate(policy, task, variations, max_steps=steps, seed=evaluation.seed,
                          video_index=0 if evaluation.video else None, progress=progress, label=label)
        for episode in result.episodes:
            run.log_metrics({"set": name, **{f"variation/{k}": v for k, v in episode.variation.items()},
                             **{f"eval/{k}": v for k, v in episode.metrics.items()},
                             "eval/return": episode.episode_return, "eval/length": episode.length,
                             "eval/unstable": episode.unstable}, stream=stream)
        summary = write_report(result, run.path, quick=evaluation.quick)  # the video plays in real time
        planner = getattr(policy, "planner", None)
        if planner is not None:
            summary["mpc_guarded_actions"] = planner.stats.guarded
            summary["mpc_updates"] = planner.stats.updates
        summaries[name] = summary
        run.logger.info("%s: %s", label, {k: v for k, v in summary.items() if not isinstance(v, dict)})
    return summaries


def covers(evaluation: EvaluationConfig, *, training: str = "") -> str:
    """What an evaluation's figures cover, for its results file: one run, its seeds, and whether it is a smoke test."""
    text = f"one run{training}, evaluation seed {evaluation.seed}"
    if evaluation.quick:
        text += "; quick: a smoke test, not a result"
    return text


def headline(summaries: dict[str, Any]) -> dict[str, Any]:
    """The scalar numbers of each set's summary (what the command line prints)."""
    return {name: {k: v for k, v in s.items() if not isinstance(v, dict)} for name, s in summaries.items()}


def default_out(config: EvaluateConfig) -> Path:
    """``runs/evaluate/<scene>_<policy>``, or ``<trained run>/evaluate``."""
    if config.trained_run is not None:
        return Path(config.trained_run) / "evaluate"
    return Path("runs/evaluate") / f"{config.env.scene}_{config.policy}"


def trained_run_data(path: str | Path) -> dict[str, Any]:
    """The evaluation config of a training run folder: its env and evaluation settings and its trainer.

    Raises:
        FileNotFoundError: no run, or no trained policy in it yet.
        ConfigError: the folder is not a training run's.
    """
    from spnets_gym.jobs.train import check_trained_run

    trained = check_trained_run(path)  # a run without its own checkpoint is a usage error, found now
    return {"env": to_dict(trained.env), "evaluation": to_dict(trained.evaluation), "policy": trained.trainer,
            "trained_run": str(path)}


def base_data(overrides: dict[str, Any]) -> dict[str, Any] | None:
    """With ``trained_run`` among the overrides (``--run D``): the config of that run's policy, else ``None``.

    Raises:
        ValueError: a ``policy`` given with ``trained_run`` (the run's trained policy is what is evaluated), or an
            override of the env's scene, observation mode or dtype (the network is made for them).
        FileNotFoundError, ConfigError: no training run with a trained policy at ``D``.
    """
    path = overrides.get("trained_run")
    if path is None:
        return None
    if "policy" in overrides:
        raise ValueError(f"--run evaluates the trained policy of {path}; --policy {overrides['policy']!r} "
                         "cannot be given with it")
    fixed = [f"env.{key}" for key in ("scene", "obs_mode", "dtype") if key in overrides.get("env", {})]
    if fixed:
        raise ValueError(f"--run: the trained policy of {path} acts in the env it was trained in; {fixed} cannot "
                         "change (its network's input and output are made for them)")
    return trained_run_data(path)


def check(config: EvaluateConfig, out: str | Path) -> None:
    """Raise, before any work, a bad preset or override or a set the scene lacks."""
    check_evaluation(config.evaluation, config.env)


def run(config: EvaluateConfig, out: str | Path, options: RunOptions) -> int:
    """Evaluate ``config.policy`` as ``config`` says and write the run folder ``out``; prints the headline."""
    import json

    check_evaluation(config.evaluation, config.env)
    task = config.env.task(device=options.device)
    if config.trained_run is not None:
        from spnets_gym.jobs.train import load_run_policy

        trained = load_run_policy(config.trained_run, task, device=options.device)  # read once: it keeps no state

        def make() -> Policy:
            return trained
    else:
        def make() -> Policy:
            return make_policy(config.policy, task, config)

    began = time.perf_counter()
    with as_run_dir(out, config=config, force=options.force) as run_dir:
        sets = evaluate_sets(make, task, config.evaluation, run_dir, progress=options.progress)
        summary = {"policy": config.policy, "scene": config.env.scene, "sets": sets}
        run_dir.write_summary(summary)
        what = POLICY_NAMES.get(config.policy, config.policy)
        write_results(run_dir, results_record(command=options.command, scene=config.env.scene, what=what, sets=sets,
                                              covers=covers(config.evaluation), wall_seconds=time.perf_counter() - began,
                                              device=options.device))
    print(json.dumps(headline(sets), indent=2))
    print(f"wrote {out}/: " + ", ".join(f"{config.env.scene}_{name}.{{md,json,png,mp4}}" for name in sets)
          + ", metrics.csv, summary.json")
    return 0
