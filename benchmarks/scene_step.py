#!/usr/bin/env python
"""Milliseconds per step of every scene at its default size (B = 1, scripted controls, no grad).

    python benchmarks/scene_step.py [--scenes plate pouring catching ladle] [--steps 20] [--json PATH]
                                    [--friction STATIC KINETIC]

``--friction`` gives every object of every scene these Coulomb coefficients (``0 0`` = frictionless)
instead of the scene's defaults.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main() -> None:
    import torch

    from spnets_gym.scene import FrictionConfig
    from spnets_gym.scenes import SCENES, load_scene_config, make_scene

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", nargs="+", default=sorted(SCENES), choices=sorted(SCENES))
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--json", type=Path, default=ROOT / "results" / "scene_step.json")
    parser.add_argument("--friction", type=float, nargs=2, default=None, metavar=("STATIC", "KINETIC"))
    args = parser.parse_args()
    records = []
    print(f"{'scene':>10} {'particles':>9} {'objects':>7} {'ms/step':>8} {'steps/s':>8}  active terms")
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
        print(f"{name:>10} {record['particles']:>9} {record['objects']:>7} {ms:8.2f} {1000 / ms:8.1f}  "
              f"{', '.join(record['active_terms'])}", flush=True)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(records, indent=2))
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
