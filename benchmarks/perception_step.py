#!/usr/bin/env python
"""Cost of SOLVEPERCEPTION: milliseconds per tracker step with perception off and on (B = 1, 1 thread by default).

    python benchmarks/perception_step.py [--frames 30] [--fill 0.6] [--json results/perception_step.json]

For the cup and the bottle: the tracker's pouring scene at Δt = 1/30 s (12 collision sub-steps, 3
solver passes) along the first ``--frames`` frames of a "real" sequence, timed per step (median) with
perception off (``constraints=None``: the plain step), on (one occlusion test per step plus a
SOLVEPERCEPTION pass in every solver pass), and on with a backward pass of the two-sided loss through
the step; plus the parts of one perception pass (occlusion, correction).
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

if not __package__:  # run as a file: this folder is on sys.path, and the harness puts the repository root there
    import harness  # noqa: F401

from benchmarks.harness import RESULTS, add_threads_argument, print_row, set_threads, write_results  # noqa: E402

WIDTHS = (7, 9, 8, 8, 7, 10, 13, 8)


def _median_ms(times: list[float]) -> float:
    return 1000.0 * statistics.median(times)


def main() -> None:
    import torch

    from spnets_gym.perception import SolvePerception
    from spnets_gym.perception.data import SequenceConfig, make_sequence, tracker_scene
    from spnets_gym.perception.track import chamfer_loss

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=30)
    parser.add_argument("--fill", type=float, default=0.6)
    add_threads_argument(parser, 1)
    parser.add_argument("--json", type=Path, default=RESULTS / "perception_step.json")
    args = parser.parse_args()
    set_threads(args.threads)
    config = SequenceConfig(frames=args.frames)
    records = []
    print_row(("source", "particles", "off ms", "on ms", "on/off", "on+bwd ms", "occlusion ms", "pass ms"), WIDTHS)
    for source in ("cup", "bottle"):
        sequence = make_sequence(config, source, args.fill, rate=config.tilt_rates[0], seed=0)
        scene = tracker_scene(config, source, args.fill)
        torch.manual_seed(0)
        perception = SolvePerception(scene.camera)
        sdfs = [obj.sdf for obj in scene.objects]
        times: dict[str, list[float]] = {"off": [], "on": [], "on_backward": [], "occlusion": [], "pass": []}
        for mode in ("off", "on", "on_backward"):
            state = scene.initial_state(1)
            for t in range(sequence.frames):
                control = sequence.controls[t][None]
                frame = perception.frame(sequence.observed[t][None], sdfs) if mode != "off" else None
                with torch.set_grad_enabled(mode == "on_backward"):
                    started = time.perf_counter()
                    following = scene.step(state, control, constraints=[frame] if frame else None)
                    if mode == "on_backward":
                        uv, _ = scene.camera.project(following.positions)
                        visible = perception.visible(following.positions, sdfs, following.translation,
                                                     following.rotation)
                        chamfer_loss(uv, visible, sequence.true[t][None]).sum().backward()
                    times[mode].append(time.perf_counter() - started)
                state = following.detach()
                if mode == "on":
                    with torch.no_grad():
                        started = time.perf_counter()
                        visible = perception.visible(state.positions, sdfs, state.translation, state.rotation)
                        times["occlusion"].append(time.perf_counter() - started)
                        started = time.perf_counter()
                        perception(state.positions, sequence.observed[t][None], frame.field, visible)
                        times["pass"].append(time.perf_counter() - started)
        record = {"source": source, "fill": args.fill, "frames": args.frames, "particles": scene.particle_count,
                  "iterations": scene.spnet.config.iterations,
                  "collision_substeps": scene.spnet.config.collision_substeps,
                  "threads": args.threads, **{f"{k}_ms": _median_ms(v) for k, v in times.items()}}
        record["on_over_off"] = record["on_ms"] / record["off_ms"]
        records.append(record)
        print_row((source, record["particles"], f"{record['off_ms']:.1f}", f"{record['on_ms']:.1f}",
                   f"{record['on_over_off']:.2f}", f"{record['on_backward_ms']:.1f}", f"{record['occlusion_ms']:.1f}",
                   f"{record['pass_ms']:.1f}"), WIDTHS)
    write_results(args.json, records)
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
