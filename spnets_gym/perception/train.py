"""Training and evaluating SOLVEPERCEPTION (paper appendix E.1–E.2); the ``train.py perceive`` job
(:mod:`spnets_gym.jobs.perceive`) runs these steps and writes their reports:

1. **data** — the training sequences and the 12 evaluation sequences (:mod:`~spnets_gym.perception.data`);
2. **pre-training** — ``pretrain_iterations`` Adam steps on batches of random frames of the training
   sequences with *randomly placed particles* (the frame's real liquid, subsampled to the tracker's count,
   each particle moved by Gaussian noise and the set by a random shift): ``pretrain_passes`` SOLVEPERCEPTION
   passes move them, and the paper's two-sided loss (:func:`~spnets_gym.perception.track.chamfer_loss`)
   scores the result against the frame's true labels;
3. **end to end** — ``e2e_iterations`` Adam steps, each unrolling the closed-loop tracker (SPNets with
   SOLVEPERCEPTION in its solver loop) over a ``window`` of frames of a random training sequence and
   back-propagating the summed loss of every frame through the physics to the blending network. A window
   starts from the closed-loop state the pre-trained tracker reached at that frame (tracked once, before
   this phase);
4. **evaluation** — open loop (SPNets alone), closed loop with the untrained and with the trained
   blending network, on every evaluation sequence: IOU of the model labels (a disc of ``iou_radius_px``
   around each projected visible particle) against the true labels, intersection and union summed over
   all frames; the cost per step with perception on and off; an overlay video.

Run folder: ``config.yaml``, ``metrics.jsonl/.csv`` (``phase``, ``iteration``, ``loss``),
``learning_curve.png``, ``iou.md``/``iou.json``, ``overlay.mp4``, ``checkpoints/perception.pt`` (the
blending network), ``summary.json``, ``log.txt``. There is no ``--resume``: the reduced preset runs in minutes.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from spnets_gym.config import require_integers, require_numbers
from spnets_gym.perception.constraint import SolvePerception, SolvePerceptionConfig
from spnets_gym.perception.data import Sequence, SequenceConfig, tracker_scene
from spnets_gym.perception.track import chamfer_loss, iou_counts, model_labels, overlay, track
from spnets_gym.jobs.rundir import RunConfig
from spnets_gym.scenes.base import Scene, SceneState

__all__ = ["PerceptionTrainingConfig", "PerceptionEvaluationConfig", "PerceptionConfig",
           "TrackerScenes", "pretrain", "train_end_to_end", "evaluate_tracking", "iou_totals", "grouped_rows", "iou_table",
           "iou_report"]


@dataclass(frozen=True)
class PerceptionTrainingConfig:
    """Training of the blending network; the defaults are the paper's (appendix E.1).

    Attributes:
        pretrain_iterations: Adam steps of pre-training on random frames (paper: 48,000).
        pretrain_batch: frames per pre-training step (paper: 4).
        pretrain_passes: SOLVEPERCEPTION passes applied to the random particles (the solver's passes per step).
        pretrain_noise: [m] standard deviation of each random particle's offset from the real liquid.
        pretrain_shift: [m] standard deviation of the random shift of the whole set.
        e2e_iterations: Adam steps of end-to-end training through SPNets (paper: 3,500; batch 1).
        window: frames unrolled per end-to-end step (paper: 30).
        learning_rate: Adam's (paper: 1e-4, default momenta).
        grad_clip: largest gradient norm of a step (``None``: no clipping).
        seed: seed of the initial weights and of the sampled frames.
    """

    pretrain_iterations: int = 48_000
    pretrain_batch: int = 4
    pretrain_passes: int = 3
    pretrain_noise: float = 0.01
    pretrain_shift: float = 0.02
    e2e_iterations: int = 3_500
    window: int = 30
    learning_rate: float = 1e-4
    grad_clip: float | None = 10.0
    seed: int = 0

    def __post_init__(self) -> None:
        require_integers(self, ("pretrain_iterations", "e2e_iterations"), minimum=0)
        require_integers(self, ("pretrain_batch", "pretrain_passes", "window"), minimum=1)
        require_numbers(self, ("pretrain_noise", "pretrain_shift"), minimum=0.0)
        require_numbers(self, ("learning_rate",), minimum=0.0, strict=True)
        if self.grad_clip is not None:
            require_numbers(self, ("grad_clip",), minimum=0.0, strict=True)


@dataclass(frozen=True)
class PerceptionEvaluationConfig:
    """The evaluation (appendix E.2).

    Attributes:
        iou_radius_px: [px] disc radius of the model labels in the IOU (the paper's 5 px).
        particle_radius_px: [px] a second IOU with discs of about a particle's projected size.
        untrained: also track closed loop with the untrained blending network (what training adds).
        video_sequences: evaluation sequences shown in ``overlay.mp4`` (0: no video).
        video_scale: pixel upscaling of the video.
    """

    iou_radius_px: float = 5.0
    particle_radius_px: float = 2.0
    untrained: bool = True
    video_sequences: int = 4
    video_scale: int = 3

    def __post_init__(self) -> None:
        require_numbers(self, ("iou_radius_px", "particle_radius_px"), minimum=0.0)
        require_integers(self, ("video_sequences",), minimum=0)
        require_integers(self, ("video_scale",), minimum=1)


@dataclass(frozen=True)
class PerceptionConfig:
    """``train.py perceive``: sequences, the constraint, training, evaluation, run (YAML sections of the same names)."""

    sequences: SequenceConfig = field(default_factory=SequenceConfig)
    constraint: SolvePerceptionConfig = field(default_factory=SolvePerceptionConfig)
    training: PerceptionTrainingConfig = field(default_factory=PerceptionTrainingConfig)
    evaluation: PerceptionEvaluationConfig = field(default_factory=PerceptionEvaluationConfig)
    run: RunConfig = field(default_factory=RunConfig)


# ------------------------------------------------------------------------------------------------ helpers
class TrackerScenes:
    """The tracker's scene of each (source, fill) of a :class:`SequenceConfig`, built once."""

    def __init__(self, config: SequenceConfig) -> None:
        self.config = config
        self._scenes: dict[tuple[str, float], Scene] = {}

    def scene(self, sequence: Sequence) -> Scene:
        key = (sequence.source, sequence.fill)
        if key not in self._scenes:
            self._scenes[key] = tracker_scene(self.config, sequence.source, sequence.fill)
        return self._scenes[key]


def _frame_poses(scene: Scene, sequence: Sequence, frame: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Object poses ``(1, M, 3)``, ``(1, M, 4)`` at frame ``frame`` (after step ``frame + 1``)."""
    angle = sequence.controls[:frame + 1].sum(dim=0, keepdim=True).to(scene.dtype) * scene.timestep
    return scene.object_poses(angle, (frame + 1) * scene.timestep, {})


def _step(optimizer: torch.optim.Optimizer, perception: SolvePerception, loss: torch.Tensor,
          grad_clip: float | None) -> float:
    optimizer.zero_grad()
    loss.backward()
    norm = torch.nn.utils.clip_grad_norm_(perception.parameters(), grad_clip if grad_clip else math.inf)
    if torch.isfinite(norm):
        optimizer.step()
    return float(norm)


# ----------------------------------------------------------------------------------------------- training
def pretrain(perception: SolvePerception, sequences: list[Sequence], config: PerceptionTrainingConfig,
             tracker: TrackerScenes, *, on_metrics: Callable[[dict[str, Any]], None] | None = None,
             progress: bool = False) -> list[float]:
    """Pre-train the blending network on random frames with randomly placed particles; the losses per step."""
    generator = torch.Generator().manual_seed(config.seed)
    optimizer = torch.optim.Adam(perception.parameters(), lr=config.learning_rate)
    frames = [(s, t) for s in sequences for t in range(s.frames) if not bool(s.dropped[t]) and bool(s.true[t].any())]
    if not frames:
        raise ValueError("pretrain: no training frame has liquid in view")
    losses = []
    for iteration in tqdm(range(config.pretrain_iterations), desc="pre-training", disable=not progress, leave=False):
        picks = torch.randint(len(frames), (config.pretrain_batch,), generator=generator)
        batch, observed, true, scenes = [], [], [], []
        for k in picks.tolist():
            sequence, t = frames[k]
            scene = tracker.scene(sequence)
            real = sequence.real_positions[t]
            chosen = torch.randperm(real.shape[0], generator=generator)[:min(scene.particle_count, real.shape[0])]
            points = real[chosen] + config.pretrain_noise * torch.randn(len(chosen), 3, generator=generator)
            batch.append(points + config.pretrain_shift * torch.randn(1, 3, generator=generator))
            observed.append(sequence.observed[t])
            true.append(sequence.true[t])
            scenes.append((scene, sequence, t))
        count = min(len(points) for points in batch)
        positions = torch.stack([points[:count] for points in batch])
        # Each frame is hidden by its own objects (a cup or a bottle): visibility per batch element.
        visible = torch.cat([perception.visible(positions[b:b + 1], [obj.sdf for obj in scene.objects],
                                                *_frame_poses(scene, sequence, t))
                             for b, (scene, sequence, t) in enumerate(scenes)])
        observed_t, true_t = torch.stack(observed), torch.stack(true)
        field_t = perception.observed_field(observed_t)
        for _ in range(config.pretrain_passes):
            positions = positions + perception(positions, observed_t, field_t, visible)
        uv, _ = perception.camera.project(positions)
        loss = chamfer_loss(uv, visible, true_t).mean()
        norm = _step(optimizer, perception, loss, config.grad_clip)
        losses.append(float(loss.detach()))
        if on_metrics is not None:
            on_metrics({"phase": "pretrain", "iteration": iteration, "loss": losses[-1], "grad_norm": norm})
    return losses


def train_end_to_end(perception: SolvePerception, sequences: list[Sequence], config: PerceptionTrainingConfig,
                     tracker: TrackerScenes, *, on_metrics: Callable[[dict[str, Any]], None] | None = None,
                     progress: bool = False) -> list[float]:
    """Train through SPNets: unroll the closed-loop tracker over windows of frames; the losses per step."""
    if config.e2e_iterations == 0:
        return []
    generator = torch.Generator().manual_seed(config.seed + 1)
    optimizer = torch.optim.Adam(perception.parameters(), lr=config.learning_rate)
    starts: dict[str, list[SceneState]] = {}
    with torch.no_grad():  # the states each window starts from: the closed loop of the pre-trained network
        for sequence in tqdm(sequences, desc="window starts", disable=not progress, leave=False):
            scene = tracker.scene(sequence)
            starts[sequence.name] = [scene.initial_state(1)] + track(scene, sequence, perception)
    losses = []
    for iteration in tqdm(range(config.e2e_iterations), desc="end to end", disable=not progress, leave=False):
        sequence = sequences[int(torch.randint(len(sequences), (), generator=generator))]
        window = min(config.window, sequence.frames)
        start = int(torch.randint(sequence.frames - window + 1, (), generator=generator))
        scene = tracker.scene(sequence)
        states = track(scene, sequence, perception, state=starts[sequence.name][start].detach(), start=start,
                       steps=window)
        loss = torch.zeros(())
        sdfs = [obj.sdf for obj in scene.objects]
        for t, state in zip(range(start, start + window), states):
            visible = perception.visible(state.positions, sdfs, state.translation, state.rotation)
            uv, _ = perception.camera.project(state.positions)
            loss = loss + chamfer_loss(uv, visible, sequence.true[t][None]).sum()
        loss = loss / window
        norm = _step(optimizer, perception, loss, config.grad_clip)
        losses.append(float(loss.detach()))
        if on_metrics is not None:
            on_metrics({"phase": "e2e", "iteration": iteration, "loss": losses[-1], "grad_norm": norm})
    return losses


# --------------------------------------------------------------------------------------------- evaluation
@torch.no_grad()
def evaluate_tracking(perceptions: dict[str, SolvePerception | None], sequences: list[Sequence], tracker: TrackerScenes,
                      evaluation: PerceptionEvaluationConfig, *, progress: bool = False
                      ) -> tuple[list[dict[str, Any]], dict[str, list[np.ndarray]]]:
    """Track every sequence with every tracker (``None`` = open loop): IOU rows and overlay frames per tracker."""
    rows, frames = [], {name: [] for name in perceptions}
    for k, sequence in enumerate(tqdm(sequences, desc="evaluation", disable=not progress, leave=False)):
        scene = tracker.scene(sequence)
        row: dict[str, Any] = {"sequence": sequence.name, "source": sequence.source, "fill": sequence.fill,
                               "frames": sequence.frames, "particles": scene.particle_count}
        for name, perception in perceptions.items():
            began = time.perf_counter()
            states = track(scene, sequence, perception)
            row[f"{name}/ms_per_step"] = 1000.0 * (time.perf_counter() - began) / sequence.frames
            for key, radius in (("iou", evaluation.iou_radius_px), ("iou_particle", evaluation.particle_radius_px)):
                labels = model_labels(scene, states, radius_px=radius)
                intersection, union = iou_counts(labels, sequence.true)
                row[f"{name}/{key}_intersection"], row[f"{name}/{key}_union"] = intersection, union
                row[f"{name}/{key}"] = intersection / union if union else float("nan")
                if key == "iou" and k < evaluation.video_sequences:
                    frames[name].extend(overlay(labels, sequence.true).numpy())
        rows.append(row)
    return rows, frames


def iou_totals(rows: list[dict[str, Any]], names: list[str], key: str) -> dict[str, float]:
    """IOU per tracker over all frames of all rows (intersections and unions summed)."""
    return {name: sum(r[f"{name}/{key}_intersection"] for r in rows) / max(sum(r[f"{name}/{key}_union"] for r in rows), 1)
            for name in names}


def iou_table(rows: list[dict[str, Any]], names: list[str], key: str = "iou") -> str:
    """A Markdown table: IOU [%] per sequence (container × fill) and tracker, and over all frames."""
    header = "| sequence | container | fill | " + " | ".join(names) + " |\n|---|---|---|" + "---|" * len(names) + "\n"
    body = "".join(f"| {r['sequence']} | {r['source']} | {round(100 * r['fill'])} % | "
                   + " | ".join(f"{100 * r[f'{n}/{key}']:.1f}" for n in names) + " |\n" for r in rows)
    totals = iou_totals(rows, names, key)
    return header + body + "| **all** | | | " + " | ".join(f"**{100 * totals[n]:.1f}**" for n in names) + " |\n"


def grouped_rows(rows: list[dict[str, Any]], names: list[str]) -> list[dict[str, Any]]:
    """Rows per container × fill (the pours of one pair summed): the paper's table of 2 containers × 3 fills."""
    groups: dict[tuple[str, float], list[dict[str, Any]]] = {}
    for row in rows:
        groups.setdefault((row["source"], row["fill"]), []).append(row)
    merged = []
    for (source, fill), members in groups.items():
        row: dict[str, Any] = {"sequence": f"{source}_{round(100 * fill)} ({len(members)})", "source": source,
                               "fill": fill}
        for name in names:
            for key in ("iou", "iou_particle"):
                for part in ("intersection", "union"):
                    row[f"{name}/{key}_{part}"] = sum(m[f"{name}/{key}_{part}"] for m in members)
                union = row[f"{name}/{key}_union"]
                row[f"{name}/{key}"] = row[f"{name}/{key}_intersection"] / union if union else float("nan")
        merged.append(row)
    return merged


def iou_report(rows: list[dict[str, Any]], names: list[str], evaluation: PerceptionEvaluationConfig,
               cost: dict[str, float]) -> str:
    """``iou.md``: IOU per container × fill and per sequence, at both disc radii, and the cost per step."""
    grouped = grouped_rows(rows, names)
    parts = []
    for key, radius in (("iou", evaluation.iou_radius_px), ("iou_particle", evaluation.particle_radius_px)):
        parts.append(f"# IOU [%], model discs of {radius:g} px, per container and fill\n\n{iou_table(grouped, names, key)}"
                     f"\n## per sequence\n\n{iou_table(rows, names, key)}\n")
    parts.append("# ms per tracker step (mean over sequences)\n\n" + "".join(f"- {n}: {ms:.1f}\n" for n, ms in cost.items()))
    return "".join(parts)
