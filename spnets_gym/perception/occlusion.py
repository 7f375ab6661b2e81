"""Which particles the camera sees: occlusion by the scene's objects, from their SDFs (paper appendix E).

SOLVEPERCEPTION leaves particles hidden from the camera by an object (liquid inside an opaque cup,
behind the bowl) out of both projections: they draw no model label and receive no correction. A
particle ``p`` is hidden when the segment from the camera centre to ``p`` passes through a solid,
i.e. the scene SDF (:func:`spnets_gym.physics.convsdf.scene_sdf`, the same SDFs the physics collides
with) is negative somewhere along it.

The segment is **sphere-traced**: from the eye, step by the SDF value (no surface is nearer than
that, so none is skipped), but at least ``min_step``; a sample with a negative SDF is inside a solid.
Near a surface the steps shrink to ``min_step``, so a wall thicker than ``min_step`` along the ray is
always entered (the scenes' walls are 1.5 cm; the default is 3 mm) and a ray that only grazes a
surface may count as hidden. The last ``end_margin`` of the segment is left out so that a particle
resting against a wall, or a hair inside it, is not hidden by that wall's own surface. Rays still
running after ``max_steps`` count as visible. The SDF is evaluated by the physics' compiled scene SDF
(:class:`~spnets_gym.physics.fused_sdf.FusedSceneSDF`) where it applies (CPU, the scenes' shapes), else by
:func:`~spnets_gym.physics.convsdf.scene_sdf` (``fused=False`` forces that; the same values to round-off).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor

from spnets_gym.camera import PinholeCamera
from spnets_gym.physics.convsdf import scene_sdf
from spnets_gym.physics.fused_sdf import FusedSceneSDF
from spnets_gym.physics.sdf import SDF
from spnets_gym.physics.transforms import rotation_matrix

__all__ = ["visible_points"]


@torch.no_grad()
def visible_points(points: Tensor, camera: PinholeCamera, sdfs: Sequence[SDF], translation: Tensor | None,
                   rotation: Tensor | None, *, min_step: float = 0.003, end_margin: float = 0.002,
                   max_steps: int = 96, eye_offset: Tensor | None = None, fused: bool = True) -> Tensor:
    """``(B, N)`` bool: no object lies between the camera centre and the point.

    Args:
        points: world positions ``(B, N, 3)`` [m].
        camera: the observing camera (its centre is the ray origin).
        sdfs: the objects' SDFs (object frame), in the order of ``translation``/``rotation``.
        translation: object positions ``(B, M, 3)`` [m]; ``None`` (or no ``sdfs``) = nothing occludes.
        rotation: object orientations, quaternions ``(B, M, 4)`` (w, x, y, z) or matrices ``(B, M, 3, 3)``.
        min_step: smallest sphere-tracing step [m], > 0 (walls thinner than this may be missed).
        end_margin: length [m] of the ray's end at the point that is not tested, >= 0.
        max_steps: most sphere-tracing steps per ray.
        eye_offset: optional per-batch camera translation ``(B, 3)`` [m] (see :meth:`PinholeCamera.project`).
        fused: use the compiled scene SDF where it applies.

    Returns:
        ``(B, N)`` bool on the points' device. Not differentiable (a visibility mask).
    """
    if points.ndim != 3 or points.shape[-1] != 3:
        raise ValueError(f"points: expected (B, N, 3), got {tuple(points.shape)}")
    if not (math.isfinite(min_step) and min_step > 0) or not (math.isfinite(end_margin) and end_margin >= 0):
        raise ValueError(f"min_step must be > 0 and end_margin >= 0, got {min_step!r}, {end_margin!r}")
    batch, count, _ = points.shape
    visible = torch.ones(batch, count, dtype=torch.bool, device=points.device)
    if translation is None or rotation is None or len(sdfs) == 0 or count == 0:
        return visible
    points = points.detach()
    eye = camera.eye.to(device=points.device, dtype=points.dtype).expand(batch, 3)
    if eye_offset is not None:
        eye = eye + torch.as_tensor(eye_offset, device=points.device, dtype=points.dtype).reshape(-1, 3)
    offset = points - eye[:, None]
    length = offset.norm(dim=-1)
    reach = length - end_margin  # (B, N): test the ray on [0, reach]
    direction = offset / length.clamp_min(1e-12)[..., None]
    along = torch.zeros_like(reach)
    running = reach > 0
    kernel = FusedSceneSDF(sdfs) if fused and FusedSceneSDF.supports(sdfs) and FusedSceneSDF.accepts(points) else None
    if kernel is not None:
        matrix = rotation_matrix(rotation, 3).to(points.dtype)
        translation = translation.to(points.dtype)

    def distance_at(where: Tensor) -> Tensor:
        if kernel is not None:
            return kernel(where, translation, matrix)[0][..., 0]
        return scene_sdf(where, translation, rotation, sdfs)

    for _ in range(max_steps):
        if not bool(running.any()):
            break
        where = eye[:, None] + direction * along[..., None]  # (B, N, 3); finished rays are evaluated too (cheap)
        distance = distance_at(where)
        hit = running & (distance < 0)
        visible &= ~hit
        along = along + distance.clamp_min(min_step)
        running = running & ~hit & (along < reach)
    return visible
