"""Command-line entry point (``python train.py …`` or ``spnets-gym …``).

Sub-commands (each writes a run folder, :class:`spnets_gym.runs.RunDir`, at ``--out``):
    simulate   the quick-start job: a block of liquid falling into a box (picture, video, metrics)
    identify   learn fluid parameters from ground-truth sequences (paper §5.1; plot, table, metrics)
    preview    a scene under its scripted controller (video, metrics); also ``python -m spnets_gym.preview``
    evaluate   a policy (gradient MPC, scripted, zero, or a trained run's: --run) on a scene's paper variation set
    train      train a policy: apg (analytic policy gradients), ppo or sac (Stable-Baselines3); run folder, curve, report
    perceive   train SOLVEPERCEPTION (paper 5.4, App. E); track the pours open vs closed loop (IOU table, video)

Exit status:
    0  the job ran (and passed its own check);
    1  the job ran and failed its own check (``simulate``: the liquid went non-finite or left the box),
       or an unexpected error, shown with its traceback;
    2  a usage error, found before the job starts: a bad argument, a missing config file, an unknown
       config key or an out-of-range value (a one-line message on stderr, no traceback). A
       :class:`~spnets_gym.config.ConfigError` raised later is a usage error too.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

from spnets_gym.config import ConfigError, load_yaml, load_yaml_text

__all__ = ["USAGE_ERRORS", "build_parser", "command_main", "main"]

#: What is reported as a usage error (exit 2) while a command resolves its config and arguments.
USAGE_ERRORS: tuple[type[Exception], ...] = (ConfigError, ValueError, FileNotFoundError)

Job = Callable[[], int]


def _check_device(device: str) -> str:
    """``device`` if torch knows it and it is available here; else a :class:`ConfigError` naming it."""
    import torch

    try:
        kind = torch.device(device).type
    except RuntimeError as error:
        raise ConfigError(f"--device {device!r} is not a torch device (e.g. cpu, cuda, cuda:1): {error}") from None
    if kind == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"--device {device!r}: CUDA is not available in this torch build or on this machine")
    if kind == "mps" and not torch.backends.mps.is_available():
        raise ConfigError(f"--device {device!r}: MPS is not available on this machine")
    return device


# ----------------------------------------------------------------------------------------------- simulate
def _simulate_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", type=Path, default=None,
                        help="YAML file with FallingBlockConfig fields (default: built-in defaults)")
    parser.add_argument("--out", type=Path, default=Path("runs/falling_block"), help="run folder")
    parser.add_argument("--device", default="cpu", help="torch device, e.g. cpu or cuda")
    parser.add_argument("--steps", type=int, default=None, help="override the number of steps")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")


def _simulate(args: argparse.Namespace) -> Job:
    from spnets_gym.simulate import FallingBlockConfig, run_falling_block

    config = load_yaml(FallingBlockConfig, args.config) if args.config else FallingBlockConfig()
    if args.steps is not None:
        config = replace(config, steps=args.steps)
    device = _check_device(args.device)

    def job() -> int:
        summary = run_falling_block(config, args.out, device=device, progress=not args.no_progress)
        print(json.dumps({k: summary[k] for k in ("particles", "liquid_grams", "steps", "ms_per_step", "finite",
                                                   "inside_box")}, indent=2))
        print(f"wrote {args.out / summary['files']['video']}, {args.out / 'final.png'}, {args.out / 'metrics.csv'}")
        return 0 if summary["finite"] and summary["inside_box"] else 1

    return job


# ----------------------------------------------------------------------------------------------- identify
def _identify_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", type=Path, default=None,
                        help="YAML file with IdentifyConfig fields, e.g. configs/identify/ladle.yaml "
                             "(default: built-in defaults)")
    parser.add_argument("--out", type=Path, default=Path("runs/identify"), help="run folder")
    parser.add_argument("--device", default="cpu", help="torch device, e.g. cpu or cuda")
    parser.add_argument("--iterations", type=int, default=None, help="override the number of Adam iterations")
    parser.add_argument("--sequences", type=int, nargs="+", default=None,
                        help="override which sequences (indices into truths) are run")
    parser.add_argument("--losses", nargs="+", choices=["l1", "projection"], default=None,
                        help="override which losses are run")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bars")


def _identify(args: argparse.Namespace) -> Job:
    from spnets_gym.identify import IdentifyConfig, run_identify

    config = load_yaml(IdentifyConfig, args.config) if args.config else IdentifyConfig()
    overrides = {"iterations": args.iterations, "losses": tuple(args.losses) if args.losses else None,
                 "sequences": tuple(args.sequences) if args.sequences else None}
    config = replace(config, **{k: v for k, v in overrides.items() if v is not None})
    device = _check_device(args.device)

    def job() -> int:
        summary = run_identify(config, args.out, device=device, progress=not args.no_progress)
        print(json.dumps({"runs": [{k: run[k] for k in ("sequence", "loss", "truth", "final", "rel_error")}
                                   for run in summary["runs"]], "wall_seconds": summary["wall_seconds"]}, indent=2))
        print(f"wrote {args.out / 'errors.png'}, {args.out / 'final_errors.md'}, {args.out / 'summary.json'}, "
              f"{args.out / 'history.csv'}")
        return 0

    return job


# ------------------------------------------------------------------------------------------------ preview
def _preview_arguments(parser: argparse.ArgumentParser) -> None:
    # No choices=: listing the scenes would import them (and torch) for every --help.
    parser.add_argument("scene", help="scene name, e.g. pouring (an unknown name lists the known ones)")
    parser.add_argument("--out", type=Path, default=None,
                        help="run folder (default: runs/preview/<scene>), or a video path ending in .mp4 or .gif")
    parser.add_argument("--steps", type=int, default=None, help="steps (default: the scene's episode length)")
    parser.add_argument("--config", type=Path, default=None, help="scene YAML (default: code defaults)")
    parser.add_argument("--every", type=int, default=2, help="write a frame every this many steps")
    parser.add_argument("--format", choices=["mp4", "gif"], default="mp4",
                        help="video format when --out is a folder")
    parser.add_argument("--seed", type=int, default=0, help="seed of the scene's initial state")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")


def _preview(args: argparse.Namespace) -> Job:
    from spnets_gym.preview import preview_paths, run_preview
    from spnets_gym.scenes import load_scene_config

    out = args.out if args.out is not None else Path("runs/preview") / args.scene
    preview_paths(args.scene, out, video_format=args.format)
    if args.every < 1:
        raise ValueError(f"--every must be >= 1, got {args.every}")
    if args.steps is not None and args.steps < 0:
        raise ValueError(f"--steps must be >= 0, got {args.steps}")
    scene_config = load_scene_config(args.scene, args.config)

    def job() -> int:
        summary = run_preview(args.scene, out, steps=args.steps, config=scene_config, frame_every=args.every,
                              seed=args.seed, progress=not args.no_progress, video_format=args.format)
        print(json.dumps(summary, indent=2))
        return 0

    return job


# ----------------------------------------------------------------------------------------------- evaluate
def _evaluate_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--policy", default="mpc", help="mpc (gradient MPC), scripted or zero")
    parser.add_argument("--run", type=Path, default=None,
                        help="a training run folder (train.py train ...): evaluate its trained policy on its scene")
    parser.add_argument("--config", type=Path, default=None,
                        help="YAML file with ControlConfig fields, e.g. configs/control/pouring.yaml")
    parser.add_argument("--scene", default=None, help="the scene (overrides the config's env.scene)")
    parser.add_argument("--out", type=Path, default=None, help="run folder (default: runs/evaluate/<scene>_<policy>)")
    parser.add_argument("--quick", action="store_true",
                        help="a few variations and steps (minutes on 2 cores; for trying it out and tests)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a config value, e.g. --set mpc.iterations=3 (YAML value syntax; repeatable)")
    parser.add_argument("--device", default="cpu", help="torch device, e.g. cpu or cuda")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")


def parse_set_options(pairs: list[str]) -> dict:
    """``["a.b=3", "c=[1, 2]"]`` → ``{"a": {"b": 3}, "c": [1, 2]}`` (values in YAML syntax); ``ValueError`` if malformed."""
    result: dict = {}
    for pair in pairs:
        key, sep, text = pair.partition("=")
        if not sep or not key or any(not part for part in key.split(".")):
            raise ValueError(f"--set expects KEY=VALUE with a dotted key, got {pair!r}")
        node = result
        *parents, leaf = key.split(".")
        for part in parents:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ValueError(f"--set {pair!r}: {part!r} is set both as a value and as a section")
        node[leaf] = load_yaml_text(text)
    return result


def _evaluate(args: argparse.Namespace) -> Job:
    from spnets_gym.config import from_dict, merge, read_yaml
    from spnets_gym.policies.control import POLICIES, ControlConfig, run_control

    make = None
    if args.run is not None:  # a trained run: its env, its evaluation settings, its checkpoint
        from spnets_gym.policies.training import load_run_policy, policy_file, read_run_config

        if args.config is not None:
            raise ValueError("--run reads the run's config.yaml; change it with --set, not --config")
        args.policy, trained = read_run_config(args.run)
        policy_file(args.run, args.policy)  # a run without a checkpoint is a usage error, found now
        config = ControlConfig(env=trained.env, evaluation=trained.evaluation)
        run_path = args.run
        make = lambda task: load_run_policy(run_path, task, device=device)  # noqa: E731
    elif args.policy not in POLICIES:
        raise ValueError(f"--policy {args.policy!r} is not one of {list(POLICIES)}")
    else:
        data = read_yaml(args.config) if args.config else {}
        config = from_dict(ControlConfig, data)
    overrides = parse_set_options(args.overrides)
    if args.scene is not None:
        overrides.setdefault("env", {})["scene"] = args.scene
    if args.quick:
        overrides.setdefault("evaluation", {})["quick"] = True
    if overrides:
        config = merge(config, overrides)
    if config.env.scene != "catching" and "clockwise" in config.evaluation.sets:
        raise ValueError("evaluation.sets: 'clockwise' exists for catching only")
    config.env.scene_config()  # a bad preset or override is a usage error, found before the job starts
    device = _check_device(args.device)
    out = args.out if args.out is not None else Path("runs/evaluate") / f"{config.env.scene}_{args.policy}"
    if args.run is not None and args.out is None:
        out = args.run / "evaluate"

    def job() -> int:
        summary = run_control(config, args.policy, out, device=device, progress=not args.no_progress, make=make)
        headline = {name: {k: v for k, v in s.items() if not isinstance(v, dict)} for name, s in summary["sets"].items()}
        print(json.dumps(headline, indent=2))
        print(f"wrote {out}/: " + ", ".join(f"{config.env.scene}_{name}.{{md,json,png,mp4}}" for name in summary["sets"])
              + ", metrics.csv, summary.json")
        return 0

    return job


# -------------------------------------------------------------------------------------------------- train
def _train_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("algorithm", help="apg (analytic policy gradients), ppo or sac (Stable-Baselines3)")
    parser.add_argument("--config", type=Path, default=None,
                        help="YAML trainer config (sections env, algorithm, run, evaluation), "
                             "e.g. configs/train/catching_apg.yaml (default: built-in defaults)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a config value, e.g. --set algorithm.iterations=3 (YAML value syntax; repeatable)")
    parser.add_argument("--out", type=Path, default=None,
                        help="run folder (default: runs/<scene>__<algo>__<seed>__<time>, or runs/<run.name>)")
    parser.add_argument("--resume", action="store_true",
                        help="go on with the run at --out from its last checkpoint (its config.yaml, plus --set)")
    parser.add_argument("--device", default="cpu", help="torch device, e.g. cpu or cuda")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bars")


def _train(args: argparse.Namespace) -> Job:
    from spnets_gym.config import read_yaml, to_dict
    from spnets_gym.policies.training import read_run_config, resolve_train_config, run_training, train_config_class

    train_config_class(args.algorithm)  # an unknown algorithm is a usage error
    overrides = parse_set_options(args.overrides)
    if args.resume:
        if args.out is None:
            raise ValueError("--resume needs --out (the run folder to go on with)")
        if args.config is not None:
            raise ValueError("--resume reads the run's config.yaml; change it with --set, not --config")
        algorithm, saved = read_run_config(args.out)
        if algorithm != args.algorithm:
            raise ValueError(f"--resume: the run at {args.out} was trained with {algorithm!r}, not {args.algorithm!r}")
        data = {k: v for k, v in to_dict(saved).items()}
    else:
        data = read_yaml(args.config) if args.config else {}
    config = resolve_train_config(args.algorithm, data, overrides)
    device = _check_device(args.device)
    out = args.out
    if out is None:
        from spnets_gym.runs import run_name

        seed = getattr(config.algorithm, "seed", 0)
        out = Path("runs") / (config.run.name or run_name(config.env.scene, args.algorithm, seed))

    def job() -> int:
        try:
            summary = run_training(args.algorithm, config, out, resume=args.resume, device=device,
                                   progress=not args.no_progress)
        except KeyboardInterrupt:
            print(f"interrupted: the last checkpoint and the metrics are kept in {out}", file=sys.stderr)
            return 130
        headline = {name: {k: v for k, v in s.items() if not isinstance(v, dict)} for name, s in summary["sets"].items()}
        print(json.dumps({"trainer": args.algorithm, "last": summary["last"], "evaluation": headline}, indent=2))
        print(f"wrote {out}/: config.yaml, metrics.csv, learning_curve.png, checkpoints/, "
              + ", ".join(f"{config.env.scene}_{name}.{{md,json,png,mp4}}" for name in summary["sets"]))
        return 0

    return job


# ----------------------------------------------------------------------------------------------- perceive
def _perceive_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", type=Path, default=None,
                        help="YAML file with PerceptionConfig sections (sequences, constraint, training, evaluation, "
                             "run), e.g. configs/perception/pouring.yaml (default: built-in defaults, the paper's)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a config value, e.g. --set training.window=10 (YAML value syntax; repeatable)")
    parser.add_argument("--out", type=Path, default=None,
                        help="run folder (default: runs/perception__<seed>__<time>, or runs/<run.name>)")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bars")


def _perceive(args: argparse.Namespace) -> Job:
    from spnets_gym.config import from_dict, merge, read_yaml
    from spnets_gym.perception.train import PerceptionConfig, run_perception

    config = from_dict(PerceptionConfig, read_yaml(args.config) if args.config else {})
    overrides = parse_set_options(args.overrides)
    if overrides:
        config = merge(config, overrides)
    out = args.out
    if out is None:
        from spnets_gym.runs import run_name

        out = Path("runs") / (config.run.name or run_name("perception", config.training.seed))

    def job() -> int:
        summary = run_perception(config, out, progress=not args.no_progress)
        print(json.dumps({k: summary[k] for k in ("iou", "iou_particle", "ms_per_step", "wall_seconds")}, indent=2))
        print(f"wrote {out}/: " + ", ".join(summary["files"]))
        return 0

    return job


#: command -> (help, adds its arguments, resolves them into a job; raises USAGE_ERRORS)
COMMANDS: dict[str, tuple[str, Callable[[argparse.ArgumentParser], None], Callable[[argparse.Namespace], Job]]] = {
    "simulate": ("simulate a block of liquid falling into a box", _simulate_arguments, _simulate),
    "identify": ("learn fluid parameters from data (paper 5.1, appendix D.1)", _identify_arguments, _identify),
    "preview": ("run a scene's scripted controller; write a video and its metrics", _preview_arguments, _preview),
    "evaluate": ("evaluate a policy on a scene's paper variation set (paper 5.2, appendix D.2)",
                 _evaluate_arguments, _evaluate),
    "train": ("train a policy: apg (analytic policy gradients, paper 5.3), ppo or sac (Stable-Baselines3)",
              _train_arguments, _train),
    "perceive": ("train SOLVEPERCEPTION and track liquid with perception in the loop (paper 5.4, appendix E)",
                 _perceive_arguments, _perceive),
}


def build_parser(prog: str = "train.py") -> argparse.ArgumentParser:
    """The parser of all sub-commands."""
    parser = argparse.ArgumentParser(prog=prog, description="spnets-gym: differentiable liquids for robot learning")
    commands = parser.add_subparsers(dest="command", required=True)
    for name, (help_text, add_arguments, _) in COMMANDS.items():
        add_arguments(commands.add_parser(name, help=help_text, description=help_text))
    return parser


def _execute(command: str, args: argparse.Namespace, prog: str) -> int:
    try:
        job = COMMANDS[command][2](args)
    except USAGE_ERRORS as error:
        print(f"{prog}: error: {error}", file=sys.stderr)
        return 2
    try:
        return job()
    except ConfigError as error:  # a config problem found late is still the user's to fix, not a bug
        print(f"{prog}: error: {error}", file=sys.stderr)
        return 2


def main(argv: list[str] | None = None) -> int:
    """``python train.py <command> ...``; returns the exit status (see the module docstring)."""
    args = build_parser().parse_args(argv)
    return _execute(args.command, args, f"train.py {args.command}")


def command_main(command: str, argv: list[str] | None = None, *, prog: str | None = None) -> int:
    """One sub-command as a program of its own (``python -m spnets_gym.preview ...``)."""
    help_text, add_arguments, _ = COMMANDS[command]
    parser = argparse.ArgumentParser(prog=prog or command, description=help_text)
    add_arguments(parser)
    return _execute(command, parser.parse_args(argv), parser.prog)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
