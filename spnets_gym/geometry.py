"""Procedural, watertight container meshes for the SPNets scenes (cup, bowl, plate, tank, ladle).

Conventions (shared by every function here):

* Metres; **y is up**; each mesh lives in its own object frame whose origin is the centre
  of the object's outer bottom (its lowest point on the vertical axis), so the object
  stands on the plane ``y = 0``. Round objects are symmetric about the y axis.
* Every mesh is a closed 2-manifold with real wall thickness: ``is_watertight`` and
  ``is_volume`` are True, faces are wound so normals point out of the material (positive
  volume) and no face is degenerate. That makes the inside/outside test, and hence
  :meth:`spnets_gym.physics.sdf.GridSDF.from_mesh`, well defined: its SDF is negative in
  the wall material and positive in the cavity (where the liquid goes) and outside.
* No boolean engine is needed: round objects are lofted through rings of a closed 2-D wall
  cross-section (a solid of revolution), the tank through rectangles, and the ladle's
  handle is a square tube swept out of one face of its bowl and stitched into the bowl
  surface in place of that face.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import trimesh

from spnets_gym.physics.sdf import BoxShellSDF

__all__ = ["cup", "bottle", "bowl", "plate", "open_box", "ladle", "cup_profile", "bottle_profile", "bowl_profile",
           "plate_profile", "ladle_profile", "open_box_sdf"]

#: Fewest sections around the axis a solid of revolution may have.
_MIN_SEGMENTS = 8
#: Default upward tilt of the ladle handle above the horizontal [rad].
_DEFAULT_HANDLE_ANGLE = math.radians(45.0)
#: Smallest cosine of the ladle handle's final tilt (the handle must keep leaving the bowl).
_MIN_HANDLE_COS = 0.1
#: Angle [rad] of one piece of the polygonal bend of the ladle handle.
_HANDLE_BEND_STEP = math.radians(15.0)


# ---------------------------------------------------------------------------------------
# Argument checks
# ---------------------------------------------------------------------------------------


def _positive(name: str, value: float) -> float:
    """``value`` as a float, or ValueError naming ``name`` unless it is finite and > 0."""
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}") from None
    if not (math.isfinite(number) and number > 0.0):
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    return number


def _non_negative(name: str, value: float) -> float:
    """``value`` as a float, or ValueError naming ``name`` unless it is finite and >= 0."""
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a finite number >= 0, got {value!r}") from None
    if not (math.isfinite(number) and number >= 0.0):
        raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
    return number


def _segment_count(value: int, name: str = "segments") -> int:
    """``value`` as an int, or ValueError unless it is an integer >= ``_MIN_SEGMENTS``."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < _MIN_SEGMENTS:
        raise ValueError(f"{name} must be an integer >= {_MIN_SEGMENTS}, got {value!r}")
    return int(value)


def _less_than(name: str, value: float, bound_name: str, bound: float) -> None:
    """ValueError naming ``name`` unless ``value < bound``."""
    if not value < bound:
        raise ValueError(f"{name} ({value}) must be smaller than {bound_name} ({bound})")


# ---------------------------------------------------------------------------------------
# Mesh construction
# ---------------------------------------------------------------------------------------


def _loft(loops: Sequence[np.ndarray], start_apex: np.ndarray, end_apex: np.ndarray
          ) -> tuple[np.ndarray, np.ndarray]:
    """Closed surface through a sequence of equally sized 3-D loops, capped by two apices.

    Consecutive loops are joined by quads (two triangles each); the first loop is fanned
    to ``start_apex`` and the last to ``end_apex``. Each loop must turn from +x towards +z
    (clockwise seen from above, i.e. about -y), and the sequence must run counterclockwise
    through the ``(r, y)`` wall cross-section (start at the outer bottom, go up the outside, down the
    inside) for the normals to point out of the material.

    Vertex layout: loop ``k`` point ``j`` is vertex ``k * m + j``; then the two apices.

    Args:
        loops: ``K`` arrays ``(m, 3)`` [m].
        start_apex: ``(3,)`` [m] point closing the first loop.
        end_apex: ``(3,)`` [m] point closing the last loop.

    Returns:
        ``(vertices (K*m + 2, 3), faces (F, 3))``.
    """
    rings = np.stack([np.asarray(loop, dtype=np.float64) for loop in loops])
    n_loops, m = rings.shape[:2]
    vertices = np.concatenate([rings.reshape(-1, 3), np.asarray([start_apex, end_apex], dtype=np.float64)])
    start, end = n_loops * m, n_loops * m + 1
    j = np.arange(m)
    j_next = (j + 1) % m
    faces = [np.column_stack([np.full(m, start), j, j_next])]
    for k in range(n_loops - 1):
        a, b = k * m + j, (k + 1) * m + j  # (k, j) and (k + 1, j)
        a_next, b_next = k * m + j_next, (k + 1) * m + j_next
        faces.append(np.column_stack([a, b, b_next]))
        faces.append(np.column_stack([a, b_next, a_next]))
    last = (n_loops - 1) * m
    faces.append(np.column_stack([last + j, np.full(m, end), last + j_next]))
    return vertices, np.concatenate(faces).astype(np.int64)


def _revolve(profile: Sequence[tuple[float, float]], angles: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray]:
    """Solid of revolution of a wall cross-section about the y axis.

    ``profile`` is an open polyline in the ``(r, y)`` half-plane that starts and ends on the
    axis (``r = 0``), every other point off it, traversing the closed cross-section
    counterclockwise (interior on the left). Ring ``k - 1`` of the loft is profile point
    ``k`` swept through ``angles``; the two axis points are the apices.

    Args:
        profile: ``(n, 2)`` [m] ``(radius, height)`` points, ``n >= 3``.
        angles: ``(m,)`` [rad] increasing section angles in ``[θ0, θ0 + 2π)``.

    Returns:
        ``(vertices, faces)`` as from :func:`_loft`.
    """
    points = np.asarray(profile, dtype=np.float64)
    if points[0, 0] != 0.0 or points[-1, 0] != 0.0 or not (points[1:-1, 0] > 0.0).all():
        raise AssertionError("profile must start and end on the axis and stay off it in between")
    cos, sin = np.cos(angles), np.sin(angles)
    loops = [np.column_stack([r * cos, np.full_like(cos, y), r * sin]) for r, y in points[1:-1]]
    return _loft(loops, np.array([0.0, points[0, 1], 0.0]), np.array([0.0, points[-1, 1], 0.0]))


def _uniform_angles(segments: int) -> np.ndarray:
    return np.linspace(0.0, 2.0 * math.pi, segments, endpoint=False)


def _arc_steps(angle: float, segments: int) -> int:
    """Pieces for an arc of ``angle`` [rad], about as fine as ``segments`` around a circle."""
    return max(2, math.ceil(angle / (2.0 * math.pi / segments) - 1e-9))


def _mesh(vertices: np.ndarray, faces: np.ndarray) -> trimesh.Trimesh:
    # process=False keeps the constructed vertex/face lists exactly (they have no duplicates).
    return trimesh.Trimesh(vertices=vertices, faces=faces, process=False)


# ---------------------------------------------------------------------------------------
# Public shapes
# ---------------------------------------------------------------------------------------


def cup(*, inner_radius: float = 0.04, height: float = 0.1, wall: float = 0.008,
        bottom: float = 0.008, foot_chamfer: float = 0.0, segments: int = 48) -> trimesh.Trimesh:
    """Open-top cylindrical cup with a flat floor (a solid of revolution).

    Object frame: origin at the centre of the outer bottom, y up (the cup's axis), the cup
    standing on ``y = 0``. The material is the annulus ``inner_radius <= r <= inner_radius
    + wall`` for ``0 <= y <= height`` plus the floor ``r <= inner_radius``, ``0 <= y <=
    bottom``. **Cavity**: ``r < inner_radius``, ``bottom < y < height``, open at the top;
    e.g. ``(0, (bottom + height) / 2, 0)`` is inside it. Circles are regular
    ``segments``-gons with their vertices on the circle (first vertex on +x).

    Args:
        inner_radius: [m] radius of the cavity, > ``wall``.
        height: [m] total outer height (floor included), > ``bottom``.
        wall: [m] side-wall thickness, > 0.
        bottom: [m] floor thickness, > 0.
        foot_chamfer: [m] 45° chamfer of the outer foot (0 = a square foot), below ``min(wall, bottom)``.
        segments: sections around the axis, an integer >= 8.

    Returns:
        Watertight ``trimesh.Trimesh``.

    Raises:
        ValueError: a size is not finite and > 0, ``wall >= inner_radius``,
            ``bottom >= height`` or ``segments`` is too small.
    """
    segments = _segment_count(segments)
    profile = cup_profile(inner_radius=inner_radius, height=height, wall=wall, bottom=bottom, foot_chamfer=foot_chamfer)
    return _mesh(*_revolve(profile, _uniform_angles(segments)))


def cup_profile(*, inner_radius: float = 0.04, height: float = 0.1, wall: float = 0.008,
                bottom: float = 0.008, foot_chamfer: float = 0.0) -> np.ndarray:
    """The cup's wall cross-section ``(K, 2)`` in ``(r, y)`` [m]: revolve it for :func:`cup`'s solid.

    Feed it to :class:`spnets_gym.physics.sdf.RevolvedSDF` for the exact signed distance. A
    ``foot_chamfer`` > 0 cuts the outer foot at 45°: a square foot standing on the ground makes a 90°
    concave corner where the min-SDF collision normal is ill-defined (sliding liquid gets wedged into
    it); the chamfer's 135° corners are not.
    """
    inner_radius = _positive("inner_radius", inner_radius)
    height = _positive("height", height)
    wall = _positive("wall", wall)
    bottom = _positive("bottom", bottom)
    _less_than("wall", wall, "inner_radius", inner_radius)
    _less_than("bottom", bottom, "height", height)
    chamfer = _non_negative("foot_chamfer", foot_chamfer)
    if chamfer > 0:
        _less_than("foot_chamfer", chamfer, "min(wall, bottom) + 1e-12", min(wall, bottom) + 1e-12)
    outer = inner_radius + wall
    foot = [(outer, 0.0)] if chamfer == 0 else [(outer - chamfer, 0.0), (outer, chamfer)]
    return np.array([(0.0, 0.0), *foot, (outer, height), (inner_radius, height), (inner_radius, bottom),
                     (0.0, bottom)])


def bottle(*, inner_radius: float = 0.035, height: float = 0.15, wall: float = 0.008, bottom: float = 0.008,
           neck_radius: float = 0.015, neck_length: float = 0.03, shoulder: float = 0.03,
           segments: int = 48) -> trimesh.Trimesh:
    """A bottle: a cylindrical body, a conical shoulder and a narrow cylindrical neck, open at the top (revolved).

    Object frame: origin at the centre of the outer bottom, y up (the axis), standing on ``y = 0``;
    the mouth (the neck's top) is at ``y = height``. Profile and arguments: :func:`bottle_profile`.
    **Cavity**: inside the inner surface (the body ``r < inner_radius`` above ``bottom``, narrowing
    through the shoulder to the neck ``r < neck_radius``), e.g. ``(0, height / 3, 0)``.

    Returns:
        Watertight ``trimesh.Trimesh``.
    """
    segments = _segment_count(segments)
    profile = bottle_profile(inner_radius=inner_radius, height=height, wall=wall, bottom=bottom,
                             neck_radius=neck_radius, neck_length=neck_length, shoulder=shoulder)
    return _mesh(*_revolve(profile, _uniform_angles(segments)))


def bottle_profile(*, inner_radius: float = 0.035, height: float = 0.15, wall: float = 0.008, bottom: float = 0.008,
                   neck_radius: float = 0.015, neck_length: float = 0.03, shoulder: float = 0.03) -> np.ndarray:
    """The bottle's wall cross-section ``(K, 2)`` in ``(r, y)`` [m] (revolve it; :class:`RevolvedSDF` for the SDF).

    The outer surface: the body ``r = inner_radius + wall`` up to ``height − neck_length − shoulder``, a
    straight shoulder to the neck ``r = neck_radius + wall`` at ``height − neck_length``, the neck up to
    ``height``. The inner surface is the outer one moved in by ``wall`` (the shoulder along its normal),
    with a floor ``bottom`` thick.

    Args:
        inner_radius: [m] inner radius of the body, > ``neck_radius``.
        height: [m] total outer height, mouth included.
        wall: [m] wall thickness (body, shoulder, neck), > 0.
        bottom: [m] floor thickness, > 0.
        neck_radius: [m] inner radius of the neck (the mouth), > 0.
        neck_length: [m] length of the straight neck, > 0.
        shoulder: [m] height of the conical shoulder, > 0.

    Raises:
        ValueError: a size is not finite and > 0, or the parts do not fit (the message names them).
    """
    inner_radius = _positive("inner_radius", inner_radius)
    height = _positive("height", height)
    wall = _positive("wall", wall)
    bottom = _positive("bottom", bottom)
    neck_radius = _positive("neck_radius", neck_radius)
    neck_length = _positive("neck_length", neck_length)
    shoulder = _positive("shoulder", shoulder)
    _less_than("neck_radius", neck_radius, "inner_radius", inner_radius)
    body_top = height - neck_length - shoulder
    _less_than("bottom + wall", bottom + wall, "height - neck_length - shoulder", body_top)
    outer, neck_outer = inner_radius + wall, neck_radius + wall
    neck_base = height - neck_length
    # The inner shoulder: the outer shoulder line moved by `wall` along its inward normal, cut at both radii.
    run, rise = outer - neck_outer, shoulder
    length = math.hypot(run, rise)
    start_r, start_y = outer - wall * rise / length, body_top - wall * run / length

    def inner_height(radius: float) -> float:
        return start_y + (start_r - radius) * rise / run

    body_inner_top, neck_inner_base = inner_height(inner_radius), inner_height(neck_radius)
    if not bottom < body_inner_top < neck_inner_base < height:
        raise ValueError(f"bottle_profile: the wall ({wall} m) is too thick for the shoulder ({shoulder} m) and "
                         f"neck ({neck_length} m)")
    return np.array([(0.0, 0.0), (outer, 0.0), (outer, body_top), (neck_outer, neck_base), (neck_outer, height),
                     (neck_radius, height), (neck_radius, neck_inner_base), (inner_radius, body_inner_top),
                     (inner_radius, bottom), (0.0, bottom)])


def bowl(*, inner_radius: float = 0.07, depth: float = 0.05, wall: float = 0.008,
         segments: int = 48) -> trimesh.Trimesh:
    """Open bowl: a spherical-cap shell of uniform thickness with a flat rim.

    The inner surface is the spherical cap of opening radius ``inner_radius`` and depth
    ``depth``, on the sphere of radius ``rho = (inner_radius² + depth²) / (2 depth)``; the
    outer surface is the concentric sphere of radius ``rho + wall``; a flat annular rim at
    ``y = wall + depth`` joins them.

    Object frame: origin at the lowest point of the outer surface (the bowl touches
    ``y = 0`` there), y up (the axis). The spheres' common centre is ``(0, wall + rho, 0)``.
    **Cavity**: inside the inner sphere and below the rim plane, i.e.
    ``|p - (0, wall + rho, 0)| < rho`` and ``y < wall + depth``; e.g.
    ``(0, wall + depth / 2, 0)``. Arcs are sampled about as finely as ``segments`` per
    full turn; circles are regular ``segments``-gons.

    Args:
        inner_radius: [m] radius of the opening (inner edge of the rim), > ``wall``.
        depth: [m] inner depth, from the rim plane down to the inner bottom, > 0.
        wall: [m] shell thickness (also the floor thickness on the axis), > 0.
        segments: sections around the axis, an integer >= 8.

    Returns:
        Watertight ``trimesh.Trimesh``.

    Raises:
        ValueError: a size is not finite and > 0, ``wall >= inner_radius`` or ``segments``
            is too small.
    """
    segments = _segment_count(segments)
    profile = bowl_profile(inner_radius=inner_radius, depth=depth, wall=wall, segments=segments)
    return _mesh(*_revolve(profile, _uniform_angles(segments)))


def bowl_profile(*, inner_radius: float = 0.07, depth: float = 0.05, wall: float = 0.008,
                 segments: int = 48) -> np.ndarray:
    """The bowl's shell cross-section ``(K, 2)`` in ``(r, y)`` [m] (see :func:`bowl`); arcs as polylines."""
    inner_radius = _positive("inner_radius", inner_radius)
    depth = _positive("depth", depth)
    wall = _positive("wall", wall)
    segments = _segment_count(segments)
    _less_than("wall", wall, "inner_radius", inner_radius)
    rho = (inner_radius**2 + depth**2) / (2.0 * depth)
    centre = wall + rho
    top = wall + depth
    outer = rho + wall
    # Polar angles measured from straight down, at which each sphere meets the rim plane.
    inner_max = math.acos(max(-1.0, min(1.0, (rho - depth) / rho)))
    outer_max = math.acos(max(-1.0, min(1.0, (rho - depth) / outer)))
    outer_phi = np.linspace(0.0, outer_max, _arc_steps(outer_max, segments) + 1)[1:]
    inner_phi = np.linspace(inner_max, 0.0, _arc_steps(inner_max, segments) + 1)[:-1]
    profile = [(0.0, 0.0)]
    profile += [(outer * math.sin(p), centre - outer * math.cos(p)) for p in outer_phi[:-1]]
    profile.append((math.sqrt(outer**2 - (rho - depth) ** 2), top))  # outer rim edge, exactly on the plane
    profile.append((inner_radius, top))  # inner rim edge
    profile += [(rho * math.sin(p), centre - rho * math.cos(p)) for p in inner_phi[1:]]
    profile.append((0.0, wall))
    return np.array(profile)


def plate(*, radius: float = 0.12, thickness: float = 0.01, rim_height: float = 0.0,
          segments: int = 64) -> trimesh.Trimesh:
    """Flat circular plate (a disc), optionally with a raised rim at its edge.

    Object frame: origin at the centre of the bottom face, y up (the axis). The disc fills
    ``r <= radius``, ``0 <= y <= thickness``. With ``rim_height > 0`` a rim of width
    ``thickness`` (``radius - thickness <= r <= radius``) rises ``rim_height`` above the top
    face. **Liquid region**: on the top face, ``y > thickness`` and ``r < radius`` (``r <
    radius - thickness`` inside the rim); e.g. ``(0, thickness + 0.005, 0)``.

    Args:
        radius: [m] outer radius, > ``thickness``.
        thickness: [m] disc thickness (and rim width), > 0.
        rim_height: [m] rim height above the top face, >= 0 (0: no rim).
        segments: sections around the axis, an integer >= 8.

    Returns:
        Watertight ``trimesh.Trimesh``.

    Raises:
        ValueError: a size is not finite and > 0 (``rim_height``: >= 0),
            ``thickness >= radius`` or ``segments`` is too small.
    """
    radius = _positive("radius", radius)
    thickness = _positive("thickness", thickness)
    rim_height = _non_negative("rim_height", rim_height)
    segments = _segment_count(segments)
    return _mesh(*_revolve(plate_profile(radius=radius, thickness=thickness, rim_height=rim_height),
                           _uniform_angles(segments)))


def plate_profile(*, radius: float = 0.12, thickness: float = 0.01, rim_height: float = 0.0) -> np.ndarray:
    """The plate's cross-section ``(K, 2)`` in ``(r, y)`` [m] (see :func:`plate`)."""
    radius = _positive("radius", radius)
    thickness = _positive("thickness", thickness)
    rim_height = _non_negative("rim_height", rim_height)
    _less_than("thickness", thickness, "radius", radius)
    if rim_height > 0.0:
        top = thickness + rim_height
        return np.array([(0.0, 0.0), (radius, 0.0), (radius, top), (radius - thickness, top),
                         (radius - thickness, thickness), (0.0, thickness)])
    return np.array([(0.0, 0.0), (radius, 0.0), (radius, thickness), (0.0, thickness)])


def open_box(*, inner_size: Sequence[float] = (0.3, 0.15, 0.2), wall: float = 0.01) -> trimesh.Trimesh:
    """Rectangular open-top tank with walls and a floor of thickness ``wall``.

    Built directly from four rectangles (outer bottom, outer top, inner top, inner bottom)
    and the centres of the two bottom faces, no boolean operation involved.

    Object frame: origin at the centre of the outer bottom face, y up, sides parallel to
    the axes. With ``inner_size = (sx, sy, sz)`` the outer box is ``|x| <= sx/2 + wall``,
    ``0 <= y <= sy + wall``, ``|z| <= sz/2 + wall``. **Cavity**: ``|x| < sx/2``,
    ``wall < y < wall + sy``, ``|z| < sz/2``, open at the top; e.g.
    ``(0, wall + sy / 2, 0)``.

    Args:
        inner_size: ``(sx, sy, sz)`` [m] cavity width (x), depth (y, floor to rim) and
            length (z), each > 0.
        wall: [m] thickness of the side walls and the floor, > 0.

    Returns:
        Watertight ``trimesh.Trimesh`` (18 vertices, 32 triangles).

    Raises:
        ValueError: ``inner_size`` is not three finite numbers > 0 or ``wall`` is not
            finite and > 0.
    """
    try:
        sizes = [float(s) for s in inner_size]
    except (TypeError, ValueError):
        raise ValueError(f"inner_size must be three numbers > 0, got {inner_size!r}") from None
    if len(sizes) != 3:
        raise ValueError(f"inner_size must be three numbers > 0, got {inner_size!r}")
    sx, sy, sz = (_positive(f"inner_size[{i}]", s) for i, s in enumerate(sizes))
    wall = _positive("wall", wall)
    top = wall + sy

    def rectangle(half_x: float, half_z: float, y: float) -> np.ndarray:
        # Turning from +x towards +z, as _loft expects.
        return np.array([[half_x, y, -half_z], [half_x, y, half_z], [-half_x, y, half_z], [-half_x, y, -half_z]])

    loops = [rectangle(sx / 2 + wall, sz / 2 + wall, 0.0), rectangle(sx / 2 + wall, sz / 2 + wall, top),
             rectangle(sx / 2, sz / 2, top), rectangle(sx / 2, sz / 2, wall)]
    return _mesh(*_loft(loops, np.array([0.0, 0.0, 0.0]), np.array([0.0, wall, 0.0])))


def ladle(*, bowl_radius: float = 0.035, wall: float = 0.006, handle_length: float = 0.25,
          handle_radius: float = 0.008, handle_angle: float = _DEFAULT_HANDLE_ANGLE,
          segments: int = 48) -> trimesh.Trimesh:
    """Ladle: a hemispherical bowl with a bent square-section handle, one watertight body.

    The bowl is a hemispherical shell (inner radius ``bowl_radius``, outer ``bowl_radius +
    wall``) continued above its equator by a cylindrical collar of the same thickness and
    height ``2 * handle_radius``; a flat annular rim closes the top. The handle is a
    square tube of side ``2 * handle_radius`` swept from the collar face that looks along
    +x (exactly that square, in the plane ``x = (bowl_radius + wall) * cos(asin(
    handle_radius / (bowl_radius + wall)))``): it leaves horizontally along +x, bends up
    (bend radius ``2 * handle_radius``) to ``handle_angle`` above the horizontal and then
    runs straight. The face is replaced by the tube's sides, so bowl and handle form a
    single closed surface without a boolean operation; the bowl's outer surface is convex
    and the handle stays on the outer side of that face, so they never overlap.

    Object frame: origin at the lowest point of the bowl's outer surface (the ladle can
    rest on ``y = 0``), y up (the bowl's axis), the handle in the x-y plane pointing
    towards +x and up. With ``c = bowl_radius + wall`` (the equator height, also the
    hemisphere's centre ``(0, c, 0)``) the rim is at ``y = c + 2 * handle_radius`` and the
    handle's axis starts at ``(≈c, c + handle_radius, 0)``. **Cavity**: the hemisphere
    ``|p - (0, c, 0)| < bowl_radius``, ``y < c``, plus the cylinder ``r < bowl_radius``,
    ``c <= y < c + 2 * handle_radius``, open at the top; e.g. ``(0, wall + bowl_radius / 2,
    0)``.

    Args:
        bowl_radius: [m] inner radius of the hemispherical bowl, > ``wall``.
        wall: [m] bowl shell thickness, > 0.
        handle_length: [m] length of the handle's axis (bend included) from the collar, > 0;
            a handle shorter than the bend ends inside it, below ``handle_angle``.
        handle_radius: [m] half the side of the handle's square cross-section (also half the
            collar height), > 0 and < ``(bowl_radius + wall) / 2``.
        handle_angle: [rad] final tilt of the handle above the horizontal, >= 0 and below
            ``acos(0.1)`` (about 84°).
        segments: sections around the axis, an integer >= 8.

    Returns:
        Watertight ``trimesh.Trimesh`` (one connected body).

    Raises:
        ValueError: a size is not finite and > 0, ``wall >= bowl_radius``,
            ``handle_radius`` too large, ``handle_angle`` out of range or ``segments`` too
            small.
    """
    bowl_radius = _positive("bowl_radius", bowl_radius)
    wall = _positive("wall", wall)
    handle_length = _positive("handle_length", handle_length)
    handle_radius = _positive("handle_radius", handle_radius)
    handle_angle = _non_negative("handle_angle", handle_angle)
    segments = _segment_count(segments)
    _less_than("wall", wall, "bowl_radius", bowl_radius)
    outer = bowl_radius + wall
    _less_than("handle_radius", handle_radius, "(bowl_radius + wall) / 2", outer / 2)
    if not math.cos(handle_angle) > _MIN_HANDLE_COS:
        raise ValueError(f"handle_angle must be in [0, {math.acos(_MIN_HANDLE_COS):.4f}) rad, got {handle_angle!r}")
    equator = outer
    rim = equator + 2.0 * handle_radius

    # Profile: outer hemisphere, collar, rim, inner collar, inner hemisphere.
    outer_phi = np.linspace(0.0, math.pi / 2, _arc_steps(math.pi / 2, segments) + 1)[1:]
    inner_phi = np.linspace(math.pi / 2, 0.0, _arc_steps(math.pi / 2, segments) + 1)[1:-1]
    profile = [(0.0, 0.0)]
    profile += [(outer * math.sin(p), equator - outer * math.cos(p)) for p in outer_phi[:-1]]
    profile.append((outer, equator))
    band_loop = len(profile) - 2  # loft loop index of the collar's lower edge
    profile += [(outer, rim), (bowl_radius, rim), (bowl_radius, equator)]
    profile += [(bowl_radius * math.sin(p), equator - bowl_radius * math.cos(p)) for p in inner_phi]
    profile.append((0.0, wall))

    # Sections: one of chord 2*handle_radius centred on +x (the handle's face), the rest uniform.
    half = math.asin(handle_radius / outer)
    rest = max(3, math.ceil((2.0 * math.pi - 2.0 * half) / (2.0 * math.pi / segments) - 1e-9))
    angles = np.concatenate([[-half], np.linspace(half, 2.0 * math.pi - half, rest, endpoint=False)])
    vertices, faces = _revolve(profile, angles)

    # The collar face (band_loop .. band_loop + 1, section 0) is the square
    # x = outer*cos(half), |z| <= handle_radius, equator <= y <= rim; corners as the loft winds it:
    # (lower, -z), (upper, -z), (upper, +z), (lower, +z).
    m = len(angles)
    b0, b1 = band_loop * m, (band_loop + 1) * m
    boundary = np.array([b0, b1, b1 + 1, b0 + 1])
    keep = ~((faces == [b0, b1, b1 + 1]).all(axis=1) | (faces == [b0, b1 + 1, b0 + 1]).all(axis=1))
    if keep.sum() != len(faces) - 2:
        raise AssertionError("handle face not found in the bowl surface")

    sections = _handle_sections(vertices[boundary].mean(axis=0), handle_radius, handle_angle, handle_length)
    first_new = len(vertices)
    rings = [boundary] + [first_new + 4 * i + np.arange(4) for i in range(len(sections))]
    new_faces = []
    for ring, ring_next in zip(rings[:-1], rings[1:]):
        for i in range(4):
            a, b = ring[i], ring[(i + 1) % 4]
            a_next, b_next = ring_next[i], ring_next[(i + 1) % 4]
            new_faces += [(a, b, b_next), (a, b_next, a_next)]
    end = rings[-1]
    new_faces += [(end[0], end[1], end[2]), (end[0], end[2], end[3])]  # far end, wound like the face
    vertices = np.concatenate([vertices, np.concatenate(sections)])
    faces = np.concatenate([faces[keep], np.asarray(new_faces, dtype=np.int64)])
    return _mesh(vertices, faces)


def _handle_sections(start: np.ndarray, half_side: float, angle: float, length: float) -> list[np.ndarray]:
    """Square cross-sections ``(4, 3)`` [m] of the ladle handle after its root face.

    The axis starts at ``start`` along +x, bends up in the x-y plane on a circle of radius
    ``2 * half_side`` until it points ``angle`` above the horizontal, then runs straight; its
    total length is ``length``. Corner order matches the root face: (lower, -z), (upper, -z),
    (upper, +z), (lower, +z), "upper" along the axis's in-plane normal.
    """
    bend_radius = 2.0 * half_side
    bend = min(angle, length / bend_radius)  # a short handle ends inside the bend
    steps = math.ceil(bend / _HANDLE_BEND_STEP - 1e-9) if bend > 0 else 0
    tilts = [bend * (k + 1) / steps for k in range(steps)]
    centres = [start + bend_radius * np.array([math.sin(t), 1.0 - math.cos(t), 0.0]) for t in tilts]
    straight = length - bend_radius * bend
    if straight > 1e-12 * length:
        last = centres[-1] if centres else start
        tilts.append(bend)
        centres.append(last + straight * np.array([math.cos(bend), math.sin(bend), 0.0]))
    sections = []
    for tilt, centre in zip(tilts, centres):
        up = half_side * np.array([-math.sin(tilt), math.cos(tilt), 0.0])
        side = np.array([0.0, 0.0, half_side])
        sections.append(np.stack([centre - up - side, centre + up - side, centre + up + side, centre - up + side]))
    return sections


def ladle_profile(*, bowl_radius: float, wall: float, handle_radius: float, segments: int = 6) -> np.ndarray:
    """Closed ``(r, y)`` cross-section [m] of :func:`ladle`'s bowl (shell, collar, rim).

    Same construction as the mesh: outer hemisphere from the axis to the equator ``c = bowl_radius + wall``,
    collar up to the rim ``c + 2 handle_radius``, inner collar and inner hemisphere down to ``(0, wall)``.
    Each quarter arc is a polyline of ``segments`` chords (6: 15° chords, which sag ≤ 0.35 mm for a 4 cm
    radius; the SDF's cost grows with the number of edges).
    """
    outer = bowl_radius + wall
    equator, rim = outer, outer + 2.0 * handle_radius
    phi = np.linspace(0.0, math.pi / 2, segments + 1)
    profile = [(0.0, 0.0)]
    profile += [(outer * math.sin(p), equator - outer * math.cos(p)) for p in phi[1:]]
    profile += [(outer, rim), (bowl_radius, rim), (bowl_radius, equator)]
    profile += [(bowl_radius * math.sin(p), equator - bowl_radius * math.cos(p)) for p in phi[::-1][1:-1]]
    profile.append((0.0, wall))
    return np.array(profile)



def open_box_sdf(*, inner_size: Sequence[float] = (0.3, 0.15, 0.2), wall: float = 0.01) -> BoxShellSDF:
    """Exact SDF of :func:`open_box` (same frame: outer bottom at y = 0, centred in x and z).

    A :class:`~spnets_gym.physics.sdf.BoxShellSDF` (open at +y): exact outside, and inside the walls
    the depth to the nearest face, so particles pushed into a corner go back into the cavity (a union
    of wall slabs would push them out through the corner).
    """

    wall = _positive("wall", wall)
    if len(inner_size) != 3:
        raise ValueError(f"inner_size must have 3 entries (x, y, z), got {len(inner_size)}")
    sx, sy, sz = (_positive(f"inner_size[{i}]", v) for i, v in enumerate(inner_size))
    return BoxShellSDF((sx / 2, sy / 2, sz / 2), wall, open_top=True, center=(0.0, wall + sy / 2, 0.0))
