"""Compile the CPU kernels ahead of time: ``python -m spnets_gym.warmup [--scenes pouring,plate] [--float64]``.

The physics step's compiled kernels (Numba) are compiled on their first call for each argument types and cached
in ``__pycache__`` next to the kernel modules (see :mod:`spnets_gym.physics._compiled`); on a fresh machine that
is minutes of the first ``env.step()`` and of the first MPC plan. This module makes the calls that compile what
the scenes, gradient MPC and the trainers use, part by part, and prints what each part did and how long it took:

- each paper scene (plate, pouring, catching, ladle) at its code-default resolution (100–1920 particles): one
  copy (the kernels' one-thread variants) and a batch of at least ``PARALLEL_MIN_PARTICLES`` particles (the
  batch-parallel variants, as the trainers' and vector envs' batches run), each two steps without a gradient
  and the metrics (the env's step), the density (identification, validation), and two steps with one backward
  pass (MPC and the gradient trainers);
- ``large``: the first scene picked, refined to 2500+ particles, one copy: the kernels that share one large
  system's pairs between threads (chunks) and the parallel pair operations, the same calls;
- ``mpc``: one :class:`~spnets_gym.policies.mpc.GradientMPC` plan on the first scene picked that has controls;
- ``camera``: a camera observation (the label image) of the first scene picked.

float32 (the envs' type); with ``--float64`` float64 too (gradient checks and system identification use it).
Running it again is quick: everything then loads from the cache.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from typing import Any, Callable, Sequence

from spnets_gym.registry import SCENES

#: The scenes it warms up by default: every scene of the table (the paper's plate, pouring, catching, ladle).
PAPER_SCENES = tuple(SCENES)
#: Particles the ``large`` part aims at (a single copy whose pairs the chunked kernels share between threads).
LARGE_PARTICLES = 2500


def _parse_scenes(text: str) -> list[str]:
    names = [name.strip() for name in text.split(",") if name.strip()]
    unknown = [name for name in names if name not in PAPER_SCENES]
    if unknown or not names:
        raise argparse.ArgumentTypeError(f"unknown scene(s) {', '.join(unknown) or '(none)'}; "
                                         f"choose from {', '.join(PAPER_SCENES)}")
    return list(dict.fromkeys(names))


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m spnets_gym.warmup",
        description="Compile (or load from the cache) the CPU kernels that the scenes, gradient MPC and the "
                    "trainers use, so the first env.step() or MPC plan does not wait for Numba.")
    parser.add_argument("--scenes", type=_parse_scenes, default=list(PAPER_SCENES),
                        help=f"comma-separated scenes to warm up (default: {','.join(PAPER_SCENES)})")
    parser.add_argument("--float64", action="store_true",
                        help="also compile the float64 kernels (gradient checks, identification)")
    return parser


def _blocks_batch(particles: int) -> int:
    """The smallest batch (>= 2) whose pass runs the batch-parallel kernels (see ``fused_pass._Plan``)."""
    from spnets_gym.physics._compiled import compiled_kernels

    threshold = getattr(compiled_kernels("_pass_kernels_numba"), "PARALLEL_MIN_PARTICLES", 1024)
    return max(2, math.ceil(threshold / max(particles, 1)))


def _exercise(scene: Any, batch: int) -> None:
    """``batch`` copies: two steps without a gradient, two with a gradient and one backward pass."""
    import torch

    state = scene.initial_state(batch, generator=torch.Generator().manual_seed(0))
    control = torch.zeros(batch, scene.control_dim, dtype=scene.dtype)
    with torch.no_grad():  # the env's step and its info; the density of identification and validation
        scene.metrics(scene.step(scene.step(state, control), control))
        scene.spnet.density(state.positions)
    controls = torch.zeros(2, batch, scene.control_dim, dtype=scene.dtype, requires_grad=True)
    loss, _ = scene.horizon_loss(state, controls)
    loss.sum().backward()  # the controls' and the fluid parameters' gradients


def _scene_part(name: str, dtype: Any) -> str:
    from spnets_gym.scenes import make_scene

    scene = make_scene(name, dtype=dtype)
    count = scene.particle_count
    batch = _blocks_batch(count)
    _exercise(scene, 1)
    _exercise(scene, batch)
    return f"{count} particles, batch 1 and {batch}: 2 steps + metrics + density, then 2 steps + backward each"


def _large_part(name: str, dtype: Any) -> str:
    import torch

    from spnets_gym.physics.neighbors import NeighborList
    from spnets_gym.scenes import load_scene_config, make_scene

    config = load_scene_config(name)
    resolution = config.resolution
    count = make_scene(name, dtype=dtype).particle_count
    if count < LARGE_PARTICLES:  # particles grow with the resolution cubed; quarter steps
        resolution *= math.ceil(4 * (LARGE_PARTICLES / count) ** (1 / 3)) / 4
    scene = make_scene(name, {"resolution": resolution}, dtype=dtype)
    _exercise(scene, 1)
    # The chunk split of a pair list the search did not lay out (e.g. a subset of it): its kernel, on no pairs.
    none = torch.zeros(0, dtype=torch.long)
    NeighborList(none, none, 1, 1, 1.0).scatter_chunks  # noqa: B018 - computing it is the point
    return (f"{name} at resolution {resolution:g} ({scene.particle_count} particles), batch 1: the same calls, "
            "and a chunk split")


def _mpc_part(names: Sequence[str], dtype: Any) -> str:
    import torch

    from spnets_gym.scenes import make_scene

    scene = next((s for s in (make_scene(name, dtype=dtype) for name in names) if s.control_dim), None)
    if scene is None:  # the ladle has no controls
        return "skipped: no scene picked has controls"
    from spnets_gym.policies.mpc import GradientMPC, MPCConfig

    name = scene.name
    planner = GradientMPC(scene, MPCConfig(horizon=2, iterations=1))
    action = planner.plan(scene.initial_state(1, generator=torch.Generator().manual_seed(0)))
    return f"{name}: one plan (horizon 2, 1 iteration), action {tuple(action.shape)}"


def _camera_part(name: str, dtype: Any) -> str:
    from spnets_gym.scenes import make_scene

    scene = make_scene(name, dtype=dtype)
    image = scene.observe(scene.initial_state(1))
    return f"{name}: label image {tuple(image.shape[1:])}, {int(image.sum())} liquid pixels"


def main(argv: Sequence[str] | None = None) -> int:
    """Run the warm-up (see the module docs); returns the exit status."""
    args = _parser().parse_args(argv)
    started = time.perf_counter()
    import torch

    from spnets_gym.physics import _compiled

    first = _compiled.compilations()
    kernels = _compiled.compiled_kernels("_pass_kernels_numba")
    if kernels is None:
        print("spnets_gym.warmup: Numba is not installed: the step runs its PyTorch path, nothing to compile.")
        return 0
    _compiled.skip_compile_notice()  # this says it itself
    cache = _compiled.cache_directory(kernels.correction) or "__pycache__"
    dtypes = [torch.float32, torch.float64] if args.float64 else [torch.float32]
    scenes = args.scenes
    parts: list[tuple[str, Callable[[], str]]] = []
    for dtype in dtypes:
        kind = str(dtype).removeprefix("torch.")
        parts += [(f"{name} {kind}", lambda name=name, dtype=dtype: _scene_part(name, dtype)) for name in scenes]
        parts += [(f"large {kind}", lambda dtype=dtype: _large_part(scenes[0], dtype)),
                  (f"mpc {kind}", lambda dtype=dtype: _mpc_part(scenes, dtype)),
                  (f"camera {kind}", lambda dtype=dtype: _camera_part(scenes[0], dtype))]
    print(f"spnets_gym.warmup: compiling the CPU kernels of the physics step, or loading them from the cache in "
          f"{cache} ({len(parts)} parts; on a fresh machine about 2–3 minutes on 2 cores per float type, "
          f"more under load; seconds once cached)", flush=True)
    for index, (label, run) in enumerate(parts, 1):
        print(f"[{index}/{len(parts)}] {label} ...", flush=True)
        before, start = _compiled.compilations(), time.perf_counter()
        what = run()
        compiled = _compiled.compilations() - before
        source = f"{compiled} kernel compilations" if compiled else "all from the cache"
        print(f"[{index}/{len(parts)}] {label}: {what}; {time.perf_counter() - start:.1f} s ({source})", flush=True)
    total = _compiled.compilations() - first
    print(f"spnets_gym.warmup: done in {time.perf_counter() - started:.1f} s "
          f"({f'{total} kernel compilations, cached for the next runs' if total else 'everything was cached'})",
          flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
