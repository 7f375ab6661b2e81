"""The scene camera: a batched, differentiable pinhole camera for observations and projection losses.

Conventions:

* World coordinates are metres with **y up**.
* Camera coordinates follow OpenCV: ``x`` right, ``y`` down, ``z`` forward (the viewing direction),
  with ``x_cam = R @ x_world + t``.
* Images are ``(B, H, W)``; pixel ``(row, col) = (v, u)`` with ``u`` to the right and ``v`` down.
  Pixel centres sit at integer coordinates, so pixel ``u`` covers ``[u - 0.5, u + 0.5)`` and the
  whole image spans ``[-0.5, W - 0.5) x [-0.5, H - 0.5)``. A config camera's principal point is
  therefore ``((W - 1) / 2, (H - 1) / 2)``.
* Everything is batched over a leading ``B`` (``B >= 1``), device- and dtype-agnostic (the camera's
  parameters are moved to the points' device and dtype on use), and valid for particles behind the
  camera: those (depth ``<= near``) are ignored by the image functions, without NaNs or wrap-around.

Two images are produced from particle positions:

* :meth:`PinholeCamera.label_image` - the binary liquid labels an agent observes (a disc splat of
  radius ``radius_px`` per particle).
* :meth:`PinholeCamera.soft_image` - the differentiable projection of the SPNets paper (appendix
  D.1): an isotropic Gaussian per particle, summed, then a sigmoid; computed in a local window per
  particle and scattered into the image, so memory is ``O(B N window^2)`` rather than ``O(B N H W)``.

:meth:`PinholeCamera.object_mask` adds silhouettes of axis-aligned boxes (ray casting per pixel).

The catching scene's camera follows the target cup's x: every method takes an optional per-batch
``eye_offset`` ``(B, 3)`` [m] that translates the camera (eye and target) rigidly;
:meth:`PinholeCamera.follow_offset` builds that offset from a per-batch eye coordinate.
"""

from __future__ import annotations

import math
import operator
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
import torch
from torch import Tensor

__all__ = [
    "CameraConfig",
    "PinholeCamera",
    "SOFT_IMAGE_BIAS",
    "SOFT_IMAGE_GAIN",
    "SOFT_IMAGE_TRUNCATE",
    "look_at_rotation",
]

#: Default logit gain of :meth:`PinholeCamera.soft_image`: ``sigmoid(gain * S + bias)``.
SOFT_IMAGE_GAIN: float = 10.0
#: Default logit bias of :meth:`PinholeCamera.soft_image`; an empty pixel is ``sigmoid(-5) ~ 0.0067``.
SOFT_IMAGE_BIAS: float = -5.0
#: Default window half-width of :meth:`PinholeCamera.soft_image`, in units of ``sigma_px``.
SOFT_IMAGE_TRUNCATE: float = 3.0

_Vec3 = tuple[float, float, float]


def _as_vec3(value: Any, name: str) -> _Vec3:
    """``value`` as a tuple of 3 finite floats, or a ValueError naming ``name``."""
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise ValueError(f"CameraConfig.{name}: expected 3 numbers, got {value!r}") from error
    if array.shape != (3,):
        raise ValueError(f"CameraConfig.{name}: expected 3 numbers, got {value!r}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"CameraConfig.{name}: expected finite numbers, got {value!r}")
    return (float(array[0]), float(array[1]), float(array[2]))


def _as_positive_int(value: Any, name: str, owner: str = "CameraConfig") -> int:
    if isinstance(value, bool):
        raise ValueError(f"{owner}.{name}: expected a positive integer, got {value!r}")
    try:
        number = operator.index(value)
    except TypeError as error:
        raise ValueError(f"{owner}.{name}: expected a positive integer, got {value!r}") from error
    if number <= 0:
        raise ValueError(f"{owner}.{name}: expected a positive integer, got {value!r}")
    return int(number)


def _as_finite_float(value: Any, name: str, owner: str = "CameraConfig") -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{owner}.{name}: expected a number, got {value!r}")
    number = float(value)
    if not math.isfinite(number):
        raise ValueError(f"{owner}.{name}: expected a finite number, got {value!r}")
    return number


def look_at_rotation(eye: Sequence[float], target: Sequence[float],
                     up: Sequence[float] = (0.0, 1.0, 0.0)) -> np.ndarray:
    """World-to-camera rotation of a camera at ``eye`` looking at ``target`` (OpenCV axes).

    Rows are the camera axes in world coordinates: ``right = normalise(forward x up)``,
    ``down = forward x right`` and ``forward = normalise(target - eye)``, so ``R @ (x - eye)`` has
    ``x`` to the right of the image, ``y`` towards the image bottom (away from ``up``) and ``z``
    along the viewing direction; ``det R = +1``.

    Args:
        eye: Camera centre ``(3,)`` [m].
        target: A point on the optical axis ``(3,)`` [m], different from ``eye``.
        up: World direction ``(3,)`` that appears as image-up; not parallel to ``target - eye``.

    Returns:
        ``R`` ``(3, 3)`` float64.

    Raises:
        ValueError: ``eye == target`` or ``up`` is zero or parallel to the viewing direction.
    """
    eye_a = np.asarray(eye, dtype=np.float64)
    forward = np.asarray(target, dtype=np.float64) - eye_a
    norm = np.linalg.norm(forward)
    if not norm > 0:
        raise ValueError("CameraConfig.target: must differ from eye")
    forward = forward / norm
    up_a = np.asarray(up, dtype=np.float64)
    up_norm = np.linalg.norm(up_a)
    if not up_norm > 0:
        raise ValueError("CameraConfig.up: must be a non-zero vector")
    right = np.cross(forward, up_a / up_norm)
    right_norm = np.linalg.norm(right)
    if right_norm < 1e-6:
        raise ValueError("CameraConfig.up: must not be parallel to the view direction target - eye")
    right = right / right_norm
    down = np.cross(forward, right)
    return np.stack([right, down, forward])


@dataclass(frozen=True)
class CameraConfig:
    """A look-at pinhole camera with square pixels [pixels, degrees, metres]; world y is up.

    Attributes:
        width: Image width ``W`` [px], > 0.
        height: Image height ``H`` [px], > 0.
        fov_deg: Vertical field of view [deg], in ``(0, 180)``; ``fy = fx = (H / 2) / tan(fov / 2)``.
        eye: Camera centre [m].
        target: Point the optical axis passes through [m]; must differ from ``eye``.
        up: World direction that appears as image-up; must not be parallel to ``target - eye``.
        near: Near-plane depth [m], > 0; particles at depth ``<= near`` are not drawn.

    Raises:
        ValueError: On construction, naming the offending field, for non-positive or non-integer
            sizes, an out-of-range field of view or near plane, non-finite numbers, ``eye == target``
            or ``up`` parallel to the view direction.
    """

    width: int = 160
    height: int = 120
    fov_deg: float = 60.0
    eye: _Vec3 = (0.0, 0.5, 2.0)
    target: _Vec3 = (0.0, 0.3, 0.0)
    up: _Vec3 = (0.0, 1.0, 0.0)
    near: float = 0.01

    def __post_init__(self) -> None:
        object.__setattr__(self, "width", _as_positive_int(self.width, "width"))
        object.__setattr__(self, "height", _as_positive_int(self.height, "height"))
        fov = _as_finite_float(self.fov_deg, "fov_deg")
        if not 0.0 < fov < 180.0:
            raise ValueError(f"CameraConfig.fov_deg: expected a value in (0, 180), got {self.fov_deg!r}")
        object.__setattr__(self, "fov_deg", fov)
        near = _as_finite_float(self.near, "near")
        if not near > 0.0:
            raise ValueError(f"CameraConfig.near: expected a positive number, got {self.near!r}")
        object.__setattr__(self, "near", near)
        for name in ("eye", "target", "up"):
            object.__setattr__(self, name, _as_vec3(getattr(self, name), name))
        look_at_rotation(self.eye, self.target, self.up)  # raises for eye == target / bad up

    @property
    def focal_px(self) -> float:
        """Focal length ``fx = fy`` [px] from the vertical field of view."""
        return 0.5 * self.height / math.tan(math.radians(self.fov_deg) / 2.0)


def _label_kernels():
    """The compiled label kernel's module, or ``None`` without Numba (then the PyTorch path runs)."""
    from spnets_gym.physics._compiled import compiled_kernels

    return compiled_kernels("spnets_gym._camera_kernels_numba")


def _check_points(points: Tensor) -> None:
    if not isinstance(points, Tensor) or points.ndim != 3 or points.shape[-1] != 3:
        shape = tuple(points.shape) if isinstance(points, Tensor) else type(points).__name__
        raise ValueError(f"points: expected a tensor of shape (B, N, 3), got {shape}")
    if not points.is_floating_point():
        raise ValueError(f"points: expected a floating-point tensor, got {points.dtype}")


def _to_cpu_float64(value: Any, name: str) -> Tensor:
    """``value`` (tensor, array or nested sequence) as a float64 CPU tensor, detached."""
    if isinstance(value, Tensor):
        return value.detach().to(device="cpu", dtype=torch.float64)
    try:
        return torch.as_tensor(np.asarray(value, dtype=np.float64))
    except (TypeError, ValueError) as error:
        raise ValueError(f"PinholeCamera.{name}: expected numbers, got {value!r}") from error


class PinholeCamera:
    """A batched, differentiable pinhole camera (OpenCV axes: x right, y down, z forward).

    Build it from a :class:`CameraConfig` (``PinholeCamera(config)`` or
    :meth:`PinholeCamera.from_config`) or from explicit intrinsics and extrinsics
    (``PinholeCamera(fx=..., fy=..., cx=..., cy=..., rotation=..., translation=..., width=...,
    height=...)``). Parameters are kept in float64 on the CPU and cast to the points' device and
    dtype on every call; the camera itself has no trainable parameters.

    Attributes:
        width: Image width ``W`` [px].
        height: Image height ``H`` [px].
        near: Near-plane depth [m].
        fx, fy: Focal lengths [px].
        cx, cy: Principal point [px] (pixel centres at integer coordinates).
        config: The config it was built from, or ``None``.
    """

    def __init__(self, config: CameraConfig | None = None, *, fx: float | None = None,
                 fy: float | None = None, cx: float | None = None, cy: float | None = None,
                 rotation: Tensor | np.ndarray | Sequence[Sequence[float]] | None = None,
                 translation: Tensor | np.ndarray | Sequence[float] | None = None,
                 width: int | None = None, height: int | None = None, near: float | None = None) -> None:
        """Creates the camera.

        Args:
            config: A look-at config; when given, no other argument may be.
            fx: Horizontal focal length [px], > 0.
            fy: Vertical focal length [px], > 0.
            cx: Principal point column [px].
            cy: Principal point row [px].
            rotation: World-to-camera rotation ``R`` ``(3, 3)``, orthonormal with ``det R = +1``.
            translation: World-to-camera translation ``t`` ``(3,)`` [m]; ``x_cam = R x_world + t``.
            width: Image width [px], > 0.
            height: Image height [px], > 0.
            near: Near-plane depth [m], > 0; default 0.01.

        Raises:
            ValueError: Missing, conflicting or invalid parameters (the message names the argument).
        """
        explicit = dict(fx=fx, fy=fy, cx=cx, cy=cy, rotation=rotation, translation=translation,
                        width=width, height=height)
        if config is not None:
            if not isinstance(config, CameraConfig):
                raise ValueError(f"config: expected a CameraConfig, got {type(config).__name__}")
            given = [name for name, value in explicit.items() if value is not None]
            if given or near is not None:
                raise ValueError(f"PinholeCamera: pass either a config or explicit parameters, not both "
                                 f"(got config and {given + (['near'] if near is not None else [])})")
            focal = config.focal_px
            rot = look_at_rotation(config.eye, config.target, config.up)
            trans = -rot @ np.asarray(config.eye, dtype=np.float64)
            fx, fy = focal, focal
            cx, cy = (config.width - 1) / 2.0, (config.height - 1) / 2.0
            width, height, near = config.width, config.height, config.near
            rotation, translation = rot, trans
        else:
            missing = [name for name, value in explicit.items() if value is None]
            if missing:
                raise ValueError(f"PinholeCamera: missing {missing} (or pass a CameraConfig)")
            near = 0.01 if near is None else near
        self.config = config
        self.width = _as_positive_int(width, "width", "PinholeCamera")
        self.height = _as_positive_int(height, "height", "PinholeCamera")
        self.fx = _as_finite_float(fx, "fx", "PinholeCamera")
        self.fy = _as_finite_float(fy, "fy", "PinholeCamera")
        if not (self.fx > 0 and self.fy > 0):
            raise ValueError(f"PinholeCamera.fx/fy: focal lengths must be positive, got {fx!r}, {fy!r}")
        self.cx = _as_finite_float(cx, "cx", "PinholeCamera")
        self.cy = _as_finite_float(cy, "cy", "PinholeCamera")
        self.near = _as_finite_float(near, "near", "PinholeCamera")
        if not self.near > 0:
            raise ValueError(f"PinholeCamera.near: expected a positive number, got {near!r}")
        rot_t = _to_cpu_float64(rotation, "rotation")
        trans_t = _to_cpu_float64(translation, "translation")
        if rot_t.shape != (3, 3) or not bool(torch.isfinite(rot_t).all()):
            raise ValueError(f"PinholeCamera.rotation: expected a finite (3, 3) matrix, got shape "
                             f"{tuple(rot_t.shape)}")
        if (not torch.allclose(rot_t @ rot_t.T, torch.eye(3, dtype=torch.float64), atol=1e-6)
                or float(torch.linalg.det(rot_t)) < 0):
            raise ValueError("PinholeCamera.rotation: expected a proper rotation (orthonormal, det +1)")
        if trans_t.shape != (3,) or not bool(torch.isfinite(trans_t).all()):
            raise ValueError(f"PinholeCamera.translation: expected 3 finite numbers, got shape "
                             f"{tuple(trans_t.shape)}")
        self._rotation = rot_t.contiguous()
        self._translation = trans_t.contiguous()

    @classmethod
    def from_config(cls, config: CameraConfig) -> PinholeCamera:
        """The look-at camera described by ``config`` (same as ``PinholeCamera(config)``)."""
        return cls(config)

    def __repr__(self) -> str:
        return (f"PinholeCamera(width={self.width}, height={self.height}, fx={self.fx:.6g}, fy={self.fy:.6g}, "
                f"cx={self.cx:.6g}, cy={self.cy:.6g}, eye={tuple(round(float(c), 6) + 0.0 for c in self.eye)}, "
                f"near={self.near:g})")

    # ------------------------------------------------------------------ parameters

    def intrinsics(self, *, device: torch.device | str | None = None,
                   dtype: torch.dtype = torch.float64) -> Tensor:
        """The intrinsic matrix ``K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` ``(3, 3)`` [px]."""
        return torch.tensor([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]],
                            dtype=dtype, device=device)

    def extrinsics(self, *, device: torch.device | str | None = None,
                   dtype: torch.dtype = torch.float64) -> tuple[Tensor, Tensor]:
        """World-to-camera ``(R (3, 3), t (3,) [m])`` with ``x_cam = R @ x_world + t``."""
        return (self._rotation.to(device=device, dtype=dtype).clone(),
                self._translation.to(device=device, dtype=dtype).clone())

    @property
    def eye(self) -> Tensor:
        """Camera centre in world coordinates ``(3,)`` [m] (float64, CPU): ``-R^T t``."""
        return -(self._rotation.T @ self._translation)

    def follow_offset(self, position: Tensor, *, axis: int = 0) -> Tensor:
        """The ``eye_offset`` ``(B, 3)`` [m] that puts the eye's coordinate ``axis`` at ``position``.

        The catching scene's camera follows the target cup's x:
        ``camera.soft_image(points, eye_offset=camera.follow_offset(cup_x))`` shifts eye and target
        by ``cup_x - eye_x`` along world x, for each batch element.

        Args:
            position: Desired eye coordinate per batch element ``(B,)`` [m].
            axis: World axis to follow (0 = x, 1 = y, 2 = z).

        Returns:
            Offset ``(B, 3)`` [m], zero except along ``axis``; same device/dtype as ``position``.
        """
        if position.ndim != 1:
            raise ValueError(f"position: expected shape (B,), got {tuple(position.shape)}")
        if axis not in (0, 1, 2):
            raise ValueError(f"axis: expected 0, 1 or 2, got {axis!r}")
        eye_t = self.eye.to(device=position.device, dtype=position.dtype)
        offset = torch.zeros(position.shape[0], 3, device=position.device, dtype=position.dtype)
        offset[:, axis] = position - eye_t[axis]
        return offset

    # ------------------------------------------------------------------ projection

    def _camera_frame(self, points: Tensor, eye_offset: Tensor | None) -> Tensor:
        """Points ``(B, N, 3)`` in camera coordinates ``(B, N, 3)`` [m]."""
        rot = self._rotation.to(device=points.device, dtype=points.dtype)
        trans = self._translation.to(device=points.device, dtype=points.dtype)
        if eye_offset is not None:
            if not isinstance(eye_offset, Tensor):
                eye_offset = torch.as_tensor(eye_offset, device=points.device, dtype=points.dtype)
            if eye_offset.ndim == 1:
                eye_offset = eye_offset[None]
            if eye_offset.ndim != 2 or eye_offset.shape[-1] != 3 or eye_offset.shape[0] not in (1, points.shape[0]):
                raise ValueError(f"eye_offset: expected shape (B, 3) or (3,) with B = {points.shape[0]}, "
                                 f"got {tuple(eye_offset.shape)}")
            points = points - eye_offset.to(device=points.device, dtype=points.dtype)[:, None, :]
        return points @ rot.T + trans

    def project(self, points: Tensor, *, eye_offset: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Projects world points to pixel coordinates, differentiably.

        ``x_cam = R (x - eye_offset) + t``, ``depth = z_cam``,
        ``u = fx x_cam / depth + cx``, ``v = fy y_cam / depth + cy``.

        Args:
            points: World positions ``(B, N, 3)`` [m], any float dtype/device.
            eye_offset: Optional per-batch rigid camera translation ``(B, 3)`` or ``(3,)`` [m]: the
                camera of batch ``b`` sits at ``eye + eye_offset[b]`` looking at
                ``target + eye_offset[b]``.

        Returns:
            ``(uv (B, N, 2) [px], depth (B, N) [m])``; ``uv[..., 0]`` is the column ``u``,
            ``uv[..., 1]`` the row ``v``. Where ``depth <= near`` (behind the camera or too close),
            ``uv`` is computed with the depth clamped to ``near``: finite but meaningless, so mask
            such points with ``depth > near``.
        """
        _check_points(points)
        cam = self._camera_frame(points, eye_offset)
        depth = cam[..., 2]
        safe = depth.clamp_min(self.near)
        u = self.fx * cam[..., 0] / safe + self.cx
        v = self.fy * cam[..., 1] / safe + self.cy
        return torch.stack([u, v], dim=-1), depth

    def image_shift_to_world(self, shift: Tensor, depth: Tensor) -> Tensor:
        """World displacements ``(B, N, 3)`` [m] that move points at ``depth`` by ``shift`` pixels, parallel to the image.

        ``R^T (du·z/fx, dv·z/fy, 0)``: to first order the projection of ``x + Δ`` is ``uv + shift`` and the
        depth is unchanged. Differentiable w.r.t. both arguments (SOLVEPERCEPTION's back-projection).

        Args:
            shift: ``(B, N, 2)`` [px] as ``(du, dv)`` (column, row).
            depth: ``(B, N)`` [m] camera-frame depths (clamped to ``near``).
        """
        if shift.shape[-1] != 2 or shift.shape[:-1] != depth.shape:
            raise ValueError(f"shift (..., 2) and depth (...) must match, got {tuple(shift.shape)} and "
                             f"{tuple(depth.shape)}")
        z = depth.clamp_min(self.near)
        along_camera = torch.stack([shift[..., 0] * z / self.fx, shift[..., 1] * z / self.fy, torch.zeros_like(z)],
                                   dim=-1)
        return along_camera @ self._rotation.to(device=shift.device, dtype=shift.dtype)  # R^T v for row vectors

    def _valid(self, uv: Tensor, depth: Tensor, visible: Tensor | None) -> Tensor:
        """``(B, N)`` bool: finite, in front of the near plane and (if given) visible."""
        valid = (depth > self.near) & torch.isfinite(uv).all(dim=-1) & torch.isfinite(depth)
        if visible is not None:
            if not isinstance(visible, Tensor) or visible.shape != depth.shape:
                shape = tuple(visible.shape) if isinstance(visible, Tensor) else type(visible).__name__
                raise ValueError(f"visible: expected a bool tensor of shape {tuple(depth.shape)}, got {shape}")
            valid = valid & visible.to(device=depth.device, dtype=torch.bool)
        return valid

    def _window(self, uv: Tensor, half: int) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Nearest pixel and the ``(2 half + 1)`` pixel columns/rows around it (no grad).

        Returns ``(cu (B,N), cv (B,N), cols (B,N,K), rows (B,N,K))`` as int64, ``K = 2 half + 1``.
        ``uv`` is clamped to a margin around the image first (so huge or clamped projections cannot
        overflow the integer cast, and stay outside the image).
        """
        margin = self._clamp_margin(half)
        u = torch.nan_to_num(uv[..., 0], nan=-margin).clamp(-margin, self.width - 1 + margin)
        v = torch.nan_to_num(uv[..., 1], nan=-margin).clamp(-margin, self.height - 1 + margin)
        cu = torch.floor(u + 0.5).long()
        cv = torch.floor(v + 0.5).long()
        offsets = torch.arange(-half, half + 1, device=uv.device)
        return cu, cv, cu[..., None] + offsets, cv[..., None] + offsets

    @staticmethod
    def _clamp_margin(half: int) -> float:
        """[px] how far past the image :meth:`_window` (and the compiled splat) clamp a projection."""
        return half + 2.0

    def _canvas(self, batch: int, half: int, device: torch.device) -> tuple[Tensor, int]:
        """Flat offsets ``(B, 1)`` of each batch's padded canvas and the padding ``P`` [px].

        Windows from :meth:`_window` reach at most ``2 half + 2`` pixels past the image, so every
        window pixel lies on a ``(H + 2P) x (W + 2P)`` canvas with ``P = 2 half + 2``: scattering
        needs no bounds masks, and the image is the canvas's centre crop.
        """
        pad = 2 * half + 2
        size = (self.height + 2 * pad) * (self.width + 2 * pad)
        return torch.arange(batch, device=device).view(batch, 1) * size, pad

    # ------------------------------------------------------------------ images

    def label_image(self, points: Tensor, *, visible: Tensor | None = None, radius_px: float = 1.0,
                    eye_offset: Tensor | None = None) -> Tensor:
        """Binary liquid labels: a disc of radius ``radius_px`` splatted at each particle's projection.

        A pixel ``(v, u)`` is set when some visible particle in front of the near plane projects to
        ``(u_i, v_i)`` with ``(u - u_i)^2 + (v - v_i)^2 <= radius_px^2`` (pixel centres at integer
        coordinates), or ``(v, u)`` is the pixel containing the projection (so every such particle
        inside the image marks at least one pixel, even with ``radius_px < 0.5``). Discs overlapping
        the image border are clipped. Vectorised: each particle writes its ``(2k + 1)^2`` window,
        ``k = floor(radius_px + 0.5)``, through a flat index into a padded canvas that is then
        cropped (memory ``O(B N k^2)``). On the CPU (with Numba) the windows are walked in one compiled call
        instead (:mod:`spnets_gym._camera_kernels_numba`), which sets the same pixels bit for bit.
        Not differentiable (see :meth:`soft_image`).

        Args:
            points: World positions ``(B, N, 3)`` [m].
            visible: Optional ``(B, N)`` bool; ``False`` particles (e.g. occluded) set nothing.
            radius_px: Disc radius [px], finite and ``>= 0``.
            eye_offset: Optional per-batch camera translation ``(B, 3)`` [m] (see :meth:`project`).

        Returns:
            ``(B, H, W)`` bool tensor on the points' device.
        """
        _check_points(points)
        radius = float(radius_px)
        if not (math.isfinite(radius) and radius >= 0):
            raise ValueError(f"radius_px: expected a finite number >= 0, got {radius_px!r}")
        batch, height, width = points.shape[0], self.height, self.width
        with torch.no_grad():
            uv, depth = self.project(points.detach(), eye_offset=eye_offset)
            valid = self._valid(uv, depth, visible)
            half = int(math.floor(radius + 0.5))
            if _label_kernels() is not None and uv.device.type == "cpu" and uv.dtype in (torch.float32, torch.float64):
                return self._label_compiled(uv, valid, radius, half)
            cu, cv, cols, rows = self._window(uv, half)
            cols_b = cols[..., None, :]  # (B, N, 1, K)
            rows_b = rows[..., :, None]  # (B, N, K, 1)
            du = cols.to(uv.dtype) - uv[..., 0, None]
            dv = rows.to(uv.dtype) - uv[..., 1, None]
            hit = dv.square()[..., :, None] + du.square()[..., None, :] <= radius * radius
            if radius * radius < 0.5:  # otherwise the containing pixel (d^2 <= 1/2) is already in
                hit = hit | ((cols_b == cu[..., None, None]) & (rows_b == cv[..., None, None]))
            hit = hit & valid[..., None, None]
            canvas, pad = self._canvas(batch, half, points.device)
            index = torch.where(hit, canvas[..., None, None] + (rows_b + pad) * (width + 2 * pad) + cols_b + pad,
                                batch * (height + 2 * pad) * (width + 2 * pad))
            flat = torch.zeros(batch * (height + 2 * pad) * (width + 2 * pad) + 1, dtype=torch.bool,
                               device=points.device)
            flat[index.reshape(-1)] = True
        image = flat[:-1].view(batch, height + 2 * pad, width + 2 * pad)
        return image[:, pad:pad + height, pad:pad + width].contiguous()

    def _label_compiled(self, uv: Tensor, valid: Tensor, radius: float, half: int) -> Tensor:
        """:meth:`label_image`'s splat in one compiled call (CPU; the same pixels as the PyTorch path, bit for bit)."""
        scalar = np.float32 if uv.dtype == torch.float32 else np.float64
        margin = self._clamp_margin(half)
        image = torch.zeros(uv.shape[0], self.height, self.width, dtype=torch.bool)
        _label_kernels().label_disc(
            uv.contiguous().numpy(), valid.contiguous().numpy(), np.arange(-half, half + 1).astype(scalar),
            scalar(radius * radius), radius * radius < 0.5, scalar(-margin), scalar(self.width - 1 + margin),
            scalar(-margin), scalar(self.height - 1 + margin), scalar(0.5), image.numpy())
        return image

    def soft_image(self, points: Tensor, *, visible: Tensor | None = None, sigma_px: float = 1.0,
                   gain: float = SOFT_IMAGE_GAIN, bias: float = SOFT_IMAGE_BIAS,
                   truncate: float = SOFT_IMAGE_TRUNCATE, eye_offset: Tensor | None = None) -> Tensor:
        """The differentiable projection image of SPNets (paper appendix D.1).

        For each pixel ``p = (v, u)`` (centre at integer coordinates) and the visible particles
        ``i`` in front of the near plane, with projections ``(u_i, v_i)`` from :meth:`project`::

            S(p) = sum_i [p in window_i] * exp(-((u - u_i)^2 + (v - v_i)^2) / (2 sigma_px^2))
            I(p) = sigmoid(gain * S(p) + bias) = 1 / (1 + exp(-(gain * S(p) + bias)))

        With the defaults ``gain = 10``, ``bias = -5`` an empty pixel is ``sigmoid(-5) ~ 0.0067``,
        a pixel with one particle exactly at its centre is ``sigmoid(5) ~ 0.9933``, and the 0.5
        level set is where the summed Gaussians reach ``S = 0.5`` (one particle: radius
        ``sigma_px sqrt(2 ln 2) ~ 1.18 sigma_px``).

        Truncation: ``window_i`` is the ``(2w + 1) x (2w + 1)`` pixel square centred on the pixel
        containing the projection, ``w = ceil(truncate * sigma_px + 0.5)``; it contains every pixel
        whose centre lies within ``truncate * sigma_px`` of ``(u_i, v_i)``, so each dropped term is
        below ``exp(-truncate^2 / 2)`` (~0.011 for ``truncate = 3``), and when the window moves by a
        pixel the image changes by less than ``gain/4 * exp(-(truncate * sigma_px + 1)^2 /
        (2 sigma_px^2))``. Inside the windows the result equals the dense formula to rounding (the
        Gaussian is evaluated as the product of its two 1-D factors). Windows are scattered with
        ``index_add`` into a flat, padded canvas that is then cropped, so memory is ``O(B N w^2)``; differentiable w.r.t. ``points``
        (and ``eye_offset``).

        Values lie in ``(0, 1)`` mathematically; in float32 pixels under many coincident particles
        round to exactly 1.

        Args:
            points: World positions ``(B, N, 3)`` [m], any float dtype/device.
            visible: Optional ``(B, N)`` bool; ``False`` particles contribute nothing.
            sigma_px: Gaussian standard deviation [px], > 0.
            gain: Logit gain (dimensionless), applied to the summed Gaussians.
            bias: Logit bias (dimensionless); sets the empty-pixel value ``sigmoid(bias)``.
            truncate: Window half-width in units of ``sigma_px``, > 0.
            eye_offset: Optional per-batch camera translation ``(B, 3)`` [m] (see :meth:`project`).

        Returns:
            ``(B, H, W)`` tensor in the points' dtype and device.
        """
        _check_points(points)
        sigma = float(sigma_px)
        if not (math.isfinite(sigma) and sigma > 0):
            raise ValueError(f"sigma_px: expected a finite number > 0, got {sigma_px!r}")
        if not (math.isfinite(float(truncate)) and float(truncate) > 0):
            raise ValueError(f"truncate: expected a finite number > 0, got {truncate!r}")
        if not (math.isfinite(float(gain)) and math.isfinite(float(bias))):
            raise ValueError(f"gain/bias: expected finite numbers, got {gain!r}, {bias!r}")
        batch, height, width = points.shape[0], self.height, self.width
        finite = torch.isfinite(points).all(dim=-1, keepdim=True)
        points = torch.where(finite, points, torch.zeros((), dtype=points.dtype, device=points.device))
        uv, depth = self.project(points, eye_offset=eye_offset)
        half = int(math.ceil(float(truncate) * sigma + 0.5))
        with torch.no_grad():
            valid = self._valid(uv, depth, visible) & finite[..., 0]
            cu, cv, cols, rows = self._window(uv.detach(), half)
            # Windows entirely outside the image contribute nothing; dropping them keeps far-away
            # (possibly huge) projections out of the arithmetic below.
            valid = valid & (cu + half >= 0) & (cu - half < width) & (cv + half >= 0) & (cv - half < height)
            canvas, pad = self._canvas(batch, half, points.device)
            row_index = canvas[..., None] + (rows + pad) * (width + 2 * pad)  # (B, N, K)
            index = row_index[..., :, None] + (cols + pad)[..., None, :]  # (B, N, K, K)
        zero = torch.zeros((), dtype=uv.dtype, device=uv.device)
        uv_safe = torch.where(valid[..., None], uv, zero)
        inv = 1.0 / (2.0 * sigma * sigma)
        gauss_u = torch.exp(-(cols.to(uv.dtype) - uv_safe[..., 0, None]).square() * inv)  # (B, N, K)
        gauss_u = torch.where(valid[..., None], gauss_u, zero)  # ignored particles add exact zeros
        gauss_v = torch.exp(-(rows.to(uv.dtype) - uv_safe[..., 1, None]).square() * inv)  # (B, N, K)
        values = gauss_v[..., :, None] * gauss_u[..., None, :]  # (B, N, K, K)
        flat = torch.zeros(batch * (height + 2 * pad) * (width + 2 * pad), dtype=uv.dtype, device=points.device)
        flat = flat.index_add(0, index.reshape(-1), values.reshape(-1))
        density = flat.view(batch, height + 2 * pad, width + 2 * pad)[:, pad:pad + height, pad:pad + width]
        return torch.sigmoid(gain * density + bias)

    def object_mask(self, lower: Tensor, upper: Tensor, *, eye_offset: Tensor | None = None,
                    batch_size: int | None = None) -> Tensor:
        """Silhouettes of axis-aligned boxes: pixels whose ray hits a box beyond the near plane.

        The ray through pixel centre ``(u, v)`` is ``eye + s R^T [(u - cx)/fx, (v - cy)/fy, 1]``
        with ``s`` the depth [m]; a pixel is set if, for some box, the slab intersection interval
        ``[s_in, s_out]`` has ``s_out >= max(s_in, near)``.

        Args:
            lower: Box minimum corners ``(K, 3)`` or per batch ``(B, K, 3)`` [m].
            upper: Box maximum corners, same shape as ``lower`` [m].
            eye_offset: Optional per-batch camera translation ``(B, 3)`` [m] (see :meth:`project`).
            batch_size: ``B`` when neither the boxes nor ``eye_offset`` carry a batch (default 1).

        Returns:
            ``(B, H, W)`` bool tensor on the boxes' device.
        """
        if lower.shape != upper.shape or lower.ndim not in (2, 3) or lower.shape[-1] != 3:
            raise ValueError(f"lower/upper: expected equal shapes (K, 3) or (B, K, 3), got "
                             f"{tuple(lower.shape)} and {tuple(upper.shape)}")
        dtype = lower.dtype if lower.is_floating_point() else torch.float64
        device = lower.device
        lower = lower.detach().to(dtype)
        upper = upper.detach().to(dtype)
        sizes = {lower.shape[0]} if lower.ndim == 3 else set()
        if eye_offset is not None:
            eye_offset = torch.as_tensor(eye_offset, dtype=dtype, device=device).reshape(-1, 3)
            sizes.add(eye_offset.shape[0])
        if batch_size is not None:
            sizes.add(int(batch_size))
        sizes.discard(1)
        if len(sizes) > 1:
            raise ValueError(f"object_mask: inconsistent batch sizes {sorted(sizes)}")
        batch = sizes.pop() if sizes else 1
        if lower.ndim == 2:
            lower, upper = lower[None], upper[None]
        lower = lower.expand(batch, -1, -1)
        upper = upper.expand(batch, -1, -1)
        rot = self._rotation.to(device=device, dtype=dtype)
        eye = self.eye.to(device=device, dtype=dtype).expand(batch, 3)
        if eye_offset is not None:
            eye = eye + eye_offset.expand(batch, 3)
        u = torch.arange(self.width, device=device, dtype=dtype)
        v = torch.arange(self.height, device=device, dtype=dtype)
        vv, uu = torch.meshgrid(v, u, indexing="ij")
        rays_cam = torch.stack([(uu - self.cx) / self.fx, (vv - self.cy) / self.fy, torch.ones_like(uu)], -1)
        rays = rays_cam.reshape(-1, 3) @ rot  # (HW, 3) world directions, unit depth
        origin = eye[:, None, None, :]  # (B, 1, 1, 3)
        d = rays[None, :, None, :]  # (1, HW, 1, 3)
        lo = lower[:, None, :, :] - origin  # (B, 1, K, 3)
        hi = upper[:, None, :, :] - origin
        parallel = d == 0
        safe_d = torch.where(parallel, torch.ones((), dtype=dtype, device=device), d)
        t0, t1 = lo / safe_d, hi / safe_d
        t_near = torch.minimum(t0, t1)
        t_far = torch.maximum(t0, t1)
        inside_slab = (lo <= 0) & (hi >= 0)
        inf = torch.tensor(math.inf, dtype=dtype, device=device)
        t_near = torch.where(parallel, torch.where(inside_slab, -inf, inf), t_near)
        t_far = torch.where(parallel, torch.where(inside_slab, inf, -inf), t_far)
        s_in = t_near.amax(dim=-1).clamp_min(self.near)  # (B, HW, K)
        s_out = t_far.amin(dim=-1)
        hit = (s_out >= s_in).any(dim=-1)
        return hit.view(batch, self.height, self.width)
