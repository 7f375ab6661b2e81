"""The perceive job (``train.py perceive``): SOLVEPERCEPTION trained and evaluated (paper §5.4, appendix E).

``python train.py perceive --config configs/perception/pouring.yaml --out runs/perception_pouring`` runs the
steps of :mod:`spnets_gym.perception.train` as a :class:`~spnets_gym.perception.train.PerceptionConfig` says:
the sequences, pre-training, end-to-end training, and the open- vs closed-loop evaluation. Run folder:
``config.yaml``, ``metrics.jsonl/.csv`` (``phase``, ``iteration``, ``loss``), ``learning_curve.png``,
``iou.md``/``iou.json``, ``overlay.mp4``, ``checkpoints/perception.pt`` (the blending network),
``summary.json``, ``log.txt``. There is no ``--resume``: the reduced preset runs in minutes.
"""

from __future__ import annotations

import copy
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from spnets_gym.jobs.base import RunOptions
from spnets_gym.jobs.rundir import RunDir, as_run_dir, run_name
from spnets_gym.perception.constraint import SolvePerception
from spnets_gym.perception.data import evaluation_sequences, training_sequences
from spnets_gym.perception.train import (PerceptionConfig, TrackerScenes, evaluate_tracking, iou_report, iou_totals,
                                         pretrain, train_end_to_end)
from spnets_gym.physics import set_threads

__all__ = ["PerceptionConfig", "run_perception", "default_out", "run"]


def _plot(rows: list[dict[str, Any]], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3), dpi=110)
    for ax, phase, title in zip(axes, ("pretrain", "e2e"), ("pre-training (random frames)", "end to end (windows)")):
        points = [(r["iteration"], r["loss"]) for r in rows if r.get("phase") == phase]
        if points:
            xs, ys = zip(*points)
            ax.plot(xs, ys, alpha=0.4)
            width = max(1, len(ys) // 20)
            if len(ys) > width:
                smooth = np.convolve(ys, np.ones(width) / width, mode="valid")
                ax.plot(xs[width - 1:], smooth)
        ax.set(title=title, xlabel="iteration", ylabel="two-sided loss [px²]")
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def run_perception(config: PerceptionConfig, out: str | Path | RunDir, *, progress: bool = True) -> dict[str, Any]:
    """The whole job (module docs); returns the summary written to ``summary.json``."""
    from spnets_gym.config import to_dict
    from spnets_gym.render import write_video

    if config.run.threads is not None:
        set_threads(config.run.threads)
    began = time.perf_counter()
    with as_run_dir(out, config=to_dict(config)) as run:
        torch.manual_seed(config.training.seed)
        tracker = TrackerScenes(config.sequences)
        sequences = config.sequences
        run.logger.info("simulating the real liquid: %d training and %d evaluation sequences",
                        len(sequences.sources) * len(sequences.training_fills),
                        len(sequences.sources) * len(sequences.fills) * len(sequences.tilt_rates))
        training = training_sequences(config.sequences, progress=progress)
        evaluation = evaluation_sequences(config.sequences, progress=progress)
        data_seconds = time.perf_counter() - began
        probe = tracker.scene(training[0] if training else evaluation[0])
        perception = SolvePerception(probe.camera, config.constraint)
        untrained = copy.deepcopy(perception)
        pre = pretrain(perception, training, config.training, tracker, on_metrics=run.log_metrics,
                       progress=progress) if training else []
        e2e = train_end_to_end(perception, training, config.training, tracker,
                               on_metrics=run.log_metrics, progress=progress) if training else []
        run.save_checkpoint({"blend": perception.blend.state_dict(), "constraint": to_dict(config.constraint)},
                            "perception")
        train_seconds = time.perf_counter() - began - data_seconds
        trackers: dict[str, SolvePerception | None] = {"open_loop": None}
        if config.evaluation.untrained:
            trackers["closed_untrained"] = untrained
        trackers["closed_loop"] = perception
        rows, frames = evaluate_tracking(trackers, evaluation, tracker, config.evaluation, progress=progress)
        names = list(trackers)
        for row in rows:
            run.log_metrics({"phase": "eval", **row}, stream="eval")
        cost = {name: float(np.mean([r[f"{name}/ms_per_step"] for r in rows])) for name in names}
        run.write_text("iou.md", iou_report(rows, names, config.evaluation, cost))
        totals = {key: iou_totals(rows, names, key) for key in ("iou", "iou_particle")}
        run.write_json("iou.json", {"rows": rows, "totals": totals, "ms_per_step": cost})
        _plot(run.read_metrics(), run.plot_path("learning_curve.png"))
        files = ["config.yaml", "metrics.csv", "learning_curve.png", "iou.md", "iou.json", "checkpoints/perception.pt"]
        if frames["open_loop"]:
            scale = config.evaluation.video_scale
            gap = np.full((frames["open_loop"][0].shape[0], 2, 3), 255, dtype=np.uint8)
            video = []
            for t in range(len(frames["open_loop"])):  # the trackers side by side, white gaps between
                parts = [part for name in names for part in (frames[name][t], gap)][:-1]
                video.append(np.concatenate(parts, axis=1).repeat(scale, axis=0).repeat(scale, axis=1))
            write_video(video, run.video_path("overlay.mp4"), fps=10.0)
            files.append("overlay.mp4")
        summary = {"iou": totals["iou"], "iou_particle": totals["iou_particle"], "ms_per_step": cost,
                   "pretrain_loss_first_last": [pre[0], pre[-1]] if pre else None,
                   "e2e_loss_first_last": [e2e[0], e2e[-1]] if e2e else None,
                   "sequences": len(evaluation), "data_seconds": data_seconds, "train_seconds": train_seconds,
                   "wall_seconds": time.perf_counter() - began, "columns": names, "files": files}
        run.write_summary(summary)
        run.logger.info("IOU over all frames: %s", ", ".join(f"{n} {100 * v:.1f} %" for n, v in totals["iou"].items()))
        return summary


def default_out(config: PerceptionConfig) -> Path:
    """``runs/<run.name>``, or ``runs/perception__<seed>__<time>``."""
    return Path("runs") / (config.run.name or run_name("perception", config.training.seed))


def run(config: PerceptionConfig, out: str | Path, options: RunOptions) -> int:
    """Train and evaluate SOLVEPERCEPTION into ``out``; print the IOU headline."""
    with RunDir.create(out, force=options.force) as run_dir:
        summary = run_perception(config, run_dir, progress=options.progress)
    print(json.dumps({k: summary[k] for k in ("iou", "iou_particle", "ms_per_step", "wall_seconds")}, indent=2))
    print(f"wrote {out}/: " + ", ".join(summary["files"]))
    return 0
