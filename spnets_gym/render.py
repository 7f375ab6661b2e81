"""Pictures and videos a person can look at: particles and boxes through a look-at pinhole camera.

This is the human-facing renderer (shaded discs, painter's algorithm, OpenCV). Observation images
for agents and the differentiable projection live in the scene camera, not here.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import cv2
import numpy as np

__all__ = ["View", "project", "render_frame", "write_video"]

_BACKGROUND = (245, 242, 236)  # BGR
_BOX_COLOUR = (90, 90, 90)
_DEEP = np.array([160, 80, 20], dtype=np.float64)  # BGR: deep blue
_FAST = np.array([250, 220, 140], dtype=np.float64)  # BGR: light cyan


@dataclass(frozen=True)
class View:
    """A look-at pinhole camera [m, degrees, pixels]; y is up."""

    eye: tuple[float, float, float] = (2.2, 1.6, 3.0)
    target: tuple[float, float, float] = (0.6, 0.4, 0.4)
    up: tuple[float, float, float] = (0.0, 1.0, 0.0)
    fov_deg: float = 40.0
    width: int = 640
    height: int = 480

    def basis(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Camera axes (right, up, forward) in world coordinates."""
        forward = np.subtract(self.target, self.eye).astype(np.float64)
        forward /= np.linalg.norm(forward)
        right = np.cross(forward, self.up)
        right /= np.linalg.norm(right)
        return right, np.cross(right, forward), forward


def project(points: np.ndarray, view: View) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates ``(N, 2)`` and depths ``(N,)`` [m] of world points ``(N, 3)`` [m]."""
    right, up, forward = view.basis()
    rel = np.asarray(points, dtype=np.float64) - np.asarray(view.eye, dtype=np.float64)
    depth = rel @ forward
    focal = 0.5 * view.height / np.tan(np.radians(view.fov_deg) / 2)
    safe = np.maximum(depth, 1e-6)
    u = view.width / 2 + focal * (rel @ right) / safe
    v = view.height / 2 - focal * (rel @ up) / safe
    return np.stack([u, v], axis=-1), depth


def _box_edges(lower: Sequence[float], upper: Sequence[float]) -> list[tuple[np.ndarray, np.ndarray]]:
    corners = np.array([[x, y, z] for x in (lower[0], upper[0]) for y in (lower[1], upper[1])
                        for z in (lower[2], upper[2])])
    edges = []
    for a in range(8):
        for b in range(a + 1, 8):
            if np.count_nonzero(corners[a] != corners[b]) == 1:
                edges.append((corners[a], corners[b]))
    return edges


def render_frame(positions: np.ndarray, view: View, *, particle_radius: float = 0.025,
                 boxes: Iterable[tuple[Sequence[float], Sequence[float]]] = (),
                 speeds: np.ndarray | None = None, text: str | None = None) -> np.ndarray:
    """An RGB frame ``(H, W, 3)`` uint8 of particles ``(N, 3)`` [m] (coloured by speed) and box outlines."""
    image = np.empty((view.height, view.width, 3), dtype=np.uint8)
    image[:] = _BACKGROUND
    focal = 0.5 * view.height / np.tan(np.radians(view.fov_deg) / 2)
    for lower, upper in boxes:
        for a, b in _box_edges(lower, upper):
            (pa, pb), _ = project(np.stack([a, b]), view)
            cv2.line(image, tuple(int(round(c)) for c in pa), tuple(int(round(c)) for c in pb), _BOX_COLOUR, 1,
                     cv2.LINE_AA)
    if len(positions):
        uv, depth = project(positions, view)
        order = np.argsort(-depth)  # far to near
        shade = np.zeros(len(positions)) if speeds is None else np.clip(np.asarray(speeds) / 2.0, 0.0, 1.0)
        colours = (1 - shade)[:, None] * _DEEP + shade[:, None] * _FAST
        radius_px = np.maximum(1, np.round(focal * particle_radius / np.maximum(depth, 1e-6))).astype(int)
        for i in order:
            if depth[i] <= 0:
                continue
            centre = (int(round(uv[i, 0])), int(round(uv[i, 1])))
            colour = tuple(int(c) for c in colours[i])
            cv2.circle(image, centre, int(radius_px[i]), colour, -1, cv2.LINE_AA)
            cv2.circle(image, centre, int(radius_px[i]), (60, 40, 20), 1, cv2.LINE_AA)
    if text:
        cv2.putText(image, text, (10, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (30, 30, 30), 1, cv2.LINE_AA)
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def write_video(frames: Sequence[np.ndarray], path: str | Path, fps: float = 30.0) -> Path:
    """Write RGB frames ``(H, W, 3)`` uint8 to ``path`` (``.mp4`` through OpenCV or ``.gif`` through Pillow)."""
    path = Path(path)
    if not frames:
        raise ValueError("no frames to write")
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix == ".gif":
        from PIL import Image

        images = [Image.fromarray(frame) for frame in frames]
        images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
        return path
    if path.suffix != ".mp4":
        raise ValueError(f"video path must end in .mp4 or .gif, got {path.name!r}")
    height, width = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (width, height))
    if not writer.isOpened():
        raise RuntimeError(f"OpenCV could not open an mp4 writer for {path}")
    try:
        for frame in frames:
            writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    finally:
        writer.release()
    return path
