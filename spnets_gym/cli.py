"""Command-line entry point (``python train.py …`` or ``spnets-gym …``).

Sub-commands:
    simulate   the quick-start job: a block of liquid falling into a box (picture, video, metrics)
    identify   learn fluid parameters from ground-truth sequences (paper §5.1; plot, table, metrics)
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from spnets_gym.config import ConfigError, load_yaml

__all__ = ["build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="train.py", description="spnets-gym: differentiable liquids for robot learning")
    commands = parser.add_subparsers(dest="command", required=True)
    simulate = commands.add_parser("simulate", help="simulate a block of liquid falling into a box")
    simulate.add_argument("--config", type=Path, default=None,
                          help="YAML file with FallingBlockConfig fields (default: built-in defaults)")
    simulate.add_argument("--out", type=Path, default=Path("runs/falling_block"), help="output folder")
    simulate.add_argument("--device", default="cpu", help="torch device, e.g. cpu or cuda")
    simulate.add_argument("--steps", type=int, default=None, help="override the number of steps")
    simulate.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    identify = commands.add_parser("identify", help="learn fluid parameters from data (paper 5.1, appendix D.1)")
    identify.add_argument("--config", type=Path, default=None,
                          help="YAML file with IdentifyConfig fields, e.g. configs/identify/ladle.yaml "
                               "(default: built-in defaults)")
    identify.add_argument("--out", type=Path, default=Path("runs/identify"), help="output folder")
    identify.add_argument("--device", default="cpu", help="torch device, e.g. cpu or cuda")
    identify.add_argument("--iterations", type=int, default=None, help="override the number of Adam iterations")
    identify.add_argument("--sequences", type=int, nargs="+", default=None,
                          help="override which sequences (indices into truths) are run")
    identify.add_argument("--losses", nargs="+", choices=["l1", "projection"], default=None,
                          help="override which losses are run")
    identify.add_argument("--no-progress", action="store_true", help="hide the progress bars")
    return parser


def _simulate(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from spnets_gym.simulate import FallingBlockConfig, run_falling_block

    config = load_yaml(FallingBlockConfig, args.config) if args.config else FallingBlockConfig()
    if args.steps is not None:
        config = replace(config, steps=args.steps)
    summary = run_falling_block(config, args.out, device=args.device, progress=not args.no_progress)
    print(json.dumps({k: summary[k] for k in ("particles", "liquid_grams", "steps", "ms_per_step", "finite",
                                               "inside_box")}, indent=2))
    print(f"wrote {args.out / summary['files']['video']}, {args.out / 'final.png'}, {args.out / 'metrics.csv'}")
    return 0 if summary["finite"] and summary["inside_box"] else 1


def _identify(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from spnets_gym.identify import IdentifyConfig, run_identify

    config = load_yaml(IdentifyConfig, args.config) if args.config else IdentifyConfig()
    overrides = {"iterations": args.iterations, "losses": tuple(args.losses) if args.losses else None,
                 "sequences": tuple(args.sequences) if args.sequences else None}
    config = replace(config, **{k: v for k, v in overrides.items() if v is not None})
    summary = run_identify(config, args.out, device=args.device, progress=not args.no_progress)
    print(json.dumps({"runs": [{k: run[k] for k in ("sequence", "loss", "truth", "final", "rel_error")}
                               for run in summary["runs"]], "wall_seconds": summary["wall_seconds"]}, indent=2))
    print(f"wrote {args.out / 'errors.png'}, {args.out / 'final_errors.md'}, {args.out / 'summary.json'}, "
          f"{args.out / 'history.csv'}")
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if args.command == "simulate":
            return _simulate(args)
        if args.command == "identify":
            return _identify(args)
    except (ConfigError, ValueError, RuntimeError) as error:  # bad config, --steps, --device, empty images ...
        print(f"error: {error}", file=sys.stderr)
        return 2
    return 2  # pragma: no cover - argparse enforces a command


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
