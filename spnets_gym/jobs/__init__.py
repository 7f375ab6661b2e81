"""The jobs: one module per command, each a config dataclass and ``run(config, out, options) -> exit status``.

================= ======================================== =============================================================
command           module                                   config
================= ======================================== =============================================================
simulate          :mod:`spnets_gym.jobs.simulate`          :class:`~spnets_gym.jobs.simulate.FallingBlockConfig`
identify          :mod:`spnets_gym.jobs.identify`          :class:`~spnets_gym.identify.IdentifyConfig`
identify-external :mod:`spnets_gym.jobs.identify_external` :class:`~spnets_gym.identify_external.ExternalIdentifyConfig`
preview           :mod:`spnets_gym.jobs.preview`           :class:`~spnets_gym.jobs.preview.PreviewConfig`
evaluate          :mod:`spnets_gym.jobs.evaluate`          :class:`~spnets_gym.jobs.evaluate.EvaluateConfig`
train             :mod:`spnets_gym.jobs.train`             :class:`~spnets_gym.jobs.train.TrainConfig`
perceive          :mod:`spnets_gym.jobs.perceive`          :class:`~spnets_gym.perception.train.PerceptionConfig`
sweep             :mod:`spnets_gym.jobs.sweep`             :class:`~spnets_gym.jobs.sweep.SweepConfig`
================= ======================================== =============================================================

A job's module defines ``run(config, out, options)`` (it owns its run folder, :class:`~spnets_gym.jobs.rundir.RunDir`,
and prints its headline), ``default_out(config)`` and optionally ``check(config, out)`` (what would fail late,
raised before any work) and ``base_data(overrides)`` (a config mapping derived from the overrides, e.g.
``evaluate --run``'s trained run). :data:`JOBS` lists them with the command-line flags that are shortcuts for
``--set key=value``; :mod:`spnets_gym.cli` builds the parser from it, and :func:`spnets_gym.jobs.base.resolve_config`
turns ``--config`` + ``--set`` (+ ``--resume``) into the config for every job alike. ``train --seeds 0-4`` (a
job-level option, not a config key) runs the train job once per seed and reports the distribution
(:mod:`spnets_gym.jobs.seeds`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

__all__ = ["Flag", "JobSpec", "JOBS"]


@dataclass(frozen=True)
class Flag:
    """A command-line argument that sets one config key (a shortcut for ``--set key=value``).

    Attributes:
        name: the flag (``"--steps"``) or, for a positional argument, its name (``"scene"``).
        key: the dotted config key it sets.
        help: its ``--help`` line.
        type: converts the text (``None``: a string; ignored with ``const``).
        nargs: argparse's ``nargs`` (``"+"`` for lists, given to the config as a list).
        choices: the values it takes.
        const: a flag without a value that sets ``key`` to this (``--quick`` sets ``evaluation.quick: true``).
    """

    name: str
    key: str
    help: str
    type: Callable[[str], Any] | None = None
    nargs: str | None = None
    choices: tuple[str, ...] | None = None
    const: Any = None


@dataclass(frozen=True)
class JobSpec:
    """One command.

    Attributes:
        help: its one-line description.
        module: the job's module.
        config_class: ``"module:Class"`` of its config.
        config_help: what ``--config`` takes.
        flags: shortcut flags (and at most one positional argument, a name without dashes, first).
        resumable: it takes ``--resume`` (go on with the run at ``--out``).
    """

    help: str
    module: str
    config_class: str
    config_help: str
    flags: tuple[Flag, ...] = ()
    resumable: bool = False


#: command -> its job.
JOBS: dict[str, JobSpec] = {
    "simulate": JobSpec(
        "simulate a block of liquid falling into a box (picture, video, metrics)", "spnets_gym.jobs.simulate",
        "spnets_gym.jobs.simulate:FallingBlockConfig", "FallingBlockConfig fields, e.g. configs/simulate/falling_block.yaml",
        (Flag("--steps", "steps", "the number of steps", int),)),
    "identify": JobSpec(
        "learn fluid parameters from data (paper 5.1, appendix D.1)", "spnets_gym.jobs.identify",
        "spnets_gym.identify:IdentifyConfig", "IdentifyConfig fields, e.g. configs/identify/ladle.yaml",
        (Flag("--iterations", "iterations", "the number of Adam iterations", int),
         Flag("--sequences", "sequences", "which sequences (indices into truths) are run", int, nargs="+"),
         Flag("--losses", "losses", "which losses are run", nargs="+", choices=("l1", "projection", "moments")))),
    "identify-external": JobSpec(
        "learn fluid parameters from another solver's liquid (SPlisHSPlasH; optional extra: spnets-gym[identify]) "
        "and test them on held-out sequences", "spnets_gym.jobs.identify_external",
        "spnets_gym.identify_external:ExternalIdentifyConfig",
        "ExternalIdentifyConfig fields, e.g. configs/identify/splishsplash.yaml",
        (Flag("--iterations", "iterations", "the number of Adam iterations", int),
         Flag("--viscosities", "viscosities", "the truths' kinematic viscosities [m^2/s]", float, nargs="+"))),
    "preview": JobSpec(
        "run a scene's scripted controller; write a video and its metrics", "spnets_gym.jobs.preview",
        "spnets_gym.jobs.preview:PreviewConfig", "PreviewConfig fields (scene, preset, overrides, steps, ...)",
        (Flag("scene", "scene", "scene name, e.g. pouring (an unknown name lists the known ones)"),
         Flag("--preset", "preset", "the scene's YAML config, e.g. configs/scenes/pouring.yaml (default: code defaults)"),
         Flag("--steps", "steps", "steps (default: the scene's episode length)", int),
         Flag("--every", "frame_every", "write a frame every this many steps", int),
         Flag("--format", "video_format", "video format when --out is a folder", choices=("mp4", "gif")),
         Flag("--seed", "seed", "seed of the scene's initial state", int))),
    "evaluate": JobSpec(
        "evaluate a policy on a scene's paper variation set (paper 5.2, appendix D.2)", "spnets_gym.jobs.evaluate",
        "spnets_gym.jobs.evaluate:EvaluateConfig", "EvaluateConfig fields, e.g. configs/control/pouring.yaml",
        (Flag("--policy", "policy", "mpc (gradient MPC), scripted or zero"),
         Flag("--run", "trained_run", "a training run folder (train.py train ...): evaluate its trained policy "
                                      "on its scene"),
         Flag("--scene", "env.scene", "the scene (overrides the config's env.scene)"),
         Flag("--quick", "evaluation.quick", "a few variations and steps: a smoke test, not a result", const=True))),
    "train": JobSpec(
        "train a policy: apg (analytic policy gradients, paper 5.3), distill (gradient MPC distilled into a "
        "network by DAgger), ppo or sac (Stable-Baselines3)",
        "spnets_gym.jobs.train", "spnets_gym.jobs.train:TrainConfig",
        "TrainConfig sections (trainer, env, algorithm, run, evaluation), e.g. configs/train/catching_apg.yaml",
        (Flag("algorithm", "trainer", "apg (analytic policy gradients), distill (DAgger from gradient MPC), ppo or "
                                      "sac (Stable-Baselines3)"),),
        resumable=True),
    "sweep": JobSpec(
        "search a train or evaluate config's settings with Ray Tune (optional extra: spnets-gym[ray])",
        "spnets_gym.jobs.sweep", "spnets_gym.jobs.sweep:SweepConfig",
        "SweepConfig fields (base, parameters, metric, scheduler, ...), e.g. configs/sweeps/catching_apg_lr.yaml",
        (Flag("--address", "address", "a Ray cluster's address (default: RAY_ADDRESS, else a local Ray)"),)),
    "perceive": JobSpec(
        "train SOLVEPERCEPTION and track liquid with perception in the loop (paper 5.4, appendix E)",
        "spnets_gym.jobs.perceive", "spnets_gym.perception.train:PerceptionConfig",
        "PerceptionConfig sections (sequences, constraint, training, evaluation, run), "
        "e.g. configs/perception/pouring.yaml"),
}
