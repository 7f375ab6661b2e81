#!/usr/bin/env python
"""Where a compiled step's time goes: the milliseconds of each kernel call site and of everything else.

    python benchmarks/step_breakdown.py [--block 9000] [--physics full] [--steps 200]
    python benchmarks/step_breakdown.py --env SPNets/Catching-v0 [--batch 16] [--steps 200]

``--block N``: forward steps (no grad) of ``benchmarks/step_time.py``'s block of ~N particles (``--physics`` as
there). ``--env ID``: steps of the vector env with ``--batch`` copies, pixel observations, random actions.
After ``--warmup`` steps, each call site below is timed (``time.perf_counter`` around the call, the Python
between it and the kernel included) and summed over ``--steps`` steps:

* ``solver pass``: :meth:`spnets_gym.physics.fused_pass._Plan.correction` (one a solver iteration);
* ``viscosity``: ``_Plan.viscosity``;
* ``scene SDF``: :func:`spnets_gym.physics.fused_sdf._evaluate` and ``_surface_forward`` (walls' queries,
  collisions, ``may_touch``; forward-only walls' queries and collisions take the second);
* ``collision sweep``: ``FusedSceneSDF.sweep`` (the moving objects' sub-steps; its kernel call is not in
  ``scene SDF``);
* ``neighbour search``: ``find_neighbors`` as the step calls it;
* ``the rest``: the step less those: PyTorch operations, the scene's and env's Python, the camera, and the pair
  list's scatter chunks (cut once a list, before the first pass).

Prints a table (ms a step, share, calls a step) and writes JSON. Medians are not meaningful here (the parts are
summed), so run it twice on a noisy machine.
"""

from __future__ import annotations

import argparse
import collections
import time
from pathlib import Path

if not __package__:  # run as a file: this folder is on sys.path, and the harness puts the repository root there
    import harness  # noqa: F401

from benchmarks.cases import PHYSICS, block_world  # noqa: E402
from benchmarks.harness import RESULTS, add_threads_argument, print_row, set_threads, write_results  # noqa: E402

WIDTHS = ("<18", 8, 6, 10)


def _instrument(totals: collections.Counter, calls: collections.Counter) -> None:
    """Wrap the call sites named in the module docs so that each call adds its wall time to ``totals``."""
    import spnets_gym.physics.fused_pass as fused_pass
    import spnets_gym.physics.fused_sdf as fused_sdf
    import spnets_gym.physics.pbf as pbf

    def timed(owner, name: str, label: str) -> None:
        original = getattr(owner, name)

        def wrapper(*args, **kwargs):
            started = time.perf_counter()
            try:
                return original(*args, **kwargs)
            finally:
                totals[label] += time.perf_counter() - started
                calls[label] += 1

        setattr(owner, name, wrapper)

    timed(fused_pass._Plan, "correction", "solver pass")
    timed(fused_pass._Plan, "viscosity", "viscosity")
    timed(fused_sdf, "_evaluate", "scene SDF")
    timed(fused_sdf, "_surface_forward", "scene SDF")
    timed(fused_sdf.FusedSceneSDF, "sweep", "collision sweep")
    timed(pbf, "find_neighbors", "neighbour search")


def _block_stepper(particles: int, physics: str):
    import torch

    net, positions, velocities, translation, rotation = block_world(particles, iterations=3, device="cpu",
                                                                    dtype="float32", physics=physics)
    state = [positions, velocities]

    def step() -> None:
        with torch.no_grad():
            state[0], state[1] = net(state[0], state[1], translation, rotation)

    return step


def _env_stepper(env_id: str, batch: int):
    import gymnasium as gym

    import spnets_gym  # noqa: F401  (registers the ids)

    env = gym.make_vec(env_id, num_envs=batch, vectorization_mode="vector_entry_point", obs_mode="pixels")
    env.reset(seed=0)
    env.action_space.seed(0)
    return lambda: env.step(env.action_space.sample())


def main() -> None:
    from spnets_gym.physics._compiled import retain_freed_memory

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    what = parser.add_mutually_exclusive_group()
    what.add_argument("--block", type=int, default=None, metavar="N", help="the step_time block of ~N particles")
    what.add_argument("--env", default=None, metavar="ID", help="a registered env id (vector env)")
    parser.add_argument("--physics", default="full", choices=sorted(PHYSICS),
                        help="with --block: what the step computes, as step_time.py's --physics")
    parser.add_argument("--batch", type=int, default=16, help="with --env: copies")
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--warmup", type=int, default=20)
    add_threads_argument(parser, 2)
    parser.add_argument("--json", type=Path, default=RESULTS / "step_breakdown.json")
    args = parser.parse_args()
    if args.env is None and args.block is None:
        args.block = 9000
    set_threads(args.threads)
    retain_freed_memory()
    step = _env_stepper(args.env, args.batch) if args.env else _block_stepper(args.block, args.physics)
    for _ in range(args.warmup):
        step()
    totals, calls = collections.Counter(), collections.Counter()
    _instrument(totals, calls)
    started = time.perf_counter()
    for _ in range(args.steps):
        step()
    elapsed = time.perf_counter() - started
    rest = elapsed - sum(totals.values())
    rows = [(label, seconds, calls[label]) for label, seconds in totals.most_common()] + [("the rest", rest, 0)]
    title = f"{args.env} B = {args.batch}" if args.env else f"block of ~{args.block} ({args.physics} physics)"
    print(f"{title}: {1000 * elapsed / args.steps:.2f} ms a step over {args.steps} steps, {args.threads} threads")
    print_row(("part", "ms/step", "share", "calls/step"), WIDTHS)
    for label, seconds, count in rows:
        print_row((label, f"{1000 * seconds / args.steps:.3f}", f"{100 * seconds / elapsed:.1f}%",
                   f"{count / args.steps:.1f}"), WIDTHS)
    record = {"what": title, "steps": args.steps, "threads": args.threads, "ms_per_step": 1000 * elapsed / args.steps,
              "parts": {label: {"ms_per_step": 1000 * seconds / args.steps, "calls_per_step": count / args.steps}
                        for label, seconds, count in rows}}
    write_results(args.json, record)
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
