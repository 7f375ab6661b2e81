"""Scene camera: projection by hand, label splats, the differentiable soft image, config validation."""

from __future__ import annotations

import math

import pytest
import torch

from spnets_gym.camera import (SOFT_IMAGE_BIAS, SOFT_IMAGE_GAIN, CameraConfig, PinholeCamera,
                               look_at_rotation)

F64 = torch.float64
W, H = 32, 24
DEPTH = 2.0


def front_camera(**overrides: object) -> PinholeCamera:
    """A small camera at z = DEPTH looking down -z at the origin: x_cam = x_world, y_cam = -y_world."""
    kwargs = dict(width=W, height=H, fov_deg=60.0, eye=(0.0, 0.0, DEPTH), target=(0.0, 0.0, 0.0))
    kwargs.update(overrides)
    return PinholeCamera(CameraConfig(**kwargs))


def point_at(camera: PinholeCamera, u: float, v: float, depth: float = DEPTH) -> list[float]:
    """World point of the front camera that projects to pixel coordinates (u, v) at ``depth``."""
    return [(u - camera.cx) * depth / camera.fx, -(v - camera.cy) * depth / camera.fy, DEPTH - depth]


def pixels(image: torch.Tensor) -> set[tuple[int, int]]:
    """The (v, u) coordinates of the set pixels of one (H, W) bool image."""
    return {(int(v), int(u)) for v, u in torch.nonzero(image).tolist()}


def dense_soft_image(camera: PinholeCamera, points: torch.Tensor, *, sigma_px: float, truncate: float | None,
                     gain: float = SOFT_IMAGE_GAIN, bias: float = SOFT_IMAGE_BIAS) -> torch.Tensor:
    """Brute-force N x H x W reference of soft_image (optionally with the same square window)."""
    uv, depth = camera.project(points)
    valid = depth > camera.near
    u = torch.arange(camera.width, dtype=points.dtype)[None, None, None, :]
    v = torch.arange(camera.height, dtype=points.dtype)[None, None, :, None]
    du = u - uv[..., 0, None, None]
    dv = v - uv[..., 1, None, None]
    gauss = torch.exp(-(du**2 + dv**2) / (2 * sigma_px**2))
    if truncate is not None:
        half = math.ceil(truncate * sigma_px + 0.5)
        cu = torch.floor(uv[..., 0] + 0.5)[..., None, None]
        cv = torch.floor(uv[..., 1] + 0.5)[..., None, None]
        gauss = gauss * ((u - cu).abs() <= half) * ((v - cv).abs() <= half)
    density = (gauss * valid[..., None, None]).sum(dim=1)
    return torch.sigmoid(gain * density + bias)


# ---------------------------------------------------------------------- projection


def test_point_on_optical_axis_projects_to_principal_point() -> None:
    """A point on the optical axis lands on (cx, cy) = ((W-1)/2, (H-1)/2) with depth = its distance."""
    camera = front_camera()
    uv, depth = camera.project(torch.tensor([[[0.0, 0.0, 0.5]]], dtype=F64))
    assert (camera.cx, camera.cy) == ((W - 1) / 2, (H - 1) / 2)
    torch.testing.assert_close(uv, torch.tensor([[[camera.cx, camera.cy]]], dtype=F64), rtol=0, atol=1e-12)
    torch.testing.assert_close(depth, torch.tensor([[1.5]], dtype=F64), rtol=0, atol=1e-12)


def test_displaced_point_matches_closed_form() -> None:
    """A point 0.1 m right and 0.05 m up at depth 2 lands at (cx + fx 0.1/2, cy - fy 0.05/2), fx from the fov."""
    camera = front_camera()
    focal = (H / 2) / math.tan(math.radians(30.0))
    assert camera.fx == pytest.approx(focal) and camera.fy == pytest.approx(focal)
    uv, depth = camera.project(torch.tensor([[[0.1, 0.05, 0.0]]], dtype=F64))
    expected = torch.tensor([[[camera.cx + focal * 0.1 / 2, camera.cy - focal * 0.05 / 2]]], dtype=F64)
    torch.testing.assert_close(uv, expected, rtol=0, atol=1e-12)
    torch.testing.assert_close(depth, torch.tensor([[2.0]], dtype=F64))


def test_side_camera_look_at_by_hand() -> None:
    """Camera at (3, 1, 0) looking at (0, 1, 0): R = [[0,0,-1],[0,-1,0],[-1,0,0]], t = (0, 1, 3), hand pixels."""
    camera = PinholeCamera(CameraConfig(width=W, height=H, eye=(3.0, 1.0, 0.0), target=(0.0, 1.0, 0.0)))
    rotation, translation = camera.extrinsics()
    torch.testing.assert_close(rotation, torch.tensor([[0.0, 0, -1], [0, -1, 0], [-1, 0, 0]], dtype=F64))
    torch.testing.assert_close(translation, torch.tensor([0.0, 1.0, 3.0], dtype=F64))
    # World -z is image-right seen from +x; world +y is image-up.
    points = torch.tensor([[[0.0, 1.0, -0.5], [1.0, 1.2, 0.0]]], dtype=F64)
    uv, depth = camera.project(points)
    f = camera.fx
    expected = torch.tensor([[[camera.cx + f * 0.5 / 3, camera.cy], [camera.cx, camera.cy - f * 0.2 / 2]]], dtype=F64)
    torch.testing.assert_close(uv, expected, rtol=0, atol=1e-12)
    torch.testing.assert_close(depth, torch.tensor([[3.0, 2.0]], dtype=F64))


def test_up_is_image_up_and_right_is_image_right() -> None:
    """For a tilted look-at camera a point above the target has smaller v; one to the right larger u."""
    camera = PinholeCamera(CameraConfig(width=W, height=H, eye=(0.4, 1.5, 2.0), target=(0.1, 0.3, 0.0)))
    rotation, _ = camera.extrinsics()
    right_world = rotation[0]
    points = torch.tensor([[[0.1, 0.3, 0.0], [0.1, 0.4, 0.0], [0.1, 0.3, 0.0]]], dtype=F64)
    points[0, 2] += 0.1 * right_world
    uv, _ = camera.project(points)
    assert uv[0, 1, 1] < uv[0, 0, 1] - 0.5  # above the target: smaller row
    assert uv[0, 2, 0] > uv[0, 0, 0] + 0.5  # to the right: larger column
    assert abs(float(uv[0, 2, 1] - uv[0, 0, 1])) < 1e-9
    assert abs(float(torch.linalg.det(rotation)) - 1.0) < 1e-12


def test_project_equals_intrinsics_times_extrinsics() -> None:
    """project() equals K (R x + t) / z for random points, and explicit parameters rebuild the same camera."""
    camera = PinholeCamera(CameraConfig(width=W, height=H, fov_deg=45.0, eye=(0.7, 0.9, 1.3), target=(0.0, 0.2, 0.1)))
    rotation, translation = camera.extrinsics()
    points = torch.rand(2, 7, 3, dtype=F64, generator=torch.Generator().manual_seed(0)) * 0.4
    homog = (points @ rotation.T + translation) @ camera.intrinsics().T
    uv, depth = camera.project(points)
    torch.testing.assert_close(uv, homog[..., :2] / homog[..., 2:], rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(depth, homog[..., 2])
    explicit = PinholeCamera(fx=camera.fx, fy=camera.fy, cx=camera.cx, cy=camera.cy, rotation=rotation,
                             translation=translation, width=W, height=H)
    torch.testing.assert_close(explicit.project(points)[0], uv, rtol=0, atol=0)
    torch.testing.assert_close(camera.eye, torch.tensor([0.7, 0.9, 1.3], dtype=F64))


def test_eye_offset_translates_the_camera_per_batch() -> None:
    """eye_offset moves each batch's camera rigidly: shifting points and camera together changes nothing."""
    camera = front_camera()
    base = torch.tensor([[[0.1, -0.05, 0.2], [-0.2, 0.1, -0.3]]], dtype=F64)
    offset = torch.tensor([[0.0, 0.0, 0.0], [0.3, -0.1, 0.05]], dtype=F64)
    points = base.repeat(2, 1, 1) + offset[:, None, :]
    uv, depth = camera.project(points, eye_offset=offset)
    torch.testing.assert_close(uv[1], uv[0], rtol=0, atol=1e-12)
    torch.testing.assert_close(depth[1], depth[0], rtol=0, atol=1e-12)
    follow = camera.follow_offset(torch.tensor([0.5, -1.0], dtype=F64))
    torch.testing.assert_close(follow, torch.tensor([[0.5, 0, 0], [-1.0, 0, 0]], dtype=F64))
    assert not torch.allclose(camera.project(points)[0][1], uv[1])


def test_project_is_dtype_agnostic_and_handles_empty() -> None:
    """float32 points give float32 outputs close to float64; N = 0 gives empty outputs and blank images."""
    camera = front_camera()
    points = torch.tensor([[[0.1, 0.2, 0.3]]])
    uv32, depth32 = camera.project(points)
    uv64, _ = camera.project(points.double())
    assert uv32.dtype == torch.float32 and depth32.dtype == torch.float32
    torch.testing.assert_close(uv32.double(), uv64, rtol=1e-6, atol=1e-4)
    empty = torch.zeros(3, 0, 3)
    assert camera.project(empty)[0].shape == (3, 0, 2)
    assert camera.label_image(empty).shape == (3, H, W) and not camera.label_image(empty).any()
    torch.testing.assert_close(camera.soft_image(empty),
                               torch.full((3, H, W), torch.sigmoid(torch.tensor(SOFT_IMAGE_BIAS)).item()))


# ---------------------------------------------------------------------- label image


def test_label_image_sets_exact_pixels() -> None:
    """Discs of radius 1 / 0 / clipped at the corner mark exactly the hand-listed (v, u) pixels."""
    camera = front_camera()
    points = torch.tensor([[point_at(camera, 10.2, 5.3), point_at(camera, 0.1, 0.2)]], dtype=F64)
    image = camera.label_image(points, radius_px=1.0)
    assert image.shape == (1, H, W) and image.dtype == torch.bool
    assert pixels(image[0]) == {(5, 10), (5, 11), (6, 10), (0, 0), (0, 1), (1, 0)}
    single = camera.label_image(points[:, :1], radius_px=0.0)
    assert pixels(single[0]) == {(5, 10)}  # the pixel containing (10.2, 5.3)
    big = camera.label_image(torch.tensor([[point_at(camera, 20.0, 12.0, depth=1.5)]], dtype=F64), radius_px=1.5)
    assert pixels(big[0]) == {(12 + dv, 20 + du) for dv in (-1, 0, 1) for du in (-1, 0, 1)}


def test_label_image_ignores_outside_behind_and_invisible() -> None:
    """Particles outside the image, behind the camera (incl. mirrored into view), at the eye or NaN set nothing."""
    camera = front_camera()
    points = torch.tensor([[
        point_at(camera, -50.0, 10.0),  # left of the image
        point_at(camera, 10.0, 1e9),  # far below
        [0.05, 0.0, DEPTH + 1.0],  # behind: the naive projection would land inside the image
        [0.0, 0.0, DEPTH],  # at the eye (depth 0)
        [0.0, 0.0, DEPTH - 0.005],  # in front but closer than near = 0.01
        [math.nan, 0.0, 0.0],
    ]], dtype=F64)
    assert not camera.label_image(points, radius_px=3.0).any()
    inside = torch.tensor([[point_at(camera, 8.0, 8.0), point_at(camera, 20.0, 15.0)]], dtype=F64)
    visible = torch.tensor([[False, True]])
    assert pixels(camera.label_image(inside, visible=visible, radius_px=0.0)[0]) == {(15, 20)}
    assert not camera.label_image(inside, visible=torch.zeros(1, 2, dtype=torch.bool)).any()


def test_label_image_batches_are_independent() -> None:
    """Each batch element's image equals that element rendered alone, including per-batch eye offsets."""
    camera = front_camera()
    a = torch.tensor([[point_at(camera, 5.0, 5.0), point_at(camera, 25.0, 3.0)]], dtype=F64)
    b = torch.tensor([[point_at(camera, 12.0, 20.0), point_at(camera, 30.0, 22.0)]], dtype=F64)
    offset = torch.tensor([[0.0, 0.0, 0.0], [0.05, 0.0, 0.0]], dtype=F64)
    both = camera.label_image(torch.cat([a, b]), radius_px=1.2, eye_offset=offset)
    assert torch.equal(both[0], camera.label_image(a, radius_px=1.2)[0])
    assert torch.equal(both[1], camera.label_image(b, radius_px=1.2, eye_offset=offset[1:])[0])
    assert not torch.equal(both[1], camera.label_image(b, radius_px=1.2)[0])
    assert both[0].any() and both[1].any() and not (both[0] & both[1]).any()


@pytest.mark.parametrize("dtype", [torch.float32, F64])
def test_label_image_compiled_equals_pytorch_path(dtype: torch.dtype, monkeypatch: pytest.MonkeyPatch) -> None:
    """The compiled splat (CPU) sets the PyTorch path's pixels bit for bit: radii from 0 to past a pixel, discs
    clipped at every border, particles far outside, behind the camera, NaN and inf, a visibility mask and offsets."""
    import spnets_gym.camera as camera_module

    if camera_module._label_kernels() is None:
        pytest.skip("no Numba: only the PyTorch path exists")
    camera = front_camera()
    gen = torch.Generator().manual_seed(3)
    points = torch.cat([random_points(3, 400, seed=4),  # some beyond the borders, discs clipped there
                        torch.tensor([[point_at(camera, -0.49, 0.5), point_at(camera, W - 0.51, H - 0.5),
                                       point_at(camera, 1e7, 3.0), [0.05, 0.0, DEPTH + 1.0], [math.nan, 0.0, 0.0],
                                       [math.inf, 0.0, 0.0], [0.0, -math.inf, 0.0]]], dtype=F64).expand(3, -1, -1)],
                       dim=1).to(dtype)
    visible = torch.rand(3, points.shape[1], generator=gen) > 0.2
    offset = torch.tensor([[0.0, 0.0, 0.0], [0.05, -0.02, 0.1], [-0.3, 0.0, 0.0]], dtype=dtype)
    compiled_kernels = camera_module._label_kernels
    for radius in (0.0, 0.3, 0.5, 0.71, 1.0, 1.5, 2.6):
        for mask in (None, visible):
            compiled = camera.label_image(points, visible=mask, radius_px=radius, eye_offset=offset)
            monkeypatch.setattr(camera_module, "_label_kernels", lambda: None)
            reference = camera.label_image(points, visible=mask, radius_px=radius, eye_offset=offset)
            monkeypatch.setattr(camera_module, "_label_kernels", compiled_kernels)
            assert compiled.dtype == torch.bool and compiled.shape == (3, H, W)
            assert torch.equal(compiled, reference), (radius, mask is None)
            assert reference.any()
    # at least one disc is clipped: a set pixel on each border
    full = camera.label_image(points, radius_px=2.6)
    assert full[:, 0].any() and full[:, -1].any() and full[:, :, 0].any() and full[:, :, -1].any()


# ---------------------------------------------------------------------- soft image


def random_points(batch: int, count: int, seed: int) -> torch.Tensor:
    """Points spread over the front camera's view at depths 1.5-2.5 m (float64)."""
    gen = torch.Generator().manual_seed(seed)
    xy = (torch.rand(batch, count, 2, dtype=F64, generator=gen) - 0.5) * torch.tensor([2.0, 1.4], dtype=F64)
    z = (torch.rand(batch, count, 1, dtype=F64, generator=gen) - 0.5)
    return torch.cat([xy, z], dim=-1)


def test_soft_image_gradcheck() -> None:
    """gradcheck in float64 w.r.t. points (and eye_offset), with one particle behind the camera."""
    camera = front_camera()
    points = random_points(2, 3, seed=1)
    points[1, 2] = torch.tensor([0.1, 0.0, DEPTH + 0.5], dtype=F64)  # behind: no contribution, zero grad
    points.requires_grad_(True)
    offset = torch.tensor([[0.0, 0.0, 0.0], [0.02, -0.01, 0.03]], dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda p, o: camera.soft_image(p, sigma_px=1.5, eye_offset=o),
                                    (points, offset), eps=1e-6, atol=1e-6)
    (grad,) = torch.autograd.grad(camera.soft_image(points, sigma_px=1.5).sum(), points)
    assert torch.isfinite(grad).all() and torch.all(grad[1, 2] == 0) and grad[0].abs().sum() > 0


def test_soft_image_window_equals_dense_reference() -> None:
    """The windowed scatter equals the dense N x H x W formula with the same window (1e-12 rel, float64)."""
    camera = front_camera()
    points = random_points(3, 40, seed=2)
    for sigma in (0.7, 1.0, 2.3):
        fast = camera.soft_image(points, sigma_px=sigma)
        reference = dense_soft_image(camera, points, sigma_px=sigma, truncate=3.0)
        torch.testing.assert_close(fast, reference, rtol=1e-12, atol=0)
        # Truncation error against the untruncated formula: each dropped term < exp(-9/2).
        exact = dense_soft_image(camera, points, sigma_px=sigma, truncate=None)
        gap = (fast - exact).abs().max()  # sigmoid is gain/4-Lipschitz in S
        assert 0 < gap < SOFT_IMAGE_GAIN / 4 * 40 * math.exp(-4.5)
    wide = camera.soft_image(points, sigma_px=1.0, truncate=40.0)  # window covers the whole image
    torch.testing.assert_close(wide, dense_soft_image(camera, points, sigma_px=1.0, truncate=None),
                               rtol=1e-12, atol=0)


def test_soft_image_values_and_constants() -> None:
    """Values lie in (0, 1); an empty pixel is sigmoid(bias) ~ 0; a particle's centre pixel is sigmoid(gain + bias)."""
    camera = front_camera()
    image = camera.soft_image(random_points(2, 30, seed=3))
    assert image.dtype == F64 and bool(((image > 0) & (image < 1)).all())
    single = camera.soft_image(torch.tensor([[point_at(camera, 9.0, 7.0)]], dtype=F64))
    assert single[0, 7, 9].item() == pytest.approx(1 / (1 + math.exp(-(SOFT_IMAGE_GAIN + SOFT_IMAGE_BIAS))))
    assert single[0, 7, 9] > 0.99 and single[0, 0, 0].item() == pytest.approx(1 / (1 + math.exp(-SOFT_IMAGE_BIAS)))
    assert single[0, 0, 0] < 0.01 and single[0, 7, 10] > 0.5
    ignored = torch.tensor([[[0.05, 0.0, DEPTH + 1.0], [math.nan, 0.0, 0.0], point_at(camera, -30.0, 5.0),
                             point_at(camera, 1e6, 1e6), point_at(camera, 5.0, 5.0)]], dtype=F64, requires_grad=True)
    hidden = camera.soft_image(ignored, visible=torch.tensor([[True, True, True, True, False]]))
    torch.testing.assert_close(hidden, torch.full_like(hidden, single[0, 0, 0].item()))
    (grad,) = torch.autograd.grad(hidden.sum(), ignored)
    assert torch.equal(grad, torch.zeros_like(grad))


def test_soft_image_float32_matches_float64() -> None:
    """The float32 soft image is float32 and agrees with float64 to single precision."""
    camera = front_camera()
    points = random_points(1, 20, seed=4)
    image32 = camera.soft_image(points.float())
    assert image32.dtype == torch.float32
    torch.testing.assert_close(image32.double(), camera.soft_image(points), rtol=1e-4, atol=1e-5)


# ---------------------------------------------------------------------- object mask


def test_object_mask_box_silhouette() -> None:
    """A box in front covers the centre pixels but not the corners; a box behind the camera covers nothing."""
    camera = front_camera()
    lower = torch.tensor([[-0.2, -0.2, -0.2]], dtype=F64)
    upper = torch.tensor([[0.2, 0.2, 0.2]], dtype=F64)
    mask = camera.object_mask(lower, upper)
    assert mask.shape == (1, H, W) and mask[0, H // 2, W // 2] and not mask[0, 0, 0]
    # Half-width 0.2 m at the nearest face (depth 1.8): fx * 0.2 / 1.8 px either side of cx.
    half_px = camera.fx * 0.2 / 1.8
    row = mask[0, H // 2]
    assert int(row.sum()) == sum(abs(u - camera.cx) <= half_px for u in range(W))
    behind = camera.object_mask(lower + torch.tensor([0.0, 0.0, 3.0], dtype=F64),
                                upper + torch.tensor([0.0, 0.0, 3.0], dtype=F64))
    assert not behind.any()
    shifted = camera.object_mask(lower, upper, eye_offset=torch.tensor([[0.0, 0, 0], [5.0, 0, 0]], dtype=F64))
    assert torch.equal(shifted[0], mask[0]) and not shifted[1].any()


# ---------------------------------------------------------------------- validation


@pytest.mark.parametrize(("field", "overrides"), [
    ("width", dict(width=0)),
    ("width", dict(width=2.5)),
    ("height", dict(height=-3)),
    ("fov_deg", dict(fov_deg=0.0)),
    ("fov_deg", dict(fov_deg=180.0)),
    ("fov_deg", dict(fov_deg=math.nan)),
    ("near", dict(near=0.0)),
    ("near", dict(near=math.inf)),
    ("eye", dict(eye=(0.0, math.inf, 1.0))),
    ("eye", dict(eye=(0.0, 1.0))),
    ("target", dict(eye=(1.0, 2.0, 3.0), target=(1.0, 2.0, 3.0))),
    ("up", dict(eye=(0.0, 2.0, 0.0), target=(0.0, 0.0, 0.0))),
    ("up", dict(up=(0.0, 0.0, 0.0))),
])
def test_config_validation_names_the_field(field: str, overrides: dict) -> None:
    """Invalid CameraConfig values raise ValueError whose message names the offending field."""
    with pytest.raises(ValueError, match=rf"CameraConfig\.{field}\b"):
        CameraConfig(**overrides)


def test_camera_argument_validation() -> None:
    """Bad rotations, missing intrinsics, bad shapes and bad radii/sigmas raise ValueError naming the argument."""
    rot = look_at_rotation((0.0, 0.0, 2.0), (0.0, 0.0, 0.0))
    common = dict(fx=10.0, fy=10.0, cx=4.0, cy=3.0, translation=[0.0, 0.0, 2.0], width=8, height=6)
    with pytest.raises(ValueError, match="rotation"):
        PinholeCamera(rotation=2 * rot, **common)
    with pytest.raises(ValueError, match="missing"):
        PinholeCamera(fx=10.0)
    camera = PinholeCamera(rotation=rot, **common)
    with pytest.raises(ValueError, match="points"):
        camera.project(torch.zeros(5, 3))
    with pytest.raises(ValueError, match="visible"):
        camera.label_image(torch.zeros(1, 5, 3), visible=torch.ones(5, dtype=torch.bool))
    with pytest.raises(ValueError, match="sigma_px"):
        camera.soft_image(torch.zeros(1, 5, 3), sigma_px=0.0)
    with pytest.raises(ValueError, match="radius_px"):
        camera.label_image(torch.zeros(1, 5, 3), radius_px=-1.0)
    with pytest.raises(ValueError, match="eye_offset"):
        camera.project(torch.zeros(2, 5, 3), eye_offset=torch.zeros(3, 3))


def test_image_shift_to_world_moves_the_projection_by_the_shift() -> None:
    """A small world move from image_shift_to_world shifts the projection by that many pixels and keeps the depth."""
    camera = PinholeCamera(CameraConfig())
    points = torch.tensor([[[0.05, 0.3, 0.1], [-0.1, 0.2, -0.2]]], dtype=torch.float64)
    uv, depth = camera.project(points)
    shift = torch.tensor([[[0.3, -0.2], [-0.1, 0.4]]], dtype=torch.float64)
    moved_uv, moved_depth = camera.project(points + camera.image_shift_to_world(shift, depth))
    assert torch.allclose(moved_uv - uv, shift, atol=1e-3)
    assert torch.allclose(moved_depth, depth, atol=1e-12)
