#!/usr/bin/env python
"""Report: what the blending network contributes, closed-loop IOU with constant blends against a trained network.

    python benchmarks/reports/perception_blend.py [--config configs/perception/pouring.yaml]
                                                  [--run runs/perception_pouring] [--json results/perception_blend.json]

Tracks the evaluation sequences of ``--config`` open loop and closed loop with the blend held at
``b = 0`` (only the disparity field: towards observed liquid the model does not cover), ``b = 0.5`` and
``b = 1`` (only the observed field: towards the nearest observed liquid), and, with ``--run``, with that
run's trained network (``checkpoints/perception.pt``). A constant blend is the network with its last
convolution's weights zeroed and its bias at ``logit(b)``. Prints the IOU table (all frames of all
sequences) and writes JSON.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import replace
from pathlib import Path

if not __package__:  # run as a file: run the harness by its path; it puts the repository root on sys.path
    import runpy

    runpy.run_path(str(Path(__file__).resolve().parents[1] / "harness.py"))

from benchmarks.harness import RESULTS, ROOT, add_threads_argument, set_threads, write_results  # noqa: E402


def main() -> None:
    import torch

    from spnets_gym.config import from_dict, read_yaml
    from spnets_gym.perception import SolvePerception
    from spnets_gym.perception.data import evaluation_sequences
    from spnets_gym.perception.train import (PerceptionConfig, TrackerScenes, evaluate_tracking, grouped_rows, iou_table,
                                            iou_totals)

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", type=Path, default=ROOT / "configs/perception/pouring.yaml")
    parser.add_argument("--run", type=Path, default=None)
    add_threads_argument(parser, 1)
    parser.add_argument("--json", type=Path, default=RESULTS / "perception_blend.json")
    args = parser.parse_args()
    set_threads(args.threads)
    config = from_dict(PerceptionConfig, read_yaml(args.config))
    sequences = evaluation_sequences(config.sequences, progress=True)
    tracker = TrackerScenes(config.sequences)
    camera = tracker.scene(sequences[0]).camera
    trackers: dict[str, SolvePerception | None] = {"open_loop": None}
    for blend in (0.0, 0.5, 1.0):
        perception = SolvePerception(camera, config.constraint)
        last = perception.blend.convs[-1]
        logit = 30.0 if blend >= 1 else -30.0 if blend <= 0 else math.log(blend / (1 - blend))  # sigmoid(±30) ≈ 1, 0
        with torch.no_grad():
            last.weight.zero_()
            last.bias.fill_(logit)
        trackers[f"blend_{blend:g}"] = perception
    if args.run is not None:
        perception = SolvePerception(camera, config.constraint)
        state = torch.load(args.run / "checkpoints" / "perception.pt", weights_only=False)
        perception.blend.load_state_dict(state["blend"])
        trackers["trained"] = perception
    evaluation = replace(config.evaluation, video_sequences=0)
    rows, _ = evaluate_tracking(trackers, sequences, tracker, evaluation, progress=True)
    names = list(trackers)
    for key in ("iou", "iou_particle"):
        print(f"\n{key} [%]\n" + iou_table(grouped_rows(rows, names), names, key))
    totals = {key: iou_totals(rows, names, key) for key in ("iou", "iou_particle")}
    write_results(args.json, {"config": str(args.config), "run": str(args.run), "totals": totals, "rows": rows})
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
