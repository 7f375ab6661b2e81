#!/usr/bin/env python
"""Report: the plate scene's scripted score, the fraction of the liquid in the target bowl after T steps, per bowl 0–7.

    python benchmarks/reports/plate_scripted.py [--config configs/scenes/plate.yaml] [--set key=value ...]
                                                [--steps 160] [--seeds 0 1 2] [--json results/plate_scripted.json]

One batch of B = 8 (``target_bowl = arange(8)``) per seed, ``scene.scripted_control``, no grad, 2 threads;
with several seeds the table shows the mean over the seeds and each seed's fraction. Prints the table and writes
``results/plate_scripted.json``.

``--set`` overrides config keys (dotted for nested sections, YAML values), e.g.
``--set fluid.viscosity=40 physics.viscosity_limit=1.0 bowl_depth=0.05 friction.static=0.5``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

if not __package__:  # run as a file: run the harness by its path; it puts the repository root on sys.path
    import runpy

    runpy.run_path(str(Path(__file__).resolve().parents[1] / "harness.py"))

from benchmarks.harness import (RESULTS, add_threads_argument, apply_overrides, print_row, set_threads,  # noqa: E402
                                write_results)


def main() -> None:
    import torch
    from spnets_gym.config import to_dict
    from spnets_gym.scenes import load_scene_config, make_scene

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", type=Path, default=None, help="scene YAML (default: the code defaults)")
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE")
    parser.add_argument("--steps", type=int, default=160)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0], help="one B = 8 batch per seed (jitter)")
    add_threads_argument(parser, 2)
    parser.add_argument("--label", default="")
    parser.add_argument("--json", type=Path, default=RESULTS / "plate_scripted.json")
    args = parser.parse_args()
    set_threads(args.threads)

    # Start from the full config (code defaults or the YAML), so that a nested override keeps its siblings.
    raw = apply_overrides(to_dict(load_scene_config("plate", args.config)), args.set)
    scene = make_scene("plate", raw)
    runs = []
    for seed in args.seeds:
        state = scene.initial_state(8, variation={"target_bowl": torch.arange(8)},
                                    generator=torch.Generator().manual_seed(seed))
        started = time.perf_counter()
        with torch.no_grad():
            for _ in range(args.steps):
                state = scene.step(state, scene.scripted_control(state))
        metrics = {k: v.tolist() for k, v in scene.metrics(state).items()}
        runs.append({"seed": seed, "seconds": time.perf_counter() - started, **{
            name: metrics[name] for name in ("fraction_in_target", "fraction_on_ground", "fraction_on_plate")}})
    mean = lambda name, k: sum(run[name][k] for run in runs) / len(runs)  # noqa: E731
    target = [mean("fraction_in_target", k) for k in range(8)]
    seconds = sum(run["seconds"] for run in runs)
    print(f"plate scripted, {args.steps} steps, seeds {args.seeds}, {state.positions.shape[1]} particles, "
          f"friction {scene.spnet.friction}, overrides {args.set or 'none'}")
    widths = (4, 9, 9, 8) + (7,) * len(runs)
    print_row(("bowl", "in target", "on ground", "on plate", *(f"seed {s}" for s in args.seeds)), widths)
    for k in range(8):
        print_row((k, f"{target[k]:.3f}", f"{mean('fraction_on_ground', k):.3f}", f"{mean('fraction_on_plate', k):.3f}",
                   *(f"{run['fraction_in_target'][k]:.2f}" for run in runs)), widths)
    overall = sum(target) / len(target)
    per_seed = [sum(run["fraction_in_target"]) / 8 for run in runs]
    print(f"mean {overall:9.3f}   min {min(target):.3f}   per seed {' '.join(f'{m:.3f}' for m in per_seed)}   "
          f"({seconds:.1f} s, {1000 * seconds / (args.steps * len(runs)):.0f} ms/step)")
    record = {"label": args.label, "config": str(args.config) if args.config else None, "overrides": args.set,
              "steps": args.steps, "seeds": args.seeds, "particles": state.positions.shape[1],
              "friction": scene.spnet.friction, "fraction_in_target": target, "mean": overall, "min": min(target),
              "per_seed_mean": per_seed, "runs": runs}
    write_results(args.json, record)
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
