#!/usr/bin/env python
"""Memory and time of backpropagating through a long rollout of the block scene, with and without checkpointing.

    python benchmarks/rollout_memory.py [--particles 9000] [--steps 50] [--json PATH]

The scene is ``benchmarks/step_time.py``'s block (float32, 3 solver passes, all four terms and the box). After
5 settling steps, a ``--steps``-step rollout (``SPNet.rollout``) from a state that requires a gradient, the loss
``Σ p² + Σ v²`` of the last state, and its backward to the initial velocities. Each variant runs in a fresh worker
process; ``peak MB`` is that worker's peak resident memory growth over the built scene (``ru_maxrss``).
``checkpoint`` recomputes each step's graph in the backward pass (``SPNet(..., checkpoint=True)``).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

if not __package__:  # run as a file: this folder is on sys.path, and the harness puts the repository root there
    import harness  # noqa: F401

from benchmarks.harness import (RESULTS, emit_record, peak_rss_mb, print_row, rss_mb, run_worker,  # noqa: E402
                                write_results)

WIDTHS = (9, 5, 10, 8, 8, 6)


def _worker(particles: int, steps: int, checkpoint: bool) -> dict:
    import torch

    from benchmarks.cases import block_world

    net, positions, velocities, translation, rotation = block_world(particles, iterations=3, device="cpu",
                                                                    dtype="float32")
    with torch.no_grad():
        for _ in range(5):
            positions, velocities = net(positions, velocities, translation, rotation)
    baseline = rss_mb()
    velocities = velocities.clone().requires_grad_()
    started = time.perf_counter()
    trajectory_p, trajectory_v = net.rollout(positions, velocities, steps, poses=lambda t: (translation, rotation),
                                             checkpoint=checkpoint)
    loss = trajectory_p[-1].square().sum() + trajectory_v[-1].square().sum()
    loss.backward()
    seconds = time.perf_counter() - started
    gradient = velocities.grad
    return {"particles": int(positions.shape[1]), "steps": steps, "checkpoint": checkpoint,
            "peak_mb": peak_rss_mb() - baseline, "seconds": seconds,
            "gradient_finite": bool(torch.isfinite(gradient).all()), "gradient_norm": float(gradient.norm())}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--particles", type=int, default=9000)
    parser.add_argument("--steps", type=int, default=50)
    parser.add_argument("--json", type=Path, default=RESULTS / "rollout_memory.json")
    parser.add_argument("--worker", choices=["plain", "checkpoint"], default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker is not None:
        emit_record(_worker(args.particles, args.steps, args.worker == "checkpoint"))
        return
    records = []
    print_row(("particles", "steps", "variant", "peak MB", "seconds", "finite"), WIDTHS)
    for variant in ("checkpoint", "plain"):
        command = [sys.executable, __file__, "--worker", variant, "--particles", str(args.particles),
                   "--steps", str(args.steps)]
        record = run_worker(command, variant)
        if record is None:
            continue
        records.append(record)
        print_row((record["particles"], record["steps"], variant, f"{record['peak_mb']:.0f}",
                   f"{record['seconds']:.2f}", str(record["gradient_finite"])), WIDTHS)
    write_results(args.json, records)
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
