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

__all__ = ["View", "Mesh", "project", "render_frame", "write_video"]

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


Mesh = tuple[np.ndarray, np.ndarray, tuple[int, int, int]]  # world vertices (V, 3), faces (F, 3), RGB


def _shade(rgb: Sequence[int], normal: np.ndarray, view: View) -> tuple[int, int, int]:
    """Flat Lambert shading (light from over the camera's shoulder), returned as BGR."""
    right, up, forward = view.basis()
    light = -forward + 0.6 * up + 0.3 * right
    light /= np.linalg.norm(light)
    intensity = 0.35 + 0.65 * abs(float(normal @ light))
    return tuple(int(min(255, c * intensity)) for c in reversed(rgb))


def render_frame(positions: np.ndarray, view: View, *, particle_radius: float = 0.025,
                 boxes: Iterable[tuple[Sequence[float], Sequence[float]]] = (),
                 meshes: Iterable[Mesh] = (), speeds: np.ndarray | None = None,
                 text: str | None = None) -> np.ndarray:
    """An RGB frame ``(H, W, 3)`` uint8: particles ``(N, 3)`` [m] (coloured by speed), box outlines and meshes.

    Triangles and particles are drawn together far to near (painter's algorithm), so liquid inside
    a container is hidden by the wall in front of it.
    """
    image = np.empty((view.height, view.width, 3), dtype=np.uint8)
    image[:] = _BACKGROUND
    focal = 0.5 * view.height / np.tan(np.radians(view.fov_deg) / 2)
    for lower, upper in boxes:
        for a, b in _box_edges(lower, upper):
            (pa, pb), _ = project(np.stack([a, b]), view)
            cv2.line(image, tuple(int(round(c)) for c in pa), tuple(int(round(c)) for c in pb), _BOX_COLOUR, 1,
                     cv2.LINE_AA)
    items: list[tuple[float, int, object]] = []  # (depth, kind, payload): kind 0 = triangle, 1 = particle
    for vertices, faces, rgb in meshes:
        uv, depth = project(vertices, view)
        corners = vertices[faces]
        normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
        normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
        face_depth = depth[faces].mean(axis=1)
        for f in np.nonzero((depth[faces] > 0).all(axis=1))[0]:
            items.append((float(face_depth[f]), 0, (np.round(uv[faces[f]]).astype(np.int32), _shade(rgb, normals[f], view))))
    if len(positions):
        uv, depth = project(positions, view)
        shade = np.zeros(len(positions)) if speeds is None else np.clip(np.asarray(speeds) / 2.0, 0.0, 1.0)
        colours = (1 - shade)[:, None] * _DEEP + shade[:, None] * _FAST
        radius_px = np.maximum(1, np.round(focal * particle_radius / np.maximum(depth, 1e-6))).astype(int)
        for i in np.nonzero(depth > 0)[0]:
            centre = (int(round(uv[i, 0])), int(round(uv[i, 1])))
            items.append((float(depth[i]), 1, (centre, int(radius_px[i]), tuple(int(c) for c in colours[i]))))
    items.sort(key=lambda item: -item[0])
    for _, kind, payload in items:
        if kind == 0:
            polygon, colour = payload
            cv2.fillConvexPoly(image, polygon, colour, cv2.LINE_AA)
        else:
            centre, radius, colour = payload
            cv2.circle(image, centre, radius, colour, -1, cv2.LINE_AA)
            cv2.circle(image, centre, radius, (60, 40, 20), 1, cv2.LINE_AA)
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
