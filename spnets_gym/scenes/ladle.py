"""The ladle scene (paper appendix D, Fig. 2): a scripted ladle scoops liquid from a tank and pours it back.

See :class:`LadleScene` for the full description.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Mapping

import numpy as np
import torch
from torch import Tensor

from spnets_gym import geometry
from spnets_gym.camera import CameraConfig
from spnets_gym.physics.pbf import FluidConfig, SPNetConfig
from spnets_gym.physics.sdf import SDF, BoxSDF, CulledSDF, RevolvedSDF, UnionSDF
from spnets_gym.physics.transforms import axis_angle_to_quaternion, world_to_local
from spnets_gym.scenes.base import Scene, SceneConfig, SceneObject, SceneState, WorldBounds
from spnets_gym.scenes.parts import lattice_count, liquid_lattice

__all__ = ["LadleConfig", "LadleScene", "ladle_sdf", "DEFAULT_SCRIPT"]

#: Default ladle script: keyframes ``(step, x [m], bottom_y [m], tilt [deg])``. ``x`` and ``bottom_y`` place
#: the lowest point of the upright bowl (the ladle frame's origin); the tilt turns the ladle about the
#: world z axis through the bowl's centre (positive: the opening turns towards −x, the handle swings up).
DEFAULT_SCRIPT: tuple[tuple[float, float, float, float], ...] = (
    (0.0, -0.05, 0.14, 0.0),     # start above the liquid (the liquid settles)
    (40.0, -0.05, 0.14, 0.0),
    (140.0, -0.05, 0.013, 0.0),  # descend: the rim goes ~1 cm under the surface
    (240.0, 0.0, 0.013, 0.0),    # sweep along +x, submerged
    (340.0, 0.0, 0.14, 0.0),     # lift, liquid in the bowl, 3 cm clear of the tank rim
    (380.0, 0.0, 0.14, 0.0),     # hold (drips fall back)
    (460.0, -0.02, 0.14, 115.0),  # tilt: pour back into the tank
    (540.0, -0.02, 0.14, 115.0),  # hold while it empties
    (620.0, -0.05, 0.14, 0.0),   # return upright to the start
)


def _default_physics() -> SPNetConfig:
    # collision_substeps: a falling particle is capped at max_speed = 1.5 m/s = 2.5 cm per step, so one of 6
    # sub-steps moves it 4.2 mm < half the thinnest wall (1 cm); the ladle's bowl moves < 3 mm per step.
    # viscosity_limit = 1: the paper's λ_v = 30–90 give blend factors α ≈ 0.3–1 in the bulk, which the
    # default cap of 0.5 would clamp (λ_v then has no effect there and cannot be identified).
    return SPNetConfig(timestep=1.0 / 60.0, iterations=3, viscosity_limit=1.0, max_speed=1.5,
                       collision_substeps=6)


def _default_bounds() -> WorldBounds:
    # The ground is not modelled: liquid that leaves the tank falls away and is lost 5 cm below its floor.
    return WorldBounds(lower=(-0.5, -0.05, -0.5), upper=(0.5, 0.6, 0.5))


def _default_camera() -> CameraConfig:
    # The paper's identification camera: horizontal, from the side (+z), at the ladle's working height.
    return CameraConfig(width=160, height=120, fov_deg=40.0, eye=(0.0, 0.14, 0.75), target=(0.0, 0.14, 0.0))


@dataclass(frozen=True)
class LadleConfig(SceneConfig):
    """Settings of the ladle scene (SI units; angles in degrees).

    Attributes:
        tank_inner_size: ``(sx, sy, sz)`` [m] cavity of the open tank (width x, depth y, length z).
        tank_wall: [m] wall and floor thickness of the tank.
        fill_depth: [m] initial liquid depth above the tank floor.
        fill_length: [m] how far along x, from the tank's −x wall, the initial liquid reaches (``None``: the
            whole floor). Shorter, it is a column that collapses across the tank: a dam break.
        bowl_radius: [m] inner radius of the ladle's hemispherical bowl.
        ladle_wall: [m] bowl shell thickness.
        handle_radius: [m] half the side of the handle's square section (also half the collar height).
        handle_length: [m] length of the handle's axis.
        handle_angle_deg: [deg] tilt of the handle above the horizontal.
        script: ladle keyframes ``(step, x [m], bottom_y [m], tilt [deg])``, steps strictly increasing from
            0; poses are cosine-eased between keyframes and held after the last.
    """

    episode_steps: int = 620
    physics: SPNetConfig = field(default_factory=_default_physics)
    fluid: FluidConfig = field(default_factory=FluidConfig)
    camera: CameraConfig = field(default_factory=_default_camera)
    bounds: WorldBounds | None = field(default_factory=_default_bounds)
    jitter: float = 0.01
    tank_inner_size: tuple[float, float, float] = (0.20, 0.10, 0.12)
    tank_wall: float = 0.01
    fill_depth: float = 0.08
    fill_length: float | None = None
    bowl_radius: float = 0.03
    ladle_wall: float = 0.01
    handle_radius: float = 0.005
    handle_length: float = 0.25
    handle_angle_deg: float = 75.0
    script: tuple[tuple[float, float, float, float], ...] = DEFAULT_SCRIPT

    def __post_init__(self) -> None:
        super().__post_init__()
        object.__setattr__(self, "tank_inner_size", tuple(float(v) for v in self.tank_inner_size))
        if len(self.tank_inner_size) != 3 or not all(math.isfinite(v) and v > 0 for v in self.tank_inner_size):
            raise ValueError(f"tank_inner_size must be three finite numbers > 0, got {self.tank_inner_size}")
        for name in ("tank_wall", "fill_depth", "bowl_radius", "ladle_wall", "handle_radius", "handle_length"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {value}")
        if self.fill_length is not None and not (math.isfinite(self.fill_length)
                                                 and 0 < self.fill_length <= self.tank_inner_size[0]):
            raise ValueError(f"fill_length must be None or in (0, tank_inner_size[0] = {self.tank_inner_size[0]}], "
                             f"got {self.fill_length}")
        if self.fill_depth > self.tank_inner_size[1]:
            raise ValueError(f"fill_depth ({self.fill_depth}) must not exceed the tank depth "
                             f"tank_inner_size[1] ({self.tank_inner_size[1]})")
        if not self.ladle_wall < self.bowl_radius:
            raise ValueError(f"ladle_wall ({self.ladle_wall}) must be smaller than bowl_radius ({self.bowl_radius})")
        if not self.handle_radius < (self.bowl_radius + self.ladle_wall) / 2:
            raise ValueError("handle_radius must be smaller than (bowl_radius + ladle_wall) / 2")
        if not 0.0 <= self.handle_angle_deg < 80.0:
            raise ValueError(f"handle_angle_deg must lie in [0, 80), got {self.handle_angle_deg}")
        script = tuple(tuple(float(v) for v in key) for key in self.script)
        object.__setattr__(self, "script", script)
        if len(script) < 1 or any(len(key) != 4 for key in script):
            raise ValueError("script must be a non-empty list of (step, x, bottom_y, tilt_deg) keyframes")
        if not all(math.isfinite(v) for key in script for v in key):
            raise ValueError("script keyframes must be finite numbers")
        steps = [key[0] for key in script]
        if steps[0] != 0.0 or any(b <= a for a, b in zip(steps, steps[1:])):
            raise ValueError(f"script steps must start at 0 and increase strictly, got {steps}")


# ------------------------------------------------------------------------------------------ geometry helpers
def ladle_sdf(*, bowl_radius: float, wall: float, handle_radius: float, handle_length: float,
              handle_angle: float, cull_distance: float = 0.05) -> UnionSDF:
    """Physics SDF of the ladle in its frame: the revolved bowl plus two boxes for the handle.

    The handle's root is a horizontal box from inside the collar to the end of the mesh's bend, the rest a
    box tilted ``handle_angle`` [rad] about z along the mesh handle's straight part (the 2 cm bend itself is
    approximated by the overlap of the two boxes). The bowl is a :class:`CulledSDF`: exact within
    ``cull_distance`` [m] of its bounding sphere (pass more than the kernel radius plus the collision
    margin), a lower bound beyond.
    """
    outer = bowl_radius + wall
    axis_y = outer + handle_radius  # the handle's axis leaves the collar at this height
    face_x = outer * math.cos(math.asin(handle_radius / outer))
    bend = 2.0 * handle_radius
    bend_end = np.array([face_x + bend * math.sin(handle_angle), axis_y + bend * (1.0 - math.cos(handle_angle))])
    straight = max(handle_length - bend * handle_angle, 2.0 * handle_radius)
    direction = np.array([math.cos(handle_angle), math.sin(handle_angle)])
    root_start = face_x - 0.5 * wall
    root_end = bend_end[0] + handle_radius * math.sin(handle_angle)
    root = BoxSDF((0.5 * (root_end - root_start), handle_radius, handle_radius))
    tilted = BoxSDF((0.5 * straight, handle_radius, handle_radius))
    tilted_centre = bend_end + 0.5 * straight * direction
    half = 0.5 * handle_angle
    rim = outer + 2.0 * handle_radius
    bowl_centre = (0.0, 0.5 * rim, 0.0)
    bowl_bound = math.hypot(outer, 0.5 * rim)  # the bowl lies inside this sphere about bowl_centre
    bowl = CulledSDF(RevolvedSDF(geometry.ladle_profile(bowl_radius=bowl_radius, wall=wall, handle_radius=handle_radius)),
                     bowl_centre, bowl_bound, cull_distance)
    parts: list[SDF] = [bowl, root, tilted]
    translations = [(0.0, 0.0, 0.0), (0.5 * (root_start + root_end), axis_y, 0.0),
                    (float(tilted_centre[0]), float(tilted_centre[1]), 0.0)]
    rotations = [(1.0, 0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), (math.cos(half), 0.0, 0.0, math.sin(half))]
    return UnionSDF(parts, translations=translations, rotations=rotations)


def _ease(u: float) -> float:
    """Cosine easing of ``u ∈ [0, 1]``: zero slope at both ends (smooth starts and stops)."""
    return 0.5 - 0.5 * math.cos(math.pi * min(max(u, 0.0), 1.0))


# ------------------------------------------------------------------------------------------------ the scene
class LadleScene(Scene):
    """Ladle (paper appendix D, Fig. 2): liquid rests in a tank; a scripted ladle scoops some and pours it back.

    The scene exists to identify the fluid parameters — cohesion λ_c and viscosity λ_v
    (``scene.spnet.params.cohesion`` / ``.viscosity``) — from observed sequences: the identification losses
    (an L1 loss between predicted and observed particle positions and velocities, or the projection loss
    between :meth:`soft_observe` images of predicted and observed states) are written by the trainer on
    top of the scene; :meth:`loss` is only a simple differentiable scalar of the state.

    Geometry (metres, y up; the ground is not modelled: the tank is closed below and liquid that leaves it
    falls away, counted as spilled, until the world bounds stop it):

    * tank (object 0, static at the origin): :func:`geometry.open_box` mesh, physics
      :func:`geometry.open_box_sdf` (an exact :class:`BoxShellSDF` with 1 cm walls, open at the top); cavity 0.20 × 0.10 × 0.12 m
      (x, y, z), inner floor at y = 0.01, rim at y = 0.11.
    * ladle (object 1, scripted): :func:`geometry.ladle` mesh (bowl inner radius 3 cm, 1 cm wall, rim
      5 cm above the bowl's bottom, 1 cm square handle of 25 cm at 75°); physics :func:`ladle_sdf`: a
      :class:`RevolvedSDF` of the bowl's cross-section (exact; negative in the material, positive in the
      cavity), wrapped in a :class:`CulledSDF` (evaluated only near the bowl), and two :class:`BoxSDF`
      handle pieces, in a :class:`UnionSDF`. Bowl cavity ≈ 85 cm³ below the rim.

    Liquid: a lattice 20 × 8 × 12 at 1 cm spacing filling the tank 8 cm deep — **1,920 particles of 1 g**
    (1.92 kg), jittered by ±1 % of the spacing; it settles to ≈ 7 cm (3 solver iterations compress it).

    Physics: pressure, cohesion (λ_c = 0.1) and viscosity (λ_v = 60; ``viscosity_limit = 1`` so that the
    paper's λ_v = 30–90 stay identifiable), SDF collisions with boundary density; surface tension off
    (λ_s = 0, not computed). ``max_speed = 1.5 m/s`` and ``collision_substeps = 6``: a sub-step moves a
    particle ≤ 4.2 mm and the ladle's wall < 1 mm, below half the thinnest wall (1 cm).

    Script (``episode_steps = 620`` steps of 1/60 s, keyframes in :data:`DEFAULT_SCRIPT`, cosine-eased; the
    ladle never touches the tank): hold above the liquid (0–40), descend until the rim is ~1 cm under the
    surface (40–140), sweep 5 cm along +x (140–240), lift 3 cm clear of the tank rim (240–340), hold
    (340–380), tilt 115° about z to pour back into the tank (380–460), hold (460–540), return upright to
    the start (540–620).

    Controls: none (``control_names = ()``; controls have shape ``(B, 0)``).

    Variation: none. ``variation`` must be ``None`` or ``{}``; any key raises ``ValueError``. Batch elements
    differ only in the initial jitter drawn from ``generator``.

    World bounds: ``|x|, |z| ≤ 0.5 m``, ``−0.05 ≤ y ≤ 0.6 m``; liquid that falls out of the tank is lost
    5 cm below its floor (it stops being simulated and counts as spilled).

    Loss: ``L = mean_i (y_i − y_floor)²`` [m²] per batch element, the mean squared height of the particles
    above the tank's inner floor (differentiable w.r.t. the state and the fluid parameters).

    Metrics (grams = particles × 1 g): ``grams_in_ladle`` (inside the bowl's cavity, in the ladle's frame:
    the hemisphere and collar up to one spacing above the rim), ``grams_in_tank`` (inside the tank below its
    rim, walls included, and not in the ladle), ``grams_spilled`` (everywhere else — including liquid that
    clings to the outside of the lifted ladle above the tank).

    Termination: at the end of the script (``step >= episode_steps``).

    Camera: the identification camera of the paper — horizontal, from the side (eye (0, 0.14, 0.75) m,
    looking along −z), 160 × 120 px, 40° vertical field of view.
    """

    name = "ladle"
    config_class = LadleConfig
    control_names: tuple[str, ...] = ()
    control_limits: tuple[float, ...] = ()
    config: LadleConfig

    # ---------------------------------------------------------------- geometry
    @property
    def floor_y(self) -> float:
        """Height [m] of the tank's inner floor."""
        return self.config.tank_wall

    @property
    def _bowl_centre(self) -> float:
        """Height [m] of the bowl's centre (the equator) above the ladle origin."""
        return self.config.bowl_radius + self.config.ladle_wall

    @property
    def _smoothing_radius(self) -> float:
        return 2.0 * self.config.particle_spacing

    @property
    def _rim(self) -> float:
        return self._bowl_centre + 2.0 * self.config.handle_radius

    def build_objects(self) -> list[SceneObject]:
        cfg = self.config
        tank = SceneObject("tank", geometry.open_box_sdf(inner_size=cfg.tank_inner_size, wall=cfg.tank_wall),
                           geometry.open_box(inner_size=cfg.tank_inner_size, wall=cfg.tank_wall), (150, 150, 160))
        angle = math.radians(cfg.handle_angle_deg)
        ladle = SceneObject(
            "ladle",
            ladle_sdf(bowl_radius=cfg.bowl_radius, wall=cfg.ladle_wall, handle_radius=cfg.handle_radius,
                      handle_length=cfg.handle_length, handle_angle=angle,
                      cull_distance=2.0 * self._smoothing_radius + cfg.physics.collision_margin),
            geometry.ladle(bowl_radius=cfg.bowl_radius, wall=cfg.ladle_wall, handle_length=cfg.handle_length,
                           handle_radius=cfg.handle_radius, handle_angle=angle),
            (200, 120, 60))
        return [tank, ladle]

    # ---------------------------------------------------------------- script
    def ladle_keyframe(self, time: float) -> tuple[float, float, float]:
        """Scripted ``(x [m], bottom_y [m], tilt [rad])`` of the ladle at ``time`` [s] (cosine-eased keyframes)."""
        script = self.config.script
        step = time / self.timestep
        if step >= script[-1][0]:
            _, x, y, tilt = script[-1]
            return x, y, math.radians(tilt)
        for (s0, *a), (s1, *b) in zip(script, script[1:]):
            if step < s1:
                w = _ease((step - s0) / (s1 - s0))
                x, y, tilt = (p + w * (q - p) for p, q in zip(a, b))
                return x, y, math.radians(tilt)
        raise AssertionError("unreachable")  # pragma: no cover

    def object_poses(self, controlled: Tensor, time: float | Tensor,
                     variation: Mapping[str, Tensor] | None = None) -> tuple[Tensor, Tensor]:
        """Tank at the origin; ladle from the script, tilted about z through its bowl's centre.

        ``time`` [s] is a float or a ``(B,)`` tensor (one keyframe lookup per element: B is small).
        """
        batch = controlled.shape[0]
        if isinstance(time, Tensor):
            keys = torch.tensor([self.ladle_keyframe(t) for t in time.expand(batch).tolist()], dtype=torch.float64)
        else:
            keys = torch.tensor([self.ladle_keyframe(time)], dtype=torch.float64).expand(batch, 3)
        x, bottom, tilt = keys.unbind(-1)
        c = self._bowl_centre
        zeros = torch.zeros_like(x)
        # Pivot P = (x, bottom + c, 0) stays fixed under the tilt: t = P − R(tilt)·(0, c, 0).
        ladle_t = torch.stack([x + c * torch.sin(tilt), bottom + c - c * torch.cos(tilt), zeros], dim=-1)
        translation = torch.stack([torch.zeros_like(ladle_t), ladle_t], dim=1)
        axis_angle = torch.stack([torch.zeros_like(ladle_t), torch.stack([zeros, zeros, tilt], dim=-1)], dim=1)
        rotation = axis_angle_to_quaternion(axis_angle)
        return (translation.to(dtype=self.dtype, device=self.device),
                rotation.to(dtype=self.dtype, device=self.device))

    # ---------------------------------------------------------------- state
    def liquid_points(self) -> Tensor:
        """The tank filled ``fill_depth`` deep (over ``fill_length`` from the −x wall), ``(N, 3)`` float64 [m]: a
        lattice centred in that box (centres half a spacing or more inside its faces), clipped half a spacing
        outside the ladle at t = 0."""
        cfg = self.config
        sx, _, sz = cfg.tank_inner_size
        spacing = cfg.particle_spacing
        length = sx if cfg.fill_length is None else cfg.fill_length
        lower = (-sx / 2, self.floor_y, -sz / 2)
        upper = (-sx / 2 + length, self.floor_y + cfg.fill_depth, sz / 2)
        counts = [lattice_count(hi - lo, spacing) for lo, hi in zip(lower, upper)]
        starts = [0.5 * (lo + hi) - 0.5 * (n - 1) * spacing for lo, hi, n in zip(lower, upper, counts)]
        controlled = torch.zeros(1, 0, dtype=torch.float64)
        translation, rotation = self.object_poses(controlled, 0.0)
        ladle_sdf_ = self.objects[1].sdf

        def outside_ladle(points: Tensor) -> Tensor:
            local = world_to_local(points[None], translation[:, 1:].double(), rotation[:, 1:].double())
            return ladle_sdf_(local[0, 0]) > 0.5 * spacing

        return liquid_lattice(starts, counts, spacing, keep=outside_ladle, min_particles=cfg.min_particles,
                              max_particles=cfg.max_particles, what="ladle: the tank's liquid")

    # ---------------------------------------------------------------- task
    def loss(self, state: SceneState, control: Tensor) -> Tensor:
        """``mean_i (y_i − y_floor)²`` [m²] per batch element (see the class docs)."""
        height = state.positions[..., 1] - self.floor_y
        return (height * height).mean(dim=-1)

    def in_ladle(self, state: SceneState) -> Tensor:
        """``(B, N)`` bool: the particle is inside the ladle's bowl cavity (up to one spacing above the rim)."""
        cfg = self.config
        local = world_to_local(state.positions, state.translation[:, 1:], state.rotation[:, 1:])[:, 0]
        c = self._bowl_centre
        # The squared radius: a norm of the strided (x, z) view takes PyTorch's slow reduction (~10× this).
        radial_squared = local[..., 0] * local[..., 0] + local[..., 2] * local[..., 2]
        y = local[..., 1]
        in_hemisphere = ((local - local.new_tensor([0.0, c, 0.0])).norm(dim=-1) < cfg.bowl_radius) & (y < c)
        in_collar = (radial_squared < cfg.bowl_radius**2) & (y >= c) & (y < self._rim + cfg.particle_spacing)
        return in_hemisphere | in_collar

    def in_tank(self, state: SceneState) -> Tensor:
        """``(B, N)`` bool: the particle is inside the tank below its rim (its cavity, walls included so that a
        particle the solver leaves a fraction of a millimetre inside a wall still counts as held)."""
        cfg = self.config
        sx, sy, sz = cfg.tank_inner_size
        w = cfg.tank_wall
        p = state.positions
        return ((p[..., 0].abs() < sx / 2 + w) & (p[..., 2].abs() < sz / 2 + w)
                & (p[..., 1] > 0.0) & (p[..., 1] < self.floor_y + sy))

    def metrics(self, state: SceneState) -> dict[str, Tensor]:
        """Grams in the ladle's bowl, in the tank (not in the ladle) and elsewhere (spilled)."""
        with torch.no_grad():
            grams = self.particle_mass * 1000.0
            ladle = self.in_ladle(state)
            tank = self.in_tank(state) & ~ladle
            spilled = ~(ladle | tank)
            as_grams = lambda mask: mask.to(self.dtype).sum(dim=-1) * grams  # noqa: E731
            return {"grams_in_ladle": as_grams(ladle), "grams_in_tank": as_grams(tank),
                    "grams_spilled": as_grams(spilled), "fraction_lost": self.fraction_lost(state)}

    def terminated(self, state: SceneState) -> Tensor:
        """True once the script has run out (``step >= episode_steps``)."""
        return state.steps().to(self.device) >= self.config.episode_steps
