#!/usr/bin/env python
"""Cold start from an empty kernel cache: each scene's first env step, and compiling everything ahead of time.

Each measurement runs in a fresh worker process whose Numba cache (``NUMBA_CACHE_DIR``) is a new empty folder,
so nothing compiled before is reused (the machine code of every ``cache=True`` kernel is written there instead of
next to the kernel modules):

* ``first step`` per scene: ``gym.make("SPNets/<Scene>-v0")``, ``reset`` and the first ``step`` (float32, pixels,
  the env's defaults), and a second ``step`` for comparison (the same process, warm). ``gym.make`` compiles the
  step's kernels ahead in parallel processes (``spnets_gym.physics.kernel_manifest.compile_ahead``);
  ``SPNETS_GYM_COMPILE_JOBS=1 python benchmarks/cold_start.py`` leaves them to the first step, as before;
* ``warm-up``: ``python -m spnets_gym.warmup --jobs J`` (every kernel the scenes, gradient MPC and the trainers
  use in float32, :mod:`spnets_gym.warmup`; ``J`` processes compiling at once, for each ``J`` of ``--warmup-jobs``,
  by default 1 and the warm-up's default), its total and each of its lines as it prints them, and the processes'
  CPU time (``user + sys`` of the finished children).

Writes ``results/cold_start.json``. One run is a few minutes of compiling per process on 2 cores.

    python benchmarks/cold_start.py                              # every scene's first step, then the warm-up
    python benchmarks/cold_start.py --scenes catching --no-warmup
    python benchmarks/cold_start.py --scenes --warmup-jobs 1 2 1 2   # the warm-up alone, alternated
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

if not __package__:  # run as a file: this folder is on sys.path, and the harness puts the repository root there
    import harness  # noqa: F401

from benchmarks.harness import RESULTS, markdown_table, write_results  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SCENES = ("plate", "pouring", "catching")  # the scenes with a registered env
ENV_IDS = {"plate": "SPNets/Plate-v0", "pouring": "SPNets/Pouring-v0", "catching": "SPNets/Catching-v0"}

_FIRST_STEP = """
import json, sys, time
began = time.perf_counter()
import benchmarks.harness  # noqa: F401  (this tree's envs and policies, not the install's)
import gymnasium as gym
import spnets_gym  # noqa: F401  (registers the envs)
imported = time.perf_counter()
env = gym.make(sys.argv[1])
env.reset(seed=0)
made = time.perf_counter()
env.step(env.action_space.sample() * 0)
first = time.perf_counter()
env.step(env.action_space.sample() * 0)
second = time.perf_counter()
print(json.dumps({"import_s": imported - began, "make_reset_s": made - imported, "first_step_s": first - made,
                  "second_step_s": second - first, "total_s": first - began}))
"""


def _environment(cache: str, threads: int) -> dict[str, str]:
    env = dict(os.environ, NUMBA_CACHE_DIR=cache, SPNETS_GYM_QUIET_COMPILE="1", OMP_NUM_THREADS=str(threads),
               NUMBA_NUM_THREADS=str(threads))
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), env.get("PYTHONPATH", "")]))
    return env


def _run_from_empty_cache(command: list[str], threads: int, what: str) -> tuple[str, float, float]:
    """Run ``command`` in a fresh process whose kernel cache is a new empty folder: ``(stdout, wall seconds, CPU
    seconds of it and its children)``.

    Raises:
        RuntimeError: the process failed (with its stderr's tail).
    """
    with tempfile.TemporaryDirectory(prefix="spnets-cold-") as cache:
        before = os.times()
        began = time.perf_counter()
        done = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, env=_environment(cache, threads))
        seconds = time.perf_counter() - began
        after = os.times()
    if done.returncode:
        raise RuntimeError(f"{what} failed:\n{done.stderr[-3000:]}")
    cpu = (after.children_user - before.children_user) + (after.children_system - before.children_system)
    return done.stdout, seconds, cpu


def first_step(scene: str, threads: int) -> dict:
    """A fresh process's import, ``make`` + ``reset``, first and second step [s] from an empty kernel cache."""
    out, _, _ = _run_from_empty_cache([sys.executable, "-c", _FIRST_STEP, ENV_IDS[scene]], threads,
                                      f"{scene}: the first-step worker")
    return {"scene": scene, **json.loads(out.strip().splitlines()[-1])}


def warmup(threads: int, jobs: int) -> dict:
    """``python -m spnets_gym.warmup --jobs <jobs>`` from an empty kernel cache: its wall and CPU time and its
    printed lines."""
    command = [sys.executable, "-c", "import benchmarks.harness, runpy; "  # this tree's envs and policies
               "runpy.run_module('spnets_gym.warmup', run_name='__main__', alter_sys=True)", "--jobs", str(jobs)]
    out, seconds, cpu = _run_from_empty_cache(command, threads, "the warm-up")
    return {"jobs": jobs, "total_s": seconds, "cpu_s": cpu, "output": out.strip().splitlines()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", nargs="*", default=list(SCENES), choices=SCENES,
                        help="the scenes whose first step to time (none: only the warm-up)")
    parser.add_argument("--no-warmup", dest="warmup", action="store_false", help="skip the ahead-of-time warm-up")
    parser.add_argument("--warmup-jobs", nargs="+", type=int, default=None,
                        help="the warm-up's --jobs, one warm-up from an empty cache for each, in this order "
                             "(default: 1 and the warm-up's default)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--out", type=Path, default=RESULTS / "cold_start.json")
    args = parser.parse_args()
    rows: list[dict] = []
    if args.warmup_jobs is None:
        from spnets_gym.physics.kernel_manifest import default_jobs

        args.warmup_jobs = list(dict.fromkeys([1, default_jobs()]))
    from spnets_gym.physics.kernel_manifest import JOBS_ENV

    result = {"args": {"scenes": args.scenes, "threads": args.threads, "warmup_jobs": args.warmup_jobs,
                       "compile_jobs_env": os.environ.get(JOBS_ENV)},
              "first_step": rows}
    for scene in args.scenes:
        rows.append(first_step(scene, args.threads))
        row = rows[-1]
        print(f"{scene}: first step {row['first_step_s']:.1f} s (import {row['import_s']:.1f} s, make + reset "
              f"{row['make_reset_s']:.1f} s), second step {1000 * row['second_step_s']:.1f} ms", flush=True)
        write_results(args.out, result)  # after every part: a stopped run keeps what it measured
    table = "" if not rows else markdown_table(
        ["scene", "import s", "make + reset s", "first step s", "second step ms", "to the first step s"],
        [[r["scene"], f"{r['import_s']:.1f}", f"{r['make_reset_s']:.1f}", f"{r['first_step_s']:.1f}",
          f"{1000 * r['second_step_s']:.1f}", f"{r['total_s']:.1f}"] for r in rows])
    if args.warmup:
        runs = result["warmups"] = []
        for jobs in args.warmup_jobs:
            runs.append(warmup(args.threads, jobs))
            print(f"warm-up --jobs {jobs}: {runs[-1]['total_s']:.1f} s ({runs[-1]['cpu_s']:.1f} s of CPU)", flush=True)
            write_results(args.out, result)
        warmups = markdown_table(["warm-up from an empty cache", "wall s", "CPU s (all its processes)"],
                                 [[f"`python -m spnets_gym.warmup --jobs {r['jobs']}`", f"{r['total_s']:.1f}",
                                   f"{r['cpu_s']:.1f}"] for r in runs])
        table += ("\n\n" if table else "") + warmups
        for run in runs:
            table += f"\n\n`--jobs {run['jobs']}`:\n" + "\n".join(f"    {line}" for line in run["output"])
    write_results(args.out, result, markdown=table + "\n")
    print(table)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
