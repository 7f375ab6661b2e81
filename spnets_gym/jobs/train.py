"""The training job (``train.py train``): one config type, one run folder, checkpoints, resume, one final evaluation.

``python train.py train {apg,distill,ppo,sac} --config configs/train/<scene>_<algo>.yaml`` reads a :class:`TrainConfig`
— ``trainer`` (the algorithm, as data), ``env`` (an :class:`~spnets_gym.envs.spec.EnvSpec`: scene preset plus
overrides), ``algorithm`` (that trainer's settings: :class:`~spnets_gym.policies.apg.APGConfig`,
:class:`~spnets_gym.policies.distill.DistillConfig`, :class:`~spnets_gym.policies.sb3.PPOConfig` or
:class:`~spnets_gym.policies.sb3.SACConfig`), ``run`` and
``evaluation`` (:class:`~spnets_gym.jobs.evaluate.EvaluationConfig`) — and :func:`run` writes the run folder::

    config.yaml          the resolved config (``trainer: <algo>`` first)
    metrics.jsonl/.csv   one row per iteration (apg), round (distill) or rollout (ppo, sac), plus eval/* rows
    eval.jsonl/.csv      one row per episode of the final evaluation
    checkpoints/         latest.pt: the trainer's state (apg: network, Adam, counters; distill: those and the
                         aggregated data set; ppo, sac: SB3's model,
                         the env mid-episode, random streams, SAC's replay buffer), the settings that decide
                         the training and the metric row count, for an exact --resume; ppo, sac also
                         model.zip (SB3's file, for SB3Policy.load)
    learning_curve.png   the training metrics (and eval/mean_return) against env steps and seconds
    <scene>_<set>.md/.json/.png/.mp4   the final evaluation (tables, plot, video)
    summary.json, log.txt

The trainers are plain functions (:data:`TRAINERS`: ``train(env_spec, config, *, state=None, ...) ->
(policy, state, rows)``) that write no files; this job owns everything around them: it logs their rows,
saves the states they hand over, defers Ctrl-C to the end of an update, refuses a resume that changes a
setting which decides the training, and evaluates the result (:func:`~spnets_gym.jobs.evaluate.evaluate_sets`).
:func:`load_run_policy` rebuilds a run's trained policy (``train.py evaluate --run``).
"""

from __future__ import annotations

import json
import logging
import os
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import torch

from spnets_gym.config import ConfigError, from_dict
from spnets_gym.envs.spec import EnvSpec
from spnets_gym.envs.task import SceneTask
from spnets_gym.jobs.base import (RunOptions, StopRequest, check_settings, ctrl_c_stops_at_update_end,
                                  first_difference, read_run_yaml, resolve_config, run_settings)
from spnets_gym.jobs.evaluate import EvaluationConfig, check_evaluation, covers, evaluate_sets, headline
from spnets_gym.jobs.results import results_record, write_results
from spnets_gym.jobs.plots import plot_learning_curve
from spnets_gym.jobs.rundir import RunConfig, RunDir, RunFolderError, load_checkpoint_file, run_name
from spnets_gym.physics.kernel_manifest import compile_ahead, part_label
from spnets_gym.policies import apg, distill, sb3
from spnets_gym.policies.base import Policy, TrainingDiverged
from spnets_gym.policies.parallel import DataParallel, init_from_environment, launched_by_torchrun

__all__ = ["Trainer", "TRAINERS", "TrainConfig", "read_train_config", "policy_file", "load_run_policy",
           "saved_state", "check_trained_run", "train_in_run", "train_on_rank", "data_parallel_config",
           "training_budget", "default_out", "check", "run", "MODEL_FILE"]

#: SB3's saved model inside a run folder (written beside ``checkpoints/latest.pt``).
MODEL_FILE = "checkpoints/model.zip"


def _load_network_policy(file: Path, task: SceneTask, config: Any, device: str) -> Policy:
    saved = torch.load(file, map_location=device, weights_only=True)
    return apg.network_from_state(task, config, saved["trainer_state"])


def _load_sb3_policy(file: Path, task: SceneTask, config: Any, device: str) -> Policy:
    import zipfile

    if not zipfile.is_zipfile(file):  # SB3 would say so as a ValueError, indistinguishable from a misfit
        raise RunFolderError(f"{file} is not a readable SB3 model (truncated, empty or not a zip archive)")
    return sb3.SB3Policy.load(file, config.algorithm, device=device)


def _task_argument(run: RunDir, task: SceneTask | None) -> dict[str, Any]:
    return {"task": task}  # the job's task (apg, distill): the scene is built once for training and evaluation


def _sb3_arguments(run: RunDir, task: SceneTask | None) -> dict[str, Any]:
    return {}  # SB3's own TensorBoard events are not needed: the run folder writes every row's (train/* too)


def _no_files(run: RunDir, state: Mapping[str, Any]) -> None:
    pass


def _write_sb3_model(run: RunDir, state: Mapping[str, Any]) -> None:
    run.write_bytes(MODEL_FILE, sb3.model_file_bytes(state))


@dataclass(frozen=True)
class Trainer:
    """One algorithm of ``train.py train``: its config, its function, and what the job does around it.

    Attributes:
        config_class: its ``algorithm`` section.
        train: the trainer function ``train(env_spec, config, *, state, device, progress, on_metrics,
            on_checkpoint, should_stop, **arguments) -> (policy, state, rows)``.
        resume_may_change: ``algorithm`` fields a resumed run may change (budget and cadence).
        update: what one update is called (for the Ctrl-C messages).
        policy_file: the run's file that holds the trained policy.
        load_policy: ``(file, task, algorithm config, device) -> Policy`` from that file.
        arguments: ``(run, task) -> extra keyword arguments`` of ``train``.
        write_files: ``(run, state)``: files the job writes beside ``checkpoints/latest.pt`` (before it).
        obs_modes: the observation modes it trains on.
        env_steps_per_iteration: ``(algorithm config) -> env steps one row's iteration takes`` (``None``: the rows
            count env steps themselves), for the learning curve's x-axis.
        budget: ``(algorithm config) -> the training budget in words`` ("150 iterations"), for reports.
        data_parallel: ``train`` takes ``parallel=`` (a :class:`~spnets_gym.policies.parallel.DataParallel`) and
            runs under ``torchrun``.
        starts_from_policy: ``train`` takes ``initial_policy=`` (a network's ``state_dict``): ``init_from``.
        differentiable: ``train`` backpropagates through the scene (its batches' kernels with their backward are
            compiled ahead with the env's, :func:`~spnets_gym.physics.kernel_manifest.compile_ahead`).
    """

    config_class: type
    train: Callable[..., tuple[Policy, dict[str, Any], list[dict[str, Any]]]]
    resume_may_change: tuple[str, ...]
    update: str
    policy_file: str
    load_policy: Callable[[Path, SceneTask, Any, str], Policy]
    arguments: Callable[[RunDir, SceneTask | None], dict[str, Any]]
    write_files: Callable[[RunDir, Mapping[str, Any]], None] = _no_files
    obs_modes: tuple[str, ...] = ("pixels", "state", "dict")
    env_steps_per_iteration: Callable[[Any], int | None] = lambda config: None
    budget: Callable[[Any], str] = lambda config: f"{config.total_timesteps} steps"
    data_parallel: bool = False
    starts_from_policy: bool = False
    differentiable: bool = False


#: Algorithm name -> its trainer.
TRAINERS: dict[str, Trainer] = {
    "apg": Trainer(apg.APGConfig, apg.train_apg, apg.RESUME_MAY_CHANGE, "iteration", "checkpoints/latest.pt",
                   _load_network_policy, _task_argument, obs_modes=("state", "pixels"),
                   env_steps_per_iteration=lambda config: config.batch_size * config.horizon,
                   budget=lambda config: f"{config.iterations} iterations", data_parallel=True,
                   starts_from_policy=True, differentiable=True),
    "distill": Trainer(distill.DistillConfig, distill.train_distill, distill.RESUME_MAY_CHANGE, "round",
                       "checkpoints/latest.pt", _load_network_policy, _task_argument, obs_modes=("state", "pixels"),
                       budget=lambda config: f"{config.rounds} rounds", differentiable=True),
    "ppo": Trainer(sb3.PPOConfig, sb3.train_sb3, sb3.RESUME_MAY_CHANGE, "rollout and its update", MODEL_FILE,
                   _load_sb3_policy, _sb3_arguments, _write_sb3_model),
    "sac": Trainer(sb3.SACConfig, sb3.train_sb3, sb3.RESUME_MAY_CHANGE, "collection and its update", MODEL_FILE,
                   _load_sb3_policy, _sb3_arguments, _write_sb3_model),
}


def _pixels() -> EnvSpec:
    return EnvSpec(scene="catching", obs_mode="pixels")


@dataclass(frozen=True)
class TrainConfig:
    """``train.py train``: the trainer, its environment, its settings, the run and the final evaluation.

    Attributes:
        trainer: ``"apg"`` (analytic policy gradients), ``"distill"`` (gradient MPC distilled by DAgger),
            ``"ppo"`` or ``"sac"`` (Stable-Baselines3).
        env: the environment (scene preset plus overrides, observation mode).
        algorithm: the trainer's settings (a mapping is read as the trainer's config class; default: its
            defaults).
        run: the run's name and threads.
        evaluation: the evaluation at the end of training.
        init_from: a trained run folder (``train.py train apg`` or ``distill``) whose policy network the training
            starts from instead of a fresh one, e.g. to fine-tune a distilled policy with analytic gradients
            (apg only; the network settings must describe the same network). ``{seed}`` in it is replaced by the
            trainer's seed, so that ``--seeds`` fine-tunes each seed's own run. A resumed run goes on from its own
            checkpoint.
    """

    trainer: str = "apg"
    env: EnvSpec = field(default_factory=_pixels)
    algorithm: Any = None
    run: RunConfig = field(default_factory=RunConfig)
    evaluation: EvaluationConfig = field(default_factory=EvaluationConfig)
    init_from: str | None = None

    def __post_init__(self) -> None:
        if self.trainer not in TRAINERS:
            raise ValueError(f"TrainConfig.trainer must be one of {list(TRAINERS)}, got {self.trainer!r}")
        cls = TRAINERS[self.trainer].config_class
        if self.algorithm is None:
            object.__setattr__(self, "algorithm", cls())
        elif isinstance(self.algorithm, Mapping):
            object.__setattr__(self, "algorithm", from_dict(cls, self.algorithm, path="algorithm"))
        elif not isinstance(self.algorithm, cls):
            raise ValueError(f"TrainConfig.algorithm of trainer {self.trainer!r} must be a {cls.__name__}, "
                             f"got {type(self.algorithm).__name__}")
        modes = TRAINERS[self.trainer].obs_modes
        if self.env.obs_mode not in modes:
            raise ValueError(f"env.obs_mode: {self.trainer} trains on {' or '.join(map(repr, modes))}, "
                             f"not {self.env.obs_mode!r}")
        if self.init_from is not None:
            if not isinstance(self.init_from, str) or not self.init_from:
                raise ValueError(f"TrainConfig.init_from must be a run folder's path, got {self.init_from!r}")
            if not TRAINERS[self.trainer].starts_from_policy:
                starters = [name for name, trainer in TRAINERS.items() if trainer.starts_from_policy]
                raise ValueError(f"TrainConfig.init_from: {self.trainer} cannot start from a trained policy "
                                 f"(only {', '.join(starters)})")

    @property
    def seed(self) -> int:
        """The trainer's seed."""
        return self.algorithm.seed

    @property
    def init_run(self) -> Path | None:
        """``init_from`` with ``{seed}`` replaced by the trainer's seed (``None``: a fresh network)."""
        return None if self.init_from is None else Path(self.init_from.replace("{seed}", str(self.seed)))


def check(config: TrainConfig, out: str | Path | None = None) -> None:
    """Raise, before any work, what the run would raise late: a bad preset or override, an unknown set, an
    ``init_from`` that is not a trained apg or distill run."""
    check_evaluation(config.evaluation, config.env)
    _init_source(config)


def read_train_config(path: str | Path) -> TrainConfig:
    """The :class:`TrainConfig` of a training run folder.

    Raises:
        FileNotFoundError: no run folder or no ``config.yaml``.
        ConfigError: the config is not a training run's, or does not parse.
    """
    data = read_run_yaml(path)
    if "seeds" in data:  # spnets_gym.jobs.seeds: the folder of several runs, one per seed
        raise ConfigError(f"{path} is a multi-seed run (train --seeds), not one training run: name one seed's run, "
                          f"{Path(path) / 'seed_<k>'}")
    if data.get("trainer") not in TRAINERS:
        raise ConfigError(f"{Path(path) / 'config.yaml'}: not a training run (trainer: {data.get('trainer')!r}; "
                          f"expected one of {list(TRAINERS)})")
    return resolve_config(TrainConfig, data, source=Path(path) / "config.yaml")


def policy_file(path: str | Path, trainer: str) -> Path:
    """The trained policy's file of a run (``checkpoints/latest.pt``, or SB3's ``checkpoints/model.zip``).

    Raises:
        FileNotFoundError: the run has not saved its policy yet.
    """
    file = Path(path) / TRAINERS[trainer].policy_file
    if not file.is_file():
        raise FileNotFoundError(f"run {path} has no trained policy yet (no {file.relative_to(path)})")
    return file


def check_trained_run(path: str | Path) -> TrainConfig:
    """The config of a training run whose checkpoint belongs to it: ``config.yaml`` and ``checkpoints/latest.pt``
    record the same settings (a checkpoint left by an earlier run in the folder is refused).

    Raises:
        FileNotFoundError: no run, or no trained policy in it yet.
        ConfigError: not a training run, a damaged file, or a checkpoint of other settings (named).
    """
    config = read_train_config(path)
    policy_file(path, config.trainer)
    # Memory-mapped: only the recorded settings are read, not the weights (or an SB3 replay buffer's bytes).
    saved = load_checkpoint_file(Path(path) / "checkpoints/latest.pt", mmap=True)
    may_change = TRAINERS[config.trainer].resume_may_change
    if saved.get("algorithm") != config.trainer or "settings" not in saved:
        raise ConfigError(f"{path}: checkpoints/latest.pt is not this run's ({saved.get('algorithm')!r} checkpoint, "
                          f"config.yaml says trainer {config.trainer!r}); train it again")
    found = first_difference(saved["settings"], run_settings(config.env, config.algorithm, may_change))
    if found is not None:
        name, old, new = found
        raise ConfigError(f"{path}: checkpoints/latest.pt was trained with {name} = {old!r}, but config.yaml says "
                          f"{new!r}: the checkpoint is an earlier run's; train it again or restore its config.yaml")
    return config


def _init_source(config: TrainConfig) -> tuple[Path, TrainConfig] | None:
    """The run ``config.init_from`` names and its config, checked without reading its weights (``None``: no
    ``init_from``); raises what :func:`initial_policy` documents."""
    path = config.init_run
    if path is None:
        return None
    try:
        source = check_trained_run(path)
    except (FileNotFoundError, ConfigError) as error:
        raise ConfigError(f"init_from: {error}") from None
    if TRAINERS[source.trainer].load_policy is not _load_network_policy:
        raise ConfigError(f"init_from: {path} is a {source.trainer} run; its policy is not a network this trainer "
                          f"can start from (apg or distill runs)")
    for name, mine, theirs in (("env.scene", config.env.scene, source.env.scene),
                               ("env.obs_mode", config.env.obs_mode, source.env.obs_mode)):
        if mine != theirs:
            raise ConfigError(f"init_from: {path} was trained with {name} = {theirs!r}, this run has {mine!r}")
    return path, source


def initial_policy(config: TrainConfig) -> dict[str, torch.Tensor] | None:
    """The ``state_dict`` of the policy network ``config.init_from`` names (``None`` without it).

    Raises:
        ConfigError: the folder is not a trained run of a network policy (apg or distill), or it was trained on
            another scene or observation mode.
    """
    found = _init_source(config)
    if found is None:
        return None
    path, source = found
    return load_checkpoint_file(policy_file(path, source.trainer))["trainer_state"]["policy"]


def load_run_policy(path: str | Path, task: SceneTask, *, device: str = "cpu") -> Policy:
    """The trained policy of the run folder ``path`` for ``task`` (a ``NetworkPolicy`` or an ``SB3Policy``).

    Raises:
        FileNotFoundError: the run has no checkpoint yet.
        ConfigError: the policy does not fit ``task`` (another observation mode, camera or control size).
    """
    config = read_train_config(path)
    try:
        return TRAINERS[config.trainer].load_policy(policy_file(path, config.trainer), task, config.algorithm,
                                                    device)
    except (RuntimeError, ValueError) as error:  # load_state_dict's size mismatch, SB3's space check
        if isinstance(error, ConfigError):
            raise
        raise ConfigError(f"the trained policy of {path} does not fit this env (obs_mode {task.obs_mode!r}, scene "
                          f"{task.scene.name!r}): {str(error).splitlines()[0]}") from None


def saved_state(run: RunDir, config: TrainConfig) -> dict[str, Any] | None:
    """The resumed run's trainer state, checked against ``config``; ``None`` for a new run or none saved.

    Raises:
        ConfigError: another algorithm's checkpoint, or a changed setting that decides the training (named).
    """
    if not run.resumed or not run.has_checkpoint():
        return None
    saved = run.load_checkpoint()
    if saved.get("algorithm") != config.trainer:
        raise ConfigError(f"--resume: the checkpoint of {run.path} is {saved.get('algorithm')!r}'s, "
                          f"not {config.trainer!r}'s")
    if "trainer_state" not in saved or "settings" not in saved:
        raise ConfigError(f"--resume: the checkpoint of {run.path} was written by an older spnets-gym (no trainer "
                          f"state); start a new run")
    may_change = TRAINERS[config.trainer].resume_may_change
    check_settings(saved["settings"], run_settings(config.env, config.algorithm, may_change), may_change, run.path)
    return saved


def _save_state(run: RunDir, config: TrainConfig, state: Mapping[str, Any], settings: dict[str, Any]) -> None:
    """``checkpoints/latest.pt`` (and the trainer's own files, e.g. SB3's ``model.zip``, written first): the
    trainer state, the settings and the metric row count, each file atomic."""
    TRAINERS[config.trainer].write_files(run, state)
    run.save_checkpoint({"algorithm": config.trainer, "trainer_state": dict(state), "settings": settings,
                         "metrics_rows": run.row_count()})


def train_in_run(config: TrainConfig, run: RunDir, *, task: SceneTask | None = None, device: str = "cpu",
                 progress: bool = True, parallel: DataParallel | None = None,
                 on_metrics: Callable[[dict[str, Any]], None] | None = None) -> tuple[Policy, list[dict[str, Any]]]:
    """Train as ``config`` says inside ``run`` (reopened with ``RunDir.open``: go on from its checkpoint).

    ``on_metrics`` sees every metrics row after the run has logged it (``train.py sweep`` reports them to Tune).

    With a data-parallel ``parallel`` this is rank 0's part (the other ranks run :func:`train_on_rank`): the
    resumed trainer state is sent to the other ranks.

    Logs the trainer's rows into the run, saves every state the trainer hands over and the last one, and makes
    the first Ctrl-C stop at the end of the current update (with a checkpoint there; ``KeyboardInterrupt`` is
    raised after it) and a second one stop at once (the previous checkpoint is kept).

    Returns:
        ``(policy, rows)``: the trained policy and all the run's metric rows (those before a resume too).

    Raises:
        ConfigError: a resume that changes a setting which decides the training (named), before any work.
        KeyboardInterrupt: Ctrl-C, after the checkpoint.
    """
    trainer = TRAINERS[config.trainer]
    saved = saved_state(run, config)
    if parallel is not None and parallel.distributed:
        parallel.broadcast_object(None if saved is None else saved["trainer_state"])
    run.write_config(config)  # trainer: first, as the dataclass's first field
    if saved is not None:
        run.truncate_metrics(int(saved["metrics_rows"]))
    elif run.resumed:
        run.truncate_metrics(0)
        run.logger.info("no checkpoint to resume from: %s starts over", config.trainer)
    settings = run_settings(config.env, config.algorithm, trainer.resume_may_change)
    stop = StopRequest(trainer.update)

    def log(row: dict[str, Any]) -> None:
        run.log_metrics(row)
        if on_metrics is not None:
            on_metrics(row)

    def save(state: Mapping[str, Any]) -> None:
        with stop.saving_checkpoint():
            _save_state(run, config, state, settings)

    extra = trainer.arguments(run, task)
    if parallel is not None:
        extra["parallel"] = parallel
    if config.init_run is not None and saved is None:
        extra["initial_policy"] = initial_policy(config)
        run.logger.info("starting from the policy network of %s", config.init_run)
    out_of_time = _time_limit(config.run.time_limit_s)

    def should_stop() -> bool:
        return stop() or out_of_time()

    with ctrl_c_stops_at_update_end(stop):
        try:
            policy, state, _ = trainer.train(config.env, config.algorithm,
                                             state=None if saved is None else saved["trainer_state"], device=device,
                                             progress=progress, on_metrics=log, on_checkpoint=save,
                                             should_stop=should_stop, **extra)
        except KeyboardInterrupt:
            run.logger.warning("interrupted inside an %s; the last checkpoint and its metric rows are kept",
                               trainer.update)
            raise
        save(state)
    if stop.stop_requested:
        run.logger.warning("interrupted: stopped after an %s with a checkpoint; --resume goes on from it",
                           trainer.update)
        raise KeyboardInterrupt
    if out_of_time():
        run.logger.info("run.time_limit_s (%g s) reached: training stopped after an %s, with a checkpoint",
                        config.run.time_limit_s, trainer.update)
    return policy, run.read_metrics()


def train_on_rank(config: TrainConfig, parallel: DataParallel, *, task: SceneTask, device: str) -> bool:
    """A data-parallel rank other than 0: receive rank 0's resumed state (:func:`train_in_run`), train alongside
    it and write nothing (a first Ctrl-C stops every rank at the end of the iteration, with rank 0's checkpoint).
    Returns whether this rank's Ctrl-C stopped it."""
    state = parallel.broadcast_object(None)
    stop = StopRequest(TRAINERS[config.trainer].update)
    out_of_time = _time_limit(config.run.time_limit_s)
    with ctrl_c_stops_at_update_end(stop):
        TRAINERS[config.trainer].train(config.env, config.algorithm, state=state, device=device, progress=False,
                                       should_stop=lambda: stop() or out_of_time(), task=task, parallel=parallel)
    return stop.stop_requested


def data_parallel_config(config: TrainConfig, parallel: DataParallel, device: str | None = None) -> TrainConfig:
    """``config`` for a run over ``parallel``'s ranks: ``algorithm.batch_shards`` fixed to the world size where it
    was left to it (so the run folder's ``config.yaml`` says how its random streams were split, and a resume on
    another world size that divides it gives the same policy).

    Raises:
        ConfigError: the trainer does not train data-parallel, the device is neither cpu nor cuda, or the batch
            does not split over the ranks.
    """
    if not parallel.distributed:
        return config
    if device is not None and not (device == "cpu" or device.startswith("cuda")):
        raise ConfigError(f"torchrun: data-parallel training runs on cpu (gloo) or cuda (NCCL), not --device {device}")
    if not TRAINERS[config.trainer].data_parallel:
        parallel_ones = [name for name, trainer in TRAINERS.items() if trainer.data_parallel]
        raise ConfigError(f"torchrun: trainer {config.trainer!r} trains in one process; data-parallel training "
                          f"(WORLD_SIZE {parallel.world_size}) is for {', '.join(parallel_ones)}")
    algorithm = config.algorithm
    shards = algorithm.batch_shards or parallel.world_size
    if algorithm.batch_size % parallel.world_size or shards % parallel.world_size:
        raise ConfigError(f"torchrun: algorithm.batch_size {algorithm.batch_size} in {shards} shards "
                          f"(algorithm.batch_shards) cannot be split evenly over {parallel.world_size} ranks")
    return replace(config, algorithm=replace(algorithm, batch_shards=shards))


def training_budget(config: TrainConfig) -> str:
    """The run's training budget in words for reports: "200 iterations", "200 iterations or 150 s"."""
    budget = TRAINERS[config.trainer].budget(config.algorithm)
    limit = config.run.time_limit_s
    return budget if limit is None else f"{budget} or {limit:g} s"


def _time_limit(seconds: float | None) -> Callable[[], bool]:
    """A clock started now: ``True`` once ``seconds`` have passed (never, for ``None``)."""
    if seconds is None:
        return lambda: False
    deadline = time.perf_counter() + seconds
    return lambda: time.perf_counter() >= deadline


def default_out(config: TrainConfig) -> Path:
    """``runs/<run.name>``, or ``runs/<scene>__<trainer>__<seed>__<time>``."""
    return Path("runs") / (config.run.name or run_name(config.env.scene, config.trainer, config.seed))


def run(config: TrainConfig, out: str | Path, options: RunOptions, *,
        on_metrics: Callable[[dict[str, Any]], None] | None = None) -> int:
    """Train, evaluate and report into the run folder ``out`` (``options.resume``: go on with it); prints the
    headline; ``on_metrics`` sees each metrics row as it is logged. Returns 0; 130 after a Ctrl-C (the checkpoint
    and the metric rows are kept); 1 if training diverged (the last finite checkpoint is kept) or every update was
    skipped (the summary says so)."""
    import sys

    from spnets_gym.physics import set_threads

    check(config)
    parallel = DataParallel()
    if launched_by_torchrun():  # one of several ranks: rank 0 runs this job, the others only train beside it
        config = data_parallel_config(config, DataParallel(world_size=int(os.environ["WORLD_SIZE"])),
                                      options.device)  # checked before joining the group
        parallel = init_from_environment(options.device)
        if options.device.startswith("cuda"):  # one GPU per rank, whichever --device cuda[:k] said
            options = replace(options, device=f"cuda:{os.environ.get('LOCAL_RANK', '0')}")
    if config.run.threads is not None:
        set_threads(config.run.threads)
    began = time.perf_counter()
    task = config.env.task(device=options.device)  # built once: the trainer (apg) and the evaluation share it
    if task.scene.device.type == "cpu":  # a fresh machine: the scene's kernels compiled in parallel processes now
        scene, dtype = config.env.scene, config.env.dtype
        # the differentiable trainers' batches (the SB3 trainers' vector envs compile their own part when made)
        batches = (part_label(scene, dtype),) if TRAINERS[config.trainer].differentiable else ()
        compile_ahead((part_label(f"{scene} env", dtype), *batches, part_label("camera", dtype)))
    if not parallel.is_main:
        logging.getLogger("spnets_gym").setLevel(logging.WARNING)  # rank 0 logs the run
        try:
            stopped = train_on_rank(config, parallel, task=task, device=options.device)
        except KeyboardInterrupt:
            return 130
        return 130 if stopped else 0
    opened = RunDir.open(out) if options.resume else RunDir.create(out, force=options.force)
    with opened as run_dir:
        try:
            policy, rows = train_in_run(config, run_dir, task=task, device=options.device, progress=options.progress,
                                        parallel=parallel if parallel.distributed else None, on_metrics=on_metrics)
        except KeyboardInterrupt:
            print(f"interrupted: the last checkpoint and the metrics are kept in {out}", file=sys.stderr)
            return 130
        except TrainingDiverged as error:
            kept = "no checkpoint" if not run_dir.has_checkpoint() else "its last finite checkpoint"
            run_dir.logger.error("%s; the run keeps %s", error, kept)
            run_dir.write_summary({"trainer": config.trainer, "scene": config.env.scene, "diverged": str(error),
                                   "diverged_at": error.steps})
            print(f"train.py train: error: {error}; {kept} is kept in {out}", file=sys.stderr)
            return 1
        plot_learning_curve(rows, run_dir.plot_path("learning_curve.png"), title=f"{config.trainer} on {config.env.scene}",
                            trainer=config.trainer,
                            env_steps_per_iteration=TRAINERS[config.trainer].env_steps_per_iteration(config.algorithm))
        sets = evaluate_sets(lambda: policy, task, config.evaluation, run_dir, stream="eval",
                             progress=options.progress)
        updates = [row for row in rows if "train/skipped" in row]
        skipped = sum(bool(row["train/skipped"]) for row in updates)
        summary = {"trainer": config.trainer, "scene": config.env.scene, "obs_mode": config.env.obs_mode,
                   "metrics_rows": len(rows), "last": rows[-1] if rows else {}, "sets": sets}
        if updates:
            summary["updates"], summary["updates_skipped"] = len(updates), skipped
        if parallel.distributed:  # how the batch's random streams were split (APGConfig.batch_shards)
            summary["data_parallel"] = {"world_size": parallel.world_size,
                                        "batch_shards": config.algorithm.batch_shards}
        if updates and skipped == len(updates):
            summary["warning"] = ("every update was skipped (non-finite loss or gradient): the evaluated policy is "
                                  "the untrained network")
            run_dir.logger.error("%s", summary["warning"])
        run_dir.write_summary(summary)
        budget = training_budget(config)
        write_results(run_dir, results_record(
            command=options.command, scene=config.env.scene, what=f"{config.trainer}, {budget}", sets=sets,
            covers=covers(config.evaluation, training=f" (training seed {config.seed})"),
            wall_seconds=time.perf_counter() - began, device=options.device))
    print(json.dumps({"trainer": config.trainer, "last": summary["last"], "evaluation": headline(sets)}, indent=2))
    print(f"wrote {out}/: config.yaml, metrics.csv, learning_curve.png, checkpoints/, "
          + ", ".join(f"{config.env.scene}_{name}.{{md,json,png,mp4}}" for name in sets))
    if "warning" in summary:
        print(f"train.py train: error: {summary['warning']}", file=sys.stderr)
        return 1
    return 0
