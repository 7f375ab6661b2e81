"""The plate scene (SPNets paper, appendix D.2): tilt a plate so that its liquid lands in a target bowl."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Literal, Mapping

import torch
from torch import Tensor

from spnets_gym import geometry
from spnets_gym.camera import CameraConfig
from spnets_gym.config import require_numbers
from spnets_gym.physics.pbf import FluidConfig, PhysicsTerms, SPNetConfig
from spnets_gym.physics.sdf import BowlRingSDF, RevolvedSDF
from spnets_gym.physics.transforms import axis_angle_to_quaternion, quaternion_to_matrix
from spnets_gym.scenes.base import Scene, SceneConfig, SceneObject, SceneState, WorldBounds, memoized_on_state
from spnets_gym.scenes.parts import GROUND_TRANSLATION, fall_time, ground_object, liquid_lattice
from spnets_gym.scenes.variation import VariationSpec

__all__ = ["PlateConfig", "PlateScene", "NUM_BOWLS"]

#: Bowls around the plate (bowl k sits at angle 2πk/8 from +x towards +z).
NUM_BOWLS = 8

def _plate_physics() -> SPNetConfig:
    # A falling particle reaches ~2.3 m/s (≈ 4 cm per step); 8 sub-steps keep each sub-step below
    # half the thinnest (1 cm) wall. Surface tension is off (its default) and not needed.
    # viscosity_limit = 0.5: the scripted controller was tuned with it (λ_v = 120 is then capped in the bulk).
    return SPNetConfig(collision_substeps=8, viscosity_limit=0.5, terms=PhysicsTerms(surface_tension=False))


def _plate_fluid() -> FluidConfig:
    # A cohesive, viscous liquid (within the paper's ranges λ_c ≤ 0.2, λ_v ≤ 120) keeps the small puddle
    # together as one blob, so it leaves the plate and lands as one (≈ 80 % vs ≈ 70 % in the target bowl).
    return FluidConfig(cohesion=0.2, viscosity=120.0)


def _plate_camera() -> CameraConfig:
    return CameraConfig(width=160, height=120, fov_deg=60.0, eye=(0.0, 0.75, 0.75), target=(0.0, 0.05, 0.0))


def _plate_bounds() -> WorldBounds:
    # The bowls reach 0.31 m from the axis; liquid beyond 0.5 m has missed them all.
    return WorldBounds(lower=(-0.5, -0.1, -0.5), upper=(0.5, 0.8, 0.5))


@dataclass(frozen=True)
class PlateConfig(SceneConfig):
    """Settings of the plate scene (SI units: metres, seconds, radians).

    Attributes:
        plate_radius: outer radius of the plate [m].
        plate_thickness: thickness of the disc, also the rim's width [m] (≥ 1 cm at the default spacing).
        plate_rim_height: height of the rim above the plate's top face [m].
        plate_height: height of the level plate's top face above the ground [m]; the plate rotates about
            the centre of the disc (its axis, half a thickness below the top face).
        bowl_ring_radius: horizontal distance of every bowl's axis from the plate's axis [m].
        bowl_inner_radius: radius of a bowl's opening [m].
        bowl_depth: inner depth of a bowl (rim plane to inner bottom) [m].
        bowl_wall: bowl shell thickness [m].
        bowl_segments: polyline resolution of the bowl profile's arcs (sections per full turn).
        block: liquid lattice ``(nx, ny, nz)`` particles (x, up, z) at the rest spacing, centred on the plate
            (times ``resolution`` per axis).
        loss_height: height [m] of the loss's target point above the target bowl's centre; ``None`` = the
            bowls' rim plane (``bowl_wall + bowl_depth``), i.e. the centre of the target bowl's opening.
        loss_reach: horizontal distance [m] of the loss's target point from the plate's centre, along the
            direction of the target bowl (the paper's "a point in the direction of the target bowl"); ``None`` =
            ``bowl_ring_radius`` (above the bowl's centre). Larger puts the point beyond the bowl.
        loss: ``"paper"`` (default): every particle's distance to the target point; ``"landing"``: liquid in
            flight is scored by where it will land (its ballistic path's horizontal distance from the target
            point when it falls to the target height), liquid already in a bowl, on the ground or lost is
            left out (see the class docs).
        settle_speed: a particle is "slow" below this speed [m/s] (termination).
        script_dip_angle: tilt [rad] of the scripted dip towards the target bowl.
        script_hold_time: time [s] the scripted controller holds the dip before returning upright.
        script_gain: proportional gain [1/s] of the scripted controller's angle tracking.
        script_rest_time: time [s] the scripted controller keeps the plate level before the next dip.
    """

    episode_steps: int = 150
    plate_radius: float = 0.12
    plate_thickness: float = 0.01
    plate_rim_height: float = 0.005
    plate_height: float = 0.25
    bowl_ring_radius: float = 0.22
    bowl_inner_radius: float = 0.07
    bowl_depth: float = 0.07
    bowl_wall: float = 0.01
    bowl_segments: int = 24
    block: tuple[int, int, int] = (5, 4, 5)
    loss_height: float | None = None
    loss_reach: float | None = None
    loss: Literal["paper", "landing"] = "paper"
    settle_speed: float = 0.05
    script_dip_angle: float = 0.6
    script_hold_time: float = 0.3
    script_gain: float = 20.0
    script_rest_time: float = 0.3
    physics: SPNetConfig = field(default_factory=_plate_physics)
    fluid: FluidConfig = field(default_factory=_plate_fluid)
    camera: CameraConfig = field(default_factory=_plate_camera)
    bounds: WorldBounds | None = field(default_factory=_plate_bounds)

    def __post_init__(self) -> None:
        super().__post_init__()
        positive = ("plate_radius", "plate_thickness", "plate_height", "bowl_ring_radius", "bowl_inner_radius",
                    "bowl_depth", "bowl_wall", "settle_speed", "script_hold_time", "script_gain", "script_rest_time")
        require_numbers(self, positive, minimum=0.0, strict=True)
        require_numbers(self, ("plate_rim_height", "script_dip_angle"), minimum=0.0)
        if self.plate_thickness >= self.plate_radius:
            raise ValueError("PlateConfig.plate_thickness must be smaller than plate_radius")
        if self.bowl_wall >= self.bowl_inner_radius:
            raise ValueError("PlateConfig.bowl_wall must be smaller than bowl_inner_radius")
        if not isinstance(self.bowl_segments, int) or self.bowl_segments < 8:
            raise ValueError(f"PlateConfig.bowl_segments must be an integer >= 8, got {self.bowl_segments!r}")
        if (len(self.block) != 3 or not all(isinstance(n, int) and n >= 1 for n in self.block)):
            raise ValueError(f"PlateConfig.block must be three integers >= 1, got {self.block!r}")
        if self.loss not in ("paper", "landing"):
            raise ValueError(f"PlateConfig.loss must be 'paper' or 'landing', got {self.loss!r}")
        if self.loss_height is not None and not math.isfinite(self.loss_height):
            raise ValueError(f"PlateConfig.loss_height must be None or finite, got {self.loss_height!r}")
        if self.loss_reach is not None and not (math.isfinite(self.loss_reach) and self.loss_reach >= 0.0):
            raise ValueError(f"PlateConfig.loss_reach must be None or a finite distance >= 0, got {self.loss_reach!r}")
        if self.plate_height - self.plate_thickness <= self.bowl_wall + self.bowl_depth:
            raise ValueError("PlateConfig.plate_height must put the plate above the bowls' rims")
        # Neighbouring bowls must not overlap: outer rim radius < half the distance between centres.
        rho = (self.bowl_inner_radius**2 + self.bowl_depth**2) / (2.0 * self.bowl_depth)
        outer_rim = math.sqrt(max((rho + self.bowl_wall) ** 2 - (rho - self.bowl_depth) ** 2, 0.0))
        if outer_rim >= self.bowl_ring_radius * math.sin(math.pi / NUM_BOWLS):
            raise ValueError("PlateConfig.bowl_ring_radius is too small: neighbouring bowls overlap")
        if self.bowl_ring_radius - outer_rim <= self.plate_radius * 0.5:
            raise ValueError("PlateConfig.bowl_ring_radius is too small: the bowls reach under the plate's centre")

    @property
    def bowl_rim_height(self) -> float:
        """Height of the bowls' rim plane above the ground [m]."""
        return self.bowl_wall + self.bowl_depth

    @property
    def target_height(self) -> float:
        """Height [m] of the loss's target point."""
        return self.bowl_rim_height if self.loss_height is None else self.loss_height


class PlateScene(Scene):
    """Plate scene: tilt a plate so the liquid at its centre lands in one of 8 bowls (paper App. D.2).

    **Geometry** (defaults; y up, ground at y = 0). Objects, in pose order (M = 3):

    0. ``plate``: a disc of radius 0.12 m and thickness 1 cm with a 5 mm high, 1 cm wide rim
       (:func:`~spnets_gym.geometry.plate_profile` + :class:`RevolvedSDF`), level with its top face at
       0.25 m and rotating about the centre of the disc, ``c = (0, 0.245, 0)``.
    1. ``bowls``: 8 hemispherical bowls (opening radius 7 cm, depth 7 cm, 1 cm wall;
       :func:`~spnets_gym.geometry.bowl_profile`) standing on the ground with their axes at
       ``0.22 (cos φ_k, 0, sin φ_k)``, ``φ_k = 2πk/8`` (bowl 0 at +x, 2 at +z, 4 at −x, 6 at −z), as one
       :class:`~spnets_gym.physics.sdf.BowlRingSDF` (the exact revolved SDF of the two bowls bracketing a
       point's azimuth: one evaluation instead of eight objects).
    2. ``ground``: a solid box below y = 0 (:func:`~spnets_gym.scenes.parts.ground_object`).

    The bowls are deep (hemispheres) because collisions are frictionless: liquid that lands on the
    slope of a shallow bowl keeps its speed along the surface and runs up and out the far side.

    **Liquid**: a 5 × 4 × 5 lattice at 1 cm spacing = 100 particles = 100 g of water (1 g each), resting
    on the plate's centre (:meth:`liquid_points`). Physics: pressure, cohesion, viscosity (a cohesive,
    viscous liquid, λ_c = 0.2, λ_v = 120, keeps the small puddle together as one blob), collisions with
    boundary density; surface tension is off (not needed). ``collision_substeps = 8``: a free-falling
    particle (≤ 2.5 m/s, 4 cm per step) and the plate rim (≤ 0.26 m/s at 2 rad/s) move less than 5 mm
    (half the thinnest, 1 cm wall) per sub-step.

    **Controls** ``(plate_rate_x, plate_rate_z)`` [rad/s], limits ±2 rad/s: the rates of the two tilt
    angles ``θ = (θx, θz)`` (``state.controlled``). The plate's orientation is the rotation vector
    ``(θx, 0, θz)`` (axis × angle, one quaternion via ``axis_angle_to_quaternion``), so
    ``θ = α (sin φ, −cos φ)`` dips the plate by α towards the horizontal direction ``(cos φ, 0, sin φ)``
    (θz < 0 lowers the +x edge; θx > 0 lowers the +z edge).

    **Variation**: ``target_bowl`` ∈ {0, …, 7}, a ``(B,)`` long tensor (uniform when sampled).

    **Loss** (per step, paper D.2): the mean L2 distance of the particles to the target point
    ``g = (R cos φ_k, y_g, R sin φ_k)`` above the target bowl's centre (``R`` the bowls' ring radius; ``loss_reach``
    moves it along the bowl's direction), with ``y_g`` the bowls' rim plane (0.08 m; ``loss_height``):
    ``l = (1/N) Σ_i |p_i − g|`` [m]. It does not depend on the control.
    With ``loss = "landing"`` (not in the paper) the particles that have landed (in a bowl, on the ground,
    lost) are left out — nothing the plate does moves them — and a particle in flight (off the plate) is
    scored by its predicted landing point: ``x̂ = x + v t`` horizontally, with ``y + v_y t − g t²/2 = y_g``,
    and ``l = Σ_i c_i d_i / Σ_i c_i`` over the counted particles ``c``, ``d_i`` the landing point's horizontal
    distance from ``g`` in flight and ``|p_i − g|`` on the plate. With a 10-step horizon (0.17 s) the
    paper's loss sees a thrown blob only half-way down; this one sees where it lands.

    **Metrics** (fractions of the particles, ``(B,)``): ``fraction_in_bowl_k`` (inside bowl k's cavity:
    inside its inner sphere and below its rim plane), ``fraction_in_target``
    (the target bowl's), ``fraction_on_plate`` (within the plate's radius and at most the rim height
    plus 2 spacings above its top face, in the plate's frame), ``fraction_on_ground`` (in no bowl and
    below 2.5 spacings; lost particles below it too), ``fraction_lost`` (beyond the world bounds) and
    ``grams_in_target`` (grams); and, to partition the liquid with the bowls, the plate and
    ``fraction_lost``, ``fraction_on_ground_not_lost`` (on the ground and within the bounds) and
    ``fraction_in_flight`` (in no bowl, not on the plate, not on the ground, not lost: in the air, or on an
    object's outside).

    **Termination**: every particle is in a bowl, on the ground or lost, or every particle is slower than
    ``settle_speed`` (0.05 m/s) and below the lowest point the plate can reach (``c_y − plate_radius``).

    **World bounds**: ``|x|, |z| ≤ 0.5 m``, ``−0.1 ≤ y ≤ 0.8 m`` (the bowls reach 0.31 m from the axis);
    liquid beyond is lost (``fraction_lost``).

    **Scripted control** (:meth:`scripted_control`): proportional tracking (gain 20/s, clipped to the
    limits) of a repeating tilt schedule: dip towards the target bowl to 0.6 rad at full rate, hold 0.3 s
    while the liquid runs to the edge, return upright at full rate, which flicks the liquid outwards (the
    paper's MPC behaviour), stay level 0.3 s, repeat. After 160 steps (2.7 s, seed 0) the fraction in the
    target bowl is 0.84, 0.80, 0.77, 0.79, 0.82, 0.87, 0.81, 0.79 for bowls 0–7 (on the ground
    0.04–0.10, left on the plate behind the rim 0.08–0.12).
    """

    name = "plate"
    config_class = PlateConfig
    control_names = ("plate_rate_x", "plate_rate_z")
    control_limits = (2.0, 2.0)

    config: PlateConfig

    def __init__(self, config: PlateConfig | None = None, **kwargs: Any) -> None:
        super().__init__(config if config is not None else PlateConfig(), **kwargs)
        cfg = self.config
        centres = torch.from_numpy(self._bowl_centres_numpy())
        self.register_buffer("bowl_centres", centres.to(dtype=self.dtype, device=self.device), persistent=False)
        pivot = torch.tensor([0.0, cfg.plate_height - 0.5 * cfg.plate_thickness, 0.0], dtype=self.dtype,
                             device=self.device)
        self.register_buffer("pivot", pivot, persistent=False)

    # ---------------------------------------------------------------- objects and poses
    def build_objects(self) -> list[SceneObject]:
        cfg: PlateConfig = self.config
        plate_kwargs = dict(radius=cfg.plate_radius, thickness=cfg.plate_thickness, rim_height=cfg.plate_rim_height)
        bowl_kwargs = dict(inner_radius=cfg.bowl_inner_radius, depth=cfg.bowl_depth, wall=cfg.bowl_wall)
        objects = [SceneObject("plate", RevolvedSDF(geometry.plate_profile(**plate_kwargs)),
                               geometry.plate(**plate_kwargs), (200, 200, 210))]
        import trimesh  # noqa: PLC0415

        centres = self._bowl_centres_numpy()
        bowl_mesh = geometry.bowl(**bowl_kwargs)
        bowls_mesh = trimesh.util.concatenate([bowl_mesh.copy().apply_translation(c) for c in centres])
        profile = geometry.bowl_profile(**bowl_kwargs, segments=cfg.bowl_segments)
        bowls_sdf = BowlRingSDF(profile, cfg.bowl_ring_radius, NUM_BOWLS)
        objects.append(SceneObject("bowls", bowls_sdf, bowls_mesh, (150, 110, 80)))

        objects.append(ground_object((90, 120, 90)))
        return objects

    def _bowl_centres_numpy(self):
        import numpy as np  # noqa: PLC0415

        angles = 2.0 * np.pi * np.arange(NUM_BOWLS) / NUM_BOWLS
        radius = self.config.bowl_ring_radius
        return np.stack([radius * np.cos(angles), np.zeros(NUM_BOWLS), radius * np.sin(angles)], axis=-1)

    def plate_rotation(self, controlled: Tensor) -> Tensor:
        """Plate quaternions ``(B, 4)`` from the tilt angles ``(B, 2) = (θx, θz)`` (rotation vector ``(θx, 0, θz)``)."""
        axis_angle = torch.stack([controlled[:, 0], torch.zeros_like(controlled[:, 0]), controlled[:, 1]], dim=-1)
        return axis_angle_to_quaternion(axis_angle)

    def object_poses(self, controlled: Tensor, time: float,
                     variation: Mapping[str, Tensor] | None = None) -> tuple[Tensor, Tensor]:
        batch = controlled.shape[0]
        cfg = self.config
        q_plate = self.plate_rotation(controlled)  # (B, 4)
        # The plate frame's origin is the bottom-face centre; the pivot is half a thickness above it.
        offset = torch.tensor([0.0, 0.5 * cfg.plate_thickness, 0.0], dtype=controlled.dtype, device=controlled.device)
        t_plate = self.pivot.to(controlled.dtype) - quaternion_to_matrix(q_plate) @ offset  # (B, 3)
        fixed_t = torch.tensor([[0.0, 0.0, 0.0], GROUND_TRANSLATION], dtype=controlled.dtype,
                               device=controlled.device)  # bowls (frame = world), ground
        translation = torch.cat([t_plate[:, None, :], fixed_t.expand(batch, -1, -1)], dim=1)
        identity = torch.zeros(batch, 2, 4, dtype=controlled.dtype, device=controlled.device)
        identity[..., 0] = 1.0
        rotation = torch.cat([q_plate[:, None, :], identity], dim=1)
        return translation, rotation

    # ---------------------------------------------------------------- initial state
    def liquid_points(self) -> Tensor:
        """The ``block`` lattice ``(N, 3)`` float64 [m] at the rest spacing on the level plate's centre.

        ``block × resolution`` points per axis (at least one), resting on the top face (lowest layer half a
        spacing above it) and clipped to the region inside the rim.
        """
        cfg = self.config
        s = cfg.particle_spacing
        nx, ny, nz = (max(1, round(n * cfg.resolution)) for n in cfg.block)
        inner = cfg.plate_radius - cfg.plate_thickness - 0.5 * s
        return liquid_lattice((-0.5 * (nx - 1) * s, cfg.plate_height + cfg.physics.collision_margin + 0.5 * s,
                               -0.5 * (nz - 1) * s), (nx, ny, nz), s,
                              keep=lambda points: points[:, 0::2].norm(dim=-1) < inner,
                              min_particles=cfg.min_particles, max_particles=cfg.max_particles,
                              what="plate: the liquid on the plate")

    def variation_specs(self) -> tuple[VariationSpec, ...]:
        return (VariationSpec("target_bowl", "int", low=0, high=NUM_BOWLS - 1),)

    # ---------------------------------------------------------------- task
    def target_point(self, state: SceneState) -> Tensor:
        """The loss's target point ``(B, 3)`` [m]: towards the target bowl at ``loss_reach`` from the plate's centre
        (default: above the bowl's centre), at ``target_height``."""
        centre = self.bowl_centres.to(state.positions.dtype)[state.variation["target_bowl"]]
        cfg = self.config
        scale = 1.0 if cfg.loss_reach is None else cfg.loss_reach / cfg.bowl_ring_radius
        height = torch.full_like(centre[:, 1], cfg.target_height)
        return torch.stack([scale * centre[:, 0], height, scale * centre[:, 2]], dim=-1)

    def loss(self, state: SceneState, control: Tensor) -> Tensor:
        """``(B,)`` [m]: ``(1/N) Σ_i |p_i − g|`` with ``g`` the target point, or the landing loss (class docs)."""
        target = self.target_point(state)[:, None, :]
        difference = state.positions - target
        distance = (difference * difference).sum(-1).clamp_min(1e-24).sqrt()
        if self.config.loss == "paper":
            return distance.mean(-1)
        with torch.no_grad():
            detached = state.detach()
            in_bowl = self._in_bowls(detached)
            landed = in_bowl.any(-1) | self.on_ground(detached.positions, in_bowl) | self.lost(detached)
            flying = ~landed & ~self.on_plate(detached)
            counted = (~landed).to(distance.dtype)
        time = fall_time(state.velocities[..., 1], torch.relu(difference[..., 1]), -float(self.spnet.config.gravity[1]))
        landing = difference[..., 0::2] + state.velocities[..., 0::2] * time.unsqueeze(-1)
        miss = (landing * landing).sum(-1).clamp_min(1e-24).sqrt()
        per_particle = torch.where(flying, miss, distance)
        return (counted * per_particle).sum(-1) / counted.sum(-1).clamp_min(1.0)

    def bowl_membership(self, positions: Tensor) -> Tensor:
        """``(B, N, 8)`` bool: particle inside bowl k's cavity (inside its inner sphere, below its rim plane).

        The inner sphere (radius ``ρ = (r² + depth²)/(2 depth)``, centre ``wall + ρ`` above the bowl's
        origin; see :func:`spnets_gym.geometry.bowl`) excludes the wedge between the ground and the bowl's
        outer surface, which lies within the opening radius too: liquid that slides under a bowl is not in it.
        """
        cfg = self.config
        rho = (cfg.bowl_inner_radius**2 + cfg.bowl_depth**2) / (2.0 * cfg.bowl_depth)
        centres = self.bowl_centres.to(positions.dtype)  # (8, 3)
        # Axis by axis, (B, N, 8) each: a (B, N, 8, 3) broadcast ran ~2× slower, and the sum is the same bits.
        dx = positions[:, :, None, 0] - centres[:, 0]
        dy = (positions[:, :, None, 1] - centres[:, 1]) - (cfg.bowl_wall + rho)
        dz = positions[:, :, None, 2] - centres[:, 2]
        inside = dx * dx + dy * dy + dz * dz < rho * rho
        below = positions[:, :, None, 1] < cfg.bowl_rim_height
        return inside & below

    @memoized_on_state
    def _in_bowls(self, state: SceneState) -> Tensor:
        """:meth:`bowl_membership` of the state's positions, once a step (the loss, the metrics and the termination
        ask for it)."""
        return self.bowl_membership(state.positions)

    def on_plate(self, state: SceneState) -> Tensor:
        """``(B, N)`` bool: particle on the plate (in the plate frame: within its radius, just above its top)."""
        cfg = self.config
        rotation = quaternion_to_matrix(state.rotation[:, 0])  # (B, 3, 3)
        local = (state.positions - state.translation[:, None, 0]) @ rotation  # R^T (p − t)
        # The squared radius: a norm of the strided (x, z) view takes PyTorch's slow reduction (~10× this).
        radial_squared = local[..., 0] * local[..., 0] + local[..., 2] * local[..., 2]
        top = cfg.plate_thickness + cfg.plate_rim_height + 2.0 * cfg.particle_spacing
        return (radial_squared < cfg.plate_radius**2) & (local[..., 1] > 0.0) & (local[..., 1] < top)

    def on_ground(self, positions: Tensor, in_bowl: Tensor | None = None) -> Tensor:
        """``(B, N)`` bool: particle in no bowl and within 2.5 spacings of the ground."""
        if in_bowl is None:
            in_bowl = self.bowl_membership(positions)
        return (positions[..., 1] < 2.5 * self.config.particle_spacing) & ~in_bowl.any(-1)

    @torch.no_grad()
    def metrics(self, state: SceneState) -> dict[str, Tensor]:
        positions = state.positions.detach()
        count = positions.shape[1]
        dtype = positions.dtype
        in_bowl = self._in_bowls(state)  # (B, N, 8)
        per_bowl = in_bowl.to(dtype).sum(1) / count  # (B, 8)
        target = state.variation["target_bowl"]
        in_target = per_bowl.gather(1, target[:, None])[:, 0]
        on_ground = self.on_ground(positions, in_bowl)
        on_plate = self.on_plate(state)
        lost = self.lost(state)
        result = {
            "fraction_in_target": in_target,
            "grams_in_target": in_target * count * self.particle_mass * 1000.0,
            "fraction_on_ground": on_ground.to(dtype).mean(1),
            "fraction_on_plate": on_plate.to(dtype).mean(1),
        }
        for k in range(NUM_BOWLS):
            result[f"fraction_in_bowl_{k}"] = per_bowl[:, k]
        result["fraction_lost"] = lost.to(dtype).mean(1)
        result["fraction_on_ground_not_lost"] = (on_ground & ~lost).to(dtype).mean(1)
        result["fraction_in_flight"] = (~(in_bowl.any(-1) | on_plate | on_ground | lost)).to(dtype).mean(1)
        return result

    def terminated(self, state: SceneState) -> Tensor:
        with torch.no_grad():
            positions = state.positions
            in_bowl = self._in_bowls(state)
            landed = (in_bowl.any(-1) | self.on_ground(positions, in_bowl) | self.lost(state)).all(-1)
            slow = state.velocities.norm(dim=-1) < self.config.settle_speed
            below = positions[..., 1] < float(self.pivot[1]) - self.config.plate_radius
            return landed | (slow & below).all(-1)

    def scripted_control(self, state: SceneState) -> Tensor:
        """Dip towards the target bowl, hold ``script_hold_time``, return upright (P-tracking, clipped)."""
        cfg = self.config
        # The schedule is evaluated on the host in float64 (B numbers; exact phase boundaries), then moved.
        time = torch.as_tensor(self.time(state)).detach().to("cpu", torch.float64).expand(state.batch_size)
        limit = self.control_limits[0]
        ramp = cfg.script_dip_angle / limit  # time to reach the dip at full rate
        # One cycle: dip (ramp), hold, return upright (ramp), rest; repeated until the plate is empty.
        period = 2.0 * ramp + cfg.script_hold_time + cfg.script_rest_time
        phase = torch.fmod(time + 1e-9, period)
        dipping = (limit * (phase + self.timestep)).clamp_max(cfg.script_dip_angle)
        holding = torch.full_like(phase, cfg.script_dip_angle)
        angle = torch.where(phase < ramp, dipping, torch.where(phase < ramp + cfg.script_hold_time, holding,
                                                                torch.zeros_like(phase)))
        angle = angle.to(device=self.device, dtype=self.dtype)
        phi = 2.0 * math.pi * state.variation["target_bowl"].to(self.dtype) / NUM_BOWLS
        desired = angle[:, None] * torch.stack([torch.sin(phi), -torch.cos(phi)], dim=-1)  # (B, 2) = (θx, θz)
        control = cfg.script_gain * (desired - state.controlled.detach())
        return control.clamp(-limit, limit)
