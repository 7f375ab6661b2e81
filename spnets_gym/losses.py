"""Losses between predicted and observed fluid states, for identification and gradient trainers (paper D.1).

* :func:`l1_state_loss`: ``mean |P̃ − P| + w_v · mean |Ṽ − V|`` with known particle correspondence;
* :func:`projection_loss`: L1 between soft camera images of the two states (:func:`soft_projection`,
  :func:`image_l1`); needs no correspondence and allows different particle counts;
* :func:`moment_loss`: L1 between the two particle sets' per-axis means and standard deviations over a
  trajectory (:func:`particle_moments`): the liquid's bulk motion and spread, blind to which particle is where;
  needs no correspondence either.

All are differentiable w.r.t. the predictions and return scalar tensors; bad shapes, empty inputs and
images with nothing to fit raise ``ValueError`` naming the problem.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import torch
from torch import Tensor

from spnets_gym.camera import SOFT_IMAGE_BIAS

if TYPE_CHECKING:
    from spnets_gym.scenes.base import Scene

__all__ = ["image_l1", "l1_state_loss", "moment_loss", "particle_moments", "projection_loss", "soft_projection"]


def _check_states(name: str, positions: Tensor, velocities: Tensor | None = None) -> None:
    if not isinstance(positions, Tensor) or positions.dim() != 3 or positions.shape[-1] != 3:
        shape = tuple(positions.shape) if isinstance(positions, Tensor) else type(positions).__name__
        raise ValueError(f"{name}: positions must have shape (B, N, 3), got {shape}")
    if velocities is not None and tuple(velocities.shape) != tuple(positions.shape):
        raise ValueError(f"{name}: velocities must have the positions' shape {tuple(positions.shape)}, "
                         f"got {tuple(velocities.shape)}")


def l1_state_loss(pred_positions: Tensor, pred_velocities: Tensor, true_positions: Tensor, true_velocities: Tensor,
                  *, velocity_weight: float = 1.0, observed: Tensor | None = None) -> Tensor:
    """``mean |P̃ − P| + w_v · mean |Ṽ − V|`` over the observed particles (paper D.1's L1 loss).

    Particle ``i`` of the prediction corresponds to particle ``i`` of the truth.

    Args:
        pred_positions, pred_velocities: predicted ``(B, N, 3)`` [m], [m/s].
        true_positions, true_velocities: observed ``(B, N, 3)`` [m], [m/s]; the same ``B`` and ``N``.
        velocity_weight: ``w_v`` [s].
        observed: optional ``(B, N)`` bool: particles that enter the mean (e.g. not dropped).

    Returns:
        The scalar loss [m] (a mean over batch, particles and coordinates).

    Raises:
        ValueError: mismatched shapes or particle counts, no particles, or no observed particle.
    """
    _check_states("l1_state_loss (prediction)", pred_positions, pred_velocities)
    _check_states("l1_state_loss (truth)", true_positions, true_velocities)
    if pred_positions.shape[1] != true_positions.shape[1]:
        raise ValueError(f"l1_state_loss: the prediction has {pred_positions.shape[1]} particles and the truth "
                         f"{true_positions.shape[1]}; the L1 loss needs the same particles in the same order "
                         "(use the projection loss without correspondence)")
    if pred_positions.shape[0] != true_positions.shape[0]:
        raise ValueError(f"l1_state_loss: batch sizes differ: {pred_positions.shape[0]} vs {true_positions.shape[0]}")
    if pred_positions.shape[1] == 0:
        raise ValueError("l1_state_loss: no particles (N = 0)")
    error = (pred_positions - true_positions).abs() + velocity_weight * (pred_velocities - true_velocities).abs()
    if observed is None:
        return error.mean()
    if tuple(observed.shape) != tuple(true_positions.shape[:2]):
        raise ValueError(f"l1_state_loss: observed must have shape {tuple(true_positions.shape[:2])}, "
                         f"got {tuple(observed.shape)}")
    weight = observed.to(error.dtype).unsqueeze(-1)
    total = weight.sum() * 3
    if float(total) == 0:
        raise ValueError("l1_state_loss: no observed particle (observed is all False)")
    return (error * weight).sum() / total


def soft_projection(scene: Scene, positions: Tensor, *, sigma_px: float = 1.0, visible: Tensor | None = None) -> Tensor:
    """Soft images ``(B, H, W)`` in [0, 1] of particle positions through the scene camera (paper D.1).

    Each particle is drawn as a Gaussian of std ``sigma_px`` pixels; the summed image goes through a
    sigmoid (:meth:`spnets_gym.camera.PinholeCamera.soft_image`). Differentiable w.r.t. ``positions``.

    Args:
        scene: anything with a ``camera`` (:class:`~spnets_gym.camera.PinholeCamera`), e.g. a scene.
        positions: ``(B, N, 3)`` [m] world positions.
        sigma_px: [px] Gaussian std.
        visible: optional ``(B, N)`` bool: particles drawn (the others are left out).

    Raises:
        ValueError: positions not ``(B, N, 3)``, or no particle at all (``N = 0``).
    """
    _check_states("soft_projection", positions)
    if positions.shape[1] == 0:
        raise ValueError("soft_projection: no particles to project (N = 0)")
    return scene.camera.soft_image(positions, visible=visible, sigma_px=sigma_px)


def _empty_level() -> float:
    return 1.0 / (1.0 + math.exp(-SOFT_IMAGE_BIAS))


def image_l1(pred_images: Tensor, true_images: Tensor, *, check_empty: bool = True) -> Tensor:
    """Mean |I_pred − I_true| over batch and pixels of two ``(B, H, W)`` soft images (values in [0, 1]).

    Raises:
        ValueError: shapes differ, the images have no pixel, or (``check_empty``) a true image shows no
            particle at all (every pixel at the empty level ``sigmoid(bias)``): nothing to fit.
    """
    if pred_images.dim() != 3 or tuple(pred_images.shape) != tuple(true_images.shape):
        raise ValueError(f"image_l1: images must both be (B, H, W) of one shape, got {tuple(pred_images.shape)} "
                         f"and {tuple(true_images.shape)}")
    if pred_images.numel() == 0:
        raise ValueError(f"image_l1: empty images (shape {tuple(pred_images.shape)})")
    if check_empty:
        blank = true_images.detach().flatten(1).amax(dim=1) <= _empty_level() + 1e-3
        if bool(blank.any()):
            raise ValueError(f"image_l1: true image(s) {torch.nonzero(blank).flatten().tolist()} are empty: no "
                             "particle projects into the camera's view, so there is nothing to fit")
    return (pred_images - true_images).abs().mean()


def projection_loss(scene: Scene, pred_positions: Tensor, true_positions: Tensor, *, sigma_px: float = 1.0,
                    true_visible: Tensor | None = None) -> Tensor:
    """The paper's projection loss: L1 between the soft images of predicted and true positions.

    No correspondence is needed: ``pred_positions`` ``(B, N, 3)`` and ``true_positions`` ``(B, M, 3)`` [m]
    may hold different particle counts (``true_visible`` ``(B, M)`` bool hides observed particles).

    Raises:
        ValueError: bad shapes, different batch sizes, no particles, or an empty true image.
    """
    _check_states("projection_loss (prediction)", pred_positions)
    _check_states("projection_loss (truth)", true_positions)
    if pred_positions.shape[0] != true_positions.shape[0]:
        raise ValueError(f"projection_loss: batch sizes differ: {pred_positions.shape[0]} vs {true_positions.shape[0]}")
    true_images = soft_projection(scene, true_positions, sigma_px=sigma_px, visible=true_visible)
    return image_l1(soft_projection(scene, pred_positions, sigma_px=sigma_px), true_images)


def particle_moments(positions: Tensor) -> Tensor:
    """Each particle set's per-axis mean and standard deviation [m]: positions ``(..., N, D)`` → ``(..., 2 D)``
    (the ``D`` means, then the ``D`` standard deviations, population form).

    Raises:
        ValueError: no particles (``N = 0``).
    """
    if positions.dim() < 2 or positions.shape[-2] == 0:
        raise ValueError(f"particle_moments: positions must be (..., N, D) with N >= 1, got {tuple(positions.shape)}")
    mean = positions.mean(-2)
    spread = (positions - mean.unsqueeze(-2)).square().mean(-2)
    # sqrt has an infinite derivative at 0 (one particle, or all on a plane): floor the variance at (1 nm)².
    return torch.cat([mean, spread.clamp_min(1e-18).sqrt()], dim=-1)


def moment_loss(pred_positions: Tensor, true_positions: Tensor) -> Tensor:
    """Mean |m(P̃) − m(P)| over frames, batch and moments, ``m`` = :func:`particle_moments` (a bulk-motion loss).

    Where the liquid's flow is chaotic, a per-particle loss favours a damped prediction whatever the liquid's
    real viscosity (against SPlisHSPlasH the L1 loss fell with λ_v at every ν); the moments of the whole set —
    where its centre is, how far it has spread — averaged over start frames have a minimum in λ_v that rises with
    ν (``docs/identify.md``).

    Args:
        pred_positions: predicted ``(T, B, N, 3)`` [m] (``T`` frames, e.g. every frame of a rollout) or
            ``(B, N, 3)``.
        true_positions: observed, the same leading shape, ``(T, B, M, 3)`` or ``(B, M, 3)``; ``M`` may differ
            from ``N``.

    Returns:
        The scalar loss [m].

    Raises:
        ValueError: the leading shapes or the coordinate counts differ, or a set has no particles.
    """
    if (pred_positions.dim() not in (3, 4) or pred_positions.dim() != true_positions.dim()
            or pred_positions.shape[:-2] != true_positions.shape[:-2]
            or pred_positions.shape[-1] != true_positions.shape[-1]):
        raise ValueError(f"moment_loss: positions must be (T, B, N, D) or (B, N, D) with the same T, B and D, got "
                         f"{tuple(pred_positions.shape)} and {tuple(true_positions.shape)}")
    return (particle_moments(pred_positions) - particle_moments(true_positions)).abs().mean()
