"""Command-line entry point (``python train.py …``, ``python -m spnets_gym …`` or ``spnets-gym …``).

The commands are the jobs of :data:`spnets_gym.jobs.JOBS` (simulate, identify, preview, evaluate, train, perceive,
sweep); each writes a run folder (:class:`spnets_gym.jobs.rundir.RunDir`) at ``--out``. Every command takes
``--config FILE`` (a YAML file of its config), ``--set KEY=VALUE`` (repeatable, YAML value syntax), ``--out``,
``--device``, ``--force`` and ``--no-progress``; its other flags are shortcuts for ``--set`` (``simulate --steps
10`` is ``--set steps=10``), and ``train --resume`` goes on with the run at ``--out``; ``train --seeds 0-4`` (or
``0,2,5``) trains once per seed into ``--out/seed_<k>/`` and writes the distribution over seeds into ``--out``
(:mod:`spnets_gym.jobs.seeds`), ``evaluate --seeds 0-2`` evaluates once per seed of the liquid's start jitter and
merges them (:mod:`spnets_gym.jobs.evaluate_seeds`), and ``--engine ray`` runs those seeds as Ray tasks. Under
``torchrun`` only ``train apg`` runs (data-parallel; :mod:`spnets_gym.policies.parallel`). A new run never starts in
a folder that holds files (an earlier run's would be mixed with it) unless ``--force`` clears it, nor in one another
process is using (``run.lock``).

Exit status:
    0  the job ran (and passed its own check);
    1  the job ran and failed its own check (``simulate``: the liquid went non-finite or left the box),
       or an unexpected error, shown with its traceback;
    2  a usage error, found before the job starts: a bad argument, a missing config file, an unknown
       config key or an out-of-range value (a one-line message on stderr, no traceback). A
       :class:`~spnets_gym.config.ConfigError` raised later is a usage error too;
    130 a training run stopped by Ctrl-C (its last checkpoint and metric rows are kept).

``train --seeds`` exits with 1 when a seed's run failed (after the other seeds ran) and with 130 after a Ctrl-C
(after the current seed's checkpoint).

A full disk while a job writes is said in words (exit 1), not a traceback.
"""

from __future__ import annotations

import argparse
import errno
import importlib
import shlex
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from spnets_gym.config import ConfigError, read_yaml
from spnets_gym.jobs import JOBS, Flag, JobSpec

__all__ = ["USAGE_ERRORS", "build_parser", "main"]

#: What is reported as a usage error (exit 2) while a command resolves its config and arguments.
USAGE_ERRORS: tuple[type[Exception], ...] = (ConfigError, ValueError, FileNotFoundError)


def _add_flag(parser: argparse.ArgumentParser, flag: Flag) -> None:
    if not flag.name.startswith("-"):
        parser.add_argument(flag.name, help=flag.help)
    elif flag.const is not None:
        parser.add_argument(flag.name, dest=flag.key, action="store_const", const=flag.const, default=None,
                            help=flag.help)
    else:
        parser.add_argument(flag.name, dest=flag.key, type=flag.type, nargs=flag.nargs, choices=flag.choices,
                            default=None, metavar=None if flag.choices else flag.name.lstrip("-").upper(),
                            help=f"{flag.help} (--set {flag.key}=...)")


def _add_arguments(parser: argparse.ArgumentParser, job: JobSpec) -> None:
    for flag in job.flags:
        _add_flag(parser, flag)
    parser.add_argument("--config", type=Path, default=None, help=f"YAML file with {job.config_help} "
                        "(default: built-in defaults)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a config value, e.g. --set a.b=3 (YAML value syntax; repeatable)")
    parser.add_argument("--out", type=Path, default=None, help="run folder (default: the job's own)")
    if job.resumable:
        parser.add_argument("--resume", action="store_true",
                            help="go on with the run at --out from its last checkpoint (its config.yaml, plus --set)")
    parser.add_argument("--force", action="store_true",
                        help="replace an earlier run at --out (its files are removed first); without it a non-empty "
                             "--out is refused")
    parser.add_argument("--device", default="cpu", help="torch device, e.g. cpu or cuda")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bars")


#: Commands that take ``--seeds`` -> the config key each seed sets and what it is.
SEEDED = {"train": ("algorithm.seed", "train once per seed (algorithm.seed), each into --out/seed_<k>/, and write "
                                      "the distribution over seeds (seeds.json/.md/.png, results.json) into --out "
                                      "(spnets_gym.jobs.seeds)"),
          "evaluate": ("evaluation.seed", "evaluate once per seed of the liquid's start jitter (evaluation.seed), "
                                          "each into --out/seed_<k>/, and merge them (seeds.json/.md, results.json) "
                                          "into --out (spnets_gym.jobs.evaluate_seeds)")}


def _add_seeds(parser: argparse.ArgumentParser, command: str) -> None:
    """``--seeds`` of ``train`` and ``evaluate``: a job-level option (it runs the job once per seed), not a config
    key."""
    parser.add_argument("--seeds", default=None, metavar="SEEDS",
                        help=SEEDED[command][1] + ": a range 0-4 or a list 0,2,5")
    parser.add_argument("--engine", default="local", choices=("local", "ray"),
                        help="with --seeds: run the seeds one after another (local) or as Ray tasks (ray, the "
                             "optional extra spnets-gym[ray]; same per-seed results)")
    parser.add_argument("--ray-address", default=None, metavar="ADDRESS",
                        help="--engine ray: a Ray cluster's address (default: RAY_ADDRESS, else a local Ray)")
    parser.add_argument("--cpus-per-seed", type=int, default=None, metavar="N",
                        help="--engine ray: CPUs (and threads) of each seed's task (default 1)")


def build_parser(prog: str = "train.py") -> argparse.ArgumentParser:
    """The parser of all commands."""
    parser = argparse.ArgumentParser(prog=prog, description="spnets-gym: differentiable liquids for robot learning")
    commands = parser.add_subparsers(dest="command", required=True)
    for name, job in JOBS.items():
        command = commands.add_parser(name, help=job.help, description=job.help)
        _add_arguments(command, job)
        if name in SEEDED:
            _add_seeds(command, name)
    return parser


def _resolve(job: JobSpec, args: argparse.Namespace) -> tuple[Any, Any, Callable[[], int]]:
    """``(module, config, job)`` of the parsed arguments; raises :data:`USAGE_ERRORS` for usage errors."""
    from spnets_gym.jobs.base import (RunOptions, check_device, parse_set_options, read_run_yaml, resolve_config,
                                      set_dotted)
    from spnets_gym.jobs.rundir import check_new_run_folder, check_not_in_use
    from spnets_gym.registry import import_object

    module = importlib.import_module(job.module)
    overrides = parse_set_options(args.overrides)
    positional: tuple[Flag, Any] | None = None
    for flag in job.flags:
        value = getattr(args, flag.name if not flag.name.startswith("-") else flag.key)
        if value is None:
            continue
        if not flag.name.startswith("-"):
            positional = (flag, value)
        else:
            set_dotted(overrides, flag.key, list(value) if isinstance(value, list) else value, what=flag.name)
    resume = bool(getattr(args, "resume", False))
    from spnets_gym.policies.parallel import launched_by_torchrun, rank_from_environment

    under_torchrun = launched_by_torchrun()
    if under_torchrun and job.module != "spnets_gym.jobs.train":
        raise ValueError("torchrun runs `train` data-parallel; run the other commands as one process")
    if under_torchrun and getattr(args, "seeds", None) is not None:
        raise ValueError("--seeds runs the seeds one after another in one process (or, with --engine ray, as Ray "
                         "tasks); under torchrun, train one seed data-parallel")
    if resume and args.force:
        raise ValueError("--resume goes on with the run at --out; --force would replace it: give one of them")
    seeds: list[int] | None = None
    if getattr(args, "seeds", None) is not None:
        from spnets_gym.jobs.seeds import parse_seeds

        if resume:
            raise ValueError("--seeds starts a new run per seed; --resume goes on with one run: give one of them "
                             "(a seed's run goes on with --resume --out DIR/seed_<k>)")
        section, field = SEEDED[args.command][0].split(".")
        if field in overrides.get(section, {}):
            raise ValueError(f"--seeds sets {section}.{field} of each run; drop --set {section}.{field}")
        seeds = parse_seeds(args.seeds)
    if getattr(args, "engine", "local") != "local" and seeds is None:
        raise ValueError("--engine ray runs the seeds of --seeds as Ray tasks; give --seeds (train.py sweep searches "
                         "settings on Ray)")
    if getattr(args, "engine", "local") != "ray":
        ray_flags = (("--ray-address", getattr(args, "ray_address", None)),
                     ("--cpus-per-seed", getattr(args, "cpus_per_seed", None)))
        given = [flag for flag, value in ray_flags if value is not None]
        if given:
            raise ValueError(f"{' and '.join(given)} set how Ray runs the seeds: add --engine ray")
    if getattr(args, "cpus_per_seed", None) is not None and args.cpus_per_seed < 1:
        raise ValueError(f"--cpus-per-seed must be at least 1, got {args.cpus_per_seed}")
    source: Any = args.config
    if resume:
        if args.out is None:
            raise ValueError("--resume needs --out (the run folder to go on with)")
        if args.config is not None:
            raise ValueError("--resume reads the run's config.yaml; change it with --set, not --config")
        data, source = read_run_yaml(args.out), args.out / "config.yaml"
        if "seeds" in data and job.module == "spnets_gym.jobs.train":
            raise ValueError(f"{args.out} is a multi-seed run (train --seeds): --resume goes on with one seed's run, "
                             f"--out {args.out / 'seed_<k>'}")
    else:
        derived = getattr(module, "base_data", lambda overrides: None)(overrides)
        if derived is not None and args.config is not None:
            raise ValueError(f"{job.module.rsplit('.', 1)[-1]}: the config comes from the run folder; "
                             "change it with --set, not --config")
        data = derived if derived is not None else (read_yaml(args.config) if args.config is not None else {})
    if positional is not None:
        flag, value = positional
        if flag.key in data and data[flag.key] != value:
            raise ConfigError(f"{source or 'the config'} is for {flag.key} {data[flag.key]!r}, not {value!r}")
        data = {flag.key: value, **data}
    config = resolve_config(import_object(job.config_class), data, overrides, source=source)
    options = RunOptions(device=check_device(args.device), progress=not args.no_progress, resume=resume,
                         force=args.force, command=getattr(args, "command_line", None))
    if seeds is None or args.out is not None:
        out = args.out if args.out is not None else module.default_out(config)
    elif args.command == "train":
        from spnets_gym.jobs import seeds as seeds_job

        out = seeds_job.default_out(config, seeds)
    else:
        out = Path(f"{module.default_out(config)}_seeds")
    check = getattr(module, "check", None)
    if check is not None:
        check(config, out)
    if under_torchrun and rank_from_environment() != 0:
        pass  # rank 0 owns the run folder (and checks it); the others only train beside it
    elif resume:
        check_not_in_use(out)
    else:  # a new run: never into another run's files, a file, or a folder another process uses
        folder = getattr(module, "run_folder", lambda config, out: out)(config, out)
        check_new_run_folder(folder, force=args.force)

    def run() -> int:
        if seeds is not None:
            engine = {"engine": args.engine, "address": args.ray_address, "cpus_per_seed": args.cpus_per_seed or 1}
            if args.command == "evaluate":
                from spnets_gym.jobs.evaluate_seeds import run_evaluate_seeds

                return run_evaluate_seeds(config, out, options, seeds, **engine)
            from spnets_gym.jobs.seeds import run_seeds

            return run_seeds(config, out, options, seeds, **engine)
        return module.run(config, out, options)

    return module, config, run


def _execute(command: str, args: argparse.Namespace, prog: str) -> int:
    try:
        _, _, job = _resolve(JOBS[command], args)
    except USAGE_ERRORS as error:
        print(f"{prog}: error: {error}", file=sys.stderr)
        return 2
    try:
        return job()
    except ConfigError as error:  # a config problem found late is still the user's to fix, not a bug
        print(f"{prog}: error: {error}", file=sys.stderr)
        return 2
    except OSError as error:
        if error.errno not in (errno.ENOSPC, errno.EDQUOT):
            raise
        where = f" writing {error.filename}" if error.filename else ""
        print(f"{prog}: error: the disk is full{where}; free space and go on with --resume (training keeps its last "
              f"complete checkpoint: every file is written whole or not at all)", file=sys.stderr)
        return 1


def main(argv: list[str] | None = None) -> int:
    """``python train.py <command> ...``; returns the exit status (see the module docstring)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser().parse_args(argv)
    args.command_line = "python train.py " + shlex.join(argv)
    return _execute(args.command, args, f"train.py {args.command}")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
