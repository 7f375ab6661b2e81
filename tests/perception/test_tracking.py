"""Tracking with perception in the loop on a tiny mismatched pouring scene (paper §5.4, E.2)."""

from __future__ import annotations

import torch

from spnets_gym.camera import CameraConfig
from spnets_gym.perception import SolvePerception
from spnets_gym.perception.data import SequenceConfig, make_sequence, pour_controls, tracker_scene
from spnets_gym.perception.track import chamfer_loss, iou_counts, model_labels, track

TINY = SequenceConfig(frames=20, tracker_resolution=0.8, camera=CameraConfig(
    width=64, height=48, fov_deg=40.0, eye=(-0.04, 0.62, 0.32), target=(-0.04, 0.13, 0.0)))


def test_closed_loop_beats_open_loop_on_a_tiny_mismatched_scene() -> None:
    """With SOLVEPERCEPTION (untrained blend) the tracked labels overlap the truth more than SPNets alone.

    At 64×48 px the model's discs are 2.5 px (the paper's 5 px at twice the resolution).
    """
    torch.manual_seed(0)
    sequence = make_sequence(TINY, "cup", 0.9, rate=TINY.tilt_rates[0], seed=0)
    scene = tracker_scene(TINY, "cup", 0.9)
    perception = SolvePerception(scene.camera)
    scores = {}
    with torch.no_grad():
        for name, solver in (("open", None), ("closed", perception)):
            intersection, union = iou_counts(model_labels(scene, track(scene, sequence, solver), radius_px=2.5),
                                             sequence.true)
            scores[name] = intersection / union
    assert scores["closed"] > scores["open"] + 0.02, scores


def test_pour_controls_reach_the_angle_and_hold() -> None:
    """The fixed trajectory turns at the rate until the angle, lands on it, then holds."""
    controls = pour_controls(60, 1.5, 1.0)
    assert abs(float(controls.sum()) / 30.0 - 1.0) < 1e-6
    assert float(controls.max()) == 1.5 and float(controls[-1]) == 0.0


def test_chamfer_loss_is_zero_on_the_labels_and_grows_off_them() -> None:
    """The two-sided loss is 0 when every pixel has a particle on it and vice versa, and positive when shifted."""
    labels = torch.zeros(1, 8, 10, dtype=torch.bool)
    labels[0, 2:4, 3:6] = True
    uv = labels[0].nonzero().to(torch.float64)[:, [1, 0]][None]
    valid = torch.ones(uv.shape[:2], dtype=torch.bool)
    assert float(chamfer_loss(uv, valid, labels)) == 0.0
    shifted = (uv + 2.0).requires_grad_()
    loss = chamfer_loss(shifted, valid, labels)
    loss.sum().backward()
    assert float(loss.detach()) > 0 and float(shifted.grad.sum()) > 0
