"""SOLVEPERCEPTION's pieces: distance fields, occlusion, the constraint and its gradients (paper App. E)."""

from __future__ import annotations

import torch

from spnets_gym.camera import CameraConfig, PinholeCamera
from spnets_gym.perception import SolvePerception, SolvePerceptionConfig, correction_field, visible_points
from spnets_gym.physics.sdf import BoxSDF

IDENTITY = torch.tensor([[[1.0, 0.0, 0.0, 0.0]]], dtype=torch.float64)


def _camera(width: int = 32, height: int = 24) -> PinholeCamera:
    return PinholeCamera(CameraConfig(width=width, height=height, fov_deg=40.0, eye=(0.0, 0.0, 1.0),
                                      target=(0.0, 0.0, 0.0)))


def _particles(count: int = 12, seed: int = 0) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    return (torch.rand(1, count, 3, generator=generator, dtype=torch.float64) - 0.5) * torch.tensor(
        [0.4, 0.3, 0.1], dtype=torch.float64)


def test_distance_field_gradient_points_at_the_nearest_liquid_pixel() -> None:
    """Off two liquid blobs the field points at the nearest liquid pixel and moving by it lands on liquid."""
    labels = torch.zeros(1, 30, 40, dtype=torch.bool)
    labels[0, 5:9, 4:8] = True
    labels[0, 20:26, 28:36] = True
    field = correction_field(labels, max_px=100.0)[0].to(torch.float64)  # (2, H, W): (du, dv)
    assert torch.equal(field[:, labels[0]], torch.zeros(2, int(labels.sum()), dtype=torch.float64))
    liquid = labels[0].nonzero().to(torch.float64)[:, [1, 0]]  # (L, 2) as (u, v)
    rows, cols = (~labels[0]).nonzero(as_tuple=True)
    pixels = torch.stack([cols, rows], dim=-1).to(torch.float64)  # (P, 2) as (u, v)
    distance = torch.cdist(pixels, liquid)
    to_nearest = liquid[distance.argmin(dim=1)] - pixels
    move = field[:, rows, cols].T
    cosine = (move * to_nearest).sum(-1) / (move.norm(dim=-1) * to_nearest.norm(dim=-1)).clamp_min(1e-12)
    landing = torch.cdist(pixels + move, liquid).amin(dim=1)
    first, second = labels[0].nonzero()[:, 0] < 15, labels[0].nonzero()[:, 0] >= 15
    tie = (distance[:, first].amin(dim=1) - distance[:, second].amin(dim=1)).abs() < 2.0  # the medial axis
    assert float((cosine[~tie] > 0.95).double().mean()) > 0.97
    assert float((landing[~tie] < 1.5).double().mean()) > 0.97  # within a diagonal pixel


def test_perfect_model_gives_zero_correction() -> None:
    """When the observed labels are the model's own projection, every particle's correction is exactly zero."""
    camera = _camera()
    perception = SolvePerception(camera, config=SolvePerceptionConfig(model_radius_px=1.5)).double()
    points = _particles()
    visible = torch.ones(points.shape[:2], dtype=torch.bool)
    observed = camera.label_image(points, radius_px=1.5)
    delta = perception.correction(points, observed, perception.observed_field(observed), visible)
    assert torch.equal(delta, torch.zeros_like(delta))
    shifted = points + torch.tensor([0.08, 0.0, 0.0], dtype=torch.float64)  # a wrong model is corrected
    delta = perception.correction(shifted, observed, perception.observed_field(observed), visible)
    assert float(delta[..., 0].detach().mean()) < 0


def test_occluded_particles_receive_no_correction() -> None:
    """Particles behind a box (from its SDF) are hidden, draw no model label and are not moved; the others are."""
    camera = _camera()
    points = _particles(16)
    points[0, :8, 2] = -0.3  # the first half behind a plate at z = -0.1 that covers the view
    box = BoxSDF((1.0, 1.0, 0.05))
    translation = torch.tensor([[[0.0, 0.0, -0.15]]], dtype=torch.float64)
    visible = visible_points(points, camera, [box], translation, IDENTITY)
    assert not bool(visible[0, :8].any()) and bool(visible[0, 8:].all())
    perception = SolvePerception(camera).double()
    assert torch.equal(perception.visible(points, [box], translation, IDENTITY)[0, :8], torch.zeros(8, dtype=torch.bool))
    observed = torch.zeros(1, 24, 32, dtype=torch.bool)
    observed[0, :, :4] = True  # liquid far to the left: everything visible is pulled
    delta = perception.correction(points, observed, perception.observed_field(observed), visible)
    assert torch.equal(delta[0, :8], torch.zeros(8, 3, dtype=torch.float64))
    assert bool((delta[0, 8:].norm(dim=-1) > 0).all())


def test_constraint_gradcheck_positions_and_blend_weights() -> None:
    """gradcheck (float64) of ΔP^R w.r.t. particle positions and the blending network's weights."""
    torch.manual_seed(0)
    camera = _camera(20, 16)
    perception = SolvePerception(camera, config=SolvePerceptionConfig(channels=2)).double()
    points = _particles(6, seed=3)
    visible = torch.ones(points.shape[:2], dtype=torch.bool)
    observed = camera.label_image(points + torch.tensor([0.05, 0.03, 0.0], dtype=torch.float64), radius_px=2.0)
    field = perception.observed_field(observed)
    # Keep every projection off the pixel grid lines, where the bilinear sample has kinks.
    uv, _ = camera.project(points)
    assert float((uv - uv.round()).abs().min()) > 1e-3
    assert torch.autograd.gradcheck(lambda p: perception.correction(p, observed, field, visible),
                                    (points.clone().requires_grad_(),), eps=1e-6, atol=1e-6)
    names, weights = zip(*[(name, w.detach().clone().requires_grad_()) for name, w in perception.named_parameters()])
    assert names and all(name.startswith("blend.") for name in names)

    def of_weights(*values: torch.Tensor) -> torch.Tensor:
        return torch.func.functional_call(perception, dict(zip(names, values)), (points, observed, field, visible))

    assert torch.autograd.gradcheck(of_weights, weights, eps=1e-6, atol=1e-6)


def test_occlusion_fused_and_reference_sdf_agree() -> None:
    """The compiled scene SDF and the PyTorch reference hide the same particles (cup and bottle, tilted 1.2 rad)."""
    from spnets_gym.perception.data import SequenceConfig, tracker_scene

    for source in ("cup", "bottle"):
        scene = tracker_scene(SequenceConfig(tracker_resolution=0.8), source, 0.6)
        state = scene.initial_state(1)
        translation, rotation = scene.object_poses(torch.tensor([[1.2]]), 0.0, {})
        sdfs = [obj.sdf for obj in scene.objects]
        points = state.positions + 0.02 * torch.randn(state.positions.shape, generator=torch.Generator().manual_seed(0))
        masks = [visible_points(points, scene.camera, sdfs, translation, rotation, fused=fused) for fused in (True, False)]
        assert torch.equal(masks[0], masks[1])
        assert 0 < int(masks[0].sum()) < points.shape[1]
