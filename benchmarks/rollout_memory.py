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
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _worker(particles: int, steps: int, checkpoint: bool) -> dict:
    import torch

    from benchmarks.step_time import _peak_rss_mb, _rss_mb, block_world

    net, positions, velocities, translation, rotation = block_world(particles, iterations=3, device="cpu",
                                                                    dtype="float32")
    with torch.no_grad():
        for _ in range(5):
            positions, velocities = net(positions, velocities, translation, rotation)
    baseline = _rss_mb()
    velocities = velocities.clone().requires_grad_()
    started = time.perf_counter()
    trajectory_p, trajectory_v = net.rollout(positions, velocities, steps, poses=lambda t: (translation, rotation),
                                             checkpoint=checkpoint)
    loss = trajectory_p[-1].square().sum() + trajectory_v[-1].square().sum()
    loss.backward()
    seconds = time.perf_counter() - started
    gradient = velocities.grad
    return {"particles": int(positions.shape[1]), "steps": steps, "checkpoint": checkpoint,
            "peak_mb": _peak_rss_mb() - baseline, "seconds": seconds,
            "gradient_finite": bool(torch.isfinite(gradient).all()), "gradient_norm": float(gradient.norm())}


def main() -> None:
    from benchmarks.step_time import emit_record, run_worker

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--particles", type=int, default=9000)
    parser.add_argument("--steps", type=int, default=50)
    parser.add_argument("--json", type=Path, default=ROOT / "results" / "rollout_memory.json")
    parser.add_argument("--worker", choices=["plain", "checkpoint"], default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker is not None:
        emit_record(_worker(args.particles, args.steps, args.worker == "checkpoint"))
        return
    records = []
    print(f"{'particles':>9} {'steps':>5} {'variant':>10} {'peak MB':>8} {'seconds':>8} {'finite':>6}")
    for variant in ("checkpoint", "plain"):
        command = [sys.executable, __file__, "--worker", variant, "--particles", str(args.particles),
                   "--steps", str(args.steps)]
        record = run_worker(command, variant)
        if record is None:
            continue
        records.append(record)
        print(f"{record['particles']:>9} {record['steps']:>5} {variant:>10} {record['peak_mb']:8.0f} "
              f"{record['seconds']:8.2f} {str(record['gradient_finite']):>6}", flush=True)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(records, indent=2))
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
