#!/usr/bin/env python
"""SPNet step time against particle count, with a non-differentiable peer measured in the same run.

Scene (shared with the peer, ``benchmarks/peers/taichi_pbf.make_block_scene``): a cube-ish block on a
lattice of spacing h/2 (h = 0.1 m) resting on the floor of a box twice its size, which collapses
outwards; Δt = 1/60 s, 3 solver iterations. ``--physics`` picks what our step computes:

* ``full`` (the default): all four terms on (λ_ω = 4, λ_c = 0.1, λ_s = 0.002, λ_v = 60), the walls' boundary
  density and push, and the box collisions;
* ``peer``: what the peer computes: the pressure (the density constraint, with our relaxation) and the box
  collisions (λ_c = λ_s = λ_v = 0 and no boundary density; the peer clamps to the box instead). The peer is the
  same in both: it has no cohesion, surface tension or viscosity (its s_corr and XSPH are off).

After ``--warmup`` steps:

* ``forward_ms``  — one step under ``torch.no_grad``, over ``--steps`` consecutive steps;
* ``backward_ms`` — one backward of a scalar loss on one step's output (positions and velocities),
  repeated ``--steps`` times at the final state;
* ``neighbor_ms`` — the neighbour search alone, at the predicted positions;
* ``peak_mem_mb`` — peak resident memory growth of the worker process (CPU) or peak CUDA allocation;
* ``max_density_ratio`` — max ρ/ρ₀ of the timed state (walls' share included), so a time is never
  reported for an exploded state.

Each size runs in a fresh worker process (clean memory peaks). Prints a table and writes JSON.
``--interleave R`` also times our forward step and the peer's alternately, R rounds of ``--steps`` steps each
(the machine's speed can drift within minutes: this compares them at the same moments).

    python benchmarks/step_time.py --sizes 1000 9000 30000 100000 [--interleave 8] --json results/step_time.json
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _rss_mb() -> float:
    with open("/proc/self/status") as handle:
        for line in handle:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")  # pragma: no cover


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


#: The prefix of the line a worker process prints its JSON record on.
RECORD_PREFIX = "RECORD "


def emit_record(record: dict) -> None:
    """Print a worker's result for :func:`run_worker` to read."""
    print(RECORD_PREFIX + json.dumps(record), flush=True)


def run_worker(command: list[str], label: str) -> dict | None:
    """Run ``command`` (a benchmark in its worker mode) in a fresh process and return the record it emitted;
    ``None`` (with its stderr tail printed under ``label``) when it failed."""
    result = subprocess.run(command, capture_output=True, text=True, cwd=ROOT)
    lines = [line for line in result.stdout.splitlines() if line.startswith(RECORD_PREFIX)]
    if result.returncode != 0 or not lines:
        print(f"{label} failed:\n{result.stderr[-2000:]}", file=sys.stderr)
        return None
    return json.loads(lines[-1][len(RECORD_PREFIX):])


#: Smoothing radius [m] of the block scene (the lattice spacing is h/2).
BLOCK_RADIUS = 0.1


#: What our step computes for each ``--physics`` (see the module docs): the fluid's parameters and the walls'
#: boundary density.
PHYSICS = {"full": ({"pressure": 4.0, "cohesion": 0.1, "surface_tension": 0.002, "viscosity": 60.0}, True),
           "peer": ({"pressure": 4.0, "cohesion": 0.0, "surface_tension": 0.0, "viscosity": 0.0}, False)}


def block_world(particles: int, *, iterations: int, device: str, dtype: str, physics: str = "full"):
    """The block scene's network (computing ``physics``: a key of :data:`PHYSICS`), its state ``(1, N, 3)`` at rest
    and the box's pose: ``(net, positions, velocities, translation, rotation)``."""
    import torch

    from benchmarks.peers.taichi_pbf import make_block_scene
    from spnets_gym.physics import BoxSDF, FluidParams, SPNet, SPNetConfig

    torch_dtype = getattr(torch, dtype)
    h = BLOCK_RADIUS
    x0, box = make_block_scene(particles, h)
    size = torch.tensor(box, dtype=torch_dtype, device=device)
    parameters, boundary_density = PHYSICS[physics]
    net = SPNet(SPNetConfig(smoothing_radius=h, particle_spacing=h / 2, iterations=iterations,
                            boundary_density=boundary_density),
                FluidParams(**parameters, dtype=torch_dtype, device=device),
                sdfs=[BoxSDF((size / 2).tolist(), inside_out=True).to(device=device, dtype=torch_dtype)])
    translation = (size / 2).reshape(1, 1, 3)
    rotation = torch.tensor([1.0, 0, 0, 0], dtype=torch_dtype, device=device).reshape(1, 1, 4)
    positions = torch.as_tensor(x0, dtype=torch_dtype, device=device).unsqueeze(0)
    return net, positions, torch.zeros_like(positions), translation, rotation


def measure(particles: int, *, iterations: int, steps: int, warmup: int, device: str, dtype: str,
            physics: str = "full") -> dict:
    """Time one size in this process; returns the JSON record."""
    import torch

    from spnets_gym.physics import find_neighbors

    baseline = _rss_mb()
    h = BLOCK_RADIUS
    net, positions, velocities, translation, rotation = block_world(particles, iterations=iterations, device=device,
                                                                    dtype=dtype, physics=physics)
    sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)
    if device.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()

    with torch.no_grad():
        for _ in range(warmup):
            positions, velocities = net(positions, velocities, translation, rotation)
    forward, backward, neighbor = [], [], []
    with torch.no_grad():  # the simulation loop: consecutive forward steps
        for _ in range(steps):
            predicted = positions + net.config.timestep * (velocities + net.config.timestep * net.gravity)
            sync()
            t0 = time.perf_counter()
            find_neighbors(predicted, h)
            sync()
            neighbor.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            positions, velocities = net(positions, velocities, translation, rotation)
            sync()
            forward.append(time.perf_counter() - t0)
    for _ in range(steps):  # one backward of a scalar loss through one step, at the final state
        p = positions.clone().requires_grad_(True)
        out_p, out_v = net(p, velocities, translation, rotation)
        loss = out_p.square().sum() + out_v.square().sum()
        sync()
        t0 = time.perf_counter()
        loss.backward()
        sync()
        backward.append(time.perf_counter() - t0)
    with torch.no_grad():
        rho = net.density(positions, translation, rotation) / net.rest_density
    peak = (torch.cuda.max_memory_allocated() / 2**20 if device.startswith("cuda")
            else _peak_rss_mb() - baseline)
    ms = lambda values: 1000.0 * statistics.median(values)  # noqa: E731
    return {
        "particles": int(positions.shape[1]),
        "iterations": iterations,
        "physics": physics,
        "forward_ms": ms(forward),
        "backward_ms": ms(backward),
        "neighbor_ms": ms(neighbor),
        "peak_mem_mb": peak,
        "max_density_ratio": float(rho.max()),
        "finite": bool(torch.isfinite(positions).all()),
        "device": device,
        "dtype": dtype,
        "threads": torch.get_num_threads(),
    }


def interleaved(particles: int, *, rounds: int, steps: int, warmup: int, iterations: int, threads: int,
                dtype: str, physics: str = "full") -> dict:
    """Our forward step and Taichi's, alternately: ``rounds`` rounds of ``steps`` steps of each, both simulations
    going on from round to round, on the CPU. On a machine whose speed drifts within minutes this compares the
    two at the same moments; returns the medians over rounds of each round's median [ms] and the range of the
    rounds' ratios (peer / ours)."""
    import torch

    from benchmarks.peers.taichi_pbf import make_taichi_block, timed_step

    solver, _, ti = make_taichi_block(particles, iterations=iterations, threads=threads)
    net, positions, velocities, translation, rotation = block_world(particles, iterations=iterations, device="cpu",
                                                                    dtype=dtype, physics=physics)
    ours, theirs = [], []
    try:
        with torch.no_grad():
            for _ in range(warmup):
                positions, velocities = net(positions, velocities, translation, rotation)
                solver.step()
            ti.sync()
            for _ in range(rounds):
                times = []
                for _ in range(steps):
                    started = time.perf_counter()
                    positions, velocities = net(positions, velocities, translation, rotation)
                    times.append(time.perf_counter() - started)
                ours.append(1000.0 * statistics.median(times))
                theirs.append(1000.0 * statistics.median(timed_step(solver, ti) for _ in range(steps)))
    finally:
        solver.destroy()
    ratios = [peer / own for peer, own in zip(theirs, ours)]
    return {"rounds": rounds, "steps": steps, "forward_ms": statistics.median(ours),
            "peer_forward_ms": statistics.median(theirs), "ratio_median": statistics.median(ratios),
            "ratio_min": min(ratios), "ratio_max": max(ratios)}


def _worker(args: argparse.Namespace) -> None:
    record = measure(args.worker, iterations=args.iterations, steps=args.steps, warmup=args.warmup,
                     device=args.device, dtype=args.dtype, physics=args.physics)
    if args.peer == "taichi":
        from benchmarks.peers.taichi_pbf import time_taichi_pbf

        threads = int(os.environ.get("SPNETS_BENCH_THREADS", "2"))
        peer = time_taichi_pbf(args.worker, iterations=args.iterations, steps=args.steps, warmup=args.warmup,
                               threads=threads)
        record["peer"] = {"name": "taichi", "forward_ms": peer["forward_ms"],
                          "max_density_ratio": peer["max_density_ratio"]}
        if args.interleave > 0 and args.device == "cpu":
            record["interleaved"] = interleaved(args.worker, rounds=args.interleave, steps=args.steps,
                                                warmup=args.warmup, iterations=args.iterations, threads=threads,
                                                dtype=args.dtype, physics=args.physics)
    emit_record(record)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", type=int, nargs="+", default=[1000, 9000, 30000, 100000])
    parser.add_argument("--iterations", type=int, default=3)
    parser.add_argument("--steps", type=int, default=10, help="timed steps per size (median reported)")
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    parser.add_argument("--peer", default="auto", choices=["auto", "taichi", "none"],
                        help="peer timed in the same worker (auto: taichi when installed)")
    parser.add_argument("--interleave", type=int, default=0, metavar="ROUNDS",
                        help="with a peer, also time ours and the peer alternately in ROUNDS rounds of --steps steps")
    parser.add_argument("--physics", default="full", choices=sorted(PHYSICS),
                        help="what our step computes: every term (full) or the peer's (peer); see above")
    parser.add_argument("--json", type=Path, default=ROOT / "results" / "step_time.json")
    parser.add_argument("--worker", type=int, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.peer == "auto":
        import importlib.util

        args.peer = "taichi" if importlib.util.find_spec("taichi") is not None else "none"
    if args.worker is not None:
        _worker(args)
        return

    records = []
    print(f"our step computes: {args.physics} physics (--physics)")
    header = (f"{'particles':>9} {'fwd ms':>8} {'bwd ms':>8} {'f+b/f':>6} {'nbr ms':>7} {'µs/ptcl':>8} "
              f"{'mem MB':>7} {'ρmax':>5} {'peer ms':>8} {'peer/ours':>9}")
    print(header)
    for particles in args.sizes:
        command = [sys.executable, __file__, "--worker", str(particles), "--iterations", str(args.iterations),
                   "--steps", str(args.steps), "--warmup", str(args.warmup), "--device", args.device,
                   "--dtype", args.dtype, "--peer", args.peer, "--interleave", str(args.interleave),
                   "--physics", args.physics]
        record = run_worker(command, f"{particles:>9}")
        if record is None:
            continue
        records.append(record)
        peer = record.get("peer")
        peer_ms = f"{peer['forward_ms']:8.2f}" if peer else f"{'-':>8}"
        ratio = f"{peer['forward_ms'] / record['forward_ms']:9.2f}" if peer else f"{'-':>9}"
        total = (record["forward_ms"] + record["backward_ms"]) / record["forward_ms"]
        print(f"{record['particles']:>9} {record['forward_ms']:8.2f} {record['backward_ms']:8.2f} {total:6.2f} "
              f"{record['neighbor_ms']:7.2f} {1000 * record['forward_ms'] / record['particles']:8.3f} "
              f"{record['peak_mem_mb']:7.0f} {record['max_density_ratio']:5.2f} {peer_ms} {ratio}", flush=True)
    alternated = [record for record in records if "interleaved" in record]
    if alternated:
        print(f"\nalternately, {args.interleave} rounds of {args.steps} steps each (medians over the rounds):")
        print(f"{'particles':>9} {'fwd ms':>8} {'peer ms':>8} {'peer/ours':>9} {'round range':>15}")
        for record in alternated:
            result = record["interleaved"]
            print(f"{record['particles']:>9} {result['forward_ms']:8.2f} {result['peer_forward_ms']:8.2f} "
                  f"{result['ratio_median']:9.2f} {result['ratio_min']:7.2f}–{result['ratio_max']:.2f}", flush=True)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(records, indent=2))
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
