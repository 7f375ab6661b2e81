"""The compiled kernels' calls of a workload, recorded for a replay (``kernel_profile.py``, ``kernel_ab.py``).

A workload is a function that runs some of the project's code: one APG rollout of the main job
(:func:`apg_workload`), vector env steps (:func:`env_workload`), or steps of ``step_time.py``'s block with and
without autograd (:func:`block_workload`). :func:`record` runs it once to load (or compile) its kernels, then once
more with every Numba kernel of :data:`~spnets_gym.physics.kernel_manifest.KERNEL_MODULES` wrapped, and returns
each call's module, kernel name and a copy of its arguments, in call order. A replay calls a kernel on fresh
copies (:func:`fresh`): kernels write their outputs (and some inputs) in place.
"""

from __future__ import annotations

import argparse
import importlib
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from benchmarks.harness import ROOT, add_override_argument, load_config

__all__ = ["Call", "add_workload_arguments", "apg_workload", "block_workload", "dispatchers", "env_workload",
           "fresh", "kernel_modules", "record", "workload"]

#: ``(module, kernel, arguments)`` of one recorded kernel call.
Call = tuple[str, str, list[Any]]


def kernel_modules() -> list[Any]:
    """The kernel modules, imported (:data:`~spnets_gym.physics.kernel_manifest.KERNEL_MODULES`)."""
    from spnets_gym.physics.kernel_manifest import KERNEL_MODULES

    return [importlib.import_module(name) for name in KERNEL_MODULES]


def dispatchers(module: Any) -> dict[str, Any]:
    """The module's compiled kernels (Numba dispatchers), by attribute name."""
    from numba.core.registry import CPUDispatcher

    return {name: value for name, value in vars(module).items() if isinstance(value, CPUDispatcher)}


def fresh(arguments: Sequence[Any]) -> list[Any]:
    """A kernel call's arguments with every NumPy array copied (the call may write them)."""
    import numpy as np

    return [a.copy() if isinstance(a, np.ndarray) else a for a in arguments]


def record(run_workload: Callable[[], None]) -> list[Call]:
    """Every compiled-kernel call of ``run_workload()``, after a first run that loads or compiles them (the wrappers
    replace the modules' attributes only while recording: a kernel compiled with a wrapper in place would see it as
    a global)."""
    run_workload()
    calls: list[Call] = []
    saved = []
    for module in kernel_modules():
        for name, kernel in dispatchers(module).items():
            def wrapper(*args: Any, _kernel: Any = kernel, _module: str = module.__name__, _name: str = name) -> Any:
                calls.append((_module, _name, fresh(args)))
                return _kernel(*args)
            saved.append((module, name, kernel))
            setattr(module, name, wrapper)
    try:
        run_workload()
    finally:
        for module, name, kernel in saved:
            setattr(module, name, kernel)
    return calls


def add_workload_arguments(parser: argparse.ArgumentParser) -> None:
    """The workload's arguments: the APG rollout by default, ``--env`` steps or ``--block`` steps instead."""
    parser.add_argument("--config", type=Path, default=ROOT / "configs/train/catching_apg_demo.yaml",
                        help="the APG workload's training config")
    add_override_argument(parser)
    parser.add_argument("--no-grad", action="store_true", help="the APG rollout without autograd")
    parser.add_argument("--env", help="an env id: --steps env steps instead of an APG rollout")
    parser.add_argument("--block", type=int, metavar="N",
                        help="step_time.py's block of ~N particles: --steps forward steps, then one with its backward")
    parser.add_argument("--batch", type=int, default=16, help="the env workload's copies (1: a single env)")
    parser.add_argument("--steps", type=int, default=10, help="the env or block workload's steps")
    parser.add_argument("--obs-mode", default="pixels", help="the env workload's observations")


def workload(args: argparse.Namespace) -> tuple[Callable[[], None], str]:
    """The workload :func:`add_workload_arguments` chose, and a line that says what it is. Raises ``ValueError``
    for arguments that do not make one (for the caller's ``parser.error``)."""
    if args.batch < 1 or args.steps < 1:
        raise ValueError("--batch and --steps must be at least 1")
    if args.env and args.block:
        raise ValueError("choose one workload: --env or --block")
    if args.env:
        return env_workload(args.env, args.batch, args.steps, args.obs_mode)
    if args.block:
        return block_workload(args.block, args.steps)
    return apg_workload(args.config, args.overrides, grad=not args.no_grad)


def apg_workload(config_path: Path, overrides: Sequence[str], *, grad: bool = True) -> tuple[Callable[[], None], str]:
    """One rollout of ``policies.apg._rollout_loss`` (with its backward unless ``grad`` is false) on a training
    config's task, from the start states its first iteration draws."""
    import torch

    from policies import apg
    from spnets_gym.jobs.train import TrainConfig

    config = load_config(TrainConfig, config_path, list(overrides))
    algorithm = config.algorithm
    task = config.env.task()
    network = apg.make_network(task, algorithm)
    pool = None
    if algorithm.start.source == "pool":
        pool = apg.record_pool(task, algorithm.start, torch.Generator().manual_seed(0))
    starts = apg._shard_starts(task, algorithm, [torch.Generator().manual_seed(0)], algorithm.batch_size, pool)

    def run() -> None:
        network.zero_grad(set_to_none=True)
        with torch.set_grad_enabled(grad):
            apg._rollout_loss(task, network, algorithm, starts)

    what = (f"APG rollout {'with its backward' if grad else 'without autograd'}: {task.scene.name}, "
            f"B = {algorithm.batch_size}, T = {algorithm.horizon} ({config_path.name})")
    return run, what


def env_workload(env_id: str, batch: int, steps: int, obs_mode: str) -> tuple[Callable[[], None], str]:
    """``steps`` steps of the env (``batch`` = 1) or vector env with ``batch`` copies, random actions (seeded)."""
    import gymnasium as gym

    import spnets_gym  # noqa: F401  (registers the ids)

    if batch == 1:
        env = gym.make(env_id, obs_mode=obs_mode)
    else:
        env = gym.make_vec(env_id, num_envs=batch, vectorization_mode="vector_entry_point", obs_mode=obs_mode)
    env.reset(seed=0)
    env.action_space.seed(0)

    def run() -> None:
        for _ in range(steps):
            _, _, terminated, truncated, _ = env.step(env.action_space.sample())
            if batch == 1 and (terminated or truncated):
                env.reset()

    return run, f"{steps} steps of {env_id}, B = {batch}, {obs_mode} observations"


def block_workload(particles: int, steps: int) -> tuple[Callable[[], None], str]:
    """``steps`` forward steps of ``step_time.py``'s block (full physics), then one step with its backward (a
    scalar loss of the positions and velocities), from the state 30 steps in."""
    import torch

    from benchmarks.cases import block_world

    net, positions, velocities, translation, rotation = block_world(particles, iterations=3, device="cpu",
                                                                    dtype="float32")
    with torch.no_grad():
        for _ in range(30):
            positions, velocities = net(positions, velocities, translation, rotation)

    def run() -> None:
        p, v = positions, velocities
        with torch.no_grad():
            for _ in range(steps):
                p, v = net(p, v, translation, rotation)
        start = p.clone().requires_grad_(True)
        out_p, out_v = net(start, v, translation, rotation)
        (out_p.square().sum() + out_v.square().sum()).backward()

    return run, (f"the block of {int(positions.shape[1])} particles: {steps} forward steps, then one with its "
                 "backward")
