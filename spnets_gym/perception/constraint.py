"""SOLVEPERCEPTION: a camera correction as a constraint in the PBF solver loop (paper appendix E, Figure 9).

Per solver pass, for particle positions ``P`` ``(B, N, 3)`` [m] and the observed liquid labels
``O`` ``(B, H, W)`` of the frame:

1. project the visible particles (in front of the camera, inside the image, not hidden by an object:
   :func:`~spnets_gym.perception.occlusion.visible_points`) to ``uv`` ``(B, N, 2)`` [px] and draw the
   *model* labels ``M`` (a disc of ``model_radius_px`` per particle);
2. ``G_obs = correction_field(O)`` (precomputed once per frame) and ``G_disp = correction_field(O ∧ ¬M)``
   — the displacement [px] towards the nearest observed liquid pixel, and towards the nearest observed
   liquid pixel the model does not cover (:mod:`~spnets_gym.perception.fields`);
3. ``b = BlendNet(O − M)`` ``(B, 1, H, W)`` and ``G = b·G_obs + (1 − b)·G_disp``;
4. sample ``G`` at each visible particle's projection (bilinear) and lift the pixel displacement back to
   3-D through the camera: ``ΔP = stiffness · Rᵀ (du·z/fx, dv·z/fy, 0)`` with ``z`` the particle's depth
   [m] — a move parallel to the image plane. Hidden particles get ``ΔP = 0``.

``ΔP`` goes into the PBF loop as an extra constraint (``SPNet.forward(constraints=[...])``, see
:mod:`spnets_gym.physics.pbf`), so the velocities follow. It is differentiable w.r.t. ``P`` (through
the projection, the bilinear sample and the depth; the label images are binary and piecewise constant)
and w.r.t. the blending network's weights. With a perfect model (``O == M``) it is exactly zero as long
as ``model_radius_px ≥ √2`` (the four pixels a bilinear sample reads are then the particle's own).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from spnets_gym.camera import PinholeCamera
from spnets_gym.config import require_numbers
from spnets_gym.perception.blend import BlendNet
from spnets_gym.perception.fields import correction_field
from spnets_gym.perception.occlusion import visible_points
from spnets_gym.physics.pbf import ConstraintContext
from spnets_gym.physics.sdf import SDF

__all__ = ["SolvePerceptionConfig", "SolvePerception", "PerceptionFrame"]


@dataclass(frozen=True)
class SolvePerceptionConfig:
    """Settings of :class:`SolvePerception`.

    Attributes:
        channels: hidden channels of the blending network's convolutions.
        kernel_size: kernel size [px] of its convolutions (odd).
        stiffness: fraction of the blended displacement applied per solver pass, in (0, 1].
        max_px: the gradient fields' displacement is the distance to the nearest liquid pixel clipped at this [px].
        model_radius_px: disc radius [px] of the model labels (≥ √2 keeps a perfect model's correction zero).
        occlusion: leave particles hidden by the scene's objects out (from the SDFs); ``False`` = all visible.
        occlusion_min_step: smallest sphere-tracing step [m] of the occlusion test.
    """

    channels: int = 8
    kernel_size: int = 3
    stiffness: float = 0.5
    max_px: float = 8.0
    model_radius_px: float = 1.5
    occlusion: bool = True
    occlusion_min_step: float = 0.003

    def __post_init__(self) -> None:
        require_numbers(self, ("stiffness", "max_px", "model_radius_px", "occlusion_min_step"), minimum=0.0,
                        strict=True)
        if self.stiffness > 1.0:
            raise ValueError(f"SolvePerceptionConfig.stiffness must lie in (0, 1], got {self.stiffness}")
        BlendNet(self.channels, self.kernel_size)  # raises for bad sizes


class SolvePerception(nn.Module):
    """The perception constraint; its only parameters are the blending network's (:attr:`blend`).

    One network serves every scene seen through ``camera``: the objects that occlude (their SDFs) are
    passed per frame (:meth:`frame`, :meth:`visible`), in the order of the poses the step passes.

    Args:
        camera: the camera the labels were seen through.
        config: settings.
    """

    def __init__(self, camera: PinholeCamera, config: SolvePerceptionConfig | None = None) -> None:
        super().__init__()
        self.config = config or SolvePerceptionConfig()
        self.camera = camera
        self.blend = BlendNet(self.config.channels, self.config.kernel_size)

    def observed_field(self, observed: Tensor) -> Tensor:
        """``G_obs`` ``(B, 2, H, W)`` [px] of observed labels ``(B, H, W)`` (computed once per frame)."""
        self._check_labels(observed)
        return correction_field(observed, max_px=self.config.max_px)

    def visible(self, positions: Tensor, sdfs: Sequence[SDF], translation: Tensor | None, rotation: Tensor | None, *,
                eye_offset: Tensor | None = None) -> Tensor:
        """``(B, N)`` bool: particles in front of the camera, inside the image and not hidden by an object.

        ``sdfs`` are the scene's objects (object frame) at poses ``translation`` ``(B, M, 3)`` [m] and
        ``rotation`` (quaternions ``(B, M, 4)`` or matrices ``(B, M, 3, 3)``).
        """
        uv, depth = self.camera.project(positions.detach(), eye_offset=eye_offset)
        seen = self._in_image(uv, depth)
        if self.config.occlusion and sdfs:
            seen &= visible_points(positions, self.camera, sdfs, translation, rotation,
                                   min_step=self.config.occlusion_min_step, eye_offset=eye_offset)
        return seen

    def forward(self, positions: Tensor, observed: Tensor, observed_field: Tensor, visible: Tensor, *,
                eye_offset: Tensor | None = None) -> Tensor:
        """``ΔP^R`` ``(B, N, 3)`` [m] of positions ``(B, N, 3)`` [m] (see the module docs); also :meth:`correction`.

        Args:
            positions: particle positions ``(B, N, 3)`` [m].
            observed: observed liquid labels ``(B, H, W)`` bool.
            observed_field: :meth:`observed_field` of ``observed``.
            visible: ``(B, N)`` bool from :meth:`visible` (the others get no correction and draw no label).
            eye_offset: optional per-batch camera translation ``(B, 3)`` [m].
        """
        self._check_labels(observed)
        camera = self.camera
        uv, depth = camera.project(positions, eye_offset=eye_offset)
        valid = visible.to(torch.bool) & self._in_image(uv.detach(), depth.detach())
        model = camera.label_image(positions, visible=valid, radius_px=self.config.model_radius_px,
                                   eye_offset=eye_offset)
        observed = observed.to(device=model.device, dtype=torch.bool)
        weight = next(self.blend.parameters())
        disparity = (observed.to(weight.dtype) - model.to(weight.dtype))[:, None]
        blend = self.blend(disparity)
        disparity_field = correction_field(observed & ~model, max_px=self.config.max_px).to(weight.dtype)
        field = blend * observed_field.to(weight.dtype) + (1.0 - blend) * disparity_field  # (B, 2, H, W)
        width, height = camera.width, camera.height
        grid = torch.stack([2.0 * uv[..., 0] / max(width - 1, 1) - 1.0, 2.0 * uv[..., 1] / max(height - 1, 1) - 1.0],
                           dim=-1)
        grid = torch.where(valid[..., None], grid, torch.zeros_like(grid))
        sampled = nn.functional.grid_sample(field.to(positions.dtype), grid[:, :, None, :].to(positions.dtype),
                                            mode="bilinear", padding_mode="border", align_corners=True)
        shift = sampled[..., 0].transpose(1, 2)  # (B, N, 2) [px]
        delta = self.config.stiffness * camera.image_shift_to_world(shift, depth)
        return torch.where(valid[..., None], delta, torch.zeros_like(delta))

    correction = forward

    def frame(self, observed: Tensor | None, sdfs: Sequence[SDF] = (), *,
              eye_offset: Tensor | None = None) -> PerceptionFrame | None:
        """The solver constraint of one step that sees ``observed`` ``(B, H, W)``; ``None`` for a dropped frame.

        ``sdfs`` are the scene's objects, in the order of its poses (they hide what is behind them).
        """
        if observed is None:
            return None
        return PerceptionFrame(self, observed, sdfs, eye_offset=eye_offset)

    def _in_image(self, uv: Tensor, depth: Tensor) -> Tensor:
        camera = self.camera
        return ((depth > camera.near) & (uv[..., 0] >= 0) & (uv[..., 0] <= camera.width - 1) & (uv[..., 1] >= 0)
                & (uv[..., 1] <= camera.height - 1) & torch.isfinite(uv).all(dim=-1))

    def _check_labels(self, labels: Tensor) -> None:
        expected = (self.camera.height, self.camera.width)
        if not isinstance(labels, Tensor) or labels.ndim != 3 or tuple(labels.shape[1:]) != expected:
            shape = tuple(labels.shape) if isinstance(labels, Tensor) else type(labels).__name__
            raise ValueError(f"observed labels: expected (B, {expected[0]}, {expected[1]}), got {shape}")


class PerceptionFrame:
    """SOLVEPERCEPTION for one step and one observed frame: a ``constraint(positions, context)`` for SPNet.

    The observed field is computed once; visibility once per step, at the first solver pass's positions
    (the passes move particles by millimetres, and the sphere tracing is the constraint's dearest part).
    """

    def __init__(self, perception: SolvePerception, observed: Tensor, sdfs: Sequence[SDF] = (), *,
                 eye_offset: Tensor | None = None) -> None:
        self.perception = perception
        self.sdfs = list(sdfs)
        self.observed = observed
        self.field = perception.observed_field(observed)
        self.eye_offset = eye_offset
        self._visible: Tensor | None = None

    def __call__(self, positions: Tensor, context: ConstraintContext) -> Tensor:
        if self._visible is None or context.iteration == 0:
            self._visible = self.perception.visible(positions, self.sdfs, context.translation, context.rotation,
                                                    eye_offset=self.eye_offset)
            if context.active is not None:
                self._visible = self._visible & context.active
        return self.perception.correction(positions, self.observed, self.field, self._visible,
                                          eye_offset=self.eye_offset)
