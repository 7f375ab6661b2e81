#!/usr/bin/env python
"""Report: a scene's metrics under its scripted controller (batch means), with config overrides: e.g. friction on/off.

    python benchmarks/reports/scene_scripted.py pouring [--batch 5] [--steps N] [--seed 0] [--set key=value ...]
                                                [--json results/scene_scripted_<scene>.json]

The variation is sampled from ``--seed`` except for pouring, whose targets are spread evenly over
[target_grams_min, target_grams_max]. ``--steps`` defaults to the scene's ``episode_steps``. ``--set`` takes
dotted keys and YAML values as in ``plate_scripted.py`` (``--set friction.static=0.5 friction.kinetic=0.4``).
Prints each metric's batch mean and values and writes ``results/scene_scripted_<scene>.json``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

if not __package__:  # run as a file: run the harness by its path; it puts the repository root on sys.path
    import runpy

    runpy.run_path(str(Path(__file__).resolve().parents[1] / "harness.py"))

from benchmarks.harness import RESULTS, add_threads_argument, apply_overrides, set_threads, write_results  # noqa: E402


def main() -> None:
    import torch

    from spnets_gym.config import to_dict
    from spnets_gym.scenes import SCENES, load_scene_config, make_scene

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("scene", choices=sorted(SCENES))
    parser.add_argument("--config", type=Path, default=None, help="scene YAML (default: the code defaults)")
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE")
    parser.add_argument("--batch", type=int, default=5)
    parser.add_argument("--steps", type=int, default=None)
    parser.add_argument("--seed", type=int, default=0)
    add_threads_argument(parser, 2)
    parser.add_argument("--label", default="")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    set_threads(args.threads)

    raw = apply_overrides(to_dict(load_scene_config(args.scene, args.config)), args.set)
    scene = make_scene(args.scene, raw)
    generator = torch.Generator().manual_seed(args.seed)
    variation = None
    if args.scene == "pouring":
        cfg = scene.config
        variation = {"target_grams": torch.linspace(cfg.target_grams_min, cfg.target_grams_max, args.batch)}
    state = scene.initial_state(args.batch, variation=variation, generator=generator)
    steps = args.steps if args.steps is not None else scene.config.episode_steps
    started = time.perf_counter()
    with torch.no_grad():
        for _ in range(steps):
            state = scene.step(state, scene.scripted_control(state))
    seconds = time.perf_counter() - started
    metrics = {name: value.double().tolist() for name, value in scene.metrics(state).items()}
    print(f"{args.scene} scripted, {steps} steps, B = {args.batch}, seed {args.seed}, friction {scene.spnet.friction}, "
          f"overrides {args.set or 'none'} ({seconds:.1f} s)")
    for name, values in metrics.items():
        print(f"  {name:>24} mean {sum(values) / len(values):9.3f}   " + " ".join(f"{v:8.3f}" for v in values))
    path = args.json or RESULTS / f"scene_scripted_{args.scene}.json"
    write_results(path, {"scene": args.scene, "label": args.label, "overrides": args.set, "steps": steps,
                         "batch": args.batch, "seed": args.seed, "friction": scene.spnet.friction,
                         "metrics": metrics, "seconds": seconds})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
