#!/usr/bin/env python
"""APG iteration time and env steps/s: one process (1 and 2 threads) against ``torchrun`` data-parallel ranks.

    python benchmarks/data_parallel.py [--config configs/train/catching_apg_demo.yaml] [--iterations 30]
                                       [--ranks 2] [--set key=value ...] [--json PATH]

Each mode trains the config for ``--iterations`` iterations through ``train.py train apg`` (quick final
evaluation, no video) in a fresh process and reads the run's ``metrics.jsonl``: the median
``time/iteration_s`` after the first ``--warmup`` iterations, env steps/s (``B · T`` over it), and under
``torchrun`` the median ``time/all_reduce_s`` (the gradient's all-reduce with the wait for the slowest rank) and
its share of the iteration. Every mode uses ``algorithm.batch_shards = --ranks``, so all simulate the same
start states. A last row times the bare all-reduce of a tensor of the policy's size over the ranks (gloo).
The modes run one after another (never two at once: on 2 cores they would slow each other).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

if not __package__:  # run as a file: this folder is on sys.path, and the harness puts the repository root there
    import harness  # noqa: F401

from benchmarks.harness import (RESULTS, ROOT, emit_record, markdown_table, print_row, run_worker,  # noqa: E402
                                write_results)

WIDTHS = ("<26", 7, 8, 12, 12, 13, 10, 9)


def _train(mode: str, ranks: int, threads: int, args: argparse.Namespace, folder: Path) -> dict:
    out = folder / mode
    sets = [f"algorithm.iterations={args.iterations}", f"algorithm.batch_shards={args.ranks}",
            "algorithm.eval_every=null", "algorithm.checkpoint_every=1000000", f"run.threads={threads}",
            "evaluation.quick=true", "evaluation.video=false", *args.set]
    command = ["train.py", "train", "apg", "--config", str(args.config), "--out", str(out), "--no-progress"]
    for assignment in sets:
        command += ["--set", assignment]
    launcher = [sys.executable] if ranks == 1 else [sys.executable, "-m", "torch.distributed.run", "--standalone",
                                                   "--nproc-per-node", str(ranks)]
    env = {**os.environ, "OMP_NUM_THREADS": str(threads)}
    began = time.perf_counter()
    done = subprocess.run(launcher + command, cwd=ROOT, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - began
    if done.returncode != 0:
        raise SystemExit(f"{mode} failed:\n{done.stderr[-3000:]}")
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    rows = [row for row in rows if "time/iteration_s" in row][args.warmup:]
    config = json.loads(json.dumps(__import__("yaml").safe_load((out / "config.yaml").read_text())))
    batch, horizon = config["algorithm"]["batch_size"], config["algorithm"]["horizon"]
    iteration = statistics.median(row["time/iteration_s"] for row in rows)
    reduce = statistics.median(row["time/all_reduce_s"] for row in rows) if ranks > 1 else None
    return {"mode": mode, "ranks": ranks, "threads_per_rank": threads, "iterations_timed": len(rows),
            "batch_size": batch, "horizon": horizon, "iteration_s": iteration,
            "env_steps_per_s": batch * horizon / iteration, "all_reduce_s": reduce,
            "all_reduce_share": None if reduce is None else reduce / iteration, "job_wall_s": wall}


def _all_reduce_worker(numel: int, repeats: int) -> None:
    """Under torchrun: the median seconds of an all-reduce of ``numel`` float32 (gloo)."""
    import torch
    import torch.distributed as dist

    torch.set_num_threads(1)
    dist.init_process_group("gloo")
    tensor = torch.ones(numel)
    times = []
    for _ in range(repeats + 2):
        dist.barrier()
        began = time.perf_counter()
        dist.all_reduce(tensor)
        times.append(time.perf_counter() - began)
    if dist.get_rank() == 0:
        emit_record({"numel": numel, "all_reduce_s": statistics.median(times[2:])})
    dist.destroy_process_group()


def _policy_size(config: Path, sets: list[str]) -> int:
    from spnets_gym.jobs.base import parse_set_options, resolve_config
    from spnets_gym.config import read_yaml
    from spnets_gym.jobs.train import TrainConfig
    from spnets_gym.policies.apg import make_network

    train = resolve_config(TrainConfig, read_yaml(config), parse_set_options(sets), source=config)
    return sum(p.numel() for p in make_network(train.env.task(), train.algorithm).parameters())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", type=Path, default=ROOT / "configs/train/catching_apg_demo.yaml")
    parser.add_argument("--iterations", type=int, default=30)
    parser.add_argument("--warmup", type=int, default=3, help="first iterations left out of the medians")
    parser.add_argument("--ranks", type=int, default=2)
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="a train.py --set override")
    parser.add_argument("--json", type=Path, default=RESULTS / "data_parallel.json")
    parser.add_argument("--worker", choices=("all_reduce",), help=argparse.SUPPRESS)
    parser.add_argument("--numel", type=int, default=0, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker == "all_reduce":
        _all_reduce_worker(args.numel, repeats=20)
        return
    folder = Path(tempfile.mkdtemp(prefix="data_parallel_"))
    header = ("mode", "ranks", "threads", "iteration s", "env steps/s", "all-reduce s", "share", "job s")
    print_row(header, WIDTHS)
    rows = []
    try:
        modes = (("one process, 1 thread", 1, 1), (f"one process, {args.ranks} threads", 1, args.ranks),
                 (f"torchrun, {args.ranks} ranks × 1 thread", args.ranks, 1))
        for mode, ranks, threads in modes:
            row = _train(mode, ranks, threads, args, folder)
            rows.append(row)
            print_row((mode, ranks, threads, f"{row['iteration_s']:.3f}", f"{row['env_steps_per_s']:.0f}",
                       "" if row["all_reduce_s"] is None else f"{row['all_reduce_s']:.4f}",
                       "" if row["all_reduce_share"] is None else f"{100 * row['all_reduce_share']:.1f} %",
                       f"{row['job_wall_s']:.0f}"), WIDTHS)
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    numel = _policy_size(args.config, args.set)
    bare = run_worker([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node",
                       str(args.ranks), str(Path(__file__).resolve()), "--worker", "all_reduce", "--numel",
                       str(numel)], "bare all-reduce")
    if bare is not None:
        print(f"bare gloo all-reduce of the policy's {numel:,} float32 over {args.ranks} ranks: "
              f"{1e3 * bare['all_reduce_s']:.1f} ms")
    base = rows[0]["iteration_s"]
    table = markdown_table(header + ("speed-up vs 1 thread",), [
        (r["mode"], r["ranks"], r["threads_per_rank"], f"{r['iteration_s']:.3f}", f"{r['env_steps_per_s']:.0f}",
         "" if r["all_reduce_s"] is None else f"{r['all_reduce_s']:.4f}",
         "" if r["all_reduce_share"] is None else f"{100 * r['all_reduce_share']:.1f} %", f"{r['job_wall_s']:.0f}",
         f"{base / r['iteration_s']:.2f}×") for r in rows])
    write_results(args.json, {"config": str(args.config), "sets": args.set, "iterations": args.iterations,
                              "warmup": args.warmup, "rows": rows, "bare_all_reduce": bare,
                              "policy_parameters": numel, "note": "one run of each mode, one after another"},
                  markdown=table + "\n")
    print(f"wrote {args.json} and {args.json.with_suffix('.md')}")


if __name__ == "__main__":
    main()
