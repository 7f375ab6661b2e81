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
import json
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))



def main() -> None:
    import torch
    from spnets_gym.physics import set_threads

    from benchmarks.cases import mid_task_state
    from spnets_gym.policies.evaluate import paper_variations, stack_variations
    from spnets_gym.policies.mpc import GradientMPC, MPCConfig
    from spnets_gym.scenes import load_scene_config, make_scene

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    paper_scenes = ["plate", "pouring", "catching"]
    parser.add_argument("--scenes", nargs="+", default=paper_scenes, choices=paper_scenes)
    parser.add_argument("--iterations", nargs="+", type=int, default=[1, 2, 3])
    parser.add_argument("--steps", type=int, default=5)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--json", type=Path, default=ROOT / "results" / "mpc_iterations.json")
    args = parser.parse_args()
    set_threads(args.threads)
    records = []
    print(f"{'scene':>9} {'B':>3} {'iterations':>10} {'s/step':>8} {'ratio to 1':>10}")
    for name in args.scenes:
        scene = make_scene(name, load_scene_config(name))
        variations = paper_variations(name)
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
            print(f"{name:>9} {state.batch_size:>3} {iterations:>10} {seconds:8.2f} {seconds / base:10.2f}", flush=True)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(records, indent=2))
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
