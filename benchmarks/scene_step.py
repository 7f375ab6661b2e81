#!/usr/bin/env python
"""Milliseconds per step of every scene at its default size (B = 1, scripted controls, no grad).

    python benchmarks/scene_step.py [--scenes plate pouring catching ladle] [--steps 20] [--json PATH]
                                    [--friction STATIC KINETIC]

``--friction`` gives every object of every scene these Coulomb coefficients (``0 0`` = frictionless)
instead of the scene's defaults.
"""

from __future__ import annotations

import argparse
import statistics
import time
from dataclasses import replace
from pathlib import Path

if not __package__:  # run as a file: this folder is on sys.path, and the harness puts the repository root there
    import harness  # noqa: F401

from benchmarks.harness import RESULTS, table_row, write_results  # noqa: E402

WIDTHS = (10, 9, 7, 8, 8)


def main() -> None:
    import torch

    from spnets_gym.scenes.base import FrictionConfig
    from spnets_gym.scenes import SCENES, load_scene_config, make_scene

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", nargs="+", default=sorted(SCENES), choices=sorted(SCENES))
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--json", type=Path, default=RESULTS / "scene_step.json")
    parser.add_argument("--friction", type=float, nargs=2, default=None, metavar=("STATIC", "KINETIC"))
    args = parser.parse_args()
    records = []
    print(table_row(("scene", "particles", "objects", "ms/step", "steps/s"), WIDTHS) + "  active terms")
    for name in args.scenes:
        config = load_scene_config(name)
        if args.friction is not None:
            config = replace(config, friction=FrictionConfig(static=args.friction[0], kinetic=args.friction[1]))
        scene = make_scene(name, config)
        state = scene.initial_state(args.batch, generator=torch.Generator().manual_seed(0))
        times = []
        with torch.no_grad():
            for k in range(args.warmup + args.steps):
                control = scene.scripted_control(state)
                started = time.perf_counter()
                state = scene.step(state, control)
                if k >= args.warmup:
                    times.append(time.perf_counter() - started)
        ms = 1000 * statistics.median(times)
        record = {"scene": name, "batch": args.batch, "particles": state.positions.shape[1],
                  "objects": len(scene.objects), "ms_per_step": ms, "friction": scene.spnet.friction,
                  "active_terms": sorted(scene.spnet.active_terms)}
        records.append(record)
        print(table_row((name, record["particles"], record["objects"], f"{ms:.2f}", f"{1000 / ms:.1f}"), WIDTHS)
              + "  " + ", ".join(record["active_terms"]), flush=True)
    write_results(args.json, records)
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
