"""Tracking liquid along a sequence, open loop (SPNets alone) or closed loop (with SOLVEPERCEPTION); losses and IOU.

* :func:`track` steps the tracker's scene along a sequence's controls, adding a
  :class:`~spnets_gym.perception.constraint.PerceptionFrame` of each observed frame to the solver
  (none on dropped frames, none at all open loop).
* :func:`chamfer_loss` is the paper's two-sided training loss (appendix E.1) between projected
  particles and liquid pixels.
* :func:`model_labels` and :func:`iou_counts` score a track the paper's way (E.2): a disc of radius
  ``iou_radius_px`` (5 px) around each projected visible particle, against the true labels, intersection
  and union summed over all frames.
"""

from __future__ import annotations

from collections.abc import Sequence as Seq

import torch
from torch import Tensor

from spnets_gym.perception.constraint import SolvePerception
from spnets_gym.perception.data import Sequence
from spnets_gym.perception.occlusion import visible_points
from spnets_gym.scenes.base import Scene, SceneState

__all__ = ["track", "chamfer_loss", "model_labels", "iou_counts", "overlay"]


def track(scene: Scene, sequence: Sequence, perception: SolvePerception | None = None, *,
          state: SceneState | None = None, start: int = 0, steps: int | None = None,
          checkpoint: bool = False) -> list[SceneState]:
    """The tracker's states after frames ``start .. start + steps − 1`` (``steps`` states).

    Args:
        scene: the tracker's scene (:func:`~spnets_gym.perception.data.tracker_scene`).
        sequence: the controls and observations.
        perception: SOLVEPERCEPTION (closed loop), or ``None`` (open loop).
        state: the state before frame ``start`` (default: the scene's initial state, for ``start = 0``).
        start: first frame.
        steps: frames to track (default: to the end).
        checkpoint: recompute each step's graph in the backward pass (training).
    """
    if state is None:
        if start != 0:
            raise ValueError("track: pass the state before frame start (only frame 0 starts from the initial state)")
        state = scene.initial_state(1)
    steps = sequence.frames - start if steps is None else steps
    sdfs = [obj.sdf for obj in scene.objects]
    states = []
    for t in range(start, start + steps):
        constraints = None
        if perception is not None and not bool(sequence.dropped[t]):
            constraints = [perception.frame(sequence.observed[t][None].to(scene.device), sdfs)]
        control = sequence.controls[t][None].to(dtype=scene.dtype, device=scene.device)
        state = scene.step(state, control, checkpoint=checkpoint, constraints=constraints)
        states.append(state)
    return states


def chamfer_loss(uv: Tensor, valid: Tensor, labels: Tensor) -> Tensor:
    """The paper's two-sided loss ``(B,)`` [px²], as means (the paper writes sums).

    ``accuracy = mean_p min_l |uv_p − l|²`` over the valid projected particles, ``coverage = mean_l
    min_p |l − uv_p|²`` over the liquid pixels; a term with nothing to average is 0.

    Args:
        uv: projections ``(B, N, 2)`` [px] (column, row), differentiable.
        valid: ``(B, N)`` bool: the particles that count (visible, in the image).
        labels: ``(B, H, W)`` bool true liquid labels.
    """
    losses = []
    for b in range(uv.shape[0]):
        pixels = labels[b].nonzero().to(uv.dtype)[:, [1, 0]]  # (L, 2) as (u, v)
        points = uv[b][valid[b]]
        if len(pixels) == 0 or len(points) == 0:
            losses.append(uv[b].sum() * 0.0)
            continue
        squared = torch.cdist(points, pixels).square()
        losses.append(squared.amin(dim=1).mean() + squared.amin(dim=0).mean())
    return torch.stack(losses)


@torch.no_grad()
def model_labels(scene: Scene, states: Seq[SceneState], *, radius_px: float = 5.0) -> Tensor:
    """``(T, H, W)`` bool: a disc of ``radius_px`` around each visible tracker particle of every state."""
    sdfs = [obj.sdf for obj in scene.objects]
    frames = []
    for state in states:
        visible = visible_points(state.positions, scene.camera, sdfs, state.translation, state.rotation)
        frames.append(scene.camera.label_image(state.positions, visible=visible, radius_px=radius_px)[0])
    return torch.stack(frames)


def iou_counts(model: Tensor, true: Tensor) -> tuple[int, int]:
    """``(intersection, union)`` pixel counts of ``(T, H, W)`` bool label stacks, summed over all frames."""
    return int((model & true).sum()), int((model | true).sum())


def overlay(model: Tensor, true: Tensor) -> Tensor:
    """``(T, H, W, 3)`` uint8: agree yellow, model only green, true only blue, the rest black (paper Figure 5)."""
    image = torch.zeros(*model.shape, 3, dtype=torch.uint8)
    image[model & true] = torch.tensor([255, 220, 0], dtype=torch.uint8)
    image[model & ~true] = torch.tensor([40, 200, 60], dtype=torch.uint8)
    image[~model & true] = torch.tensor([40, 90, 255], dtype=torch.uint8)
    return image
