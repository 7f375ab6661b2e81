#!/usr/bin/env python
"""Env steps per second of every registered id: the single env and the batched vector env (B = 1, 4, 16).

    python benchmarks/env_throughput.py [--ids SPNets/Plate-v0 ...] [--batches 1 4 16] [--steps 20]
                                        [--obs-mode pixels] [--threads 2] [--paths fused reference]
                                        [--json PATH]

"env steps/s" counts every copy: a vector step with B copies is B env steps. Random actions, the
default configs, float32, no gradients, after ``--warmup`` steps; ``time.perf_counter`` around
``step`` only (observations, rewards and infos included). Episodes that end are reset (not timed).
``--paths fused reference`` measures every run twice, with the compiled kernels (the default physics: the
fused scene SDF, solver passes and viscosity) and with the PyTorch reference
(``physics.fused_collisions: false``, ``fused_solver: false``), in the same process.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

if not __package__:  # run as a file: this folder is on sys.path, and the harness puts the repository root there
    import harness  # noqa: F401

from benchmarks.harness import RESULTS, add_threads_argument, print_row, set_threads, write_results  # noqa: E402

WIDTHS = (20, 7, 3, 9, 12, 19)


def _env_steps_per_second(env_id: str, obs_mode: str, batch: int | None, steps: int, warmup: int,
                          fused: bool = True) -> float:
    """Env steps per second of the single env (``batch=None``) or of the vector env with ``batch`` copies."""
    import gymnasium as gym

    config = {"physics": {} if fused else {"fused_collisions": False, "fused_solver": False}}
    if batch is None:
        env, copies = gym.make(env_id, obs_mode=obs_mode, config=config), 1
    else:
        env, copies = gym.make_vec(env_id, num_envs=batch, vectorization_mode="vector_entry_point",
                                   obs_mode=obs_mode, config=config), batch
    env.reset(seed=0)
    env.action_space.seed(0)
    elapsed = 0.0
    for k in range(warmup + steps):
        action = env.action_space.sample()
        started = time.perf_counter()
        _, _, terminated, truncated, _ = env.step(action)
        if k >= warmup:
            elapsed += time.perf_counter() - started
        if batch is None and (terminated or truncated):  # the vector env resets its copies itself
            env.reset()
    return copies * steps / elapsed


def main() -> None:
    import torch
    from tqdm import tqdm

    import spnets_gym  # noqa: F401  (registers the ids)
    from spnets_gym.registration import ENV_SPECS

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--ids", nargs="+", default=sorted(ENV_SPECS), choices=sorted(ENV_SPECS))
    parser.add_argument("--batches", nargs="+", type=int, default=[1, 4, 16])
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--obs-mode", default="pixels", choices=["pixels", "state", "dict"])
    add_threads_argument(parser, None, help="torch threads (default: torch's choice)")
    parser.add_argument("--paths", nargs="+", default=["fused"], choices=["fused", "reference"])
    parser.add_argument("--json", type=Path, default=RESULTS / "env_throughput.json")
    args = parser.parse_args()
    set_threads(args.threads)
    jobs = [(env_id, None) for env_id in args.ids] + [(env_id, b) for env_id in args.ids for b in args.batches]
    jobs = [(env_id, batch, path) for env_id, batch in jobs for path in args.paths]
    records = []
    for env_id, batch, path in tqdm(jobs, desc="env throughput", unit="run"):
        rate = _env_steps_per_second(env_id, args.obs_mode, batch, args.steps, args.warmup, fused=path == "fused")
        records.append({"id": env_id, "kind": "single" if batch is None else "vector", "batch": batch or 1,
                        "path": path, "obs_mode": args.obs_mode, "env_steps_per_s": rate,
                        "threads": torch.get_num_threads()})
    print()
    print_row(("id", "kind", "B", "path", "env steps/s", "ms per vector step"), WIDTHS)
    for r in records:
        print_row((r["id"], r["kind"], r["batch"], r["path"], f"{r['env_steps_per_s']:.1f}",
                   f"{1000 * r['batch'] / r['env_steps_per_s']:.1f}"), WIDTHS)
    write_results(args.json, records)
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
