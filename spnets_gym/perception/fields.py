"""Distance fields of binary label images and their gradients (SOLVEPERCEPTION, paper appendix E, Figure 9).

Images are ``(B, H, W)`` with pixel ``(row, col) = (v, u)`` (see :mod:`spnets_gym.camera`); distances
are in pixels [px] and vectors are ``(du, dv)`` [px] (column, row), in the camera's image axes.

**The choice.** The paper computes the distance field of a label image ("the distance from each pixel
to the closest positive liquid pixel") and then its gradient with "a 2D convolution with fixed
parameters". Both label images SOLVEPERCEPTION takes a field of — the observed labels and the
disparity (observed liquid the model does not cover) — are binary, so nothing differentiates through
the field itself: gradients reach the particles through where they *sample* the field (bilinear, in
:class:`~spnets_gym.perception.constraint.SolvePerception`) and the blending network's weights through
the blend. The field is therefore the exact Euclidean distance transform
(:func:`scipy.ndimage.distance_transform_edt`, on the CPU, no gradient), and the gradient is the fixed
central-difference convolution ``[-1/2, 0, 1/2]`` along u and v (:func:`distance_gradient`). Its negative
points at the nearest liquid pixel and has unit length away from ties (the medial axis between two
blobs, where it shrinks). :func:`correction_field` scales that direction by the distance (clipped), so
that a particle moved by the field lands on the nearest liquid pixel, and is zero on liquid pixels.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy import ndimage
from torch import Tensor

__all__ = ["distance_field", "distance_gradient", "correction_field", "EMPTY_DISTANCE"]

#: Distance [px] reported everywhere in an image without any positive pixel (its field is flat: no pull).
EMPTY_DISTANCE: float = 0.0


def _check_labels(labels: Tensor) -> None:
    if not isinstance(labels, Tensor) or labels.ndim != 3:
        shape = tuple(labels.shape) if isinstance(labels, Tensor) else type(labels).__name__
        raise ValueError(f"labels: expected a (B, H, W) tensor, got {shape}")


def distance_field(labels: Tensor) -> Tensor:
    """Euclidean distance [px] from every pixel to the nearest positive pixel of its image.

    Exact (:func:`scipy.ndimage.distance_transform_edt`), computed without gradient. An image with no
    positive pixel gets :data:`EMPTY_DISTANCE` everywhere (no direction to pull towards).

    Args:
        labels: ``(B, H, W)`` bool (or 0/1) label images.

    Returns:
        ``(B, H, W)`` float32 distances [px] on the labels' device; 0 on positive pixels.
    """
    _check_labels(labels)
    masks = labels.detach().to("cpu").bool().numpy()
    out = np.full(masks.shape, EMPTY_DISTANCE, dtype=np.float32)
    for b, mask in enumerate(masks):
        if mask.any():
            out[b] = ndimage.distance_transform_edt(~mask)
    return torch.from_numpy(out).to(labels.device)


def distance_gradient(distance: Tensor) -> Tensor:
    """``∇D`` ``(B, 2, H, W)`` [px/px] of distance fields ``(B, H, W)`` by a fixed 2-D convolution.

    Channel 0 is ``∂D/∂u`` (columns), channel 1 ``∂D/∂v`` (rows): central differences
    ``[-1/2, 0, 1/2]``, on a border padded by linear extrapolation (so that there it is the one-sided
    difference, not half of it). Differentiable w.r.t. ``distance`` (a plain ``conv2d``), though
    SOLVEPERCEPTION does not need it.
    """
    if distance.ndim != 3:
        raise ValueError(f"distance: expected (B, H, W), got {tuple(distance.shape)}")
    kernel = torch.zeros(2, 1, 3, 3, dtype=distance.dtype, device=distance.device)
    kernel[0, 0, 1, 0], kernel[0, 0, 1, 2] = -0.5, 0.5
    kernel[1, 0, 0, 1], kernel[1, 0, 2, 1] = -0.5, 0.5
    return torch.nn.functional.conv2d(_extrapolate(_extrapolate(distance[:, None], -1), -2), kernel)


def _extrapolate(image: Tensor, dim: int) -> Tensor:
    """``image`` padded by one pixel on both ends of ``dim``, linearly extrapolated (replicated if 1 wide)."""
    size = image.shape[dim]
    first, last = image.narrow(dim, 0, 1), image.narrow(dim, size - 1, 1)
    if size > 1:
        first, last = 2 * first - image.narrow(dim, 1, 1), 2 * last - image.narrow(dim, size - 2, 1)
    return torch.cat([first, image, last], dim=dim)


def correction_field(labels: Tensor, *, max_px: float = 8.0) -> Tensor:
    """The displacement ``(B, 2, H, W)`` [px] that moves each pixel towards its nearest positive pixel.

    ``−∇D / |∇D| · min(D, max_px)``: the unit direction of the distance-field gradient
    (:func:`distance_gradient`), times the distance clipped at ``max_px``. Zero on positive pixels, in
    images without positive pixels, and where the gradient vanishes (exact ties).

    Args:
        labels: ``(B, H, W)`` bool label images.
        max_px: largest displacement [px], > 0.

    Returns:
        ``(B, 2, H, W)`` float32, channels ``(du, dv)`` [px].
    """
    if not max_px > 0:
        raise ValueError(f"max_px: expected a number > 0, got {max_px!r}")
    distance = distance_field(labels)
    gradient = distance_gradient(distance)
    length = gradient.norm(dim=1, keepdim=True)
    scale = torch.where(length > 1e-6, distance[:, None].clamp(max=max_px) / length.clamp_min(1e-6),
                        torch.zeros_like(length))
    return -gradient * scale
