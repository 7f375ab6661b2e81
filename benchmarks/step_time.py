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
* ``graph_forward_ms`` — the same step with autograd recording its graph (what a gradient's rollout runs:
  the compiled passes also keep their intermediates for the backward, ``fused_pass.KEEP_MAX_BYTES``);
* ``backward_ms`` — one backward of a scalar loss on one step's output (positions and velocities),
  repeated ``--steps`` times at the final state; ``f+b/f`` is ``(graph_forward_ms + backward_ms) / forward_ms``;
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
import os
import statistics
import sys
import time
from pathlib import Path

if not __package__:  # run as a file: this folder is on sys.path, and the harness puts the repository root there
    import harness  # noqa: F401

from benchmarks.cases import BLOCK_RADIUS, PHYSICS, block_world  # noqa: E402
from benchmarks.harness import (RESULTS, emit_record, peak_rss_mb, print_row, rss_mb, run_worker,  # noqa: E402
                                write_results)


def measure(particles: int, *, iterations: int, steps: int, warmup: int, device: str, dtype: str,
            physics: str = "full") -> dict:
    """Time one size in this process; returns the JSON record."""
    import torch

    from spnets_gym.physics import find_neighbors

    baseline = rss_mb()
    h = BLOCK_RADIUS
    net, positions, velocities, translation, rotation = block_world(particles, iterations=iterations, device=device,
                                                                    dtype=dtype, physics=physics)
    sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)
    if device.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()

    with torch.no_grad():
        for _ in range(warmup):
            positions, velocities = net(positions, velocities, translation, rotation)
    forward, graph_forward, backward, neighbor = [], [], [], []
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
        sync()
        t0 = time.perf_counter()
        out_p, out_v = net(p, velocities, translation, rotation)
        sync()
        graph_forward.append(time.perf_counter() - t0)
        loss = out_p.square().sum() + out_v.square().sum()
        sync()
        t0 = time.perf_counter()
        loss.backward()
        sync()
        backward.append(time.perf_counter() - t0)
    with torch.no_grad():
        rho = net.density(positions, translation, rotation) / net.rest_density
    peak = (torch.cuda.max_memory_allocated() / 2**20 if device.startswith("cuda")
            else peak_rss_mb() - baseline)
    ms = lambda values: 1000.0 * statistics.median(values)  # noqa: E731
    return {
        "particles": int(positions.shape[1]),
        "iterations": iterations,
        "physics": physics,
        "forward_ms": ms(forward),
        "graph_forward_ms": ms(graph_forward),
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
    parser.add_argument("--json", type=Path, default=RESULTS / "step_time.json")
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
    widths = (9, 8, 8, 8, 6, 7, 8, 7, 5, 8, 9)
    print_row(("particles", "fwd ms", "graph ms", "bwd ms", "f+b/f", "nbr ms", "µs/ptcl", "mem MB", "ρmax", "peer ms",
               "peer/ours"), widths)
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
        peer_ms = f"{peer['forward_ms']:.2f}" if peer else "-"
        ratio = f"{peer['forward_ms'] / record['forward_ms']:.2f}" if peer else "-"
        total = (record["graph_forward_ms"] + record["backward_ms"]) / record["forward_ms"]
        print_row((record["particles"], f"{record['forward_ms']:.2f}", f"{record['graph_forward_ms']:.2f}",
                   f"{record['backward_ms']:.2f}", f"{total:.2f}",
                   f"{record['neighbor_ms']:.2f}", f"{1000 * record['forward_ms'] / record['particles']:.3f}",
                   f"{record['peak_mem_mb']:.0f}", f"{record['max_density_ratio']:.2f}", peer_ms, ratio), widths)
    alternated = [record for record in records if "interleaved" in record]
    if alternated:
        print(f"\nalternately, {args.interleave} rounds of {args.steps} steps each (medians over the rounds):")
        print_row(("particles", "fwd ms", "peer ms", "peer/ours", "round range"), (9, 8, 8, 9, 15))
        for record in alternated:
            result = record["interleaved"]
            print_row((record["particles"], f"{result['forward_ms']:.2f}", f"{result['peer_forward_ms']:.2f}",
                       f"{result['ratio_median']:.2f}", f"{result['ratio_min']:7.2f}–{result['ratio_max']:.2f}"),
                      (9, 8, 8, 9, ""))
    write_results(args.json, records)
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
