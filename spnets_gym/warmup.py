"""Compile the CPU kernels ahead of time: ``python -m spnets_gym.warmup [--scenes S,S] [--float64] [--jobs N]``.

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

With ``--jobs N`` (default: the cores, at most 4) it first compiles the parts' kernels in ``N``
processes at once, each a share of the kernel manifest (:mod:`spnets_gym.physics.kernel_manifest`: which kernel
each part calls with which argument types), and then runs the parts, which load them from the cache; a kernel the
manifest lacks is compiled there, as with ``--jobs 1``, and said.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Callable, Sequence

from spnets_gym.registry import SCENES

#: The scenes it warms up by default: every scene of the table (the paper's plate, pouring, catching, ladle).
PAPER_SCENES = tuple(SCENES)
#: A callee that took this long to compile [s] ties the kernels that call it into one family (the manifest).
MANIFEST_SHARED_SECONDS = 0.2
#: Copies of the vector env part (the B = 16 of the env benchmarks; another count may take other kernels too).
VECTOR_ENVS = 16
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
    from spnets_gym.physics.kernel_manifest import MAX_JOBS, default_jobs

    parser.add_argument("--jobs", type=_positive, default=default_jobs(),
                        help="processes that compile at once, each a share of the kernel manifest's kernels "
                             f"(default: the cores, at most {MAX_JOBS}: {default_jobs()}); 1 compiles in this "
                             "process only, in the parts' order")
    parser.add_argument("--write-manifest", action="store_true",
                        help="for maintainers: rewrite spnets_gym/physics/kernel_manifest.json (which kernels "
                             "each part calls, and their compile times) after a kernel's arguments changed; "
                             "minutes, from an empty cache of its own")
    for hidden in ("--compile-worker", "--record-compiles", "--record-used", "--only-part"):
        parser.add_argument(hidden, help=argparse.SUPPRESS)  # internal: the workers and --write-manifest
    return parser


def _positive(text: str) -> int:
    from spnets_gym.physics.kernel_manifest import parse_jobs

    try:
        return parse_jobs(text)
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from None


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


def _env_part(name: str, dtype: Any, *, vector: bool) -> str:
    """The scene's single env (``gym.make``) or vector env of :data:`VECTOR_ENVS` copies: a reset, two steps."""
    import gymnasium as gym

    import spnets_gym  # noqa: F401 - registers the envs

    env_id = SCENES[name].env_id
    if vector:
        env = gym.make_vec(env_id, num_envs=VECTOR_ENVS, vectorization_mode="vector_entry_point", dtype=dtype)
    else:
        env = gym.make(env_id, dtype=dtype)
    env.reset(seed=0)
    for _ in range(2):
        env.step(env.action_space.sample() * 0)
    env.close()
    made = f"make_vec of {VECTOR_ENVS}" if vector else "make"
    return f"{env_id}: {made}, reset and 2 steps (pixels)"


def _typed(run: Callable[..., str], *args: Any, dtype: str, **kwargs: Any) -> Callable[[], str]:
    """A part's body: ``run(*args, <the torch dtype named dtype>, **kwargs)``, torch imported when it runs (the
    warm-up starts its compile workers first, and they import no torch)."""
    def body() -> str:
        import torch

        return run(*args, getattr(torch, dtype), **kwargs)

    return body


def _parts(scenes: Sequence[str], dtypes: Sequence[str]) -> list[tuple[str, Callable[[], str]]]:
    """The warm-up's parts, ``(label, run)``, in order, for each float type (``"float32"``, ``"float64"``): each
    scene's single env (``gym.make``, a reset and two steps: what an env compiles ahead when it is made, first so that
    the manifest times its kernels with their callees) and vector env (:data:`VECTOR_ENVS` copies, the same), each
    scene, then ``large``, ``mpc`` and ``camera``."""
    from spnets_gym.physics.kernel_manifest import part_label

    with_env = [name for name in scenes if SCENES[name].env_id]
    parts: list[tuple[str, Callable[[], str]]] = []
    for dtype in dtypes:
        parts += [(part_label(f"{name} env", dtype), _typed(_env_part, name, dtype=dtype, vector=False))
                  for name in with_env]
        parts += [(part_label(f"{name} vector", dtype), _typed(_env_part, name, dtype=dtype, vector=True))
                  for name in with_env]
        parts += [(part_label(name, dtype), _typed(_scene_part, name, dtype=dtype)) for name in scenes]
        parts += [(part_label("large", dtype), _typed(_large_part, scenes[0], dtype=dtype)),
                  (part_label("mpc", dtype), _typed(_mpc_part, scenes, dtype=dtype)),
                  (part_label("camera", dtype), _typed(_camera_part, scenes[0], dtype=dtype))]
    return parts


def _compile_manifest(labels: Sequence[str], jobs: int) -> None:
    """Compile the manifest's kernels for the parts ``labels`` in ``jobs`` processes (see
    :mod:`spnets_gym.physics.kernel_manifest`)."""
    from spnets_gym.physics import kernel_manifest

    entries = [entry for entry in kernel_manifest.load_manifest() if set(entry.parts) & set(labels)]
    if not entries:
        print("spnets_gym.warmup: the kernel manifest lists none of these parts' kernels: compiling them in "
              "turn", flush=True)
        return
    started = time.perf_counter()
    shares = [share for share in kernel_manifest.schedule(entries, jobs) if share]
    planned = ", ".join(f"{sum(e.seconds for e in share):.0f}" for share in shares)
    print(f"spnets_gym.warmup: {len(entries)} kernels in {len(shares)} processes (about {planned} s of compiling "
          f"each from an empty cache)", flush=True)
    failed = kernel_manifest.compile_in_parallel(entries, jobs, echo=lambda line: print(line, flush=True))
    note = f"; {failed} failed, compiled below instead" if failed else ""
    print(f"spnets_gym.warmup: compiled or loaded in {time.perf_counter() - started:.1f} s{note}", flush=True)


def _record_compiles(path: Path, events: Sequence[tuple[float, Any]], labels: Sequence[str]) -> None:
    """What ``--write-manifest`` needs from the run that compiled everything: the kernels called from Python in
    the order they compiled, each one's compile seconds and linked functions, and the callees heavy enough to
    tie kernels into a family."""
    from spnets_gym.physics import kernel_manifest

    names = {id(d): k for k, d in kernel_manifest.kernel_dispatchers().items()}
    stack: list[tuple[Any, tuple[Any, ...], float]] = []
    order, seconds, callee_seconds = [], {}, {}
    for stamp, event in events:
        data = event.data
        if event.is_start:
            stack.append((data["dispatcher"], tuple(data["args"]), stamp))
            continue
        dispatcher, args, began = stack.pop()
        function = dispatcher.py_func
        if stack:  # a callee: only this package's tie kernels together (Numba's own helpers are everywhere)
            if function.__module__.startswith("spnets_gym."):
                name = function.__qualname__
                callee_seconds[name] = callee_seconds.get(name, 0.0) + stamp - began
        elif id(dispatcher) in names:
            key = kernel_manifest.version_key(names[id(dispatcher)], [kernel_manifest.encode_type(t) for t in args])
            order.append(key)
            seconds[key] = stamp - began
    links = {key: sorted(kernel_manifest.linked_functions(dispatcher, signature))
             for key, (dispatcher, signature) in kernel_manifest.kernel_versions().items()}
    shared = sorted(name for name, spent in callee_seconds.items() if spent >= MANIFEST_SHARED_SECONDS)
    path.write_text(json.dumps({"parts": list(labels), "order": order, "seconds": seconds, "links": links,
                                "shared": shared}))


def _write_manifest() -> int:
    """Regenerate :data:`~spnets_gym.physics.kernel_manifest.MANIFEST`: every part (float32 and float64) run
    once from an empty cache to time the compiles, then each part alone in a process of its own (the cache now
    warm) to see every kernel it calls."""
    import tempfile

    from spnets_gym.physics import kernel_manifest

    command = [sys.executable, "-m", "spnets_gym.warmup", "--float64", "--jobs", "1"]
    with tempfile.TemporaryDirectory(prefix="spnets-manifest-") as folder:
        environment = dict(os.environ, NUMBA_CACHE_DIR=folder, SPNETS_GYM_QUIET_COMPILE="1",
                           **{kernel_manifest.JOBS_ENV: "1"})
        compiles = Path(folder) / "compiles.json"
        print("spnets_gym.warmup --write-manifest: compiling everything from an empty cache ...", flush=True)
        subprocess.run(command + ["--record-compiles", str(compiles)], env=environment, check=True)
        record = json.loads(compiles.read_text())
        used: dict[str, list[str]] = {}
        for label in record["parts"]:
            print(f"spnets_gym.warmup --write-manifest: the kernels of {label} ...", flush=True)
            out = Path(folder) / "used.json"
            subprocess.run(command + ["--only-part", label, "--record-used", str(out)], env=environment,
                           check=True, stdout=subprocess.DEVNULL)
            for key in json.loads(out.read_text()):
                used.setdefault(key, []).append(label)
    keys = [key for key in dict.fromkeys(record["order"]) if key in used] + sorted(set(used) - set(record["order"]))
    family = kernel_manifest.families({key: set(record["links"].get(key, ())) for key in keys},
                                      set(record["shared"]))
    entries = [kernel_manifest.Entry(*kernel_manifest.split_key(key), round(record["seconds"].get(key, 0.0), 2),
                                     kernel_manifest.split_key(family[key])[0], tuple(used[key])) for key in keys]
    kernel_manifest.write_manifest(entries, command="python -m spnets_gym.warmup --write-manifest")
    print(f"spnets_gym.warmup --write-manifest: wrote {len(entries)} kernels to {kernel_manifest.MANIFEST}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Run the warm-up (see the module docs); returns the exit status."""
    args = _parser().parse_args(argv)
    if args.compile_worker:
        from spnets_gym.physics import kernel_manifest

        return kernel_manifest.worker_main(args.compile_worker)
    if args.write_manifest:
        return _write_manifest()
    started = time.perf_counter()
    # No torch before the compile workers start: the kernel modules import none, and the parts import it themselves.
    from spnets_gym.physics import _compiled, kernel_manifest

    first = _compiled.compilations()
    kernels = _compiled.compiled_kernels("_pass_kernels_numba")
    if kernels is None:
        print("spnets_gym.warmup: Numba is not installed: the step runs its PyTorch path, nothing to compile.")
        return 0
    _compiled.skip_compile_notice()  # this says it itself
    cache = _compiled.cache_directory(kernels.correction) or "__pycache__"
    dtypes = ["float32", "float64"] if args.float64 else ["float32"]
    parts = _parts(args.scenes, dtypes)
    if args.only_part:
        parts = [part for part in parts if part[0] == args.only_part]
        if not parts:
            _parser().error(f"--only-part: no part {args.only_part!r}")
    jobs = 1 if args.record_compiles or args.record_used else args.jobs
    if jobs == 1:  # the env parts' gym.make compiles nothing ahead either: this process compiles, in order
        os.environ[kernel_manifest.JOBS_ENV] = "1"
    how = f"{jobs} processes" if jobs > 1 else "1 process"
    print(f"spnets_gym.warmup: compiling the CPU kernels of the physics step, or loading them from the cache in "
          f"{cache} ({len(parts)} parts, {how}; on a fresh machine about 2 minutes on 2 cores per float type in "
          f"1 process, more under load; seconds once cached)", flush=True)
    if jobs > 1:
        _compile_manifest([label for label, _ in parts], jobs)
    ahead = _compiled.compilations()
    recorder = contextlib.nullcontext(None)
    if args.record_compiles:
        from numba.core import event

        recorder = event.install_recorder("numba:compile")
    with recorder as recording:
        for index, (label, run) in enumerate(parts, 1):
            print(f"[{index}/{len(parts)}] {label} ...", flush=True)
            before, start = _compiled.compilations(), time.perf_counter()
            what = run()
            compiled = _compiled.compilations() - before
            source = f"{compiled} kernel compilations" if compiled else "all from the cache"
            print(f"[{index}/{len(parts)}] {label}: {what}; {time.perf_counter() - start:.1f} s ({source})",
                  flush=True)
    total = _compiled.compilations() - first
    if args.record_compiles:
        _record_compiles(Path(args.record_compiles), recording.buffer, [label for label, _ in parts])
    if args.record_used:
        Path(args.record_used).write_text(json.dumps(sorted(kernel_manifest.kernel_versions())))
    missing = _compiled.compilations() - ahead
    if jobs > 1 and missing:
        print(f"spnets_gym.warmup: {missing} kernel compilations after the parallel ones: the kernel manifest "
              "lacks them (`python -m spnets_gym.warmup --write-manifest` rewrites it)", flush=True)
    print(f"spnets_gym.warmup: done in {time.perf_counter() - started:.1f} s "
          f"({f'{total} kernel compilations, cached for the next runs' if total else 'everything was cached'})",
          flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
