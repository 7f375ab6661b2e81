#!/usr/bin/env python
"""Where a scene step goes: ATen operations and milliseconds, fused scene SDF against the PyTorch reference.

    python benchmarks/step_profile.py [--scenes plate pouring catching] [--batch 1] [--steps 20]
                                      [--horizon 10] [--threads 1] [--json PATH]

For every scene at its default size (float32, scripted controls, after ``MID_TASK_STEPS`` steps so that
the liquid touches the objects) and for both physics paths (``fused``: the compiled kernels,
:mod:`spnets_gym.physics.fused_sdf` for the scene SDF and :mod:`spnets_gym.physics.fused_pass` for the solver
passes and the viscosity; ``reference``: the PyTorch path, ``physics.fused_collisions/fused_solver: false``):

* ``ops/step``: ATen operations one step launches (no grad), counted with a dispatch mode;
* ``top``: the three functions of the package whose code launches the most of them;
* ``ms/step``: median forward time (no grad);
* ``MPC iter``: median time of one gradient-MPC iteration, a ``--horizon``-step rollout with the scene
  loss and its backward pass w.r.t. the controls (``B = --batch``).

Both paths run in the same process on the same states, so the ratios are from one run.
"""

from __future__ import annotations

import argparse
import collections
import statistics
import sys
import time
from pathlib import Path

if not __package__:  # run as a file: this folder is on sys.path, and the harness puts the repository root there
    import harness  # noqa: F401

from benchmarks.harness import (RESULTS, add_threads_argument, print_row, set_threads, table_row,  # noqa: E402
                                write_results)

WIDTHS = (9, 5, 9, 8, 8, 11)

#: The two physics paths: the compiled kernels (the default) and the PyTorch reference they are tested against.
PATHS = {"reference": {"fused_collisions": False, "fused_solver": False}, "fused": {}}


def _count_ops(step) -> tuple[int, list[tuple[str, int]]]:
    """ATen operations of ``step()`` and the package functions that launch the most."""
    import torch
    from torch.utils._python_dispatch import TorchDispatchMode

    leaf: collections.Counter[str] = collections.Counter()

    class Count(TorchDispatchMode):
        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            frame = sys._getframe(1)
            while frame is not None and "spnets_gym" not in frame.f_code.co_filename:
                frame = frame.f_back
            name = "other" if frame is None else f"{Path(frame.f_code.co_filename).stem}.{frame.f_code.co_name}"
            leaf[name] += 1
            return func(*args, **(kwargs or {}))

    with torch.no_grad(), Count():
        step()
    return sum(leaf.values()), leaf.most_common(3)


def _median_ms(function, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        started = time.perf_counter()
        function()
        times.append(time.perf_counter() - started)
    return 1000 * statistics.median(times)


def main() -> None:
    import torch

    from benchmarks.cases import MID_TASK_STEPS, mid_task_state
    from spnets_gym.scenes import make_scene

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", nargs="+", default=["plate", "pouring", "catching"], choices=sorted(MID_TASK_STEPS))
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--steps", type=int, default=20, help="timed forward steps per path")
    parser.add_argument("--horizon", type=int, default=10)
    parser.add_argument("--iterations", type=int, default=5, help="timed MPC iterations per path")
    add_threads_argument(parser, 1)
    parser.add_argument("--json", type=Path, default=RESULTS / "step_profile.json")
    args = parser.parse_args()
    set_threads(args.threads)
    records = []
    print(table_row(("scene", "N", "path", "ops/step", "ms/step", "MPC iter ms"), WIDTHS) + "  top launchers")
    for name in args.scenes:
        ratios = {}
        for path, physics in PATHS.items():
            scene = make_scene(name, {"physics": physics})
            state = mid_task_state(scene, args.batch)
            control = scene.scripted_control(state)

            def forward() -> None:
                with torch.no_grad():
                    scene.step(state, control)

            def mpc_iteration() -> None:
                controls = torch.zeros(args.horizon, args.batch, scene.control_dim, requires_grad=True)
                loss, _ = scene.horizon_loss(state, controls)
                loss.sum().backward()

            forward()  # warm-up (and the kernels' compilation)
            mpc_iteration()
            ops, top = _count_ops(forward)
            ms = _median_ms(forward, args.steps)
            mpc_ms = _median_ms(mpc_iteration, args.iterations)
            record = {"scene": name, "path": path, "batch": args.batch, "particles": state.positions.shape[1],
                      "ops_per_step": ops, "ms_per_step": ms, "mpc_iteration_ms": mpc_ms, "horizon": args.horizon,
                      "top_launchers": top, "threads": args.threads}
            records.append(record)
            ratios[path] = record
            launchers = ", ".join(f"{k} {v}" for k, v in top)
            print(table_row((name, record["particles"], path, ops, f"{ms:.2f}", f"{mpc_ms:.1f}"), WIDTHS)
                  + "  " + launchers, flush=True)
        ref, fused = ratios["reference"], ratios["fused"]
        print_row(("", "", "ratio", f"{ref['ops_per_step'] / fused['ops_per_step']:.1f}",
                   f"{ref['ms_per_step'] / fused['ms_per_step']:.2f}",
                   f"{ref['mpc_iteration_ms'] / fused['mpc_iteration_ms']:.2f}"), WIDTHS)
    write_results(args.json, records)
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
