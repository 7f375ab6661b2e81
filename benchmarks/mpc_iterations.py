#!/usr/bin/env python
"""Seconds per real step of gradient MPC against its iterations per step, every scene's paper batch.

    python benchmarks/mpc_iterations.py [--scenes plate pouring catching] [--iterations 1 2 3]
                                        [--steps 5] [--threads 1] [--json PATH]

For each scene: the paper's variation set in one batch (plate B = 8, pouring B = 11, catching B = 8),
advanced by the scripted controller to mid-task (``benchmarks.cases.MID_TASK_STEPS``), then ``--steps`` real steps of
:class:`~spnets_gym.policies.mpc.GradientMPC` (paper settings, T = 10) at each iteration count, all from
the same state in the same process. The time of a whole evaluation scales with this per-step cost
(an episode's length barely depends on the iterations); ``docs/control.md`` reports both.
"""

from __future__ import annotations

import argparse
import statistics
import time
from dataclasses import replace
from pathlib import Path

if not __package__:  # run as a file: this folder is on sys.path, and the harness puts the repository root there
    import harness  # noqa: F401

from benchmarks.harness import RESULTS, add_threads_argument, print_row, set_threads, write_results  # noqa: E402

WIDTHS = (9, 3, 10, 8, 10)


def main() -> None:
    import torch

    from benchmarks.cases import mid_task_state
    from spnets_gym.policies.evaluate import stack_variations
    from spnets_gym.registry import variation_set
    from spnets_gym.policies.mpc import GradientMPC, MPCConfig
    from spnets_gym.scenes import load_scene_config, make_scene

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    paper_scenes = ["plate", "pouring", "catching"]
    parser.add_argument("--scenes", nargs="+", default=paper_scenes, choices=paper_scenes)
    parser.add_argument("--iterations", nargs="+", type=int, default=[1, 2, 3])
    parser.add_argument("--steps", type=int, default=5)
    add_threads_argument(parser, 1)
    parser.add_argument("--json", type=Path, default=RESULTS / "mpc_iterations.json")
    args = parser.parse_args()
    set_threads(args.threads)
    records = []
    print_row(("scene", "B", "iterations", "s/step", "ratio to 1"), WIDTHS)
    for name in args.scenes:
        scene = make_scene(name, load_scene_config(name))
        variations = variation_set(name)
        state = mid_task_state(scene, len(variations), stack_variations(variations))
        base = None
        for iterations in args.iterations:
            planner = GradientMPC(scene, replace(MPCConfig(), iterations=iterations))
            times = []
            current = state
            for _ in range(args.steps + 1):  # the first step warms up
                started = time.perf_counter()
                actions = planner.plan(current)
                with torch.no_grad():
                    current = scene.step(current, actions * planner.limits)
                times.append(time.perf_counter() - started)
            seconds = statistics.median(times[1:])
            base = base or seconds
            records.append({"scene": name, "batch": state.batch_size, "iterations": iterations,
                            "seconds_per_step": seconds, "horizon": planner.config.horizon, "threads": args.threads})
            print_row((name, state.batch_size, iterations, f"{seconds:.2f}", f"{seconds / base:.2f}"), WIDTHS)
    write_results(args.json, records)
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
